"""The offboard process without a vehicle: settings, models, flight plan, command line."""
import subprocess
import sys

import numpy as np
import pytest

from models.params import load_params
from offboard.app import OffboardError, OffboardSettings, load_residual, read_settings
from offboard.flightplan import concat, flight_plan, transit
from offboard.trajectory import lemniscate

PARAMS = load_params("hummingbird")


def test_default_settings_have_all_sections():
    mpc, est, off = read_settings(None)
    assert mpc.rate == 50.0 and est.sigma_p == pytest.approx(0.007) and off.link_timeout == 0.5


def test_bad_settings_say_what_is_wrong(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text((read_settings.__globals__["SETTINGS_DIR"] / "default.toml").read_text() + "\n[offboard.extra]\n")
    with pytest.raises(OffboardError, match="unknown keys"):
        read_settings(f)
    with pytest.raises(OffboardError, match="no settings file"):
        read_settings(tmp_path / "missing.toml")
    with pytest.raises(OffboardError, match="finite positive"):
        OffboardSettings.from_dict({"link_timeout": -1})


def test_missing_model_file_is_a_clear_error(tmp_path):
    with pytest.raises(OffboardError, match="does not exist"):
        load_residual("gp-ref", str(tmp_path / "none.npz"))
    assert load_residual("nominal", None) == (None, None)


def test_transit_is_rest_to_rest_and_feasible():
    r = transit(PARAMS, [0, 0, 0.5], [3, -1, 2.5], 0.0, 1.0, peak_speed=1.5)
    assert np.allclose(r.x_ref[0, 0:3], [0, 0, 0.5]) and np.allclose(r.x_ref[-1, 0:3], [3, -1, 2.5])
    assert r.speed[0] < 1e-9 and r.speed[-1] < 1e-9 and r.speed.max() <= 1.5 + 1e-6
    assert r.u_ref.min() >= 0 and r.u_ref.max() <= PARAMS.max_thrust


def test_flight_plan_places_the_mission_reference():
    lem = lemniscate(PARAMS, 4.0)
    fp = flight_plan(PARAMS, lem, [0.3, -0.2, 2.4], 0.1, hold_before=1.0, hold_after=2.0)
    ref = fp.reference
    assert np.allclose(ref.states_at(fp.t0)[0, 0:3], lem.x_ref[0, 0:3], atol=1e-6)
    k = int(round((fp.t0 + 3.0) / ref.dt))
    assert np.allclose(ref.x_ref[k], lem.states_at(3.0)[0], atol=1e-6)
    assert ref.duration == pytest.approx(fp.t0 + lem.duration + 2.0)
    assert np.all(np.isfinite(ref.x_ref))


def test_concat_refuses_a_jump():
    a = transit(PARAMS, [0, 0, 1], [0, 0, 2])
    b = transit(PARAMS, [1, 0, 2], [2, 0, 2])
    with pytest.raises(ValueError, match="does not start where"):
        concat([a, b], "x")


def test_help_of_both_entry_points():
    for cmd in ([sys.executable, "-m", "offboard", "--help"], [sys.executable, "-m", "tools.cli", "offboard", "--help"]):
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "--controller" in out.stdout and "--drop-telemetry" in out.stdout


def test_no_vehicle_is_a_clear_error_not_a_hang(tmp_path):
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = tmp_path / "s.toml"
    base = (read_settings.__globals__["SETTINGS_DIR"] / "default.toml").read_text()
    settings.write_text(base.replace("heartbeat_timeout = 30.0", "heartbeat_timeout = 1.0"))
    out = subprocess.run([sys.executable, "-m", "offboard", "--connect", f"udpin:127.0.0.1:{port}",
                          "--controller", "nominal", "--settings", str(settings), "--log", str(tmp_path / "f.npz")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "no HEARTBEAT" in out.stderr and "is the SITL running" in out.stderr
    assert (tmp_path / "f.npz").is_file()          # the (empty) flight log is still written
