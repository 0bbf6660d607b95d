"""The map's sparse linear algebra against dense references: the bordered banded system
(trackmap/banded.py) and the level's banded prior (inference/level_prior.py)."""

import math

import numpy as np
import pytest

from tsma_ros.inference import level_prior
from tsma_ros.model import irregularity as spectra
from tsma_ros.trackmap import banded


def _system(n=240, w=9, nb=4, seed=0):
    rng = np.random.default_rng(seed)
    M = np.zeros((n, n))
    for k in range(w + 1):
        M[np.arange(k, n), np.arange(n - k)] = rng.standard_normal(n - k)
    A = M @ M.T + np.eye(n)
    B = rng.standard_normal((n, nb))
    D = B.T @ np.linalg.solve(A, B) + np.diag(rng.uniform(1.0, 2.0, nb))
    return A, B, (D + D.T) / 2


def test_the_bordered_band_solves_and_inverts_as_the_dense_system_does():
    A, B, D = _system()
    rows, cols = np.nonzero(A)
    ab = np.zeros((banded.bandwidth(rows, cols) + 1, A.shape[0]))
    banded.band_add(ab, rows, cols, A[rows, cols])
    fac = banded.Bordered(ab, B, D)
    H = np.block([[A, B], [B.T, D]])
    g = np.random.default_rng(1).standard_normal(H.shape[0])
    xa, xb = fac.solve(g[: A.shape[0]], g[A.shape[0] :])
    np.testing.assert_allclose(np.concatenate([xa, xb]), np.linalg.solve(H, g), rtol=1e-9, atol=1e-12)
    C = np.linalg.inv(H)
    n = A.shape[0]
    da, db = fac.diag()
    np.testing.assert_allclose(da, np.diag(C)[:n], rtol=1e-9)
    np.testing.assert_allclose(db, np.diag(C)[n:], rtol=1e-9)
    sb = fac.selected()  # Takahashi: every entry within the band, never the dense inverse
    for k in range(sb.shape[0]):
        np.testing.assert_allclose(sb[k, : n - k], np.diag(C[:n, :n], -k), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(fac.border_inverse(), C[n:, n:], rtol=1e-9, atol=1e-12)


def test_a_system_that_is_not_positive_definite_says_so():
    A, B, D = _system(n=30, w=2, nb=2)
    A[5, 5] = -1e3
    rows, cols = np.nonzero(A)
    ab = np.zeros((banded.bandwidth(rows, cols) + 1, 30))
    banded.band_add(ab, rows, cols, A[rows, cols])
    with pytest.raises(banded.NotPositiveDefinite):
        banded.Bordered(ab, B, D)


def test_the_closed_form_autocovariance_is_the_spectrums_cosine_transform():
    w = np.geomspace(1e-5, 2e3, 400_000)
    for d in (0.0, 0.5, 3.0, 20.0):
        numeric = float(np.trapezoid(spectra.psd(w) * np.cos(w * d), w))
        assert level_prior.autocovariance(np.array([d]))[0] == pytest.approx(numeric, rel=2e-3)


@pytest.mark.parametrize("step", [0.0545, 0.109])
def test_the_banded_precision_is_the_spectrums(step):
    """Its inverse is the German spectrum's covariance at the nodes (the closed form), within the
    window and at its ends; its band is narrow."""
    n = 360
    Q = level_prior.precision_band(n, step)
    assert Q.shape[0] <= 30
    C = np.linalg.inv(level_prior.dense(Q))
    lags = np.subtract.outer(np.arange(n), np.arange(n)) * step
    R = level_prior.autocovariance(lags)
    assert np.abs(C - R).max() <= 2e-3 * R[0, 0]
    # the short waves, which the data see: a second difference's variance, to 1e-4 inside (the
    # chain's ends are approximate: the MA part's inverse is its infinite stencil there, and the
    # first two nodes' link to the rest is left out: 7 % at the very first and last node)
    D2 = np.diff(np.eye(n), 2, axis=0)
    v, vt = np.diag(D2 @ C @ D2.T), np.diag(D2 @ R @ D2.T)
    np.testing.assert_allclose(v[30:-30], vt[30:-30], rtol=1e-4)
    np.testing.assert_allclose(v, vt, rtol=0.1)
    # the amplitude scales it, and the quadratic form is r^T Q r
    r = np.random.default_rng(2).standard_normal(n) * 1e-3
    assert level_prior.quadratic(level_prior.precision_band(n, step, q=4.0), r) == pytest.approx(
        float(r @ level_prior.dense(Q) @ r) / 4.0, rel=1e-9)
    assert math.isfinite(float(np.linalg.slogdet(level_prior.dense(Q))[1]))


def test_the_blocked_gram_product_is_the_sparse_one():
    """A design matrix local along the track (each row's columns a short run, drifting with the
    row, as a pass's samples are) and a dense border: gram_add's band, border and corner against
    D^T D taken whole."""
    from scipy import sparse

    rng = np.random.default_rng(3)
    n_rows, n_band, nb = 1100, 400, 3
    rows, cols = [], []
    for i in range(n_rows):
        c0 = int(i * (n_band - 25) / n_rows)
        run = np.unique(c0 + rng.integers(0, 25, 12))
        rows += [i] * run.size
        cols += run.tolist()
    Db = sparse.csr_matrix((rng.standard_normal(len(rows)), (rows, cols)), shape=(n_rows, n_band))
    Dm = sparse.hstack([Db, sparse.csr_matrix(rng.standard_normal((n_rows, nb)))], format="csr")
    w = banded.row_bandwidth(Dm, n_band)
    H = (Dm.T @ Dm).toarray()
    r, c = np.nonzero(H[:n_band, :n_band])
    assert w == banded.bandwidth(r, c)  # the structural bandwidth, from the rows alone
    ab, Bu, Dbb = np.zeros((w + 1, n_band)), np.zeros((n_band, nb)), np.zeros((nb, nb))
    banded.gram_add(ab, Bu, Dbb, Dm, n_band)
    np.testing.assert_allclose(level_prior.dense(ab), H[:n_band, :n_band], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Bu, H[:n_band, n_band:], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Dbb, H[n_band:, n_band:], rtol=1e-12, atol=1e-12)
