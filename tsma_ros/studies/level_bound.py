"""The limit before the target (issue 35): how well can one pass, and how well can 2, 4 and 6,
tell the rail's longitudinal level in the D1 band (3-25 m, EN 13848's)?

Passes over a 60 m window of uniform 60 MN/m support on the two-layer track, on a rail level drawn
from the low spectrum at half its amplitude, at 100-140 km/h with carriage loads -8 to +30 % (not
given), a 2e-3 m/s^2 sensor floor. The shared unknowns are the track frame's (trackmap/joint.py):
ln k per sleeper (prior: ce.D_mean +- LNK_PRIOR) and the unloaded level at ten nodes a bay (prior:
the spectrum's); each pass's load, odometry and start state are eliminated (trackmap/bound.py),
linearised at the truth. The level's posterior covariance then bounds any estimate's D1 error: the
band-passed error's variance over the band-passed level's, over the window's inner 40 m (the D1
filter's edges and the data's ends out), and the correlation an estimate at the bound reaches,
sqrt(1 - that). The unloaded level is bounded; the loaded one that geometry.csv gives adds the
static deflection on the support, which varies along the track by far less than the level does.

A vehicle is known to a few percent: ``one_pass_vehicle`` bounds one pass's loaded level again with
the secondary suspension's stiffness and damping and the primary's stiffness unknown as well
(VEHICLE_SD each, in ln), from the pass's dense Jacobian. At 120 km/h the carriage on its
secondary is a vibration absorber for the bogie at sqrt(ks/mc) (1.41 Hz: 23.7 m of rail), where
the bogie's response to the level is 4.7 times below a rigid follower's; what that band's reading
depends on is these parameters and the load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import make_config
from ..model.irregularity import D1_M, Irregularity, band_passed
from ..trackmap import bound, run_level

SPEEDS = (120.0, 100.0, 140.0, 116.0, 124.0, 108.0)
LOADS = (0.10, -0.08, 0.30, 0.05, 0.20, -0.02)
SIGMA = 2e-3
Q = 0.5**2
X0, X1 = 10.0, 70.0
INNER_M = 10.0  # m left out at each end of the window
VEHICLE_SD = 0.03  # ln: the vehicle's suspension known to a few percent (the brief's)


@dataclass
class Row:
    passes: int
    error_ratio: float  # D1 error std over the D1 level's std, at the bound
    correlation: float  # the D1 correlation an estimate at the bound reaches
    loaded_ratio: float = float("nan")  # the same for the level under the pass's own load (one pass)
    # one pass's loaded level by the dense route (one_pass_vehicle): the vehicle exact, and its
    # suspension known to VEHICLE_SD
    loaded_dense: tuple[float, float] = (float("nan"), float("nan"))


def band_operator(n: int, step: float, band_m: tuple[float, float] = D1_M) -> np.ndarray:
    """(n, n) model/irregularity.band_passed (the scoring's filter) as a matrix: it is linear, so
    its columns are the filtered unit vectors."""
    x = np.arange(n) * step
    return np.column_stack([band_passed(Irregularity(x, e)) if band_m == D1_M else
                            band_passed(Irregularity(x, e), band_m) for e in np.eye(n)])


def compute() -> list[Row]:
    lp = bound.linearised_passes(make_config(), SPEEDS, LOADS, X0, X1, SIGMA, Q)
    frame, prior, F, prior_rr = lp.frame, lp.prior, lp.info, lp.level_cov
    B = band_operator(frame.n_m, frame.step)
    c = frame.node_chainage()
    inner = (c >= X0 + INNER_M) & (c <= X1 - INNER_M)
    Bi = B[inner]
    ns = frame.n_s
    truth_var = float(np.trace(Bi @ prior_rr @ Bi.T))
    # the loaded level of the first pass, r + the static deflection on the support under its load:
    # what one pass's geometry.csv gives (trackmap/run_level.py), its Jacobian in (ln k, r)
    cfg = make_config()
    cl = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1.0 + LOADS[0])})
    cs = frame.sleeper_chainage()
    _, Jd = run_level._deflection_jacobian(np.full(ns, math.log(cfg.ce.D_mean)), float(cs[0]), frame.spacing, c, cl)
    J = np.hstack([Jd.toarray(), np.eye(frame.n_m)])
    rows = []
    for n in (1, 2, 4, 6):
        full = np.linalg.inv(prior + sum(F[:n]))
        ratio = float(np.trace(Bi @ full[ns:, ns:] @ Bi.T)) / truth_var
        row = Row(n, math.sqrt(ratio), math.sqrt(max(1.0 - ratio, 0.0)))
        if n == 1:
            row.loaded_ratio = math.sqrt(float(np.trace(Bi @ J @ full @ J.T @ Bi.T)) / truth_var)
            row.loaded_dense = (one_pass_vehicle(1e-6), one_pass_vehicle(VEHICLE_SD))
        rows.append(row)
    return rows


def one_pass_vehicle(vehicle_sd: float, speed_kmh: float = SPEEDS[0], load: float = LOADS[0]) -> float:
    """One pass's loaded-level bound (D1 error std over the truth's) with the secondary's ks and cs
    and the primary's kp unknown to ``vehicle_sd`` in ln, beside its load, odometry and start state:
    the pass's Jacobian dense (one segment, its columns' tails expanded from the chain), the
    vehicle's columns by finite differences, every unknown but the track's eliminated."""
    from dataclasses import asdict

    from ..inference.level_prior import dense
    from ..model import simulation
    from ..trackmap import joint
    from ..trackmap.passdata import PassData, Run
    from ..trackmap.solve import frame_for

    cfg = make_config()
    dt, v = cfg.integrator.dt, speed_kmh / 3.6
    x = X0 + v * dt * np.arange(int((X1 - X0) / (v * dt)))
    pd = PassData(asdict(cfg), SIGMA, [Run(0, dt, x, np.zeros(x.size), np.ones(x.size, bool))])
    nu = joint.Nuisance(load=math.log(1.0 + load))
    frame = frame_for([pd], [nu], cfg.track.sleeper_offset, cfg.track.sleeper_spacing)
    nu.modes = [np.zeros(len(joint.modes_of(cfg)))]
    lnk = np.full(frame.n_s, math.log(cfg.ce.D_mean))
    Qm = dense(joint.level_precision(frame)) / Q
    cov = np.linalg.inv(Qm)
    r = np.linalg.cholesky(cov) @ np.random.default_rng(3).standard_normal(frame.n_m)
    (seg,) = joint.segments(pd)
    cl = joint._loaded(cfg, nu.load)
    sm = joint._segment_model(pd, seg, frame, nu, cl, SIGMA)
    k, lv = joint._beam_k(sm, frame, lnk), joint._beam_level(sm, frame, r)
    Jw, gidx, Jl, _, chain = joint._segment_jacobian(pd, seg, 0, frame, lnk, r, nu, cfg, sm, k, lv, SIGMA)
    J = chain.expand(Jw, sm.w) if chain is not None else Jw.toarray()
    gidx = np.asarray(gidx)

    def acc(c) -> np.ndarray:
        return simulation.simulate_batch(k[None, :], sm.x, c, joint._start(k, sm, c, lv, nu.modes[0]), lv)[0][0]

    base = acc(cl)
    Jv = np.column_stack([sm.w * (acc(cl.replace(vehicle={key: getattr(cl.vehicle, key) * math.exp(1e-3)})) - base)
                          / 1e-3 for key in ("ks", "cs", "kp")])
    shared = gidx >= 0
    Jx = np.zeros((J.shape[0], frame.size))
    Jx[:, gidx[shared]] = J[:, shared]
    own = np.hstack([J[:, ~shared], Jl, Jv])
    prec = np.concatenate([1.0 / joint.modes_prior(cl) ** 2,
                           1.0 / np.array([joint.LOAD_PRIOR_SD, joint.OFFSET_PRIOR_SD, joint.SCALE_PRIOR_SD]) ** 2,
                           np.full(3, 1.0 / vehicle_sd**2)])
    Hxo = Jx.T @ own
    F = Jx.T @ Jx - Hxo @ np.linalg.solve(own.T @ own + np.diag(prec), Hxo.T)
    prior = np.zeros((frame.size, frame.size))
    prior[np.arange(frame.n_s), np.arange(frame.n_s)] = 1.0 / joint.LNK_PRIOR**2
    prior[frame.n_s :, frame.n_s :] = Qm
    full = np.linalg.inv(prior + F)
    c = frame.node_chainage()
    Bi = band_operator(frame.n_m, frame.step)[(c >= X0 + INNER_M) & (c <= X1 - INNER_M)]
    _, Jd = run_level._deflection_jacobian(lnk, float(frame.sleeper_chainage()[0]), frame.spacing, c, cl)
    W = Bi @ np.hstack([Jd.toarray(), np.eye(frame.n_m)])
    return math.sqrt(float(np.trace(W @ full @ W.T)) / float(np.trace(Bi @ cov @ Bi.T)))


def smoother_bound(vehicle: dict | None = None, start: str = "in motion", speed_kmh: float = SPEEDS[0],
                   x0: float = X0, x1: float = X1, edge_m: float = INNER_M) -> float:
    """One pass's loaded-level bound from the level smoother's own model (inference/level_smoother.py,
    the vehicle above its wheelsets on the track's static compliance; the full bogie's two
    wheelsets and its sensor's place): the D1 error std over the truth's over x0..x1 less edge_m at
    either end, the load known, the run begun ``start``: "in motion" (the start state unknown: the
    stationary state of a vehicle long in motion) or "at rest" (in static equilibrium on the
    level). The model is linear and Gaussian, so the posterior does not depend on the data's
    values: the smoother's covariance on zero data is the bound."""
    from scipy import linalg

    from ..inference import level_smoother as ls
    from ..model import irregularity as irr

    cfg = make_config().replace(vehicle=vehicle or {})
    dt, v = cfg.integrator.dt, speed_kmh / 3.6
    x = x0 + v * dt * np.arange(int((x1 - x0) / (v * dt)))
    run = ls.smooth_run(cfg, x, np.zeros(x.size), np.ones(x.size, bool), dt, SIGMA, Q, load_sd=0.0)
    sm = run._sm
    assert sm._filters is not None
    sm.weights = {k: float(k[0] == start) for k in sm._filters}
    c = run.chainage
    step = float(c[1] - c[0])
    inner = (c >= x0 + edge_m) & (c <= x1 - edge_m)
    Bi = band_operator(c.size, step)[inner]
    post = run.covariance(Bi.T)
    # the spectrum's covariance on the grid: its two states in space, stationary, at lags k step
    wr, wc = irr.OMEGA_R, irr.OMEGA_C
    F = np.array([[0.0, 1.0], [-wr * wc, -(wr + wc)]])
    P2 = linalg.solve_continuous_lyapunov(F, -np.diag([0.0, math.pi * irr.A_V["low"] * wc**2 * Q]))
    E, M, cov = linalg.expm(F * step), P2.copy(), np.empty(c.size)
    for k in range(c.size):
        cov[k] = M[0, 0]
        M = E @ M
    lag = np.abs(np.arange(c.size)[:, None] - np.arange(c.size)[None, :])
    return math.sqrt(float(np.trace(post)) / float(np.trace(Bi @ cov[lag] @ Bi.T)))


def markdown(rows: list[Row]) -> str:
    lines = ["", "## The rail's level from one pass and from many: the bound (issue 35: the limit first)", "",
             "The linearised bound (`tsma_ros/studies/level_bound.py`): a 60 m window of the two-layer track "
             "(60 MN/m), the low spectrum x0.5, 100-140 km/h, loads -8 to +30 % not given, a 2e-3 m/s^2 sensor "
             "floor; each pass's load, odometry and start state and the support marginalised. The D1 band "
             f"({D1_M[0]:g}-{D1_M[1]:g} m, model/irregularity.band_passed: a zero-phase Butterworth, the "
             f"scoring's own filter) over the window's inner {X1 - X0 - 2 * INNER_M:g} m. The unloaded level is "
             "the rail's own; the loaded one, what one pass's geometry.csv gives, adds the static deflection on "
             "the support under the pass's load (its Jacobian in ln k, trackmap/run_level.py). The issue's targets "
             "for one pass: correlation >= 0.9, error std <= 0.35 of the truth's.", "",
             "| passes | D1 error std / truth's, unloaded level, at the bound | D1 correlation at the bound | "
             "loaded level, at the bound |", "|---|---|---|---|"]
    for r in rows:
        loaded = "" if math.isnan(r.loaded_ratio) else f"{r.loaded_ratio:.3f}"
        lines.append(f"| {r.passes} | {r.error_ratio:.3f} | {r.correlation:.3f} | {loaded} |")
    one = next((r for r in rows if r.passes == 1 and not math.isnan(r.loaded_dense[0])), None)
    if one is not None:
        lines += ["", f"One pass's loaded level again by the dense route (`one_pass_vehicle`: the pass's Jacobian "
                  f"expanded, every unknown but the track's eliminated): **{one.loaded_dense[0]:.3f}** with the "
                  f"vehicle exact, **{one.loaded_dense[1]:.3f}** with the secondary's stiffness and damping and the "
                  f"primary's stiffness unknown to +-{100 * VEHICLE_SD:g} % each. Linearised, the vehicle's few "
                  "percent cost one pass little; what they cost beyond the linearisation is measured beside it."]
    lines += ["", "Measured beside it (docs/evaluation.md, \"The run's level\", benchmarks/bench_run_level.py): one "
              "pass's loaded level solved along the run 0.10 and 0.31 of the truth off on two 75 m rails at x0.5, "
              "0.17, 0.31 and 0.39 on three 260 m runs (with the map's solve settings 0.45, 0.49 and 0.32, 0.62, "
              "0.29); stitched from the phases 0.87; the joint solve of six passes 0.016 (study 4.11's track).", ""]
    return "\n".join(lines)
