"""Compiled, population-batched time integration of the coupled vehicle-track system.

Why it is fast, with the physics unchanged:
- The only time-varying part of the coupled stiffness is the contact spring, the rank-1 term
  kc g g^T with g = e_wheelset - N(x). The rest of the effective stiffness K + a0 M + a1 C is
  constant, block-diagonal (vehicle 3x3, rail banded, half-bandwidth 3) and is Cholesky-factored
  once per candidate. Each step is then three banded triangular passes and a Sherman-Morrison
  correction: O(n) work and no allocation inside the time loop.
- Candidates of a population are independent, so ``prange`` spreads them over the cores; the
  kernel is ``nogil`` so a calling thread does not hold the GIL while it runs.

The rail mesh has ``m`` Euler-Bernoulli elements per sleeper bay; the supports sit on every m-th
node. The contact spring kc(x) is the Hertzian kH in series with the rail's own flexibility under a
point load inside an element, which the element's cubic interpolation leaves out:
c(xi) = Le^3 xi^3 (1 - xi)^3 / (3 EI), the deflection of a clamped-clamped span under the load
(``cflex`` = Le^3 / (3 EI); 0 gives the plain Hermite contact of the paper). With it the static
deflection under the wheel is exact at any load position, as the nodal values of Hermite elements
are (tsma_ros/model/rail.py; docs/method.md, "The converged model").

Two integrators, each with ``sub`` steps inside one sample period ``dt`` (positions interpolated
linearly), the output being the state at the end of each sample:
- scheme 0, Wilson-theta (the paper's): equilibrium at t + theta h, contact there;
- scheme 1, Newmark average acceleration (trapezoidal, beta 1/4, gamma 1/2): equilibrium at t + h,
  second order, no numerical damping.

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
WILSON, NEWMARK = 0, 1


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
def _forward(L: np.ndarray, rdiag: np.ndarray, b: np.ndarray, first: int) -> None:
    """b <- L^-1 b in place, for a b that is zero before index ``first`` (so is the result)."""
    n = L.shape[0]
    for i in range(first, min(first + BW, n)):
        s = b[i]
        for k in range(first, i):
            s -= L[i, i - k] * b[k]
        b[i] = s * rdiag[i]
    for i in range(first + BW, n):  # the band's full width, unrolled
        b[i] = (b[i] - L[i, 1] * b[i - 1] - L[i, 2] * b[i - 2] - L[i, 3] * b[i - 3]) * rdiag[i]


@njit(cache=True, nogil=True)
def _backward(L: np.ndarray, rdiag: np.ndarray, b: np.ndarray) -> None:
    """b <- L^-T b in place."""
    n = L.shape[0]
    for i in range(n - 1, max(n - 1 - BW, -1), -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= L[k, k - i] * b[k]
        b[i] = s * rdiag[i]
    for i in range(n - 1 - BW, -1, -1):  # the band's full width, unrolled
        b[i] = (b[i] - L[i + 1, 1] * b[i + 1] - L[i + 2, 2] * b[i + 2] - L[i + 3, 3] * b[i + 3]) * rdiag[i]


@njit(cache=True, nogil=True)
def _shape(x: float, Le: float, n_nodes: int, N: np.ndarray) -> tuple[int, float]:
    """Hermite shape functions of the contact at x; the first rail DOF they act on and the local
    coordinate xi in the element."""
    e = int(x // Le)
    if e > n_nodes - 2:
        e = n_nodes - 2
    if e < 0:
        e = 0
    xi = x / Le - e
    xi2 = xi * xi
    xi3 = xi2 * xi
    N[0] = 1.0 - 3.0 * xi2 + 2.0 * xi3
    N[1] = Le * (xi - 2.0 * xi2 + xi3)
    N[2] = 3.0 * xi2 - 2.0 * xi3
    N[3] = Le * (xi3 - xi2)
    return 2 * e, xi


@njit(cache=True, nogil=True)
def _local_flex(xi: float, cflex: float) -> float:
    """Flexibility of the rail under a point load at xi inside a clamped element, m/N."""
    b = xi * (1.0 - xi)
    return cflex * b * b * b


@njit(cache=True, nogil=True)
def _static_state(k: np.ndarray, Kb: np.ndarray, veh: np.ndarray, x0: float, Le: float, m: int,
                  cflex: float, u: np.ndarray) -> None:
    """Static equilibrium under gravity: the vehicle's weight passes whole through the contact."""
    nt = Kb.shape[0]
    n_nodes = nt // 2
    A = Kb.copy()
    for i in range(k.shape[0]):
        A[2 * i * m, 0] += k[i]
    Lc = np.zeros_like(A)
    band_cholesky(A, Lc)
    N = np.zeros(4)
    d0, xi = _shape(x0, Le, n_nodes, N)
    g = veh[P_G]
    P = (veh[P_MC] + veh[P_MB] + veh[P_MW]) * g
    ut = np.zeros(nt)
    for j in range(4):
        ut[d0 + j] = P * N[j]
    band_solve(Lc, ut)
    for i in range(nt):
        u[NV + i] = ut[i]
    wr = P * _local_flex(xi, cflex)
    for j in range(4):
        wr += N[j] * ut[d0 + j]
    u[2] = wr + P / veh[P_KH]
    u[1] = u[2] + (veh[P_MC] + veh[P_MB]) * g / veh[P_KP]
    u[0] = u[1] + veh[P_MC] * g / veh[P_KS]


