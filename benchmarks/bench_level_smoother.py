"""Issue 35, item 4: the run's loaded level live (inference/level_smoother.py), through `tsma replay`
as the node runs it, on bench_run_level's cases, and its cost per phase.

Each case: field-like-7, converged two-layer truth, a 2e-3 m/s^2 sensor floor, exact odometry, the
low spectrum at the case's amplitude, half bogie (the smoother's model; the full bogie keeps the
phases' level). geometry.csv with ``geometry.smoother: lag`` is the rows the node publishes once
final (``geometry.lag_m`` behind the data); with lag_m 1e6 every row waits for the run's end (the
whole run's smoother). D1 (3-25 m) over the record less 3 m at each end, against
synthetic.loaded_level. Targets: correlation >= 0.9, error <= 0.35 of the truth's (the bound with
the start state unknown: 0.107-0.170, studies/level_bound.py). The cost: LevelSmoother.feed over
the same data in phases of 245 samples, against one phase's fit in the same process (the replay's
wall time over its phases).

Run: .venv/bin/python benchmarks/bench_level_smoother.py [--long] (about 4 minutes; --long 6 more)
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.model import irregularity as irr

# name: rail seed, amplitude, km/h, length (m), metres the recording starts after the drive
# (and, optionally, the carriage's true load over vehicle.mc's, and whether the bag carries it as
# /vehicle/load, measured to 1 %)
CASES = {
    "x0.5 rail 1": (1, 0.5, 120.0, 75.0, 0.0),
    "x0.5 rail 2": (2, 0.5, 120.0, 75.0, 0.0),
    "x0.25 rail 1": (1, 0.25, 120.0, 75.0, 0.0),
    "x1 rail 2": (2, 1.0, 120.0, 75.0, 0.0),
    "x0.5 rail 1, 80 km/h": (1, 0.5, 80.0, 75.0, 0.0),
    "x0.5 rail 1, 160 km/h": (1, 0.5, 160.0, 75.0, 0.0),
    "x0.5 rail 1, recorded from 20 m in": (1, 0.5, 120.0, 95.0, 20.0),
    "x0.5 rail 2, recorded from 20 m in": (2, 0.5, 120.0, 95.0, 20.0),
    "x0.5 rail 1, load +15 % not measured": (1, 0.5, 120.0, 75.0, 0.0, 0.15, False),
    "x0.5 rail 1, load +15 % measured": (1, 0.5, 120.0, 75.0, 0.0, 0.15, True),
}
LONG = {
    "x0.5 rail 1, 260 m": (1, 0.5, 120.0, 260.0, 0.0),
    "x0.5 rail 2, 260 m": (2, 0.5, 120.0, 260.0, 0.0),
    "x0.5 rail 1, 260 m, recorded from 20 m in": (1, 0.5, 120.0, 280.0, 20.0),
}


def _score(geo: np.ndarray, prof, level, cfg) -> tuple[float, float]:
    grid, est = geo[:, 0], geo[:, 1]
    truth = synthetic.loaded_level(prof, cfg, level, grid)
    inner = (grid > grid[0] + 3.0) & (grid < grid[-1] - 3.0)

    def band(y):
        return irr.band_passed(irr.Irregularity(grid, y))

    e, t = band(est)[inner], band(truth)[inner]
    return float(np.corrcoef(e, t)[0, 1]), float(np.std(e - t) / np.std(t))


def main() -> None:
    from tsma_ros.inference.level_smoother import LevelSmoother
    from tsma_ros.replay import replay

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/tsma-bench-level-smoother")
    ap.add_argument("--long", action="store_true")
    ap.add_argument("--only", default="", help="the cases whose name holds this")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    cfg = make_config()
    print(f"| case | live rows (lag {cfg.geometry.lag_m:g} m): D1 corr / error | lag ∞ (all final at the end) | start "
          "| smoother ms a phase | the phase's fit ms |")
    print("|---|---|---|---|---|---|")
    for name, case in {**CASES, **(LONG if args.long else {})}.items():
        if args.only not in name:
            continue
        seed, amp, speed, length, in_motion, load, measured = (*case, 0.0, False)[:7]
        prof = profiles.field_like(cfg.track, length_m=length, seed=7)
        level = irr.generate("low", float(prof.chainage[0]) - 4.0, float(prof.chainage[-1]) + 4.0, seed=seed,
                             scale=amp)
        truth_cfg = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1.0 + load)})
        d = synthetic.simulate_drive(prof, truth_cfg, speed, 0.0, 1001, irregularity=level, noise_abs=2e-3)
        if in_motion:
            d = synthetic.recorded_from(d, in_motion)
        bag = work / name.replace(" ", "_").replace(",", "").replace("%", "pc")
        mass = truth_cfg.vehicle.mc
        synthetic.write_bag(d, prof, bag, cfg.integrator.dt, measured_load=(mass, 0.01 * mass) if measured else None)
        scores, starts = [], []
        for lag in (cfg.geometry.lag_m, 1e6):
            out = work / f"{bag.name}-out-{lag:g}"
            shutil.rmtree(out, ignore_errors=True)
            s = replay(bag, out, cfg.replace(geometry={"smoother": "lag", "lag_m": lag}), solver="sleepers",
                       progress=False)
            geo = np.genfromtxt(out / "geometry.csv", delimiter=",", skip_header=1).reshape(-1, 3)
            scores.append(_score(geo, prof, level, truth_cfg))
            starts.append("; ".join(n for n in s.geometry_notes if "begun" in n) or "-")
            fit_ms = 1e3 * s.wall_s / max(s.phases, 1)
        # the smoother's own cost, phase by phase over the same data
        sm = LevelSmoother(cfg, cfg.geometry.lag_m)
        n = d.measured_acc.size
        t = time.perf_counter()
        for j in range(0, n, 245):
            sm.feed(0, d.chainage[: j + 245], np.full(min(j + 245, n), d.speed), d.measured_acc[: j + 245],
                    np.ones(min(j + 245, n), bool), cfg.integrator.dt, 2e-3, amp**2)
        sm.finish()
        ms = 1e3 * (time.perf_counter() - t) / max(1, -(-n // 245))
        (c1, e1), (c2, e2) = scores
        print(f"| {name} | {c1:.3f} / {e1:.3f} | {c2:.3f} / {e2:.3f} | {starts[0]} | {ms:.1f} | {fit_ms:.0f} |",
              flush=True)


if __name__ == "__main__":
    main()
