"""Calibrate ``sleepers.std_inflation`` on held-out profiles: the factor on the Gauss-Newton
posterior standard deviation that puts 68 % of the true values inside the published ±1σ.

Drives over field-like seeds 11 and 12 (75 m, 120 km/h, 3 % noise), which are not among the
evaluation's cases, are simulated by the converged reference and replayed with the sleepers solver
twice: with std_inflation 1 and neither the vehicle nor the model-error term (the raw posterior),
and with std_inflation 1 and both as configured. The published variance is std_inflation^2 x
posterior + those terms, so the factor is found by bisection on the pooled coverage. Prints the
factor to put in config.py.
Run: .venv/bin/python benchmarks/calibrate_std.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.replay import replay

SEEDS = (11, 12)


def _run(bag: Path, out: Path, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # the phases' sigma, which std_inflation scales (the run's support, offline, has its own posterior)
    replay(bag, out, cfg.replace(sleepers={"smoother": "phase"}), solver="sleepers", progress=False)
    d = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
    return d["chainage_m"], d["stiffness_n_per_m"], d["stddev_n_per_m"]


def main() -> None:
    base = make_config()
    err, post, veh = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in SEEDS:
            prof = profiles.field_like(base.track, length_m=75.0, seed=seed)
            drive = synthetic.simulate_drive(prof, base, 120.0, 0.03, seed + 1000)
            bag = Path(tmp) / f"bag-{seed}"
            synthetic.write_bag(drive, prof, bag, base.integrator.dt)
            raw = base.replace(sleepers={"std_inflation": 1.0, "vehicle_uncertainty": 0.0, "model_error": 0.0})
            c, k, s_post = _run(bag, Path(tmp) / f"raw-{seed}", raw)
            both = base.replace(sleepers={"std_inflation": 1.0})
            _, _, s_both = _run(bag, Path(tmp) / f"both-{seed}", both)
            kt = np.interp(c, prof.chainage, prof.stiffness)
            rel = np.sqrt(np.mean((k / kt - 1) ** 2))
            print(f"field-like-{seed}: relative RMS {100 * rel:.2f} %, raw coverage "
                  f"{100 * np.mean(np.abs(k - kt) <= s_post):.0f} %")
            err.append(np.abs(k - kt))
            post.append(s_post)
            veh.append(np.sqrt(np.maximum(s_both**2 - s_post**2, 0.0)))
    e, p, v = (np.concatenate(a) for a in (err, post, veh))

    def coverage(f: float) -> float:
        return float(np.mean(e <= np.sqrt(f**2 * p**2 + v**2)))

    lo, hi = 0.1, 100.0
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if coverage(mid) < 0.68 else (lo, mid)
    print(f"{e.size} sleepers: coverage {100 * coverage(1.0):.0f} % at inflation 1, "
          f"{100 * coverage(base.sleepers.std_inflation):.0f} % at the configured {base.sleepers.std_inflation:g}")
    print(f"std_inflation for 68 % coverage: {hi:.2f}")


if __name__ == "__main__":
    main()
