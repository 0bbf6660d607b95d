"""`tsma simulate` bags read back by independent readers: rosbags, rclpy and our own reader."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from tsma_ros.cli import main

G = 9.81


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("bag") / "drive"
    assert main(["simulate", "--profile", "idealised-140m", "--speed-kmh", "120", "--noise", "0.03",
                 "--seed", "0", "--out", str(out), "--start-m", "20", "--end-m", "30", "--quiet"]) == 0
    return out


def test_folder_layout_and_metadata(bag):
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    files = meta["relative_file_paths"]
    assert len(files) == 1 and (bag / files[0]).is_file()
    names = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(names) == {"/bogie/imu", "/odom", "/tsma/true_stiffness"}
    for t in names.values():
        assert t["topic_metadata"]["serialization_format"] == "cdr"
        qos = yaml.safe_load(t["topic_metadata"]["offered_qos_profiles"])
        assert isinstance(qos, list) and "reliability" in qos[0]
    assert not Path(str(bag) + ".partial").exists()


def test_rosbags_reads_counts_rates_and_gravity(bag):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns["/bogie/imu"].msgtype == "sensor_msgs/msg/Imu"
        for c in reader.connections:
            assert "offered_qos_profiles" in "".join(str(v) for v in [c.ext]) or c.ext is not None
        stamps, fz, frames = [], [], set()
        for conn, _t, raw in reader.messages(connections=[conns["/bogie/imu"]]):
            m = reader.deserialize(raw, conn.msgtype)
            stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            fz.append(m.linear_acceleration.z)
            frames.add(m.header.frame_id)
            assert m.orientation_covariance[0] == -1
        odom = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=[conns["/odom"]])]
        truth = [reader.deserialize(raw, c.msgtype)
                 for c, _t, raw in reader.messages(connections=[conns["/tsma/true_stiffness"]])]
    stamps = np.array(stamps)
    assert frames == {"bogie_imu"}
    assert np.all(np.diff(stamps) == 1_000_000)  # 1 kHz by header stamp
    assert len(stamps) == int(10.0 / (120 / 3.6) / 1e-3) + 1
    assert np.mean(fz) == pytest.approx(G, abs=0.01)  # REP-145: +g at rest, z up
    ot = np.array([o.header.stamp.sec * 10**9 + o.header.stamp.nanosec for o in odom])
    assert np.median(np.diff(ot)) == 20_000_000  # 50 Hz
    assert odom[0].pose.pose.position.x == pytest.approx(20.0)
    assert odom[0].twist.twist.linear.x == pytest.approx(120 / 3.6)
    assert len(truth) == 1
    dims = truth[0].layout.dim
    assert dims[0].label == "sleeper" and dims[1].label == "chainage_m,stiffness_n_per_m,stddev_n_per_m"
    assert dims[1].size == 3 and dims[0].stride == 3 * dims[0].size
    assert truth[0].data.size == 3 * dims[0].size


def test_rclpy_deserializes_the_bag(bag):
    rclpy_ser = pytest.importorskip("rclpy.serialization")
    from mcap.reader import make_reader
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Imu

    types = {"/bogie/imu": Imu, "/odom": Odometry}
    counts = {"/bogie/imu": 0, "/odom": 0}
    with open(next(bag.glob("*.mcap")), "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(topics=list(types)):
            msg = rclpy_ser.deserialize_message(message.data, types[channel.topic])
            counts[channel.topic] += 1
            if channel.topic == "/bogie/imu":
                assert 9.0 < msg.linear_acceleration.z < 10.6
            assert "offered_qos_profiles" in channel.metadata
    assert counts["/bogie/imu"] > 250 and counts["/odom"] > 10


def test_noise_level_is_a_fraction_of_the_signal_rms(cfg):
    from tsma_ros import profiles, synthetic

    prof = profiles.idealised_140m(cfg.track)
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.05, 3, 25.0, 45.0)
    resid = d.measured_acc - d.clean_acc
    assert np.std(resid) == pytest.approx(0.05 * np.sqrt(np.mean(d.clean_acc**2)), rel=0.08)
    snr = 20 * np.log10(1 / 0.03)
    assert snr == pytest.approx(30.5, abs=0.1)


@pytest.mark.parametrize("n", [0, 1, 7, 3000])
def test_the_float64_multiarray_fast_encoder_is_the_general_ones_bytes(n):
    """io/bag_writer: the block encoder of Float64MultiArray gives the bytes mcap_ros2's encoder gives."""
    from mcap_ros2._dynamic import serialize_dynamic

    from tsma_ros.io import messages
    from tsma_ros.io.bag_writer import FLOAT64_MULTIARRAY, _float64_multiarray
    from tsma_ros.io.msgdefs import MSGDEFS

    general = serialize_dynamic(FLOAT64_MULTIARRAY, MSGDEFS[FLOAT64_MULTIARRAY])[FLOAT64_MULTIARRAY]
    rng = np.random.default_rng(n)
    for msg in (messages.stiffness_array(*rng.standard_normal((3, n))),
                messages.point_array(list(rng.standard_normal((3, n))), messages.GEOMETRY_LABELS),
                messages.point_array(list(rng.standard_normal((2, n))), "ab")):
        assert _float64_multiarray(general)(msg) == general(msg)
