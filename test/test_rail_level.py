"""The rail's level as the solvers' random input (inference/irregularity.py), geometry.csv,
the significance of soft spots, and an accelerometer's own noise floor (issue 25)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from tsma_ros import profiles, synthetic
from tsma_ros.cli import main
from tsma_ros.config import ConfigError, make_config
from tsma_ros.inference import irregularity as ri
from tsma_ros.inference.rail_level import RailLevel
from tsma_ros.io.bag_reader import read_bag
from tsma_ros.model import irregularity as spectra
from tsma_ros.model import simulation
from tsma_ros.replay import replay
from tsma_ros.trackmap.fusion import soft_spot_zones


def _window(cfg, speed=120 / 3.6):
    ph, Ls, dt = cfg.phases, cfg.track.sleeper_spacing, cfg.integrator.dt
    x0 = ph.known * Ls
    T = int((ph.kept + ph.window_extra) * Ls / (speed * dt))
    return x0 + speed * dt * np.arange(T + 1)


def test_the_prior_has_the_spectrum_s_variance_and_decorrelates_with_distance():
    step = 0.545 / ri.PER_BAY
    C = ri.prior_covariance(400, step, "low")
    # the variance is the spectrum's over the synthesised band (an independent quadrature)
    assert C[0, 0] == pytest.approx(spectra.band_std("low", spectra.BAND_M) ** 2, rel=1e-3)
    assert np.allclose(C, C.T)
    assert np.min(np.linalg.eigvalsh(C)) > -1e-9 * C[0, 0]
    # the covariance falls with distance (a process dominated by its long waves falls slowly)
    assert C[0, 0] > C[0, 50] > C[0, 300]


def test_per_candidate_rail_levels_in_one_batch_equal_separate_runs():
    cfg = make_config(None)
    x = _window(cfg)[:200]
    k = np.full(cfg.phases.model_sleepers, 60e6) * np.exp(0.1 * np.random.default_rng(0).standard_normal(45))
    nodes = np.linspace(x[0] - 1.0, x[-1] + 1.0, 40)
    rng = np.random.default_rng(1)
    levels = 1e-4 * rng.standard_normal((5, nodes.size))
    batch, _ = simulation.simulate_batch(np.repeat(k[None, :], 5, axis=0), x, cfg, None, (nodes, levels))
    for p in range(5):
        one, _ = simulation.simulate_batch(k[None, :], x, cfg, None, (nodes, levels[p]))
        assert np.allclose(batch[p], one[0], rtol=0, atol=1e-9 * np.max(np.abs(one)))


@pytest.mark.parametrize("vehicle", ["half_bogie", "bogie"])
def test_the_refined_response_matrix_is_the_model_s_response_to_a_level(vehicle):
    """A level on the nodes (zero behind the window) through the matrix equals the model's own run
    over that level: the response is linear in the level, and each node's column is a run."""
    cfg = make_config({"vehicle": {"model": vehicle}})
    x = _window(cfg)
    T = x.size - 1
    k = 60e6 * np.exp(0.15 * np.random.default_rng(2).standard_normal(cfg.phases.model_sleepers))
    rough = ri.build(x, np.ones(T), 1.0, 60e6, cfg, "low")
    fine = ri.refined(rough, k, x, None, np.ones(T), 1.0, cfg)
    assert fine.exact and fine.nodes[1] - fine.nodes[0] == pytest.approx(0.545 / ri.FINE_PER_BAY)
    ramp = np.clip((fine.nodes - x[0]) / 2.0, 0.0, 1.0)  # the level fades in: no step at the start
    level = ramp * (3e-4 * np.sin(fine.nodes / 1.7) + 1e-4 * np.sin(fine.nodes / 0.23))
    smooth, _ = simulation.simulate_batch(k[None, :], x, cfg)
    rough_run, _ = simulation.simulate_batch(k[None, :], x, cfg, None, (fine.nodes, level))
    want = rough_run[0] - smooth[0]
    got = fine.Gw @ level
    assert np.max(np.abs(got - want)) < 1e-6 * np.max(np.abs(want))
    # the impulse responses on uniform support are an approximation of it: within tens of percent
    lti = rough.Gw @ np.interp(rough.nodes, fine.nodes, level)
    assert np.sqrt(np.mean((lti - want) ** 2)) < 0.3 * np.sqrt(np.mean(want**2))


def _random_input(seed=3):
    rng = np.random.default_rng(seed)
    T, n = 120, 40
    Gw = rng.standard_normal((T, n)) * 30.0
    C0 = ri.prior_covariance(n, 0.2, "low") / ri.prior_covariance(1, 0.2, "low")[0, 0]  # unit variance
    w, V = np.linalg.eigh(C0)
    root = V * np.sqrt(np.maximum(w, 0))[None, :]
    A = Gw @ root
    P, sv, _ = np.linalg.svd(A, full_matrices=False)
    return ri.RandomInput(np.arange(n) * 0.2, Gw, C0, root, A, P, sv**2), rng


