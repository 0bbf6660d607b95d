"""Soak test of the live node: a long simulated drive at 1 kHz through `tsma_node`, in real time.

Not in CI (it takes the drive's length in wall time). The drive is ``--profile`` (any name or CSV
`tsma simulate` takes; idealised-140m by default; field-like-7 has soft spots, a hanging sleeper
and a transition) at 120 km/h, simulated once; its measured acceleration is repeated end to end
while the chainage runs on at constant speed. The physics is not continuous at the joins (the
soak measures the software, not the accuracy), so phases there fit worse, but every one must be
accounted for. A publisher in this process sends /bogie/imu at 1 kHz and /odom at 50 Hz with the
drive's stamps, paced by the wall clock; the node runs in its own process with its own ROS_DOMAIN_ID. Reported:
- callbacks lost: messages published minus messages the node says it received;
- phases accounted for: rows in phases.csv against the phases the drive contains;
- the node's peak RSS, and its growth (a line fitted to the RSS over the second half of the run).

Accelerated (``--accelerated --phases 10000``): no ROS transport; the same repeated drive is fed
into the node's core (LiveInput, LiveInference, the pipeline and the output folder, with the
node's bounds) in this process as fast as the worker takes it, so hours of drive pass in
minutes. The feed waits while two phases are pending, so every phase gets the full solve. The
process's RSS is sampled every 100 phases; the growth per phase is the slope over the second half.

Run: .venv/bin/python benchmarks/soak_node.py [--minutes 10] [--solver ce] [--profile field-like-7]
     .venv/bin/python benchmarks/soak_node.py --accelerated [--phases 10000] [--solver ce] [--profile NAME]
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def drive_of(profile: str, rail: str, cfg):
    """The drive a soak repeats: converged two-layer truth at 120 km/h; on smooth rail 3 % noise, on
    uneven rail the low spectrum x0.5 ('good') with an accelerometer's 2e-3 m/s^2 floor."""
    from tsma_ros import profiles, synthetic
    from tsma_ros.model import irregularity

    prof = profiles.resolve(profile, cfg.track)
    if rail == "smooth":
        return prof, synthetic.simulate_drive(prof, cfg, 120.0, 0.03, 0)
    irr = irregularity.resolve("good", float(prof.chainage[0]) - 1.0, float(prof.chainage[-1]) + 1.0, seed=0)
    return prof, synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 0, irregularity=irr, noise_abs=2e-3)


