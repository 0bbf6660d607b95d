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
import json
import time
from pathlib import Path

from map_case import LATER, build

from tsma_ros import evaluation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/tsma-bench-belief")
    ap.add_argument("--scratch", action="store_true", help="also solve each step's passes from scratch")
    args = ap.parse_args()
    from tsma_ros.trackmap import batch, service
    from tsma_ros.trackmap import solve as jsolve
    from tsma_ros.trackmap.store import MapStore

    case = build(Path(args.work))
    work, prof, c_loss, first, later = case.work, case.prof, case.c_loss, case.first, case.later
    k2 = case.prof2.stiffness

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
