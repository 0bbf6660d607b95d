"""The rail's unevenness as a random input of known spectrum, marginalised out of every fit.

On uneven rail the bogie's acceleration is mostly the response to the rail top's level, not to the
support under it (ten to sixty times the support's, at the German low spectrum). A solver that
takes the rail for smooth fits that response as stiffness and reports an error many times the
stiffness with a sigma that does not warn of it. The bogie's response is linear in the level r
(the contact is a linear spring), so with a Gaussian prior r ~ N(0, q C0), C0 the spectrum's
covariance at unit amplitude (model/irregularity.py), the data's misfit from the support is
Gaussian with covariance

    sigma^2 (nu I + q Gw C0 Gw^T),        Gw: the weighted response to a unit level at each node,

and every solver fits its stiffness under that covariance: its residuals are whitened by it
(``Weight`` in problem.py). That is the posterior of the stiffness with the level marginalised.

The amplitude q and the misfit's excess nu over the noise estimate are read from each phase's
residual by maximum likelihood (a two-parameter grid once Gw C0 Gw^T is diagonalised); the
rail's level itself is the posterior mean given the fitted support: the longitudinal level of
geometry.csv.

Gw comes first from PER_BAY impulse responses on uniform support (a bump at each place in a bay,
shifted to each node's passing time): cheap, and what the amplitude is read from. On rail found
uneven the nodes the leading wheelset crosses in the window get their exact responses on the
phase's profile, one simulation per node in one batch (``refined``): the impulse responses left
a misfit 1.5 times the sensor's noise (the support's variation and the moving contact make the
system time-varying), the exact ones 0.13 times against the converged reference model.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.linalg import cholesky, solve_triangular, toeplitz

from ..config import Config
from ..model import irregularity as spectra
from ..model import simulation

# the level's nodes, on the sleeper grid: PER_BAY to a bay (0.109 m at 0.545 m, a third of the
# shortest wavelength synthesised) to read the amplitude, FINE_PER_BAY on rail found uneven. Every
# node lies at one of per_bay places in its bay, and on uniform support at constant speed the
# response to a bump at each place is the same in every bay: per_bay impulse responses give the
# response matrix there (one response for every node was 8-12 % off). The level's content at
# 0.3-0.6 m wavelengths is not represented by nodes 0.109 m apart to the noise: the exact
# responses on 5 nodes a bay left a misfit of 1.4 noise sigmas, on 10 nodes 0.13.
PER_BAY = 5
FINE_PER_BAY = 10
# the level this far behind the window still moves the bogie inside it: the frame's bounce on its
# primary suspension (about 7 Hz, 20 % damped) decays to a tenth in about 6 m at 120 km/h
LEAD_M = 6.0
END_M = 6.0  # m: 2.5 / beta of the rail on its softest support, where a wheel load's deflection is 8 %
PRIOR_BAND_M = spectra.BAND_M  # the prior's wavelengths: those synthesised
FINE = 2  # the impulse responses' samples per data sample, at most (model steps per sample)
BUMP_M = 1e-3  # the impulse response's bump (m): any height gives the same response per metre
# auto: an amplitude whose likelihood gain over smooth rail is below this (2 ln L, chi-square with
# one degree of freedom: p = 0.001) is taken as smooth rail; the model's own error at the
# sleeper-passing ripple must not be read as unevenness
SIGNIFICANT = 10.8
Q_GRID = np.logspace(-8, 2, 81)  # amplitude^2 tried (relative to the spectrum's)
NU_GRID = np.logspace(-1.5, 2.5, 41)  # the misfit variance over the noise estimate, tried
# the level is reported with at least this amplitude in its prior: on rail found smooth the
# posterior is then the data's, not a flat line with no uncertainty
Q_GEOMETRY = 0.1**2
# auto: an amplitude below this is smooth rail. On smooth rail the model's own error at the
# sleeper-passing ripple reads as an amplitude of 0.006-0.018 of the low spectrum, hugely
# significant (2 ln L 400-1200); a new line is 0.25. Whitening against it cost field-like-7 2.4
# points (1.5 to 3.9 %).
Q_MIN = 0.05**2
# the impulse responses are kept while the support's level and the speed stay this close (ln): on
# rail found uneven each phase's nodes get their exact responses anyway, and on smooth rail the
# responses only read the amplitude (a quarter of level moves the response by a few percent)
CACHE_LEVEL = math.log(1.25)
CACHE_SPEED = math.log(1.05)


def spectrum_of(cfg: Config) -> str:
    """The spectrum's shape: auto estimates the low spectrum's amplitude."""
    return "high" if cfg.track.irregularity == "high" else "low"


def prior_covariance(n: int, step: float, spectrum: str = "low",
                     band_m: tuple[float, float] = spectra.BAND_M) -> np.ndarray:
    """(n, n) covariance of the level at n nodes ``step`` apart, unit amplitude: the one-sided
    spectrum's cosine transform over the synthesised band, R(d) = int S(W) cos(W d) dW."""
    w = np.geomspace(2 * math.pi / band_m[1], 2 * math.pi / band_m[0], 4000)
    lags = np.arange(n) * step
    r = np.trapezoid(spectra.psd(w, spectrum)[None, :] * np.cos(np.outer(lags, w)), w, axis=1)
    return toeplitz(r)


