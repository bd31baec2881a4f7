"""The whole flight as one reference: take-off leg, hold, the mission's reference, hold.

The MPC flies one reference from the moment the vehicle enters OFFBOARD on the ground: a straight
rest-to-rest climb to where the mission reference starts, a short hover, the mission reference
itself, and a hover at its end (after which the vehicle's own HOLD and LAND take over). Building it
as one reference means the gp-ref table covers all of it and the MPC's horizon never runs off the
end of a piece. ``FlightPlan.t0`` / ``duration`` locate the mission part: tracking errors are
evaluated there only.

Every leg goes through differential flatness, so the attitude, rates and rotor thrusts are
consistent with the MPC's model. (The mission itself becomes a reference in
``offboard.reference.mission.from_mission``.)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models import quaternion as quat
from models.lemniscate import smoothstep7
from models.params import VehicleParams

from .flatness import FlatTrajectory
from .trajectory import Reference, Segment, TrajectoryError, hover, reference_from_flat

PEAK_RATE = float(smoothstep7(np.array([0.5]))[2, 0])      # S'(1/2) = 35/16: peak speed / mean speed


@dataclass
class FlightPlan:
    reference: Reference        # the whole flight, t from 0
    t0: float                   # where the mission reference starts in it
    duration: float             # how long the mission reference lasts
    name: str


def yaw_of(q) -> float:
    return float(quat.to_euler(q)[2])


def transit(params: VehicleParams, p0, p1, yaw0: float = 0.0, yaw1: float | None = None,
            peak_speed: float = 1.5, min_duration: float = 2.0, dt: float = 0.01) -> Reference:
    """Rest-to-rest straight leg p0 -> p1, speed profile S'(t/T), yaw blended the same way."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    yaw1 = yaw0 if yaw1 is None else yaw1
    dyaw = math.atan2(math.sin(yaw1 - yaw0), math.cos(yaw1 - yaw0))
    dist = float(np.linalg.norm(p1 - p0))
    if not (peak_speed > 0 and math.isfinite(dist)):
        raise TrajectoryError(f"transit needs a finite distance and a positive speed (got {dist}, {peak_speed})")
    T = max(min_duration, PEAK_RATE * dist / peak_speed, abs(dyaw) / 0.5)
    T = math.ceil(T / dt - 1e-9) * dt
    t = np.arange(0.0, T + 0.5 * dt, dt)
    S = smoothstep7(t / T)
    s = np.stack([S[k + 1] / T**k for k in range(5)])                  # (5, n): d^k s / dt^k
    p = np.zeros((5, t.size, 3))
    p[0] = p0 + s[0][:, None] * (p1 - p0)
    for k in range(1, 5):
        p[k] = s[k][:, None] * (p1 - p0)
    yawd = np.stack([yaw0 + s[0] * dyaw, s[1] * dyaw, s[2] * dyaw])
    return reference_from_flat(params, FlatTrajectory(t, p, yawd), "transit", [Segment("run", 0.0, T, "transit")],
                               strict=True)


def concat(refs: list[Reference], name: str) -> tuple[Reference, list[float]]:
    """Join references end to start (each starts where the previous ends); returns the start times."""
    dt = refs[0].dt
    ts, xs, us, starts, segs = [], [], [], [], []
    t_off = 0.0
    for i, r in enumerate(refs):
        if abs(r.dt - dt) > 1e-9:
            raise TrajectoryError(f"cannot join references with grid steps {dt} and {r.dt}")
        if i and np.linalg.norm(r.x_ref[0, 0:3] - xs[-1][-1, 0:3]) > 1e-3:
            raise TrajectoryError(f"reference {r.name!r} does not start where {refs[i - 1].name!r} ends")
        k0 = 1 if i else 0                          # the joint sample appears once
        starts.append(t_off)
        ts.append(t_off + (r.t[k0:] - r.t[0]))
        xs.append(r.x_ref[k0:])
        us.append(r.u_ref[k0:])
        segs += [Segment(s.kind, s.t0 + t_off, s.t1 + t_off, s.label or r.name) for s in r.segments]
        t_off += r.duration
    t = np.round(np.concatenate(ts) / dt) * dt
    x = np.vstack(xs)
    for k in range(1, len(x)):                      # one quaternion hemisphere along the whole flight
        if np.dot(x[k, 3:7], x[k - 1, 3:7]) < 0:
            x[k, 3:7] = -x[k, 3:7]
    return Reference(t=t, x_ref=x, u_ref=np.vstack(us), name=name, segments=segs), starts


def flight_plan(params: VehicleParams, mission_ref: Reference, start_position, start_yaw: float,
                hold_before: float = 1.0, hold_after: float = 2.0, climb_speed: float = 1.5) -> FlightPlan:
    """Take-off leg from where the vehicle is, hover, mission reference, hover."""
    dt = mission_ref.dt
    p_start = mission_ref.x_ref[0, 0:3]
    yaw_start = yaw_of(mission_ref.x_ref[0, 3:7])
    p_end, yaw_end = mission_ref.x_ref[-1, 0:3], yaw_of(mission_ref.x_ref[-1, 3:7])
    legs = [transit(params, start_position, p_start, start_yaw, yaw_start, climb_speed, dt=dt),
            hover(params, p_start, hold_before, yaw_start, dt),
            mission_ref,
            hover(params, p_end, hold_after, yaw_end, dt)]
    ref, starts = concat(legs, f"flight: {mission_ref.name}")
    return FlightPlan(reference=ref, t0=starts[2], duration=mission_ref.duration, name=mission_ref.name)
