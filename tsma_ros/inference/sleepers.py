"""Sleeper-by-sleeper inversion (solver ``sleepers``): one log-stiffness per fitted sleeper.

The paper's template gives a phase one Gaussian on a baseline; here every fitted sleeper has its own
unknown u_i = ln k_i, so stiffness stays positive and a step, two features in one phase or a single
hanging sleeper can all be represented. The objective is Eq. 7 in units of the noise variance plus a
regulariser on the differences of u between neighbouring sleepers:

    Phi(u) = sum_t (a_sim(u)_t - a_meas_t)^2 / sigma^2 + lam * sum_i rho(d_i),   d = D u - c,

where d_0 links the first fitted sleeper to the last known one (a fixed value, so the profile
continues the one already inferred), and rho is quadratic (smooth), Huber (edge-preserving: linear
beyond ``huber_delta``) or a smoothed total variation (Huber with a tiny delta). The edge-preserving
penalties are handled by iteratively reweighted least squares: at each iterate rho(d) is majorised by
w d^2 with w = min(1, delta / |d|).

The Jacobian of the residuals in u is one batched forward run of the perturbed profiles. Each
Gauss-Newton iteration chooses lam from the data alone, in the manner of Occam's inversion
(Constable, Parker & Constable 1987): the linearised step is solved for a grid of lam, all the
candidate profiles are simulated as one batch, and the largest lam whose true misfit reaches the
discrepancy target tau * n * sigma^2 is taken (sigma^2 estimated from the signal's spectrum above
the vehicle's band); if none reaches it, the candidate with the lowest misfit is taken. So lam
follows the noise: heavy smoothing at 10 % noise, light at 1 %.

The posterior covariance of u is (J^T J + lam D^T W D)^-1 (J already divided by sigma), the
Gauss-Newton approximation at the solution; the standard deviation of k_i is k_i times that of u_i.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

PENALTIES = ("huber", "tv", "quadratic")
# the Jacobian is taken again when a step gained less than this fraction of the misfit its linear
# model promised, or moved some ln k this far from where it was taken (10 %)
RELINEARISE = 0.8
RELINEARISE_STEP = 0.1
TV_DELTA = 1.0e-3  # a smoothed total variation: Huber with this delta


@dataclass
class SleeperFit:
    u: np.ndarray  # ln k of the fitted sleepers
    cov: np.ndarray  # posterior covariance of u
    misfit: float  # sum of squared residuals over sigma^2, at the solution
    target: float  # the discrepancy target it was aimed at
    lam: float  # the regularisation weight chosen (the prior precision of the differences)
    lam_relative: float  # lam over the mean diagonal of J^T J: smoothing against the data's weight
    iterations: int
    simulations: int
    jac: np.ndarray  # (T, n) of the residuals at u
    precision: np.ndarray  # H = J^T J + lam D^T W D at u, before the anchor's variance
    anchor_sensitivity: np.ndarray  # du*/d(anchor) (n,); zeros without an anchor
    residual: np.ndarray  # (T,) the residuals at u, over sigma
    penalty: float = 0.0  # lam * sum rho(d) at u: the regulariser's part of the objective
    reg_hessian: np.ndarray | None = None  # D^T W D at u (IRLS weights), without lam
    reg_gradient: np.ndarray | None = None  # D^T W (D u - c) at u, without lam


def parameter_sensitivity(fit: SleeperFit, jac_theta: np.ndarray) -> np.ndarray:
    """du*/dtheta (n, m) for model parameters theta whose residual Jacobian is jac_theta (T, m).

    At the solution the gradient J^T r + lam D^T W (D u - c) vanishes; moving theta by dtheta moves
    the residuals by J_theta dtheta, and the solution by -H^-1 J^T J_theta dtheta.
    """
    return -np.linalg.pinv(fit.precision) @ (fit.jac.T @ jac_theta)


def differences(n: int, anchored: bool) -> np.ndarray:
    """D: first differences of u (n unknowns), with a first row u_0 - anchor when anchored."""
    rows = []
    if anchored:
        r = np.zeros(n)
        r[0] = 1.0
        rows.append(r)
    for i in range(n - 1):
        r = np.zeros(n)
        r[i], r[i + 1] = -1.0, 1.0
        rows.append(r)
    return np.array(rows).reshape(-1, n)


def penalty_weights(d: np.ndarray, penalty: str, delta: float) -> np.ndarray:
    """IRLS weights w so that w d^2 majorises rho(d) at the current d (rho(d) = d^2 when small)."""
    if penalty == "quadratic":
        return np.ones_like(d)
    if penalty == "tv":
        delta = TV_DELTA
    a = np.abs(d)
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-300))


def penalty_value(d: np.ndarray, penalty: str, delta: float) -> float:
    if penalty == "quadratic":
        return float(np.sum(d**2))
    if penalty == "tv":
        delta = TV_DELTA
    a = np.abs(d)
    return float(np.sum(np.where(a <= delta, a**2, 2.0 * delta * a - delta**2)))


def jacobian(residuals_batch: Callable[[np.ndarray], np.ndarray], u: np.ndarray,
             fd_step: float = 1e-3, cols: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Residuals at u and their Jacobian (T, n), from one batch of u and its forward perturbations
    in ``cols`` (all of u when None; the other columns are zero: unknowns the residuals do not see)."""
    cols = np.arange(u.size) if cols is None else np.asarray(cols, dtype=int)
    P = np.repeat(u[None, :], cols.size + 1, axis=0)
    P[1 + np.arange(cols.size), cols] += fd_step
    R = residuals_batch(P)
    J = np.zeros((R.shape[1], u.size))
    J[:, cols] = ((R[1:] - R[0]) / fd_step).T
    return R[0], J


