"""Compiled, population-batched Wilson-theta kernel of the coupled vehicle-track system.

Why it is fast, with the physics unchanged:
- The only time-varying part of the coupled stiffness is the Hertzian contact spring, which is the
  rank-1 term kH g g^T with g = e_wheelset - N(x). The rest of the effective stiffness
  K + a0 M + a1 C is constant, block-diagonal (vehicle 3x3, rail banded, half-bandwidth 3) and is
  Cholesky-factored once per candidate. Each step is then two banded triangular solve pairs and a
  Sherman-Morrison correction: O(n) work and no allocation inside the time loop.
- Candidates of a population are independent, so ``prange`` spreads them over the cores; the
  kernel is ``nogil`` so a calling thread does not hold the GIL while it runs.

State layout: ``state[0] = u``, ``state[1] = v``, ``state[2] = a`` over the DOFs
(carriage, bogie, wheelset, w0, r0, w1, r1, ...), displacements positive downwards.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

NV = 3  # vehicle DOFs
BW = 3  # rail half-bandwidth

# indices of the vehicle parameter vector
P_MC, P_MB, P_MW, P_CS, P_CP, P_KS, P_KP, P_KH, P_G = range(9)


@njit(cache=True, nogil=True)
def band_cholesky(A: np.ndarray, L: np.ndarray) -> None:
    """Lower band Cholesky: A[i, d] = A(i, i-d) in, L[i, d] = L(i, i-d) out."""
    n = A.shape[0]
    for i in range(n):
        j0 = max(0, i - BW)
        for j in range(j0, i + 1):
            s = A[i, i - j]
            for k in range(max(j0, j - BW), j):
                s -= L[i, i - k] * L[j, j - k]
            if i == j:
                if s <= 0.0:
                    s = 1e-300  # not positive definite; caller checks for non-finite output
                L[i, 0] = np.sqrt(s)
            else:
                L[i, i - j] = s / L[j, 0]


@njit(cache=True, nogil=True)
def band_solve(L: np.ndarray, b: np.ndarray) -> None:
    """Solve (L L^T) x = b in place."""
    n = L.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(max(0, i - BW), i):
            s -= L[i, i - k] * b[k]
        b[i] = s / L[i, 0]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, min(n, i + BW + 1)):
            s -= L[k, k - i] * b[k]
        b[i] = s / L[i, 0]


@njit(cache=True, nogil=True)
def band_solve_from(L: np.ndarray, rdiag: np.ndarray, b: np.ndarray, first: int) -> None:
    """band_solve with the reciprocal diagonal given, for a b that is zero before index ``first``.

    The time loop's two solves per step are most of a step; multiplying by a stored reciprocal
    instead of dividing, and starting the forward pass where the contact's load begins, halves
    them without changing a digit that matters (the dense reference test holds to 1e-8).
    """
    n = L.shape[0]
    for i in range(first, n):
        s = b[i]
        for k in range(max(first, i - BW), i):
            s -= L[i, i - k] * b[k]
        b[i] = s * rdiag[i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, min(n, i + BW + 1)):
            s -= L[k, k - i] * b[k]
        b[i] = s * rdiag[i]


@njit(cache=True, nogil=True)
def _shape(x: float, Ls: float, n_nodes: int, N: np.ndarray) -> int:
    """Hermite shape functions of the contact at x; returns the first rail DOF they act on."""
    e = int(x // Ls)
    if e > n_nodes - 2:
        e = n_nodes - 2
    if e < 0:
        e = 0
    xi = x / Ls - e
    xi2 = xi * xi
    xi3 = xi2 * xi
    N[0] = 1.0 - 3.0 * xi2 + 2.0 * xi3
    N[1] = Ls * (xi - 2.0 * xi2 + xi3)
    N[2] = 3.0 * xi2 - 2.0 * xi3
    N[3] = Ls * (xi3 - xi2)
    return 2 * e


@njit(cache=True, nogil=True)
def _static_state(k: np.ndarray, Kb: np.ndarray, veh: np.ndarray, x0: float, Ls: float,
                  u: np.ndarray) -> None:
    """Static equilibrium under gravity: the vehicle's weight passes whole through the contact."""
    n_nodes = k.shape[0]
    nt = 2 * n_nodes
    A = Kb.copy()
    for i in range(n_nodes):
        A[2 * i, 0] += k[i]
    Lc = np.zeros_like(A)
    band_cholesky(A, Lc)
    N = np.zeros(4)
    d0 = _shape(x0, Ls, n_nodes, N)
    g = veh[P_G]
    P = (veh[P_MC] + veh[P_MB] + veh[P_MW]) * g
    ut = np.zeros(nt)
    for j in range(4):
        ut[d0 + j] = P * N[j]
    band_solve(Lc, ut)
    for i in range(nt):
        u[NV + i] = ut[i]
    wr = 0.0
    for j in range(4):
        wr += N[j] * ut[d0 + j]
    u[2] = wr + P / veh[P_KH]
    u[1] = u[2] + (veh[P_MC] + veh[P_MB]) * g / veh[P_KP]
    u[0] = u[1] + veh[P_MC] * g / veh[P_KS]


