"""Residual models: what the nominal model misses, as a body-frame acceleration d(v_body).

Every residual model (the analytic drag law here, the GP in ``models.gp``) implements
:class:`ResidualModel`, so the MPC cannot tell them apart: it calls ``predict`` at node 0,
``predict_batch`` along the reference before flight (gp-ref) and ``casadi`` inside the dynamics
(gp-full). Input: body-frame velocity (FLU, m/s). Output: body-frame acceleration error (m/s^2),
which the dynamics add to v_dot as R(q) d (``models.dynamics``).

Every evaluator also takes the collective thrust T (N) the residual goes with (``thrust``:
a float at node 0, (n,) in a batch, a symbolic scalar in CasADi): rotor drag scales with rotor
speed, so a model may use it (the GP with ``output_scaling = "rotor_speed"``, models.gp). The
MPC always passes it (docs/mpc.md: where T comes from); None means "at hover rotor speed".
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from .params import VehicleParams


@runtime_checkable
class ResidualModel(Protocol):
    def predict(self, v_body: np.ndarray, thrust=None) -> np.ndarray: ...        # (3,) -> (3,)
    def predict_batch(self, v_body: np.ndarray, thrust=None) -> np.ndarray: ...  # (n,3), (n,) -> (n,3)
    def casadi(self, v_body, thrust=None, numbers=None): ...                      # symbolic (3,1)
    def casadi_numbers(self) -> np.ndarray: ...   # the numbers `casadi` reads from ``numbers``
    def variance_batch(self, v_body: np.ndarray) -> np.ndarray: ...              # (n,3)


def rotor_drag_rate(params: VehicleParams) -> float:
    """Linear rotor-drag coefficient near hover, 1/s: sum_i |w_i| c_d / m at hover rotor speed.

    RotorS applies F_i = -|w_i| c_d v_perp on every rotor; at hover all four spin at
    w_h = sqrt(T_hover / k_f), so the body sees a_b = -(4 w_h c_d / m) v_perp. About 0.204 1/s
    for the Hummingbird. Zero for a parameter set without a rotor-speed model.
    """
    if params.motor_constant is None or params.rotor_drag_coefficient == 0.0:
        return 0.0
    w_hover = float(params.speed_from_thrust(params.hover_thrust))
    return 4.0 * w_hover * params.rotor_drag_coefficient / params.mass


class AnalyticDragResidual:
    """The known drag law as a residual model: rotor drag near hover plus the set's body drag.

    a_b = -k_rotor [v_x, v_y, 0] - (c_lin * v + c_quad * v |v|) / m   (body frame, per axis)

    It is exact for the torrente set (linear + quadratic body drag) and the near-hover
    approximation for RotorS rotor drag, whose rotor speed actually varies with thrust (the
    thrust argument is accepted and not used: this is the law the nominal filter knows). The
    variance is zero: the law is taken as known.
    """

    def __init__(self, params: VehicleParams):
        self.params = params
        k = rotor_drag_rate(params)
        self.linear = np.array([k, k, 0.0]) + np.asarray(params.linear_drag, float) / params.mass
        self.quadratic = np.asarray(params.quadratic_drag, float) / params.mass

    def predict(self, v_body: np.ndarray, thrust=None) -> np.ndarray:
        v = np.asarray(v_body, dtype=float).reshape(3)
        return -self.linear * v - self.quadratic * v * np.abs(v)

    def predict_batch(self, v_body: np.ndarray, thrust=None) -> np.ndarray:
        v = np.asarray(v_body, dtype=float).reshape(-1, 3)
        return -self.linear * v - self.quadratic * v * np.abs(v)

    def casadi_numbers(self) -> np.ndarray:
        return np.concatenate([self.linear, self.quadratic]).astype(float)

    def casadi(self, v_body, thrust=None, numbers=None):
        th = ca.DM(self.casadi_numbers()) if numbers is None else numbers
        return -th[0:3] * v_body - th[3:6] * v_body * ca.fabs(v_body)

    def variance_batch(self, v_body: np.ndarray) -> np.ndarray:
        return np.zeros_like(np.asarray(v_body, dtype=float).reshape(-1, 3))

    def __repr__(self) -> str:
        return f"AnalyticDragResidual(linear={self.linear.round(4).tolist()}, quadratic={self.quadratic.round(4).tolist()})"
