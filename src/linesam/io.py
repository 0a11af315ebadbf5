"""Atomic file output and the hygiene of an output folder.

Every file is written to a temporary file beside its target and renamed over it, so a run that
fails half-way never leaves a truncated result file behind. Temporary names hold the writer's
pid and a random part (``.NAME.linesam-PID-RANDOM.tmp``, created exclusively), so no other
file can be mistaken for one; a writer removes only its own.

:func:`output_run` holds one command's output folder: one run at a time per folder (an advisory
``fcntl`` lock on ``.linesam.lock``, which the kernel releases when its holder dies, so a stale
lock file is simply taken over), and a record of what the run created (files, folders). If the
run fails (an exception, a user error, Ctrl-C) it removes exactly those, except the files it
marked to keep (complete per-seed results, which a rerun resumes from), and the folder itself
if the run created it and it is empty again. It never removes anything it did not create.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime
import errno
import fcntl
import json
import math
import os
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from linesam.errors import LinesamError

#: the lock file of an output folder (present only while a run holds it, or after a crash)
LOCK_NAME = ".linesam.lock"


@dataclass
class OutputRun:
    """What one command created in its output folder (absolute paths, in creation order)."""

    folder: Path
    files: list[Path] = field(default_factory=list)
    dirs: list[Path] = field(default_factory=list)
    kept: set[Path] = field(default_factory=set)

    def remove_files(self) -> None:
        """Remove the files this run created, newest first, except those marked to keep."""
        for p in reversed(self.files):
            if p not in self.kept:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()

    def remove_dirs(self) -> None:
        """Remove the folders this run created that are empty, deepest first."""
        for d in reversed(self.dirs):
            with contextlib.suppress(OSError):  # not empty (kept files, other files): stays
                d.rmdir()


_CURRENT: contextvars.ContextVar[OutputRun | None] = contextvars.ContextVar(
    "linesam_output_run", default=None)


def note_created(path: str | Path) -> None:
    """Record ``path`` as created by the current run (removed if the run fails)."""
    run = _CURRENT.get()
    p = Path(path).absolute()
    if run is not None and p not in run.files:
        run.files.append(p)


def keep_on_failure(path: str | Path) -> None:
    """Keep ``path`` even if the current run fails (a complete result a rerun resumes from)."""
    run = _CURRENT.get()
    if run is not None:
        run.kept.add(Path(path).absolute())


def make_dirs(path: str | Path) -> Path:
    """``mkdir -p path``, recording every folder it creates in the current run."""
    p = Path(path)
    missing = []
    q = p.absolute()
    while not os.path.lexists(q):
        missing.append(q)
        q = q.parent
    p.mkdir(parents=True, exist_ok=True)
    run = _CURRENT.get()
    if run is not None:
        run.dirs.extend(d for d in reversed(missing) if d not in run.dirs)
    return p


def ensure_writable_dir(path: str | Path) -> Path:
    """Create ``path`` if needed and check it can be written; a clear error otherwise."""
    p = Path(path)
    try:
        make_dirs(p)
        with tempfile.NamedTemporaryFile(dir=p, prefix=f".probe.linesam-{os.getpid()}-"):
            pass
    except OSError as exc:
        raise LinesamError(f"output folder {p} cannot be written: {exc.strerror or exc}") from None
    return p


def temp_name(target: Path) -> str:
    """The prefix of a temporary file for ``target``: only this process writes such names."""
    return f".{target.name}.linesam-{os.getpid()}-"


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=temp_name(target),
                               suffix=f"{suffix}.tmp" if suffix else ".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
        if not os.path.lexists(target):
            note_created(target)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values (arrays to lists, NaN and inf to ``None``), as written."""
    return _jsonable(obj)


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically; NaN and inf become ``null``."""
    write_text(path, json.dumps(_jsonable(data), indent=1, allow_nan=False) + "\n")


def save_figure(fig, path: str | Path, dpi: int = 120) -> None:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")
    plt.close(fig)


# --- one run per output folder ----------------------------------------------------------------


def _holder(text: str) -> dict[str, Any]:
    try:
        info = json.loads(text)
    except ValueError:
        return {}
    return info if isinstance(info, dict) else {}


def _lock(folder: Path, command: str) -> tuple[int, Path]:
    """Take ``folder``'s lock (a non-blocking ``flock``) and write who holds it; raise a
    :class:`LinesamError` naming the holder if another process has it."""
    path = folder / LOCK_NAME
    for _ in range(10):  # retried if the file was replaced between open() and flock()
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                os.close(fd)
                raise LinesamError(f"{path}: cannot lock the output folder: "
                                   f"{exc.strerror}") from None
            info = _holder(os.pread(fd, 4096, 0).decode("utf-8", "replace"))
            os.close(fd)
            who = (f"pid {info.get('pid', '?')}, `{info.get('command', '?')}`, started "
                   f"{info.get('started', '?')}") if info else "details not yet written"
            raise LinesamError(f"{folder} is in use by another linesam run ({who}); wait for "
                               "it to finish or give another --out") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # its holder removed it after we opened it: lock the new one
            os.close(fd)
            continue
        old = _holder(os.pread(fd, 4096, 0).decode("utf-8", "replace"))
        if old:  # written by a run that died without removing it (the kernel freed the lock)
            print(f"linesam: note: {path}: taking over the stale lock of pid "
                  f"{old.get('pid', '?')} (no longer running)", file=sys.stderr)
        info = {"pid": os.getpid(), "command": command,
                "started": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        return fd, path
    raise LinesamError(f"{path}: cannot lock the output folder (it keeps being replaced)")


def _unlock(fd: int, path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        path.unlink()  # while still holding it: a run that opened it meanwhile retries
    os.close(fd)


@contextlib.contextmanager
def output_run(folder: str | Path, command: str) -> Iterator[OutputRun]:
    """Hold ``folder`` for one run (see the module doc): created if needed, locked against
    other runs (a :class:`LinesamError` naming the other run's pid, command and start time),
    and cleaned of what this run created if the body raises anything."""
    folder = Path(folder)
    run = OutputRun(folder.absolute())
    token = _CURRENT.set(run)
    fd = None
    ok = False
    try:
        ensure_writable_dir(folder)
        fd, lock_path = _lock(folder, command)
        yield run
        ok = True
    finally:
        _CURRENT.reset(token)
        if not ok:
            run.remove_files()
        if fd is not None:
            _unlock(fd, lock_path)
        if not ok:
            run.remove_dirs()  # the folder too, if this run created it and it is empty
