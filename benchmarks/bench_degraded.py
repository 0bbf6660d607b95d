"""The node's cheaper solve (live.degraded_config) beside the full one: accuracy and time per phase.

When the node falls behind, phases get the cheaper solve instead of being dropped (issue 17). This
replays the same drives, truth from the converged reference at 120 km/h and 3 % noise, with the full
and with the cheaper settings for the ce and sleepers solvers, in one process, and prints relative
RMS error, seconds per phase and their ratio.
Run: .venv/bin/python benchmarks/bench_degraded.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.live import degraded_config
from tsma_ros.replay import replay


def main() -> None:
    cfg = make_config()
    drives = [profiles.idealised_140m(cfg.track), profiles.field_like(cfg.track, length_m=75.0, seed=7),
              profiles.field_like(cfg.track, length_m=75.0, seed=14)]
    print(f"{'solver':9s}{'drive':16s}{'full: rel RMS':>15s}{'s/phase':>9s}{'cheap: rel RMS':>16s}{'s/phase':>9s}"
          f"{'speed-up':>10s}")
    with tempfile.TemporaryDirectory() as tmp:
        for prof in drives:
            d = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 1000)
            bag = Path(tmp) / prof.name
            synthetic.write_bag(d, prof, bag, cfg.integrator.dt)
            for solver in ("ce", "sleepers"):
                row = []
                for c in (cfg, degraded_config(cfg, solver)):
                    out = Path(tmp) / f"{prof.name}-{solver}-{len(row)}"
                    t0 = time.perf_counter()
                    s = replay(bag, out, c, solver=solver, progress=False)
                    wall = time.perf_counter() - t0
                    row.append((s.rel_rms, wall / max(s.phases, 1)))
                (e_full, t_full), (e_cheap, t_cheap) = row
                print(f"{solver:9s}{prof.name:16s}{100 * e_full:14.2f}%{t_full:9.3f}{100 * e_cheap:15.2f}%"
                      f"{t_cheap:9.3f}{t_full / t_cheap:9.1f}x")
    print(f"(budget per phase at 120 km/h: {15 * cfg.track.sleeper_spacing / (120 / 3.6):.3f} s; replay wall time "
          "includes reading the bag and writing the outputs)")
    np.seterr(all="ignore")


if __name__ == "__main__":
    main()
