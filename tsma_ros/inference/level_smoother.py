"""The run's loaded level as one estimate (issue 35, items 1 and 4): a Kalman filter and
Rauch-Tung-Striebel smoother on the vehicle above its wheelsets, with the rail's level in the
German spectrum's state-space form.

Why a reduced model, and why it holds. The bogie's accelerometer sees the rail only through the
wheelset's vertical path u(x): the primary suspension joins the wheelset to the frame, the
secondary the frame to the carriage. Below 20 Hz the wheelset rides the loaded rail top, on the
track's static stiffness at the wheel in series with the Hertzian contact (183 MN/m on Table 1's
vehicle and 60 MN/m supports): its dynamic compression there is 1 % of the level's. So carriage,
frame and wheelset on that one spring, driven by the level, are the whole response the D1 band
(3-25 m: 1.3-11 Hz at 120 km/h) needs. Measured against the converged two-layer truth's bogie
acceleration on field-like-7 under the low spectrum x0.5: within 0.5-3 % in amplitude and 1.5 deg
in phase at 2-20 Hz; above 30 Hz the wheelset-track resonance and the sleeper-passing ripple,
which this model does not hold, so the data are low-passed (order-4 Butterworth, FILTER_HZ) and
the filter is part of the state, not a filter the estimate forgets.

The level is the spectrum S = A Oc^2 / ((O^2 + Or^2)(O^2 + Oc^2)) exactly: white noise in space
through 1 / ((s + Or)(s + Oc)), two states, in time at the measured speed. The state-space
form makes the run one linear-Gaussian problem that a filter solves forward in O(n) and the
smoother backward: no stitching of windows by height. The level the model solves is the loaded
one geometry.csv gives (the wheelset's path less the mean static deflection): a soft stretch's
extra deflection is in it, as it is in the loaded level.

The start. A run may begin at rest in static equilibrium on the level (as the phases take it, and
as `tsma simulate` drives) or in motion, and the data hardly tell which: the carriage's bounce
(1.4 Hz, 2 % damped) outlasts a 75 m run, and what it was doing when the recording began trades
against the level's waves near 24 m. So two filters run, one from rest and one from the stationary
state of a vehicle long in motion on this rail, and the level is their mixture, each weighed by its
posterior probability (equal priors, the data's likelihood): its sigma holds the spread between
them. Measured (benchmarks/bench_level_smoother.py): from rest the D1 level is 0.01-0.06 of the
truth off, begun in motion 0.1-0.9.

The full bogie. Its two wheelsets ride the same level a wheelbase apart: the frame bounces on
their mean and pitches on their difference, so an accelerometer at the frame's centre is blind to
the waves whose half-wavelength fits the wheelbase an odd number of times (6 m and 2 m on a 3 m
bogie), and the level there is read only through the filter's memory and the spectrum's prior.
The state holds the level's past values at the filter's steps (a delay line as long as the
wheelbase at the run's slowest speed), and the trailing wheelset rides the value the leading one
rode wheelbase / speed before, interpolated between them; the vehicle is vehicle.model's own (its
mass, springs and sensor), on the track's static compliance between the wheelsets (the rail under
one wheelset deflects under the other's load too). The delay line makes the state three times the
half bogie's, and the filter's cost goes with its cube: the full bogie's level is smoothed
offline, over the whole run (the node keeps its phases' level live).

Two schedules of one problem: ``feed`` makes the level final LAG behind the newest data
(fixed-lag: the smoother's backward pass over the rows not yet final), ``finish`` smooths what is
left over all the run's data. The node publishes the first; `tsma replay` writes the same rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy import linalg, signal

from ..config import GRAVITY, Config
from ..model import irregularity as irr

FILTER_HZ = 20.0  # the data's low-pass: above it the wheelset-track resonance (about 40-50 Hz)
FILTER_ORDER = 4
DECIMATE = 10  # the filter's step: every 10th 1 kHz sample (100 Hz, five times the low-pass)
SPEED_STEP = 0.05  # m/s: transition matrices are cached at speeds rounded to this
Q_FLOOR = 1e-4  # amplitude^2 below which the spectrum is held (smooth rail still has a level)
# models cached at most (0.6 ms each to make): a run can last a service day, through every speed
# and the run's amplitude as it settles, and each entry holds the model and its transition
CACHE_SIZE = 512
GEOMETRY_STEP_M = 0.25  # geometry.csv's spacing (CONVENTIONS.md)
# The carriage's load (relative to vehicle.mc): a bank of filters at three loads, Gauss-Hermite's
# nodes of the load's prior (mean +- sqrt(3) sd), weighed by the prior and the data. One pass hardly
# tells the load (over 75 m the likelihood moves 1-2 nats over -10..+30 %), but it moves the
# carriage's anti-resonance, which the level's 24 m waves are read through: at the config's load a
# +15 % carriage left the D1 level 0.22 of the truth off. The prior is the load measured
# (`/vehicle/load`), else the vehicle known as the phases take it (sleepers.vehicle_uncertainty,
# 3 %). A bank over the map's prior for a load not measured (15 %, -20..+30 %) took the nominal
# load's 0.01-0.04 to 0.11-0.21 and a run begun in motion to 0.42, at 11-17 ms a phase.
GH_NODES = (-math.sqrt(3.0), 0.0, math.sqrt(3.0))
W_NEGLIGIBLE = 1e-4  # a hypothesis of less posterior probability is left out of the mixture
# The full bogie's trailing wheelset rides the level the leading one rode wheelbase / speed before:
# the level's past values at the filter's steps are held in a delay line long enough for this
# speed (a slower train's delay is clamped to the line's end, and the run's notes say so).
MIN_SPEED = 15.0  # m/s: the live delay line's slowest speed (offline: the run's own, down to 5 m/s)
SLOWEST = 5.0  # m/s
# Standing (odometry below this speed) the wheel does not move over the rail, and the data tell
# nothing of it: the filter does not step, nor does the data's low-pass. Why not step it at speed
# zero: the level's states stop and their noise with them, the covariance goes singular, and over
# a minute in a station the smoother's gains overflowed. Below 0.5 m/s the D1 waves pass the
# vehicle under 0.2 Hz, where it rides them statically, so the state it stops in is the one it
# stands in.
STANDING = 0.5  # m/s


def track_compliance(cfg: Config) -> tuple[np.ndarray, float]:
    """The rail's static compliance between the wheelsets (m/N; nw x nw, leading first) on uniform
    support at ce.D_mean, and the rail top's static deflection under the leading wheelset (m): the
    loaded level's mean offset. One wheelset's own term from the rail under it alone; the other's
    (the full bogie's, 3 m away) from the deflection under both less that."""
    from .rail_level import static_deflection

    Ls = cfg.track.sleeper_spacing
    k = np.full(80, cfg.ce.D_mean)
    at = np.array([40.5 * Ls])
    P = cfg.vehicle.total_mass * GRAVITY
    one = float(static_deflection(k, at, cfg.replace(vehicle={"model": "half_bogie"}))[0])
    if cfg.vehicle.model == "half_bogie":
        return np.array([[one / P]]), one
    both = float(static_deflection(k, at, cfg)[0])
    c12 = (both - one) / P
    return np.array([[one / P, c12], [c12, one / P]]), both


@dataclass(frozen=True)
class ReducedModel:
    """The model at a speed. The state: the vehicle's displacements and velocities (vehicle.model's
    degrees of freedom), the level at the leading wheelset and its slope (m/m), the data filter's
    states, then ``delay`` past values of the level (the full bogie's). The continuous block
    (the first n_c states): dx/dt = A x + B w + B2 u (w white, intensity q_c; u the trailing
    wheelset's level); the data y = H x + noise."""

    A: np.ndarray  # (n_c, n_c)
    B: np.ndarray  # (n_c, 1)
    q_c: float
    H: np.ndarray  # (1, n): over the whole state
    acc: np.ndarray  # (n_c,) the sensor's acceleration (before the data filter)
    r: int  # the level's index
    speed: float
    static: np.ndarray  # (nv, nw) the vehicle's static displacement per unit level at each wheelset
    B2: np.ndarray | None = None  # (n_c,) the trailing wheelset's level (bogie)
    delay: int = 0
    lag_s: float = 0.0  # the trailing wheelset's delay behind the leading, s


def reduced_model(cfg: Config, speed: float, q: float, compliance: np.ndarray, delay: int = 0) -> ReducedModel:
    """vehicle.model's vehicle on the track's static compliance (with the Hertzian springs in
    series), riding the level of the config's spectrum at amplitude^2 q, seen through the data
    filter, at ``speed`` m/s; ``delay``: the delay line's length (the full bogie's)."""
    from ..model import vehicle

    vm = vehicle.model(cfg.vehicle)
    nv, nw = vm.nv, vm.wheels.size
    if nw > 2 or (nw == 2 and delay < 2):
        raise ValueError("the level smoother takes one wheelset, or two with a delay line")
    E = np.zeros((nv, nw))
    E[vm.wheels, np.arange(nw)] = 1.0
    Ke = np.linalg.inv(compliance + np.eye(nw) / vm.kH)  # wheel forces per (wheel - level)
    Kf = vm.K + E @ Ke @ E.T
    Minv = 1.0 / vm.M
    wr, wc = irr.OMEGA_R, irr.OMEGA_C
    b, a = signal.butter(FILTER_ORDER, 2 * math.pi * FILTER_HZ, analog=True)
    Af, Bf, Cf, Df = signal.tf2ss(b, a)
    r = 2 * nv
    nf = Af.shape[0]
    n_c = r + 2 + nf
    A = np.zeros((n_c, n_c))
    A[:nv, nv:r] = np.eye(nv)
    A[nv:r, :nv] = -Minv[:, None] * Kf
    A[nv:r, nv:r] = -Minv[:, None] * vm.C
    A[nv:r, r] = Minv * (E @ Ke[:, 0])
    A[r, r + 1] = speed
    A[r + 1, r], A[r + 1, r + 1] = -speed * wr * wc, -speed * (wr + wc)
    acc = np.zeros(n_c)
    acc[: r + 2] = vm.sensor @ A[nv:r, : r + 2]  # what the accelerometer measures
    B2 = None
    if nw == 2:
        B2 = np.zeros(n_c)
        B2[nv:r] = Minv * (E @ Ke[:, 1])
        if abs(vm.sensor @ B2[nv:r]) > 0.0:
            raise ValueError("the sensor must sit on the frame, not on a wheelset")
    A[r + 2:, :] += np.outer(Bf[:, 0], acc)
    A[r + 2:, r + 2:] = Af
    B = np.zeros((n_c, 1))
    B[r + 1, 0] = 1.0
    H = np.zeros((1, n_c + delay))
    H[0, r + 2: n_c] = Cf[0]
    H[0, :n_c] += Df[0, 0] * acc
    # white noise in space of intensity pi A_v Oc^2 q through 1/((s+Or)(s+Oc)) is the one-sided
    # spectrum S; at speed v its slope's driving noise has intensity v times that in time
    spectrum = "high" if cfg.track.irregularity == "high" else "low"
    q_c = math.pi * irr.A_V[spectrum] * wc**2 * max(q, Q_FLOOR) * speed
    static = np.linalg.solve(Kf, E @ Ke)
    lag_s = float(vm.offsets[-1]) / speed if nw == 2 else 0.0
    return ReducedModel(A, B, q_c, H, acc, r, speed, static, B2, delay, lag_s)


def _history(m: ReducedModel, f: float) -> tuple[list[int], list[float], bool]:
    """The state indices and weights that interpolate the level ``f`` filter steps back (0: now),
    and whether the delay line had to be clamped (too short for this speed)."""
    n_c = m.A.shape[0]
    idx = [m.r] + [n_c + k for k in range(m.delay)]
    j = int(math.floor(f))
    clamped = j + 1 > m.delay
    if clamped:
        return [idx[-1]], [1.0], True
    p = f - j
    return [idx[j], idx[j + 1]], [1.0 - p, p], False


def discretise(m: ReducedModel, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition and process noise over dt (Van Loan); with a delay line, the trailing
    wheelset's level over the step is the level's value half a step after its delay behind the
    step's start, interpolated between the line's samples."""
    n_c = m.A.shape[0]
    M = np.zeros((2 * n_c, 2 * n_c))
    M[:n_c, :n_c] = -m.A
    M[:n_c, n_c:] = (m.B @ m.B.T) * m.q_c
    M[n_c:, n_c:] = m.A.T
    E = linalg.expm(M * dt)
    Phi_c = E[n_c:, n_c:].T
    Q_c = Phi_c @ E[:n_c, n_c:]
    n = n_c + m.delay
    Phi, Q = np.zeros((n, n)), np.zeros((n, n))
    Phi[:n_c, :n_c] = Phi_c
    Q[:n_c, :n_c] = 0.5 * (Q_c + Q_c.T)
    if m.delay:
        Z = np.zeros((n_c + 1, n_c + 1))
        Z[:n_c, :n_c] = m.A
        Z[:n_c, n_c] = m.B2
        gamma = linalg.expm(Z * dt)[:n_c, n_c]  # the response to a unit level held over the step
        for i, w in zip(*_history(m, m.lag_s / dt - 0.5)[:2], strict=True):
            Phi[:n_c, i] += w * gamma
        Phi[n_c, m.r] = 1.0
        Phi[n_c + 1:, n_c:n - 1] = np.eye(m.delay - 1)
    return Phi, Q


def stationary(m: ReducedModel, dt: float) -> np.ndarray:
    """The state's covariance of a vehicle long in motion on this rail (the filter's steps dt)."""
    if not m.delay:
        P = linalg.solve_continuous_lyapunov(m.A, -(m.B @ m.B.T) * m.q_c)
    else:
        Phi, Q = discretise(m, dt)
        P = linalg.solve_discrete_lyapunov(Phi, Q)
    return 0.5 * (P + P.T)


def _level_history(m: ReducedModel, dt: float) -> tuple[np.ndarray, list[int]]:
    """The spectrum's joint covariance of the level, its slope and the delay line's past levels
    (the level in space: lags of k speed dt), and their indices in the state."""
    wr, wc = irr.OMEGA_R, irr.OMEGA_C
    F = np.array([[0.0, 1.0], [-wr * wc, -(wr + wc)]])
    P2 = linalg.solve_continuous_lyapunov(F, -np.array([[0.0, 0.0], [0.0, m.q_c / m.speed]]))
    n_c = m.A.shape[0]
    idx = [m.r, m.r + 1] + [n_c + k for k in range(m.delay)]
    lags = m.speed * dt * np.arange(1, m.delay + 1)
    S = np.zeros((len(idx), len(idx)))
    S[:2, :2] = P2
    for i, d in enumerate(lags):
        c = linalg.expm(F * d) @ P2  # Cov(x(s), x(s - d))
        S[:2, 2 + i] = S[2 + i, :2] = c[:, 0]
        for j in range(i, m.delay):
            S[2 + i, 2 + j] = S[2 + j, 2 + i] = (linalg.expm(F * (lags[j] - d)) @ P2)[0, 0]
    return S, idx


def at_rest(m: ReducedModel, dt: float) -> np.ndarray:
    """At rest in static equilibrium on the level: the vehicle displaced as its springs hold it on
    the wheelsets' levels, nothing moving, the data filter settled; the level, its slope and its
    past values (the delay line) as the spectrum has them."""
    S, idx = _level_history(m, dt)
    n = m.H.shape[1]
    nv = m.static.shape[0]
    T = np.zeros((n, len(idx)))
    for k, i in enumerate(idx):
        T[i, k] = 1.0
    T[:nv, 0] = m.static[:, 0]  # the leading wheelset's level
    if m.delay:
        for i, w in zip(*_history(m, m.lag_s / dt)[:2], strict=True):
            T[:nv, idx.index(i)] += w * m.static[:, 1]
    return T @ S @ T.T + 1e-16 * np.eye(n)


@njit(cache=True)
def _forward(x, P, Phis, Qs, h, ys, R, use, started):  # pragma: no cover - compiled
    """The Kalman filter over a chunk of steps (Phis[t], Qs[t]: the transition into step t; Joseph's
    update keeps the covariance symmetric positive semi-definite in floating point: the at-rest
    start's is of rank two, and the simple update lost it on smooth rail). Each step's smoother
    gain from the step before (Gin[t]) depends on the filter alone: computed here once, not at
    every backward pass over the lag."""
    T, n = ys.size, x.size
    xp, xf = np.empty((T, n)), np.empty((T, n))
    Pp, Pf = np.empty((T, n, n)), np.empty((T, n, n))
    Gin = np.zeros((T, n, n))
    ll = 0.0
    eye = np.eye(n)
    for t in range(T):
        if started or t > 0:
            x = Phis[t] @ x
            PF = Phis[t] @ P
            P = PF @ Phis[t].T + Qs[t]
            Gin[t] = np.linalg.solve(P, PF).T
        xp[t], Pp[t] = x, P
        if use[t]:
            Ph = P @ h
            S = max(h @ Ph, 0.0) + R
            e = ys[t] - h @ x
            K = Ph / S
            x = x + K * e
            IKH = eye - np.outer(K, h)
            P = IKH @ P @ IKH.T + R * np.outer(K, K)
            ll += -0.5 * (e * e / S + np.log(2 * np.pi * S))
        xf[t], Pf[t] = x, P
    return x, P, xp, Pp, xf, Pf, Gin, ll


@njit(cache=True)
def _backward(xf, Pf, xp, Pp, Gin):  # pragma: no cover - compiled
    """The Rauch-Tung-Striebel pass: smoothed means and covariances, and the gains (G[t] from
    step t to t + 1)."""
    T, n = xf.shape
    xs, Ps, G = np.empty((T, n)), np.empty((T, n, n)), np.zeros((T, n, n))
    xs[T - 1], Ps[T - 1] = xf[T - 1], Pf[T - 1]
    for t in range(T - 2, -1, -1):
        Gt = Gin[t + 1]
        xs[t] = xf[t] + Gt @ (xs[t + 1] - xp[t + 1])
        Ps[t] = Pf[t] + Gt @ (Ps[t + 1] - Pp[t + 1]) @ Gt.T
        G[t] = Gt
    return xs, Ps, G


class _Filter:
    """One hypothesis's Kalman filter (a start and a load), with the steps the smoother still needs."""

    def __init__(self, P0: np.ndarray, log_prior: float, r: int) -> None:
        n = P0.shape[0]
        self.r = r  # the level's index in the state
        self.x, self.P = np.zeros(n), P0.copy()
        self.ll = log_prior  # the prior's log-probability plus the data's log-likelihood so far
        self.started = False
        # per step not yet final: predicted and filtered mean and covariance, the smoother's gain into it
        self.xp, self.xf = np.zeros((0, n)), np.zeros((0, n))
        self.Pp, self.Pf = np.zeros((0, n, n)), np.zeros((0, n, n))
        self.Gin = np.zeros((0, n, n))

    def steps(self, Phis: np.ndarray, Qs: np.ndarray, h: np.ndarray, ys: np.ndarray, R: float,
              use: np.ndarray) -> None:
        self.x, self.P, xp, Pp, xf, Pf, Gin, ll = _forward(self.x, self.P, Phis, Qs, h, ys, R, use, self.started)
        self.started = True
        self.ll += ll
        self.xp, self.Pp = np.concatenate([self.xp, xp]), np.concatenate([self.Pp, Pp])
        self.xf, self.Pf = np.concatenate([self.xf, xf]), np.concatenate([self.Pf, Pf])
        self.Gin = np.concatenate([self.Gin, Gin])

    def smoothed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The RTS pass over the held steps: means (n_steps, n), the level's variance, and the
        smoother gains (for the covariance between steps); the covariances in ``_covs``."""
        xs, Ps, G = _backward(self.xf, self.Pf, self.xp, self.Pp, self.Gin)
        self._covs = Ps
        return xs, Ps[:, self.r, self.r].copy(), G

    def drop(self, k: int) -> None:
        """Forget the first k held steps (final)."""
        for name in ("xf", "Pf", "xp", "Pp", "Gin"):
            setattr(self, name, getattr(self, name)[k:])


@dataclass
class LevelSmoother:
    """One run's loaded level (geometry.csv's rows: chainage m, level m positive down, sd m), fed
    the measurements phase by phase.

    ``lag_m``: a row is final once the data reach this far beyond it (the node publishes it then).
    """

    cfg: Config
    lag_m: float
    notes: list[str] = field(default_factory=list)
    # the carriage's load relative to the config's (vehicle.mc), and its prior sd: the bank's loads
    # are weighed by it and by the data
    load_mean: float = 0.0
    load_sd: float | None = None  # None: sleepers.vehicle_uncertainty
    min_speed: float = MIN_SPEED  # m/s: the full bogie's delay line holds the wheelbase down to this

    def __post_init__(self) -> None:
        self.compliance, self.w0 = track_compliance(self.cfg)
        self.delay = 0  # the delay line's length, set with the filter's step (the full bogie's)
        self.r = -1  # the level's index in the state
        if self.load_sd is None:
            self.load_sd = self.cfg.sleepers.vehicle_uncertainty
        self.loads = tuple(self.load_mean + self.load_sd * g for g in GH_NODES) if self.load_sd > 0 else \
            (self.load_mean,)
        self._cfgs = [self.cfg.replace(vehicle={"mc": self.cfg.vehicle.mc * (1.0 + x)}) for x in self.loads]
        self._cache: dict[tuple[int, int, float], tuple[ReducedModel, np.ndarray, np.ndarray]] = {}
        self._filters: dict[tuple[str, float], _Filter] | None = None
        self.weights: dict[tuple[str, float], float] = {}  # the hypotheses' posterior probabilities
        self._fed = -1  # the last global 1 kHz index fed
        self._zi: np.ndarray | None = None  # the digital data filter's state
        self._sos: np.ndarray | None = None
        self._c: list[float] = []  # chainage of each held step
        self._final_c = -math.inf  # the last chainage given as final
        self.ahead = np.zeros((0, 3))  # the rows beyond the final ones, smoothed on the data so far

    # -- the model at a speed --------------------------------------------------------------------
    def _transition(self, load: int, speed: float, q: float, dt: float) -> tuple[ReducedModel, np.ndarray, np.ndarray]:
        """The model of the bank's load ``load`` at the speed and amplitude rounded to the cache's
        keys, and its transition and process noise over dt."""
        key = (load, int(round(speed / SPEED_STEP)), round(math.log(max(q, Q_FLOOR)), 2))
        if key not in self._cache:
            m = reduced_model(self._cfgs[load], key[1] * SPEED_STEP, math.exp(key[2]), self.compliance, self.delay)
            if m.delay and _history(m, m.lag_s / dt - 0.5)[2] and not any("delay line" in n for n in self.notes):
                self.notes.append(f"the run's level: below {self.min_speed * 3.6:.0f} km/h the trailing wheelset's "
                                  "level is taken where the delay line ends (nearer than the wheelbase)")
            if len(self._cache) >= CACHE_SIZE:  # a day's speeds and amplitudes: the oldest goes
                del self._cache[next(iter(self._cache))]
            self._cache[key] = (m, *discretise(m, dt))
        return self._cache[key]

    def feed(self, j0: int, chainage: np.ndarray, speed: np.ndarray, acc: np.ndarray, valid: np.ndarray,
             dt: float, noise_sd: float, q: float, emit: bool = True) -> np.ndarray:
        """Take the 1 kHz samples of global indices j0.. (those already fed are passed over);
        returns the rows that became final. ``emit`` False only filters (no row is wanted: the
        rail found smooth), forgetting the steps the lag has passed, so the run's filters stay
        ready for the rows wanted later."""
        skip = max(self._fed + 1 - j0, 0)
        if skip >= acc.size:
            return np.zeros((0, 3))
        chainage, speed, acc, valid = chainage[skip:], speed[skip:], acc[skip:], np.asarray(valid[skip:], bool)
        j0 += skip
        if self._sos is None:
            b, a = signal.butter(FILTER_ORDER, 2 * math.pi * FILTER_HZ, analog=True)
            bz, az = signal.bilinear(b, a, fs=1.0 / dt)
            self._sos = signal.tf2sos(bz, az)
            self._zi = np.zeros((self._sos.shape[0], 2))
            # the start state is that of the speed the run begins moving at
            v0 = max(float(speed[np.argmax(speed >= STANDING)]), 1.0)
            if self.cfg.vehicle.model != "half_bogie":
                self.delay = math.ceil(self.cfg.vehicle.wheelbase / (max(self.min_speed, SLOWEST) * DECIMATE * dt)) + 2
            prior = np.exp(-0.5 * ((np.asarray(self.loads) - self.load_mean) / max(self.load_sd, 1e-9)) ** 2)
            prior /= prior.sum()
            self._filters = {}
            for i, x in enumerate(self.loads):
                m = self._transition(i, v0, q, DECIMATE * dt)[0]
                self.r = m.r
                for start, P0 in (("at rest", at_rest(m, DECIMATE * dt)), ("in motion", stationary(m, DECIMATE * dt))):
                    self._filters[(start, x)] = _Filter(P0, math.log(0.5 * prior[i]), m.r)
            self._moving = 0  # samples fed while moving
        # standing, the data filter stops with the model's (STANDING): its state is the model's
        moving = speed >= STANDING
        a = np.where(valid, acc, 0.0)
        yf = np.zeros(a.size)
        if moving.any():
            yf[moving], self._zi = signal.sosfilt(self._sos, a[moving], zi=self._zi)
        # a step's datum is used if no invalid sample lies within the filter's memory before it
        bad = np.convolve((~valid).astype(float), np.ones(int(round(0.05 / dt))), mode="full")[: a.size] > 0
        R = noise_sd**2 * 2.0 * FILTER_HZ * dt * 1.03  # the white noise's variance through the filter
        idx = np.flatnonzero(moving & ((self._moving + np.cumsum(moving) - 1) % DECIMATE == 0))
        self._moving += int(np.count_nonzero(moving))
        self._fed = j0 + a.size - 1
        if idx.size:
            for i, x in enumerate(self.loads):
                mats = [self._transition(i, float(speed[k]), q, DECIMATE * dt) for k in idx]
                Phis = np.array([m[1] for m in mats])
                Qs = np.array([m[2] for m in mats])
                h = mats[0][0].H[0]
                for start in ("at rest", "in motion"):
                    self._filters[(start, x)].steps(Phis, Qs, h, yf[idx], R, ~bad[idx])
            self._c.extend(float(v) for v in chainage[idx])
        if not emit:
            self._forget(self._c[-1] - self.lag_m if self._c else -math.inf)
            return np.zeros((0, 3))
        return self._emit(self._c[-1] - self.lag_m if self._c else -math.inf)

    def _forget(self, until: float) -> None:
        """Drop the steps before chainage ``until`` unsmoothed: their rows are not wanted."""
        c = np.asarray(self._c)
        k = int(np.searchsorted(c, until, side="right")) - 1
        if k <= 0 or not math.isfinite(self.lag_m):
            return
        assert self._filters is not None
        for f in self._filters.values():
            f.drop(k)
        del self._c[:k]
        self._final_c = max(self._final_c, math.floor(float(c[k]) / GEOMETRY_STEP_M) * GEOMETRY_STEP_M)

    @property
    def fed(self) -> int:
        """The last global 1 kHz index fed (-1 before any)."""
        return self._fed

    def _weigh(self) -> dict[tuple[str, float], float]:
        """Each hypothesis's posterior probability."""
        assert self._filters is not None
        ll = {k: f.ll for k, f in self._filters.items()}
        top = max(ll.values())
        w = {k: math.exp(v - top) for k, v in ll.items()}
        total = sum(w.values())
        return {k: v / total for k, v in w.items()}

    def probability(self, start: str) -> float:
        """The posterior probability that the run began ``start`` (at rest, in motion)."""
        return sum(w for (s, _), w in self.weights.items() if s == start)

    def load(self) -> tuple[float, float]:
        """The carriage's load the data say (relative): the posterior's mean and sd over the bank."""
        m = sum(w * x for (_, x), w in self.weights.items())
        v = sum(w * (x - m) ** 2 for (_, x), w in self.weights.items())
        return m, math.sqrt(v)

    def _emit(self, until: float) -> np.ndarray:
        """Rows up to chainage ``until`` final (and ``ahead``, the rest so far): the smoother's
        pass over the held steps."""
        self.ahead = np.zeros((0, 3))
        if len(self._c) < 2:
            return np.zeros((0, 3))
        c = np.asarray(self._c)
        first = math.floor(self._final_c / GEOMETRY_STEP_M + 1e-9) + 1 if math.isfinite(self._final_c) else \
            math.ceil(c[0] / GEOMETRY_STEP_M - 1e-9)
        end = math.floor(c[-1] / GEOMETRY_STEP_M + 1e-9)
        last = math.floor(min(until, c[-1]) / GEOMETRY_STEP_M + 1e-9) if until > -math.inf else first - 1
        if end < first:
            return np.zeros((0, 3))
        said = bool(self.weights)
        self.weights = self._weigh()
        means, variances, ws = [], [], []
        for key, f in self._filters.items():
            if self.weights[key] < W_NEGLIGIBLE:  # (its smoother pass is not worth its cost)
                continue
            xs, var, _ = f.smoothed()
            means.append(xs[:, self.r])
            variances.append(var)
            ws.append(self.weights[key])
        w = np.array(ws)[:, None] / sum(ws)
        mean = np.sum(w * np.array(means), axis=0)
        var = np.sum(w * (np.array(variances) + (np.array(means) - mean) ** 2), axis=0)
        grid = np.arange(first, end + 1) * GEOMETRY_STEP_M
        every = np.column_stack([grid, np.interp(grid, c, mean) + self.w0, np.sqrt(np.interp(grid, c, var))])
        n_final = max(last - first + 1, 0)
        rows, self.ahead = every[:n_final], every[n_final:]
        if not n_final:
            self.weights = {} if not said else self.weights
            return rows
        if not said or until == math.inf:
            load, load_sd = self.load()
            self.notes.append(f"the run's level: begun at rest with probability {self.probability('at rest'):.2f}, "
                              f"the carriage's load {100 * load:+.0f} +- {100 * load_sd:.0f} %"
                              + (" (the run's end)" if until == math.inf else " (its first final rows)"))
        self._final_c = float(rows[-1, 0])
        # the steps wholly behind the last final row are not needed again
        # (the whole run's schedule keeps them all: its posterior between steps, SmoothedRun)
        k = max(int(np.searchsorted(c, self._final_c, side="right")) - 1, 0) if math.isfinite(self.lag_m) else 0
        for g in self._filters.values():
            g.drop(k)
        del self._c[:k]
        return rows

    def finish(self) -> np.ndarray:
        """The rows not yet final, smoothed over all the run's data (the run ends)."""
        return self._emit(math.inf)


@dataclass
class SmoothedRun:
    """A whole run's loaded level (the smoother over all its data) and its posterior."""

    chainage: np.ndarray
    level: np.ndarray  # m, positive down
    sd: np.ndarray  # m
    notes: list[str]
    _sm: LevelSmoother
    _W: np.ndarray  # (n_grid, n_steps) linear interpolation from the filter's steps to the grid

    def covariance(self, G: np.ndarray) -> np.ndarray:
        """(m, m) the posterior covariance of m linear functionals G (n_grid, m) of the level: each
        start's smoother covariance between steps (through the smoother's gains, backward), mixed
        with the spread between the starts' means."""
        g = self._W.T @ np.asarray(G, float)  # (n_steps, m)
        sm = self._sm
        assert sm._filters is not None
        r = sm.r
        out = np.zeros((g.shape[1], g.shape[1]))
        means, covs = [], []
        kept = [k for k in sm._filters if sm.weights[k] >= W_NEGLIGIBLE]
        for f in (sm._filters[k] for k in kept):
            xs, _, gains = f.smoothed()
            P = f._covs
            T = len(P)
            C = np.zeros_like(out)
            H = np.zeros((xs.shape[1], g.shape[1]))  # sum over later steps s of Cov(x_t, r_s) g_s
            for t in range(T - 1, -1, -1):
                if t < T - 1:
                    H = gains[t] @ (np.outer(P[t + 1][:, r], g[t + 1]) + H)
                cross = np.outer(g[t], H[r])
                C += P[t][r, r] * np.outer(g[t], g[t]) + cross + cross.T
            means.append(g.T @ xs[:, r])
            covs.append(C)
        w = np.array([sm.weights[k] for k in kept])
        w /= w.sum()
        mean = sum(wk * m for wk, m in zip(w, means, strict=True))
        for wk, m, C in zip(w, means, covs, strict=True):
            out += wk * (C + np.outer(m - mean, m - mean))
        return out


def load_prior(measured_load: tuple[float, float] | None, load_sd: float | None = None) -> dict[str, float | None]:
    """The bank's load prior (LevelSmoother's ``load_mean``, ``load_sd``): the load the train
    measured (`/vehicle/load`, as io.measurements.relative_load gives it: ln of mass / vehicle.mc,
    its sd), else the vehicle's own (``load_sd``, None: sleepers.vehicle_uncertainty)."""
    if measured_load is None:
        return {"load_mean": 0.0, "load_sd": load_sd}
    return {"load_mean": math.exp(measured_load[0]) - 1.0, "load_sd": float(measured_load[1])}


def smooth_run(cfg: Config, chainage: np.ndarray, acc: np.ndarray, valid: np.ndarray, dt: float, noise_sd: float,
               q: float, measured_load: tuple[float, float] | None = None,
               load_sd: float | None = None) -> SmoothedRun:
    """One run's level over all its data (offline: geometry.csv and quality.csv), with its
    posterior; the speed is the chainage's rate. ``measured_load`` (ln of mass / vehicle.mc, its
    sd; `/vehicle/load`) is the load's prior, else sleepers.vehicle_uncertainty (or ``load_sd``)."""
    speed = np.gradient(np.asarray(chainage, float), dt)
    moving = valid & (speed >= STANDING)
    slowest = max(float(np.min(speed[moving])) if np.any(moving) else MIN_SPEED, SLOWEST)
    sm = LevelSmoother(cfg, math.inf, min_speed=slowest, **load_prior(measured_load, load_sd))
    sm.feed(0, chainage, speed, acc, valid, dt, noise_sd, q)
    c_steps = np.asarray(sm._c)
    rows = sm.finish()
    c = rows[:, 0]
    j = np.clip(np.searchsorted(c_steps, c) - 1, 0, c_steps.size - 2)
    t = (c - c_steps[j]) / (c_steps[j + 1] - c_steps[j])
    W = np.zeros((c.size, c_steps.size))
    W[np.arange(c.size), j] = 1.0 - t
    W[np.arange(c.size), j + 1] = t
    return SmoothedRun(c, rows[:, 1], rows[:, 2], list(sm.notes), sm, W)
