"""What the live deadline costs in accuracy: each phase solved with the time the train gives it.

Every phase of a drive (converged truth, 3 % noise, 120 km/h) is solved twice in this process:
without a deadline (as `tsma replay` does) and with the node's, the train's time over one phase
less ``phases.deadline_margin`` from when the phase starts (a node that keeps up: no backlog).
Printed per profile and solver: the relative RMS error of both, how many phases the deadline cut
short, and the solve time against the budget.

Run: .venv/bin/python benchmarks/bench_deadline.py [--profiles idealised-140m field-like-7] [--solvers ce sleepers]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.inference import metrics
from tsma_ros.pipeline import Pipeline
from tsma_ros.replay import load


def run(bag: Path, cfg, solver: str, truth: profiles.Profile, budgeted: bool) -> tuple[float, int, int, float, float]:
    _, runs = load(bag, cfg, "/bogie/imu", "/odom")
    meas = runs[0]
    pipe = Pipeline(cfg, None, solver=solver)
    c, k, cut, walls, budgets = [], [], 0, [], []
    while (sp := pipe.ready(meas)) is not None:
        pipe.take(sp)
        v = float(np.mean(meas.speed[sp.j_win0 : sp.j_obj1]))
        budget = cfg.phases.kept * cfg.track.sleeper_spacing / v * (1 - cfg.phases.deadline_margin)
        t0 = time.perf_counter()
        r = pipe.stepper.run(sp, meas, deadline=t0 + budget if budgeted else None)
        walls.append(time.perf_counter() - t0)
        budgets.append(budget)
        cut += "deadline:" in r.reason
        c.append(r.chainage)
        k.append(r.stiffness)
    fin, _ = pipe.finish(0)
    if fin is not None:
        c.append(fin.chainage)
        k.append(fin.stiffness)
    c, k = np.concatenate(c), np.concatenate(k)
    kt = np.interp(c, truth.chainage, truth.stiffness)
    return metrics.relative_rms(kt, k), cut, len(walls), float(np.median(walls)), float(np.median(budgets))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profiles", nargs="+", default=["idealised-140m", "field-like-7"])
    ap.add_argument("--solvers", nargs="+", default=["ce", "sleepers"])
    args = ap.parse_args()
    cfg = make_config()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.profiles:
            prof = profiles.resolve(name, cfg.track)
            drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 0)
            bag = Path(tmp) / name
            synthetic.write_bag(drive, prof, bag, cfg.integrator.dt)
            for solver in args.solvers:
                free = run(bag, cfg, solver, prof, False)
                live = run(bag, cfg, solver, prof, True)
                print(f"{name:15s} {solver:8s} no deadline {100 * free[0]:5.2f} %  with the deadline "
                      f"{100 * live[0]:5.2f} % ({live[1]} of {live[2]} phases cut short; median solve "
                      f"{live[3]:.3f} s against a budget of {live[4]:.3f} s, {free[3]:.3f} s without one)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
