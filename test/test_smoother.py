"""The fixed-lag smoother: its information algebra, the fit with a prior, the deadline, and what a
lag does to publication (every sleeper once, at most lag + 1 phases late)."""

import csv
import time

import numpy as np
from helpers import dip_profile, make_bag

from tsma_ros.config import CrossEntropy, make_config
from tsma_ros.inference import cross_entropy, sleepers
from tsma_ros.inference.belief import TrackBelief, data_factor
from tsma_ros.replay import replay


def _spd(n, seed):
    A = np.random.default_rng(seed).standard_normal((n + 3, n))
    return A.T @ A + 0.1 * np.eye(n)


def test_marginalising_leaves_the_gaussian_marginal_of_the_rest():
    """Schur complement against the dense covariance: the remaining sleepers' covariance and mean
    are the joint Gaussian's marginal, and the theta sensitivities follow the mean."""
    n, k, m = 12, 5, 3
    Lam = _spd(n, 0)
    rng = np.random.default_rng(1)
    eta, B = rng.standard_normal(n), rng.standard_normal((n, m))
    b = TrackBelief(100, Lam.copy(), eta.copy(), B.copy(), np.zeros(n))
    b.marginalise(100 + k)
    cov = np.linalg.inv(Lam)
    assert b.lo == 100 + k and b.mean.size == n - k
    np.testing.assert_allclose(np.linalg.inv(b.Lam), cov[k:, k:], rtol=1e-9)
    np.testing.assert_allclose(np.linalg.solve(b.Lam, b.eta), (cov @ eta)[k:], rtol=1e-9)
    # d mean / d theta of the joint Gaussian is Lam^-1 (-B) ... marginalised the same way
    np.testing.assert_allclose(np.linalg.solve(b.Lam, b.B), (cov @ B)[k:], rtol=1e-9)


def test_fit_with_a_prior_equals_the_fit_on_both_data_sets():
    """Linear residuals in two blocks: fitting the second with the first's information as a prior
    gives the joint least-squares solution and covariance (what the smoother relies on)."""
    rng = np.random.default_rng(3)
    n = 8
    u_true = rng.standard_normal(n) * 0.1
    A1, A2 = rng.standard_normal((40, n)), rng.standard_normal((40, n))
    A2[:, :3] = 0.0  # the second block does not see the first three unknowns: only the prior does
    y1, y2 = A1 @ u_true + 0.01 * rng.standard_normal(40), A2 @ u_true + 0.01 * rng.standard_normal(40)
    tiny = np.array([1e-10])  # the regulariser off: the fits are least squares

    def batch(A, y):
        return lambda U: U @ A.T - y[None, :]

    both = sleepers.fit(batch(np.vstack([A1, A2]), np.concatenate([y1, y2])), np.zeros(n), 80, penalty="quadratic",
                        lam_grid=tiny, max_iterations=4)
    first = sleepers.fit(batch(A1, y1), np.zeros(n), 40, penalty="quadratic", lam_grid=tiny, max_iterations=4)
    prior = data_factor(first.jac, first.residual, first.u, None, 1)[:2]
    second = sleepers.fit(batch(A2, y2), first.u.copy(), 40, penalty="quadratic", lam_grid=tiny, max_iterations=4,
                          prior=prior, cols=np.arange(3, n))
    np.testing.assert_allclose(second.u, both.u, atol=1e-6)
    np.testing.assert_allclose(second.cov, both.cov, rtol=1e-4, atol=1e-9)
    # the columns the residuals do not see are not perturbed for the Jacobian
    assert second.simulations < both.simulations


def test_a_passed_deadline_stops_each_solver_after_its_first_step():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((30, 6))
    y = A @ np.full(6, 0.2)
    fit = sleepers.fit(lambda U: U @ A.T - y[None, :], np.zeros(6), 30, max_iterations=8, deadline=0.0)
    assert fit.iterations == 1
    full = sleepers.fit(lambda U: U @ A.T - y[None, :], np.zeros(6), 30, max_iterations=8)
    assert full.iterations > 1
    ce = CrossEntropy(population=20, elite=4)
    obj = lambda P: np.sum((P - 1.0) ** 2, axis=1)  # noqa: E731
    cut = cross_entropy.minimize(obj, np.zeros(2), np.ones(2), ce, np.random.default_rng(0),
                                 deadline=time.perf_counter())
    assert cut.generations == 1 and cut.runs == 1
    done = cross_entropy.minimize(obj, np.zeros(2), np.ones(2), ce, np.random.default_rng(0))
    assert done.generations > 1


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_a_lag_publishes_every_sleeper_once_and_late_by_at_most_lag_plus_one_phases(tmp_path):
    prof = dip_profile(n=110, centre=60.0)
    make_bag(tmp_path / "bag", prof, noise=0.03)
    got = {}
    for lag in (0, 1):
        cfg = make_config({"phases": {"lag": lag}, "sleepers": {"smoother": "phase"}})  # profile.csv: as published
        out = tmp_path / f"lag{lag}"
        s = replay(tmp_path / "bag", out, cfg, solver="sleepers", progress=False)
        c = np.array([float(r["chainage_m"]) for r in _rows(out / "profile.csv")])
        assert np.all(np.diff(c) > 0), "each sleeper once, in order"
        assert s.sleepers == c.size
        got[lag] = c
    np.testing.assert_allclose(got[1], got[0])  # the same sleepers, the last ones flushed at the end
    # message j holds the sleepers made final after phase j: with lag 1, those phase j - 1 kept
    from mcap_ros2.reader import read_ros2_messages

    firsts = [m.ros_msg.data[0] for m in read_ros2_messages(str(tmp_path / "lag1" / "stiffness.mcap"),
                                                             topics=["/tsma/stiffness"])]
    starts = [float(p["start_m"]) for p in _rows(tmp_path / "lag1" / "phases.csv")]
    assert len(firsts) == len(starts)  # phase 0 publishes nothing; the end of the data publishes the rest
    for j, first in enumerate(firsts):
        assert abs(first - starts[j]) < 1e-6  # phase j's sleepers, published after phase j + 1


