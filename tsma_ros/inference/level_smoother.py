"""The run's loaded level as one estimate, live (issue 35, item 4): a Kalman filter and
Rauch-Tung-Striebel smoother on the vehicle above its wheelset, with the rail's level in the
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

Two schedules of one problem: ``feed`` makes the level final LAG behind the newest data
(fixed-lag: the smoother's backward pass over the rows not yet final), ``finish`` smooths what is
left over all the run's data. The node publishes the first; `tsma replay` writes the same rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, signal

from ..config import GRAVITY, Config
from ..model import irregularity as irr

FILTER_HZ = 20.0  # the data's low-pass: above it the wheelset-track resonance (about 40-50 Hz)
FILTER_ORDER = 4
DECIMATE = 10  # the filter's step: every 10th 1 kHz sample (100 Hz, five times the low-pass)
SPEED_STEP = 0.05  # m/s: transition matrices are cached at speeds rounded to this
Q_FLOOR = 1e-4  # amplitude^2 below which the spectrum is held (smooth rail still has a level)
GEOMETRY_STEP_M = 0.25  # geometry.csv's spacing (CONVENTIONS.md)
# the states: carriage, frame, wheelset (displacement, velocity), the level and its slope (m/m),
# then the data filter's
ZC, VC, ZB, VB, ZW, VW, R, RX = range(8)
N_VEHICLE = 8


def track_spring(cfg: Config) -> tuple[float, float]:
    """The rail's static stiffness at the wheelset (N/m) on uniform support at ce.D_mean, and its
    static deflection under the wheel load (m): the loaded level's mean offset."""
    from .rail_level import static_deflection

    Ls = cfg.track.sleeper_spacing
    k = np.full(80, cfg.ce.D_mean)
    w = float(static_deflection(k, np.array([40.5 * Ls]), cfg)[0])
    return cfg.vehicle.total_mass * GRAVITY / w, w


@dataclass(frozen=True)
class ReducedModel:
    """The continuous-time model at a speed: dx/dt = A x + B w (w white, intensity q_c), the data
    y = H x + noise."""

    A: np.ndarray
    B: np.ndarray
    q_c: float
    H: np.ndarray


def reduced_model(cfg: Config, speed: float, q: float, kt: float) -> ReducedModel:
    """The half bogie (carriage, frame, wheelset) on the track spring kt, riding the level of the
    config's spectrum at amplitude^2 q, seen through the data filter, at ``speed`` m/s."""
    V = cfg.vehicle
    ke = 1.0 / (1.0 / kt + 1.0 / V.kH)
    wr, wc = irr.OMEGA_R, irr.OMEGA_C
    b, a = signal.butter(FILTER_ORDER, 2 * math.pi * FILTER_HZ, analog=True)
    Af, Bf, Cf, Df = signal.tf2ss(b, a)
    n = N_VEHICLE + Af.shape[0]
    A = np.zeros((n, n))
    A[ZC, VC] = A[ZB, VB] = A[ZW, VW] = 1.0
    A[VC, [ZC, VC, ZB, VB]] = np.array([-V.ks, -V.cs, V.ks, V.cs]) / V.mc
    A[VB, [ZC, VC, ZB, VB, ZW, VW]] = np.array([V.ks, V.cs, -(V.ks + V.kp), -(V.cs + V.cp), V.kp, V.cp]) / V.mb
    A[VW, [ZB, VB, ZW, VW, R]] = np.array([V.kp, V.cp, -(V.kp + ke), -V.cp, ke]) / V.mw
    A[R, RX] = speed
    A[RX, R], A[RX, RX] = -speed * wr * wc, -speed * (wr + wc)
    acc = A[VB, :N_VEHICLE]  # the frame's acceleration: what the accelerometer measures
    A[N_VEHICLE:, :N_VEHICLE] = Bf @ acc[None, :]
    A[N_VEHICLE:, N_VEHICLE:] = Af
    B = np.zeros((n, 1))
    B[RX, 0] = 1.0
    H = np.zeros((1, n))
    H[0, N_VEHICLE:] = Cf[0]
    H[0, :N_VEHICLE] += Df[0, 0] * acc
    # white noise in space of intensity pi A_v Oc^2 q through 1/((s+Or)(s+Oc)) is the one-sided
    # spectrum S; at speed v its slope's driving noise has intensity v times that in time
    spectrum = "high" if cfg.track.irregularity == "high" else "low"
    q_c = math.pi * irr.A_V[spectrum] * wc**2 * max(q, Q_FLOOR) * speed
    return ReducedModel(A, B, q_c, H)


