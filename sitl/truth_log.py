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

SCHEMA_VERSION = 2     # 2: the `summary` scalar (crash flag and impact)


BLOCK_ROWS = 4096   # rows per preallocated block: hours of logging stay compact (~190 B a row)
COLUMNS = 13 + 4 + 1 + 3 + 1 + 1 + 1   # t, x, rotor_speed, cmd_thrust, cmd_rates, mode, armed


class TruthLog:
    def __init__(self, path: str | Path, every_ticks: int = 1):
        self.path = Path(path)
        if self.path.suffix != ".npz":
            raise ValueError(f"--truth-log {path}: the file name must end in .npz")
        if not self.path.parent.exists():
            raise ValueError(f"--truth-log {path}: directory {self.path.parent} does not exist")
        self.every = max(1, int(every_ticks))
        self._n = 0
        self._blocks: list[np.ndarray] = []
        self._rows = 0                    # rows kept
        self.events: list[dict] = []
        self.crash = None                 # the simulator's first crash (sitl.simulator.Impact)

    def __len__(self) -> int:
        return self._rows

    def tick(self, t: float, truth, thrust: float, rates, mode: int, armed: bool) -> None:
        """Called every sensor tick; keeps every `every`-th."""
        n = self._n
        self._n += 1
        if self.crash is None and getattr(truth, "crash", None) is not None:
            self.crash = truth.crash
        if n % self.every:
            return
        i = self._rows % BLOCK_ROWS
        if i == 0:
            self._blocks.append(np.empty((BLOCK_ROWS, COLUMNS)))
        row = self._blocks[-1][i]
        row[0] = t
        row[1:14] = truth.x
        row[14:18] = truth.rotor_speed
        row[18] = thrust
        row[19:22] = rates
        row[22] = mode          # custom_mode < 2**32: exact in a float64
        row[23] = 1.0 if armed else 0.0
        self._rows += 1

    def event(self, t: float, text: str) -> None:
        self.events.append({"t": round(float(t), 6), "text": text})

    def columns(self) -> dict[str, np.ndarray]:
        a = np.concatenate(self._blocks)[: self._rows] if self._blocks else np.empty((0, COLUMNS))
        return {"t": a[:, 0].copy(), "x": a[:, 1:14].copy(), "rotor_speed": a[:, 14:18].copy(),
                "cmd_thrust": a[:, 18].copy(), "cmd_rates": a[:, 19:22].copy(),
                "mode": a[:, 22].astype(np.uint32), "armed": a[:, 23] > 0.5}

    def summary(self, cols: dict | None = None) -> dict:
        """How the flight ended, from the truth: ``crash`` (a ground contact above the simulator's
        speed or tilt threshold), its ``impact``, and the largest tilt of the log."""
        x = (cols or self.columns())["x"]
        cos_tilt = np.clip(1.0 - 2.0 * (x[:, 4] ** 2 + x[:, 5] ** 2), -1.0, 1.0)
        return {"crash": self.crash is not None,
                "impact": self.crash.as_dict() if self.crash is not None else None,
                "max_tilt_deg": round(float(np.degrees(np.arccos(cos_tilt.min()))), 3) if len(x) else 0.0}

    def save(self, meta: dict | None = None) -> Path:
        tmp = self.path.with_name(self.path.name + ".tmp.npz")
        cols = self.columns()
        with open(tmp, "wb") as fh:
            np.savez(fh, **cols, events=np.array(json.dumps(self.events)),
                     summary=np.array(json.dumps(self.summary(cols), sort_keys=True)),
                     meta=np.array(json.dumps({"schema": SCHEMA_VERSION, **(meta or {})}, sort_keys=True)))
        os.replace(tmp, self.path)
        return self.path


def load_truth_log(path: str | Path) -> dict:
    """The log as a dict of arrays, with `events` and `meta` decoded from JSON."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["events"] = json.loads(str(out["events"]))
    out["meta"] = json.loads(str(out["meta"])) if "meta" in out else {}
    out["summary"] = json.loads(str(out["summary"])) if "summary" in out else {}
    return out
