"""`tsma evaluate`: the paper's Section 4 studies at a scale that runs on this machine.

Every case simulates a drive over a known profile, writes it as a bag, and replays it through the
same pipeline as `tsma replay`, then scores the inferred profile against the truth.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import profiles, synthetic
from .config import Config, make_config
from .inference import metrics
from .replay import replay

PAPER = {
    "e_rss_swedish": 52_176.0,  # N/m/m, 1.5 km of Swedish RSMV data, population 400
    "idealised_hours": 11.0,  # 140 m, population 750, Matlab
    "swedish_hours": 40.0,  # 1.5 km, population 400
}


@dataclass
class Case:
    study: str
    name: str
    profile: profiles.Profile
    noise: float = 0.03
    population: int = 100
    seed: int = 0
    vehicle_uncertainty: float = 0.0
    uncertainty_seed: int = 0
    result: dict = field(default_factory=dict)


def perturbed_vehicle(cfg: Config, level: float, seed: int) -> Config:
    """The inference model's vehicle with Gaussian relative errors on every mass, stiffness, damping."""
    if level <= 0:
        return cfg
    rng = np.random.default_rng([seed, 4242])
    v = dataclasses.asdict(cfg.vehicle)
    for key in v:
        v[key] = float(v[key] * max(0.5, 1.0 + level * rng.standard_normal()))
    return cfg.replace(vehicle=v)


def feature_errors(prof: profiles.Profile, c: np.ndarray, k: np.ndarray,
                   kinds: tuple[str, ...] = ("soft_spot", "hanging_sleeper")) -> list[tuple[str, float, float, bool]]:
    """For each soft feature inside the inferred span: (kind, chainage, location error in sleepers, found).

    The feature is found where the inferred profile's lowest sleeper within 6 sleepers of the true
    location is at least 5 % below the median of the 30 sleepers around it.
    """
    Ls = prof.sleeper_spacing
    out = []
    for f in prof.features:
        if f.kind not in kinds or not (c.min() + 3 * Ls <= f.chainage_m <= c.max() - 3 * Ls):
            continue
        near = np.abs(c - f.chainage_m) <= 6 * Ls + 1e-9
        if not near.any():
            continue
        idx = np.flatnonzero(near)
        j = idx[np.argmin(k[idx])]
        local = np.median(k[np.abs(c - f.chainage_m) <= 15 * Ls])
        found = k[j] < 0.95 * local
        out.append((f.kind, f.chainage_m, abs(c[j] - f.chainage_m) / Ls, bool(found)))
    return out


def run_case(case: Case, work: Path, base_cfg: Config) -> dict:
    cfg_true = base_cfg.replace(track={"sleeper_spacing": case.profile.sleeper_spacing,
                                       "sleeper_offset": case.profile.sleeper_offset})
    drive = synthetic.simulate_drive(case.profile, cfg_true, 120.0, case.noise, case.seed + 1000)
    bag = work / f"{case.study}-{case.name}".replace(" ", "_").replace("%", "pct")
    synthetic.write_bag(drive, case.profile, bag, cfg_true.integrator.dt)
    cfg_inf = perturbed_vehicle(cfg_true, case.vehicle_uncertainty, case.uncertainty_seed)
    cfg_inf = cfg_inf.replace(ce={"population": case.population})
    out = bag.with_name(bag.name + "-out")
    t0 = time.perf_counter()
    summary = replay(bag, out, cfg_inf, seed=case.seed, progress=False)
    wall = time.perf_counter() - t0
    data = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
    c, k = np.atleast_1d(data["chainage_m"]), np.atleast_1d(data["stiffness_n_per_m"])
    kt = np.interp(c, case.profile.chainage, case.profile.stiffness)
    feats = feature_errors(case.profile, c, k)
    res = {
        "e_rss": metrics.e_rss(kt, k, case.profile.sleeper_spacing),
        "rel_rms": metrics.relative_rms(kt, k),
        "wall_s": wall,
        "rtf": summary.rtf,
        "length_m": summary.track_m,
        "phases": f"{summary.inferred}/{summary.phases}",
        "features": feats,
        "c": c, "k": k, "kt": kt,
    }
    case.result = res
    return res


