"""Loopback flights: the real SITL and offboard processes on 127.0.0.1, lockstep, free ports.

Each flight runs through ``tools.fly_cmd`` (what `quadgp fly` runs: tools.processes.ProcessPair) and is judged against
the SITL's ground-truth log. Every wait is bounded; the processes are always stopped.

Bounds, and why they are what they are (documented, not tuned to pass):
- hover / waypoints: the reference is slow (< 2 m/s); 5 cm RMS is several times what the nominal
  MPC achieves (about 1-2 cm) and far below a failed flight (metres).
- lemniscate at 4 m/s, paper noise: nominal must stay below 15 cm RMS; gp-ref with a GP of the
  vehicle's drag law must beat nominal (the point of the paper) -- a wrong sign or frame in the
  corrections makes it worse, not better.
- 20 % telemetry loss: the flight completes and its RMS error stays within 1.5 x the no-loss
  flight's plus 1 cm (the filter bridges the gaps with its model; it must not fall apart).
"""
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from models.px4 import Cmd
from models.mission import Frame, MissionItem, local_item, write_mission
from sitl.truth_log import load_truth_log
from tools.fly_cmd import FlightSetup, fly, open_flight

pytestmark = pytest.mark.timeout(300)

LEM_SPEED = 4.0


def _setup(tmp_path, name, **kw) -> FlightSetup:
    kw.setdefault("timeout", 240.0)
    return FlightSetup(out=tmp_path / name, **kw)


def _mission(path: Path, items) -> Path:
    write_mission(path, items)
    return path


def _upright_and_down(truth: dict) -> None:
    """The vehicle ends disarmed on the ground, level, and never tipped over on the way."""
    x = truth["x"]
    assert not truth["armed"][-1], "still armed at the end"
    assert abs(x[-1, 2]) < 0.05, f"not on the ground at the end: z = {x[-1, 2]:.2f} m"
    # tilt of the body z axis from vertical: 1 - 2 (qx^2 + qy^2) = cos(tilt)
    cos_tilt = 1.0 - 2.0 * (x[:, 4] ** 2 + x[:, 5] ** 2)
    assert cos_tilt[-1] > math.cos(math.radians(5)), "not level at the end"
    assert cos_tilt.min() > math.cos(math.radians(60)), "tipped over during the flight"


@pytest.fixture(scope="module")
def drag_gp(tmp_path_factory):
    """A GP model of the hummingbird's rotor-drag law (a stand-in until a trained model ships)."""
    import torch
    from models.gp import FitSettings, TrainInfo, save_model, train_gp_residual
    from models.params import load_params
    from models.residual import AnalyticDragResidual
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    v = rng.uniform(-8.0, 8.0, (2000, 3))
    y = AnalyticDragResidual(load_params("hummingbird")).predict_batch(v) + 0.05 * rng.standard_normal(v.shape)
    model = train_gp_residual(v, y, FitSettings(n_dense=150, n_inducing=20, restarts=2, max_iter=100, output_scaling="none"),
                              TrainInfo(params="hummingbird", noise="drag law + 0.05"))
    return str(save_model(model, tmp_path_factory.mktemp("gp") / "drag_gp.npz"))


@pytest.fixture(scope="module")
def lemniscate_flights(tmp_path_factory, drag_gp):
    """The 4 m/s lemniscate with nominal and gp-ref, and nominal under 20 % telemetry loss."""
    tmp = tmp_path_factory.mktemp("lemniscate")
    out = {}
    out["nominal"] = fly(_setup(tmp, "nominal", max_speed=LEM_SPEED, controller="nominal", seed=1), plot="")
    out["gp-ref"] = fly(_setup(tmp, "gp-ref", max_speed=LEM_SPEED, controller="gp-ref", model=drag_gp, seed=1),
                        plot=None)
    out["loss"] = fly(_setup(tmp, "loss", max_speed=LEM_SPEED, controller="nominal", seed=1, drop_telemetry=0.2),
                      plot=None)
    return out


