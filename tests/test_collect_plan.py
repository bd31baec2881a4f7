"""The collection missions really reach the speeds the plan names (the GP can only learn the
velocities it was flown at: a plan item `lemniscate:11.24` that the reference builder slowed to
4 m/s once left the model blind above 4 m/s)."""
import argparse
import warnings

import numpy as np
import pytest

from models.mission import read_mission
from models.params import load_params
from offboard.reference.mission import from_mission
from tools.collect_cmd import FlightPlanItem, write_flight_mission


@pytest.mark.parametrize("speed", [11.24, 8.0])
def test_collect_lemniscate_mission_reaches_its_peak_speed(tmp_path, speed):
    args = argparse.Namespace(params="hummingbird", laps_at_peak=2.0, random_waypoints=6)
    path = tmp_path / "m.waypoints"
    write_flight_mission(FlightPlanItem("lemniscate", speed), args, seed=0, path=path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = from_mission(read_mission(path), load_params("hummingbird"))
    peak = np.linalg.norm(ref.x_ref[:, 7:10], axis=1).max()
    assert peak == pytest.approx(speed, rel=0.03)
