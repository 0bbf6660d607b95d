"""Issue 33's track parameters: study 4.11's epoch 1 (six passes over 75 m of field-like-7, the low
spectrum x0.5, converged two-layer truth, 2e-3 m/s^2 noise, loads -8 to +30 % not given) with the
truth's railpad a factor off the config's, through `tsma batch` and `tsma map solve` on 2 workers.
Prints the scores against the truth and the railpad the solve read.

Run: .venv/bin/python benchmarks/bench_pad.py [--factor 0.8] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tsma_ros import evaluation, profiles, synthetic
from tsma_ros.config import make_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factor", type=float, default=0.8, help="the truth's railpad over the config's")
    ap.add_argument("--work", default="/tmp/tsma-bench-pad")
    args = ap.parse_args()
    from tsma_ros.trackmap import batch
    from tsma_ros.trackmap import solve as jsolve
    from tsma_ros.trackmap.store import MapStore

    work = Path(args.work) / f"pad-{args.factor:g}"
    work.mkdir(parents=True, exist_ok=True)
    base = make_config()
    truth = base.replace(track={"pad_stiffness": base.track.pad_stiffness * args.factor})
    prof = profiles.field_like(base.track, length_m=75.0, seed=7)
    level = evaluation.irr_generate(prof)
    rng = np.random.default_rng(5)  # study 4.11's odometry
    offs, scales = rng.uniform(-1.3, 1.3, 9), 1.0 + rng.uniform(-0.002, 0.002, 9)
    bags = []
    for i in range(6):
        out = work / f"pass-{i}"
        if not out.exists():
            c = truth.replace(vehicle={"mc": base.vehicle.mc * (1.0 + evaluation.JOINT_LOADS[i])})
            d = synthetic.simulate_drive(prof, c, evaluation.JOINT_SPEEDS[i], 0.0, 100 + i, irregularity=level,
                                         noise_abs=2e-3)
            synthetic.write_bag(d, prof, out, base.integrator.dt, t0_ns=synthetic.T0_NS + i * 86_400 * 10**9,
                                odometry=(float(offs[i]), float(scales[i])))
        bags.append(out)
    db = work / "map.sqlite"
    for f in work.glob("map.sqlite*"):
        f.unlink()
    t = time.perf_counter()
    batch.run([str(b) for b in bags], str(db), "T", workers=2, progress=False)
    t_batch = time.perf_counter() - t
    store = MapStore(db)
    t = time.perf_counter()
    ms = jsolve.solve_map(store, "T", workers=2)
    t_solve = time.perf_counter() - t
    rows = store.solution_rows(ms.solution_id)
    notes = json.loads(store.solutions("T")[-1]["summary"])["notes"]
    store.close()
    sc = evaluation._profile_scores(rows[:, 0], rows[:, 1], rows[:, 2], prof.chainage, prof.stiffness)
    print(ms.line())
    print(f"the truth's pad {args.factor:g} x the config's: per sleeper {100 * sc['rel']:.2f} %, 3-sleeper means "
          f"{100 * sc['rel3']:.2f} % (target 2), +-1 sigma {100 * sc['cov1']:.0f} % (target 50-90), +-2 sigma "
          f"{100 * sc['cov2']:.0f} %; batch {t_batch:.0f} s + solve {t_solve:.0f} s")
    print("; ".join(n for n in notes if "railpad" in n))


if __name__ == "__main__":
    main()
