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
  LNK_PRIOR^2) and r ~ N(0, q Q0^-1), Q0 the German spectrum's precision at unit amplitude, banded
  (inference/level_prior.py), q its amplitude^2 read by EM from the posterior;
- per pass: its chainage offset and scale against the track frame (``c = x + o + (s - 1)(x -
  x_ref)``), its carriage load (ln of the factor on ``vehicle.mc``: a measured load is its prior),
  and per segment its vehicle's start state (the start-state modes of inference/initial_state).

Gauss-Newton with Levenberg damping on the data of every pass (trackmap/solve.py), re-linearised
at every iterate. A pass's normal equations are computed where the pass lies (``evaluate``: a
dask task per pass), banded along the track with the pass's own unknowns as a border; the client
sums them into one banded system with a border (``Assembly``, trackmap/banded.py): memory and
work linear in the track's length, where the dense system grew with its square and cube. The
residuals are the inference model's; the Jacobian is its
one-step linearisation model's, by finite differences, each column run only from the checkpoint
before the wheel first feels its parameter until DECAY_M after the wheels have left it, on a beam
of the rail near the wheels, and continued as the vehicle's free response from its state there
(model/sensitivity.py, which the train's phase solvers share):
a column costs about 10 m of simulation on a 20 m beam instead of the pass on its whole beam. The
response is exactly linear in r (the contact is a linear spring), and each level column is the
response to one node's hat. A column's tail, the vehicle's free response after its horizon, lasts
the whole segment (the carriage's bounce, 2 % damped, for seconds): it would couple every
parameter with every later one. So it is handed over, at the next of the points every HANDOVER_M,
to one chain of vehicle states carried along the segment (sensitivity.Chain, the state's
transition between points, the free response from each): auxiliary unknowns of the linearisation,
banded, held to their transitions by rows CHAIN_WEIGHT times what they do to the data.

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
from . import banded
from .passdata import PassData

LEVEL_PER_BAY = 10  # level nodes per sleeper bay: 5 left 1.4 noise sigmas of misfit, 10 0.13 (issue 25)
SEGMENT_M = 120.0  # m of data per segment
LEAD_M = 6.0  # m simulated before a segment's first datum (the bogie's memory of the level behind)
BEHIND_SLEEPERS = 6  # beam sleepers behind the rearmost wheelset at a segment's start
AHEAD_SLEEPERS = 12  # ... and ahead of the leading one at its end (END_M of issue 25: free end 6 m off)
LNK_PRIOR = 20.0 / 60.0  # the paper's ce.D_std over ce.D_mean, per sleeper (ln k)
LOAD_PRIOR_SD = 0.15  # ln: a carriage's load not measured (empty to crush load is -10..+40 %)
OFFSET_PRIOR_SD = 2.0  # m: an odometer's offset against the track
SCALE_PRIOR_SD = 3e-3  # an odometer's scale error
H_LNK = 1e-2  # finite-difference steps: ln k,
H_LEVEL = 1e-4  # m of level (the response is linear: any step is exact but for round-off),
H_LOAD = 1e-2  # ln of the load,
H_OFFSET = 2e-3  # m of offset,
H_SCALE = 2e-4  # of scale
H_PAD = 1e-2  # ln of the railpad's stiffness
# The railpad's stiffness (two-layer track) is one more unknown shared by every pass: the ln of a
# factor on each pass's configured pad, its prior N(0, PAD_PRIOR_SD^2) (studded rubber pads vary
# by a quarter with temperature, ageing and clip load). Held at the config's, a pad 20 % softer
# took six passes to 2.1 % as 3-sleeper means with the truth inside +-1 sigma at 21 % of the
# sleepers; the same passes tell the pad to 0.5 % (their information on its ln: 47,000).
# Carrying its prior in the sigma instead (Sherman-Morrison) added 0.4 % to the variances and
# changed nothing: the data know the pad, so it is solved for.
PAD_PRIOR_SD = 0.25
HANDOVER_M = 4.0  # m between the points where the columns' tails are handed to one chain (sensitivity.Chain)
# how hard the chain holds: its rows weigh a state's disagreement CHAIN_WEIGHT times what that state
# does to the data over one handover interval (the tails to 1e-4 of their cost). Harder is not
# better: the system's condition grows with its square (at 1e4 the eliminated equations were lost
# to round-off, at 1e3 a pass's smallest diagonals were)
CHAIN_WEIGHT = 1e2
MODES_HANDOVER = 2  # the start-state modes' tails join the chain at its second point (8 m on: the track settled)


@dataclass
class Frame:
    """The solve's global unknowns: sleepers s_lo.. and level nodes m_lo.. of the track frame."""

    origin: float  # chainage of sleeper 0 (track.sleeper_offset)
    spacing: float
    s_lo: int
    n_s: int
    m_lo: int
    n_m: int
    per_bay: int = LEVEL_PER_BAY  # level nodes a sleeper bay
    segment_m: float = SEGMENT_M  # m of data per segment of a pass (segments)

    @property
    def step(self) -> float:
        return self.spacing / self.per_bay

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


def segments(pd: PassData, segment_m: float = SEGMENT_M) -> list[Segment]:
    """Each run cut into segments of at most ``segment_m`` of travel."""
    out = []
    for i, r in enumerate(pd.runs):
        x = r.chainage
        n = x.size
        if n < 3:
            continue
        cuts = [0]
        while cuts[-1] < n - 1:
            nxt = int(np.searchsorted(x, x[cuts[-1]] + segment_m))
            cuts.append(min(max(nxt, cuts[-1] + 2), n - 1))
        if len(cuts) > 2 and x[cuts[-1]] - x[cuts[-2]] < 0.25 * segment_m:  # no short tail segment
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


# the order of the banded unknowns along the track (trackmap/banded.py): by chainage, then kind
# (a sleeper and the level node at it share a chainage), then index; the client orders every
# pass's unknowns with the shared ones by the same keys, so a pass's band is a part of the whole's
RANK_SLEEPER, RANK_NODE, RANK_CHAIN, RANK_MODE = 0, 1, 2, 3
N_GLOBAL = 3  # a pass's unknowns over its whole length (the border): load, offset, scale


def band_order(keys: np.ndarray, ranks: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.lexsort((idx, ranks, keys))


@dataclass
class PassResult:
    """One pass's contribution: its misfit, and (``jacobian``) its normal equations.

    The normal equations are over the pass's local unknowns u: the shared ones its data touch
    (``idx``, global shared indices), its segments' chain states and start-state modes, in band order
    (``band_order`` of ``keys``, ``ranks``, ``uidx``), then its border unknowns:
    H = [[A (lower band ``band``), B], [B^T, D]], gradient (g_u, g_b); the border is the pass's load,
    offset and scale."""

    cost: float  # sum of squared weighted residuals
    n: int  # weighted samples
    rss_units: float  # sum of squared residuals over the noise floor's variance (for the pass's nu)
    idx: np.ndarray | None = None  # (F,) global shared indices of the footprint
    local_cost: float = 0.0  # the locals' prior term
    simulations: int = 0
    keys: np.ndarray | None = None  # (n_u,) chainage key of each local unknown, in band order
    ranks: np.ndarray | None = None
    uidx: np.ndarray | None = None  # shared: global shared index; chain state: its index in the pass
    band: np.ndarray | None = None  # (w + 1, n_u) lower band of A
    border: tuple | None = None  # (B (n_u, nb), D (nb, nb), g_u (n_u,), g_b (nb,))
    damp: np.ndarray | None = None  # (n_u,) the data's diagonal in the unknowns (0 for the chains' states)
    pad: tuple | None = None  # the railpad's column against u (band order), the border, itself, and e

    @property
    def n_shared(self) -> int:
        return 0 if self.idx is None else int(self.idx.size)

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """The full H and g over u then the border (small windows: the bound's)."""
        from ..inference.level_prior import dense

        B, D, gu, gb = self.border
        B = B.toarray() if hasattr(B, "toarray") else B
        A = dense(self.band)
        return np.block([[A, B], [B.T, D]]), np.concatenate([gu, gb])

    def reduced(self, damping: float, hold: int = 0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The normal equations in the shared footprint ``idx`` with the pass's own unknowns (its
        modes and border) eliminated, their block damped by ``damping``, the first ``hold`` of
        the border held: (H, g, B = H_ll^-1 H_lg, b = H_ll^-1 g_l, H_ll^-1), dense (the bound's
        small windows; the solve itself keeps them banded)."""
        H, g = self.dense()
        nbp = self.border[1].shape[0]
        mine = (self.ranks == RANK_CHAIN) | (self.ranks == RANK_MODE)
        shared = np.flatnonzero(~mine)
        # the pass's own: its chains' states, its modes (in Nuisance.vector's order), the border
        modes = np.flatnonzero(self.ranks == RANK_MODE)
        modes = modes[np.argsort(self.uidx[modes])]
        own = np.concatenate([np.flatnonzero(self.ranks == RANK_CHAIN), self.ranks.size + np.arange(nbp), modes])
        # the footprint in idx's order
        shared = shared[np.argsort(self.uidx[shared])]
        Hgg, Hgl, Hll = H[np.ix_(shared, shared)], H[np.ix_(shared, own)], H[np.ix_(own, own)].copy()
        Hd = Hll + damping * np.diag(np.diag(Hll))
        if hold:
            i = own.size - nbp - modes.size + np.arange(hold)
            Hd[i, i] += 1e12 * (np.diag(Hll)[i] + 1.0)
        Hll_inv = np.linalg.inv(Hd)
        Bm = Hll_inv @ Hgl.T
        b = Hll_inv @ g[own]
        return Hgg - Hgl @ Bm, g[shared] - Hgl @ b, Bm, b, Hll_inv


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


def shared_keys(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """The shared unknowns' band keys (chainage) and ranks, in the shared vector's order."""
    return (np.concatenate([frame.sleeper_chainage(), frame.node_chainage()]),
            np.concatenate([np.full(frame.n_s, RANK_SLEEPER), np.full(frame.n_m, RANK_NODE)]))


def evaluate(pd: PassData, frame: Frame, lnk: np.ndarray, r: np.ndarray, nu: Nuisance, sigma: float,
             jacobian: bool = False, pad_ln: float = 0.0) -> PassResult:
    """The pass's weighted misfit on the inference model at (lnk, r, nu) and the railpad at
    exp(pad_ln) times its config's; with ``jacobian`` its normal equations (PassResult), banded
    along the track with its border, and on a two-layer track its share of the pad's (PassResult.pad)."""
    cfg0 = pass_config(pd)
    if pad_ln and cfg0.track.model == "two_layer":
        cfg0 = cfg0.replace(track={"pad_stiffness": cfg0.track.pad_stiffness * math.exp(pad_ln)})
    cfg = _loaded(cfg0, nu.load)
    segs = segments(pd, frame.segment_m)
    modes = modes_of(cfg)
    nm = len(modes)
    if len(nu.modes) != len(segs):
        nu.modes = [np.zeros(nm) for _ in segs]
    cost, n, sims = 0.0, 0, 0
    blocks = []  # (si, global shared indices, J_g (T, f), J_l (T, 3 + modes), e (T,), mode key)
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
        Jg, gidx, Jl_seg, s_sims, chain = _segment_jacobian(pd, seg, si, frame, lnk, r, nu, cfg0, sm, k, level,
                                                             sigma)
        sims += s_sims
        jp = None
        if cfg.track.model == "two_layer":
            cfg_p = cfg.replace(track={"pad_stiffness": cfg.track.pad_stiffness * math.exp(H_PAD)})
            acc_p, _ = simulation.simulate_batch(k[None, :], sm.x, cfg_p, _start(k, sm, cfg_p, level, nu.modes[si]),
                                                 level)
            jp = sm.w * (acc_p[0] - acc[0]) / H_PAD
            sims += 1
        blocks.append((si, np.asarray(gidx, dtype=int), Jg, Jl_seg, e, chain, sm, jp))
    rss_units = cost * sigma**2 / max(float(pd.noise_sd) ** 2, 1e-30)
    out = PassResult(cost, n, rss_units, simulations=sims)
    prec_l, mean_l = _local_prior(nu, cfg)
    dl = nu.vector() - mean_l
    out.local_cost = float(np.sum(prec_l * dl**2))
    if not jacobian:
        return out
    return _normal_equations(out, blocks, frame, prec_l, dl, nm, len(segs))


def _normal_equations(out: PassResult, blocks: list, frame: Frame, prec_l: np.ndarray, dl: np.ndarray, nm: int,
                      n_segs: int) -> PassResult:
    """The pass's normal equations from its segments' weighted Jacobians: the design matrix sparse
    (a column is non-zero only where its parameter acts, its tail handed to the segment's chain),
    the band over the shared unknowns, the chains' states and the segments' start-state modes, the
    border over the pass's load, offset and scale."""
    from scipy import sparse

    foot = np.unique(np.concatenate([b[1][b[1] >= 0] for b in blocks])) if blocks else np.zeros(0, dtype=int)
    pad_h, pad_hh, pad_g = None, 0.0, 0.0  # the railpad column's D^T j_p, j_p^T j_p and j_p^T e
    sk, sr = shared_keys(frame)
    # the chains' states: every segment's handover points 1.., nd each, at their chainage; the
    # modes at their segment's start
    z_keys, z_first = [], []
    nz = 0
    mode_keys = np.zeros(n_segs * nm)
    for si, _, _, _, _, ch, sm, _ in blocks:
        nd = ch.f.shape[0] if ch is not None and ch.f is not None else 0
        pts = np.arange(1, ch.points) if nd else np.zeros(0, dtype=int)
        z_first.append((nz, nd))
        for i in pts:
            z_keys += [float(sm.xt[i * ch.spacing])] * nd
        nz += pts.size * nd
        mode_keys[si * nm : (si + 1) * nm] = float(sm.xt[0])
    n_sh = foot.size
    n_u = n_sh + nz + n_segs * nm
    nbp = N_GLOBAL
    keys = np.concatenate([sk[foot], np.array(z_keys), mode_keys])
    ranks = np.concatenate([sr[foot], np.full(nz, RANK_CHAIN), np.full(n_segs * nm, RANK_MODE)])
    uidx = np.concatenate([foot, np.arange(nz), np.arange(n_segs * nm)])
    col_of = {g: i for i, g in enumerate(foot.tolist())}
    order = band_order(keys, ranks, uidx)
    pos = np.empty(n_u, dtype=int)
    pos[order] = np.arange(n_u)
    to_band = np.concatenate([pos, n_u + np.arange(nbp)])  # a design column's place: band order, then the border
    designs = []
    g = np.zeros(n_u + nbp)
    damp = np.zeros(n_u)  # the data's own diagonal, for Levenberg's scaling (the chain rows left out)
    for (si, gidx, Jg, Jl, e, ch, sm, jp), (z0, nd) in zip(blocks, z_first, strict=True):
        T = e.size
        # each column's unknown: a shared one, or (gidx -1 - m) this segment's mode m
        ucol = np.array([col_of[i] if i >= 0 else n_sh + nz + si * nm + (-1 - i) for i in gidx.tolist()], dtype=int)
        rows, cols, vals = [], [], []
        Jc = Jg.tocoo()
        rows.append(Jc.row)
        cols.append(ucol[Jc.col])
        vals.append(Jc.data)
        damp += np.bincount(cols[-1], weights=vals[-1] ** 2, minlength=n_u)
        # the border: load, offset, scale
        rows.append(np.repeat(np.arange(T), N_GLOBAL))
        cols.append(n_u + np.tile(np.arange(N_GLOBAL), T))
        vals.append(Jl.ravel())
        n_rows = T
        if nd:
            # the chain's states act on the data from their point to the next (the weighted free
            # response), and are held to their transition and handovers by rows of their own
            sp = ch.spacing
            wt = sm.w
            for i in range(1, ch.points):
                t = np.arange(i * sp, min((i + 1) * sp, T))
                zc = n_sh + z0 + (i - 1) * nd + np.arange(nd)
                rows.append(np.repeat(t, nd))
                cols.append(np.tile(zc, t.size))
                vals.append((wt[t, None] * ch.f[:, t - i * sp].T).ravel())
            scale = CHAIN_WEIGHT * np.sqrt(np.sum((np.median(wt) * ch.f) ** 2, axis=1))
            phi = ch.phi
            for i in range(1, ch.points):
                zc = n_sh + z0 + (i - 1) * nd + np.arange(nd)
                rr = n_rows + np.arange(nd)
                rows.append(rr)
                cols.append(zc)
                vals.append(scale)
                if i > 1:
                    rows.append(np.repeat(rr, nd))
                    cols.append(np.tile(zc - nd, nd))
                    vals.append((-scale[:, None] * phi).ravel())
                n_rows += nd
            for c, i, du in ch.handovers:
                rows.append(T + (i - 1) * nd + np.arange(nd))
                cols.append(np.full(nd, ucol[c]))
                vals.append(-scale * du)
        Dm = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), to_band[np.concatenate(cols)])),
                               shape=(n_rows, n_u + nbp))
        designs.append(Dm)
        g += Dm.T @ np.concatenate([e, np.zeros(n_rows - T)])
        if jp is not None:
            pad_h = (0.0 if pad_h is None else pad_h) + Dm.T @ np.concatenate([jp, np.zeros(n_rows - T)])
            pad_hh += float(jp @ jp)
            pad_g += float(jp @ e)
    # H = sum of the segments' D^T D, in band order (g too), then the pass's own unknowns' prior:
    # load, offset, scale on the border, the modes in the band
    ab = np.zeros((max((banded.row_bandwidth(Dm, n_u) for Dm in designs), default=0) + 1, n_u))
    Bu, Dbb = np.zeros((n_u, nbp)), np.zeros((nbp, nbp))
    for Dm in designs:
        banded.gram_add(ab, Bu, Dbb, Dm, n_u)
    prior_u = np.zeros(n_u)
    prior_u[n_sh + nz :] = prec_l[N_GLOBAL:]
    ab[0] += prior_u[order]
    Dbb += np.diag(prec_l[:N_GLOBAL])
    gp = np.zeros(n_u)
    gp[n_sh + nz :] = prec_l[N_GLOBAL:] * dl[N_GLOBAL:]
    g[:n_u] += gp[order]
    g[n_u:] += prec_l[:N_GLOBAL] * dl[:N_GLOBAL]
    damp[n_sh + nz :] += prec_l[N_GLOBAL:]
    B = sparse.csc_matrix(Bu)
    out.idx, out.keys, out.ranks, out.uidx = foot, keys[order], ranks[order], uidx[order]
    out.band, out.border = ab, (B, Dbb, g[:n_u], g[n_u:])
    out.damp = damp[order]
    if pad_h is not None:
        out.pad = (pad_h[:n_u], pad_h[n_u:], pad_hh, pad_g)
    return out


