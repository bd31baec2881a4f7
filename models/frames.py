"""Conversions between quadgp's internal frames and the MAVLink wire.

Inside quadgp: world ENU (z up), body FLU (x forward, z up), quaternion body-to-world (w, x, y, z).
On the wire (PX4): world NED, body FRD, quaternion FRD-to-NED, thrust normalised 0..1.
Only the two link modules (sitl/link.py, offboard/link.py) and the mission-frame boundary
(models.mission: item positions and headings, both directions) call these: the rest of the code
never sees NED.
"""
from __future__ import annotations

import math

import numpy as np

from . import quaternion as quat

_S = math.sqrt(0.5)
_Q_ENU_TO_NED = np.array([0.0, _S, _S, 0.0])   # rotation taking ENU axes onto NED axes
_Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])  # pi about x


def enu_to_ned(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


ned_to_enu = enu_to_ned  # the swap is its own inverse


def flu_to_frd(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return np.array([v[0], -v[1], -v[2]])


frd_to_flu = flu_to_frd


def q_enu_flu_to_ned_frd(q) -> np.ndarray:
    """Attitude FLU->ENU to attitude FRD->NED."""
    out = quat.q_mul(quat.q_mul(_Q_ENU_TO_NED, q), _Q_FLU_TO_FRD)
    return out if out[0] >= 0 else -out


def q_ned_frd_to_enu_flu(q) -> np.ndarray:
    out = quat.q_mul(quat.q_mul(quat.q_conj(_Q_ENU_TO_NED), q), quat.q_conj(_Q_FLU_TO_FRD))
    return out if out[0] >= 0 else -out


def heading_deg_to_yaw(heading_deg: float) -> float:
    """A heading (deg, clockwise from north, as mission items and PX4 give it) as internal yaw
    (rad, anticlockwise from east)."""
    return math.pi / 2 - math.radians(heading_deg)


def yaw_to_heading_deg(yaw: float) -> float:
    """Internal yaw (rad, anticlockwise from east) as a heading in [0, 360) deg from north."""
    return math.degrees(math.pi / 2 - yaw) % 360.0


def thrust_to_normalized(thrust_n: float, max_collective_thrust: float) -> float:
    """Collective thrust in N to PX4's normalised 0..1 (linear in thrust)."""
    return float(thrust_n) / float(max_collective_thrust)


def normalized_to_thrust(thrust_norm: float, max_collective_thrust: float) -> float:
    return float(thrust_norm) * float(max_collective_thrust)


# Geodesy for GLOBAL_POSITION_INT and global mission frames: a local tangent plane around home,
# accurate to millimetres over the few hundred metres a mission spans.
EARTH_RADIUS = 6378137.0


def enu_to_geodetic(p_enu, home_lat: float, home_lon: float, home_alt: float) -> tuple[float, float, float]:
    e, n, u = p_enu
    lat = home_lat + math.degrees(n / EARTH_RADIUS)
    lon = home_lon + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(home_lat))))
    return lat, lon, home_alt + u


def geodetic_to_enu(lat: float, lon: float, alt: float, home_lat: float, home_lon: float, home_alt: float) -> np.ndarray:
    n = math.radians(lat - home_lat) * EARTH_RADIUS
    e = math.radians(lon - home_lon) * EARTH_RADIUS * math.cos(math.radians(home_lat))
    return np.array([e, n, alt - home_alt])