@njit(cache=True, nogil=True)
def run_one(k: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, veh: np.ndarray,
            x: np.ndarray, Le: float, m: int, cflex: float, dt: float, sub: int, scheme: int,
            theta: float, state: np.ndarray, acc: np.ndarray, rec: np.ndarray) -> None:
    """Step one candidate from ``state`` (updated in place) over positions x[0..T], sample by sample.

    acc[t] receives the bogie acceleration at the end of sample t+1; rec, if it has T rows,
    receives (carriage, bogie, wheelset, rail-under-wheel displacement, contact force) there.
    """
    nt = Kb.shape[0]
    n_nodes = nt // 2
    n = NV + nt
    T = x.shape[0] - 1
    record = rec.shape[0] == T
    h = dt / sub

    if scheme == WILSON:
        th = theta * h
        a0 = 6.0 / (th * th)
        a1 = 3.0 / th
        pa, pb = 6.0 / th, 2.0  # p = a0 u + pa v + pb a
        qa, qb = 2.0, th / 2.0  # q = a1 u + qa v + qb a
        tc = theta  # where in the step the contact is placed
    else:
        a0 = 4.0 / (h * h)
        a1 = 2.0 / h
        pa, pb = 4.0 / h, 1.0
        qa, qb = 1.0, 0.0
        tc = 1.0
    b0 = a0 / theta
    b1 = pa / theta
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
    n_sup = k.shape[0]
    for i in range(n_sup):
        At[2 * i * m, 0] += k[i] + a1 * c_sup[i]
    Lt = np.zeros_like(At)
    band_cholesky(At, Lt)
    rdiag = np.empty(nt)
    for i in range(nt):
        rdiag[i] = 1.0 / Lt[i, 0]

    u = state[0]
    v = state[1]
    a = state[2]
    p = np.empty(n)  # M(a0 u + pa v + pb a)
    q = np.empty(n)  # C(a1 u + qa v + qb a)
    y = np.empty(n)
    zt = np.zeros(nt)
    N = np.zeros(4)
    s = np.empty(n)

    for t in range(T):
        for r in range(sub):
            for i in range(n):
                p[i] = a0 * u[i] + pa * v[i] + pb * a[i]
                q[i] = a1 * u[i] + qa * v[i] + qb * a[i]
            # right-hand side R_hat = F + M p + C q, vehicle part
            rv0 = mc * g + mc * p[0] + cs * (q[0] - q[1])
            rv1 = mb * g + mb * p[1] + cs * (q[1] - q[0]) + cp * (q[1] - q[2])
            rv2 = mw * g + mw * p[2] + cp * (q[2] - q[1])
            for i in range(3):
                y[i] = Avi[i, 0] * rv0 + Avi[i, 1] * rv1 + Avi[i, 2] * rv2
            # rail part: banded consistent mass times p plus diagonal support damping times q
            pr = p[NV:]
            for i in range(nt):
                if BW <= i < nt - BW:  # interior rows without bound checks: most of the product
                    y[NV + i] = (Mb[i, 0] * pr[i] + Mb[i, 1] * pr[i - 1] + Mb[i, 2] * pr[i - 2]
                                 + Mb[i, 3] * pr[i - 3] + Mb[i + 1, 1] * pr[i + 1] + Mb[i + 2, 2] * pr[i + 2]
                                 + Mb[i + 3, 3] * pr[i + 3])
                else:
                    sm = Mb[i, 0] * pr[i]
                    for d in range(1, BW + 1):
                        if i - d >= 0:
                            sm += Mb[i, d] * pr[i - d]
                        if i + d < nt:
                            sm += Mb[i + d, d] * pr[i + d]
                    y[NV + i] = sm
            for i in range(n_sup):
                y[NV + 2 * i * m] += c_sup[i] * q[NV + 2 * i * m]
            # The rail's part in three passes of its Cholesky factor L (A = L L^T): v = L^-1 R and
            # w = L^-1 N (from the contact's first DOF on), whose dot products give N.A^-1 R and
            # N.A^-1 N for the Sherman-Morrison contact force f; then one backward pass of v + f w
            # is the rail's displacement A^-1 (R + f N).
            vr = y[NV:]
            _forward(Lt, rdiag, vr, 0)

            # contact where the scheme places equilibrium, g = e_wheel - N
            xt = x[t] + ((r + tc) / sub) * (x[t + 1] - x[t])
            d0, xi = _shape(xt, Le, n_nodes, N)
            kc = 1.0 / (1.0 / kH + _local_flex(xi, cflex))
            for j in range(4):
                zt[d0 + j] = N[j]
            for i in range(d0 + 4, nt):
                zt[i] = 0.0
            _forward(Lt, rdiag, zt, d0)
            gy = y[2]
            gz = Avi[2, 2]
            for i in range(d0, nt):
                gy -= zt[i] * vr[i]
                gz += zt[i] * zt[i]
            f = kc * gy / (1.0 + kc * gz)
            for i in range(3):
                s[i] = y[i] - f * Avi[i, 2]
            for i in range(d0):
                s[NV + i] = vr[i]
            for i in range(d0, nt):
                s[NV + i] = vr[i] + f * zt[i]
            _backward(Lt, rdiag, s[NV:])

            if scheme == WILSON:
                for i in range(n):
                    an = b0 * (s[i] - u[i]) - b1 * v[i] + b2 * a[i]
                    u[i] += h * v[i] + h * h / 6.0 * (an + 2.0 * a[i])
                    v[i] += 0.5 * h * (an + a[i])
                    a[i] = an
            else:
                for i in range(n):
                    an = a0 * (s[i] - u[i]) - pa * v[i] - a[i]
                    v[i] += 0.5 * h * (an + a[i])
                    u[i] = s[i]
                    a[i] = an
        acc[t] = a[1]
        if record:
            d0, xi = _shape(x[t + 1], Le, n_nodes, N)
            wn = 0.0
            for j in range(4):
                wn += N[j] * u[NV + d0 + j]
            kc = 1.0 / (1.0 / kH + _local_flex(xi, cflex))
            f = kc * (u[2] - wn)
            rec[t, 0] = u[0]
            rec[t, 1] = u[1]
            rec[t, 2] = u[2]
            rec[t, 3] = wn + f * _local_flex(xi, cflex)
            rec[t, 4] = f