def test_hover(tmp_path):
    mission = _mission(tmp_path / "hover.waypoints", [
        local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -2.0),
        local_item(1, Cmd.NAV_WAYPOINT, 0.0, 0.0, -2.0, params=(4.0, 0.0, 0.0, math.nan)),
    ])
    s = fly(_setup(tmp_path, "hover", mission=mission, controller="nominal"), plot=None)
    assert s["offboard_exit_code"] == 0, s["events"]
    assert s["rms_error"] < 0.05
    assert s["peak_speed"] < 0.5
    assert s["fallback_steps"] == 0 and s["solver_failures"] == 0
    _upright_and_down(load_truth_log(tmp_path / "hover" / "truth.npz"))


def test_waypoint_mission_uploaded_and_flown(tmp_path):
    wps = [(0.0, 0.0, 2.0), (3.0, 0.0, 2.0), (3.0, 2.0, 3.0), (0.0, 2.0, 2.0)]     # ENU
    items = [local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -2.0)]
    items.append(MissionItem(seq=1, frame=int(Frame.MISSION), command=int(Cmd.DO_CHANGE_SPEED), current=0,
                             autocontinue=1, param1=1.0, param2=2.0, param3=-1.0, param4=0.0, x=0, y=0, z=0.0,
                             mission_type=0))                              # 2 m/s
    for e, n, u in wps[1:]:
        items.append(local_item(len(items), Cmd.NAV_WAYPOINT, n, e, -u))
    items.append(local_item(len(items), Cmd.NAV_LAND, 2.0, 0.0, 0.0))
    mission = _mission(tmp_path / "wp.waypoints", items)
    s = fly(_setup(tmp_path, "wp", mission=mission, controller="nominal"), plot=None)
    assert s["offboard_exit_code"] == 0, s["events"]
    assert any("uploaded" in e for e in s["events"]) and any("downloaded" in e for e in s["events"])
    assert s["rms_error"] < 0.05
    truth = load_truth_log(tmp_path / "wp" / "truth.npz")
    for w in wps:    # flown to completion: it passed every waypoint
        d = np.min(np.linalg.norm(truth["x"][:, 0:3] - np.array(w), axis=1))
        assert d < 0.15, f"never came within 15 cm of waypoint {w} (closest {d:.2f} m)"
    _upright_and_down(truth)


def test_lemniscate_nominal(lemniscate_flights, tmp_path):
    s = lemniscate_flights["nominal"]
    assert s["offboard_exit_code"] == 0, s["events"]
    assert s["rms_error"] < 0.15
    assert s["peak_speed"] > 0.9 * LEM_SPEED
    assert s["fallback_steps"] == 0
    assert Path(s["plot"]).stat().st_size > 10_000
    _upright_and_down(load_truth_log(Path(s["out"]) / "truth.npz"))


def test_lemniscate_gp_ref_beats_nominal(lemniscate_flights):
    nom, gp = lemniscate_flights["nominal"], lemniscate_flights["gp-ref"]
    assert gp["offboard_exit_code"] == 0, gp["events"]
    assert gp["controller"] == "gp-ref" and gp["model"]
    assert gp["rms_error"] < nom["rms_error"], (gp["rms_error"], nom["rms_error"])


def test_filter_beats_raw_measurements_in_flight(lemniscate_flights):
    """The acceptance number, in a lockstep flight with the paper's noise: the estimator's RMS
    error against the SITL's truth is at least 30 % below the raw measurements'."""
    e = lemniscate_flights["nominal"]["estimator"]
    assert e["position_rms"] < 0.7 * e["raw_position_rms"], e
    assert e["velocity_rms"] < 0.7 * e["raw_velocity_rms"], e


def test_step_times_are_reported(lemniscate_flights):
    st = lemniscate_flights["nominal"]["step_time_ms"]
    assert 0 < st["median"] <= st["p95"] and math.isfinite(st["p95"])


def test_20_percent_telemetry_loss_still_completes(lemniscate_flights):
    loss, ref = lemniscate_flights["loss"], lemniscate_flights["nominal"]
    assert loss["offboard_exit_code"] == 0, loss["events"]
    f = np.load(Path(loss["out"]) / "flight.npz")
    share = float(np.mean(f["meas_outcome"] == 6))
    assert 0.15 < share < 0.25, share                      # the loss really happened
    assert loss["rms_error"] < 1.5 * ref["rms_error"] + 0.01, (loss["rms_error"], ref["rms_error"])


