"""tsma_node: live TSMA on the train, a thin rclpy adapter over tsma_ros.live and the pipeline.

Subscribes to the bogie IMU and odometry (sensor-data QoS), hands complete phases to a worker
thread, publishes /tsma/stiffness per phase, /tsma/profile (transient local) and /diagnostics at
1 Hz, and writes everything to its output folder as it goes.
"""

from __future__ import annotations

import sys
import time
from collections import deque

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from .config import ConfigError, calibration_sections, make_config
from .inference.phases import PhaseResult
from .io import messages
from .io.measurements import LOAD_TOPIC, load_value, relative_load
from .io.outputs import OutputDir
from .live import LiveInference, LiveInput
from .params import NodeParam, node_params
from .pipeline import SOLVERS

BIG = 1e300
ALERTS_SHOWN = 20  # the latest change alerts kept on /diagnostics


class StartupError(RuntimeError):
    """An invalid parameter: the node does not start."""


def _descriptor(p: NodeParam) -> ParameterDescriptor:
    d = ParameterDescriptor(description=p.description, read_only=p.read_only)
    if isinstance(p.default, bool) or isinstance(p.default, str):
        return d
    if isinstance(p.default, int):
        d.integer_range = [IntegerRange(from_value=int(p.min_value if p.min_value is not None else -(2**62)),
                                        to_value=int(p.max_value if p.max_value is not None else 2**62), step=0)]
    elif isinstance(p.default, float):
        d.floating_point_range = [FloatingPointRange(
            from_value=float(p.min_value if p.min_value is not None else -BIG),
            to_value=float(p.max_value if p.max_value is not None else BIG), step=0.0)]
    return d


def to_ros_array(msg: dict) -> Float64MultiArray:
    out = Float64MultiArray()
    out.layout.dim = [MultiArrayDimension(label=d["label"], size=d["size"], stride=d["stride"])
                      for d in msg["layout"]["dim"]]
    out.layout.data_offset = msg["layout"]["data_offset"]
    out.data = [float(v) for v in msg["data"]]
    return out


def soft_spots(c: np.ndarray, k: np.ndarray, fraction: float, sd: np.ndarray | None = None,
               half_window: int = 15) -> list[tuple[float, float, float, float, float, int]]:
    """Zones of neighbouring sleepers below ``fraction`` of the median of the 2*half_window+1
    sleepers around them, and significantly so under their sigma ``sd`` (trackmap/fusion.py,
    SOFT_SPOT_Z), one per cause (a 5-sleeper soft spot is one warning, not five): (worst
    sleeper's chainage, its stiffness, its local median, start, end, sleepers)."""
    from .trackmap.fusion import soft_spot_zones

    out = []
    for a, b, j, ratio, _ in soft_spot_zones(k, sd, fraction, half_window):
        out.append((float(c[j]), float(k[j]), float(k[j] / ratio), float(c[a]), float(c[b]), b - a + 1))
    return out


