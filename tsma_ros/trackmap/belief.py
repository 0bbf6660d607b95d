"""The map's belief about a track: the joint solve's posterior, kept as the next passes' prior.

A solve from nothing (trackmap/solve.py) ends at the posterior of every shared unknown (ln k per
sleeper, the rail's unloaded level per node, the railpad's factor), given every pass. The belief
keeps that posterior as a Gaussian: its mean, and its precision with every pass's own unknowns
(its load, offset and scale, its segments' start states and chains) marginalised. The next
pass is then solved against the belief alone, not against every pass before it again: one
pass's linearisations, not all of theirs (iSAM's point: the old factors are summarised, and
the work of a new pass is its own).

The precision is banded along the track, in the shared unknowns' chainage order. The exact
marginal is not: a pass's load and odometry act along the whole pass, and its chain of vehicle
states carries the bogie's bounce from each parameter to the pass's end. Kept within the band by
dropping what reaches further (the Schur complement truncated), it was not even positive
definite (two passes over 45 m). So the belief is the Gaussian nearest the posterior (in KL)
whose precision is banded over BAND_M of track, the railpad's column dense: the maximum-entropy
completion of the posterior's covariances within that band (from the selected inverse the
solve computes for its sigmas anyway), which keeps every variance and every covariance within
BAND_M exactly, and is positive definite by construction.

Between passes the track changes: ln k of each sleeper as a random walk of ``stiffness_drift``
per square root of a day, the level of ``level_drift`` m. The prediction adds their variance to
each unknown's marginal exactly, by scaling the precision's rows and columns (Lambda' = S Lambda
S, S = sqrt(v / (v + q))), which keeps the band and the correlations.

A change is the innovation: a zone of 1-5 sleepers whose update, from the predicted belief to
the posterior with the new passes, is beyond what the update's own variance (predicted less
posterior, the innovation's share in the state) and the model's error allow.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field

import numba
import numpy as np

from ..config import TrackMap
from . import joint

SCHEMA = 1
KIND = "tsma_ros map belief"
BAND_M = 6.0  # m of track over which the belief keeps the posterior's covariances (see the docstring)
STIFFNESS_DRIFT = TrackMap.stiffness_drift  # ln k per sqrt(day) (config.py: map.stiffness_drift)
LEVEL_DRIFT = TrackMap.level_drift  # m per sqrt(day) (map.level_drift)
ZONES = (1, 2, 3, 4, 5)  # sleepers in a change zone
COV_REACH = max(ZONES)  # the sleepers' covariances kept: each with its next COV_REACH - 1
ALERT_Z = 5.0  # |z| of a change alert
ALERT_CHANGE = 0.10  # and its smallest relative change
# the inference model's own error in a zone's mean ln k: the spread of the belief's update over
# unchanged track that its variance does not explain (measured: docs/joint.md, "The belief")
MODEL_LNK_SD = 0.01


class BeliefError(ValueError):
    """A stored belief that cannot be used (another schema, damaged): the map solves from scratch."""


@dataclass
class Belief:
    """The posterior of a track's shared unknowns (joint.Frame) as a Gaussian, at ``time_utc``."""

    frame: joint.Frame
    lnk: np.ndarray
    r: np.ndarray
    pad_ln: float
    q: float  # the level's amplitude^2 the solve read (kept for its record)
    band: np.ndarray  # (w + 1, n) lower band of the precision, in ``order`` (shared unknowns by chainage)
    pad_col: np.ndarray  # (n,) the precision's railpad column (shared order), zero where the track has no pad
    pad_prec: float
    var: np.ndarray  # (n,) each shared unknown's posterior variance (shared order)
    cov_k: np.ndarray  # (n_s, COV_REACH) covariance of ln k of sleeper i with sleeper i + d
    pad_var: float
    time_utc: str
    pass_ids: list[int] = field(default_factory=list)
    k_mean: float = 60e6
    rejected: list[int] = field(default_factory=list)  # passes an update refused (their misfit)
    cover: tuple[float, float] = (0.0, 0.0)  # the chainage its passes' data cover
    # the track frame's own sd against the truth's: offset (m), scale, and the chainage they pivot on
    frame_sd: tuple[float, float, float] = (joint.OFFSET_PRIOR_SD, joint.SCALE_PRIOR_SD, 0.0)

    # -- as Assembly's prior (joint.SpectrumPrior's interface) ------------------------------------

    @property
    def order(self) -> np.ndarray:
        sk, sr = joint.shared_keys(self.frame)
        return joint.band_order(sk, sr, np.arange(sk.size))

    def width(self, pos: np.ndarray) -> int:
        P = pos[self.order]
        w = self.band.shape[0] - 1
        return int(np.max(P[w:] - P[: P.size - w])) if 0 < w < P.size else 0

    def add(self, ab: np.ndarray, dd: np.ndarray, pos: np.ndarray) -> None:
        P = pos[self.order]
        n = P.size
        for k in range(self.band.shape[0]):
            a_, b_ = P[k:], P[: n - k]
            np.add.at(ab, (a_ - b_, b_), self.band[k, : n - k])
        dd[P] += self.band[0]

    def terms(self, lnk: np.ndarray, r: np.ndarray, pad_ln: float) -> tuple[np.ndarray, float, float]:
        from ..inference.level_prior import matvec

        o = self.order
        dx = np.concatenate([lnk - self.lnk, r - self.r])[o]
        dp = pad_ln - self.pad_ln
        pc = self.pad_col[o]
        hb = matvec(self.band, dx) + pc * dp
        g = np.empty_like(hb)
        g[o] = hb
        cost = float(dx @ matvec(self.band, dx)) + 2.0 * dp * float(pc @ dx) + self.pad_prec * dp * dp
        return g, float(pc @ dx) + self.pad_prec * dp, cost

    # -- over time ---------------------------------------------------------------------------

    def predicted(self, days: float, stiffness_drift: float = STIFFNESS_DRIFT,
                  level_drift: float = LEVEL_DRIFT, extra: np.ndarray | None = None) -> Belief:
        """The belief ``days`` later: each ln k a random walk of ``stiffness_drift`` per sqrt(day),
        each level node of ``level_drift``, and ``extra`` variance on each shared unknown (a change
        found). Each marginal variance grows by exactly that, the correlations are kept
        (Lambda' = S Lambda S)."""
        days = max(float(days), 0.0)
        n_s = self.frame.n_s
        add = np.concatenate([np.full(n_s, stiffness_drift**2 * days), np.full(self.frame.n_m, level_drift**2 * days)])
        if extra is not None:
            add = add + extra
        v = np.maximum(self.var, 1e-30)
        s = np.sqrt(v / (v + add))
        sb = s[self.order]
        band = self.band.copy()
        n = sb.size
        for k in range(band.shape[0]):
            band[k, : n - k] *= sb[k:] * sb[: n - k]
        sk = s[:n_s]
        cov_k = self.cov_k / (sk[:, None] * np.stack([np.concatenate([sk[d:], np.ones(d)])
                                                     for d in range(self.cov_k.shape[1])], axis=1))
        return Belief(self.frame, self.lnk.copy(), self.r.copy(), self.pad_ln, self.q, band, self.pad_col * s,
                      self.pad_prec, self.var + add, cov_k, self.pad_var, self.time_utc, list(self.pass_ids),
                      self.k_mean, list(self.rejected), self.cover, self.frame_sd)

    # -- stored ------------------------------------------------------------------------------

    def to_bytes(self) -> bytes:
        f = self.frame
        meta = {"kind": KIND, "schema": SCHEMA, "frame": [f.origin, f.spacing, f.s_lo, f.n_s, f.m_lo, f.n_m],
                "pad_ln": self.pad_ln, "q": self.q, "pad_prec": self.pad_prec, "pad_var": self.pad_var,
                "time_utc": self.time_utc, "pass_ids": self.pass_ids, "k_mean": self.k_mean,
                "rejected": self.rejected, "cover": list(self.cover), "frame_sd": list(self.frame_sd)}
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), lnk=self.lnk,
                            r=self.r, band=self.band, pad_col=self.pad_col, var=self.var, cov_k=self.cov_k)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, blob: bytes) -> Belief:
        try:
            z = np.load(io.BytesIO(blob), allow_pickle=False)
            meta = json.loads(bytes(z["meta"]).decode())
        except Exception as exc:
            raise BeliefError(f"the stored belief cannot be read ({type(exc).__name__})") from None
        if meta.get("kind") != KIND or meta.get("schema") != SCHEMA:
            raise BeliefError(f"the stored belief is {meta.get('kind')!r} schema {meta.get('schema')}, "
                              f"this map reads {KIND!r} schema {SCHEMA}")
        try:
            return cls._from_meta(meta, z)
        except (KeyError, ValueError, TypeError) as exc:
            raise BeliefError(f"the stored belief is damaged ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _from_meta(cls, meta: dict, z) -> Belief:
        o, sp, s_lo, n_s, m_lo, n_m = meta["frame"]
        frame_sd = tuple(float(v) for v in meta.get("frame_sd", (joint.OFFSET_PRIOR_SD, joint.SCALE_PRIOR_SD, 0.0)))
        frame = joint.Frame(float(o), float(sp), int(s_lo), int(n_s), int(m_lo), int(n_m))
        b = cls(frame, z["lnk"], z["r"], float(meta["pad_ln"]), float(meta["q"]), z["band"], z["pad_col"],
                float(meta["pad_prec"]), z["var"], z["cov_k"], float(meta["pad_var"]), meta["time_utc"],
                [int(i) for i in meta["pass_ids"]], float(meta["k_mean"]), [int(i) for i in meta["rejected"]],
                (float(meta["cover"][0]), float(meta["cover"][1])), frame_sd)
        if b.lnk.size != n_s or b.r.size != n_m or b.band.shape[1] != n_s + n_m:
            raise BeliefError("the stored belief's arrays do not fit its frame")
        return b


# -- the posterior as a belief ----------------------------------------------------------------


def band_width(frame: joint.Frame) -> int:
    """The belief's bandwidth in its order: BAND_M of track (a sleeper and LEVEL_PER_BAY nodes a bay)."""
    return int(math.ceil(BAND_M * (joint.LEVEL_PER_BAY + 1) / frame.spacing))


@numba.njit(cache=True)
def _completion(cov: np.ndarray, cov_p: np.ndarray, var_p: float, has_pad: bool
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """The precision of the Gaussian nearest (in KL) a posterior whose covariance within the band
    is ``cov`` (lower band storage, cov[d, j] = C[j + d, j]), with the railpad's covariance with
    every unknown ``cov_p`` and its variance ``var_p``, among those whose precision is banded (and
    the pad's column dense): each unknown regressed on the next w and the pad, Lambda = U^T D^-1 U
    (the pattern is chordal, so this is the maximum-entropy completion: the covariances within
    the band are kept exactly)."""
    w1, n = cov.shape
    w = w1 - 1
    lam = np.zeros((w1, n))
    lam_p = np.zeros(n)
    lam_pp = 0.0
    for i in range(n):
        m = min(w, n - 1 - i)
        k = m + (1 if has_pad else 0)
        u = np.zeros(m + 1)
        u[0] = 1.0
        up = 0.0
        d = cov[0, i]
        if k > 0:
            M = np.empty((k, k))
            s = np.empty(k)
            for a in range(m):
                ja = i + 1 + a
                s[a] = cov[1 + a, i]
                for b in range(a + 1):
                    v = cov[a - b, i + 1 + b]
                    M[a, b] = v
                    M[b, a] = v
                if has_pad:
                    M[a, m] = cov_p[ja]
                    M[m, a] = cov_p[ja]
            if has_pad:
                M[m, m] = var_p
                s[m] = cov_p[i]
            beta = np.linalg.solve(M, s)
            d -= np.dot(s, beta)
            for a in range(m):
                u[1 + a] = -beta[a]
            if has_pad:
                up = -beta[m]
        d = max(d, 1e-30)
        for a in range(m + 1):
            for b in range(a + 1):
                lam[a - b, i + b] += u[a] * u[b] / d
            lam_p[i + a] += u[a] * up / d
        lam_pp += up * up / d
    if has_pad:
        lam_pp += 1.0 / var_p
    return lam, lam_p, lam_pp


def from_posterior(frame: joint.Frame, lnk: np.ndarray, r: np.ndarray, pad_ln: float, q: float,
                   asm: joint.Assembly, fac, time_utc: str, pass_ids: list[int], k_mean: float) -> Belief:
    """The belief at a solve's posterior (the factored system there): the shared unknowns'
    covariance within band_width of each other and with the railpad, from the selected inverse,
    completed to a banded precision."""
    sk, sr = joint.shared_keys(frame)
    order = joint.band_order(sk, sr, np.arange(sk.size))
    n = frame.size
    P = asm.pos[:n][order]  # the belief's unknowns' places in the solve's band
    sel = fac.selected()
    w = min(band_width(frame), n - 1)
    cov = np.zeros((w + 1, n))
    for d in range(w + 1):
        off = P[d:] - P[: n - d]
        if off.size and int(off.max()) >= sel.shape[0]:  # beyond the solve's band: the belief's narrower
            w = d - 1
            cov = cov[: w + 1]
            break
        cov[d, : n - d] = sel[off, P[: n - d]]
    has_pad = bool(asm.pad)
    cov_p, var_p = np.zeros(n), 1.0
    if has_pad:
        e = np.zeros(asm.nb)
        e[-1] = 1.0
        xa, xb = fac.solve(np.zeros(fac.n), e)  # H^-1's railpad column
        cov_p, var_p = xa[P], float(xb[-1])
    band, lam_p, lam_pp = _completion(cov, cov_p, var_p, has_pad)
    pad_col = np.zeros(n)
    pad_col[order] = lam_p
    var = np.empty(n)
    var[order] = cov[0]
    cov_k = sleeper_cov(asm, fac, frame)
    return Belief(frame, lnk.copy(), r.copy(), float(pad_ln), float(q), band, pad_col,
                  float(lam_pp) if has_pad else 1.0 / joint.PAD_PRIOR_SD**2, var, cov_k,
                  var_p if has_pad else 0.0, time_utc, list(pass_ids), k_mean)


# -- change: the innovation --------------------------------------------------------------------


def _zone_var(cov_k: np.ndarray, m: int) -> np.ndarray:
    """The variance of the mean ln k over every zone of m sleepers (its first sleeper's index)."""
    n = cov_k.shape[0] - m + 1
    if n <= 0:
        return np.zeros(0)
    v = np.zeros(n)
    for i in range(m):
        v += cov_k[i : i + n, 0]
        for d in range(1, m - i):
            v += 2.0 * cov_k[i : i + n, d]
    return v / m**2


def zone_z(d: np.ndarray, cov_pred: np.ndarray, cov_post: np.ndarray, covered: np.ndarray, m: int,
           model_sd: float = MODEL_LNK_SD) -> tuple[np.ndarray, np.ndarray]:
    """Every zone of m sleepers along d (the update of ln k, a pass's posterior less the prediction):
    its mean update, and z, that mean over its own sd when nothing changed (the predicted less the
    posterior variance, and the model's error); z is 0 where a zone is not all covered. The
    covariances are banded (cov[i, j] = cov(i, i + j)). The map's belief update and a train's check
    against the map (inference/map_check.py) test a pass by this one rule."""
    mean = np.convolve(d, np.ones(m) / m, "valid")
    var = np.maximum(_zone_var(cov_pred, m) - _zone_var(cov_post, m), 0.0) + model_sd**2
    z = mean / np.sqrt(var)
    return mean, np.where(np.convolve(covered.astype(float), np.ones(m), "valid") >= m, z, 0.0)


def innovation(pred: Belief, lnk_post: np.ndarray, cov_post: np.ndarray, covered: np.ndarray,
               z_min: float = ALERT_Z, model_sd: float = MODEL_LNK_SD
               ) -> tuple[list[tuple[int, int, float]], np.ndarray]:
    """The zones of an update whose mean ln k moved from the predicted belief by more than z_min of
    the update's own sd (``zone_z``): every zone of ZONES sleepers over sleepers the new pass
    covers, as (first sleeper, sleepers, z); and the largest |z| at each sleeper (0 where not
    covered)."""
    d = lnk_post - pred.lnk
    found = []
    zmax = np.zeros(pred.frame.n_s)
    for m in ZONES:
        if pred.frame.n_s < m:
            continue
        _, z = zone_z(d, pred.cov_k, cov_post, covered, m, model_sd)
        for i in range(m):
            zmax[i : i + z.size] = np.maximum(zmax[i : i + z.size], np.abs(z))
        found += [(int(i), m, float(z[i])) for i in np.flatnonzero(np.abs(z) >= z_min)]
    return found, zmax


def change_alerts(pred: Belief, lnk_after: np.ndarray, found: list[tuple[int, int, float]], first_seen: str,
                  last_seen: str, min_change: float = ALERT_CHANGE) -> list[dict]:
    """The changes where the innovation found some: each run of sleepers its zones touch (their
    ln k released, the pass solved again: ``lnk_after``) gives one alert over the sleepers in it
    that changed by min_change or more, with their mean change and the zones' largest |z|.

    The change is read after the release, not from the first update: held to the belief, whose
    neighbouring sleepers are anti-correlated (the data know their sum better than each), a 35 %
    loss over three sleepers came in as the middle one's loss between two gains."""
    frame = pred.frame
    c = frame.sleeper_chainage()
    hit = np.zeros(frame.n_s, bool)
    zs = np.zeros(frame.n_s)
    for i, m, z in found:
        hit[i : i + m] = True
        zs[i : i + m] = np.where(np.abs(zs[i : i + m]) >= abs(z), zs[i : i + m], z)
    d = lnk_after - pred.lnk
    out = []
    half = 0.5 * frame.spacing
    idx = np.flatnonzero(hit)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 2) + 1) if idx.size else []
    for run in runs:
        lo, hi = max(int(run[0]) - 1, 0), min(int(run[-1]) + 1, frame.n_s - 1)
        span = np.arange(lo, hi + 1)
        big = span[np.abs(np.expm1(d[span])) >= min_change]
        if big.size == 0:
            continue
        for part in np.split(big, np.flatnonzero(np.diff(big) > 1) + 1):
            frac = float(np.expm1(np.mean(d[part])))
            if abs(frac) < min_change:
                continue
            z = float(np.max(np.abs(zs[max(part[0] - 1, 0) : part[-1] + 2])))
            out.append({"chainage_m": float(np.mean(c[part])), "start_m": float(c[part[0]] - half),
                        "end_m": float(c[part[-1]] + half),
                        "kind": "stiffness_loss" if frac < 0 else "stiffness_gain", "change_fraction": frac,
                        "z": z if frac > 0 else -z, "first_seen_utc": first_seen, "last_seen_utc": last_seen})
    return out


