"""The sleeper grid against the odometry, read from the sleeper-passing ripple, along one run.

An odometer knows the chainage to metres, but the model must know where each sleeper is to a few
centimetres: the stiffness is read from the ripple the sleepers excite, and a fraction of a
sleeper's offset puts it out of phase (80-90 % error at a 0.47-sleeper offset). Each phase reads the
ripple's phase against the odometry's chainage, measured and simulated on a uniform track at the
known level, which gives the offset modulo one sleeper; the run's grid is a robust straight line in
the sleeper number through those readings (an odometer's offset is constant and its scale error
makes it drift linearly), so one phase's reading, which a uniform-track ripple model biases where
the stiffness changes, does not move the grid alone.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import Config
from ..model import simulation

# The sleeper grid's offset follows a robust straight line in the sleeper number from this many
# phase estimates on (the median before): an odometer's scale error of 0.3 % moves the grid by a
# sleeper in 180 m, and a median lagged it by 0.2 sleepers within 60 m (study 4.7, one pass 32.6 %
# off; 6.3-7.2 % from four estimates on; from three the line tilted on field-like-7's features).
MIN_SLOPE = 4
# scales of the level tried when the sleeper grid is read from the ripple (SleeperGrid.read)
RIPPLE_SCALES = np.array([0.6, 0.8, 1.0, 1.25, 1.6])
# a phase whose own grid estimate after its fit moves the grid by more than this fraction of a
# sleeper spacing is fitted once more on the moved grid (8 mm at 0.545 m)
REGRID = 0.015
# The grid's uncertainty carried into the sigma (SleeperGrid.sd): a run's first estimates were
# measured 10-40 mm off on a two-layer track (the ripple's phase moves with the level)
GRID_SD_FIRST = 0.015
GRID_LEVEL_SD = 0.10  # relative: how well the level is known that the grid's phase is read at
HISTORY = 12  # the last dozen phases (100 m): enough to average, short enough to follow


class SleeperGrid:
    """The run's readings of the grid's offset (m: the sleepers lie this far behind the odometry's
    grid) by phase start sleeper, and the line through them."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.history: list[tuple[float, float]] = []  # (phase start sleeper, sleeper offset, m)
        self.level_slope = 0.0  # m of grid per unit ln level, at the last reading

    def held(self, default: float) -> float:
        """The grid as the run last had it (``default`` before any reading)."""
        return default if not self.history else self.history[-1][1]

    def given(self, s0: int, shift: float) -> float:
        """A grid given from outside (a grid trial's): recorded as this phase's."""
        self.history.append((float(s0), shift))
        return shift

    def track(self, s0: int, raw: float) -> float:
        """The grid's offset at this phase from every reading of the run so far and this one
        (``raw``, made before its fit)."""
        Ls = self.cfg.track.sleeper_spacing
        hist = self.history
        if hist:  # the estimate is modulo one sleeper: take the one nearest the last
            last = hist[-1][1]
            raw = last + (raw - last + Ls / 2) % Ls - Ls / 2
        hist.append((float(s0), raw))
        del hist[:-HISTORY]
        x = np.array([h[0] for h in hist])
        y = np.array([h[1] for h in hist])
        if y.size < MIN_SLOPE:  # too few for a slope that one bad estimate cannot tilt: the median of
            # the earlier phases' estimates, each made on its fitted profile (this one's is made before
            # its fit, and biased where the level or a feature is not yet known: 40 mm seen)
            return float(np.median(y[:-1] if y.size > 1 else y))
        # Siegel's repeated median: for each estimate the median of its slopes to the others, then
        # the median of those; its breakdown point is a half (Theil-Sen's, 29 %, let one phase's
        # estimate in four tilt the line), and the median intercept
        with np.errstate(divide="ignore", invalid="ignore"):
            pair = (y[None, :] - y[:, None]) / (x[None, :] - x[:, None])
        np.fill_diagonal(pair, np.nan)
        slope = float(np.median(np.nanmedian(pair, axis=1)))
        return float(np.median(y - slope * x) + slope * s0)

    def retrack(self, s0: int, raw: float) -> float:
        """This phase's reading made again on its fitted profile replaces the one made before its
        fit; the grid at s0 from the readings so far, that one included."""
        self.history[-1] = (float(s0), raw)
        last = self.history.pop()
        got = self.track(s0, last[1])
        if len(self.history) < MIN_SLOPE:  # too few for a line: the median with this phase's estimate in
            got = float(np.median([h[1] for h in self.history]))
        return got

    def drop_last(self) -> None:
        """The phase's reading is not one (the rail turned out uneven: the ripple does not tell it)."""
        self.history.pop()

    def sd(self) -> float:
        """How well the grid this phase uses is known (m): the scatter of the run's estimates about
        their line (a robust std), and at least what a level known to GRID_LEVEL_SD moves the
        ripple's phase by (the estimates share that bias: measured +3 ... +7 mm on field-like-11 at
        120 km/h on a two-layer track, +15 mm at 160, where the ripple's phase moves 2 and 1.5 mm
        per percent of level; a quarter of that on a single layer); GRID_SD_FIRST before three."""
        y = np.array([h[1] for h in self.history])
        if y.size < 3:
            return GRID_SD_FIRST
        x = np.array([h[0] for h in self.history])
        fit = np.polyfit(x, y, 1) if y.size >= MIN_SLOPE else np.array([0.0, np.median(y)])
        r = y - np.polyval(fit, x)
        return float(max(1.4826 * np.median(np.abs(r - np.median(r))), GRID_LEVEL_SD * self.level_slope))

    def moved(self, before: float, after: float) -> bool:
        """Has the grid moved so far that the phase is fitted again on it?"""
        return abs(after - before) > REGRID * self.cfg.track.sleeper_spacing

    def read(self, x_local: np.ndarray, target: np.ndarray, mask: np.ndarray, known: np.ndarray,
             state: np.ndarray | None, s_model: np.ndarray, posterior: tuple | None) -> float:
        """This phase's reading before its fit: the ripple on the known sleepers and, ahead, on the
        sleepers as the previous phase's fit saw them (``posterior``: its look-ahead is this phase's
        kept section; a feature there would otherwise pull the ripple's phase toward it)."""
        level = float(np.nanmedian(known)) if np.isfinite(known).any() else self.cfg.ce.D_mean
        k = np.full(self.cfg.phases.model_sleepers, level)
        nk = self.cfg.phases.known
        k[:nk] = np.where(np.isfinite(known), known, level)
        if posterior is not None:
            ahead = [posterior[1][posterior[0][int(s)]] if int(s) in posterior[0] else np.nan for s in s_model[nk:]]
            ahead = np.exp(np.array(ahead))
            last = k[nk - 1]
            for i, a in enumerate(ahead):
                last = a if np.isfinite(a) else last
                k[nk + i] = last
        return self.ripple_offset(k, x_local, target, mask, state)

    def ripple_offset(self, k: np.ndarray, x_local: np.ndarray, target: np.ndarray, mask: np.ndarray,
                      state: np.ndarray | None) -> float:
        """The shift (m) of the sleeper grid that puts the ripple of profile k (its level scaled to
        the data's ripple amplitude) in phase with the data's: subtract it from the positions."""
        cfg = self.cfg
        Ls = cfg.track.sleeper_spacing
        # The ripple's phase depends on the level as well as on where the sleepers are: on a
        # two-layer track by 2 mm per percent of level at 120 km/h (the sleepers' inertia, w^2 ms
        # at 61 Hz, is of the order of the support), so a level 7 % off put the grid 15-30 mm off.
        # The ripple's amplitude grows with the level at 2 % per percent: the profile is scaled
        # until the model's amplitude is the data's, and the phase read at that scale.
        scales = RIPPLE_SCALES
        K = k[None, :] * scales[:, None]
        if state is None:
            states = None
        else:  # the carried state, its static part moved to each scaled profile's equilibrium
            x0 = x_local[0]
            base = simulation.static_state(k, x0, cfg)[0]
            states = np.repeat(state[None], scales.size, axis=0)
            for i, kk in enumerate(K):
                states[i, 0] += simulation.static_state(kk, x0, cfg)[0] - base
        acc = simulation.simulate_batch(K, x_local, cfg, states)[0]
        ph = np.exp(-2j * np.pi * x_local[1:] / Ls) * mask
        zm = np.sum((acc - np.mean(acc, axis=1, keepdims=True)) * ph[None, :], axis=1)
        zd = np.sum((target - np.sum(target * mask) / max(mask.sum(), 1.0)) * ph)
        if np.any(np.abs(zm) == 0) or abs(zd) == 0:
            return 0.0
        amp = np.log(np.abs(zm))
        angle = np.unwrap(np.angle(zm))
        # how far the grid read here moves per unit of ln level (m): what a level error costs it
        self.level_slope = float(abs(angle[-1] - angle[0]) / math.log(scales[-1] / scales[0]) * Ls / (2 * np.pi))
        if np.all(np.diff(amp) > 0):  # the amplitude rises with the level: read the phase where it meets the data's
            at = float(np.clip(np.log(abs(zd)), amp[0], amp[-1]))
            model_angle = float(np.interp(at, amp, angle))
        else:
            model_angle = float(angle[int(np.flatnonzero(scales == 1.0)[0])])
        return float(-((np.angle(zd) - model_angle + np.pi) % (2 * np.pi) - np.pi) * Ls / (2 * np.pi))
