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


def noise_variance(signal: np.ndarray, dt: float, f_min: float = 350.0, taper: bool = True) -> float:
    """White-noise variance from the spectrum above f_min, where the vehicle has no content.

    With taper (the default) the window is Hann-tapered: an untapered (boxcar) window of a few
    hundred samples leaks the strong low-frequency response into the high band through its 1/f
    sidelobes, and reports noise where there is none (about 1 % of the signal's RMS on a noiseless
    drive at 120 km/h, +17 % in sigma at 3 % noise). taper=False keeps that boxcar estimate: the
    CE path's thresholds (ce.feature_significance, ce.retry_factor) were set in its units, where the
    leakage acts as an allowance for model error, and its accuracy is guarded against it.
    For white noise of variance s^2, E|X_f|^2 = s^2 * sum(w^2) at every bin of the tapered DFT.
    """
    x = np.asarray(signal, float)
    n = x.size
    if n < 16:
        return float(np.var(x))
    if taper:
        t = np.arange(n)
        x = x - np.polyval(np.polyfit(t, x, 1), t)
        w = np.hanning(n)
    else:
        x = x - x.mean()
        w = np.ones(n)
    X = np.fft.rfft(x * w)
    f = np.fft.rfftfreq(n, dt)
    band = (f >= f_min) & (f < 0.5 / dt * 0.98)
    if not np.any(band):
        return float(np.var(x))
    return float(np.mean(np.abs(X[band]) ** 2) / np.sum(w**2))
