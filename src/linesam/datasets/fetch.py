"""Datasets linesam can download, verify and cache (``linesam data fetch|list|path``).

A dataset is a list of files, each with its size and a hash: SHA-256 where the file was at hand
when the registry was written, else the git blob id of the public mirror (SHA-1 of
``b"blob <size>\\0" + content``), which identifies the same bytes. Every file is looked for in
its sources in order (the GitHub mirror first, file by file; then the publisher's archive,
extracted, the members found by file name) and kept only if its hash matches.

Cache: ``$LINESAM_DATA`` if set, else the user data directory (``platformdirs``, e.g.
``~/.local/share/linesam``), one sub-folder per dataset; ``--data-dir`` overrides both.
``$LINESAM_DATA_URL`` replaces every source by one base URL (``{url}/{file}`` for single files,
``{url}/{archive}`` for the archive): used by the tests with a server on 127.0.0.1.

Downloads use the standard library (``urllib.request``; proxies from the environment), each
into a ``.part`` file beside its target that is renamed once complete and removed on any
failure, with a stall timeout per file and an overall timeout per fetch.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from linesam.errors import InputError, LinesamError


@dataclass(frozen=True)
class DataFile:
    """One file of a dataset: name, size [bytes], and its SHA-256 or mirror git blob id."""

    name: str
    size: int
    sha256: str | None = None
    git_blob: str | None = None
    #: a required file missing from every source fails the fetch; an optional one is reported
    required: bool = True


@dataclass(frozen=True)
class Dataset:
    name: str
    title: str
    files: tuple[DataFile, ...]
    mirror_base: str            # single files: f"{mirror_base}/{file.name}"
    archive_url: str            # the publisher's zip
    source: str
    cite: str
    terms: str
    notes: list[str] = field(default_factory=list)


_MIRROR_COMMIT = "c5219d2718482b075c9985186439d66acdc032dd"

STPERE = Dataset(
    name="stpere",
    title="St. Pere Pescador abandoned marina (Ictineu AUV, 25 Aug 2004)",
    files=(
        DataFile("_040825_1735_SETUP.log", 23,
                 "cbe7b1949464802e0a37ed62efa171975e2ad1bd94c7954a078fbea804a03271"),
        DataFile("_040825_1735_DGPS.log", 211393,
                 "a22110012ba842c8a016b043abfdb11ce9f7423dc97dea20f375130771d0dd2b"),
        DataFile("_040825_1735_DVL.log", 888516,
                 "45ce9d15c69edf63715eb92d4588efc034bec0625e09b08ea5b3f435fbaf5819"),
        DataFile("_040825_1735_MTI.log", 3479683,
                 "f4385acbdc705752155a6b517f1cdf66f63ee7b5713a15c62dc635601e8e447a"),
        DataFile("_040825_1735_IS_timestamps.log", 1110216,
                 "525802b78d17d05bcbf10de15089d5080ebda8037c8915e8c22a4b2ef9684dc8"),
        DataFile("_040825_1735_IS.log", -1,
                 git_blob="e221ffe8aa4be4d70510aef643634fe244eb7e6c", required=False),
    ),
    mirror_base=f"https://raw.githubusercontent.com/emilihb/stpere/{_MIRROR_COMMIT}/experiment3",
    archive_url="http://eia.udg.edu/~dribas/files/StPereDataset.zip",
    source="D. Ribas (University of Girona), http://eia.udg.edu/~dribas/files/StPereDataset.zip "
           "(description: http://eia.udg.edu/~dribas/files/description.pdf); mirror: "
           "github.com/emilihb/stpere, folder experiment3/",
    cite="D. Ribas, P. Ridao, J. D. Tardós, J. Neira. Underwater SLAM in man-made structured "
         "environments. Journal of Field Robotics 25(11-12):898-921, 2008.",
    terms="Published by its authors for research use; cite the paper above. The GitHub "
          "mirror's repository carries a GPL-2.0 licence file. linesam does not redistribute "
          "the data: it downloads it from these two sources.",
    notes=["The IS_timestamps log (per-beam times of the sonar log) is in the mirror only."],
)

DATASETS: dict[str, Dataset] = {STPERE.name: STPERE}

# ---------------------------------------------------------------------------------------------


def dataset(name: str) -> Dataset:
    try:
        return DATASETS[name]
    except KeyError:
        raise LinesamError(f"unknown dataset {name!r} (available: {', '.join(DATASETS)})"
                           ) from None


def data_root(data_dir: str | Path | None = None) -> Path:
    """The cache root: ``data_dir``, else ``$LINESAM_DATA``, else the user data directory."""
    if data_dir is not None:
        return Path(data_dir)
    env = os.environ.get("LINESAM_DATA")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_data_dir("linesam", appauthor=False))


def data_path(name: str, data_dir: str | Path | None = None) -> Path:
    """The folder that holds (or will hold) dataset ``name``."""
    return data_root(data_dir) / dataset(name).name


def git_blob_id(path: Path) -> str:
    """Git's blob id of a file: SHA-1 of ``b"blob <size>\\0"`` followed by the content."""
    h = hashlib.sha1(f"blob {path.stat().st_size}\0".encode())
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def verify(f: DataFile, path: Path) -> bool:
    """True if ``path`` holds exactly the bytes ``f`` names."""
    if not path.is_file() or (f.size >= 0 and path.stat().st_size != f.size):
        return False
    if f.sha256 is not None:
        return sha256(path) == f.sha256
    return git_blob_id(path) == f.git_blob


