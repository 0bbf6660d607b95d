"""Passes onto one chainage, fused per sleeper, and the changes between time windows.

- **Alignment.** Two passes' odometry disagree by metres of offset and tenths of a percent of
  scale. A pass's chainage c is mapped onto the track's frame as ``scale * c + shift``, the pair
  found by maximising the correlation of its detrended ln k with the map's: the scale pivots on
  the pass's first sleeper (an odometry's scale error grows from where it was set), whole-sleeper
  lags over +-``max_shift_m`` for every scale over +-``max_scale`` in steps that move the far end
  by a quarter sleeper, then a continuous refinement. The first pass of a track defines its frame. A
  pass whose best correlation is below ``min_correlation``, or that overlaps the map by fewer than
  ``min_overlap`` sleepers, is not fused (stored, with the reason).
- **Fusion.** Per sleeper of the map's grid, the aligned passes' ln k are combined with weights
  1/sigma_ln² (sigma_ln = sigma/k), robustly: Huber iterations with a corner at 2 sigma, so one
  badly fitted pass does not pull the map. The fused sigma is the weighted mean's, scaled up by
  the spread when the passes disagree more than their sigmas say (Birge ratio above 1).
- **Change.** The latest window (``window_days`` before the newest pass) against every pass
  before it: a loss or gain is alerted where the change is both significant (|z| >= ``z_min``
  from the two fused sigmas) and large (at least ``min_change``, 15 %), grouped into zones of
  neighbouring sleepers of one kind; a zone reports its extent and its worst sleeper.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np


@dataclass
class Alignment:
    shift_m: float
    scale: float
    correlation: float
    overlap: int
    ok: bool
    reason: str = ""


def _detrended(y: np.ndarray, width: int = 41) -> np.ndarray:
    """ln k less its running median: the local structure that passes share, not the level."""
    pad = width // 2
    yp = np.pad(y, pad, mode="edge")
    med = np.array([np.median(yp[i : i + width]) for i in range(y.size)])
    return y - med


def align(c: np.ndarray, k: np.ndarray, map_c: np.ndarray, map_k: np.ndarray, spacing: float,
          max_shift_m: float = 5.0, max_scale: float = 0.01, min_correlation: float = 0.5,
          min_overlap: int = 40) -> Alignment:
    """The (shift, scale) that puts the pass (c, k) onto the map (map_c, map_k: the map's uniform
    sleeper grid): ``c_map = scale * c + shift``.

    An odometry's scale error grows from where it was last set, so the scale pivots on the pass's
    first sleeper, where the offset is at most ``max_shift_m``. Coarse: for each scale (steps that
    move the pass's far end by a quarter sleeper) the pass is resampled onto the map's grid and
    correlated at whole-sleeper lags; fine: the best pair is refined continuously."""
    if c.size < min_overlap:
        return Alignment(0.0, 1.0, float("nan"), int(c.size), False, f"only {c.size} sleepers in the pass")
    order = np.argsort(c)
    c, k = c[order], k[order]
    y_map = _detrended(np.log(map_k))
    y = _detrended(np.log(k))
    pivot = float(c[0])
    length = max(float(c[-1] - c[0]), spacing)

    def score(shift: float, scale: float) -> tuple[float, int]:
        cm = pivot + scale * (c - pivot) + shift
        inside = (cm >= map_c[0]) & (cm <= map_c[-1])
        n = int(inside.sum())
        if n < min_overlap:
            return -np.inf, n
        a_ = y[inside] - y[inside].mean()
        b_ = np.interp(cm[inside], map_c, y_map)
        b_ = b_ - b_.mean()
        den = np.sqrt(np.sum(a_ * a_) * np.sum(b_ * b_))
        return (float(np.sum(a_ * b_) / den) if den > 0 else -np.inf), n

    step = min(5e-4, 0.25 * spacing / length)
    scales = 1.0 + np.arange(-max_scale, max_scale + 1e-12, step)
    n_lag = int(np.ceil(max_shift_m / spacing))
    coarse: list[tuple[float, float, float]] = []
    for sc in scales:
        cm = pivot + sc * (c - pivot)
        yg = np.interp(map_c, cm, y, left=np.nan, right=np.nan)  # the pass on the map's grid, unshifted
        for lag in range(-n_lag, n_lag + 1):
            # the pass's value at grid node g lies on the map at node g + lag
            lo, hi = max(0, -lag), min(map_c.size, map_c.size - lag)
            a_ = yg[lo:hi]
            b_ = y_map[lo + lag : hi + lag]
            ok = np.isfinite(a_)
            if ok.sum() < min_overlap:
                continue
            a_, b_ = a_[ok] - a_[ok].mean(), b_[ok] - b_[ok].mean()
            den = np.sqrt(np.sum(a_ * a_) * np.sum(b_ * b_))
            r = float(np.sum(a_ * b_) / den) if den > 0 else -np.inf
            # ranked by the match's significance, r sqrt(n): a high correlation over a small
            # overlap (the pass pushed half off the map) must not beat a good one over all of it
            coarse.append((r * np.sqrt(ok.sum()), lag * spacing, float(sc)))
    if not coarse:
        return Alignment(0.0, 1.0, float("nan"), 0, False, "does not overlap the map")
    # whole-sleeper lags can miss the truth by half a sleeper, enough to lose the short-wave
    # match: the best few coarse pairs are each refined continuously, and the best refined wins
    found = (-np.inf, 0.0, 1.0, -np.inf, 0)
    for _, sh0, sc0 in sorted(coarse, reverse=True)[:8]:
        sh, sc = sh0, sc0
        r, n = score(sh, sc)
        for width in (spacing, spacing / 4, spacing / 16):
            for dsh in np.linspace(-width, width, 9):
                for dsc in np.linspace(-step, step, 5) * (width / spacing):
                    rr, nn = score(sh + dsh, sc + dsc)
                    if rr * np.sqrt(max(nn, 0)) > r * np.sqrt(max(n, 0)):
                        r, n, sh, sc = rr, nn, sh + dsh, sc + dsc
        if r * np.sqrt(max(n, 0)) > found[0]:
            found = (r * np.sqrt(max(n, 0)), sh, sc, r, n)
    _, sh, sc, r, n = found
    shift0 = float(pivot + sh - sc * pivot)  # c_map = sc c + shift0
    if not np.isfinite(r) or n < min_overlap:
        return Alignment(shift0, float(sc), float(r), n, False, f"overlaps the map by {n} sleepers")
    if r < min_correlation:
        return Alignment(shift0, float(sc), float(r), n, False,
                         f"cannot be aligned: best correlation {r:.2f} < {min_correlation:g}")
    return Alignment(shift0, float(sc), float(r), n, True)


@dataclass
class Fused:
    chainage: np.ndarray
    stiffness: np.ndarray
    stddev: np.ndarray
    passes: np.ndarray  # (N,) int: passes with an estimate at the sleeper


def fuse(grid: np.ndarray, aligned: list[tuple[np.ndarray, np.ndarray, np.ndarray]], spacing: float,
         huber: float = 2.0, iterations: int = 10) -> Fused:
    """Robust precision-weighted ln k per sleeper of ``grid`` from passes (c_map, k, sigma)."""
    P, N = len(aligned), grid.size
    Y = np.full((P, N), np.nan)
    S = np.full((P, N), np.nan)
    for p, (c, k, s) in enumerate(aligned):
        idx = np.rint((c - grid[0]) / spacing).astype(int)
        ok = (idx >= 0) & (idx < N) & np.isfinite(k) & (k > 0)
        Y[p, idx[ok]] = np.log(k[ok])
        sig = np.where(np.isfinite(s[ok]) & (s[ok] > 0), s[ok] / k[ok], 0.05)
        S[p, idx[ok]] = np.maximum(sig, 1e-4)
    have = np.isfinite(Y)
    n = have.sum(axis=0)
    w0 = np.where(have, 1.0 / np.where(have, S, 1.0) ** 2, 0.0)
    Yz = np.where(have, Y, 0.0)
    mu = np.sum(w0 * Yz, axis=0) / np.maximum(w0.sum(axis=0), 1e-300)
    # start from the median, where there are several passes: one outlier must not set the start
    if P:
        with warnings.catch_warnings():  # sleepers no pass covers have no median: they stay NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(np.where(have, Y, np.nan), axis=0) if np.any(n > 0) else mu
        mu = np.where(n >= 3, med, mu)
    w = w0
    # A pass can be wrong as a whole, not sleeper by sleeper: a sleeper grid a few centimetres off
    # or a level carried wrong biases all of its sleepers alike, and its sigma, the posterior of a
    # model that took its grid as exact, does not know (study 4.7: one pass 6.3 % off with the
    # smallest sigmas of three pulled the fused map to 3.2 %). A per-sleeper Huber weight cannot
    # see an error of the same size at every sleeper. So with three or more passes each pass gets
    # its own extra variance tau_p^2 (ln k), constant along the track: the method of moments on its
    # differences from the other passes' mean, less the variances both sides already state (a
    # random effect per pass), iterated with the robust mean.
    S2 = np.where(have, S, 1.0) ** 2
    tau2 = np.zeros(P)
    for _ in range(iterations):
        V = S2 + tau2[:, None]
        r = np.where(have, (Yz - mu[None, :]) / np.sqrt(V), 0.0)
        hub = np.where(np.abs(r) <= huber, 1.0, huber / np.maximum(np.abs(r), 1e-300))
        w = np.where(have, hub / V, 0.0)
        mu = np.sum(w * Yz, axis=0) / np.maximum(w.sum(axis=0), 1e-300)
        if P >= 3:
            rest = np.maximum(w.sum(axis=0)[None, :] - w, 1e-300)
            others = (np.sum(w * Yz, axis=0)[None, :] - w * Yz) / rest
            both = have & (n[None, :] >= 3)
            excess = np.where(both, (Yz - others) ** 2 - S2 - 1.0 / rest, 0.0)
            counts = both.sum(axis=1)
            tau2 = np.where(counts >= 10, np.maximum(excess.sum(axis=1) / np.maximum(counts, 1), 0.0), 0.0)
    sig = 1.0 / np.sqrt(np.maximum(w.sum(axis=0), 1e-300))
    r = np.where(have, (Yz - mu[None, :]) / np.sqrt(S2 + tau2[:, None]), 0.0)
    dof = np.maximum(n - 1, 1)
    birge = np.sqrt(np.sum(np.where(have, (w * (S2 + tau2[:, None])) * r**2, 0.0), axis=0) / dof)
    sig = sig * np.where(n >= 2, np.maximum(birge, 1.0), 1.0)
    k = np.exp(mu)
    return Fused(grid, np.where(n > 0, k, np.nan), np.where(n > 0, k * sig, np.nan), n.astype(int))


def zones(flags: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True as (first, last) index pairs."""
    out, start = [], None
    for i, f in enumerate(list(flags) + [False]):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((start, i - 1))
            start = None
    return out


def change_alerts(before: Fused, after: Fused, first_seen: str, last_seen: str, z_min: float = 4.0,
                  min_change: float = 0.15) -> list[dict]:
    """Zones where the later window lost or gained stiffness, significantly and by min_change."""
    ok = np.isfinite(before.stiffness) & np.isfinite(after.stiffness)
    frac = np.where(ok, after.stiffness / np.where(ok, before.stiffness, 1.0) - 1.0, 0.0)
    s_ln = np.sqrt((before.stddev / before.stiffness) ** 2 + (after.stddev / after.stiffness) ** 2)
    z = np.where(ok, np.log1p(frac) / np.where(ok, s_ln, 1.0), 0.0)
    out = []
    for kind, flag in (("stiffness_loss", ok & (z <= -z_min) & (frac <= -min_change)),
                       ("stiffness_gain", ok & (z >= z_min) & (frac >= min_change))):
        for a, b in zones(flag):
            j = a + int(np.argmax(np.abs(frac[a : b + 1])))
            out.append({"chainage_m": float(after.chainage[j]), "start_m": float(after.chainage[a]),
                        "end_m": float(after.chainage[b]), "kind": kind, "change_fraction": float(frac[j]),
                        "z": float(z[j]), "first_seen_utc": first_seen, "last_seen_utc": last_seen})
    return out


# A soft spot must also be significant: its drop below the local median at least this many of its
# own sigmas (ln k). On uneven rail one pass's sigma is 30-45 % per sleeper, and a rule on the ratio
# alone warned of soft spots every few metres of sound track.
SOFT_SPOT_Z = 3.0


def soft_spot_zones(k: np.ndarray, sd: np.ndarray | None, fraction: float, half_window: int = 15,
                    z_min: float = SOFT_SPOT_Z) -> list[tuple[int, int, int, float, float]]:
    """Zones of neighbouring sleepers below ``fraction`` of the median of the 2*half_window+1
    sleepers around them and significantly so (``z_min`` sigmas of ln k; a sleeper without a
    sigma, NaN, is judged on the ratio alone): (first, last, softest index, its ratio to the
    median, its z), one per zone."""
    ok = np.isfinite(k)
    ratio = np.full(k.size, np.nan)
    for i in np.flatnonzero(ok):
        lo, hi = max(0, i - half_window), min(k.size, i + half_window + 1)
        ratio[i] = k[i] / np.nanmedian(k[lo:hi])
    with np.errstate(divide="ignore", invalid="ignore"):
        s_ln = (np.full(k.size, np.nan) if sd is None else np.asarray(sd, float) / k)
        z = np.where(np.isfinite(s_ln) & (s_ln > 0), -np.log(ratio) / s_ln, np.inf)
    out = []
    for a, b in zones(ok & (ratio < fraction) & (z >= z_min)):
        j = a + int(np.nanargmin(ratio[a : b + 1]))
        out.append((a, b, j, float(ratio[j]), float(z[j])))
    return out


def soft_spot_alerts(f: Fused, fraction: float, first_seen: str, last_seen: str, half_window: int = 15) -> list[dict]:
    """Zones of sleepers below ``fraction`` of the median of the sleepers around them, significantly
    under the fused sigma (the node's soft-spot rule), one alert per zone at its softest sleeper."""
    out = []
    for a, b, j, ratio, z in soft_spot_zones(f.stiffness, f.stddev, fraction, half_window):
        out.append({"chainage_m": float(f.chainage[j]), "start_m": float(f.chainage[a]), "end_m": float(f.chainage[b]),
                    "kind": "soft_spot", "change_fraction": ratio - 1.0, "z": z if math.isfinite(z) else float("nan"),
                    "first_seen_utc": first_seen, "last_seen_utc": last_seen})
    return out
