"""tsma_node: parameters, in-process round trip, DDS round trip across processes, live == offline,
backlog, shutdown. Every test uses its own ROS_DOMAIN_ID."""

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import dip_profile, make_bag

rclpy = pytest.importorskip("rclpy")

ROOT = Path(__file__).resolve().parents[1]
_domains = itertools.count(40 + (os.getpid() % 50))
POP = "12"


def _env(domain: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _node(out: Path, domain: int, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "tsma_ros.node", "--ros-args", "-p", f"output_dir:={out}",
           "-p", f"ce.population:={POP}", "-p", "ce.max_retries:=0", *extra]
    return subprocess.Popen(cmd, env=_env(domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for(proc: subprocess.Popen, needle: str, timeout: float = 30.0) -> str:
    seen = []
    end = time.monotonic() + timeout
    os.set_blocking(proc.stdout.fileno(), False)
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if line:
            seen.append(line)
            if needle in line:
                return "".join(seen)
        else:
            if proc.poll() is not None:
                break
            time.sleep(0.05)
    raise AssertionError(f"'{needle}' not seen; output: {''.join(seen)}")


def _phases(out: Path) -> list[dict]:
    import csv

    with open(out / "phases.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("nodebag")
    make_bag(d / "bag", dip_profile(n=80, centre=40.0), noise=0.02)
    return d / "bag"


def test_yaml_holds_every_declared_default():
    from tsma_ros.params import node_params, yaml_text

    text = (ROOT / "config" / "tsma.yaml").read_text()
    assert text == yaml_text()
    import yaml

    loaded = yaml.safe_load(text)["tsma_node"]["ros__parameters"]
    for p in node_params():
        node = loaded
        for part in p.name.split("."):
            node = node[part]
        assert node == p.default, p.name


@pytest.mark.parametrize("arg, needle", [("ce.population:=-5", "ce.population"),
                                         ("ce.elite:=500", "ce.elite"),
                                         ("solver:=magic", "solver"),
                                         ("vehicle_file:=/no/such/vehicle.yaml", "vehicle file not found")])
def test_invalid_parameter_stops_startup(tmp_path, arg, needle):
    r = subprocess.run([sys.executable, "-m", "tsma_ros.node", "--ros-args", "-p", f"output_dir:={tmp_path}",
                        "-p", arg], env=_env(next(_domains)), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_params_file_loads_and_sigterm_exits_0(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "tsma_ros.node", "--ros-args", "--params-file",
                             str(ROOT / "config" / "tsma.yaml"), "-p", f"output_dir:={tmp_path}"],
                            env=_env(next(_domains)), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = _wait_for(proc, "listening on")
    assert "population 100" in log
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    assert (tmp_path / "phases.csv").exists()


@pytest.mark.parametrize("solver", ["ce", "sleepers"])
def test_in_process_round_trip(tmp_path, bag, solver):
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu
    from std_msgs.msg import Float64MultiArray

    from tsma_ros.io.bag_reader import read_bag
    from tsma_ros.node import TsmaNode

    # the sleepers run takes its vehicle from a calibration's file (the node's vehicle_file)
    vf = tmp_path / "vehicle.yaml"
    vf.write_text('vehicle:\n  mc: 13500.0  # std 300\n  calibration: "calibration-test"\n')
    extra = [Parameter("vehicle_file", value=str(vf))] if solver == "sleepers" else []
    # ... and ingests its phases into a track map as they end; the ce run's map is no database: an
    # ERROR on /diagnostics, and the node keeps inferring and keeps its files
    db = tmp_path / "map.sqlite"
    if solver == "ce":
        db.write_text("not a database\n")
    maps = [Parameter("map_db", value=str(db)), Parameter("track_id", value="line-1"),
            Parameter("vehicle_id", value="unit-7"), Parameter("pass_spool", value=str(tmp_path / "spool"))]
    if solver == "ce":  # a map prior that is not there: one WARN, and the node runs without it, as today
        maps.append(Parameter("map_prior", value=str(tmp_path / "no-such-prior.npz")))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=next(_domains))
    try:
        node = TsmaNode(context=ctx, parameter_overrides=[
            Parameter("output_dir", value=str(tmp_path / "out")), Parameter("ce.population", value=int(POP)),
            Parameter("ce.max_retries", value=0), Parameter("solver", value=solver)] + extra + maps)
        assert node.cfg.vehicle.mc == (13500.0 if extra else 13400.0)
        feeder = rclpy.create_node("feeder", context=ctx)
        listener = rclpy.create_node("listener", context=ctx)
        got = {"stiffness": [], "profile": [], "diag": []}
        listener.create_subscription(Float64MultiArray, "/tsma/stiffness", got["stiffness"].append,
                                     QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        listener.create_subscription(Float64MultiArray, "/tsma/profile", got["profile"].append,
                                     QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                                durability=DurabilityPolicy.TRANSIENT_LOCAL))
        listener.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 10)
        pubs = {"/bogie/imu": (feeder.create_publisher(Imu, "/bogie/imu", 100), Imu),
                "/odom": (feeder.create_publisher(Odometry, "/odom", 100), Odometry)}
        ex = SingleThreadedExecutor(context=ctx)
        for n in (node, feeder, listener):
            ex.add_node(n)
        end = time.monotonic() + 5
        while time.monotonic() < end and pubs["/bogie/imu"][0].get_subscription_count() == 0:
            ex.spin_once(timeout_sec=0.05)
        data = read_bag(bag)
        # the carriage's load weighing, published once before the pass (the map's solve takes it)
        load_pub = feeder.create_publisher(Float64MultiArray, "/vehicle/load", 10)
        end = time.monotonic() + 5
        while time.monotonic() < end and load_pub.get_subscription_count() == 0:
            ex.spin_once(timeout_sec=0.05)
        load_pub.publish(Float64MultiArray(data=[14850.0, 297.0]))
        for _ in range(10):
            ex.spin_once(timeout_sec=0.02)
        events = sorted((t, topic, p) for topic in pubs for t, p in
                        zip(data.topics[topic].log_times, data.topics[topic].payloads, strict=True))
        for i, (_t, topic, payload) in enumerate(events):
            pub, typ = pubs[topic]
            pub.publish(deserialize_message(payload, typ))
            if i % 10 == 0:
                ex.spin_once(timeout_sec=0)
        end = time.monotonic() + 60
        while time.monotonic() < end and (len(got["stiffness"]) < 2 or not got["diag"]):
            ex.spin_once(timeout_sec=0.05)
        node.live.wait_idle(30)
        for _ in range(40):
            ex.spin_once(timeout_sec=0.05)
        n_imu = len(data.topics["/bogie/imu"].payloads)
        assert node.input.counters.imu == n_imu  # no callback lost
        assert len(got["stiffness"]) == 2
        first = got["stiffness"][0]
        assert first.layout.dim[0].label == "sleeper" and first.layout.dim[0].size == 15
        assert first.layout.dim[1].label == "chainage_m,stiffness_n_per_m,stddev_n_per_m"
        rows = np.asarray(first.data).reshape(15, 3)
        assert np.allclose(np.diff(rows[:, 0]), 0.545)
        assert np.all(rows[:, 2] > 0)  # every sleeper has its standard deviation, from either solver
        assert got["profile"][-1].layout.dim[0].size == 30
        names = {s.name for d in got["diag"] for s in d.status}
        assert {"tsma_node: input", "tsma_node: inference", "tsma_node: vehicle"} <= names
        label = "calibration-test" if extra else "table1"
        veh = [s for d in got["diag"] for s in d.status if s.name == "tsma_node: vehicle"][-1]
        assert {v.key: v.value for v in veh.values}["vehicle_calibration"] == label
        assert {p["vehicle_calibration"] for p in _phases(tmp_path / "out")} == {label}
        tm = [s for d in got["diag"] for s in d.status if s.name == "tsma_node: track map"][-1]
        node.shutdown()
        if solver == "ce":
            assert node.map_prior is None and node.live.pipeline.solver == "ce"
            mp = [s for d in got["diag"] for s in d.status if s.name == "tsma_node: map prior"][-1]
            assert mp.level == mp.WARN and "does not exist" in mp.message
            assert not (tmp_path / "out" / "alerts.csv").exists()
            assert tm.level == tm.ERROR and "cannot be written" in tm.message
            assert len(_phases(tmp_path / "out")) == 2  # inferred and recorded all the same
            assert node.map.pending and len(node.map.pending) == 2  # kept for a store that comes back
        else:
            from tsma_ros.trackmap.store import MapStore

            assert tm.level == tm.OK
            store = MapStore(db, create=False)
            (p,) = store.passes("line-1")
            assert p.fused and p.vehicle_id == "unit-7" and p.vehicle_calibration == "calibration-test"
            est = np.array(store.estimates(p.id))
            assert est.shape[0] == 30 and np.allclose(np.diff(est[:, 0]), 0.545)
            store.close()
            # the pass recorded for the map's joint solve (pass_spool), taken in by `tsma map ingest`
            from tsma_ros.cli import main

            sp = [s for d in got["diag"] for s in d.status if s.name == "tsma_node: pass spool"][-1]
            assert sp.level == sp.OK
            assert main(["map", "ingest", str(tmp_path / "spool"), "--map", str(tmp_path / "m2.sqlite"),
                         "--track-id", "line-1"]) == 0
            store = MapStore(tmp_path / "m2.sqlite", create=False)
            (p2,) = store.passes("line-1")
            assert p2.vehicle_id == "unit-7" and store.has_data([p2.id]) == {p2.id}
            from tsma_ros.trackmap.passdata import PassData

            mc = node.cfg.vehicle.mc  # the measured load, as load_from_bag would give it from a bag
            assert PassData.from_blob(store.pass_data(p2.id)).load == pytest.approx((math.log(14850.0 / mc), 0.02))
            # ... and the live level's smoother takes it as its load prior
            assert node.live.pipeline.stepper.measured_load == pytest.approx((math.log(14850.0 / mc), 0.02))
            got_rows = np.array([r[:3] for r in store.estimates(p2.id)], float)
            assert np.allclose(got_rows, np.array([r[:3] for r in est], float))
            store.close()
        ex.shutdown()
        for n in (node, feeder, listener):
            n.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def _heard(listener: subprocess.Popen, settle: float = 1.5) -> str:
    """What the listener printed: it is stopped once the node has ended and its last messages
    have had ``settle`` seconds to arrive (not at the end of its own time, which is the longest a
    test may need)."""
    time.sleep(settle)
    listener.terminate()
    out, _ = listener.communicate(timeout=30)
    return out


def _listen(domain: int, seconds: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "test" / "listener.py"), str(seconds)], env=_env(domain),
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def _play(bag: Path, domain: int, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tsma_ros.cli", "play", str(bag), *extra], env=_env(domain),
                          capture_output=True, text=True, timeout=120)


def test_dds_round_trip_across_processes_and_live_equals_offline(tmp_path, bag):
    domain = next(_domains)
    # no deadline: phase for phase the same solve as offline (with one, a phase the solver cannot
    # finish before the next is due returns its best so far, and live is then a cheaper answer)
    node = _node(tmp_path / "live", domain, "-p", "soft_spot_fraction:=0.8", "-p", "phases.deadline:=false")
    _wait_for(node, "listening on")
    listener = _listen(domain, 40.0)
    played = _play(bag, domain)
    assert played.returncode == 0, played.stderr
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline and len([p for p in _phases(tmp_path / "live")]) < 2:
        time.sleep(0.2)
    time.sleep(2.5)  # one more diagnostics period
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=30) == 0
    msgs = [json.loads(line) for line in _heard(listener).splitlines() if line.startswith("{")]
    stiff = [m for m in msgs if m["topic"] == "/tsma/stiffness"]
    prof = [m for m in msgs if m["topic"] == "/tsma/profile"]
    diag = [m for m in msgs if m["topic"] == "/diagnostics"]
    assert len(stiff) == 2 and stiff[0]["dims"][0] == ["sleeper", 15, 45]
    assert prof and prof[-1]["dims"][0][1] == 30
    # the loaded level of both phases, every 0.25 m, in the documented layout
    geo = [m for m in msgs if m["topic"] == "/tsma/geometry"]
    assert geo and geo[-1]["dims"][1][:2] == ["chainage_m,level_m,stddev_m", 3]
    rows = np.asarray(geo[-1]["data"]).reshape(-1, 3)
    assert rows.shape[0] == geo[-1]["dims"][0][1] >= 60 and np.allclose(np.diff(rows[:, 0]), 0.25)
    inference = [s for d in diag for s in d["status"] if s["name"] == "tsma_node: inference"]
    assert inference and int(inference[-1]["values"]["phases_inferred"]) == 2
    inputs = [s for d in diag for s in d["status"] if s["name"] == "tsma_node: input"]
    assert inputs and "imu_rate_hz" in inputs[-1]["values"] and "rejected_samples" in inputs[-1]["values"]
    # the 35 % dip at sleeper 40 (21.8 m) is a soft spot below 0.8 of the local median: a WARN
    spots = [s for d in diag for s in d["status"] if s["name"].startswith("tsma_node: soft spot")]
    assert spots and all(s["level"] == 1 for s in spots)
    assert any(abs(float(s["values"]["chainage_m"]) - 40 * 0.545) <= 2 * 0.545 for s in spots)
    # live equals offline: the same bag through `tsma replay`, same seed and population
    from tsma_ros.cli import main

    assert main(["replay", str(bag), "--out", str(tmp_path / "offline"), "--population", POP, "--quiet",
                 "--config", str(_cfg(tmp_path))]) == 0
    live = np.genfromtxt(tmp_path / "live" / "profile.csv", delimiter=",", skip_header=1)
    offline = np.genfromtxt(tmp_path / "offline" / "profile.csv", delimiter=",", skip_header=1)
    assert live.shape == offline.shape
    assert np.allclose(live, offline, rtol=1e-9, atol=0)
    live_geo = np.genfromtxt(tmp_path / "live" / "geometry.csv", delimiter=",", skip_header=1)
    offline_geo = np.genfromtxt(tmp_path / "offline" / "geometry.csv", delimiter=",", skip_header=1)
    assert live_geo.shape == offline_geo.shape and np.allclose(live_geo, offline_geo, rtol=1e-9, atol=1e-15)


def _cfg(tmp_path: Path) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text("ce: {max_retries: 0}\n")
    return p


def test_backlog_drops_oldest_with_a_reason_and_loses_no_input(tmp_path):
    long_bag = tmp_path / "bag"
    make_bag(long_bag, dip_profile(n=110, centre=40.0), noise=0.02)  # 4 phases
    from tsma_ros.io.bag_reader import read_bag

    n_imu = len(read_bag(long_bag).topics["/bogie/imu"].payloads)
    domain = next(_domains)
    node = _node(tmp_path / "out", domain, "-p", "backlog:=1", "-p", "ce.population:=60")
    _wait_for(node, "listening on")
    played = _play(long_bag, domain, "--rate", "10")
    assert played.returncode == 0
    log = ""
    time.sleep(1.0)
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=120) == 0
    log += node.stdout.read()
    assert f"received {n_imu} IMU" in log  # no callback blocked or lost a sample
    rows = _phases(tmp_path / "out")
    assert sorted(int(r["phase"]) for r in rows) == [0, 1, 2, 3]  # every phase accounted for
    dropped = [r for r in rows if r["status"] == "skipped"]
    assert dropped and all("backlog full" in r["reason"] or "shut down" in r["reason"] for r in dropped)
    assert any("backlog full" in r["reason"] for r in dropped)
    for r in rows:
        assert r["status"] == "inferred" or r["reason"]


