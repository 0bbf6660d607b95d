"""The rail's level along one run: the amplitude carried from phase to phase, each phase's random
input (inference/irregularity.py), the refit when the fit finds the rail other than it was taken
for, and the loaded level a phase gives (geometry.csv).

The stepper (inference/phases.py) asks this what a phase's fit is whitened by, and after the fit
whether the phase must be made again at the level the fit found; nothing here knows the solvers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..model import simulation
from .irregularity import Q_GEOMETRY, RandomInput, ResponseCache, build, refined, spectrum_of

GEOMETRY_STEP_M = 0.25  # geometry.csv's spacing (CONVENTIONS.md)
REFIT_RATIO = 4.0  # an amplitude^2 that moves by more than this after the fit refits the phase once
# ... or a misfit variance: read before the fit (a run's first phase) it carries the start level's
# misfit, and a fit whitened by it took the noise for three times what it was
NU_REFIT = 2.0
Q_EPS = 1e-3  # amplitude^2 below which two amplitudes are alike (3 % of the spectrum's amplitude)
# amplitude^2 above which the sleeper grid is not read from the ripple: a level of 0.1 of the low
# spectrum's already moves the ripple's phase by more than the grid's tolerance (on the good line,
# 0.5, the grid read from it wandered by 0.2-0.5 m)
Q_GRID_OFF = 0.1**2
LEVEL_MOVED = math.log(1.15)  # a fitted level this far (ln) from the one the responses are on is refitted
REBUILD = math.log(1.05)  # the random input is rebuilt at a level this far (ln) from its own


def found_uneven(q: float) -> bool:
    """Is amplitude^2 q uneven enough to swamp the sleeper-passing ripple the grid is read from?"""
    return q > Q_GRID_OFF


@dataclass
class LevelCheck:
    """What a phase's fitted residual says about the rail's level (RailLevel.check)."""

    residual: np.ndarray  # the data less the fit on smooth rail
    q: float  # the amplitude^2 it says, carried to the next phase
    nu: float  # the misfit's variance over the sensor's noise
    refit: bool  # the phase is fitted again at these, or on its fitted profile
    note: str  # for phases.csv


class RailLevel:
    """The rail's level along one run: the amplitude carried from phase to phase (the rail's
    roughness is the line's, and changes slowly), each phase's random input, its level."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.mode = cfg.track.irregularity
        self.spectrum = spectrum_of(cfg)
        self.prior_q = cfg.track.irregularity_scale ** 2
        # the carried amplitude^2: auto reads it in the run's first phase; none is smooth rail
        self.q: float | None = {"auto": None, "none": 0.0}.get(self.mode, self.prior_q)
        self.nu = 1.0  # carried: the misfit's variance over the sensor's noise on this rail
        self.responses = ResponseCache(cfg)
        # the last phase's level at its nodes: (chainage, posterior mean as aligned)
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def active(self) -> bool:
        return self.mode != "none"

    def prepare(self, x_local: np.ndarray, mask: np.ndarray, sigma2: float, level: float
                ) -> tuple[RandomInput, float, float]:
        """This phase's random input and the amplitude^2 and noise excess its fit uses: the
        carried ones; a run's first phase (auto) is fitted as on smooth rail, and refitted if its
        fit finds the rail uneven (read before the fit, on the start profile, the amplitude carried
        that profile's misfit: a smooth start 2 m into field-like-7 went from 4.5 to 8.6 %)."""
        rough = build(x_local, mask, sigma2, level, self.cfg, self.spectrum, self.responses)
        if self.q is not None:
            return rough, self.q, self.nu
        return rough, 0.0, 1.0

    def moved(self, k_lin: np.ndarray, k: np.ndarray) -> bool:
        """Has the fit's level moved so far from the linearisation's that it must be made again?"""
        return abs(math.log(float(np.median(k)) / float(np.median(k_lin)))) > LEVEL_MOVED

    def relinearised(self, rough: RandomInput, k_lin: np.ndarray, k: np.ndarray, x_local: np.ndarray,
                     mask: np.ndarray, sigma2: float) -> RandomInput:
        """The random input at the fitted level, if it has moved from the one it was built at."""
        if abs(math.log(float(np.median(k)) / float(np.median(k_lin)))) <= REBUILD:
            return rough
        return build(x_local, mask, sigma2, float(np.median(k)), self.cfg, self.spectrum, self.responses)

    def phase_input(self, x_local: np.ndarray, mask: np.ndarray, sigma2: float, known: np.ndarray, n_model: int,
                    model: Config) -> tuple[RandomInput | None, float, float, np.ndarray | None]:
        """The rail level as this phase's random input (None with track.irregularity none), the
        amplitude^2 and noise excess its fit uses, and the profile the level's response is computed
        on: the sleepers known, then the level they end at."""
        if not self.active:
            return None, 0.0, 1.0, None
        ok = np.isfinite(known)
        level = float(np.median(known[ok])) if np.any(ok) else model.ce.D_mean
        k0 = np.full(n_model, float(known[ok][-1]) if np.any(ok) else level)
        k0[: known.size][ok] = known[ok]
        return (*self.prepare(x_local, mask, sigma2, level), k0)

    def exact(self, rough: RandomInput | None, q: float, k_lin: np.ndarray | None, x_local: np.ndarray,
              state: np.ndarray | None, mask: np.ndarray, sigma2: float, model: Config) -> RandomInput | None:
        """On rail taken as uneven, the level's exact response at every node, on the profile it is
        linearised at. Not a refinement the budget may leave out: with the impulse responses alone
        study 4.10's rail came out 0.5 to 1.7 times the truth off, against 0.17."""
        if rough is None or q <= 0 or rough.exact:
            return rough
        return refined(rough, k_lin, x_local, state, mask, sigma2, model, self.responses)

    def check(self, rough: RandomInput, k: np.ndarray, x_local: np.ndarray, state: np.ndarray | None,
              target: np.ndarray, mask: np.ndarray, sigma2: float, q: float, nu: float, k_lin: np.ndarray,
              model: Config) -> LevelCheck:
        """After a phase's fit k: the amplitude the fitted residual says (carried to the next phase)
        and whether the phase is fitted again, at that amplitude or on a profile far from the one
        the level's response was computed on."""
        fitted = simulation.simulate_batch(k[None, :], x_local, model, state)[0][0]
        residual = target - fitted
        q_after, nu_after, refit, note = self.after_fit(rough, residual, mask, sigma2, q, nu)
        return LevelCheck(residual, q_after, nu_after, refit or (q > 0 and self.moved(k_lin, k)), note)

    def refit_input(self, rough: RandomInput, k_lin: np.ndarray, k: np.ndarray, q_used: float, q_found: float,
                    x_local: np.ndarray, mask: np.ndarray, sigma2: float, model: Config
                    ) -> tuple[RandomInput, np.ndarray]:
        """The random input a refit uses, and the profile it is on: found uneven after a fit as on
        smooth rail, the prior's level (that fit took the level's response for support); else the
        fit's profile."""
        fresh = q_used == 0 and found_uneven(q_found)
        new_k = np.full(k.size, model.ce.D_mean) if fresh else k.copy()
        return self.relinearised(rough, k_lin, new_k, x_local, mask, sigma2), new_k

    @property
    def uneven(self) -> bool:
        """Is the rail, as the run has found it, uneven enough to swamp the sleeper-passing ripple
        the sleeper grid is read from?"""
        return self.q is not None and found_uneven(self.q)

    def after_fit(self, rough: RandomInput, residual: np.ndarray, mask: np.ndarray, sigma2: float,
                  q_used: float, nu_used: float = 1.0) -> tuple[float, float, bool, str]:
        """The amplitude^2 and noise excess the fitted residual says (carried to the next phase),
        whether the phase should be refitted with them, and a note for phases.csv."""
        q, nu, gain, why = rough.estimate(residual * np.sqrt(mask) / math.sqrt(sigma2))
        if self.mode != "auto":
            self.nu = nu if q else 1.0
            return q_used, self.nu, False, (f"rail level: the {self.spectrum} spectrum x{math.sqrt(q_used):.2g} "
                                            f"(given), misfit variance x{self.nu:.2g} the sensor's")
        if q is None:  # the data cannot tell: the prior's amplitude, said why
            self.q = self.prior_q if self.q is None else self.q
            return self.q, self.nu, False, (f"rail level: amplitude not estimated ({why}); kept "
                                            f"x{math.sqrt(self.q):.2g} of the {self.spectrum} spectrum")
        refit = (abs(math.log((q + Q_EPS) / (q_used + Q_EPS))) > math.log(REFIT_RATIO)
                 or (q > 0 and abs(math.log(nu / nu_used)) > math.log(NU_REFIT)))
        self.q, self.nu = q, nu
        said = ("smooth within what the data tell" if q == 0 else
                f"x{math.sqrt(q):.2g} of the {self.spectrum} spectrum, misfit variance x{nu:.2g} the sensor's")
        return q, nu, refit, f"rail level: {said} (2 ln L gain {gain:.1f})"

    def geometry(self, rough: RandomInput, residual: np.ndarray, mask: np.ndarray, sigma2: float, q: float,
                 nu: float, k: np.ndarray, x_lo: float, x_hi: float, origin: float) -> np.ndarray:
        """The loaded longitudinal level over the model-frame span [x_lo, x_hi): rows (chainage m,
        level m positive down, standard deviation m) every GEOMETRY_STEP_M, chainage = origin + x.

        The level is the rail top under this pass's static wheel load: the rail's own level (the
        posterior mean given the fitted support, from ``residual``, the data less the fit on smooth
        rail) plus the rail's static deflection under the wheelset on the fitted support. An
        accelerometer sees a level's curvature, not its height: each phase's level is given the
        height of the last phase's where both windows' data see it (read alone, phases met at
        steps of up to 1.4 mm; fitted with a slope too over the level behind the window, or
        conditioned on the last posterior, the level came out worse). The standard deviation is
        the posterior's, relative to the phase's mean level."""
        first = math.ceil((origin + x_lo) / GEOMETRY_STEP_M - 1e-9)
        last = math.ceil((origin + x_hi) / GEOMETRY_STEP_M - 1e-9)
        chain = np.arange(first, last) * GEOMETRY_STEP_M
        if chain.size == 0:
            return np.zeros((0, 3))
        x = chain - origin
        qg = max(q, Q_GEOMETRY)
        at = np.round(origin + rough.nodes, 6)
        mean, cov = rough.posterior(residual * np.sqrt(mask) / math.sqrt(sigma2), qg, nu)
        if self._last is not None:
            # the height the last phase gave the level where both phases' data see it: this
            # window's first metres, the last window's end
            prev = dict(zip(self._last[0], self._last[1], strict=True))
            both = np.array([i for i, c in enumerate(at) if c in prev and rough.nodes[i] >= x_lo], dtype=int)
            if both.size:
                mean = mean + float(np.mean(np.array([prev[c] for c in at[both]]) - mean[both]))
        self._last = (at, mean)
        n = rough.nodes.size
        centre = np.eye(n) - 1.0 / n
        sd_nodes = np.sqrt(np.maximum(np.diag(centre @ cov @ centre), 0.0))
        level = np.interp(x, rough.nodes, mean) + static_deflection(k, x, self.cfg)
        return np.column_stack([chain, level, np.interp(x, rough.nodes, sd_nodes)])


def static_deflection(k: np.ndarray, x: np.ndarray, cfg: Config) -> np.ndarray:
    """The rail top's static deflection under the leading wheelset at each model-frame position x
    (m, positive down): the wheelset's displacement less its contact's compression."""
    lead, squash = wheel_at_rest(cfg)
    return np.array([simulation.static_state(k, float(xi), cfg)[0, lead] for xi in x]) - squash


def wheel_at_rest(cfg: Config) -> tuple[int, float]:
    """The leading wheelset's degree of freedom and its contact's static compression (m): the rail
    top under it is the wheelset's displacement less that."""
    from ..model import vehicle

    vm = vehicle.model(cfg.vehicle)
    return int(vm.wheels[0]), float(vm.wheel_loads[0]) / cfg.vehicle.kH
