"""report.html is self-contained; linesam compare puts runs side by side."""

import csv
import json
from html.parser import HTMLParser

import pytest

from linesam.cli import main
from linesam.report.html import markdown_to_html


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.refs = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for k, v in attrs:
            if k in ("src", "href", "srcset", "data", "action", "poster") and v is not None:
                self.refs.append((tag, k, v))


def assert_self_contained(text: str) -> _Refs:
    p = _Refs()
    p.feed(text)
    assert not {"link", "iframe", "object", "embed", "base"} & set(p.tags)
    for tag, k, v in p.refs:
        ok = v.startswith(("data:image/png;base64,", "#")) or (
            tag == "a" and k == "href" and v.endswith(".html") and ":" not in v
            and not v.startswith("/"))
        assert ok, (tag, k, v[:80])
    assert "url(" not in text and "@import" not in text
    return p


def test_markdown_to_html_embeds_and_strips(tmp_path):
    png = tmp_path / "f.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"0" * 100)
    md = ("# T\n\n![cap](f.png)\n\n![gone](missing.png)\n\n[web](https://example.org/x) "
          "[other](points/ab/report.md)\n\n| a | b |\n|---|---|\n| 2 | x |\n| 10 | y |\n")
    html = markdown_to_html(md, tmp_path)
    p = assert_self_contained(html)
    assert html.count("data:image/png;base64,") == 1 and "figure not available" in html
    assert 'href="points/ab/report.html"' in html and 'href="https' not in html
    assert p.tags.count("table") == 1 and "sort" in html.split("<script>")[1]


def test_every_report_has_a_self_contained_html_twin(tmp_path):
    single, many = tmp_path / "one", tmp_path / "many"
    assert main(["run", "--steps", "8", "--out", str(single), "--quiet"]) == 0
    assert main(["run", "--seeds", "0-2", "--steps", "8", "--jobs", "1", "--out", str(many),
                 "--quiet"]) == 0
    for out in (single, many):
        md = (out / "report.md").read_text()
        html = (out / "report.html").read_text()
        p = assert_self_contained(html)
        assert html.count("data:image/png;base64,") == md.count("![") > 0
        assert p.tags.count("table") == md.count("\n|---")
        assert p.tags.count("th") > 10


def test_compare_side_by_side_with_paired_tests(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", "--seeds", "0-5", "--steps", "10", "--jobs", "1", "--out", str(a),
                 "--quiet"]) == 0
    cfg = tmp_path / "c.toml"
    cfg.write_text("[backends.kf.association]\ngate_probability = 0.5\n")  # more ghosts
    assert main(["run", "--seeds", "0-5", "--steps", "10", "--jobs", "1", "--config",
                 str(cfg), "--out", str(b), "--quiet"]) == 0
    out = tmp_path / "cmp"
    assert main(["compare", str(a), str(b), "--labels", "base,changed", "--out", str(out)]) == 0
    res = json.loads((out / "compare.json").read_text())
    assert [r["label"] for r in res["runs"]] == ["base", "changed"]
    row = next(r for r in res["rows"] if r["condition"] == "heavy_noise"
               and r["backend"] == "kf" and r["metric"] == "final_spurious")
    agg_a = json.loads((a / "aggregate.json").read_text())
    assert row["base"] == agg_a["conditions"]["heavy_noise"]["kf"]["final_spurious"]["mean"]
    assert row["base"] != row["changed"]
    assert any(p["metric"] == "final_spurious" and p["n"] == 6 for p in res["paired"])
    rows = list(csv.reader((out / "compare.csv").open()))
    assert rows[0] == ["condition", "backend", "metric", "base", "changed"]
    assert len(rows) == 1 + len(res["rows"])
    md = (out / "report.md").read_text()  # human labels in the report, keys in the files
    assert "| kf | ghosts (final) |" in md and "| kf | duplicates (final) |" in md
    assert "final_spurious" not in md and "mean_rmse_dh" not in md
    assert_self_contained((out / "report.html").read_text())
    assert main(["compare", str(a), str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "not a linesam run folder" in err and err.count("\n") == 1


@pytest.mark.parametrize("n", [1])
def test_compare_needs_two(tmp_path, capsys, n):
    assert main(["compare", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "at least two" in capsys.readouterr().err


def test_attention_report_has_a_self_contained_html_twin(tmp_path):
    out = tmp_path / "att"
    assert main(["attention", "--seeds", "0-1", "--steps", "6", "--policies", "salience",
                 "--jobs", "1", "--out", str(out), "--quiet"]) == 0
    md, html = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert_self_contained(html)
    assert html.count("data:image/png;base64,") == md.count("![") > 0


def test_solve_graph_writes_a_self_contained_report(tmp_path):
    run = tmp_path / "run"
    assert main(["run", "--preset", "slam", "--conditions", "slam", "--backends", "batch",
                 "--steps", "8", "--out", str(run), "--quiet"]) == 0
    out = tmp_path / "solved"
    assert main(["solve-graph", str(next(run.glob("graph_*.txt"))), "--out", str(out)]) == 0
    solve = json.loads((out / "solve.json").read_text())
    md, html = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert_self_contained(html)
    assert html.count("data:image/png;base64,") == md.count("![") == 1
    assert (out / "fig_graph.png").stat().st_size > 0
    assert f"| poses | {solve['poses']} |" in md and f"| lines | {solve['lines']} |" in md
    assert f"| iterations | {solve['iterations']} |" in md
    assert ("| converged | yes |" if solve["converged"] else "| converged | no |") in md
    # solve.json last: a folder with it is complete
    assert (out / "solve.json").stat().st_mtime_ns >= (out / "report.html").stat().st_mtime_ns


def test_compare_refuses_seed_files_the_aggregate_was_not_made_of(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        assert main(["run", "--seeds", "0-2", "--steps", "6", "--jobs", "1", "--out", str(d),
                     "--quiet"]) == 0
    assert main(["compare", str(a), str(b), "--out", str(tmp_path / "ok")]) == 0
    f = a / "runs" / "seed-0001.json"
    f.write_text(f.read_text().replace('"seed": 1', '"seed": 1 ', 1).replace("0.", "9.", 1))
    capsys.readouterr()
    assert main(["compare", str(a), str(b), "--out", str(tmp_path / "mixed")]) == 2
    err = capsys.readouterr().err
    assert "seed-0001.json" in err and err.count("\n") == 1
