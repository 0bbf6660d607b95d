"""Issue 33 item 2: the map's belief, the posterior of a track's solve kept as its next prior.

The numerical pieces against dense linear algebra; a belief updated by a pass against the truth
is test_joint.py's (the passes are simulated there)."""

import numpy as np
import pytest

from tsma_ros.inference.level_prior import dense
from tsma_ros.trackmap import belief, joint


def _spd(n: int, seed: int) -> np.ndarray:
    """A covariance with the structure of a track's: smooth along the index, with a dense extra
    unknown (the railpad) correlated to all."""
    rng = np.random.default_rng(seed)
    x = np.arange(n)
    C = np.exp(-np.abs(x[:, None] - x[None, :]) / 4.0) * (1.0 + 0.1 * rng.random(n))[:, None]
    C = 0.5 * (C + C.T) + 0.05 * np.eye(n)
    u = rng.normal(0, 0.2, n + 1)
    full = np.zeros((n + 1, n + 1))
    full[:n, :n] = C
    full[n, n] = 1.0
    full += np.outer(u, u)
    return full


def _band(M: np.ndarray, w: int) -> np.ndarray:
    n = M.shape[0]
    out = np.zeros((w + 1, n))
    for d in range(w + 1):
        out[d, : n - d] = np.diagonal(M, -d)
    return out


def _precision(lam: np.ndarray, lam_p: np.ndarray, lam_pp: float) -> np.ndarray:
    n = lam.shape[1]
    P = np.zeros((n + 1, n + 1))
    P[:n, :n] = dense(lam)
    P[:n, n] = P[n, :n] = lam_p
    P[n, n] = lam_pp
    return P


def test_the_completion_of_the_whole_covariance_is_its_inverse():
    S = _spd(30, 0)
    n = 30
    lam, lam_p, lam_pp = belief._completion(_band(S[:n, :n], n - 1), S[:n, n].copy(), float(S[n, n]), True)
    np.testing.assert_allclose(_precision(lam, lam_p, lam_pp), np.linalg.inv(S), rtol=1e-8, atol=1e-8)


