"""Which code a flight process ran: a digest of the project's flight source, for the logs.

Two flights of one seed are the same flight bit for bit only if the same code flew them. A
checkout that changes between two runs (a merge into the tree being measured, an edit in a
worktree) makes the second a different flight that no log showed as such: the A/B of
docs/performance.md ("Main's different flight") compared a run started 8 s after a merge into the
tree it ran from with two runs before it. So the offboard's flight log and the SITL's truth log
record this digest (meta ``code``), and whatever compares flights compares it first.

The digest covers every source and settings file of the packages the processes import from this
tree (models, offboard, sitl: ``.py``, ``.toml``, ``.c``, ``.h``) by relative path and content; not
the installed libraries, not the model files (their paths are in the logs). Computed once per
process, before any vehicle is found (about 11 ms CPU for its 75 files, 0.8 MB).
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

PACKAGES = ("models", "offboard", "sitl")
SUFFIXES = (".py", ".toml", ".c", ".h")
ROOT = Path(__file__).resolve().parents[1]


def source_files(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> list[Path]:
    """The hashed files under ``root``, sorted by their path relative to it."""
    files = [p for pkg in packages for p in (root / pkg).rglob("*")
             if p.suffix in SUFFIXES and p.is_file() and "__pycache__" not in p.parts]
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def digest_of(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> str:
    """sha256 (first 16 hex digits) over each file's relative path and bytes, in sorted order."""
    h = hashlib.sha256()
    for p in source_files(root, packages):
        data = p.read_bytes()
        # length-prefixed: no two different trees hash the same bytes
        h.update(f"{p.relative_to(root).as_posix()}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """This process's tree's digest (:func:`digest_of` of the tree models/ was imported from)."""
    return digest_of()
