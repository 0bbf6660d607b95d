"""Issue 6: runs, restarts, standstill, reversing, odometry faults, frames, runtime parameters."""

import csv
import shutil

import numpy as np
import pytest
from helpers import dip_profile, fast_config, make_bag

from tsma_ros import synthetic
from tsma_ros.cli import main
from tsma_ros.config import GRAVITY, make_config
from tsma_ros.inference.phases import PhaseStepper, first_sleeper, spec
from tsma_ros.io import bag_reader, measurements, messages
from tsma_ros.io.bag_writer import RELIABLE_QOS, SENSOR_QOS, BagWriter
from tsma_ros.live import LiveInference, LiveInput
from tsma_ros.replay import replay

# The sleepers solver is fast enough for these tests to run whole drives. The test drives last
# about a second, so a jump back of a quarter second already marks a new run.
SLEEPERS = make_config({"phases": {"new_run_after_s": 0.25}})


def _phases(d):
    return list(csv.DictReader(open(d / "phases.csv")))


def _profile_rows(d):
    return list(csv.DictReader(open(d / "profile.csv")))


def _stamp(m):
    return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec


def _decoded(bag):
    data = bag_reader.read_bag(bag)
    imu = [bag_reader.decoder(data.topics["/bogie/imu"])(p) for p in data.topics["/bogie/imu"].payloads]
    odom = [bag_reader.decoder(data.topics["/odom"])(p) for p in data.topics["/odom"].payloads]
    return data, imu, odom


def _feed(inp, imu, odom, t_shift=0):
    """Messages to a LiveInput in stamp order, as a player would send them."""
    events = [(_stamp(m) + t_shift, 0, m) for m in imu] + [(_stamp(m) + t_shift, 1, m) for m in odom]
    for t, kind, m in sorted(events, key=lambda e: (e[0], e[1])):
        if kind == 0:
            inp.add_imu(t, m.linear_acceleration.z, m.header.frame_id)
        else:
            inp.add_odom(t, m.pose.pose.position.x, m.twist.twist.linear.x)


@pytest.fixture(scope="module")
def drive_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("rel")
    make_bag(d / "bag", dip_profile(n=80, centre=40.0), noise=0.02)
    return d / "bag"


def _looped(src, dst):
    """The bag recorded twice into one file: the second pass's header stamps jump back."""
    data = bag_reader.read_bag(src)
    span = max(max(td.log_times) for td in data.topics.values()) - min(min(td.log_times) for td in data.topics.values())
    with BagWriter(dst) as w:
        w.add_topic("/bogie/imu", "sensor_msgs/msg/Imu", SENSOR_QOS)
        w.add_topic("/odom", "nav_msgs/msg/Odometry", RELIABLE_QOS)
        for lap in range(2):
            msgs = sorted((t, topic, p) for topic in ("/bogie/imu", "/odom")
                          for t, p in zip(data.topics[topic].log_times, data.topics[topic].payloads, strict=True))
            for t, topic, p in msgs:
                w.write_raw(topic, p, t + lap * (span + 10**9))