def released(pred: Belief, found: list[tuple[int, int, float]]) -> np.ndarray:
    """The extra variance that lets a found change in: ln k of each zone's sleepers (and one each
    side) back to the prior of a solve from nothing."""
    extra = np.zeros(pred.frame.size)
    for i, m, _ in found:
        extra[max(i - 1, 0) : min(i + m + 1, pred.frame.n_s)] = joint.LNK_PRIOR**2
    return extra


def sleeper_cov(asm: joint.Assembly, fac, frame: joint.Frame) -> np.ndarray:
    """The posterior covariance of each sleeper's ln k with its next COV_REACH - 1 (from the
    selected inverse)."""
    sel = fac.selected()
    ps = asm.pos[: frame.n_s]
    cov = np.zeros((frame.n_s, COV_REACH))
    for d in range(COV_REACH):
        a_, b_ = ps[d:], ps[: ps.size - d]
        lo, hi = np.minimum(a_, b_), np.maximum(a_, b_)
        inside = hi - lo < sel.shape[0]
        cov[: ps.size - d, d] = np.where(inside, sel[np.minimum(hi - lo, sel.shape[0] - 1), lo], 0.0)
    return cov


def days_between(a_utc: str, b_utc: str) -> float:
    import datetime as dt

    return (dt.datetime.fromisoformat(b_utc) - dt.datetime.fromisoformat(a_utc)).total_seconds() / 86_400.0


def covered_sleepers(frame: joint.Frame, lo: float, hi: float) -> np.ndarray:
    c = frame.sleeper_chainage()
    return (c >= lo) & (c <= hi)

