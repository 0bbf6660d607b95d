"""A listener in its own process, as `ros2 topic echo` would be: prints what it receives as JSON lines."""

import json
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray


def main() -> None:
    seconds = float(sys.argv[1])
    rclpy.init()
    node = rclpy.create_node("tsma_test_listener")

    def out(topic, payload):
        print(json.dumps({"topic": topic, **payload}), flush=True)

    def arr(topic):
        def cb(msg):
            out(topic, {"dims": [[d.label, d.size, d.stride] for d in msg.layout.dim], "data": list(msg.data)})
        return cb

    def diag(msg):
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        out("/diagnostics", {"stamp": stamp, "status": [{"name": s.name, "level": int.from_bytes(s.level, "little")
                                         if isinstance(s.level, bytes) else int(s.level),
                                         "message": s.message, "values": {v.key: v.value for v in s.values}}
                                        for s in msg.status]})

    node.create_subscription(Float64MultiArray, "/tsma/stiffness", arr("/tsma/stiffness"),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(Float64MultiArray, "/tsma/profile", arr("/tsma/profile"),
                             QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    node.create_subscription(Float64MultiArray, "/tsma/geometry", arr("/tsma/geometry"),
                             QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    node.create_subscription(DiagnosticArray, "/diagnostics", diag, 10)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
