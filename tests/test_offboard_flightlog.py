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
    assert d["meta"]["controller"] == "gp-ref" and d["meta"]["schema"] == 1
    # plain data only: no pickles needed to read it
    with np.load(path, allow_pickle=False) as z:
        assert json.loads(str(z["meta"]))["ref_t0"] == 3.0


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