def build_cases(quick: bool, track) -> list[Case]:
    # The paper's 350 m field sections would take hours here at population 100 (most field phases
    # need CE's retries); 75 m of field-like track, five seeds, keeps the whole study near 40 min.
    field_len = 60.0 if quick else 75.0
    seeds = [0, 1] if quick else [0, 1, 2, 3, 4]
    pops = [25, 100] if quick else [25, 50, 100, 200]
    noises = [0.0, 0.10] if quick else [0.0, 0.01, 0.03, 0.05, 0.10]
    repeats = 1 if quick else 3
    cases = [Case("4.1 idealised", "idealised-140m", profiles.idealised_140m(track))]
    fl = profiles.field_like(track, length_m=field_len, seed=7)
    for s in seeds:
        cases.append(Case("4.2 field-like", f"CE seed {s}", fl, seed=s))
    for p in pops:
        cases.append(Case("4.3 population", f"population {p}", fl, population=p))
    for n in noises:
        cases.append(Case("4.4 noise", f"noise {100 * n:g}%", fl, noise=n))
    for level in (0.03, 0.06):
        for r in range(repeats):
            cases.append(Case("4.5 vehicle uncertainty", f"{100 * level:g}% repeat {r + 1}", fl,
                              vehicle_uncertainty=level, uncertainty_seed=r))
    return cases


