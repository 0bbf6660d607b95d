"""The map's prior in one run: the map as the train holds it, the run's frame against it, and the
test of a pass against it (live change alerts). Each phase is checked by inference/map_check.py.

The train's odometry is not the map's frame: offsets of metres and scale errors of 0.2 % are the
normal case, and the level's response moves by a tenth of itself for a centimetre at the short
waves. So the run's first phase searches the offset over +-``SEARCH_M`` (the map level's response
slid along the data), and every phase then refines offset and scale, map chainage = c + offset +
scale (c - c_ref), with the run's load, as unknowns of its check; all three are carried along the
run (``RunState``).

Alerts are the map's own rule (trackmap/belief.zone_z): for every zone of 1-5 sleepers that starts
in the sleepers a phase makes final, the zone's mean update of ln k (this pass's posterior less the
map) over its sd when nothing changed (the map's variance less the posterior's, and the model's own
error, belief.MODEL_LNK_SD); an alert where |z| is beyond z* for at most one false alert per 100 km
(bound.threshold) and the change is at least belief.ALERT_CHANGE; overlapping zones give the one
of largest |z|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..model import sensitivity, simulation
from ..trackmap.belief import ALERT_CHANGE, zone_z
from ..trackmap.bound import threshold
from ..trackmap.prior import MapPrior
from .irregularity import END_M

SEARCH_M = 3.0  # the run's first phase searches its frame this far each way (odometry up to 2 m off)
SEARCH_STEP_M = 0.01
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
    zone: tuple[int, int] = (0, 0)  # the map's sleepers [lo, hi) it covers

    def row(self) -> list[float]:
        return [self.chainage_m, self.length_m, self.change, self.z]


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
    confirmed: bool = False  # a phase of the run has fitted the map (its frame is found)


@dataclass
class RunPrior:
    """The map prior as one run uses it: its frame against the train's odometry and the pass's own
    unknowns, carried; the changes it found. A new run (a gap, a reset) gets a new one
    (pipeline.py), whose first phase searches the frame again."""

    prior: MapPrior
    cfg: Config
    inflation: float = 1.0  # the map's sigma is taken this many times wider (its own model error)
    offset: float | None = None  # None: not yet found (the run's first phase searches)
    scale: float = 0.0
    c_ref: float = 0.0  # the train's chainage the scale is about: map = c + offset + scale (c - c_ref)
    alerts: list[Alert] = field(default_factory=list)
    own: RunState = field(default_factory=RunState)
    released: dict[int, float] = field(default_factory=dict)  # map sleeper -> ln k, of the zones found changed

    def __post_init__(self) -> None:
        tr = self.cfg.track
        self.z_star = threshold(len(WIDTHS) * 100_000.0 / tr.sleeper_spacing, FALSE_PER_100KM)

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

    # -- the run's frame --------------------------------------------------------------------------
    def _ride(self, c: np.ndarray, cfg: Config) -> np.ndarray:
        """(T,) the sensor's acceleration over the train's chainage c (c[0] the state sample) on the
        map's support and level, with the map's chainage taken as the train's."""
        tr = cfg.track
        Ls = tr.sleeper_spacing
        behind = sensitivity.behind_of(cfg)
        c_first = math.floor((float(c[0]) - behind - END_M - tr.sleeper_offset) / Ls) * Ls + tr.sleeper_offset
        n_sl = int(math.ceil((float(c[-1]) + END_M - c_first) / Ls)) + 1
        k = np.exp(np.interp(c_first + Ls * np.arange(n_sl), self.prior.sleeper_chainage_m, self.prior.ln_k))
        step = float(np.median(np.diff(self.prior.level_chainage_m)))
        points = np.arange(0.0, (n_sl - 1) * Ls, step)
        level = np.interp(points + c_first, self.prior.level_chainage_m, self.prior.level_m, left=0.0, right=0.0)
        return simulation.simulate_batch(k[None, :], c - c_first, cfg, None, (points, level))[0][0]

    def search(self, c: np.ndarray, y: np.ndarray, ok: np.ndarray, tail: int, cfg: Config) -> float:
        """The offset whose ride on the map best fits the data (samples ``tail``.. of y), over
        +-SEARCH_M: one ride slid along the samples (constant speed within a phase)."""
        g = self._ride(c, cfg)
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

    def forget(self, alerts: list[Alert]) -> None:
        """Alerts the check took back (the map did not explain the phase): as if never given."""
        self.alerts = [a for a in self.alerts if not any(a is b for b in alerts)]

    # -- the test against the map ---------------------------------------------------------------
    def candidates(self, cols: np.ndarray, mean: np.ndarray, cov: np.ndarray, ends: np.ndarray
                   ) -> list[tuple[float, int, int, float, float]]:
        """Every zone of WIDTHS sleepers whose last sleeper is flagged in ``ends`` (over ``cols``)
        that the map's rule (trackmap/belief.zone_z) finds changed, from this pass's posterior
        (mean, covariance) of ln k at the map sleepers ``cols`` (consecutive): a zone's mean update
        over its sd when nothing changed, the model's error in it included, beyond z* and by at
        least ALERT_CHANGE. As (|z|, first index in cols, sleepers, mean update of ln k, z)."""
        d = mean - self.prior.ln_k[cols]
        n = cols.size
        width = max(WIDTHS)
        band_post = np.zeros((n, width))
        for j in range(width):
            band_post[: n - j, j] = np.diagonal(cov, j)
        band_pred = np.zeros((n, width))
        band_pred[:, 0] = (self.inflation * self.prior.ln_k_std[cols]) ** 2  # the prior file's marginals
        out = []
        for wdt in WIDTHS:
            if n < wdt:
                continue
            dm, z = zone_z(d, band_pred, band_post, np.ones(n, bool), wdt)
            for i in np.flatnonzero(ends[wdt - 1 :] & (np.abs(z) >= self.z_star)
                                    & (np.abs(np.expm1(dm)) >= ALERT_CHANGE)):
                out.append((abs(float(z[i])), int(i), wdt, float(dm[i]), float(z[i])))
        return out

    def test(self, cols: np.ndarray, mean: np.ndarray, cov: np.ndarray, final: np.ndarray) -> list[Alert]:
        """The zones that end at the map sleepers ``final`` (a zone is tested once, when its data
        are all in) that ``candidates`` finds changed, as alerts: the zone of largest |z| first, and
        none within SEPARATION sleepers of one taken or of an alert this run has given (the rail
        spreads a wheel's load over about +-3 sleepers, and a loss pulls its neighbours' estimates;
        a change is alerted once). ``widen`` grows an alert over the rest of its change."""
        found: list[Alert] = []
        for _, i, wdt, dm, z in sorted(self.candidates(cols, mean, cov, np.isin(cols, final)), reverse=True):
            lo, hi = int(cols[i]), int(cols[i]) + wdt
            if any(lo < a.zone[1] + SEPARATION and hi > a.zone[0] - SEPARATION for a in self.alerts + found):
                continue
            found.append(self._alert(lo, hi, dm, z))
        self.alerts.extend(found)
        return found

    def _alert(self, lo: int, hi: int, dm: float, z: float) -> Alert:
        sc = self.prior.sleeper_chainage_m
        return Alert(float(np.mean(sc[lo:hi])), (hi - lo) * self.cfg.track.sleeper_spacing, math.expm1(dm), z,
                     (lo, hi))

    def widen(self, alert: Alert, lo: int, hi: int) -> None:
        """``alert``'s zone grown to cover map sleepers [lo, hi) too (the rest of its change, found
        once the alerted part was released)."""
        grown = self._alert(min(alert.zone[0], lo), max(alert.zone[1], hi), 0.0, 0.0)
        alert.chainage_m, alert.length_m, alert.zone = grown.chainage_m, grown.length_m, grown.zone
