"""Issue 16 (the map's core): the store, alignment, robust fusion, change alerts, the commands."""

import csv
import sqlite3

import numpy as np
import pytest
from helpers import browser_dom, dip_profile, make_bag

from tsma_ros import profiles
from tsma_ros.cli import main
from tsma_ros.config import make_config
from tsma_ros.trackmap import fusion, service
from tsma_ros.trackmap.store import SCHEMA_VERSION, MapStore, StoreError

LS = 0.545
DAY_NS = 86_400 * 10**9
T0 = 1_767_225_600 * 10**9


@pytest.fixture(scope="module")
def truth():
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=150.0, seed=3)
    return prof.chainage, prof.stiffness


def _pass(truth, rng, shift=0.0, scale=1.0, rel_sd=0.02, lo=10.0, hi=130.0, change=None):
    """A pass's estimates: the truth on its own (shifted, scaled) odometry, with its noise."""
    c_true, k_true = truth
    c_true = c_true[(c_true >= lo) & (c_true <= hi)]
    k = np.interp(c_true, *truth)
    if change is not None:
        k = k * change(c_true)
    k = k * np.exp(rel_sd * rng.standard_normal(k.size))
    c_pass = (c_true - shift) / scale  # what its odometry said
    return c_pass, k, np.full(k.size, rel_sd) * k


def _ingest(store, truth, rng, i, day, **kw):
    c, k, sd = _pass(truth, rng, **kw)
    return service.ingest(store, "line-1", f"src-{i}", f"bag-{i}", "unit-7", T0 + int(day * DAY_NS), 33.3, "sleepers",
                          make_config(), c, k, sd)


def test_store_schema_and_one_transaction_per_pass(tmp_path, truth):
    db = tmp_path / "m.sqlite"
    s = MapStore(db)
    assert s.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    rng = np.random.default_rng(0)
    pid, _ = _ingest(s, truth, rng, 0, 0)
    assert pid is not None
    again, _ = _ingest(s, truth, rng, 0, 1)  # the same source: nothing added
    assert again is None and len(s.passes("line-1")) == 1
    n_est = s.conn.execute("SELECT COUNT(*) FROM estimates").fetchone()[0]
    with pytest.raises(sqlite3.Error):  # a pass that fails mid-write leaves nothing behind
        s.add_pass({**vars(s.passes("line-1")[0]), "source_hash": "broken"}, [(1.0, 2.0, 3.0, 4.0), (1.0, 2.0)])
    assert len(s.passes("line-1")) == 1 and s.conn.execute("SELECT COUNT(*) FROM estimates").fetchone()[0] == n_est
    with pytest.raises(StoreError, match="known: line-1"):
        s.require_track("line-9")
    s.conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION + 1),))
    s.close()
    with pytest.raises(StoreError, match="newer"):
        MapStore(db)


def test_alignment_recovers_offset_and_scale_within_a_sleeper(truth):
    rng = np.random.default_rng(1)
    c0, k0, _ = _pass(truth, rng, rel_sd=0.01)
    for shift, scale in ((2.7, 1.004), (-3.0, 0.995), (0.4, 1.0)):
        c, k, _ = _pass(truth, rng, shift=shift, scale=scale, rel_sd=0.02)
        al = fusion.align(c, k, c0, k0, LS)
        assert al.ok
        # where the pass's sleepers land against where they truly are
        err = np.abs(al.scale * c + al.shift_m - (scale * c + shift))
        assert np.max(err) < LS, (shift, scale, al)


def test_fusion_beats_one_pass_and_one_bad_pass_does_not_pull_it(tmp_path, truth):
    s = MapStore(tmp_path / "m.sqlite")
    rng = np.random.default_rng(2)
    shifts = [0.0, 1.8, -2.4, 0.9, -1.1, 2.2]
    for i, sh in enumerate(shifts):
        _ingest(s, truth, rng, i, i, shift=sh, scale=1.0 + 0.001 * (i % 3 - 1))
    assert all(p.fused for p in s.passes("line-1"))
    f = service.fused(s, "line-1", LS)
    ok = f.passes == len(shifts)
    kt = np.interp(f.chainage[ok], *truth)
    fused_err = np.sqrt(np.mean((f.stiffness[ok] / kt - 1) ** 2))
    assert fused_err < 0.6 * 0.02  # six passes of 2 % each: about 2 / sqrt(6) %
    # a badly fitted pass, 40 % too stiff over 20 m
    _ingest(s, truth, rng, 99, 7, change=lambda c: np.where((c > 60) & (c < 80), 1.4, 1.0))
    g = service.fused(s, "line-1", LS)
    zone = (g.chainage > 62) & (g.chainage < 78)
    assert np.max(np.abs(g.stiffness[zone] / np.interp(g.chainage[zone], *truth) - 1)) < 0.05


