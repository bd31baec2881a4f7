"""What the tools' reports share: the machine a measurement ran on, and JSON for numpy values."""
from __future__ import annotations

import os
import platform
from typing import Any

import numpy as np


def machine() -> dict:
    """The machine of a timing measurement (wall-clock numbers depend on it and on its load)."""
    return {"python": platform.python_version(), "machine": platform.machine(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def json_default(o: Any) -> Any:
    """``json.dumps(..., default=json_default)``: numpy scalars and arrays as plain JSON."""
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
