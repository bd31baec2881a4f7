"""`quadgp failsafe kill`: the companion is killed at random moments of OFFBOARD flights; does the
vehicle survive it?

Each flight is a real SITL + offboard process pair (tools.processes) flying the lemniscate at one
of ``--speeds``; a seeded random delay in simulated time after the vehicle enters OFFBOARD (seen
as a ground station sees it, on the SITL's GCS link), the offboard process is killed with SIGKILL
(no HOLD request, no goodbye). The SITL is left alone: its
offboard-loss handling (sitl.vehicle, docs/sitl.md "Offboard loss") must bring the vehicle down:
in lockstep it first waits ``--lockstep-timeout`` wall seconds for the dead peer, then runs on in
real time. The flights cycle through every speed x loss action (COM_OBL_RC_ACT 4 land, 3 return)
x clock (lockstep, real time) combination.

Per flight, from the SITL's truth log: the speed when the last setpoint arrived, the largest tilt
after it, tilt and vertical speed just before the touchdown, whether it ended landed and
disarmed, and the crash flag (a ground contact faster than 2 m/s or more tilted than 45 deg).
``--stale-time -1`` flies PX4's behaviour (the last setpoint until COM_OF_LOSS_T) for comparison;
``--figure FILE.png`` flies the same kills with both behaviours and plots tilt and speed after
the kill.
"""
from __future__ import annotations

import json
import math
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

DESCRIPTION = ("Kill the companion (SIGKILL the offboard process) at seeded random moments of OFFBOARD "
               "flights through real SITL + offboard processes; per flight: speed at the kill, tilt after "
               "it, tilt and vertical speed at touchdown, landed/disarmed, crash; table or JSON.")
ACTIONS = {"land": 4, "rtl": 3}
LOSS_TEXT = "offboard signal lost"
STALE_TEXT = "Offboard setpoints stale"
UPRIGHT_DEG = 90.0          # never past horizontal after the kill ...
BRAKE_TILT_DEG = 45.0       # ... and the failsafe's brake (from COM_OF_LOSS_T on) below this: upright
TOUCHDOWN_TILT_DEG = 30.0   # the acceptance bound at touchdown (issue #13)


class FailsafeError(RuntimeError):
    """A kill flight could not be run or read; the message says what to do."""


class NotKilledInOffboard(FailsafeError):
    """The vehicle left OFFBOARD before the kill moment (the offboard process ended the flight
    itself, e.g. exit 5 "did not track"): not a kill flight; counted as a failure, with the reason."""


@dataclass(frozen=True)
class KillSpec:
    """One kill flight."""
    speed: float                # m/s, peak speed of the lemniscate
    action: str                 # "land" | "rtl"
    lockstep: bool
    delay: float                # simulated s after the vehicle entered OFFBOARD before the SIGKILL
    seed: int
    stale_time: float = 0.1     # COM_OF_STALE_T (<= 0: PX4's behaviour)
    controller: str = "nominal"

    @property
    def name(self) -> str:
        clock = "ls" if self.lockstep else "rt"
        mode = "px4" if self.stale_time <= 0 else "new"
        return f"{self.speed:g}-{self.action}-{clock}-{mode}-s{self.seed}"


@dataclass
class KillResult:
    name: str
    speed: float
    action: str
    clock: str
    behaviour: str
    delay: float
    t_kill: float               # simulated s of the last setpoint
    speed_at_kill: float        # m/s, true
    tilt_at_kill: float         # deg
    max_tilt_after: float       # deg, from the kill on
    brake_tilt: float           # deg, the largest from COM_OF_LOSS_T after the kill on (HOLD, LAND, RTL)
    touchdown_tilt: float       # deg, just before the first ground contact after the kill
    touchdown_vz: float         # m/s (negative: down)
    landed_disarmed: bool
    crash: bool
    impact: dict | None
    upright: bool               # max tilt after the kill below UPRIGHT_DEG, brake tilt below BRAKE_TILT_DEG

    @property
    def ok(self) -> bool:
        return (self.upright and self.landed_disarmed and not self.crash
                and self.touchdown_tilt < TOUCHDOWN_TILT_DEG)


def tilt_deg(x: np.ndarray) -> np.ndarray:
    """Tilt of the body z axis from vertical, deg, for truth rows x (n, 13)."""
    return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x[:, 4] ** 2 + x[:, 5] ** 2), -1.0, 1.0)))