def test_a_pass_biased_throughout_with_small_sigmas_does_not_pull_the_map(truth):
    """Three passes: two as their sigmas say (2 %), one 6 % soft all along with 1 % noise and sigmas
    of 1 % (a sleeper grid off, a level carried wrong: its posterior does not know). Per sleeper it
    is no outlier; as a pass it is, and its own variance component takes it out."""
    rng = np.random.default_rng(5)
    passes = [_pass(truth, rng), _pass(truth, rng)]
    c, k, _ = _pass(truth, rng, rel_sd=0.01)
    passes.append((c, 0.94 * k, 0.01 * k))
    grid = np.arange(20, 241) * LS
    f = fusion.fuse(grid, passes, LS)
    ok = f.passes == 3
    bias = float(np.mean(np.log(f.stiffness[ok] / np.interp(f.chainage[ok], *truth))))
    # precision weights alone put the map at 4/6 of the bad pass's bias (its weight is 4x each other's)
    naive = 4.0 / 6.0 * np.log(0.94)
    assert abs(bias) < 0.25 * abs(naive), (bias, naive)
    # and the fused sigma says how far apart the passes are, not 1/sqrt(6) of the smallest
    assert float(np.median(f.stddev[ok] / f.stiffness[ok])) > 0.01


def test_a_new_loss_is_one_alert_zone_and_noise_raises_none(tmp_path, truth):
    s = MapStore(tmp_path / "m.sqlite")
    rng = np.random.default_rng(3)
    for i in range(3):  # first epoch
        _ingest(s, truth, rng, i, i, shift=0.5 * i)
    assert [a for a in service.refresh_alerts(s, "line-1", LS) if a["kind"] != "soft_spot"] == []
    for i in range(3, 6):  # 60 days later, noise only
        _ingest(s, truth, rng, i, 60 + i, shift=-0.4 * (i - 3))
    assert [a for a in service.refresh_alerts(s, "line-1", LS) if a["kind"] != "soft_spot"] == []
    at = 70.0

    def void(c):  # a 35 % loss over about three sleepers
        return np.where(np.abs(c - at) <= 1.5 * LS, 0.65, 1.0)

    for i in range(6, 9):  # and 60 days after that, the void
        _ingest(s, truth, rng, i, 120 + i, shift=0.3 * (i - 6), change=void)
    alerts = [a for a in s.alerts("line-1") if a["kind"] != "soft_spot"]
    assert len(alerts) == 1, alerts
    a = alerts[0]
    assert a["kind"] == "stiffness_loss" and abs(a["chainage_m"] - at) <= 2 * LS
    assert a["change_fraction"] == pytest.approx(-0.35, abs=0.1) and a["z"] < -4


