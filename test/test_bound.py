"""trackmap/bound.py: the information one more pass holds on a change, the belief marginalised,
against the direct computation in the data space and against simulated innovations."""

import numpy as np

from tsma_ros.trackmap import bound


def _problem(seed=0, n=12, T=80):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((T, n))  # the new pass's Jacobian (already over its noise sigma)
    A = rng.standard_normal((n, n))
    H = A @ A.T + 0.5 * np.eye(n)  # the belief's precision
    d = np.zeros(n)
    d[4:7] = 1.0
    return rng, J, H, d


def test_the_innovation_information_is_the_data_space_one():
    _, J, H, d = _problem()
    C = np.eye(J.shape[0]) + J @ np.linalg.inv(H) @ J.T  # the innovation's covariance: noise and belief
    direct = float(d @ J.T @ np.linalg.solve(C, J @ d))
    assert np.isclose(bound.innovation_information(H, J.T @ J, d), direct, rtol=1e-10)


def test_the_z_of_a_change_is_what_simulated_innovations_give():
    rng, J, H, d = _problem(1)
    a = 0.3
    C = np.eye(J.shape[0]) + J @ np.linalg.inv(H) @ J.T
    L = np.linalg.cholesky(C)
    s = J @ d
    w = np.linalg.solve(C, s)
    z = [(w @ (a * s + L @ rng.standard_normal(s.size))) / np.sqrt(w @ s) for _ in range(4000)]
    want = a * np.sqrt(bound.innovation_information(H, J.T @ J, d))
    assert abs(np.mean(z) - want) < 0.05 and abs(np.std(z) - 1.0) < 0.05


def test_the_threshold_gives_the_false_alerts_asked_for():
    zs = bound.threshold(1e5, 1.0)
    rng = np.random.default_rng(2)
    n = 2_000_000  # 20 x 1e5 tests of unchanged track: about 20 false alerts, both signs
    hits = sum(int(np.sum(np.abs(rng.standard_normal(n // 10)) > zs)) for _ in range(10))
    assert 8 <= hits <= 35, hits


def test_one_pass_over_uneven_rail_cannot_tell_the_support_and_two_loads_can():
    """The lever the map stands on, in the linearised bound: over the low spectrum x0.5 one pass
    (or two of one load) leaves 3-sleeper means of ln k at >10 % sigma; two loads bring it under 1 %."""
    import math

    from tsma_ros.config import make_config

    lp = bound.linearised_passes(make_config(), (100.0, 140.0), (-0.08, 0.30), 10.0, 30.0, 2e-3, 0.25)
    frame, prior, F = lp.frame, lp.prior, lp.info
    c = int(round(20.0 / frame.spacing)) - frame.s_lo
    d = np.zeros(frame.size)
    d[c - 1 : c + 2] = 1.0 / 3.0

    def sd(H):
        return math.sqrt(d @ np.linalg.solve(H, d))

    assert sd(prior + F[0]) > 0.10 and sd(prior + 2 * F[0]) > 0.10
    assert sd(prior + F[0] + F[1]) < 0.01
