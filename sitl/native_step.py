"""The native backend's physics steps compiled: sitl/native_step.c, built with gcc once and cached.

What runs in C is exactly what ``Simulator.step`` does per physics step on the native backend (rate
controller + mixer when due, motor lag, drag, rigid body RK4 + ground), as the same floating-point
operations in the same order as sitl/rate_controller.py, motors.py, aero.py and physics.py, so the
two paths give the same numbers (tests/test_native_step.py checks a flight-like sequence with
ground contacts). The C code holds no vehicle constant: ``struct params`` is filled here from the
Python objects (NativeFDM, MotorModel, Mixer, AeroModel), which derive everything from the one
VehicleParams of the TOML set, the one the CasADi model uses.

The state of record stays in the Python objects (``NativeFDM.state``, ``on_ground``, ``contact``,
``MotorModel.state``/``command``): each ``run`` copies them in, steps, and copies them back, so
every reader (truth log, tests, resets, rotor commands) is unchanged and the two paths can be
mixed step by step. Why: a 100 Hz tick is 10 physics steps, about 0.45 ms of Python; the same in
C is a few microseconds plus the copies.

Choice of path: ``[native] step`` in sitl/simulator.toml ("compiled" or "python"), or
``Simulator(native_step=...)``. Built with ``-O2 -ffp-contract=off`` (no fused multiply-adds, no
fast-math: every operation rounds as in Python), by models.cbuild (cached by a hash of the source
and flags). Without gcc the Simulator says so once on stderr and runs
the Python step (see sitl/simulator.py).
"""
from __future__ import annotations

import ctypes as C
import itertools
import struct
from pathlib import Path

from models.cbuild import CompileError, gcc_shared

SOURCE = Path(__file__).with_name("native_step.c")
FLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math")
STEPS = ("compiled", "python")


def build(source: str | None = None, flags: tuple[str, ...] = FLAGS, cache: Path | None = None) -> Path:
    """The shared library of the C step, compiled on first use and cached by a hash of the source."""
    so, _ = gcc_shared(SOURCE.read_text() if source is None else source, "native_step", flags, cache=cache)
    return so


D3, D4 = C.c_double * 3, C.c_double * 4


class Params(C.Structure):
    """struct params of native_step.c."""
    _fields_ = [("dt", C.c_double), ("mass", C.c_double), ("inv_mass", C.c_double), ("gravity", C.c_double),
                ("J", D3), ("tau_rows", D4 * 3), ("mix_cols", D4 * 4), ("t_max", C.c_double), ("gains", D3),
                ("k_f", C.c_double), ("cmd_lo", C.c_double), ("cmd_hi", C.c_double),
                ("a_up", C.c_double), ("a_down", C.c_double), ("c_d", C.c_double), ("c_r", C.c_double),
                ("lin", D3), ("quad", D3), ("rotors", D3 * 4),
                ("has_speed", C.c_int), ("use_aero", C.c_int), ("has_rotor_drag", C.c_int),
                ("has_body_drag", C.c_int), ("rc_every", C.c_int)]


class State(C.Structure):
    """struct state of native_step.c."""
    _fields_ = [("x", C.c_double * 13), ("motor", D4), ("command", D4), ("thrust_cmd", C.c_double),
                ("rates_cmd", D3), ("contact", D3), ("k", C.c_long),
                ("on_ground", C.c_int), ("has_contact", C.c_int), ("rates_mode", C.c_int)]


# The doubles at the start of struct state, copied with one struct call each way (a field-by-field
# ctypes copy cost several times the ten C steps): x, motor, command, thrust_cmd, rates_cmd (in);
# the same and contact (out).
COPY_IN, COPY_OUT = struct.Struct("=25d"), struct.Struct("=28d")
assert State.contact.offset == COPY_IN.size and State.k.offset >= COPY_OUT.size

_LIBS: dict[Path, C.CDLL] = {}


def _load(so: Path):
    if so not in _LIBS:
        lib = C.CDLL(str(so))
        lib.quadgp_native_steps.argtypes = [C.POINTER(Params), C.POINTER(State), C.c_int, C.c_void_p]
        lib.quadgp_native_steps.restype = C.c_int
        _LIBS[so] = lib
    return _LIBS[so].quadgp_native_steps


class NativeStep:
    """Runs n native physics steps in C on the state of the given Python objects."""

    def __init__(self, fdm, motors, rate_controller, aero, rc_every: int, use_aero: bool):
        self._fn = _load(build())
        self.fdm, self.motors = fdm, motors
        self._p = p = Params()
        prm = fdm.params
        p.dt, p.mass, p.inv_mass, p.gravity = fdm.dt, prm.mass, fdm.inv_mass, prm.gravity
        p.J[:] = list(rate_controller.inertia)
        for r, row in enumerate(fdm.tau_rows):
            p.tau_rows[r][:] = list(row)
        for j, col in enumerate(rate_controller.mixer.columns):
            p.mix_cols[j][:] = list(col)
        p.t_max = rate_controller.mixer.t_max
        g = rate_controller.gains
        p.gains[:] = [g.kx, g.ky, g.kz]
        p.k_f, p.cmd_lo, p.cmd_hi = motors.k_f, motors.lo, motors.hi
        p.a_up, p.a_down = motors.alpha_up, motors.alpha_down
        p.c_d, p.c_r = aero.c_d, aero.c_r
        p.lin[:], p.quad[:] = list(aero.lin), list(aero.quad)
        for i, r in enumerate(aero.rotors):
            p.rotors[i][:] = list(r)
        p.has_speed, p.use_aero = motors.has_speed, use_aero
        p.has_rotor_drag, p.has_body_drag = aero.has_rotor_drag, aero.has_body_drag
        p.rc_every = rc_every
        self._s = State()
        self.failed_after = 0        # steps done by a run that then raised
        self._pp, self._sp = C.byref(p), C.byref(self._s)

    def run(self, k: int, n: int, rates_mode: bool, thrust_cmd: float, rates_cmd, winds=None) -> int:
        """Steps k .. k+n-1 (fewer if a ground contact is recorded: the caller judges it at once);
        winds: one world wind vector per step, or None for still air. Returns the steps done."""
        s, fdm, motors = self._s, self.fdm, self.motors
        COPY_IN.pack_into(s, 0, *fdm.state, *motors.state, *motors.command, thrust_cmd, *rates_cmd)
        s.k, s.on_ground, s.rates_mode = k, fdm.on_ground, rates_mode
        c = fdm.contact
        s.has_contact = c is not None
        if c is not None:
            s.contact[:] = c
        wind = None
        if winds is not None:
            wind = (C.c_double * (3 * n))(*itertools.chain.from_iterable(winds[:n]))
        done = self._fn(self._pp, self._sp, n, wind)
        out = COPY_OUT.unpack_from(s, 0)
        fdm.state = list(out[0:13])
        motors.state[:] = out[13:17]
        motors.command = list(out[17:21])
        fdm.on_ground = bool(s.on_ground)
        fdm.contact = out[25:28] if s.has_contact else None
        if done < 0:
            # as the Python path: the steps before the bad command stand, that one raises
            self.failed_after = s.k - k
            raise ValueError(f"need 4 finite rotor thrusts: the rate controller gave NaN at step {s.k}")
        return done
