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

from ..config import VEHICLE_PROPERTIES
from . import calibration, initial_state, sleepers
from .belief import TrackBelief, data_factor
from .problem import PhaseProblem

# Sleepers behind the window's start whose stiffness one wheelset's data still see: the rail
# spreads a wheel load over about +-3 sleepers (1/beta = 0.83 m on 60 MN/m; e^(-beta x) is 0.07 at
# 4 sleepers). The bogie's trailing wheelset runs a wheelbase behind the leading one.
BEHIND = 4
N_THETA = len(VEHICLE_PROPERTIES) + 1  # the vehicle's properties and the ripple's amplitude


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
    complete: bool = True  # False when the deadline cut the fit short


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
        cfg = pb.cfg
        ph, sl = cfg.phases, cfg.sleepers
        s_model = pb.s_model
        s0, first_fit = int(s_model[0]), int(s_model[ph.known])
        end = s0 + ph.model_sleepers
        if self.belief is not None and self._kept_end != first_fit:
            raise RuntimeError("the sleepers solver's belief does not end where this phase starts")
        fresh = self.belief is None
        b = self.belief = TrackBelief.empty(first_fit, N_THETA) if fresh else self.belief
        b.extend(end)
        self._kept_end = first_fit + ph.kept
        n_w = b.mean.size
        in_w = s_model >= b.lo
        iw = b.index(s_model[in_w])
        known_ok = np.isfinite(pb.known)
        w = np.sqrt(pb.mask) / np.sqrt(pb.sigma2)
        j_first = int(b.index(first_fit))

        def profiles(U: np.ndarray) -> np.ndarray:
            K = np.empty((U.shape[0], s_model.size))
            K[:, in_w] = np.exp(U[:, iw])
            out = np.flatnonzero(~in_w)  # final sleepers behind the window; none known: the first fitted's
            if out.size:
                kn = pb.known[out]
                K[:, out] = np.where(known_ok[out][None, :], kn[None, :], np.exp(U[:, j_first : j_first + 1]))
            return K

        Q, sims = None, 0
        if pb.correct:  # the start-state correction, one basis for every candidate, at the start level
            start = math.log(pb.known[-1]) if known_ok[-1] else math.log(cfg.ce.D_mean)
            Q, sims = pb.start_basis(np.full(s_model.size, math.exp(start)) if fresh else profiles(b.mean[None])[0],
                                     w, 1.0)

        def residuals(U: np.ndarray, model=pb.lin) -> np.ndarray:
            R = (pb.simulate(profiles(U), model) - pb.target[None, :]) * w[None, :]
            return R if Q is None else initial_state.project_out(R, Q)

        if fresh:  # nothing behind or ahead is known yet: the best uniform level, from one batch
            levels = math.log(cfg.ce.D_mean) + np.linspace(math.log(0.25), math.log(4.0), sl.start_levels)
            if known_ok[-1]:
                levels = np.append(levels, math.log(pb.known[-1]))
            R = residuals(np.repeat(levels[:, None], n_w, axis=1))
            sims += levels.size
            b.mean = np.full(n_w, levels[int(np.argmin(np.sum(R**2, axis=1)))])
        # the regulariser's tie to the last final sleeper (this run's, or what came before it)
        anchor_s = b.lo - 1
        anchor, anchor_var, a_sens = None, 0.0, np.zeros(N_THETA)
        if anchor_s in self.anchor:
            anchor, anchor_var, a_sens = self.anchor[anchor_s]
        elif s0 <= anchor_s < first_fit and known_ok[anchor_s - s0]:
            anchor = math.log(pb.known[anchor_s - s0])
        cols = b.index(s_model[max(ph.known - self._behind(cfg), 0):])
        cols = cols[cols >= 0]
        grid = np.logspace(math.log10(sl.lambda_min), math.log10(sl.lambda_max), sl.lambda_count)
        out = sleepers.fit(residuals, b.mean.copy(), pb.n_obj, anchor, anchor_var, sl.penalty, sl.huber_delta,
                           sl.discrepancy, grid, sl.max_iterations, sl.step_tol, sl.fd_step,
                           exact=None if pb.lin is cfg else lambda U: residuals(U, cfg),
                           # the calibration's evidence is a Schur complement in which the sleepers'
                           # Jacobian nearly cancels the vehicle's: on the one-step model its
                           # curvature in the carriage mass came out 25 % low
                           exact_posterior=collect_vehicle,
                           prior=(b.Lam, b.eta) if b.Lam.size else None, cols=cols, deadline=pb.deadline,
                           dof=sl.discrepancy_dof, removed=0 if Q is None else int(Q.shape[1]))
        best_k = profiles(out.u[None, :])[0]
        J_theta, sims_theta = self._theta_jacobian(pb, best_k, w, Q, in_w, collect_vehicle)
        sims += sims_theta + out.simulations
        # the window's sensitivity to theta: this phase's data, the belief's, and the anchor's
        H_inv = np.linalg.pinv(out.precision)
        S = -H_inv @ (out.jac.T @ J_theta + b.B) + np.outer(out.anchor_sensitivity, a_sens)
        self.var = (sl.std_inflation**2 * np.maximum(np.diag(out.cov), 0.0)
                    + sl.vehicle_uncertainty**2 * np.sum(S[:, :-1] ** 2, axis=1) + sl.model_error**2 * S[:, -1] ** 2)
        self.sens, self.cov_diag = S, np.maximum(np.diag(out.cov), 0.0)
        evidence = None
        if sl.vehicle_uncertainty > 0 or sl.model_error > 0 or collect_vehicle:
            evidence = calibration.phase_evidence(out, J_theta, pb.n_obj, float(ph.window_extra + ph.kept) / ph.kept)
        # what this phase's data say enters the belief: the samples over its kept sleepers only, as
        # the next phase's window begins where they end
        nk = pb.kept_samples
        b.add(*data_factor(out.jac[:nk], out.residual[:nk], out.u, J_theta[:nk], N_THETA))
        b.mean = out.u.copy()
        fitted = s_model[ph.known:]
        self.posterior = ({int(s): int(i) for i, s in enumerate(fitted)}, out.u[b.index(fitted)].copy(),
                          out.cov[np.ix_(b.index(fitted), b.index(fitted))].copy())
        stddev = np.full(s_model.size, np.nan)
        stddev[in_w] = np.exp(out.u[iw]) * np.sqrt(self.var[iw])
        # the sleepers kept `lag` phases ago are final
        final_end = first_fit + ph.kept - lag * ph.kept
        final = self._final(b.lo, max(final_end - b.lo, 0))
        b.marginalise(final_end)
        drop = len(final)
        self.var, self.sens, self.cov_diag = self.var[drop:], self.sens[drop:], self.cov_diag[drop:]
        notes = [f"lambda {out.lam:.3g}, misfit {out.misfit / pb.n_obj:.2f} noise energies "
                 f"(target {sl.discrepancy:g})"]
        complete = not (pb.deadline is not None and pb.time_left() < 0)
        if not complete:
            notes.append(f"deadline: stopped after {out.iterations} of at most {sl.max_iterations} iterations")
        return Solution(best_k, stddev, out.misfit * pb.sigma2, out.iterations, sims, notes, out.u.copy(),
                        final, evidence, complete)

    @staticmethod
    def _behind(cfg) -> int:
        v = cfg.vehicle
        extra = int(math.ceil(v.wheelbase / cfg.track.sleeper_spacing)) if v.model == "bogie" else 0
        return min(BEHIND + extra, cfg.phases.known)

    def _theta_jacobian(self, pb: PhaseProblem, k: np.ndarray, w: np.ndarray, Q: np.ndarray | None,
                        in_w: np.ndarray, own_model: bool) -> tuple[np.ndarray, int]:
        """(T, m+1): the weighted residuals' derivatives in the vehicle's properties and the ripple's
        relative amplitude (the forward model's own error against the converged reference, almost
        all in that ripple: docs/method.md, "The converged model"). An error the final sleepers
        behind carry comes into this phase through them: chained by one run with them shifted."""
        J = np.concatenate([pb.vehicle_jacobian(k, w, own_model), pb.ripple(k, w)[:, None]], axis=1)
        sims = len(VEHICLE_PROPERTIES) + 2
        n_final = int(np.sum(~in_w))
        if n_final and self.anchor:
            # the sleepers behind share the last final one's sensitivity (nearly a common level)
            a = next(iter(self.anchor.values()))[2]
            J = J + np.outer(pb.level_jacobian(k, w, n_final), a)
            sims += 2
        if Q is not None:  # what a start-state correction would take up is not the vehicle's
            J = initial_state.project_out(J.T, Q).T
        return J, sims
