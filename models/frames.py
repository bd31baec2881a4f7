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


# Geodesy, as PX4 does it (lib/geo MapProjection): an azimuthal equidistant projection about the
# local origin (home) on a sphere of radius 6 371 000 m. Everything that turns lat/lon into local
# metres or back goes through these two functions: the vehicle's GLOBAL_POSITION_INT (from its
# ENU state), its mission execution, DO_REPOSITION targets and the companion's mission reference.
# So LOCAL_POSITION_NED and GLOBAL_POSITION_INT agree the way they do on a PX4, and a companion
# projecting a real PX4's lat/lon builds the same local frame as the vehicle's. PX4 rounds x, y to
# float32; quadgp keeps doubles (sub-millimetre at any mission distance).
EARTH_RADIUS = 6371000.0   # m, PX4's CONSTANTS_RADIUS_OF_EARTH


def geodetic_to_enu(lat: float, lon: float, alt: float, home_lat: float, home_lon: float, home_alt: float) -> np.ndarray:
    """(lat, lon deg, alt m AMSL) as ENU metres about home: PX4's MapProjection::project."""
    lat_r, lon_r = math.radians(lat), math.radians(lon)
    ref_lat, ref_lon = math.radians(home_lat), math.radians(home_lon)
    sin_lat, cos_lat = math.sin(lat_r), math.cos(lat_r)
    sin_ref, cos_ref = math.sin(ref_lat), math.cos(ref_lat)
    cos_dlon = math.cos(lon_r - ref_lon)
    c = math.acos(max(-1.0, min(1.0, sin_ref * sin_lat + cos_ref * cos_lat * cos_dlon)))
    k = c / math.sin(c) if c > 0.0 else 1.0
    north = k * (cos_ref * sin_lat - sin_ref * cos_lat * cos_dlon) * EARTH_RADIUS
    east = k * cos_lat * math.sin(lon_r - ref_lon) * EARTH_RADIUS
    return np.array([east, north, alt - home_alt])


def enu_to_geodetic(p_enu, home_lat: float, home_lon: float, home_alt: float) -> tuple[float, float, float]:
    """ENU metres about home as (lat, lon deg, alt m AMSL): PX4's MapProjection::reproject."""
    e, n, u = (float(v) for v in p_enu)
    x, y = n / EARTH_RADIUS, e / EARTH_RADIUS
    c = math.hypot(x, y)
    if c == 0.0:
        return float(home_lat), float(home_lon), home_alt + u
    ref_lat, ref_lon = math.radians(home_lat), math.radians(home_lon)
    sin_ref, cos_ref = math.sin(ref_lat), math.cos(ref_lat)
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * sin_ref + x * sin_c * cos_ref / c)
    lon = ref_lon + math.atan2(y * sin_c, c * cos_ref * cos_c - x * sin_ref * sin_c)
    return math.degrees(lat), math.degrees(lon), home_alt + u
