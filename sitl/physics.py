"""The native flight-dynamics backend: a 6-DoF rigid body with ground contact, on Python floats.

State (as everywhere in quadgp): x13 = [p, q, v_world, w_body], world ENU, body FLU, q (w,x,y,z)
body-to-world. Per step the backend receives the four rotor thrusts plus an extra body wrench
(the drag of sitl.aero) and holds them over the step (zero-order hold, as the motors and the
drag change little within 1 ms); the rigid body itself is integrated with classic RK4 and the
quaternion renormalised.

The rotation and quaternion-rate lines below (and their inlined copies in ``_deriv``) are the
scalar expansion of models.quaternion.rot_matrix / q_dot: numpy calls on 3-vectors cost microseconds each, and the
physics must run 20x faster than real time at 1 kHz. tests/test_physics.py checks them against
models.quaternion so the two cannot drift.

Ground: the plane z = 0 (world up) is a unilateral constraint on the body origin. While resting,
the vehicle stays put (no sinking, bouncing or sliding: static friction) until the net vertical
force is upward; at touchdown the downward velocity is removed (inelastic), and once the net force
presses the vehicle down it settles level (yaw kept) with zero velocity and rates. Each contact
made while moving into the ground is recorded in ``contact`` (speed, vertical speed and tilt just
before the impact, the worst since the simulator last took it), so a crash can be told from a
landing although both end at rest.
"""
from __future__ import annotations

import math

from models.params import VehicleParams

GROUND_Z = 0.0


def rotate_body_to_world(q, v):
    """R(q) v on floats (q unit)."""
    qw, qx, qy, qz = q
    x, y, z = v
    return (
        (1 - 2 * (qy * qy + qz * qz)) * x + 2 * (qx * qy - qw * qz) * y + 2 * (qx * qz + qw * qy) * z,
        2 * (qx * qy + qw * qz) * x + (1 - 2 * (qx * qx + qz * qz)) * y + 2 * (qy * qz - qw * qx) * z,
        2 * (qx * qz - qw * qy) * x + 2 * (qy * qz + qw * qx) * y + (1 - 2 * (qx * qx + qy * qy)) * z,
    )


def rotate_world_to_body(q, v):
    """R(q)^T v on floats (q unit)."""
    qw, qx, qy, qz = q
    x, y, z = v
    return (
        (1 - 2 * (qy * qy + qz * qz)) * x + 2 * (qx * qy + qw * qz) * y + 2 * (qx * qz - qw * qy) * z,
        2 * (qx * qy - qw * qz) * x + (1 - 2 * (qx * qx + qz * qz)) * y + 2 * (qy * qz + qw * qx) * z,
        2 * (qx * qz + qw * qy) * x + 2 * (qy * qz - qw * qx) * y + (1 - 2 * (qx * qx + qy * qy)) * z,
    )


def is_resting(x13) -> bool:
    """A state at or below the ground that is not moving up starts resting on it."""
    return x13[2] <= GROUND_Z and x13[9] <= 0.0


def contact_tilt(q) -> float:
    """Angle (rad) between the body z axis and world up, 0..pi."""
    qw, qx, qy, qz = q
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (qx * qx + qy * qy))))


def level_quaternion(q) -> tuple[float, float, float, float]:
    """The level attitude with the same heading (yaw) as q."""
    qw, qx, qy, qz = q
    yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


