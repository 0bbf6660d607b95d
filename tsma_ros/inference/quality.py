"""Track geometry graded as railways grade a recording car's: the longitudinal level per segment.

The measures are those of EN 13848-5 ("Railway applications - Track - Track geometry quality -
Part 5: Geometric quality levels - Plain line, switches and crossings") and EN 13848-6 ("... Part
6: Characterisation of track geometry quality"): the level band-passed to D1 (3-25 m) and D2
(25-70 m), and over each segment its standard deviation and its largest isolated defect, the
largest deviation from the segment's mean (mean to peak), with its chainage. The standard's alert
limits are not ours to copy: these are measurements, each with its sigma, not grades.

Segments are fixed on the chainage (multiples of ``segment_m``), so that passes grade the same
segments. A run that covers too little of a segment for a band gives the share it covers and says
so: a standard deviation needs MIN_WAVES of the band's longest wavelength (50 m for D1, 140 m for
D2), never a few metres.

Each measure's sigma is linearised: it is a function of the level, whose posterior covariance the
caller gives as ``covariance(G)`` for linear functionals G of the level on its grid
(trackmap/run_level.RunLevel.covariance). The filter is zero-phase and, away from the record's
ends, symmetric, so its transpose is taken as itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..model.irregularity import D1_M, D2_M, Irregularity, band_passed

BANDS = {"D1": D1_M, "D2": D2_M}
MIN_WAVES = 2.0  # a segment's standard deviation needs this many of the band's longest wavelength
EDGE_M = 3.0  # the run's first and last metres: the filter's ends, left out of every measure
COLUMNS = ("segment_start_m", "segment_end_m", "band", "covered_m", "std_m", "std_sd_m", "peak_m", "peak_sd_m",
           "peak_at_m", "note")


@dataclass
class Grade:
    """One segment's measures in one band (NaN where the run cannot give them, with ``note``)."""

    start_m: float
    end_m: float
    band: str
    covered_m: float
    std: float = float("nan")
    std_sd: float = float("nan")
    peak: float = float("nan")  # signed, m, positive down
    peak_sd: float = float("nan")
    peak_at_m: float = float("nan")
    note: str = ""

    def row(self) -> list:
        return [self.start_m, self.end_m, self.band, round(self.covered_m, 3), self.std, self.std_sd, self.peak,
                self.peak_sd, self.peak_at_m, self.note]

    def as_dict(self) -> dict:
        """quality.csv's row by its column names (the map's pass data, the report)."""
        return dict(zip(COLUMNS, self.row(), strict=True))


def csv_row(g: Grade) -> list[str]:
    """quality.csv's row: SI units, an empty field where the run cannot give a measure (as the
    other CSVs leave a NaN)."""
    return ["" if isinstance(v, float) and not math.isfinite(v) else (f"{v:.6g}" if isinstance(v, float) else str(v))
            for v in g.row()]


def grade(c: np.ndarray, level: np.ndarray, covariance: Callable[[np.ndarray], np.ndarray] | None,
          segment_m: float = 200.0, bands: tuple[str, ...] = ("D1", "D2")) -> list[Grade]:
    """The measures of a level (c uniform, m; level m positive down) per segment and band."""
    out: list[Grade] = []
    if c.size < 8:
        return out
    usable = (c >= c[0] + EDGE_M) & (c <= c[-1] - EDGE_M)
    step = float(np.median(np.diff(c)))
    first = math.floor(float(c[0]) / segment_m)
    last = math.floor(float(c[-1]) / segment_m)
    for name in bands:
        band = BANDS[name]
        f = band_passed(Irregularity(c, level), band)
        need = MIN_WAVES * band[1]
        for s in range(first, last + 1):
            a, b = s * segment_m, (s + 1) * segment_m
            m = usable & (c >= a) & (c < b)
            covered = float(np.count_nonzero(m)) * step
            g = Grade(a, b, name, covered)
            if covered < need:
                g.note = (f"covers {covered:.0f} m of {segment_m:g} m: too short for a {name} standard deviation "
                          f"(needs {need:.0f} m)")
                out.append(g)
                continue
            idx = np.flatnonzero(m)
            y = f[idx] - float(np.mean(f[idx]))
            g.std = float(np.sqrt(np.mean(y**2)))
            j = int(np.argmax(np.abs(y)))
            g.peak, g.peak_at_m = float(y[j]), float(c[idx[j]])
            if covered < segment_m - step:
                g.note = f"covers {covered:.0f} m of {segment_m:g} m"
            if covariance is not None:
                # d std = y . d(y) / (N std), d peak = d(y_j) - mean(d y): functionals of the
                # filtered level, B^T taken as B (zero-phase, symmetric in the interior)
                w_std = np.zeros(c.size)
                w_std[idx] = y / (idx.size * g.std)
                w_peak = np.zeros(c.size)
                w_peak[idx] = -1.0 / idx.size
                w_peak[idx[j]] += 1.0
                # the runner-up: the largest deviation half the band's longest wavelength or more
                # from the peak (another defect, not the peak's own flank)
                far = np.abs(c[idx] - g.peak_at_m) >= band[1] / 2.0
                k = int(np.flatnonzero(far)[np.argmax(np.abs(y[far]))]) if far.any() else -1
                w_diff = np.zeros(c.size)
                if k >= 0:  # d(|y_j| - |y_k|), the means' parts cancel
                    w_diff[idx[j]] += math.copysign(1.0, y[j])
                    w_diff[idx[k]] -= math.copysign(1.0, y[k])
                G = np.column_stack([band_passed(Irregularity(c, w), band) for w in (w_std, w_peak, w_diff)])
                C = covariance(G)
                g.std_sd, g.peak_sd = (float(math.sqrt(max(C[i, i], 0.0))) for i in range(2))
                if k >= 0 and abs(y[j]) - abs(y[k]) < 2.0 * math.sqrt(max(C[2, 2], 0.0)):
                    # which of two is the largest the data do not tell: say so, and where the other is
                    tie = (f"the largest isolated defect is not told from the one at {float(c[idx[k]]):.2f} m "
                           f"({1e3 * y[j]:+.2f} mm against {1e3 * y[k]:+.2f} mm: within 2 sigma)")
                    g.note = f"{g.note}; {tie}" if g.note else tie
            out.append(g)
    return out