def status(name: str, data_dir: str | Path | None = None) -> dict[str, str]:
    """Per file: ``"ok"`` (present and verified), ``"missing"`` or ``"corrupt"``."""
    folder = data_path(name, data_dir)
    out = {}
    for f in dataset(name).files:
        p = folder / f.name
        out[f.name] = "missing" if not p.exists() else ("ok" if verify(f, p) else "corrupt")
    return out


def _sources(ds: Dataset) -> tuple[str, str]:
    base = os.environ.get("LINESAM_DATA_URL")
    if base:
        base = base.rstrip("/")
        return base, f"{base}/{ds.archive_url.rsplit('/', 1)[1]}"
    return ds.mirror_base, ds.archive_url


#: default stall timeout [s]: a file whose download makes no progress for this long fails
STALL_TIMEOUT_S = 30.0
#: default overall timeout [s] of one fetch (every file and the archive)
TOTAL_TIMEOUT_S = 1800.0


class DownloadError(Exception):
    """One download failed: ``reason`` in words; ``host_down`` when the host itself did not
    answer (no name, no connection, no response), so its other files need not be tried."""

    def __init__(self, reason: str, host_down: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.host_down = host_down


def _reason(exc: BaseException, stall_s: float) -> DownloadError:
    """A urllib/socket failure as a :class:`DownloadError` in words."""
    import socket
    import urllib.error

    if isinstance(exc, DownloadError):
        return exc
    if isinstance(exc, urllib.error.HTTPError):
        return DownloadError(f"HTTP {exc.code} {exc.reason}")
    cause = exc.reason if isinstance(exc, urllib.error.URLError) else exc
    if isinstance(cause, socket.gaierror):
        return DownloadError("cannot resolve the host name (no network or no DNS?)", True)
    if isinstance(cause, TimeoutError | socket.timeout):
        return DownloadError(f"no data for {stall_s:g} s (stall timeout)", True)
    if isinstance(cause, ConnectionRefusedError):
        return DownloadError("connection refused", True)
    if isinstance(cause, OSError):
        return DownloadError(f"network error: {cause.strerror or cause}", True)
    return DownloadError(_why(exc) if isinstance(exc, Exception) else type(exc).__name__, True)


def _download(url: str, target: Path, progress: bool, stall_s: float = STALL_TIMEOUT_S,
              deadline: float | None = None, max_bytes: int = -1) -> None:
    """Download ``url`` to ``target`` atomically (a ``.part`` file beside it, renamed once
    complete; removed on any failure). No hash here: the caller verifies.

    Fails with :class:`DownloadError` when no byte arrives for ``stall_s`` seconds (connecting,
    waiting for the answer, or in the body), when ``time.monotonic()`` passes ``deadline``
    (checked between reads: a fetch ends at most one stall timeout after it), on an HTTP error,
    a body shorter than its ``Content-Length``, or more than ``max_bytes`` (>= 0) bytes."""
    import time
    import urllib.request

    from tqdm import tqdm

    from linesam import __version__
    from linesam.io import atomic_path

    def left() -> float:
        if deadline is None:
            return stall_s
        rest = deadline - time.monotonic()
        if rest <= 0:
            raise DownloadError("overall timeout reached", True)
        return min(stall_s, rest)

    req = urllib.request.Request(url, headers={"User-Agent": f"linesam/{__version__}"})
    try:
        with urllib.request.urlopen(req, timeout=left()) as resp:
            size = int(resp.headers.get("Content-Length") or -1)
            if max_bytes >= 0 and size > max_bytes:
                raise DownloadError(f"{size} bytes offered, {max_bytes} expected")
            with atomic_path(target, suffix=".part") as tmp, tmp.open("wb") as out, tqdm(
                    total=size if size >= 0 else None, unit="B", unit_scale=True,
                    desc=target.name, disable=not progress, leave=False) as bar:
                got = 0
                while True:
                    left()
                    block = resp.read1(1 << 16)
                    if not block:
                        break
                    got += len(block)
                    if max_bytes >= 0 and got > max_bytes:
                        raise DownloadError(f"more than the {max_bytes} bytes expected")
                    out.write(block)
                    bar.update(len(block))
                if size >= 0 and got < size:
                    raise DownloadError(f"truncated: {got} of {size} bytes")
    except Exception as exc:  # every network failure, in words
        raise _reason(exc, stall_s) from None


def _host(url: str) -> str:
    from urllib.parse import urlsplit

    return urlsplit(url).netloc or url


def _from_archive(ds: Dataset, url: str, want: list[DataFile], folder: Path,
                  progress: bool, log, stall_s: float = STALL_TIMEOUT_S,
                  deadline: float | None = None) -> tuple[list[str], str | None]:
    """Download the publisher's zip, extract the wanted members (by file name) that verify;
    returns the names taken and why the archive failed (``None`` if it did not)."""
    taken: list[str] = []
    with tempfile.TemporaryDirectory(dir=folder, prefix=".archive-") as tmpd:
        zpath = Path(tmpd) / "archive.zip"
        try:
            _download(url, zpath, progress, stall_s, deadline)
            zf = zipfile.ZipFile(zpath)
        except (DownloadError, zipfile.BadZipFile) as exc:
            why = exc.reason if isinstance(exc, DownloadError) else f"not a zip file ({exc})"
            log(f"  archive {url}: {why}")
            return taken, why
        with zf:
            members = {Path(m).name: m for m in zf.namelist() if not m.endswith("/")}
            for f in want:
                if f.name not in members:
                    continue
                part = Path(tmpd) / f.name
                with zf.open(members[f.name]) as src, part.open("wb") as dst:
                    shutil.copyfileobj(src, dst, 1 << 20)
                if verify(f, part):
                    os.replace(part, folder / f.name)
                    taken.append(f.name)
                else:
                    log(f"  archive member {members[f.name]}: hash mismatch, not used")
    return taken, None


def _why(exc: Exception) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def remedies(name: str, data_dir: str | Path | None = None) -> str:
    """What to do when a dataset cannot be downloaded (one sentence per remedy)."""
    folder = data_path(name, data_dir)
    return (f"Without network access: copy the files into {folder} (`linesam data path {name}`;"
            f" they are verified by `linesam data fetch {name}`), or serve them from a machine "
            "you can reach and set LINESAM_DATA_URL to that base URL (each file is fetched as "
            "URL/FILE); or run offline on a SYNTHETIC mission in the same format: `linesam data "
            f"synth {name} DIR`, then `linesam marina --simulate-sonar --nav DIR --out OUT`.")


def fetch(name: str, data_dir: str | Path | None = None, progress: bool = True,
          log=print, stall_s: float = STALL_TIMEOUT_S,
          timeout_s: float = TOTAL_TIMEOUT_S) -> dict[str, str]:
    """Download and verify every file of dataset ``name`` not yet in the cache.

    Each file fails after ``stall_s`` seconds without progress; the whole fetch after
    ``timeout_s`` seconds (plus at most one stall). Once a host did not answer (no name, no
    connection, a stall), its other files are not tried. Returns the per-file status
    afterwards. A required file that no source supplies with the right hash raises
    :class:`LinesamError` naming why and the remedies (:func:`remedies`); an optional one (the
    sonar log) is reported.
    """
    import time

    ds = dataset(name)
    folder = data_path(name, data_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LinesamError(f"data folder {folder} cannot be created: {exc.strerror}") from None
    deadline = time.monotonic() + timeout_s
    mirror, archive = _sources(ds)
    todo = [f for f in ds.files if not verify(f, folder / f.name)]
    reasons: dict[str, str] = {}  # host -> the first failure seen there
    down: set[str] = set()
    for f in todo:
        target = folder / f.name
        url = f"{mirror}/{f.name}"
        if _host(url) in down:
            continue
        try:
            _download(url, target, progress, stall_s, deadline, f.size)
        except DownloadError as exc:
            log(f"  {url}: {exc.reason}")
            reasons.setdefault(_host(url), exc.reason)
            if exc.host_down:
                down.add(_host(url))
                log(f"  {_host(url)} is not answering: its other files are not tried")
            continue
        if verify(f, target):
            log(f"  {f.name}: downloaded and verified")
        else:
            log(f"  {url}: hash mismatch, not used")
            reasons.setdefault(_host(url), f"{f.name}: hash mismatch")
            target.unlink()
    left = [f for f in todo if not verify(f, folder / f.name)]
    if left and _host(archive) in down:
        log(f"  the publisher's archive is on {_host(archive)} too: not tried")
    elif left and time.monotonic() < deadline:
        log(f"  {len(left)} file(s) not from the mirror; trying the publisher's archive")
        taken, why = _from_archive(ds, archive, left, folder, progress, log, stall_s, deadline)
        for n in taken:
            log(f"  {n}: extracted and verified")
        if why is not None:
            reasons.setdefault(_host(archive), why)
    elif left:
        reasons.setdefault(_host(archive), "not tried: overall timeout reached")
    st = status(name, data_dir)
    missing = [f.name for f in ds.files if f.required and st[f.name] != "ok"]
    if missing:
        why = "; ".join(f"{h}: {r}" for h, r in reasons.items()) or "no source had them"
        raise LinesamError(f"dataset {name}: {len(missing)} file(s) not downloaded "
                           f"({', '.join(missing)}) from {mirror} or {archive}: {why}. "
                           f"{remedies(name, data_dir)}")
    return st


def check_sonar_log(path: Path, n_bins: int, max_rows: int = 200) -> None:
    """Check the sonar log's format once (its first ``max_rows`` beams parse with ``n_bins``
    bins each); a stamp file beside it records the check. Raises :class:`InputError`."""
    from linesam.datasets.marina.logs import LineCounts, stream_is

    stamp = path.with_name(path.name + ".checked")
    st = path.stat()
    key = f"{st.st_size} {int(st.st_mtime)} {n_bins}\n"
    if stamp.exists() and stamp.read_text() == key:
        return
    counts = LineCounts()
    for _ in stream_is(path, n_bins, chunk=max_rows, counts=counts):
        break
    if counts.data == 0:
        raise InputError(f"{path}: no sonar beams")
    try:
        stamp.write_text(key)
    except OSError:
        pass  # a read-only cache: check again next time
