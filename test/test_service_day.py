"""Issue 17: what the node keeps is bounded, and a node that falls behind degrades before it drops."""

import csv

import numpy as np
import pytest
from helpers import dip_profile, make_bag

from tsma_ros.config import make_config
from tsma_ros.inference.phases import PhaseResult
from tsma_ros.io import bag_reader
from tsma_ros.io.outputs import OutputDir, ProfileStore
from tsma_ros.live import LiveInference, LiveInput, degraded_config


def _result(i: int, n: int = 15, spacing: float = 0.545) -> PhaseResult:
    c = (i * n + np.arange(n)) * spacing
    r = PhaseResult(i, float(c[0]), float(c[-1] + spacing), "inferred", "")
    r.chainage, r.stiffness, r.stddev = c, np.full(n, 6e7), np.full(n, 1e5)
    r.length_m, r.speed = n * spacing, 33.3
    return r


def test_the_profile_window_keeps_the_latest_sleepers_only():
    store = ProfileStore(window_m=100.0)
    for i in range(200):  # 1635 m of line
        store.add(_result(i))
    c, _, _ = store.arrays()
    assert c.max() == pytest.approx(199 * 15 * 0.545 + 14 * 0.545)
    assert c.max() - c.min() <= 100.0 + 1e-9
    assert len(store) == pytest.approx(100.0 / 0.545, abs=1)
    unbounded = ProfileStore()
    for i in range(200):
        unbounded.add(_result(i))
    assert len(unbounded) == 200 * 15  # replay keeps everything


def test_the_files_keep_every_sleeper_and_the_profile_is_recorded_at_its_period(tmp_path):
    out = OutputDir(tmp_path / "o", profile_window_m=50.0, profile_every_s=1.0)
    for i in range(40):  # one phase every 0.25 s of stamps
        out.phase_done(_result(i), 10**9 + i * 250_000_000)
    out.close()
    rows = list(csv.DictReader(open(tmp_path / "o" / "profile.csv")))
    assert len(rows) == 40 * 15
    data = bag_reader.read_bag(tmp_path / "o")
    assert len(data.topics["/tsma/stiffness"].payloads) == 40
    prof = data.topics["/tsma/profile"]
    # every 4th phase (1 s), and the last one at close
    assert len(prof.payloads) == 10 + 1
    last = bag_reader.decoder(prof)(prof.payloads[-1])
    rows_last = np.asarray(last.data).reshape(-1, 3)
    assert rows_last[-1, 0] == pytest.approx(float(_result(39).chainage[-1]))
    assert np.ptp(rows_last[:, 0]) <= 50.0 + 1e-9


@pytest.fixture(scope="module")
def long_drive(tmp_path_factory):
    d = tmp_path_factory.mktemp("day")
    make_bag(d / "bag", dip_profile(n=160, centre=80.0), noise=0.02)  # 7 phases
    data = bag_reader.read_bag(d / "bag")
    dec_i, dec_o = bag_reader.decoder(data.topics["/bogie/imu"]), bag_reader.decoder(data.topics["/odom"])
    imu = [dec_i(p) for p in data.topics["/bogie/imu"].payloads]
    odom = [dec_o(p) for p in data.topics["/odom"].payloads]
    return imu, odom


def _feed_all(live, imu, odom):
    inp = LiveInput()

    def st(m):
        return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec

    events = sorted([(st(m), 0, m) for m in imu] + [(st(m), 1, m) for m in odom], key=lambda e: (e[0], e[1]))
    for t, kind, m in events:  # everything at once: far faster than any worker
        if kind == 0:
            inp.add_imu(t, m.linear_acceleration.z)
        else:
            inp.add_odom(t, m.pose.pose.position.x, m.twist.twist.linear.x)
    live.poll(inp)
    return inp


