"""Issue 33's line-scale case: about 600 m (1,000 sleepers) and eight passes, from scratch, as a user
runs it: `tsma batch` of the bags into a map, then `tsma map solve`, on 2 workers.

The passes: field-like (seed 7) over LENGTH m, converged two-layer truth on uneven rail (the low
spectrum at half its amplitude), an accelerometer floor of 2e-3 m/s^2, 100-140 km/h, carriage loads
-8 to +30 % (not given), odometry offsets up to 2 m and scale errors up to 0.2 %. Prints the time of
each step, the peak memory of the machine's processes, and the scores against the truth, in the
truth's frame: per sleeper and as 3-sleeper means, the +-1 sigma coverage, each soft spot and hanging
sleeper against the nearest alert, the level's D1 correlation.

Run: .venv/bin/python benchmarks/bench_line.py [--length 600] [--passes 8] [--work DIR]
(the bags are kept in DIR and reused).
"""

from __future__ import annotations

import argparse
import pickle
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from tsma_ros import evaluation, profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.model import irregularity as irr

SPEEDS = (100.0, 140.0, 116.0, 124.0, 108.0, 132.0, 104.0, 136.0,
          120.0, 112.0, 128.0, 120.0, 100.0, 140.0, 110.0, 130.0)
LOADS = (-0.08, 0.30, 0.05, 0.20, -0.02, 0.12, 0.25, -0.05, 0.10, 0.0, 0.15, -0.08, 0.28, 0.03, 0.18, -0.04)


LOSS_AT = 0.55  # the new loss (issue 33: 35 % over 3 sleepers) after the first passes, at this share of the track
LOSS_DAY = 30


def lost(prof):
    """The profile after a new 35 % loss over 3 sleepers at LOSS_AT of its length."""
    import dataclasses

    c = float(prof.chainage[int(LOSS_AT * prof.n_sleepers)])
    k = prof.stiffness.copy()
    k[np.abs(prof.chainage - c) <= 1.01 * prof.sleeper_spacing] *= 0.65
    return dataclasses.replace(prof, stiffness=k), c


def make_bags(work: Path, length: float, n: int, only: int | None = None, first_lost: int | None = None) -> tuple:
    """The passes' bags (kept in work); from pass ``first_lost`` on, over the track after the loss."""
    cfg = make_config()
    truth = work / "truth.pkl"
    if truth.exists():
        prof, level, offs, scales = pickle.loads(truth.read_bytes())
    else:
        prof = profiles.field_like(cfg.track, length_m=length, seed=7)
        level = irr.generate("low", float(prof.chainage[0]) - 4.0, float(prof.chainage[-1]) + 4.0, seed=1, scale=0.5)
        rng = np.random.default_rng(33)
        offs, scales = rng.uniform(-2.0, 2.0, 16), 1.0 + rng.uniform(-0.002, 0.002, 16)
        truth.write_bytes(pickle.dumps((prof, level, offs, scales)))
    bags = []
    for i in range(n):
        after = first_lost is not None and i >= first_lost
        out = work / (f"pass-{i}" + ("-lost" if after else ""))
        if not out.exists() and only in (None, i):
            t = time.perf_counter()
            c = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1.0 + LOADS[i])})
            p = lost(prof)[0] if after else prof
            d = synthetic.simulate_drive(p, c, SPEEDS[i], 0.0, 100 + i, irregularity=level, noise_abs=2e-3)
            day = i + (LOSS_DAY if after else 0)
            synthetic.write_bag(d, p, out, cfg.integrator.dt, t0_ns=synthetic.T0_NS + day * 86_400 * 10**9,
                                odometry=(float(offs[i]), float(scales[i])))
            print(f"pass {i}: {SPEEDS[i]:.0f} km/h, load {100 * LOADS[i]:+.0f} %, odometry {offs[i]:+.2f} m "
                  f"and {1e2 * (scales[i] - 1):+.3f} %: simulated in {time.perf_counter() - t:.0f} s", flush=True)
        bags.append(out)
    return prof, level, offs[:n], scales[:n], bags


