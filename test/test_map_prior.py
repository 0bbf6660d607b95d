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
from tsma_ros.trackmap import belief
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


def test_the_zone_test_s_sd_is_the_innovation_s_spread():
    """The change test's sd of a zone's mean update (the map's variance less the posterior's,
    belief.zone_z) against the spread of that update over 4000 passes of unchanged track (a
    Gaussian model of the data: the rail spreads each sample over ~3 sleepers); and a 35 % loss
    over 3 sleepers found once, where it is, with nothing on unchanged track."""
    rng = np.random.default_rng(3)
    n = 30
    prof_c = CFG.track.chainage(np.arange(80, 160))
    nodes = np.arange(prof_c[0], prof_c[-1], LS / 10)
    prior = MapPrior("T", 1, "", 6, prof_c, np.full(prof_c.size, math.log(60e6)), np.full(prof_c.size, 0.05),
                     nodes, np.zeros(nodes.size), np.full(nodes.size, 1e-4), LS)
    cols = np.arange(20, 20 + n)
    mu, sd = prior.ln_k[cols], prior.ln_k_std[cols]
    G = np.zeros((4 * n, n))
    for i in range(4 * n):
        G[i] = np.exp(-0.5 * ((np.arange(n) - i / 4) / 1.2) ** 2) / 0.1
    Lp = np.diag(1 / sd**2)
    C = np.linalg.inv(Lp + G.T @ G)

    def posterior(truth):
        y = G @ truth + rng.standard_normal(4 * n)
        return C @ (Lp @ mu + G.T @ y)

    # unchanged track: the truth drawn from the map's prior, the data from the truth
    d3 = [np.convolve(posterior(mu + sd * rng.standard_normal(n)) - mu, np.ones(3) / 3, "valid") for _ in range(4000)]
    band_post = np.stack([np.r_[np.diagonal(C, j), np.zeros(j)] for j in range(5)], axis=1)
    band_pred = np.zeros((n, 5))
    band_pred[:, 0] = sd**2
    _, z1 = belief.zone_z(np.ones(n), band_pred, band_post, np.ones(n, bool), 3, model_sd=0.0)
    np.testing.assert_allclose(np.std(d3, axis=0), 1.0 / z1, rtol=0.06)
    truth = mu.copy()
    truth[14:17] += math.log(0.65)
    rp = RunPrior(prior, CFG)
    rp.offset = 0.0
    alerts = rp.test(cols, posterior(truth), C, cols)
    assert len(alerts) == 1
    (a,) = alerts
    assert abs(a.chainage_m - prof_c[20 + 15]) <= 2 * LS and a.z < -rp.z_star
    assert a.change == pytest.approx(-0.35, abs=0.15)
    rp2 = RunPrior(prior, CFG)
    rp2.offset = 0.0
    assert rp2.test(cols, posterior(mu), C, cols) == []


def _replay_against_the_map(tmp_path, capsys, lost: bool, fidelity: str = "reference"):
    """Uneven rail, 2e-3 m/s^2 noise, the odometry 0.8 m and 0.08 % off, a load of +10 % the pass is
    not told; the map (the prior) the truth before a 35 % loss over 3 sleepers, with a 5 % sigma."""
    prof, level, prior = _track(60.0)
    prior.save(tmp_path / "route.npz")
    truth = prof
    if lost:
        k = prof.stiffness.copy()
        k[29:32] *= 0.65
        truth = dataclasses.replace(prof, stiffness=k)
    cfg = CFG.replace(vehicle={"mc": CFG.vehicle.mc * 1.1})
    d = synthetic.simulate_drive(truth, cfg, 120.0, 0.0, 3, irregularity=level, noise_abs=2e-3, fidelity=fidelity)
    synthetic.write_bag(d, truth, tmp_path / "bag", CFG.integrator.dt, odometry=(0.8, 1.0008))
    _replay_against_the_map.drive, _replay_against_the_map.level = d, level
    capsys.readouterr()
    assert main(["replay", str(tmp_path / "bag"), "--out", str(tmp_path / "out"), "--map-prior",
                 str(tmp_path / "route.npz"), "--quiet"]) == 0
    alerts = np.genfromtxt(tmp_path / "out" / "alerts.csv", delimiter=",", skip_header=1, ndmin=2)
    assert (tmp_path / "out" / "alerts.csv").read_text().splitlines()[0] == "chainage_m,length_m,change,z"
    p = np.genfromtxt(tmp_path / "out" / "profile.csv", delimiter=",", skip_header=1, ndmin=2)
    return truth, prior, alerts.reshape(-1, 4), p, (tmp_path / "out" / "phases.csv").read_text()


