"""Vehicle self-calibration (issue 18): the normal equations, the recovery of a loaded carriage from
matched-model passes, the command line, the provenance and the drift monitor."""

import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import dip_profile

from tsma_ros import calibrate as cal_cmd
from tsma_ros import synthetic
from tsma_ros.cli import main
from tsma_ros.config import CALIBRATED, ConfigError, calibration_sections, load_config, make_config, vehicle_section
from tsma_ros.inference import calibration
from tsma_ros.inference.calibration import DriftMonitor, VehicleEvidence
from tsma_ros.pipeline import Pipeline
from tsma_ros.replay import load

M = len(CALIBRATED)  # the vehicle's properties and the two-layer track's pad and sleeper mass
LOADED = 1.08  # the carriage 8 % heavier than Table 1 (passengers)


def _linear_evidence(theta_star: np.ndarray, seed: int = 0) -> tuple[VehicleEvidence, list[np.ndarray]]:
    """Evidence of a linear model r = J (theta - theta*) + noise, as 20 phases of 50 samples."""
    rng = np.random.default_rng(seed)
    total, scores = VehicleEvidence.zero(), []
    for _ in range(20):
        J = rng.standard_normal((50, M + 1)) * 3.0
        r = J[:, :M] @ (-theta_star) + rng.standard_normal(50)
        ev = VehicleEvidence(J.T @ J, J.T @ r, float(r @ r), 50.0)
        total = total + ev
        scores.append(ev.b)
    return total, [np.array(scores)]


def test_step_solves_a_linear_problem_and_its_std_is_the_spread():
    theta_star = np.zeros(M)
    theta_star[[0, 3]] = [0.05, -0.04]
    free = [0, 3, 6]
    ests = []
    for seed in range(40):
        ev, scores = _linear_evidence(theta_star, seed)
        st = calibration.step(ev, np.zeros(M), free, prior_std=10.0, model_error=0.0, max_step=1.0, scores=scores)
        ests.append(st.delta[free])
    ests = np.array(ests)
    # unbiased, and the std published at the solution (the sandwich from the phases' scores there)
    # is the scatter over noise realisations, within 30 %
    ev, scores = _linear_evidence(np.zeros(M), 99)
    st = calibration.step(ev, np.zeros(M), free, prior_std=10.0, model_error=0.0, max_step=1.0, scores=scores)
    assert np.allclose(ests.mean(axis=0), theta_star[free], atol=3 * st.std[free].max() / math.sqrt(40))
    assert np.allclose(ests.std(axis=0), st.std[free], rtol=0.3)
    fixed = [i for i in range(M) if i not in free]
    assert np.all(st.delta[fixed] == 0) and np.all(np.isnan(st.std[fixed]))


def test_a_parameter_the_data_do_not_see_stays_at_its_prior():
    ev, _ = _linear_evidence(np.zeros(M))
    ev.A[:, 2] = ev.A[2, :] = 0.0  # nothing depends on it
    ev.b[2] = 0.0
    st = calibration.step(ev, np.zeros(M), [0, 2], prior_std=0.1, model_error=0.0)
    assert st.delta[2] == 0.0 and st.std[2] == pytest.approx(0.1)
    assert calibration.identification(st.std[2], 0.1) == "not identified"
    assert calibration.identification(st.std[0], 0.1) == "identified"


@pytest.fixture(scope="module")
def loaded_passes(tmp_path_factory):
    """Two short passes of a loaded vehicle, simulated with the inference model itself (so only the
    vehicle is wrong when Table 1 is assumed), at 100 and 130 km/h."""
    d = tmp_path_factory.mktemp("cal")
    truth = make_config().replace(vehicle={"mc": 13_400.0 * LOADED})
    bags = []
    for i, v in enumerate((100.0, 130.0)):
        prof = dip_profile(n=90, centre=45.0 + 3 * i)
        drive = synthetic.simulate_drive(prof, truth, v, 0.03, 10 + i, fidelity="inference")
        bag = d / f"pass{i}"
        synthetic.write_bag(drive, prof, bag, truth.integrator.dt, vehicle_id="unit-7")
        bags.append(str(bag))
    return d, bags, truth


