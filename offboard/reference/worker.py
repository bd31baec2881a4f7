"""The mission reference (``flown_reference``) built in a worker process, so the offboard process never imports scipy.

Why: ``offboard.reference.mission`` needs scipy.interpolate, whose import costs 0.5-0.9 s CPU
(scipy's array-API layer imports numpy.f2py, numpy.testing, numpy.ma), and the build itself
0.15-0.25 s. In the offboard process both were GIL-bound work in the lockstep flight's start-up
turn (the SITL frozen at its first sync instant, docs/performance.md), serialised with the MPC
build and the mission upload on one core. The worker is started with the process, imports the
module on the other core while the offboard process starts, and builds each reference asked of it.

Protocol (the worker's stdin / stdout, one request at a time): a request is one JSON line
``{"params": name-or-path, "items": [[MissionItem fields...], ...], "home": [lat, lon, alt] | null,
"here": [x, y, z]}`` (JSON floats are Python's repr: exact; NaN allowed); the answer is one JSON
line ``{"ok": true, "name": ..., "segments": [...], "bytes": n, "cpu": s}`` followed by n bytes of an
uncompressed npz of ``t``, ``x_ref``, ``u_ref`` (and ``acc``) read with allow_pickle=False (``cpu``:
the worker's CPU seconds so far, for quadgp bench flight), or
``{"ok": false, "error": "TrajectoryError" | "ValueError" | ..., "message": ...}``. The arrays are
the ones the same call computes in-process, bit for bit (tests/test_reference_worker.py): the same
code on the same libraries. Anything unexpected (no worker, a dead one, another exception) falls
back to the in-process build, which then raises what it raises.

The offboard process's side is offboard.references.ReferenceBuilder.
"""
from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import astuple, fields
from pathlib import Path

# numpy, models.mission and offboard.reference.trajectory (casadi) are imported where they are
# needed: `python -m offboard` imports this module first, to start the worker before its own imports
WORKER_ENV = "QUADGP_REFERENCE_WORKER"     # "1": always a worker, "0": never, unset/"auto": worker_pays' rule
_ROOT = Path(__file__).resolve().parents[2]      # the tree this module is in: the worker runs the same code


class WorkerUnavailable(RuntimeError):
    """The worker is not running or broke the protocol: build in-process instead."""


def worker_pays() -> bool:
    """Whether the worker process pays: it runs scipy's import and the build on a core the
    offboard process does not use, which helps only where one is idle. On a busy machine (the
    1-minute load average within half a core of the cores) it is only more CPU (its own
    interpreter, numpy and casadi imports: about 0.3 s CPU net) and a wait for it in the start-up
    turn, so the reference is built in the offboard process there, as before (the same arrays
    either way). ``$QUADGP_REFERENCE_WORKER`` = 1 / 0 overrides."""
    choice = os.environ.get(WORKER_ENV, "auto").strip().lower()
    if choice in ("1", "0"):
        return choice == "1"
    cores = os.cpu_count() or 1
    return cores > 1 and os.getloadavg()[0] < cores - 0.5


def spawn_if_it_pays() -> "ReferenceWorker | None":
    """The worker, started now if :func:`worker_pays` (None otherwise, or if it cannot start)."""
    if not worker_pays():
        return None
    try:
        return ReferenceWorker()
    except OSError as exc:
        print(f"offboard: no reference worker ({exc}); the reference is built in this process", file=sys.stderr)
        return None


def request(params: str, items, home, here) -> bytes:
    """One request line (see the module docstring)."""
    import numpy as np
    return (json.dumps({"params": params, "items": [list(astuple(it)) for it in items],
                        "home": None if home is None else [home.lat, home.lon, home.alt],
                        "here": [float(v) for v in np.asarray(here, float)]}) + "\n").encode()


