"""Evaluation study 4.10 (issues 25 and 35): uneven rail, one pass.

field-like-7 (75 m) on the low spectrum at a quarter, half and its full amplitude (two rail seeds
each), converged two-layer truth, an accelerometer noise floor of 2e-3 m/s^2 RMS, 120 km/h,
`--solver sleepers` (and `ce` at x0.5) with `track.irregularity: auto`, the product's defaults
otherwise (the half bogie; the run's level by the Kalman smoother over the whole run). Scored: the
support (relative RMS per sleeper and as 3-sleeper means, +-1 and +-2 sigma coverage, soft-spot
alerts away from the profile's features) and geometry.csv against the truth's loaded level in
EN 13848's D1 band (correlation, error std over the truth's, the standard deviation over the record
against the truth's, where the largest isolated defect is against the truth's: quality.py's
measures on the record's 200 m segment). The bound beside the support is the linearised one filed
with issue 25 (the rail's level with the spectrum's prior, everything else known, noise 1.4e-3
m/s^2); beside the level, studies/level_bound.py's (one pass, the start state and the load unknown).

Targets at x0.5: the support's +-1 sigma 50-90 %, +-2 sigma >= 85 %, no soft spot away from a
feature; the level's D1 correlation >= 0.9, error <= 0.35 of the truth's, standard deviation within
10 % of the truth's, largest isolated defect within 1 m of the truth's; ce's +-1 sigma >= 50 %.

Run: ``tsma evaluate --study 4.10`` (about 4 minutes on two cores).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import profiles, synthetic
from ..config import Config, make_config
from ..inference import quality
from ..model import irregularity as irr

# issue 25's bound: the support's relative sigma per sleeper and as 3-sleeper means, by amplitude
SUPPORT_BOUND = {0.25: (0.29, 0.23), 0.5: (0.45, 0.30), 1.0: (0.64, 0.37)}
LEVEL_BOUND = 0.107  # studies/level_bound.py: one pass's loaded level, D1 error over the truth's
SCALES = (0.25, 0.5, 1.0)
SOFT_SPOT = 0.7  # a soft spot: the support below 0.7 of its surroundings (trackmap/fusion.py)


def _level_grades(c: np.ndarray, level: np.ndarray, segment_m: float) -> quality.Grade | None:
    """The record's D1 grade on its one segment (None where the record covers none)."""
    gs = [g for g in quality.grade(c, level, None, segment_m, ("D1",)) if np.isfinite(g.std)]
    return gs[0] if gs else None


def _row(prof: profiles.Profile, level: irr.Irregularity, bag: Path, cfg: Config, solver: str, scale: float,
         rail_seed: int) -> dict:
    """One replay, scored."""
    from ..evaluation import _level_scores, _profile_scores
    from ..replay import replay
    from ..trackmap.fusion import soft_spot_zones

    out = bag.with_name(f"{bag.name}-{solver}-out")
    summary = replay(bag, out, cfg, solver=solver, progress=False)
    data = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
    c, k, sd = (np.atleast_1d(data[n]) for n in ("chainage_m", "stiffness_n_per_m", "stddev_n_per_m"))
    spots = soft_spot_zones(k, sd, SOFT_SPOT)
    real = [f.chainage_m for f in prof.features if f.size < 0]
    false = [float(c[j]) for _, _, j, _, _ in spots
             if not any(abs(c[j] - r) <= 2 * prof.sleeper_spacing for r in real)]
    geo = np.genfromtxt(out / "geometry.csv", delimiter=",", names=True)
    gc, gl = np.atleast_1d(geo["chainage_m"]), np.atleast_1d(geo["level_m"])
    truth = synthetic.loaded_level(prof, cfg, level, gc)
    inner = (gc > gc[0] + quality.EDGE_M) & (gc < gc[-1] - quality.EDGE_M)
    scores = _profile_scores(c, k, sd, prof.chainage, prof.stiffness)
    del scores["sleepers"]
    mine, true = (_level_grades(gc, y, cfg.geometry.segment_m) for y in (gl, truth))
    graded = {}
    if mine is not None and true is not None:
        graded = {"std_ratio": mine.std / true.std, "peak_off_m": mine.peak_at_m - true.peak_at_m,
                  "peak_ratio": mine.peak / true.peak}
    return {"solver": solver, "scale": scale, "seed": rail_seed, **scores, "false_spots": false,
            **_level_scores(gc, gl, truth, inner), **graded, "rtf": summary.rtf}


def run(work: Path, quick: bool = False) -> list[dict]:
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=60.0 if quick else 75.0, seed=7)
    rows = []
    for scale in ((0.5,) if quick else SCALES):
        for rail_seed in ((1,) if quick else (1, 2)):
            lo, hi = float(prof.chainage[0]) - 2.0, float(prof.chainage[-1]) + 2.0
            level = irr.generate("low", lo, hi, seed=rail_seed, scale=scale)
            drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 1000 + rail_seed, irregularity=level,
                                             noise_abs=2e-3)
            bag = work / f"uneven-{scale:g}-{rail_seed}"
            synthetic.write_bag(drive, prof, bag, cfg.integrator.dt)
            for solver in ("sleepers", "ce") if scale == 0.5 else ("sleepers",):
                rows.append(_row(prof, level, bag, cfg, solver, scale, rail_seed))
    return rows


def markdown(rows: list[dict]) -> str:
    if not rows:
        return ""
    lines = ["", "## Study 4.10: uneven rail, one pass (issues 25 and 35)", "",
             " ".join(__doc__.split("\n\n")[1].split()), "", " ".join(__doc__.split("\n\n")[2].split()), "",
             "| solver | amplitude | rail seed | support per sleeper (bound) | 3-sleeper means (bound) | ±1σ | ±2σ | "
             "median σ | false soft spots | D1 truth's std (mm) | level D1 corr | D1 error / truth's (bound) | "
             "D1 std / truth's | largest defect: off (m), its size / truth's | RTF |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b1, b3 = SUPPORT_BOUND.get(r["scale"], (float("nan"), float("nan")))
        spots = ", ".join(f"{x:.2f} m" for x in r["false_spots"]) or "none"
        peak = f"{r['peak_off_m']:+.2f}, {r['peak_ratio']:.2f}" if "peak_off_m" in r else "–"
        ratio = f"{r['std_ratio']:.2f}" if "std_ratio" in r else "–"
        lines.append(f"| {r['solver']} | x{r['scale']:g} | {r['seed']} | {100 * r['rel']:.0f} % ({100 * b1:.0f} %) | "
                     f"{100 * r['rel3']:.0f} % ({100 * b3:.0f} %) | {100 * r['cov1']:.0f} % | "
                     f"{100 * r['cov2']:.0f} % | {100 * r['sd']:.0f} % | {spots} | {r['d1_mm']:.2f} | "
                     f"{r['corr']:.3f} | {r['err']:.3f} ({LEVEL_BOUND:.3f}) | {ratio} | {peak} | {r['rtf']:.2f} |")
    return "\n".join(lines) + "\n"