def test_a_node_that_falls_behind_degrades_before_it_drops(long_drive, tmp_path):
    imu, odom = long_drive
    cfg = make_config()
    got = []
    out = OutputDir(tmp_path / "o", profile_window_m=2000.0, profile_every_s=60.0)
    live = LiveInference(cfg, out, solver="sleepers", backlog=100, degrade_at=2,
                         on_result=lambda r, m: got.append(r))
    _feed_all(live, imu, odom)
    assert live.wait_idle(300)
    live.stop()
    out.close()
    assert len(got) >= 6 and live.dropped == 0
    assert all(r.status == "inferred" for r in got), [(r.status, r.reason) for r in got]
    cheap = [r for r in got if "degraded" in r.reason]
    assert cheap and live.degraded == len(cheap)
    assert "degraded" not in got[-1].reason  # nothing was waiting behind the last one
    rows = list(csv.DictReader(open(tmp_path / "o" / "phases.csv")))
    assert sum("degraded" in r["reason"] for r in rows) == len(cheap)
    assert live.pipeline.results == []  # the node keeps counts, not every fitted acceleration
    # the stepper keeps the sleepers its next phase reads, not the whole line
    assert len(live.pipeline.stepper.known) <= cfg.phases.known + cfg.phases.kept


def test_the_cheaper_solve_is_cheaper_on_the_same_model():
    cfg = make_config()
    for solver in ("ce", "lsq", "sleepers"):
        cheap = degraded_config(cfg, solver)
        assert (cheap.track, cheap.vehicle, cheap.integrator, cheap.phases) == (
            cfg.track, cfg.vehicle, cfg.integrator, cfg.phases)
        assert cheap != cfg
    assert degraded_config(cfg, "ce").ce.population < cfg.ce.population
    assert degraded_config(cfg, "sleepers").sleepers.max_iterations < cfg.sleepers.max_iterations


def test_a_long_standstill_with_the_imu_running_holds_bounded_memory_and_loses_no_phase(long_drive):
    """The train stands for minutes (odometry says speed 0, the IMU runs on), then drives on."""
    imu, odom = long_drive

    def st(m):
        return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec

    stop_at = len(imu) // 3
    t_stop = st(imu[stop_at])
    x_stop = float(np.interp(t_stop, [st(m) for m in odom], [m.pose.pose.position.x for m in odom]))
    stand_ns = 200 * 10**9  # 200 s in the station
    got = []
    live = LiveInference(make_config(), None, solver="sleepers", backlog=100, on_result=lambda r, m: got.append(r))
    inp = LiveInput(max_buffer_s=30.0)
    events = [(st(m), 0, m.linear_acceleration.z, 0.0, 0.0) for m in imu[:stop_at]]
    events += [(st(m), 1, 0.0, m.pose.pose.position.x, m.twist.twist.linear.x) for m in odom if st(m) < t_stop]
    step = 1_000_000
    for i in range(stand_ns // step):  # the station: 1 kHz IMU, 50 Hz odometry at a standstill
        t = t_stop + i * step
        events.append((t, 0, 9.81, 0.0, 0.0))
        if i % 20 == 0:
            events.append((t, 1, 0.0, x_stop, 0.0))
    events += [(st(m) + stand_ns, 0, m.linear_acceleration.z, 0.0, 0.0) for m in imu[stop_at:]]
    events += [(st(m) + stand_ns, 1, 0.0, m.pose.pose.position.x, m.twist.twist.linear.x)
               for m in odom if st(m) >= t_stop]
    peak = 0
    for n, (t, kind, fz, x, v) in enumerate(sorted(events, key=lambda e: (e[0], e[1]))):
        if kind == 0:
            inp.add_imu(t, fz)
        else:
            inp.add_odom(t, x, v)
        if n % 2000 == 0:
            live.poll(inp)
            peak = max(peak, len(inp))
    live.poll(inp)
    assert live.wait_idle(300)
    live.stop()
    assert peak <= 31_000 + 1024  # 30 s of samples and one check's worth, not 200 s
    assert inp.counters.trimmed > 150_000
    # every phase accounted for: the one across the stop skipped with its reason, the rest inferred
    assert [r.index for r in got] == list(range(len(got))) and len(got) >= 6
    skipped = [r for r in got if r.status != "inferred"]
    assert 1 <= len(skipped) <= 2 and all(r.reason for r in skipped), [(r.status, r.reason) for r in got]
    assert got[0].status == "inferred" and got[-1].status == "inferred"
