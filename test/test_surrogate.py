"""The linearised forward model behind ce.surrogate: its error, and CE on it against CE by simulation."""

import numpy as np
import pytest
from helpers import dip_profile, fast_config, make_bag

from tsma_ros import profiles
from tsma_ros.config import make_config
from tsma_ros.inference import metrics, surrogate, template
from tsma_ros.inference.phases import PhaseStepper, first_sleeper, spec
from tsma_ros.io import bag_reader, measurements
from tsma_ros.model import simulation

V = 120 / 3.6


def _crossing(cfg):
    """A wheel crossing fitted sleepers 0..21 of a 45-sleeper model from static equilibrium:
    the uniform profile, and the bogie acceleration of fitted supports in z or in ln k."""
    Ls = cfg.track.sleeper_spacing
    x = 15 * Ls + V * cfg.integrator.dt * np.arange(int(22 * Ls / V / cfg.integrator.dt) + 1)
    k = np.full(45, 60e6)
    st = simulation.static_state(k, x[0], cfg)

    def acc(K):
        return simulation.simulate_batch(K, x, cfg, st)[0]

    def with_fitted(values):
        K = np.repeat(k[None, :], values.shape[0], 0)
        K[:, 15:] = values
        return acc(K)

    return k, acc, (lambda Z: with_fitted(surrogate.stiffness(Z, k[15:]))), (lambda U: with_fitted(np.exp(U)))


def _dip(depth):
    i = np.arange(30)
    return 1.0 - depth * np.exp(-0.5 * ((i - 6.0) / 2.0) ** 2)


def test_linear_model_error_is_second_order_in_the_change(cfg):
    k, _, residuals, _ = _crossing(cfg)
    cols = np.arange(15, 45)
    model = surrogate.linearise(residuals, np.ones(30))
    errors = []
    for depth in (0.1, 0.05, 0.025):
        z = surrogate.coordinates(k[cols] * _dip(depth), k[cols])[None, :]
        errors.append(np.linalg.norm(model.residuals(z)[0] - residuals(z)[0]))
    # halving the change quarters the error (a wrong Jacobian would only halve it)
    assert 3.5 < errors[0] / errors[1] < 6.0 and 3.5 < errors[1] / errors[2] < 6.0
    # and the quadratic form is the sum of the predicted residuals squared
    z = surrogate.coordinates(k[cols] * _dip(0.3), k[cols])[None, :]
    assert model.objective(z)[0] == pytest.approx(np.sum(model.residuals(z) ** 2), rel=1e-9)


def test_compliance_coordinate_predicts_a_deep_soft_spot_better_than_log_stiffness(cfg):
    k, acc, by_z, by_log = _crossing(cfg)
    cols = np.arange(15, 45)

    lin_z = surrogate.linearise(by_z, np.ones(30))
    lin_u = surrogate.linearise(by_log, np.log(k[cols]))
    dipped = k[cols] * _dip(0.5)
    truth = acc(np.concatenate([k[:15], dipped])[None, :])[0]
    change = np.linalg.norm(truth - acc(k[None, :])[0])
    err_z = np.linalg.norm(lin_z.residuals(surrogate.coordinates(dipped, k[cols])[None, :])[0] - truth)
    err_u = np.linalg.norm(lin_u.residuals(np.log(dipped)[None, :])[0] - truth)
    assert err_z < 0.5 * err_u  # the deflection goes as k^(-3/4), not as ln k
    assert err_z < 0.1 * change


@pytest.fixture(scope="module")
def two_ways(tmp_path_factory):
    """Two phases over a 35 % dip at 1 % noise, CE scored on the model and by simulation."""
    d = tmp_path_factory.mktemp("surrogate")
    prof, _ = make_bag(d / "bag", dip_profile(centre=38.0), noise=0.01)
    meas = measurements.to_grid(measurements.samples_from_bag(bag_reader.read_bag(d / "bag"), "/bogie/imu",
                                                              "/odom"), 1e-3)
    out = {}
    for use in (True, False):
        cfg = fast_config(ce={"surrogate": use})
        st = PhaseStepper(cfg, seed=0)
        s_first = first_sleeper(meas.chainage[0], cfg)
        out[use] = [st.run(spec(i, s_first, meas.chainage, cfg), meas) for i in range(2)]
    return prof, out


