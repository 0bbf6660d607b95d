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

The line's own level: one pass over uneven rail does not tell it, so the published support is the
prior's level (ce.D_mean, 60 MN/m) refined. Its sigma is then right only over lines whose levels
spread as the prior says (ce.D_std over ce.D_mean, 33 %), not on one line: the x0.5 rail-1 drive is
repeated on the same profile at 40, 50, 72 and 90 MN/m (ln offsets of -0.41 to +0.41 from the
prior's mean: an RMS of 0.29 with 60), and the +-1 sigma coverage pooled over the five lines is the
test of the sigma. The sleepers solver's sigma holds the line's level (solve_sleepers.LEVEL_PRIOR);
before it did, that was 41 % pooled (+-2 sigma 79 %), 6 % on the line at 38 MN/m, and 74-89 % on
the lines at the prior's level above.

Run: ``tsma evaluate --study 4.10`` (about 7 minutes on two cores).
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
LINE_MEANS = (40.0e6, 50.0e6, 72.0e6, 90.0e6)  # the lines' levels beside the prior's 60 MN/m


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
    return {"solver": solver, "scale": scale, "seed": rail_seed, "line": float(np.mean(prof.stiffness)),
            **scores, "false_spots": false,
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
    for mean in (() if quick else LINE_MEANS):
        line = profiles.field_like(cfg.track, length_m=75.0, seed=7, mean=mean)
        level = irr.generate("low", float(line.chainage[0]) - 2.0, float(line.chainage[-1]) + 2.0, seed=1, scale=0.5)
        drive = synthetic.simulate_drive(line, cfg, 120.0, 0.0, 1001, irregularity=level, noise_abs=2e-3)
        bag = work / f"line-{mean / 1e6:g}"
        synthetic.write_bag(drive, line, bag, cfg.integrator.dt)
        for solver in ("sleepers", "ce"):
            rows.append({**_row(line, level, bag, cfg, solver, 0.5, 1), "line_level": True})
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
    for r in (r for r in rows if not r.get("line_level")):
        b1, b3 = SUPPORT_BOUND.get(r["scale"], (float("nan"), float("nan")))
        spots = ", ".join(f"{x:.2f} m" for x in r["false_spots"]) or "none"
        peak = f"{r['peak_off_m']:+.2f}, {r['peak_ratio']:.2f}" if "peak_off_m" in r else "–"
        ratio = f"{r['std_ratio']:.2f}" if "std_ratio" in r else "–"
        lines.append(f"| {r['solver']} | x{r['scale']:g} | {r['seed']} | {100 * r['rel']:.0f} % ({100 * b1:.0f} %) | "
                     f"{100 * r['rel3']:.0f} % ({100 * b3:.0f} %) | {100 * r['cov1']:.0f} % | "
                     f"{100 * r['cov2']:.0f} % | {100 * r['sd']:.0f} % | {spots} | {r['d1_mm']:.2f} | "
                     f"{r['corr']:.3f} | {r['err']:.3f} ({LEVEL_BOUND:.3f}) | {ratio} | {peak} | {r['rtf']:.2f} |")
    lines += _line_levels(rows)
    return "\n".join(lines) + "\n"


def _line_levels(rows: list[dict]) -> list[str]:
    """The x0.5 rail-1 drive on lines at other levels: each line's coverage, and pooled."""
    lines_rows = [r for r in rows if r.get("line_level") or (r["scale"] == 0.5 and r["seed"] == 1)]
    if not any(r.get("line_level") for r in lines_rows):
        return []
    out = ["", " ".join(__doc__.split("\n\n")[3].split()), "",
           "| solver | the line's mean support (MN/m) | support per sleeper | ±1σ | ±2σ | median σ |",
           "|---|---|---|---|---|---|"]
    for r in sorted(lines_rows, key=lambda r: (r["solver"], r["line"])):
        out.append(f"| {r['solver']} | {r['line'] / 1e6:.0f} | {100 * r['rel']:.0f} % | {100 * r['cov1']:.0f} % | "
                   f"{100 * r['cov2']:.0f} % | {100 * r['sd']:.0f} % |")
    for solver in sorted({r["solver"] for r in lines_rows}):
        rs = [r for r in lines_rows if r["solver"] == solver]
        c1, c2 = (100 * np.mean([r[k] for r in rs]) for k in ("cov1", "cov2"))
        out.append(f"| {solver} | pooled over the {len(rs)} lines | – | {c1:.0f} % | {c2:.0f} % | – |")
    return out
