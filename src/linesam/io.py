"""Atomic file output and the hygiene of an output folder.

Every file is written to a temporary file beside its target and renamed over it, so a run that
fails half-way never leaves a truncated result file behind. Temporary names hold the writer's
pid and a random part (``.NAME.linesam-PID-RANDOM.tmp``, created exclusively), so no other
file can be mistaken for one; a writer removes only its own.

:func:`output_run` holds one command's output folder, :func:`output_files` one command's
output files (``--out FILE``): one run at a time per folder or file (an advisory ``fcntl``
lock on ``.linesam.lock`` in the folder, ``.NAME.linesam.lock`` beside a file; the kernel
releases it when its holder dies, so a stale lock file is simply taken over), and a record of
what the run created (files, folders). It never removes anything it did not create. If the run
does not succeed it removes what it created, and the folders it created once they are empty
again, with one exception, the files marked with :func:`keep_on_failure` (complete, sealed
per-seed results, which the same command resumes from):

* interrupted (Ctrl-C, :class:`KeyboardInterrupt`): those files are kept;
* failed (any other exception, a user error included): removed too, unless the run was
  started with :func:`keeping_runs` (``--keep-runs``). A failure is most often one that the
  same command meets again (a bad input, a bug), so by default it leaves nothing behind.

A file that existed before and that the run replaced (an earlier run's result) gets its old
content back (kept under a temporary name, a hard link, until the run ends), so a failed run
leaves ``--out`` as it found it, but for the kept files.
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
import secrets
import shutil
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
    #: files that existed before and this run replaced: (file, hard link to its old content)
    replaced: list[tuple[Path, Path]] = field(default_factory=list)

    def remove_files(self, keep: bool = True) -> int:
        """Remove the files this run created, newest first, except (``keep``) those marked to
        keep; returns how many of the marked ones it removed."""
        removed = 0
        for p in reversed(self.files):
            if keep and p in self.kept:
                continue
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed += p in self.kept
        return removed

    def restore(self, keep: bool = True) -> None:
        """Put back the earlier content of every file this run replaced, except (``keep``)
        those marked to keep; their copies of the old content are removed."""
        for target, old in reversed(self.replaced):
            with contextlib.suppress(FileNotFoundError):
                if keep and target in self.kept:
                    old.unlink()
                else:
                    os.replace(old, target)
        self.replaced.clear()

    def drop_backups(self) -> None:
        """The run succeeded: forget the old content of the files it replaced."""
        for _, old in self.replaced:
            with contextlib.suppress(FileNotFoundError):
                old.unlink()
        self.replaced.clear()

    def remove_dirs(self) -> None:
        """Remove the folders this run created that are empty, deepest first."""
        for d in reversed(self.dirs):
            with contextlib.suppress(OSError):  # not empty (kept files, other files): stays
                d.rmdir()


_CURRENT: contextvars.ContextVar[OutputRun | None] = contextvars.ContextVar(
    "linesam_output_run", default=None)
_KEEP_RUNS: contextvars.ContextVar[bool] = contextvars.ContextVar("linesam_keep_runs",
                                                                  default=False)


@contextlib.contextmanager
def keeping_runs(keep: bool = True) -> Iterator[None]:
    """Runs started inside keep their :func:`keep_on_failure` files when they fail with an
    error too, not only when interrupted (``--keep-runs``)."""
    token = _KEEP_RUNS.set(keep)
    try:
        yield
    finally:
        _KEEP_RUNS.reset(token)


def note_created(path: str | Path) -> None:
    """Record ``path`` as created by the current run (removed if the run fails)."""
    run = _CURRENT.get()
    p = Path(path).absolute()
    if run is not None and p not in run.files:
        run.files.append(p)


def _back_up(target: Path) -> None:
    """Before ``target`` (which exists) is replaced in the current run: keep its content
    under a temporary name (a hard link; a copy where the file system has none), so that a
    failed run puts it back. Once per file and run; never for a file the run created."""
    run = _CURRENT.get()
    p = target.absolute()
    if run is None or p in run.files or any(t == p for t, _ in run.replaced):
        return
    for _ in range(10):
        old = p.parent / f"{temp_name(p)}{secrets.token_hex(6)}.old"
        try:
            try:
                os.link(p, old)
            except OSError as exc:
                if exc.errno == errno.EEXIST:
                    continue
                shutil.copy2(p, old)  # no hard links here
        except OSError:  # gone meanwhile, or no room for a copy: nothing to put back
            with contextlib.suppress(OSError):
                old.unlink()
            return
        run.replaced.append((p, old))
        return


def keep_on_failure(path: str | Path) -> None:
    """Keep ``path`` if the current run is interrupted (or fails, with :func:`keeping_runs`):
    a complete result the same command resumes from."""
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
        elif os.path.isfile(target):
            _back_up(target)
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


def lock_path(target: Path, is_file: bool = False) -> Path:
    """The lock file of an output folder (``.linesam.lock`` in it) or of an output file
    (``.NAME.linesam.lock`` beside it)."""
    return target.parent / f".{target.name}{LOCK_NAME}" if is_file else target / LOCK_NAME


def _lock(target: Path, command: str, is_file: bool = False) -> tuple[int, Path]:
    """Take the lock of ``target`` (a folder, or a file with ``is_file``; a non-blocking
    ``flock``) and write who holds it; raise a :class:`LinesamError` naming the holder if
    another process has it."""
    path = lock_path(target, is_file)
    for _ in range(10):  # retried if the file was replaced between open() and flock()
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise LinesamError(f"output folder {path.parent} cannot be written: "
                               f"{exc.strerror or exc}") from None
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
            raise LinesamError(f"{target} is in use by another linesam run ({who}); wait for "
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


def _finish(run: OutputRun, exc: BaseException | None) -> None:
    """Remove what ``run`` created unless it succeeded (``exc`` is ``None``) and put back what
    it replaced; see the module doc for the files marked to keep. A failure's message (a
    :class:`LinesamError`'s, still one line; else a note on stderr) says what became of the
    complete result files."""
    if exc is None:
        run.drop_backups()
        return
    interrupted = isinstance(exc, KeyboardInterrupt)
    keep = interrupted or _KEEP_RUNS.get()
    removed = run.remove_files(keep=keep)
    run.restore(keep=keep)
    kept = sum(p.is_file() for p in run.kept) if keep and not interrupted else 0
    note = ""
    if kept:
        note = (f"kept the {kept} complete result file{'s' if kept > 1 else ''} it wrote "
                "(--keep-runs): the same command resumes from them")
    elif removed:
        note = (f"removed the {removed} complete result file{'s' if removed > 1 else ''} it "
                "wrote with the rest (--keep-runs keeps them for the same command to resume)")
    if not note:
        return
    if isinstance(exc, LinesamError) and exc.args:
        exc.args = (f"{exc.args[0]}; {note}", *exc.args[1:])
    else:
        print(f"linesam: note: the failed run {note}", file=sys.stderr)


@contextlib.contextmanager
def _held(run: OutputRun, command: str, targets: list[tuple[Path, bool]]) -> Iterator[OutputRun]:
    """``run`` current while the body runs, ``targets`` (path, is a file) created and locked;
    cleaned up after (:func:`_finish`), locks released, empty created folders removed."""
    token = _CURRENT.set(run)
    locks: list[tuple[int, Path]] = []
    exc: BaseException | None = None
    try:
        for target, is_file in targets:
            folder = target.parent if is_file else target
            try:
                make_dirs(folder)
            except OSError as err:
                raise LinesamError(f"output folder {folder} cannot be written: "
                                   f"{err.strerror or err}") from None
            locks.append(_lock(target, command, is_file))  # first: a refused run writes nothing
            ensure_writable_dir(folder)
        yield run
    except BaseException as e:
        exc = e
        raise
    finally:
        _CURRENT.reset(token)
        _finish(run, exc)
        for fd, path in reversed(locks):
            _unlock(fd, path)
        if exc is not None:
            run.remove_dirs()  # the folder too, if this run created it and it is empty


@contextlib.contextmanager
def output_run(folder: str | Path, command: str) -> Iterator[OutputRun]:
    """Hold ``folder`` for one run (see the module doc): created if needed, locked against
    other runs (a :class:`LinesamError` naming the other run's pid, command and start time),
    and cleaned of what this run created if the body raises anything."""
    folder = Path(folder)
    with _held(OutputRun(folder.absolute()), command, [(folder, False)]) as run:
        yield run


@contextlib.contextmanager
def output_files(paths: list[str | Path], command: str) -> Iterator[OutputRun]:
    """Hold the output files ``paths`` for one run (``--out FILE``), as :func:`output_run`
    holds a folder: their folders created if needed, each file locked (``.NAME.linesam.lock``
    beside it), and what the run created removed if the body raises anything. A file that
    existed before is replaced only when the run writes it (atomically), never removed."""
    files = list(dict.fromkeys(Path(p).absolute() for p in paths))
    if not files:
        raise ValueError("output_files needs at least one path")
    with _held(OutputRun(files[0].parent), command, [(f, True) for f in files]) as run:
        yield run
