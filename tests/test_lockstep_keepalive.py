"""A lockstep SITL's keep-alive (sent on wall-clock time while it is frozen) repeats what its
streams last sent and tells the peer nothing newer: otherwise a HEARTBEAT of the frozen instant
reports an arming (or a mode change) before the 1 Hz stream does, at a tick set by how long the
peer stalled, and the offboard process, waiting for "armed", takes off at another simulated time:
the same seed, another flight (seen on a loaded machine: gp-ref 11.24 m/s seed 10 rms 30.55 mm,
29.81 mm with a 1.4 s stall of the offboard process after the arming command)."""
import socket

from pymavlink.dialects.v20 import common as mavlink

from models import px4
from sitl.app import Sitl, build_parser, load_config


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _received(sock: socket.socket) -> list:
    """The messages waiting on sock (the SITL's flushes are sent before this reads)."""
    mav = mavlink.MAVLink(None)
    out = []
    while True:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return out
        out += [m for m in (mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]


def _armed(msgs, kind="HEARTBEAT") -> list[bool]:
    return [bool(m.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED) for m in msgs if m.get_type() == kind]


def test_keepalive_repeats_the_last_streamed_heartbeat_and_odometry():
    off, gcs = _socket(), _socket()
    args = build_parser().parse_args([f"--offboard=udpout:127.0.0.1:{off.getsockname()[1]}",
                                      f"--gcs=udpout:127.0.0.1:{gcs.getsockname()[1]}",
                                      "--lockstep", "--noise=paper", "--seed=3", "--quiet"])
    sitl = Sitl(args, load_config(args))
    try:
        for _ in range(2):                 # to the first sync instant (t = 20 ms), as sitl.run does
            sitl.step_tick()
        sitl.flush()
        streamed = _received(off)
        assert _armed(streamed) == [False] and _received(gcs)
        odo = [m for m in streamed if m.get_type() == "ODOMETRY"][-1]
        # the peer's command in its turn, at the frozen instant: the vehicle arms now
        result, _ = sitl.vehicle.arm()
        assert result == px4.Result.ACCEPTED and sitl.vehicle.armed
        sitl._keepalive()                  # a wall second frozen
        sitl.flush()
        for sock in (off, gcs):
            again = _received(sock)
            assert _armed(again) == [False], "the keep-alive told of the arming before the stream did"
            rep = [m for m in again if m.get_type() == "ODOMETRY"]
            assert len(rep) == 1 and rep[0].time_usec == odo.time_usec and rep[0].x == odo.x
        while sitl.t_us < 1_000_000:       # the stream's next HEARTBEAT (1 Hz) tells of it
            sitl.step_tick()
        sitl.flush()
        assert _armed(_received(off))[-1] is True
        sitl._keepalive()                  # and a keep-alive now repeats that one
        sitl.flush()
        assert _armed(_received(off)) == [True]
    finally:
        for ep in sitl.links:
            ep.close()
        off.close()
        gcs.close()