def test_a_phase_past_its_deadline_returns_its_first_estimate_and_says_so(tmp_path):
    from tsma_ros.pipeline import Pipeline
    from tsma_ros.replay import load

    make_bag(tmp_path / "bag", dip_profile(n=80), noise=0.03)
    cfg = make_config()
    _, runs = load(tmp_path / "bag", cfg, "/bogie/imu", "/odom")
    for solver, word in (("sleepers", "iterations"), ("ce", "linearisation")):
        pipe = Pipeline(cfg, None, solver=solver)
        sp = pipe.ready(runs[0])
        pipe.take(sp)
        cut = pipe.stepper.run(sp, runs[0], deadline=0.0)
        assert cut.status == "inferred" and cut.stiffness.size == cfg.phases.kept
        assert "deadline: stopped after 1" in cut.reason and word in cut.reason, cut.reason
        full = Pipeline(cfg, None, solver=solver).run(sp, runs[0])
        assert "deadline" not in full.reason and full.generations > cut.generations


def test_the_discrepancy_target_is_less_the_fits_effective_parameters():
    """With one lam to choose from, the target the fit reports is tau (n - q - p): p the trace of
    the influence matrix A (A^T A + lam D^T D)^-1 A^T, computed here densely, q the dimensions the
    caller projected out; without ``dof`` it is tau n."""
    rng = np.random.default_rng(11)
    n, m = 120, 30
    A = np.zeros((n, m))
    for i in range(n):
        A[i] = np.exp(-0.5 * ((np.arange(m) - i * (m - 1) / (n - 1)) / 1.5) ** 2)
    y = A @ (0.3 * np.sin(np.linspace(0, 6, m))) + rng.standard_normal(n)
    rel = np.array([0.01])
    fit = sleepers.fit(lambda U: U @ A.T - y[None, :], np.zeros(m), n, penalty="quadratic", lam_grid=rel,
                       max_iterations=3, dof=True, removed=4, tau=0.9)
    D = sleepers.differences(m, False)
    lam = rel[0] * np.mean(np.diag(A.T @ A))
    p = np.trace(A @ np.linalg.solve(A.T @ A + lam * D.T @ D, A.T))
    assert 5 < p < m  # the regulariser takes some of the unknowns' freedom, not all
    np.testing.assert_allclose(fit.target, 0.9 * (n - 4 - p), rtol=1e-6)
    plain = sleepers.fit(lambda U: U @ A.T - y[None, :], np.zeros(m), n, penalty="quadratic", lam_grid=rel,
                         max_iterations=3, dof=False, removed=4, tau=0.9)
    assert plain.target == 0.9 * n


def test_the_node_publishes_the_smoothers_last_sleepers_when_it_stops(tmp_path):
    """Live, with lag 1: every sleeper is published once, and those the smoother still held when
    the node stopped are published then, as offline at the end of the bag."""
    from tsma_ros import synthetic
    from tsma_ros.config import GRAVITY
    from tsma_ros.live import LiveInference, LiveInput

    cfg = make_config({"phases": {"lag": 1, "deadline": False}})
    prof = dip_profile(n=110, centre=60.0)
    drive = synthetic.simulate_drive(prof, make_config(), 120.0, 0.03, 0)
    synthetic.write_bag(drive, prof, tmp_path / "bag", cfg.integrator.dt)
    got = []
    live = LiveInference(cfg, None, solver="sleepers", on_result=lambda r, m: got.append(r), degrade_at=0)
    inp = LiveInput(new_run_after_s=cfg.phases.new_run_after_s)
    speed = np.broadcast_to(np.asarray(drive.speed, dtype=float), drive.chainage.shape)
    for i in range(drive.chainage.size):
        t = synthetic.T0_NS + i * 1_000_000
        inp.add_imu(t, GRAVITY - float(drive.measured_acc[i]))
        if i % 20 == 0:
            inp.add_odom(t, float(drive.chainage[i]), float(speed[i]))
    live.poll(inp)
    assert live.wait_idle(120)
    live.stop()
    live_c = np.concatenate([r.chainage for r in got])
    assert got[-1].reason.startswith("end of data") and got[-1].chainage.size == cfg.phases.kept
    replay(tmp_path / "bag", tmp_path / "offline", cfg, solver="sleepers", progress=False)
    off_c = np.array([float(r["chainage_m"]) for r in _rows(tmp_path / "offline" / "profile.csv")])
    np.testing.assert_allclose(live_c, off_c, atol=5e-4)
