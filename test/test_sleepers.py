"""Sleeper-by-sleeper inversion: Jacobian, the lam rule, and features the template cannot hold."""

import csv

import numpy as np
import pytest
from helpers import make_bag

from tsma_ros import profiles
from tsma_ros.config import make_config
from tsma_ros.inference import metrics, sleepers
from tsma_ros.model import simulation
from tsma_ros.replay import replay

V = 120 / 3.6


def _phase(cfg, k, noise, seed=0):
    """One phase on a 45-sleeper model: the wheel crosses fitted sleepers 0..21 from rest."""
    Ls = cfg.track.sleeper_spacing
    x = 15 * Ls + V * cfg.integrator.dt * np.arange(int(22 * Ls / V / cfg.integrator.dt) + 1)
    st = simulation.static_state(k, x[0], cfg)
    clean = simulation.simulate(k, x, cfg, st).bogie_acc
    meas = clean + noise * np.sqrt(np.mean(clean**2)) * np.random.default_rng(seed).standard_normal(clean.size)
    s2 = metrics.noise_variance(meas, cfg.integrator.dt)

    def residuals(u):
        K = np.concatenate([np.repeat(k[None, :15], u.shape[0], 0), np.exp(u)], axis=1)
        acc, _ = simulation.simulate_batch(K, x, cfg, st)
        return (acc - meas[None, :]) / np.sqrt(s2)

    return residuals, meas.size, s2


def _field_section(cfg):
    return profiles.field_like(cfg.track, length_m=75.0, seed=7).stiffness[45:90].copy()


def test_batched_jacobian_agrees_with_central_differences(cfg):
    k = _field_section(cfg)
    residuals, _, _ = _phase(cfg, k, 0.03)
    u = np.log(k[15:]) + 0.02 * np.sin(np.arange(30))
    _, J = sleepers.jacobian(residuals, u, 1e-3)
    # central differences, one profile at a time through the single-run path
    for i in (0, 5, 12, 21):
        e = np.zeros(30)
        e[i] = 1e-5
        col = (residuals((u + e)[None, :])[0] - residuals((u - e)[None, :])[0]) / 2e-5
        assert np.linalg.norm(J[:, i] - col) / np.linalg.norm(col) < 2e-3, i
    # sleepers far ahead of the window barely matter; the ones the wheel crosses do
    assert np.linalg.norm(J[:, 29]) < 0.01 * np.linalg.norm(J[:, 5])


def test_noise_estimate_sees_no_noise_in_a_clean_signal_and_the_right_noise_otherwise(cfg):
    k = _field_section(cfg)
    Ls = cfg.track.sleeper_spacing
    x = 15 * Ls + V * 1e-3 * np.arange(int(22 * Ls / V / 1e-3) + 1)
    rms = np.sqrt(np.mean(simulation.simulate(k, x, cfg).bogie_acc ** 2))
    for noise in (0.0, 0.03, 0.10):
        _, _, s2 = _phase(cfg, k, noise)
        if noise == 0:
            assert np.sqrt(s2) < 0.002 * rms  # a boxcar periodogram reported ~1 % here
        else:
            assert np.sqrt(s2) == pytest.approx(noise * rms, rel=0.12)


@pytest.mark.parametrize("noise", [0.01, 0.03, 0.10])
def test_lambda_rule_follows_the_noise(cfg, noise):
    k = _field_section(cfg)
    residuals, n, _ = _phase(cfg, k, noise, seed=3)
    out = sleepers.fit(residuals, np.full(30, np.log(60e6)), n, np.log(k[14]))
    # the discrepancy principle: the data are fitted to their noise level, not below it
    assert 0.8 < out.misfit / n < 1.15
    err = np.sqrt(np.mean((np.exp(out.u[:15]) / k[15:30] - 1) ** 2))
    assert err < {0.01: 0.01, 0.03: 0.02, 0.10: 0.06}[noise]
    test_lambda_rule_follows_the_noise.lams[noise] = out.lam_relative


test_lambda_rule_follows_the_noise.lams = {}


def test_lambda_grows_with_noise():
    lams = test_lambda_rule_follows_the_noise.lams
    if len(lams) < 3:
        pytest.skip("needs the three noise levels of test_lambda_rule_follows_the_noise")
    assert lams[0.01] < lams[0.03] < lams[0.10]


def _hanging_and_step(n=150, base=60e6):
    k = np.full(n, base)
    k[40] = 0.25 * base  # a hanging sleeper between sound ones
    k[70:] = 1.4 * base  # a step onto stiffer track (a slab or bridge approach, without a ramp)
    return profiles.Profile("hanging-and-step", k, 0.545, 0.0, [profiles.Feature("hanging_sleeper", 40 * 0.545, -0.75)])


