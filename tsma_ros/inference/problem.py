"""One phase's problem: its data, mask, noise level, start state, sleeper grid and model.

The stepper (inference/phases.py) builds one per phase; every solver (solve_sleepers.py, and the
template solvers in phases.py) reads what it needs from it and calls its model helpers, so a solver
can be run, and tested, on a phase problem alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..config import CALIBRATED, Config, calibrated_value, section_of, with_calibrated
from ..model import simulation
from . import initial_state


@dataclass
class Weight:
    """What turns an acceleration difference (..., T) into the fit's residuals: each sample by
    sqrt(mask) / scale, then (on uneven rail) the whitening W of the rail level's response
    (inference/irregularity.py), so that the misfit is the data's under the level marginalised."""

    w: np.ndarray  # (T,) sqrt(mask) / scale
    W: np.ndarray | None = None  # (T, T), W^T W = (I + q Gw C0 Gw^T)^-1, or None: smooth rail

    def __call__(self, A: np.ndarray) -> np.ndarray:
        B = A * self.w
        return B if self.W is None else B @ self.W.T


@dataclass
class PhaseProblem:
    cfg: Config  # the inference model
    lin: Config  # the model the solvers linearise and screen on (fewer steps per sample)
    s_model: np.ndarray  # global indices of the model's sleepers (known, kept, look-ahead)
    known: np.ndarray  # (known,) stiffness of the sleepers behind, NaN where none is known yet
    x_local: np.ndarray  # wheelset chainage from the state sample on, from the model's first sleeper
    target: np.ndarray  # the measured acceleration over the objective's samples
    mask: np.ndarray  # 1 where a sample is measured, 0 in a gap
    state: np.ndarray | None  # the carried state at x_local[0], or None: static equilibrium
    sigma2: float  # the noise variance estimated from the signal
    correct: bool  # correct the start state from the data
    kept_samples: int  # the objective's first samples that lie over the kept sleepers
    deadline: float | None = None  # time.perf_counter() by which the solver must return
    grid_sd: float = 0.0  # how well the sleeper grid is known (m): its uncertainty enters the sigma
    white: np.ndarray | None = None  # the rail level's whitening (noise units), None on smooth rail

    def weight(self, scale: float) -> Weight:
        """sqrt(mask) / scale, whitened against the rail's level if it is uneven."""
        return Weight(np.sqrt(self.mask) / scale, self.white)

    @property
    def n_obj(self) -> float:
        return float(self.mask.sum())

    @property
    def floor(self) -> float:
        """The expected misfit of a perfect fit: the noise energy."""
        return max(self.n_obj * self.sigma2, 1e-30)

    def time_left(self) -> float:
        return float("inf") if self.deadline is None else self.deadline - time.perf_counter()

    def simulate(self, K: np.ndarray, model: Config | None = None) -> np.ndarray:
        """The bogie acceleration (P, T) for stiffness rows K (P, model sleepers)."""
        acc, _ = simulation.simulate_batch(K, self.x_local, model or self.cfg, self.state)
        return acc

    # -- the start state ---------------------------------------------------------------------
    def modes(self) -> tuple[tuple[int, int], ...]:
        return initial_state.modes_for(self.cfg.vehicle)

    def scale(self, noise_sd: float) -> np.ndarray:
        """The prior of each corrected mode over the noise, in the units of a G weighted by
        sqrt(mask) / noise_sd."""
        return initial_state.prior_scale(self.modes()) / noise_sd

    def state_response(self, k: np.ndarray, w: Weight, exact: bool = True
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The start state (the static one on k if none is carried), its acceleration, and G.

        G, a derivative, is the linearisation model's; the acceleration is the model's when
        ``exact`` (a search's basis needs none)."""
        st0 = simulation.static_state(k, self.x_local[0], self.cfg) if self.state is None else self.state

        def simulate(states: np.ndarray) -> np.ndarray:
            K = np.repeat(k[None, :], states.shape[0], axis=0)
            return simulation.simulate_batch(K, self.x_local, self.lin, states)[0]

        acc0, G = initial_state.response(simulate, st0, w, self.modes())
        if exact and self.lin is not self.cfg:
            acc0 = simulation.simulate_batch(k[None, :], self.x_local, self.cfg, st0)[0][0]
        return st0, acc0, G

    def start_basis(self, k: np.ndarray, w: Weight, noise_sd: float) -> tuple[np.ndarray, int]:
        """The start-state modes' basis on profile k (one for every candidate), and its cost in runs."""
        _, _, G = self.state_response(k, w, exact=False)
        return initial_state.basis(G, self.scale(noise_sd)), len(self.modes()) + 1

    def corrected_state(self, k: np.ndarray) -> tuple[np.ndarray, float, str]:
        """The winner's own start-state correction: the state, the objective with it, a note."""
        w = self.weight(1.0)
        noise_sd = float(np.sqrt(self.sigma2))
        st0, acc0, G = self.state_response(k, w)
        r = w(acc0 - self.target)
        delta = initial_state.correction(G, r, self.scale(noise_sd))
        objective_value = float(np.sum((r + G @ delta) ** 2))
        note = "start state corrected: " + initial_state.describe(delta, self.modes())
        return initial_state.perturbed(st0, delta, self.modes()), objective_value, note

    # -- what the model's parameters do to the fit -------------------------------------------
    def ripple(self, k: np.ndarray, w: Weight) -> np.ndarray:
        """The weighted sleeper-passing ripple of the model's acceleration on k: its content within
        25 % of the sleeper-passing frequency (the speed over the sleeper spacing)."""
        acc = self.simulate(k[None, :])
        dt = self.cfg.integrator.dt
        speed = float(np.mean(np.diff(self.x_local))) / dt
        f_sp = speed / self.cfg.track.sleeper_spacing
        spec = np.fft.rfft(acc[0])
        f = np.fft.rfftfreq(acc.shape[1], dt)
        spec[(f < 0.75 * f_sp) | (f > 1.25 * f_sp)] = 0.0
        return w(np.fft.irfft(spec, acc.shape[1]))

    def vehicle_jacobian(self, k: np.ndarray, w: Weight, own_model: bool, track: bool = False) -> np.ndarray:
        """Derivatives of the weighted residuals (T, m) in each calibrated property's relative change
        (CALIBRATED: the vehicle's, then the two-layer track's pad and sleeper mass; their columns are
        zeros unless ``track`` and the track is two-layer).

        For the published sigma the linearisation model's derivatives do; for the calibration's
        evidence (``own_model``) the model's own (with the one-step sleeper Jacobian its curvature
        in the carriage mass came out 25 % low: test_calibration's envelope check)."""
        h = 1e-2  # 1 %: inside the tolerance being propagated, far above the kernel's round-off
        lin = self.cfg if own_model else self.lin
        state, x0 = self.state, self.x_local[0]
        static0 = None if state is None else simulation.static_state(k, x0, lin)
        acc0, _ = simulation.simulate_batch(k[None, :], self.x_local, lin, state)
        cols = []
        for name in CALIBRATED:
            if section_of(name) == "track" and not (track and self.cfg.track.model == "two_layer"):
                cols.append(np.zeros(acc0.shape[1]))
                continue
            cfg = with_calibrated(lin, {name: calibrated_value(self.cfg, name) * (1.0 + h)})
            st = state
            if state is not None:
                # the carried state is in equilibrium with the nominal vehicle; a heavier carriage
                # would have arrived sitting lower on its springs, not dropping from where it was
                # (a softer pad: the rail lower on its sleepers)
                st = state.copy()
                st[0] += simulation.static_state(k, x0, cfg)[0] - static0[0]
            acc, _ = simulation.simulate_batch(k[None, :], self.x_local, cfg, st)
            cols.append(w(acc[0] - acc0[0]) / h)
        return np.stack(cols, axis=1)

    def level_jacobian(self, k: np.ndarray, w: Weight, n: int) -> np.ndarray:
        """Derivative of the weighted residuals (T,) in a common change of ln k of the model's
        first ``n`` sleepers (the final ones behind): how an error carried in them reaches this
        phase. The carried state sits higher on stiffer sleepers, and is moved with them."""
        h = 1e-2
        lin, state = self.lin, self.state
        shifted = k.copy()
        shifted[:n] *= np.exp(h)
        acc0, _ = simulation.simulate_batch(k[None, :], self.x_local, lin, state)
        st = state
        if state is not None:
            st = state.copy()
            st[0] += (simulation.static_state(shifted, self.x_local[0], lin)[0]
                      - simulation.static_state(k, self.x_local[0], lin)[0])
        acc1, _ = simulation.simulate_batch(shifted[None, :], self.x_local, lin, st)
        return w(acc1[0] - acc0[0]) / h
