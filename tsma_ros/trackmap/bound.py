"""What one more pass can tell against the map: the linearised bound, before any method is chosen.

The map's belief after its passes is Gaussian in the shared unknowns x (ln k per sleeper, the rail's
unloaded level), with precision H (the prior's plus each pass's normal equations with its own
unknowns, its load, odometry and start state, eliminated: ``joint.PassResult.reduced``). A new pass
of Fisher information F (its own unknowns eliminated likewise) tests a change a d of ln k (d: the
zone's shape, e.g. 1 on three sleepers) through its innovation, the data less what the belief
predicts, whose covariance is the noise's plus the belief's carried through the pass's Jacobian.
By Woodbury, the information the innovation holds on a is

    I(d) = d^T (F - F (H + F)^-1 F) d,      z(a) = a sqrt(I(d)),

the belief's uncertainty marginalised. A search over zones of 1-5 sleepers along a line makes many
tests: for at most ``false_per_100km`` false alerts per 100 km of unchanged track each test needs
a threshold z* from the Gaussian tail (Bonferroni over the zones; the tests overlap, so this is on
the safe side), and a change is found with probability p where z(a) >= z* + Phi^-1(p).
The bound leaves out the model's own error; a live test has to add what it measures.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import norm

from ..config import Config
from . import joint
from .joint import Frame, Nuisance, PassData, evaluate
from .passdata import Run


def pass_information(pd: PassData, frame: Frame, lnk: np.ndarray, r: np.ndarray, nu: Nuisance,
                     sigma: float) -> np.ndarray:
    """(n, n) a pass's normal equations in the frame's unknowns, its own unknowns eliminated,
    linearised at (lnk, r, nu)."""
    res = evaluate(pd, frame, lnk, r, nu, sigma, jacobian=True)
    H, _, _, _, _ = res.reduced(0.0)
    out = np.zeros((frame.size, frame.size))
    out[np.ix_(res.idx, res.idx)] = H
    return out


def innovation_information(H: np.ndarray, F: np.ndarray, d: np.ndarray) -> float:
    """d^T (F - F (H + F)^-1 F) d: what a new pass of information F says about a change along d
    that the belief of precision H does not expect. Computed as d^T H (H + F)^-1 F d, the same
    matrix without the difference of two large ones: where the belief is weak (the level's long
    waves under the spectrum's whole prior) F and F (H + F)^-1 F agree to every digit, and their
    difference was round-off."""
    x = np.linalg.solve(H + F, F @ d)
    return float((H @ d) @ x)


def threshold(tests_per_100km: float, false_per_100km: float = 1.0, two_sided: bool = True) -> float:
    """z* for at most ``false_per_100km`` false alerts among ``tests_per_100km`` tests (Bonferroni)."""
    p = false_per_100km / tests_per_100km / (2.0 if two_sided else 1.0)
    return float(norm.isf(p))


@dataclass
class ChangeBound:
    width: int  # sleepers in the zone
    z_35: float  # the z of a 35 % loss over the zone
    smallest_loss: float  # the smallest loss found with probability ``power`` (fraction)
    z_star: float


def change_bound(H: np.ndarray, F: np.ndarray, frame: Frame, centre: int, width: int, spacing: float,
                 power: float = 0.95, false_per_100km: float = 1.0, widths: tuple[int, ...] = (1, 2, 3, 4, 5)
                 ) -> ChangeBound:
    """The bound for a loss over ``width`` sleepers centred on frame sleeper ``centre``."""
    d = np.zeros(frame.size)
    lo = centre - width // 2
    d[lo : lo + width] = 1.0
    s = math.sqrt(max(innovation_information(H, F, d), 0.0))
    tests = len(widths) * 100_000.0 / spacing
    zs = threshold(tests, false_per_100km)
    a_min = (zs + float(norm.ppf(power))) / s if s > 0 else float("inf")
    return ChangeBound(width, -math.log(0.65) * s, 1.0 - math.exp(-a_min), zs)


@dataclass
class Linearised:
    """Passes over one window, linearised at a truth: the frame, the truth, the prior's precision
    and each pass's information (its own unknowns eliminated)."""

    frame: Frame
    lnk: np.ndarray
    r: np.ndarray
    prior: np.ndarray
    info: list[np.ndarray]
    level_cov: np.ndarray  # the level's prior covariance at amplitude^2 q (joint.level_precision's inverse)


def linearised_passes(cfg: Config, speeds_kmh: tuple[float, ...], loads: tuple[float, ...], x0: float, x1: float,
                      sigma: float, q: float, seed: int = 3) -> Linearised:
    """Passes of the vehicle at ``speeds_kmh`` with carriage loads ``loads`` (relative, not given)
    over [x0, x1) on uniform ce.D_mean support and a rail level drawn from the spectrum at
    amplitude^2 q, seen with a sensor floor ``sigma``. The Jacobian needs where the wheel is, not
    what it measured: the passes carry no data."""
    dt = cfg.integrator.dt
    passes, nus = [], []
    for v_kmh, ld in zip(speeds_kmh, loads, strict=True):
        v = v_kmh / 3.6
        x = x0 + v * dt * np.arange(int((x1 - x0) / (v * dt)))
        passes.append(PassData(asdict(cfg), sigma, [Run(0, dt, x, np.zeros(x.size), np.ones(x.size, bool))]))
        nus.append(Nuisance(load=math.log(1.0 + ld)))
    from .solve import frame_for

    frame = frame_for(passes, nus, cfg.track.sleeper_offset, cfg.track.sleeper_spacing)
    lnk = np.full(frame.n_s, math.log(cfg.ce.D_mean))
    from ..inference.level_prior import dense

    Q = dense(joint.level_precision(frame)) / q
    cov = np.linalg.inv(Q)
    r = np.linalg.cholesky(cov) @ np.random.default_rng(seed).standard_normal(frame.n_m)
    prior = np.zeros((frame.size, frame.size))
    prior[np.arange(frame.n_s), np.arange(frame.n_s)] = 1.0 / joint.LNK_PRIOR**2
    prior[frame.n_s :, frame.n_s :] = Q
    info = [pass_information(pd, frame, lnk, r, nu, sigma) for pd, nu in zip(passes, nus, strict=True)]
    return Linearised(frame, lnk, r, prior, info, cov)