def _segment_jacobian(pd: PassData, seg: Segment, si: int, frame: Frame, lnk: np.ndarray, r: np.ndarray,
                      nu: Nuisance, cfg0: Config, sm: _Seg, k: np.ndarray, level: tuple, sigma: float
                      ) -> tuple[np.ndarray, list[int], np.ndarray, int]:
    """The segment's weighted Jacobian on the linearisation model: (T, f) in its global unknowns
    (their indices) and its start-state modes, sparse (CSC), and (T, 3), dense, in the load,
    offset and scale."""
    from scipy import sparse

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

    out = sensitivity.jacobian(k, sm.x, lin, st0, level, params, {"k": H_LNK, "r": H_LEVEL}, start,
                               handover_m=HANDOVER_M)
    base, J, sims = out[:3]
    chain = out[3] if len(out) > 3 else None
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

    # the start-state modes: columns like the parameters' (marked -1 - mode in gidx), their tails
    # handed to the chain at its first point (DECAY_M on: the track settled), or whole where there
    # is no chain
    nm = len(modes)
    hp = MODES_HANDOVER
    if chain is not None and chain.f is not None and T > hp * chain.spacing:
        h = hp * chain.spacing
        steps_m = np.array([initial_state._STEP[row] for row, _ in modes])
        starts = [st0] + [initial_state.perturbed(st0, steps_m[i] * np.eye(nm)[i], modes) for i in range(nm)]
        acc_h, fin_h = simulation.simulate_batch(np.repeat(k[None, :], nm + 1, axis=0), sm.x[: h + 1], lin,
                                                 np.stack(starts), level)
        G = sparse.vstack([sparse.csc_matrix(((acc_h[1:] - acc_h[:1]) / steps_m[:, None]).T),
                           sparse.csc_matrix((T - h, nm))])
        du = (fin_h[1:][:, chain.rows, chain.dofs] - fin_h[:1][:, chain.rows, chain.dofs]) / steps_m[:, None]
        f0 = J.shape[1]
        chain.handovers += [(f0 + m, hp, du[m]) for m in range(nm)]
    else:
        def sim_states(S: np.ndarray) -> np.ndarray:
            return simulation.simulate_batch(np.repeat(k[None, :], S.shape[0], axis=0), sm.x, lin, S, level)[0]

        G = sparse.csc_matrix(initial_state.response(sim_states, st0, np.ones(T), modes)[1])
    sims += nm + 1
    Jw = sparse.hstack([J, G], format="csc")
    Jw.data *= sm.w[Jw.indices]  # the rows weighted
    return Jw, list(gidx) + [-1 - m for m in range(nm)], Jl[:, :N_GLOBAL] * sm.w[:, None], sims, chain