def test_sigint_with_pending_phases_keeps_finished_ones(tmp_path, bag):
    domain = next(_domains)
    node = _node(tmp_path / "out", domain, "-p", "ce.population:=80")
    _wait_for(node, "listening on")
    assert _play(bag, domain, "--rate", "20").returncode == 0
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=60) == 0
    rows = _phases(tmp_path / "out")
    profile_rows = (tmp_path / "out" / "profile.csv").read_text().strip().splitlines()[1:]
    assert len(profile_rows) == 15 * sum(r["status"] == "inferred" for r in rows)
    assert all(r["status"] == "inferred" or r["reason"] for r in rows)


def test_use_sim_time_follows_the_bag_clock(tmp_path, bag):
    """With use_sim_time and `tsma play --clock`, the node's clock (diagnostics stamps) is bag time."""
    domain = next(_domains)
    node = _node(tmp_path / "out", domain, "-p", "use_sim_time:=true")
    _wait_for(node, "listening on")
    listener = _listen(domain, 25.0)
    played = _play(bag, domain, "--clock", "--rate", "0.5")
    assert played.returncode == 0, played.stderr
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=60) == 0
    diag = [json.loads(line) for line in _heard(listener).splitlines() if '"/diagnostics"' in line]
    assert diag, "no diagnostics on sim time"
    bag_t0 = 1_767_225_600  # the simulated recording's first stamp (2026-01-01)
    assert all(bag_t0 - 1 <= d["stamp"] <= bag_t0 + 60 for d in diag)
    assert any(r["status"] == "inferred" for r in _phases(tmp_path / "out"))