def test_offboard_killed_mid_flight_vehicle_fails_safe(tmp_path):
    """SIGKILL the offboard process in OFFBOARD: the SITL's lockstep times out, its stale-setpoint
    level hold and then its offboard-loss failsafe hold and land (COM_OBL_RC_ACT = 4); the vehicle
    ends upright on the ground. (Kills at speed: tests/test_failsafes.py.)"""
    setup = _setup(tmp_path, "kill", max_speed=3.0, controller="nominal",
                   sitl_args=["--param", "COM_OBL_RC_ACT=4", "--param", "COM_FAIL_ACT_T=1",
                              "--lockstep-timeout", "1"])
    flight, _ = open_flight(setup)
    with flight:
        flight.start()
        log = flight.paths.offboard_log
        end = time.monotonic() + 120
        while "flying the reference" not in log.read_text(errors="replace"):
            assert flight.offboard.poll() is None, log.read_text()
            assert time.monotonic() < end, "never reached OFFBOARD"
            time.sleep(0.05)
        time.sleep(IN_FLIGHT_S)
        flight.offboard.send_signal(signal.SIGKILL)
        flight.offboard.wait(10)
        # the SITL now runs in real time: wait (bounded) until its truth says landed and disarmed
        end = time.monotonic() + 60
        sitl_log = flight.paths.sitl_log
        while "Disarmed" not in sitl_log.read_text(errors="replace"):
            assert flight.sitl.poll() is None, sitl_log.read_text()
            assert time.monotonic() < end, sitl_log.read_text()[-2000:]
            time.sleep(0.2)
    truth = load_truth_log(flight.paths.truth)
    text = " ".join(e["text"] for e in truth["events"])
    assert "Offboard setpoints stale" in text, text          # the level hold took over first (COM_OF_STALE_T)
    assert "offboard signal lost" in text.lower(), text       # the vehicle's failsafe, not a command
    assert "failsafe: landing" in text.lower(), text
    assert not truth["summary"]["crash"] and "crash" not in text
    _upright_and_down(truth)
    # it came down, it did not fall: vertical speed never beyond 3 m/s downwards
    assert truth["x"][:, 9].min() > -3.0


# wall seconds from "flying the reference" to the kill: inside OFFBOARD at any speed. A lockstep
# flight runs 15-25x real time, so 1 s of wall time was the whole 3 m/s mission (then the kill
# found the vehicle landed and the test failed on its timing, not on the vehicle).
IN_FLIGHT_S = 0.15


def _until_flying(flight, timeout=120.0) -> None:
    log = flight.paths.offboard_log
    end = time.monotonic() + timeout
    while "flying the reference" not in log.read_text(errors="replace"):
        assert flight.offboard.poll() is None, log.read_text()
        assert time.monotonic() < end, "never reached OFFBOARD"
        time.sleep(0.05)


def test_ctrl_c_leaves_the_vehicle_hovering_in_hold(tmp_path):
    setup = _setup(tmp_path, "sigint", max_speed=3.0, controller="nominal", sitl_args=["--lockstep-timeout", "1"])
    flight, _ = open_flight(setup)
    with flight:
        flight.start()
        _until_flying(flight)
        time.sleep(IN_FLIGHT_S)
        flight.offboard.send_signal(signal.SIGINT)
        assert flight.offboard.wait(30) == 130
        # the SITL runs on by itself (real time after the lockstep timeout); on a loaded machine it
        # may fall behind real time, so give the HOLD brake from 3 m/s several seconds to settle
        time.sleep(6.0)
    assert "HOLD accepted" in flight.paths.offboard_log.read_text()
    truth = load_truth_log(flight.paths.truth)
    assert truth["mode"][-1] == (4 << 16) | (3 << 24), hex(int(truth["mode"][-1]))    # AUTO.LOITER (HOLD)
    assert truth["armed"][-1] and truth["x"][-1, 2] > 1.0                             # in the air, not falling
    assert np.linalg.norm(truth["x"][-1, 7:10]) < 0.5


