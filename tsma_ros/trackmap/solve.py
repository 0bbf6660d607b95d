"""`tsma map solve`: the joint solve of trackmap/joint.py over a window of a track's passes.

The client holds the shared unknowns and each pass's nuisances; the passes' data are scattered
to the workers once, and every Gauss-Newton iterate is one task per pass (its reduced normal
equations) plus one cheap task per pass for each trial step (its misfit). The solution is
written to the map in one transaction at the end, or not at all: a worker lost mid-solve fails
the solve and leaves the map as it was.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import belief as belief_mod
from . import joint
from .banded import NotPositiveDefinite
from .passdata import PassData

MAX_ITERATIONS = 10
TOL = 5e-3  # relative change of the objective that ends the iterations
ANNEAL = True  # weight the passes by their common misfit while far from the fit (see iterate)
UNEVEN_Q = 0.1**2  # the level's amplitude^2 (of the spectrum's) above which the rail is uneven (issue 25's)
WATCH_S = 2.0  # s between checks that every worker of the solve is still there
# Levenberg's damping (relative to the data's and the prior's own diagonal): where the map's
# solves start it, and the least it is taken down to
LM_START = 1e-3
LM_FLOOR = 1e-6
EM_MISFIT = 50.0  # the level's amplitude is re-read (EM) once the misfit is below this (noise variances)
ALIGN_HIGHPASS_M = 3.0  # the loaded levels are compared less their running mean over this
ALIGN_SHIFT_M = 3.0
ALIGN_SCALE = 3e-3
# the level at its nodes is stored this far beyond what the passes cover: a train's map prior rides
# on it from the frame's bounce's reach behind its first sample (inference/irregularity.LEAD_M)
LEVEL_MARGIN_M = 6.0


@dataclass
class Solution:
    frame: joint.Frame
    lnk: np.ndarray
    r: np.ndarray
    cov_diag: np.ndarray  # posterior variance of every shared unknown (ln k, then the level)
    q: float
    nuisances: list[joint.Nuisance]
    nuisance_sd: list[np.ndarray]  # posterior sd of each pass's load, offset, scale
    nu: list[float]  # each pass's misfit over its noise floor (per sample, in variance)
    iterations: int
    objective: float
    wall_s: float
    simulations: int
    notes: list[str] = field(default_factory=list)
    pad: tuple[float, float] = (1.0, 0.0)  # the railpad over the config's, and its ln's sd (two-layer track)
    cov_k: np.ndarray | None = None  # (n_s, belief.COV_REACH) each sleeper's ln k covariance with its next
    belief: object | None = None  # the posterior as the next solve's prior (keep_belief)
    belief_s: float = 0.0  # s spent marginalising it
    posterior: tuple | None = None  # (Assembly, its factor) at the solution (keep_posterior): covariances

    @property
    def stiffness(self) -> np.ndarray:
        return np.exp(self.lnk)

    @property
    def stddev(self) -> np.ndarray:
        return np.exp(self.lnk) * np.sqrt(self.cov_diag[: self.frame.n_s])

    @property
    def level_sd(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.cov_diag[self.frame.n_s :], 0.0))

    def geometry(self, step: float = 0.25) -> np.ndarray:
        """The unloaded level every ``step`` m: chainage, level (m, positive down), sd."""
        c = self.frame.node_chainage()
        first, last = math.ceil(c[0] / step - 1e-9), math.floor(c[-1] / step + 1e-9)
        g = np.arange(first, last + 1) * step
        sd = self.level_sd
        return np.column_stack([g, np.interp(g, c, self.r), np.interp(g, c, sd)])


def _highpass(c: np.ndarray, y: np.ndarray, width: float) -> np.ndarray:
    """y less its running mean over ``width`` m (c: its chainage, evenly spaced)."""
    step = float(np.median(np.diff(c))) if c.size > 1 else 0.25
    n = max(int(round(width / step)) | 1, 3)
    pad = n // 2
    yp = np.pad(y, pad, mode="edge")
    mean = np.convolve(yp, np.ones(n) / n, mode="valid")
    return y - mean


def _best_match(c: np.ndarray, y: np.ndarray, ref: tuple[np.ndarray, np.ndarray], pivot: float
                ) -> tuple[float, float, float]:
    """The shift and scale (about ``pivot``) that best match a high-passed level (c, y) to the
    reference's: (correlation, shift, scale)."""
    rc, ry = ref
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
    return best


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
        c, y = g[:, 0], _highpass(g[:, 0], g[:, 1], ALIGN_HIGHPASS_M)
        if ref is None:
            ref = (c, y)
            out.append((0.0, 1.0, ""))
            continue
        rr, sh, sc = _best_match(c, y, ref, pd.runs[0].chainage[0])
        best = (rr, sh, sc)
        note = "" if best[0] >= 0.5 else f"loaded level correlates only {best[0]:.2f} with the first pass's"
        out.append((best[1], best[2], note))
    offs = np.array([o for o, _, n in out if not n.startswith("no")])
    scs = np.array([s for _, s, n in out if not n.startswith("no")])
    if offs.size:
        mo, ms = float(np.mean(offs)), float(np.mean(scs))
        out = [(o - mo, s - (ms - 1.0), n) if not n.startswith("no") else (o, s, n) for o, s, n in out]
    return out


def frame_for(passes: list[PassData], nus: list[joint.Nuisance], origin: float, spacing: float,
              per_bay: int = joint.LEVEL_PER_BAY, segment_m: float = joint.SEGMENT_M) -> joint.Frame:
    """The shared unknowns: every sleeper some pass's beam holds, every level node a wheel crosses
    (``per_bay`` nodes a sleeper bay)."""
    lo_s, hi_s, lo_m, hi_m = [], [], [], []
    h = spacing / per_bay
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
    return joint.Frame(origin, spacing, s_lo, max(hi_s) - s_lo + 1, m_lo, max(hi_m) - m_lo + 1, per_bay, segment_m)


Mapper = Callable[[Callable, list], list]