def test_the_whitening_is_the_inverse_of_the_covariance_s_lower_factor():
    rough, _ = _random_input()
    q, nu = 0.3, 1.7
    W = rough.whitening(q, nu)
    S = nu * np.eye(W.shape[0]) + q * rough.Gw @ rough.C0 @ rough.Gw.T
    assert np.allclose(W.T @ W, np.linalg.inv(S), rtol=1e-6, atol=1e-10)
    assert np.allclose(W, np.tril(W))  # the first rows see only the first samples (the smoother's)
    assert rough.whitening(0.0) is None


def test_the_amplitude_is_read_from_a_residual_and_smooth_rail_is_smooth():
    rough, rng = _random_input()
    S = 0.25 * rough.Gw @ rough.C0 @ rough.Gw.T + np.eye(rough.Gw.shape[0])
    L = np.linalg.cholesky(S)
    qs = [rough.estimate(L @ rng.standard_normal(S.shape[0]))[0] for _ in range(20)]
    assert 0.25 / 3 < float(np.median(qs)) < 0.25 * 3
    # white noise alone: smooth rail
    q, nu, gain, why = rough.estimate(rng.standard_normal(S.shape[0]))
    assert q == 0.0 and gain < ri.SIGNIFICANT and why == ""


def test_an_amplitude_the_data_cannot_tell_keeps_the_prior_with_a_reason():
    rough, rng = _random_input()
    quiet = ri.RandomInput(rough.nodes, rough.Gw * 1e-9, rough.C0, rough.root, rough.A * 1e-9, rough.P, rough.d * 1e-18)
    cfg = make_config({"track": {"irregularity_scale": 0.5}})
    level = RailLevel(cfg)
    sigma2 = 1.0
    q, nu, refit, note = level.after_fit(quiet, rng.standard_normal(rough.Gw.shape[0]), np.ones(rough.Gw.shape[0]),
                                         sigma2, 0.25)
    assert q == pytest.approx(0.25) and not refit
    assert "not estimated" in note and "below the noise" in note and "x0.5" in note


def test_the_level_s_posterior_recovers_a_level_the_data_determine():
    rough, rng = _random_input()
    truth = np.linalg.cholesky(rough.C0 + 1e-12 * np.eye(rough.C0.shape[0])) @ rng.standard_normal(rough.C0.shape[0])
    data = rough.Gw @ truth + 0.01 * rng.standard_normal(rough.Gw.shape[0])
    mean, cov = rough.posterior(data / 0.01 * 0.01, 1.0, 1e-4)
    sd = np.sqrt(np.diag(cov))
    assert np.sqrt(np.mean((mean - truth) ** 2)) < 0.05 * np.std(truth)
    assert np.mean(np.abs(mean - truth) <= 3 * sd) > 0.9


def test_the_track_s_irregularity_settings_are_checked():
    with pytest.raises(ConfigError, match="track.irregularity must be one of"):
        make_config({"track": {"irregularity": "bumpy"}})
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ConfigError, match="irregularity_scale"):
            make_config({"track": {"irregularity_scale": bad}})


def test_a_soft_spot_must_be_significant_under_its_sigma():
    k = np.full(41, 60e6)
    k[20] = 30e6
    assert [z[2] for z in soft_spot_zones(k, np.full(41, 3e6), 0.7)] == [20]
    assert soft_spot_zones(k, np.full(41, 20e6), 0.7) == []  # a 50 % dip inside 1.4 of its sigmas
    assert [z[2] for z in soft_spot_zones(k, None, 0.7)] == [20]  # no sigma: the ratio alone


def test_noise_abs_is_an_absolute_floor_and_bad_values_exit_2(tmp_path, capsys):
    cfg = make_config(None)
    prof = profiles.field_like(cfg.track, length_m=45.0, seed=7)
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 4, fidelity="inference", noise_abs=2e-3)
    assert np.std(d.measured_acc - d.clean_acc) == pytest.approx(2e-3, rel=0.1)
    for args in (["--noise", "0.03", "--noise-abs", "2e-3"], ["--noise-abs", "0"], ["--noise-abs=-1e-3"],
                 ["--noise-abs", "nan"]):
        try:
            code = main(["simulate", "--out", str(tmp_path / "x"), "--quiet", *args])
        except SystemExit as exc:
            code = exc.code
        assert code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "noise" in err[0] and "Traceback" not in err[0]


