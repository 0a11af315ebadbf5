"""linesam: underwater SLAM with sonar line features.

Lines are infinite 2-D lines in normal form ``(rho, theta)``; see :mod:`linesam.geometry` for the
conventions every module follows.
"""

import functools
import hashlib
import os
from pathlib import Path

if os.environ.get("LINESAM_BAYES_TREE_PATCH", "").strip().lower() in {"1", "on", "true", "yes"}:
    from linesam import bayes_tree_patch  # asked for: on before anything imports gtsam

    bayes_tree_patch.enable("LINESAM_BAYES_TREE_PATCH at import linesam")

__version__ = "0.1.0"


def sources_digest_of(root: Path) -> str:
    """SHA-256 (16 hex digits) of a package folder's Python sources and shipped data
    (``data/*.json``), by relative path, in a fixed order."""
    h = hashlib.sha256()
    for p in sorted([*root.rglob("*.py"), *(root / "data").glob("*.json")]):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """:func:`sources_digest_of` this installed package. Every run's configuration digest
    includes it, so a resumed run never reuses seed files that other code computed (the version
    number alone does not change with the code)."""
    return sources_digest_of(Path(__file__).resolve().parent)
