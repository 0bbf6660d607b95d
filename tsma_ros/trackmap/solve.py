"""`tsma map solve`: the joint solve of trackmap/joint.py over a window of a track's passes.

The client holds the shared unknowns and each pass's nuisances; the passes' data are scattered
to the workers once, and every Gauss-Newton iterate is one task per pass (its reduced normal
equations) plus one cheap task per pass for each trial step (its misfit). The solution is
written to the map in one transaction at the end, or not at all: a worker lost mid-solve fails
the solve and leaves the map as it was.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import joint
from .passdata import PassData

MAX_ITERATIONS = 10
TOL = 1e-3  # relative change of the objective that ends the iterations
ANNEAL = True
EM_MISFIT = 50.0
ALIGN_HIGHPASS_M = 3.0  # the loaded levels are compared less their running mean over this
ALIGN_SHIFT_M = 3.0
ALIGN_SCALE = 3e-3


@dataclass
class Solution:
    frame: joint.Frame
    lnk: np.ndarray
    r: np.ndarray
    cov_diag: np.ndarray  # posterior variance of every shared unknown
    cov_rr: np.ndarray  # the level's posterior covariance
    q: float
    nuisances: list[joint.Nuisance]
    nuisance_sd: list[np.ndarray]  # posterior sd of each pass's load, offset, scale
    nu: list[float]  # each pass's misfit over its noise floor (per sample, in variance)
    iterations: int
    objective: float
    wall_s: float
    simulations: int
    notes: list[str] = field(default_factory=list)

    @property
    def stiffness(self) -> np.ndarray:
        return np.exp(self.lnk)

    @property
    def stddev(self) -> np.ndarray:
        return np.exp(self.lnk) * np.sqrt(self.cov_diag[: self.frame.n_s])

    def geometry(self, step: float = 0.25) -> np.ndarray:
        """The unloaded level every ``step`` m: chainage, level (m, positive down), sd."""
        c = self.frame.node_chainage()
        first, last = math.ceil(c[0] / step - 1e-9), math.floor(c[-1] / step + 1e-9)
        g = np.arange(first, last + 1) * step
        sd = np.sqrt(np.maximum(np.diag(self.cov_rr), 0.0))
        return np.column_stack([g, np.interp(g, c, self.r), np.interp(g, c, sd)])


def _highpass(c: np.ndarray, y: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    step = float(np.median(np.diff(c))) if c.size > 1 else 0.25
    n = max(int(round(width / step)) | 1, 3)
    pad = n // 2
    yp = np.pad(y, pad, mode="edge")
    mean = np.convolve(yp, np.ones(n) / n, mode="valid")
    return c, y - mean


def align(passes: list[PassData]) -> list[tuple[float, float, str]]:
    """Each pass's (offset, scale) against the first pass's odometry, from its loaded level
    (geometry.csv): the level's short waves are the same under every pass, the support's
    deflection only a small part of them. Then shifted so the passes' mean offset and scale are
    the track frame's (each odometer's error is its own, their mean the best guess of none).
    A pass without a level keeps its odometry, with the reason."""
    ref = None
    out = []
    for pd in passes:
        g = pd.geometry
        if g.shape[0] < 40:
            out.append((0.0, 1.0, "no loaded level stored: aligned by its odometry"))
            continue
        c, y = _highpass(g[:, 0], g[:, 1], ALIGN_HIGHPASS_M)
        if ref is None:
            ref = (c, y)
            out.append((0.0, 1.0, ""))
            continue
        rc, ry = ref
        pivot = pd.runs[0].chainage[0]
        best = (-np.inf, 0.0, 1.0)
        for sc in 1.0 + np.arange(-ALIGN_SCALE, ALIGN_SCALE + 1e-12, 5e-4):
            for sh in np.arange(-ALIGN_SHIFT_M, ALIGN_SHIFT_M + 1e-9, 0.02):
                cm = c + sh + (sc - 1.0) * (c - pivot)
                inside = (cm > rc[0] + 1.0) & (cm < rc[-1] - 1.0)
                if inside.sum() < 40:
                    continue
                a = y[inside]
                b = np.interp(cm[inside], rc, ry)
                den = math.sqrt(float(a @ a) * float(b @ b))
                rr = float(a @ b) / den if den > 0 else -np.inf
                if rr > best[0]:
                    best = (rr, float(sh), float(sc))
        note = "" if best[0] >= 0.5 else f"loaded level correlates only {best[0]:.2f} with the first pass's"
        out.append((best[1], best[2], note))
    offs = np.array([o for o, _, n in out if not n.startswith("no")])
    scs = np.array([s for _, s, n in out if not n.startswith("no")])
    if offs.size:
        mo, ms = float(np.mean(offs)), float(np.mean(scs))
        out = [(o - mo, s - (ms - 1.0), n) if not n.startswith("no") else (o, s, n) for o, s, n in out]
    return out


def frame_for(passes: list[PassData], nus: list[joint.Nuisance], origin: float, spacing: float) -> joint.Frame:
    """The shared unknowns: every sleeper some pass's beam holds, every level node a wheel crosses."""
    lo_s, hi_s, lo_m, hi_m = [], [], [], []
    h = spacing / joint.LEVEL_PER_BAY
    for pd, nu in zip(passes, nus, strict=True):
        cfg = joint.pass_config(pd)
        behind = joint._behind(cfg)
        x_ref = pd.runs[0].chainage[0]
        for r in pd.runs:
            xt = r.chainage + nu.offset + (nu.scale - 1.0) * (r.chainage - x_ref)
            a, b = float(xt.min()) - joint.LEAD_M, float(xt.max())
            lo_s.append(math.floor((a - behind - origin) / spacing) - joint.BEHIND_SLEEPERS - 2)
            hi_s.append(math.ceil((b - origin) / spacing) + joint.AHEAD_SLEEPERS + 2)
            lo_m.append(math.floor((float(xt.min()) - behind - origin) / h) - 4)
            hi_m.append(math.ceil((b - origin) / h) + 4)
    s_lo, m_lo = min(lo_s), min(lo_m)
    return joint.Frame(origin, spacing, s_lo, max(hi_s) - s_lo + 1, m_lo, max(hi_m) - m_lo + 1)


