"""Rail irregularity profiles (issue 15, simulation side): the German spectra reproduced, files read
with their bad input refused."""

import math

import numpy as np
import pytest

from tsma_ros.model import irregularity as irr


def test_the_low_spectrum_has_the_d1_level_of_a_line_in_service():
    assert irr.band_std("low") == pytest.approx(0.98e-3, rel=0.02)
    assert irr.band_std("high") == pytest.approx(1.61e-3, rel=0.02)


def test_a_generated_profile_has_the_spectrum_it_was_drawn_from():
    """Welch estimate of 30 profiles of 2 km against the analytic one-sided PSD, in the band."""
    from scipy.signal import welch

    est, f = [], None
    for seed in range(30):
        p = irr.generate("low", 0.0, 2000.0, seed=seed, dx=0.05)
        f, s = welch(p.level, fs=1 / 0.05, nperseg=4096)  # cycles/m, m^2/(cycles/m), one-sided
        est.append(s)
    s = np.mean(est, axis=0) / (2 * math.pi)  # per rad/m
    w = 2 * math.pi * f
    band = (w > 2 * math.pi / 20.0) & (w < 2 * math.pi / 0.5)
    ratio = s[band] / irr.psd(w[band], "low")
    assert np.all(np.abs(ratio - 1) < 0.25), ratio.min()
    d1 = np.std([irr.band_passed(irr.generate("low", 0.0, 1000.0, seed=s)).std() for s in range(10)])
    assert d1 < 0.3e-3
    good = irr.generate("good", 0.0, 1000.0, seed=3)
    low = irr.generate("low", 0.0, 1000.0, seed=3)
    assert np.allclose(good.level, 0.5 * low.level)  # half amplitude, the same realisation
    assert irr.generate("none", 0.0, 100.0).at(np.array([5.0]))[0] == 0.0


def test_a_profile_file_is_read_and_bad_ones_are_refused(tmp_path):
    good = tmp_path / "g.csv"
    good.write_text("chainage_m,level_m\n0,0.001\n1,-0.002\n2,0.0\n")
    p = irr.read_csv(good)
    assert p.at(np.array([0.5, 5.0])) == pytest.approx([-0.0005, 0.0])
    for text, words in (("chainage_m,z\n0,1\n1,2\n", "missing column"),
                        ("chainage_m,level_m\n0,nan\n1,2\n", "NaN"),
                        ("chainage_m,level_m\n0,1\n2,2\n1,3\n", "not strictly increasing"),
                        ("chainage_m,level_m\n0,1\n0,2\n", "duplicated"),
                        ("chainage_m,level_m\n0,x\n", "not a number")):
        bad = tmp_path / "b.csv"
        bad.write_text(text)
        with pytest.raises(irr.IrregularityError, match=words):
            irr.read_csv(bad)
    with pytest.raises(irr.IrregularityError, match="unknown irregularity"):
        irr.resolve("bumpy", 0.0, 10.0)

# -- the model: the wheels ride on the rail top's irregularity --------------------------------

from tsma_ros.config import make_config  # noqa: E402
from tsma_ros.model import reference, simulation  # noqa: E402


def _wavy(n_points=400, length=40.0, amp=1e-3, seed=2):
    x = np.linspace(0.0, length, n_points)
    rng = np.random.default_rng(seed)
    y = amp * (np.sin(2 * np.pi * x / 6.0 + 1.0) + 0.3 * rng.standard_normal(n_points))
    return x, y


@pytest.mark.parametrize("model", ["half_bogie", "bogie"])
def test_kernel_with_irregularity_matches_the_dense_reference(model):
    cfg = make_config({"vehicle": {"model": model, "wheelbase": 2.5, "sensor_x": 1.25}})
    k = 60e6 + 10e6 * np.sin(np.arange(45) / 4.0)
    x = simulation.constant_speed_positions(16 * 0.545, 33.3, 150, cfg.integrator.dt)
    irr_xy = _wavy()
    a_ref, st_ref = reference.simulate(k, x, cfg, irregularity=irr_xy)
    run = simulation.simulate(k, x, cfg, irregularity=irr_xy)
    smooth = simulation.simulate(k, x, cfg)
    assert np.max(np.abs(run.bogie_acc - smooth.bogie_acc)) > 0.1 * np.max(np.abs(smooth.bogie_acc))
    assert np.max(np.abs(run.bogie_acc - a_ref)) < 1e-7 * np.max(np.abs(a_ref))
    assert np.max(np.abs(run.state[0] - st_ref[0])) < 1e-8 * np.max(np.abs(st_ref[0]))
    # the lanes of a batch (16 candidates) and a single run agree
    K = np.repeat(k[None, :], 16, axis=0)
    acc, _ = simulation.simulate_batch(K, x, cfg, irregularity=irr_xy)
    assert np.max(np.abs(acc - run.bogie_acc[None, :])) < 1e-9 * np.max(np.abs(run.bogie_acc))


