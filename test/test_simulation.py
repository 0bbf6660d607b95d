"""The coupled simulation against physics and against an independent dense solve."""

import numpy as np
import pytest

from tsma_ros.config import make_config
from tsma_ros.model import reference, simulation
from tsma_ros.profiles import gaussian_bump


def _dip(n=45, centre=25.0):
    return 60e6 + gaussian_bump(np.arange(n, dtype=float), centre, 2.0, -0.4 * 60e6 * 2.0 * np.sqrt(2 * np.pi))


def test_quasi_static_limit(cfg):
    k = np.full(45, 60e6)
    v = 1.0 / 3.6
    x = simulation.constant_speed_positions(15 * 0.545, v, 8000, cfg.integrator.dt)
    run = simulation.simulate(k, x, cfg)
    W = cfg.vehicle.total_mass * 9.81
    assert np.max(np.abs(run.contact_force - W)) < 0.005 * W
    assert np.max(np.abs(run.bogie_acc)) < 1e-3


def test_time_step_convergence(cfg):
    k = _dip()
    v = 120 / 3.6
    x0, x1 = 15 * 0.545, 32 * 0.545
    T1 = int((x1 - x0) / (v * 1e-3))
    run1 = simulation.simulate(k, simulation.constant_speed_positions(x0, v, T1, 1e-3), cfg)
    fine = make_config({"integrator": {"dt": 0.5e-3}})
    run2 = simulation.simulate(k, simulation.constant_speed_positions(x0, v, 2 * T1, 0.5e-3), fine)
    a_fine = run2.bogie_acc[1::2]  # the same instants as the 1 ms run
    assert np.corrcoef(run1.bogie_acc, a_fine)[0, 1] > 0.99


def test_fast_step_matches_dense_reference_step(cfg):
    k = _dip()
    v = 120 / 3.6
    x = simulation.constant_speed_positions(15 * 0.545, v, 120, cfg.integrator.dt)
    run = simulation.simulate(k, x[:101], cfg)  # a dynamic state, mid-bay
    fast = simulation.simulate(k, x[100:102], cfg, run.state).state
    dense = reference.step(run.state, x[100], x[101], k, cfg)
    for r in range(3):
        rel = np.max(np.abs(fast[r] - dense[r])) / np.max(np.abs(dense[r]))
        assert rel < 1e-8


def test_fast_run_matches_dense_reference_run(cfg):
    k = _dip()
    x = simulation.constant_speed_positions(15 * 0.545, 33.3, 200, cfg.integrator.dt)
    a_ref, _ = reference.simulate(k, x, cfg)
    run = simulation.simulate(k, x, cfg)
    assert np.max(np.abs(run.bogie_acc - a_ref)) < 1e-7 * np.max(np.abs(a_ref))


def test_batch_equals_single_runs(cfg):
    K = np.stack([_dip(centre=c) for c in (20.0, 25.0, 30.0)])
    x = simulation.constant_speed_positions(15 * 0.545, 33.3, 150, cfg.integrator.dt)
    acc, states = simulation.simulate_batch(K, x, cfg)
    for p in range(3):
        run = simulation.simulate(K[p], x, cfg)
        assert np.allclose(acc[p], run.bogie_acc, rtol=0, atol=1e-12)
        assert np.allclose(states[p], run.state, rtol=0, atol=1e-12)


def test_softer_dip_gives_larger_response(cfg):
    x = simulation.constant_speed_positions(15 * 0.545, 33.3, 245, cfg.integrator.dt)
    small = simulation.simulate(_dip() * 0 + 60e6 - gaussian_bump(np.arange(45.0), 25, 2, 1e8), x, cfg)
    large = simulation.simulate(_dip() * 0 + 60e6 - gaussian_bump(np.arange(45.0), 25, 2, 2e8), x, cfg)
    flat = simulation.simulate(np.full(45, 60e6), x, cfg)
    d_small = np.ptp(small.bogie_acc - flat.bogie_acc)
    d_large = np.ptp(large.bogie_acc - flat.bogie_acc)
    assert d_large > 1.5 * d_small > 0


def test_vehicle_off_the_beam_is_an_error(cfg):
    with pytest.raises(simulation.SimulationError):
        simulation.simulate(np.full(10, 6e7), np.array([0.0, 100.0]), cfg)
