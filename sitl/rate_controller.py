"""The vehicle's inner loop: body-rate controller and mixer (what PX4 or the RPG low-level
controller provides underneath an MPC that commands collective thrust and body rates).

Control law (RPG rpg_rotors_interface style, without its rotor-speed torque feedback):
    tau = J K (w_des - w) + w x J w
with K a diagonal gain (1/s, from the settings TOML), so the closed rate loop is a first-order
lag of time constant 1/K per axis on top of the motor lag.

Mixer: [T, tau_x, tau_y, tau_z] -> rotor thrusts by the inverse allocation matrix of the
parameter set, with saturation priorities: the collective thrust is kept (clipped to what four
rotors can give), then the roll/pitch torque (scaled down as a vector, keeping its direction),
and the yaw torque gets what is left (scaled down first). Each reduction is the largest scale in
[0, 1] that keeps every rotor within [0, T_max]: a closed form, no iteration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models.params import VehicleParams


@dataclass(frozen=True)
class RateGains:
    """Diagonal rate-loop gains K (1/s) on body x, y, z."""
    kx: float
    ky: float
    kz: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(k) and k > 0 for k in (self.kx, self.ky, self.kz)):
            raise ValueError(f"rate gains must be positive and finite, got {self}")

    @classmethod
    def from_dict(cls, d: dict) -> "RateGains":
        try:
            kx, ky, kz = (float(k) for k in d["gains"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"[rate_controller] needs gains = [kx, ky, kz] (1/s): {exc}") from exc
        return cls(kx, ky, kz)


def _max_scale(base, delta, hi: float) -> float:
    """Largest s in [0, 1] with 0 <= base_i + s delta_i <= hi for all i (base assumed feasible)."""
    s = 1.0
    for b, d in zip(base, delta):
        if d > 0.0:
            lim = (hi - b) / d
        elif d < 0.0:
            lim = -b / d
        else:
            continue
        if lim < s:
            s = lim
    return max(s, 0.0)


class Mixer:
    """Collective thrust + body torques -> rotor thrusts within [0, T_max], with priorities."""

    def __init__(self, params: VehicleParams):
        inv = np.linalg.inv(params.allocation)
        self.columns = [tuple(float(c) for c in inv[:, j]) for j in range(4)]  # per input channel
        self.t_max = params.max_thrust

    def mix(self, thrust: float, tau_x: float, tau_y: float, tau_z: float) -> list[float]:
        hi = self.t_max
        c_t, c_x, c_y, c_z = self.columns
        thrust = min(max(thrust, 0.0), 4.0 * hi)
        base = [c * thrust for c in c_t]
        rp = [a * tau_x + b * tau_y for a, b in zip(c_x, c_y)]
        s_rp = _max_scale(base, rp, hi)
        base = [b + s_rp * d for b, d in zip(base, rp)]
        yaw = [c * tau_z for c in c_z]
        s_yaw = _max_scale(base, yaw, hi)
        out = [b + s_yaw * d for b, d in zip(base, yaw)]
        # round-off can leave -1e-17: keep the contract 0 <= T_i <= T_max exactly
        return [0.0 if u < 0.0 else hi if u > hi else u for u in out]


class RateController:
    """Body-rate controller with mixer; call ``update`` at its own rate (>= 200 Hz)."""

    def __init__(self, params: VehicleParams, gains: RateGains):
        self.params = params
        self.gains = gains
        self.mixer = Mixer(params)
        self.inertia = tuple(params.inertia)

    def update(self, thrust: float, w_des, w) -> list[float]:
        """Rotor thrust commands (N) for collective thrust (N) and desired body rates (rad/s)."""
        Jx, Jy, Jz = self.inertia
        g = self.gains
        wx, wy, wz = w
        # w x J w (gyroscopic term, cancelled so the axes decouple)
        gx = wy * Jz * wz - wz * Jy * wy
        gy = wz * Jx * wx - wx * Jz * wz
        gz = wx * Jy * wy - wy * Jx * wx
        tx = Jx * g.kx * (w_des[0] - wx) + gx
        ty = Jy * g.ky * (w_des[1] - wy) + gy
        tz = Jz * g.kz * (w_des[2] - wz) + gz
        return self.mixer.mix(thrust, tx, ty, tz)
