"""Rail-top vertical irregularity: the longitudinal level the wheels ride on.

``level_m`` is positive downward (a dip in the rail top is positive), the model's axis
(CONVENTIONS.md). Random profiles follow the German track spectra (the low- and high-disturbance
spectra used for high-speed lines):

    S(Omega) = A_v Omega_c^2 / ((Omega^2 + Omega_r^2) (Omega^2 + Omega_c^2))   [m^2 / (rad/m)]

one-sided in the spatial frequency Omega (rad/m), Omega_c = 0.8246 rad/m, Omega_r = 0.0206 rad/m,
A_v = 4.032e-7 m rad (low) or 1.080e-6 m rad (high). Over the EN 13848 D1 band (wavelengths 3-25 m)
the low spectrum has a standard deviation of 0.98 mm and the high one 1.61 mm, the range of lines
in service. ``good`` is the low spectrum at half amplitude. Profiles are synthesised over
wavelengths of 0.3-70 m by random phases on an FFT grid.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

OMEGA_C = 0.8246  # rad/m
OMEGA_R = 0.0206  # rad/m
A_V = {"low": 4.032e-7, "high": 1.080e-6}  # m rad
AMPLITUDE = {"good": ("low", 0.5), "low": ("low", 1.0), "high": ("high", 1.0)}
BAND_M = (0.3, 70.0)  # wavelengths synthesised
D1_M = (3.0, 25.0)  # EN 13848 longitudinal level, band D1
D2_M = (25.0, 70.0)  # ... band D2
FILTER_ORDER = 4  # the band-pass's Butterworth order (each way: band_passed)
KINDS = ("none", "good", "low", "high")


class IrregularityError(ValueError):
    """An irregularity a user gave (a name or a CSV file) is unusable: exit status 2."""


@dataclass(frozen=True)
class Irregularity:
    chainage: np.ndarray  # m, increasing
    level: np.ndarray  # m, positive downward

    def at(self, x: np.ndarray) -> np.ndarray:
        """The level under chainages x; zero beyond the profile (smooth rail)."""
        x = np.asarray(x, dtype=float)
        if self.chainage.size == 0:
            return np.zeros_like(x)
        return np.interp(x, self.chainage, self.level, left=0.0, right=0.0)


def psd(omega: np.ndarray, spectrum: str = "low") -> np.ndarray:
    """The one-sided German spectrum at spatial frequencies omega (rad/m), m^2/(rad/m)."""
    w2 = np.asarray(omega, dtype=float) ** 2
    return A_V[spectrum] * OMEGA_C**2 / ((w2 + OMEGA_R**2) * (w2 + OMEGA_C**2))


def band_std(spectrum: str, band_m: tuple[float, float] = D1_M, scale: float = 1.0) -> float:
    """The spectrum's standard deviation over a band of wavelengths (m)."""
    w = np.linspace(2 * math.pi / band_m[1], 2 * math.pi / band_m[0], 20001)
    return scale * math.sqrt(float(np.trapezoid(psd(w, spectrum), w)))


def generate(kind: str, start_m: float, end_m: float, seed: int = 0, dx: float = 0.05,
             band_m: tuple[float, float] = BAND_M, scale: float | None = None) -> Irregularity:
    """A random profile of ``kind`` (good, low, high) over [start_m, end_m]; ``scale`` replaces
    the kind's amplitude (relative to its spectrum's)."""
    if kind == "none":
        return Irregularity(np.zeros(0), np.zeros(0))
    if kind not in AMPLITUDE:
        raise IrregularityError(f"unknown irregularity '{kind}' (known: {', '.join(KINDS)} or a CSV file)")
    spectrum, kind_scale = AMPLITUDE[kind]
    scale = kind_scale if scale is None else scale
    # one FFT period at least twice the longest wavelength, so the band's low end is sampled
    length = max(end_m - start_m, 2.0 * band_m[1])
    n = int(2 ** math.ceil(math.log2(length / dx + 1)))
    dw = 2 * math.pi / (n * dx)
    w = np.arange(n // 2 + 1) * dw
    rng = np.random.default_rng([seed, 1385])
    inband = (w >= 2 * math.pi / band_m[1]) & (w <= 2 * math.pi / band_m[0])
    amp = np.where(inband, np.sqrt(2.0 * psd(w, spectrum) * dw), 0.0) * scale
    spec = amp * np.exp(1j * rng.uniform(0, 2 * math.pi, w.size)) * n / 2.0
    level = np.fft.irfft(spec, n)
    x = start_m + np.arange(n) * dx
    keep = x <= end_m + dx
    return Irregularity(x[keep], level[keep])


def band_passed(irr: Irregularity, band_m: tuple[float, float] = D1_M) -> np.ndarray:
    """The level filtered to a band of wavelengths, as a recording car's processing filters it: a
    zero-phase Butterworth band-pass (order FILTER_ORDER run forward and backward), the record's
    ends padded by odd reflection over the band's longest wavelength.

    Not an FFT filter on the record: the FFT takes the record as periodic, and the jump between its
    ends (the waves longer than the band, which a bogie hardly sees and a solve leaves to its prior)
    leaks into every band. Scored so, the six-pass joint solve of study 4.11 was 0.37 of the truth
    off in D1; filtered like this, 0.016 (its bound 0.009)."""
    from scipy import signal

    x, y = irr.chainage, irr.level
    dx = float(np.median(np.diff(x)))
    grid = np.arange(x[0], x[-1] + dx / 2, dx)
    yy = np.interp(grid, x, y)
    sos = signal.butter(FILTER_ORDER, [1.0 / band_m[1], 1.0 / band_m[0]], btype="band", fs=1.0 / dx, output="sos")
    pad = min(grid.size - 1, int(round(band_m[1] / dx)))
    return np.interp(x, grid, signal.sosfiltfilt(sos, yy - yy.mean(), padtype="odd", padlen=pad))


def read_csv(path: str | Path) -> Irregularity:
    """A profile file with columns chainage_m,level_m (a recording car's, or a simulated truth)."""
    p = Path(path)
    if not p.is_file():
        raise IrregularityError(f"irregularity file not found: {p}")
    with p.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
        fields = rows[0].keys() if rows else []
    missing = [c for c in ("chainage_m", "level_m") if c not in fields]
    if missing:
        raise IrregularityError(f"{p}: missing column(s) {', '.join(missing)} (need chainage_m,level_m)")
    try:
        c = np.array([float(r["chainage_m"]) for r in rows])
        y = np.array([float(r["level_m"]) for r in rows])
    except (TypeError, ValueError):
        raise IrregularityError(f"{p}: a value is not a number") from None
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(y))):
        raise IrregularityError(f"{p}: NaN or infinite values")
    if c.size < 2:
        raise IrregularityError(f"{p}: fewer than 2 points")
    if np.any(np.diff(c) <= 0):
        i = int(np.argmax(np.diff(c) <= 0))
        raise IrregularityError(f"{p}: chainage not strictly increasing at row {i + 2} ({c[i + 1]:g} m after "
                                f"{c[i]:g} m): unsorted or duplicated")
    return Irregularity(c, y)


def resolve(spec: str, start_m: float, end_m: float, seed: int = 0) -> Irregularity:
    """``none``, ``good``, ``low``, ``high`` or a CSV path."""
    if spec in KINDS:
        return generate(spec, start_m, end_m, seed)
    if spec.endswith(".csv") or Path(spec).exists():
        return read_csv(spec)
    raise IrregularityError(f"unknown irregularity '{spec}' (known: {', '.join(KINDS)} or a CSV file)")