def test_phase_evidence_gradient_matches_the_objective(loaded_passes):
    """The evidence's gradient J_theta^T r is half the derivative of the first phase's objective
    (misfit plus the sleepers' regulariser, re-fitted) in ln mc: the envelope theorem, checked
    against finite differences of whole re-fits."""
    _, bags, _ = loaded_passes
    # the sleeper grid held (as the calibration holds each pass's): re-estimated in every re-fit, it
    # would move with mc through the ripple's phase on a two-layer track, which the evidence leaves out
    base = cal_cmd.calibration_config(make_config({"phases": {"sleeper_phase": False}}))

    def first_phase(cfg):
        _, runs = load(bags[0], cfg, "/bogie/imu", "/odom")
        pipe = Pipeline(cfg, None, solver="sleepers", keep_results=False, collect_vehicle=True)
        r = pipe.run(pipe.ready(runs[0]), runs[0])
        return r.vehicle_evidence

    ev = first_phase(base)
    h = 0.01
    up = first_phase(base.replace(vehicle={"mc": 13_400.0 * math.exp(h)})).objective
    down = first_phase(base.replace(vehicle={"mc": 13_400.0 * math.exp(-h)})).objective
    fd = (up - down) / (2 * h)
    assert fd == pytest.approx(2 * ev.b[0], rel=0.15)
    curvature = (up - 2 * ev.objective + down) / h**2
    assert curvature == pytest.approx(2 * ev.A[0, 0], rel=0.3)


# the passes' odometry knows the sleepers (a train that counts them); the grid found from the
# ripple costs the calibration more: measured +2.6 % (sigma 2.3 %) against -0.2 % on these passes
KNOWN_GRID = {"phases": {"sleeper_phase": False}}


@pytest.fixture(scope="module")
def known_grid_fit(loaded_passes):
    """The carriage's mass calibrated from the two passes with their sleeper grid known: the
    calibration the two tests below read (the command test through the command line)."""
    _, bags, _ = loaded_passes
    return cal_cmd.calibrate(bags, make_config(KNOWN_GRID), free=("mc",), workers=1, progress=False)


def test_calibration_recovers_the_loaded_carriage(loaded_passes, known_grid_fit):
    _, bags, truth = loaded_passes
    res = known_grid_fit
    est, sd = res.value["mc"], res.std["mc"]
    assert abs(est - truth.vehicle.mc) <= 2 * sd, (est, sd)
    assert abs(est / truth.vehicle.mc - 1) < 0.015  # 8 % off before
    assert res.status["mc"] == "identified" and res.status["kp"].startswith("fixed")
    # with each pass's grid found from the ripple (held, and eliminated as a nuisance): within 2 sigma
    found = cal_cmd.calibrate(bags, make_config(), free=("mc",), workers=1, progress=False)
    assert abs(found.value["mc"] - truth.vehicle.mc) <= 2 * found.std["mc"], (found.value["mc"], found.std["mc"])


def test_calibrate_command_writes_a_config_that_replay_takes(loaded_passes, known_grid_fit, capsys, monkeypatch):
    d, bags, truth = loaded_passes
    out = d / "vehicle.yaml"
    start = d / "start.yaml"
    start.write_text(yaml.safe_dump(KNOWN_GRID))
    asked = []

    def calibrate(b, cfg, **kw):  # the calibration the fixture made of the same passes and settings
        asked.append((list(b), cfg, kw["free"], kw["prior_std"]))
        return known_grid_fit

    monkeypatch.setattr(cal_cmd, "calibrate", calibrate)
    assert main(["calibrate", *bags, "--out", str(out), "--free", "mc", "--workers", "1", "--quiet",
                 "--config", str(start)]) == 0
    assert asked == [(list(bags), make_config(KNOWN_GRID), ("mc",), 0.10)]
    line = capsys.readouterr().out
    assert "mc +" in line and "calibrated calibration-" in line
    text = out.read_text()
    doc = yaml.safe_load(text)
    assert set(doc) == {"vehicle"}
    cfg = load_config(out)  # as replay --config and batch --config take it
    assert abs(cfg.vehicle.mc / truth.vehicle.mc - 1) < 0.015
    assert cfg.vehicle.calibration.startswith("calibration-")
    assert vehicle_section(out)["mc"] == cfg.vehicle.mc  # the node's vehicle_file
    mc_line = next(s for s in text.splitlines() if s.strip().startswith("mc:"))
    assert "std" in mc_line and "2 passes" in mc_line and "identified" in mc_line
    # the replay records which calibration it used
    rep = d / "rep"
    assert main(["replay", bags[0], "--out", str(rep), "--solver", "sleepers", "--config", str(out),
                 "--quiet"]) == 0
    rows = (rep / "phases.csv").read_text().splitlines()
    assert rows[0].endswith(",vehicle_calibration") and rows[1].endswith("," + cfg.vehicle.calibration)