def fit(residuals_batch: Callable[[np.ndarray], np.ndarray], u0: np.ndarray, n_data: float,
        anchor: float | None = None, anchor_var: float = 0.0, penalty: str = "huber", delta: float = 0.05,
        tau: float = 1.0, lam_grid: np.ndarray | None = None, max_iterations: int = 8, step_tol: float = 1e-4,
        fd_step: float = 1e-3, exact: Callable[[np.ndarray], np.ndarray] | None = None,
        exact_posterior: bool = False, prior: tuple[np.ndarray, np.ndarray] | None = None,
        cols: np.ndarray | None = None, deadline: float | None = None, dof: bool = True,
        removed: int = 0, reuse_jacobian: bool = True) -> SleeperFit:
    """Minimise the data misfit plus the regulariser over u = ln k.

    residuals_batch maps (P, n) log-stiffness rows to (P, T) residuals already divided by sigma.
    n_data is the number of measured samples in the objective; the target misfit is tau * n_data.
    anchor is ln k of the last known sleeper (a fixed link), or None in the first phase; its
    variance anchor_var is propagated linearly into the covariance (u* moves with the anchor by
    du*/dc = H^-1 lam D^T W e_0), so the level's uncertainty accumulates along the line.
    lam_grid is relative to the mean diagonal of J^T J, so it does not depend on units.

    exact, if given, is the model the fit converges on, and residuals_batch a cheaper one (a longer
    time step) that only linearises and screens: at each iterate the residuals are exact's, and the
    cheap model's candidates are shifted by the two models' difference there (a defect correction).
    A fixed point then fits the exact model's residuals; only the Jacobian is the cheap model's,
    whose error, times residuals at the noise level, moves the solution by a second-order amount.
    exact_posterior takes the Jacobian at the solution (the posterior's, and the vehicle evidence's)
    from exact too: n + 1 more simulations of the model.

    prior (Lam, eta), when given, is what earlier data said about u, in information form: the
    objective gains u^T Lam u - 2 eta^T u (so the posterior precision gains Lam; the fixed-lag
    smoother of inference/belief.py). cols are the unknowns the residuals depend on (the others
    are held by the prior and the regulariser alone): only they are perturbed for the Jacobian.
    dof aims each lam's misfit at tau * (n_data - removed - p(lam)), p the data's effective number of
    parameters at that lam (the trace of the influence matrix) and ``removed`` the dimensions the
    caller projected out of the residuals (a start-state correction): what the noise leaves in the
    residuals of a fit that has taken up p of its dimensions; False aims at tau * n_data.
    reuse_jacobian: once converged, the posterior takes the last iteration's Jacobian (one small
    step behind the solution) and the residuals at the solution, instead of a new linearisation.
    deadline (time.perf_counter() seconds) stops the iterations once passed, with the best iterate
    so far; ``iterations`` then tells how far the fit got.
    """
    if penalty not in PENALTIES:
        raise ValueError(f"unknown penalty '{penalty}' (known: {', '.join(PENALTIES)})")
    n = u0.size
    Dm = differences(n, anchor is not None)
    c = np.zeros(Dm.shape[0])
    if anchor is not None:
        c[0] = anchor
    if lam_grid is None:
        lam_grid = np.logspace(-4.0, 1.0, 11)
    target = tau * n_data
    u = np.asarray(u0, dtype=float).copy()

    sims, iterations = 0, 0
    lam = float("nan")
    misfit_prev = np.inf
    def linearised(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | float]:
        """Residuals at u (exact's), their Jacobian, and the shift from the cheap model to exact."""
        r, J = jacobian(residuals_batch, u, fd_step, cols)
        if exact is None:
            return r, J, 0.0
        r_exact = exact(u[None, :])[0]
        return r_exact, J, r_exact - r

    cols_i = np.arange(n) if cols is None else np.asarray(cols, dtype=int)
    Lp, ep = (np.zeros((n, n)), np.zeros(n)) if prior is None else prior
    per_iteration = cols_i.size + 1 + (0 if exact is None else 1)
    # the last linearisation's Jacobian and the residuals at u: at convergence the posterior's
    # (a Jacobian one small step behind the solution saves a whole batch of perturbed runs)
    J_sol = r_sol = None
    settled = False
    # The Jacobian is reused over the iterations while its linear model predicts what the steps do
    # (a chord iteration: every iterate's residuals are still the model's own, so the fixed point
    # moves only by the Jacobian's error times residuals at the noise level, a second-order amount,
    # as with the cheap model's Jacobian): the first iteration linearises; a later one does again
    # only where the last step gained less than RELINEARISE of what the linear model promised, moved
    # ln k by more than RELINEARISE_STEP from where the Jacobian was taken, or stalled on it.
    fresh_jacobian, u_lin, shift, at_u = True, u, 0.0, None
    for _ in range(max_iterations):
        if deadline is not None and iterations > 0 and time.perf_counter() > deadline:
            settled = True  # anytime: the best iterate so far, with what is known about it
            break
        iterations += 1
        if fresh_jacobian or not reuse_jacobian:
            r, J, shift = linearised(u)
            sims += per_iteration
            u_lin, fresh = u, True
        else:
            r, shift = at_u
            fresh = False
        J_sol, r_sol = J, r
        misfit = float(r @ r)
        lams, U, targets = _candidates(u, r, J, Dm, c, penalty, delta, (Lp, ep), cols_i, lam_grid, lam, tau,
                                       n_data, removed, dof)
        cheap = residuals_batch(U)
        Rc = cheap + shift
        sims += U.shape[0]
        mis = np.sum(Rc**2, axis=1)
        # the largest lam that meets its target; if none does (the noise estimate is a few percent
        # low, or the model cannot follow), the largest lam within 1 % of the best fit, so that a
        # target just out of reach does not throw the smoothing away
        ok = np.flatnonzero(mis <= np.maximum(targets, 1.01 * float(np.min(mis))))
        pick = int(ok[np.argmax(lams[ok])])
        target = float(targets[pick])
        if mis[pick] >= misfit and misfit_prev <= misfit * (1 + 1e-9) and misfit > target:
            if not fresh:  # stalled on an old Jacobian: linearise here before calling it converged
                fresh_jacobian = True
                continue
            settled = True
            break  # no candidate fits better than where we stand: converged as far as the data allow
        lam_prev, lam, u_new = lam, float(lams[pick]), U[pick]
        moved = float(np.max(np.abs(u_new - u)))
        predicted = float(np.sum((r + J @ (u_new - u)) ** 2))
        gain = (misfit - float(mis[pick])) / max(misfit - predicted, 1e-300) if misfit > predicted else 1.0
        u, misfit_prev = u_new, float(mis[pick])
        r_sol = Rc[pick]  # the residuals at the new u (the model's own, by the defect correction)
        if exact is not None and reuse_jacobian:
            # the model's own residuals at the new u, and the two models' difference there, for the
            # next iteration on this Jacobian
            r_exact = exact(u[None, :])[0]
            sims += 1
            at_u, r_sol = (r_exact, r_exact - cheap[pick]), r_exact
            misfit_prev = float(r_exact @ r_exact)
        else:
            at_u = (r_sol, shift)
        fresh_jacobian = gain < RELINEARISE or float(np.max(np.abs(u - u_lin))) > RELINEARISE_STEP
        # converged when lam has settled and the misfit no longer moves (the data are so sensitive
        # that a step of 1e-3 in ln k can still be worth a noise energy: the misfit is the measure)
        if moved < step_tol or (lam == lam_prev and abs(misfit - misfit_prev) < 1e-3 * target):
            settled = True
            break
    # the posterior at the solution, with the lam chosen there
    if exact is not None and exact_posterior:
        r, J = jacobian(exact, u, fd_step, cols)
        sims += cols_i.size + 1
    elif settled and J_sol is not None and reuse_jacobian:
        # r_sol is the model's own residuals at u: the linearisation's there, or those computed
        # after the last step
        J, r = J_sol, r_sol
    else:
        r, J, _ = linearised(u)
        sims += per_iteration
    return _posterior(u, r, J, Dm, c, penalty, delta, Lp, cols_i, lam, lam_grid, anchor, anchor_var, target,
                      iterations, sims)


