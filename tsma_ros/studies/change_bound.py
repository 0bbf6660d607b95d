"""The limit before the target (issue 34, item 6): given the map's posterior from six passes, what
does one more pass tell about a change of the support?

Seven passes over a 30 m window of uniform 60 MN/m support on the two-layer track, on a rail level
drawn from the low spectrum at half its amplitude, at 100-140 km/h with carriage loads -8 to +30 %
(not given), each seen by an accelerometer with a 2e-3 m/s^2 floor. The map is the prior and the
first six passes' normal equations, each pass's load, odometry and start state eliminated
(trackmap/bound.py, linearised at the truth); the seventh is the new pass. The result: the z of a
35 % loss over 1, 3 and 5 sleepers in the window's middle; the smallest loss found at 95 % with at
most one false alert per 100 km (zones of 1-5 sleepers at every sleeper, both signs); the
per-sleeper sigma of ln k from the map, and from the map and the new pass together; the same
without the map (the prior alone: the one-pass problem). About 10 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import make_config
from ..trackmap import bound

SPEEDS = (100.0, 140.0, 116.0, 124.0, 108.0, 132.0, 120.0)
LOADS = (-0.08, 0.30, 0.05, 0.20, -0.02, 0.12, 0.10)
SIGMA = 2e-3
Q = 0.5**2  # the low spectrum at half its amplitude
X0, X1 = 10.0, 40.0
WIDTHS = (1, 3, 5)


@dataclass
class Row:
    case: str
    bounds: list[bound.ChangeBound]
    sd_before: float  # median per-sleeper sigma of ln k over the window's middle 21 sleepers
    sd_after: float
    sd3: float  # sigma of a 3-sleeper mean of ln k in the window's middle, before the new pass


def compute() -> list[Row]:
    lp = bound.linearised_passes(make_config(), SPEEDS, LOADS, X0, X1, SIGMA, Q)
    frame, prior, F = lp.frame, lp.prior, lp.info
    centre = int(round(((X0 + X1) / 2 - frame.origin) / frame.spacing)) - frame.s_lo
    mid = slice(centre - 10, centre + 11)
    d3 = np.zeros(frame.size)
    d3[centre - 1 : centre + 2] = 1.0 / 3.0
    rows = []
    for case, H in (("the map of six passes", prior + sum(F[:6])), ("the map of two loads (-8, +30 %)",
                                                                    prior + F[0] + F[1]),
                    ("the map of one pass", prior + F[0]), ("no map (the prior alone)", prior)):
        cov0, cov1 = np.linalg.inv(H), np.linalg.inv(H + F[6])
        sd0 = np.sqrt(np.diag(cov0)[: frame.n_s])[mid]
        sd1 = np.sqrt(np.diag(cov1)[: frame.n_s])[mid]
        rows.append(Row(case, [bound.change_bound(H, F[6], frame, centre, wd, frame.spacing) for wd in WIDTHS],
                        float(np.median(sd0)), float(np.median(sd1)), math.sqrt(float(d3 @ cov0 @ d3))))
    return rows


def markdown(rows: list[Row]) -> str:
    zs = rows[0].bounds[0].z_star
    lines = ["", "## What one more pass tells against the map (issue 34: the limit first)", "",
             "The linearised bound (`tsma_ros/studies/change_bound.py`, `trackmap/bound.py`): seven passes over a 30 m "
             "window of the two-layer track (60 MN/m), the low spectrum x0.5, 100-140 km/h, loads -8 to +30 % not "
             "given, a 2e-3 m/s^2 sensor floor. The map is the prior and six passes, each pass's load, odometry and "
             "start state marginalised; the seventh pass is tested against it through its innovation, the map's "
             f"uncertainty marginalised. An alert threshold of z* = {zs:.2f} gives at most one false alert per 100 km "
             "of unchanged track (zones of 1-5 sleepers at every sleeper, both signs, Bonferroni). The bound leaves "
             "the model's own error out: measured beside it, the six-pass joint solve of study 4.11 is 1.15 % off "
             "per sleeper where this bound's sigma per sleeper of the map of six passes is the first row's; a live "
             "test must set its threshold on the model error it measures, not on this.", "",
             "| against | z of a 35 % loss: 1 / 3 / 5 sleepers | smallest loss found at 95 %: 1 / 3 / 5 sleepers | "
             "sigma of ln k per sleeper, before the pass | ... with it | sigma of a 3-sleeper mean, before |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        z = " / ".join(f"{b.z_35:.1f}" for b in r.bounds)
        m = " / ".join(f"{100 * b.smallest_loss:.1f} %" for b in r.bounds)
        lines.append(f"| {r.case} | {z} | {m} | {100 * r.sd_before:.2f} % | {100 * r.sd_after:.2f} % | "
                     f"{100 * r.sd3:.2f} % |")
    lines += ["", "Against the map one pass is no longer the one-pass problem: a loss of under 1 % is found in "
              "the ideal, where without the map a 35 % loss over 3 sleepers is under 2 sigma. What limits the "
              "live alerts is the model's error, which this bound does not hold. Not yet explained: for one "
              "pass and for two loads this computation's 3-sleeper sigma is 2 and 18 times smaller than the "
              "bound filed with issue 26 (30 % and 5.2 %, study 4.11's `JOINT_BOUND`); the pattern (one pass "
              "or two of one load cannot tell the support, two loads can) is the same.", ""]
    return "\n".join(lines)
