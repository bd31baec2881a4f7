"""The state estimator of the offboard process: Kalman filters over the ODOMETRY stream.

Three small filters, each matched to what is known about its part of the state:

* position / velocity: a linear Kalman filter (filterpy) on [p, v, b, c]: b a slowly varying
  world-frame acceleration disturbance (what the drag law misses, wind), c the error of the
  thrust along the body z axis (the motors and mixer do not produce exactly the commanded
  collective thrust, and that error changes fast in agile flight). The prediction is driven by
  the *commanded* collective thrust along the estimated attitude, the known drag law and
  gravity, so the filter knows how the vehicle was pushed between two measurements and can
  smooth the noise without lagging behind manoeuvres; b and c soak up what that model leaves out,
  each along its own direction, so one fast thrust error does not loosen all three axes.
* body rates: a Kalman filter per axis on [w, d_w] driven by the commanded rates through a
  first-order lag (the vehicle's rate loop): w_dot = (w_cmd - w)/rate_tau + d_w, d_w a random walk
  (``rate_disturbance_noise``; 0 drops it): the angular acceleration the lag model misses, chiefly
  the aerodynamic moments (RotorS rolling moment and hub forces follow the air velocity, so gusts
  move them) and the motors' lag. Under d_w a proportional rate loop settles at
  w = w_cmd + rate_tau d_w; ``rate_feedforward()`` (-rate_tau d_w) is what the companion adds to the
  sent rates with ``[mpc] offset_free`` (the rotational half of the offset-free correction).
* attitude: propagated with the estimated rates and pulled towards the measured attitude with a
  fixed gain (a complementary filter), renormalised.
* wind (``drag_model = "analytic"``): the drag law acts on the air-relative velocity v - w. The
  horizontal wind w is estimated on a slower time scale than b: after every accepted packet the
  share dt/wind_time_constant of b's horizontal part is moved into w through the drag law's
  Jacobian K = dA/dw (b -= K dw), so the predicted acceleration is unchanged by the move. In a
  constant wind b's horizontal part (= K (w_true - w)) decays and w converges to the wind; b keeps
  what neither the drag law nor the wind explain (and the fast part of everything). Like PX4's
  EKF2 drag fusion, an error of the drag law itself is read as wind: on a truth whose drag
  differs from the parameter set's (rotorpy), w is an "effective" wind, not the air's.

``LatestMeasurement`` has the same interface without a filter (the newest measurement): the
harness's default flights.

Packets are ordered by their own timestamps (ODOMETRY.time_usec, simulated time): a packet not
newer than the last one used is stale (duplicate or out of order) and is dropped; a gap simply
means a longer prediction; a gap longer than ``max_gap`` restarts the filter from the next packet.
Measurements whose innovation fails a chi-square (Mahalanobis) gate are rejected, and each
rejection grows b's variance by its init value (the forces may have jumped); after
``max_rejections`` rejections in a row the filter restarts, so a real jump is followed rather
than ignored forever. A restart takes p, v, attitude and rates from the packet and keeps b, c, the
wind and d_w (see ``StateEstimator._restart``).
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field, fields

import numpy as np
from .kalman import KalmanFilter   # filterpy's arithmetic without its import chain

from models import quaternion as quat
from models.params import VehicleParams

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Odometry:
    """One state measurement in internal frames (ENU world, FLU body), as the link decodes it.
    Not changed once built (not frozen: two are built every lockstep turn, and a frozen
    dataclass's per-field setattr costs about 2 us more each)."""

    t: float            # s, simulated time of the sample (ODOMETRY.time_usec)
    p: np.ndarray       # (3,) m, world
    q: np.ndarray       # (4,) body-to-world
    v: np.ndarray       # (3,) m/s, world
    w: np.ndarray       # (3,) rad/s, body
    # [p v w q] in one array (the filter's measurement) of which p, q, v, w are views (the
    # link's decoding: one array a packet, no join in StateEstimator.update); None: joined there
    z: np.ndarray | None = field(default=None, repr=False, compare=False)


_WORDS = ("drag_model", "implementation")     # the settings that are words, not numbers


@dataclass(frozen=True)
class EstimatorSettings:
    """Noise model and robustness limits ([estimator] in the settings file)."""

    sigma_p: float = 0.007                 # m, position measurement noise (paper: 7 mm)
    sigma_v: float = 0.007                 # m/s, velocity measurement noise (paper: 7 mm/s)
    sigma_att: float = math.radians(0.4)   # rad, attitude measurement noise (paper: 0.4 deg)
    sigma_w: float = math.radians(0.4)     # rad/s, rate measurement noise (paper: 0.4 deg/s)
    accel_noise: float = 0.02              # m/s^2/sqrt(Hz): white acceleration the model misses
    accel_noise_unknown: float = 2.0       # the same while the input is only roughly known (the
                                           # vehicle flies itself: take-off, hold, land)
    disturbance_noise: float = 1.5         # m/s^3/sqrt(Hz): how fast the disturbance b may change
    disturbance_init: float = 2.0          # m/s^2, initial standard deviation of b
    thrust_error_noise: float = 3.0        # m/s^3/sqrt(Hz): how fast the thrust error c may change
    thrust_error_init: float = 1.0         # m/s^2, initial standard deviation of c
    rate_tau: float = 0.03                 # s, time constant of the vehicle's rate loop
    thrust_tau: float | str = "motors"     # lag of the produced thrust behind the command: "motors",
                                           # the parameter set's time_constant_up (rising) / _down
                                           # (falling), or one number in s (0: none)
    rate_noise: float = 2.0                # rad/s^2/sqrt(Hz): rate changes the lag model misses
    rate_disturbance_noise: float = 5.0    # rad/s^3/sqrt(Hz): drift of the angular-acceleration
                                           # disturbance d_w of the rate loop (0: no such state)
    rate_disturbance_init: float = 2.0     # rad/s^2, initial standard deviation of d_w
    attitude_gain: float = 0.2             # 0..1, share of the measured attitude taken per sample
    gate_chi2: float = 22.46               # chi-square gate, 6 dof, 99.9 %
    attitude_gate: float = math.radians(10.0)  # rad, largest accepted attitude innovation
    max_rejections: int = 10               # rejections in a row before the filter restarts
    max_gap: float = 0.5                   # s, a gap longer than this restarts the filter
    drag_model: str = "analytic"           # "analytic": the parameter set's rotor-drag law in the
                                           # prediction (models.residual); "none": b takes it all
    wind_time_constant: float = 3.0        # s: the horizontal part of b moves into the wind
                                           # estimate with this time constant (0: no wind estimate)
    max_wind: float = 20.0                 # m/s, bound of the horizontal wind estimate
    implementation: str = "c"              # "c": the arithmetic compiled (offboard.estimator_c, needs
                                           # gcc; without it a warning and numpy); "numpy": the reference

    @classmethod
    def from_dict(cls, d: dict) -> "EstimatorSettings":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"[estimator]: unknown keys {sorted(unknown)}; known: {sorted(names)}")
        word = lambda k, v: k in _WORDS or k == "thrust_tau" and isinstance(v, str)   # noqa: E731
        values = {k: (int(v) if k == "max_rejections" else v if word(k, v) else float(v)) for k, v in d.items()}
        s = cls(**values)
        if s.drag_model not in ("analytic", "none"):
            raise ValueError(f"[estimator] drag_model must be 'analytic' or 'none', got {s.drag_model!r}")
        if s.implementation not in IMPLEMENTATIONS:
            raise ValueError(f"[estimator] implementation must be one of {IMPLEMENTATIONS}, got {s.implementation!r}")
        if isinstance(s.thrust_tau, str) and s.thrust_tau != "motors":
            raise ValueError(f"[estimator] thrust_tau must be \"motors\" or a number of seconds, got {s.thrust_tau!r}")
        for f in fields(cls):
            if f.name in _WORDS or f.name == "thrust_tau" and s.thrust_tau == "motors":
                continue
            val = getattr(s, f.name)
            if not math.isfinite(val) or val < 0:
                raise ValueError(f"[estimator] {f.name} must be a finite non-negative number, got {val}")
        if not 0.0 < s.attitude_gain <= 1.0 or s.rate_tau <= 0 or min(s.sigma_p, s.sigma_v, s.sigma_w) <= 0:
            raise ValueError("[estimator]: need 0 < attitude_gain <= 1, rate_tau > 0 and positive sigmas")
        return s


