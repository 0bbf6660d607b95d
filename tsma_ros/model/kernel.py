"""Compiled, population-batched time integration of the coupled vehicle-track system.

Why it is fast, with the physics unchanged:
- The only time-varying part of the coupled stiffness is the contact springs, one rank-1 term
  kc g g^T per wheelset with g = e_wheelset - N(x). The rest of the effective stiffness
  K + a0 M + a1 C is constant, block-diagonal (the vehicle's small dense block, the rail banded
  with half-bandwidth 3) and is factored once per candidate. Each step is then a forward pass of
  the rail's right-hand side, one partial forward pass per contact, a Woodbury correction of rank
  1 (half-bogie) or 2 (bogie) and one backward pass: O(n) work and no allocation in the time loop.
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

The vehicle comes as arrays (tsma_ros/model/vehicle.py): diagonal mass Mv, suspension Kv and Cv,
gravity Fv, the DOF of each wheelset on the rail with its offset behind the leading one, the
static wheel loads, the sensor vector (measured acceleration = sensor . a) and kH.

State layout: ``state[0] = u``, ``state[1] = v``, ``state[2] = a`` over the DOFs
(the vehicle's nv, then the rail's w0, r0, w1, r1, ..., then on a two-layer track one per sleeper),
displacements positive downwards.

The two-layer track (``kp > 0``): each support is a railpad (kp, cp) from the rail node to a
sleeper of mass ms, which rests on the substructure (``k``, ``c_sup``: ballast and subgrade). A
sleeper couples to nothing but its own rail node, so within a step its equation is eliminated
exactly (a Schur complement of one scalar per sleeper): the rail's effective diagonal at the node
gains beta - beta^2 / D and its right-hand side beta R_s / D + cp (q_w - q_s), with beta = kp + a1 cp,
D = k + kp + a0 ms + a1 (c_sup + cp) and R_s the sleeper's own right-hand side; after the rail's
solve the sleeper follows as (R_s + beta u_w) / D. The band, the Woodbury contacts and the cost per
step stay those of the single layer. ``kp = 0`` is the paper's single massless spring.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

BW = 3  # rail half-bandwidth
WILSON, NEWMARK = 0, 1
MAX_CONTACTS = 4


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
def _level(xq: float, ix: np.ndarray, iy: np.ndarray) -> float:
    """The rail-top irregularity (positive down) at xq, linear between its points; 0 outside."""
    n = ix.shape[0]
    if n < 2 or xq <= ix[0] or xq >= ix[n - 1]:
        return 0.0
    j = np.searchsorted(ix, xq)
    w = (xq - ix[j - 1]) / (ix[j] - ix[j - 1])
    return iy[j - 1] + w * (iy[j] - iy[j - 1])


@njit(cache=True, nogil=True)
def _static_state(k: np.ndarray, Kb: np.ndarray, Mv: np.ndarray, Kv: np.ndarray, Fv: np.ndarray,
                  wheels: np.ndarray, offsets: np.ndarray, loads: np.ndarray, kH: float, x0: float,
                  Le: float, m: int, cflex: float, ix: np.ndarray, iy: np.ndarray, kp: float,
                  u: np.ndarray) -> None:
    """Static equilibrium under gravity. The wheel loads are statically determinate (given); the
    rail deflects under them, each wheelset sits on its Hertzian spring, and the sprung DOFs follow
    from the suspension's equilibrium with the wheelsets held there. On a two-layer track (kp > 0)
    the rail rests on pad and substructure in series, and each sleeper sits where the pad's force
    equals the substructure's (the sleepers' own weight left out, as the rail's is)."""
    nv = Mv.shape[0]
    nt = Kb.shape[0]
    n_nodes = nt // 2
    nc = wheels.shape[0]
    A = Kb.copy()
    for i in range(k.shape[0]):
        A[2 * i * m, 0] += k[i] if kp <= 0.0 else k[i] * kp / (k[i] + kp)
    Lc = np.zeros_like(A)
    band_cholesky(A, Lc)
    N = np.zeros((nc, 4))
    d0 = np.zeros(nc, dtype=np.int64)
    xi = np.zeros(nc)
    ut = np.zeros(nt)
    for c in range(nc):
        d0[c], xi[c] = _shape(x0 - offsets[c], Le, n_nodes, N[c])
        for j in range(4):
            ut[d0[c] + j] += loads[c] * N[c, j]
    band_solve(Lc, ut)
    for i in range(nt):
        u[nv + i] = ut[i]
    if kp > 0.0:
        for i in range(k.shape[0]):
            u[nv + nt + i] = ut[2 * i * m] * kp / (k[i] + kp)
    is_wheel = np.zeros(nv, dtype=np.bool_)
    for c in range(nc):
        wr = loads[c] * _local_flex(xi[c], cflex)
        for j in range(4):
            wr += N[c, j] * ut[d0[c] + j]
        # the wheel sits on the rail top, which an irregularity lowers (positive down)
        u[wheels[c]] = wr + loads[c] / kH + _level(x0 - offsets[c], ix, iy)
        is_wheel[wheels[c]] = True
    free = np.flatnonzero(~is_wheel)
    nf = free.shape[0]
    Kf = np.empty((nf, nf))
    rhs = np.empty(nf)
    for a in range(nf):
        rhs[a] = Fv[free[a]]
        for c in range(nc):
            rhs[a] -= Kv[free[a], wheels[c]] * u[wheels[c]]
        for b in range(nf):
            Kf[a, b] = Kv[free[a], free[b]]
    sol = np.linalg.solve(Kf, rhs)
    for a in range(nf):
        u[free[a]] = sol[a]