def decode_request(line: bytes):
    """(params, items, home, here) of a request line."""
    import numpy as np
    from models.mission import Home, MissionItem
    r = json.loads(line)
    names = [f.name for f in fields(MissionItem)]
    items = [MissionItem(**dict(zip(names, row))) for row in r["items"]]
    home = None if r["home"] is None else Home(*r["home"])
    return r["params"], items, home, np.array(r["here"], dtype=float)


def encode_reference(ref) -> bytes:
    """The answer to a request that built ``ref``: header line and npz bytes."""
    import numpy as np
    arrays = {"t": ref.t, "x_ref": ref.x_ref, "u_ref": ref.u_ref}
    if ref.acc is not None:
        arrays["acc"] = ref.acc
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    head = {"ok": True, "name": ref.name, "bytes": len(data), "cpu": time.process_time(),
            "segments": [[s.kind, s.t0, s.t1, s.label] for s in ref.segments]}
    return (json.dumps(head) + "\n").encode() + data


def read_answer(stream):
    """(Reference, the worker's CPU s) of one answer on ``stream``; the worker's TrajectoryError / ValueError raised
    again; WorkerUnavailable for anything else (EOF, garbage, another error)."""
    import numpy as np
    from .trajectory import Reference, Segment, TrajectoryError
    line = stream.readline()
    try:
        head = json.loads(line)
    except ValueError as exc:
        raise WorkerUnavailable(f"reference worker: bad answer {line[:80]!r}") from exc
    if not head.get("ok"):
        cls = {"TrajectoryError": TrajectoryError, "ValueError": ValueError}.get(head.get("error"))
        if cls is None:
            raise WorkerUnavailable(f"reference worker: {head.get('error')}: {head.get('message')}")
        raise cls(head.get("message", ""))
    data = stream.read(head["bytes"])
    if len(data) != head["bytes"]:
        raise WorkerUnavailable("reference worker: answer cut short")
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    ref = Reference(t=arrays["t"], x_ref=arrays["x_ref"], u_ref=arrays["u_ref"], name=head["name"],
                    acc=arrays.get("acc"), segments=[Segment(*s) for s in head["segments"]])
    return ref, float(head.get("cpu", 0.0))


class ReferenceWorker:
    """The child process (``python -m offboard.reference.worker``); one request at a time."""

    def __init__(self):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        # stderr inherited: the reference's warnings land in the offboard process's log, as before
        self.proc = subprocess.Popen([sys.executable, "-m", "offboard.reference.worker"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env, cwd=os.getcwd())
        self._lock = threading.Lock()
        self.cpu = 0.0

    def call(self, line: bytes):
        """The Reference a request line asks for (``cpu``: the worker's CPU seconds so far)."""
        with self._lock:
            if self.proc.poll() is not None:
                raise WorkerUnavailable(f"reference worker exited with code {self.proc.returncode}")
            try:
                self.proc.stdin.write(line)
                self.proc.stdin.flush()
                ref, self.cpu = read_answer(self.proc.stdout)
                return ref
            except OSError as exc:
                raise WorkerUnavailable(f"reference worker: {exc}") from exc

    def close(self) -> None:
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except OSError:
                pass
        try:
            self.proc.wait(2.0)          # it ends at the end of its stdin
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def serve(inp, out) -> None:
    """The worker's loop: answer each request line on ``inp`` on ``out`` until EOF."""
    from models.params import load_params
    from .mission import flown_reference
    params = {}
    for line in inp:
        try:
            name, items, home, here = decode_request(line)
            if name not in params:
                params[name] = load_params(name)
            answer = encode_reference(flown_reference(items, params[name], home, here))
        except Exception as exc:  # noqa: BLE001 -- every failure is an answer; the caller decides
            answer = (json.dumps({"ok": False, "error": type(exc).__name__, "message": str(exc)}) + "\n").encode()
        out.write(answer)
        out.flush()


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the offboard process's; EOF ends us
    out = os.fdopen(os.dup(1), "wb")                 # the protocol's stream; stray prints go to stderr
    os.dup2(2, 1)
    from . import mission  # noqa: F401  -- the slow import, before the first request arrives
    serve(sys.stdin.buffer, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