def _plot(cases: list[Case], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4))
    first = cases[0]
    ax.plot(first.profile.chainage, first.profile.stiffness / 1e6, "k-", lw=1.4, label="true")
    for cs in cases:
        ax.plot(cs.result["c"], cs.result["k"] / 1e6, ".-", ms=2, lw=0.8, label=cs.name)
    c = first.result["c"]
    ax.set_xlim(c.min() - 3, c.max() + 3)
    ax.set_xlabel("chainage (m)")
    ax.set_ylabel("stiffness (MN/m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def evaluate(quick: bool = False, out: Path = Path("docs")) -> Path:
    from tqdm import tqdm

    base = make_config()
    cases = build_cases(quick, base.track)
    out.mkdir(parents=True, exist_ok=True)
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    t_all = time.perf_counter()
    done: dict[tuple, dict] = {}
    with tempfile.TemporaryDirectory(prefix="tsma-eval-") as tmp:
        for case in tqdm(cases, unit="case", desc="evaluate"):
            key = (case.profile.name, case.noise, case.population, case.seed, case.vehicle_uncertainty,
                   case.uncertainty_seed)
            if key in done:  # the same run serves several studies (e.g. population 100 = seed 0)
                case.result = done[key]
                continue
            done[key] = run_case(case, Path(tmp), base)
    total = time.perf_counter() - t_all
    studies: dict[str, list[Case]] = {}
    for cs in cases:
        studies.setdefault(cs.study, []).append(cs)
    for study, cs in studies.items():
        _plot(cs, figs / f"eval-{study.split()[0]}.png", study)
    md = _markdown(cases, studies, quick, total)
    path = out / "evaluation.md"
    path.write_text(md)
    print(f"wrote {path} ({len(cases)} cases, {total / 60:.1f} min)")
    return path


def _markdown(cases: list[Case], studies: dict[str, list[Case]], quick: bool, total: float) -> str:
    import os

    lines = ["# Evaluation: the paper's Section 4 studies", "",
             f"Generated by `tsma evaluate{' --quick' if quick else ''}` on this machine "
             f"({os.cpu_count()} cores) in {total / 60:.1f} min. Every case: a drive at 120 km/h simulated on the "
             "full-length beam, written as a bag, replayed through `tsma replay`'s pipeline (CE, elite 10, the "
             "paper's restart rule), scored against the truth over the inferred sleepers.", "",
             "| study | case | profile | noise | population | phases | E_RSS (N/m/m) | relative RMS | wall (s) "
             "| real-time factor |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for cs in cases:
        r = cs.result
        lines.append(f"| {cs.study} | {cs.name} | {cs.profile.name} ({r['length_m']:.0f} m inferred) | "
                     f"{100 * cs.noise:g}% | {cs.population} | {r['phases']} | {r['e_rss']:,.0f} | "
                     f"{100 * r['rel_rms']:.2f}% | {r['wall_s']:.0f} | {r['rtf']:.3f} |")
    lines += ["", "## The paper's figures beside ours", "",
              "| figure | paper | here |", "|---|---|---|"]
    ideal = studies["4.1 idealised"][0].result
    field_cases = studies["4.2 field-like"]
    lines.append(f"| E_RSS | 52,176 N/m/m (Swedish data, 1.5 km, population 400) | "
                 f"{np.mean([c.result['e_rss'] for c in field_cases]):,.0f} N/m/m (field-like, mean of "
                 f"{len(field_cases)} CE seeds, population 100) |")
    lines.append(f"| run time, idealised 140 m | 11 h (population 750, Matlab) | {ideal['wall_s'] / 60:.1f} min "
                 f"(population 100) |")
    lines.append("| run time, 1.5 km | 40 h (population 400) | "
                 f"{np.mean([c.result['wall_s'] / c.result['length_m'] for c in field_cases]) * 1500 / 3600:.2f} h "
                 "extrapolated from the field-like cases (population 100) |")
    lines += ["", "## Targets of the CE path", ""]
    feats = [(cs.name,) + f for cs in field_cases for f in cs.result["features"]]
    errs = [c.result["rel_rms"] for c in field_cases]
    lines.append(f"- idealised-140m, 3% noise, population 100: relative RMS {100 * ideal['rel_rms']:.2f}% "
                 "(target <= 1%).")
    for kind, ch, err, found in ideal["features"] + _ideal_features(studies["4.1 idealised"][0]):
        lines.append(f"  - {kind} at {ch:.1f} m: located within {err:.0f} sleeper(s), found: {found}")
    lines.append(f"- field-like, 3% noise, population 100, {len(errs)} CE seeds: relative RMS "
                 f"{', '.join(f'{100 * e:.2f}%' for e in errs)}; mean {100 * np.mean(errs):.2f}%, spread "
                 f"{100 * (max(errs) - min(errs)):.2f} points (target <= 10% each).")
    for name, kind, ch, err, found in feats:
        lines.append(f"  - {name}: {kind} at {ch:.1f} m located within {err:.0f} sleeper(s), found: {found} "
                     "(target within 2)")
    noise10 = [c for c in studies["4.4 noise"] if c.noise == 0.10]
    if noise10:
        lines.append(f"- 10% noise: relative RMS {100 * noise10[0].result['rel_rms']:.2f}% (target <= 12%).")
    unc = [c for c in studies["4.5 vehicle uncertainty"] if c.vehicle_uncertainty == 0.06]
    if unc:
        e6 = [c.result["rel_rms"] for c in unc]
        lines.append(f"- 6% vehicle property uncertainty: relative RMS mean {100 * np.mean(e6):.2f}%, "
                     f"std {100 * np.std(e6):.2f}% over {len(e6)} repeats.")
    lines += ["", "## Figures", ""]
    for study in studies:
        lines.append(f"![{study}](figures/eval-{study.split()[0]}.png)")
        lines.append("")
    return "\n".join(lines) + "\n"


def _ideal_features(case: Case) -> list[tuple[str, float, float, bool]]:
    """The idealised profile's stiff zone, located by the maximum instead of the minimum."""
    r = case.result
    out = []
    for f in case.profile.features:
        if f.kind != "stiff_zone":
            continue
        near = np.abs(r["c"] - f.chainage_m) <= 6 * case.profile.sleeper_spacing
        j = np.flatnonzero(near)[np.argmax(r["k"][near])]
        out.append((f.kind, f.chainage_m, abs(r["c"][j] - f.chainage_m) / case.profile.sleeper_spacing, True))
    return out