def discretise(m: ReducedModel, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition and process noise over dt (Van Loan)."""
    n = m.A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -m.A
    M[:n, n:] = (m.B @ m.B.T) * m.q_c
    M[n:, n:] = m.A.T
    E = linalg.expm(M * dt)
    Phi = E[n:, n:].T
    Q = Phi @ E[:n, n:]
    return Phi, 0.5 * (Q + Q.T)


def stationary(m: ReducedModel) -> np.ndarray:
    """The state's covariance of a vehicle long in motion on this rail."""
    return linalg.solve_continuous_lyapunov(m.A, -(m.B @ m.B.T) * m.q_c)


def at_rest(m: ReducedModel) -> np.ndarray:
    """At rest in static equilibrium on the level: every mass displaced as the rail is, nothing
    moving, the data filter settled; the level and its slope as the spectrum has them."""
    P = stationary(m)
    T = np.zeros((m.A.shape[0], 2))
    T[[ZC, ZB, ZW, R], 0] = 1.0
    T[RX, 1] = 1.0
    return T @ P[np.ix_([R, RX], [R, RX])] @ T.T + 1e-16 * np.eye(m.A.shape[0])


class _Filter:
    """One start hypothesis's Kalman filter, with the history the smoother needs."""

    def __init__(self, P0: np.ndarray) -> None:
        n = P0.shape[0]
        self.x, self.P = np.zeros(n), P0.copy()
        self.ll = 0.0
        self.started = False
        # per step not yet final: filtered and predicted mean and covariance, and the transition
        # into the step
        self.xf: list[np.ndarray] = []
        self.Pf: list[np.ndarray] = []
        self.xp: list[np.ndarray] = []
        self.Pp: list[np.ndarray] = []
        self.Phi: list[np.ndarray] = []

    def step(self, Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, y: float, R: float, use: bool) -> None:
        if self.started:
            self.x = Phi @ self.x
            self.P = Phi @ self.P @ Phi.T + Q
        self.started = True
        self.xp.append(self.x)
        self.Pp.append(self.P)
        self.Phi.append(Phi)
        if use:
            h = H[0]
            Ph = self.P @ h
            S = max(float(h @ Ph), 0.0) + R
            e = y - float(h @ self.x)
            K = Ph / S
            self.x = self.x + K * e
            # Joseph's form: the covariance stays symmetric positive semi-definite in floating point
            # (the at-rest start's is of rank two, and the simple update lost it on smooth rail)
            IKH = np.eye(K.size) - np.outer(K, h)
            self.P = IKH @ self.P @ IKH.T + R * np.outer(K, K)
            self.ll += -0.5 * (e * e / S + math.log(2 * math.pi * S))
        self.xf.append(self.x)
        self.Pf.append(self.P)

    def smoothed(self) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """The RTS pass over the held steps: means (n_steps, n), the level's variance, and the
        smoother gains (for the covariance between steps)."""
        T = len(self.xf)
        xs = np.empty((T, self.x.size))
        var = np.empty(T)
        gains: list[np.ndarray] = [np.zeros((self.x.size, self.x.size))] * T
        x, P = self.xf[-1], self.Pf[-1]
        xs[-1], var[-1] = x, P[R, R]
        covs = [P]
        for t in range(T - 2, -1, -1):
            G = np.linalg.solve(self.Pp[t + 1], self.Phi[t + 1] @ self.Pf[t]).T
            x = self.xf[t] + G @ (x - self.xp[t + 1])
            P = self.Pf[t] + G @ (P - self.Pp[t + 1]) @ G.T
            xs[t], var[t] = x, P[R, R]
            gains[t] = G
            covs.append(P)
        self._covs = covs[::-1]
        return xs, var, gains

    def drop(self, k: int) -> None:
        """Forget the first k held steps (final)."""
        for name in ("xf", "Pf", "xp", "Pp", "Phi"):
            del getattr(self, name)[:k]


@dataclass
class LevelSmoother:
    """One run's loaded level (geometry.csv's rows: chainage m, level m positive down, sd m), fed
    the measurements phase by phase.

    ``lag_m``: a row is final once the data reach this far beyond it (the node publishes it then).
    """

    cfg: Config
    lag_m: float
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.kt, self.w0 = track_spring(self.cfg)
        self._cache: dict[tuple[int, float], tuple[ReducedModel, np.ndarray, np.ndarray]] = {}
        self._filters: dict[str, _Filter] | None = None
        self.weights: dict[str, float] = {}  # the starts' posterior probabilities at the last rows
        self._fed = -1  # the last global 1 kHz index fed
        self._zi: np.ndarray | None = None  # the digital data filter's state
        self._sos: np.ndarray | None = None
        self._c: list[float] = []  # chainage of each held step
        self._final_c = -math.inf  # the last chainage given as final
        self.ahead = np.zeros((0, 3))  # the rows beyond the final ones, smoothed on the data so far

    # -- the model at a speed --------------------------------------------------------------------
    def _transition(self, speed: float, q: float, dt: float) -> tuple[ReducedModel, np.ndarray, np.ndarray]:
        """The model at the speed and amplitude rounded to the cache's keys, and its transition and
        process noise over dt."""
        key = (int(round(speed / SPEED_STEP)), round(math.log(max(q, Q_FLOOR)), 2))
        if key not in self._cache:
            m = reduced_model(self.cfg, key[0] * SPEED_STEP, math.exp(key[1]), self.kt)
            self._cache[key] = (m, *discretise(m, dt))
        return self._cache[key]

    def feed(self, j0: int, chainage: np.ndarray, speed: np.ndarray, acc: np.ndarray, valid: np.ndarray,
             dt: float, noise_sd: float, q: float) -> np.ndarray:
        """Take the 1 kHz samples of global indices j0.. (those already fed are passed over);
        returns the rows that became final."""
        skip = max(self._fed + 1 - j0, 0)
        if skip >= acc.size:
            return np.zeros((0, 3))
        chainage, speed, acc, valid = chainage[skip:], speed[skip:], acc[skip:], np.asarray(valid[skip:], bool)
        j0 += skip
        if self._sos is None:
            m = self._transition(max(float(np.mean(speed)), 1.0), q, DECIMATE * dt)[0]
            b, a = signal.butter(FILTER_ORDER, 2 * math.pi * FILTER_HZ, analog=True)
            bz, az = signal.bilinear(b, a, fs=1.0 / dt)
            self._sos = signal.tf2sos(bz, az)
            self._zi = np.zeros((self._sos.shape[0], 2))
            self._filters = {"at rest": _Filter(at_rest(m)), "in motion": _Filter(stationary(m))}
            self._first = j0
        a = np.where(valid, acc, 0.0)
        yf, self._zi = signal.sosfilt(self._sos, a, zi=self._zi)
        # a step's datum is used if no invalid sample lies within the filter's memory before it
        bad = np.convolve((~valid).astype(float), np.ones(int(round(0.05 / dt))), mode="full")[: a.size] > 0
        R = noise_sd**2 * 2.0 * FILTER_HZ * dt * 1.03  # the white noise's variance through the filter
        for i in range(a.size):
            j = j0 + i
            if (j - self._first) % DECIMATE:
                continue
            m, Phi, Q = self._transition(float(speed[i]), q, DECIMATE * dt)
            for f in self._live():
                f.step(Phi, Q, m.H, float(yf[i]), R, not bad[i])
            self._c.append(float(chainage[i]))
        self._fed = j0 + a.size - 1
        return self._emit(self._c[-1] - self.lag_m if self._c else -math.inf)

    @property
    def fed(self) -> int:
        """The last global 1 kHz index fed (-1 before any)."""
        return self._fed

    def _live(self) -> list[_Filter]:
        assert self._filters is not None
        return list(self._filters.values())

    def _weigh(self) -> dict[str, float]:
        """Each start's posterior probability (equal priors)."""
        assert self._filters is not None
        ll = {k: f.ll for k, f in self._filters.items()}
        top = max(ll.values())
        w = {k: math.exp(v - top) for k, v in ll.items()}
        total = sum(w.values())
        return {k: v / total for k, v in w.items()}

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
        means, variances = [], []
        for f in self._filters.values():
            xs, var, _ = f.smoothed()
            means.append(xs[:, R])
            variances.append(var)
        w = np.array(list(self.weights.values()))[:, None]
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
            self.notes.append("the run's level: begun at rest with probability "
                              f"{self.weights['at rest']:.2f}, in motion {self.weights['in motion']:.2f}"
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
        out = np.zeros((g.shape[1], g.shape[1]))
        means, covs = [], []
        for f in sm._filters.values():
            xs, _, gains = f.smoothed()
            P = f._covs
            T = len(P)
            C = np.zeros_like(out)
            H = np.zeros((xs.shape[1], g.shape[1]))  # sum over later steps s of Cov(x_t, r_s) g_s
            for t in range(T - 1, -1, -1):
                if t < T - 1:
                    H = gains[t] @ (np.outer(P[t + 1][:, R], g[t + 1]) + H)
                cross = np.outer(g[t], H[R])
                C += P[t][R, R] * np.outer(g[t], g[t]) + cross + cross.T
            means.append(g.T @ xs[:, R])
            covs.append(C)
        w = np.array([sm.weights[k] for k in sm._filters])
        mean = sum(wk * m for wk, m in zip(w, means, strict=True))
        for wk, m, C in zip(w, means, covs, strict=True):
            out += wk * (C + np.outer(m - mean, m - mean))
        return out


def smooth_run(cfg: Config, chainage: np.ndarray, acc: np.ndarray, valid: np.ndarray, dt: float, noise_sd: float,
               q: float) -> SmoothedRun:
    """One run's level over all its data (offline: geometry.csv and quality.csv), with its
    posterior; the speed is the chainage's rate."""
    sm = LevelSmoother(cfg, math.inf)
    speed = np.gradient(np.asarray(chainage, float), dt)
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
