"""The flight log of the offboard process: plain arrays in one .npz, by simulated time.

Schema in docs/logs.md (section "Flight log"). Written once at the end of a flight (also after
Ctrl-C or a failure, with whatever was recorded); recording during flight only appends to Python
lists, so the control step stays lean. No pickles: object arrays are never written, events and
metadata are JSON strings.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 2

# phase codes of the control steps (array `phase`)
PHASES = {"ground": 0, "takeoff": 1, "track": 2, "hold": 3, "land": 4, "fallback_hold": 5}
# measurement outcomes (array `meas_outcome`), from offboard.estimator.Outcome
OUTCOMES = {"initialised": 0, "accepted": 1, "stale": 2, "nonfinite": 3, "outlier": 4, "restarted": 5, "dropped": 6}

REQUIRED = ("t", "phase", "x_ref", "x_est", "cmd_thrust", "cmd_rates", "cmd_ok", "fallback", "d",
            "solve_time", "step_time", "meas_t", "meas", "meas_outcome", "events", "meta")


class FlightLogError(ValueError):
    """A flight log file is missing, unreadable or not of this schema."""


@dataclass
class FlightLog:
    """Accumulates one flight; ``save(path)`` writes the npz."""

    meta: dict = field(default_factory=dict)
    horizon: int = 0                       # N: corrections per step (d has shape (n, N, 3))

    def __post_init__(self) -> None:
        self._steps: dict[str, list] = {k: [] for k in ("t", "phase", "x_ref", "x_est", "cmd_thrust", "cmd_rates",
                                                         "cmd_ok", "fallback", "d", "solve_time", "step_time",
                                                         "t_ref", "on_ground", "seq")}
        self._meas_t: list[float] = []
        self._meas: list[np.ndarray] = []
        self._meas_outcome: list[int] = []
        self._meas_seq: list[int] = []
        self._input: dict[str, list] = {k: [] for k in ("t", "thrust", "rates", "known", "on_ground", "seq")}
        self._seq = 0                      # one counter over steps, measurements and inputs: their order
        self.reference: dict[str, np.ndarray] = {}
        self.events: list[dict] = []

    # -- recording (cheap: list appends) -------------------------------------------------------
    def _next(self) -> int:
        self._seq += 1
        return self._seq

    def step(self, t: float, phase: str, x_ref, x_est, thrust: float, rates, ok: bool, fallback: int,
             d, solve_time: float, step_time: float, t_ref: float = math.nan, on_ground: bool = False) -> None:
        s = self._steps
        s["seq"].append(self._next())
        s["t_ref"].append(t_ref)
        s["on_ground"].append(bool(on_ground))
        s["t"].append(t)
        s["phase"].append(PHASES[phase])
        # None: the flight plan's reference at t_ref, filled in when the arrays are made (one
        # vectorised Reference.states_at for the whole flight instead of one call per step)
        s["x_ref"].append(None if x_ref is None else np.asarray(x_ref, dtype=float))
        s["x_est"].append(np.asarray(x_est, dtype=float))
        s["cmd_thrust"].append(thrust)
        s["cmd_rates"].append(np.asarray(rates, dtype=float))
        s["cmd_ok"].append(bool(ok))
        s["fallback"].append(int(fallback))
        s["d"].append(self._corrections(d))
        s["solve_time"].append(solve_time)
        s["step_time"].append(step_time)

    def _corrections(self, d) -> np.ndarray:
        out = np.full((self.horizon, 3), np.nan)
        if d is not None and self.horizon:
            a = np.asarray(d, dtype=float).reshape(-1, 3)[: self.horizon]
            out[: len(a)] = a
        return out

    def measurement(self, t: float, x13, outcome: str) -> None:
        self._meas_seq.append(self._next())
        self._meas_t.append(t)
        self._meas.append(np.asarray(x13, dtype=float))
        self._meas_outcome.append(OUTCOMES[outcome])

    def odometry(self, t: float, odo, outcome: str) -> None:
        """``measurement`` of an offboard.estimator.Odometry (p, q, v, w: x13's order), joined into
        its row when the arrays are made: two a lockstep period are logged before the control step,
        where a concatenation costs a few microseconds of the period (its arrays are not changed
        after decoding: the estimator copies them)."""
        self._meas_seq.append(self._next())
        self._meas_t.append(t)
        self._meas.append((odo.p, odo.q, odo.v, odo.w))
        self._meas_outcome.append(OUTCOMES[outcome])

    def estimator_input(self, t: float, thrust: float, rates, known: bool, on_ground: bool) -> None:
        """An input given to the estimator outside a control step (the vehicle's own command)."""
        s = self._input
        s["seq"].append(self._next())
        s["t"].append(t)
        s["thrust"].append(float(thrust))
        s["rates"].append(np.asarray(rates, dtype=float))
        s["known"].append(bool(known))
        s["on_ground"].append(bool(on_ground))

    def set_reference(self, t, x_ref, u_ref) -> None:
        """The flight plan's reference as the MPC was prepared with it (rebuilds it exactly)."""
        self.reference = {"ref_t": np.asarray(t, dtype=float), "ref_x": np.asarray(x_ref, dtype=float),
                          "ref_u": np.asarray(u_ref, dtype=float)}

    def event(self, t: float | None, text: str) -> None:
        self.events.append({"t": None if t is None or not math.isfinite(t) else float(t), "text": str(text)})

    @property
    def n_steps(self) -> int:
        return len(self._steps["t"])

    # -- writing ---------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        s, n = self._steps, self.n_steps
        out = {
            "t": np.asarray(s["t"], dtype=float),
            "phase": np.asarray(s["phase"], dtype=np.int8),
            "x_ref": np.asarray(self._x_ref_rows(), dtype=float).reshape(n, 13),
            "x_est": np.asarray(s["x_est"], dtype=float).reshape(n, 13),
            "cmd_thrust": np.asarray(s["cmd_thrust"], dtype=float),
            "cmd_rates": np.asarray(s["cmd_rates"], dtype=float).reshape(n, 3),
            "cmd_ok": np.asarray(s["cmd_ok"], dtype=bool),
            "fallback": np.asarray(s["fallback"], dtype=np.int32),
            "d": np.asarray(s["d"], dtype=float).reshape(n, self.horizon, 3),
            "solve_time": np.asarray(s["solve_time"], dtype=float),
            "step_time": np.asarray(s["step_time"], dtype=float),
            "t_ref": np.asarray(s["t_ref"], dtype=float),
            "on_ground": np.asarray(s["on_ground"], dtype=bool),
            "seq": np.asarray(s["seq"], dtype=np.int64),
            "meas_seq": np.asarray(self._meas_seq, dtype=np.int64),
            "input_t": np.asarray(self._input["t"], dtype=float),
            "input_thrust": np.asarray(self._input["thrust"], dtype=float),
            "input_rates": np.asarray(self._input["rates"], dtype=float).reshape(-1, 3),
            "input_known": np.asarray(self._input["known"], dtype=bool),
            "input_on_ground": np.asarray(self._input["on_ground"], dtype=bool),
            "input_seq": np.asarray(self._input["seq"], dtype=np.int64),
            **self.reference,
            "meas_t": np.asarray(self._meas_t, dtype=float),
            "meas": np.asarray([np.concatenate(m) if isinstance(m, tuple) else m for m in self._meas],
                               dtype=float).reshape(len(self._meas_t), 13),
            "meas_outcome": np.asarray(self._meas_outcome, dtype=np.int8),
            "events": np.asarray(json.dumps(self.events)),
            "meta": np.asarray(json.dumps({"schema": SCHEMA_VERSION, "phases": PHASES, "outcomes": OUTCOMES,
                                           **self.meta}, default=str)),
        }
        return out

    def _x_ref_rows(self) -> list:
        """The steps' x_ref, those logged as None the reference (``set_reference``) at their t_ref:
        ``Reference.states_at`` on all of them at once, the same bits as one call per step."""
        rows = self._steps["x_ref"]
        missing = [i for i, r in enumerate(rows) if r is None]
        if not missing:
            return rows
        if not self.reference:
            raise ValueError("flight log: steps without x_ref need the reference (set_reference)")
        from offboard.reference.trajectory import Reference
        ref = Reference(t=self.reference["ref_t"], x_ref=self.reference["ref_x"], u_ref=self.reference["ref_u"])
        filled = ref.states_at(np.asarray(self._steps["t_ref"], dtype=float)[missing])
        out = list(rows)
        for i, row in zip(missing, filled):
            out[i] = row
        return out

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **self.arrays())
        return path


def load_flight_log(path: str | Path) -> dict:
    """Arrays of a flight log; ``events`` and ``meta`` decoded from JSON. Clear errors on bad files."""
    path = Path(path)
    if not path.is_file():
        raise FlightLogError(f"no flight log at {path}: pass the --log file written by `quadgp offboard` or `quadgp fly`")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise FlightLogError(f"{path}: not a readable .npz flight log ({exc})") from exc
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise FlightLogError(f"{path}: not a quadgp flight log, missing arrays {missing}")
    try:
        data["events"] = json.loads(str(data["events"]))
        data["meta"] = json.loads(str(data["meta"]))
    except json.JSONDecodeError as exc:
        raise FlightLogError(f"{path}: events/meta are not JSON ({exc})") from exc
    return data
