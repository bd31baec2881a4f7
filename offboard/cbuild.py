"""A small C source compiled with gcc once, cached by a hash of source and flags, loaded with ctypes.

For hand-written C kernels without CasADi (offboard.estimator_c): importing this pulls in nothing
heavy. The library lands in offboard.ocp's cache folder (``$QUADGP_CACHE`` or ~/.cache/quadgp),
written to a temporary name first and renamed, so concurrent processes never load half a file.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path


class BuildError(RuntimeError):
    """No gcc, or gcc failed on the source."""


def cache_dir() -> Path:
    """The same folder as offboard.ocp.cache_dir (not imported from there: that module imports casadi)."""
    return Path(os.environ.get("QUADGP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "quadgp"))


def load_c(name: str, source: str, flags: tuple[str, ...]) -> ctypes.CDLL:
    """``source`` compiled to ``<cache>/<name>_<hash>.so`` (once) and loaded."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise BuildError(f"gcc not found: {name} needs it for its C routine")
    key = hashlib.sha256((source + "\0" + " ".join(flags)).encode()).hexdigest()[:16]
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    so = d / f"{name}_{key}.so"
    if not so.exists():
        with tempfile.TemporaryDirectory(dir=d) as tmp:
            c_file = Path(tmp) / f"{name}.c"
            c_file.write_text(source)
            tmp_so = Path(tmp) / so.name
            cmd = [gcc, *flags, "-fPIC", "-shared", str(c_file), "-o", str(tmp_so), "-lm"]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                raise BuildError(f"gcc failed ({' '.join(cmd)}): {res.stderr[-800:]}")
            os.replace(tmp_so, so)
    return ctypes.CDLL(str(so))
