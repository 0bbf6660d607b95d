"""Issue 35: one pass's loaded level solved along the run (trackmap/run_level.py), on several rails,
loads, speeds, lengths and vehicles, with three settings of the solve in the same process: the
run's own (the whole run one segment, undamped, five level nodes a sleeper bay: run_level.RUN_*),
the same cut into the map's 120 m segments, and the map's (120 m segments, Levenberg's damping from
solve.LM_START, ten nodes a bay).

Each case: field-like-7, 75 m unless named (``--long`` adds 260 m runs), 120 km/h unless named,
the low spectrum (its amplitude and rail seed), the converged two-layer truth, a 2e-3 m/s^2
sensor floor, exact odometry, the carriage's load not given. The D1 band (3-25 m,
model/irregularity.band_passed) over the record less 3 m at each end, against
synthetic.loaded_level; the +-1 sigma and +-2 sigma coverage of the D1 level from the
run's posterior (RunLevel.covariance of the band-passed level). The issue's targets: D1
correlation >= 0.9, error <= 0.35 of the truth's (the bound: 0.107-0.170 by two routes,
studies/level_bound.py).

Run: .venv/bin/python benchmarks/bench_run_level.py [--long] [--work DIR] [--only NAME ...]
(about 5 minutes; --long about 15 more)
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

# name: rail seed, the spectrum's amplitude, the carriage's true load, vehicle model, sensor_x (m),
# km/h, the track's length (m), metres the recording starts after the drive (the vehicle in motion)
CASES = {
    "x0.5 rail 1": (1, 0.5, 0.0, "half_bogie", 0.0, 120.0, 75.0, 0.0),
    "x0.5 rail 2": (2, 0.5, 0.0, "half_bogie", 0.0, 120.0, 75.0, 0.0),
    "x0.5 rail 1, load +15 %": (1, 0.5, 0.15, "half_bogie", 0.0, 120.0, 75.0, 0.0),
    "x0.25 rail 1": (1, 0.25, 0.0, "half_bogie", 0.0, 120.0, 75.0, 0.0),
    "x1 rail 2": (2, 1.0, 0.0, "half_bogie", 0.0, 120.0, 75.0, 0.0),
    "x0.5 rail 1, 80 km/h": (1, 0.5, 0.0, "half_bogie", 0.0, 80.0, 75.0, 0.0),
    "x0.5 rail 1, 160 km/h": (1, 0.5, 0.0, "half_bogie", 0.0, 160.0, 75.0, 0.0),
    "x0.5 rail 1, bogie, sensor over the leading wheelset": (1, 0.5, 0.0, "bogie", 1.5, 120.0, 75.0, 0.0),
}
LONG = {
    "x0.5 rail 1, 260 m": (1, 0.5, 0.0, "half_bogie", 0.0, 120.0, 260.0, 0.0),
    "x0.5 rail 2, 260 m": (2, 0.5, 0.0, "half_bogie", 0.0, 120.0, 260.0, 0.0),
    "x0.5 rail 1, 260 m, recorded from 20 m in": (1, 0.5, 0.0, "half_bogie", 0.0, 120.0, 260.0, 20.0),
}


def _case(work: Path, name: str, seed: int, amp: float, load: float, model: str, sensor_x: float, speed: float,
          length: float, in_motion: float):
    from tsma_ros.replay import replay

    cfg = make_config()
    if model == "bogie":
        cfg = cfg.replace(vehicle={"model": "bogie", "sensor_x": sensor_x})
    truth_cfg = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1.0 + load)})
    prof = profiles.field_like(cfg.track, length_m=length, seed=7)
    level = irr.generate("low", float(prof.chainage[0]) - 4.0, float(prof.chainage[-1]) + 4.0, seed=seed, scale=amp)
    d = synthetic.simulate_drive(prof, truth_cfg, speed, 0.0, 1001, irregularity=level, noise_abs=2e-3)
    if in_motion:
        d = synthetic.recorded_from(d, in_motion)
    bag = work / name.replace(" ", "_").replace(",", "").replace("%", "pc")
    synthetic.write_bag(d, prof, bag, cfg.integrator.dt)
    out = work / f"{bag.name}-out"
    shutil.rmtree(out, ignore_errors=True)  # a run before this one left its outputs
    s = replay(bag, out, cfg.replace(geometry={"smoother": "phase"}), solver="sleepers",
               progress=False)
    # the amplitude^2 the phases read: what the smoother's prior is given live
    return s.pass_data, prof, level, truth_cfg, s.level_q


def _score(rl, prof, level, truth_cfg) -> dict:
    c, y = rl.chainage, rl.level
    inner = (c > c[0] + 3.0) & (c < c[-1] - 3.0)

    def band(v):
        return irr.band_passed(irr.Irregularity(c, v))

    e, t = band(y), band(synthetic.loaded_level(prof, truth_cfg, level, c))
    B = np.column_stack([band(u) for u in np.eye(c.size)])  # the band-pass as a matrix: D1 = B @ level
    sd = np.sqrt(np.maximum(np.diag(rl.covariance(B[inner].T)), 0.0))
    err = (e - t)[inner]
    return {"corr": float(np.corrcoef(e[inner], t[inner])[0, 1]), "err": float(np.std(err) / np.std(t[inner])),
            "cover1": float(np.mean(np.abs(err) < sd)), "cover2": float(np.mean(np.abs(err) < 2 * sd)),
            "sd_over_err": float(np.mean(sd) / np.sqrt(np.mean(err**2))), "z2": float(np.mean((err / sd) ** 2))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/tsma-bench-run-level")
    ap.add_argument("--only", nargs="*", default=None, help="case names (default: all)")
    ap.add_argument("--long", action="store_true", help="also the 260 m runs")
    ap.add_argument("--kalman-only", action="store_true",
                    help="only the Kalman smoother over the whole run (inference/level_smoother.py)")
    args = ap.parse_args()
    from tsma_ros.inference import level_smoother
    from tsma_ros.trackmap import run_level
    from tsma_ros.trackmap import solve as jsolve

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    print("| case | solved with | D1 corr | D1 error / truth's | +-1 sigma | +-2 sigma | sigma / error | load read "
          "(truth) | time |")
    print("|---|---|---|---|---|---|---|---|---|")
    pooled: dict[str, list[float]] = {}
    for name, spec in {**CASES, **(LONG if args.long or args.only else {})}.items():
        if args.only and name not in args.only:
            continue
        pd, prof, level, truth_cfg, q_read = _case(work, name, *spec)
        ten, seg = jsolve.joint.LEVEL_PER_BAY, jsolve.joint.SEGMENT_M
        # the Kalman smoother on the vehicle above its wheelset, over the whole run, at the amplitude
        # the phases read (the half bogie only: its model has one wheelset)
        if spec[3] == "half_bogie":
            label = "the Kalman smoother, whole run"
            run = pd.runs[0]
            t = time.perf_counter()
            rl = level_smoother.smooth_run(jsolve.joint.pass_config(pd), run.chainage, run.acc, run.valid, run.dt,
                                           pd.noise_sd, q_read)
            wall = time.perf_counter() - t
            s = _score(rl, prof, level, truth_cfg)
            pooled.setdefault(label, []).append(s["z2"])
            print(f"| {name} | {label} | {s['corr']:.3f} | {s['err']:.3f} | {100 * s['cover1']:.0f} % | "
                  f"{100 * s['cover2']:.0f} % | {s['sd_over_err']:.2f} | - | {wall:.1f} s |", flush=True)
        if args.kalman_only:
            continue
        for label, damping, per_bay, segment_m in (
                ("the run's: one segment, undamped, 5 nodes a bay", run_level.RUN_DAMPING, run_level.RUN_PER_BAY,
                 run_level.RUN_SEGMENT_M),
                (f"{seg:g} m segments, undamped, 5 nodes a bay", run_level.RUN_DAMPING, run_level.RUN_PER_BAY, seg),
                (f"the map's: {seg:g} m segments, damped from {jsolve.LM_START:g}, {ten} nodes a bay",
                 (jsolve.LM_START, jsolve.LM_FLOOR), ten, seg)):
            t = time.perf_counter()
            rl = run_level.solve_run(pd, damping=damping, per_bay=per_bay, segment_m=segment_m)
            wall = time.perf_counter() - t
            s = _score(rl, prof, level, truth_cfg)
            pooled.setdefault(label, []).append(s["z2"])
            print(f"| {name} | {label} | {s['corr']:.3f} | {s['err']:.3f} | {100 * s['cover1']:.0f} % | "
                  f"{100 * s['cover2']:.0f} % | {s['sd_over_err']:.2f} | "
                  f"{100 * rl.load:+.1f} +- {100 * rl.load_sd:.1f} % "
                  f"({100 * spec[2]:+.0f} %) | {wall:.1f} s |", flush=True)
    # a record's D1 errors are correlated over tens of metres (a few independent values a case), so
    # one case's coverage is all or little; pooled over the cases, the error's RMS over the sigma
    # is 1 where the sigma says what the data tell
    print()
    for label, z2 in pooled.items():
        print(f"{label}: D1 error / sigma, RMS over the {len(z2)} cases: {float(np.sqrt(np.mean(z2))):.2f}")


if __name__ == "__main__":
    main()