class PeakMemory:
    """The peak of the summed RSS of this process and its children (the cluster's workers)."""

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        while not self._stop.wait(0.5):
            try:
                rss = me.memory_info().rss + sum(c.memory_info().rss for c in me.children(recursive=True))
            except psutil.Error:
                continue
            self.peak = max(self.peak, rss)

    def __enter__(self) -> PeakMemory:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=600.0)
    ap.add_argument("--passes", type=int, default=8)
    ap.add_argument("--work", default="/tmp/tsma-bench-line")
    ap.add_argument("--bag", type=int, default=None, help="simulate this pass's bag alone, then stop (in parallel)")
    ap.add_argument("--lost-bag", type=int, default=None, help="simulate this pass's bag after the loss, then stop")
    ap.add_argument("--then", type=int, default=0, help="then add this many passes one by one (`tsma batch`, "
                    "`tsma map solve`: the belief's update), the first over the same track, the rest after a new "
                    "35 %% loss over 3 sleepers")
    ap.add_argument("--then-only", action="store_true", help="--then on the map a run before left (no solve "
                    "from scratch)")
    args = ap.parse_args()
    if args.lost_bag is not None:
        make_bags(Path(args.work) / f"{args.length:g}m", args.length, args.lost_bag + 1, args.lost_bag,
                  first_lost=args.lost_bag)
        return
    work = Path(args.work) / f"{args.length:g}m"
    work.mkdir(parents=True, exist_ok=True)
    prof, level, offs, scales, bags = make_bags(work, args.length, args.passes, args.bag)
    if args.bag is not None:
        return
    if args.then_only:
        _then(args, work, Path(work / f"map-{args.passes}.sqlite"), prof, level)
        return
    from tsma_ros.trackmap import batch, service
    from tsma_ros.trackmap import solve as jsolve
    from tsma_ros.trackmap.store import MapStore

    db = work / f"map-{args.passes}.sqlite"
    db.unlink(missing_ok=True)
    with PeakMemory() as mem_b:
        t = time.perf_counter()
        batch.run([str(b) for b in bags], str(db), "T", workers=2, progress=False)
        t_batch = time.perf_counter() - t
    store = MapStore(db)
    with PeakMemory() as mem_s:
        t = time.perf_counter()
        ms = jsolve.solve_map(store, "T", workers=2, progress=lambda s: print("  " + s, flush=True))
        t_solve = time.perf_counter() - t
    rows = store.solution_rows(ms.solution_id)
    geo = store.solution_geometry(ms.solution_id)
    alerts = service.refresh_alerts(store, "T", prof.sleeper_spacing)
    store.close()
    print(ms.line())
    sc = evaluation._profile_scores(rows[:, 0], rows[:, 1], rows[:, 2], prof.chainage, prof.stiffness)
    tl = np.interp(geo[:, 0], level.chainage, level.level)
    inner = np.zeros(geo.shape[0], bool)
    inner[12:-12] = True
    lv = evaluation._level_scores(geo[:, 0], geo[:, 1], tl, inner)
    print(f"{args.length:g} m, {args.passes} passes ({sc['sleepers']} sleepers); odometry offsets mean "
          f"{np.mean(offs):+.2f} m (the frame's own error), scales mean {1e2 * (np.mean(scales) - 1):+.3f} %")
    print(f"tsma batch {t_batch:.0f} s (peak {mem_b.peak / 2**30:.1f} GB), tsma map solve {t_solve:.0f} s "
          f"(peak {mem_s.peak / 2**30:.1f} GB): {(t_batch + t_solve) / 60:.1f} min (target 15)")
    print(f"per sleeper {100 * sc['rel']:.2f} %, 3-sleeper means {100 * sc['rel3']:.2f} % (target 2), "
          f"+-1 sigma {100 * sc['cov1']:.0f} % (target 50-90), +-2 sigma {100 * sc['cov2']:.0f} %; "
          f"level D1 correlation {lv['corr']:.3f} (target 0.95), error {lv['err']:.2f} of the truth's")
    Ls = prof.sleeper_spacing
    # each soft spot and hanging sleeper: the solution's weakest sleeper (against the median of the
    # 31 around it) within 3 sleepers of it, against the truth's; and whether an alert names it
    # (the map's soft_spot alert is for a sleeper below 0.7 of its neighbours: a product rule)
    rel_t, rel_e = _relative(prof.stiffness), _relative(rows[:, 1])
    found = 0
    lows = [a for a in alerts if a["kind"] in ("soft_spot", "stiffness_loss")]
    feats = [f for f in prof.features if f.size < 0]
    for f in feats:
        nt = np.abs(prof.chainage - f.chainage_m) <= 3 * Ls
        ne = np.abs(rows[:, 0] - f.chainage_m) <= 3 * Ls
        xt = prof.chainage[nt][np.argmin(rel_t[nt])]
        xe = rows[ne, 0][np.argmin(rel_e[ne])]
        off = abs(xe - xt) / Ls
        found += off <= 1.01
        alert = min((abs(a["chainage_m"] - xt) for a in lows), default=float("inf")) <= Ls
        print(f"  {f.kind} at {f.chainage_m:.2f} m ({100 * f.size:+.0f} %): its weakest sleeper {xt:.2f} m "
              f"({rel_t[nt].min():.2f} of its neighbours), the solution's {xe:.2f} m ({rel_e[ne].min():.2f}): "
              f"{off:.0f} sleepers off; {'an alert' if alert else 'no alert'} there")
    print(f"soft spots and hanging sleepers found within one sleeper: {found} of {len(feats)} (target all)")
    if args.then:
        _then(args, work, db, prof, level)