class Outcome(str, enum.Enum):
    INITIALISED = "initialised"
    ACCEPTED = "accepted"
    STALE = "stale"              # duplicate or out of order: not newer than the last used packet
    NONFINITE = "nonfinite"
    OUTLIER = "outlier"          # failed the gate; the filter only predicted
    RESTARTED = "restarted"      # re-initialised from this packet (long gap or a run of outliers)


@dataclass
class EstimatorStats:
    accepted: int = 0
    stale: int = 0
    nonfinite: int = 0
    outliers: int = 0
    restarts: int = 0


def _axis_matrices(dt: float, qa: float, qb: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis F, B, Q of [p, v, b] with white acceleration (density qa) and a random-walk b (qb)."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([[0.5 * dt * dt], [dt], [0.0]])
    Qa = qa * np.array([[dt**3 / 3, dt**2 / 2, 0.0], [dt**2 / 2, dt, 0.0], [0.0, 0.0, 0.0]])
    Qb = qb * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6],
                        [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                        [dt**3 / 6, dt**2 / 2, dt]])
    return F, B, Qa + Qb


class Estimator:
    """What a companion needs of an estimator: ``update(odometry)`` for every packet,
    ``set_input(...)`` for every command, ``estimate(t)`` for the state; ``t`` is the simulated
    time of the last packet used. :class:`StateEstimator` (the Kalman filter) and
    :class:`LatestMeasurement` (no filter) are the two."""

    _t: float | None = None

    @property
    def initialised(self) -> bool:
        return self._t is not None

    @property
    def t(self) -> float | None:
        """Simulated time of the last packet used."""
        return self._t


