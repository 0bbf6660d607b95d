"""Issue 26: the joint solve of stiffness and the rail's level over a fleet's passes.

Truth is the converged reference model on uneven rail (the low spectrum at half its amplitude),
with carriage loads the product is not told and an accelerometer's noise floor; the passes go
through `tsma replay --map` and `tsma map solve` as a user runs them.
"""

import csv
import dataclasses
import json
import math
import sqlite3

import numpy as np
import pytest
from helpers import browser_dom

from tsma_ros import profiles, synthetic
from tsma_ros.cli import main
from tsma_ros.config import make_config
from tsma_ros.model import irregularity as irr
from tsma_ros.model import simulation
from tsma_ros.trackmap import joint, passdata
from tsma_ros.trackmap.store import MIGRATIONS, SCHEMA_VERSION, MapStore

LOADS = (-0.08, 0.30)
SPEEDS = (110.0, 130.0)
T0 = synthetic.T0_NS


@pytest.fixture(scope="module")
def track():
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=45.0, seed=7)
    level = irr.generate("low", float(prof.chainage[0]) - 3.0, float(prof.chainage[-1]) + 3.0, seed=1, scale=0.5)
    return cfg, prof, level


@pytest.fixture(scope="module")
def two_passes(track, tmp_path_factory):
    """Two passes, -8 % and +30 % of the carriage, at 110 and 130 km/h, odometry 0.4 m and -0.3 m
    off, ingested with their measurements."""
    cfg, prof, level = track
    work = tmp_path_factory.mktemp("joint")
    db = work / "map.sqlite"
    # the map's tests need the passes' measurements, not each run's level solved alone (that is
    # test_run_level's, and 10 s a pass)
    (work / "phase-level.yaml").write_text("geometry:\n  smoother: phase\n")
    for i, (load, speed, off) in enumerate(zip(LOADS, SPEEDS, (0.4, -0.3), strict=True)):
        c = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1 + load)})
        d = synthetic.simulate_drive(prof, c, speed, 0.0, 10 + i, irregularity=level, noise_abs=2e-3)
        bag = work / f"pass{i}"
        synthetic.write_bag(d, prof, bag, cfg.integrator.dt, t0_ns=T0 + i * 86_400 * 10**9, odometry=(off, 1.0))
        assert main(["replay", str(bag), "--out", str(work / f"out{i}"), "--solver", "sleepers", "--quiet",
                     "--map", str(db), "--track-id", "line-9", "--config", str(work / "phase-level.yaml")]) == 0
    return work, db


def test_pass_data_round_trips_compactly(track):
    cfg, _, _ = track
    n = 5000
    rng = np.random.default_rng(0)
    run = passdata.Run(123, 1e-3, 10.0 + 0.0333 * np.arange(n), rng.normal(0, 0.3, n), rng.random(n) > 0.01)
    pd = passdata.PassData(dataclasses.asdict(make_config()), 2e-3, [run],
                           np.column_stack([np.arange(10.0), np.zeros(10), np.ones(10)]), (0.1, 0.05))
    blob = pd.to_blob()
    back = passdata.PassData.from_blob(blob)
    assert len(blob) < 6 * n  # float32 acceleration, float32 chainage steps, packed validity, compressed
    np.testing.assert_allclose(back.runs[0].chainage, run.chainage, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.runs[0].acc, run.acc, rtol=1e-6)
    np.testing.assert_array_equal(back.runs[0].valid, run.valid)
    assert back.load == (0.1, 0.05) and back.noise_sd == 2e-3
    assert joint.pass_config(back) == make_config()


def test_a_measured_load_is_kept_with_the_pass(track, tmp_path):
    """/vehicle/load ([mass_kg, stddev_kg] in vehicle.mc's terms) becomes the pass's load prior."""
    cfg, prof, level = track
    mass = cfg.vehicle.mc * 1.2
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 3, start_m=20.0, end_m=30.0, noise_abs=2e-3,
                                 fidelity="inference")
    synthetic.write_bag(d, prof, tmp_path / "bag", cfg.integrator.dt, measured_load=(mass, 0.05 * mass))
    from tsma_ros.replay import replay

    s = replay(tmp_path / "bag", tmp_path / "out", cfg, solver="sleepers", progress=False)
    mu, sd = s.pass_data.load
    assert mu == pytest.approx(math.log(1.2)) and sd == pytest.approx(0.05)