# Candidates stepped together in one loop: every triangular pass is a chain of dependent
# multiply-adds, so one candidate alone waits on latency; LANES independent chains side by side
# fill the vector units (numba vectorises the innermost loop over the lanes).
LANES = 16  # the widest group; smaller batches use narrower ones (lanes_for)


@njit(cache=True, nogil=True)
def lanes_for(P: int) -> int:
    """Lanes per group for a batch of P; 1 runs each candidate alone (run_one). Below 8 candidates
    (a state correction, a line search) padding and the lanes' strided loops cost more than the
    latency they hide (measured in benchmarks/bench_forward.py)."""
    if P < 8:
        return 1
    w = LANES
    while P < 2 * w:  # at least two groups, one per core
        w //= 2
    return w


@njit(cache=True, nogil=True)
def _run_lanes(K: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, veh: np.ndarray,
               x: np.ndarray, Le: float, m: int, cflex: float, dt: float, sub: int, scheme: int,
               theta: float, st: np.ndarray, acc: np.ndarray) -> None:
    """run_one for LANES candidates at once: K (LANES, N), st (3, n, LANES), acc (LANES, T).

    The same operations in the same order as run_one, lane by lane."""
    W = K.shape[0]
    nt = Kb.shape[0]
    n_nodes = nt // 2
    n = NV + nt
    T = x.shape[0] - 1
    h = dt / sub
    if scheme == WILSON:
        th = theta * h
        a0 = 6.0 / (th * th)
        a1 = 3.0 / th
        pa, pb = 6.0 / th, 2.0
        qa, qb = 2.0, th / 2.0
        tc = theta
    else:
        a0 = 4.0 / (h * h)
        a1 = 2.0 / h
        pa, pb = 4.0 / h, 1.0
        qa, qb = 1.0, 0.0
        tc = 1.0
    b0 = a0 / theta
    b1 = pa / theta
    b2 = 1.0 - 3.0 / theta
    mc, mb, mw = veh[P_MC], veh[P_MB], veh[P_MW]
    cs, cp, ks, kp, kH = veh[P_CS], veh[P_CP], veh[P_KS], veh[P_KP], veh[P_KH]
    g = veh[P_G]
    Av = np.zeros((3, 3))
    Av[0, 0] = ks + a0 * mc + a1 * cs
    Av[0, 1] = -ks - a1 * cs
    Av[1, 0] = Av[0, 1]
    Av[1, 1] = ks + kp + a0 * mb + a1 * (cs + cp)
    Av[1, 2] = -kp - a1 * cp
    Av[2, 1] = Av[1, 2]
    Av[2, 2] = kp + a0 * mw + a1 * cp
    Avi = np.linalg.inv(Av)

    n_sup = K.shape[1]
    L = np.zeros((nt, BW + 1, W))
    rd = np.empty((nt, W))
    At = np.empty((nt, BW + 1))
    Lc = np.empty((nt, BW + 1))
    for c in range(W):
        for i in range(nt):
            for d in range(BW + 1):
                At[i, d] = Kb[i, d] + a0 * Mb[i, d]
                Lc[i, d] = 0.0
        for i in range(n_sup):
            At[2 * i * m, 0] += K[c, i] + a1 * c_sup[i]
        band_cholesky(At, Lc)
        for i in range(nt):
            for d in range(BW + 1):
                L[i, d, c] = Lc[i, d]
            rd[i, c] = 1.0 / Lc[i, 0]

    u = st[0]
    v = st[1]
    a = st[2]
    p = np.empty((n, W))
    q = np.empty((n, W))
    y = np.empty((n, W))
    sv = np.empty((n, W))
    zt = np.zeros((nt, W))
    N = np.zeros(4)
    gy = np.empty(W)
    gz = np.empty(W)
    f = np.empty(W)
    yr = y[NV:]
    sr = sv[NV:]
    pr = p[NV:]

    for t in range(T):
        for r in range(sub):
            for i in range(n):
                for c in range(W):
                    p[i, c] = a0 * u[i, c] + pa * v[i, c] + pb * a[i, c]
                    q[i, c] = a1 * u[i, c] + qa * v[i, c] + qb * a[i, c]
            for c in range(W):
                rv0 = mc * g + mc * p[0, c] + cs * (q[0, c] - q[1, c])
                rv1 = mb * g + mb * p[1, c] + cs * (q[1, c] - q[0, c]) + cp * (q[1, c] - q[2, c])
                rv2 = mw * g + mw * p[2, c] + cp * (q[2, c] - q[1, c])
                for i in range(3):
                    y[i, c] = Avi[i, 0] * rv0 + Avi[i, 1] * rv1 + Avi[i, 2] * rv2
            for i in range(nt):
                if BW <= i < nt - BW:
                    for c in range(W):
                        yr[i, c] = (Mb[i, 0] * pr[i, c] + Mb[i, 1] * pr[i - 1, c] + Mb[i, 2] * pr[i - 2, c]
                                    + Mb[i, 3] * pr[i - 3, c] + Mb[i + 1, 1] * pr[i + 1, c]
                                    + Mb[i + 2, 2] * pr[i + 2, c] + Mb[i + 3, 3] * pr[i + 3, c])
                else:
                    for c in range(W):
                        sm = Mb[i, 0] * pr[i, c]
                        for d in range(1, BW + 1):
                            if i - d >= 0:
                                sm += Mb[i, d] * pr[i - d, c]
                            if i + d < nt:
                                sm += Mb[i + d, d] * pr[i + d, c]
                        yr[i, c] = sm
            for i in range(n_sup):
                j = 2 * i * m
                for c in range(W):
                    yr[j, c] += c_sup[i] * q[NV + j, c]
            _forward_lanes(L, rd, yr, 0)

            xt = x[t] + ((r + tc) / sub) * (x[t + 1] - x[t])
            d0, xi = _shape(xt, Le, n_nodes, N)
            kc = 1.0 / (1.0 / kH + _local_flex(xi, cflex))
            for j in range(4):
                for c in range(W):
                    zt[d0 + j, c] = N[j]
            for i in range(d0 + 4, nt):
                for c in range(W):
                    zt[i, c] = 0.0
            _forward_lanes(L, rd, zt, d0)
            for c in range(W):
                gy[c] = y[2, c]
                gz[c] = Avi[2, 2]
            for i in range(d0, nt):
                for c in range(W):
                    gy[c] -= zt[i, c] * yr[i, c]
                    gz[c] += zt[i, c] * zt[i, c]
            for c in range(W):
                f[c] = kc * gy[c] / (1.0 + kc * gz[c])
                for i in range(3):
                    sv[i, c] = y[i, c] - f[c] * Avi[i, 2]
            for i in range(d0):
                for c in range(W):
                    sr[i, c] = yr[i, c]
            for i in range(d0, nt):
                for c in range(W):
                    sr[i, c] = yr[i, c] + f[c] * zt[i, c]
            _backward_lanes(L, rd, sr)

            if scheme == WILSON:
                for i in range(n):
                    for c in range(W):
                        an = b0 * (sv[i, c] - u[i, c]) - b1 * v[i, c] + b2 * a[i, c]
                        u[i, c] += h * v[i, c] + h * h / 6.0 * (an + 2.0 * a[i, c])
                        v[i, c] += 0.5 * h * (an + a[i, c])
                        a[i, c] = an
            else:
                for i in range(n):
                    for c in range(W):
                        an = a0 * (sv[i, c] - u[i, c]) - pa * v[i, c] - a[i, c]
                        v[i, c] += 0.5 * h * (an + a[i, c])
                        u[i, c] = sv[i, c]
                        a[i, c] = an
        for c in range(W):
            acc[c, t] = a[1, c]