class StateEstimator(Estimator):
    """Kalman filter giving the MPC its 13-state estimate from ODOMETRY packets.

    Call ``set_input(t, thrust, rates)`` whenever a command is sent, ``update(odometry)`` for every
    packet, and ``estimate(t)`` when the controller needs the state. The packet logic (order, gate,
    restarts) is here; the arithmetic is :class:`NumpyFilter`'s or, with ``[estimator]
    implementation = "c"``, offboard.estimator_c's (the same filter in C, to about 1e-13).
    """

    def __init__(self, params: VehicleParams, settings: EstimatorSettings | None = None, residual=None):
        """``residual``: a models.residual.ResidualModel (body velocity -> body acceleration) whose
        prediction is added to the commanded acceleration, e.g. the known rotor-drag law; what it
        misses is left to the disturbance state b."""
        self.params = params
        self.s = settings or EstimatorSettings()
        self.residual = residual
        self.stats = EstimatorStats()
        self._thrust = params.mass * params.gravity   # until the first command: hover
        self._rates_cmd = np.zeros(3)
        self._known = True                  # the input is the command the vehicle flies
        self._on_ground = False             # resting on the ground: no acceleration whatever the thrust
        self._t: float | None = None
        self._rejections = 0
        self._f, self.implementation = _make_filter(params, self.s, residual)
        self._f.thrust_eff = self._thrust             # the thrust the motors have reached
        self._push_input()

    # ---------------------------------------------------------------------------------------
    def set_input(self, thrust_collective: float, body_rates, known: bool = True,
                  on_ground: bool = False) -> None:
        """The command in force from now on (N, rad/s FLU): drives the predictions.

        ``known=False``: only a rough idea of the input (e.g. the vehicle's own controller, seen at
        a low rate): the white acceleration noise becomes ``accel_noise_unknown``. ``on_ground``:
        the ground holds the vehicle, so the thrust accelerates nothing (spin-up, touch-down).
        """
        rates = np.asarray(body_rates, dtype=float)
        if math.isfinite(thrust_collective) and all(map(math.isfinite, rates)):
            self._thrust = float(thrust_collective)
            self._rates_cmd = rates.copy()
        if bool(on_ground) != self._on_ground and self._t is not None:
            # lift-off or touch-down: the ground force appears or vanishes; b and c start afresh
            f = self._f
            f.x[6:10] = 0.0
            f.P[6:10, :] = 0.0
            f.P[:, 6:10] = 0.0
            f.P[6:10, 6:10] = np.diag([self.s.disturbance_init**2] * 3 + [self.s.thrust_error_init**2])
            f.reset_rate_disturbance(self.s.rate_disturbance_init**2)
        self._known, self._on_ground = bool(known), bool(on_ground)
        self._push_input()

    def _push_input(self) -> None:
        self._f.set_input(self._thrust, self._rates_cmd, self._known, self._on_ground)

    def update(self, m: Odometry) -> Outcome:
        zm = getattr(m, "z", None)        # the filter's measurement p v w q, decoded as one (Odometry.z)
        if zm is None:                    # or joined here (a sitl Measurement has no z)
            zm = np.concatenate([m.p, m.v, m.w, m.q])
        if not (math.isfinite(m.t) and measurable(zm)):
            self.stats.nonfinite += 1
            return Outcome.NONFINITE
        if self._t is None:
            self._init(m)
            return Outcome.INITIALISED
        dt = m.t - self._t
        if dt <= 0.0:
            self.stats.stale += 1
            return Outcome.STALE
        if dt > self.s.max_gap:
            return self._restart(m)
        used = self._f.step(dt, zm)       # predict; gate; the correction if it passed
        self._t = m.t
        if not used:
            self.stats.outliers += 1
            self._rejections += 1
            self._reopen_disturbance()
            if self._rejections >= self.s.max_rejections:
                return self._restart(m)
            return Outcome.OUTLIER
        self._rejections = 0
        self.stats.accepted += 1
        return Outcome.ACCEPTED

    def estimate(self, t: float | None = None) -> np.ndarray:
        """x13 at time t (default: the last packet's time), predicted forward without updating."""
        if self._t is None:
            raise RuntimeError("estimator has no measurement yet: wait for telemetry before asking")
        return self._f.estimate(0.0 if t is None else max(0.0, t - self._t))

    @property
    def disturbance(self) -> np.ndarray:
        """The estimated world-frame acceleration disturbance b (m/s^2)."""
        return self._f.x[6:9, 0].copy()

    @property
    def rate_disturbance(self) -> np.ndarray:
        """The rate loop's estimated angular-acceleration disturbance d_w (body, rad/s^2)."""
        return self._f.rate_disturbance

    def rate_feedforward(self) -> np.ndarray:
        """What to add to the commanded body rates so the rate loop (w_dot = (w_sp - w)/tau + d_w)
        settles on the commanded rate despite d_w (its steady state is w = w_sp + tau d_w): -tau d_w
        (rad/s)."""
        return -self.s.rate_tau * self._f.rate_disturbance

    @property
    def wind(self) -> np.ndarray:
        """The estimated wind, world ENU m/s (horizontal; zeros without a drag law)."""
        return np.array(self._f.wind, dtype=float)

    def unmodelled_acceleration(self) -> np.ndarray:
        """World-frame acceleration the nominal model (thrust along body z, gravity) misses, as the
        filter sees it now: the drag law at the air-relative velocity v - w, plus b, plus the
        thrust error c along body z (m/s^2). With c: in the harness, 8 m/s gp-ref offset-free,
        3 m/s wind + 1 m/s gusts 28.6 -> 26.8 mm, calm 16.6 -> 16.7 mm (c holds what changes the
        thrust along body z: rotorpy's inflow, the motors' error; on the native truth vertical gusts
        act only through the rotor drag of the tilted rotors, docs/mpc.md "Where the 1.6x comes from")."""
        if self._t is None:
            raise RuntimeError("estimator has no measurement yet: wait for telemetry before asking")
        return self._f.unmodelled()

    @property
    def covariance_pv(self) -> np.ndarray:
        return self._f.P[:6, :6].copy()

    # ---------------------------------------------------------------------------------------
    def _init(self, m: Odometry) -> None:
        s = self.s
        P0 = np.diag([s.sigma_p**2] * 3 + [s.sigma_v**2] * 3 + [s.disturbance_init**2] * 3 + [s.thrust_error_init**2])
        self._f.reset(m.p, m.v, m.w, quat.normalize(np.asarray(m.q, dtype=float)), P0, np.eye(3) * s.sigma_w**2)
        self._t = float(m.t)
        self._rejections = 0

    def _reopen_disturbance(self) -> None:
        """A packet failed the gate: a bad packet, or the forces changed faster than b's random
        walk allows (on rotorpy's truth the rotors stop at zero thrust and restart, and their
        drag, proportional to rotor speed, goes and comes back: ~4 m/s^2 in 40 ms). b's variance
        grows by its init value per rejection, so if the vehicle really accelerates otherwise the
        next packets pass and correct b instead of drifting to a restart; after a single bad
        packet the good ones shrink it again. f.P is the filter's own covariance in numpy and C."""
        P, var = self._f.P, self.s.disturbance_init**2
        for i in range(6, 9):
            P[i, i] += var

    def _restart(self, m: Odometry) -> Outcome:
        """Re-initialise p, v, attitude and rates from this packet; carry the disturbances.

        What a run of outliers or a long gap puts in doubt is where the vehicle is and how fast it
        moves, not the forces on it: b, c, the wind and d_w are kept (their variances back to the
        init values, uncorrelated, so they can move at once). Zeroing them made the next
        prediction miss by all of them: on rotorpy's truth (no drag law in the set, b several
        m/s^2 at 12 m/s) the packets after a restart failed the gate again and the restarts
        cascaded (four in 0.4 s, HOLD)."""
        self.stats.restarts += 1
        f, s = self._f, self.s
        bc, d_w = f.x[6:10, 0].copy(), f.rate_disturbance
        self._init(m)
        f.x[6:10, 0] = bc
        f.reset_rate_disturbance(s.rate_disturbance_init**2, d_w)
        return Outcome.RESTARTED


