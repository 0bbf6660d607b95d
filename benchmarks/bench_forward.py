"""Forward simulation speed: the compiled batched kernel against the plain dense reference.

Prints ms per 45-sleeper phase per candidate of the default inference model (2 elements per bay,
Newmark) as the solvers' candidates run on it (one step per sample, integrator.linearisation_substeps)
and as each iterate's anchor runs (integrator.substeps), amortised over a population batch, and the
speed-up over tsma_ros.model.reference
(rebuild the coupled system and solve it densely at every step), both run here in the same
process on the same inputs; also one candidate at a time, and the paper's one-element model.
Also checks that kernel and reference agree.
Run: .venv/bin/python benchmarks/bench_forward.py
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numba
import numpy as np

from tsma_ros.config import make_config
from tsma_ros.model import reference, simulation


def _per_candidate(K: np.ndarray, x: np.ndarray, cfg, reps: int) -> float:
    """Seconds per candidate of one batch simulation of the population K, the mean of reps runs."""
    t0 = time.perf_counter()
    for _ in range(reps):
        simulation.simulate_batch(K, x, cfg)
    return (time.perf_counter() - t0) / reps / K.shape[0]


def main() -> None:
    model = make_config()
    # the candidates (Jacobians, batches, grids) run on the linearisation model; the model itself once
    # per iterate (docs/method.md, "Linearised on one step, converged on two")
    cfg = model.replace(integrator={"substeps": model.integrator.linearisation_substeps or model.integrator.substeps})
    Ls = cfg.track.sleeper_spacing
    v = 120 / 3.6
    rng = np.random.default_rng(0)
    P = cfg.ce.population
    K = 60e6 * (1 + 0.2 * rng.standard_normal((P, 45))).clip(0.3, None)
    steps_kept = int(15 * Ls / (v * cfg.integrator.dt))
    steps_obj = int((15 + cfg.phases.window_extra) * Ls / (v * cfg.integrator.dt))
    print(f"machine: {os.cpu_count()} cores; numba {numba.__version__}, threads {numba.get_num_threads()}")
    print(f"phase at 120 km/h: {steps_kept} steps over the 15 kept sleepers, {steps_obj} with the "
          f"{cfg.phases.window_extra}-sleeper objective extension; population {P}")
    x = simulation.constant_speed_positions(15 * Ls, v, steps_obj, cfg.integrator.dt)
    simulation.simulate_batch(K[:2], x, cfg)  # warm (loads the cached compiled kernel)
    results = {}
    for threads in sorted({1, numba.config.NUMBA_NUM_THREADS}):
        numba.set_num_threads(threads)
        dt = _per_candidate(K, x, cfg, 5)
        results[threads] = dt
        print(f"kernel, {threads} thread(s): {1e3 * dt:.3f} ms per candidate per phase "
              f"({1e3 * dt * steps_kept / steps_obj:.3f} ms over the kept window alone), "
              f"{1e6 * dt / steps_obj:.2f} us per step")
    t_model = _per_candidate(K, x, model, 3)
    print(f"the model itself ({model.integrator.substeps} steps per sample), each iterate's anchor: "
          f"{1e3 * t_model:.3f} ms per candidate per phase")
    # the same population one candidate at a time (the kernel before the lanes), and the paper's
    # one-element Wilson model, in this process
    t0 = time.perf_counter()
    for p in range(20):
        simulation.simulate(K[p], x, cfg)
    single = (time.perf_counter() - t0) / 20
    print(f"one candidate at a time (run_one, 1 thread): {1e3 * single:.3f} ms per candidate per phase; "
          f"the lanes are {single / results[max(results)] / max(results):.1f}x faster per core")
    paper = make_config({"track": {"elements_per_bay": 1, "load_point_flexibility": False},
                         "integrator": {"scheme": "wilson", "substeps": 1}})
    simulation.simulate_batch(K[:2], x, paper)
    t_paper = _per_candidate(K, x, paper, 5)
    print(f"the paper's model (1 element per bay, Wilson-theta): {1e3 * t_paper:.3f} ms per candidate per phase; "
          f"the default model costs {min(results.values()) / t_paper:.2f}x that")
    n_ref = 3
    t0 = time.perf_counter()
    for p in range(n_ref):
        a_ref, _ = reference.simulate(K[p], x, cfg)  # one step per sample, as the batch above
    t_ref = (time.perf_counter() - t0) / n_ref
    best = min(results.values())
    print(f"dense reference: {1e3 * t_ref:.1f} ms per candidate per phase")
    print(f"speed-up of the batched kernel over the dense reference: {t_ref / best:.0f}x")
    acc, _ = simulation.simulate_batch(K, x, cfg)  # the lanes (a batch under 8 runs on run_one)
    err = np.max(np.abs(acc[n_ref - 1] - a_ref)) / np.max(np.abs(a_ref))
    print(f"agreement with the reference: max relative difference {err:.1e}")
    target = 0.5e-3
    print(f"target <= 0.5 ms per candidate per phase: {'met' if best <= target else 'NOT met'} "
          f"({1e3 * best:.3f} ms on the candidates' model; a phase adds one run of the model per iterate)")
    # cold start: a fresh process importing the cached kernel and running one phase
    code = ("import time; t=time.perf_counter(); import numpy as np; from tsma_ros.config import make_config;"
            "from tsma_ros.model import simulation; cfg=make_config();"
            "x=simulation.constant_speed_positions(8.175, 33.3, 372, 1e-3);"
            "simulation.simulate_batch(np.full((100,45),6e7), x, cfg); print(time.perf_counter()-t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    print(f"cold start in a fresh process (imports + cached kernel + first population): {float(out):.2f} s")


if __name__ == "__main__":
    main()