def kill_time(truth: dict, stale_time: float, loss_time: float) -> float:
    """Simulated time of the last setpoint. With the stale-setpoint hold, from the vehicle's own
    (last) event (the hold starts stale_time after it); with PX4's behaviour, the last row in OFFBOARD
    whose applied command differs from the one before (every setpoint differs; after the kill the
    last one is flown unchanged), or the offboard-loss failsafe, loss_time after it."""
    for e in reversed(truth["events"]):      # the last one: a stall before the kill may have had its own
        if stale_time > 0 and e["text"].startswith(STALE_TEXT):
            return float(e["t"]) - stale_time
    from models.px4 import OFFBOARD
    cmd = np.column_stack([truth["cmd_thrust"], truth["cmd_rates"]])
    off = (truth["mode"] == OFFBOARD.custom_mode) & truth["armed"]
    changed = np.nonzero(off[1:] & np.any(cmd[1:] != cmd[:-1], axis=1))[0]
    if stale_time <= 0 and len(changed):
        return float(truth["t"][changed[-1] + 1])
    for e in truth["events"]:
        if LOSS_TEXT in e["text"].lower():
            return float(e["t"]) - loss_time
    raise FailsafeError("the truth log holds no offboard-loss event: the kill did not happen in OFFBOARD")


def analyse(truth: dict, spec: KillSpec, loss_time: float = 1.0) -> KillResult:
    """One kill flight's numbers from its truth log (sitl.truth_log.load_truth_log)."""
    t, x = truth["t"], truth["x"]
    t_kill = kill_time(truth, spec.stale_time, loss_time)
    k = int(np.searchsorted(t, t_kill))
    k = min(max(k, 0), len(t) - 1)
    after = slice(k, len(t))
    tilt = tilt_deg(x)
    ground = np.nonzero(x[k:, 2] <= 1e-3)[0]
    if len(ground) and ground[0] > 0:
        j = k + int(ground[0]) - 1          # the last airborne row (10 ms before the contact)
        td_tilt, td_vz = float(tilt[j]), float(x[j, 9])
    else:
        td_tilt = td_vz = math.nan
    summary = truth.get("summary") or {}
    landed = bool(not truth["armed"][-1] and abs(x[-1, 2]) < 0.05)
    max_tilt = float(tilt[after].max())
    kb = min(int(np.searchsorted(t, t_kill + loss_time)), len(t) - 1)
    brake = float(tilt[kb:].max())
    return KillResult(
        name=spec.name, speed=spec.speed, action=spec.action, clock="lockstep" if spec.lockstep else "real time",
        behaviour="PX4 (last setpoint)" if spec.stale_time <= 0 else f"level hold after {spec.stale_time:g} s",
        delay=spec.delay, t_kill=t_kill, speed_at_kill=float(np.linalg.norm(x[k, 7:10])), tilt_at_kill=float(tilt[k]),
        max_tilt_after=max_tilt, brake_tilt=brake, touchdown_tilt=td_tilt, touchdown_vz=td_vz, landed_disarmed=landed,
        crash=bool(summary.get("crash")), impact=summary.get("impact"),
        upright=max_tilt < UPRIGHT_DEG and brake < BRAKE_TILT_DEG)


def plan(flights: int, speeds: list[float], actions: list[str], real_time: int, seed: int,
         delays: tuple[float, float], rt_delays: tuple[float, float], stale_time: float,
         controller: str) -> list[KillSpec]:
    """The flights: every speed x action combination in turn; the last ``real_time`` of them in
    real time, the others in lockstep; kill delays drawn from the seeded generator."""
    rng = np.random.default_rng(seed)
    combos = [(v, a) for a in actions for v in speeds]
    out = []
    for i in range(flights):
        v, a = combos[i % len(combos)]
        lockstep = i < flights - real_time
        lo, hi = delays if lockstep else rt_delays
        out.append(KillSpec(v, a, lockstep, round(float(rng.uniform(lo, hi)), 3), seed + i, stale_time, controller))
    return out