def measurable(zm: np.ndarray) -> bool:
    """``np.isfinite(zm).all() and math.sqrt(zm[9:13] @ zm[9:13]) >= 0.5`` (every value finite, the
    quaternion's norm at least 0.5: ``measurable_numpy``, the reference) on the floats: the same
    answer for every zm, without four numpy calls (two measurements a lockstep period, before the
    control step). numpy's dot may sum with FMA, a Python sum not: the two differ by a few ulps,
    which can change the answer only for a squared norm next to 0.25, decided numpy's way."""
    z = zm.tolist()
    if not all(map(math.isfinite, z)):
        return False
    q0, q1, q2, q3 = z[9:13]
    n2 = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3
    if abs(n2 - 0.25) <= 1e-9:
        return measurable_numpy(zm)
    return n2 > 0.25


def measurable_numpy(zm: np.ndarray) -> bool:
    """The packet check as numpy writes it (``measurable`` must agree: tests/test_estimator.py)."""
    return bool(np.isfinite(zm).all()) and math.sqrt(zm[9:13] @ zm[9:13]) >= 0.5


IMPLEMENTATIONS = ("c", "numpy")


def thrust_lags(params: VehicleParams, s: EstimatorSettings) -> tuple[float, float]:
    """(rising, falling) s: the first-order lag of the produced thrust behind the command the filter
    is told. "motors": the parameter set's rotor time constants (what the companion knows of its
    motors, as [mpc] thrust_lead reads them; to first order thrust lags as rotor speed does). A
    fixed 10 ms on rotorpy's 5 ms motors put each jump of the sent thrust late in the prediction:
    at 12 m/s the led thrust moves 3-5 N between 20 ms steps, ~0.03 m/s of velocity error per jump
    (sigma_v 7 mm/s), runs of outliers and restarts."""
    if s.thrust_tau == "motors":
        return float(params.time_constant_up), float(params.time_constant_down)
    return float(s.thrust_tau), float(s.thrust_tau)