def test_a_windowed_column_is_the_whole_runs_derivative(two_passes):
    """Each column of the Jacobian runs only from the checkpoint before its parameter is felt, on a
    beam of its own, with the vehicle's free response as its tail, carried from the next handover
    point on as one state chain (sensitivity.Chain): it must equal the derivative of the whole run
    on the whole beam (an independent, brute-force solve)."""
    work, db = two_passes
    store = MapStore(db)
    rec = store.passes("line-9")[0]
    pd = passdata.PassData.from_blob(store.pass_data(rec.id))
    store.close()
    cfg = joint.pass_config(pd)
    nu = joint.Nuisance(load=math.log(1 + LOADS[0]))
    nu.modes = [np.zeros(len(joint.modes_of(cfg)))]
    from tsma_ros.trackmap.solve import frame_for

    fr = frame_for([pd], [nu], cfg.track.sleeper_offset, cfg.track.sleeper_spacing)
    rng = np.random.default_rng(1)
    lnk = math.log(60e6) + 0.1 * rng.standard_normal(fr.n_s)
    r = 1e-3 * np.sin(2 * np.pi * fr.node_chainage() / 3.0)
    seg = joint.segments(pd)[0]
    sm = joint._segment_model(pd, seg, fr, nu, cfg, pd.noise_sd)
    k, level = joint._beam_k(sm, fr, lnk), joint._beam_level(sm, fr, r)
    J, gidx, _, _, chain = joint._segment_jacobian(pd, seg, 0, fr, lnk, r, nu, cfg, sm, k, level, pd.noise_sd)
    J = chain.expand(J, sm.w)  # the tails carried along the vehicle's state chain
    lin = joint._lin(joint._loaded(cfg, nu.load))
    st0 = joint._start(k, sm, lin, level, nu.modes[0])
    base = simulation.simulate_batch(k[None], sm.x, lin, st0, level)[0][0]
    for gi in (fr.n_s // 2, fr.n_s // 2 + 3, fr.n_s + fr.n_m // 2, fr.n_s + fr.n_m // 2 + 7):
        K, Y = k.copy(), level[1].copy()
        if gi < fr.n_s:
            K[gi + fr.s_lo - sm.s_b0] *= math.exp(joint.H_LNK)
            h = joint.H_LNK
        else:
            Y[gi - fr.n_s + fr.m_lo - sm.m0] += joint.H_LEVEL
            h = joint.H_LEVEL
        st = joint._start(K, sm, lin, (level[0], Y), nu.modes[0])
        whole = (simulation.simulate_batch(K[None], sm.x, lin, st, (level[0], Y))[0][0] - base) / h * sm.w
        col = J[:, gidx.index(gi)]
        assert np.linalg.norm(col - whole) <= 0.01 * np.linalg.norm(whole), gi


def test_the_banded_normal_equations_are_the_dense_ones(two_passes):
    """A pass's normal equations as the map's sparse solve keeps them (its columns' tails handed to
    a state chain, banded along the track, the pass's own unknowns a border), with its own
    unknowns eliminated, against those of its dense Jacobian (every tail to the run's end)."""
    work, db = two_passes
    store = MapStore(db)
    pd = passdata.PassData.from_blob(store.pass_data(store.passes("line-9")[0].id))
    store.close()
    cfg = joint.pass_config(pd)
    nu = joint.Nuisance(load=math.log(1 + LOADS[0]))
    from tsma_ros.trackmap.solve import frame_for

    fr = frame_for([pd], [nu], cfg.track.sleeper_offset, cfg.track.sleeper_spacing)
    lnk = np.full(fr.n_s, math.log(60e6))
    r = 1e-3 * np.sin(2 * np.pi * fr.node_chainage() / 5.0)
    res = joint.evaluate(pd, fr, lnk, r, nu, float(pd.noise_sd), True)
    assert res.band.shape[0] < 0.7 * res.band.shape[1]  # banded, not dense
    H, g, *_ = res.reduced(0.0)
    cfg_l = joint._loaded(cfg, nu.load)
    seg = joint.segments(pd)[0]
    sm = joint._segment_model(pd, seg, fr, nu, cfg_l, float(pd.noise_sd))
    k, level = joint._beam_k(sm, fr, lnk), joint._beam_level(sm, fr, r)
    saved = joint.HANDOVER_M
    joint.HANDOVER_M = None  # every tail to the run's end
    try:
        J, gidx, Jl, _, chain = joint._segment_jacobian(pd, seg, 0, fr, lnk, r, nu, cfg, sm, k, level,
                                                        float(pd.noise_sd))
    finally:
        joint.HANDOVER_M = saved
    assert chain is None and len(joint.segments(pd)) == 1
    J = J.toarray()  # the columns as stored, sparse
    acc, _ = simulation.simulate_batch(k[None], sm.x, cfg_l, joint._start(k, sm, cfg_l, level, nu.modes[0]), level)
    e = sm.w * (acc[0] - sm.target)
    prec, mean = joint._local_prior(nu, cfg_l)
    gidx = np.asarray(gidx)
    sh, md = np.flatnonzero(gidx >= 0), np.flatnonzero(gidx < 0)
    Ja = np.hstack([J[:, sh], J[:, md], Jl])  # shared, then the pass's own: its modes, load, offset, scale
    F = sh.size
    own_prec = np.concatenate([prec[joint.N_GLOBAL :], prec[: joint.N_GLOBAL]])
    own_d = np.concatenate([(nu.vector() - mean)[joint.N_GLOBAL :], (nu.vector() - mean)[: joint.N_GLOBAL]])
    Hd, gd = Ja.T @ Ja, Ja.T @ e
    Hd[F:, F:] += np.diag(own_prec)
    gd[F:] += own_prec * own_d
    Href = Hd[:F, :F] - Hd[:F, F:] @ np.linalg.solve(Hd[F:, F:], Hd[F:, :F])
    gref = gd[:F] - Hd[:F, F:] @ np.linalg.solve(Hd[F:, F:], gd[F:])
    o = np.argsort(gidx[sh])
    assert np.array_equal(gidx[sh][o], res.idx)
    Href, gref = Href[np.ix_(o, o)], gref[o]
    assert np.abs(H - Href).max() <= 5e-3 * np.abs(Href).max()
    # the gradient, with the pass's own unknowns eliminated, at a point far from their fit: the
    # start-state modes' columns carried along the chain are 0.1-1.3 % off, which their block's
    # inverse carries into the shared gradient in proportion to the modes' own gradient (it
    # vanishes where they are fitted)
    assert np.linalg.norm(g - gref) <= 0.06 * np.linalg.norm(gref)
    np.testing.assert_allclose(np.diag(H), np.diag(Href), rtol=0.03)  # a column to 1 %: its square to 2


def test_a_railpad_off_the_config_is_solved_for(track, tmp_path):
    """The railpad is a shared unknown of the solve (issue 33): two passes over a track whose pads
    are 20 % softer than the config says give the pad back, and the support as well as the same
    two passes give over the config's pads (measured 5.3 % here, 5.9 % with the config's pads; the
    two are no longer both run, at 30 s each)."""
    from tsma_ros.replay import load
    from tsma_ros.trackmap import solve

    cfg, prof, level = track
    inside = (prof.chainage > prof.chainage[0] + 6) & (prof.chainage < prof.chainage[-1] - 6)
    truth = cfg.replace(track={"pad_stiffness": 0.8 * cfg.track.pad_stiffness})
    pds = []
    for i, (ld, speed) in enumerate(zip(LOADS, SPEEDS, strict=True)):
        c = truth.replace(vehicle={"mc": cfg.vehicle.mc * (1 + ld)})
        d = synthetic.simulate_drive(prof, c, speed, 0.0, 20 + i, irregularity=level, noise_abs=2e-3)
        synthetic.write_bag(d, prof, tmp_path / f"p{i}", cfg.integrator.dt)
        _, grids = load(tmp_path / f"p{i}", cfg, "/bogie/imu", "/odom")
        pds.append(passdata.from_measurements(grids, cfg))
    sol = solve.solve(pds, [joint.Nuisance() for _ in pds], k_mean=cfg.ce.D_mean)
    k = np.interp(prof.chainage[inside], sol.frame.sleeper_chainage(), sol.stiffness)
    err = float(np.sqrt(np.mean((k / prof.stiffness[inside] - 1) ** 2)))
    factor, sd = sol.pad
    # the pad comes back 4-7 % stiff (here 0.852 +- 3 %; six passes of study 4.11's: 0.836 for 0.8,
    # 1.059 for 1.0): the one-step inference model against the converged truth, taken up by it
    assert abs(factor / 0.8 - 1.0) < 0.08 and 0 < sd < 0.05, (factor, sd)
    assert err < 1.5 * 0.059, err


def test_two_loads_tell_the_support_from_the_rail(two_passes, track, capsys):
    """One pass on this rail gives the prior (15-20 % off); two passes with loads 38 % apart,
    solved jointly, give the support per sleeper, the loads, and the rail's unloaded level."""
    cfg, prof, level = track
    work, db = two_passes
    out = work / "solve"
    assert main(["map", "solve", str(db), "--track-id", "line-9", "--out", str(out), "--workers", "1",
                 "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "2 passes (0 left out)" in text
    with (out / "profile.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    c = np.array([float(r["chainage_m"]) for r in rows])
    k = np.array([float(r["stiffness_n_per_m"]) for r in rows])
    sd = np.array([float(r["stddev_n_per_m"]) for r in rows])
    assert all(len(r["chainage_m"].split(".")[1]) == 3 for r in rows)  # to the millimetre
    kt = np.interp(c, prof.chainage, prof.stiffness)
    one = np.genfromtxt(work / "out0" / "profile.csv", delimiter=",", names=True)
    k1 = np.interp(c, one["chainage_m"], one["stiffness_n_per_m"])
    rel = float(np.sqrt(np.mean((k / kt - 1) ** 2)))
    rel_one = float(np.sqrt(np.mean((k1 / kt - 1) ** 2)))
    assert rel < 0.05 and rel < 0.5 * rel_one, (rel, rel_one)
    assert 0.3 <= np.mean(np.abs(k - kt) <= 2 * sd) <= 1.0
    with (out / "passes.csv").open() as fh:
        loads = [float(r["load"]) for r in csv.DictReader(fh)]
    # the loads' difference is what the data tell best; their common level partly through the
    # prior (on 45 m both came out 3 % low)
    np.testing.assert_allclose(loads, LOADS, atol=0.05)
    assert abs((loads[1] - loads[0]) - (LOADS[1] - LOADS[0])) < 0.02
    geo = np.genfromtxt(out / "geometry.csv", delimiter=",", names=True)
    truth = np.interp(geo["chainage_m"], level.chainage, level.level)
    eb, tb = (irr.band_passed(irr.Irregularity(geo["chainage_m"], y)) for y in (geo["level_m"], truth))
    inner = slice(12, -12)
    assert np.corrcoef(eb[inner], tb[inner])[0, 1] > 0.8
    # the map keeps the solution; export reads it
    store = MapStore(db)
    sols = store.solutions("line-9")
    assert len(sols) == 1 and sols[0]["passes"] == 2
    store.close()
    assert main(["map", "export", str(db), "--track-id", "line-9", "--out", str(work / "export.csv")]) == 0
    with (work / "export.csv").open() as fh:
        exp = list(csv.DictReader(fh))
    assert len(exp) == len(rows) and {r["passes"] for r in exp} == {"2"}


def test_the_report_shows_the_solution_in_front_and_the_level_beside_it(two_passes):
    """The report page of a map with a joint solution, drawn by a real browser."""
    work, db = two_passes
    store = MapStore(db)
    solved = bool(store.solutions("line-9"))
    store.close()
    if not solved:
        assert main(["map", "solve", str(db), "--track-id", "line-9", "--workers", "1", "--quiet"]) == 0
    page = work / "report.html"
    assert main(["map", "report", str(db), "--track-id", "line-9", "--html", str(page)]) == 0
    text = page.read_text()
    assert "the joint solution of 2 passes" in text and '"level": {' in text
    dom = browser_dom(page, work / "profile")
    assert 'data-drawn="1"' in dom and dom.count('class="level"') == 1 and dom.count('class="tick"') > 10
    assert "<td>D1</td>" in dom and "<td>D2</td>" in dom  # the map's level graded (issue 35)


def test_an_older_map_is_migrated_and_its_passes_are_left_out_with_the_reason(tmp_path, two_passes, capsys):
    """A version-2 map (no measurements) opens as version 3; a solve leaves its passes out and says
    why, and a map with no pass to solve is one line and exit status 2."""
    db = tmp_path / "old.sqlite"
    conn = sqlite3.connect(db)
    conn.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
    for v in (1, 2):
        for statement in MIGRATIONS[v].split(";"):
            if statement.strip():
                conn.execute(statement)
    conn.execute("INSERT INTO meta VALUES ('schema_version', '2')")
    conn.execute("INSERT INTO passes (track_id, source_hash, source, vehicle_id, start_utc, mean_speed_m_s, solver, "
                 "config_hash, software, shift_m, scale, fused, reason, ingested_utc) VALUES ('old', 'h', 'bag', 'v', "
                 "'2025-01-01T00:00:00+00:00', 33.0, 'sleepers', 'c', 's', 0.0, 1.0, 1, '', "
                 "'2025-01-01T00:00:00+00:00')")
    conn.commit()
    conn.close()
    store = MapStore(db)
    assert store._version() == SCHEMA_VERSION and store.has_data([1]) == set()
    store.close()
    assert main(["map", "solve", str(db), "--track-id", "old", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no pass with measurements" in err and "stored before the map kept measurements" in err
    assert len(err.strip().splitlines()) == 1
    assert main(["map", "solve", str(db), "--track-id", "old", "--since", "yesterday"]) == 2
    assert "ISO 8601" in capsys.readouterr().err


def test_a_worker_lost_mid_solve_is_survived_and_all_lost_leaves_the_map_as_it_was(two_passes, tmp_path):
    """`tsma map solve --scheduler` on an external cluster of two workers. The workers read their
    passes from the map themselves (issue 33 item 4), so one killed while the solve iterates costs
    only its tasks, which dask runs again on the other: the solve ends, stored. With every worker
    gone: exit status 1, one line, and no solution in the map."""
    import os
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path

    db = _solved_copy(two_passes, tmp_path)
    before = MapStore(db)
    n_solutions = len(before.solutions("line-9"))
    before.close()
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    dask = str(Path(sys.executable).with_name("dask"))
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--dashboard-address",
                              ":0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    workers = [subprocess.Popen([dask, "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--no-nanny",
                                 "--dashboard-address", ":0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=env) for _ in range(2)]

    def solve_killing(worker) -> subprocess.CompletedProcess:
        p = subprocess.Popen([sys.executable, "-m", "tsma_ros.cli", "map", "solve", str(db), "--track-id", "line-9",
                              "--rebuild", "--scheduler", f"tcp://127.0.0.1:{port}"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=env)
        # wait for the iterations to start (the first progress line), then kill the worker
        first = p.stderr.readline()
        assert "iteration" in first, first
        worker.kill()
        out, err = p.communicate(timeout=300)
        return subprocess.CompletedProcess(p.args, p.returncode, out, first + err)

    try:
        time.sleep(4.0)
        done = solve_killing(workers[0])
        assert done.returncode == 0 and "2 passes (0 left out)" in done.stdout, (done.stdout, done.stderr)
        lost = solve_killing(workers[1])
        assert lost.returncode == 1, (lost.stdout, lost.stderr)
        assert "lost" in lost.stderr and "Traceback" not in lost.stderr
    finally:
        for p in workers + [sched]:
            p.kill()
            p.wait(30)
    after = MapStore(db)
    assert len(after.solutions("line-9")) == n_solutions + 1
    after.close()


def _solved_copy(two_passes, tmp_path):
    """The two passes' map, solved from scratch (its belief stored), copied for a test to add to."""
    work, db = two_passes
    store = MapStore(db)
    solved = store.belief("line-9") is not None
    store.close()
    if not solved:
        assert main(["map", "solve", str(db), "--track-id", "line-9", "--workers", "1", "--quiet"]) == 0
    copy = tmp_path / "map.sqlite"
    src, dst = sqlite3.connect(db), sqlite3.connect(copy)
    src.backup(dst)
    src.close()
    dst.close()
    return copy


def test_the_belief_takes_each_new_pass_and_finds_a_new_loss(two_passes, track, tmp_path, capsys):
    """Issue 33 item 2: `tsma map solve` without a window updates the track's belief with the passes
    not yet in it. A third pass over the same track makes the map better than the two did and
    raises no change; a fourth after a new 35 % loss over three sleepers raises a stiffness_loss
    alert there, from its innovation, and none elsewhere."""
    from tsma_ros.trackmap import belief

    cfg, prof, level = track
    db = _solved_copy(two_passes, tmp_path)
    store = MapStore(db)
    first = store.solutions("line-9")[-1]
    rows0 = store.solution_rows(int(first["id"]))
    b = belief.Belief.from_bytes(store.belief("line-9")["data"])
    store.close()
    assert b.pass_ids == [1, 2]
    # the belief is the posterior: its sigmas are the solution's (which add the frame's own, issue 33)
    from tsma_ros.trackmap import solve

    sd = np.interp(rows0[:, 0], b.frame.sleeper_chainage(), np.exp(b.lnk) * np.sqrt(b.var[: b.frame.n_s]))
    fr = json.loads(first["summary"])["frame"]
    assert tuple(b.frame_sd) == (fr["sd_m"], fr["scale_sd"], fr["pivot_m"])
    np.testing.assert_allclose(solve.frame_stddev(rows0[:, 0], rows0[:, 1], sd, fr["sd_m"], fr["scale_sd"],
                                                  fr["pivot_m"]), rows0[:, 2], rtol=1e-4)
    assert np.all(rows0[:, 2] >= sd * (1 - 1e-6))

    def rel(rows, truth):
        kt = np.interp(rows[:, 0], prof.chainage, truth)
        return float(np.sqrt(np.mean((rows[:, 1] / kt - 1) ** 2)))

    def add(name: str, p, load: float, speed: float, seed: int, day: int):
        c = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1 + load)})
        d = synthetic.simulate_drive(p, c, speed, 0.0, seed, irregularity=level, noise_abs=2e-3)
        bag = tmp_path / name
        synthetic.write_bag(d, p, bag, cfg.integrator.dt, t0_ns=T0 + day * 86_400 * 10**9, odometry=(0.2, 1.0))
        assert main(["replay", str(bag), "--out", str(tmp_path / f"out-{name}"), "--solver", "sleepers", "--quiet",
                     "--map", str(db), "--track-id", "line-9", "--config",
                     str(two_passes[0] / "phase-level.yaml")]) == 0
        capsys.readouterr()
        assert main(["map", "solve", str(db), "--track-id", "line-9", "--workers", "1", "--quiet"]) == 0
        said = capsys.readouterr()
        text = said.out
        assert "1 new passes added to the belief" in text, text + said.err
        s = MapStore(db)
        sol = s.solutions("line-9")[-1]
        from tsma_ros.trackmap import service

        alerts = [a for a in service.refresh_alerts(s, "line-9", prof.sleeper_spacing) if a["kind"] != "soft_spot"]
        out = s.solution_rows(int(sol["id"])), alerts
        s.close()
        return out

    rows, alerts = add("third", prof, 0.12, 120.0, 12, 3)
    assert alerts == []
    assert rel(rows, prof.stiffness) < rel(rows0, prof.stiffness), (rel(rows, prof.stiffness),
                                                                    rel(rows0, prof.stiffness))
    i = int(0.6 * prof.n_sleepers)
    k2 = prof.stiffness.copy()
    k2[i - 1 : i + 2] *= 0.65
    rows, alerts = add("lost", dataclasses.replace(prof, stiffness=k2), -0.02, 115.0, 13, 20)
    assert len(alerts) == 1 and alerts[0]["kind"] == "stiffness_loss", alerts
    assert abs(alerts[0]["chainage_m"] - prof.chainage[i]) <= 2 * prof.sleeper_spacing
    assert -0.5 < alerts[0]["change_fraction"] < -0.2
    # nothing new: nothing solved, nothing stored
    assert main(["map", "solve", str(db), "--track-id", "line-9", "--workers", "1"]) == 0
    assert "none is new" in capsys.readouterr().out
    # the report follows the belief: its change panel is each added pass's innovation
    page = tmp_path / "report.html"
    assert main(["map", "report", str(db), "--track-id", "line-9", "--html", str(page)]) == 0
    text = page.read_text()
    assert "innovation: the belief&#x27;s update by it" in text and "the belief of 4 passes" in text
    data = json.loads(text.split('<script id="data" type="application/json">')[1].split("</script>")[0])
    assert len(data["changes"]) == 2 and data["passes"] == []
    lost_row = np.array(data["changes"][1]["rel"])
    assert lost_row.min() < -0.2 and np.sum(lost_row < -0.2) <= 5


def test_a_worker_reads_its_pass_from_the_map_itself(two_passes):
    """Issue 33 item 4: a task names its pass (the map's file and the pass's id) and the worker
    reads it; a map the worker cannot reach is one clear error, not a traceback from SQLite."""
    from tsma_ros.trackmap import solve

    _, db = two_passes
    store = MapStore(db)
    want = passdata.PassData.from_blob(store.pass_data(1))
    store.close()
    got = solve._resolve(solve.PassRef(str(db), 1))
    np.testing.assert_array_equal(got.runs[0].acc, want.runs[0].acc)
    assert solve._resolve(solve.PassRef(str(db), 1)) is got  # read once per worker
    with pytest.raises(solve.DataUnreachable, match="cannot read the map"):
        solve._resolve(solve.PassRef("/nonexistent/map.sqlite", 1))
    with pytest.raises(solve.DataUnreachable, match="no measurements"):
        solve._resolve(solve.PassRef(str(db), 999))