@njit(cache=True, nogil=True)
def _coefficients(dt: float, sub: int, scheme: int, theta: float) -> tuple:
    """(h, a0, a1, pa, pb, qa, qb, tc, b0, b1, b2) of the scheme: p = a0 u + pa v + pb a and
    q = a1 u + qa v + qb a build the right-hand side; tc places the contact in the step."""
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
    return h, a0, a1, pa, pb, qa, qb, tc, a0 / theta, pa / theta, 1.0 - 3.0 / theta


@njit(cache=True, nogil=True)
def _vehicle_inverse(Mv: np.ndarray, Kv: np.ndarray, Cv: np.ndarray, a0: float, a1: float) -> np.ndarray:
    nv = Mv.shape[0]
    Av = Kv + a1 * Cv
    for i in range(nv):
        Av[i, i] += a0 * Mv[i]
    return np.linalg.inv(Av)


@njit(cache=True, nogil=True)
def _solve_small(A: np.ndarray, b: np.ndarray, n: int) -> None:
    """Solve A[:n, :n] x = b[:n] in place in b (Gaussian elimination; n <= MAX_CONTACTS, A SPD)."""
    for i in range(n):
        for r in range(i + 1, n):
            f = A[r, i] / A[i, i]
            for c in range(i, n):
                A[r, c] -= f * A[i, c]
            b[r] -= f * b[i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for c in range(i + 1, n):
            s -= A[i, c] * b[c]
        b[i] = s / A[i, i]


@njit(cache=True, nogil=True)
def run_one(k: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, Mv: np.ndarray, Kv: np.ndarray,
            Cv: np.ndarray, Fv: np.ndarray, wheels: np.ndarray, offsets: np.ndarray, sensor: np.ndarray,
            kH: float, x: np.ndarray, Le: float, m: int, cflex: float, ix: np.ndarray, iy: np.ndarray, kp: float,
            cp: float, ms: float, dt: float, sub: int, scheme: int, theta: float, state: np.ndarray,
            acc: np.ndarray, rec: np.ndarray) -> None:
    """Step one candidate from ``state`` (updated in place) over positions x[0..T] of the leading
    wheelset, sample by sample.

    acc[t] receives the sensor's acceleration at the end of sample t+1; rec, if it has T rows,
    receives (u[0], u[1], leading wheelset, rail under it, its contact force) there.
    """
    nv = Mv.shape[0]
    nt = Kb.shape[0]
    n_nodes = nt // 2
    n_sup = k.shape[0]
    two = kp > 0.0
    n = nv + nt + (n_sup if two else 0)
    nc = wheels.shape[0]
    T = x.shape[0] - 1
    record = rec.shape[0] == T
    h, a0, a1, pa, pb, qa, qb, tc, b0, b1, b2 = _coefficients(dt, sub, scheme, theta)
    Avi = _vehicle_inverse(Mv, Kv, Cv, a0, a1)

    # rail block of the effective stiffness (the sleepers condensed onto it), factored once
    At = np.empty((nt, BW + 1))
    for i in range(nt):
        for d in range(BW + 1):
            At[i, d] = Kb[i, d] + a0 * Mb[i, d]
    beta = kp + a1 * cp
    Dinv = np.empty(n_sup)
    for i in range(n_sup):
        if two:
            Dinv[i] = 1.0 / (k[i] + kp + a0 * ms + a1 * (c_sup[i] + cp))
            At[2 * i * m, 0] += beta - beta * beta * Dinv[i]
        else:
            At[2 * i * m, 0] += k[i] + a1 * c_sup[i]
    Lt = np.zeros_like(At)
    band_cholesky(At, Lt)
    rdiag = np.empty(nt)
    for i in range(nt):
        rdiag[i] = 1.0 / Lt[i, 0]

    u = state[0]
    v = state[1]
    a = state[2]
    p = np.empty(n)
    q = np.empty(n)
    y = np.empty(n)
    rv = np.empty(nv)
    s = np.empty(n)
    W = np.zeros((nc, nt))
    N = np.zeros((nc, 4))
    d0 = np.zeros(nc, dtype=np.int64)
    kc = np.empty(nc)
    S = np.empty((MAX_CONTACTS, MAX_CONTACTS))
    f = np.empty(MAX_CONTACTS)

    for t in range(T):
        for r in range(sub):
            for i in range(n):
                p[i] = a0 * u[i] + pa * v[i] + pb * a[i]
                q[i] = a1 * u[i] + qa * v[i] + qb * a[i]
            # vehicle: R = F + M p + C q, then y = Av^-1 R
            for i in range(nv):
                sm = Fv[i] + Mv[i] * p[i]
                for j in range(nv):
                    sm += Cv[i, j] * q[j]
                rv[i] = sm
            for i in range(nv):
                sm = 0.0
                for j in range(nv):
                    sm += Avi[i, j] * rv[j]
                y[i] = sm
            # rail: banded consistent mass times p plus diagonal support damping times q
            pr = p[nv:]
            yr = y[nv:]
            for i in range(nt):
                if BW <= i < nt - BW:  # interior rows without bound checks: most of the product
                    yr[i] = (Mb[i, 0] * pr[i] + Mb[i, 1] * pr[i - 1] + Mb[i, 2] * pr[i - 2]
                             + Mb[i, 3] * pr[i - 3] + Mb[i + 1, 1] * pr[i + 1] + Mb[i + 2, 2] * pr[i + 2]
                             + Mb[i + 3, 3] * pr[i + 3])
                else:
                    sm = Mb[i, 0] * pr[i]
                    for d in range(1, BW + 1):
                        if i - d >= 0:
                            sm += Mb[i, d] * pr[i - d]
                        if i + d < nt:
                            sm += Mb[i + d, d] * pr[i + d]
                    yr[i] = sm
            for i in range(n_sup):
                j = 2 * i * m
                if two:
                    js = nt + i  # the sleeper's R_s kept in its own row of y
                    yr[js] = ms * pr[js] + (c_sup[i] + cp) * q[nv + js] - cp * q[nv + j]
                    yr[j] += cp * (q[nv + j] - q[nv + js]) + beta * Dinv[i] * yr[js]
                else:
                    yr[j] += c_sup[i] * q[nv + j]
            # The rail's part in passes of its Cholesky factor L (A = L L^T): v = L^-1 R and, per
            # contact, w = L^-1 N (from the contact's first DOF on), whose dot products give
            # N.A^-1 R and N.A^-1 N' for the contact forces f (a Woodbury correction); then one
            # backward pass of v + sum f w is the rail's displacement A^-1 (R + sum f N).
            _forward(Lt, rdiag, yr, 0)
            xt = x[t] + ((r + tc) / sub) * (x[t + 1] - x[t])
            for c in range(nc):
                d0[c], xi = _shape(xt - offsets[c], Le, n_nodes, N[c])
                kc[c] = 1.0 / (1.0 / kH + _local_flex(xi, cflex))
                for j in range(4):
                    W[c, d0[c] + j] = N[c, j]
                for i in range(d0[c] + 4, nt):
                    W[c, i] = 0.0
                _forward(Lt, rdiag, W[c], d0[c])
            for c in range(nc):
                g = y[wheels[c]]
                for i in range(d0[c], nt):
                    g -= W[c, i] * yr[i]
                # the rail top's irregularity r under the contact: its compression is
                # z_wheel - z_rail - r, so r enters the contact equation as a prescribed gap
                f[c] = g - _level(xt - offsets[c], ix, iy)
                for e in range(c, nc):
                    sm = Avi[wheels[c], wheels[e]]
                    for i in range(max(d0[c], d0[e]), nt):
                        sm += W[c, i] * W[e, i]
                    S[c, e] = sm
                    S[e, c] = sm
                S[c, c] += 1.0 / kc[c]
            _solve_small(S, f, nc)
            for i in range(nv):
                sm = y[i]
                for c in range(nc):
                    sm -= f[c] * Avi[i, wheels[c]]
                s[i] = sm
            sr = s[nv:]
            for i in range(nt):
                sr[i] = yr[i]
            for c in range(nc):
                for i in range(d0[c], nt):
                    sr[i] += f[c] * W[c, i]
            _backward(Lt, rdiag, sr)
            if two:
                for i in range(n_sup):
                    sr[nt + i] = (yr[nt + i] + beta * sr[2 * i * m]) * Dinv[i]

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
        sm = 0.0
        for i in range(nv):
            sm += sensor[i] * a[i]
        acc[t] = sm
        if record:
            dd, xi = _shape(x[t + 1] - offsets[0], Le, n_nodes, N[0])
            wn = 0.0
            for j in range(4):
                wn += N[0, j] * u[nv + dd + j]
            kk = 1.0 / (1.0 / kH + _local_flex(xi, cflex))
            fc = kk * (u[wheels[0]] - wn - _level(x[t + 1] - offsets[0], ix, iy))
            rec[t, 0] = u[0]
            rec[t, 1] = u[1]
            rec[t, 2] = u[wheels[0]]
            rec[t, 3] = wn + fc * _local_flex(xi, cflex)
            rec[t, 4] = fc


# Candidates stepped together in one loop: every triangular pass is a chain of dependent
# multiply-adds, so one candidate alone waits on latency; W independent chains side by side fill
# the vector units (numba vectorises the innermost loop over the lanes).
# A group of W lanes runs W candidates in step, each inner loop over the lanes. LLVM vectorises
# those loops 16 at a time (4 doubles a vector, interleaved 4): fewer than 16 lanes fall to its
# scalar remainder. Measured per candidate on one thread (the default two-layer model, 40 and 100
# sleepers, both vehicles), against 16 lanes: one alone (run_one) 2.3-2.5, 4 lanes 1.9-3.0, 8 lanes
# 1.7-2.0, 32 lanes 0.6-0.9. So a group is 16 or 32 lanes wide, or a candidate runs alone.
NARROW, WIDE = 16, 32  # lanes of a group
WIDE_COST = 0.8  # per lane of a wide group, against a narrow one's
ALONE_COST = 2.4  # a candidate alone, against a lane of a narrow group


@njit(cache=True, nogil=True)
def lanes_for(P: int, threads: int) -> int:
    """Lanes per group for a batch of P on ``threads`` cores; 1 runs each candidate alone
    (run_one): the width whose rounds (groups per core) cost least by the measured costs above."""
    t = max(threads, 1)
    best_w = 1
    best = ((P + t - 1) // t) * ALONE_COST
    for w in (NARROW, WIDE):
        rounds = ((P + w - 1) // w + t - 1) // t
        cost = rounds * w * (WIDE_COST if w == WIDE else 1.0)
        if cost < best:
            best, best_w = cost, w
    return best_w


@njit(cache=True, nogil=True)
def _run_lanes(K: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, Mv: np.ndarray, Kv: np.ndarray,
               Cv: np.ndarray, Fv: np.ndarray, wheels: np.ndarray, offsets: np.ndarray, sensor: np.ndarray,
               kH: float, x: np.ndarray, Le: float, m: int, cflex: float, ix: np.ndarray, iy: np.ndarray,
               irow: np.ndarray, kp: float, cp: float, ms: float, dt: float, sub: int, scheme: int, theta: float,
               st: np.ndarray, acc: np.ndarray) -> None:
    """run_one for W candidates at once: K (W, N), st (3, n, W), acc (W, T); the same operations in
    the same order as run_one, lane by lane. Lane c rides on the rail level iy[irow[c]] (R, points)."""
    W = K.shape[0]
    nv = Mv.shape[0]
    nt = Kb.shape[0]
    n_nodes = nt // 2
    n_sup = K.shape[1]
    two = kp > 0.0
    n = nv + nt + (n_sup if two else 0)
    nc = wheels.shape[0]
    T = x.shape[0] - 1
    h, a0, a1, pa, pb, qa, qb, tc, b0, b1, b2 = _coefficients(dt, sub, scheme, theta)
    Avi = _vehicle_inverse(Mv, Kv, Cv, a0, a1)

    beta = kp + a1 * cp
    Dinv = np.empty((n_sup, W))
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
            if two:
                Dinv[i, c] = 1.0 / (K[c, i] + kp + a0 * ms + a1 * (c_sup[i] + cp))
                At[2 * i * m, 0] += beta - beta * beta * Dinv[i, c]
            else:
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
    rv = np.empty((nv, W))
    Wc = np.zeros((nc, nt, W))
    N = np.zeros((nc, 4))
    d0 = np.zeros(nc, dtype=np.int64)
    kc = np.empty(nc)
    S = np.empty((W, MAX_CONTACTS, MAX_CONTACTS))
    f = np.empty((W, MAX_CONTACTS))
    yr = y[nv:]
    sr = sv[nv:]
    pr = p[nv:]

    for t in range(T):
        for r in range(sub):
            for i in range(n):
                for c in range(W):
                    p[i, c] = a0 * u[i, c] + pa * v[i, c] + pb * a[i, c]
                    q[i, c] = a1 * u[i, c] + qa * v[i, c] + qb * a[i, c]
            for i in range(nv):
                for c in range(W):
                    rv[i, c] = Fv[i] + Mv[i] * p[i, c]
                for j in range(nv):
                    cij = Cv[i, j]
                    if cij != 0.0:
                        for c in range(W):
                            rv[i, c] += cij * q[j, c]
            for i in range(nv):
                for c in range(W):
                    y[i, c] = 0.0
                for j in range(nv):
                    aij = Avi[i, j]
                    for c in range(W):
                        y[i, c] += aij * rv[j, c]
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
                if two:
                    js = nt + i
                    cs = c_sup[i] + cp
                    for c in range(W):
                        yr[js, c] = ms * pr[js, c] + cs * q[nv + js, c] - cp * q[nv + j, c]
                        yr[j, c] += cp * (q[nv + j, c] - q[nv + js, c]) + beta * Dinv[i, c] * yr[js, c]
                else:
                    for c in range(W):
                        yr[j, c] += c_sup[i] * q[nv + j, c]
            _forward_lanes(L, rd, yr, 0)

            xt = x[t] + ((r + tc) / sub) * (x[t + 1] - x[t])
            for e in range(nc):
                d0[e], xi = _shape(xt - offsets[e], Le, n_nodes, N[e])
                kc[e] = 1.0 / (1.0 / kH + _local_flex(xi, cflex))
                we = Wc[e]
                for j in range(4):
                    for c in range(W):
                        we[d0[e] + j, c] = N[e, j]
                for i in range(d0[e] + 4, nt):
                    for c in range(W):
                        we[i, c] = 0.0
                _forward_lanes(L, rd, we, d0[e])
            for e in range(nc):
                for c in range(W):
                    f[c, e] = y[wheels[e], c] - _level(xt - offsets[e], ix, iy[irow[c]])
                for i in range(d0[e], nt):
                    for c in range(W):
                        f[c, e] -= Wc[e, i, c] * yr[i, c]
                for g in range(e, nc):
                    base = Avi[wheels[e], wheels[g]]
                    for c in range(W):
                        S[c, e, g] = base
                    for i in range(max(d0[e], d0[g]), nt):
                        for c in range(W):
                            S[c, e, g] += Wc[e, i, c] * Wc[g, i, c]
                    for c in range(W):
                        S[c, g, e] = S[c, e, g]
                for c in range(W):
                    S[c, e, e] += 1.0 / kc[e]
            for c in range(W):
                _solve_small(S[c], f[c], nc)
            for i in range(nv):
                for c in range(W):
                    sm = y[i, c]
                    for e in range(nc):
                        sm -= f[c, e] * Avi[i, wheels[e]]
                    sv[i, c] = sm
            for i in range(nt):
                for c in range(W):
                    sr[i, c] = yr[i, c]
            for e in range(nc):
                for i in range(d0[e], nt):
                    for c in range(W):
                        sr[i, c] += f[c, e] * Wc[e, i, c]
            _backward_lanes(L, rd, sr)
            if two:
                for i in range(n_sup):
                    for c in range(W):
                        sr[nt + i, c] = (yr[nt + i, c] + beta * sr[2 * i * m, c]) * Dinv[i, c]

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
            sm = 0.0
            for i in range(nv):
                sm += sensor[i] * a[i, c]
            acc[c, t] = sm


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
def run_batch(K: np.ndarray, c_sup: np.ndarray, Kb: np.ndarray, Mb: np.ndarray, Mv: np.ndarray, Kv: np.ndarray,
              Cv: np.ndarray, Fv: np.ndarray, wheels: np.ndarray, offsets: np.ndarray, loads: np.ndarray,
              sensor: np.ndarray, kH: float, x: np.ndarray, Le: float, m: int, cflex: float, ix: np.ndarray,
              iy: np.ndarray, kp: float, cp: float, ms: float, dt: float, sub: int, scheme: int, theta: float,
              states: np.ndarray, static_start: bool, acc: np.ndarray, threads: int) -> None:
    """Run every candidate profile K[p] from states[p] (or from static equilibrium), in groups of
    lanes_for(P, threads) (numba's threads: the groups' rounds); the last group is padded with
    copies of the last candidate. iy (R, points) is the
    rail level: one row for every candidate (R = 1), or candidate p's own in row p (R = P: the
    response to each of many levels on one profile is one batch)."""
    P = K.shape[0]
    R = iy.shape[0]
    n = states.shape[2]
    T = x.shape[0] - 1
    W = lanes_for(P, threads)
    if W == 1:
        rec = np.zeros((0, 5))
        for idx in prange(P):
            row = np.int64(idx) if R > 1 else np.int64(0)  # (prange's index and a literal unify to float)
            if static_start:
                for r in range(3):
                    for i in range(n):
                        states[idx, r, i] = 0.0
                _static_state(K[idx], Kb, Mv, Kv, Fv, wheels, offsets, loads, kH, x[0], Le, m, cflex, ix,
                              iy[row], kp, states[idx, 0])
            run_one(K[idx], c_sup, Kb, Mb, Mv, Kv, Cv, Fv, wheels, offsets, sensor, kH, x, Le, m, cflex, ix,
                    iy[row], kp, cp, ms, dt, sub, scheme, theta, states[idx], acc[idx], rec)
        return
    groups = (P + W - 1) // W
    for grp in prange(groups):
        Kg = np.empty((W, K.shape[1]))
        st = np.empty((3, n, W))
        ag = np.empty((W, T))
        irow = np.zeros(W, dtype=np.int64)
        for c in range(W):
            idx = min(grp * W + c, P - 1)
            Kg[c] = K[idx]
            irow[c] = np.int64(idx) if R > 1 else np.int64(0)
            if static_start and grp * W + c < P:
                for r in range(3):
                    for i in range(n):
                        states[idx, r, i] = 0.0
                _static_state(K[idx], Kb, Mv, Kv, Fv, wheels, offsets, loads, kH, x[0], Le, m, cflex, ix,
                              iy[irow[c]], kp, states[idx, 0])
        for c in range(W):
            idx = min(grp * W + c, P - 1)
            for r in range(3):
                for i in range(n):
                    st[r, i, c] = states[idx, r, i]
        _run_lanes(Kg, c_sup, Kb, Mb, Mv, Kv, Cv, Fv, wheels, offsets, sensor, kH, x, Le, m, cflex, ix, iy, irow,
                   kp, cp, ms, dt, sub, scheme, theta, st, ag)
        for c in range(W):
            idx = grp * W + c
            if idx < P:
                for t in range(T):
                    acc[idx, t] = ag[c, t]
                for r in range(3):
                    for i in range(n):
                        states[idx, r, i] = st[r, i, c]


@njit(cache=True, nogil=True)
def static_state(k: np.ndarray, Kb: np.ndarray, Mv: np.ndarray, Kv: np.ndarray, Fv: np.ndarray,
                 wheels: np.ndarray, offsets: np.ndarray, loads: np.ndarray, kH: float, x0: float, Le: float,
                 m: int, cflex: float, ix: np.ndarray, iy: np.ndarray, kp: float) -> np.ndarray:
    u = np.zeros(Mv.shape[0] + Kb.shape[0] + (k.shape[0] if kp > 0.0 else 0))
    _static_state(k, Kb, Mv, Kv, Fv, wheels, offsets, loads, kH, x0, Le, m, cflex, ix, iy, kp, u)
    return u