@njit(cache=True, nogil=True)
def run_one(k: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, veh: np.ndarray,
            x: np.ndarray, Ls: float, dt: float, theta: float, state: np.ndarray,
            acc: np.ndarray, rec: np.ndarray) -> None:
    """Step one candidate from ``state`` (updated in place) over positions x[0..T].

    acc[t] receives the bogie acceleration at step t+1; rec, if it has T rows, receives
    (carriage, bogie, wheelset, rail-under-wheel displacement, contact force) at step t+1.
    """
    n_nodes = k.shape[0]
    nt = 2 * n_nodes
    n = NV + nt
    T = x.shape[0] - 1
    record = rec.shape[0] == T

    th = theta * dt
    a0 = 6.0 / (th * th)
    a1 = 3.0 / th
    a2 = 6.0 / th
    a3 = th / 2.0
    b0 = a0 / theta
    b1 = a2 / theta
    b2 = 1.0 - 3.0 / theta

    mc, mb, mw = veh[P_MC], veh[P_MB], veh[P_MW]
    cs, cp, ks, kp, kH = veh[P_CS], veh[P_CP], veh[P_KS], veh[P_KP], veh[P_KH]
    g = veh[P_G]

    # vehicle block of the effective stiffness, inverted once (3x3)
    Av = np.zeros((3, 3))
    Av[0, 0] = ks + a0 * mc + a1 * cs
    Av[0, 1] = -ks - a1 * cs
    Av[1, 0] = Av[0, 1]
    Av[1, 1] = ks + kp + a0 * mb + a1 * (cs + cp)
    Av[1, 2] = -kp - a1 * cp
    Av[2, 1] = Av[1, 2]
    Av[2, 2] = kp + a0 * mw + a1 * cp
    Avi = np.linalg.inv(Av)

    # rail block of the effective stiffness, factored once
    At = np.empty((nt, BW + 1))
    for i in range(nt):
        for d in range(BW + 1):
            At[i, d] = Kb[i, d] + a0 * Mb[i, d]
    for i in range(n_nodes):
        At[2 * i, 0] += k[i] + a1 * c_sup[i]
    Lt = np.zeros_like(At)
    band_cholesky(At, Lt)
    rdiag = np.empty(nt)
    for i in range(nt):
        rdiag[i] = 1.0 / Lt[i, 0]

    u = state[0]
    v = state[1]
    a = state[2]
    p = np.empty(n)  # M(a0 u + a2 v + 2a)
    q = np.empty(n)  # C(a1 u + 2v + a3 a)
    y = np.empty(n)
    zt = np.zeros(nt)
    N = np.zeros(4)
    uth = np.empty(n)

    for t in range(T):
        for i in range(n):
            p[i] = a0 * u[i] + a2 * v[i] + 2.0 * a[i]
            q[i] = a1 * u[i] + 2.0 * v[i] + a3 * a[i]
        # right-hand side R_hat = F + M p + C q, vehicle part
        rv0 = mc * g + mc * p[0] + cs * (q[0] - q[1])
        rv1 = mb * g + mb * p[1] + cs * (q[1] - q[0]) + cp * (q[1] - q[2])
        rv2 = mw * g + mw * p[2] + cp * (q[2] - q[1])
        for i in range(3):
            y[i] = Avi[i, 0] * rv0 + Avi[i, 1] * rv1 + Avi[i, 2] * rv2
        # rail part: banded consistent mass times p plus diagonal support damping times q
        for i in range(nt):
            s = Mb[i, 0] * p[NV + i]
            for d in range(1, BW + 1):
                if i - d >= 0:
                    s += Mb[i, d] * p[NV + i - d]
                if i + d < nt:
                    s += Mb[i + d, d] * p[NV + i + d]
            y[NV + i] = s
        for i in range(n_nodes):
            y[NV + 2 * i] += c_sup[i] * q[NV + 2 * i]
        band_solve_from(Lt, rdiag, y[NV:], 0)

        # contact at t + theta dt, g = e_wheel - N
        xt = x[t] + theta * (x[t + 1] - x[t])
        d0 = _shape(xt, Ls, n_nodes, N)
        for i in range(nt):
            zt[i] = 0.0
        for j in range(4):
            zt[d0 + j] = -N[j]
        band_solve_from(Lt, rdiag, zt, d0)
        gy = y[2]
        gz = Avi[2, 2]
        for j in range(4):
            gy -= N[j] * y[NV + d0 + j]
            gz -= N[j] * zt[d0 + j]
        f = kH * gy / (1.0 + kH * gz)
        for i in range(3):
            uth[i] = y[i] - f * Avi[i, 2]
        for i in range(nt):
            uth[NV + i] = y[NV + i] - f * zt[i]

        for i in range(n):
            an = b0 * (uth[i] - u[i]) - b1 * v[i] + b2 * a[i]
            u[i] += dt * v[i] + dt * dt / 6.0 * (an + 2.0 * a[i])
            v[i] += 0.5 * dt * (an + a[i])
            a[i] = an
        acc[t] = a[1]
        if record:
            d0 = _shape(x[t + 1], Ls, n_nodes, N)
            wr = 0.0
            for j in range(4):
                wr += N[j] * u[NV + d0 + j]
            rec[t, 0] = u[0]
            rec[t, 1] = u[1]
            rec[t, 2] = u[2]
            rec[t, 3] = wr
            rec[t, 4] = kH * (u[2] - wr)


@njit(cache=True, nogil=True, parallel=True)
def run_batch(K: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, veh: np.ndarray,
              x: np.ndarray, Ls: float, dt: float, theta: float, states: np.ndarray,
              static_start: bool, acc: np.ndarray) -> None:
    """Run every candidate profile K[p] from states[p] (or from static equilibrium)."""
    P = K.shape[0]
    rec = np.zeros((0, 5))
    for p in prange(P):
        if static_start:
            for r in range(3):
                for i in range(states.shape[2]):
                    states[p, r, i] = 0.0
            _static_state(K[p], Kb, veh, x[0], Ls, states[p, 0])
        run_one(K[p], c_sup, Kb, Mb, veh, x, Ls, dt, theta, states[p], acc[p], rec)


@njit(cache=True, nogil=True)
def static_state(k: np.ndarray, Kb: np.ndarray, veh: np.ndarray, x0: float, Ls: float) -> np.ndarray:
    u = np.zeros(NV + 2 * k.shape[0])
    _static_state(k, Kb, veh, x0, Ls, u)
    return u
