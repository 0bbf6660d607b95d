"""One pass as one problem (issue 35): the run's loaded level along the whole run, with its sigma.

The level a phase reads alone sees only the curvature of the waves its 20 m window holds; stitched
from phase to phase by matching heights, it lost the D1 band's long waves (one pass of study 4.10:
D1 correlation 0.51, error 0.91 of the truth's). Read along the whole run it is one linear-Gaussian
problem in the level with the support beside it, which is the map's joint solve (trackmap/solve.py)
with this run as its only pass: the level is the spectrum's banded prior at ten nodes a bay, the
support one ln k per sleeper, the run's load, odometry offset and scale and start state its own,
and the posterior is the banded factor's.

One pass cannot split the rail's own level from the support's static deflection at the longer
wavelengths: a soft stretch under one load reads as a dip (the unloaded level from one pass: D1
error 0.72 of the truth's). What a pass tells is the level under its own wheel load, the loaded
level that geometry.csv gives: the unloaded level plus the rail's static deflection on the fitted
support under the run's fitted load. Its variance takes the level's and the support's posterior
covariance together (they are anti-correlated: the data fix their sum), through the deflection's
Jacobian in ln k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from ..config import Config
from ..inference.rail_level import wheel_at_rest
from ..model import simulation
from . import joint
from .passdata import PassData

GRID_M = 0.25  # geometry.csv's spacing (CONVENTIONS.md)
# a sleeper's support moves the rail's static deflection this many sleepers either way (the beam's
# 2.5 / beta on its softest support is 6 m): the Jacobian's reach, and half the colouring's period
REACH = 12
BEAM_HALF = 30  # sleepers either side of a point in the local beam its static deflection is solved on
D_LNK = 1e-3  # the finite difference in ln k
# The run's solve, set for one pass (benchmarks/bench_run_level.py --long, eleven one-pass cases):
# - the whole run one segment, up to RUN_SEGMENT_M. Cut into the map's 120 m segments, each starting
#   from its own start state, a 260 m run's level carried a spurious wave at the carriage's
#   anti-resonance (sqrt(ks/mc), 23.7 m at 120 km/h, where the bogie sees the level 4.7 times
#   less) along the whole run, with a sigma of 0.05 mm: D1 0.51-0.79 / 0.84-1.19 of the truth off;
# - Gauss-Newton undamped from the start (RUN_DAMPING): the level's first step is linear, and the
#   map's 1e-3 ridge left 31-111 noise variances after it, after which the run's load took the
#   level's signal (+7 % to +148 % off the truth);
# - five level nodes a bay (RUN_PER_BAY, 11 cm): ten fit one pass's noise (misfit 0.40-0.46 of its
#   variance) and read the level's amplitude at half the truth's.
# (one segment of 260 m took 34-74 s, three of 120 m 21-49 s; one of 1 km 440 s and 2.8 GB, D1
# 0.992 / 0.123: a segment holds at most a kilometre, and where a longer run is cut the
# start-state problem above returns)
RUN_SEGMENT_M = 1000.0
RUN_DAMPING = (1e-9, 1e-9)
RUN_PER_BAY = 5


@dataclass
class RunLevel:
    """One run's loaded level every GRID_M m of the run's chainage (its odometry), and its posterior."""

    chainage: np.ndarray
    level: np.ndarray  # m, positive down
    sd: np.ndarray  # m
    load: float  # the run's carriage load the level is under, relative to the config's
    deflection: np.ndarray  # m: the rail's static deflection on the solved support within ``level``
    notes: list[str]
    _W: sparse.csr_matrix  # (n_grid, frame.size): the loaded level's linearisation in (ln k, level)
    _asm: joint.Assembly
    _fac: object
    load_sd: float = float("nan")  # the posterior sd of the run's load (relative), linearised

    def covariance(self, G: np.ndarray) -> np.ndarray:
        """(m, m) the posterior covariance of m linear functionals of the loaded level on the grid,
        G (n_grid, m), the run's own unknowns marginalised."""
        return self._asm.covariance_of(self._fac, np.asarray(self._W.T @ G))


def _deflection(lnk: np.ndarray, first_sleeper_c: float, spacing: float, c: np.ndarray, cfg: Config) -> np.ndarray:
    """The rail top's static deflection under the leading wheelset at chainages c (m, positive
    down), each solved on the BEAM_HALF sleepers either side of it."""
    lead, squash = wheel_at_rest(cfg)
    k = np.exp(lnk)
    out = np.empty(c.size)
    for i, ci in enumerate(c):
        j = int(round((ci - first_sleeper_c) / spacing))
        j0, j1 = max(j - BEAM_HALF, 0), min(j + BEAM_HALF + 1, k.size)
        out[i] = simulation.static_state(k[j0:j1], float(ci - first_sleeper_c - j0 * spacing), cfg)[0, lead] - squash
    return out