def _candidates(u: np.ndarray, r: np.ndarray, J: np.ndarray, Dm: np.ndarray, c: np.ndarray, penalty: str,
                delta: float, prior: tuple[np.ndarray, np.ndarray], cols: np.ndarray, lam_grid: np.ndarray,
                lam: float, tau: float, n_data: float, removed: int, dof: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Gauss-Newton step from u for each lam tried: the lams (absolute), the candidates (P, n)
    and each one's discrepancy target."""
    Lp, ep = prior
    n = u.size
    d = Dm @ u - c
    w = penalty_weights(d, penalty, delta)
    JtJ = J.T @ J
    scale = max(float(np.mean(np.diag(JtJ)[cols])), 1e-300)
    G = Dm.T @ (w[:, None] * Dm)
    g_data = J.T @ r + Lp @ u - ep
    g_reg = Dm.T @ (w * d)
    grid = lam_grid
    if np.isfinite(lam) and lam_grid.size > 5:
        # once lam has been chosen, the next iterations try its neighbours within 1.5 decades
        # (where the choice moves between iterations): fewer candidates to simulate
        near = np.abs(np.log10(lam_grid * scale / lam)) <= 1.5 + 1e-9
        grid = lam_grid[near] if near.sum() >= 3 else lam_grid
    lams, cands, targets = [], [], []
    for rel in grid:
        lm = rel * scale
        A = JtJ + Lp + lm * G + 1e-12 * scale * np.eye(n)
        try:
            step = np.linalg.solve(A, -(g_data + lm * g_reg))
            # the data's effective number of parameters at this lam: the trace of the influence
            # matrix J A^-1 J^T. A fit with p of them leaves (n - p) sigma^2 of the noise in its
            # residuals, not n sigma^2: aimed at n, the discrepancy principle oversmooths
            p_eff = float(np.trace(np.linalg.solve(A, JtJ))) if dof else 0.0
        except np.linalg.LinAlgError:
            continue
        # a log-stiffness step beyond +/-1 (a factor 2.7) per iteration is the linearisation
        # speaking, not the data: shorten it
        step *= min(1.0, 1.0 / max(np.max(np.abs(step)), 1e-300))
        lams.append(lm)
        cands.append(u + step)
        targets.append(tau * max(n_data - (removed + p_eff if dof else 0.0), 0.5 * n_data))
    return np.array(lams), np.array(cands), np.array(targets)


def _posterior(u: np.ndarray, r: np.ndarray, J: np.ndarray, Dm: np.ndarray, c: np.ndarray, penalty: str,
               delta: float, Lp: np.ndarray, cols: np.ndarray, lam: float, lam_grid: np.ndarray,
               anchor: float | None, anchor_var: float, target: float, iterations: int, sims: int) -> SleeperFit:
    """The Gauss-Newton posterior at the solution u, with the lam chosen there (and the anchor's
    variance propagated through du*/d(anchor))."""
    n = u.size
    d = Dm @ u - c
    w = penalty_weights(d, penalty, delta)
    data_weight = max(float(np.mean(np.sum(J[:, cols] ** 2, axis=0))), 1e-300)
    if not np.isfinite(lam):
        lam = float(lam_grid[len(lam_grid) // 2] * data_weight)
    H = J.T @ J + Lp + lam * Dm.T @ (w[:, None] * Dm)
    cov = np.linalg.pinv(H)
    sens = np.zeros(n)
    if anchor is not None:
        e0 = np.zeros(Dm.shape[0])
        e0[0] = 1.0
        sens = cov @ (lam * Dm.T @ (w * e0))
        if anchor_var > 0:
            cov = cov + anchor_var * np.outer(sens, sens)
    pen = lam * penalty_value(d, penalty, delta)
    return SleeperFit(u, cov, float(r @ r), target, lam, lam / data_weight, iterations, sims, J, H, sens, r, pen,
                      Dm.T @ (w[:, None] * Dm), Dm.T @ (w * d))