@njit(cache=True, nogil=True)
def _forward_lanes(L: np.ndarray, rd: np.ndarray, b: np.ndarray, first: int) -> None:
    n = L.shape[0]
    W = b.shape[1]
    for i in range(first, min(first + BW, n)):
        for c in range(W):
            s = b[i, c]
            for k in range(first, i):
                s -= L[i, i - k, c] * b[k, c]
            b[i, c] = s * rd[i, c]
    for i in range(first + BW, n):
        for c in range(W):
            b[i, c] = (b[i, c] - L[i, 1, c] * b[i - 1, c] - L[i, 2, c] * b[i - 2, c]
                       - L[i, 3, c] * b[i - 3, c]) * rd[i, c]


@njit(cache=True, nogil=True)
def _backward_lanes(L: np.ndarray, rd: np.ndarray, b: np.ndarray) -> None:
    n = L.shape[0]
    W = b.shape[1]
    for i in range(n - 1, max(n - 1 - BW, -1), -1):
        for c in range(W):
            s = b[i, c]
            for k in range(i + 1, n):
                s -= L[k, k - i, c] * b[k, c]
            b[i, c] = s * rd[i, c]
    for i in range(n - 1 - BW, -1, -1):
        for c in range(W):
            b[i, c] = (b[i, c] - L[i + 1, 1, c] * b[i + 1, c] - L[i + 2, 2, c] * b[i + 2, c]
                       - L[i + 3, 3, c] * b[i + 3, c]) * rd[i, c]