def test_a_banded_completion_keeps_the_covariances_within_its_band():
    """The maximum-entropy completion: its inverse has the given covariances wherever the band
    (and the railpad's column) holds them, and it is positive definite."""
    S = _spd(60, 1)
    n, w = 60, 6
    lam, lam_p, lam_pp = belief._completion(_band(S[:n, :n], w), S[:n, n].copy(), float(S[n, n]), True)
    P = _precision(lam, lam_p, lam_pp)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    C = np.linalg.inv(P)
    i, j = np.indices((n, n))
    inside = np.abs(i - j) <= w
    np.testing.assert_allclose(C[:n, :n][inside], S[:n, :n][inside], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(C[:n, n], S[:n, n], rtol=1e-8, atol=1e-10)
    # and beyond the band it is not the covariance: an approximation, not a copy
    assert np.max(np.abs(C[:n, :n][~inside] - S[:n, :n][~inside])) > 1e-4


def _belief(n_s: int = 12, seed: int = 2) -> belief.Belief:
    frame = joint.Frame(0.0, 0.6, 0, n_s, 0, n_s * joint.LEVEL_PER_BAY)
    n = frame.size
    sk, sr = joint.shared_keys(frame)
    order = joint.band_order(sk, sr, np.arange(n))
    S = _spd(n, seed)[:n, :n] * 1e-3
    w = 25
    cov = _band(S[np.ix_(order, order)], w)
    lam, _, _ = belief._completion(cov, np.zeros(n), 1.0, False)
    var = np.diag(S).copy()
    cov_k = np.zeros((n_s, belief.COV_REACH))
    for d in range(belief.COV_REACH):
        cov_k[: n_s - d, d] = [S[i, i + d] for i in range(n_s - d)]
    return belief.Belief(frame, np.full(n_s, np.log(60e6)), np.zeros(frame.n_m), 0.0, 0.1, lam, np.zeros(n), 16.0,
                         var, cov_k, 0.0, "2026-01-01T00:00:00+00:00", [1, 2], 60e6)


def test_the_prediction_adds_the_drift_to_every_variance():
    b = _belief()
    p = b.predicted(40.0, 0.01, 1e-4)
    n = b.frame.size

    def variances(x):
        V = np.linalg.inv(dense(x.band))
        out = np.empty(n)
        out[x.order] = np.diag(V)
        return out

    drift = np.concatenate([np.full(b.frame.n_s, 0.01**2 * 40), np.full(b.frame.n_m, 1e-8 * 40)])
    np.testing.assert_allclose(variances(p), variances(b) + drift, rtol=1e-6)
    np.testing.assert_allclose(p.var, b.var + drift)
    np.testing.assert_allclose(p.cov_k[:, 0], b.cov_k[:, 0] + 0.01**2 * 40)


def test_a_belief_round_trips_and_another_schema_is_refused():
    b = _belief()
    back = belief.Belief.from_bytes(b.to_bytes())
    np.testing.assert_array_equal(back.band, b.band)
    assert back.frame == b.frame and back.pass_ids == [1, 2] and back.time_utc == b.time_utc
    with pytest.raises(belief.BeliefError, match="cannot be read"):
        belief.Belief.from_bytes(b"not a belief")
    old = belief.SCHEMA
    try:
        belief.SCHEMA = old + 1
        blob = b.to_bytes()
    finally:
        belief.SCHEMA = old
    with pytest.raises(belief.BeliefError, match="schema"):
        belief.Belief.from_bytes(blob)


def test_the_innovation_finds_a_change_beyond_its_own_sigma_and_nowhere_else():
    """A 35 % loss over three sleepers in the update (its variance what the update took off the
    prediction): found there, with its zone; the same update's noise elsewhere is not a change."""
    b = _belief(n_s=30)
    rng = np.random.default_rng(3)
    sd = np.sqrt(b.cov_k[:, 0])
    post_cov = b.cov_k * 0.5
    lnk = b.lnk + rng.normal(0, 1, b.lnk.size) * np.sqrt(0.5) * sd  # an update of the predicted's own size
    covered = np.ones(b.frame.n_s, bool)
    found, zmax = belief.innovation(b, lnk, post_cov, covered)
    assert not found and zmax.max() < belief.ALERT_Z
    lost = lnk.copy()
    lost[14:17] += np.log(0.65)
    found, _ = belief.innovation(b, lost, post_cov, covered)
    assert found and all(14 - 5 < i <= 16 for i, _, _ in found)
    alerts = belief.change_alerts(b, lost, found, "t0", "t1")
    assert len(alerts) == 1 and alerts[0]["kind"] == "stiffness_loss"
    c = b.frame.sleeper_chainage()
    assert abs(alerts[0]["chainage_m"] - c[15]) < 0.5 * b.frame.spacing
    assert abs(alerts[0]["change_fraction"] + 0.35) < 0.05 and alerts[0]["z"] < -belief.ALERT_Z
    # where the pass did not reach, nothing is found
    found, _ = belief.innovation(b, lost, post_cov, np.zeros(b.frame.n_s, bool))
    assert not found


def test_the_sigma_carries_the_frames_own_uncertainty():
    """Issue 33 item 1: which sleeper is which is known to the frame's sd; where the stiffness
    changes along the track, that is stiffness the sigma must carry (a hanging sleeper read 0.3 m
    off is 40 % off at its neighbours); where it does not, nothing is added."""
    from tsma_ros.trackmap.solve import frame_stddev

    c = 0.6 * np.arange(40)
    k = np.full(40, 60e6)
    k[20] = 20e6  # a hanging sleeper
    sd = np.full(40, 1e6)
    out = frame_stddev(c, k, sd, 0.3, 0.0, 12.0)
    np.testing.assert_allclose(out[:15], sd[:15])
    slope = 40e6 / 1.2  # the central difference beside it, per metre
    np.testing.assert_allclose(out[19], np.hypot(1e6, slope * 0.3))
    # the scale's share grows with the distance from the frame's pivot
    far = frame_stddev(c, k, sd, 0.0, 0.01, 0.0)
    near = frame_stddev(c, k, sd, 0.0, 0.01, 12.0)
    assert far[19] > near[19] > sd[19]