def _make_filter(params: VehicleParams, s: EstimatorSettings, residual):
    """(filter, its name): the compiled one if asked for and buildable (a warning otherwise), or numpy."""
    if s.implementation == "c":
        from . import estimator_c
        from models.cbuild import CompileError
        try:
            return estimator_c.CFilter(params, s, residual, thrust_lags(params, s)), "c"
        except CompileError as exc:
            log.warning("the compiled estimator is unavailable (%s): the numpy one runs (slower, "
                        "the same filter to about 1e-13)", exc)
    return NumpyFilter(params, s, residual), "numpy"


class NumpyFilter:
    """The filter's arithmetic in numpy (the reference: offboard.estimator_c must agree with it).
    State: the [p v b c] filter, the rate filter, the attitude q, the wind; the input in force."""

    def __init__(self, params: VehicleParams, settings: EstimatorSettings, residual=None):
        self.params = params
        self.s = settings
        self.residual = residual
        self.thrust_eff = params.mass * params.gravity
        self._thrust = self.thrust_eff
        self._rates_cmd = np.zeros(3)
        self._known = True
        self._on_ground = False
        self._kf_pv: KalmanFilter | None = None
        self._kf_w: KalmanFilter | None = None
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self._cache: dict = {}
        self.wind = np.zeros(3)            # world ENU m/s, horizontal (z stays 0)
        self._wind_on = (self.s.wind_time_constant > 0 and residual is not None
                         and hasattr(residual, "linear"))
        self._rate_dist = self.s.rate_disturbance_noise > 0
        self._thrust_lag = thrust_lags(params, settings)

    @property
    def rate_disturbance(self) -> np.ndarray:
        """(3,) rad/s^2 body: the rate loop's unmodelled angular acceleration d_w (zeros without it)."""
        return self._kf_w.x[3:6, 0].copy() if self._rate_dist else np.zeros(3)

    def reset_rate_disturbance(self, var: float, value=None) -> None:
        """d_w afresh: ``value`` (default zero), variance var, uncorrelated (lift-off, touch-down:
        zero; a restart: the value carried)."""
        if self._rate_dist:
            kw = self._kf_w
            kw.x[3:6, 0] = 0.0 if value is None else value
            kw.P[3:6, :] = 0.0
            kw.P[:, 3:6] = 0.0
            kw.P[3:6, 3:6] = np.eye(3) * var

    @property
    def x(self) -> np.ndarray:
        """(10, 1) [p v b c]."""
        return self._kf_pv.x

    @property
    def P(self) -> np.ndarray:
        return self._kf_pv.P

    def reset(self, p, v, w, q, P0: np.ndarray, Pw0: np.ndarray) -> None:
        s = self.s
        kf = KalmanFilter(dim_x=10, dim_z=6, dim_u=3)
        kf.x = np.concatenate([p, v, np.zeros(4)]).reshape(10, 1)
        kf.P = P0
        kf.H = np.hstack([np.eye(6), np.zeros((6, 4))])
        kf.R = np.diag([s.sigma_p**2] * 3 + [s.sigma_v**2] * 3)
        self._kf_pv = kf
        nw = 6 if self._rate_dist else 3
        kw = KalmanFilter(dim_x=nw, dim_z=3, dim_u=3)
        kw.x = np.zeros((nw, 1))
        kw.x[0:3, 0] = np.asarray(w, dtype=float)
        kw.P = np.zeros((nw, nw))
        kw.P[0:3, 0:3] = Pw0
        kw.H = np.hstack([np.eye(3), np.zeros((3, nw - 3))])
        kw.R = np.eye(3) * s.sigma_w**2
        self._kf_w = kw
        self.reset_rate_disturbance(s.rate_disturbance_init**2)
        self.q = q

    def set_input(self, thrust: float, rates: np.ndarray, known: bool, on_ground: bool) -> None:
        self._thrust, self._rates_cmd, self._known, self._on_ground = thrust, rates, known, on_ground

    def estimate(self, dt: float) -> np.ndarray:
        x_pv, q, w = self._kf_pv.x[:, 0], self.q, self._kf_w.x[0:3, 0]
        if dt > 0.0:
            F, B, _ = self._matrices(dt)
            x_pv = F @ x_pv + B @ self._accel_cmd(q)
            q = quat.normalize(q + dt * quat.q_dot(q, w))
        out = np.empty(13)
        out[0:3], out[3:7], out[7:10], out[10:13] = x_pv[0:3], q, x_pv[3:6], w
        return out

    def unmodelled(self) -> np.ndarray:
        x = self._kf_pv.x[:, 0]
        a = x[6:9] + x[9] * quat.rot_matrix(self.q)[:, 2]
        if self.residual is not None and not self._on_ground:
            q = self.q
            a += quat.rotate(q, self.residual.predict(quat.rotate_inv(q, self._kf_pv.x[3:6, 0] - self.wind)))
        return a

    def _matrices(self, dt: float, q: np.ndarray | None = None):
        """F (10,10), B (10,3), Q (10,10) for [p(3), v(3), b(3), c] over dt, the body z axis of q
        held over the step. Both disturbances are random walks entering the acceleration, b along
        the world axes, c along body z: for a source of density q_s entering v through D (3 x k)
        the exact discretisation gives the blocks below (dt^5/20, dt^4/8, dt^3/6, ... times q_s)."""
        F, B, Q = (a.copy() for a in self._base_matrices(dt))
        zb = quat.rot_matrix(self.q if q is None else q)[:, 2]
        F[0:3, 9], F[3:6, 9] = 0.5 * dt * dt * zb, dt * zb
        qc, D = self.s.thrust_error_noise**2, np.outer(zb, zb)
        Q[0:3, 0:3] += qc * dt**5 / 20 * D
        Q[0:3, 3:6] += qc * dt**4 / 8 * D
        Q[3:6, 0:3] += qc * dt**4 / 8 * D
        Q[3:6, 3:6] += qc * dt**3 / 3 * D
        Q[0:3, 9] = Q[9, 0:3] = qc * dt**3 / 6 * zb
        Q[3:6, 9] = Q[9, 3:6] = qc * dt**2 / 2 * zb
        Q[9, 9] = qc * dt
        return F, B, Q

    def _base_matrices(self, dt: float):
        """The attitude-free part of F, B, Q (p, v, b: per-axis matrices times I3, entry (i, j) ->
        block (i, j)); cached per step length, which is nearly always the sensor period."""
        key = (int(round(dt * 1e7)), self._known)
        hit = self._cache.get(key)
        if hit is None:
            qa = self.s.accel_noise if self._known else self.s.accel_noise_unknown
            Fa, Ba, Qa = _axis_matrices(dt, qa**2, self.s.disturbance_noise**2)
            F, B, Q = np.eye(10), np.zeros((10, 3)), np.zeros((10, 10))
            F[:9, :9], B[:9], Q[:9, :9] = np.kron(Fa, np.eye(3)), np.kron(Ba, np.eye(3)), np.kron(Qa, np.eye(3))
            if len(self._cache) > 64:
                self._cache.clear()
            hit = self._cache[key] = (F, B, Q)
        return hit

    def _accel_cmd(self, q: np.ndarray) -> np.ndarray:
        """Acceleration the command asks for: thrust along the body z axis, minus gravity."""
        if self._on_ground:
            return np.zeros(3)
        acc_b = np.array([0.0, 0.0, self.thrust_eff / self.params.mass])
        if self.residual is not None:     # the drag law on the air-relative velocity
            acc_b = acc_b + self.residual.predict(quat.rotate_inv(q, self._kf_pv.x[3:6, 0] - self.wind))
        a = quat.rotate(q, acc_b)
        a[2] -= self.params.gravity
        # the disturbance b enters through F (v gets b dt); the commanded part through B
        return a

    def step(self, dt: float, zm: np.ndarray) -> bool:
        """One measurement zm = [p v w q] dt after the last: predict; gate; if it passes (True),
        correct and move wind out of b."""
        self._predict(dt)
        z = zm[0:6]
        if not self._gate(z, zm[9:13]):
            return False
        self._correct(z, zm[6:9], zm[9:13])
        self._wind_transfer(dt)
        return True

    def _predict(self, dt: float) -> None:
        # the thrust direction at the middle of the step: at 4 rad/s it turns 2 deg in 10 ms
        q_mid = quat.normalize(self.q + 0.5 * dt * quat.q_dot(self.q, self._kf_w.x[0:3, 0]))
        F, B, Q = self._matrices(dt, q_mid)
        self._kf_pv.predict(u=self._accel_cmd(q_mid).reshape(3, 1), B=B, F=F, Q=Q)
        tau = self._thrust_lag[0] if self._thrust > self.thrust_eff else self._thrust_lag[1]
        if tau > 0:
            self.thrust_eff += (1.0 - math.exp(-dt / tau)) * (self._thrust - self.thrust_eff)
        else:
            self.thrust_eff = self._thrust
        self._kf_w.predict(u=self._rates_cmd.reshape(3, 1), **self._rate_matrices(dt))
        w = self._kf_w.x[0:3, 0]
        self.q = quat.normalize(self.q + dt * quat.q_dot(self.q, w))

    def _rate_matrices(self, dt: float) -> dict:
        """F, B, Q of the rate filter over dt: w_dot = (w_cmd - w)/tau + d_w per axis, d_w a random
        walk (when rate_disturbance_noise > 0), exact for the lag; d_w's noise to first order."""
        tau = self.s.rate_tau
        a = math.exp(-dt / tau)
        if not self._rate_dist:
            return dict(B=np.eye(3) * (1 - a), F=np.eye(3) * a, Q=np.eye(3) * self.s.rate_noise**2 * dt)
        I, Z = np.eye(3), np.zeros((3, 3))
        qd = self.s.rate_disturbance_noise**2
        F = np.block([[a * I, tau * (1 - a) * I], [Z, I]])
        B = np.vstack([(1 - a) * I, Z])
        Q = np.block([[(self.s.rate_noise**2 * dt + qd * dt**3 / 3) * I, qd * dt**2 / 2 * I],
                      [qd * dt**2 / 2 * I, qd * dt * I]])
        return dict(B=B, F=F, Q=Q)

    def _wind_transfer(self, dt: float) -> None:
        """Move the share dt/tau of b's horizontal part into the wind estimate (see the module doc)."""
        if not self._wind_on or self._on_ground:
            return
        R = quat.rot_matrix(self.q)
        x = self._kf_pv.x[:, 0]
        v_air_b = R.T @ (x[3:6] - self.wind)
        # d(drag_world)/d(w) = R diag(lin + 2 quad |v_b|) R^T (the law's slope, world frame)
        K = (R * (self.residual.linear + 2.0 * self.residual.quadratic * np.abs(v_air_b))) @ R.T
        Khh = K[0:2, 0:2]
        if np.linalg.eigvalsh(0.5 * (Khh + Khh.T)).min() < 0.02:
            return                           # (almost) no horizontal drag: wind not observable
        alpha = min(1.0, dt / self.s.wind_time_constant)
        dw = np.zeros(3)
        dw[0:2] = np.linalg.solve(Khh, alpha * x[6:8])
        w_new = self.wind + dw
        n = float(np.hypot(w_new[0], w_new[1]))
        if n > self.s.max_wind:
            w_new[0:2] *= self.s.max_wind / n
        dw = w_new - self.wind
        self.wind = w_new
        self._kf_pv.x[6:9, 0] -= K @ dw      # the same acceleration, now explained by the wind

    def _gate(self, z: np.ndarray, q_meas: np.ndarray) -> bool:
        kf = self._kf_pv
        y = z - (kf.H @ kf.x)[:, 0]
        S = kf.H @ kf.P @ kf.H.T + kf.R
        d2 = float(y @ np.linalg.solve(S, y))
        return d2 <= self.s.gate_chi2 and _angle(self.q, q_meas) <= self.s.attitude_gate

    def _correct(self, z: np.ndarray, w, q_meas) -> None:
        self._kf_pv.update(z.reshape(6, 1))
        self._kf_w.update(np.asarray(w, dtype=float).reshape(3, 1))
        self.q = _blend(self.q, quat.normalize(np.asarray(q_meas, dtype=float)), self.s.attitude_gain)