def _deflection_jacobian(lnk: np.ndarray, first_sleeper_c: float, spacing: float, c: np.ndarray,
                         cfg: Config) -> tuple[np.ndarray, sparse.csr_matrix]:
    """The deflection at c and its Jacobian in ln k (n_c, n_s), by finite differences with the
    sleepers coloured 2 REACH apart: one perturbation moves every sleeper of a colour at once."""
    base = _deflection(lnk, first_sleeper_c, spacing, c, cfg)
    period = 2 * REACH
    near = np.rint((c - first_sleeper_c) / spacing).astype(int)
    rows, cols, vals = [], [], []
    for colour in range(period):
        lp = lnk.copy()
        lp[colour::period] += D_LNK
        d = (_deflection(lp, first_sleeper_c, spacing, c, cfg) - base) / D_LNK
        # each point's perturbed sleeper of this colour: the one within REACH of it
        s = near + ((colour - near) % period)
        s = np.where(s - near > REACH, s - period, s)
        ok = (s >= 0) & (s < lnk.size)
        rows.append(np.flatnonzero(ok))
        cols.append(s[ok])
        vals.append(d[ok])
    J = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(c.size, lnk.size))
    return base, J


def _interpolation(c: np.ndarray, nodes: np.ndarray) -> sparse.csr_matrix:
    """(n_c, n_nodes) linear interpolation from the level's nodes to c."""
    j = np.clip(np.searchsorted(nodes, c) - 1, 0, nodes.size - 2)
    t = (c - nodes[j]) / (nodes[j + 1] - nodes[j])
    i = np.arange(c.size)
    return sparse.csr_matrix((np.r_[1.0 - t, t], (np.r_[i, i], np.r_[j, j + 1])), shape=(c.size, nodes.size))


def _pointwise_variance(asm: joint.Assembly, fac, W: sparse.csr_matrix) -> np.ndarray:
    """diag(W C W^T) from the posterior's selected inverse: each point's few unknowns lie within
    the system's band (the deflection's reach and two level nodes, a few metres)."""
    out = np.zeros(W.shape[0])
    for i in range(W.shape[0]):
        u, w = W.indices[W.indptr[i] : W.indptr[i + 1]], W.data[W.indptr[i] : W.indptr[i + 1]]
        C = asm.selected_entries(fac, np.repeat(u, u.size), np.tile(u, u.size)).reshape(u.size, u.size)
        out[i] = float(w @ C @ w)
    return np.maximum(out, 0.0)


def solve_run(pd: PassData, progress=None, max_iterations: int | None = None,
              damping: tuple[float, float] = RUN_DAMPING, per_bay: int = RUN_PER_BAY,
              segment_m: float = RUN_SEGMENT_M) -> RunLevel:
    """The run's loaded level: the joint solve of ``pd`` (one run) alone, in-process; ``damping``
    (Levenberg's start and floor), ``per_bay`` (level nodes a sleeper bay) and ``segment_m`` (the
    data a segment holds) the run's own unless given (the map's: solve.LM_START and LM_FLOOR,
    joint.LEVEL_PER_BAY, joint.SEGMENT_M)."""
    from . import solve as jsolve

    cfg = joint.pass_config(pd)
    prior = pd.load if pd.load is not None else (0.0, joint.LOAD_PRIOR_SD)
    nus = [joint.Nuisance(offset=0.0, scale=1.0, load_prior=prior, load=prior[0])]
    # the sleeper grid where the odometry puts it, as the phases hold it on uneven rail: one pass's
    # grid scan moved it 230 mm (the truth: 0) for the same level, at twice the cost
    sol = jsolve.solve([pd], nus, k_mean=cfg.ce.D_mean, progress=progress, keep_posterior=True,
                       max_iterations=max_iterations or jsolve.MAX_ITERATIONS, grid_scan=1,
                       damping=damping, per_bay=per_bay, segment_m=segment_m)
    frame, (asm, fac) = sol.frame, sol.posterior
    cn = frame.node_chainage()
    x = pd.runs[0].chainage
    # the level at the run's own chainage (its odometry, as the phases give it): the solve's frame
    # holds the run moved by its offset and scale (the sleeper grid's phase it found)
    nu = sol.nuisances[0]
    x_ref = float(x[0])

    def frame_c(c_odo: np.ndarray) -> np.ndarray:
        return c_odo + nu.offset + (nu.scale - 1.0) * (c_odo - x_ref)

    lo, hi = float(np.min(x)), float(np.max(x))
    c = np.arange(math.ceil(lo / GRID_M - 1e-9), math.floor(hi / GRID_M + 1e-9) + 1) * GRID_M
    c = c[(frame_c(c) >= cn[0]) & (frame_c(c) <= cn[-1])]
    load = sol.nuisances[0].load
    cl = joint._loaded(cfg, load)
    if sol.pad[0] != 1.0 and cl.track.model == "two_layer":
        cl = cl.replace(track={"pad_stiffness": cl.track.pad_stiffness * sol.pad[0]})
    cs = frame.sleeper_chainage()
    defl, Jd = _deflection_jacobian(sol.lnk, float(cs[0]), frame.spacing, frame_c(c), cl)
    Pr = _interpolation(frame_c(c), cn)
    W = sparse.hstack([Jd, Pr]).tocsr()
    level = Pr @ sol.r + defl
    var = _pointwise_variance(asm, fac, W)
    load_sd = math.exp(load) * float(sol.nuisance_sd[0][0])  # the load's sd, relative, from its ln's
    notes = list(sol.notes) + [f"the run's level solved along the run (the joint solve of this run alone): "
                               f"{sol.iterations} iterations, load {100 * (math.exp(load) - 1):+.1f} % "
                               f"(+-{100 * load_sd:.1f} %), "
                               f"the sleeper grid {1e3 * nu.offset:+.0f} mm from the odometry's, "
                               f"misfit {sol.nu[0]:.2f} of the noise"]
    return RunLevel(c, level, np.sqrt(var), math.exp(load) - 1.0, defl, notes, W, asm, fac, load_sd=load_sd)


