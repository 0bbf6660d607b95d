"""Accuracy measures of an inferred profile, and the noise level of a measured signal."""

from __future__ import annotations

import numpy as np


def e_rss(k_true: np.ndarray, k_inf: np.ndarray, sleeper_spacing: float) -> float:
    """Eq. 8: sqrt(sum (k_t - k_inf)^2) / (S Ls), in N/m/m."""
    k_true, k_inf = np.asarray(k_true, float), np.asarray(k_inf, float)
    return float(np.sqrt(np.sum((k_true - k_inf) ** 2)) / (k_true.size * sleeper_spacing))


def relative_rms(k_true: np.ndarray, k_inf: np.ndarray) -> float:
    """sqrt(mean((k_inf - k_true)^2)) / mean(k_true)."""
    k_true, k_inf = np.asarray(k_true, float), np.asarray(k_inf, float)
    return float(np.sqrt(np.mean((k_inf - k_true) ** 2)) / np.mean(k_true))


def noise_variance(signal: np.ndarray, dt: float, f_min: float = 350.0) -> float:
    """White-noise variance from the spectrum above f_min, where the vehicle has no content.

    For white noise of variance s^2 an unnormalised DFT has E|X_f|^2 = n s^2 at every bin.
    """
    x = np.asarray(signal, float)
    x = x - x.mean()
    n = x.size
    if n < 16:
        return float(np.var(x))
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(n, dt)
    band = (f >= f_min) & (f < 0.5 / dt * 0.98)
    if not np.any(band):
        return float(np.var(x))
    return float(np.mean(np.abs(X[band]) ** 2) / n)
