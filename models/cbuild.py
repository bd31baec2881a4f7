"""The one gcc build of the project's compiled pieces, cached by a hash of what was compiled.

Every compiled path (sitl.native_step's physics, offboard.estimator_c's filter, offboard.ocp's
CasADi-generated QP data, offboard.hpipm_direct's HPIPM shim, offboard.mpc_step's step) is built
here: the source is written to a temporary folder, compiled with the given flags, and the library
renamed into ``cache_dir()`` as ``<stem>_<hash>.so`` (hash of source, or of a text that determines it, flags, link arguments and
``key_extra``), so a changed source is a new file and concurrent processes never load a
half-written one. It lives in models/ because both wings use it and neither may import the other;
importing it pulls in nothing heavy.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Callable


class CompileError(RuntimeError):
    """gcc is missing or failed on the source (the message says which, with its stderr)."""


def cache_dir() -> Path:
    """``$QUADGP_CACHE``, or ~/.cache/quadgp."""
    return Path(os.environ.get("QUADGP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "quadgp"))


def gcc_shared(source: str | Callable[[], str], stem: str, flags: tuple[str, ...] = ("-O2",),
               link: tuple[str, ...] = ("-lm",), key_extra: str = "", cache: Path | None = None,
               key_source: str | None = None) -> tuple[Path, bool]:
    """``source`` compiled to a shared library under ``cache`` (default ``cache_dir()``):
    (path, compiled now). Raises CompileError without gcc or when gcc fails.

    ``key_source``: a text that determines the source completely (a CasADi function's
    serialisation), hashed instead of it; ``source`` may then be a callable, run only when the
    library is not in the cache (generating C just to hash it cost 0.6 s of each MPC build)."""
    d = cache_dir() if cache is None else Path(cache)
    text = key_source if key_source is not None else source
    if not isinstance(text, str):
        raise TypeError("gcc_shared: a callable source needs key_source")
    key = hashlib.sha256("\0".join((text, " ".join(flags), " ".join(link), key_extra)).encode()).hexdigest()[:16]
    so = d / f"{stem}_{key}.so"
    if so.exists():
        return so, False
    gcc = shutil.which("gcc")
    if gcc is None:
        raise CompileError(f"gcc not found: {stem} is compiled C")
    d.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        c_file = Path(tmp) / f"{stem}.c"
        c_file.write_text(source() if callable(source) else source)
        tmp_so = Path(tmp) / so.name
        cmd = [gcc, *flags, "-fPIC", "-shared", str(c_file), "-o", str(tmp_so), *link]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise CompileError(f"gcc failed ({' '.join(cmd)}): {res.stderr[-800:]}")
        os.replace(tmp_so, so)   # atomic: concurrent processes never load a half-written file
    return so, True


def load_c(stem: str, source: str, flags: tuple[str, ...]) -> ctypes.CDLL:
    """``source`` compiled (once) and loaded."""
    so, _ = gcc_shared(source, stem, flags)
    return ctypes.CDLL(str(so))
