"""The run's support solved along the whole run on smooth rail (trackmap/run_support.py), against the
converged truth: what `tsma replay --solver sleepers` writes to profile.csv, against the phases'."""

import csv

import numpy as np
import pytest

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.inference import metrics
from tsma_ros.trackmap.run_support import RunSupport


def _profile(out):
    d = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
    return d["chainage_m"], d["stiffness_n_per_m"], d["stddev_n_per_m"]


@pytest.fixture(scope="module")
def smooth_pass(tmp_path_factory):
    """field-like-7 on smooth rail, the drive started 6 m on (study 4.2c's worst start for the
    phases), converged truth, 3 % noise, 120 km/h; once as it is and once with the odometry 0.2 m
    and 2 per mille off; replayed with the run's solve (the default) and with the phases alone."""
    from tsma_ros.replay import replay

    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=75.0, seed=7)
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 1000, start_m=synthetic.default_range(prof)[0] + 6.0)
    work = tmp_path_factory.mktemp("run_support")
    synthetic.write_bag(d, prof, work / "bag", cfg.integrator.dt)
    synthetic.write_bag(d, prof, work / "bag-odo", cfg.integrator.dt, odometry=(0.2, 1.002))
    run = replay(work / "bag", work / "run", cfg, solver="sleepers", progress=False)
    phases = replay(work / "bag", work / "phases", cfg.replace(sleepers={"smoother": "phase"}), solver="sleepers",
                    progress=False)
    odo = replay(work / "bag-odo", work / "odo", cfg, solver="sleepers", progress=False)
    return prof, work, run, phases, odo, d


def test_the_runs_support_does_not_drift_as_the_phases_do(smooth_pass) -> None:
    prof, work, run, phases, _, _ = smooth_pass
    c, k, sd = _profile(work / "run")
    cp, kp, _ = _profile(work / "phases")
    assert np.array_equal(c, cp)  # the same sleepers, each solved again
    kt = np.interp(c, prof.chainage, prof.stiffness)
    err, err_phases = metrics.relative_rms(kt, k), metrics.relative_rms(kt, kp)
    # study 4.14: 1.16 % against the phases' 9.35 % (their level drifted +15 % by 45 m)
    assert err <= 0.025 and err <= 0.4 * err_phases
    assert run.rel_rms == pytest.approx(err)  # the summary scores what profile.csv holds
    inside = np.mean(np.abs(k - kt) <= sd)
    assert 0.4 <= inside <= 0.9  # study 4.14: 77 %
    assert any("solved along the run" in n for n in run.profile_notes) and not phases.profile_notes
    assert run.run_solve_s > 0 and run.wall_s < run.run_solve_s  # the run's solve is not the train's time


def test_stiffness_mcap_keeps_what_the_train_published(smooth_pass) -> None:
    _, work, _, _, _, _ = smooth_pass
    _, kp, _ = _profile(work / "phases")
    from rosbags.highlevel import AnyReader

    with AnyReader([work / "run"]) as r:  # an independent reader
        conns = [c for c in r.connections if c.topic == "/tsma/profile"]
        last = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)][-1]
    k_live = np.asarray(last.data).reshape(-1, 3)[:, 1]
    np.testing.assert_allclose(k_live, kp, rtol=1e-6)


def test_the_odometrys_offset_and_scale_are_the_runs_own_unknowns(smooth_pass) -> None:
    import re

    prof, work, _, _, odo, drive = smooth_pass
    c, k, _ = _profile(work / "odo")
    # the odometry reads (c - 0.2) / 1.002, under half a sleeper off at the start: the grid the
    # sleepers are named on is the truth's (as the phases name them)
    kt = np.interp(c, prof.chainage, prof.stiffness)
    assert metrics.relative_rms(kt, k) <= 0.03  # study 4.14: 2.18 % (the phases 9.17 %)
    note = [n for n in odo.profile_notes if "solved along the run" in n][0]
    got = re.search(r"the sleeper grid ([-+]\d+) mm and ([-+][\d.]+) per mille", note)
    x0 = (float(drive.chainage[0]) - 0.2) / 1.002  # the odometry's first reading
    assert float(got[1]) / 1e3 == pytest.approx(0.2 + 0.002 * x0, abs=0.015)
    assert float(got[2]) == pytest.approx(2.0, abs=0.3)


