"""From flight logs to GP training samples (used by `quadgp collect`).

The offboard flight log (docs/logs.md) has, per control step, the time, the estimate the MPC was
given (`x_est`) and the command sent (`cmd_thrust`, `cmd_rates`); the SITL's truth log has the
true state. Eq. (8) needs the rotor thrusts u_k the nominal model is propagated with:

- if the flight log carries `cmd_rotor_thrusts` (n,4) (the MPC's node-0 rotor thrusts), those;
- otherwise the commanded collective thrust split equally over the rotors (zero torque). The
  velocity prediction depends on the torque only through the attitude change it causes within
  one step, ~ 1/2 dw dt^2: at 20 rad/s^2 and dt = 20 ms that tilts the thrust by 4 mrad, about
  0.02 m/s^2 of label, against a drag signal of ~1 m/s^2 and more at speed. The rotor torques
  the MPC plans are not what the vehicle's rate controller applies anyway.

Steps are used only when tracking (phase "track"), with a successful fresh solve (`cmd_ok`,
`fallback == 0`), both at k and k+1.
"""
from __future__ import annotations

import numpy as np

from models.dataset import Dataset, samples_from_log
from models.dynamics import NominalModel

TRACK_PHASE = "track"


def rotor_thrusts(nominal: NominalModel, flog: dict) -> np.ndarray:
    if "cmd_rotor_thrusts" in flog:
        return np.asarray(flog["cmd_rotor_thrusts"], float)
    T = np.asarray(flog["cmd_thrust"], float)
    return np.repeat(T[:, None] / 4.0, 4, axis=1)


def valid_steps(flog: dict) -> np.ndarray:
    phases = flog.get("meta", {}).get("phases", {"track": 2})
    track = int(phases.get(TRACK_PHASE, 2))
    return (np.asarray(flog["phase"]) == track) & np.asarray(flog["cmd_ok"], bool) & (np.asarray(flog["fallback"]) == 0)


def truth_at(truth: dict, t: np.ndarray) -> np.ndarray:
    """The truth state at each control instant t (nearest truth sample; must be within 1 ms)."""
    tt, xt = np.asarray(truth["t"], float), np.asarray(truth["x"], float)
    if tt.ndim != 1 or xt.shape != (len(tt), 13) or len(tt) < 2:
        raise ValueError(f"truth log: t {tt.shape} and x {xt.shape} (n,13) expected")
    i = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
    i = np.where(np.abs(tt[i - 1] - t) <= np.abs(tt[i] - t), i - 1, i)
    gap = np.abs(tt[i] - t)
    if np.max(gap) > 1e-3:
        raise ValueError(f"the truth log does not cover the flight: a control step is {np.max(gap) * 1e3:.1f} ms "
                         f"from the nearest truth sample (different runs?)")
    return xt[i]


def dataset_from_logs(nominal: NominalModel, flog: dict, truth: dict | None = None, flight: int = 0,
                      progress: bool = False) -> Dataset:
    t = np.asarray(flog["t"], float)
    x_true = None if truth is None else truth_at(truth, t)
    return samples_from_log(nominal, t, np.asarray(flog["x_est"], float), rotor_thrusts(nominal, flog),
                            x_true=x_true, valid=valid_steps(flog), flight=flight, progress=progress)