def test_a_bad_value_set_at_runtime_is_rejected_and_the_old_value_stays(tmp_path):
    from rclpy.parameter import Parameter

    from tsma_ros.node import TsmaNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=next(_domains))
    try:
        node = TsmaNode(context=ctx, parameter_overrides=[Parameter("output_dir", value=str(tmp_path / "o"))])
        for name, value, needle in (("backlog", 0, "backlog"), ("soft_spot_fraction", 1.5, "soft_spot_fraction"),
                                    ("solver", "lsq", "read-only"), ("ce.population", 7, "read-only")):
            old = node.get_parameter(name).value
            (res,) = node.set_parameters([Parameter(name, value=value)])
            assert not res.successful and needle in res.reason, (name, res.reason)
            assert node.get_parameter(name).value == old
        (res,) = node.set_parameters([Parameter("backlog", value=8)])  # a good value is taken
        assert res.successful and node.live.backlog == 8
        node.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


WRONG_TYPE_PUBLISHER = """
import time, rclpy
from std_msgs.msg import String
rclpy.init()
n = rclpy.create_node("wrong_type")
p = n.create_publisher(String, "/bogie/imu", 10)
end = time.monotonic() + 6
while time.monotonic() < end:
    p.publish(String(data="not an Imu"))
    time.sleep(0.01)
"""


