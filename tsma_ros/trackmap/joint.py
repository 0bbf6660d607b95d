"""The joint solve over a fleet's passes: one support stiffness per sleeper and one rail level,
shared by every pass, with each pass's own nuisances marginalised.

Why many passes: one pass over uneven rail cannot tell the rail's level from the support's
deflection under it (both move the wheel the same way). But the level stays where it is while the
deflection scales with the wheel load, and loads differ from pass to pass (an empty and a full
commuter train by 20-40 % of the carriage). Fitted together, the passes separate them.

The unknowns, in the track's frame (sleeper s at ``sleeper_offset + s Ls``, level node m at
``sleeper_offset + m Ls / LEVEL_PER_BAY``):

- shared: ln k of every sleeper any pass's model touches, and the rail top's unloaded level r at
  every node any wheelset crosses (positive down), with priors ln k ~ N(ln ce.D_mean,
  LNK_PRIOR^2) and r ~ N(0, q C0 + eps I), C0 the German spectrum's covariance at unit amplitude
  (inference/irregularity.prior_covariance), q its amplitude^2 read by EM from the posterior;
- per pass: its chainage offset and scale against the track frame (``c = x + o + (s - 1)(x -
  x_ref)``), its carriage load (ln of the factor on ``vehicle.mc``: a measured load is its prior),
  and per segment its vehicle's start state (the start-state modes of inference/initial_state).

Gauss-Newton with Levenberg damping on the data of every pass (trackmap/solve.py), re-linearised
at every iterate. A pass's normal equations are computed where the pass lies (``evaluate``: a
dask task per pass); the client eliminates the pass's own unknowns (a Schur complement,
``PassResult.reduced``) and sums. The residuals are the inference model's; the Jacobian is its
one-step linearisation model's, by finite differences, each column run only from the checkpoint
before the wheel first feels its parameter until DECAY_M after the wheels have left it, on a beam
of the rail near the wheels, and continued as the vehicle's free response from its state there
(model/sensitivity.py, which the train's phase solvers share):
a column costs about 10 m of simulation on a 20 m beam instead of the pass on its whole beam. The
response is exactly linear in r (the contact is a linear spring), and each level column is the
response to one node's hat.

A pass is cut into segments of at most SEGMENT_M of data, each simulated on its own beam from
LEAD_M before its first sample (the lead-in's data are the segment before's), so a pass costs in
proportion to its length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..inference import initial_state
from ..model import sensitivity, simulation
from .passdata import PassData

LEVEL_PER_BAY = 10  # level nodes per sleeper bay: 5 left 1.4 noise sigmas of misfit, 10 0.13 (issue 25)
SEGMENT_M = 120.0  # m of data per segment
LEAD_M = 6.0  # m simulated before a segment's first datum (the bogie's memory of the level behind)
BEHIND_SLEEPERS = 6  # beam sleepers behind the rearmost wheelset at a segment's start
AHEAD_SLEEPERS = 12  # ... and ahead of the leading one at its end (END_M of issue 25: free end 6 m off)
LNK_PRIOR = 20.0 / 60.0  # the paper's ce.D_std over ce.D_mean, per sleeper (ln k)
NUGGET_M = 2e-6  # m: the level's variance floor at every node (keeps the prior's precision finite)
LOAD_PRIOR_SD = 0.15  # ln: a carriage's load not measured (empty to crush load is -10..+40 %)
OFFSET_PRIOR_SD = 2.0  # m: an odometer's offset against the track
SCALE_PRIOR_SD = 3e-3  # an odometer's scale error
H_LNK = 1e-2  # finite-difference steps: ln k,
H_LEVEL = 1e-4  # m of level (the response is linear: any step is exact but for round-off),
H_LOAD = 1e-2  # ln of the load,
H_OFFSET = 2e-3  # m of offset,
H_SCALE = 2e-4  # of scale


@dataclass
class Frame:
    """The solve's global unknowns: sleepers s_lo.. and level nodes m_lo.. of the track frame."""

    origin: float  # chainage of sleeper 0 (track.sleeper_offset)
    spacing: float
    s_lo: int
    n_s: int
    m_lo: int
    n_m: int

    @property
    def step(self) -> float:
        return self.spacing / LEVEL_PER_BAY

    @property
    def size(self) -> int:
        return self.n_s + self.n_m

    def sleeper_chainage(self) -> np.ndarray:
        return self.origin + (self.s_lo + np.arange(self.n_s)) * self.spacing

    def node_chainage(self) -> np.ndarray:
        return self.origin + (self.m_lo + np.arange(self.n_m)) * self.step