@pytest.fixture(scope="module")
def hanging_and_step(tmp_path_factory):
    d = tmp_path_factory.mktemp("hs")
    prof, _ = make_bag(d / "bag", _hanging_and_step(), noise=0.03, seed=5)
    cfg = make_config()
    out = {}
    for solver in ("sleepers", "lsq"):
        replay(d / "bag", d / solver, cfg, solver=solver, progress=False)
        rows = list(csv.DictReader(open(d / solver / "profile.csv")))
        out[solver] = (np.array([float(r["chainage_m"]) for r in rows]),
                       np.array([float(r["stiffness_n_per_m"]) for r in rows]),
                       np.array([float(r["stddev_n_per_m"]) for r in rows]))
    return prof, out


def test_sleepers_recover_a_hanging_sleeper_and_a_step(hanging_and_step):
    prof, out = hanging_and_step
    c, k, sd = out["sleepers"]
    kt = np.interp(c, prof.chainage, prof.stiffness)
    i = int(np.argmin(k))
    assert abs(c[i] - 40 * 0.545) <= 0.545 + 1e-9  # located within 1 sleeper
    assert k[i] < 0.6 * np.median(k[np.abs(c - c[i]) < 5])
    on_step = c > 70 * 0.545 + 3.0
    assert np.mean(k[on_step]) == pytest.approx(1.4 * 60e6, rel=0.03)
    assert metrics.relative_rms(kt, k) < 0.06
    assert np.all(np.isfinite(sd)) and np.all(sd > 0)


def test_the_template_cannot_represent_them(hanging_and_step):
    prof, out = hanging_and_step
    errs = {}
    for solver, (c, k, _) in out.items():
        errs[solver] = metrics.relative_rms(np.interp(c, prof.chainage, prof.stiffness), k)
    assert errs["lsq"] > 2 * errs["sleepers"], errs


def test_huber_keeps_an_edge_without_giving_up_smoothing(cfg):
    """A quadratic penalty can only fit a hanging sleeper by smoothing less everywhere."""
    k = np.full(45, 60e6)
    k[20] = 15e6  # fitted sleeper 5, under the window
    residuals, n, _ = _phase(cfg, k, 0.03, seed=1)
    fits = {p: sleepers.fit(residuals, np.full(30, np.log(60e6)), n, np.log(60e6), penalty=p)
            for p in ("huber", "quadratic")}
    for out in fits.values():
        assert np.exp(out.u[5]) == pytest.approx(15e6, rel=0.15)
    sound = np.r_[0:4, 7:20]
    scatter = {p: np.std(out.u[sound]) for p, out in fits.items()}
    assert fits["huber"].lam_relative > 3 * fits["quadratic"].lam_relative
    assert scatter["huber"] < scatter["quadratic"], scatter


def test_vehicle_sensitivity_predicts_the_profile_a_wrong_vehicle_infers(cfg):
    """du*/dtheta = -H^-1 J^T J_theta: the first-order change of the inferred ln k when the
    inference model's wheelset or carriage mass is 3 % off, against a second fit."""
    k = _field_section(cfg)
    Ls = cfg.track.sleeper_spacing
    x = 15 * Ls + V * cfg.integrator.dt * np.arange(int(22 * Ls / V / cfg.integrator.dt) + 1)
    meas = simulation.simulate(k, x, cfg).bogie_acc
    meas = meas + 0.03 * np.sqrt(np.mean(meas**2)) * np.random.default_rng(5).standard_normal(meas.size)
    s2 = metrics.noise_variance(meas, cfg.integrator.dt, taper=True)

    def residuals_for(c):
        def residuals(u):
            K = np.concatenate([np.repeat(k[None, :15], u.shape[0], 0), np.exp(u)], axis=1)
            return (simulation.simulate_batch(K, x, c)[0] - meas[None, :]) / np.sqrt(s2)
        return residuals

    lam = np.array([0.01])  # one lam, so that both fits solve the same regularised problem

    def converged(c, u):
        # the solver stops on the misfit, a noise energy at most; the formula holds at the optimum
        for _ in range(4):
            out = sleepers.fit(residuals_for(c), u, meas.size, np.log(k[14]), penalty="quadratic", lam_grid=lam)
            u = out.u
        return out

    nominal = converged(cfg, np.log(k[15:]))
    for name in ("mw", "mc"):  # the two that move ln k most (a few % per % of error)
        eps = 0.03
        wrong = cfg.replace(vehicle={name: getattr(cfg.vehicle, name) * (1 + eps)})
        h = 1e-3
        plus = cfg.replace(vehicle={name: getattr(cfg.vehicle, name) * (1 + h)})
        K = np.concatenate([k[:15], np.exp(nominal.u)])[None, :]
        J_theta = ((simulation.simulate_batch(K, x, plus)[0] - simulation.simulate_batch(K, x, cfg)[0])[0]
                   / np.sqrt(s2) / h)[:, None]
        predicted = sleepers.parameter_sensitivity(nominal, J_theta)[:, 0] * eps
        again = converged(wrong, nominal.u)
        moved = again.u - nominal.u
        crossed = slice(0, 15)  # the sleepers the wheel crosses, where the data speak
        assert np.linalg.norm(moved[crossed]) > 1e-3, name  # a 3 % error does move the profile
        rel = np.linalg.norm(predicted[crossed] - moved[crossed]) / np.linalg.norm(moved[crossed])
        assert rel < 0.2, (name, rel)


