"""`python -m sitl` / `quadgp sitl`: the simulated quadrotor as a PX4-like MAVLink vehicle.

One thread, one loop, deterministic in lockstep: poll both links (non-blocking), let the clock
say how far simulated time may run, advance the simulator one sensor tick at a time, let the
vehicle decide the command, emit the telemetry that fell due, log the truth. When time may not
run on, wait in select() on the sockets, so the links are served while the simulation is frozen.
"""
from __future__ import annotations

import argparse
import gc
import hashlib
import json
import math
import os
import select
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from models import px4
from models.codeid import code_digest
from models.mission import Home
from models.params import ParamsError, available_params, load_params
from models.px4 import LandedState, Severity

from . import link as wire
from .clock import LockstepClock, RealTimeClock, StageTimes
from .commands import CommandHandler
from .link import Endpoint, LinkError, SetpointError, mavlink as mav
from .mission_progress import MissionProgress
from .mission_protocol import MissionServer
from .parameters import ParameterError, ParameterProtocol, ParameterStore
from .position_controller import PositionController
from .sensors import NoiseConfig
from .simulator import FDMS, Simulator
from .telemetry import Snapshot, StreamError, Telemetry, VehicleStatus
from .truth_log import TruthLog
from .vehicle import Vehicle

SETTINGS_FILE = Path(__file__).with_name("settings.toml")
DESCRIPTION = ("Run the simulated quadrotor as a PX4-like MAVLink 2 vehicle on UDP (system 1, component 1): "
               "point MAVProxy, MAVSDK or a pymavlink script at the ground-station or offboard link and fly.")
MAX_ACK_LEAD_US = 10_000_000   # an ack further than this ahead of the simulation is garbage, not a peer
KEEPALIVE_WALL_S = 1.0          # frozen in lockstep: repeat HEARTBEAT + ODOMETRY this often (late peers)


class SitlError(Exception):
    """A problem with the options or settings, explained so the user can fix it."""


# -- options ----------------------------------------------------------------------------------
def _wind_config(args):
    """--wind and --gusts as a sitl.wind.WindConfig (None: calm air)."""
    if not (args.wind or args.gusts):
        return None
    from .wind import WindConfig
    if not (math.isfinite(args.gusts) and args.gusts >= 0):
        raise SitlError(f"--gusts must be a standard deviation >= 0 in m/s, got {args.gusts}")
    return WindConfig(mean=tuple(_floats(args.wind, 3, "--wind")) if args.wind else (0.0, 0.0, 0.0),
                      gust_sigma=(args.gusts,) * 3)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--settings", default=str(SETTINGS_FILE), help="TOML file with the defaults below (links, home, clock, streams)")
    g = p.add_argument_group("vehicle")
    g.add_argument("--vehicle", default="hummingbird",
                   help=f"vehicle parameter set: a bundled name ({', '.join(available_params())}) or a TOML path")
    g.add_argument("--fdm", choices=FDMS, default="native", help="flight dynamics backend")
    g.add_argument("--noise", choices=("paper", "off"), default="paper",
                   help="measurement noise preset (the SIM_*_NOISE parameters change it at run time)")
    g.add_argument("--no-drag", action="store_true", help="switch off rotor and body drag")
    g.add_argument("--wind", metavar="E,N,U", default=None, help="constant wind, m/s, world ENU (default: none)")
    g.add_argument("--gusts", type=float, default=0.0, metavar="SIGMA",
                   help="Gauss-Markov gusts on top of --wind: standard deviation per axis, m/s (sitl/wind.py)")
    g.add_argument("--physics-rate", type=int, default=None, help="physics steps per second (default sitl/simulator.toml)")
    g.add_argument("--sensor-rate", type=int, default=None, help="measurements (and ODOMETRY) per second (default sitl/simulator.toml)")
    g.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (and wind): same seed, same flight")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a vehicle parameter at start (repeatable), e.g. COM_OF_LOSS_T=0.5")
    g = p.add_argument_group("home (GLOBAL_POSITION_INT, HOME_POSITION, global mission items)")
    g.add_argument("--home", metavar="LAT,LON,ALT", default=None, help="home latitude, longitude (deg) and altitude (m AMSL)")
    g = p.add_argument_group("links (pymavlink connection strings: udpout:HOST:PORT or udpin:HOST:PORT)")
    g.add_argument("--offboard", default=None, help="offboard/API link (default udpout:127.0.0.1:14540)")
    g.add_argument("--gcs", default=None, help="ground-station link (default udpout:127.0.0.1:14550)")
    g.add_argument("--partner-timeout", type=float, default=None, metavar="S",
                   help="wall seconds of silence after which a link's partner loses it (default 5; docs/sitl.md)")
    g.add_argument("--signing-key", metavar="FILE", default=None,
                   help="accept only MAVLink 2 messages signed with this key (HEARTBEAT excepted); "
                        "FILE holds 64 hex digits, 32 raw bytes, or a passphrase (key = SHA-256 of it, as MAVProxy)")
    g = p.add_argument_group("clock")
    g.add_argument("--speed", type=float, default=None, help="real-time factor (default 1)")
    g.add_argument("--lockstep", action="store_true",
                   help="simulated time runs only as far as the offboard peer acknowledges (docs/interfaces.md)")
    g.add_argument("--lockstep-period-ms", type=int, default=None, help="lockstep period P, ms (default 20)")
    g.add_argument("--lockstep-timeout", type=float, default=None,
                   help="wall seconds without an ack before running on in real time (default 2)")
    g.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds (default: run until SIGINT/SIGTERM)")
    g = p.add_argument_group("output")
    g.add_argument("--truth-log", metavar="FILE.npz", default=None, help="write the ground-truth log here at shutdown (docs/logs.md)")
    g.add_argument("--quiet", action="store_true", help="no status lines on stderr")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sitl", description=DESCRIPTION,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    configure(p)
    return p