# -- the client's side: sum, solve, iterate ---------------------------------------------------


def level_precision(frame: Frame, spectrum: str = "low") -> np.ndarray:
    """The level's prior precision at unit amplitude, banded (inference/level_prior.py)."""
    from ..inference.level_prior import precision_band

    return precision_band(frame.n_m, frame.step, spectrum)


def prior_terms(frame: Frame, lnk: np.ndarray, r: np.ndarray, q: float, Q0: np.ndarray,
                k_mean: float) -> tuple[np.ndarray, float]:
    """The shared unknowns' prior: its gradient at (lnk, r) and its cost (ln k ~ N(ln k_mean,
    LNK_PRIOR^2) per sleeper; r ~ N(0, q Q0^-1))."""
    from ..inference.level_prior import matvec

    dk = lnk - math.log(k_mean)
    Qr = matvec(Q0, r) / q
    return np.concatenate([dk / LNK_PRIOR**2, Qr]), float(dk @ dk) / LNK_PRIOR**2 + float(r @ Qr)


class SpectrumPrior:
    """The shared unknowns' prior of a solve from nothing: ln k per sleeper around the config's
    mean, the level's spectrum at amplitude^2 q, the railpad's factor around 1.

    A prior is what Assembly adds to the passes' normal equations: its band (``add``), its
    railpad terms (``pad_prec``, ``pad_col``) and its gradient and cost at a point (``terms``).
    The map's belief (trackmap/belief.py) is the other: the posterior of the passes before."""

    pad_col = None

    def __init__(self, frame: Frame, q: float, Q0: np.ndarray, k_mean: float, pad_sd: float = PAD_PRIOR_SD) -> None:
        self.frame, self.q, self.Q0, self.k_mean = frame, q, Q0, k_mean
        self.pad_prec = 1.0 / pad_sd**2

    def width(self, pos: np.ndarray) -> int:
        nodes = pos[self.frame.n_s :]
        return max([int(np.max(nodes[k:] - nodes[: nodes.size - k])) for k in range(1, self.Q0.shape[0])] + [0])

    def add(self, ab: np.ndarray, dd: np.ndarray, pos: np.ndarray) -> None:
        """Its precision into the band ab (positions ``pos`` of the shared unknowns), its diagonal
        into Levenberg's scale dd."""
        ns, Q0 = self.frame.n_s, self.Q0
        nodes = pos[ns:]
        ab[0, pos[:ns]] += 1.0 / LNK_PRIOR**2
        dd[pos[:ns]] += 1.0 / LNK_PRIOR**2
        dd[nodes] += Q0[0] / self.q
        for k in range(Q0.shape[0]):
            a_, b_ = nodes[k:], nodes[: nodes.size - k]
            np.add.at(ab, (a_ - b_, b_), Q0[k, : nodes.size - k] / self.q)

    def terms(self, lnk: np.ndarray, r: np.ndarray, pad_ln: float) -> tuple[np.ndarray, float, float]:
        """Its gradient in the shared unknowns and in the railpad's ln, and its cost, at a point."""
        g, cost = prior_terms(self.frame, lnk, r, self.q, self.Q0, self.k_mean)
        return g, pad_ln * self.pad_prec, cost + self.pad_prec * pad_ln**2