def accelerated(n_phases: int, solver: str, profile: str, rail: str = "smooth") -> int:
    from tsma_ros import synthetic
    from tsma_ros.config import GRAVITY, make_config
    from tsma_ros.inference.phases import first_sleeper, spec
    from tsma_ros.io.outputs import OutputDir
    from tsma_ros.live import LiveInference, LiveInput
    from tsma_ros.params import node_params

    defaults = {p.name: p.default for p in node_params()}
    cfg = make_config()
    prof, drive = drive_of(profile, rail, cfg)
    lap = drive.measured_acc
    dt = cfg.integrator.dt
    step_ns = int(round(dt * 1e9))
    metres = n_phases * cfg.phases.kept * cfg.track.sleeper_spacing + 40.0
    n_total = int(metres / (drive.speed * dt))
    out = Path(tempfile.mkdtemp(prefix="tsma-soak-acc-"))
    odir = OutputDir(out, profile_window_m=defaults["profile_window_m"], profile_every_s=defaults["profile_record_s"])
    live = LiveInference(cfg, odir, solver=solver, backlog=defaults["backlog"], degrade_at=defaults["degrade_backlog"],
                         profile_window_m=defaults["profile_window_m"])
    inp = LiveInput(new_run_after_s=cfg.phases.new_run_after_s)
    x0 = float(drive.chainage[0])
    s_first = first_sleeper(x0, cfg)
    print(f"accelerated soak: {n_phases} phases, {metres / 1000:.1f} km ({n_total * dt / 3600:.2f} h of drive at "
          f"120 km/h), solver {solver}, output {out}", flush=True)
    samples: list[tuple[int, float]] = []
    t0 = time.monotonic()
    chunk = 100  # 0.1 s of drive per feed: at most one phase completes between two polls
    done = 0
    for i0 in range(0, n_total, chunk):
        for i in range(i0, min(i0 + chunk, n_total)):
            t_ns = synthetic.T0_NS + i * step_ns
            inp.add_imu(t_ns, GRAVITY - float(lap[i % lap.size]))
            if i % 20 == 0:
                inp.add_odom(t_ns, x0 + drive.speed * dt * i, drive.speed)
        live.poll(inp)
        while live.pending >= 2:  # the full solve for every phase: wait for the worker
            time.sleep(0.005)
        done = live.pipeline.summary.phases
        if not samples or done - samples[-1][0] >= 100:
            samples.append((done, rss_mb(os.getpid())))
            if len(samples) % 10 == 1:
                print(f"  {done} phases, RSS {samples[-1][1]:.1f} MB, {time.monotonic() - t0:.0f} s", flush=True)
        if done >= n_phases:
            break
    live.wait_idle(600)
    live.stop()
    odir.close()
    samples.append((live.pipeline.summary.phases, rss_mb(os.getpid())))
    s = live.pipeline.summary
    expected = 0
    fed = x0 + drive.speed * dt * np.arange(0, min(n_total, i0 + chunk), 10)  # every 10th sample: 3 cm
    while spec(expected, s_first, fed, cfg) is not None:
        expected += 1
    ph = np.array([a for a, _ in samples], float)
    mb = np.array([b for _, b in samples])
    half = ph >= ph[-1] / 2
    slope_kb = np.polyfit(ph[half], mb[half], 1)[0] * 1024 if half.sum() >= 2 else float("nan")
    wall = time.monotonic() - t0
    print()
    print(f"phases: {s.phases} recorded of {expected} in the data fed ({s.inferred} inferred, {live.degraded} of them "
          f"with the cheaper solve, {s.skipped} skipped, {live.dropped} dropped, {s.failed} failed)")
    print(f"RSS: first sample {mb[0]:.1f} MB, peak {mb.max():.1f} MB, end {mb[-1]:.1f} MB; growth over the second "
          f"half {slope_kb:+.2f} KB per phase")
    print(f"wall {wall:.0f} s for {n_total * dt:.0f} s of drive: {n_total * dt / wall:.1f}x real time")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--solver", default="ce", help="the node's solver (its default: ce)")
    ap.add_argument("--profile", default="idealised-140m", help="a profile name or CSV, as tsma simulate takes")
    ap.add_argument("--domain", type=int, default=90 + os.getpid() % 10)
    ap.add_argument("--rail", choices=("smooth", "uneven"), default="smooth",
                    help="uneven: the low spectrum x0.5 and a 2e-3 m/s^2 sensor floor (smooth: 3 % noise)")
    ap.add_argument("--accelerated", action="store_true", help="feed the node's core in-process, as fast as it goes")
    ap.add_argument("--phases", type=int, default=10_000, help="phases of the accelerated soak")
    args = ap.parse_args()
    if args.accelerated:
        return accelerated(args.phases, args.solver, args.profile, args.rail)

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    from tsma_ros import synthetic
    from tsma_ros.config import GRAVITY, make_config
    from tsma_ros.inference.phases import first_sleeper, spec

    cfg = make_config()
    prof, drive = drive_of(args.profile, args.rail, cfg)
    lap_n = drive.time_s.size
    n_total = int(args.minutes * 60 / cfg.integrator.dt)
    reps = -(-n_total // lap_n)
    acc = np.tile(drive.measured_acc[:lap_n], reps)[:n_total]
    x = (drive.chainage[0] + drive.speed * cfg.integrator.dt * np.arange(n_total))
    print(f"soak: {args.minutes:g} min drive of {prof.name} ({args.rail} rail), {n_total} IMU samples, "
          f"{x[-1] - x[0]:.0f} m, solver {args.solver}, "
          f"ROS_DOMAIN_ID {args.domain}", flush=True)
    s_first = first_sleeper(float(x[0]), cfg)
    expected = 0
    while spec(expected, s_first, x, cfg) is not None:
        expected += 1

    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain), RMW_IMPLEMENTATION="rmw_fastrtps_cpp")
    out = Path(tempfile.mkdtemp(prefix="tsma-soak-"))
    # The node's log goes to a file: into a pipe that nobody reads until the end, the log writes
    # block once the pipe is full (about 650 phases), holding the GIL, and the node stalls.
    node_log = open(out / "node.log", "w")
    node = subprocess.Popen([sys.executable, "-m", "tsma_ros.node", "--ros-args", "-p", f"output_dir:={out}",
                             "-p", f"solver:={args.solver}"], env=env, stdout=node_log,
                            stderr=subprocess.STDOUT, text=True)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain)
    rclpy.init()
    pub_node = rclpy.create_node("tsma_soak_player")
    qos = QoSProfile(depth=2000, reliability=ReliabilityPolicy.BEST_EFFORT)
    pub_imu = pub_node.create_publisher(Imu, "/bogie/imu", qos)
    pub_odom = pub_node.create_publisher(Odometry, "/odom", qos)
    end = time.monotonic() + 30
    while time.monotonic() < end and (pub_imu.get_subscription_count() == 0 or pub_odom.get_subscription_count() == 0):
        time.sleep(0.1)
    if pub_imu.get_subscription_count() == 0:
        print("soak: the node did not subscribe within 30 s", file=sys.stderr)
        node.kill()
        return 1
    time.sleep(1.0)

    imu, odom = Imu(), Odometry()
    imu.header.frame_id = "bogie_imu"
    imu.orientation_covariance[0] = -1.0
    odom.header.frame_id = "track"
    odom.twist.twist.linear.x = float(drive.speed)
    step = int(round(cfg.integrator.dt * 1e9))
    sent_imu = sent_odom = 0
    rss: list[tuple[float, float]] = []
    t_start = time.monotonic()
    next_report = t_start
    batch = 10  # publish 10 ms of samples per wake-up
    for i0 in range(0, n_total, batch):
        due = t_start + i0 * cfg.integrator.dt
        lag = due - time.monotonic()
        if lag > 0:
            time.sleep(lag)
        for i in range(i0, min(i0 + batch, n_total)):
            t_ns = synthetic.T0_NS + i * step
            sec, nsec = divmod(t_ns, 1_000_000_000)
            imu.header.stamp.sec, imu.header.stamp.nanosec = int(sec), int(nsec)
            imu.linear_acceleration.z = float(GRAVITY - acc[i])
            pub_imu.publish(imu)
            sent_imu += 1
            if i % 20 == 0 or i == n_total - 1:
                odom.header.stamp = imu.header.stamp
                odom.pose.pose.position.x = float(x[i])
                pub_odom.publish(odom)
                sent_odom += 1
        now = time.monotonic()
        if now >= next_report:
            rss.append((now - t_start, rss_mb(node.pid)))
            next_report = now + 5.0
            if len(rss) % 6 == 1:
                try:
                    done = sum(1 for _ in open(out / "phases.csv")) - 1
                except OSError:
                    done = 0
                print(f"soak: {now - t_start:6.0f} s, {sent_imu} IMU sent ({sent_imu * 0.001 * drive.speed:.0f} m), "
                      f"{done} phases recorded, node RSS {rss[-1][1]:.0f} MB", flush=True)
    late = time.monotonic() - (t_start + n_total * cfg.integrator.dt)
    time.sleep(5.0)  # the last phases: the worker finishes them, then the node is stopped
    wait_end = time.monotonic() + 120
    while time.monotonic() < wait_end:
        try:
            rows = list(csv.DictReader(open(out / "phases.csv")))
        except OSError:
            rows = []
        if len(rows) >= expected:
            break
        time.sleep(1.0)
    rss.append((time.monotonic() - t_start, rss_mb(node.pid)))
    node.send_signal(signal.SIGINT)
    try:
        code = node.wait(timeout=60)
    except subprocess.TimeoutExpired:
        node.kill()
        code = "killed (hung on SIGINT)"
    node_log.close()
    log = (out / "node.log").read_text()
    pub_node.destroy_node()
    rclpy.shutdown()

    m = re.search(r"received (\d+) IMU and (\d+) odometry messages", log or "")
    got_imu, got_odom = (int(m.group(1)), int(m.group(2))) if m else (-1, -1)
    rows = list(csv.DictReader(open(out / "phases.csv")))
    status = {s: sum(r["status"] == s for r in rows) for s in ("inferred", "skipped", "failed")}
    reasons: dict[str, int] = {}
    for r in rows:
        if r["status"] != "inferred":
            key = r["reason"].split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
    t = np.array([a for a, _ in rss])
    r_mb = np.array([b for _, b in rss])
    half = t >= t[-1] / 2
    slope = np.polyfit(t[half], r_mb[half], 1)[0] * 60 if half.sum() >= 2 else float("nan")
    print()
    cut = sum("deadline:" in r["reason"] for r in rows if r["status"] == "inferred")
    print(f"drive: {args.minutes:g} min of {prof.name} ({args.rail} rail), {x[-1] - x[0]:.0f} m at 120 km/h, "
          f"solver {args.solver}, {os.cpu_count()} cores; player finished {late:+.1f} s from real time")
    print(f"callbacks lost: IMU {sent_imu - got_imu} of {sent_imu}, odometry {sent_odom - got_odom} of {sent_odom}")
    print(f"phases accounted for: {len(rows)} of {expected} ({status['inferred']} inferred, {status['skipped']} "
          f"skipped, {status['failed']} failed){'; skipped: ' + str(reasons) if reasons else ''}; "
          f"{cut} inferred phases stopped at their deadline")
    print(f"node RSS: start {r_mb[0]:.0f} MB, peak {np.nanmax(r_mb):.0f} MB, end {r_mb[-1]:.0f} MB; "
          f"growth over the second half {slope:+.2f} MB/min")
    print(f"node exit: {code}; outputs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
