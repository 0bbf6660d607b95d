"""Bad samples and faults: rejected and counted, or recorded as failed, never a crash."""

import numpy as np
from helpers import dip_profile, fast_config, make_bag

from tsma_ros.inference import phases as phases_mod
from tsma_ros.inference.phases import PhaseStepper, first_sleeper, spec
from tsma_ros.io import bag_reader, measurements
from tsma_ros.io.measurements import clean


def test_clean_rejects_absurd_duplicates_and_orders_by_stamp():
    t = np.array([3, 1, 2, 2, 4, 5], dtype=np.int64) * 1_000_000
    f = np.array([9.8, 9.7, 9.9, 9.6, 600.0, np.nan])
    s = clean(t, f, np.array([0, 10_000_000], dtype=np.int64), np.array([0.0, 1.0]), np.array([1.0, 1.0]))
    assert s.rejected["absurd"] == 1 and s.rejected["non_finite"] == 1 and s.rejected["duplicate_stamp"] == 1
    assert list(s.imu_t) == [1_000_000, 2_000_000, 3_000_000]
    assert list(s.imu_fz) == [9.7, 9.9, 9.8]  # by stamp; the first of a duplicated stamp is kept


def test_an_exception_in_a_phase_marks_it_failed_and_the_next_runs(tmp_path, monkeypatch):
    make_bag(tmp_path / "bag", dip_profile(n=80), noise=0.02)
    data = bag_reader.read_bag(tmp_path / "bag")
    meas = measurements.to_grid(measurements.samples_from_bag(data, "/bogie/imu", "/odom"), 1e-3)
    cfg = fast_config(population=12)
    st = PhaseStepper(cfg)
    s_first = first_sleeper(meas.chainage[0], cfg)
    real = phases_mod.simulation.simulate_batch
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 1:
            raise FloatingPointError("injected fault")
        return real(*a, **k)

    monkeypatch.setattr(phases_mod.simulation, "simulate_batch", flaky)
    r0 = st.run(spec(0, s_first, meas.chainage, cfg), meas)
    r1 = st.run(spec(1, s_first, meas.chainage, cfg), meas)
    assert r0.status == "failed" and "injected fault" in r0.reason
    assert r1.status == "inferred"


def test_unwritable_output_reports_an_error_and_still_publishes(tmp_path, monkeypatch):
    from tsma_ros.io.outputs import OutputDir
    from tsma_ros.live import LiveInference, LiveInput

    make_bag(tmp_path / "bag", dip_profile(n=62), noise=0.02)
    data = bag_reader.read_bag(tmp_path / "bag")
    out = OutputDir(tmp_path / "out")

    def disk_full(*_a, **_k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(out, "phase_done", disk_full)
    got = []
    live = LiveInference(fast_config(population=12), out, on_result=lambda r, m: got.append((r, m)))
    inp = LiveInput()
    dec_imu = bag_reader.decoder(data.topics["/bogie/imu"])
    dec_odom = bag_reader.decoder(data.topics["/odom"])
    for p in data.topics["/bogie/imu"].payloads:
        m = dec_imu(p)
        inp.add_imu(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.linear_acceleration.z)
    for p in data.topics["/odom"].payloads:
        m = dec_odom(p)
        inp.add_odom(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.pose.pose.position.x,
                     m.twist.twist.linear.x)
    assert live.poll(inp) == 1
    assert live.wait_idle(60)
    live.stop()
    assert live.output_error and "No space left" in live.output_error
    r, msgs = got[0]
    assert r.status == "inferred" and msgs is not None  # published although nothing could be written
    assert msgs[0]["layout"]["dim"][0]["size"] == 15


def test_the_compile_step_names_its_parts_on_a_wrong_one(capsys):
    """`python -m tsma_ros.warm` (make venv's compile step): a part it does not know is one line
    and exit status 2, before any compiling."""
    from tsma_ros import warm

    assert warm.main(["kernels"]) == 2 and warm.main([]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("kernel|level" in e for e in err)