def test_replay_writes_the_loaded_level_every_quarter_metre_and_publishes_it(tmp_path):
    cfg = make_config(None)
    prof = profiles.field_like(cfg.track, length_m=40.0, seed=7)
    level = spectra.generate("low", float(prof.chainage[0]) - 2, float(prof.chainage[-1]) + 2, seed=1, scale=0.5)
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 5, fidelity="inference", irregularity=level,
                                     noise_abs=2e-3)
    bag = tmp_path / "bag"
    synthetic.write_bag(drive, prof, bag, cfg.integrator.dt)
    out = tmp_path / "out"
    # the phases' level, the one /tsma/geometry carries live (the run's: test_run_level.py)
    replay(bag, out, cfg.replace(geometry={"smoother": "phase"}), solver="sleepers", progress=False)
    with (out / "geometry.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and list(rows[0]) == ["chainage_m", "level_m", "stddev_m"]
    c = np.array([float(r["chainage_m"]) for r in rows])
    assert np.allclose(np.diff(c), 0.25) and np.allclose(c / 0.25, np.round(c / 0.25))
    z = np.array([float(r["level_m"]) for r in rows])
    sd = np.array([float(r["stddev_m"]) for r in rows])
    assert np.all(np.isfinite(z)) and np.all(sd > 0)
    # the phases read the rail as uneven, near the amplitude it was drawn with
    with (out / "phases.csv").open() as fh:
        reasons = [r["reason"] for r in csv.DictReader(fh)]
    amp = [float(r.split("rail level: x")[1].split(" ")[0]) for r in reasons if "rail level: x" in r]
    assert amp and 0.25 < float(np.median(amp)) < 1.0
    # the level follows the true loaded level (a short drive: a loose check; study 4.10 scores it)
    # the level has the truth's size and follows it (one pass stitched from phases loses the D1
    # band's long waves: study 4.10 scores it; a sign or a chainage error would fail this)
    truth = synthetic.loaded_level(prof, cfg, level, c, fidelity="inference")
    eb, tb = (spectra.band_passed(spectra.Irregularity(c, y)) for y in (z, truth))
    inner = (c > c[0] + 3.0) & (c < c[-1] - 3.0)
    assert 0.5 < np.std(eb[inner]) / np.std(tb[inner]) < 2.0
    assert np.corrcoef(eb[inner], tb[inner])[0, 1] > 0.3
    # stiffness.mcap carries /tsma/geometry with the documented layout, the last message all rows
    msgs = read_bag(out).topics["/tsma/geometry"]
    from tsma_ros.io.measurements import decoder

    m = decoder(msgs)(msgs.payloads[-1])
    assert [d.label for d in m.layout.dim] == ["point", "chainage_m,level_m,stddev_m"]
    assert m.layout.dim[0].size == len(rows) and len(m.data) == 3 * len(rows)
    assert np.allclose(np.asarray(m.data).reshape(-1, 3)[:, 0], c)


def test_smooth_rail_reads_smooth_and_the_fit_is_the_one_without_the_level(tmp_path):
    cfg = make_config(None)
    prof = profiles.field_like(cfg.track, length_m=40.0, seed=13)
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 6)
    bag = tmp_path / "bag"
    synthetic.write_bag(drive, prof, bag, cfg.integrator.dt)
    got = {}
    for mode in ("auto", "none"):
        out = tmp_path / mode
        replay(bag, out, cfg.replace(track={"irregularity": mode}), solver="sleepers", progress=False)
        got[mode] = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)["stiffness_n_per_m"]
        if mode == "auto":
            with (out / "phases.csv").open() as fh:
                assert all("smooth within what the data tell" in r["reason"] for r in csv.DictReader(fh))
            # on smooth rail the loaded level is the rail's static deflection on its support: the
            # soft sleepers' dips, measured in the D1 band
            g = np.genfromtxt(out / "geometry.csv", delimiter=",", names=True)
            truth = synthetic.loaded_level(prof, cfg, None, g["chainage_m"])
            eb, tb = (spectra.band_passed(spectra.Irregularity(g["chainage_m"], y)) for y in (g["level_m"], truth))
            inner = (g["chainage_m"] > g["chainage_m"][0] + 3.0) & (g["chainage_m"] < g["chainage_m"][-1] - 3.0)
            assert np.corrcoef(eb[inner], tb[inner])[0, 1] > 0.9
            assert np.std(eb[inner] - tb[inner]) < 0.35 * np.std(tb[inner])
        else:
            assert (out / "geometry.csv").read_text().strip() == "chainage_m,level_m,stddev_m"
    assert np.allclose(got["auto"], got["none"], rtol=1e-9)
    assert math.isfinite(float(got["auto"][0]))