def test_a_pass_over_the_map_s_track_keeps_the_map_and_reads_its_load_and_frame(tmp_path, capsys):
    """The inference model's own pass (the check's mechanics: what it is given it reads back)."""
    truth, prior, alerts, p, phases = _replay_against_the_map(tmp_path, capsys, lost=False, fidelity="inference")
    assert alerts.shape[0] == 0  # nothing changed: no alert
    assert "frame searched: +0.8" in phases or "frame searched: +0.7" in phases  # the odometry's offset
    # the +10 % load read from the data, by the second phase. Not yet explained: further on it reads
    # +16-18 % with 1.45 noise variances of misfit, on the inference model's own data (suspect: the
    # start from rest 6 m before each phase's data, over the profile's soft features)
    second = phases.strip().splitlines()[2]
    load = float(second.split("load ")[1].split(" ")[0])
    assert load == pytest.approx(10.0, abs=2.0)
    # the map updated by the pass: as good as the map (its 5 % sigma about the truth here), the
    # truth inside +-2 sigma at most sleepers
    kt = np.interp(p[:, 0] * 1.0008 + 0.8, truth.chainage, truth.stiffness)
    assert np.sqrt(np.mean((p[:, 1] / kt - 1) ** 2)) < 0.03
    assert np.mean(np.abs(p[:, 1] - kt) <= 2 * p[:, 2]) > 0.8
    # the loaded level: the map's level under this pass's wheel on its support, against the
    # truth's loaded level (the D1 band, its edges left out)
    g = np.genfromtxt(tmp_path / "out" / "geometry.csv", delimiter=",", skip_header=1, ndmin=2)
    gc = g[:, 0] * 1.0008 + 0.8
    want = synthetic.loaded_level(truth, CFG.replace(vehicle={"mc": CFG.vehicle.mc * 1.1}),
                                  _replay_against_the_map.level, gc)
    inner = (gc > gc[0] + 3.0) & (gc < gc[-1] - 3.0)
    lv = evaluation._level_scores(gc, g[:, 1], want, inner)
    assert lv["corr"] > 0.99 and lv["err"] < 0.1, lv  # measured 0.99992 and 0.013
    # a prior of another stretch: one warning, and the pass is inferred without it (no alerts.csv)
    far = dataclasses.replace(prior, sleeper_chainage_m=prior.sleeper_chainage_m + 5000.0,
                              level_chainage_m=prior.level_chainage_m + 5000.0)
    far.save(tmp_path / "far.npz")
    assert main(["replay", str(tmp_path / "bag"), "--out", str(tmp_path / "out2"), "--map-prior",
                 str(tmp_path / "far.npz"), "--quiet", "--solver", "sleepers"]) == 0
    assert "no overlap, inferred without it" in capsys.readouterr().err
    assert not (tmp_path / "out2" / "alerts.csv").exists()


def test_a_new_loss_is_alerted_at_its_place_and_nowhere_else(tmp_path, capsys):
    """Converged two-layer truth: the model's own error against the map's support (the truth's
    here, not a joint solve's, which takes up some of that error: benchmarks/bench_map_prior.py)."""
    truth, prior, alerts, p, _ = _replay_against_the_map(tmp_path, capsys, lost=True)
    assert alerts.shape[0] == 1
    c_loss = float(truth.chainage[30])
    assert abs(alerts[0, 0] - c_loss) <= 2 * LS  # in the map's frame, the truth's here
    assert alerts[0, 2] == pytest.approx(-0.35, abs=0.1) and alerts[0, 3] < 0
    # the alert covers the whole loss (measured: at its middle sleeper, 3 sleepers, -37 %; on this
    # track the first test finds all three, where on bench_map_prior's track 11 the alert had to
    # widen over them)
    assert abs(alerts[0, 0] - c_loss) <= 0.5 * LS and alerts[0, 1] == pytest.approx(3 * LS, abs=LS)


def test_live_with_the_map_prior_is_the_replay(tmp_path, capsys):
    """The node's core fed as the node is, a few samples at a time (its buffer trimmed as phases are
    taken), gives the replay's sleepers and alerts: the check reads the data behind its sleepers,
    which a live buffer must keep (map_check.history_m)."""
    from tsma_ros.config import GRAVITY
    from tsma_ros.live import LiveInference, LiveInput
    from tsma_ros.trackmap.prior import load

    truth, prior, alerts, p, _ = _replay_against_the_map(tmp_path, capsys, lost=True)
    d = _replay_against_the_map.drive
    got = []
    live = LiveInference(CFG, None, solver="sleepers", on_result=lambda r, m: got.append(r), degrade_at=0,
                         backlog=100, map_prior=load(tmp_path / "route.npz"))
    inp = LiveInput(new_run_after_s=CFG.phases.new_run_after_s)
    reported = (d.chainage - 0.8) / 1.0008
    speed = np.broadcast_to(np.asarray(d.speed, dtype=float), d.chainage.shape) / 1.0008
    for i in range(d.chainage.size):
        t = synthetic.T0_NS + i * 1_000_000
        inp.add_imu(t, GRAVITY - float(d.measured_acc[i]))
        if i % 20 == 0:
            inp.add_odom(t, float(reported[i]), float(speed[i]))
        if i % 100 == 99:
            live.poll(inp)
    live.poll(inp)
    assert live.wait_idle(120)
    live.stop()
    rows = np.array([a.row() for r in got for a in r.alerts])
    np.testing.assert_allclose(rows, alerts, atol=5e-3)  # alerts.csv keeps 2-4 decimals
    k = np.concatenate([r.stiffness for r in got])
    np.testing.assert_allclose(k, p[:, 1], rtol=1e-6)
