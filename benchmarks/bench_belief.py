"""Issue 33 item 2: the map's belief updated pass by pass, on study 4.11's track (75 m of
field-like-7, the low spectrum x0.5, converged two-layer truth, 2e-3 m/s^2 noise, loads -8 to
+30 % not given, odometry up to 1.3 m and 0.2 %), through `tsma batch` and `tsma map solve` on 2
workers, as a user runs them.

Epoch 1: six passes solved from scratch (the belief). Then, each added with its own `tsma batch`
and `tsma map solve` (the belief's update): three passes 40 days on over the unchanged track (new
seeds, loads and speeds), and three more after a new 35 % loss over 3 sleepers. Prints each
update's time, its scores against the truth beside a solve from scratch over the same passes, and
its change alerts against where the loss is.

Run: .venv/bin/python benchmarks/bench_belief.py [--work DIR] [--scratch]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from tsma_ros import evaluation, profiles, synthetic
from tsma_ros.config import make_config

DAY = 86_400 * 10**9
# passes after epoch 1: (load, speed km/h, seed, day, lost)
LATER = [(0.18, 112.0, 301, 40, False), (-0.04, 128.0, 302, 41, False), (0.27, 106.0, 303, 42, False),
         (0.10, 120.0, 304, 50, True), (-0.06, 134.0, 305, 51, True), (0.22, 102.0, 306, 52, True)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/tsma-bench-belief")
    ap.add_argument("--scratch", action="store_true", help="also solve each step's passes from scratch")
    args = ap.parse_args()
    from tsma_ros.trackmap import batch, service
    from tsma_ros.trackmap import solve as jsolve
    from tsma_ros.trackmap.store import MapStore

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    base = make_config()
    prof = profiles.field_like(base.track, length_m=75.0, seed=7)
    level = evaluation.irr_generate(prof)
    rng = np.random.default_rng(5)  # study 4.11's odometry
    offs, scales = rng.uniform(-1.3, 1.3, 9), 1.0 + rng.uniform(-0.002, 0.002, 9)
    rng2 = np.random.default_rng(11)
    offs2, scales2 = rng2.uniform(-1.3, 1.3, len(LATER)), 1.0 + rng2.uniform(-0.002, 0.002, len(LATER))
    c_loss = float(prof.chainage[int(0.6 * prof.n_sleepers)])
    k2 = prof.stiffness.copy()
    k2[np.abs(prof.chainage - c_loss) <= 1.01 * prof.sleeper_spacing] *= 0.65
    prof2 = dataclasses.replace(prof, stiffness=k2)

    def bag(name, p, load, speed, seed, day, off, sc):
        out = work / name
        if not out.exists():
            cfg = base.replace(vehicle={"mc": base.vehicle.mc * (1.0 + load)})
            d = synthetic.simulate_drive(p, cfg, speed, 0.0, seed, irregularity=level, noise_abs=2e-3)
            synthetic.write_bag(d, p, out, base.integrator.dt, t0_ns=int(synthetic.T0_NS + day * DAY),
                                odometry=(float(off), float(sc)))
        return out

    first = [bag(f"e1-{i}", prof, evaluation.JOINT_LOADS[i], evaluation.JOINT_SPEEDS[i], 100 + i, i, offs[i],
                 scales[i]) for i in range(6)]
    later = [bag(f"later-{j}", prof2 if lost else prof, ld, sp, seed, day, offs2[j], scales2[j])
             for j, (ld, sp, seed, day, lost) in enumerate(LATER)]

    def scores(store, sid, truth):
        rows = store.solution_rows(sid)
        return evaluation._profile_scores(rows[:, 0], rows[:, 1], rows[:, 2], prof.chainage, truth)

    db = work / "map.sqlite"
    for f in work.glob("map.sqlite*"):
        f.unlink()
    t = time.perf_counter()
    batch.run([str(b) for b in first], str(db), "T", workers=2, progress=False)
    t_b = time.perf_counter() - t
    store = MapStore(db)
    t = time.perf_counter()
    ms = jsolve.solve_map(store, "T", workers=2)
    t_s = time.perf_counter() - t
    sc = scores(store, ms.solution_id, prof.stiffness)
    print(f"epoch 1, six passes from scratch: batch {t_b:.0f} s + solve {t_s:.0f} s; {100 * sc['rel']:.2f} % per "
          f"sleeper, {100 * sc['rel3']:.2f} % as 3-sleeper means, +-1 sigma {100 * sc['cov1']:.0f} %", flush=True)
    for j, b in enumerate(later):
        lost = LATER[j][4]
        truth = k2 if lost else prof.stiffness
        t = time.perf_counter()
        batch.run([str(b)], str(db), "T", workers=1, progress=False)
        t_b = time.perf_counter() - t
        t = time.perf_counter()
        ms = jsolve.solve_map(store, "T", workers=2)
        t_s = time.perf_counter() - t
        if ms.solution_id is None:
            print(f"pass {6 + j + 1}: not added ({ms.left_out})", flush=True)
            continue
        sc = scores(store, ms.solution_id, truth)
        alerts = service.refresh_alerts(store, "T", prof.sleeper_spacing)
        changes = [(round(a["chainage_m"], 2), a["kind"], round(a["change_fraction"], 3), round(a["z"], 1))
                   for a in alerts if a["kind"] != "soft_spot"]
        p = ms.summary["passes"][0] if ms.summary.get("passes") else {}
        changes.append(("z_max", p.get("innovation_z_max")))
        print(f"pass {6 + j + 1} ({'after the loss' if lost else 'unchanged'}, load {100 * LATER[j][0]:+.0f} %, "
              f"read {100 * p.get('load', float('nan')):+.1f} %): batch {t_b:.0f} s + update {t_s:.0f} s; "
              f"{100 * sc['rel']:.2f} % per sleeper, {100 * sc['rel3']:.2f} % as 3-sleeper means, +-1 sigma "
              f"{100 * sc['cov1']:.0f} %; changes {changes} (the loss at {c_loss:.2f} m)", flush=True)
        if args.scratch:
            t = time.perf_counter()
            ref = jsolve.solve_map(store, "T", workers=2, since="2000-01-01")
            sc_r = scores(store, ref.solution_id, truth)
            print(f"    from scratch over the same {len(ref.used)} passes: {time.perf_counter() - t:.0f} s; "
                  f"{100 * sc_r['rel']:.2f} % per sleeper, {100 * sc_r['rel3']:.2f} %, +-1 sigma "
                  f"{100 * sc_r['cov1']:.0f} %", flush=True)
    print(json.dumps({"left_out": ms.left_out}))
    store.close()


if __name__ == "__main__":
    main()