def test_the_bogie_frame_follows_a_long_wave_as_its_suspension_says():
    """On near-rigid track a sinusoidal rail level r = A sin(Omega x) at speed v moves the wheelset
    with it; the frame then answers as a two-mass system (carriage on the secondary, frame on the
    primary) driven through the primary: against that steady state, analytic, within 2 %."""
    cfg = make_config()
    vh = cfg.vehicle
    lam, v, A = 6.0, 12.0, 1e-3
    w = 2 * np.pi * v / lam
    n = 200
    k = np.full(n, 5e9)
    T = 8000
    x = simulation.constant_speed_positions(20 * 0.545, v, T, cfg.integrator.dt)
    xi = np.linspace(0.0, n * 0.545, 20000)
    run = simulation.simulate(k, x, cfg, irregularity=(xi, A * np.sin(2 * np.pi * xi / lam)))
    t = np.arange(1, T + 1) * cfg.integrator.dt
    late = t > 4.0  # the transients (damping ratios 0.3-0.7) have died out
    basis = np.stack([np.sin(w * t[late]), np.cos(w * t[late])], axis=1)
    coef, *_ = np.linalg.lstsq(basis, run.bogie_acc[late], rcond=None)
    got = complex(coef[0], coef[1])  # acc ~ Re(got' e^{i w t}) written as sin/cos amplitudes
    M = np.diag([vh.mc, vh.mb])
    K = np.array([[vh.ks, -vh.ks], [-vh.ks, vh.ks + vh.kp]])
    C = np.array([[vh.cs, -vh.cs], [-vh.cs, vh.cs + vh.cp]])
    Z = np.linalg.solve(-w**2 * M + 1j * w * C + K, np.array([0.0, vh.kp + 1j * w * vh.cp]))
    # wheel z = A sin(w t + phi0) with phi0 from where the wheel starts; the frame's acceleration
    # is -w^2 Z_b times it: compare amplitudes, and the phase against the wheel's own
    want_amp = w**2 * abs(Z[1]) * A
    assert abs(got) == pytest.approx(want_amp, rel=0.02)
    phase_wheel = 2 * np.pi * x[0] / lam  # r(x(t)) = A sin(w t + phase_wheel) (x(t) = x0 + v t)
    # sin/cos coefficients of -w^2 A |Z| sin(w t + phase_wheel + arg Z)
    ang = phase_wheel + np.angle(Z[1])
    want = -want_amp * complex(np.cos(ang), np.sin(ang))
    assert abs(got - want) < 0.03 * want_amp


def test_simulate_writes_the_true_geometry_and_refuses_a_bad_file(tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    from tsma_ros.cli import main

    bag = tmp_path / "rough"
    assert main(["simulate", "--profile", "field-like-3", "--length-m", "60", "--irregularity", "low",
                 "--irregularity-seed", "3", "--out", str(bag), "--quiet"]) == 0
    assert "rail irregularity low (D1 std" in capsys.readouterr().out
    with AnyReader([bag]) as r:
        (con,) = [c for c in r.connections if c.topic == "/tsma/true_geometry"]
        (_, _, raw), = list(r.messages(connections=[con]))
        msg = r.deserialize(raw, con.msgtype)
    assert [d.label for d in msg.layout.dim] == ["point", "chainage_m,level_m"]
    rows = np.asarray(msg.data).reshape(msg.layout.dim[0].size, 2)
    assert np.all(np.diff(rows[:, 0]) > 0) and 0.5e-3 < irr.band_passed(irr.Irregularity(*rows.T)).std() < 2e-3
    # the same drive on smooth rail is another signal; a replay reads the rough bag as any other
    smooth = tmp_path / "smooth"
    assert main(["simulate", "--profile", "field-like-3", "--length-m", "60", "--out", str(smooth), "--quiet"]) == 0
    from tsma_ros.io import bag_reader, measurements

    a = measurements.runs_from_bag(bag_reader.read_bag(bag), "/bogie/imu", "/odom", None)[0]
    b = measurements.runs_from_bag(bag_reader.read_bag(smooth), "/bogie/imu", "/odom", None)[0]
    assert a.imu_fz.size == b.imu_fz.size and np.std(a.imu_fz - b.imu_fz) > np.std(b.imu_fz - 9.81)
    bad = tmp_path / "bad.csv"
    bad.write_text("chainage_m,level_m\n0,0\n0,1\n")
    code = main(["simulate", "--profile", "field-like-3", "--length-m", "60", "--irregularity", str(bad),
                 "--out", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "not strictly increasing" in err[0]
