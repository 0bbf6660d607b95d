"""The map's joint solve at line length (issue 33): the client's side of one Gauss-Newton iterate.

A pass's normal equations are banded along the track with the pass's own unknowns as a border
(trackmap/joint.py, trackmap/banded.py). Here one real pass's equations over a 120 m segment (the
two-layer track at 120 km/h, the half-bogie, its Jacobian by the map's own windowed columns and
state chain, uneven rail) are laid end to end, shifted by whole segments, into passes of 0.5 to
4 km (the segments of a pass sharing its load, offset and scale), and P such passes summed as the
client sums them: the assembly, one damped factorisation
and step, and the variances (Takahashi's selected inverse and the border's share). Timed, with
the process's peak memory, against the dense system the solve held before (n^2 numbers, n^3 work:
its size printed, not run beyond 2,000 unknowns).

The linearisations themselves (the workers' part, linear in the passes' length: docs/scaling.md)
are not re-run per length: one segment's is.

Run: .venv/bin/python benchmarks/bench_map_scale.py [--lengths 0.5,1,2,4] [--passes 4,8,16]
"""

from __future__ import annotations

import argparse
import copy
import math
import resource
import time
from dataclasses import asdict

import numpy as np
from scipy import sparse

from tsma_ros.config import make_config
from tsma_ros.trackmap import belief, joint
from tsma_ros.trackmap.passdata import PassData, Run
from tsma_ros.trackmap.solve import frame_for

SEGMENT = 120.0
SPEED = 120.0 / 3.6


def one_segment():
    cfg = make_config()
    dt = cfg.integrator.dt
    x = 20.0 + SPEED * dt * np.arange(int(SEGMENT / (SPEED * dt)))
    pd = PassData(asdict(cfg), 2e-3, [Run(0, dt, x, np.zeros(x.size), np.ones(x.size, bool))])
    nu = joint.Nuisance()
    fr = frame_for([pd], [nu], cfg.track.sleeper_offset, cfg.track.sleeper_spacing)
    rng = np.random.default_rng(0)
    lnk = math.log(60e6) + 0.1 * rng.standard_normal(fr.n_s)
    r = 5e-4 * rng.standard_normal(fr.n_m)
    t = time.perf_counter()
    res = joint.evaluate(pd, fr, lnk, r, nu, 2e-3, jacobian=True)
    return res, fr, time.perf_counter() - t


def shifted(res: joint.PassResult, fr0: joint.Frame, fr: joint.Frame, s: int, p: int) -> joint.PassResult:
    """res moved ``s`` segments along the tiled frame ``fr`` (pass ``p``: its chains' order is its own)."""
    shift_s = int(round(SEGMENT / fr0.spacing))
    out = copy.copy(res)
    sl, nd = res.ranks == joint.RANK_SLEEPER, res.ranks == joint.RANK_NODE
    out.uidx = res.uidx.copy()
    out.uidx[sl] = res.uidx[sl] + s * shift_s
    out.uidx[nd] = res.uidx[nd] - fr0.n_s + fr.n_s + s * shift_s * joint.LEVEL_PER_BAY
    out.idx = np.sort(out.uidx[sl | nd])
    out.keys = res.keys + s * shift_s * fr0.spacing + 1e-9 * p
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lengths", default="0.5,1,2,4")
    ap.add_argument("--passes", default="4,8,16")
    a = ap.parse_args()
    res, fr0, t_lin = one_segment()
    print(f"one 120 m segment's normal equations: {t_lin:.1f} s on one core; band {res.band.shape[0] - 1}, "
          f"{res.ranks.size} band unknowns, border {res.border[1].shape[0]}")
    print("| km | passes | unknowns (band + border) | bandwidth | assembly s | factor + step s | variances s | "
          "the belief s | a new pass: assembly, factor, step s | its variances and belief s | peak RSS MB | "
          "dense H would be |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for km in (float(v) for v in a.lengths.split(",")):
        for P in (int(v) for v in a.passes.split(",")):
            tiles = max(int(round(km * 1000 / SEGMENT)), 1)
            # the frame: tiles segments plus the first's margins
            shift_s = int(round(SEGMENT / fr0.spacing))
            fr = joint.Frame(fr0.origin, fr0.spacing, fr0.s_lo, fr0.n_s + (tiles - 1) * shift_s + 2, fr0.m_lo,
                             fr0.n_m + (tiles - 1) * shift_s * joint.LEVEL_PER_BAY + 20)
            # each segment of each pass as its own entry, their borders summed below
            lin = [shifted(res, fr0, fr, t, p) for p in range(P) for t in range(tiles)]
            lnk = np.full(fr.n_s, math.log(60e6))
            r = np.zeros(fr.n_m)
            Q0 = joint.level_precision(fr)
            t0 = time.perf_counter()
            asm = joint.Assembly(fr, lin, lnk, r, 0.25, Q0, 60e6)
            # each pass's segments share its load, offset and scale: their border columns summed

            M = sparse.kron(sparse.kron(sparse.eye(P), np.ones((tiles, 1))), sparse.eye(joint.N_GLOBAL)).tocsc()
            asm.B, asm.D, asm.gb = (asm.B @ M).tocsc(), (M.T @ asm.D @ M), M.T @ asm.gb
            asm.b_off = joint.N_GLOBAL * np.arange(P + 1)
            asm.nb = joint.N_GLOBAL * P
            asm.m_off = [(asm.m_off[p * tiles][0], sum(n for _, n in asm.m_off[p * tiles : (p + 1) * tiles]))
                         for p in range(P)]
            t1 = time.perf_counter()
            fac = asm.factor(1e-3)
            asm.step(fac)
            t2 = time.perf_counter()
            asm.variances(fac)
            t3 = time.perf_counter()
            # the belief (trackmap/belief.py), then one new pass's iterate against it and its new belief
            bel = belief.from_posterior(fr, lnk, r, 0.0, 0.25, asm, fac, "", [], 60e6)
            t4 = time.perf_counter()
            one = lin[:tiles]
            asm1 = joint.Assembly(fr, one, lnk, r, 0.25, Q0, 60e6, 0.0, bel.predicted(1.0))
            M1 = sparse.kron(np.ones((tiles, 1)), sparse.eye(joint.N_GLOBAL)).tocsc()
            asm1.B, asm1.D, asm1.gb = (asm1.B @ M1).tocsc(), (M1.T @ asm1.D @ M1), M1.T @ asm1.gb
            asm1.b_off, asm1.nb = joint.N_GLOBAL * np.arange(2), joint.N_GLOBAL
            asm1.m_off = [(asm1.m_off[0][0], sum(n for _, n in asm1.m_off))]
            fac1 = asm1.factor(1e-3)
            asm1.step(fac1)
            t5 = time.perf_counter()
            asm1.variances(fac1)
            belief.from_posterior(fr, lnk, r, 0.0, 0.25, asm1, fac1, "", [], 60e6)
            t6 = time.perf_counter()
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            n = asm.n + asm.nb
            print(f"| {km:g} | {P} | {asm.n:,} + {asm.nb:,} | {asm.ab.shape[0] - 1} | {t1 - t0:.1f} | {t2 - t1:.1f} | "
                  f"{t3 - t2:.1f} | {t4 - t3:.1f} | {t5 - t4:.1f} | {t6 - t5:.1f} | {peak:.0f} | "
                  f"{8 * (fr.size + asm.nb) ** 2 / 1e9:.1f} GB, n {n:,} |", flush=True)


if __name__ == "__main__":
    main()