class TsmaNode(Node):
    def __init__(self, **node_kwargs) -> None:
        super().__init__("tsma_node", **node_kwargs)
        self._params = {p.name: p for p in node_params()}
        for p in self._params.values():
            self.declare_parameter(p.name, p.default, _descriptor(p))
        self.cfg = self._read_config()
        g = self.get_parameter
        solver = g("solver").value
        if solver not in SOLVERS:
            raise StartupError(f"solver must be one of {', '.join(SOLVERS)}, got '{solver}'")
        self.soft_fraction = float(g("soft_spot_fraction").value)
        self.map_prior, self.map_prior_note = self._map_prior(g("map_prior").value, solver)
        if self.map_prior is not None:
            solver = "sleepers"
        try:
            self.out = OutputDir(g("output_dir").value, profile_window_m=float(g("profile_window_m").value),
                                 profile_every_s=float(g("profile_record_s").value), vehicle=self.cfg.vehicle,
                                 track=self.cfg.track, alerts=self.map_prior is not None)
        except OSError as exc:
            raise StartupError(f"cannot open output_dir '{g('output_dir').value}': {exc.strerror or exc}") from None
        self.map = None
        self._first_ns: int | None = None
        if g("map_db").value:
            if not g("track_id").value:
                raise StartupError("map_db needs track_id (the track the passes belong to)")
            from .trackmap.service import LiveIngest

            self.map = LiveIngest(g("map_db").value, g("track_id").value, g("vehicle_id").value, solver, self.cfg)
        spool = None
        if g("pass_spool").value:
            from .io.spool import SpoolWriter

            try:
                spool = SpoolWriter(g("pass_spool").value, self.cfg, g("vehicle_id").value, solver)
            except OSError as exc:
                raise StartupError(f"cannot open pass_spool '{g('pass_spool').value}': {exc.strerror or exc}") from None
        self.input = LiveInput(g("imu_frame").value, self.cfg.phases.new_run_after_s)
        self.live = LiveInference(self.cfg, self.out, seed=int(g("seed").value), backlog=int(g("backlog").value),
                                  solver=solver, on_result=self._on_result,
                                  degrade_at=int(g("degrade_backlog").value),
                                  profile_window_m=float(g("profile_window_m").value), spool=spool,
                                  map_prior=self.map_prior)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        sensor_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2000, reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=DurabilityPolicy.VOLATILE)
        self.create_subscription(Imu, g("imu_topic").value, self._on_imu, sensor_qos)
        self.create_subscription(Odometry, g("odom_topic").value, self._on_odom, sensor_qos)
        # the carriage's measured load (its load weighing), for the map's solve of the pass and the
        # level's smoother: a volatile reader takes both a latched and a volatile writer
        self.create_subscription(Float64MultiArray, LOAD_TOPIC, self._on_load,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.VOLATILE))
        self._bad_load_said = False
        self.pub_stiffness = self.create_publisher(
            Float64MultiArray, "/tsma/stiffness",
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
        self.pub_profile = self.create_publisher(
            Float64MultiArray, "/tsma/profile",
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.pub_geometry = self.create_publisher(
            Float64MultiArray, "/tsma/geometry",
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.pub_alerts = self.create_publisher(
            Float64MultiArray, "/tsma/alerts",
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
        self._alerts: deque = deque(maxlen=ALERTS_SHOWN)  # the latest, for /diagnostics
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(float(g("poll_period").value), self._poll)
        self.create_timer(1.0, self._publish_diagnostics)
        self._rate_mark = (time.monotonic(), 0, 0)
        self._spots: list[tuple[float, float, float, float, float, int]] = []
        rec = self.out.recovered
        for note in rec.notes:
            self.get_logger().warning(f"output_dir: {note}")
        if rec.phases:
            self.get_logger().info(
                f"output_dir holds {rec.phases} phases and {len(self.out.profile)} sleepers of an earlier run: "
                f"appending from phase {rec.last_phase + 1}; data already covered are not inferred again")
            self.pub_profile.publish(to_ros_array(messages.stiffness_array(*self.out.profile.arrays())))
        self.get_logger().info(
            f"tsma_node: solver {solver}, population {self.cfg.ce.population}, phases of {self.cfg.phases.kept} "
            f"sleepers; listening on {g('imu_topic').value} and {g('odom_topic').value}; "
            f"writing to {self.out.path}")

    # -- parameters -------------------------------------------------------------------------
    def _read_config(self):
        sections: dict[str, dict] = {}
        for name in self._params:
            if "." in name:
                sec, key = name.split(".", 1)
                sections.setdefault(sec, {})[key] = self.get_parameter(name).value
        try:
            vf = self.get_parameter("vehicle_file").value
            if vf:
                for sec, values in calibration_sections(vf).items():
                    sections[sec].update(values)
            return make_config(sections)
        except ConfigError as exc:
            raise StartupError(str(exc)) from None

    def _on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name == "soft_spot_fraction" and not 0.0 < float(p.value) <= 1.0:
                return SetParametersResult(successful=False, reason="soft_spot_fraction must be in (0, 1]")
            if p.name == "backlog" and int(p.value) < 1:
                return SetParametersResult(successful=False, reason="backlog must be >= 1")
            if p.name == "degrade_backlog" and int(p.value) < 0:
                return SetParametersResult(successful=False, reason="degrade_backlog must be >= 0")
        for p in params:
            if p.name == "soft_spot_fraction":
                self.soft_fraction = float(p.value)
            elif p.name == "backlog":
                self.live.backlog = int(p.value)
            elif p.name == "degrade_backlog":
                self.live.degrade_at = int(p.value)
        return SetParametersResult(successful=True)

    # -- input: append only -----------------------------------------------------------------
    def _on_imu(self, msg: Imu) -> None:
        st = msg.header.stamp
        if self._first_ns is None:  # the pass's start in the track map
            self._first_ns = st.sec * 1_000_000_000 + st.nanosec
        self.input.add_imu(st.sec * 1_000_000_000 + st.nanosec, msg.linear_acceleration.z, msg.header.frame_id)

    def _on_odom(self, msg: Odometry) -> None:
        st = msg.header.stamp
        self.input.add_odom(st.sec * 1_000_000_000 + st.nanosec, msg.pose.pose.position.x,
                            msg.twist.twist.linear.x)

    def _on_load(self, msg: Float64MultiArray) -> None:
        load = load_value(msg.data)
        if load is not None:
            if self.live.spool is not None:
                self.live.spool.measured_load(*load)
            # the level's smoother takes it as the load's prior from its next run on
            self.live.pipeline.measured_load(relative_load([load], self.live.pipeline.cfg.vehicle.mc))
        elif not self._bad_load_said:  # one line, not one a message
            self._bad_load_said = True
            self.get_logger().warning(f"{LOAD_TOPIC}: a message not [mass_kg > 0, stddev_kg > 0]: the load is not "
                                      "used (said once)")

    def _poll(self) -> None:
        self.live.poll(self.input)

    def _map_prior(self, path: str, solver: str) -> tuple[object | None, str]:
        """The route's map prior, or None with the reason (one WARN: the node runs without it)."""
        if not path:
            return None, ""
        from .trackmap.prior import PriorError, load

        try:
            mp = load(path)
        except PriorError as exc:
            self.get_logger().warning(f"{exc}: running without a map prior")
            return None, str(exc)
        if solver != "sleepers":
            self.get_logger().info(f"map_prior: the {solver} solver gives way to the sleepers solver (the map's "
                                   "unknowns are its sleepers)")
        lo, hi = mp.span
        self.get_logger().info(f"map prior of '{mp.track_id}': solution {mp.solution_id} ({mp.passes} passes to "
                               f"{mp.solution_utc}), {lo:.1f}..{hi:.1f} m")
        return mp, ""

    # -- output -----------------------------------------------------------------------------
    def _on_result(self, r: PhaseResult, msgs: tuple[dict, dict] | None) -> None:
        if r.status != "inferred":
            self.get_logger().warning(f"phase {r.index} ({r.start_m:.1f}-{r.end_m:.1f} m) {r.status}: {r.reason}")
        if r.alerts:  # the files have them already (alerts.csv, stiffness.mcap)
            for a in r.alerts:
                self.get_logger().warning(f"change against the map: {100 * a.change:+.0f} % stiffness over "
                                          f"{a.length_m:.2f} m at {a.chainage_m:.2f} m (z {a.z:+.1f})")
                self._alerts.append(a)
            if self.context.ok():
                try:
                    self.pub_alerts.publish(to_ros_array(messages.alert_array([a.row() for a in r.alerts])))
                except RCLError as exc:
                    self.get_logger().warning(f"phase {r.index}: alerts not published: {exc}")
        geometry, self.out.last_geometry = self.out.last_geometry, None
        if geometry is not None and self.context.ok():
            try:
                self.pub_geometry.publish(to_ros_array(geometry))
            except RCLError as exc:
                self.get_logger().warning(f"phase {r.index}: geometry not published: {exc}")
        if r.chainage.size == 0:
            return
        if self.map is not None:  # the files have the phase already; the map may fail on its own
            self.map.add(r.chainage, r.stiffness, r.stddev, self._first_ns or 0, r.speed)
            if self.map.error:
                self.get_logger().error(self.map.error)
        if msgs is not None:
            stiff, prof = msgs
            rows = np.asarray(prof["data"]).reshape(-1, 3)
            self._spots = soft_spots(rows[:, 0], rows[:, 1], self.soft_fraction, rows[:, 2])
            if not self.context.ok():
                return  # shutting down: the phase is in the files, there is no one to publish to
            try:
                self.pub_stiffness.publish(to_ros_array(stiff))
                self.pub_profile.publish(to_ros_array(prof))
            except RCLError as exc:  # context shut down between the check and here
                self.get_logger().warning(f"phase {r.index} not published: {exc}")
                return
        self.get_logger().info(f"phase {r.index} inferred: {r.start_m:.1f}-{r.end_m:.1f} m in {r.wall_s:.2f} s")

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        t_prev, imu_prev, odom_prev = self._rate_mark
        c = self.input.counters
        span = max(now - t_prev, 1e-9)
        imu_rate, odom_rate = (c.imu - imu_prev) / span, (c.odom - odom_prev) / span
        self._rate_mark = (now, c.imu, c.odom)
        s = self.live.pipeline.summary
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()

        def kv(pairs):
            return [KeyValue(key=k, value=str(v)) for k, v in pairs]

        inp = DiagnosticStatus(level=DiagnosticStatus.OK, name="tsma_node: input", hardware_id="bogie_imu",
                               message="receiving" if imu_rate > 0 else "no IMU data")
        if imu_rate == 0:
            inp.level = DiagnosticStatus.WARN
        inp.values = kv([("imu_rate_hz", f"{imu_rate:.1f}"), ("odom_rate_hz", f"{odom_rate:.1f}"),
                         ("imu_received", c.imu), ("odom_received", c.odom),
                         ("rejected_samples", sum(c.rejected.values())),
                         ("imu_trimmed_standstill", c.trimmed)]
                        + [(f"rejected_{k}", v) for k, v in c.rejected.items()])
        inf = DiagnosticStatus(level=DiagnosticStatus.OK, name="tsma_node: inference", hardware_id="tsma",
                               message=f"{s.inferred} phases inferred")
        if self.live.output_error:
            inf.level, inf.message = DiagnosticStatus.ERROR, self.live.output_error
        elif self.live.dropped:
            inf.level, inf.message = DiagnosticStatus.WARN, f"{self.live.dropped} phases dropped (backlog full)"
        elif self.live.degraded:
            inf.level, inf.message = (DiagnosticStatus.WARN,
                                      f"{self.live.degraded} phases got the cheaper solve (inference fell behind)")
        inf.values = kv([("phases_inferred", s.inferred), ("phases_skipped", s.skipped), ("phases_failed", s.failed),
                         ("phases_pending", self.live.pending), ("phases_dropped", self.live.dropped),
                         ("phases_degraded", self.live.degraded),
                         ("sleepers_inferred", s.sleepers), ("last_solve_s", f"{self.live.last_solve_s:.3f}"),
                         ("real_time_factor", f"{s.rtf:.3f}"), ("runs", s.runs),
                         ("phases_already_recorded", s.already_done)])
        d = self.live.pipeline.drift.state()
        veh = DiagnosticStatus(level=DiagnosticStatus.WARN if d["recalibrate"] else DiagnosticStatus.OK,
                               name="tsma_node: vehicle", hardware_id="vehicle", message=d["message"])
        veh.values = kv([("vehicle_calibration", self.out.vehicle_calibration), ("phases", d["phases"]),
                         ("misfit_ratio", f"{d['misfit_ratio']:.3f}"),
                         ("predicted_gain", f"{d.get('predicted_gain', float('nan')):.4f}")]
                        + [(f"change_{n}", f"{c:+.4f}") for n, c in d.get("change", {}).items()])
        arr.status = [inp, inf, veh]
        if self.map is not None:
            m = self.map
            st = DiagnosticStatus(level=DiagnosticStatus.ERROR if m.error else DiagnosticStatus.OK,
                                  name="tsma_node: track map", hardware_id=str(m.path),
                                  message=m.error or ("pass fused" if m.fused else "pass stored, not aligned yet"))
            st.values = kv([("track_id", m.track_id), ("pass_id", m.pass_id if m.pass_id is not None else "-"),
                            ("sleepers_written", m.written), ("phases_pending", len(m.pending)),
                            ("fused", m.fused)])
            arr.status.append(st)
        sp = self.live.spool
        if sp is not None:
            st = DiagnosticStatus(level=DiagnosticStatus.ERROR if sp.error else DiagnosticStatus.OK,
                                  name="tsma_node: pass spool", hardware_id=str(sp.dir),
                                  message=sp.error or f"{sp.segments} segments written")
            st.values = kv([("segments_written", sp.segments)])
            arr.status.append(st)
        if self.map_prior is not None or self.map_prior_note:
            mp = self.map_prior
            st = DiagnosticStatus(level=DiagnosticStatus.OK, name="tsma_node: map prior", hardware_id="track_map")
            if mp is None:
                st.level, st.message = DiagnosticStatus.WARN, f"not used: {self.map_prior_note}"
            else:
                st.message = f"{len(self._alerts)} changes against solution {mp.solution_id} of '{mp.track_id}'"
                st.values = kv([("track_id", mp.track_id), ("solution_id", mp.solution_id),
                                ("solution_utc", mp.solution_utc), ("start_m", f"{mp.span[0]:.3f}"),
                                ("end_m", f"{mp.span[1]:.3f}"), ("alerts", s.alerts or 0)])
            arr.status.append(st)
        for a in self._alerts:  # each change the map's prior did not expect, a WARN while it is recent
            st = DiagnosticStatus(level=DiagnosticStatus.WARN, name=f"tsma_node: change at {a.chainage_m:.2f} m",
                                  hardware_id="track",
                                  message=f"{100 * a.change:+.0f} % stiffness over {a.length_m:.2f} m against the map "
                                          f"(z {a.z:+.1f})")
            st.values = kv([("chainage_m", f"{a.chainage_m:.3f}"), ("length_m", f"{a.length_m:.3f}"),
                            ("change", f"{a.change:.4f}"), ("z", f"{a.z:.2f}")])
            arr.status.append(st)
        for ch, k, med, a, b, n in self._spots:
            st = DiagnosticStatus(level=DiagnosticStatus.WARN, name=f"tsma_node: soft spot at {ch:.2f} m",
                                  hardware_id="track",
                                  message=f"{n} sleeper{'s' if n > 1 else ''} {a:.2f}-{b:.2f} m, the softest at "
                                          f"{ch:.2f} m: {k / 1e6:.1f} MN/m, {100 * k / med:.0f}% of the local median")
            st.values = kv([("chainage_m", f"{ch:.3f}"), ("start_m", f"{a:.3f}"), ("end_m", f"{b:.3f}"),
                            ("sleepers", n), ("stiffness_n_per_m", f"{k:.0f}"),
                            ("local_median_n_per_m", f"{med:.0f}")])
            arr.status.append(st)
        if not self.context.ok():
            return  # shutting down (SIGINT between the timer firing and here)
        try:
            self.pub_diag.publish(arr)
        except RCLError:  # the context was shut down between the check and the publish
            pass

    def shutdown(self) -> None:
        """Finish the phase in progress, record pending phases, close the files."""
        # phases whose data arrived after the last poll (a burst just before the stop) are queued
        # now, so that they too are recorded: skipped, with the stop as their reason
        try:
            self.live.poll(self.input)
        except Exception as exc:  # the stop must go on: say why those phases are not recorded
            self.get_logger().error(f"stopping: the last data could not be cut into phases: {exc}")
        self.live.stop(inp=self.input)
        self.out.close()
        if self.map is not None:
            self.map.close()
            if self.map.error:
                self.get_logger().error(self.map.error)
        c = self.input.counters
        s = self.live.pipeline.summary
        self.get_logger().info(
            f"stopped: received {c.imu} IMU and {c.odom} odometry messages, rejected {sum(c.rejected.values())}; "
            f"phases {s.inferred} inferred ({self.live.degraded} with the cheaper solve), {s.skipped} skipped "
            f"({self.live.dropped} dropped), {s.failed} failed")


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    # the executor before the node: a SIGTERM while the node starts shuts the context down, and an
    # executor made after that failed with a traceback and exit status 1 (5 of 12 stops under load)
    executor = SingleThreadedExecutor()
    try:
        node = TsmaNode()
    except (StartupError, rclpy.exceptions.InvalidParameterValueException,
            rclpy.exceptions.ParameterException) as exc:
        print(f"tsma_node: error: {exc}", file=sys.stderr)
        executor.shutdown()
        rclpy.try_shutdown()
        return 2
    except (RCLError, ExternalShutdownException):
        if rclpy.ok():
            raise
        executor.shutdown()  # stopped while starting: nothing ran, nothing to keep
        rclpy.try_shutdown()
        return 0
    try:
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if rclpy.ok():
            raise
        # a callback that was running when SIGINT shut the context down: the stop is still clean
    finally:
        node.shutdown()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