def _angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Rotation angle between two unit quaternions (sign-insensitive)."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q1, q2)))))


def _blend(q_pred: np.ndarray, q_meas: np.ndarray, k: float) -> np.ndarray:
    """Move q_pred a share k of the way to q_meas (normalised linear blend on the same hemisphere)."""
    if np.dot(q_pred, q_meas) < 0:
        q_meas = -q_meas
    q = quat.normalize((1 - k) * q_pred + k * q_meas)
    return q if q[0] >= 0 else -q


class LatestMeasurement(Estimator):
    """No filter: the newest measurement is the estimate (the harness's default flights). The same
    interface as :class:`StateEstimator`, so a companion flies either; the input is not used."""

    def __init__(self) -> None:
        self.stats = EstimatorStats()
        self._t: float | None = None
        self._x: np.ndarray | None = None

    def set_input(self, thrust_collective: float, body_rates, known: bool = True,
                  on_ground: bool = False) -> None:
        """Nothing to predict with: the input is ignored."""

    def update(self, m: Odometry) -> Outcome:
        first = self._t is None
        if not first and m.t <= self._t:
            self.stats.stale += 1
            return Outcome.STALE
        self._t, self._x = float(m.t), np.concatenate([m.p, m.q, m.v, m.w])
        self.stats.accepted += 1
        return Outcome.INITIALISED if first else Outcome.ACCEPTED

    def estimate(self, t: float | None = None) -> np.ndarray:
        """The newest measurement's x13 (whatever t: no prediction)."""
        if self._x is None:
            raise RuntimeError("estimator has no measurement yet: wait for telemetry before asking")
        return self._x.copy()


def build_estimator(params: VehicleParams, settings: EstimatorSettings | None = None) -> StateEstimator:
    """The offboard Kalman filter as the settings describe it, built in one place for the process,
    the harness and data collection: ``drag_model = "analytic"`` puts the parameter set's known
    rotor-drag law into the prediction (the same for every controller, never the GP)."""
    settings = settings or EstimatorSettings()
    drag = None
    if settings.drag_model == "analytic":
        from models.residual import AnalyticDragResidual
        drag = AnalyticDragResidual(params)
    return StateEstimator(params, settings, drag)

