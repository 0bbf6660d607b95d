"""Issue 34: the map as a train's prior, on study 4.11's track (benchmarks/map_case.py).

Epoch 1's six passes are solved from scratch into the map (`tsma batch`, `tsma map solve`), its
prior exported (`tsma map export --prior`), and each later pass replayed against it alone
(`tsma replay --solver sleepers --map-prior`, the node's pipeline): three over the unchanged track,
three after a new 35 % loss over 3 sleepers. Prints, per pass: its change alerts against where the
loss is, its per-sleeper stiffness against the truth beside the map's own error, its +-1 sigma
coverage, and its real-time factor.

Run: .venv/bin/python benchmarks/bench_map_prior.py [--work DIR]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
from map_case import LATER, build

from tsma_ros import evaluation
from tsma_ros.config import make_config
from tsma_ros.replay import replay


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/tsma-bench-map-prior")
    ap.add_argument("--only", type=int, nargs="*", help="replay only these later passes (0-5)")
    args = ap.parse_args()
    from tsma_ros.trackmap import batch, prior
    from tsma_ros.trackmap import solve as jsolve
    from tsma_ros.trackmap.store import MapStore

    case = build(Path(args.work))
    prof = case.prof
    db = case.work / "map.sqlite"
    route = case.work / "route.npz"
    if not route.exists():
        for f in case.work.glob("map.sqlite*"):
            f.unlink()
        t = time.perf_counter()
        batch.run([str(b) for b in case.first], str(db), "T", workers=2, progress=False)
        t_b = time.perf_counter() - t
        store = MapStore(db)
        t = time.perf_counter()
        jsolve.solve_map(store, "T", workers=2)
        print(f"epoch 1, six passes: batch {t_b:.0f} s + solve {time.perf_counter() - t:.0f} s", flush=True)
        prior.export(store, "T", prof.sleeper_spacing).save(route)
        store.close()
    mp = prior.load(route)
    own = evaluation._profile_scores(mp.sleeper_chainage_m, np.exp(mp.ln_k), np.exp(mp.ln_k) * mp.ln_k_std,
                                     prof.chainage, prof.stiffness)
    print(f"the map (six passes): {100 * own['rel']:.2f} % per sleeper, +-1 sigma {100 * own['cov1']:.0f} %; "
          f"median sigma {100 * own['sd']:.2f} %; the loss's middle sleeper at {case.c_loss:.2f} m", flush=True)
    cfg = make_config()
    for j, bag in enumerate(case.later):
        if args.only and j not in args.only:
            continue
        load, speed, _, _, lost = LATER[j]
        off, sc = case.odometry[j]
        truth = case.prof2 if lost else prof
        out = case.work / f"replay-{j}"
        shutil.rmtree(out, ignore_errors=True)
        s = replay(bag, out, cfg, solver="sleepers", map_prior=route, progress=False)
        p = np.genfromtxt(out / "profile.csv", delimiter=",", skip_header=1, ndmin=2)
        ok = np.isfinite(p[:, 1])
        c_truth = p[ok, 0] * sc + off
        inside = (c_truth > prof.chainage[2]) & (c_truth < prof.chainage[-3])
        sc_p = evaluation._profile_scores(c_truth[inside], p[ok, 1][inside], p[ok, 2][inside], truth.chainage,
                                          truth.stiffness)
        a = np.genfromtxt(out / "alerts.csv", delimiter=",", skip_header=1, ndmin=2)
        alerts = [f"{r[0]:.2f} m ({100 * r[2]:+.0f} %, z {r[3]:+.1f})" for r in a] if a.size else []
        print(f"pass {j} ({'after the loss' if lost else 'unchanged'}, load {100 * load:+.0f} %, {speed:.0f} km/h): "
              f"{100 * sc_p['rel']:.2f} % per sleeper ({sc_p['rel'] / own['rel']:.2f}x the map's), +-1 sigma "
              f"{100 * sc_p['cov1']:.0f} %; RTF {s.rtf:.2f}; alerts: {', '.join(alerts) or 'none'}", flush=True)


if __name__ == "__main__":
    main()
