"""The ``sleepers`` solver on a phase problem: one ln k per sleeper, and the fixed-lag smoother.

Each phase fits every sleeper of the belief's window (inference/belief.py: the sleepers not yet
final, through this phase's look-ahead) by the regularised Gauss-Newton of inference/sleepers.py:
this phase's data, re-linearised at every iterate, plus what the earlier phases' data said
(the belief's information) plus the regulariser on the window's neighbouring differences, tied to
the last final sleeper. Its data enter the belief from the samples over its kept sleepers; the
sleepers kept ``lag`` phases ago are then final, and leave the window. With lag 0 every phase's
kept sleepers are final at once, as the per-phase fit was, but the next phase still starts from
what this phase's data said of its look-ahead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import CALIBRATED, TRACK_PROPERTIES, VEHICLE_PROPERTIES
from ..model import simulation
from . import calibration, initial_state, sleepers
from .belief import TrackBelief, data_factor
from .problem import PhaseProblem, Weight

# Sleepers behind the window's start whose stiffness one wheelset's data still see: the rail
# spreads a wheel load over about +-3 sleepers (1/beta = 0.83 m on 60 MN/m; e^(-beta x) is 0.07 at
# 4 sleepers). The bogie's trailing wheelset runs a wheelbase behind the leading one.
BEHIND = 4
GRID_STEP = 2.0e-3  # m: the shift the grid's derivative is taken over
# theta: the vehicle's and the track's properties, the ripple's amplitude, and the sleeper grid's
# shift (m): their sensitivities are chained along the line, each published with its uncertainty
RIPPLE = len(CALIBRATED)
GRID = RIPPLE + 1
N_THETA = GRID + 1
N_VEHICLE = len(VEHICLE_PROPERTIES)


# the support's level where a run starts on uneven rail, which one pass cannot tell (ln k): the
# paper's prior on its baseline, ce.D_std over ce.D_mean
LEVEL_PRIOR = 20.0 / 60.0
# ... and with it its slope and curvature over the window: with the level alone taken out, the
# later phases' levels drifted through their slopes (223 % off, +-1 sigma 24 %); with these three,
# 76 % and 53 % on field-like-7 (+-2 sigma 84 %)
LEVEL_SHAPES = 3


def _with_level(Q: np.ndarray | None, pb: PhaseProblem, k: np.ndarray, in_w: np.ndarray, w: Weight) -> np.ndarray:
    """The basis Q (T, m) of what is projected out of the data, with the window's smooth shapes of
    ln k: its level, slope and curvature over the window (Legendre polynomials of degree 0..
    LEVEL_SHAPES-1)."""
    h = 1e-2
    i = np.flatnonzero(in_w)
    t = np.linspace(-1.0, 1.0, i.size)
    K = [k]
    for d in range(LEVEL_SHAPES):
        shape = np.polynomial.legendre.legval(t, np.eye(LEVEL_SHAPES)[d])
        kk = k.copy()
        kk[i] = k[i] * np.exp(h * shape)
        K.append(kk)
    acc = pb.simulate(np.stack(K), pb.lin)
    cols = np.stack([w(acc[d + 1] - acc[0]) / h for d in range(LEVEL_SHAPES)], axis=1)
    if Q is not None:
        cols = np.concatenate([Q, cols], axis=1)
    q, _ = np.linalg.qr(cols)
    return q


@dataclass
class Final:
    """Sleepers that are final: global index, stiffness, standard deviation (N/m)."""

    sleeper: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    stiffness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stddev: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __add__(self, other: Final) -> Final:
        return Final(np.concatenate([self.sleeper, other.sleeper]), np.concatenate([self.stiffness, other.stiffness]),
                     np.concatenate([self.stddev, other.stddev]))

    def __len__(self) -> int:
        return int(self.sleeper.size)


@dataclass
class Solution:
    k: np.ndarray  # (model sleepers,) the best profile
    stddev: np.ndarray  # (model sleepers,) NaN where the solver gives none
    objective: float  # Eq. 7 at the best profile
    iterations: int
    simulations: int
    notes: list[str]
    params: np.ndarray
    final: Final | None = None  # the sleepers this phase made final (None: its kept sleepers)
    evidence: calibration.VehicleEvidence | None = None
    score: float = float("nan")  # misfit plus the regulariser, noise energies: comparable at one lam
    lam_relative: float = float("nan")  # the smoothing weight chosen, relative to mean diag(J^T J)


class SleepersSolver:
    """The sleepers solver's state along the run: the belief and the last final sleeper."""

    def __init__(self) -> None:
        self.belief: TrackBelief | None = None
        self.var: np.ndarray = np.zeros(0)  # published variance of ln k of each window sleeper
        self.sens: np.ndarray = np.zeros((0, N_THETA))  # d ln k / d theta of each window sleeper
        self.cov_diag: np.ndarray = np.zeros(0)  # the posterior's own variance (the next anchor's)
        # the last final sleeper: global index -> (ln k, its posterior variance, its sensitivity)
        self.anchor: dict[int, tuple[float, float, np.ndarray]] = {}
        self.posterior: tuple[dict[int, int], np.ndarray, np.ndarray] | None = None
        self._kept_end = 0  # one past the last sleeper a phase has kept (the look-ahead follows)

    def follows(self, first_fitted: int) -> bool:
        """Does a phase whose first fitted sleeper is ``first_fitted`` continue the belief?"""
        return self.belief is not None and self._kept_end == first_fitted

    def flush(self) -> Final:
        """Every window sleeper a phase has kept is final now (the run breaks, or ends)."""
        b = self.belief
        if b is None:
            return Final()
        n = self._kept_end - b.lo
        out = self._final(b.lo, n)
        self.belief = None
        self.posterior = None
        return out

    def _final(self, lo: int, n: int) -> Final:
        b = self.belief
        i = np.arange(n) + (lo - b.lo)
        s = lo + np.arange(n)
        k = np.exp(b.mean[i])
        if n:
            last = int(i[-1])
            self.anchor = {int(s[-1]): (float(b.mean[last]), float(self.cov_diag[last]), self.sens[last].copy())}
        return Final(s, k, k * np.sqrt(self.var[i]))

    def solve(self, pb: PhaseProblem, lag: int, collect_vehicle: bool = False) -> Solution:
        """Fit the window on this phase's data; the sleepers kept ``lag`` phases ago become final."""
        cfg = pb.cfg
        ph, sl = cfg.phases, cfg.sleepers
        b, fresh = self._open(pb)
        in_w = pb.s_model >= b.lo
        iw = b.index(pb.s_model[in_w])
        w = pb.weight(math.sqrt(pb.sigma2))
        profiles = self._profiles(pb, b, in_w, iw)
        Q, sims = None, 0
        start = math.log(pb.known[-1]) if np.isfinite(pb.known[-1]) else math.log(cfg.ce.D_mean)
        k0 = np.full(pb.s_model.size, math.exp(start)) if fresh else profiles(b.mean[None])[0]
        if pb.correct:  # the start-state correction, one basis for every candidate, at the start level
            Q, sims = pb.start_basis(k0, w, 1.0)
        uneven = pb.white is not None
        if uneven:
            # On uneven rail one pass does not tell the support's level: what tells it is the level's
            # response through the wheel-rail resonance, and that lever (15 chi-square units for 40 %
            # of level on field-like-7) is smaller than the model's own error there (the converged
            # model's response differs by 0.2 noise sigmas a sample): fitted, the level went 40-150 %
            # off with a sigma of 10-20 %. The level's direction is taken out of the data, and the
            # level is the anchor's (the run's first phase: the prior's, ce.D_mean +- LEVEL_PRIOR).
            Q = _with_level(Q, pb, k0, in_w, w)
            sims += LEVEL_SHAPES + 1

        def residuals(U: np.ndarray, model=pb.lin) -> np.ndarray:
            R = w(pb.simulate(profiles(U), model) - pb.target[None, :])
            return R if Q is None else initial_state.project_out(R, Q)

        if fresh and not uneven:
            sims += self._start_level(pb, b, residuals)
        elif fresh:
            b.mean = np.full(b.mean.size, start)
        anchor, anchor_var, a_sens = self._anchor(pb, b)
        if uneven and anchor is None:
            anchor, anchor_var = math.log(cfg.ce.D_mean), LEVEL_PRIOR**2
        cols = b.index(pb.s_model[max(ph.known - self._behind(cfg), 0):])
        grid = np.logspace(math.log10(sl.lambda_min), math.log10(sl.lambda_max), sl.lambda_count)
        out = sleepers.fit(residuals, b.mean.copy(), pb.n_obj, anchor, anchor_var, sl.penalty, sl.huber_delta,
                           sl.discrepancy, grid, sl.max_iterations, sl.step_tol, sl.fd_step,
                           exact=None if pb.lin is cfg else lambda U: residuals(U, cfg),
                           # the calibration's evidence is a Schur complement in which the sleepers'
                           # Jacobian nearly cancels the vehicle's: on the one-step model its
                           # curvature in the carriage mass came out 25 % low
                           exact_posterior=collect_vehicle,
                           prior=(b.Lam, b.eta) if b.Lam.size else None, cols=cols[cols >= 0], deadline=pb.deadline,
                           dof=sl.discrepancy_dof, removed=0 if Q is None else int(Q.shape[1]))
        best_k = profiles(out.u[None, :])[0]
        J_theta, sims_theta = self._theta_jacobian(pb, best_k, w, Q, in_w, collect_vehicle)
        sims += sims_theta + out.simulations
        self._published_variance(out, J_theta, b, a_sens, sl, pb.grid_sd)
        if uneven:
            # the run's support level, which one pass does not tell (its direction is out of the
            # data): the estimate stays at the prior's level, so the level's whole prior variance
            # is in each sleeper's, common to all. Left out, the sigma covered the truth at 86 %
            # on a line at the prior's 60 MN/m and at 6 % on one at 38 (41 % pooled over lines at
            # 38-86 MN/m: study 4.10)
            self.var = self.var + LEVEL_PRIOR**2
        evidence = None
        if sl.vehicle_uncertainty > 0 or sl.model_error > 0 or sl.track_uncertainty > 0 or collect_vehicle:
            evidence = calibration.phase_evidence(out, J_theta[:, :GRID], pb.n_obj,
                                                  float(ph.window_extra + ph.kept) / ph.kept,
                                                  J_theta[:, GRID] if collect_vehicle else None)
        stddev = np.full(pb.s_model.size, np.nan)
        stddev[in_w] = np.exp(out.u[iw]) * np.sqrt(self.var[iw])
        final = self._absorb(pb, out, J_theta, lag)
        notes = [f"lambda {out.lam:.3g}, misfit {out.misfit / pb.n_obj:.2f} noise energies "
                 f"(target {out.target / max(pb.n_obj, 1.0):.2f})"]
        if pb.time_left() < 0:  # the deadline cut the fit short
            notes.append(f"deadline: stopped after {out.iterations} of at most {sl.max_iterations} iterations")
        return Solution(best_k, stddev, out.misfit * pb.sigma2, out.iterations, sims, notes, out.u.copy(),
                        final, evidence, out.misfit + out.penalty, out.lam_relative)

    @staticmethod
    def _grid_column(pb: PhaseProblem, k: np.ndarray, w: Weight, Q: np.ndarray | None, model) -> np.ndarray:
        """The weighted residuals' derivative (T,) in a shift of the sleeper grid (every position
        less it): for the published sigma (the grid is known only so well), and for the calibration
        (the pad moves the ripple's phase as a grid shift does, and a grid held where the start
        values put it biases the pad: measured, +17 % instead of -33 %)."""
        h = GRID_STEP
        a0 = simulation.simulate_batch(k[None, :], pb.x_local, model, pb.state)[0][0]
        a1 = simulation.simulate_batch(k[None, :], pb.x_local - h, model, pb.state)[0][0]
        g = w(a1 - a0) / h
        return g if Q is None else initial_state.project_out(g[None, :], Q)[0]

    def _open(self, pb: PhaseProblem) -> tuple[TrackBelief, bool]:
        """The window for this phase: the belief carried on to this phase's look-ahead, or a new one
        from its first fitted sleeper."""
        ph = pb.cfg.phases
        s0 = int(pb.s_model[0])
        first_fit = s0 + ph.known
        if self.belief is not None and self._kept_end != first_fit:
            raise RuntimeError("the sleepers solver's belief does not end where this phase starts")
        fresh = self.belief is None
        if fresh:
            self.belief = TrackBelief.empty(first_fit, N_THETA)
        n_before = self.belief.mean.size
        self.belief.extend(s0 + ph.model_sleepers)
        b = self.belief
        new = np.arange(n_before, b.mean.size)
        if pb.white is not None:
            # uneven rail: each sleeper enters with the prior on its support (ce.D_mean +-
            # LEVEL_PRIOR in ln k), once. One pass cannot tell it (the linearised bound: 45 % per
            # sleeper at half the low spectrum), and without it the fit wandered to 3-400 MN/m
            # with sigmas a fifth of its errors.
            b.Lam[new, new] += 1.0 / LEVEL_PRIOR**2
            b.eta[new] += math.log(pb.cfg.ce.D_mean) / LEVEL_PRIOR**2
        self._kept_end = first_fit + ph.kept
        return self.belief, fresh

    @staticmethod
    def _profiles(pb: PhaseProblem, b: TrackBelief, in_w: np.ndarray, iw: np.ndarray):
        """Window rows of ln k -> the model's stiffness rows: the final sleepers behind the window
        at their values (none known yet, in a run's first phase: the first fitted sleeper's)."""
        out = np.flatnonzero(~in_w)
        known_ok = np.isfinite(pb.known)
        j_first = int(b.index(pb.s_model[pb.cfg.phases.known]))

        def profiles(U: np.ndarray) -> np.ndarray:
            K = np.empty((U.shape[0], pb.s_model.size))
            K[:, in_w] = np.exp(U[:, iw])
            if out.size:
                kn = pb.known[out]
                K[:, out] = np.where(known_ok[out][None, :], kn[None, :], np.exp(U[:, j_first : j_first + 1]))
            return K

        return profiles

    @staticmethod
    def _start_level(pb: PhaseProblem, b: TrackBelief, residuals) -> int:
        """Nothing behind or ahead is known yet: the best uniform level, from one batch."""
        sl = pb.cfg.sleepers
        levels = math.log(pb.cfg.ce.D_mean) + np.linspace(math.log(0.25), math.log(4.0), sl.start_levels)
        if np.isfinite(pb.known[-1]):
            levels = np.append(levels, math.log(pb.known[-1]))
        R = residuals(np.repeat(levels[:, None], b.mean.size, axis=1))
        b.mean = np.full(b.mean.size, levels[int(np.argmin(np.sum(R**2, axis=1)))])
        return int(levels.size)

    def _anchor(self, pb: PhaseProblem, b: TrackBelief) -> tuple[float | None, float, np.ndarray]:
        """The regulariser's tie to the last final sleeper (this run's, or what came before it):
        its ln k, variance and sensitivity to theta."""
        s0, first_fit = int(pb.s_model[0]), int(pb.s_model[pb.cfg.phases.known])
        anchor_s = b.lo - 1
        if anchor_s in self.anchor:
            return self.anchor[anchor_s]
        if s0 <= anchor_s < first_fit and np.isfinite(pb.known[anchor_s - s0]):
            return math.log(pb.known[anchor_s - s0]), 0.0, np.zeros(N_THETA)
        return None, 0.0, np.zeros(N_THETA)

    def _published_variance(self, out: sleepers.SleeperFit, J_theta: np.ndarray, b: TrackBelief,
                            a_sens: np.ndarray, sl, grid_sd: float) -> None:
        """The window's sensitivity to theta (this phase's data, the belief's, the anchor's) and the
        published variance of ln k: the posterior's, the vehicle's, the track's, the ripple's and
        the sleeper grid's terms (a grid known to grid_sd m; its sensitivity chained from the first
        phase on, where a grid estimate biased by a few millimetres set a level every later phase
        kept: measured -3 % on field-like-11 against 0.8 % with the grid known)."""
        H_inv = np.linalg.pinv(out.precision)
        S = -H_inv @ (out.jac.T @ J_theta + b.B) + np.outer(out.anchor_sensitivity, a_sens)
        self.cov_diag = np.maximum(np.diag(out.cov), 0.0)
        track = slice(N_VEHICLE, N_VEHICLE + len(TRACK_PROPERTIES))
        self.var = (sl.std_inflation**2 * self.cov_diag
                    + sl.vehicle_uncertainty**2 * np.sum(S[:, :N_VEHICLE] ** 2, axis=1)
                    + sl.track_uncertainty**2 * np.sum(S[:, track] ** 2, axis=1)
                    + sl.model_error**2 * S[:, RIPPLE] ** 2 + grid_sd**2 * S[:, GRID] ** 2)
        self.sens = S

    def _absorb(self, pb: PhaseProblem, out: sleepers.SleeperFit, J_theta: np.ndarray, lag: int
                ) -> tuple[Final, list]:
        """What this phase's data say enters the belief (the samples over its kept sleepers only, as
        the next phase's window begins where they end); the sleepers kept ``lag`` phases ago are
        final and leave the window, tested against the track map if there is one."""
        ph, b = pb.cfg.phases, self.belief
        nk = pb.kept_samples
        b.add(*data_factor(out.jac[:nk], out.residual[:nk], out.u, J_theta[:nk], N_THETA))
        b.mean = out.u.copy()
        fitted = b.index(pb.s_model[ph.known:])
        self.posterior = ({int(s): int(i) for i, s in enumerate(pb.s_model[ph.known:])}, out.u[fitted].copy(),
                          out.cov[np.ix_(fitted, fitted)].copy())
        final_end = int(pb.s_model[ph.known]) + ph.kept - lag * ph.kept
        final = self._final(b.lo, max(final_end - b.lo, 0))
        b.marginalise(final_end)
        drop = len(final)
        self.var, self.sens, self.cov_diag = self.var[drop:], self.sens[drop:], self.cov_diag[drop:]
        return final

    @staticmethod
    def _behind(cfg) -> int:
        v = cfg.vehicle
        extra = int(math.ceil(v.wheelbase / cfg.track.sleeper_spacing)) if v.model == "bogie" else 0
        return min(BEHIND + extra, cfg.phases.known)

    def _theta_jacobian(self, pb: PhaseProblem, k: np.ndarray, w: Weight, Q: np.ndarray | None,
                        in_w: np.ndarray, own_model: bool) -> tuple[np.ndarray, int]:
        """(T, N_THETA): the weighted residuals' derivatives in the vehicle's and the track's
        properties, the ripple's relative amplitude (the forward model's own error against the
        converged reference, almost all in that ripple: docs/method.md, "The converged model") and
        the sleeper grid's shift. An error the final sleepers behind carry comes into this phase
        through them: chained by one run with them shifted."""
        # the pad's and the sleeper's columns cost two runs: only for the calibration, or when their
        # uncertainty is published
        track = own_model or pb.cfg.sleepers.track_uncertainty > 0
        cols = [pb.vehicle_jacobian(k, w, own_model, track), pb.ripple(k, w)[:, None]]
        sims = len(VEHICLE_PROPERTIES) + 2 + (len(TRACK_PROPERTIES) if track else 0)
        if own_model or pb.grid_sd > 0:  # the grid's column: for the calibration, or its sigma term
            cols.append(self._grid_column(pb, k, w, None, pb.cfg if own_model else pb.lin)[:, None])
            sims += 2
        else:
            cols.append(np.zeros((pb.mask.size, 1)))
        J = np.concatenate(cols, axis=1)
        n_final = int(np.sum(~in_w))
        if n_final and self.anchor:
            # the sleepers behind share the last final one's sensitivity (nearly a common level)
            a = next(iter(self.anchor.values()))[2]
            J = J + np.outer(pb.level_jacobian(k, w, n_final), a)
            sims += 2
        if Q is not None:  # what a start-state correction would take up is not the vehicle's
            J = initial_state.project_out(J.T, Q).T
        return J, sims