def test_each_profile_row_takes_its_nearest_sleeper() -> None:
    rs = RunSupport(np.array([0.0, 0.545, 1.09]), np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]),
                    0.0, 1.0, 0.0, 1.0, [])
    k, sd, found = rs.at(np.array([0.004, 0.54, 1.2, 2.0, -0.5]))
    assert list(found) == [True, True, True, False, False]
    np.testing.assert_array_equal(k[:3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(sd[:3], [0.1, 0.2, 0.3])
    assert np.isnan(k[3:]).all()


def test_profile_csv_is_rewritten_whole_with_its_columns(smooth_pass) -> None:
    _, work, _, _, _, _ = smooth_pass
    with open(work / "run" / "profile.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["chainage_m", "stiffness_n_per_m", "stddev_n_per_m", "substructure_n_per_m"]
    assert all(len(r) == 4 for r in rows[1:])
    assert not list((work / "run").glob(".*.tmp"))


def test_the_smoothing_priors_gradient_and_precision_are_its_costs() -> None:
    """joint.SmoothSupportPrior: its gradient (half the cost's derivative, the solve's convention)
    against finite differences of its cost, and its band against the Huber weights' D^T W D."""
    from tsma_ros.trackmap import joint

    frame = joint.Frame(0.0, 0.545, 0, 12, 0, 0, 5, 1000.0)
    rng = np.random.default_rng(3)
    lnk = np.log(60e6) + 0.01 * rng.standard_normal(12)
    lnk[6] -= 1.4  # a hanging sleeper: beyond the corner, penalised linearly
    pr = joint.SmoothSupportPrior(frame, 1.0, np.zeros((1, 0)), 60e6, 0.25, 0.05, 0.05, lnk)
    r = np.zeros(0)
    g, _, cost = pr.terms(lnk, r, 0.0)
    h = 1e-6
    fd = np.array([(pr.terms(lnk + h * e, r, 0.0)[2] - pr.terms(lnk - h * e, r, 0.0)[2]) / (4 * h)
                   for e in np.eye(12)])
    np.testing.assert_allclose(g[:12], fd, rtol=1e-5, atol=1e-3)
    pos = np.arange(12)
    ab, dd = np.zeros((2, 12)), np.zeros(12)
    pr.add(ab, dd, pos)
    d = np.abs(np.diff(lnk))
    w = np.minimum(1.0, 0.05 / d) / 0.05**2
    D = np.diff(np.eye(12), axis=0)
    want = D.T @ np.diag(w) @ D + np.eye(12) / joint.LNK_PRIOR**2
    np.testing.assert_allclose(ab[0], np.diag(want), rtol=1e-12)
    np.testing.assert_allclose(ab[1, :11], np.diag(want, -1), rtol=1e-12)
    assert w[5] < 0.1 * w[0] and w[6] < 0.1 * w[0]  # the hanging sleeper's edges weigh a twenty-eighth


def test_a_long_run_is_solved_in_overlapping_windows_that_give_each_sleeper_once() -> None:
    from tsma_ros.trackmap import run_support
    from tsma_ros.trackmap.passdata import PassData, Run

    x = np.arange(0.0, 400.0, 0.0333)
    pd = PassData({}, 1e-3, [Run(0, 1e-3, x, np.zeros(x.size), np.ones(x.size, bool))])
    parts = run_support.windows(pd)
    assert len(parts) == 2  # 360 m of cores in windows of about 150 m
    edges = [(lo, hi) for lo, hi, _ in parts]
    assert edges[0][0] == -np.inf and edges[-1][1] == np.inf and edges[0][1] == edges[1][0]
    for lo, hi, part in parts:  # each part's data reach OVERLAP_M beyond the sleepers it gives
        c = part.runs[0].chainage
        assert c[0] <= max(lo - run_support.OVERLAP_M, x[0]) + 0.05
        assert c[-1] >= min(hi + run_support.OVERLAP_M, x[-1]) - 0.05
    short = PassData({}, 1e-3, [Run(0, 1e-3, x[:3000], np.zeros(3000), np.ones(3000, bool))])
    assert [(lo, hi) for lo, hi, _ in run_support.windows(short)] == [(-np.inf, np.inf)]


def test_a_rail_not_smooth_enough_keeps_the_phases_profile(tmp_path) -> None:
    """The low spectrum x0.05 under a 2e-3 m/s^2 sensor floor: the phases take the rail for
    smooth, but the rail held smooth leaves 13.6 noise variances along the run (its support 11.9 %
    off, +-1 sigma 17 %): profile.csv stays the phases', and the summary says why."""
    from tsma_ros.model import irregularity as irr
    from tsma_ros.replay import replay

    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=75.0, seed=7)
    level = irr.generate("low", float(prof.chainage[0]) - 4.0, float(prof.chainage[-1]) + 4.0, seed=1, scale=0.05)
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 1000, irregularity=level, noise_abs=2e-3)
    synthetic.write_bag(d, prof, tmp_path / "bag", cfg.integrator.dt)
    s = replay(tmp_path / "bag", tmp_path / "run", cfg, solver="sleepers", progress=False)
    assert any("not smooth enough" in n for n in s.profile_notes), s.profile_notes
    # the phases' profile, as the train published it (stiffness.mcap: the test above shows it is
    # what a replay with `sleepers.smoother: phase` writes)
    from mcap_ros2.reader import read_ros2_messages

    last = [m.ros_msg for m in read_ros2_messages(str(tmp_path / "run" / "stiffness.mcap"),
                                                  topics=["/tsma/profile"])][-1]
    published = np.asarray(last.data).reshape(-1, 3)
    c, k, sd = _profile(tmp_path / "run")
    np.testing.assert_allclose(c, published[:, 0], atol=5e-4)  # profile.csv: to the millimetre
    np.testing.assert_allclose(np.column_stack([k, sd]), published[:, 1:], rtol=1e-6)