class GcsWatch:
    """A ground station on the SITL's GCS port: its HEARTBEAT once a wall second (so the SITL binds
    the link to it), the vehicle's simulated time (ODOMETRY) and mode (HEARTBEAT)."""

    def __init__(self, port: int):
        import os
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                               dialect="common")
        self.t = 0.0
        self.custom_mode: int | None = None
        self.t_offboard: float | None = None     # simulated s at which OFFBOARD was first seen
        self._beat = 0.0

    def poll(self, wait: float = 0.02) -> None:
        from models.px4 import OFFBOARD
        now = time.monotonic()
        if now - self._beat >= 1.0 and self.custom_mode is not None:    # the vehicle's address is known
            self._beat = now
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)      # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
        self.conn.select(wait)
        while (m := self.conn.recv_msg()) is not None:
            kind = m.get_type()
            if kind == "ODOMETRY":
                self.t = max(self.t, m.time_usec * 1e-6)
            elif kind == "HEARTBEAT" and m.get_srcSystem() == 1:
                self.custom_mode = int(m.custom_mode)
                if self.custom_mode == OFFBOARD.custom_mode and self.t_offboard is None:
                    self.t_offboard = self.t

    def close(self) -> None:
        self.conn.close()


def fly_kill(spec: KillSpec, out: Path, hold_time: float = 5.0, rtl_alt: float = 10.0,
             lockstep_timeout: float = 1.0, speed_after: float = 1.0, timeout: float = 240.0) -> KillResult:
    """Fly one kill flight into out/<name>; its result."""
    from sitl.truth_log import load_truth_log
    from tools.fly_cmd import FlightSetup, open_flight
    sitl_args = ["--param", f"COM_OBL_RC_ACT={ACTIONS[spec.action]}", "--param", f"COM_FAIL_ACT_T={hold_time:g}",
                 "--param", f"COM_OF_STALE_T={spec.stale_time:g}", "--param", f"RTL_RETURN_ALT={rtl_alt:g}"]
    if spec.lockstep:
        sitl_args += ["--lockstep-timeout", f"{lockstep_timeout:g}", "--speed", f"{speed_after:g}"]
    from tools.processes import free_udp_port
    gcs_port = free_udp_port()
    setup = FlightSetup(out=out / spec.name, max_speed=spec.speed, controller=spec.controller, seed=spec.seed,
                        lockstep=spec.lockstep, sitl_args=sitl_args, timeout=timeout, gcs_port=gcs_port)
    flight, _ = open_flight(setup)
    gcs = GcsWatch(gcs_port)
    try:
        with flight:
            flight.start()
            _kill_when_due(flight, gcs, spec, time.monotonic() + timeout)
    finally:
        gcs.close()
    return analyse(load_truth_log(flight.paths.truth), spec)


def _kill_when_due(flight, gcs: GcsWatch, spec: KillSpec, end: float) -> None:
    """SIGKILL the offboard process spec.delay simulated seconds into OFFBOARD; then wait (bounded)
    until the SITL says it disarmed."""
    from models.px4 import OFFBOARD
    log = flight.paths.offboard_log
    while gcs.t_offboard is None or gcs.t < gcs.t_offboard + spec.delay:
        gcs.poll()
        if gcs.t_offboard is not None and gcs.custom_mode != OFFBOARD.custom_mode:
            ended = [ln for ln in log.read_text(errors="replace").splitlines() if "flight ended early" in ln]
            raise NotKilledInOffboard(f"{spec.name}: the vehicle left OFFBOARD before the kill moment "
                                      f"({ended[-1].strip() if ended else 'see ' + str(log)})")
        if flight.offboard.poll() is not None:
            raise NotKilledInOffboard(f"{spec.name}: the offboard process ended (exit {flight.offboard.returncode}) "
                                      f"before the kill (OFFBOARD + {spec.delay:g} s); see {log}")
        if time.monotonic() > end:
            raise FailsafeError(f"{spec.name}: the kill moment was not reached in time; see {log}")
    flight.offboard.send_signal(signal.SIGKILL)
    flight.offboard.wait(10)
    sitl_log = flight.paths.sitl_log
    while "Disarmed" not in sitl_log.read_text(errors="replace"):
        gcs.poll(0.1)
        if flight.sitl.poll() is not None:
            raise FailsafeError(f"{spec.name}: the SITL ended; see {sitl_log}")
        if time.monotonic() > end:
            break        # judged as it is: not disarmed


def trace(truth_path: Path, spec: KillSpec, span: float = 8.0) -> dict:
    """Tilt, speed and height against time since the kill (for the figure)."""
    from sitl.truth_log import load_truth_log
    tr = load_truth_log(truth_path)
    t0 = kill_time(tr, spec.stale_time, 1.0)
    m = (tr["t"] >= t0 - 0.2) & (tr["t"] <= t0 + span)
    x = tr["x"][m]
    return {"t": tr["t"][m] - t0, "tilt": tilt_deg(x), "speed": np.linalg.norm(x[:, 7:10], axis=1), "z": x[:, 2]}


