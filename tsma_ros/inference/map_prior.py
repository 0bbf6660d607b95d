"""The map's prior in one run: the rail's level the map knows, taken out of each phase's data, the
map's stiffness as each sleeper's prior, and the test of the pass against it (live change alerts).

On uneven rail one pass cannot tell the support: the bogie's response to the rail's level is ten to
sixty times the support's (inference/irregularity.py). Once the map knows the unloaded level, that
response is known too: the model is linear in the level (the contact is a linear spring), so the
data less the response to the map's level, ridden on the map's support, is the support's own
signal on a rail as smooth as the map's level is good, plus the response to the level's error.
Each phase is then fitted as on smooth rail, with the rail level's `auto` amplitude reading what
the map left unexplained, and each sleeper enters with the map's ln k and sigma as its prior
(inference/solve_sleepers.py).

The train's odometry is not the map's frame: offsets of metres and scale errors of 0.2 % are the
normal case, and the level's response moves by a tenth of itself for a centimetre at the short
waves. So each phase fits the frame, map chainage = c + offset + scale (c - c_mid), by a
Gauss-Newton step on the level's response alone (the support's is a few percent of it), from a
search over +-``SEARCH_M`` in the run's first phase. Both are carried along the run.

Alerts: with the map's prior u ~ N(mu, P) on the window's ln k and the phase's posterior (mean m,
covariance C, the data and the prior together), a change d along a zone's indicator a has the
score s = a^T P^-1 (m - mu) and information I = a^T P^-1 a - a^T P^-1 C P^-1 a: z = s / sqrt(I),
delta = s / I (trackmap/bound.py's innovation information, in the phase's own terms). Every zone
of 1-5 sleepers that starts in the sleepers a phase makes final is tested once, against the
threshold z* for at most one false alert per 100 km (bound.threshold); overlapping zones give the
one of largest |z|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..io.measurements import Measurements
from ..model import simulation
from ..trackmap.belief import ALERT_CHANGE, zone_z
from ..trackmap.bound import threshold
from ..trackmap.prior import MapPrior
from .irregularity import END_M

# the level's response is simulated from static equilibrium this far behind the phase: against a whole
# run on the same model it was 3-4 % off from 10 m, 1.8-2 % from 20 m (test_map_prior)
LEAD_M = 20.0
SEARCH_M = 3.0  # the run's first phase searches its frame this far each way (odometry up to 2 m off)
SEARCH_STEP_M = 0.01
FRAME_H = 1e-3  # m: the offset's derivative is taken over this
SCALE_PRIOR = 3e-3  # the odometry's scale error, 1 sigma (the joint solve's ALIGN_SCALE)
LOAD_PRIOR_SD = 0.15  # ln: a carriage's load not measured (trackmap/joint.py's)
WIDTHS = (1, 2, 3, 4, 5)  # the zones tested, in sleepers
SEPARATION = 3  # sleepers between two alerts of one phase
FALSE_PER_100KM = 1.0


@dataclass
class Alert:
    chainage_m: float  # the zone's centre, in the map's frame
    length_m: float
    change: float  # the relative stiffness change, exp(delta) - 1
    z: float

    def row(self) -> list[float]:
        return [self.chainage_m, self.length_m, self.change, self.z]


@dataclass
class FrameFit:
    offset: float  # map chainage of the train's chainage c: c + offset + scale (c - c_ref)
    scale: float
    note: str


FRAME_DRIFT_M = 2e-3  # the frame's offset may wander this much a phase (odometry drift)
LOAD_DRIFT = 2e-3  # ... and the load's ln (a train's load does not change between stations)


@dataclass
class RunState:
    """The pass's own unknowns as the run's phases have told them (inference/map_check.py): the
    load's ln (mean, sd), the frame's sd (its mean is RunPrior's offset and scale)."""

    load: float = 0.0
    load_sd: float = LOAD_PRIOR_SD
    offset_sd: float = 0.05
    scale_sd: float = SCALE_PRIOR


@dataclass
class RunPrior:
    """The map prior as one run uses it: its frame against the train's odometry, carried."""

    prior: MapPrior
    cfg: Config
    inflation: float = 1.0  # the map's sigma is taken this many times wider (its own model error)
    offset: float | None = None  # None: not yet found (the run's first phase searches)
    scale: float = 0.0
    c_ref: float = 0.0  # the train's chainage the scale is about: map = c + offset + scale (c - c_ref)
    alerts: list[Alert] = field(default_factory=list)
    own: RunState = field(default_factory=RunState)

    def __post_init__(self) -> None:
        tr = self.cfg.track
        self.z_star = threshold(len(WIDTHS) * 100_000.0 / tr.sleeper_spacing, FALSE_PER_100KM)

    def new_run(self) -> None:
        """The run broke (a gap, a reset): the frame is searched again."""
        self.offset, self.scale, self.own = None, 0.0, RunState()

    def covers(self, c0: float, c1: float) -> bool:
        """Does the map hold the train's chainage c0..c1 (with the frame as last found)?"""
        lo, hi = self.prior.span
        off = self.offset or 0.0
        pad = 0.0 if self.offset is not None else SEARCH_M
        return c0 + off >= lo - pad and c1 + off <= hi + pad

    def to_map(self, c):
        """The map's chainage of the train's c, in the frame as last found."""
        return c + (self.offset or 0.0) + self.scale * (c - self.c_ref)

    def from_map(self, m):
        return (m - (self.offset or 0.0) + self.scale * self.c_ref) / (1.0 + self.scale)

    # -- the stiffness prior ----------------------------------------------------------------------
    def stiffness(self, sleepers: np.ndarray, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The map's ln k and sigma (inflated) at the run's global sleepers on a grid ``shift``
        from the odometry's (NaN beyond the map)."""
        tr = self.cfg.track
        c = self.to_map(tr.chainage(np.asarray(sleepers, dtype=float)) + shift)
        sc = self.prior.sleeper_chainage_m
        i = np.clip(np.searchsorted(sc, c), 1, sc.size - 1)
        i = np.where(np.abs(sc[i - 1] - c) < np.abs(sc[i] - c), i - 1, i)
        near = np.abs(sc[i] - c) <= 0.5 * tr.sleeper_spacing
        mu = np.where(near, self.prior.ln_k[i], np.nan)
        sd = np.where(near, self.inflation * self.prior.ln_k_std[i], np.nan)
        return mu, sd

    # -- the level's response ---------------------------------------------------------------------
    def _responses(self, c: np.ndarray, frames: list[tuple[float, float]], cfg: Config) -> np.ndarray:
        """(1 + len(frames), T) the sensor's acceleration over the train's chainage c (c[0] the
        state sample) on the map's support: on smooth rail, then on the map's level in each frame
        (offset, scale).

        One batch: the wheels run where frame 0 puts them, and a row's frame moves the level under
        them instead (the level at a point is the map's where that row's frame puts the wheel)."""
        tr = cfg.track
        Ls = tr.sleeper_spacing
        c_mid = self.c_ref
        o0, s0 = frames[0]
        m0 = c + o0 + s0 * (c - c_mid)
        behind = cfg.vehicle.wheelbase if cfg.vehicle.model == "bogie" else 0.0
        pad = max(abs(o - o0) + abs(s - s0) * float(c[-1] - c[0]) for o, s in frames)
        lo = float(m0[0]) - behind - END_M - pad
        c_first = math.floor((lo - tr.sleeper_offset) / Ls) * Ls + tr.sleeper_offset
        n_sl = int(math.ceil((float(m0[-1]) + END_M + pad - c_first) / Ls)) + 1
        k = np.exp(np.interp(c_first + Ls * np.arange(n_sl), self.prior.sleeper_chainage_m, self.prior.ln_k))
        step = float(np.median(np.diff(self.prior.level_chainage_m)))
        points = np.arange(0.0, (n_sl - 1) * Ls, step)
        c_of_p = (points + c_first - o0 + s0 * c_mid) / (1.0 + s0)  # the train chainage frame 0 puts there
        rows = [np.zeros(points.size)]
        for o, s in frames:
            at = c_of_p + o + s * (c_of_p - c_mid)
            rows.append(np.interp(at, self.prior.level_chainage_m, self.prior.level_m, left=0.0, right=0.0))
        K = np.repeat(k[None, :], len(rows), axis=0)
        acc, _ = simulation.simulate_batch(K, m0 - c_first, cfg, None, (points, np.stack(rows)))
        return acc

    def response(self, meas: Measurements, j_state: int, j_end: int, cfg: Config) -> tuple[np.ndarray, FrameFit]:
        """The map level's response at the phase's samples j_state+1 .. j_end-1 (buffer indices),
        in the frame fitted to them."""
        n_lead = int(round(LEAD_M / max(float(np.mean(meas.speed[j_state:j_end])), 1.0) / meas.dt))
        j_a = max(j_state - n_lead, 0)
        c = meas.chainage[j_a:j_end]
        y = meas.acc[j_a + 1 : j_end]
        ok = meas.valid[j_a + 1 : j_end]
        tail = j_state - j_a  # the phase's samples are the responses' [tail:]
        note = ""
        if self.offset is None:
            self.c_ref, self.scale = float(c[tail]), 0.0
            self.offset, note = self._search(c, y, ok, tail, cfg), "searched"
        # one Gauss-Newton step on (offset, scale), the map's whole track against the data, from the
        # frame carried (it moves by millimetres a phase); the level's response at the new frame is
        # the step's linear prediction
        o, s = self.offset, self.scale
        hs = FRAME_H / 10.0
        smooth, g0, go, gs = self._responses(c, [(o, s), (o + FRAME_H, s), (o, s + hs)], cfg)
        w = ok.astype(float)[tail:]
        r = (y - g0)[tail:] * w
        J = np.stack([(go - g0)[tail:] / FRAME_H, (gs - g0)[tail:] / hs], axis=1)
        Jw = J * w[:, None]
        sigma2 = max(float(np.mean(r**2)), 1e-30)
        H = Jw.T @ Jw / sigma2 + np.diag([0.0, 1.0 / SCALE_PRIOR**2])
        step = np.linalg.solve(H, Jw.T @ r / sigma2 - np.array([0.0, s / SCALE_PRIOR**2]))
        self.offset, self.scale = o + float(step[0]), s + float(step[1])
        g = (g0 - smooth)[tail:] + J @ step  # the level's own response: the model is linear in it
        return g, FrameFit(self.offset, self.scale, note)

    def grid_shift(self, c: float) -> float:
        """Where the map's sleepers lie behind the odometry's grid at the train's chainage c (m,
        within half a bay): the map's sleepers are the track's."""
        tr = self.cfg.track
        Ls = tr.sleeper_spacing
        m = self.to_map(c)
        sc = self.prior.sleeper_chainage_m
        i = int(np.clip(np.searchsorted(sc, m), 0, sc.size - 1))
        train_c = self.from_map(sc[i])  # a map sleeper in the train's chainage
        return float((train_c - tr.sleeper_offset + 0.5 * Ls) % Ls - 0.5 * Ls)

    def _search(self, c: np.ndarray, y: np.ndarray, ok: np.ndarray, tail: int, cfg: Config) -> float:
        """The offset whose response best fits the data, over +-SEARCH_M: one response on a grid
        covering every offset, slid along the samples (constant speed within a phase)."""
        g = self._responses(c, [(0.0, 0.0)], cfg)[1]
        # an offset o moves the level under the wheel by o: at speed v the response by o / v
        v = float(np.mean(np.diff(c))) if c.size > 1 else 1.0
        best, best_o = np.inf, 0.0
        offsets = np.arange(-SEARCH_M, SEARCH_M + 1e-9, SEARCH_STEP_M)
        idx = np.arange(tail, y.size)
        for o in offsets:
            gi = np.interp(idx + o / v, np.arange(g.size), g)
            r = (y[idx] - gi)[ok[idx]]
            cost = float(r @ r)
            if cost < best:
                best, best_o = cost, float(o)
        return best_o

    # -- the test against the map ---------------------------------------------------------------
    def test(self, cols: np.ndarray, mean: np.ndarray, cov: np.ndarray, final: np.ndarray) -> list[Alert]:
        """The zones that start at the map sleepers ``final`` tested against the map, from this
        pass's posterior (mean, covariance) of ln k at the map sleepers ``cols`` (consecutive), by
        the map's own rule (trackmap/belief.zone_z): a zone's mean update over its sd when nothing
        changed, the model's error in it included, beyond z* and by at least ALERT_CHANGE."""
        tr = self.cfg.track
        d = mean - self.prior.ln_k[cols]
        n = cols.size
        width = max(WIDTHS)
        band_post = np.zeros((n, width))
        for j in range(width):
            band_post[: n - j, j] = np.diagonal(cov, j)
        band_pred = np.zeros((n, width))
        band_pred[:, 0] = (self.inflation * self.prior.ln_k_std[cols]) ** 2  # the prior file's marginals
        start = np.isin(cols, final)
        cands = []
        for wdt in WIDTHS:
            if n < wdt:
                continue
            dm, z = zone_z(d, band_pred, band_post, np.ones(n, bool), wdt)
            for i in np.flatnonzero(start[: z.size] & (np.abs(z) >= self.z_star)
                                    & (np.abs(np.expm1(dm)) >= ALERT_CHANGE)):
                cands.append((abs(float(z[i])), int(i), wdt, float(dm[i]), float(z[i])))
        # the zone of largest |z| first; none within SEPARATION sleepers of one taken: the rail
        # spreads a wheel's load over about +-3 sleepers, and a loss pulls its neighbours' estimates
        found: list[Alert] = []
        taken = np.zeros(n, bool)
        for _, i, wdt, dm, z in sorted(cands, reverse=True):
            if taken[i : i + wdt].any():
                continue
            taken[max(i - SEPARATION, 0) : i + wdt + SEPARATION] = True
            centre = float(np.mean(self.prior.sleeper_chainage_m[cols[i : i + wdt]]))
            found.append(Alert(centre, wdt * tr.sleeper_spacing, math.expm1(dm), z))
        self.alerts.extend(found)
        return found
