"""The stiffness template (Section 3.1): a baseline plus one normal-pdf shaped change.

k_i = base + C * phi(i; A, B) over the fitted sleepers, i counted in sleepers from the first fitted
sleeper (our choice for what A is measured from: A = 0 puts the centre on the first sleeper ahead
of the known ones, where Table 4's initial mean puts it). B is the width (standard deviation) in
sleepers, C the scale: the area of the change in N/m x sleepers, so its peak is C / (B sqrt(2 pi)).
In phase 1 a fourth variable, D, is the baseline itself.
"""

from __future__ import annotations

import numpy as np

from ..config import CrossEntropy

A, B, C, D = 0, 1, 2, 3
SQRT_2PI = float(np.sqrt(2 * np.pi))


def shape(i: np.ndarray, params: np.ndarray) -> np.ndarray:
    """C * phi(i; A, B) for each parameter row: (P, n)."""
    a, b, c = params[:, A : A + 1], params[:, B : B + 1], params[:, C : C + 1]
    return c * np.exp(-0.5 * ((i[None, :] - a) / b) ** 2) / (b * SQRT_2PI)


def fitted_profiles(params: np.ndarray, n_fitted: int, base: float | None) -> np.ndarray:
    """Stiffness of the fitted sleepers; base None means the baseline is params[:, D]."""
    i = np.arange(n_fitted, dtype=float)
    b = params[:, D : D + 1] if base is None else base
    return b + shape(i, params)


def make_physical(params: np.ndarray, base: float | None, ce: CrossEntropy, a_range: tuple[float, float]) -> np.ndarray:
    """Clip samples so that B >= B_min, A stays near the model and every stiffness >= k_floor."""
    p = params.copy()
    if base is None:
        p[:, D] = np.maximum(p[:, D], 2.0 * ce.k_floor)
        b = p[:, D]
    else:
        b = np.full(p.shape[0], base)
    p[:, A] = np.clip(p[:, A], *a_range)
    p[:, B] = np.maximum(np.abs(p[:, B]), ce.B_min)
    # the deepest point of the dip is C / (B sqrt(2 pi)) below the baseline
    p[:, C] = np.maximum(p[:, C], -(b - ce.k_floor) * p[:, B] * SQRT_2PI)
    return p


def initial_distribution(ce: CrossEntropy, with_baseline: bool) -> tuple[np.ndarray, np.ndarray]:
    mean = [ce.A_mean, ce.B_mean, ce.C_mean]
    std = [ce.A_std, ce.B_std, ce.C_std]
    if with_baseline:
        mean.append(ce.D_mean)
        std.append(ce.D_std)
    return np.array(mean, dtype=float), np.array(std, dtype=float)
