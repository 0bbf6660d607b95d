"""The run's loaded level by the Kalman smoother on the vehicle above its wheelset
(inference/level_smoother.py): its model against the finite-element model's response, its sigma
on its own model's data, and its two schedules (fixed lag, whole run) against each other."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tsma_ros.config import make_config
from tsma_ros.inference import level_smoother as ls
from tsma_ros.model import irregularity as irr
from tsma_ros.model import simulation

SPEED = 120.0 / 3.6


def _vehicle_gain(cfg, wavelength: float) -> float:
    """|sensor acceleration / level| of the reduced model at a level wave, the level as input (the
    trailing wheelset's a wheelbase later)."""
    Ct, _ = ls.track_compliance(cfg)
    m = ls.reduced_model(cfg, SPEED, 0.25, Ct, delay=0 if Ct.shape[0] == 1 else 12)
    n = m.r  # the vehicle's displacements and velocities
    w = 2 * math.pi * SPEED / wavelength
    u = m.A[:n, m.r] + (0.0 if m.B2 is None else m.B2[:n] * np.exp(-1j * w * m.lag_s))
    X = np.linalg.solve(1j * w * np.eye(n) - m.A[:n, :n], u)
    return float(abs(m.acc[:n] @ X + m.acc[m.r]))


@pytest.mark.parametrize("vehicle", [{}, {"model": "bogie", "sensor_x": 0.0}, {"model": "bogie", "sensor_x": 1.5}])
@pytest.mark.parametrize("wavelength", [4.0, 8.0, 16.0])
def test_reduced_model_against_the_finite_element_response(wavelength, vehicle):
    """The sensor's steady response to a level wave on uniform support: the coupled beam model
    (rail, pads, sleepers, ballast) against the vehicle on the track's static compliance (the half
    bogie; the full bogie at the frame's centre and over the leading wheelset)."""
    cfg = make_config().replace(vehicle=vehicle)
    n_s = 200
    k = np.full(n_s, cfg.ce.D_mean)
    Ls = cfg.track.sleeper_spacing
    dt = cfg.integrator.dt
    T = int(80.0 / (SPEED * dt))
    x = simulation.constant_speed_positions(10 * Ls, SPEED, T, dt)
    xi = np.arange(0.0, n_s * Ls, 0.05)
    amp = 1e-3
    run = simulation.simulate(k, x, cfg, None, (xi, amp * np.sin(2 * math.pi * xi / wavelength)))
    tail = run.bogie_acc[T // 2:]  # the carriage's start transient (2 % damped) has decayed
    t = np.arange(tail.size) * dt
    w = 2 * math.pi * SPEED / wavelength
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    coef = np.linalg.lstsq(basis, tail, rcond=None)[0]
    fe = math.hypot(coef[0], coef[1]) / amp
    assert fe == pytest.approx(_vehicle_gain(cfg, wavelength), rel=0.05)


def _own_data(cfg, seed: int, n: int):
    """The reduced model's own data: a level from its prior, the filtered acceleration it makes."""
    Ct, w0 = ls.track_compliance(cfg)
    m = ls.reduced_model(cfg, SPEED, 0.25, Ct)
    dt = cfg.integrator.dt
    Phi, Q = ls.discretise(m, dt)
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(Q + 1e-30 * np.eye(Q.shape[0]))
    Ps = ls.at_rest(m, dt)
    x = np.linalg.cholesky(Ps + 1e-20 * np.eye(Ps.shape[0])) @ rng.normal(size=Ps.shape[0])
    x[m.r + 2:] = 0.0  # the data filter settled
    level, y = np.empty(n), np.empty(n)
    # the data are the frame's acceleration itself: the smoother low-passes them as it would a sensor's
    for i in range(n):
        level[i], y[i] = x[m.r], m.acc @ x
        x = Phi @ x + L @ rng.normal(size=x.size)
    chain = np.arange(n) * SPEED * dt
    return chain, y + rng.normal(0.0, 2e-3, n), level + w0


def test_sigma_covers_the_truth_on_its_own_model():
    cfg = make_config()
    inside, total = 0, 0
    for seed in range(4):
        c, acc, truth = _own_data(cfg, seed, 4000)
        sm = ls.LevelSmoother(cfg, 1e9)
        rows = np.concatenate([sm.feed(0, c, np.full(c.size, SPEED), acc, np.ones(c.size, bool), cfg.integrator.dt,
                                       2e-3, 0.25), sm.finish()])
        err = rows[:, 1] - np.interp(rows[:, 0], c, truth)
        inside += int(np.sum(np.abs(err) < rows[:, 2]))
        total += err.size
        assert np.all(rows[:, 2] > 0)
    assert 0.5 < inside / total < 0.85


def test_fixed_lag_rows_are_the_smoother_on_the_data_so_far():
    """Fed phase by phase, the rows are contiguous on the 0.25 m grid, each given once; with the
    lag longer than the run they are the whole run's smoother, fed at once or in pieces."""
    cfg = make_config()
    c, acc, _ = _own_data(cfg, 7, 3000)
    v, ok, dt = np.full(c.size, SPEED), np.ones(c.size, bool), cfg.integrator.dt

    def rows_of(lag: float, chunk: int) -> np.ndarray:
        sm = ls.LevelSmoother(cfg, lag)
        out = [sm.feed(0, c[: j + chunk], v[: j + chunk], acc[: j + chunk], ok[: j + chunk], dt, 2e-3, 0.25)
               for j in range(0, c.size, chunk)]  # overlapping slices, as a phase's window overlaps the last
        return np.concatenate(out + [sm.finish()])

    whole = rows_of(1e9, c.size)
    pieces = rows_of(1e9, 245)
    np.testing.assert_allclose(pieces, whole, rtol=0, atol=1e-10)  # 0.1 nm
    lagged = rows_of(20.0, 245)
    assert np.allclose(np.diff(lagged[:, 0]), ls.GEOMETRY_STEP_M)
    np.testing.assert_array_equal(lagged[:, 0], whole[:, 0])
    # behind a lag the rows differ from the whole run's, but not by more than their sigma says
    assert np.sqrt(np.mean((lagged[:, 1] - whole[:, 1]) ** 2)) < np.mean(lagged[:, 2])


@pytest.mark.parametrize("vehicle", [{}, {"model": "bogie", "sensor_x": 1.5}])
def test_the_whole_runs_covariance_is_the_dense_posteriors(vehicle):
    """The functionals' covariance from the smoother's gains against the dense Gaussian posterior
    of the same linear model (every step's state stacked, solved by numpy); the full bogie's with
    its delay line."""
    c, acc, _ = _own_data(make_config(), 3, 800)
    cfg = make_config().replace(vehicle=vehicle)
    run = ls.smooth_run(cfg, c, acc, np.ones(c.size, bool), cfg.integrator.dt, 2e-3, 0.25, load_sd=0.0)
    rng = np.random.default_rng(0)
    G = rng.normal(size=(run.chainage.size, 3))
    # dense: x = (x_0..x_T) with prior from the chain, data at the used steps; each start alone
    sm = run._sm
    # the model the smoother stepped with: one speed, one load, one entry in its cache
    ((m, Phi, Q),) = sm._cache.values()
    step = ls.DECIMATE * cfg.integrator.dt
    n = Phi.shape[0]
    assert (m.delay > 0) == bool(vehicle)
    T = len(sm._c)
    R = (2e-3) ** 2 * 2.0 * ls.FILTER_HZ * cfg.integrator.dt * 1.03
    dense = []
    for P0 in (ls.at_rest(m, step), ls.stationary(m, step)):
        # the prior covariance of the stacked states, by the chain's recursion
        S = np.zeros((T * n, T * n))
        S[:n, :n] = P0
        for t in range(1, T):
            S[t * n:(t + 1) * n, : t * n] = Phi @ S[(t - 1) * n: t * n, : t * n]
            S[: t * n, t * n:(t + 1) * n] = S[t * n:(t + 1) * n, : t * n].T
            S[t * n:(t + 1) * n, t * n:(t + 1) * n] = Phi @ S[(t - 1) * n: t * n, (t - 1) * n: t * n] @ Phi.T + Q
        Hs = np.zeros((T, T * n))
        for t in range(T):
            Hs[t, t * n:(t + 1) * n] = m.H[0]
        K = S @ Hs.T @ np.linalg.inv(Hs @ S @ Hs.T + R * np.eye(Hs.shape[0]))
        post = S - K @ Hs @ S
        Rr = post[m.r::n, m.r::n]
        g = run._W.T @ G
        dense.append(g.T @ Rr @ g)
    # each start's own covariance, from the gains, against its dense posterior
    for f, C in zip(sm._filters.values(), dense, strict=True):
        one = ls.SmoothedRun(run.chainage, run.level, run.sd, [], sm, run._W)
        sm.weights = {k: (1.0 if v is f else 0.0) for k, v in sm._filters.items()}
        np.testing.assert_allclose(one.covariance(G), C, rtol=2e-3, atol=1e-12 * np.abs(C).max())


def test_rows_not_wanted_are_forgotten_and_the_rows_wanted_later_follow_on():
    """On rail found smooth the smoother only filters (no row is wanted) and forgets what the lag
    has passed; the rows wanted afterwards start where it stopped forgetting, on the grid."""
    cfg = make_config()
    c, acc, _ = _own_data(cfg, 5, 4000)
    v, ok, dt = np.full(c.size, SPEED), np.ones(c.size, bool), cfg.integrator.dt
    sm = ls.LevelSmoother(cfg, 20.0, load_sd=0.0)
    out = []
    for j in range(0, c.size, 245):
        out.append(sm.feed(0, c[: j + 245], v[: j + 245], acc[: j + 245], ok[: j + 245], dt, 2e-3, 0.25,
                           emit=j >= 2000))
        if j < 2000:
            assert len(sm._c) < 20.0 / (SPEED * dt * ls.DECIMATE) + 60  # the held steps stay bounded
    rows = np.concatenate(out + [sm.finish()])
    assert rows[0, 0] > 20.0 and rows[-1, 0] == pytest.approx(c[-1], abs=ls.DECIMATE * SPEED * dt + ls.GEOMETRY_STEP_M)
    assert np.allclose(np.diff(rows[:, 0]), ls.GEOMETRY_STEP_M)


def test_a_standstill_pauses_the_level_and_the_rows_stay_finite():
    """A minute at a standstill (the odometry's speed zero, the sensor's noise running on) inside a
    run: neither the filter nor the data's low-pass steps while standing (at speed zero the
    filter's covariance goes singular and the smoother's gains overflowed), so the level is the
    run's without the stop."""
    cfg = make_config()
    c, acc, truth = _own_data(cfg, 11, 3000)
    dt, stop, n_stop = cfg.integrator.dt, 1500, 60_000
    rng = np.random.default_rng(1)
    cs = np.concatenate([c[:stop], np.full(n_stop, c[stop - 1]), c[stop:]])
    accs = np.concatenate([acc[:stop], rng.normal(0.0, 2e-3, n_stop), acc[stop:]])
    vs = np.concatenate([np.full(stop, SPEED), np.zeros(n_stop), np.full(c.size - stop, SPEED)])
    ok = np.ones(cs.size, bool)
    rows = []
    sm = ls.LevelSmoother(cfg, 1e9, load_sd=0.0)
    for j0 in range(0, cs.size, 2450):  # fed in phases, as the node feeds it
        rows.append(sm.feed(0, cs[: j0 + 2450], vs[: j0 + 2450], accs[: j0 + 2450], ok[: j0 + 2450], dt, 2e-3, 0.25))
    rows = np.concatenate(rows + [sm.finish()])
    assert np.all(np.isfinite(rows)) and np.allclose(np.diff(rows[:, 0]), ls.GEOMETRY_STEP_M)
    moving = ls.LevelSmoother(cfg, 1e9, load_sd=0.0)
    ref = np.concatenate([moving.feed(0, c, np.full(c.size, SPEED), acc, np.ones(c.size, bool), dt, 2e-3, 0.25),
                          moving.finish()])
    np.testing.assert_array_equal(rows[:, 0], ref[:, 0])
    # standing, nothing steps, so the stop leaves the run as it was (to round-off)
    np.testing.assert_allclose(rows[:, 1:], ref[:, 1:], rtol=1e-6, atol=1e-9)


def test_a_measured_load_is_the_banks_prior_live_and_offline():
    """A carriage 15 % heavier than the config's (a 5-sigma load for the vehicle's 3 %): with the
    load the train measured (/vehicle/load) as the bank's prior the level comes closer to the
    truth, and the run says the load it was given (live: test_rail_level.py)."""
    cfg = make_config()
    heavy = cfg.replace(vehicle={"mc": 1.15 * cfg.vehicle.mc})
    c, acc, truth = _own_data(heavy, 3, 4000)
    ok, dt = np.ones(c.size, bool), cfg.integrator.dt
    measured = (math.log(1.15), 0.01)
    errs = {}
    for name, load in (("vehicle's", None), ("measured", measured)):
        run = ls.smooth_run(cfg, c, acc, ok, dt, 2e-3, 0.25, measured_load=load)
        tr = np.interp(run.chainage, c, truth)
        e, t = (irr.band_passed(irr.Irregularity(run.chainage, y)) for y in (run.level - tr, tr))
        errs[name] = float(np.std(e) / np.std(t))  # in EN 13848's D1 band: 0.17 and 0.016 measured
        if load is not None:
            assert any("the carriage's load +15 +- 1 %" in n for n in run.notes), run.notes
    assert errs["measured"] < 0.3 * errs["vehicle's"], errs


def test_a_service_days_speeds_and_amplitudes_keep_the_model_cache_bounded():
    """A run can last a day: every speed (0.05 m/s keys) and the run's amplitude as it settles
    make models; at most CACHE_SIZE are kept, the oldest leaving, and a model asked for again is
    made again as it was."""
    cfg = make_config()
    sm = ls.LevelSmoother(cfg, 120.0, load_sd=0.0)
    first = sm._transition(0, 10.0, 0.25, 0.01)
    for i in range(ls.CACHE_SIZE + 100):
        sm._transition(0, 10.0 + 0.05 * (i + 1), 0.25 * math.exp(0.01 * (i % 7)), 0.01)
    assert len(sm._cache) == ls.CACHE_SIZE
    again = sm._transition(0, 10.0, 0.25, 0.01)
    assert again is not first and np.array_equal(again[1], first[1]) and np.array_equal(again[2], first[2])