def split_runs(pd: PassData, max_gap_samples: int = 5) -> tuple[list[PassData], list[str]]:
    """A pass's runs as passes of their own, each cut where the IMU is silent for more than
    ``max_gap_samples`` (phases.max_gap_samples): a gap ends the level's run, and the level before
    and after it are separate runs, each with its own datum (none is bridged). Also the notes that
    say where it was cut."""
    from .passdata import Run

    out, notes = [], []
    for i, r in enumerate(pd.runs):
        bad = ~np.asarray(r.valid, bool)
        edges = np.flatnonzero(np.diff(np.r_[0, bad.astype(int), 0]))
        gaps = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a > max_gap_samples]
        lo = 0
        for a, b in gaps + [(r.acc.size, r.acc.size)]:
            if a - lo >= 2:
                out.append(PassData(pd.config, pd.noise_sd, [Run(r.t0_ns + int(round(lo * r.dt * 1e9)), r.dt,
                                                                  r.chainage[lo:a], r.acc[lo:a], r.valid[lo:a])],
                                    pd.geometry, pd.load))
            lo = b
        for a, b in gaps:
            notes.append(f"run {i}: the IMU silent for {b - a} samples at {float(r.chainage[a]):.1f} m: the level's "
                         "run ends there and a new one, with its own datum, starts after it")
    return out, notes


def write(out_dir, pd: PassData, cfg: Config, q: float | None = None) -> tuple[np.ndarray | None, list, list[str]]:
    """geometry.csv from the run's level solved along each run, and quality.csv, into out_dir:
    (the geometry rows, the grades: inference/quality.Grade, notes). Where a run's solve fails the
    phases' geometry.csv stays as it was and the note says why (nothing already computed is lost).

    The level is the Kalman smoother's over the whole run (inference/level_smoother.py, at the
    amplitude^2 q the phases read), for either vehicle: on benchmarks/bench_run_level.py's cases
    0.01-0.26 of the truth off in D1 where this run's joint solve (solve_run) was 0.10-0.39, in
    milliseconds for seconds; the full bogie's (study 4.13) 0.07-0.15 where the joint solve's was
    0.32-0.75."""
    import csv
    import os
    from pathlib import Path

    from ..inference import level_smoother, quality

    out_dir = Path(out_dir)
    rows, grades = [], []
    runs, notes = split_runs(pd, cfg.phases.max_gap_samples)
    for i, run in enumerate(runs):
        if run.runs[0].acc.size < 200:
            notes.append(f"run {i}: {run.runs[0].acc.size} samples, too few for the run's level")
            continue
        try:
            r = run.runs[0]
            rl = level_smoother.smooth_run(joint.pass_config(run), r.chainage, r.acc, r.valid, r.dt, run.noise_sd,
                                           q if q is not None else cfg.track.irregularity_scale ** 2,
                                           measured_load=pd.load)
        except (np.linalg.LinAlgError, ValueError) as exc:
            notes.append(f"run {i}: the run's level not solved ({exc}); geometry.csv is the phases'")
            return None, [], notes
        notes.append(f"run {i}: the run's level solved along the run (the Kalman smoother over the whole run)"
                     + "".join(f"; {n}" for n in rl.notes))
        rows.append(np.column_stack([rl.chainage, rl.level, rl.sd]))
        grades += quality.grade(rl.chainage, rl.level, rl.covariance, cfg.geometry.segment_m)
    if not rows:
        return None, [], notes
    geo = np.concatenate(rows)
    for name, header, body in (("geometry.csv", ("chainage_m", "level_m", "stddev_m"),
                                [[f"{a:.3f}", f"{b:.6e}", f"{c:.3e}"] for a, b, c in geo]),
                               ("quality.csv", quality.COLUMNS, [quality.csv_row(g) for g in grades])):
        tmp = out_dir / f".{name}.tmp"
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(body)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out_dir / name)
    return geo, grades, notes
