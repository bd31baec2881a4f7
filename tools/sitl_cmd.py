"""`quadgp sitl`: the same vehicle process as `python -m sitl` (sitl/app.py)."""
from __future__ import annotations

from sitl.app import DESCRIPTION, configure, run

__all__ = ["DESCRIPTION", "configure", "run"]
