"""Compile the numba kernels into their disk cache, once, where the package is installed.

Cold, numba compiles the kernels in every process that first calls them: 100 s of one core (the
coupled simulation's batch kernel alone 50 s, the level smoother's filter 16 s). The test suite's
workers, the node's processes and a newcomer's first replay would each pay it. `make venv` runs
the two parts side by side, each in a process of its own, and every later process loads the
compiled code from the cache (numba's ``cache=True``, beside the sources).

Run: ``python -m tsma_ros.warm kernel`` and ``python -m tsma_ros.warm level`` (either order).
"""

from __future__ import annotations

import sys

import numpy as np

PARTS = ("kernel", "level")


def kernel() -> None:
    """The coupled simulation's batch kernel, as the solvers call it: on smooth rail, and with a
    level under each candidate (uneven rail); from static equilibrium and from a carried state."""
    from .config import make_config
    from .model import simulation

    cfg = make_config()
    k = np.full(cfg.phases.model_sleepers, cfg.ce.D_mean)
    x = simulation.constant_speed_positions(10.0, 30.0, 3, cfg.integrator.dt)
    state = simulation.static_state(k, x[0], cfg)
    pts = np.linspace(0.0, 60.0, 241)
    level = 1e-4 * np.sin(pts)
    K = np.stack([k, k])
    for irr in (None, (pts, level), (pts, np.stack([level, level]))):
        simulation.simulate_batch(K, x, cfg, irregularity=irr)
    simulation.simulate_batch(K, x, cfg, state)
    simulation.simulate_batch(K, x, cfg, np.stack([state, state]))


def level() -> None:
    """One simulation (the converged reference's drives), the level smoother's filter and
    smoother (both vehicles), and the track map's banded covariance and belief."""
    from .config import make_config
    from .inference.level_smoother import smooth_run
    from .model import simulation
    from .trackmap import banded, belief

    cfg = make_config()
    k = np.full(cfg.phases.model_sleepers, cfg.ce.D_mean)
    x = simulation.constant_speed_positions(10.0, 30.0, 3, cfg.integrator.dt)
    pts = np.linspace(0.0, 60.0, 241)
    simulation.simulate(k, x, cfg)
    simulation.simulate(k, x, cfg, simulation.static_state(k, x[0], cfg))
    simulation.simulate(k, x, cfg, irregularity=(pts, 1e-4 * np.sin(pts)))
    rng = np.random.default_rng(0)
    dt = 1e-3
    c = 10.0 + 33.0 * dt * np.arange(3000)
    for vehicle in ("half_bogie", "bogie"):
        cfg = make_config({"vehicle": {"model": vehicle}})
        smooth_run(cfg, c, 1e-2 * rng.standard_normal(c.size), np.ones(c.size, bool), dt, 2e-3, 0.25)
    n, w = 40, 5
    lb = np.zeros((w, n))
    lb[0] = 2.0
    lb[1, :-1] = 0.1
    banded._takahashi(lb)
    cov = np.zeros((w, n))
    cov[0] = 1.0
    belief._completion(cov, np.zeros(n), 1.0, True)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or any(a not in PARTS for a in args):
        print(f"usage: python -m tsma_ros.warm {{{'|'.join(PARTS)}}}...", file=sys.stderr)
        return 2
    for a in args:
        {"kernel": kernel, "level": level}[a]()
    return 0


if __name__ == "__main__":
    sys.exit(main())