def test_the_thin_svd_from_the_gram_matrix_is_the_svd():
    """irregularity.thin_svd: the squared singular values and the column space of numpy's SVD."""
    rng = np.random.default_rng(4)
    # a response-like matrix: decaying singular values over twelve decades, and exact zeros
    U, _ = np.linalg.qr(rng.standard_normal((360, 165)))
    V, _ = np.linalg.qr(rng.standard_normal((165, 165)))
    s = np.logspace(2, -10, 165)
    s[-20:] = 0.0
    A = (U * s) @ V.T
    P, d = ri.thin_svd(A)
    Pn, sv, _ = np.linalg.svd(A, full_matrices=False)
    assert abs(d.size - int(np.sum(sv**2 > 1e-10 * sv[0] ** 2))) <= 1  # the cut, up to the one at it
    k = int(np.sum(sv**2 > 1e-8 * sv[0] ** 2))
    np.testing.assert_allclose(d[:k], sv[:k] ** 2, rtol=1e-6)
    np.testing.assert_allclose(P.T @ P, np.eye(d.size), atol=1e-5)
    np.testing.assert_allclose(P[:, :k] @ P[:, :k].T, Pn[:, :k] @ Pn[:, :k].T, atol=1e-6)


def test_the_live_level_takes_the_load_the_train_measured(tmp_path):
    """/vehicle/load in the bag: the stepper's level smoother (what /tsma/geometry carries) takes
    it as its load's prior, as the whole run's does; without it, the vehicle's own 3 %."""
    cfg = make_config(None)
    prof = profiles.field_like(cfg.track, length_m=40.0, seed=7)
    level = spectra.generate("low", float(prof.chainage[0]) - 2, float(prof.chainage[-1]) + 2, seed=1, scale=0.5)
    heavy = cfg.replace(vehicle={"mc": 1.15 * cfg.vehicle.mc})
    drive = synthetic.simulate_drive(prof, heavy, 120.0, 0.0, 5, fidelity="inference", irregularity=level,
                                     noise_abs=2e-3)
    notes = {}
    for name, load in (("measured", (1.15 * cfg.vehicle.mc, 0.01 * 1.15 * cfg.vehicle.mc)), ("none", None)):
        bag = tmp_path / f"bag-{name}"
        synthetic.write_bag(drive, prof, bag, cfg.integrator.dt, measured_load=load)
        s = replay(bag, tmp_path / f"out-{name}", cfg.replace(geometry={"smoother": "lag"}), solver="ce",
                   progress=False)
        notes[name] = [n for n in s.geometry_notes if "the carriage's load" in n]
    assert notes["measured"] and all("the carriage's load +15 +- 1 %" in n for n in notes["measured"]), notes
    assert notes["none"] and all("+- 3 %" in n for n in notes["none"]), notes


def test_one_pass_over_uneven_rail_gives_the_lines_level_its_prior_sigma(tmp_path):
    """One pass over uneven rail does not tell the line's support level: on a line at 40 MN/m (the
    prior's 60, ce.D_std over ce.D_mean 33 %) the sleepers solver stays near 60, and its sigma must
    say so (study 4.10: before the line's level was in it, +-2 sigma held 47 % of such a line)."""
    from tsma_ros.inference.solve_sleepers import LEVEL_PRIOR

    cfg = make_config(None)
    prof = profiles.field_like(cfg.track, length_m=45.0, seed=7, mean=40.0e6)
    level = spectra.generate("low", float(prof.chainage[0]) - 2, float(prof.chainage[-1]) + 2, seed=1, scale=0.5)
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 5, fidelity="inference", irregularity=level,
                                     noise_abs=2e-3)
    synthetic.write_bag(drive, prof, tmp_path / "bag", cfg.integrator.dt)
    replay(tmp_path / "bag", tmp_path / "out", cfg, solver="sleepers", progress=False)
    d = np.genfromtxt(tmp_path / "out" / "profile.csv", delimiter=",", names=True)
    k, sd = d["stiffness_n_per_m"], d["stddev_n_per_m"]
    kt = np.interp(d["chainage_m"], prof.chainage, prof.stiffness)
    assert np.median(k) > 1.2 * np.median(kt)  # the prior's level, as the data cannot move it
    assert np.all(sd / k >= LEVEL_PRIOR)
    assert np.mean(np.abs(k - kt) <= 2 * sd) >= 0.85


def test_a_load_message_that_is_no_load_is_said_once_and_the_replay_goes_on(tmp_path, capsys):
    """/vehicle/load with a mass of zero: one warning line, the vehicle's own load prior, and
    the replay's results as without the message."""
    cfg = make_config(None)
    prof = profiles.field_like(cfg.track, length_m=40.0, seed=7)
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 5, fidelity="inference")
    synthetic.write_bag(drive, prof, tmp_path / "bag", cfg.integrator.dt, measured_load=(0.0, 10.0))
    s = replay(tmp_path / "bag", tmp_path / "out", cfg, solver="ce", progress=False)
    err = capsys.readouterr().err
    said = [line for line in err.splitlines() if "/vehicle/load" in line]
    assert len(said) == 1 and "the load is not used" in said[0] and "Traceback" not in err, err
    assert s.inferred == s.phases > 0
