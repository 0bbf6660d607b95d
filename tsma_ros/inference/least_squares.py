"""A fast solver for the same template beside CE: trust-region least squares (solver ``lsq``).

Per phase: a coarse batch of starts (a grid over location, width and sign of the change, plus the
previous phase's change carried forward, plus no change) is simulated as one population; the four
best seed scipy's trust-region-reflective least squares, whose Jacobian is one batched forward run
of the perturbed parameters. The caller falls back to CE when the fit stays far above the noise
floor, so speed is never bought with a derailed profile.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from . import template


@dataclass
class LsqResult:
    best: np.ndarray
    best_objective: float
    covariance: np.ndarray | None  # of the parameters, sigma^2 (J^T J)^-1
    simulations: int
    iterations: int


def starts(fitted: int, mean0: np.ndarray, std0: np.ndarray, warm: np.ndarray | None,
           dip_depth: float = 0.0, level: float | None = None) -> np.ndarray:
    """Coarse starts: changes of both signs at 6 locations and 2 widths, none, the warm start and,
    with dip_depth > 0, a dip of that fraction of ``level`` on each single fitted sleeper."""
    rows = []
    for a in np.linspace(0.0, fitted - 5.0, 6):
        for b in (1.5, 4.0):
            for sign in (-1.0, 1.0):
                p = mean0.copy()
                p[template.A], p[template.B], p[template.C] = a, b, sign * std0[template.C]
                rows.append(p)
    flat = mean0.copy()
    flat[template.C] = 0.0
    rows.append(flat)
    if warm is not None:
        rows.append(warm)
    if dip_depth > 0 and level is not None:
        # a hanging sleeper is one sleeper wide: a grid 5 sleepers apart misses it by a sleeper or
        # more, and CE from the grid's best then never finds it (its B would have to shrink 5-fold)
        width = 0.4
        for a in range(fitted):
            p = flat.copy()
            p[template.A], p[template.B] = float(a), width
            p[template.C] = -dip_depth * level * width * template.SQRT_2PI
            rows.append(p)
    return np.array(rows)


def _with_jacobian(residuals_batch: Callable[[np.ndarray], np.ndarray], x: np.ndarray,
                   scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals at x and their Jacobian, from one batch of x and its d forward perturbations."""
    h = 1e-4 * scale
    r = residuals_batch(np.vstack([x[None, :], x[None, :] + np.diag(h)]))
    return r[0], ((r[1:] - r[0]) / h[:, None]).T


def refine(residuals_batch: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, lower: np.ndarray,
           upper: np.ndarray, scale: np.ndarray, max_nfev: int = 40) -> tuple[np.ndarray, float, np.ndarray, int, int]:
    """Trust-region least squares from x0; the Jacobian is one batched run of the d perturbed rows.

    Returns the solution, its sum of squares, its Jacobian, simulations and evaluations used.
    """
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    count = {"sims": 0}

    def with_jacobian(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = x.tobytes()
        if key not in cache:
            count["sims"] += x.size + 1
            cache.clear()
            cache[key] = _with_jacobian(residuals_batch, x, scale)
        return cache[key]

    x0 = np.clip(x0, lower + 1e-9 * scale, upper - 1e-9 * scale)
    sol = least_squares(lambda x: with_jacobian(x)[0], x0, jac=lambda x: with_jacobian(x)[1], bounds=(lower, upper),
                        method="trf", x_scale=scale, max_nfev=max_nfev, xtol=1e-6, ftol=1e-8)
    return sol.x, float(np.sum(sol.fun**2)), sol.jac, count["sims"], int(sol.nfev)


def fit(residuals_batch: Callable[[np.ndarray], np.ndarray], mean0: np.ndarray, std0: np.ndarray,
        lower: np.ndarray, upper: np.ndarray, sanitize: Callable[[np.ndarray], np.ndarray], fitted: int,
        sigma2: float, warm: np.ndarray | None = None, n_starts: int = 4, max_nfev: int = 40) -> LsqResult:
    """Minimise the sum of squared residuals; residuals_batch maps (P, d) -> (P, T)."""
    pop = sanitize(starts(fitted, mean0, std0, warm))
    r0 = residuals_batch(pop)
    sims = pop.shape[0]
    obj0 = np.sum(r0**2, axis=1)
    order = np.argsort(obj0)[:n_starts]
    scale = std0.copy()
    best, best_obj, best_jac, iters = pop[order[0]], float(obj0[order[0]]), None, 0
    for j in order:
        x, obj, jac, n_sims, n_eval = refine(residuals_batch, pop[j], lower, upper, scale, max_nfev)
        sims, iters = sims + n_sims, iters + n_eval
        if obj < best_obj:
            best, best_obj, best_jac = x, obj, jac
    if best_jac is None:  # no start was improved on: take the Jacobian where we stand
        best_jac = _with_jacobian(residuals_batch, np.asarray(best, dtype=float), scale)[1]
        sims += len(mean0) + 1
    try:
        cov = sigma2 * np.linalg.pinv(best_jac.T @ best_jac)
    except np.linalg.LinAlgError:
        cov = None
    return LsqResult(np.asarray(best, dtype=float), best_obj, cov, sims, iters)
