"""The template solvers on a phase problem: the paper's Gaussian change on a baseline (Section 3.1),
fitted by cross-entropy (``ce``, Section 3.2, scored on a linearised model: inference/surrogate.py)
or by trust-region least squares (``lsq``, CE as its fallback).

The solver keeps what it carries from phase to phase: the previous phase's change (a warm start,
and the baseline that continues it), phase 1's baseline (the prior mean of every later one). One
baseline's problem (its profiles, bounds, prior and objective) is a ``Baseline``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..config import Config
from ..model import simulation
from . import cross_entropy, initial_state, least_squares, surrogate, template
from .problem import PhaseProblem
from .solve_sleepers import Solution

# the surrogate is re-centred on its winner by a secant update (surrogate.recentred) while its last
# step gained at least this fraction of what it promised; else it is linearised afresh there
SECANT_TRUST = 0.5

if TYPE_CHECKING:
    from .phase import PhaseSpec

# what an optimiser returns: the result, the parameters' covariance (lsq) or None, simulations,
# generations (or iterations), notes
Outcome = tuple[cross_entropy.CEResult, "np.ndarray | None", int, int, list[str]]


class Baseline:
    """The template on one baseline: phase 1's level (fitted while it is free), or that level with
    the previous phase's change continued (``tail``, the change at this phase's fitted sleepers)."""

    def __init__(self, solver: TemplateSolver, sp: PhaseSpec, pb: PhaseProblem, tail: np.ndarray | None) -> None:
        cfg = solver.cfg
        ph, ce = cfg.phases, cfg.ce
        self.cfg, self.lin, self.pb = cfg, solver.lin_cfg, pb
        # on uneven rail one pass does not tell the support's level (docs/method.md, "Uneven rail"):
        # the baseline is the prior's, ce.D_mean +- ce.D_std, as the sleepers solver's level is
        self.uneven = pb.white is not None
        if self.uneven and solver.baseline is None:
            solver.baseline, solver.anchor, solver.baseline_var = ce.D_mean, ce.D_mean, ce.D_std**2
        self.first = solver.baseline is None
        self.with_baseline = self.first or (ce.baseline_drift > 0 and not self.uneven)
        base = None if self.with_baseline else solver.baseline
        self.fallback = solver.baseline if solver.baseline is not None else ce.D_mean
        self.base_fit = base if tail is None else np.maximum(base + tail, 2.0 * ce.k_floor)[None, :]
        self.base_min = base if tail is None else float(np.min(self.base_fit))
        # on the continued baseline the previous change is already in place: no warm start repeats it
        self.warm_ok = tail is None
        self.anchor = solver.anchor
        self.mean0, self.std0 = template.initial_distribution(ce, self.with_baseline)
        if self.first:
            if np.isfinite(pb.known).any():
                self.mean0[template.D] = float(np.nanmedian(pb.known))
        elif self.with_baseline:
            self.mean0[template.D] = solver.baseline
            self.std0[template.D] = ce.baseline_drift * solver.baseline
        self.a_range = (-float(ph.known), float(ph.fitted + ph.known))
        self.rng = np.random.default_rng([solver.seed, sp.index])
        self.w = pb.weight(1.0)
        self.Q, self.basis_sims = None, 0
        if pb.correct:
            # one basis for every candidate, from the template's start (no change on this baseline)
            k0 = self.profiles(self.sanitize(self.mean0[None, :]))[0]
            self.Q, self.basis_sims = pb.start_basis(k0, self.w, float(np.sqrt(pb.sigma2)))
        self.warm = None
        if solver._last_params is not None and self.warm_ok and not self.with_baseline:
            self.warm = solver._last_params[: template.D].copy()
            self.warm[template.A] -= ph.kept  # the previous change, seen from this phase
        self.level = float(self.mean0[template.D]) if self.with_baseline else float(solver.baseline)
        self._grid: tuple[np.ndarray, np.ndarray] | None = None

    def profiles(self, params: np.ndarray) -> np.ndarray:
        ph, known = self.cfg.phases, self.pb.known
        fit = template.fitted_profiles(params, ph.fitted, self.base_fit)
        kn = np.where(np.isfinite(known), known, self.fallback)[None, :].repeat(params.shape[0], 0)
        if self.with_baseline:
            kn = np.where(np.isfinite(known)[None, :], kn, params[:, template.D : template.D + 1])
        return np.concatenate([kn, fit], axis=1)

    def fitted(self, params: np.ndarray) -> np.ndarray:
        return template.fitted_profiles(params, self.cfg.phases.fitted, self.base_fit)

    def sanitize(self, p: np.ndarray) -> np.ndarray:
        return template.make_physical(p, self.base_min, self.cfg.ce, self.a_range)

    def prior(self, params: np.ndarray) -> np.ndarray:
        ce = self.cfg.ce
        if self.with_baseline and not self.first:  # MAP: the baseline's prior around phase 1's, in objective units
            return self.pb.sigma2 * ((params[:, template.D] - self.anchor) / (ce.baseline_drift * self.anchor)) ** 2
        return np.zeros(params.shape[0])

    def residuals(self, K: np.ndarray, model: Config | None = None) -> np.ndarray:
        acc, _ = simulation.simulate_batch(K, self.pb.x_local, model or self.cfg, self.pb.state)
        R = self.w(acc - self.pb.target[None, :])
        return R if self.Q is None else initial_state.project_out(R, self.Q)

    def objective(self, params: np.ndarray, model: Config | None = None) -> np.ndarray:
        r = self.residuals(self.profiles(params), model)
        return np.sum(r**2, axis=1) + self.prior(params)

    def coarse_grid(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The coarse grid of changes and its objectives, simulated as one batch the first time it is
        asked for (a screen: on the cheaper model); returns the simulations it cost (0 after)."""
        if self._grid is not None:
            return self._grid + (0,)
        ce = self.cfg.ce
        grid = self.sanitize(least_squares.starts(self.cfg.phases.fitted, self.mean0, self.std0, self.warm,
                                                  ce.hanging_start, self.level))
        self._grid = (grid, self.objective(grid, self.lin))
        return self._grid + (grid.shape[0],)