def test_looped_bag_replays_as_two_runs_and_keeps_both(tmp_path, drive_bag, capsys):
    _looped(drive_bag, tmp_path / "looped")
    s = replay(tmp_path / "looped", tmp_path / "out", SLEEPERS, solver="sleepers", progress=False)
    assert s.runs == 2
    rows = _phases(tmp_path / "out")
    numbers = [int(r["phase"]) for r in rows]
    assert numbers == list(range(len(rows))) and len(rows) == 2 * (len(rows) // 2) >= 4
    second = rows[len(rows) // 2]
    assert "jumped back" in second["reason"] and second["status"] == "inferred"
    assert all(r["status"] == "inferred" for r in rows)
    c = [float(r["chainage_m"]) for r in _profile_rows(tmp_path / "out")]
    assert len(c) == 2 * len(set(c))  # the same sleepers, measured twice, both kept
    assert "jumped back" in capsys.readouterr().err


def test_resume_after_a_crash_appends_without_duplicating_phases(tmp_path, drive_bag):
    full = tmp_path / "full"
    assert main(["replay", str(drive_bag), "--out", str(full), "--solver", "sleepers", "--quiet"]) == 0
    want = _phases(full)
    assert len(want) >= 2
    crashed = tmp_path / "crashed"
    shutil.copytree(full, crashed)
    # a power cut after phase 0: the CSVs hold it and half a line of phase 1, the mcap is cut short
    for name, keep in (("phases.csv", 2), ("profile.csv", 16)):
        lines = (crashed / name).read_text().splitlines(keepends=True)
        (crashed / name).write_text("".join(lines[:keep]) + lines[keep][: len(lines[keep]) // 2])
    mcap = crashed / "stiffness.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    (crashed / "metadata.yaml").unlink()
    assert main(["replay", str(drive_bag), "--out", str(crashed), "--solver", "sleepers", "--quiet"]) == 2
    assert main(["replay", str(drive_bag), "--out", str(crashed), "--solver", "sleepers", "--quiet",
                 "--resume"]) == 0
    got = _phases(crashed)
    assert [r["phase"] for r in got] == [r["phase"] for r in want]
    assert [(r["start_m"], r["end_m"]) for r in got] == [(r["start_m"], r["end_m"]) for r in want]
    c = [r["chainage_m"] for r in _profile_rows(crashed)]
    assert len(c) == len(set(c)) == 15 * len(want)
    # the loaded level: the crash's rows past phase 0 dropped and written again, once each
    geo_got = (crashed / "geometry.csv").read_text().splitlines()
    geo_want = (full / "geometry.csv").read_text().splitlines()
    assert len(geo_got) == len(geo_want) > 30
    assert [r.split(",")[0] for r in geo_got] == [r.split(",")[0] for r in geo_want]
    data = bag_reader.read_bag(crashed)  # a complete bag again, every phase published once
    assert not data.truncated and len(data.topics["/tsma/stiffness"].payloads) == len(want)
    # resuming a finished folder records nothing new
    assert main(["replay", str(drive_bag), "--out", str(crashed), "--solver", "sleepers", "--quiet",
                 "--resume"]) == 0
    assert len(_phases(crashed)) == len(want)


def test_live_input_starts_a_new_run_when_stamps_jump_back(tmp_path, drive_bag):
    from tsma_ros.io.outputs import OutputDir

    _, imu, odom = _decoded(drive_bag)
    out = OutputDir(tmp_path / "out")
    got = []
    # every phase gets the full solve (degrade_at 0): the runs are compared phase for phase
    # and no deadline: the whole recording is fed at once, far faster than a train
    live = LiveInference(SLEEPERS.replace(phases={"deadline": False}), out, solver="sleepers",
                         on_result=lambda r, m: got.append(r), degrade_at=0)
    inp = LiveInput(new_run_after_s=0.25)
    _feed(inp, imu, odom)
    n1 = live.poll(inp)
    _feed(inp, imu, odom)  # the recording starts over: same stamps again
    assert inp.run == 2 and "jumped back" in inp.run_note
    n2 = live.poll(inp)
    assert live.wait_idle(60)
    live.stop()
    out.close()
    assert n1 == n2 >= 2 and len(got) == n1 + n2
    assert [r.index for r in got] == list(range(n1 + n2))
    assert all(r.status == "inferred" for r in got)
    assert "jumped back" in got[n1].reason
    assert np.allclose(got[0].stiffness, got[n1].stiffness, rtol=1e-9)  # a new run starts like the first


def _stitched(drive, i_stop, hold_samples, reverse_m=0.0):
    """The drive with a stop at sample i_stop: standing (or backing reverse_m and returning) for
    hold_samples, then going on. Returns IMU (t, fz) and odometry (t, x, v) arrays."""
    dt_ns = 1_000_000
    n = drive.time_s.size
    t = np.arange(n + hold_samples, dtype=np.int64) * dt_ns + synthetic.T0_NS
    rng = np.random.default_rng(0)
    hold = GRAVITY + 0.005 * rng.standard_normal(hold_samples)  # at rest: gravity and sensor noise
    fz = np.r_[GRAVITY - drive.measured_acc[:i_stop], hold, GRAVITY - drive.measured_acc[i_stop:]]
    c_stop = drive.chainage[i_stop]
    phase = np.linspace(0, np.pi, hold_samples)
    x_hold = c_stop - reverse_m * np.sin(phase)
    v_hold = -reverse_m * np.pi / (hold_samples * 1e-3) * np.cos(phase) if reverse_m else np.zeros(hold_samples)
    x = np.r_[drive.chainage[:i_stop], x_hold, drive.chainage[i_stop:]]
    v = np.r_[np.full(i_stop, drive.speed), v_hold, np.full(n - i_stop, drive.speed)]
    k = np.arange(0, t.size, 20)
    return (t, fz), (t[k], x[k], v[k])


@pytest.mark.parametrize("reverse_m, needle", [(0.0, "below the minimum"), (2.0, "reversing")])
def test_live_standstill_and_reversing_skip_their_phase_and_inference_resumes(tmp_path, reverse_m, needle):
    prof = dip_profile(n=130, centre=100.0)
    drive = synthetic.simulate_drive(prof, make_config(), 120.0, 0.02, 3)
    i_stop = int(np.searchsorted(drive.chainage, 30.0))  # inside the second or third phase
    (ti, fz), (to, x, v) = _stitched(drive, i_stop, 3000, reverse_m)
    got = []
    live = LiveInference(SLEEPERS, None, solver="sleepers", backlog=1000, on_result=lambda r, m: got.append(r))
    inp = LiveInput()
    events = sorted([(a, 0, b, 0.0) for a, b in zip(ti, fz, strict=True)]
                    + [(a, 1, b, c) for a, b, c in zip(to, x, v, strict=True)], key=lambda e: (e[0], e[1]))
    for i, (t, kind, a, b) in enumerate(events):
        if kind == 0:
            inp.add_imu(int(t), float(a))
        else:
            inp.add_odom(int(t), float(a), float(b))
        if i % 5000 == 0:
            live.poll(inp)
    live.poll(inp)
    assert live.wait_idle(120)
    live.stop()
    status = [r.status for r in got]
    assert "skipped" in status, [(r.status, r.reason) for r in got]
    first_skip = status.index("skipped")
    assert needle in got[first_skip].reason
    assert status[0] == "inferred" and status[-1] == "inferred"  # before the stop, and after it again
    assert got[first_skip].start_m - 8.2 <= 30.0 <= got[first_skip].end_m + 8.2


def _meas(bag):
    data = bag_reader.read_bag(bag)
    return measurements.to_grid(measurements.samples_from_bag(data, "/bogie/imu", "/odom"), 1e-3)


@pytest.mark.parametrize("fault, needle", [("braking", "speed changes"), ("jump", "odometry jump"),
                                           ("gap", "odometry gap")])
def test_odometry_faults_skip_the_phase_with_a_reason(drive_bag, fault, needle):
    cfg = fast_config(population=8)
    meas = _meas(drive_bag)
    sp = spec(0, first_sleeper(meas.chainage[0], cfg), meas.chainage, cfg)
    mid = (sp.j_win0 + sp.j_obj1) // 2
    if fault == "braking":
        meas.speed[mid:] *= 0.7
    elif fault == "jump":
        meas.chainage[mid:] += 2.0
    else:
        meas.odom_age[mid - 150 : mid + 150] = 0.3 - np.abs(np.arange(-150, 150)) * 1e-3  # 0.6 s silent
    r = PhaseStepper(cfg).run(sp, meas)
    assert r.status == "skipped" and needle in r.reason, r.reason


def test_odometry_gap_is_measured_from_the_stamps(tmp_path):
    prof = dip_profile(n=130, centre=60.0)
    drive = synthetic.simulate_drive(prof, make_config(), 120.0, 0.02, 0)
    with BagWriter(tmp_path / "bag") as w:
        w.add_topic("/bogie/imu", "sensor_msgs/msg/Imu", SENSOR_QOS)
        w.add_topic("/odom", "nav_msgs/msg/Odometry", RELIABLE_QOS)
        g0 = drive.time_s.size // 2 // 20 * 20
        for i in range(drive.time_s.size):
            t = synthetic.T0_NS + i * 1_000_000
            if i % 20 == 0 and not g0 < i < g0 + 600:  # 0.6 s without odometry
                w.write("/odom", messages.odometry(t, drive.chainage[i], drive.speed), t)
            w.write("/bogie/imu", messages.imu(t, GRAVITY - drive.measured_acc[i]), t)
    meas = _meas(tmp_path / "bag")
    assert meas.odom_age.max() == pytest.approx(0.3, abs=0.0011)
    cfg = fast_config(population=8)
    s_first = first_sleeper(meas.chainage[0], cfg)
    results = [PhaseStepper(cfg).run(sp, meas) for i in range(12)
               if (sp := spec(i, s_first, meas.chainage, cfg)) is not None]
    assert any(r.status == "skipped" and "odometry gap: 0.6" in r.reason for r in results), [r.reason for r in results]


def test_samples_on_the_wrong_frame_are_rejected_and_counted(tmp_path, capsys):
    prof = dip_profile(n=62, centre=31.0)
    drive = synthetic.simulate_drive(prof, make_config(), 120.0, 0.02, 0)
    with BagWriter(tmp_path / "bag") as w:
        w.add_topic("/bogie/imu", "sensor_msgs/msg/Imu", SENSOR_QOS)
        w.add_topic("/odom", "nav_msgs/msg/Odometry", RELIABLE_QOS)
        for i in range(drive.time_s.size):
            t = synthetic.T0_NS + i * 1_000_000
            if i % 20 == 0:
                w.write("/odom", messages.odometry(t, drive.chainage[i], drive.speed), t)
            frame = "cab_imu" if i % 10 == 5 else "bogie_imu"  # a second sensor on the same topic
            w.write("/bogie/imu", messages.imu(t, GRAVITY - drive.measured_acc[i] + (3.0 if frame == "cab_imu"
                                                                                      else 0.0), frame), t)
    assert main(["replay", str(tmp_path / "bag"), "--out", str(tmp_path / "out"), "--solver", "sleepers",
                 "--imu-frame", "bogie_imu", "--quiet"]) == 0
    line = capsys.readouterr().out
    assert f"wrong_frame {len(range(5, drive.time_s.size, 10))}" in line
    assert all(r["status"] == "inferred" for r in _phases(tmp_path / "out"))


def test_force_and_resume_together_is_a_usage_error(tmp_path, drive_bag, capsys):
    assert main(["replay", str(drive_bag), "--out", str(tmp_path / "o"), "--force", "--resume"]) == 2
    assert "one of them" in capsys.readouterr().err


def test_live_restart_on_the_same_output_folder_appends_without_duplicates(tmp_path, drive_bag):
    """A node killed after its first phase, restarted on the same folder, fed the same data again."""
    from tsma_ros.io.outputs import OutputDir

    _, imu, odom = _decoded(drive_bag)
    out = OutputDir(tmp_path / "out")
    live = LiveInference(SLEEPERS, out, solver="sleepers", backlog=10)
    inp = LiveInput()
    meas = _meas(drive_bag)
    sp0 = spec(0, first_sleeper(meas.chainage[0], SLEEPERS), meas.chainage, SLEEPERS)
    n_first = sp0.j_obj1 + 50  # the data of phase 0, and not of phase 1
    _feed(inp, imu[:n_first], [m for m in odom if _stamp(m) <= _stamp(imu[n_first])])
    live.poll(inp)
    assert live.wait_idle(60)
    live.stop()  # no out.close(): the process dies here, stiffness.mcap has no summary
    first = _phases(tmp_path / "out")
    assert [r["status"] for r in first] == ["inferred"]
    out2 = OutputDir(tmp_path / "out")
    assert out2.recovered.phases == len(first)
    live2 = LiveInference(SLEEPERS, out2, solver="sleepers", backlog=10)
    inp2 = LiveInput()
    _feed(inp2, imu, odom)
    _feed(inp2, imu[-5:], [])  # and a few samples sent twice
    assert inp2.counters.rejected["duplicate_stamp"] == 5
    live2.poll(inp2)
    assert live2.wait_idle(60)
    live2.stop()
    out2.close()
    rows = _phases(tmp_path / "out")
    spans = [(r["start_m"], r["end_m"]) for r in rows]
    assert len(spans) == len(set(spans)) and len(rows) > len(first)
    assert [int(r["phase"]) for r in rows] == list(range(len(rows)))
    assert live2.pipeline.summary.already_done == len(first)
