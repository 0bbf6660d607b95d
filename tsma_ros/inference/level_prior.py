"""The rail's level as a Markov process along the track: its prior's precision is banded.

The German spectrum (model/irregularity.py) is rational,

    S(Omega) = A_v Omega_c^2 / ((Omega^2 + Omega_r^2) (Omega^2 + Omega_c^2)),

the output of a second-order linear system driven by white noise along the track (its poles at
-Omega_r and -Omega_c). Its autocovariance is closed-form,

    R(d) = K (exp(-Omega_r d) / Omega_r - exp(-Omega_c d) / Omega_c),
    K = pi A_v Omega_c^2 / (2 (Omega_c^2 - Omega_r^2)),

and sampled at nodes ``step`` apart it is an ARMA(2, 1) process: the AR part's roots are the poles
sampled, exp(-Omega step), and what the AR filter leaves is a moving average of order one. The
precision of n nodes is then A^T M A, A the AR filter (banded) and M the inverse of the MA part's
tridiagonal covariance, whose entries fall as theta^|i-j| (theta about -0.27 at ten nodes a bay):
cut where they are below TOL, it is banded, with about 25 bands. So the map's joint solve keeps
its normal equations banded along the track (trackmap/banded.py) at any length, where the dense
covariance (inference/irregularity.prior_covariance) needs n^2 memory and n^3 time.

Unlike the dense prior, which holds only the wavelengths synthesised (0.3-70 m), this is the
whole spectrum: the waves longer than 70 m, which a bogie's acceleration hardly sees, keep their
prior (sd 3.9 mm at unit amplitude over all wavelengths, 0.98 mm over D1).
"""

from __future__ import annotations

import math

import numpy as np

from ..model import irregularity as spectra

TOL = 1e-12  # M's entries kept down to this fraction of its diagonal


def autocovariance(d: np.ndarray, spectrum: str = "low") -> np.ndarray:
    """R(d) of the spectrum at unit amplitude (m^2), d in m."""
    a, b = spectra.OMEGA_R, spectra.OMEGA_C
    k = math.pi * spectra.A_V[spectrum] * b**2 / (2.0 * (b**2 - a**2))
    d = np.abs(np.asarray(d, dtype=float))
    return k * (np.exp(-a * d) / a - np.exp(-b * d) / b)


def arma(step: float, spectrum: str = "low") -> tuple[np.ndarray, float, float]:
    """The sampled process's AR filter c (r_i + c1 r_(i-1) + c2 r_(i-2) = e_i + theta e_(i-1)),
    theta and the innovations' variance."""
    ra, rb = math.exp(-spectra.OMEGA_R * step), math.exp(-spectra.OMEGA_C * step)
    c = np.array([1.0, -(ra + rb), ra * rb])
    R = autocovariance(np.arange(5) * step, spectrum)
    g = [sum(c[m] * c[n] * R[abs(k + n - m)] for m in range(3) for n in range(3)) for k in (0, 1)]
    rho = g[1] / g[0]
    theta = (1.0 - math.sqrt(1.0 - 4.0 * rho**2)) / (2.0 * rho) if rho != 0.0 else 0.0
    return c, theta, g[0] / (1.0 + theta**2)


def precision_band(n: int, step: float, spectrum: str = "low", q: float = 1.0) -> np.ndarray:
    """The prior precision of the level at n nodes ``step`` apart, amplitude^2 q, in LAPACK's lower
    banded storage: out[i - j, j] = Q[i, j] for i >= j (scipy.linalg.cholesky_banded(lower=True))."""
    c, theta, var_e = arma(step, spectrum)
    p = max(int(math.ceil(math.log(TOL) / math.log(max(abs(theta), 1e-300)))), 1) if theta else 0
    # M: the inverse of the MA(1) covariance, var_e ((1 + theta^2) on the diagonal, theta beside it)
    m = (-theta) ** np.arange(p + 1) / (var_e * (1.0 - theta**2))
    w = p + 2  # Q's lower bandwidth
    Q = np.zeros((w + 1, n))
    # the first two nodes: their stationary joint distribution (the AR filter starts at node 2)
    R = autocovariance(np.array([0.0, step]), spectrum)
    P0 = np.linalg.inv(np.array([[R[0], R[1]], [R[1], R[0]]]))
    k0 = min(n, 2)
    for i in range(k0):
        for j in range(i + 1):
            Q[i - j, j] += P0[i, j]
    # A^T M A over u_i = sum_k c_k r_(i-k), i = 2..n-1: Q[a, b] = sum over (i, i', ka, kb) with
    # a = i - ka, b = i' - kb of c_ka M[i, i'] c_kb, every ordered pair; the lower triangle kept
    i_all = np.arange(2, n)
    for lag in range(-p, p + 1):
        i = i_all[(i_all - lag >= 2) & (i_all - lag <= n - 1)]
        for ka in range(3):
            for kb in range(3):
                na, nb = i - ka, i - lag - kb
                low = na >= nb
                np.add.at(Q, (na[low] - nb[low], nb[low]), m[abs(lag)] * c[ka] * c[kb])
    return Q / q


def matvec(Q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Q x for a symmetric Q in lower banded storage."""
    out = Q[0] * x
    n = x.size
    for k in range(1, Q.shape[0]):
        out[k:] += Q[k, : n - k] * x[: n - k]
        out[: n - k] += Q[k, : n - k] * x[k:]
    return out


def quadratic(Q: np.ndarray, r: np.ndarray) -> float:
    """r^T Q r for Q in lower banded storage."""
    return float(r @ matvec(Q, r))


def dense(Q: np.ndarray) -> np.ndarray:
    """The full matrix of a lower banded Q (tests, small windows)."""
    n = Q.shape[1]
    out = np.zeros((n, n))
    for k in range(Q.shape[0]):
        i = np.arange(k, n)
        out[i, i - k] = Q[k, : n - k]
        out[i - k, i] = Q[k, : n - k]
    return out
