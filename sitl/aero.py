"""Aerodynamic forces of the truth simulator: RotorS rotor drag, rolling moment, body drag.

Shared by both flight-dynamics backends (native and JSBSim), so the two engines differ only in
how they integrate the rigid body and the ground, never in the aerodynamics.

Per rotor i (RotorS gazebo_motor_model, after Martin & Salaun 2010), with v_hub,i the air-relative
velocity of the rotor hub in the body frame (v_body_air + w x r_i) and v_perp,i its part
perpendicular to the rotor axis (body z):
    F_i = -|w_i| c_d v_perp,i          applied at the hub, so it also gives a moment r_i x F_i
    M_i = -|w_i| c_r v_perp,i          rolling moment, a torque on the body
Body drag on top (data_driven_mpc style), per body axis j: -c_lin,j v_j - c_quad,j v_j |v_j|.

Plain Python floats for speed: the wrench is evaluated every physics step.
"""
from __future__ import annotations

from models.params import VehicleParams

Vec3 = tuple[float, float, float]


class AeroModel:
    """Air-relative drag wrench (body frame FLU, about the centre of mass)."""

    def __init__(self, params: VehicleParams):
        if params.rotor_drag_coefficient or params.rolling_moment_coefficient:
            if params.motor_constant is None:
                raise ValueError(
                    f"vehicle {params.name!r}: rotor drag needs a rotor-speed model; set "
                    "rotor.motor_constant and rotor.max_rotor_speed, or zero the rotor drag coefficients")
        self.c_d = params.rotor_drag_coefficient
        self.c_r = params.rolling_moment_coefficient
        self.lin = tuple(params.linear_drag)
        self.quad = tuple(params.quadratic_drag)
        self.rotors = tuple(tuple(float(c) for c in r) for r in params.rotor_positions)
        if len(self.rotors) != 4 or any(len(r) != 3 for r in self.rotors):
            raise ValueError(f"vehicle {params.name!r}: the drag model needs 4 rotor positions (x, y, z)")
        self.has_rotor_drag = bool(self.c_d or self.c_r)
        self.has_body_drag = any(self.lin) or any(self.quad)

    def wrench(self, v_body: Vec3, w_body: Vec3, rotor_speeds) -> tuple[Vec3, Vec3]:
        """(force, torque) in the body frame from the air-relative body velocity and body rates."""
        vx, vy, vz = v_body
        fx = fy = fz = 0.0
        mx = my = mz = 0.0
        if self.has_rotor_drag:
            wx, wy, wz = w_body
            c_d, c_r = self.c_d, self.c_r
            (r0x, r0y, r0z), (r1x, r1y, r1z), (r2x, r2y, r2z), (r3x, r3y, r3z) = self.rotors
            o0, o1, o2, o3 = rotor_speeds
            # per rotor (unrolled; the same operations in the same order as a loop over the rotors):
            # hub velocity v + w x r, then drop the component along the rotor axis (body z);
            # F = (gx, gy, 0) at the hub gives r x F, plus the rolling moment
            a = abs(o0)
            hx = vx + wy * r0z - wz * r0y
            hy = vy + wz * r0x - wx * r0z
            gx, gy = -a * c_d * hx, -a * c_d * hy
            fx += gx
            fy += gy
            mx += -r0z * gy - a * c_r * hx
            my += r0z * gx - a * c_r * hy
            mz += r0x * gy - r0y * gx
            a = abs(o1)
            hx = vx + wy * r1z - wz * r1y
            hy = vy + wz * r1x - wx * r1z
            gx, gy = -a * c_d * hx, -a * c_d * hy
            fx += gx
            fy += gy
            mx += -r1z * gy - a * c_r * hx
            my += r1z * gx - a * c_r * hy
            mz += r1x * gy - r1y * gx
            a = abs(o2)
            hx = vx + wy * r2z - wz * r2y
            hy = vy + wz * r2x - wx * r2z
            gx, gy = -a * c_d * hx, -a * c_d * hy
            fx += gx
            fy += gy
            mx += -r2z * gy - a * c_r * hx
            my += r2z * gx - a * c_r * hy
            mz += r2x * gy - r2y * gx
            a = abs(o3)
            hx = vx + wy * r3z - wz * r3y
            hy = vy + wz * r3x - wx * r3z
            gx, gy = -a * c_d * hx, -a * c_d * hy
            fx += gx
            fy += gy
            mx += -r3z * gy - a * c_r * hx
            my += r3z * gx - a * c_r * hy
            mz += r3x * gy - r3y * gx
        if self.has_body_drag:
            (lx, ly, lz), (qx, qy, qz) = self.lin, self.quad
            fx -= lx * vx + qx * vx * abs(vx)
            fy -= ly * vy + qy * vy * abs(vy)
            fz -= lz * vz + qz * vz * abs(vz)
        return (fx, fy, fz), (mx, my, mz)