@dataclass
class Nuisance:
    """One pass's own unknowns."""

    offset: float = 0.0
    scale: float = 1.0
    load: float = 0.0  # ln of the factor on vehicle.mc
    modes: list[np.ndarray] = field(default_factory=list)  # per segment, the start-state correction
    load_prior: tuple[float, float] = (0.0, LOAD_PRIOR_SD)
    offset_prior: float = 0.0
    scale_prior: float = 1.0

    def vector(self) -> np.ndarray:
        return np.concatenate([[self.load, self.offset, self.scale]] + self.modes)

    def updated(self, step: np.ndarray) -> Nuisance:
        v = self.vector() + step
        out, i = [], 3
        for m in self.modes:
            out.append(v[i : i + m.size].copy())
            i += m.size
        return Nuisance(float(v[1]), float(v[2]), float(v[0]), out, self.load_prior, self.offset_prior,
                        self.scale_prior)


@dataclass
class Segment:
    j0: int  # the first simulated sample (the static start)
    ja: int  # data: samples ja+1 .. jb
    jb: int
    run: int


def segments(pd: PassData) -> list[Segment]:
    """Each run cut into segments of at most SEGMENT_M of travel."""
    out = []
    for i, r in enumerate(pd.runs):
        x = r.chainage
        n = x.size
        if n < 3:
            continue
        cuts = [0]
        while cuts[-1] < n - 1:
            nxt = int(np.searchsorted(x, x[cuts[-1]] + SEGMENT_M))
            cuts.append(min(max(nxt, cuts[-1] + 2), n - 1))
        if len(cuts) > 2 and x[cuts[-1]] - x[cuts[-2]] < 0.25 * SEGMENT_M:  # no short tail segment
            cuts.pop(-2)
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            j0 = a if a == 0 else max(int(np.searchsorted(x, x[a] - LEAD_M)), 0)
            out.append(Segment(j0, a, b, i))
    return out


def pass_config(pd: PassData) -> Config:
    from ..config import make_config

    return make_config({k: v for k, v in pd.config.items()})


def _loaded(cfg: Config, load: float) -> Config:
    return cfg.replace(vehicle={"mc": cfg.vehicle.mc * math.exp(load)})


def _lin(cfg: Config) -> Config:
    """The linearisation model: the inference model on fewer steps a sample (the Jacobian on the
    model itself converged no faster, at twice the cost)."""
    it = cfg.integrator
    sub = it.linearisation_substeps or it.substeps
    return cfg if sub == it.substeps else cfg.replace(integrator={"substeps": sub})


def _behind(cfg: Config) -> float:
    return cfg.vehicle.wheelbase if cfg.vehicle.model == "bogie" else 0.0


@dataclass
class _Seg:
    """A segment's model: beam, positions, level points, start state, weights."""

    s_b0: int  # the beam's first sleeper (track frame)
    n_b: int
    m0: int  # the level points' first node (track frame)
    n_pts: int
    x: np.ndarray  # (T+1,) model-frame positions of the leading wheelset
    xt: np.ndarray  # (T+1,) track-frame chainage of the leading wheelset
    target: np.ndarray  # (T,)
    w: np.ndarray  # (T,) weight: valid / sigma, 0 in the lead-in


def _segment_model(pd: PassData, seg: Segment, frame: Frame, nu: Nuisance, cfg: Config, sigma: float,
                   offset: float | None = None, scale: float | None = None) -> _Seg:
    r = pd.runs[seg.run]
    x_ref = pd.runs[0].chainage[0]
    o = nu.offset if offset is None else offset
    s = nu.scale if scale is None else scale
    xo = r.chainage[seg.j0 : seg.jb + 1]
    xt = xo + o + (s - 1.0) * (xo - x_ref)
    Ls, h = frame.spacing, frame.step
    behind = _behind(cfg)
    s_b0 = int(math.floor((xt[0] - behind - frame.origin) / Ls)) - BEHIND_SLEEPERS
    s_b1 = int(math.ceil((xt[-1] - frame.origin) / Ls)) + AHEAD_SLEEPERS
    m0 = int(math.floor((xt[0] - behind - frame.origin) / h)) - 2
    m1 = int(math.ceil((xt[-1] - frame.origin) / h)) + 2
    x = xt - (frame.origin + s_b0 * Ls)
    target = r.acc[seg.j0 + 1 : seg.jb + 1]
    w = r.valid[seg.j0 + 1 : seg.jb + 1].astype(float) / sigma
    w[: max(seg.ja - seg.j0, 0)] = 0.0  # the lead-in's data belong to the segment before
    return _Seg(s_b0, s_b1 - s_b0 + 1, m0, m1 - m0 + 1, x, xt, target, w)


