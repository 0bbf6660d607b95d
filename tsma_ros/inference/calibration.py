"""Vehicle self-calibration: the vehicle's own parameters from the phases of its passes.

Each phase of the ``sleepers`` solver fits ln k of its sleepers for a given vehicle. Moving a vehicle
property moves the residuals by J_theta, and the re-fitted sleepers by S = -H^-1 J^T J_theta, so
the residuals of the phase, with its stiffness re-fitted, move by P = J_theta + J S (variable
projection: the stiffness is eliminated, not estimated alongside; Golub & Pereyra 1973, in
Kaufman's approximation). Every phase of every pass then adds P^T P and P^T r to one set of normal
equations in the vehicle's log-parameters, the stiffness of each pass staying a nuisance of its own.
Gauss-Newton on those, with a Gaussian prior around the configured values, is the calibration.

The last column of each phase's P is the relative gain of the model's sleeper-passing ripple, the
inference model's known error against the converged reference (config ``sleepers.model_error``).
It is not estimated (the model has no such knob); its uncertainty is propagated into each
parameter's standard deviation, as it is into the stiffness's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import VEHICLE_PROPERTIES

# Data-alone standard deviation beyond which a parameter counts as not identified by the passes:
# they would move it by less than the prior already allows.
NOT_IDENTIFIED = 0.9  # posterior std over prior std
WEAKLY = 0.5


@dataclass
class VehicleEvidence:
    """The normal equations of one phase in the vehicle's log-parameters (VEHICLE_PROPERTIES, then
    the model's ripple gain), residuals in units of the noise."""

    A: np.ndarray  # (m+1, m+1) P^T P
    b: np.ndarray  # (m+1,) P^T r
    chi2: float  # r^T r
    n: float  # samples in the objective
    overlap: float = 1.0  # samples counted in this many phases (windows overlap by window_extra)

    def __add__(self, other: VehicleEvidence) -> VehicleEvidence:
        n = self.n + other.n
        ov = (self.overlap * self.n + other.overlap * other.n) / max(n, 1e-300)
        return VehicleEvidence(self.A + other.A, self.b + other.b, self.chi2 + other.chi2, n, ov)

    @staticmethod
    def zero() -> VehicleEvidence:
        m = len(VEHICLE_PROPERTIES) + 1
        return VehicleEvidence(np.zeros((m, m)), np.zeros(m), 0.0, 0.0, 1.0)


@dataclass
class Step:
    """One Gauss-Newton step of the calibration over the free parameters."""

    delta: np.ndarray  # (m,) change of ln(parameter), zero for the fixed ones
    std: np.ndarray  # (m,) posterior std of ln(parameter), nan for the fixed ones
    data_std: np.ndarray  # (m,) what the data alone say (no prior), inf when they say nothing
    cov: np.ndarray  # (f, f) over the free ones
    free: list[int] = field(default_factory=list)


def step(ev: VehicleEvidence, theta: np.ndarray, free: list[int], prior_std: float, model_error: float,
         max_step: float = 0.1) -> Step:
    """The Gauss-Newton step from ``theta`` (ln of parameter over its configured value), with a
    Gaussian prior of relative std ``prior_std`` around the configured values.

    The covariance is (A + prior)^-1, times the windows' overlap (each sample enters that many
    phases' normal equations), times the misfit's excess over the noise when there is one, plus the
    model's ripple error propagated."""
    m = len(VEHICLE_PROPERTIES)
    F = np.array(free, dtype=int)
    A = ev.A[np.ix_(F, F)]
    Ag = ev.A[F, m]
    lam = 1.0 / prior_std**2
    H = A + lam * np.eye(F.size)
    g = ev.b[F] + lam * theta[F]
    d = -np.linalg.solve(H, g)
    big = float(np.max(np.abs(d))) if d.size else 0.0
    if big > max_step:  # one linearisation is trusted over a 10 % change at most
        d *= max_step / big
    scale = ev.overlap * max(1.0, ev.chi2 / max(ev.n, 1.0))
    Hi = np.linalg.inv(H)
    dtheta_dg = -Hi @ Ag
    cov = scale * Hi + model_error**2 * np.outer(dtheta_dg, dtheta_dg)
    delta = np.zeros(m)
    delta[F] = d
    std = np.full(m, np.nan)
    std[F] = np.sqrt(np.diag(cov))
    data_std = np.full(m, np.inf)
    diag = np.diag(A)
    with np.errstate(divide="ignore"):
        data_std[F] = np.where(diag > 0, np.sqrt(scale / np.maximum(diag, 1e-300)), np.inf)
    return Step(delta, std, data_std, cov, list(F))


def identification(std: float, prior_std: float) -> str:
    """How far the passes pin a parameter down, from its posterior against its prior."""
    if not math.isfinite(std):
        return "fixed"
    r = std / prior_std
    if r >= NOT_IDENTIFIED:
        return "not identified"
    return "weakly identified" if r >= WEAKLY else "identified"


def weakest_direction(ev: VehicleEvidence, free: list[int]) -> tuple[float, dict[str, float]]:
    """The combination of free ln-parameters the data know least (the smallest eigenvalue of their
    information): its data-alone std and its weights, largest first."""
    F = np.array(free, dtype=int)
    w, V = np.linalg.eigh(ev.A[np.ix_(F, F)] / ev.overlap)
    v = V[:, 0] / np.max(np.abs(V[:, 0]))
    names = [VEHICLE_PROPERTIES[i] for i in F]
    order = np.argsort(-np.abs(v))
    return (float(1.0 / np.sqrt(max(w[0], 1e-300))),
            {names[i]: float(v[i]) for i in order if abs(v[i]) >= 0.1})