class SmoothSupportPrior(SpectrumPrior):
    """The spectrum's prior and a Huber penalty on neighbouring sleepers' ln k differences (scale
    ``tau``, linear beyond ``corner``), as iteratively reweighted least squares: its weights at
    the linearisation ``at``, its cost and gradient exact at any point."""

    def __init__(self, frame: Frame, q: float, Q0: np.ndarray, k_mean: float, pad_sd: float, tau: float,
                 corner: float, at: np.ndarray) -> None:
        super().__init__(frame, q, Q0, k_mean, pad_sd)
        self.tau, self.corner = tau, corner
        d = np.abs(np.diff(at))
        self.w = np.minimum(1.0, corner / np.maximum(d, 1e-300)) / tau**2

    def width(self, pos: np.ndarray) -> int:
        s = pos[: self.frame.n_s]
        return max(super().width(pos), int(np.max(np.abs(np.diff(s)))) if s.size > 1 else 0)

    def add(self, ab: np.ndarray, dd: np.ndarray, pos: np.ndarray) -> None:
        super().add(ab, dd, pos)
        s = pos[: self.frame.n_s]
        a, b = s[1:], s[:-1]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        np.add.at(ab[0], a, self.w)
        np.add.at(ab[0], b, self.w)
        np.add.at(ab, (hi - lo, lo), -self.w)
        np.add.at(dd, a, self.w)
        np.add.at(dd, b, self.w)

    def terms(self, lnk: np.ndarray, r: np.ndarray, pad_ln: float) -> tuple[np.ndarray, float, float]:
        g, gp, cost = super().terms(lnk, r, pad_ln)
        d = np.diff(lnk)
        a, c = np.abs(d), self.corner
        rho = np.where(a <= c, d * d, 2.0 * c * a - c * c) / self.tau**2
        psi = d * np.minimum(1.0, c / np.maximum(a, 1e-300)) / self.tau**2
        g = g.copy()
        g[: lnk.size - 1] -= psi
        g[1 : lnk.size] += psi
        return g, gp, cost + float(rho.sum())