Mapper = Callable[[Callable, list], list]


def serial_map(fn: Callable, args: list) -> list:
    return [fn(*a) for a in args]


def solve(passes: list[PassData], nus: list[joint.Nuisance], mapper: Mapper = serial_map, data_refs: list | None = None,
          k_mean: float = 60e6, q0: float = 1.0, spectrum: str = "low", max_iterations: int = MAX_ITERATIONS,
          progress: Callable[[str], None] | None = None) -> Solution:
    """Gauss-Newton with Levenberg damping over every pass; ``mapper(fn, [args...])`` runs one call
    per pass where the pass lies (``data_refs``: the passes as the mapper's workers hold them)."""
    t_start = time.perf_counter()
    refs = data_refs if data_refs is not None else passes
    cfg0 = joint.pass_config(passes[0])
    frame = frame_for(passes, nus, cfg0.track.sleeper_offset, cfg0.track.sleeper_spacing)
    lnk = np.full(frame.n_s, math.log(k_mean))
    r = np.zeros(frame.n_m)
    q = q0
    w_eig, V = joint.level_prior(frame, q, spectrum)
    sig = [float(pd.noise_sd) for pd in passes]
    nu_ratio = [1.0] * len(passes)
    sims = 0
    notes: list[str] = []

    def objective(results, lnk_, r_, q_) -> float:
        _, _, pc = joint.prior_system(frame, lnk_, r_, q_, w_eig, V, k_mean)
        return sum(x.cost + x.local_cost for x in results) + pc

    lm = 1e-3
    obj = None
    last_trial = []
    it = 0
    H = None
    for it in range(1, max_iterations + 1):
        lin = mapper(joint.evaluate, [(ref, frame, lnk, r, nu, s * math.sqrt(v), True)
                                      for ref, nu, s, v in zip(refs, nus, sig, nu_ratio, strict=True)])
        sims += sum(x.simulations for x in lin)
        Pm, grad, pc = joint.prior_system(frame, lnk, r, q, w_eig, V, k_mean)
        obj = sum(x.cost + x.local_cost for x in lin) + pc
        H = Pm.copy()
        g = grad.copy()
        for x in lin:
            H[np.ix_(x.idx, x.idx)] += x.H
            g[x.idx] += x.g
        accepted = False
        # the first step is the level's alone (and the passes' own): from a flat support and a
        # smooth rail, the support's columns are taken where the wheel force has none of the
        # level's dynamic part, and a joint first step sent the support 60 % off
        free = np.arange(frame.size) if it > 1 else np.arange(frame.n_s, frame.size)
        for _ in range(8):
            D = np.diag(H).copy()
            step = np.zeros(frame.size)
            Hf = H[np.ix_(free, free)] + lm * np.diag(D[free])
            step[free] = -np.linalg.solve(Hf, g[free])
            lnk_t, r_t = lnk + step[: frame.n_s], r + step[frame.n_s :]
            nus_t = [nu.updated(-x.b - x.B @ step[x.idx]) for nu, x in zip(nus, lin, strict=True)]
            trial = mapper(joint.evaluate, [(ref, frame, lnk_t, r_t, nu, s * math.sqrt(v), False)
                                            for ref, nu, s, v in zip(refs, nus_t, sig, nu_ratio, strict=True)])
            sims += sum(x.simulations for x in trial)
            obj_t = objective(trial, lnk_t, r_t, q)
            if obj_t < obj:
                accepted = True
                lm = max(lm / 3.0, 1e-6)
                break
            lm *= 10.0
        if progress is not None:
            nus_now = [round(x.rss_units / max(x.n, 1), 2) for x in trial]
            progress(f"iteration {it}: objective {obj:.6g} -> {obj_t:.6g}, damping {lm:.2g}, q {q:.3g}, "
                     f"misfit/noise {nus_now}")
        if not accepted:
            notes.append(f"iteration {it}: no step lowered the objective (converged, or the model is off)")
            break
        rel = (obj - obj_t) / max(abs(obj), 1e-30)
        lnk, r, nus = lnk_t, r_t, nus_t
        last_trial = trial
        # the passes' weight: their noise floors, inflated by their common misfit (annealing: while
        # the model is far off, the priors keep the level from taking up the support's signal; one
        # common factor, since a pass weighted by its own misfit was left out and stayed unfitted)
        common = sum(x.rss_units for x in trial) / max(sum(x.n for x in trial), 1)
        if ANNEAL:
            nu_ratio = [max(common, 1.0)] * len(passes)
        # the level's amplitude: one EM step on the posterior at the new iterate
        if common < EM_MISFIT:  # the level's amplitude, once the fit is near the noise
            cov = np.linalg.inv(H)
            q = joint.em_amplitude(frame, r, cov[frame.n_s :, frame.n_s :], q, w_eig, V)
        obj = obj_t
        if rel < TOL:
            break
    # the posterior at the solution: one more linearisation, each pass weighted by its noise floor
    # inflated by its own misfit there (the model's error; while iterating, a pass not yet fitted
    # so weighted was left out of the fit and stayed unfitted)
    nu_ratio = [max(x.rss_units / max(x.n, 1), 1.0) for x in last_trial]
    lin = mapper(joint.evaluate, [(ref, frame, lnk, r, nu, s * math.sqrt(v), True)
                                  for ref, nu, s, v in zip(refs, nus, sig, nu_ratio, strict=True)])
    sims += sum(x.simulations for x in lin)
    Pm, _, _ = joint.prior_system(frame, lnk, r, q, w_eig, V, k_mean)
    H = Pm
    for x in lin:
        H[np.ix_(x.idx, x.idx)] += x.H
    cov = np.linalg.inv(H)
    nus_sd = []
    for x in lin:
        C = x.Hll_inv + x.B @ cov[np.ix_(x.idx, x.idx)] @ x.B.T
        nus_sd.append(np.sqrt(np.maximum(np.diag(C)[:3], 0.0)))
    return Solution(frame, lnk, r, np.diag(cov).copy(), cov[frame.n_s :, frame.n_s :].copy(), q, nus, nus_sd,
                    [x.rss_units / max(x.n, 1) for x in lin], it, float(obj), time.perf_counter() - t_start, sims,
                    notes)