def figure(pairs: list[tuple[KillSpec, dict]], path: Path) -> Path:
    """Tilt, speed and height after the kill: the level hold against PX4's behaviour."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for spec, tr in pairs:
        px4 = spec.stale_time <= 0
        style = dict(color="tab:red" if px4 else "tab:blue", alpha=0.8, lw=1.2)
        label = f"{'PX4: last setpoint until COM_OF_LOSS_T' if px4 else 'quadgp: level hold after 0.1 s'}"
        for ax, key in zip(axes, ("tilt", "speed", "z")):
            ax.plot(tr["t"], tr[key], label=label, **style)
    for ax, lab in zip(axes, ("tilt (deg)", "speed (m/s)", "height (m)")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.axvline(1.0, color="k", lw=0.8, ls=":")
    axes[0].axhline(TOUCHDOWN_TILT_DEG, color="gray", lw=0.8, ls="--")
    h, lab = axes[0].get_legend_handles_labels()
    uniq = dict(zip(lab, h))
    axes[0].legend(uniq.values(), uniq.keys(), loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time after the last setpoint (s); dotted: COM_OF_LOSS_T (1 s), the failsafe's HOLD")
    axes[0].set_title("Companion killed in OFFBOARD (SIGKILL), lemniscate, seeded kills")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# -- command line ------------------------------------------------------------------------------
def _floats(text: str, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        vals = []
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise FailsafeError(f"{what} {text!r}: give comma-separated positive numbers")
    return vals


def configure(p) -> None:
    sub = p.add_subparsers(dest="what", metavar="kill", required=True)
    k = sub.add_parser("kill", help="the kill campaign", description=DESCRIPTION)
    k.add_argument("--flights", type=int, default=12, help="number of kill flights (>= 1)")
    k.add_argument("--real-time", type=int, default=4, metavar="N", help="how many of them run in real time")
    k.add_argument("--speeds", default="5,8,11.24", help="lemniscate peak speeds, m/s, comma-separated")
    k.add_argument("--actions", default="land,rtl", help="offboard-loss actions: land (COM_OBL_RC_ACT 4), rtl (3)")
    k.add_argument("--seed", type=int, default=0, help="seed of the kill moments (and of the flights' noise)")
    k.add_argument("--delay", default="6,14", metavar="LO,HI",
                   help="lockstep flights: kill uniformly this many simulated s after the vehicle enters OFFBOARD "
                        "(the lemniscate runs about 6..14 s in)")
    k.add_argument("--rt-delay", default="6,14", metavar="LO,HI", help="the same for the real-time flights")
    k.add_argument("--stale-time", type=float, default=0.1,
                   help="COM_OF_STALE_T, s; <= 0 flies PX4's behaviour (the last setpoint until COM_OF_LOSS_T)")
    k.add_argument("--hold-time", type=float, default=5.0, help="COM_FAIL_ACT_T: HOLD before the loss action, s")
    k.add_argument("--rtl-alt", type=float, default=10.0, help="RTL_RETURN_ALT for the return flights, m")
    k.add_argument("--speed-after", type=float, default=1.0,
                   help="lockstep flights: real-time factor of the SITL once its peer is gone")
    k.add_argument("--controller", choices=("nominal", "gp-ref"), default="nominal", help="the offboard MPC")
    k.add_argument("--out", metavar="DIR", default=None, help="flight folders (default flights/kill-<UTC time>)")
    k.add_argument("--figure", metavar="FILE.png", default=None,
                   help="also fly the lockstep kills with PX4's behaviour and plot both (tilt, speed, height)")
    k.add_argument("--json", action="store_true", help="print the results as JSON")


def campaign(specs: list[KillSpec], out: Path, failures: list | None = None, **fly_kw) -> list[KillResult]:
    """Fly the kill flights; those that left OFFBOARD before their kill go to ``failures`` (name,
    reason) when given, else raise."""
    results = []
    for spec in specs:
        try:
            r = fly_kill(spec, out, **fly_kw)
        except NotKilledInOffboard as exc:
            if failures is None:
                raise
            failures.append({"name": spec.name, "reason": str(exc)})
            print(f"  {exc}", file=sys.stderr)
            continue
        results.append(r)
        print(f"  {r.name}: speed {r.speed_at_kill:.1f} m/s at the kill, max tilt {r.max_tilt_after:.0f} deg, "
              f"touchdown tilt {r.touchdown_tilt:.0f} deg, {'crash' if r.crash else 'no crash'}", file=sys.stderr)
    return results


def print_table(results: list[KillResult]) -> None:
    head = (f"{'flight':28s} {'clock':9s} {'kill@':>6s} {'v_kill':>6s} {'tilt_k':>6s} {'tilt_max':>8s} {'brake':>5s} "
            f"{'td_tilt':>7s} {'td_vz':>6s} {'landed':>6s} {'crash':>5s} {'ok':>3s}")
    print(head)
    for r in results:
        print(f"{r.name:28s} {r.clock[:9]:9s} {r.t_kill:6.2f} {r.speed_at_kill:6.2f} {r.tilt_at_kill:6.1f} "
              f"{r.max_tilt_after:8.1f} {r.brake_tilt:5.1f} "
              f"{r.touchdown_tilt:7.1f} {r.touchdown_vz:6.2f} {str(r.landed_disarmed):>6s} {str(r.crash):>5s} "
              f"{'yes' if r.ok else 'NO':>3s}")
    n_ok = sum(r.ok for r in results)
    print(f"{n_ok} of {len(results)} flights braked upright (tilt after the kill < {UPRIGHT_DEG:g} deg, during "
          f"the failsafe's brake < {BRAKE_TILT_DEG:g} deg), touched down below {TOUCHDOWN_TILT_DEG:g} deg without "
          "a crash and ended disarmed")


def run(args) -> int:
    try:
        if args.flights < 1 or not 0 <= args.real_time <= args.flights:
            raise FailsafeError("--flights must be >= 1 and --real-time between 0 and --flights")
        actions = [a.strip() for a in args.actions.split(",") if a.strip()]
        if not actions or any(a not in ACTIONS for a in actions):
            raise FailsafeError(f"--actions {args.actions!r}: use land and/or rtl")
        lo, hi = _floats(args.delay, "--delay")[:2] if "," in args.delay else (0, 0)
        rlo, rhi = _floats(args.rt_delay, "--rt-delay")[:2] if "," in args.rt_delay else (0, 0)
        if not (0 < lo <= hi and 0 < rlo <= rhi):
            raise FailsafeError("--delay and --rt-delay take LO,HI with 0 < LO <= HI")
        out = Path(args.out) if args.out else Path("flights") / time.strftime("kill-%Y%m%d-%H%M%S", time.gmtime())
        specs = plan(args.flights, _floats(args.speeds, "--speeds"), actions, args.real_time, args.seed,
                     (lo, hi), (rlo, rhi), args.stale_time, args.controller)
        kw = dict(hold_time=args.hold_time, rtl_alt=args.rtl_alt, speed_after=args.speed_after)
        failures: list[dict] = []
        results = campaign(specs, out, failures, **kw)
        fig, px4 = None, []
        if args.figure:
            pairs = []
            twins = [KillSpec(s.speed, s.action, s.lockstep, s.delay, s.seed, -1.0, s.controller)
                     for s in specs if s.lockstep]
            px4 = campaign(twins, out, [], **kw)
            for s in [s for s in specs if s.lockstep] + twins:
                pairs.append((s, trace(out / s.name / "truth.npz", s)))
            fig = str(figure(pairs, Path(args.figure)))
    except FailsafeError as exc:
        print(f"quadgp failsafe: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 -- a process problem: say which and where
        from tools.processes import ProcessError
        if isinstance(exc, ProcessError):
            print(f"quadgp failsafe: {exc}", file=sys.stderr)
            return 1
        raise
    if args.json:
        print(json.dumps({"flights": [dict(asdict(r), ok=r.ok) for r in results], "figure": fig,
                          "all_ok": all(r.ok for r in results) and not failures, "not_killed": failures,
                          "px4_flights": [dict(asdict(r), ok=r.ok) for r in px4]}, default=float))
    else:
        print_table(results)
        for f in failures:
            print(f"NOT A KILL IN OFFBOARD: {f['reason']}")
        if fig:
            print("\nthe same lockstep kills with PX4's behaviour (COM_OF_STALE_T = -1), for the figure:")
            print_table(px4)
            print(f"figure {fig}")
    return 0 if all(r.ok for r in results) and not failures else 1