class NativeFDM:
    """Rigid body + ground, stepped at a fixed dt. ``state`` is the x13 as a list of floats."""

    name = "native"

    def __init__(self, params: VehicleParams, dt: float):
        if dt <= 0.0:
            raise ValueError(f"physics step dt must be positive, got {dt}")
        self.params = params
        self.dt = dt
        self._m = params.mass
        self.inv_mass = 1.0 / params.mass
        self._g = params.gravity
        self._J = tuple(params.inertia)
        A = params.allocation
        # torque rows of the allocation (tau = A[1:] @ T), as float tuples
        self.tau_rows = tuple(tuple(float(c) for c in A[r]) for r in (1, 2, 3))
        self.state: list[float] = []
        self.on_ground = True
        self.contact: tuple[float, float, float] | None = None   # (speed m/s, v_z m/s, tilt rad)
        self.reset(None)

    # -- state -----------------------------------------------------------------------------
    def reset(self, x13=None, thrusts=None) -> None:
        """x13 None: resting on the ground at the origin, level. A state at or below the ground
        with no upward velocity also starts resting (clamped to the ground). ``thrusts`` is for
        interface parity with JSBSimFDM (a one-step integrator needs no start-up history)."""
        if x13 is None:
            s = [0.0, 0.0, GROUND_Z, 1.0, 0.0, 0.0, 0.0] + [0.0] * 6
        else:
            s = [float(c) for c in x13]
            if len(s) != 13 or not all(math.isfinite(c) for c in s):
                raise ValueError("reset needs a finite 13-element state [p, q, v, w]")
            n = math.sqrt(s[3] ** 2 + s[4] ** 2 + s[5] ** 2 + s[6] ** 2)
            if n < 1e-9:
                raise ValueError("reset: the quaternion q = x[3:7] is zero")
            s[3:7] = [c / n for c in s[3:7]]
        self.state = s
        self.on_ground = is_resting(s)
        if self.on_ground:
            self._settle()

    def _record_contact(self, s) -> None:
        """The impact as it happens (before the ground takes the velocity away)."""
        speed = math.sqrt(s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
        tilt = contact_tilt(s[3:7])
        c = self.contact
        if c is None:
            self.contact = (speed, s[9], tilt)
        else:
            self.contact = (max(c[0], speed), min(c[1], s[9]), max(c[2], tilt))

    def _settle(self) -> None:
        s = self.state
        s[2] = GROUND_Z
        s[3:7] = level_quaternion(s[3:7])
        s[7:13] = [0.0] * 6

    def rates(self) -> tuple[float, float, float]:
        """Body rates FLU, rad/s."""
        s = self.state
        return (s[10], s[11], s[12])

    def air_velocity_body(self, wind_world=None) -> tuple[float, float, float]:
        """Velocity relative to the air, body frame (wind None: still air)."""
        s = self.state
        v = (s[7], s[8], s[9]) if wind_world is None else (
            s[7] - wind_world[0], s[8] - wind_world[1], s[9] - wind_world[2])
        return rotate_world_to_body((s[3], s[4], s[5], s[6]), v)

    # -- dynamics --------------------------------------------------------------------------
    def _body_wrench(self, thrusts, force_b, torque_b):
        (r1, r2, r3) = self.tau_rows
        t0, t1, t2, t3 = thrusts
        fx, fy, fz = force_b
        fz += t0 + t1 + t2 + t3
        tx = r1[0] * t0 + r1[1] * t1 + r1[2] * t2 + r1[3] * t3 + torque_b[0]
        ty = r2[0] * t0 + r2[1] * t1 + r2[2] * t2 + r2[3] * t3 + torque_b[1]
        tz = r3[0] * t0 + r3[1] * t1 + r3[2] * t2 + r3[3] * t3 + torque_b[2]
        return fx, fy, fz, tx, ty, tz

    def _deriv(self, qw, qx, qy, qz, wx, wy, wz, fx, fy, fz, tx, ty, tz):
        """(q_dot, v_dot, w_dot) of eq. (2) with a body wrench; p_dot = v is handled by step."""
        Jx, Jy, Jz = self._J
        im = self.inv_mass
        # rotate_body_to_world inlined (a call per RK4 stage is a fifth of the step's cost)
        return (
            0.5 * (-qx * wx - qy * wy - qz * wz),
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy - qx * wz + qz * wx),
            0.5 * (qw * wz + qx * wy - qy * wx),
            ((1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy - qw * qz) * fy + 2 * (qx * qz + qw * qy) * fz) * im,
            (2 * (qx * qy + qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy + 2 * (qy * qz - qw * qx) * fz) * im,
            (2 * (qx * qz - qw * qy) * fx + 2 * (qy * qz + qw * qx) * fy + (1 - 2 * (qx * qx + qy * qy)) * fz) * im
            - self._g,
            (tx - (Jz - Jy) * wy * wz) / Jx,
            (ty - (Jx - Jz) * wz * wx) / Jy,
            (tz - (Jy - Jx) * wx * wy) / Jz,
        )

    def _vertical_force(self, fx, fy, fz) -> float:
        """Net world-z force (N) on the vehicle at its current attitude."""
        qw, qx, qy, qz = self.state[3:7]
        up = 2 * (qx * qz - qw * qy) * fx + 2 * (qy * qz + qw * qx) * fy + (1 - 2 * (qx * qx + qy * qy)) * fz
        return up - self._m * self._g

    def step(self, thrusts, force_b=(0.0, 0.0, 0.0), torque_b=(0.0, 0.0, 0.0)) -> None:
        """Advance dt with rotor thrusts (N) and an extra body wrench held over the step."""
        fx, fy, fz, tx, ty, tz = self._body_wrench(thrusts, force_b, torque_b)
        if self.on_ground:
            if self._vertical_force(fx, fy, fz) <= 0.0:
                return  # resting: the ground carries the weight, friction the rest
            self.on_ground = False
        s = self.state
        h = self.dt
        hh = 0.5 * h
        d = self._deriv
        # classic RK4 on y = (q, v, w); the position integrates the stage velocities. Unrolled on
        # locals (the same operations in the same order as a loop over the ten components: no
        # lists built per stage, which was a third of the step's cost)
        q0, q1, q2, q3, v0, v1, v2, w0, w1, w2 = s[3:13]
        a0, a1, a2, a3, a4, a5, a6, a7, a8, a9 = d(q0, q1, q2, q3, w0, w1, w2, fx, fy, fz, tx, ty, tz)
        bq0, bq1, bq2, bq3 = q0 + hh * a0, q1 + hh * a1, q2 + hh * a2, q3 + hh * a3
        bv0, bv1, bv2 = v0 + hh * a4, v1 + hh * a5, v2 + hh * a6
        bw0, bw1, bw2 = w0 + hh * a7, w1 + hh * a8, w2 + hh * a9
        b0, b1, b2, b3, b4, b5, b6, b7, b8, b9 = d(bq0, bq1, bq2, bq3, bw0, bw1, bw2, fx, fy, fz, tx, ty, tz)
        cq0, cq1, cq2, cq3 = q0 + hh * b0, q1 + hh * b1, q2 + hh * b2, q3 + hh * b3
        cv0, cv1, cv2 = v0 + hh * b4, v1 + hh * b5, v2 + hh * b6
        cw0, cw1, cw2 = w0 + hh * b7, w1 + hh * b8, w2 + hh * b9
        c0, c1, c2, c3, c4, c5, c6, c7, c8, c9 = d(cq0, cq1, cq2, cq3, cw0, cw1, cw2, fx, fy, fz, tx, ty, tz)
        dq0, dq1, dq2, dq3 = q0 + h * c0, q1 + h * c1, q2 + h * c2, q3 + h * c3
        dv0, dv1, dv2 = v0 + h * c4, v1 + h * c5, v2 + h * c6
        dw0, dw1, dw2 = w0 + h * c7, w1 + h * c8, w2 + h * c9
        e0, e1, e2, e3, e4, e5, e6, e7, e8, e9 = d(dq0, dq1, dq2, dq3, dw0, dw1, dw2, fx, fy, fz, tx, ty, tz)
        h6 = h / 6.0
        s = [
            s[0] + h6 * (v0 + 2.0 * (bv0 + cv0) + dv0),
            s[1] + h6 * (v1 + 2.0 * (bv1 + cv1) + dv1),
            s[2] + h6 * (v2 + 2.0 * (bv2 + cv2) + dv2),
            q0 + h6 * (a0 + 2.0 * (b0 + c0) + e0),
            q1 + h6 * (a1 + 2.0 * (b1 + c1) + e1),
            q2 + h6 * (a2 + 2.0 * (b2 + c2) + e2),
            q3 + h6 * (a3 + 2.0 * (b3 + c3) + e3),
            v0 + h6 * (a4 + 2.0 * (b4 + c4) + e4),
            v1 + h6 * (a5 + 2.0 * (b5 + c5) + e5),
            v2 + h6 * (a6 + 2.0 * (b6 + c6) + e6),
            w0 + h6 * (a7 + 2.0 * (b7 + c7) + e7),
            w1 + h6 * (a8 + 2.0 * (b8 + c8) + e8),
            w2 + h6 * (a9 + 2.0 * (b9 + c9) + e9),
        ]
        n = math.sqrt(s[3] * s[3] + s[4] * s[4] + s[5] * s[5] + s[6] * s[6])
        s[3] /= n
        s[4] /= n
        s[5] /= n
        s[6] /= n
        self.state = s
        if s[2] < GROUND_Z:
            self._touch_down(fx, fy, fz)

    def _touch_down(self, fx, fy, fz) -> None:
        s = self.state
        s[2] = GROUND_Z
        if s[9] < 0.0:
            self._record_contact(s)
            s[9] = 0.0  # inelastic: no bounce
        if self._vertical_force(fx, fy, fz) <= 0.0:
            self.on_ground = True
            self._settle()
