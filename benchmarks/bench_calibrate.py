"""How long `tsma calibrate` takes, and how it grows with the number of passes.

Passes: 100 m of field-like track (seeds 21-26) at 100-150 km/h, 3 % noise, the truth (reference
fidelity) a loaded and aged vehicle (evaluation.LOADED_AGED), calibration from Table 1's values
with the command's defaults on the given workers. Prints, for 1, 2, 3 and 6 passes, the wall time,
the replay rounds it took and the time per round and per pass-replay, and the ratio of each to the
1-pass run: the work is one replay of every pass per round, so per pass-replay it should stay flat.

Run: .venv/bin/python benchmarks/bench_calibrate.py [--workers 2] [--counts 1,2,3,6]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

from tsma_ros import profiles, synthetic
from tsma_ros.calibrate import calibrate
from tsma_ros.config import make_config
from tsma_ros.evaluation import LOADED_AGED

SPEEDS = (100.0, 120.0, 140.0, 110.0, 130.0, 150.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--counts", default="1,2,3,6")
    args = ap.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    base = make_config()
    truth = base.replace(vehicle={k: getattr(base.vehicle, k) * f for k, f in LOADED_AGED.items()})
    with tempfile.TemporaryDirectory() as tmp:
        bags = []
        for i in range(max(counts)):
            prof = profiles.field_like(base.track, length_m=100.0, seed=21 + i)
            d = synthetic.simulate_drive(prof, truth, SPEEDS[i], 0.03, 2100 + i)
            bag = Path(tmp) / f"pass{i}"
            synthetic.write_bag(d, prof, bag, base.integrator.dt)
            bags.append(str(bag))
        ref = None
        print(f"{'passes':>6} {'wall s':>8} {'rounds':>6} {'s/round':>8} {'s/pass-replay':>14} {'ratio':>6}  mc change")
        for n in counts:
            t0 = time.perf_counter()
            cal = calibrate([str(b) for b in bags[:n]], base, workers=args.workers, progress=False)
            wall = time.perf_counter() - t0
            # replays per round run `workers` at a time: the per-replay cost is wall / rounds / the
            # replays each worker did
            per_replay = wall / cal.iterations / math.ceil(n / args.workers)
            ref = ref or per_replay
            print(f"{n:>6} {wall:>8.1f} {cal.iterations:>6} {wall / cal.iterations:>8.2f} {per_replay:>14.2f} "
                  f"{per_replay / ref:>6.2f}  {100 * (cal.value['mc'] / base.vehicle.mc - 1):+.1f}% (true +6%)")


if __name__ == "__main__":
    main()