# The window's frame is its passes' mean odometry, which can be a metre off: the sleeper grid's
# phase in it is not known. The data know it well (on epoch 2 of study 4.11 the objective, the
# level and the support refitted, rose by 2,200 chi-square units for 5 cm), but only within about
# a tenth of a sleeper: a solve started 0.3 m off fitted the data with the hanging sleeper two
# sleepers away. So the converged solution is tried at GRID_SCAN shifts over one sleeper spacing,
# each iterated SCAN_ITERATIONS times from it, and the one whose data fit best is kept. (Chosen
# from the flat start, by the objective after one step or three, the scan picked grids 0.16 and
# 0.24 m off on epoch 1, whose start was 0.07 m off: far from the fit the shifts rank otherwise.)
GRID_SCAN = 3  # shifts over one sleeper spacing: 0 and +-Ls/3
SCAN_ITERATIONS = 4


def serial_map(fn: Callable, args: list) -> list:
    return [fn(*a) for a in args]


def solve(passes: list[PassData], nus: list[joint.Nuisance], mapper: Mapper = serial_map, data_refs: list | None = None,
          k_mean: float = 60e6, q0: float = 1.0, spectrum: str = "low", max_iterations: int = MAX_ITERATIONS,
          progress: Callable[[str], None] | None = None, belief=None, keep_belief: bool = False,
          start: tuple | None = None, keep_posterior: bool = False, grid_scan: int = GRID_SCAN,
          damping: tuple[float, float] = (LM_START, LM_FLOOR), per_bay: int = joint.LEVEL_PER_BAY,
          segment_m: float = joint.SEGMENT_M, pad_sd: float = joint.PAD_PRIOR_SD, fit_q: bool = True,
          smooth: tuple[float, float] | None = None) -> Solution:
    """Gauss-Newton with Levenberg damping over every pass; ``mapper(fn, [args...])`` runs one call
    per pass where the pass lies (``data_refs``: the passes as the mapper's workers hold them).

    From nothing (the spectrum's prior, a flat support, the grid's phase scanned), or with
    ``belief`` (trackmap/belief.py: the map's posterior of the passes before, predicted to these
    passes' time) as the prior: started at its mean (or ``start``: ln k, level, railpad factor), in
    its frame. ``keep_belief``: the posterior as the next solve's belief, in ``Solution.belief``;
    ``keep_posterior``: the assembly and its factor, for the covariance of what is derived from the
    solution (trackmap/run_level.py). ``damping``: Levenberg's damping to start from, and its floor;
    ``per_bay``: the level's nodes a sleeper bay, and ``segment_m`` the data a pass's segment holds,
    from nothing (a belief's frame has its own); ``pad_sd``: the railpad factor's prior sd (ln) from
    nothing; ``fit_q`` False holds the level's amplitude^2 at ``q0`` (no EM): with a tiny ``q0``,
    the rail taken as smooth."""
    t_start = time.perf_counter()
    lm_floor = damping[1]
    refs = data_refs if data_refs is not None else passes
    for pd, nu in zip(passes, nus, strict=True):  # the start-state modes live here, not in a worker
        if not nu.modes:
            n_modes = len(joint.modes_of(joint.pass_config(pd)))
            nu.modes = [np.zeros(n_modes) for _ in joint.segments(pd, segment_m if belief is None
                                                                    else belief.frame.segment_m)]
    cfg0 = joint.pass_config(passes[0])
    if belief is None:
        frame = frame_for(passes, nus, cfg0.track.sleeper_offset, cfg0.track.sleeper_spacing, per_bay, segment_m)
        lnk = np.full(frame.n_s, math.log(k_mean))
        r = np.zeros(frame.n_m)
        q = q0
    else:
        frame, lnk, r, q = belief.frame, belief.lnk.copy(), belief.r.copy(), belief.q
        if start is not None:
            lnk, r = start[0].copy(), start[1].copy()
    pad0 = 0.0 if belief is None else (belief.pad_ln if start is None else math.log(start[2]))
    Q0 = joint.level_precision(frame, spectrum)

    def shared_prior(q_: float, at=None):
        if belief is not None:
            return belief
        if smooth is not None:
            return joint.SmoothSupportPrior(frame, q_, Q0, k_mean, pad_sd, smooth[0], smooth[1],
                                            lnk if at is None else at)
        return joint.SpectrumPrior(frame, q_, Q0, k_mean, pad_sd)

    sig = [float(pd.noise_sd) for pd in passes]
    nu_ratio = [1.0] * len(passes)
    sims = 0
    notes: list[str] = []

    def objective(results, lnk_, r_, q_, pad_) -> float:
        return sum(x.cost + x.local_cost for x in results) + shared_prior(q_).terms(lnk_, r_, pad_)[2]

    def iterate(st: dict, first: int, last: int) -> dict:
        """Gauss-Newton iterations first..last on the state st (lnk, r, nus, q, lm, nu_ratio, ...)."""
        lnk, r, nus, q, lm, nu_ratio = st["lnk"], st["r"], st["nus"], st["q"], st["lm"], st["nu_ratio"]
        pad_ln = st["pad_ln"]
        sims_ = 0
        for it in range(first, last + 1):
            st["it"] = it
            lin = mapper(joint.evaluate, [(ref, frame, lnk, r, nu, s * math.sqrt(v), True, pad_ln)
                                          for ref, nu, s, v in zip(refs, nus, sig, nu_ratio, strict=True)])
            sims_ += sum(x.simulations for x in lin)
            asm = joint.Assembly(frame, lin, lnk, r, q, Q0, k_mean, pad_ln, shared_prior(q, lnk))
            obj = sum(x.cost + x.local_cost for x in lin) + asm.prior_cost
            accepted, trial, obj_t, nus_t = False, [], obj, nus
            # the first step is the level's alone (and the passes' own): from a flat support and a
            # smooth rail, the support's columns are taken where the wheel force has none of the
            # level's dynamic part, and a joint first step sent the support 60 % off (a first step
            # that also moved the loads took all three of epoch 2 to -95 %: they are held too).
            # From a belief the support is not flat: nothing is held.
            hold = it == 1 and belief is None
            for _ in range(8):
                try:
                    fac = asm.factor(lm, hold_sleepers=hold, hold_border=hold)
                except NotPositiveDefinite:
                    lm *= 10.0
                    continue
                step, own = asm.step(fac)
                lnk_t, r_t, pad_t = lnk + step[: frame.n_s], r + step[frame.n_s :], pad_ln + asm.pad_step
                nus_t = [nu.updated(o) for nu, o in zip(nus, own, strict=True)]
                trial = mapper(joint.evaluate, [(ref, frame, lnk_t, r_t, nu, s * math.sqrt(v), False, pad_t)
                                                for ref, nu, s, v in zip(refs, nus_t, sig, nu_ratio, strict=True)])
                sims_ += sum(x.simulations for x in trial)
                obj_t = objective(trial, lnk_t, r_t, q, pad_t)
                if obj_t < obj:
                    accepted = True
                    lm = max(lm / 3.0, lm_floor)
                    break
                lm *= 10.0
            if progress is not None:
                nus_now = [round(x.rss_units / max(x.n, 1), 2) for x in trial]
                loads_now = [round(100 * (math.exp(n.load) - 1), 1) for n in nus_t]
                progress(f"iteration {it}: objective {obj:.6g} -> {obj_t:.6g}, damping {lm:.2g}, q {q:.3g}, "
                         f"misfit/noise {nus_now}, loads {loads_now} %")
            if not accepted:
                st["notes"].append(f"iteration {it}: no step lowered the objective (converged, or the model is off)")
                st["done"] = True
                break
            rel = (obj - obj_t) / max(abs(obj), 1e-30)
            lnk, r, nus, pad_ln = lnk_t, r_t, nus_t, pad_t
            st["last_trial"] = trial
            # the passes' weight: their noise floors, inflated by their common misfit (annealing:
            # while the model is far off, the priors keep the level from taking up the support's
            # signal; one common factor, since a pass weighted by its own misfit was left out and
            # stayed unfitted)
            common = sum(x.rss_units for x in trial) / max(sum(x.n for x in trial), 1)
            st["misfit"] = common
            if ANNEAL:
                nu_ratio = [max(common, 1.0)] * len(passes)
            # the level's amplitude (EM), once the fit is near the noise
            if fit_q and common < EM_MISFIT and belief is None:
                q = asm.em_amplitude(fac, r)
            st["obj"] = obj_t
            if rel < TOL:
                st["done"] = True
                break
        st.update(lnk=lnk, r=r, nus=nus, q=q, lm=lm, nu_ratio=nu_ratio, pad_ln=pad_ln)
        st["sims"] += sims_
        return st

    start = {"lnk": lnk, "r": r, "nus": nus, "q": q, "lm": damping[0], "nu_ratio": nu_ratio, "it": 0, "sims": 0,
             "pad_ln": pad0,
             "notes": notes, "last_trial": [], "obj": float("nan"), "misfit": float("inf"), "done": False}
    st = iterate(start, 1, max_iterations)
    if grid_scan > 1 and belief is None:  # a belief's frame is the track's: its grid is known
        # the sleeper grid's phase (see GRID_SCAN): the converged solution moved by a fraction of a
        # sleeper each way (the passes, the support and the level with them) and iterated again;
        # the one whose data fit best is the solution
        base = st
        for j in range(1, grid_scan):
            shift = frame.spacing * ((j + grid_scan // 2) % grid_scan - grid_scan // 2) / grid_scan
            cs, cn = frame.sleeper_chainage(), frame.node_chainage()
            cand = dict(base, lnk=np.interp(cs - shift, cs, base["lnk"]), r=np.interp(cn - shift, cn, base["r"]),
                        nus=[joint.Nuisance(nu.offset + shift, nu.scale, nu.load, [m.copy() for m in nu.modes],
                                            nu.load_prior, nu.offset_prior, nu.scale_prior) for nu in base["nus"]],
                        notes=list(base["notes"]), sims=0, lm=damping[0], done=False, shift=shift)
            cand = iterate(cand, 2, 1 + SCAN_ITERATIONS)
            st["sims"] += cand["sims"]
            if progress is not None:
                progress(f"grid phase {1e3 * shift:+.0f} mm: misfit {cand['misfit']:.3f} (solution "
                         f"{st['misfit']:.3f})")
            if cand["misfit"] < st["misfit"]:
                cand["sims"] = st["sims"]
                st = cand
        if st is not base:
            st["notes"].append(f"the sleeper grid's phase: moved {1e3 * st['shift']:+.0f} mm from where the passes' "
                               "mean odometry led")
            if not st["done"]:
                st = iterate(st, st["it"] + 1, st["it"] + max_iterations // 2)
    sims += st["sims"]
    lnk, r, nus, q, nu_ratio, notes = st["lnk"], st["r"], st["nus"], st["q"], st["nu_ratio"], st["notes"]
    pad_ln = st["pad_ln"]
    last_trial, obj, it = st["last_trial"], st["obj"], st["it"]
    # the posterior at the solution: one more linearisation, each pass weighted by its noise floor
    # inflated by its own misfit there (the model's error; while iterating, a pass not yet fitted
    # so weighted was left out of the fit and stayed unfitted)
    nu_ratio = ([max(x.rss_units / max(x.n, 1), 1.0) for x in last_trial] if last_trial
                else [1.0] * len(passes))
    lin = mapper(joint.evaluate, [(ref, frame, lnk, r, nu, s * math.sqrt(v), True, pad_ln)
                                  for ref, nu, s, v in zip(refs, nus, sig, nu_ratio, strict=True)])
    sims += sum(x.simulations for x in lin)
    prior = shared_prior(q, lnk)
    asm = joint.Assembly(frame, lin, lnk, r, q, Q0, k_mean, pad_ln, prior)
    fac = asm.factor(0.0)
    var, border_var = asm.variances(fac)
    pad = (math.exp(pad_ln), asm.pad_sd(fac))
    if asm.pad:
        notes.append(f"the railpad: {pad[0]:.3f} x the config's (+-{100 * pad[1]:.1f} %)")
    nus_sd = [np.sqrt(np.maximum(v, 0.0)) for v in border_var]
    out = Solution(frame, lnk, r, var, q, nus, nus_sd,
                   [x.rss_units / max(x.n, 1) for x in lin], it, float(obj), time.perf_counter() - t_start, sims,
                   notes, pad)
    out.cov_k = belief_mod.sleeper_cov(asm, fac, frame)
    if keep_posterior:
        out.posterior = (asm, fac)
    if keep_belief:
        t = time.perf_counter()
        out.belief = belief_mod.from_posterior(frame, lnk, r, pad_ln, q, asm, fac, "", [], k_mean)
        out.belief_s = time.perf_counter() - t
        out.wall_s = time.perf_counter() - t_start
    return out


# -- over the track map ----------------------------------------------------------------------


class SolveError(RuntimeError):
    """The solve could not be finished (a worker lost, the cluster gone): exit status 1, the map
    left as it was."""


@dataclass
class MapSolve:
    solution: Solution | None
    solution_id: int | None
    used: list[int]
    left_out: list[tuple[int, str]]
    summary: dict
    warnings: list[str] = field(default_factory=list)  # for the user, one line each (a belief rebuilt)

    def line(self) -> str:
        s = self.summary
        if self.solution is None:
            return (f"map solve: the belief holds {s.get('belief_passes', 0)} passes and "
                    + ("none is new: nothing to solve" if s.get("up_to_date") else "no new pass could be added"))
        if s.get("update"):
            al = s.get("innovation", [])
            return (f"map solve: {len(self.used)} new passes added to the belief (now {s['belief_passes']} passes, "
                    f"{len(self.left_out)} left out), {s['sleepers']} sleepers; loads {s['loads']}; misfit "
                    f"{s['misfit']:.2f} noise variances; {len(al)} change alerts from the innovation; "
                    f"{s['wall_s']:.1f} s")
        text = (f"map solve: {len(self.used)} passes ({len(self.left_out)} left out), {s.get('sleepers', 0)} sleepers, "
                f"loads {s.get('loads', '')}; misfit {s.get('misfit', float('nan')):.2f} noise variances; "
                f"{s.get('iterations', 0)} iterations, {s.get('wall_s', 0.0):.1f} s")
        if s.get("separation"):
            text += "; " + s["separation"]
        if "frame_sd_m" in s:
            text += (f"; the track's frame (which sleeper is which) is the passes' mean odometry, "
                     f"+-{s['frame_sd_m']:.2f} m (in the sigmas)")
        return text


def _onto_track_frame(store, track_id: str, sol: Solution) -> str:
    """Put a solution onto the track's frame: the latest stored solution's, by whole sleepers.

    A window's own frame is its passes' mean odometry, which can be a metre off (epoch 2 of study
    4.11: 0.86 m); the data fix the sleeper grid's phase in it to a centimetre (the grid scan),
    not which sleeper is which. The first solution of a track sets its frame; a later one is
    matched to it by its ln k's shape (trackmap/fusion.align) and moved by the nearest whole
    number of sleepers, so that the solutions of successive windows compare sleeper by sleeper."""
    from . import fusion

    sols = store.solutions(track_id)
    if not sols:
        return ""
    prev = store.solution_rows(int(sols[-1]["id"]))
    if prev.shape[0] < 40:
        return ""
    c = sol.frame.sleeper_chainage()
    al = fusion.align(c, sol.stiffness, prev[:, 0], prev[:, 1], sol.frame.spacing, max_shift_m=3.0,
                      max_scale=0.004)
    if not al.ok:
        return f"not matched to solution {sols[-1]['id']}'s frame ({al.reason}): its own passes' frame"
    mid = float(np.median(c))
    n = int(round((al.scale * mid + al.shift_m - mid) / sol.frame.spacing))
    if n:
        sol.frame = joint.Frame(sol.frame.origin, sol.frame.spacing, sol.frame.s_lo + n, sol.frame.n_s,
                                sol.frame.m_lo + n * sol.frame.per_bay, sol.frame.n_m, sol.frame.per_bay,
                                sol.frame.segment_m)
        for nu in sol.nuisances:
            nu.offset += n * sol.frame.spacing
    return f"onto solution {sols[-1]['id']}'s frame: {n:+d} sleepers (correlation {al.correlation:.2f})"


@dataclass(frozen=True)
class PassRef:
    """A pass as a worker reads it itself (issue 33 item 4): the map's SQLite file and the pass's
    id. The client then sends a task its pass's name, not its samples, and never holds every
    pass's data to scatter them; SQLite's WAL lets the workers read beside a writer. A worker of an
    external cluster needs the map's path on a filesystem it shares."""

    db: str
    pass_id: int


class DataUnreachable(SolveError):
    """A worker could not read a pass from the map (exit status 1, the map left as it was)."""


_READ: dict = {}  # a worker's passes read so far (the same passes come back every iterate)
READ_KEEP = 64


def _resolve(pd):
    if not isinstance(pd, PassRef):
        return pd
    hit = _READ.get(pd)
    if hit is None:
        import sqlite3

        try:
            conn = sqlite3.connect(f"file:{pd.db}?mode=ro", uri=True, timeout=30.0)
            try:
                row = conn.execute("SELECT data FROM pass_data WHERE pass_id=?", (pd.pass_id,)).fetchone()
            finally:
                conn.close()
        except sqlite3.Error as exc:
            raise DataUnreachable(f"a worker cannot read the map '{pd.db}' ({exc}): its workers need the map's "
                                  "path on a filesystem they share") from None
        if row is None:
            raise DataUnreachable(f"pass {pd.pass_id} has no measurements in '{pd.db}'")
        hit = PassData.from_blob(bytes(row[0]))
        if len(_READ) >= READ_KEEP:
            _READ.pop(next(iter(_READ)))
        _READ[pd] = hit
    return hit


def _task(pd, frame, lnk, r, nu, sigma, jacobian, pad_ln=0.0):
    """One pass's evaluation in a worker: one numba thread (one worker per core)."""
    import numba

    numba.set_num_threads(1)
    return joint.evaluate(_resolve(pd), frame, lnk, r, nu, sigma, jacobian, pad_ln)


def _initial(pass_recs, pds) -> list[joint.Nuisance]:
    """Each pass's starting offset and scale: its loaded level's match to the other passes'; where
    it has no level, the fusion's alignment (c_map = scale c + shift), else its odometry. (Aligned
    to the latest solution's level instead, a later window's passes took that frame's own scale
    error, -0.4 % on six passes, and the solve diverged with loads of -70..-80 %: each window keeps
    its own passes' mean odometry, and its solution is matched to the track's frame after.)"""
    nus = []
    for (o, s, note), rec, pd in zip(align(pds), pass_recs, pds, strict=True):
        if note.startswith("no ") and rec.shift_m is not None and rec.scale is not None:
            x_ref = pd.runs[0].chainage[0]
            o, s = rec.shift_m + (rec.scale - 1.0) * x_ref, rec.scale
        prior = pd.load if pd.load is not None else (0.0, joint.LOAD_PRIOR_SD)
        nus.append(joint.Nuisance(offset=o, scale=s, load_prior=prior, load=prior[0]))
    return nus


def _load_passes(store, track_id: str, since: str | None, until: str | None):
    """The track's passes in [since, until] that a solve can use, and those left out with why."""
    from .passdata import PassData

    store.require_track(track_id)
    recs = [p for p in store.passes(track_id)
            if (since is None or p.start_utc >= since) and (until is None or p.start_utc <= until)]
    have = store.has_data([p.id for p in recs])
    used, left, pds = [], [], []
    spacing = None
    for p in recs:
        if p.id not in have:
            why = ("a live pass: the node does not keep its measurements" if p.source == "tsma_node"
                   else "stored before the map kept measurements (ingest its bag again to include it)")
            left.append((p.id, why))
            continue
        try:
            pd = PassData.from_blob(store.pass_data(p.id))
            cfg = joint.pass_config(pd)
        except Exception as exc:  # a damaged record costs that pass, not the solve
            left.append((p.id, f"its measurements cannot be read: {str(exc).splitlines()[0]}"))
            continue
        key = (cfg.track.sleeper_spacing, cfg.track.sleeper_offset)
        if spacing is None:
            spacing = key
        if key != spacing:
            left.append((p.id, f"sleeper grid {key} differs from the window's first pass's {spacing}"))
            continue
        if pd.samples < 200:
            left.append((p.id, f"only {pd.samples} samples"))
            continue
        used.append(p)
        pds.append(pd)
    return used, left, pds


class _Cluster:
    """The solve's workers: a LocalCluster, or an existing scheduler; ``mapper`` runs one task per
    pass where its data were scattered, and fails the solve if a worker is lost."""

    def __init__(self, pds: list, workers: int, scheduler: str | None, refs: list | None = None) -> None:
        from distributed import Client, LocalCluster

        self.cluster = None
        if scheduler:
            self.client = Client(scheduler, timeout="30s")
        else:
            self.cluster = LocalCluster(n_workers=max(1, min(workers, len(pds))), threads_per_worker=1,
                                        processes=True, dashboard_address=None)
            self.client = Client(self.cluster)
        # the passes by name where the workers can read the map themselves; else scattered
        self.refs = refs if refs is not None else self.client.scatter(pds, broadcast=False)
        self.scattered = refs is None
        self.n_workers = len(self.client.scheduler_info()["workers"])

    def mapper(self, fn, args):
        from distributed import wait

        futs = [self.client.submit(_task, *a, pure=False) for a in args]
        while True:
            try:
                wait(futs, timeout=WATCH_S)
                break
            except TimeoutError:
                pass
            # a worker gone takes the passes' data scattered to it with it: the solve fails rather
            # than wait or go on without them (where the workers read the map themselves, dask runs
            # a lost worker's tasks again on the others, and the solve goes on)
            have = len(self.client.scheduler_info()["workers"])
            if have == 0 or (self.scattered and have < self.n_workers):
                raise SolveError(f"a worker was lost mid-solve ({self.n_workers} -> {have}): nothing was stored")
        return self.client.gather(futs)

    def run(self, fn: Callable, *args, **kw):
        try:
            return fn(*args, **kw)
        except (OSError, TimeoutError) as exc:
            raise SolveError(f"the solve lost its cluster: {exc}") from None
        except Exception as exc:
            if (type(exc).__module__.startswith("distributed") or type(exc).__name__ in (
                    "KilledWorker", "CommClosedError", "FutureCancelledError", "FuturesCancelledError",
                    "CancelledError")):
                raise SolveError(f"a worker was lost mid-solve ({type(exc).__name__}): nothing was stored") from None
            raise

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


class _InProcess:
    """The belief's update, one pass at a time: in this process on ``threads`` numba threads (a
    single pass's task on a cluster kept one worker busy and the others idle, and paid the
    cluster's start)."""

    def __init__(self, pds: list, threads: int) -> None:
        self.refs, self.threads = pds, threads

    def mapper(self, fn, args):
        import numba

        before = numba.get_num_threads()
        numba.set_num_threads(max(1, min(self.threads, numba.config.NUMBA_NUM_THREADS)))
        try:
            return [fn(*a) for a in args]
        finally:
            numba.set_num_threads(before)

    def run(self, fn: Callable, *args, **kw):
        return fn(*args, **kw)

    def close(self) -> None:
        pass


# a new pass whose misfit against the belief is beyond this (noise variances a sample) is not
# added: a wrong vehicle config or a bag from another track (a pass that fits is at 1-1.5)
UPDATE_MISFIT_LIMIT = 4.0


def _align_to_belief(pd: PassData, bel) -> tuple[float, float, str]:
    """A new pass's offset and scale in the belief's frame: its loaded level matched to the
    belief's unloaded one (their short waves are the rail's)."""
    g = pd.geometry
    if g.shape[0] < 40:
        return 0.0, 1.0, "no loaded level stored: aligned by its odometry"
    c = bel.frame.node_chainage()
    ref = (c, _highpass(c, bel.r, ALIGN_HIGHPASS_M))
    rr, sh, sc = _best_match(g[:, 0], _highpass(g[:, 0], g[:, 1], ALIGN_HIGHPASS_M), ref, pd.runs[0].chainage[0])
    return sh, sc, "" if rr >= 0.5 else f"loaded level correlates only {rr:.2f} with the belief's"


def _inside(frame: joint.Frame, pds: list[PassData], nus: list[joint.Nuisance]) -> bool:
    """Whether the passes' models lie within the frame (a belief's frame does not grow)."""
    f = frame_for(pds, nus, frame.origin, frame.spacing, frame.per_bay, frame.segment_m)
    return (f.s_lo >= frame.s_lo and f.s_lo + f.n_s <= frame.s_lo + frame.n_s and f.m_lo >= frame.m_lo
            and f.m_lo + f.n_m <= frame.m_lo + frame.n_m)


def _update(cl: _Cluster | _InProcess, bel, new: list, pds: list[PassData], k_mean: float, drift: tuple[float, float],
            progress, max_iterations: int):
    """The belief updated with each new pass in turn (predicted to its time, then solved against):
    (the last update's Solution, the new belief, per-pass rows, alerts, passes left out)."""
    rows, alerts, left, changes_row = [], [], [], []
    sol = None
    for i, (p, pd) in enumerate(zip(new, pds, strict=True)):
        o, sc, note = _align_to_belief(pd, bel)
        prior = pd.load if pd.load is not None else (0.0, joint.LOAD_PRIOR_SD)
        nu = joint.Nuisance(offset=o, scale=sc, load_prior=prior, load=prior[0])
        if not _inside(bel.frame, [pd], [nu]):
            left.append((p.id, "beyond the belief's frame (solve with --rebuild to take it in)"))
            continue
        days = belief_mod.days_between(bel.time_utc, p.start_utc) if bel.time_utc else 0.0
        pred = bel.predicted(days, *drift)
        ref = cl.refs[i]
        s = cl.run(solve, [pd], [nu], cl.mapper, data_refs=[ref], k_mean=k_mean, max_iterations=max_iterations,
                   progress=progress, belief=pred, keep_belief=True)
        lo = float(pd.runs[0].chainage[0]) + s.nuisances[0].offset
        hi = float(pd.runs[-1].chainage[-1]) + s.nuisances[0].offset
        covered = belief_mod.covered_sleepers(bel.frame, lo, hi)
        found, zmax = belief_mod.innovation(pred, s.lnk, s.cov_k, covered)
        z_max = float(np.max(zmax)) if zmax.size else 0.0
        if found:
            # a change found: its zones' ln k released to the prior of a solve from nothing, and the
            # pass solved again from where the first update left it, so that the belief takes the
            # change in (held to the belief there, a 35 % loss came in a third of the way, and its
            # misfit stayed)
            rel = bel.predicted(days, *drift, extra=belief_mod.released(pred, found))
            rel_start = s
            s = cl.run(solve, [pd], [s.nuisances[0]], cl.mapper, data_refs=[ref], k_mean=k_mean,
                       max_iterations=max_iterations, progress=progress, belief=rel, keep_belief=True,
                       start=(rel_start.lnk, rel_start.r, rel_start.pad[0]))
        if s.nu[0] > UPDATE_MISFIT_LIMIT:
            left.append((p.id, f"its misfit against the belief is {s.nu[0]:.1f} noise variances (a wrong vehicle "
                               "config, or another track's bag?): the belief stays as it was"))
            bel.rejected = sorted(set(bel.rejected) | {p.id})
            continue
        changes = belief_mod.change_alerts(pred, s.lnk, found, p.start_utc, p.start_utc)
        for a in changes:
            a["pass_id"] = p.id
        alerts += changes
        nb = s.belief
        nb.time_utc, nb.pass_ids, nb.rejected = p.start_utc, bel.pass_ids + [p.id], list(bel.rejected)
        nb.cover = (min(bel.cover[0], lo), max(bel.cover[1], hi))
        bel, sol = nb, s
        rows.append((p, s.nuisances[0], s.nuisance_sd[0], s.nu[0], note, days, z_max, len(found)))
        # the pass's innovation sleeper by sleeper, for the report's change panel: the belief's
        # update by it (as a relative change of the stiffness) over the sleepers it covers
        cs = bel.frame.sleeper_chainage()
        changes_row.append({"pass_id": p.id, "start_utc": p.start_utc, "c": [round(float(x), 3) for x in cs[covered]],
                            "change": [round(float(x), 4) for x in np.expm1(s.lnk - pred.lnk)[covered]]})
        if progress is not None:
            progress(f"pass {p.id} added to the belief ({days:.1f} days on): misfit {s.nu[0]:.2f}, load "
                     f"{100 * math.expm1(s.nuisances[0].load):+.1f} %, innovation |z| up to {z_max:.1f} "
                     f"({len(found)} zones beyond {belief_mod.ALERT_Z:g}), {len(changes)} change alerts")
    return sol, bel, rows, alerts, left, changes_row


def solve_map(store, track_id: str, since: str | None = None, until: str | None = None, out_dir=None,
              workers: int = 2, scheduler: str | None = None, progress: Callable[[str], None] | None = None,
              max_iterations: int = MAX_ITERATIONS, rebuild: bool = False,
              drift: tuple[float, float] = (belief_mod.STIFFNESS_DRIFT, belief_mod.LEVEL_DRIFT)) -> MapSolve:
    """The joint solve of the track's passes, stored with its window in one transaction, and written
    to ``out_dir`` (profile.csv, geometry.csv, passes.csv).

    With a window (``since``, ``until``), or ``rebuild``: from scratch over its passes. Without, the
    track's belief is updated with the passes that are not yet in it, one at a time (each
    predicted to the pass's time with ``drift``: ln k and the level per sqrt(day)), and the
    changes are each pass's innovation against it; a track without a belief (or one that cannot
    be read) is solved from scratch over every pass, and that becomes its belief."""
    import datetime as dt

    t_start = time.perf_counter()
    windowed = since is not None or until is not None
    used, left, pds = _load_passes(store, track_id, since, until)
    window = f"{since or 'the first pass'} to {until or 'the last'}"
    if not pds:
        from .store import StoreError

        raise StoreError(f"track '{track_id}' has no pass with measurements from {window}"
                         + (f" ({len(left)} left out: {left[0][1]})" if left else ""))
    bel, notes = None, []
    if not windowed and not rebuild:
        stored = store.belief(track_id)
        if stored is not None:
            try:
                bel = belief_mod.Belief.from_bytes(stored["data"])
            except belief_mod.BeliefError as exc:
                notes.append(f"{exc}: solved from scratch")
    k_mean = joint.pass_config(pds[0]).ce.D_mean
    if bel is not None:
        fresh = [(p, pd) for p, pd in zip(used, pds, strict=True) if p.id not in bel.pass_ids and p.id not in
                 bel.rejected]
        if not fresh:
            return MapSolve(None, None, [], left, {"up_to_date": True, "belief_passes": len(bel.pass_ids)})
        new, new_pds = [p for p, _ in fresh], [pd for _, pd in fresh]
        cl = _Cluster(new_pds, workers, scheduler, _refs(store, new)) if scheduler else _InProcess(new_pds, workers)
        try:
            sol, bel2, rows, alerts, left_new, changes_row = _update(cl, bel, new, new_pds, k_mean, drift, progress,
                                                                     max_iterations)
        finally:
            cl.close()
        left += left_new
        per_pass = [{"pass_id": p.id, "start_utc": p.start_utc, "load": round(math.expm1(n.load), 4),
                     "load_sd": round(float(sd[0]), 4), "offset_m": round(n.offset, 4),
                     "offset_sd_m": round(float(sd[1]), 4), "scale": round(n.scale, 6), "misfit": round(float(m), 3),
                     "days": round(days, 3), "note": note, "innovation_z_max": round(zm, 2), "zones_found": nf}
                    for p, n, sd, m, note, days, zm, nf in rows]
        if sol is None:  # every new pass left out: the belief as it was (with what it refused)
            store.conn.execute("UPDATE beliefs SET data=? WHERE track_id=?", (bel.to_bytes(), track_id))
            return MapSolve(None, None, [], left, {"up_to_date": False, "belief_passes": len(bel.pass_ids)})
        summary = {"passes": per_pass, "left_out": [{"pass_id": i, "reason": why} for i, why in left],
                   "q": bel2.q, "iterations": sol.iterations, "wall_s": round(time.perf_counter() - t_start, 2),
                   "sleepers": 0, "notes": notes + sol.notes, "misfit": float(np.mean([r[3] for r in rows])),
                   "loads": ", ".join(f"{100 * math.expm1(r[1].load):+.0f} %" for r in rows), "separation": "",
                   "update": True, "innovation": alerts, "innovation_rows": changes_row,
                   "belief_passes": len(bel2.pass_ids),
                   "drift": list(drift)}
        first_utc, last_utc = rows[0][0].start_utc, rows[-1][0].start_utc
        cover = bel2.cover
        frame_sd = bel.frame_sd
        bel2.frame_sd = bel.frame_sd
        used_ids = [r[0].id for r in rows]
    else:
        nus = _initial(used, pds)
        cl = _Cluster(pds, workers, scheduler, _refs(store, used))
        try:
            sol = cl.run(solve, pds, nus, cl.mapper, data_refs=cl.refs, k_mean=k_mean, max_iterations=max_iterations,
                         progress=progress, keep_belief=not windowed)
        finally:
            cl.close()
        had_frame = bool(store.solutions(track_id))
        sol_frame_note = _onto_track_frame(store, track_id, sol)
        if sol_frame_note:
            sol.notes.append(sol_frame_note)
        sol.notes[:0] = notes
        summary, cover = _scratch_summary(store, track_id, sol, used, left, pds, had_frame, sol_frame_note)
        first_utc, last_utc = used[0].start_utc, used[-1].start_utc
        used_ids = [p.id for p in used]
        bel2 = sol.belief
        if bel2 is not None:
            bel2.frame = sol.frame  # onto the track's frame with the solution
            bel2.time_utc, bel2.pass_ids, bel2.cover = last_utc, used_ids, cover
            bel2.frame_sd = (summary["frame_sd_m"], summary["frame_scale_sd"], summary["frame_pivot_m"])
    lo, hi = cover
    c = sol.frame.sleeper_chainage()
    inside = (c >= lo) & (c <= hi)
    fr = frame_sd if bel is not None else (summary["frame_sd_m"], summary["frame_scale_sd"],
                                           summary["frame_pivot_m"])
    sd = frame_stddev(c[inside], sol.stiffness[inside], sol.stddev[inside], *fr)
    summary["frame"] = {"sd_m": fr[0], "scale_sd": fr[1], "pivot_m": fr[2]}
    prof_rows = [(float(a), float(b), float(e)) for a, b, e in
                 zip(c[inside], sol.stiffness[inside], sd, strict=True)]
    summary["sleepers"] = len(prof_rows)
    geo = sol.geometry()
    gin = (geo[:, 0] >= lo) & (geo[:, 0] <= hi)
    geometry = [tuple(map(float, g)) for g in geo[gin]]
    if np.count_nonzero(gin) > 8:  # the track's unloaded level graded (the report's geometry table)
        from ..inference import quality

        summary["quality"] = [g.as_dict() for g in quality.grade(geo[gin, 0], geo[gin, 1], None,
                                                                  joint.pass_config(pds[0]).geometry.segment_m)]
    nodes = sol.frame.node_chainage()
    nin = (nodes >= lo - LEVEL_MARGIN_M) & (nodes <= hi + LEVEL_MARGIN_M)
    level_sd = sol.level_sd
    level = [(float(a), float(b), float(e)) for a, b, e in zip(nodes[nin], sol.r[nin], level_sd[nin], strict=True)]
    rec = {"track_id": track_id, "since_utc": since or "", "until_utc": until or "",
           "first_pass_utc": first_utc, "last_pass_utc": last_utc,
           "created_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "passes": len(used_ids),
           "left_out": len(left), "summary": json.dumps(summary)}
    if out_dir is not None:
        _write_outputs(out_dir, prof_rows, geometry, summary["passes"], left)
    stored_belief = None if bel2 is None else (bel2.time_utc, bel2.pass_ids, bel2.to_bytes())
    sid = store.add_solution(rec, prof_rows, geometry, level, belief=stored_belief)
    return MapSolve(sol, sid, used_ids, left, summary, notes)


def _refs(store, recs: list) -> list[PassRef] | None:
    """The passes as the workers read them from the map's file (None: a map with no file)."""
    path = getattr(store, "path", None)
    if path is None or not Path(path).exists():
        return None
    return [PassRef(str(Path(path).resolve()), int(p.id)) for p in recs]


def _scratch_summary(store, track_id: str, sol: Solution, used: list, left: list, pds: list, had_frame: bool,
                     frame_note: str) -> tuple[dict, tuple[float, float]]:
    """A from-scratch solution's record, and the chainage its passes' data cover."""
    # which sleeper is which: the frame is the first window's mean odometry, known to the spread of
    # its passes' offsets over the square root of their number (the sigmas above are given it)
    offs = np.array([n.offset for n in sol.nuisances])
    scs = np.array([n.scale for n in sol.nuisances])
    frame_sd = float(np.std(offs, ddof=1) / math.sqrt(offs.size)) if offs.size > 1 else joint.OFFSET_PRIOR_SD
    scale_sd = float(np.std(scs, ddof=1) / math.sqrt(scs.size)) if scs.size > 1 else joint.SCALE_PRIOR_SD
    if had_frame and frame_note.startswith("onto"):  # the track's frame: its first solution's
        first = json.loads(store.solutions(track_id)[0]["summary"])
        frame_sd = float(first.get("frame_sd_m", frame_sd))
        scale_sd = float(first.get("frame_scale_sd", scale_sd))
    # what the passes' data cover (the margins hold only the priors)
    lo = min(float(np.min(pd.runs[0].chainage)) + nu.offset for pd, nu in zip(pds, sol.nuisances, strict=True))
    hi = max(float(np.max(pd.runs[-1].chainage)) + nu.offset for pd, nu in zip(pds, sol.nuisances, strict=True))
    loads = [math.exp(n.load) - 1.0 for n in sol.nuisances]
    spread = max(loads) - min(loads)
    sep = ""
    # only where the rail is uneven does the support need the loads' spread to be told from the level
    if (len(pds) < 2 or spread < 0.05) and sol.q > UNEVEN_Q:
        sep = (f"the passes' loads span {100 * spread:.0f} %: the support cannot be told from the rail's level, "
               "and its sigma says so")
    per_pass = [{"pass_id": p.id, "start_utc": p.start_utc, "load": round(ld, 4), "load_sd": round(float(s[0]), 4),
                 "offset_m": round(n.offset, 4), "offset_sd_m": round(float(s[1]), 4), "scale": round(n.scale, 6),
                 "misfit": round(float(m), 3)}
                for p, n, s, ld, m in zip(used, sol.nuisances, sol.nuisance_sd, loads, sol.nu, strict=True)]
    summary = {"passes": per_pass, "left_out": [{"pass_id": i, "reason": why} for i, why in left],
               "q": sol.q, "iterations": sol.iterations, "wall_s": round(sol.wall_s, 2),
               "simulations": sol.simulations, "sleepers": 0, "notes": sol.notes,
               "misfit": float(np.average(sol.nu, weights=[pd.samples for pd in pds])),
               "loads": ", ".join(f"{100 * v:+.0f} %" for v in loads), "separation": sep,
               "frame_sd_m": round(frame_sd, 3), "frame_scale_sd": round(scale_sd, 6),
               "frame_pivot_m": round(0.5 * (lo + hi), 3)}
    return summary, (lo, hi)


def frame_stddev(c: np.ndarray, k: np.ndarray, sd: np.ndarray, frame_sd: float, scale_sd: float,
                 pivot: float) -> np.ndarray:
    """The stiffness's sd at each sleeper in the truth's frame: the solution's, and the frame's own
    uncertainty (issue 33 item 1). The frame is its first window's mean odometry, known to
    ``frame_sd`` m at ``pivot`` and to ``scale_sd`` in scale; a frame off by d reads the stiffness
    d along, so each sleeper gains the stiffness's slope there times the frame's sd."""
    if c.size < 3:
        return sd
    slope = np.gradient(k, c)
    d_sd = np.sqrt(frame_sd**2 + ((c - pivot) * scale_sd) ** 2)
    return np.sqrt(sd**2 + (slope * d_sd) ** 2)


def _write_outputs(out_dir, rows: list, geometry: list, per_pass: list[dict], left: list) -> None:
    from pathlib import Path

    from .service import write_csv

    out = Path(out_dir)
    write_csv(out / "profile.csv", ["chainage_m", "stiffness_n_per_m", "stddev_n_per_m"],
              [[f"{a:.3f}", f"{b:.9g}", f"{e:.6g}"] for a, b, e in rows])
    write_csv(out / "geometry.csv", ["chainage_m", "level_m", "stddev_m"],
              [[f"{a:.3f}", f"{b:.6e}", f"{e:.3e}"] for a, b, e in geometry])
    cols = ["pass_id", "start_utc", "load", "load_sd", "offset_m", "offset_sd_m", "scale", "misfit"]
    write_csv(out / "passes.csv", cols + ["note"],
              [[p[c] for c in cols] + [p.get("note", "")] for p in per_pass]
              + [[i] + [""] * (len(cols) - 1) + [f"left out: {why}"] for i, why in left])
