"""The node's cheaper solve (live.degraded_config) beside the full one: accuracy and time per phase.

When the node falls behind, phases get the cheaper solve instead of being dropped (issue 17). This
replays the same drives, truth from the converged reference at 120 km/h and 3 % noise, with the full
and with the cheaper settings for the ce and sleepers solvers, in one process, and prints relative
RMS error, seconds per phase and their ratio.
Run: .venv/bin/python benchmarks/bench_degraded.py
"""

from __future__ import annotations

import csv
import tempfile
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
                    # the train's path (the phases): the degraded modes are the node's
                    s = replay(bag, out, c.replace(sleepers={"smoother": "phase"}), solver=solver, progress=False)
                    with open(out / "phases.csv") as fh:  # the solves' own time, as the worker spends it
                        walls = [float(r["wall_s"]) for r in csv.DictReader(fh)]
                    row.append((s.rel_rms, float(np.mean(walls))))
                (e_full, t_full), (e_cheap, t_cheap) = row
                print(f"{solver:9s}{prof.name:16s}{100 * e_full:14.2f}%{t_full:9.3f}{100 * e_cheap:15.2f}%"
                      f"{t_cheap:9.3f}{t_full / t_cheap:9.1f}x")
    print(f"(seconds per phase: the mean of phases.csv's wall_s; the budget at 120 km/h is "
          f"{15 * cfg.track.sleeper_spacing / (120 / 3.6):.3f} s)")


if __name__ == "__main__":
    main()
