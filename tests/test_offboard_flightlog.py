"""The flight log: round trip through npz, schema, clear errors on bad files."""
import json

import numpy as np
import pytest

from offboard.flightlog import FlightLog, FlightLogError, load_flight_log


def test_round_trip(tmp_path):
    log = FlightLog(meta={"controller": "gp-ref", "ref_t0": 3.0}, horizon=4)
    x = np.arange(13.0)
    log.step(1.0, "track", x, x + 1, 7.0, [0.1, 0.2, 0.3], True, 0, np.ones((4, 3)), 0.004, 0.006)
    log.step(1.02, "fallback_hold", x, x, 7.0, [0, 0, 0], False, 2, None, 0.0, 0.001)
    log.measurement(0.99, x, "accepted")
    log.measurement(0.98, x, "stale")
    log.event(1.0, "mode OFFBOARD")
    path = log.save(tmp_path / "f.npz")
    d = load_flight_log(path)
    assert d["t"].tolist() == [1.0, 1.02]
    assert d["x_est"].shape == (2, 13) and d["d"].shape == (2, 4, 3)
    assert np.all(np.isnan(d["d"][1]))
    assert d["cmd_ok"].tolist() == [True, False] and d["fallback"].tolist() == [0, 2]
    assert d["meas_outcome"].tolist() == [1, 2]
    assert d["events"] == [{"t": 1.0, "text": "mode OFFBOARD"}]
    assert d["meta"]["controller"] == "gp-ref" and d["meta"]["schema"] == 2
    # plain data only: no pickles needed to read it
    with np.load(path, allow_pickle=False) as z:
        assert json.loads(str(z["meta"]))["ref_t0"] == 3.0


def test_the_estimator_inputs_are_logged_in_order(tmp_path):
    """What the replay needs (tests/test_companion_replay.py): steps, measurements and the idle
    ticks' inputs on one sequence, each step's t_ref and on_ground, the reference arrays."""
    log = FlightLog(horizon=2)
    x = np.arange(13.0)
    log.measurement(0.01, x, "initialised")
    log.estimator_input(0.02, 0.5, [0.0, 0.1, 0.0], known=False, on_ground=True)
    log.measurement(0.02, x, "accepted")
    log.step(0.02, "ground", x, x, 7.0, [0, 0, 0], True, 0, None, 0.0, 0.0, t_ref=0.0, on_ground=True)
    log.set_reference(np.array([0.0, 0.02]), np.zeros((2, 13)), np.ones((2, 4)))
    d = load_flight_log(log.save(tmp_path / "f.npz"))
    assert d["meas_seq"].tolist() == [1, 3] and d["input_seq"].tolist() == [2] and d["seq"].tolist() == [4]
    assert d["input_rates"].tolist() == [[0.0, 0.1, 0.0]] and d["input_thrust"].tolist() == [0.5]
    assert d["input_known"].tolist() == [False] and d["input_on_ground"].tolist() == [True]
    assert d["t_ref"].tolist() == [0.0] and d["on_ground"].tolist() == [True]
    assert d["ref_t"].shape == (2,) and d["ref_x"].shape == (2, 13) and d["ref_u"].shape == (2, 4)


def test_empty_log_saves(tmp_path):
    d = load_flight_log(FlightLog(horizon=3).save(tmp_path / "e.npz"))
    assert d["t"].shape == (0,) and d["x_ref"].shape == (0, 13) and d["d"].shape == (0, 3, 3)


def test_bad_files(tmp_path):
    with pytest.raises(FlightLogError, match="no flight log"):
        load_flight_log(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(FlightLogError, match="not a readable"):
        load_flight_log(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(FlightLogError, match="missing arrays"):
        load_flight_log(tmp_path / "other.npz")


def test_steps_logged_without_x_ref_get_the_plans_reference_at_their_t_ref():
    """The process logs x_ref as None (no states_at per control step); the arrays hold the
    reference at each step's t_ref, the same bits as one call per step."""
    import pytest
    from models.params import load_params
    from offboard.reference.trajectory import lemniscate
    ref = lemniscate(load_params("hummingbird"), 8.0)
    t_refs = [0.0, 0.013, 1.0 / 3.0, 5.0, ref.duration, ref.duration + 1.0]
    log = FlightLog(horizon=4)
    x = np.zeros(13)
    log.step(0.0, "ground", x, x, 7.0, [0, 0, 0], True, 0, None, 0.0, 0.0, t_ref=0.0)   # an explicit row stays
    for k, tr in enumerate(t_refs):
        log.step(0.02 * (k + 1), "track", None, x, 7.0, [0, 0, 0], True, 0, None, 0.0, 0.0, t_ref=tr)
    with pytest.raises(ValueError, match="set_reference"):
        log.arrays()
    log.set_reference(ref.t, ref.x_ref, ref.u_ref)
    a = log.arrays()
    assert a["x_ref"][0].tobytes() == x.tobytes()
    assert a["x_ref"][1:].tobytes() == np.array([ref.states_at(tr)[0] for tr in t_refs]).tobytes()
