"""The offboard process's mission references: built in the worker process (offboard.reference.worker), or here.

``ReferenceBuilder.speculate`` starts the build of the mission about to be uploaded as soon as the
vehicle is found (its home and the start estimate known), so that it overlaps the upload and the
MPC build's rest in the lockstep flight's start-up turn; ``build`` uses that build if the items,
home and start it is asked for are exactly those (else it builds again), waiting for it with the
session's keep-alives (the SITL frozen). Without a worker (none started, or it failed) the
reference is built in this process, as ``flown_reference`` always was.
"""
from __future__ import annotations

import sys
from typing import TYPE_CHECKING

import numpy as np

from models.mission import Home

from .reference.worker import ReferenceWorker, WorkerUnavailable, request, spawn_if_it_pays
from .session import Background

if TYPE_CHECKING:      # offboard.reference.trajectory pulls in casadi: not at the process's start-up
    from .reference.trajectory import Reference


class ReferenceBuilder:
    """flown_reference for the offboard process: in the worker if it runs, else in-process."""

    def __init__(self, params_name: str, params):
        self.params_name, self.params = str(params_name), params
        self.worker: ReferenceWorker | None = None
        self._speculated = None      # (items, home, here, Background job)
        self.worker_cpu = 0.0        # the worker's CPU seconds at its last answer (quadgp bench flight)

    def start_worker(self, worker: ReferenceWorker | None = None) -> bool:
        """Use ``worker`` (started by `python -m offboard` before its imports), or start one if it
        pays (offboard.reference.worker.worker_pays): True, or False (in-process)."""
        self.worker = worker or spawn_if_it_pays()
        return self.worker is not None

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
