"""The track map at scale, and the batch's throughput on workers.

1. Store: ingest N passes of L km of one track (synthetic estimates: a field-like profile with 2 %
   noise, odometry offsets up to +-3 m and scale errors up to +-0.5 %), each aligned to the map as
   it is ingested, then export the fused profile; prints the time per pass, rows and bytes per
   pass, and the store's size. Default: 1,000 passes of 2 km.
2. Throughput: ``tsma batch`` of the same simulated bags on a LocalCluster of 1 and of 2 worker
   processes, in this process; prints bags per minute and the ratio.

Run: .venv/bin/python benchmarks/bench_trackmap.py [--passes 1000 --km 2] [--bags 6]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.trackmap import batch, service
from tsma_ros.trackmap.store import MapStore

T0 = 1_767_225_600 * 10**9


def store_bench(n_passes: int, km: float) -> None:
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=km * 1000 + 20, seed=5)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "map.sqlite"
        s = MapStore(db)
        c_true = prof.chainage[(prof.chainage >= 10) & (prof.chainage <= 10 + km * 1000)]
        k_true = np.interp(c_true, prof.chainage, prof.stiffness)
        t0 = time.perf_counter()
        align_s = 0.0
        for i in range(n_passes):
            # the first pass defines the track's frame: here it is the truth's, so the fused
            # profile can be scored on it directly
            shift, scale = (0.0, 1.0) if i == 0 else (rng.uniform(-3, 3), 1 + rng.uniform(-0.005, 0.005))
            k = k_true * np.exp(0.02 * rng.standard_normal(k_true.size))
            c = (c_true - shift) / scale
            a = time.perf_counter()
            service.ingest(s, "line", f"h{i}", f"pass-{i}", "u", T0 + i * 1800 * 10**9, 33.3, "sleepers", cfg, c, k,
                           0.02 * k, refresh=False)
            align_s += time.perf_counter() - a
            if (i + 1) % max(1, n_passes // 10) == 0:
                print(f"  {i + 1} passes, {time.perf_counter() - t0:.0f} s", flush=True)
        ingest_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        f = service.fused(s, "line", cfg.track.sleeper_spacing)
        export_s = time.perf_counter() - t1
        t2 = time.perf_counter()
        alerts = service.refresh_alerts(s, "line", cfg.track.sleeper_spacing)
        alerts_s = time.perf_counter() - t2
        print(f"alerts over the whole history: {alerts_s:.1f} s, {len(alerts)} zones")
        rows = s.conn.execute("SELECT COUNT(*) FROM estimates").fetchone()[0]
        s.close()
        size = sum(p.stat().st_size for p in Path(tmp).glob("map.sqlite*"))
        ok = f.passes > 0
        kt = np.interp(f.chainage[ok], c_true, k_true)
        err = np.sqrt(np.mean((f.stiffness[ok] / kt - 1) ** 2))
        print(f"store: {n_passes} passes of {km:g} km ({c_true.size} sleepers each): ingest {ingest_s:.0f} s "
              f"({1e3 * ingest_s / n_passes:.0f} ms a pass, alignment and alerts included), export of the fused "
              f"profile {export_s:.1f} s; {rows} estimate rows, {rows / n_passes:.0f} a pass; store "
              f"{size / 1e6:.1f} MB, {size / n_passes / 1e3:.1f} KB a pass; fused relative error {100 * err:.2f} % "
              "(one pass: 2 %)")
        per_sleeper = size / rows  # bytes per stored estimate, indexes included
        per_year = 100_000 / cfg.track.sleeper_spacing * 50 * 365 * per_sleeper
        print(f"{per_sleeper:.0f} bytes per sleeper estimate: a 100 km line at 50 passes a day is "
              f"{per_year / 1e9:.0f} GB a year")


def throughput(n_bags: int) -> None:
    cfg = make_config()
    with tempfile.TemporaryDirectory() as tmp:
        bags = []
        for i in range(n_bags):
            prof = profiles.field_like(cfg.track, length_m=75.0, seed=7)
            d = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 100 + i)
            b = Path(tmp) / f"bag-{i}"
            synthetic.write_bag(d, prof, b, cfg.integrator.dt)
            bags.append(str(b))
        rates = {}
        for w in (1, 2):
            t0 = time.perf_counter()
            res, total = batch.run(bags, str(Path(tmp) / f"map-{w}.sqlite"), "line", workers=w, progress=False)
            wall = time.perf_counter() - t0
            rates[w] = total / wall * 60
            print(f"batch on {w} worker(s): {total} bags in {wall:.1f} s ({rates[w]:.1f} bags/min); {res.line(total)}")
        print(f"two workers against one: {rates[2] / rates[1]:.2f}x (on {os.cpu_count()} cores; the cluster's start "
              "is in the wall time)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--passes", type=int, default=1000)
    ap.add_argument("--km", type=float, default=2.0)
    ap.add_argument("--bags", type=int, default=6)
    args = ap.parse_args()
    store_bench(args.passes, args.km)
    throughput(args.bags)


if __name__ == "__main__":
    main()
