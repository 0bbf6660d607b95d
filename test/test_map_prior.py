"""The map as a train's prior (issue 34): the export's format, the level's response the phases take
out, the change test, and a pass over a new loss replayed against the map."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tsma_ros import evaluation, profiles, synthetic
from tsma_ros.cli import main
from tsma_ros.config import Config
from tsma_ros.inference.map_prior import RunPrior
from tsma_ros.io.measurements import Measurements
from tsma_ros.trackmap import bound
from tsma_ros.trackmap.prior import MapPrior, PriorError, load
from tsma_ros.trackmap.store import MapStore

CFG = Config()
LS = CFG.track.sleeper_spacing


def _track(length_m: float):
    """Field-like-7 on the low spectrum at half amplitude, and a prior that knows it: the truth's
    support (5 % sigma) and level at ten nodes a bay."""
    prof = profiles.field_like(CFG.track, length_m=length_m, seed=7)
    level = evaluation.irr_generate(prof)
    nodes = np.arange(level.chainage[0], level.chainage[-1], LS / 10)
    prior = MapPrior("T", 1, "2026-12-01T00:00:00+00:00", 6, prof.chainage, np.log(prof.stiffness),
                     np.full(prof.n_sleepers, 0.05), nodes, np.interp(nodes, level.chainage, level.level),
                     np.full(nodes.size, 1e-4), LS)
    return prof, level, prior


@pytest.fixture(scope="module")
def track():
    return _track(60.0)


def _store_with_solution(path, prior: MapPrior, with_level: bool = True) -> None:
    store = MapStore(path)
    rec = {"track_id": "T", "since_utc": "", "until_utc": "", "first_pass_utc": "2026-11-01T00:00:00+00:00",
           "last_pass_utc": prior.solution_utc, "created_utc": "2026-12-02T00:00:00+00:00", "passes": 6,
           "left_out": 0, "summary": "{}"}
    k = np.exp(prior.ln_k)
    rows = [(float(c), float(a), float(a * s)) for c, a, s in zip(prior.sleeper_chainage_m, k, prior.ln_k_std,
                                                                   strict=True)]
    geo = [(float(c), float(z), float(s)) for c, z, s in zip(prior.level_chainage_m[::5], prior.level_m[::5],
                                                              prior.level_std_m[::5], strict=True)]
    lev = [(float(c), float(z), float(s)) for c, z, s in zip(prior.level_chainage_m, prior.level_m,
                                                              prior.level_std_m, strict=True)]
    store.add_solution(rec, rows, geo, lev if with_level else None)
    # the passes table names the track (require_track)
    store.add_pass({"track_id": "T", "source_hash": "h", "source": "s", "vehicle_id": "", "start_utc":
                    "2026-11-01T00:00:00+00:00", "mean_speed_m_s": 33.3, "solver": "sleepers", "config_hash": "c",
                    "software": "t", "shift_m": 0.0, "scale": 1.0, "fused": 1, "reason": "",
                    "ingested_utc": "2026-11-01T00:00:00+00:00", "vehicle_calibration": "table1"}, [])
    store.close()


def test_a_prior_export_refuses_a_window_it_would_not_use(track, tmp_path, capsys):
    """A map prior is the track's latest solution: --since/--until are refused, not ignored."""
    _, _, prior = track
    db = tmp_path / "map.sqlite"
    _store_with_solution(db, prior)
    for opt in ("--since", "--until"):
        code = main(["map", "export", str(db), "--track-id", "T", "--prior", "--out", str(tmp_path / "p.npz"),
                     opt, "2026-12-01T00:00:00+00:00"])
        err = capsys.readouterr().err
        assert code == 2 and "window the passes" in err and err.count("\n") == 1, err
    assert not (tmp_path / "p.npz").exists()