def impulse_responses(level: float, cfg: Config, speed: float, length_m: float,
                      per_bay: int = PER_BAY) -> tuple[np.ndarray, np.ndarray, float]:
    """The sensor's acceleration per metre of a bump one node wide (a hat of half-width one node)
    at each of the ``per_bay`` places in a bay, on uniform support ``level`` at constant ``speed``:
    (per_bay, n) responses at samples 1..n, and the times the leading wheelset crosses each bump's
    top, and their sample period. The vehicle's trailing wheelset, if any, is in them."""
    tr = cfg.track
    # sampled FINE times finer than the data, with the model's own steps (a bump's response reaches
    # 150 Hz; interpolated linearly between samples 1 ms apart it was 12 % off, twice the support's
    # whole signal)
    sub = max(cfg.integrator.substeps // FINE, 1)
    cfg = cfg.replace(integrator={"dt": cfg.integrator.step * sub, "substeps": sub})
    dt = cfg.integrator.dt
    Ls = tr.sleeper_spacing
    step = Ls / per_bay
    behind = cfg.vehicle.wheelbase if cfg.vehicle.model == "bogie" else 0.0
    # a beam of its own, long enough that neither of its free ends is within END_M of a wheelset
    # (near an end the rail is softer: a response there was 20 % off in the frame's bounce)
    first = int(math.ceil((behind + END_M) / Ls)) * Ls
    start = first - 2 * step
    n_sl = int(math.ceil((start + length_m + Ls + END_M) / Ls)) + 1
    end = start + length_m + Ls
    steps = max(int((end - start) / (speed * dt)), 2)
    x = start + speed * dt * np.arange(steps + 1)
    # the smooth run and every bump's as one batch (one level row each, on shared points: a hat
    # at each place in the bay)
    tops_x = first + step * np.arange(per_bay)
    points = np.concatenate([[first - step], tops_x, [tops_x[-1] + step]])
    levels = np.zeros((per_bay + 1, points.size))
    levels[1 + np.arange(per_bay), 1 + np.arange(per_bay)] = BUMP_M
    acc, _ = simulation.simulate_batch(np.full((per_bay + 1, n_sl), level), x, cfg, None, (points, levels))
    return (acc[1:] - acc[:1]) / BUMP_M, (tops_x - start) / speed, dt


@dataclass
class RandomInput:
    """One phase's level as a random input: its nodes, the weighted response to each, the prior,
    and the thin SVD of A = Gw C0^(1/2) (T x n, n nodes <= T samples), in which every quantity
    below is a diagonal: Gw C0 Gw^T = P diag(d) P^T, d the squared singular values."""

    nodes: np.ndarray  # (n,) the nodes' positions in the phase's model frame (x_local's), m
    Gw: np.ndarray  # (T, n) the weighted acceleration (sqrt(mask) / sigma) per metre at each node
    C0: np.ndarray  # (n, n) the prior's covariance at unit amplitude, m^2
    root: np.ndarray  # (n, n) R with R R^T = C0
    A: np.ndarray  # (T, n) Gw C0^(1/2)
    P: np.ndarray  # (T, r) left singular vectors of A
    d: np.ndarray  # (r,) squared singular values
    spectrum: str = "low"
    exact: bool = False  # the nodes in the window have their exact responses (refined)

    def whitening(self, q: float, nu: float = 1.0) -> np.ndarray | None:
        """W (T, T) with W^T W = (nu I + q Gw C0 Gw^T)^-1, or None on smooth rail.

        W is the inverse of the covariance's lower Cholesky factor, so that the first n whitened
        residuals depend on the first n samples only (the innovations): the smoother takes a
        phase's data over its kept sleepers as those rows, and the next phase the rest."""
        if q <= 0:
            return None
        S = q * (self.A @ self.A.T)
        S[np.diag_indices_from(S)] += nu
        L = cholesky(S, lower=True)
        return solve_triangular(L, np.eye(L.shape[0]), lower=True)

    def log_likelihood(self, ew: np.ndarray, q: np.ndarray, nu: np.ndarray) -> np.ndarray:
        """ln p(residual | q, nu) up to a constant, on the grid q x nu (the residual weighted)."""
        z2 = (self.P.T @ ew) ** 2
        rest = max(float(ew @ ew) - float(np.sum(z2)), 0.0)  # in the directions the level cannot reach
        n_rest = ew.size - self.d.size
        nu = np.asarray(nu, float)
        s = nu[None, :, None] + np.outer(np.atleast_1d(q), self.d)[:, None, :]
        return -0.5 * (np.sum(np.log(s), axis=2) + np.sum(z2[None, None, :] / s, axis=2)
                       + n_rest * np.log(nu)[None, :] + rest / nu[None, :])

    def estimate(self, ew: np.ndarray) -> tuple[float | None, float, float, str]:
        """The amplitude^2 q the residual says (None: the data cannot tell it), the misfit's excess
        over the sensor's noise nu (the model's own error on the level's response, taken as white:
        a 1 % error of a response 300 times the noise is 3 noise sigmas), the likelihood gain over
        smooth rail (2 ln L), and why q is not estimated if it is not. An amplitude below Q_MIN,
        or not significant, is smooth rail."""
        if self.d.size == 0 or float(np.max(self.d)) * Q_GRID[-1] < 1.0:
            return None, 1.0, 0.0, "the level's response is below the noise here"
        ll = self.log_likelihood(ew, Q_GRID, NU_GRID)
        i, j = np.unravel_index(int(np.argmax(ll)), ll.shape)
        if i == Q_GRID.size - 1:
            return None, 1.0, float("nan"), "the misfit is beyond any unevenness of the spectrum's shape"
        smooth = float(self.log_likelihood(ew, np.array([0.0]), NU_GRID).max())
        gain = 2.0 * float(ll[i, j] - smooth)
        if gain < SIGNIFICANT or Q_GRID[i] < Q_MIN:
            return 0.0, 1.0, gain, ""
        return float(Q_GRID[i]), float(NU_GRID[j]), gain, ""

    def posterior(self, ew: np.ndarray, q: float, nu: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The level's posterior mean and covariance at the nodes given the weighted residual.

        The covariance in the prior's square root, q R (I + (q / nu) A^T A)^-1 R^T with C0 = R R^T:
        positive semi-definite by construction. The textbook q C0 - q^2 C0 Gw^T S^-1 Gw C0 subtracts
        two nearly equal matrices where the data tell the level far better than the prior (every
        phase at speed): on one machine's BLAS it gave negative variances (test_rail_level)."""
        B = self.Gw @ self.C0
        f = q * self.d / (nu + q * self.d)
        # the mean: in the thin SVD's diagonal, (nu I + q P d P^T)^-1
        mean = q * (B.T @ (ew - self.P @ (f * (self.P.T @ ew)))) / nu
        M = (q / nu) * (self.A.T @ self.A)
        M[np.diag_indices_from(M)] += 1.0
        X = solve_triangular(cholesky(M, lower=True), self.root.T, lower=True)
        return mean, q * (X.T @ X)


# squared singular values below this fraction of the largest carry no level the data can see
THIN_RTOL = 1e-10


def thin_svd(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, d): the left singular vectors of A (T x n, n <= T) and the squared singular values, of
    those above THIN_RTOL of the largest, from the eigen-decomposition of the n x n Gram matrix.
    Measured: an SVD of the 360 x 165 matrix of a phase at 120 km/h took 18 ms, a sixth of the
    phase's Python time; this is a few. The directions left out have d below THIN_RTOL of the
    largest, q d far below the noise: the likelihood treats them as the noise alone, as it did.
    (The whitening and the level's posterior mean use A itself.)"""
    w, V = np.linalg.eigh(A.T @ A)
    keep = w > THIN_RTOL * max(float(w[-1]), 1e-300)
    w, V = w[keep][::-1], V[:, keep][:, ::-1]
    return (A @ V) / np.sqrt(w)[None, :], w


@lru_cache(maxsize=8)
def _prior(n: int, step: float, spectrum: str) -> tuple[np.ndarray, np.ndarray]:
    """The prior's covariance at n nodes and a square root of it (the same for every phase of a
    run: cached)."""
    C = prior_covariance(n, step, spectrum, PRIOR_BAND_M)
    w, V = np.linalg.eigh(C)
    return C, V * np.sqrt(np.maximum(w, 0.0))[None, :]


def build(x_local: np.ndarray, mask: np.ndarray, sigma2: float, level: float, cfg: Config,
          spectrum: str, responses: Callable | None = None, per_bay: int = PER_BAY) -> RandomInput:
    """The random input of a phase whose wheelset runs over x_local (samples 0..T, the objective's
    samples 1..T) on support near ``level`` (N/m); ``responses(level, speed, length)`` gives the
    impulse responses (a cache of impulse_responses), with ``per_bay`` nodes to a sleeper bay."""
    dt = cfg.integrator.dt
    T = x_local.size - 1
    speed = float((x_local[-1] - x_local[0]) / (T * dt))
    behind = cfg.vehicle.wheelbase if cfg.vehicle.model == "bogie" else 0.0
    step = cfg.track.sleeper_spacing / per_bay
    i_lo = int(math.floor((x_local[0] - LEAD_M - behind) / step))
    idx = np.arange(i_lo, int(math.ceil(x_local[-1] / step)) + 1)
    nodes = idx * step  # on the model's sleeper grid (its sleepers at multiples of the spacing)
    length = float(x_local[-1] - nodes[0])
    h, t_top, dt_h = (responses or (lambda lv, v, n, pb: impulse_responses(lv, cfg, v, n, pb)))(
        level, speed, length, per_bay)
    t_h = (np.arange(h.shape[1]) + 1) * dt_h
    # the time the leading wheelset crosses each node (before the window: at the phase's speed)
    t_x = np.arange(T + 1) * dt
    tau = np.where(nodes >= x_local[0], np.interp(nodes, x_local, t_x), (nodes - x_local[0]) / speed)
    lag = (np.arange(T) + 1)[:, None] * dt - tau[None, :]
    G = np.empty(lag.shape)
    place = np.mod(idx, per_bay)
    for m in range(per_bay):
        at = place == m
        # cubic between the fine samples: linearly the response's 100-150 Hz content was 2 % off
        # per node
        spline = make_interp_spline(np.r_[0.0, t_h], np.r_[0.0, h[m]], k=3)
        arg = lag[:, at] + t_top[m]
        G[:, at] = np.where((arg > 0) & (arg < t_h[-1]), spline(np.clip(arg, 0.0, t_h[-1])), 0.0)
    Gw = G * (np.sqrt(mask) / math.sqrt(sigma2))[:, None]
    C0, root = _prior(nodes.size, step, spectrum)
    A = Gw @ root
    P, d = thin_svd(A)
    return RandomInput(nodes, Gw, C0, root, A, P, d, spectrum)


def refined(rough: RandomInput, k: np.ndarray, x_local: np.ndarray, state: np.ndarray | None,
            mask: np.ndarray, sigma2: float, model: Config, responses: Callable | None = None) -> RandomInput:
    """The random input with the exact response of every node the leading wheelset crosses in the
    window: the model's own run over a bump at each node, on profile k from the phase's start
    state, one candidate per node in a single batch.

    The impulse responses assume uniform support; over the field's varying support the level's
    response they give left a misfit 2-2.5 times the sensor's noise (a response 300 times the
    noise, a percent off), which the support then took up: the phase's fit went 60 % off. The
    nodes behind the window act through the start state, which the impulse responses give well
    (the frame's slow decay). The nodes are FINE_PER_BAY to a bay."""
    fine = model.track.sleeper_spacing / FINE_PER_BAY
    if rough.nodes.size < 2 or abs(float(rough.nodes[1] - rough.nodes[0]) - fine) > 1e-9:
        rough = build(x_local, mask, sigma2, float(np.median(k)), model, rough.spectrum, responses, FINE_PER_BAY)
    j = np.flatnonzero(rough.nodes >= x_local[0])
    if j.size == 0:
        return rough
    levels = np.zeros((j.size, rough.nodes.size))
    levels[np.arange(j.size), j] = BUMP_M
    base = simulation.simulate_batch(k[None, :], x_local, model, state)[0][0]
    acc = simulation.simulate_batch(np.repeat(k[None, :], j.size, axis=0), x_local, model, state,
                                    (rough.nodes, levels))[0]
    Gw = rough.Gw.copy()
    Gw[:, j] = ((acc - base[None, :]) / BUMP_M * (np.sqrt(mask) / math.sqrt(sigma2))[None, :]).T
    _, root = _prior(rough.nodes.size, float(rough.nodes[1] - rough.nodes[0]), rough.spectrum)
    A = Gw @ root
    P, d = thin_svd(A)
    return RandomInput(rough.nodes, Gw, rough.C0, root, A, P, d, rough.spectrum, True)


class ResponseCache:
    """Impulse responses kept while the support's level and the speed stay close (CACHE_LEVEL,
    CACHE_SPEED): the response to the rail's level is mostly the vehicle's own on its suspension."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self._kept: dict[int, tuple[tuple[float, float, float], tuple]] = {}

    def __call__(self, level: float, speed: float, length: float, per_bay: int = PER_BAY):
        got = self._kept.get(per_bay)
        if got is not None:
            (lv, v, n), value = got
            if abs(math.log(level / lv)) <= CACHE_LEVEL and abs(math.log(speed / v)) <= CACHE_SPEED and length <= n:
                return value
        value = impulse_responses(level, self.cfg, speed, length + 2.0, per_bay)
        self._kept[per_bay] = ((level, speed, length + 2.0), value)
        return value
