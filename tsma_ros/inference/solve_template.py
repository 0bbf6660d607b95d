"""The template solvers on a phase problem: the paper's Gaussian change on a baseline (Section 3.1),
fitted by cross-entropy (``ce``, Section 3.2, scored on a linearised model: inference/surrogate.py)
or by trust-region least squares (``lsq``, CE as its fallback).

The solver keeps what it carries from phase to phase: the previous phase's change (a warm start,
and the baseline that continues it), phase 1's baseline (the prior mean of every later one).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..config import Config
from ..model import simulation
from . import cross_entropy, initial_state, least_squares, surrogate, template
from .problem import PhaseProblem
from .solve_sleepers import Solution

if TYPE_CHECKING:
    from .phases import PhaseSpec


class TemplateSolver:
    """The template's state along the run; ``solve`` fits one phase."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._last_params: np.ndarray | None = None  # previous phase's best, for a warm start
        self._last_s0 = -(10**9)
        self.baseline: float | None = None  # the template's baseline in the last phase
        self.anchor: float | None = None  # phase 1's baseline: the prior mean of every later one
        # set per phase by solve(): the phase's problem, settings and solver
        self._pb: PhaseProblem | None = None
        self.cfg: Config | None = None
        self.lin_cfg: Config | None = None
        self.solver = "ce"
        self._deadline: float | None = None
        self._fitted_to_noise = False

    def solve(self, sp: PhaseSpec, pb: PhaseProblem, solver: str, fitted_to_noise: bool) -> Solution:
        """Fit phase ``sp`` (its index seeds CE; its s0 places the warm start) on problem ``pb``."""
        self._pb, self.cfg, self.lin_cfg, self.solver = pb, pb.cfg, pb.lin, solver
        self._deadline, self._fitted_to_noise = pb.deadline, fitted_to_noise
        k, sd, objective, gens, sims, notes, params = self._solve_template(
            sp, pb.s_model, pb.known, pb.x_local, pb.target, pb.mask, pb.state, pb.sigma2, pb.floor, pb.correct)
        return Solution(k, sd, objective, gens, sims, notes, params,
                        complete=not cross_entropy.past(pb.deadline))

    def _solve_template(self, sp, s_model, known, x_local, target, mask, state, sigma2, floor, correct):
        """The template fit; with ce.carry_change, on two baselines, and the lower Eq. 7 wins.

        The baseline of a later phase is phase 1's. But the previous phase's change often reaches
        into this phase's sleepers (a soft spot seen at the end of its window, a transition's
        flank), and a single new Gaussian on a flat baseline cannot both continue it and fit the
        next change. So, when the previous phase was fitted, the phase is also fitted on a
        baseline that continues the previous change (phase 1's level plus the previous Gaussian,
        evaluated at these sleepers), and the data decide between the two.
        """
        ce = self.cfg.ce
        tail = self._carried_change(sp) if ce.carry_change else None
        args = (sp, s_model, known, x_local, target, mask, state, sigma2, floor, correct)
        if tail is None:
            return self._solve_on_baseline(*args, None)
        before = self._last_params
        flat = self._solve_on_baseline(*args, None)
        if flat[2] <= ce.retry_factor * floor or cross_entropy.past(self._deadline):
            return flat  # the data are fitted to their noise: nothing left for another baseline to explain
        after_flat, self._last_params = self._last_params, before
        carried = self._solve_on_baseline(*args, tail)
        sims = flat[4] + carried[4]
        if carried[2] < flat[2]:
            return carried[:4] + (sims, carried[5] + ["on the previous change continued"]) + carried[6:]
        self._last_params = after_flat
        return flat[:4] + (sims,) + flat[5:]

    def _carried_change(self, sp: PhaseSpec) -> np.ndarray | None:
        """The previous phase's change at this phase's fitted sleepers, if the previous phase was
        the one just before this and had a fixed baseline."""
        ce, ph = self.cfg.ce, self.cfg.phases
        if (self._last_params is None or self.baseline is None or ce.baseline_drift > 0
                or self._last_s0 != sp.s0 - ph.kept):
            return None
        prev = self._last_params[None, : template.D]
        return template.shape(np.arange(ph.fitted, dtype=float) + ph.kept, prev)[0]

    def _solve_on_baseline(self, sp, s_model, known, x_local, target, mask, state, sigma2, floor, correct, tail):
        cfg, ph, ce = self.cfg, self.cfg.phases, self.cfg.ce
        first = self.baseline is None
        with_baseline = first or ce.baseline_drift > 0
        base = None if with_baseline else self.baseline
        fallback = self.baseline if self.baseline is not None else ce.D_mean
        base_fit = base if tail is None else np.maximum(base + tail, 2.0 * ce.k_floor)[None, :]
        base_min = base if tail is None else float(np.min(base_fit))
        # on the continued baseline the previous change is already in place: no warm start repeats it
        warm_ok = tail is None

        def profiles(params: np.ndarray) -> np.ndarray:
            fit = template.fitted_profiles(params, ph.fitted, base_fit)
            kn = np.where(np.isfinite(known), known, fallback)[None, :].repeat(params.shape[0], 0)
            if with_baseline:
                kn = np.where(np.isfinite(known)[None, :], kn, params[:, template.D : template.D + 1])
            return np.concatenate([kn, fit], axis=1)

        mean0, std0 = template.initial_distribution(ce, with_baseline)
        if first:
            if np.isfinite(known).any():
                mean0[template.D] = float(np.nanmedian(known))
        elif with_baseline:
            mean0[template.D] = self.baseline
            std0[template.D] = ce.baseline_drift * self.baseline
        a_range = (-float(ph.known), float(ph.fitted + ph.known))

        def sanitize(p: np.ndarray) -> np.ndarray:
            return template.make_physical(p, base_min, ce, a_range)

        rng = np.random.default_rng([self.seed, sp.index])
        w = np.sqrt(mask)

        def prior(params: np.ndarray) -> np.ndarray:
            if with_baseline and not first:  # MAP: the baseline's prior around phase 1's, in objective units
                return sigma2 * ((params[:, template.D] - self.anchor) / (ce.baseline_drift * self.anchor)) ** 2
            return np.zeros(params.shape[0])

        Q, extra_sims = None, 0
        if correct:
            # one basis for every candidate, from the template's start (no change on this baseline)
            _, _, G = self._pb.state_response(profiles(sanitize(mean0[None, :]))[0], w, exact=False)
            Q, extra_sims = (initial_state.basis(G, self._pb.scale(float(np.sqrt(sigma2)))),
                             len(self._pb.modes()) + 1)

        lin = self.lin_cfg

        def simulated_residuals(K: np.ndarray, model: Config = cfg) -> np.ndarray:
            acc, _ = simulation.simulate_batch(K, x_local, model, state)
            R = (acc - target[None, :]) * w[None, :]
            return R if Q is None else initial_state.project_out(R, Q)

        def objective(params: np.ndarray, model: Config = cfg) -> np.ndarray:
            r = simulated_residuals(profiles(params), model)
            return np.sum(r**2, axis=1) + prior(params)

        def optimise(obj, residuals, start=None):
            """The template solver on one objective: CE with its restart rule and retries, or lsq.

            With a start (a re-centred model), CE runs as the restart rule's next run would, from
            the start with the initial stds, and without retries: the first model settled which
            change to follow, this one only refines it.
            """
            param_std = None
            if start is not None and self.solver == "ce":
                result = cross_entropy.minimize(obj, start, std0, ce, rng, sanitize, deadline=self._deadline)
                return result, None, result.simulations, result.generations, []
            if self.solver == "lsq":
                lsq, result = self._lsq(residuals, mean0, std0, sanitize, sigma2, with_baseline, a_range, warm_ok,
                                        start)
                evals, gens = lsq.simulations, lsq.iterations
                param_std = lsq.covariance
                if result.best_objective > ce.retry_factor * floor:  # fall back on the paper's method
                    fallback_ce = cross_entropy.minimize(obj, mean0, std0, ce, rng, sanitize, deadline=self._deadline)
                    evals, gens = evals + fallback_ce.simulations, gens + fallback_ce.generations
                    if fallback_ce.best_objective < result.best_objective:
                        result, param_std = fallback_ce, None
            else:
                result = cross_entropy.minimize(obj, mean0, std0, ce, rng, sanitize, deadline=self._deadline)
                evals, gens = result.simulations, result.generations
            retries = 0
            first_ratio = result.best_objective / floor
            # A poor fit is most often CE settling on a change of the wrong sign (a wide stiff zone
            # and a shallow soft one look alike to the bogie at first), so each retry restarts CE from
            # both signs of the scale, with the location spread over the fitted section.
            while (self.solver == "ce" and result.best_objective > ce.retry_factor * floor
                   and retries < ce.max_retries and not cross_entropy.past(self._deadline)):
                retries += 1
                for sign in (1.0, -1.0):
                    start = mean0.copy()
                    start[template.C] = sign * std0[template.C]
                    start[template.A] = ph.fitted / 3.0 * retries
                    again = cross_entropy.minimize(obj, start, std0, ce, rng, sanitize, deadline=self._deadline)
                    evals, gens = evals + again.simulations, gens + again.generations
                    if again.best_objective < result.best_objective:
                        result = again
            notes = []
            if retries:
                notes.append(f"retried {retries}x: objective was {first_ratio:.1f}x the noise floor, "
                             f"now {result.best_objective / floor:.1f}x")
            return result, param_std, evals, gens, notes

        warm = None
        if self._last_params is not None and warm_ok and not with_baseline:
            warm = self._last_params[: template.D].copy()
            warm[template.A] -= ph.kept  # the previous change, seen from this phase
        grid_cache: list[tuple[np.ndarray, np.ndarray]] = []

        def coarse_grid() -> tuple[np.ndarray, np.ndarray, int]:
            """The coarse grid of changes and its objectives, simulated as one batch the first time
            it is asked for; returns the simulations it cost (0 after the first)."""
            if grid_cache:
                return grid_cache[0] + (0,)
            level = float(mean0[template.D]) if with_baseline else float(self.baseline)
            grid = sanitize(least_squares.starts(ph.fitted, mean0, std0, warm, ce.hanging_start, level))
            grid_cache.append((grid, objective(grid, lin)))  # a screen: the cheaper model
            return grid_cache[0] + (grid.shape[0],)

        quick = None
        if self.solver == "lsq":
            lower, upper = self._lsq_bounds(with_baseline, a_range)

            def refined(start: np.ndarray, steps: int, note: str):
                """Trust-region steps on the simulation itself (a Jacobian is 4-5 simulations);
                the phase is done if they fit it to within retry_factor noise floors."""
                x, obj, jac, n_sims, n_eval = least_squares.refine(
                    lambda P: simulated_residuals(profiles(sanitize(P))), sanitize(start[None, :])[0], lower, upper,
                    std0, max_nfev=steps)
                if obj > ce.retry_factor * floor:
                    return None, n_sims
                best = sanitize(x[None, :])[0]
                return (cross_entropy.CEResult(best, obj, None, None, best, n_eval, n_sims, 1, True),
                        sigma2 * np.linalg.pinv(jac.T @ jac), n_sims, n_eval, [note]), n_sims

            if warm is not None and self._fitted_to_noise:
                # the fast path: the previous change carried forward, which fits most phases of a
                # track whose changes are few and isolated
                quick, n = refined(warm, ce.lsq_quick_steps, "the previous change, refined")
                extra_sims += 0 if quick is not None else n
            if quick is None and (self._fitted_to_noise or self._last_params is None):
                # then the best of the coarse grid (one batch), refined the same way; only if that
                # too stays far above the noise does the full search on the linearised model run.
                # Not after a phase the template could not fit to its noise (wandering track): the
                # next one rarely fits either, and the attempt would only add to the full search.
                grid, grid_objective, n_grid = coarse_grid()
                extra_sims += n_grid
                # the best start, and the best of the other sign: a stiff bump beside a soft spot
                # often scores best on the grid (and the refinement then stays on the wrong side)
                best = int(np.argmin(grid_objective))
                sign = np.sign(grid[:, template.C])
                other = np.flatnonzero(sign == -sign[best]) if sign[best] != 0 else np.zeros(0, dtype=int)
                tries = [best] + ([int(other[np.argmin(grid_objective[other])])] if other.size else [])
                for j in tries:
                    quick, n = refined(grid[j], 2 * ce.lsq_quick_steps, "the best of the grid, refined")
                    if quick is not None:
                        quick = quick[:2] + (quick[2] + extra_sims,) + quick[3:]
                        extra_sims = 0
                        break
                    extra_sims += n
        if quick is not None:
            result, param_std, sims, gens, notes = quick
        elif not ce.surrogate:
            result, param_std, sims, gens, notes = optimise(
                objective, lambda params: simulated_residuals(profiles(sanitize(params))))
        else:
            result, param_std, sims, gens, notes = self._surrogate_loop(
                optimise, objective, prior, profiles, lambda P: template.fitted_profiles(P, ph.fitted, base_fit),
                sanitize, simulated_residuals, known, with_baseline, mean0, sigma2, coarse_grid)
        sims += extra_sims
        if ce.feature_significance > 0:
            flat = result.best.copy()
            flat[template.C] = 0.0
            flat_objective = float(objective(flat[None, :])[0])
            sims += 1
            gain = flat_objective - result.best_objective
            if gain < ce.feature_significance * sigma2:
                result.best, result.best_objective = flat, flat_objective
                notes.append(f"no significant change: the fit gained {gain / sigma2:.1f} noise variances")
        best_k = profiles(result.best[None, :])[0]
        if result.elite is not None:
            stddev = profiles(result.elite).std(axis=0, ddof=1)
        elif param_std is not None:
            stddev = _propagate(profiles, result.best, param_std)
        else:
            stddev = np.full(best_k.size, np.nan)
        self._last_params = result.best.copy()
        self._last_s0 = sp.s0
        if with_baseline:
            self.baseline = float(result.best[template.D])
        if first:
            self.anchor = self.baseline
        return best_k, stddev, result.best_objective, gens, sims, notes, result.best.copy()

    def _surrogate_loop(self, optimise, objective, prior, profiles, fitted, sanitize, simulated_residuals, known,
                        with_baseline, mean0, sigma2, coarse_grid):
        """The template solver on a linearised forward model, re-centred until the simulation agrees."""
        ph, ce = self.cfg.phases, self.cfg.ce
        # the supports whose stiffness the template sets: the fitted ones and, while the baseline
        # is free, the known ones not yet inferred (all at the baseline: one column for them)
        group = np.flatnonzero(~np.isfinite(known)) if with_baseline else np.zeros(0, dtype=int)
        cols = np.concatenate([group[:1], np.arange(ph.known, ph.model_sleepers)]).astype(int)
        fixed = profiles(sanitize(mean0[None, :]))[0]
        k_ref = fixed[cols].copy()

        def free(params: np.ndarray) -> np.ndarray:
            # the template's fitted part only: this runs for every candidate of every generation
            k = fitted(params)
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
            return simulated_residuals(expand(U), lin)

        def exact_u(U: np.ndarray) -> np.ndarray:
            return simulated_residuals(expand(U))

        exact = None if lin is self.cfg else exact_u

        # The model is only as good as its centre: far from it a large change is mispredicted
        # enough to hide the true minimum. So the first centre is the best of a coarse grid of
        # changes (location, width, sign; plus none, plus the previous phase's), simulated as one
        # batch: the simulation explores, the model refines.
        grid, grid_objective, n_grid = coarse_grid()
        centre = grid[int(np.argmin(grid_objective))]
        model = surrogate.linearise(residuals_u, free(centre[None, :])[0], exact=exact)
        sims = n_grid + cols.size + 1
        centre_objective = model.centre_objective + float(prior(centre[None, :])[0])
        best, best_true = None, np.inf
        gens = evals = 0
        notes: list[str] = []
        linearisations = 1
        cut = False
        for _ in range(ce.surrogate_iterations):
            if best is not None and cross_entropy.past(self._deadline):
                cut = True
                break
            result, param_std, n_eval, n_gen, more = optimise(
                lambda P, m=model: m.objective(free(P)) + prior(P),
                lambda P, m=model: m.residuals(free(sanitize(P))),
                None if best is None else best[0].best)
            notes = more or notes
            evals, gens = evals + n_eval, gens + n_gen
            true = float(objective(result.best[None, :])[0])
            sims += 1
            if true >= best_true:
                break  # no better than the last winner: the model has nothing more to give
            result.best_objective = true
            best, best_true = (result, param_std, notes), true
            gain = centre_objective - true
            # converged when the step gains less than the restart rule's agreement in objective (or
            # one noise variance): two consecutive results the paper's CE would accept as the same
            if 0 <= gain < max(sigma2, ce.agree_objective * true):
                break
            if cross_entropy.past(self._deadline):
                cut = True
                break
            # (a winner worse than its centre means the model misled far from it: start again there)
            model = surrogate.linearise(residuals_u, free(result.best[None, :])[0], exact=exact)
            centre_objective = true
            sims += cols.size + 1
            linearisations += 1
        result, param_std, notes = best
        notes = notes + [f"surrogate: {linearisations} linearisation(s), {evals} model evaluations"]
        if cut or cross_entropy.past(self._deadline):
            notes.append(f"deadline: stopped after {linearisations} linearisation(s), {gens} generations")
        return result, param_std, sims, gens, notes

    def _lsq_bounds(self, with_baseline: bool, a_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        ph, ce = self.cfg.phases, self.cfg.ce
        lower = np.array([a_range[0], ce.B_min, -np.inf] + ([2 * ce.k_floor] if with_baseline else []))
        upper = np.array([a_range[1], 4.0 * ph.fitted, np.inf] + ([np.inf] if with_baseline else []))
        return lower, upper

    def _lsq(self, residuals, mean0, std0, sanitize, sigma2, with_baseline, a_range, warm_ok, start=None):
        ph = self.cfg.phases
        lower, upper = self._lsq_bounds(with_baseline, a_range)
        warm = None
        if start is not None:
            warm = start.copy()
        elif self._last_params is not None and not with_baseline and warm_ok:
            warm = self._last_params[: template.D].copy()
            warm[template.A] -= ph.kept  # the same change, seen from the next phase
        lsq = least_squares.fit(residuals, mean0, std0, lower, upper, sanitize, ph.fitted, sigma2, warm)
        best = sanitize(lsq.best[None, :])[0]
        res = cross_entropy.CEResult(best, lsq.best_objective, None, None, best, lsq.iterations,
                                     lsq.simulations, 1, True)
        return lsq, res


def _propagate(profiles, params: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Standard deviation of each sleeper's stiffness from the parameter covariance (linearised)."""
    h = 1e-6 * np.maximum(np.abs(params), 1e-3)
    base = profiles(params[None, :])[0]
    J = np.stack([(profiles((params + np.eye(params.size)[i] * h[i])[None, :])[0] - base) / h[i]
                  for i in range(params.size)], axis=1)
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov, J), 0.0))