def test_the_export_is_the_solution_and_bad_files_are_one_line(track, tmp_path, capsys):
    _, _, prior = track
    db = tmp_path / "map.sqlite"
    _store_with_solution(db, prior)
    out = tmp_path / "route.npz"
    assert main(["map", "export", str(db), "--track-id", "T", "--prior", "--out", str(out),
                 "--start-m", "5", "--end-m", "30"]) == 0
    got = load(out)
    inside = (prior.sleeper_chainage_m >= 5) & (prior.sleeper_chainage_m <= 30)
    assert np.allclose(got.sleeper_chainage_m, prior.sleeper_chainage_m[inside])
    assert np.allclose(got.ln_k, prior.ln_k[inside]) and np.allclose(got.ln_k_std, 0.05)
    assert got.level_chainage_m[0] < 5 - 5.0 and got.level_chainage_m[-1] > 30 + 5.0  # the bogie's reach
    assert got.solution_utc == prior.solution_utc and got.passes == 6 and got.track_id == "T"
    # bad input: one line and exit status 2
    (tmp_path / "junk.npz").write_bytes(b"not a prior")
    with pytest.raises(PriorError, match="not a tsma_ros map prior"):
        load(tmp_path / "junk.npz")
    z = dict(np.load(out))
    z["meta"] = np.array(str(z["meta"]).replace('"schema": 1', '"schema": 9'))
    np.savez(tmp_path / "newer.npz", **z)
    with pytest.raises(PriorError, match="schema 9"):
        load(tmp_path / "newer.npz")
    old = tmp_path / "old.sqlite"
    _store_with_solution(old, prior, with_level=False)
    capsys.readouterr()
    assert main(["map", "export", str(old), "--track-id", "T", "--prior", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "before schema 4" in err[0]


def test_the_level_response_is_the_models_and_the_frame_is_found(track):
    """Against a whole run simulated on the same model (the level's response: on the level less on
    smooth rail), with the odometry 0.7 m and 0.1 % off: the phase's response from its lead-in,
    in the frame it fits, is within 5 % of it and the frame within 1 cm."""
    prof, level, prior = track
    on = synthetic.simulate_drive(prof, CFG, 120.0, 0.0, 1, fidelity="inference", irregularity=level)
    off = synthetic.simulate_drive(prof, CFG, 120.0, 0.0, 1, fidelity="inference")
    n = on.chainage.size
    true_off, scale = 0.7, 1.001
    c_train = (on.chainage - true_off) / scale
    meas = Measurements(0, CFG.integrator.dt, on.clean_acc, np.ones(n, bool), c_train, np.full(n, on.speed / scale),
                        {})
    rp = RunPrior(prior, CFG)
    for j0 in (700, 900):
        g, _ = rp.response(meas, j0, j0 + 400, CFG)
        want = (on.clean_acc - off.clean_acc)[j0 + 1 : j0 + 400]
        # measured 2.7-3.7 %: the carriage's bounce (1 Hz) from the lead-in's static start has not died out
        assert np.std(g - want) < 0.05 * np.std(want)
        # the map's chainage of the train's is the truth's, along the phase
        for j in (j0, j0 + 399):
            assert abs(rp.to_map(c_train[j]) - on.chainage[j]) < 1e-2  # measured up to 7 mm


def test_the_change_test_is_the_bounds_innovation():
    """The phase's z of a zone (prior and posterior) against trackmap/bound's innovation information
    (prior precision and the data's Fisher information, Woodbury): the same number, and a loss found
    where it is, once, with nothing elsewhere."""
    rng = np.random.default_rng(3)
    n = 30
    sleepers = np.arange(100, 100 + n)
    prof_c = CFG.track.chainage(np.arange(80, 160))
    nodes = np.arange(prof_c[0], prof_c[-1], LS / 10)
    prior = MapPrior("T", 1, "", 6, prof_c, np.full(prof_c.size, math.log(60e6)), np.full(prof_c.size, 0.05),
                     nodes, np.zeros(nodes.size), np.full(nodes.size, 1e-4), LS)
    rp = RunPrior(prior, CFG)
    rp.offset = 0.0
    mu, sd = rp.stiffness(sleepers)
    # the data's information: a banded Fisher matrix (the rail spreads each sample over ~3 sleepers)
    G = np.zeros((4 * n, n))
    for i in range(4 * n):
        x = i / 4
        G[i] = np.exp(-0.5 * ((np.arange(n) - x) / 1.2) ** 2) / 0.1
    F = G.T @ G
    Lp = np.diag(1 / sd**2)
    truth = mu.copy()
    truth[14:17] += math.log(0.65)
    y = G @ truth + rng.standard_normal(4 * n)
    C = np.linalg.inv(Lp + F)
    m = C @ (Lp @ mu + G.T @ y)
    d = np.zeros(n)
    d[14:17] = 1.0
    I_bound = bound.innovation_information(Lp, F, d)
    lp = 1 / sd**2
    I_phase = float(np.sum(lp[14:17]) - lp[14:17] @ C[14:17, 14:17] @ lp[14:17])
    assert I_phase == pytest.approx(I_bound, rel=1e-9)
    alerts = rp.test(sleepers, m, C, int(sleepers[-1]) + 1)
    assert len(alerts) == 1
    (a,) = alerts
    assert abs(a.chainage_m - CFG.track.chainage(115)) <= 2 * LS and a.z < -rp.z_star
    assert a.change == pytest.approx(-0.35, abs=0.15)
    # the same data without the loss: nothing
    y0 = G @ mu + rng.standard_normal(4 * n)
    m0 = C @ (Lp @ mu + G.T @ y0)
    rp2 = RunPrior(prior, CFG)
    rp2.offset = 0.0
    assert rp2.test(sleepers, m0, C, int(sleepers[-1]) + 1) == []


def test_a_replay_against_the_map_writes_its_alerts_and_finds_its_frame(tmp_path, capsys):
    """Converged truth, uneven rail, 2e-3 m/s^2 noise, the odometry 0.8 m and 0.08 % off, a load of
    +10 % the pass is not told: the replay against the map finds the odometry's offset and writes
    alerts.csv with its header. (What it alerts is not yet right: on this unchanged track it raised 3
    false alerts, and a new 35 % loss was found once and missed once: issue 34, not resolved.)"""
    prof, level, prior = _track(60.0)
    prior.save(tmp_path / "route.npz")
    cfg = CFG.replace(vehicle={"mc": CFG.vehicle.mc * 1.1})
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 3, irregularity=level, noise_abs=2e-3)
    synthetic.write_bag(d, prof, tmp_path / "bag", CFG.integrator.dt, odometry=(0.8, 1.0008))
    capsys.readouterr()
    assert main(["replay", str(tmp_path / "bag"), "--out", str(tmp_path / "out"), "--map-prior",
                 str(tmp_path / "route.npz"), "--quiet"]) == 0
    assert "change alert" in capsys.readouterr().out
    assert (tmp_path / "out" / "alerts.csv").read_text().splitlines()[0] == "chainage_m,length_m,change,z"
    phases = (tmp_path / "out" / "phases.csv").read_text()
    assert "map prior: frame +0.8" in phases or "map prior: frame +0.7" in phases  # the odometry's offset found
    # a prior of another stretch: one warning, and the pass is inferred without it (no alerts.csv)
    far = dataclasses.replace(prior, sleeper_chainage_m=prior.sleeper_chainage_m + 5000.0,
                              level_chainage_m=prior.level_chainage_m + 5000.0)
    far.save(tmp_path / "far.npz")
    assert main(["replay", str(tmp_path / "bag"), "--out", str(tmp_path / "out2"), "--map-prior",
                 str(tmp_path / "far.npz"), "--quiet", "--solver", "sleepers"]) == 0
    assert "no overlap, inferred without it" in capsys.readouterr().err
    assert not (tmp_path / "out2" / "alerts.csv").exists()
