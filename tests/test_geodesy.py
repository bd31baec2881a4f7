"""Geodesy as PX4 does it: models.frames against an independent statement of PX4's MapProjection,
and the SITL's LOCAL_POSITION_NED against PX4's projection of its own GLOBAL_POSITION_INT."""
import math
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from models import frames  # noqa: E402
from models import quaternion as quat  # noqa: E402
from models.mission import Home  # noqa: E402
from sitl.link import wire_state  # noqa: E402
from sitl.telemetry import Snapshot, Telemetry  # noqa: E402

R_PX4 = 6371000.0   # PX4's CONSTANTS_RADIUS_OF_EARTH
HOME = Home(47.397742, 8.545594, 488.0)


def px4_project(lat, lon, lat0, lon0):
    """PX4's azimuthal equidistant projection, stated independently of models.frames: the point
    lies at great-circle distance R*c from the origin, along the initial bearing az (from north),
    so north = R c cos(az), east = R c sin(az) (haversine for c, the forward azimuth for az)."""
    p1, p2 = math.radians(lat0), math.radians(lat)
    dlon = math.radians(lon - lon0)
    h = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dlon / 2) ** 2
    c = 2 * math.asin(math.sqrt(h))
    az = math.atan2(math.sin(dlon) * math.cos(p2), math.cos(p1) * math.sin(p2) - math.sin(p1) * math.cos(p2) * math.cos(dlon))
    return R_PX4 * c * math.cos(az), R_PX4 * c * math.sin(az)   # north, east


@pytest.mark.parametrize("bearing_deg", [0.0, 45.0, 90.0, 135.0, 200.0, 300.0])
def test_projection_matches_px4_at_1_km(bearing_deg):
    b = math.radians(bearing_deg)
    east, north = 1000.0 * math.sin(b), 1000.0 * math.cos(b)
    lat, lon, alt = frames.enu_to_geodetic([east, north, 7.0], HOME.lat, HOME.lon, HOME.alt)
    assert alt == pytest.approx(HOME.alt + 7.0)
    n_ref, e_ref = px4_project(lat, lon, HOME.lat, HOME.lon)
    assert n_ref == pytest.approx(north, abs=1e-6) and e_ref == pytest.approx(east, abs=1e-6)
    p = frames.geodetic_to_enu(lat, lon, alt, HOME.lat, HOME.lon, HOME.alt)
    np.testing.assert_allclose(p, [east, north, 7.0], atol=1e-6)


def test_projection_is_not_the_old_equirectangular_one():
    """1 km east on R = 6 378 137 m (the equirectangular approximation quadgp had) is ~1.1 m
    away from PX4's point: the test above would catch a regression."""
    lat, lon, _ = frames.enu_to_geodetic([1000.0, 0.0, 0.0], HOME.lat, HOME.lon, HOME.alt)
    old_east = math.radians(lon - HOME.lon) * 6378137.0 * math.cos(math.radians(HOME.lat))
    assert abs(old_east - 1000.0) > 0.5
    # the known value: 1 km north is 1000 / R rad of latitude
    lat_n, lon_n, _ = frames.enu_to_geodetic([0.0, 1000.0, 0.0], HOME.lat, HOME.lon, HOME.alt)
    assert lat_n - HOME.lat == pytest.approx(math.degrees(1000.0 / R_PX4), rel=1e-12)
    assert lon_n == pytest.approx(HOME.lon, abs=1e-12)


class _Link:
    """Stands in for a SITL endpoint: the encoder and the messages sent."""
    deferred = False      # frames at once (sitl.link.Endpoint's ground-station link defers)

    def __init__(self):
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent = []

    def send(self, msg):
        self.sent.append(self.mav.decode(bytearray(msg.pack(self.mav))))

    def send_payload(self, layout, payload, args):   # a stream framed by sitl.mavframe
        self.send(layout.message(args))


@pytest.mark.parametrize("east, north", [(500.0, 0.0), (0.0, -500.0), (353.6, 353.6), (-420.0, 271.0)])
def test_local_position_agrees_with_px4_projection_of_global_position(east, north):
    """At 500 m from home, LOCAL_POSITION_NED equals PX4's projection of GLOBAL_POSITION_INT
    (both as decoded from the wire) to the resolution of the wire: 1e-7 deg, ~1.1 cm."""
    link = _Link()
    tel = Telemetry([link], {}, 250, HOME)
    ws = wire_state(1_000_000, np.array([east, north, 30.0]), quat.from_euler(0.0, 0.0, 0.3), np.zeros(3),
                    np.zeros(3), (0.0, 0.0, 0.0, 0.0), HOME)
    snap = Snapshot(1_000_000, ws, None)
    assert tel.send(link, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, snap)
    assert tel.send(link, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, snap)
    local, glob = link.sent
    n_px4, e_px4 = px4_project(glob.lat / 1e7, glob.lon / 1e7, HOME.lat, HOME.lon)
    quantum = math.radians(1e-7) * R_PX4            # one unit of lat/lon on the wire, in metres
    assert abs(local.x - n_px4) <= quantum and abs(local.y - e_px4) <= quantum
    assert glob.relative_alt / 1000 == pytest.approx(-local.z, abs=1e-3)
    assert glob.alt / 1000 == pytest.approx(HOME.alt + 30.0, abs=1e-3)