def test_calibrate_bad_input(loaded_passes, tmp_path, capsys):
    _, bags, _ = loaded_passes
    other = tmp_path / "other"
    prof = dip_profile(n=60)
    cfg = make_config()
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 3, fidelity="inference")
    synthetic.write_bag(drive, prof, other, cfg.integrator.dt, vehicle_id="unit-9")
    for args, words in (([bags[0], str(other)], "different vehicles (unit-7, unit-9)"),
                        ([bags[0], "--free", "mc,wheel"], "'wheel' is not a vehicle property"),
                        ([str(tmp_path / "nowhere")], "no bag at"),
                        ([bags[0], "--prior-std", "2"], "--prior-std")):
        code = main(["calibrate", *args, "--out", str(tmp_path / "v.yaml"), "--quiet"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and words in err[0], err
    with pytest.raises(ConfigError, match="no 'vehicle' section"):
        bad = tmp_path / "bad.yaml"
        bad.write_text("track:\n  E: 2.0e11\n")
        vehicle_section(bad)


def test_mixed_vehicles_are_accepted_when_meant(loaded_passes, tmp_path, monkeypatch):
    """--mixed lets bags of two vehicle ids through to the calibration (here: the same bag under
    another id); the calibration itself is the other tests' (a run of it here took 47 s of CI)."""
    _, bags, _ = loaded_passes
    import shutil

    twin = tmp_path / "twin"
    shutil.copytree(bags[0], twin)
    meta = twin / "metadata.yaml"
    meta.write_text(meta.read_text().replace("unit-7", "unit-8"))
    assert cal_cmd.vehicle_id(twin) == "unit-8"
    given = []

    class Reached(Exception):
        pass

    def calibrate(b, *a, **k):
        given.append(list(b))
        raise Reached

    monkeypatch.setattr(cal_cmd, "calibrate", calibrate)
    argv = ["calibrate", bags[0], str(twin), "--free", "mc", "--workers", "1", "--quiet",
            "--out", str(tmp_path / "v.yaml")]
    assert main(argv) == 2 and not given  # refused before any work without --mixed
    with pytest.raises(Reached):
        main(argv + ["--mixed"])
    assert given == [[str(bags[0]), str(twin)]]


def test_store_migrates_version_1_with_unknown_calibration(tmp_path):
    from tsma_ros.trackmap import store

    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
    for s in store._SCHEMA_V1.split(";"):
        if s.strip():
            con.execute(s)
    con.execute("INSERT INTO meta VALUES ('schema_version', '1')")
    con.execute("INSERT INTO passes (track_id, source_hash, source, vehicle_id, start_utc, solver, config_hash, "
                "software, fused, ingested_utc) VALUES ('T', 'h', 's', 'v', '2026-01-01T00:00:00+00:00', "
                "'sleepers', 'c', 'x', 1, '2026-01-01T00:00:00+00:00')")
    con.commit()
    con.close()
    s = store.MapStore(db)
    (p,) = s.passes("T")
    assert p.vehicle_calibration == "unknown"
    version = s.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0]
    assert version == str(store.SCHEMA_VERSION)
    s.close()


def test_drift_monitor_says_recalibrate_only_for_a_drifted_vehicle():
    rng = np.random.default_rng(1)

    def monitor(offset: np.ndarray) -> dict:
        mon = DriftMonitor(window=30)
        for _ in range(30):
            # about the sensitivity of the real phases: a 1 % change moves each sample by 0.05 noise stds
            J = 5.0 * rng.standard_normal((200, M + 1))
            r = -J[:, :M] @ offset + rng.standard_normal(200)
            mon.add(float(r @ r), 200.0, VehicleEvidence(J.T @ J, J.T @ r, float(r @ r), 200.0))
        return mon.state()

    ok = monitor(np.zeros(M))
    assert not ok["recalibrate"] and ok["predicted_gain"] < 0.01
    off = np.zeros(M)
    off[0] = 0.06  # the model's carriage 6 % lighter than the vehicle's: recalibration would add 6 %
    drifted = monitor(off)
    assert drifted["recalibrate"] and "recalibrate" in drifted["message"]
    assert drifted["change"]["mc"] == pytest.approx(math.expm1(0.06), abs=0.01)
    # no evidence (a template solver): nothing is claimed
    mon = DriftMonitor()
    for _ in range(10):
        mon.add(30.0, 1.0, None)
    st = mon.state()
    assert not st["recalibrate"] and "sleepers solver" in st["message"]


def test_node_parameters_include_vehicle_file():
    from tsma_ros.params import node_params

    names = {p.name for p in node_params()}
    assert "vehicle_file" in names and "vehicle.calibration" in names
    assert Path(__file__).parent.joinpath("..", "config", "tsma.yaml").resolve().read_text().count("vehicle_file") == 1


def test_what_the_passes_cannot_tell_is_left_as_it_was(loaded_passes, tmp_path, capsys):
    """A parameter a pass does not pin down (the secondary damping, from one 50 m pass) stays at its
    configured value with the reason; a pass too short for any phase is named, not fitted."""
    _, bags, _ = loaded_passes
    res = cal_cmd.calibrate(bags[:1], make_config(), free=("mc", "cs"), workers=1, progress=False)
    assert res.value["cs"] == 5_000.0 and res.status["cs"].startswith("kept as it was: the passes know it only to")
    assert "cs" not in res.std
    short = tmp_path / "short"
    prof = dip_profile(n=60)
    cfg = make_config()
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 4, start_m=8.0, end_m=14.0, fidelity="inference")
    synthetic.write_bag(drive, prof, short, cfg.integrator.dt)
    code = main(["calibrate", str(short), "--out", str(tmp_path / "v.yaml"), "--quiet", "--workers", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "no phase could be inferred" in err and "no pass gave a phase" in err
    assert "Traceback" not in err


@pytest.fixture(scope="module")
def soft_pad_passes(tmp_path_factory):
    """Three passes over a two-layer track whose pads are a third softer (400 MN/m) than the
    configured 600, simulated with the inference model, at 100, 120 and 140 km/h."""
    d = tmp_path_factory.mktemp("pad")
    truth = make_config({"track": {"pad_stiffness": 400.0e6}})
    bags = []
    for i, v in enumerate((100.0, 120.0, 140.0)):
        prof = dip_profile(n=80, centre=40.0 + 2 * i)
        drive = synthetic.simulate_drive(prof, truth, v, 0.03, 20 + i, fidelity="inference")
        bag = d / f"pass{i}"
        synthetic.write_bag(drive, prof, bag, truth.integrator.dt, vehicle_id="unit-7")
        bags.append(str(bag))
    return d, bags


def test_calibration_finds_the_pad_and_writes_a_track_section(soft_pad_passes):
    d, bags = soft_pad_passes
    res = cal_cmd.calibrate(bags, make_config(KNOWN_GRID), free=("pad_stiffness",), workers=1, progress=False)
    assert abs(res.value["pad_stiffness"] / 400.0e6 - 1) < 0.15, res.value["pad_stiffness"]
    assert abs(res.value["pad_stiffness"] - 400.0e6) <= 2 * res.std["pad_stiffness"] + 0.02 * 400.0e6
    assert res.status["pad_stiffness"] == "identified"
    out = d / "cal.yaml"
    cal_cmd.write_yaml(res, out)
    doc = yaml.safe_load(out.read_text())
    assert set(doc) == {"vehicle", "track"} and set(doc["track"]) == {"pad_stiffness"}
    assert load_config(out).track.pad_stiffness == pytest.approx(res.value["pad_stiffness"], rel=1e-5)
    assert calibration_sections(out)["track"]["pad_stiffness"] == doc["track"]["pad_stiffness"]  # the node's


def test_a_pad_the_passes_cannot_tell_keeps_its_configured_value(tmp_path):
    """One slow pass under noise half the signal: the pad, in series with a stiffness that is
    re-fitted, is known to +-256 % from it (measured), and the prior's 600 MN/m is written."""
    truth = make_config({"track": {"pad_stiffness": 400.0e6}})
    prof = dip_profile(n=60)
    drive = synthetic.simulate_drive(prof, truth, 20.0, 0.5, 5, fidelity="inference")
    bag = tmp_path / "slow"
    synthetic.write_bag(drive, prof, bag, truth.integrator.dt)
    res = cal_cmd.calibrate([str(bag)], make_config(KNOWN_GRID), free=("pad_stiffness",), workers=1, progress=False)
    assert res.value["pad_stiffness"] == 600.0e6
    assert res.status["pad_stiffness"].startswith(("kept as it was", "not identified"))
    out = tmp_path / "cal.yaml"
    cal_cmd.write_yaml(res, out)
    line = next(s for s in out.read_text().splitlines() if s.strip().startswith("pad_stiffness:"))
    assert "kept as it was" in line or "not identified" in line


def test_track_properties_need_the_two_layer_track():
    with pytest.raises(ConfigError, match="two_layer"):
        cal_cmd.calibrate(["x"], make_config({"track": {"model": "single_layer"}}), free=("pad_stiffness",),
                          workers=1, progress=False)