def test_a_wrong_message_type_on_the_imu_topic_shows_as_no_imu_data(tmp_path):
    """DDS does not match a publisher of another type: the node sees nothing and says so."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from tsma_ros.node import TsmaNode

    domain = next(_domains)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    other = subprocess.Popen([sys.executable, "-c", WRONG_TYPE_PUBLISHER], env=_env(domain))
    try:
        node = TsmaNode(context=ctx, parameter_overrides=[Parameter("output_dir", value=str(tmp_path / "o"))])
        listener = rclpy.create_node("diag_listener", context=ctx)
        diags = []
        listener.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(listener)
        end = time.monotonic() + 4.5
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        inputs = [s for d in diags for s in d.status if s.name == "tsma_node: input"]
        assert inputs and all(s.level == DiagnosticStatus.WARN and s.message == "no IMU data" for s in inputs)
        assert node.input.counters.imu == 0
        node.shutdown()
        ex.shutdown()
        node.destroy_node()
        listener.destroy_node()
    finally:
        other.kill()
        other.wait()
        rclpy.try_shutdown(context=ctx)


def test_a_soft_spot_of_five_sleepers_is_one_warning_zone():
    from tsma_ros.node import soft_spots

    c = np.arange(60) * 0.545
    k = np.full(60, 60e6)
    k[30:35] = [40e6, 30e6, 20e6, 30e6, 40e6]  # one soft spot over five sleepers
    k[50] = 15e6  # and a hanging sleeper
    zones = soft_spots(c, k, 0.7)
    assert len(zones) == 2
    worst, kk, med, a, b, n = zones[0]
    assert (n, worst, a, b) == (5, c[32], c[30], c[34]) and kk == 20e6 and med == 60e6
    assert zones[1][5] == 1 and zones[1][0] == c[50]
