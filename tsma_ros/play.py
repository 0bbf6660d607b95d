"""`tsma play BAG [--rate R] [--clock] [--loop]`: publish a bag onto its ROS topics.

The wheels here have no ros2 CLI, so this stands in for `ros2 bag play`: raw CDR payloads go out
with their original header stamps, paced by the recorded log times, each topic with the QoS it was
recorded with (offered_qos_profiles). It waits for subscribers before it starts, so nothing is
published into the void while discovery is still going on.
"""

from __future__ import annotations

import importlib
import sys
import time

import yaml

from .io.bag_reader import BagError, read_bag


def _msg_class(msgtype: str):
    pkg, _, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        raise BagError(f"message type {msgtype} is not available in this ROS installation") from None


def _qos(text: str | None):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    try:
        prof = (yaml.safe_load(text) or [{}])[0] if text else {}
    except yaml.YAMLError:
        prof = {}
    rel = prof.get("reliability")
    if rel in (2, "best_effort"):
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if prof.get("durability") in (1, "transient_local"):
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return qos


def _channel_qos(path) -> dict[str, str]:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        return {c.topic: c.metadata.get("offered_qos_profiles", "") for c in summary.channels.values()}
    except Exception:
        return {}


def play(bag: str, rate: float = 1.0, clock: bool = False, loop: bool = False, wait_s: float = 10.0) -> int:
    if not rate > 0:
        raise BagError(f"--rate must be > 0, got {rate:g}")
    data = read_bag(bag)
    for w in data.warnings:
        print(f"tsma play: warning: {w}", file=sys.stderr)
    if not data.topics:
        raise BagError(f"{bag} holds no messages")
    import rclpy
    from rclpy.executors import ExternalShutdownException

    qos_text = _channel_qos(data.path)
    events = sorted((t, topic, payload) for topic, td in data.topics.items()
                    for t, payload in zip(td.log_times, td.payloads, strict=True))
    rclpy.init()
    node = rclpy.create_node("tsma_play")
    try:
        pubs = {topic: node.create_publisher(_msg_class(td.msgtype), topic, _qos(qos_text.get(topic)))
                for topic, td in data.topics.items()}
        clock_pub = None
        if clock:
            from rosgraph_msgs.msg import Clock

            clock_pub = node.create_publisher(Clock, "/clock", 10)
        end = time.monotonic() + wait_s
        while time.monotonic() < end and not all(p.get_subscription_count() > 0 for p in pubs.values()):
            time.sleep(0.05)
        time.sleep(0.5)  # let the matched readers finish their handshake
        sent = 0
        while True:
            t_bag0 = events[0][0]
            t_wall0 = time.monotonic()
            last_clock = -1
            for t, topic, payload in events:
                due = t_wall0 + (t - t_bag0) / 1e9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pubs[topic].publish(payload)
                sent += 1
                if clock_pub is not None and t // 10_000_000 != last_clock:  # /clock at 100 Hz of bag time
                    last_clock = t // 10_000_000
                    from rosgraph_msgs.msg import Clock

                    msg = Clock()
                    msg.clock.sec, msg.clock.nanosec = int(t // 1_000_000_000), int(t % 1_000_000_000)
                    clock_pub.publish(msg)
            if not loop:
                break
        time.sleep(0.5)  # let reliable readers take the last messages
        print(f"tsma play: published {sent} messages from {data.path.name}", file=sys.stderr)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
