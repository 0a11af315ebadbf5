"""``report.html``: a report's Markdown as one self-contained HTML file.

Figures are embedded as base64 ``data:`` URIs, the style sheet and the few lines of table
sorting (click a column header; numbers sort numerically) are inline, links to other reports
(``.md``) point at their ``.html`` twins, and web links are kept as text only: the file opens
without a server or a network and references nothing outside itself.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

from linesam.io import write_text

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;
margin:2em auto;padding:0 1em;color:#1a1a1a;line-height:1.45}
h1{font-size:1.6em}h2{margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.8em 0;font-size:.88em;display:block;overflow-x:auto}
th,td{border:1px solid #ccc;padding:.25em .4em;text-align:left;white-space:nowrap}
th{white-space:normal;min-width:4em}
th{background:#f0f3f7;cursor:pointer;user-select:none}th:hover{background:#dde5ef}
th.asc::after{content:" \\25B2"}th.desc::after{content:" \\25BC"}
tr:nth-child(even) td{background:#fafafa}img{max-width:100%;height:auto}
code{background:#f3f3f3;padding:0 .2em}em{color:#444}
"""

_JS = """
document.querySelectorAll('table').forEach(function(t){
 var hs=t.querySelectorAll('thead th');
 hs.forEach(function(h,i){h.title='click to sort';h.addEventListener('click',function(){
  var b=t.tBodies[0],rows=Array.from(b.rows),asc=!h.classList.contains('asc');
  hs.forEach(function(x){x.classList.remove('asc','desc')});h.classList.add(asc?'asc':'desc');
  function key(r){var s=r.cells[i]?r.cells[i].textContent.trim():'';
   var n=parseFloat(s.replace(/^[^0-9+\\-.]*/,''));return isNaN(n)?s.toLowerCase():n}
  rows.sort(function(a,c){var x=key(a),y=key(c);
   if(typeof x!==typeof y){x=String(x);y=String(y)}return (x<y?-1:x>y?1:0)*(asc?1:-1)});
  rows.forEach(function(r){b.appendChild(r)})})})});
"""

_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def _md():
    from markdown_it import MarkdownIt

    return MarkdownIt("commonmark", {"html": False}).enable("table")


def markdown_to_html(text: str, folder: Path, title: str | None = None) -> str:
    """Render report Markdown (figures read from ``folder``) to a self-contained page."""
    md = _md()
    tokens = md.parse(text)
    for tok in tokens:
        for child in tok.children or []:
            if child.type == "image":
                src = child.attrGet("src") or ""
                path = folder / src
                if not _EXTERNAL.match(src) and path.suffix.lower() == ".png" and path.is_file():
                    data = base64.b64encode(path.read_bytes()).decode("ascii")
                    child.attrSet("src", f"data:image/png;base64,{data}")
                else:  # not embeddable: keep the caption only
                    child.type = "text"
                    child.content = f"[figure not available: {src}]"
                    child.children = None
            elif child.type == "link_open":
                href = child.attrGet("href") or ""
                if _EXTERNAL.match(href) or href.startswith("//"):
                    child.attrs.pop("href", None)
                    child.attrSet("title", href)
                elif href.endswith(".md"):
                    child.attrSet("href", href[:-3] + ".html")
    body = md.renderer.render(tokens, md.options, {})
    if title is None:
        m = re.search(r"^# (.+)$", text, re.M)
        title = m.group(1) if m else "linesam report"
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width,initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>\n<body>\n{body}"
            f"<script>{_JS}</script>\n</body></html>\n")


def write_report(folder: Path, text: str, title: str | None = None) -> None:
    """``report.md`` and its self-contained twin ``report.html`` in ``folder``."""
    write_text(folder / "report.md", text)
    write_text(folder / "report.html", markdown_to_html(text, folder, title))
