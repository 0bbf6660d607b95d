"""The joint solve's cost per pass (issue 26): one pass's normal equations, against brute force.

1. One pass of field-like-7 (L m at 120 km/h, uneven rail): its Jacobian by the windowed columns of
   trackmap/joint.py (each run from the checkpoint before its parameter is felt, on a beam of its
   own, with the vehicle's free response as its tail), timed against the reference in the same
   process: every column run over the whole segment on the whole beam. Prints both and the ratio.
2. Its cost against the pass's length (linear in it: segments of SEGMENT_M).

Run: .venv/bin/python benchmarks/bench_joint.py [--length 75] [--threads 1]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.model import irregularity as irr
from tsma_ros.model import simulation
from tsma_ros.replay import load
from tsma_ros.trackmap import joint, passdata
from tsma_ros.trackmap.solve import frame_for


def one_pass(length: float, work: Path) -> passdata.PassData:
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=length, seed=7)
    level = irr.generate("low", float(prof.chainage[0]) - 4.0, float(prof.chainage[-1]) + 4.0, seed=1, scale=0.5)
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 1, irregularity=level, noise_abs=2e-3)
    synthetic.write_bag(d, prof, work / f"bag-{length:g}", cfg.integrator.dt)
    _, grids = load(work / f"bag-{length:g}", cfg, "/bogie/imu", "/odom")
    return passdata.from_measurements(grids, cfg)


def windowed(pd: passdata.PassData) -> tuple[float, int]:
    cfg = joint.pass_config(pd)
    nu = joint.Nuisance()
    nu.modes = [np.zeros(len(joint.modes_of(cfg))) for _ in joint.segments(pd)]
    fr = frame_for([pd], [nu], cfg.track.sleeper_offset, cfg.track.sleeper_spacing)
    lnk = np.full(fr.n_s, math.log(60e6))
    r = np.zeros(fr.n_m)
    t = time.perf_counter()
    res = joint.evaluate(pd, fr, lnk, r, nu, pd.noise_sd, jacobian=True)
    return time.perf_counter() - t, int(res.idx.size)


def brute_force(pd: passdata.PassData) -> tuple[float, int]:
    """Every column over the whole first segment on its whole beam, in batches of 64."""
    cfg = joint.pass_config(pd)
    lin = joint._lin(cfg)
    nu = joint.Nuisance()
    nu.modes = [np.zeros(len(joint.modes_of(cfg))) for _ in joint.segments(pd)]
    fr = frame_for([pd], [nu], cfg.track.sleeper_offset, cfg.track.sleeper_spacing)
    seg = joint.segments(pd)[0]
    sm = joint._segment_model(pd, seg, fr, nu, cfg, pd.noise_sd)
    k = joint._beam_k(sm, fr, np.full(fr.n_s, math.log(60e6)))
    level = joint._beam_level(sm, fr, np.zeros(fr.n_m))
    cols = [("k", i) for i in range(sm.n_b)] + [("r", i) for i in range(sm.n_pts)]
    t = time.perf_counter()
    for a in range(0, len(cols), 64):
        chunk = cols[a : a + 64]
        K = np.repeat(k[None, :], len(chunk), axis=0)
        Y = np.repeat(level[1][None, :], len(chunk), axis=0)
        for c, (kind, i) in enumerate(chunk):
            if kind == "k":
                K[c, i] *= math.exp(joint.H_LNK)
            else:
                Y[c, i] += joint.H_LEVEL
        simulation.simulate_batch(K, sm.x, lin, None, (level[0], Y))
    return time.perf_counter() - t, len(cols)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=75.0)
    ap.add_argument("--threads", type=int, default=1, help="numba threads (a dask worker uses one)")
    args = ap.parse_args()
    import numba

    numba.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        pd = one_pass(args.length, Path(tmp))
        windowed(pd)  # the kernel's signatures loaded
        t_w, n_w = windowed(pd)
        t_b, n_b = brute_force(pd)
        print(f"one pass of {args.length:g} m ({pd.samples} samples), {args.threads} thread(s):")
        print(f"  windowed columns (with the residual and the passes' own columns): {t_w:.2f} s for {n_w} unknowns")
        print(f"  brute force, every column over the whole run:                     {t_b:.2f} s for {n_b} columns")
        print(f"  ratio {t_b / t_w:.1f}x")
        for length in (45.0, args.length):  # field-like profiles are at least 45 m (features 20 m from the ends)
            pdl = pd if length == args.length else one_pass(length, Path(tmp))
            t, n = windowed(pdl)
            print(f"  {length:5.1f} m: {t:.2f} s ({1e3 * t / pdl.samples:.2f} ms a sample)")


if __name__ == "__main__":
    main()