def _beam_k(sm: _Seg, frame: Frame, lnk: np.ndarray) -> np.ndarray:
    """The beam's stiffness: the solve's ln k, its edge value beyond the frame."""
    g = np.clip(sm.s_b0 + np.arange(sm.n_b) - frame.s_lo, 0, frame.n_s - 1)
    return np.exp(lnk[g])


def _beam_level(sm: _Seg, frame: Frame, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The level points (model frame) and heights: the solve's r, zero beyond the frame."""
    m = sm.m0 + np.arange(sm.n_pts)
    g = m - frame.m_lo
    inside = (g >= 0) & (g < frame.n_m)
    y = np.where(inside, r[np.clip(g, 0, frame.n_m - 1)], 0.0)
    ix = frame.origin + m * frame.step - (frame.origin + sm.s_b0 * frame.spacing)
    return ix, y


# The carriage's bounce (about 1.4 Hz, 2 % damped on Table 1's secondary) lasts seconds: a pass's
# start finds it moving on uneven rail (millimetres, centimetres a second), and its tail outlives
# every column's horizon (below). Its start state is a nuisance here, with the other DOFs'.
CARRIAGE_PRIOR = (2e-3, 2e-2)  # m, m/s


def modes_of(cfg: Config) -> tuple[tuple[int, int], ...]:
    return ((0, 0), (1, 0)) + initial_state.modes_for(cfg.vehicle)


def modes_prior(cfg: Config) -> np.ndarray:
    return np.concatenate([CARRIAGE_PRIOR, initial_state.prior_scale(initial_state.modes_for(cfg.vehicle))])


def _start(k: np.ndarray, sm: _Seg, cfg: Config, level: tuple, delta: np.ndarray) -> np.ndarray:
    st = simulation.static_state(k, float(sm.x[0]), cfg, level)
    return initial_state.perturbed(st, delta, modes_of(cfg))


@dataclass
class PassResult:
    """One pass's contribution: its misfit, and (``jacobian``) its normal equations."""

    cost: float  # sum of squared weighted residuals
    n: int  # weighted samples
    rss_units: float  # sum of squared residuals over the noise floor's variance (for the pass's nu)
    idx: np.ndarray | None = None  # (F,) global indices of the footprint
    local_cost: float = 0.0  # the locals' prior term
    simulations: int = 0
    blocks: tuple | None = None  # (H_gg, H_gl, H_ll, g_g, g_l) before the locals are eliminated

    def reduced(self, damping: float, hold: int = 0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The normal equations with the pass's own unknowns eliminated, their block damped by
        ``damping`` (Levenberg-Marquardt: a load or offset step is held back like any other), the
        first ``hold`` of them (load, offset, scale) held where they are:
        (H, g, B = H_ll^-1 H_lg, b = H_ll^-1 g_l, H_ll^-1)."""
        Hgg, Hgl, Hll, gg, gl = self.blocks
        Hd = Hll + damping * np.diag(np.diag(Hll))
        if hold:
            i = np.arange(hold)
            Hd[i, i] += 1e12 * (np.diag(Hll)[:hold] + 1.0)
        Hll_inv = np.linalg.inv(Hd)
        B = Hll_inv @ Hgl.T
        b = Hll_inv @ gl
        return Hgg - Hgl @ B, gg - Hgl @ b, B, b, Hll_inv


def _local_prior(nu: Nuisance, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(precision diag, prior mean) of the pass's locals: load, offset, scale, modes."""
    mu_l, sd_l = nu.load_prior
    prec = [1.0 / sd_l**2, 1.0 / OFFSET_PRIOR_SD**2, 1.0 / SCALE_PRIOR_SD**2]
    mean = [mu_l, nu.offset_prior, nu.scale_prior]
    scale = modes_prior(cfg)
    for m in nu.modes:
        prec += list(1.0 / scale**2)
        mean += [0.0] * m.size
    return np.array(prec), np.array(mean)


def evaluate(pd: PassData, frame: Frame, lnk: np.ndarray, r: np.ndarray, nu: Nuisance, sigma: float,
             jacobian: bool = False) -> PassResult:
    """The pass's weighted misfit on the inference model at (lnk, r, nu); with ``jacobian`` its
    normal equations in the global unknowns with its own eliminated."""
    cfg0 = pass_config(pd)
    cfg = _loaded(cfg0, nu.load)
    segs = segments(pd)
    modes = modes_of(cfg)
    if len(nu.modes) != len(segs):
        nu.modes = [np.zeros(len(modes)) for _ in segs]
    cost, n, sims = 0.0, 0, 0
    L = 3 + sum(m.size for m in nu.modes)
    foot: dict[int, int] = {}
    blocks = []  # (global indices, J_g (T, f), J_l (T, L), e (T,))
    for si, seg in enumerate(segs):
        if seg.jb - seg.j0 < 2:
            continue
        sm = _segment_model(pd, seg, frame, nu, cfg, sigma)
        k = _beam_k(sm, frame, lnk)
        level = _beam_level(sm, frame, r)
        st0 = _start(k, sm, cfg, level, nu.modes[si])
        acc, _ = simulation.simulate_batch(k[None, :], sm.x, cfg, st0, level)
        sims += 1
        e = sm.w * (acc[0] - sm.target)
        cost += float(e @ e)
        n += int(np.count_nonzero(sm.w))
        if not jacobian:
            continue
        Jg, gidx, Jl_seg, s_sims = _segment_jacobian(pd, seg, si, frame, lnk, r, nu, cfg0, sm, k, level, sigma)
        sims += s_sims
        Jl = np.zeros((e.size, L))
        Jl[:, :3] = Jl_seg[:, :3]
        off = 3 + sum(m.size for m in nu.modes[:si])
        Jl[:, off : off + len(modes)] = Jl_seg[:, 3:]
        for gi in gidx:
            if gi not in foot:
                foot[gi] = len(foot)
        blocks.append((gidx, Jg, Jl, e))
    rss_units = cost * sigma**2 / max(float(pd.noise_sd) ** 2, 1e-30)
    out = PassResult(cost, n, rss_units, simulations=sims)
    prec_l, mean_l = _local_prior(nu, cfg)
    dl = nu.vector() - mean_l
    out.local_cost = float(np.sum(prec_l * dl**2))
    if not jacobian:
        return out
    F = len(foot)
    Hgg, Hgl, Hll = np.zeros((F, F)), np.zeros((F, L)), np.diag(prec_l)
    gg, gl = np.zeros(F), prec_l * dl
    for gidx, Jg, Jl, e in blocks:
        p = np.array([foot[i] for i in gidx])
        Hgg[np.ix_(p, p)] += Jg.T @ Jg
        Hgl[p] += Jg.T @ Jl
        Hll += Jl.T @ Jl
        gg[p] += Jg.T @ e
        gl += Jl.T @ e
    out.idx = np.array(sorted(foot, key=foot.get), dtype=int)
    out.blocks = (Hgg, Hgl, Hll, gg, gl)  # reduced where they are summed (PassResult.reduced)
    return out


def _segment_jacobian(pd: PassData, seg: Segment, si: int, frame: Frame, lnk: np.ndarray, r: np.ndarray,
                      nu: Nuisance, cfg0: Config, sm: _Seg, k: np.ndarray, level: tuple, sigma: float
                      ) -> tuple[np.ndarray, list[int], np.ndarray, int]:
    """The segment's weighted Jacobian on the linearisation model: (T, f) in its global unknowns
    (their indices), and (T, 3 + modes) in the load, offset, scale and start-state modes."""
    cfg = _loaded(cfg0, nu.load)
    lin = _lin(cfg)
    T = sm.target.size
    modes = modes_of(cfg)
    delta = nu.modes[si]
    Ls, h = frame.spacing, frame.step
    behind = _behind(cfg)
    st0 = _start(k, sm, lin, level, delta)
    # the parameters, in the beam's and the level points' indices, with their global indices: a
    # level node's global index follows the sleepers'
    params, gidx = [], []
    xt, x_lo = sm.xt, frame.origin + sm.s_b0 * Ls  # the model frame's origin in the track's
    for kind, count, first, lo, n, pitch, g0 in (("k", sm.n_b, sm.s_b0, frame.s_lo, frame.n_s, Ls, 0),
                                                 ("r", sm.n_pts, sm.m0, frame.m_lo, frame.n_m, h, frame.n_s)):
        for i in range(count):
            gi = first + i - lo
            if not 0 <= gi < n:
                continue
            y = frame.origin + (first + i) * pitch - x_lo
            p = sensitivity.sleeper_local((i,), lin) if kind == "k" else sensitivity.level_local(i, y, h)
            if p.first > xt[-1] - x_lo or p.last + behind < xt[0] - x_lo:
                continue
            params.append(p)
            gidx.append(g0 + gi)

    def start(K: np.ndarray, Y: np.ndarray) -> np.ndarray:
        return _start(K, sm, lin, (level[0], Y), delta)

    base, J, sims = sensitivity.jacobian(k, sm.x, lin, st0, level, params, {"k": H_LNK, "r": H_LEVEL}, start)
    # the locals: load, offset, scale and the start-state modes, over the whole segment
    Jl = np.zeros((T, 3 + len(modes)))
    lin_l = _lin(_loaded(cfg0, nu.load + H_LOAD))
    st_l = _start(k, sm, lin_l, level, delta)
    acc_l, _ = simulation.simulate_batch(k[None, :], sm.x, lin_l, st_l, level)
    Jl[:, 0] = (acc_l[0] - base) / H_LOAD
    for col, o, s, hh in ((1, nu.offset + H_OFFSET, nu.scale, H_OFFSET),
                          (2, nu.offset, nu.scale + H_SCALE, H_SCALE)):
        sm2 = _segment_model(pd, seg, frame, nu, cfg, sigma, offset=o, scale=s)
        sm2.s_b0 = sm.s_b0
        x2 = sm2.xt - (frame.origin + sm.s_b0 * Ls)
        st2 = initial_state.perturbed(simulation.static_state(k, float(x2[0]), lin, level), delta, modes)
        acc2, _ = simulation.simulate_batch(k[None, :], x2, lin, st2, level)
        Jl[:, col] = (acc2[0] - base) / hh
    sims += 3

    def sim_states(S: np.ndarray) -> np.ndarray:
        return simulation.simulate_batch(np.repeat(k[None, :], S.shape[0], axis=0), sm.x, lin, S, level)[0]

    _, G = initial_state.response(sim_states, st0, np.ones(T), modes)
    sims += len(modes) + 1
    Jl[:, 3:] = G
    w = sm.w[:, None]
    return J * w, gidx, Jl * w, sims


# -- the client's side: sum, solve, iterate ---------------------------------------------------


def level_prior(frame: Frame, q: float, spectrum: str = "low") -> tuple[np.ndarray, np.ndarray]:
    """The level's prior covariance's eigen-decomposition at unit amplitude: (w, V)."""
    from ..inference.irregularity import PRIOR_BAND_M, prior_covariance

    C0 = prior_covariance(frame.n_m, frame.step, spectrum, PRIOR_BAND_M)
    w, V = np.linalg.eigh(C0)
    return np.maximum(w, 0.0), V


def prior_system(frame: Frame, lnk: np.ndarray, r: np.ndarray, q: float, w: np.ndarray, V: np.ndarray,
                 k_mean: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The shared unknowns' prior: precision (n, n), gradient at (lnk, r), and its cost."""
    n = frame.size
    Pm = np.zeros((n, n))
    ns = frame.n_s
    Pm[np.arange(ns), np.arange(ns)] = 1.0 / LNK_PRIOR**2
    lam = 1.0 / (q * w + NUGGET_M**2)
    Pr = (V * lam[None, :]) @ V.T
    Pm[ns:, ns:] = Pr
    d = np.concatenate([lnk - math.log(k_mean), r])
    grad = Pm @ d
    return Pm, grad, float(d @ grad)


def em_amplitude(frame: Frame, r_mean: np.ndarray, cov_rr: np.ndarray, q: float, w: np.ndarray,
                 V: np.ndarray) -> float:
    """The level's amplitude^2 by one EM step: the posterior's second moment in the prior's
    significant eigen-directions, over their unit-amplitude variances."""
    use = q * w > 100.0 * NUGGET_M**2
    if not np.any(use):
        return q
    Vu = V[:, use]
    a = Vu.T @ r_mean
    c = np.einsum("ij,jk,ki->i", Vu.T, cov_rr, Vu)
    return float(np.mean((a**2 + c) / w[use]))