def test_ce_on_the_model_is_as_accurate_as_ce_by_simulation_with_far_fewer_simulations(two_ways):
    prof, out = two_ways
    err, sims, objective = {}, {}, {}
    for use, results in out.items():
        assert all(r.status == "inferred" for r in results), [r.reason for r in results]
        c = np.concatenate([r.chainage for r in results])
        k = np.concatenate([r.stiffness for r in results])
        base = results[0].params[template.D]  # the level is weakly observable: compare the shape
        err[use] = metrics.relative_rms(np.interp(c, prof.chainage, prof.stiffness) * base / 60e6, k)
        sims[use] = sum(r.simulations for r in results)
        objective[use] = sum(r.objective for r in results)  # both the simulation's Eq. 7
        floors = sum(r.noise_floor for r in results)  # the same data: the same floors both ways
    assert err[True] < 0.02
    # within a point of CE by simulation (population 30 here: each CE run's own scatter is of that
    # order; 0.77 % against 0.17 % with the linearisation on one step per sample and the model on two)
    assert err[True] <= err[False] + 0.01
    # no more than 10 % higher, or half a noise floor when both fit down to the noise
    assert objective[True] <= max(1.1 * objective[False], objective[False] + 0.5 * floors)
    assert sims[True] * 10 < sims[False]


def _hanging_profile(n=95, at=50, base=60e6):
    k = np.full(n, base)
    k[at] = 0.25 * base
    return profiles.Profile("hanging", k, 0.545, 0.0)


@pytest.fixture(scope="module")
def hanging_runs(tmp_path_factory):
    """Default CE over a single hanging sleeper at 25 % (27.3 m), 3 % noise, with and without the
    single-sleeper starts of the surrogate's grid."""
    d = tmp_path_factory.mktemp("hanging")
    prof, _ = make_bag(d / "bag", _hanging_profile(), noise=0.03)
    meas = measurements.to_grid(measurements.samples_from_bag(bag_reader.read_bag(d / "bag"), "/bogie/imu",
                                                              "/odom"), 1e-3)
    out = {}
    for depth in (0.75, 0.0):
        cfg = make_config({"ce": {"hanging_start": depth}})
        st = PhaseStepper(cfg, seed=0)
        s_first = first_sleeper(meas.chainage[0], cfg)
        res = [st.run(spec(i, s_first, meas.chainage, cfg), meas) for i in range(3)]
        c = np.concatenate([r.chainage for r in res])
        k = np.concatenate([r.stiffness for r in res])
        out[depth] = (c, k)
    return prof, out


def test_ce_finds_a_hanging_sleeper(hanging_runs):
    prof, out = hanging_runs
    c, k = out[0.75]
    kt = np.interp(c, prof.chainage, prof.stiffness)
    j = int(np.argmin(k))
    assert abs(c[j] - 50 * 0.545) <= 0.545 + 1e-9  # within one sleeper
    assert k[j] / np.median(k) == pytest.approx(0.25, abs=0.1)
    assert metrics.relative_rms(kt, k) < 0.03


def test_with_the_single_sleeper_starts_ce_finds_it(hanging_runs):
    # On a matched model the single-sleeper starts were what found it. On the converged truth with
    # the odometry trusted both found it (1.7 % with them, 1.0 % without); with the sleeper grid
    # estimated from the ripple (phases.sleeper_phase), only the default, with them, does.
    prof, out = hanging_runs
    for depth, (c, k) in [(0.75, out[0.75])]:
        j = int(np.argmin(k))
        assert abs(c[j] - 50 * 0.545) <= 0.545 + 1e-9, depth
        assert metrics.relative_rms(np.interp(c, prof.chainage, prof.stiffness), k) < 0.03, depth


def test_a_secant_recentring_is_exact_at_its_new_centre_and_along_its_step(cfg):
    """surrogate.recentred moves the model onto a simulated winner without a new Jacobian: its
    value there is the simulation's, and along the step it reproduces both ends exactly."""
    rng = np.random.default_rng(0)
    T, n = 40, 6
    J = rng.standard_normal((T, n))
    u_c = rng.standard_normal(n)
    r_c = rng.standard_normal(T)
    model = surrogate.LinearModel(u_c, r_c, J, J.T @ r_c, J.T @ J)
    u_new = u_c + 0.3 * rng.standard_normal(n)
    r_new = r_c + J @ (u_new - u_c) + 0.05 * rng.standard_normal(T)  # the truth is not linear
    moved = surrogate.recentred(model, u_new, r_new)
    assert np.allclose(moved.residuals(u_new[None, :])[0], r_new)
    assert np.allclose(moved.residuals(u_c[None, :])[0], r_c)
    assert moved.centre_objective == pytest.approx(float(r_new @ r_new))
    # directions across the step keep the old Jacobian
    d = rng.standard_normal(n)
    d -= (d @ (u_new - u_c)) / float((u_new - u_c) @ (u_new - u_c)) * (u_new - u_c)
    assert np.allclose(moved.jac @ d, J @ d)
