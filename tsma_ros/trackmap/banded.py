"""The joint solve's normal equations as a banded system with a border.

Along the track every unknown but a few reaches only its neighbours: a sleeper's support and the
level at a node move the wheels within about 20 m, a segment's start state its own segment, and
the level's prior is banded (inference/level_prior.py). In the order of their chainage these form
a banded matrix A. Each pass's load, odometry offset and scale act on the whole pass: they are the
border (B, D), a few columns per pass. So

    H = [[A, B], [B^T, D]],

factored as A = L L^T (LAPACK's banded Cholesky: n w^2 work and n w memory for n unknowns of
bandwidth w, where the dense system took n^3 and n^2), the border by its Schur complement
S = D - B^T A^-1 B (nb x nb, nb = 3 a pass). The posterior's variances are selected entries of
H^-1: those of A^-1 within its band by Takahashi's recurrence on L (n w^2, never the dense
inverse), and the border's share, W W^T with W = A^-1 B chol(S)^-T, row by row.

Chosen by measurement (docs/scaling.md): the band comes straight from the chainage order and
LAPACK's banded routines need nothing beyond scipy. A general sparse Cholesky (CHOLMOD) orders
fill by itself, but needs SuiteSparse on the train's and the map's machines, and has no selected
inverse in its Python binding.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.linalg import cho_factor, cho_solve, cho_solve_banded, cholesky_banded, solve_triangular


class NotPositiveDefinite(ValueError):
    """The system is not positive definite (a damping too small for a far iterate)."""


def band_add(ab: np.ndarray, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray) -> None:
    """ab[i - j, j] += v for each entry (i, j, v) of a symmetric matrix given in full (both
    triangles): the lower triangle's entries are kept, the upper's are their mirror."""
    low = rows >= cols
    np.add.at(ab, (rows[low] - cols[low], cols[low]), vals[low])


def bandwidth(rows: np.ndarray, cols: np.ndarray) -> int:
    return int(np.max(np.abs(rows - cols))) if rows.size else 0


def row_bandwidth(Dm, n_band: int) -> int:
    """The bandwidth of Dm^T Dm over Dm's first n_band columns (Dm CSR): the widest span of
    those columns within one row."""
    D = Dm[:, :n_band].tocsr()
    D.sort_indices()
    nnz = np.diff(D.indptr)
    rows = np.flatnonzero(nnz)
    if rows.size == 0:
        return 0
    first = D.indices[D.indptr[rows]]
    last = D.indices[D.indptr[rows + 1] - 1]
    return int(np.max(last - first))


GRAM_ROWS = 256  # rows of the design per dense block of the Gram product


def gram_add(ab: np.ndarray, Bu: np.ndarray, Dbb: np.ndarray, Dm, n_band: int) -> None:
    """Add Dm^T Dm to the system: its band over the first n_band columns to ab (lower band storage,
    ab.shape[0] - 1 at least Dm's row_bandwidth), the band's rows against the border (the columns
    after) to Bu (n_band, nb) and the border's own block to Dbb. In dense blocks of GRAM_ROWS rows:
    a block's columns are a short run of the band (its rows are a few metres of track), so each
    block is one BLAS product, where a sparse product went entry by entry."""
    w = ab.shape[0] - 1
    Dm = Dm.tocsr()
    n_rows = Dm.shape[0]
    for r0 in range(0, n_rows, GRAM_ROWS):
        blk = Dm[r0 : r0 + GRAM_ROWS]
        if blk.nnz == 0:
            continue
        band_cols = blk.indices[blk.indices < n_band]
        Bb = blk[:, n_band:].toarray()
        Dbb += Bb.T @ Bb
        if band_cols.size == 0:
            continue
        lo, hi = int(band_cols.min()), int(band_cols.max()) + 1
        Db = blk[:, lo:hi].toarray()
        M = Db.T @ Db
        Bu[lo:hi] += Db.T @ Bb
        m = hi - lo
        d = np.arange(min(w, m - 1) + 1)[:, None]
        j = np.arange(m)[None, :]
        inside = j + d < m
        ab[: d.size, lo:hi] += np.where(inside, M[np.minimum(j + d, m - 1), j], 0.0)


@numba.njit(cache=True)
def _takahashi_t(lt: np.ndarray) -> np.ndarray:
    """A^-1 within the band of A = L L^T, from L stored by columns (lt[j, d] = L[j + d, j]): S L =
    L^-T, whose strict lower triangle is zero, solved column by column from the last. Both S and
    L are read along their columns (contiguous in d)."""
    n, w1 = lt.shape
    w = w1 - 1
    st = np.zeros_like(lt)
    s = np.zeros(w1)
    for j in range(n - 1, -1, -1):
        ljj = lt[j, 0]
        top = min(n - 1, j + w)
        m = top - j  # rows below the diagonal in the band
        for i in range(m + 1):
            s[i] = 0.0
        # s[i - j] = sum_k S[i, k] L[k, j], k = j+1..top: the k <= i part along S's column k ...
        for k in range(j + 1, top + 1):
            lk = lt[j, k - j]
            for i in range(k, top + 1):
                s[i - j] += st[k, i - k] * lk
        # ... and the k > i part along S's column i
        for i in range(j + 1, top + 1):
            acc = 0.0
            for d in range(1, top - i + 1):
                acc += st[i, d] * lt[j, i + d - j]
            s[i - j] += acc
        diag = 1.0 / (ljj * ljj)
        for i in range(1, m + 1):
            st[j, i] = -s[i] / ljj
            diag -= lt[j, i] * st[j, i] / ljj
        st[j, 0] = diag
    return st


def _takahashi(lb: np.ndarray) -> np.ndarray:
    """A^-1 within A's band, lower banded storage in and out (lb[i - j, j] = L[i, j])."""
    return np.ascontiguousarray(_takahashi_t(np.ascontiguousarray(lb.T)).T)


CHUNK = 64  # border columns carried through A^-1 at a time: memory n * CHUNK, not n * nb


class Bordered:
    """H = [[A, B], [B^T, D]] factored: A (n, n) as its lower band ab (w + 1, n), B (n, nb) (dense or
    scipy.sparse: a pass's segment's modes touch only that segment), D (nb, nb).

    A^-1 B is never held whole: the border's Schur complement and the border's share of the
    variances are taken CHUNK columns at a time."""

    def __init__(self, ab: np.ndarray, B, D: np.ndarray) -> None:
        from scipy import sparse

        try:
            self.L = cholesky_banded(ab, lower=True)
        except np.linalg.LinAlgError as exc:
            raise NotPositiveDefinite(str(exc)) from None
        self.B = sparse.csc_matrix(B)
        self.nb = self.B.shape[1]
        S = np.array(D, dtype=float, copy=True)
        for c0 in range(0, self.nb, CHUNK):
            Zc = self._ainv(self.B[:, c0 : c0 + CHUNK].toarray())
            S[:, c0 : c0 + CHUNK] -= (self.B.T @ Zc)
        S = 0.5 * (S + S.T)
        try:
            self.S = cho_factor(S, lower=True) if S.size else None
        except np.linalg.LinAlgError as exc:
            raise NotPositiveDefinite(str(exc)) from None
        self._sel = None

    def _ainv(self, x: np.ndarray) -> np.ndarray:
        return cho_solve_banded((self.L, True), x)

    @property
    def n(self) -> int:
        return self.L.shape[1]

    def solve(self, ga: np.ndarray, gb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x = H^-1 [ga; gb]."""
        ya = self._ainv(ga)
        if self.S is None:
            return ya, np.zeros(0)
        xb = cho_solve(self.S, gb - self.B.T @ ya)
        return self._ainv(ga - self.B @ xb), xb

    def _w_chunks(self):
        """W = A^-1 B chol(S)^-T (n, nb), CHUNK columns at a time: the border's share of A's block
        of H^-1 is W W^T."""
        Ls = np.tril(self.S[0])
        Li_T = solve_triangular(Ls, np.eye(self.nb), lower=True).T  # chol(S)^-T
        for c0 in range(0, self.nb, CHUNK):
            yield self._ainv(np.asarray(self.B @ Li_T[:, c0 : c0 + CHUNK]))

    def selected(self) -> np.ndarray:
        """H^-1's A block within A's band, lower banded storage (Takahashi, and the border's share)."""
        if self._sel is None:
            sb = _takahashi(np.ascontiguousarray(self.L))
            if self.S is not None:
                for W in self._w_chunks():
                    for k in range(sb.shape[0]):
                        sb[k, : self.n - k] += np.einsum("ij,ij->i", W[k:], W[: self.n - k])
            self._sel = sb
        return self._sel

    def diag(self) -> tuple[np.ndarray, np.ndarray]:
        """The diagonal of H^-1: (A's unknowns, the border's)."""
        da = self.selected()[0].copy()
        if self.S is None:
            return da, np.zeros(0)
        return da, np.diag(self.border_inverse()).copy()

    def border_inverse(self) -> np.ndarray:
        """H^-1's border block, S^-1."""
        if self.S is None:
            return np.zeros((0, 0))
        return cho_solve(self.S, np.eye(self.nb))
