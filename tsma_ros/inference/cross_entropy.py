"""The cross-entropy method (Section 3.2) with the paper's restart rule.

Each generation samples a population from independent normals, keeps the elite (lowest
objective), and moves the sampling mean and standard deviation towards the elite's, with
smoothing. A run converges when the mean moves less than ``tol`` initial standard deviations.
The next run restarts from the converged mean with the initial standard deviations; the result is
accepted when two consecutive runs agree (in parameters, or in objective when the parameters are
poorly determined, e.g. the position of a change of almost zero size).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..config import CrossEntropy


@dataclass
class CEResult:
    best: np.ndarray  # parameters of the lowest objective seen
    best_objective: float
    elite: np.ndarray  # final run's last elite (elite, d)
    elite_objectives: np.ndarray
    mean: np.ndarray
    generations: int
    simulations: int
    runs: int
    agreed: bool


def past(deadline: float | None) -> bool:
    """Has the phase's deadline (time.perf_counter() seconds, None: none) passed?"""
    return deadline is not None and time.perf_counter() > deadline


def _run(objective: Callable[[np.ndarray], np.ndarray], mean: np.ndarray, std0: np.ndarray,
         ce: CrossEntropy, rng: np.random.Generator,
         sanitize: Callable[[np.ndarray], np.ndarray],
         deadline: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    mean = mean.copy()
    std = std0.copy()
    elite = elite_obj = None
    best = None
    best_obj = np.inf
    for gen in range(1, ce.max_generations + 1):  # noqa: B007 (the count is returned)
        pop = sanitize(mean + std * rng.standard_normal((ce.population, mean.size)))
        if best is not None:
            pop[0] = best  # keep the best so far in play (elitism): the run never gets worse
        obj = objective(pop)
        obj = np.where(np.isfinite(obj), obj, np.inf)
        order = np.argsort(obj)[: ce.elite]
        elite, elite_obj = pop[order], obj[order]
        if elite_obj[0] < best_obj:
            best_obj, best = float(elite_obj[0]), elite[0].copy()
        new_mean = ce.smoothing * elite.mean(axis=0) + (1 - ce.smoothing) * mean
        new_std = ce.smoothing * elite.std(axis=0, ddof=1) + (1 - ce.smoothing) * std
        moved = np.max(np.abs(new_mean - mean) / std0)
        mean, std = new_mean, new_std
        if past(deadline):
            break  # anytime: the elite so far
        if moved < ce.tol and np.max(std / std0) < 10 * ce.tol:
            break
    return mean, elite, elite_obj, gen


def minimize(objective: Callable[[np.ndarray], np.ndarray], mean0: np.ndarray, std0: np.ndarray,
             ce: CrossEntropy, rng: np.random.Generator,
             sanitize: Callable[[np.ndarray], np.ndarray] = lambda p: p, deadline: float | None = None) -> CEResult:
    """Minimise objective(population (P, d)) -> (P,) by CE with restarts until two runs agree.

    Past ``deadline`` (time.perf_counter() seconds) the generations and restarts stop, and the best
    found so far is returned: the node's phase must be done before the next one is due."""
    generations = 0
    prev_mean = prev_obj = None
    best, best_obj = None, np.inf
    mean = np.asarray(mean0, dtype=float)
    agreed = False
    runs = 0
    elite = elite_obj = None
    for runs in range(1, ce.max_runs + 1):  # noqa: B007 (the count is returned)
        mean, elite, elite_obj, gens = _run(objective, mean, std0, ce, rng, sanitize, deadline)
        generations += gens
        run_obj = float(elite_obj[0])
        if run_obj < best_obj:
            best_obj, best = run_obj, elite[0].copy()
        if prev_mean is not None:
            same_params = np.max(np.abs(mean - prev_mean) / std0) < ce.agree_tol
            same_obj = abs(run_obj - prev_obj) <= ce.agree_objective * max(abs(prev_obj), 1e-300)
            if same_params or same_obj:
                agreed = True
                break
        if past(deadline):
            break
        prev_mean, prev_obj = mean.copy(), run_obj
        mean = best.copy()  # restart from the best converged solution, initial stds
    return CEResult(best, best_obj, elite, elite_obj, mean, generations,
                    generations * ce.population, runs, agreed)