@njit(cache=True, nogil=True, parallel=True)
def run_batch(K: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, veh: np.ndarray,
              x: np.ndarray, Le: float, m: int, cflex: float, dt: float, sub: int, scheme: int,
              theta: float, states: np.ndarray, static_start: bool, acc: np.ndarray) -> None:
    """Run every candidate profile K[p] from states[p] (or from static equilibrium), LANES at a
    time; the last group is padded with copies of the last candidate."""
    P = K.shape[0]
    n = states.shape[2]
    T = x.shape[0] - 1
    W = lanes_for(P)
    if W == 1:
        rec = np.zeros((0, 5))
        for idx in prange(P):
            if static_start:
                for r in range(3):
                    for i in range(n):
                        states[idx, r, i] = 0.0
                _static_state(K[idx], Kb, veh, x[0], Le, m, cflex, states[idx, 0])
            run_one(K[idx], c_sup, Kb, Mb, veh, x, Le, m, cflex, dt, sub, scheme, theta, states[idx], acc[idx], rec)
        return
    groups = (P + W - 1) // W
    for grp in prange(groups):
        Kg = np.empty((W, K.shape[1]))
        st = np.empty((3, n, W))
        ag = np.empty((W, T))
        for c in range(W):
            idx = min(grp * W + c, P - 1)
            Kg[c] = K[idx]
            if static_start and grp * W + c < P:
                for r in range(3):
                    for i in range(n):
                        states[idx, r, i] = 0.0
                _static_state(K[idx], Kb, veh, x[0], Le, m, cflex, states[idx, 0])
        for c in range(W):
            idx = min(grp * W + c, P - 1)
            for r in range(3):
                for i in range(n):
                    st[r, i, c] = states[idx, r, i]
        _run_lanes(Kg, c_sup, Kb, Mb, veh, x, Le, m, cflex, dt, sub, scheme, theta, st, ag)
        for c in range(W):
            idx = grp * W + c
            if idx < P:
                for t in range(T):
                    acc[idx, t] = ag[c, t]
                for r in range(3):
                    for i in range(n):
                        states[idx, r, i] = st[r, i, c]


@njit(cache=True, nogil=True)
def static_state(k: np.ndarray, Kb: np.ndarray, veh: np.ndarray, x0: float, Le: float, m: int,
                 cflex: float) -> np.ndarray:
    u = np.zeros(NV + Kb.shape[0])
    _static_state(k, Kb, veh, x0, Le, m, cflex, u)
    return u