def test_lost_link_stops_setpoints_and_is_reported(tmp_path):
    setup = _setup(tmp_path, "linkloss", max_speed=3.0, controller="nominal")
    flight, _ = open_flight(setup)
    with flight:
        flight.start()
        _until_flying(flight)
        time.sleep(IN_FLIGHT_S)
        flight.sitl.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        assert flight.offboard.wait(30) == 3
        assert time.monotonic() - t_kill < 10.0
    text = flight.paths.offboard_log.read_text()
    assert "link lost" in text and "setpoints stopped" in text
    from offboard.flightlog import load_flight_log
    f = load_flight_log(flight.paths.log)
    assert f["meta"]["exit_code"] == 3 and any("link lost" in e["text"] for e in f["events"])


def test_waits_for_a_ground_station_to_arm(tmp_path):
    """Without --arm the process waits (in wall-clock pace) until a ground station arms."""
    from processes import MavPeer
    from tools.processes import free_udp_port
    gcs_port = free_udp_port()
    mission = _mission(tmp_path / "hover.waypoints", [
        local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -1.5),
        local_item(1, Cmd.NAV_WAYPOINT, 0.0, 0.0, -1.5, params=(1.0, 0.0, 0.0, math.nan)),
    ])
    setup = _setup(tmp_path, "gcs", mission=mission, controller="nominal", arm=False, gcs_port=gcs_port)
    gcs = MavPeer(gcs_port)
    try:
        flight, _ = open_flight(setup)
        with flight:
            flight.start()
            log = flight.paths.offboard_log
            end = time.monotonic() + 120
            while "waiting for a ground station" not in log.read_text(errors="replace"):
                gcs.drain()
                assert flight.offboard.poll() is None, log.read_text()
                assert time.monotonic() < end, "never asked for arming"
                time.sleep(0.05)
            time.sleep(1.0)
            assert "] armed" not in log.read_text()             # it really waited
            assert gcs.command(400, 1.0, timeout=10.0) == 0     # MAV_CMD_COMPONENT_ARM_DISARM: arm
            assert flight.wait(180) == 0, log.read_text()[-2000:]
    finally:
        gcs.close()
    assert "landed and disarmed" in flight.paths.offboard_log.read_text()


def test_hover_in_real_time(tmp_path):
    """The same process against a SITL running in real time (no lockstep): it paces itself on the
    telemetry as it arrives."""
    mission = _mission(tmp_path / "hover.waypoints", [
        local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -1.5),
        local_item(1, Cmd.NAV_WAYPOINT, 0.0, 0.0, -1.5, params=(2.0, 0.0, 0.0, math.nan)),
    ])
    s = fly(_setup(tmp_path, "rt", mission=mission, controller="nominal", lockstep=False), plot=None)
    assert s["offboard_exit_code"] == 0, s["events"]
    assert s["rms_error"] < 0.05
    _upright_and_down(load_truth_log(tmp_path / "rt" / "truth.npz"))


def test_lockstep_flights_repeat_exactly(tmp_path):
    """Same seed, same flight: every message lands at a simulated instant that does not depend on
    wall-clock timing, so two lockstep runs give bit-identical flight and truth logs."""
    mission = _mission(tmp_path / "m.waypoints", [
        local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -1.5),
        local_item(1, Cmd.NAV_WAYPOINT, 1.5, 0.5, -2.0, params=(0.5, 0.0, 0.0, math.nan)),
    ])
    runs = [fly(_setup(tmp_path, f"run{i}", mission=mission, controller="nominal", seed=4, drop_telemetry=0.1),
                plot=None) for i in range(2)]
    a, b = (np.load(Path(r["out"]) / "flight.npz") for r in runs)
    for key in ("t", "x_est", "cmd_thrust", "cmd_rates", "x_ref"):
        assert np.array_equal(a[key], b[key]), key
    ta, tb = (load_truth_log(Path(r["out"]) / "truth.npz") for r in runs)
    n = min(len(ta["t"]), len(tb["t"]))
    assert np.array_equal(ta["x"][:n], tb["x"][:n])
