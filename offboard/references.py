"""The offboard process's mission references: built in the worker process (offboard.reference.worker), or here.

``ReferenceBuilder.speculate`` starts the build of the mission about to be uploaded as soon as the
vehicle is found (its home and the start estimate known), so that it overlaps the upload and the
MPC build's rest in the lockstep flight's start-up turn; ``build`` uses that build if the items,
home and start it is asked for are exactly those (else it builds again), waiting for it with the
session's keep-alives (the SITL frozen). Without a worker (none started, or it failed) the
reference is built in this process, as ``flown_reference`` always was.
"""
from __future__ import annotations

import os
import sys
from typing import TYPE_CHECKING

import numpy as np

from models.mission import Home

from .reference.worker import ReferenceWorker, WorkerUnavailable, request
from .session import Background

if TYPE_CHECKING:      # offboard.reference.trajectory pulls in casadi: not at the process's start-up
    from .reference.trajectory import Reference


WORKER_ENV = "QUADGP_REFERENCE_WORKER"     # "1": always a worker, "0": never, unset/"auto": worker_pays' rule


def worker_pays() -> bool:
    """Whether the worker process pays: it runs scipy's import and the build on a core this
    process does not use, which helps only where one is idle. On a busy machine (the 1-minute
    load average within half a core of the cores) it is only more CPU (its own interpreter, numpy
    and casadi imports: about 0.3 s CPU net) and a wait for it in the start-up turn, so the
    reference is built in this process there, as before (the same arrays either way).
    ``$QUADGP_REFERENCE_WORKER`` = 1 / 0 overrides."""
    choice = os.environ.get(WORKER_ENV, "auto").strip().lower()
    if choice in ("1", "0"):
        return choice == "1"
    cores = os.cpu_count() or 1
    return cores > 1 and os.getloadavg()[0] < cores - 0.5


class ReferenceBuilder:
    """flown_reference for the offboard process: in the worker if it runs, else in-process."""

    def __init__(self, params_name: str, params):
        self.params_name, self.params = str(params_name), params
        self.worker: ReferenceWorker | None = None
        self._speculated = None      # (items, home, here, Background job)
        self.worker_cpu = 0.0        # the worker's CPU seconds at its last answer (quadgp bench flight)

    def start_worker(self) -> bool:
        """Start the worker process if it pays (:func:`worker_pays`): True, or False (in-process)."""
        if not worker_pays():
            return False
        try:
            self.worker = ReferenceWorker()
        except OSError as exc:
            print(f"offboard: no reference worker ({exc}); the reference is built in this process", file=sys.stderr)
            return False
        return True

    def _work(self, items, home, here):
        def work():
            if self.worker is not None:
                try:
                    ref = self.worker.call(request(self.params_name, items, home, here))
                    self.worker_cpu = self.worker.cpu
                    return ref
                except WorkerUnavailable as exc:
                    print(f"offboard: {exc}; building the reference in this process", file=sys.stderr)
                    self.worker = None
            from .reference.mission import flown_reference
            return flown_reference(items, self.params, home, here)
        return work

    def speculate(self, items, home, estimator) -> None:
        """Start building the reference of ``items`` in the worker now, from the estimator's position
        (``home``: the vehicle's HOME_POSITION as (lat, lon, alt), or None; items None: no upload).
        Nothing if something is not known yet: ``build`` then builds as asked."""
        if items is None or home is None or self.worker is None:
            return
        try:
            here = np.array(estimator.estimate()[0:3], dtype=float)
        except RuntimeError:         # no measurement yet (all dropped, --drop-telemetry)
            return
        home = Home(*home)
        self._speculated = (list(items), home, here, Background(self._work(items, home, here),
                                                                 "mission reference built (from the upload on)"))

    def build(self, session, items, home: Home | None, here) -> Reference:
        """The reference of ``items`` from ``here``, waited for with the session's keep-alives
        (offboard.session.Session.finish): the speculated build if it was of exactly these."""
        here = np.array(here, dtype=float)
        spec, self._speculated = self._speculated, None
        if spec is not None and spec[0] == list(items) and spec[1] == home and np.array_equal(spec[2], here):
            return session.finish(spec[3])
        if spec is not None:
            spec[3].thread.join()        # one request at a time; its result is not this one
        return session.finish(Background(self._work(items, home, here), "mission reference built"))

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
            self.worker = None