@dataclass(frozen=True)
class Config:
    offboard: str
    gcs: str
    partner_timeout_s: float
    home: Home
    speed: float
    lockstep: bool
    period_us: int
    timeout_s: float
    streams: dict
    truth_rate: int


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise SitlError(f"{what} {text!r}: give {n} comma-separated numbers")
    return vals


def load_config(args) -> Config:
    try:
        s = tomllib.loads(Path(args.settings).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SitlError(f"settings {args.settings}: {exc}") from exc
    try:
        h = s["home"]
        home = Home(float(h["lat"]), float(h["lon"]), float(h["alt"]))
        if args.home:
            home = Home(*_floats(args.home, 3, "--home"))
        if not (-90 <= home.lat <= 90 and -180 <= home.lon <= 180):
            raise SitlError(f"home {home}: latitude must be in -90..90 and longitude in -180..180")
        c = s["clock"]
        partner_timeout = float(args.partner_timeout if args.partner_timeout is not None
                                else s["links"]["partner_timeout_s"])
        if not partner_timeout > 0:
            raise SitlError(f"partner timeout {partner_timeout:g} s: give a positive number of seconds")
        return Config(
            offboard=args.offboard or s["links"]["offboard"],
            gcs=args.gcs or s["links"]["gcs"],
            partner_timeout_s=partner_timeout,
            home=home,
            speed=float(args.speed if args.speed is not None else c["speed"]),
            lockstep=bool(args.lockstep),
            period_us=1000 * int(args.lockstep_period_ms or c["lockstep_period_ms"]),
            timeout_s=float(args.lockstep_timeout if args.lockstep_timeout is not None else c["lockstep_timeout_s"]),
            streams=dict(s["streams"]),
            truth_rate=int(s["truth_log"]["rate"]),
        )
    except KeyError as exc:
        raise SitlError(f"settings {args.settings}: missing {exc}; see {SETTINGS_FILE}") from exc


def read_signing_key(path: str) -> bytes:
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise SitlError(f"--signing-key {path}: {exc}") from exc
    text = raw.strip()
    try:
        if len(text) == 64:
            return bytes.fromhex(text.decode("ascii"))
    except (ValueError, UnicodeDecodeError):
        pass
    if len(raw) == 32:
        return raw
    if not text:
        raise SitlError(f"--signing-key {path}: the file is empty")
    return hashlib.sha256(text).digest()


def landed_state(v: Vehicle) -> LandedState:
    """EXTENDED_SYS_STATE.landed_state as PX4 reports it."""
    if v.landed:
        return LandedState.ON_GROUND
    if v.mode == px4.TAKEOFF:
        return LandedState.TAKEOFF
    if v.mode == px4.LAND or v.nav.landing:
        return LandedState.LANDING
    return LandedState.IN_AIR


def stats_line(t_us: int, v: Vehicle, links) -> str:
    """The counters printed at shutdown."""
    parts = [f"t={t_us / 1e6:.3f}s", f"setpoints {v.setpoints_accepted} accepted / {v.setpoints_rejected} rejected"]
    for ep in links:
        s = ep.stats
        parts.append(f"{ep.name}: {s.messages} msgs, {s.bad} bad, {s.unknown} unknown, "
                     f"{s.rejected_unsigned} unsigned/badly signed dropped, "
                     f"{s.extra.get('handler_errors', 0)} handler errors, "
                     f"{s.strangers} stranger datagrams and {s.unclaimed} unclaimed msgs dropped, "
                     f"partner {'%s:%d' % ep.partner if ep.partner else 'none'}")
    return "; ".join(parts)


def vehicle_status(sitl: "Sitl") -> VehicleStatus:
    """What the streams report about the vehicle now (telemetry.VehicleStatus)."""
    v = sitl.vehicle
    state, mode = sitl.progress.mission_state() or v.nav.mission_state()
    n_items = sitl.missions.count(0)
    out = v.output
    return VehicleStatus(
        armed=v.armed, custom_mode=v.mode.custom_mode,
        system_status=(mav.MAV_STATE_EMERGENCY if v.fs.emergency else mav.MAV_STATE_CRITICAL if v.failsafe is not None
                       else mav.MAV_STATE_ACTIVE if v.armed else mav.MAV_STATE_STANDBY),
        landed_state=landed_state(v),
        healthy=v.healthy,
        mission_seq=sitl.missions.current_seq, mission_total=n_items if n_items else 65535,
        mission_state=state, mission_mode=mode,
        target=wire.attitude_target_fields(sitl.t_us, out.thrust, out.rates, sitl.params.max_collective_thrust),
        plan_ids=tuple(sitl.missions.plan_id(t) for t in (0, 1, 2)),
    )


def log_truth(sitl: "Sitl") -> None:
    """The truth-log row of the tick just run (nothing has changed since: the simulator, the
    vehicle and its output stand until the next serve or tick)."""
    if sitl.truth is not None:
        v = sitl.vehicle
        out = v.output
        sitl.truth.tick(sitl.t_us / 1e6, sitl.sim.truth, out.thrust, out.rates, v.mode.custom_mode, v.armed)


# -- the process ------------------------------------------------------------------------------
class KeepaliveTelemetry(Telemetry):
    """Telemetry that remembers, per link, the snapshot of the HEARTBEAT and ODOMETRY it sent last:
    the lockstep keep-alive (``Sitl._keepalive``) repeats exactly those. A keep-alive goes out on
    wall-clock time, so it must tell the peer nothing its streams have not: a HEARTBEAT of the
    frozen instant carries an arming or a mode change that the 1 Hz stream reports only at its
    next due tick, and the offboard process, waiting for "armed" (offboard.app ``_arm``), then took
    off at a tick set by how long the SITL happened to be frozen (a stalled peer on a loaded
    machine): a different flight of the same seed."""

    REPEATED = (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_ODOMETRY)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.last_sent: dict[tuple[int, int], Snapshot] = {}

    def send(self, link: Endpoint, msg_id: int, snap: Snapshot) -> bool:
        sent = super().send(link, msg_id, snap)
        if sent and msg_id in self.REPEATED:
            self.last_sent[(id(link), msg_id)] = snap     # its status, if read, was built in the send
        return sent

    def repeat(self, link: Endpoint, now: Snapshot) -> None:
        """HEARTBEAT and ODOMETRY as ``link`` was last sent them (this instant's if never)."""
        for msg_id in self.REPEATED:
            self.send(link, msg_id, self.last_sent.get((id(link), msg_id), now))


def send_passed_on(gcs: Endpoint, passed_on: list) -> None:
    """Payload mission items: the COMMAND_LONG their component (camera, gimbal, ...) would get,
    on the ground-station link, as PX4 forwards them."""
    for c in passed_on:
        gcs.send(gcs.mav.command_long_encode(wire.SYSID, c.target_component, c.command, 0, *c.params))
    passed_on.clear()


class Sitl:
    def __init__(self, args, cfg: Config):
        self.args, self.cfg = args, cfg
        self.quiet = args.quiet
        try:
            params = load_params(args.vehicle)
        except ParamsError as exc:
            raise SitlError(str(exc)) from exc
        wind = _wind_config(args)
        try:
            self.sim = Simulator(params, fdm=args.fdm, physics_rate=args.physics_rate, sensor_rate=args.sensor_rate,
                                 noise=args.noise, drag=not args.no_drag, wind=wind, seed=args.seed)
        except ValueError as exc:
            raise SitlError(f"simulator: {exc}") from exc
        self.params = params
        self.sensor_rate = self.sim.sensor_rate
        self.tick_us = 1_000_000 // self.sensor_rate
        if 1_000_000 % self.sensor_rate:
            raise SitlError(f"sensor rate {self.sensor_rate} Hz: use a rate whose period is a whole number of us")
        if cfg.lockstep and cfg.period_us % self.tick_us:
            raise SitlError(f"lockstep period {cfg.period_us // 1000} ms must be a multiple of the sensor period "
                            f"{self.tick_us / 1000:g} ms")
        if self.sensor_rate % cfg.truth_rate:
            raise SitlError(f"truth_log rate {cfg.truth_rate} Hz must divide the sensor rate {self.sensor_rate} Hz")
        self.store = ParameterStore()
        self._init_parameters(args)
        key = read_signing_key(args.signing_key) if args.signing_key else None
        try:
            self.offboard = Endpoint("offboard", cfg.offboard, key, cfg.partner_timeout_s)
            # deferred: its frames are made at the flush, after the offboard link's have left
            self.gcs = Endpoint("gcs", cfg.gcs, key, cfg.partner_timeout_s, deferred=True)
        except LinkError as exc:
            raise SitlError(str(exc)) from exc
        self.links = [self.offboard, self.gcs]
        self.missions = MissionServer(sysid=wire.SYSID, compid=wire.COMPID, clock=time.monotonic)
        self.vehicle = Vehicle(params, self.store, self.missions, cfg.home, PositionController(params))
        self.missions.on_change = self._mission_changed
        self.progress = MissionProgress(self.missions, cfg.home, self.store)   # progress in OFFBOARD
        self.vehicle.fs.use_wall_clock(time.monotonic, cfg.speed)   # stale setpoints: not a catch-up burst
        self.missions.on_set_current = self.vehicle.nav.on_mission_set_current
        try:
            self.telemetry = KeepaliveTelemetry(self.links, cfg.streams, self.sensor_rate, cfg.home)
        except StreamError as exc:
            raise SitlError(f"settings [streams]: {exc}") from exc
        self.commands = CommandHandler(self.vehicle, self.telemetry, self.missions, self.snapshot)
        self.param_protocol = ParameterProtocol(self.store)
        self.clock = (LockstepClock(cfg.period_us, cfg.timeout_s, cfg.speed) if cfg.lockstep
                      else RealTimeClock(cfg.speed))
        self.truth = TruthLog(args.truth_log, self.sensor_rate // cfg.truth_rate) if args.truth_log else None
        self.t_us = 0
        self.meas = None
        self.ws = None
        self.stop = False
        self._motors_on = None
        self._last_emit_wall = time.monotonic()
        self._bad_acks = 0
        self._notified: dict[str, int] = {}

    def _init_parameters(self, args) -> None:
        n = self.sim.noise
        for name, v in (("SIM_POS_NOISE", n.position), ("SIM_ATT_NOISE", n.attitude),
                        ("SIM_VEL_NOISE", n.velocity), ("SIM_RATE_NOISE", n.rate)):
            self.store.set(name, v)
        for item in args.param:
            name, _, value = item.partition("=")
            try:
                self.store.set(name.strip(), float(value))
            except (ParameterError, ValueError) as exc:
                known = ", ".join(p.name for p in self.store.all())
                raise SitlError(f"--param {item!r}: {exc}; known parameters: {known}") from exc
        self.store.on_change = self._param_changed

    def _param_changed(self, name: str, value) -> None:
        if name.startswith("SIM_") and name.endswith("_NOISE"):
            s = self.store
            noise = NoiseConfig(position=s["SIM_POS_NOISE"], attitude=s["SIM_ATT_NOISE"],
                                velocity=s["SIM_VEL_NOISE"], rate=s["SIM_RATE_NOISE"])
            self.sim.noise = noise
            self.sim.sensor.noise = noise   # the live sensor; the seeded stream of draws continues

    # -- status -------------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        """This instant for the encoders; its VehicleStatus is built when a stream first reads it
        (Snapshot.status), which is used at once: the vehicle does not change in between."""
        return Snapshot(self.t_us, self.ws, lambda: vehicle_status(self))

    # -- messages -----------------------------------------------------------------------------
    def serve(self) -> None:
        for ep in self.links:
            for msg in ep.poll():
                try:
                    self.dispatch(msg, ep)
                except Exception as exc:  # noqa: BLE001  -- one bad message must not end the vehicle
                    ep.stats.extra["handler_errors"] = ep.stats.extra.get("handler_errors", 0) + 1
                    self._log(f"error handling {msg.get_type()}: {exc!r}")
            for severity, text in ep.take_notes():
                # a partner bound, a stranger ignored: news about the network, not the flight, so
                # a STATUSTEXT and the log line but no truth-log event (lockstep logs must not
                # depend on when, in wall time, a client spoke)
                self.telemetry.statustext(severity, text)
                self._log(text)
        self.missions.tick()
        self.flush_events()

    def dispatch(self, msg, ep: Endpoint) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            return
        if kind == "SET_ATTITUDE_TARGET":
            self._setpoint(msg, ep)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.handle(msg, ep)
        elif kind == "SET_MODE":
            if msg.target_system == wire.SYSID and msg.base_mode & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                # PX4 turns SET_MODE into DO_SET_MODE with main/sub unpacked from custom_mode
                self.vehicle.set_mode(*px4.unpack(msg.custom_mode))
        elif kind == "TIMESYNC":
            self._timesync(msg, ep)
        elif kind == "PING":
            if msg.target_system == 0 and msg.target_component == 0:
                h = msg.get_header()
                ep.send(ep.mav.ping_encode(msg.time_usec, msg.seq, h.srcSystem, h.srcComponent))
        elif self.param_protocol.handle(msg, ep, self.telemetry.broadcast, self._notify):
            pass
        else:
            self.missions.handle(msg, ep.send)

    def _mission_changed(self, mission_type: int) -> None:
        """A plan stored or cleared: the commander and the progress hear of it, and MISSION_CURRENT
        with the new plan ids goes out at once (a companion waiting for a mission notices)."""
        self.vehicle.on_mission_changed(mission_type)
        if mission_type == 0:
            self.progress.reset()
        self.telemetry.send_all(mav.MAVLINK_MSG_ID_MISSION_CURRENT, self.snapshot())

    def _notify(self, text: str) -> None:
        """A refusal worth telling the user, at most once per text per simulated second: a
        client hammering the vehicle with bad requests must not turn into a STATUSTEXT flood."""
        last = self._notified.get(text)
        if last is not None and self.t_us - last < 1_000_000:
            return
        self._notified[text] = self.t_us
        if len(self._notified) > 256:
            self._notified.clear()
        self.vehicle.event(Severity.WARNING, text)

    def _setpoint(self, msg, ep: Endpoint) -> None:
        if msg.target_system not in (wire.SYSID, 0) or msg.target_component not in (wire.COMPID, 0):
            return
        v = self.vehicle
        try:
            sp = wire.decode_attitude_target(msg, self.params.max_collective_thrust)
        except SetpointError as exc:
            v.setpoint_rejected(str(exc))
        else:
            v.offboard_setpoint(sp)
            if v.mode == px4.OFFBOARD and v.armed:
                # applied at once: in lockstep it then acts from the sync instant on
                self._apply(v.command_now())
        if ep is self.offboard:
            self._ack(int(msg.time_boot_ms) * 1000)

    def _timesync(self, msg, ep: Endpoint) -> None:
        if msg.tc1 != 0:
            return   # an answer to a request we never make
        ep.send(ep.mav.timesync_encode(self.t_us * 1000, msg.ts1))
        if ep is self.offboard:
            self._ack(int(msg.ts1) // 1000)

    def _ack(self, t_us: int) -> None:
        if not isinstance(self.clock, LockstepClock):
            return
        if t_us < 0 or t_us > self.t_us + MAX_ACK_LEAD_US:
            self._bad_acks += 1
            return
        if self.clock.ack(t_us, self.t_us):
            self._announce(Severity.INFO, "Lockstep: peer back, lockstep resumed")

    def _announce(self, severity: int, text: str) -> None:
        self.vehicle.event(severity, text)
        self.flush_events()

    def flush_events(self) -> None:
        v = self.vehicle
        for e in v.events:
            self.telemetry.statustext(e.severity, e.text)
            if self.truth is not None:
                self.truth.event(e.t, e.text)
            self._log(f"[{e.t:9.3f}] {e.text}")
        v.events.clear()
        reached = v.nav.reached
        reached += self.progress.reached     # an OFFBOARD flight of the mission (sitl.mission_progress)
        self.progress.reached.clear()
        for seq in reached:
            self.telemetry.send_fields_all(mav.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, (seq,))
        if reached:
            self.telemetry.send_all(mav.MAVLINK_MSG_ID_MISSION_CURRENT, self.snapshot())
        reached.clear()
        send_passed_on(self.gcs, v.nav.passed_on)

    def _log(self, text: str) -> None:
        if not self.quiet:
            print(f"sitl: {text}", file=sys.stderr, flush=True)

    # -- time ---------------------------------------------------------------------------------
    def _apply(self, out) -> None:
        if out.motors_on:
            self.sim.set_rate_command(out.thrust, out.rates)
        elif self._motors_on is not False:
            self.sim.set_rotor_command((0.0, 0.0, 0.0, 0.0))
        self._motors_on = out.motors_on

    def step_tick(self) -> None:
        """One sensor tick with its truth-log row (``run`` takes the row after the frames left)."""
        self.tick()
        log_truth(self)

    def tick(self) -> None:
        """One sensor tick: physics, vehicle, telemetry queued (the truth-log row not yet)."""
        ms = self.sim.advance(self.tick_us / 1e6)
        self.t_us += self.tick_us
        if ms:
            m = ms[-1]
            self.meas = m
            s = m.sigma
            self.ws = wire.wire_state(self.t_us, m.p, m.q, m.v, m.w, (s.position, s.attitude, s.velocity, s.rate),
                                      self.cfg.home)
        out = self.vehicle.update(self.t_us, self.meas, self.sim.on_ground, self.sim.crash)
        self._apply(out)
        self.progress.update(self.vehicle)
        self.flush_events()
        self.telemetry.tick(self.snapshot())
        self._last_emit_wall = time.monotonic()

    def run(self) -> int:
        self._log(f"{self.params.name} ({self.args.fdm}{f', {self.sim.native_step} step' if self.sim.native_step else ''}), offboard {self.cfg.offboard}, gcs {self.cfg.gcs}, "
                  f"{'lockstep' if self.cfg.lockstep else f'real time x{self.cfg.speed:g}'}, seed {self.args.seed}: ready")
        if self.truth is not None:
            self.truth.tick(0.0, self.sim.truth, 0.0, (0.0, 0.0, 0.0), self.vehicle.mode.custom_mode, False)
        end_us = None if self.args.duration is None else int(self.args.duration * 1e6)
        socks = [ep.sock for ep in self.links]
        clock = self.clock
        lockstep = isinstance(clock, LockstepClock)
        serve = True
        while not self.stop:
            if serve:
                self.serve()
            serve = True
            if end_us is not None and self.t_us >= end_us:
                break
            nxt = self.t_us + self.tick_us
            if nxt <= clock.allowed_until(self.t_us):
                self.tick()
                if not lockstep or not clock.in_lockstep or self.t_us + self.tick_us > clock.allowed_until(self.t_us):
                    self.flush()   # in lockstep the frames of a period leave together at the sync, at once
                # the row says nothing the frames do: after the sync's frames it runs in the peer's turn
                log_truth(self)
                # in lockstep the links are served once per period, after the wait: the peer sends
                # only in its turn (before its ack), so a serve between a period's ticks or right
                # after its flush finds nothing of it, and what it sends after an ack (a HOLD
                # request) is read at the next sync, not at a tick set by wall-clock timing
                serve = not (lockstep and clock.in_lockstep)
                continue
            self.flush()
            if isinstance(clock, LockstepClock):
                if clock.timed_out(self.t_us):
                    self._announce(Severity.WARNING,
                                   f"Lockstep: no ack for {clock.timeout_s:g} s, running in real time")
                    continue
                if clock.in_lockstep and time.monotonic() - self._last_emit_wall >= KEEPALIVE_WALL_S:
                    self._keepalive()
            try:
                select.select(socks, [], [], min(clock.wait_hint(nxt), 0.05))
            except InterruptedError:
                pass
        return 0

    def flush(self) -> None:
        for ep in self.links:
            ep.flush()

    def _keepalive(self) -> None:
        """Frozen: repeat the HEARTBEAT and ODOMETRY last sent, so a peer that starts late finds us
        (nothing newer: sent on wall-clock time, see KeepaliveTelemetry)."""
        snap = self.snapshot()
        for ep in self.links:
            self.telemetry.repeat(ep, snap)
        self._last_emit_wall = time.monotonic()

    def close(self) -> None:
        if self.truth is not None:
            meta = {"vehicle": self.params.name, "fdm": self.args.fdm, "seed": self.args.seed,
                    "noise": self.args.noise, "sensor_rate": self.sensor_rate, "lockstep": self.cfg.lockstep,
                    "code": code_digest()}     # computed at start-up (run): the code that flew
            path = self.truth.save(meta)
            self._log(f"truth log {path} ({len(self.truth)} rows)")
        self._log("stopped: " + stats_line(self.t_us, self.vehicle, self.links))
        for ep in self.links:
            ep.close()


def run(args) -> int:
    code_digest()    # the tree's digest now, before any flight: the truth log's meta "code"
    try:
        sitl = Sitl(args, load_config(args))
    except SitlError as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        return 2

    def _stop(signum, frame):
        sitl.stop = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    timing = StageTimes.attach(sitl)     # stage timers (docs/performance.md)
    gc.freeze()    # the start-up's objects stay: the loop's collections need not scan them again
    try:
        return sitl.run()
    finally:
        sitl.close()
        if not args.quiet:
            print("sitl: timing " + json.dumps(timing.summary(sitl.t_us / 1e6)), file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    return run(build_parser().parse_args(argv))