def _then(args, work: Path, db: Path, prof, level) -> None:
    """Passes added one at a time to the belief, each timed and scored; their change alerts."""
    from tsma_ros.trackmap import batch, service
    from tsma_ros.trackmap import solve as jsolve
    from tsma_ros.trackmap.store import MapStore

    p2, c_loss = lost(prof)
    for j in range(args.then):
        i = args.passes + j
        after = j > 0
        _, _, _, _, bags = make_bags(work, args.length, i + 1, i, first_lost=args.passes + 1)
        t = time.perf_counter()
        batch.run([str(bags[i])], str(db), "T", workers=1, progress=False)
        t_b = time.perf_counter() - t
        store = MapStore(db)
        t = time.perf_counter()
        ms = jsolve.solve_map(store, "T", workers=2, progress=lambda s: print("  " + s, flush=True))
        t_s = time.perf_counter() - t
        print(ms.line())
        if ms.solution_id is None:
            store.close()
            continue
        rows = store.solution_rows(ms.solution_id)
        alerts = service.refresh_alerts(store, "T", prof.sleeper_spacing)
        store.close()
        truth = p2.stiffness if after else prof.stiffness
        sc = evaluation._profile_scores(rows[:, 0], rows[:, 1], rows[:, 2], prof.chainage, truth)
        changes = [(round(a["chainage_m"], 2), a["kind"], round(a["change_fraction"], 3), round(a["z"], 1))
                   for a in alerts if a["kind"] != "soft_spot"]
        where = f"after the loss at {c_loss:.2f} m" if after else "the same track"
        print(f"pass {i + 1} ({where}): tsma batch "
              f"{t_b:.0f} s + tsma map solve {t_s:.0f} s = {t_b + t_s:.0f} s (target 90); per sleeper "
              f"{100 * sc['rel']:.2f} %, 3-sleeper means {100 * sc['rel3']:.2f} %, +-1 sigma {100 * sc['cov1']:.0f} %;"
              f" change alerts {changes}", flush=True)


def _relative(k: np.ndarray, half: int = 15) -> np.ndarray:
    """Each sleeper's stiffness over the median of the 2 half + 1 around it."""
    return np.array([k[i] / np.median(k[max(0, i - half) : i + half + 1]) for i in range(k.size)])

if __name__ == "__main__":
    main()
