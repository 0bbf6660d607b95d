"""What the run has said so far about the sleepers not yet final: the fixed-lag smoother's belief.

A phase's data tell little about the level of its own sleepers (the sleeper-passing ripple is a
weak signal), and fitted alone each phase's level wanders from the last. So the sleepers solver
carries a Gaussian over u = ln k of a window of sleepers from phase to phase, in information form
(Lam, eta: the negative log density is 1/2 u^T Lam u - eta^T u): each phase adds what its data say
(its Gauss-Newton normal equations at its solution, from the samples over its kept sleepers only,
so no sample enters twice), and a sleeper is final when it leaves the window, ``phases.lag``
phases after the phase that kept it. Leaving is a marginalisation (the Schur complement), so what
its data said about the sleepers still in the window stays in the belief.

Alongside, ``B`` (n, m) is d(-eta)/d theta for the model's uncertain parameters theta (the vehicle's
properties and the ripple's amplitude, inference/phases.py): the solution's sensitivity to them is
then -H^-1 B, chained along the line through the belief as the solution itself is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TrackBelief:
    lo: int  # global index of the window's first sleeper
    Lam: np.ndarray  # (n, n)
    eta: np.ndarray  # (n,)
    B: np.ndarray  # (n, m)
    mean: np.ndarray  # (n,) ln k: the latest estimate of every window sleeper

    @classmethod
    def empty(cls, lo: int, m: int) -> TrackBelief:
        return cls(lo, np.zeros((0, 0)), np.zeros(0), np.zeros((0, m)), np.zeros(0))

    @property
    def hi(self) -> int:
        """One past the window's last sleeper."""
        return self.lo + self.mean.size

    def index(self, sleepers: np.ndarray) -> np.ndarray:
        return np.asarray(sleepers, dtype=int) - self.lo

    def extend(self, hi: int) -> None:
        """Grow the window to ``hi``; the new sleepers carry no information yet and start at the
        last sleeper's value (the regulariser's most likely continuation)."""
        add = hi - self.hi
        if add <= 0:
            return
        n = self.mean.size
        Lam = np.zeros((n + add, n + add))
        Lam[:n, :n] = self.Lam
        fill = self.mean[-1] if n else 0.0
        self.Lam = Lam
        self.eta = np.concatenate([self.eta, np.zeros(add)])
        self.B = np.vstack([self.B, np.zeros((add, self.B.shape[1]))])
        self.mean = np.concatenate([self.mean, np.full(add, fill)])

    def add(self, Lam: np.ndarray, eta: np.ndarray, B: np.ndarray) -> None:
        """Add a factor over the whole window (what one phase's data say)."""
        self.Lam = self.Lam + Lam
        self.eta = self.eta + eta
        self.B = self.B + B

    def marginalise(self, upto: int) -> None:
        """The sleepers before ``upto`` leave the window: their information about the others stays
        (Schur complement; a pseudo-inverse where the data said nothing of a leaving sleeper)."""
        k = min(max(upto - self.lo, 0), self.mean.size)
        if k == 0:
            return
        Lff, Lfr, Lrr = self.Lam[:k, :k], self.Lam[:k, k:], self.Lam[k:, k:]
        scale = max(float(np.max(np.abs(np.diag(Lff)))) if k else 0.0, 1e-300)
        X = np.linalg.pinv(Lff, rcond=1e-12) @ Lfr if scale > 1e-200 else np.zeros_like(Lfr)
        self.Lam = Lrr - Lfr.T @ X
        self.Lam = 0.5 * (self.Lam + self.Lam.T)
        self.eta = self.eta[k:] - X.T @ self.eta[:k]
        self.B = self.B[k:] - X.T @ self.B[:k]
        self.mean = self.mean[k:]
        self.lo += k


def data_factor(J: np.ndarray, r: np.ndarray, u: np.ndarray, J_theta: np.ndarray | None,
                m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The information a phase's data add, from their residuals r (over sigma) and Jacobian J at
    the solution u: 1/2 |r + J (u' - u)|^2 = 1/2 u'^T (J^T J) u' - (J^T J u - J^T r)^T u' + const."""
    JtJ = J.T @ J
    B = np.zeros((u.size, m)) if J_theta is None else J.T @ J_theta
    return JtJ, JtJ @ u - J.T @ r, B