def test_replay_ingests_into_the_map_and_the_commands_read_it(tmp_path, capsys):
    bag = tmp_path / "bag"
    make_bag(bag, dip_profile(n=110, centre=55.0), noise=0.02)
    db = tmp_path / "map.sqlite"
    args = ["replay", str(bag), "--solver", "sleepers", "--quiet", "--map", str(db), "--track-id", "T1",
            "--vehicle-id", "unit-3"]
    assert main(args + ["--out", str(tmp_path / "o1")]) == 0
    assert main(args + ["--out", str(tmp_path / "o2")]) == 0  # the same bag again: nothing added
    assert "nothing added" in capsys.readouterr().err
    assert main(["map", "passes", str(db), "--track-id", "T1", "--out", str(tmp_path / "p.csv")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "p.csv")))
    assert len(rows) == 1 and rows[0]["vehicle_id"] == "unit-3" and rows[0]["start_utc"].startswith("2026-01-01")
    assert main(["map", "export", str(db), "--track-id", "T1", "--out", str(tmp_path / "e.csv")]) == 0
    ex = list(csv.DictReader(open(tmp_path / "e.csv")))
    assert list(ex[0]) == ["chainage_m", "stiffness_n_per_m", "stddev_n_per_m", "passes"] and len(ex) >= 30
    assert main(["map", "alerts", str(db), "--track-id", "T1", "--out", str(tmp_path / "a.csv")]) == 0
    assert main(["map", "export", str(db), "--track-id", "nope", "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "unknown track id 'nope'" in err and "T1" in err and "Traceback" not in err
    assert main(["map", "export", str(tmp_path / "none.sqlite"), "--track-id", "T1", "--out", "x.csv"]) == 2


def test_each_map_verb_has_its_own_options_and_help(capsys):
    """`tsma map` has real subcommands (issue 33): each verb's --help lists its own options only, and
    another verb's option is a usage error of one line, status 2."""
    own = {"passes": ["--out"], "export": ["--out", "--prior", "--start-m", "--end-m", "--since", "--until"],
           "alerts": ["--out"], "report": ["--html"],
           "solve": ["--since", "--until", "--rebuild", "--config", "--out", "--workers", "--scheduler", "--quiet"],
           "ingest": ["--map", "--vehicle-id"]}
    for verb, options in own.items():
        assert main(["map", verb, "--help"]) == 0
        text = capsys.readouterr().out
        assert all(o in text for o in options), verb
        others = {o for v, opts in own.items() if v != verb for o in opts} - set(options)
        assert not [o for o in others if o in text], verb
    assert main(["map", "passes", "m.sqlite", "--track-id", "T", "--out", "p.csv", "--workers", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unrecognized arguments: --workers 2" in err
    assert main(["map", "report", "m.sqlite", "--track-id", "T"]) == 2  # no --html
    assert "--html" in capsys.readouterr().err



@pytest.fixture(scope="module")
def three_bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    for i in range(3):
        make_bag(d / f"pass-{i}", dip_profile(n=110, centre=55.0), noise=0.02, seed=i)
    (d / "broken.mcap").write_bytes(b"not a bag at all")
    return d


def test_batch_on_a_local_cluster_ingests_each_bag_once_and_records_a_failure(three_bags, tmp_path, capsys):
    db = tmp_path / "map.sqlite"
    args = ["batch", str(three_bags), "--map", str(db), "--track-id", "T", "--workers", "2", "--quiet",
            "--out", str(tmp_path / "outs")]
    assert main(args) == 1  # the broken bag failed; the others are in
    out = capsys.readouterr()
    assert "3 ingested" in out.out and "1 failed" in out.out and "broken.mcap" in out.err
    s = MapStore(db)
    assert len(s.passes("T")) == 3
    s.close()
    assert (tmp_path / "outs" / "batch_failures.csv").exists()
    assert main(args) == 1  # again: nothing added twice
    assert "0 ingested" in capsys.readouterr().out
    s = MapStore(db)
    assert len(s.passes("T")) == 3


def test_batch_runs_on_an_external_scheduler(three_bags, tmp_path):
    import os
    import socket
    import subprocess
    import sys
    from pathlib import Path

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    dask = str(Path(sys.executable).with_name("dask"))
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--dashboard-address", ":0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env=env)
    worker = subprocess.Popen([dask, "worker", f"tcp://127.0.0.1:{port}", "--nworkers", "1", "--nthreads", "1",
                               "--dashboard-address", ":0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=env)
    try:  # no wait for the worker: the batch's tasks queue on the scheduler until it joins
        db = tmp_path / "map.sqlite"
        bags = [str(three_bags / "pass-0"), str(three_bags / "pass-1")]
        code = main(["batch", *bags, "--map", str(db), "--track-id", "T", "--scheduler", f"tcp://127.0.0.1:{port}",
                     "--quiet"])
        assert code == 0
        s = MapStore(db)
        assert len(s.passes("T")) == 2
    finally:
        worker.terminate()
        sched.terminate()
        worker.wait(30)
        sched.wait(30)


def test_the_report_is_one_page_that_a_real_browser_draws(tmp_path, truth):

    s = MapStore(tmp_path / "m.sqlite")
    rng = np.random.default_rng(4)
    for i in range(3):
        _ingest(s, truth, rng, i, 10 * i, shift=0.3 * i)
    s.close()
    page = tmp_path / "r.html"
    assert main(["map", "report", str(tmp_path / "m.sqlite"), "--track-id", "line-1", "--html", str(page)]) == 0
    text = page.read_text()
    assert "http://" not in text.replace("http://www.w3.org/2000/svg", "") and "https://" not in text  # offline
    dom = browser_dom(page, tmp_path / "profile")
    assert 'data-drawn="1"' in dom  # the script ran to its end
    assert dom.count('class="pass"') == 3 and dom.count('class="cell"') > 100
    fused_d = dom.split('class="fused"')[0].rsplit("<path", 1)[1]
    assert fused_d.count("L") > 100  # the fused line has its points


def _writer(db, n):
    rng = np.random.default_rng(9)
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=150.0, seed=3)
    s = MapStore(db)
    for i in range(n):
        c, k, sd = _pass((prof.chainage, prof.stiffness), rng, shift=0.1 * i)
        service.ingest(s, "line-1", f"w{i}", f"w{i}", "u", T0 + i * DAY_NS, 30.0, "sleepers", cfg, c, k, sd,
                       refresh=False)
    s.close()


def test_a_reader_sees_whole_passes_while_another_process_writes(tmp_path, truth):
    import multiprocessing as mp

    db = tmp_path / "m.sqlite"
    MapStore(db).close()
    proc = mp.get_context("spawn").Process(target=_writer, args=(str(db), 25))
    proc.start()
    reader = MapStore(db)
    whole = _pass(truth, np.random.default_rng(0))[0].size  # the sleepers a pass has
    seen = set()
    while proc.is_alive() or len(seen) < 25:
        for p in reader.passes("line-1") if "line-1" in reader.tracks() else []:
            rows = reader.estimates(p.id)
            assert len(rows) == whole, (p.id, len(rows))  # a pass is there whole, or not at all
            seen.add(p.id)
        if not proc.is_alive() and len(seen) < 25:
            break
    proc.join(60)
    assert proc.exitcode == 0 and len(seen) == 25


def test_a_batch_killed_midway_loses_no_finished_pass_and_a_rerun_duplicates_none(three_bags, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    db = tmp_path / "map.sqlite"
    cmd = [sys.executable, "-m", "tsma_ros.cli", "batch", str(three_bags), "--map", str(db), "--track-id", "T",
           "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    end = time.monotonic() + 240
    n = 0
    while time.monotonic() < end and n < 1:
        time.sleep(0.5)
        if db.exists():
            try:
                s = MapStore(db)
                n = len(s.passes("T")) if "T" in s.tracks() else 0
                s.close()
            except StoreError:
                n = 0
    assert n >= 1, "no pass was ingested before the deadline"
    os.killpg(proc.pid, signal.SIGKILL)  # the client and its cluster, mid-batch
    proc.wait(30)
    s = MapStore(db)
    before = {p.source_hash: len(s.estimates(p.id)) for p in s.passes("T")}
    s.close()
    assert before and all(v > 0 for v in before.values())
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=300).returncode == 1  # the broken bag
    s = MapStore(db)
    after = [p.source_hash for p in s.passes("T")]
    assert len(after) == len(set(after)) == 3 and set(before) <= set(after)


def test_the_nodes_pass_is_ingested_phase_by_phase_and_aligned_when_it_can_be(tmp_path, truth):
    """LiveIngest (the node's map_db): the first pass defines the frame at its first phase; a later
    pass, 2.2 m and 0.3 % off, is stored at once and fused with its offset found once it has
    enough sleepers; each phase is its own transaction, so a reader sees whole phases."""
    db = tmp_path / "live.sqlite"
    rng = np.random.default_rng(5)
    cfg = make_config()

    def drive(shift, scale, start_ns):
        live = service.LiveIngest(db, "line-1", "unit-7", "sleepers", cfg, align_after=60)
        c, k, sd = _pass(truth, rng, shift=shift, scale=scale)
        for i in range(0, c.size - 14, 15):  # phases of 15 sleepers
            live.add(c[i:i + 15], k[i:i + 15], sd[i:i + 15], start_ns, 33.0)
            yield live, i + 15
        live.close()

    for live, _n in drive(0.0, 1.0, T0):
        assert live.fused and live.error == ""  # the track's first pass: its frame at once
    steps = []
    for live, n in drive(2.2, 1.003, T0 + DAY_NS):
        steps.append((n, live.fused))
        reader = MapStore(db)
        assert len(reader.estimates(live.pass_id)) == n  # whole phases only
        reader.close()
    assert not steps[0][1] and steps[-1][1]  # stored, then fused once it had enough sleepers
    assert min(n for n, f in steps if f) >= 60
    s = MapStore(db)
    p1, p2 = s.passes("line-1")
    assert p2.fused and p2.source == "tsma_node" and p2.vehicle_calibration == "table1"
    c2 = np.array(s.estimates(p2.id))[:, 0]
    assert np.max(np.abs(p2.scale * c2 + p2.shift_m - (1.003 * c2 + 2.2))) < LS
    s.close()