def test_a_fit_linearised_on_a_longer_step_converges_on_the_model_itself(cfg):
    """integrator.linearisation_substeps: Jacobians and candidates on 1 step per sample, each iterate
    re-anchored to the model at 2: the fit lands where the 2-step fit does, not where the 1-step
    one does (whose ripple is a few percent small, docs/method.md)."""
    k = _field_section(cfg)
    cfg = cfg.replace(integrator={"substeps": 1, "linearisation_substeps": 1})
    fine = cfg.replace(integrator={"substeps": 2})
    truth = cfg.replace(integrator={"substeps": 8})  # the time-converged answer for this mesh
    Ls = cfg.track.sleeper_spacing
    x = 15 * Ls + V * cfg.integrator.dt * np.arange(int(22 * Ls / V / cfg.integrator.dt) + 1)
    st = simulation.static_state(k, x[0], cfg)
    clean = simulation.simulate(k, x, truth, st).bogie_acc
    meas = clean + 0.01 * np.sqrt(np.mean(clean**2)) * np.random.default_rng(3).standard_normal(clean.size)
    s2 = metrics.noise_variance(meas, cfg.integrator.dt)

    def residuals(u, model):
        K = np.concatenate([np.repeat(k[None, :15], u.shape[0], 0), np.exp(u)], axis=1)
        acc, _ = simulation.simulate_batch(K, x, model, st)
        return (acc - meas[None, :]) / np.sqrt(s2)

    u0 = np.full(30, np.log(np.median(k)))
    anchor = float(np.log(k[14]))
    one = sleepers.fit(lambda u: residuals(u, cfg), u0, meas.size, anchor)
    two = sleepers.fit(lambda u: residuals(u, fine), u0, meas.size, anchor)
    both = sleepers.fit(lambda u: residuals(u, cfg), u0, meas.size, anchor, exact=lambda u: residuals(u, fine))
    true_u = np.log(k[15:])
    err = {name: float(np.sqrt(np.mean((f.u[:15] - true_u[:15]) ** 2))) for name, f in
           (("one", one), ("two", two), ("both", both))}
    # the corrected fit is the 2-step fit, to a small part of the 1-step fit's error
    assert np.sqrt(np.mean((both.u[:15] - two.u[:15]) ** 2)) < 0.05 * np.sqrt(np.mean((one.u[:15] - two.u[:15]) ** 2))
    assert err["both"] < 0.5 * err["one"], err
    # and its residuals are the 2-step model's
    np.testing.assert_allclose(both.residual, residuals(both.u[None, :], fine)[0], rtol=0, atol=1e-9)


def test_a_fit_on_a_reused_jacobian_converges_where_a_fresh_one_each_iteration_does(cfg):
    """The chord iteration (the Jacobian kept while its linear model predicts the steps) fits the
    same data to the same profile as a Gauss-Newton that linearises at every iterate, in fewer
    linearised batches: its fixed point is the model's, moved only by the Jacobian's error times
    residuals at the noise level."""
    k = _field_section(cfg)
    residuals, n, _ = _phase(cfg, k, 0.03, seed=4)
    u0 = np.full(30, np.log(60e6))
    sims = {}
    fits = {}
    for reuse in (True, False):
        fits[reuse] = sleepers.fit(residuals, u0, n, np.log(k[14]), reuse_jacobian=reuse, max_iterations=12)
        sims[reuse] = fits[reuse].simulations
    a, b = np.exp(fits[True].u[:22]), np.exp(fits[False].u[:22])
    truth = k[15:37]
    err = {r: float(np.sqrt(np.mean((np.exp(fits[r].u[:22]) / truth - 1) ** 2))) for r in (True, False)}
    assert float(np.max(np.abs(a / b - 1))) < 0.02
    assert err[True] < err[False] + 0.003
    assert fits[True].misfit / n < 1.15
    assert sims[True] < sims[False]