class TemplateSolver:
    """The template's state along the run; ``solve`` fits one phase."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._last_params: np.ndarray | None = None  # previous phase's best, for a warm start
        self._last_s0 = -(10**9)
        self.baseline: float | None = None  # the template's baseline in the last phase
        self.anchor: float | None = None  # phase 1's baseline: the prior mean of every later one
        self.baseline_var = 0.0  # ce: the baseline's posterior variance where it was fitted (N/m)^2
        # set per phase by solve(): the phase's settings and solver
        self.cfg: Config | None = None
        self.lin_cfg: Config | None = None
        self.solver = "ce"
        self._deadline: float | None = None
        self._fitted_to_noise = False

    def solve(self, sp: PhaseSpec, pb: PhaseProblem, solver: str, fitted_to_noise: bool) -> Solution:
        """Fit phase ``sp`` (its index seeds CE; its s0 places the warm start) on problem ``pb``.

        With ce.carry_change, on two baselines, and the lower Eq. 7 wins. The baseline of a later
        phase is phase 1's. But the previous phase's change often reaches into this phase's sleepers
        (a soft spot seen at the end of its window, a transition's flank), and a single new Gaussian
        on a flat baseline cannot both continue it and fit the next change. So, when the previous
        phase was fitted, the phase is also fitted on a baseline that continues the previous change
        (phase 1's level plus the previous Gaussian, evaluated at these sleepers), and the data
        decide between the two."""
        self.cfg, self.lin_cfg, self.solver = pb.cfg, pb.lin, solver
        self._deadline, self._fitted_to_noise = pb.deadline, fitted_to_noise
        ce = self.cfg.ce
        tail = self._carried_change(sp) if ce.carry_change else None
        flat = self._solve_on_baseline(sp, pb, None)
        if tail is not None and flat.objective > ce.retry_factor * pb.floor and not cross_entropy.past(pb.deadline):
            state_after_flat = self._last_params, self._last_s0, self.baseline, self.anchor
            carried = self._solve_on_baseline(sp, pb, tail)
            sims = flat.simulations + carried.simulations
            if carried.objective < flat.objective:
                carried.simulations = sims
                carried.notes = carried.notes + ["on the previous change continued"]
                flat = carried
            else:
                flat.simulations = sims
                self._last_params, self._last_s0, self.baseline, self.anchor = state_after_flat
        return flat

    def _carried_change(self, sp: PhaseSpec) -> np.ndarray | None:
        """The previous phase's change at this phase's fitted sleepers, if the previous phase was
        the one just before this and had a fixed baseline."""
        ce, ph = self.cfg.ce, self.cfg.phases
        if (self._last_params is None or self.baseline is None or ce.baseline_drift > 0
                or self._last_s0 != sp.s0 - ph.kept):
            return None
        prev = self._last_params[None, : template.D]
        return template.shape(np.arange(ph.fitted, dtype=float) + ph.kept, prev)[0]

    def _solve_on_baseline(self, sp: PhaseSpec, pb: PhaseProblem, tail: np.ndarray | None) -> Solution:
        f = Baseline(self, sp, pb, tail)
        quick, extra = self._lsq_quick(f) if self.solver == "lsq" else (None, 0)
        if quick is not None:
            result, param_std, sims, gens, notes = quick
        elif not self.cfg.ce.surrogate:
            result, param_std, sims, gens, notes = self._optimise(
                f, f.objective, lambda params: f.residuals(f.profiles(f.sanitize(params))))
        else:
            result, param_std, sims, gens, notes = self._surrogate_loop(f)
        return self._finish(f, sp, result, param_std, sims + extra + f.basis_sims, gens, notes)

    def _finish(self, f: Baseline, sp: PhaseSpec, result: cross_entropy.CEResult, param_std: np.ndarray | None,
                sims: int, gens: int, notes: list[str]) -> Solution:
        """A fitted change is kept only if it is significant; the profile, its spread, and what the
        next phase starts from."""
        ce, sigma2 = self.cfg.ce, f.pb.sigma2
        if ce.feature_significance > 0:
            flat = result.best.copy()
            flat[template.C] = 0.0
            flat_objective = float(f.objective(flat[None, :])[0])
            sims += 1
            gain = flat_objective - result.best_objective
            if gain < ce.feature_significance * sigma2:
                result.best, result.best_objective = flat, flat_objective
                notes.append(f"no significant change: the fit gained {gain / sigma2:.1f} noise variances")
        best_k = f.profiles(result.best[None, :])[0]
        if result.elite is not None:
            # not the elite's spread (at convergence +-1.8 kN/m on 60 MN/m, which no data
            # support): the template's posterior at the best, its data whitened against the rail's
            # level as every residual is, under the prior CE starts from
            cov, extra = _laplace(f, result.best)
            # a template that cannot fit the data to its noise is wrong by what it leaves: its
            # covariance scaled by the misfit over the noise floor (Birge's ratio)
            cov = cov * max(1.0, result.best_objective / f.pb.floor)
            stddev, sims = _propagate(f.profiles, result.best, cov), sims + extra
            if f.with_baseline:
                self.baseline_var = float(cov[template.D, template.D])
            else:  # the baseline is phase 1's, known as well as phase 1 knew it
                stddev = np.sqrt(stddev**2 + self.baseline_var)
        elif param_std is not None:
            stddev = _propagate(f.profiles, result.best, param_std)
        else:
            stddev = np.full(best_k.size, np.nan)
        self._last_params = result.best.copy()
        self._last_s0 = sp.s0
        if f.with_baseline:
            self.baseline = float(result.best[template.D])
        if f.first:
            self.anchor = self.baseline
        return Solution(best_k, stddev, result.best_objective, gens, sims, notes, result.best.copy())

    # -- the optimisers ------------------------------------------------------------------------
    def _optimise(self, f: Baseline, obj, residuals, start: np.ndarray | None = None) -> Outcome:
        """The template solver on one objective: CE with its restart rule and retries, or lsq.

        With a start (a re-centred model), CE runs as the restart rule's next run would, from the
        start with the initial stds, and without retries: the first model settled which change to
        follow, this one only refines it."""
        ce, floor, dl = self.cfg.ce, f.pb.floor, self._deadline
        param_std = None
        if start is not None and self.solver == "ce":
            result = cross_entropy.minimize(obj, start, f.std0, ce, f.rng, f.sanitize, deadline=dl)
            return result, None, result.simulations, result.generations, []
        if self.solver == "lsq":
            lsq, result = self._lsq(residuals, f, start)
            evals, gens = lsq.simulations, lsq.iterations
            param_std = lsq.covariance
            if result.best_objective > ce.retry_factor * floor:  # fall back on the paper's method
                fallback_ce = cross_entropy.minimize(obj, f.mean0, f.std0, ce, f.rng, f.sanitize, deadline=dl)
                evals, gens = evals + fallback_ce.simulations, gens + fallback_ce.generations
                if fallback_ce.best_objective < result.best_objective:
                    result, param_std = fallback_ce, None
        else:
            result = cross_entropy.minimize(obj, f.mean0, f.std0, ce, f.rng, f.sanitize, deadline=dl)
            evals, gens = result.simulations, result.generations
        result, evals, gens, notes = self._retries(f, obj, result, evals, gens)
        return result, param_std, evals, gens, notes

    def _retries(self, f: Baseline, obj, result: cross_entropy.CEResult, evals: int, gens: int):
        """A poor fit is most often CE settling on a change of the wrong sign (a wide stiff zone and
        a shallow soft one look alike to the bogie at first), so each retry restarts CE from both
        signs of the scale, with the location spread over the fitted section."""
        ce, ph, floor = self.cfg.ce, self.cfg.phases, f.pb.floor
        retries = 0
        first_ratio = result.best_objective / floor
        while (self.solver == "ce" and result.best_objective > ce.retry_factor * floor
               and retries < ce.max_retries and not cross_entropy.past(self._deadline)):
            retries += 1
            for sign in (1.0, -1.0):
                start = f.mean0.copy()
                start[template.C] = sign * f.std0[template.C]
                start[template.A] = ph.fitted / 3.0 * retries
                again = cross_entropy.minimize(obj, start, f.std0, ce, f.rng, f.sanitize, deadline=self._deadline)
                evals, gens = evals + again.simulations, gens + again.generations
                if again.best_objective < result.best_objective:
                    result = again
        notes = []
        if retries:
            notes.append(f"retried {retries}x: objective was {first_ratio:.1f}x the noise floor, "
                         f"now {result.best_objective / floor:.1f}x")
        return result, evals, gens, notes

    def _refined(self, f: Baseline, start: np.ndarray, steps: int, note: str) -> tuple[Outcome | None, int]:
        """Trust-region steps on the simulation itself (a Jacobian is 4-5 simulations); the phase is
        done if they fit it to within retry_factor noise floors."""
        lower, upper = self._lsq_bounds(f.with_baseline, f.a_range)
        x, obj, jac, n_sims, n_eval = least_squares.refine(
            lambda P: f.residuals(f.profiles(f.sanitize(P))), f.sanitize(start[None, :])[0], lower, upper,
            f.std0, max_nfev=steps)
        if obj > self.cfg.ce.retry_factor * f.pb.floor:
            return None, n_sims
        best = f.sanitize(x[None, :])[0]
        return (cross_entropy.CEResult(best, obj, None, None, best, n_eval, n_sims, 1, True),
                f.pb.sigma2 * np.linalg.pinv(jac.T @ jac), n_sims, n_eval, [note]), n_sims

    def _lsq_quick(self, f: Baseline) -> tuple[Outcome | None, int]:
        """lsq's fast paths before its full search; returns the fit if one fits the phase to its
        noise, and the simulations spent on those that did not."""
        ce = self.cfg.ce
        extra = 0
        if f.warm is not None and self._fitted_to_noise:
            # the previous change carried forward, which fits most phases of a track whose changes
            # are few and isolated
            quick, n = self._refined(f, f.warm, ce.lsq_quick_steps, "the previous change, refined")
            if quick is not None:
                return quick, extra
            extra += n
        if not (self._fitted_to_noise or self._last_params is None):
            # Not after a phase the template could not fit to its noise (wandering track): the next
            # one rarely fits either, and the attempt would only add to the full search.
            return None, extra
        # the best of the coarse grid (one batch), refined the same way; only if that too stays far
        # above the noise does the full search on the linearised model run
        grid, grid_objective, n_grid = f.coarse_grid()
        extra += n_grid
        # the best start, and the best of the other sign: a stiff bump beside a soft spot often
        # scores best on the grid (and the refinement then stays on the wrong side)
        best = int(np.argmin(grid_objective))
        sign = np.sign(grid[:, template.C])
        other = np.flatnonzero(sign == -sign[best]) if sign[best] != 0 else np.zeros(0, dtype=int)
        tries = [best] + ([int(other[np.argmin(grid_objective[other])])] if other.size else [])
        for j in tries:
            quick, n = self._refined(f, grid[j], 2 * ce.lsq_quick_steps, "the best of the grid, refined")
            if quick is not None:
                return quick, extra
            extra += n
        return None, extra

    def _surrogate_loop(self, f: Baseline) -> Outcome:
        """The template solver on a linearised forward model, re-centred until the simulation agrees.

        The model is only as good as its centre: far from it a large change is mispredicted enough
        to hide the true minimum. So the first centre is the best of a coarse grid of changes
        (location, width, sign; plus none, plus the previous phase's), simulated as one batch: the
        simulation explores, the model refines."""
        ce = self.cfg.ce
        free, residuals_u, exact, n_cols = self._linear_coordinates(f)
        grid, grid_objective, n_grid = f.coarse_grid()
        centre = grid[int(np.argmin(grid_objective))]
        model = surrogate.linearise(residuals_u, free(centre[None, :])[0], exact=exact)
        sims = n_grid + n_cols + 1
        centre_objective = model.centre_objective + float(f.prior(centre[None, :])[0])
        best, best_true = None, np.inf
        gens = evals = 0
        notes: list[str] = []
        linearisations, secants = 1, 0
        cut = False
        for _ in range(ce.surrogate_iterations):
            if best is not None and cross_entropy.past(self._deadline):
                cut = True
                break
            result, param_std, n_eval, n_gen, more = self._optimise(
                f, lambda P, m=model: m.objective(free(P)) + f.prior(P),
                lambda P, m=model: m.residuals(free(f.sanitize(P))), None if best is None else best[0].best)
            notes = more or notes
            evals, gens = evals + n_eval, gens + n_gen
            u_best = free(result.best[None, :])[0]
            r_best = exact(u_best[None, :])[0] if exact is not None else residuals_u(u_best[None, :])[0]
            true = float(r_best @ r_best) + float(f.prior(result.best[None, :])[0])
            sims += 1
            if true >= best_true:
                break  # no better than the last winner: the model has nothing more to give
            result.best_objective = true
            best, best_true = (result, param_std, notes), true
            gain = centre_objective - true
            # converged when the step gains less than the restart rule's agreement in objective (or
            # one noise variance): two consecutive results the paper's CE would accept as the same
            if 0 <= gain < max(f.pb.sigma2, ce.agree_objective * true):
                break
            if cross_entropy.past(self._deadline):
                cut = True
                break
            # (a winner worse than its centre means the model misled far from it: start again
            # there). Every other re-centring is a secant update on the winner just simulated; a
            # fresh Jacobian is taken where the secant model promised much more than it gave
            promised = centre_objective - float(model.objective(u_best[None, :])[0] + f.prior(result.best[None, :])[0])
            if gain >= SECANT_TRUST * promised:
                model = surrogate.recentred(model, u_best, r_best)
                secants += 1
            else:
                model = surrogate.linearise(residuals_u, u_best, exact=exact)
                sims += n_cols + 1
                linearisations += 1
            centre_objective = true
        result, param_std, notes = best
        notes = notes + [f"surrogate: {linearisations} linearisation(s) and {secants} secant update(s), "
                         f"{evals} model evaluations"]
        if cut or cross_entropy.past(self._deadline):
            notes.append(f"deadline: stopped after {linearisations} linearisation(s), {gens} generations")
        return result, param_std, sims, gens, notes

    def _linear_coordinates(self, f: Baseline):
        """The surrogate's coordinates: the supports whose stiffness the template sets (the fitted
        ones and, while the baseline is free, the known ones not yet inferred, all at the baseline:
        one column for them), as (k/k_ref)^(-3/4); the map from parameters to them, the residuals in
        them (on the cheaper model) and the model's own (None when they are the same model)."""
        ph = self.cfg.phases
        group = np.flatnonzero(~np.isfinite(f.pb.known)) if f.with_baseline else np.zeros(0, dtype=int)
        cols = np.concatenate([group[:1], np.arange(ph.known, ph.model_sleepers)]).astype(int)
        fixed = f.profiles(f.sanitize(f.mean0[None, :]))[0]
        k_ref = fixed[cols].copy()

        def free(params: np.ndarray) -> np.ndarray:
            # the template's fitted part only: this runs for every candidate of every generation
            k = f.fitted(params)
            if group.size:
                k = np.concatenate([params[:, template.D : template.D + 1], k], axis=1)
            return surrogate.coordinates(k, k_ref)

        def expand(U: np.ndarray) -> np.ndarray:
            K = np.repeat(fixed[None, :], U.shape[0], axis=0)
            K[:, cols] = surrogate.stiffness(U, k_ref)
            if group.size:
                K[:, group] = K[:, cols[:1]]
            return K

        lin = self.lin_cfg

        def residuals_u(U: np.ndarray) -> np.ndarray:
            return f.residuals(expand(U), lin)

        def exact_u(U: np.ndarray) -> np.ndarray:
            return f.residuals(expand(U))

        return free, residuals_u, None if lin is self.cfg else exact_u, cols.size

    def _lsq_bounds(self, with_baseline: bool, a_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        ph, ce = self.cfg.phases, self.cfg.ce
        lower = np.array([a_range[0], ce.B_min, -np.inf] + ([2 * ce.k_floor] if with_baseline else []))
        upper = np.array([a_range[1], 4.0 * ph.fitted, np.inf] + ([np.inf] if with_baseline else []))
        return lower, upper

    def _lsq(self, residuals, f: Baseline, start: np.ndarray | None = None):
        ph = self.cfg.phases
        lower, upper = self._lsq_bounds(f.with_baseline, f.a_range)
        warm = None
        if start is not None:
            warm = start.copy()
        elif self._last_params is not None and not f.with_baseline and f.warm_ok:
            warm = self._last_params[: template.D].copy()
            warm[template.A] -= ph.kept  # the same change, seen from the next phase
        lsq = least_squares.fit(residuals, f.mean0, f.std0, lower, upper, f.sanitize, ph.fitted, f.pb.sigma2, warm)
        best = f.sanitize(lsq.best[None, :])[0]
        res = cross_entropy.CEResult(best, lsq.best_objective, None, None, best, lsq.iterations,
                                     lsq.simulations, 1, True)
        return lsq, res


def _laplace(f: Baseline, params: np.ndarray) -> tuple[np.ndarray, int]:
    """The template parameters' posterior covariance at ``params``: (J^T J / sigma^2 + diag(1 /
    std0^2))^-1, J the weighted residuals' derivative in each parameter (a change the data do not
    see keeps CE's starting spread), and the simulations it took."""
    n = params.size
    h = 1e-2 * np.where(f.std0 > 0, f.std0, np.maximum(np.abs(params), 1.0))
    P = np.repeat(params[None, :], n + 1, axis=0)
    P[1:] += np.diag(h)
    R = f.residuals(f.profiles(P))
    J = ((R[1:] - R[0]) / h[:, None]).T
    prior = np.where(f.std0 > 0, 1.0 / np.maximum(f.std0, 1e-300) ** 2, 0.0)
    H = J.T @ J / f.pb.sigma2 + np.diag(prior)
    # in units of the steps: the baseline (N/m) and the template's shape (sleepers) differ by 1e7,
    # and a pseudo-inverse in raw units took the baseline's direction for a null one
    Hs = h[:, None] * H * h[None, :]
    return h[:, None] * np.linalg.pinv(Hs, rcond=1e-12) * h[None, :], n + 1


def _propagate(profiles, params: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Standard deviation of each sleeper's stiffness from the parameter covariance (linearised)."""
    h = 1e-6 * np.maximum(np.abs(params), 1e-3)
    base = profiles(params[None, :])[0]
    J = np.stack([(profiles((params + np.eye(params.size)[i] * h[i])[None, :])[0] - base) / h[i]
                  for i in range(params.size)], axis=1)
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov, J), 0.0))
