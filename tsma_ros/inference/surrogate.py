"""A linearised forward model for the template solvers (``ce.surrogate``): CE's population is
scored on it, and it is re-centred on the true simulation until the two agree.

CE needs 5,000-10,000 objective values per phase; at 0.6 ms a simulation that is 20 times the
train's budget. But over one phase the bogie's response is close to linear in the compliance-like
coordinate z_i = (k_i / k_ref,i)^(-3/4) of each support: under a Winkler beam the rail's
deflection under a load goes as k^(-3/4) (Zimmermann), and the bogie feels the deflection. So
a(z) ~ a(z_c) + J (z - z_c), with J (T x n) one batch of n + 1 simulations (the same batched finite
differences as the sleepers solver). (Linear in ln k instead, a 50 % soft spot is predicted 10 %
short, enough at 3 % noise to send CE to a wrong minimum; idealised-140m: 4.6 % against 0.40 %.)
Eq. 7 then becomes a quadratic form,

    O(u) ~ |r_c + J_w du|^2 = r_c.r_c + 2 g.du + du.G.du,   g = J_w^T r_c,  G = J_w^T J_w,

(J_w, r_c weighted by the measurement mask), which costs n^2 flops per candidate instead of a
simulation. The caller (phases.PhaseStepper) runs the unchanged CE (population, elite, restart rule)
on it, simulates the winner, and linearises again around it while the true objective still falls:
a sequential approximate optimisation, whose fixed point is a stationary point of the true Eq. 7 on
the template (there the model's value and gradient are the simulation's). What the winner is
judged on at the end is always the simulation, never the model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import sleepers

COMPLIANCE_EXPONENT = 0.75  # Zimmermann: deflection under a load ~ k^(-3/4)


def coordinates(k: np.ndarray, k_ref: np.ndarray) -> np.ndarray:
    """z = (k / k_ref)^(-3/4): the coordinate the response is close to linear in."""
    return (k / k_ref) ** (-COMPLIANCE_EXPONENT)


def stiffness(z: np.ndarray, k_ref: np.ndarray) -> np.ndarray:
    """The inverse of coordinates (z > 0)."""
    return k_ref * np.maximum(z, 1e-6) ** (-1.0 / COMPLIANCE_EXPONENT)


@dataclass
class LinearModel:
    """Eq. 7 linearised in the coordinates u of the free supports around u_c."""

    u_c: np.ndarray  # (n,) coordinates of the free supports at the centre
    r_c: np.ndarray  # (T,) weighted residuals at the centre: a true simulation
    jac: np.ndarray  # (T, n) weighted residual Jacobian in u
    g: np.ndarray  # J^T r_c
    G: np.ndarray  # J^T J

    @property
    def centre_objective(self) -> float:
        return float(self.r_c @ self.r_c)

    def objective(self, U: np.ndarray) -> np.ndarray:
        """Predicted sum of squared residuals for rows of u (P, n)."""
        d = U - self.u_c[None, :]
        return self.centre_objective + np.einsum("pi,pi->p", d, d @ self.G + 2.0 * self.g[None, :])

    def residuals(self, U: np.ndarray) -> np.ndarray:
        """Predicted weighted residuals for rows of u (P, n) -> (P, T)."""
        return self.r_c[None, :] + (U - self.u_c[None, :]) @ self.jac.T


def linearise(residuals_batch: Callable[[np.ndarray], np.ndarray], u_c: np.ndarray,
              fd_step: float = 1e-3, exact: Callable[[np.ndarray], np.ndarray] | None = None) -> LinearModel:
    """The linear model at u_c from one batch of n + 1 simulations (residuals_batch: (P, n) -> (P, T)).

    With ``exact`` (the model the fit converges on; residuals_batch then a cheaper one), the centre's
    residuals are exact's and only the Jacobian is the cheap model's: the fixed point is still a
    stationary point of exact's objective, up to the Jacobian's error times the residuals.
    """
    r_c, J = sleepers.jacobian(residuals_batch, np.asarray(u_c, dtype=float), fd_step)
    if exact is not None:
        r_c = exact(np.asarray(u_c, dtype=float)[None, :])[0]
    return LinearModel(np.asarray(u_c, dtype=float).copy(), r_c, J, J.T @ r_c, J.T @ J)


def recentred(model: LinearModel, u_new: np.ndarray, r_new: np.ndarray) -> LinearModel:
    """The model moved to a new centre u_new whose residuals r_new were simulated, without a new
    Jacobian: Broyden's rank-one update, the least change of J that makes the model exact along
    the step (J' du = r_new - r_c). The centre's value stays the simulation's, so the loop's fixed
    point is unchanged; only the curvature away from it is the older linearisation's."""
    du = np.asarray(u_new, dtype=float) - model.u_c
    nn = float(du @ du)
    J = model.jac if nn == 0.0 else model.jac + np.outer(r_new - model.r_c - model.jac @ du, du) / nn
    return LinearModel(np.asarray(u_new, dtype=float).copy(), r_new, J, J.T @ r_new, J.T @ J)

