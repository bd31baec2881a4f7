"""The SITL's ground-truth log (``--truth-log FILE.npz``): true state, applied commands and events by
simulated time, for evaluation. Schema: docs/logs.md ("SITL truth log") and docs/interfaces.md.

Rows are appended at a fixed simulated rate (every N-th sensor tick) and written once, at
shutdown, with numpy's savez (uncompressed: the write is part of shutdown, keep it quick).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 1


class TruthLog:
    def __init__(self, path: str | Path, every_ticks: int = 1):
        self.path = Path(path)
        if self.path.suffix != ".npz":
            raise ValueError(f"--truth-log {path}: the file name must end in .npz")
        if not self.path.parent.exists():
            raise ValueError(f"--truth-log {path}: directory {self.path.parent} does not exist")
        self.every = max(1, int(every_ticks))
        self._n = 0
        self.t: list[float] = []
        self.x: list[np.ndarray] = []
        self.rotor_speed: list[np.ndarray] = []
        self.cmd_thrust: list[float] = []
        self.cmd_rates: list[tuple[float, float, float]] = []
        self.mode: list[int] = []
        self.armed: list[bool] = []
        self.events: list[dict] = []

    def tick(self, t: float, truth, thrust: float, rates, mode: int, armed: bool) -> None:
        """Called every sensor tick; keeps every `every`-th."""
        n = self._n
        self._n += 1
        if n % self.every:
            return
        self.t.append(t)
        self.x.append(truth.x)
        self.rotor_speed.append(truth.rotor_speed)
        self.cmd_thrust.append(float(thrust))
        self.cmd_rates.append(tuple(rates))
        self.mode.append(int(mode))
        self.armed.append(bool(armed))

    def event(self, t: float, text: str) -> None:
        self.events.append({"t": round(float(t), 6), "text": text})

    def save(self, meta: dict | None = None) -> Path:
        n = len(self.t)
        tmp = self.path.with_name(self.path.name + ".tmp.npz")
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                t=np.asarray(self.t, dtype=float),
                x=np.asarray(self.x, dtype=float).reshape(n, 13),
                rotor_speed=np.asarray(self.rotor_speed, dtype=float).reshape(n, 4),
                cmd_thrust=np.asarray(self.cmd_thrust, dtype=float),
                cmd_rates=np.asarray(self.cmd_rates, dtype=float).reshape(n, 3),
                mode=np.asarray(self.mode, dtype=np.uint32),
                armed=np.asarray(self.armed, dtype=bool),
                events=np.array(json.dumps(self.events)),
                meta=np.array(json.dumps({"schema": SCHEMA_VERSION, **(meta or {})}, sort_keys=True)),
            )
        os.replace(tmp, self.path)
        return self.path


def load_truth_log(path: str | Path) -> dict:
    """The log as a dict of arrays, with `events` and `meta` decoded from JSON."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["events"] = json.loads(str(out["events"]))
    out["meta"] = json.loads(str(out["meta"])) if "meta" in out else {}
    return out