class Assembly:
    """The passes' normal equations and the shared prior summed on the client, banded along the
    track with each pass's own unknowns as the border (trackmap/banded.py).

    The band's unknowns: the shared ones (ln k per sleeper, the level per node) and every pass's
    chain states and its segments' start-state modes, ordered by chainage (PassResult's keys); the
    border: each pass's load, offset and scale."""

    def __init__(self, frame: Frame, lin: list[PassResult], lnk: np.ndarray, r: np.ndarray, q: float,
                 Q0: np.ndarray, k_mean: float, pad_ln: float = 0.0, prior=None) -> None:
        self.frame = frame
        # the shared unknowns' prior: the spectrum's, or the map's belief (``prior``)
        prior = SpectrumPrior(frame, q, Q0, k_mean) if prior is None else prior
        self.prior = prior
        n_sh = frame.size
        sk, sr = shared_keys(frame)
        # every pass's own band unknowns after the shared ones: its chains' states, then its modes
        self.z_off, self.m_off, keys, ranks, idx, owner = [], [], [sk], [sr], [np.arange(n_sh)], [np.full(n_sh, -1)]
        off = n_sh
        for p, x in enumerate(lin):
            for rank, offs in ((RANK_CHAIN, self.z_off), (RANK_MODE, self.m_off)):
                m = x.ranks == rank
                cnt = int(np.count_nonzero(m))
                kk = np.zeros(cnt)
                kk[x.uidx[m]] = x.keys[m]
                offs.append((off, cnt))
                keys.append(kk)
                ranks.append(np.full(cnt, rank))
                idx.append(np.arange(cnt))
                owner.append(np.full(cnt, p))
                off += cnt
        order = np.lexsort((np.concatenate(idx), np.concatenate(owner), np.concatenate(ranks), np.concatenate(keys)))
        self.n = off
        self.pos = np.empty(off, dtype=int)
        self.pos[order] = np.arange(off)
        # each pass's border: its load, offset and scale
        sizes = [x.border[1].shape[0] for x in lin]
        self.b_off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.nb = int(self.b_off[-1])
        # each pass's local positions in the whole band
        self.local = []
        for p, x in enumerate(lin):
            g = np.where(x.ranks == RANK_CHAIN, self.z_off[p][0] + x.uidx,
                         np.where(x.ranks == RANK_MODE, self.m_off[p][0] + x.uidx, x.uidx))
            self.local.append(self.pos[g])
        nodes = self.pos[frame.n_s + np.arange(frame.n_m)]
        w = prior.width(self.pos[:n_sh])
        for x, G in zip(lin, self.local, strict=True):
            for k in range(1, x.band.shape[0]):
                if G.size > k:
                    w = max(w, int(np.max(G[k:] - G[: G.size - k])))
        from scipy import sparse

        ab = np.zeros((w + 1, self.n))
        D = np.zeros((self.nb, self.nb))
        b_rows, b_cols, b_vals = [], [], []
        ga, gb = np.zeros(self.n), np.zeros(self.nb)
        dd = np.zeros(self.n)
        for p, (x, G) in enumerate(zip(lin, self.local, strict=True)):
            for k in range(x.band.shape[0]):
                j = np.arange(G.size - k)
                np.add.at(ab, (G[j + k] - G[j], G[j]), x.band[k, : G.size - k])
            Bp, Dp, gu, gbp = x.border
            sl = slice(self.b_off[p], self.b_off[p + 1])
            Bc = sparse.coo_matrix(Bp)
            b_rows.append(G[Bc.row])
            b_cols.append(self.b_off[p] + Bc.col)
            b_vals.append(Bc.data)
            D[sl, sl] += Dp
            np.add.at(ga, G, gu)
            gb[sl] += gbp
            np.add.at(dd, G, x.damp)
        # the railpad (two-layer track): the border's last column, shared by every pass
        self.pad = any(x.pad is not None for x in lin)
        gp, g_pad, self.prior_cost = prior.terms(lnk, r, pad_ln)
        if self.pad:
            ha, hb, hpp, gpad = np.zeros(self.n), np.zeros(self.nb), prior.pad_prec, g_pad
            if prior.pad_col is not None:  # the belief's: the pad as the passes before left it with the rest
                ha[self.pos[:n_sh]] += prior.pad_col
            for p, (x, G) in enumerate(zip(lin, self.local, strict=True)):
                if x.pad is not None:
                    np.add.at(ha, G, x.pad[0])
                    hb[self.b_off[p] : self.b_off[p + 1]] += x.pad[1]
                    hpp += x.pad[2]
                    gpad += x.pad[3]
            nz = np.flatnonzero(ha)
            b_rows.append(nz)
            b_cols.append(np.full(nz.size, self.nb))
            b_vals.append(ha[nz])
            D = np.block([[D, hb[:, None]], [hb[None, :], np.array([[hpp]])]])
            gb = np.concatenate([gb, [gpad]])
            self.nb += 1
        self.pad_ln = pad_ln
        B = sparse.csc_matrix((np.concatenate(b_vals) if b_vals else np.zeros(0),
                               (np.concatenate(b_rows) if b_rows else np.zeros(0, int),
                                np.concatenate(b_cols) if b_cols else np.zeros(0, int))), shape=(self.n, self.nb))
        prior.add(ab, dd, self.pos[:n_sh])
        ga[self.pos[:n_sh]] += gp
        self.ab, self.B, self.D, self.ga, self.gb = ab, B, D, ga, gb
        self.Q0, self.nodes, self.dd = Q0, nodes, dd

    def factor(self, damping: float = 0.0, hold_sleepers: bool = False, hold_border: bool = False):
        ab, D = self.ab.copy(), self.D.copy()
        # Levenberg's damping, scaled by the data's and the prior's own diagonal: not the system's,
        # in which the chains' rows (CHAIN_WEIGHT^2 harder than the data) weigh on every parameter
        # with a tail, and not on the chains' states, auxiliaries of the linearisation (damped so,
        # the tails were held back and the steps came out short)
        ab[0] += damping * self.dd
        D[np.diag_indices_from(D)] += damping * np.diag(self.D)
        if hold_sleepers:
            i = self.pos[: self.frame.n_s]
            ab[0, i] += 1e12 * (self.ab[0, i] + 1.0)
        if hold_border:  # each pass's load, offset and scale (its modes, in the band, stay free)
            D[np.diag_indices_from(D)] += 1e12 * (np.diag(self.D) + 1.0)
        return banded.Bordered(ab, self.B, D)

    def step(self, fac) -> tuple[np.ndarray, list[np.ndarray]]:
        """The Gauss-Newton step: the shared unknowns' (frame.size,), and each pass's own
        (load, offset, scale, then its modes: Nuisance.vector's order); the railpad's ln in
        ``pad_step``."""
        xa, xb = fac.solve(-self.ga, -self.gb)
        shared = xa[self.pos[: self.frame.size]]
        self.pad_step = float(xb[-1]) if self.pad else 0.0
        return shared, [np.concatenate([xb[self.b_off[p] : self.b_off[p + 1]], xa[self.pos[o : o + n]]])
                        for p, (o, n) in enumerate(self.m_off)]

    def pad_sd(self, fac) -> float:
        """The posterior sd of the railpad's ln (0 where the track has no pad)."""
        return float(np.sqrt(max(np.diag(fac.border_inverse())[-1], 0.0))) if self.pad else 0.0

    def variances(self, fac) -> tuple[np.ndarray, list[np.ndarray]]:
        """The posterior variance of every shared unknown, and of each pass's border unknowns."""
        da, _ = fac.diag()
        Sb = fac.border_inverse()
        return da[self.pos[: self.frame.size]], [np.diag(Sb)[self.b_off[p] : self.b_off[p] + N_GLOBAL]
                                                 for p in range(self.b_off.size - 1)]

    def covariance_of(self, fac, G: np.ndarray) -> np.ndarray:
        """G^T C G: the posterior covariance of the linear functionals G (frame.size, m) of the
        shared unknowns (ln k, then the level), every pass's own unknowns marginalised."""
        G = np.asarray(G, float).reshape(self.frame.size, -1)
        ga = np.zeros((self.n, G.shape[1]))
        ga[self.pos[: self.frame.size]] = G
        xa, _ = fac.solve(ga, np.zeros((self.nb, G.shape[1])))
        return G.T @ xa[self.pos[: self.frame.size]]

    def selected_entries(self, fac, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The posterior covariance of shared unknowns u[i] and v[i] from the selected inverse
        (NaN where the pair lies outside the system's band)."""
        sb = fac.selected()
        a, b = self.pos[np.asarray(u, int)], self.pos[np.asarray(v, int)]
        d, lo = np.abs(a - b), np.minimum(a, b)
        out = np.full(d.size, np.nan)
        ok = d < sb.shape[0]
        out[ok] = sb[d[ok], lo[ok]]
        return out

    def em_amplitude(self, fac, r: np.ndarray) -> float:
        """The level's amplitude^2 by one EM step: E[r^T Q0 r] / n over the posterior, from the
        selected inverse within Q0's band (its entries are all inside the system's band)."""
        from ..inference.level_prior import quadratic

        sb = fac.selected()
        nodes, Q0 = self.nodes, self.Q0
        tr = 0.0
        for k in range(Q0.shape[0]):
            a_, b_ = nodes[k:], nodes[: nodes.size - k]
            sig = sb[a_ - b_, b_]
            tr += (1.0 if k == 0 else 2.0) * float(Q0[k, : nodes.size - k] @ sig)
        return (quadratic(Q0, r) + tr) / r.size
