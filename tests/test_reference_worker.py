"""The mission reference built in the worker process (offboard.reference.worker) is the in-process one, bit for bit."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest

from models.mission import Home, as_downloaded, local_item
from models.params import load_params
from models.px4 import Cmd
from offboard.reference.mission import flown_reference
from offboard.reference.trajectory import TrajectoryError
from offboard.reference.worker import (ReferenceWorker, WorkerUnavailable, decode_request, encode_reference,
                                       read_answer, request)
from offboard.references import ReferenceBuilder
from tools.missions import lemniscate_mission

P = load_params("hummingbird")
HOME = Home(47.397742, 8.545594, 488.0)


def _same(a, b) -> None:
    assert a.name == b.name and a.segments == b.segments
    for k in ("t", "x_ref", "u_ref", "acc"):
        x, y = getattr(a, k), getattr(b, k)
        assert (x is None) == (y is None)
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), k


def _missions():
    nan = float("nan")
    sparse = [local_item(0, Cmd.NAV_TAKEOFF, nan, nan, -2.0), local_item(1, Cmd.NAV_WAYPOINT, 6.0, 0.0, -2.0),
              local_item(2, Cmd.NAV_WAYPOINT, 6.0, 4.0, -3.0), local_item(3, Cmd.NAV_LAND, 6.0, 4.0, 0.0)]
    return {"lemniscate": as_downloaded(lemniscate_mission(P, 8.0, HOME)), "sparse": sparse}


@pytest.fixture(scope="module")
def worker():
    w = ReferenceWorker()
    yield w
    w.close()


@pytest.mark.parametrize("name", ["lemniscate", "sparse"])
def test_the_worker_builds_the_in_process_reference_bit_for_bit(worker, name):
    items = _missions()[name]
    here = np.array([0.1, -0.2, 0.03])
    _same(worker.call(request("hummingbird", items, HOME, here)), flown_reference(items, P, HOME, here))


def test_requests_carry_items_home_and_start_exactly():
    items = _missions()["sparse"]
    here = np.array([1 / 3, -1e-300, 2.0 ** 0.5])
    params, got, home, h = decode_request(request("hummingbird", items, HOME, here))
    assert params == "hummingbird" and got == items and home == HOME and h.tobytes() == here.tobytes()
    assert [type(it.x) for it in got] == [type(it.x) for it in items]


def test_the_workers_errors_are_the_in_process_ones(worker):
    items = [local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -2.0)]          # no motion
    with pytest.raises(TrajectoryError) as here:
        flown_reference(items, P, HOME, np.zeros(3))
    with pytest.raises(TrajectoryError) as there:
        worker.call(request("hummingbird", items, HOME, np.zeros(3)))
    assert str(there.value) == str(here.value)
    # and it serves the next request after an error
    items = _missions()["sparse"]
    _same(worker.call(request("hummingbird", items, HOME, np.zeros(3))), flown_reference(items, P, HOME, np.zeros(3)))


def test_a_broken_answer_is_the_workers_failure_not_a_reference():
    ref = flown_reference(_missions()["sparse"], P, HOME, np.zeros(3))
    good = encode_reference(ref)
    _same(read_answer(io.BytesIO(good))[0], ref)
    for bad in (b"", b"garbage\n", good[:-10], json.dumps({"ok": False, "error": "KeyError", "message": "x"}).encode() + b"\n"):
        with pytest.raises(WorkerUnavailable):
            read_answer(io.BytesIO(bad))


class _Session:
    """What ReferenceBuilder.build asks of offboard.session.Session: finish(job)."""

    def finish(self, job):
        job.thread.join()
        if "error" in job.result:
            raise job.result["error"]
        return job.result["value"]


class _Estimator:
    def __init__(self, p):
        self.p = np.asarray(p, float)

    def estimate(self):
        return np.concatenate([self.p, [1.0, 0, 0, 0], np.zeros(6)])


def test_the_worker_is_started_where_it_pays(monkeypatch):
    from offboard.reference import worker as references
    monkeypatch.setenv(references.WORKER_ENV, "0")
    assert not references.worker_pays() and not ReferenceBuilder("hummingbird", P).start_worker()
    monkeypatch.setenv(references.WORKER_ENV, "auto")
    monkeypatch.setattr(references.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(references.os, "getloadavg", lambda: (1.2, 0.0, 0.0))
    assert references.worker_pays()                 # a core idle
    monkeypatch.setattr(references.os, "getloadavg", lambda: (1.6, 0.0, 0.0))
    assert not references.worker_pays()             # busy: in-process
    monkeypatch.setattr(references.os, "cpu_count", lambda: 1)
    monkeypatch.setattr(references.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert not references.worker_pays()


def test_the_builder_uses_its_speculation_only_for_the_same_items_home_and_start(monkeypatch):
    monkeypatch.setenv("QUADGP_REFERENCE_WORKER", "1")
    b = ReferenceBuilder("hummingbird", P)
    assert b.start_worker()
    calls = []
    call = b.worker.call
    b.worker.call = lambda line: calls.append(line) or call(line)
    try:
        items = _missions()["sparse"]
        home = (HOME.lat, HOME.lon, HOME.alt)
        b.speculate(items, home, _Estimator([0.5, 0.0, 0.0]))
        _same(b.build(_Session(), items, HOME, np.array([0.5, 0.0, 0.0])), flown_reference(items, P, HOME, np.array([0.5, 0, 0])))
        assert len(calls) == 1                                             # the speculated build
        b.speculate(items, home, _Estimator([0.5, 0.0, 0.0]))
        _same(b.build(_Session(), items, HOME, np.array([0.0, 0.0, 0.0])), flown_reference(items, P, HOME, np.zeros(3)))
        assert len(calls) == 3                                             # another start: built again
        b.speculate(items, None, _Estimator([0.0, 0.0, 0.0]))              # no home yet: nothing started
        assert len(calls) == 3
    finally:
        b.close()


def test_without_a_worker_the_builder_builds_in_process(capsys, monkeypatch):
    monkeypatch.setenv("QUADGP_REFERENCE_WORKER", "1")
    items = _missions()["sparse"]
    b = ReferenceBuilder("hummingbird", P)
    b.speculate(items, (HOME.lat, HOME.lon, HOME.alt), _Estimator([0.0, 0.0, 0.0]))     # no worker: nothing
    _same(b.build(_Session(), items, HOME, np.zeros(3)), flown_reference(items, P, HOME, np.zeros(3)))
    assert b.start_worker()
    b.worker.proc.kill()
    b.worker.proc.wait()
    _same(b.build(_Session(), items, HOME, np.zeros(3)), flown_reference(items, P, HOME, np.zeros(3)))
    assert b.worker is None and "building the reference in this process" in capsys.readouterr().err
