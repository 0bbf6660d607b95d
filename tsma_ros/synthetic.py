"""Synthetic drives: the vehicle crossing a known profile, recorded as a train would record it.

Truth comes from a better model than the one the inference fits (``fidelity="reference"``, the
default): a rail mesh of REFERENCE_ELEMENTS elements per sleeper bay, Newmark steps of
REFERENCE_OVERSAMPLE per IMU sample, and the acceleration passed through the accelerometer's
front end before it is sampled at the IMU rate. The front end is modelled as the linear-phase FIR
anti-alias filter of a sigma-delta acquisition chain (flat to about 300 Hz, -6 dB at
FRONT_END_CUTOFF_HZ, stop band from 500 Hz), whose constant group delay such a chain removes from
its stamps. ``fidelity="inference"`` simulates exactly the inference model, for tests that need a
matched model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import GRAVITY, Config
from .io import messages
from .io.bag_writer import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, BagWriter
from .model import simulation, vehicle
from .model.irregularity import Irregularity
from .profiles import Profile, ProfileError

FIDELITIES = ("reference", "inference")
REFERENCE_ELEMENTS = 4  # per sleeper bay: within 0.1 % of 8 elements (test_convergence.py)
REFERENCE_OVERSAMPLE = 10  # 0.1 ms steps at a 1 kHz IMU
FRONT_END_CUTOFF_HZ = 400.0
FRONT_END_TAPS_S = 0.02  # the filter's length in seconds (201 taps at 10 kHz)
T0_NS = 1_767_225_600 * 1_000_000_000  # 2026-01-01T00:00:00Z: recordings carry wall-clock stamps
IMU_TOPIC, ODOM_TOPIC, TRUTH_TOPIC = "/bogie/imu", "/odom", "/tsma/true_stiffness"
GEOMETRY_TRUTH_TOPIC = "/tsma/true_geometry"
ODOM_DECIMATION = 20  # 50 Hz odometry from the 1 kHz model grid


@dataclass
class Drive:
    time_s: np.ndarray  # (T+1,) from 0
    chainage: np.ndarray  # (T+1,) of the measuring wheelset, m
    speed: float
    clean_acc: np.ndarray  # (T+1,) downward bogie acceleration, m/s^2 (0 at the static start)
    measured_acc: np.ndarray  # clean + noise
    contact_force: np.ndarray
    displacements: np.ndarray
    irregularity: Irregularity | None = None  # the rail top the wheels rode on (chainage, level)


def default_range(profile: Profile) -> tuple[float, float]:
    """From the 16th sleeper to the 16th-last, leaving 15 sleepers of rail at each end."""
    return float(profile.chainage[15]), float(profile.chainage[-16])


def reference_config(cfg: Config) -> Config:
    """The converged model of the same vehicle and track, stepped at the oversampled rate."""
    return cfg.replace(track={"elements_per_bay": max(REFERENCE_ELEMENTS, cfg.track.elements_per_bay),
                              "load_point_flexibility": True},
                       integrator={"dt": cfg.integrator.dt / REFERENCE_OVERSAMPLE, "substeps": 1,
                                   "scheme": "newmark"})


def front_end(acc: np.ndarray, fs_in: float, fs_out: float) -> np.ndarray:
    """The accelerometer chain: linear-phase FIR low-pass (delay removed), then sampled at fs_out.

    ``acc[0]`` is the static start (at rest before it, so the history is padded with it); the
    end is padded with the last value. Returns samples at 0, 1/fs_out, ...
    """
    from scipy import signal

    n = int(round(fs_in / fs_out))
    taps = signal.firwin(int(FRONT_END_TAPS_S * fs_in) | 1, FRONT_END_CUTOFF_HZ, fs=fs_in)
    half = taps.size // 2
    padded = np.concatenate([np.full(half, acc[0]), acc, np.full(half, acc[-1])])
    filtered = signal.oaconvolve(padded, taps, mode="valid")
    return filtered[::n]


def simulate_drive(profile: Profile, cfg: Config, speed_kmh: float, noise: float, seed: int,
                   start_m: float | None = None, end_m: float | None = None,
                   progress: bool = False, fidelity: str = "reference",
                   irregularity: Irregularity | None = None, noise_abs: float | None = None) -> Drive:
    """The vehicle crossing ``profile`` from ``start_m`` to ``end_m`` at constant speed, with its
    wheels on the rail top's ``irregularity`` (chainage, level m positive down) if given.

    ``noise`` is a fraction of the signal's RMS; ``noise_abs`` (m/s^2 RMS), when given, replaces it:
    an accelerometer's own noise floor, which does not grow with the signal (on uneven rail 3 % of
    the signal is ten times a sensor's floor)."""
    c0, c1 = default_range(profile)
    lo, hi = float(profile.chainage[0]), float(profile.chainage[-1])
    start = c0 if start_m is None else start_m
    end = c1 if end_m is None else end_m
    if not lo <= start < hi:
        raise ProfileError(f"--start-m {start:g} is outside the profile ({lo:g}..{hi:g} m)")
    if not lo < end <= hi:
        raise ProfileError(f"--end-m {end:g} is outside the profile ({lo:g}..{hi:g} m)")
    if end <= start:
        raise ProfileError(f"--end-m {end:g} must be beyond --start-m {start:g}")
    if not speed_kmh > 0:
        raise ProfileError(f"--speed-kmh must be > 0, got {speed_kmh:g}")
    if not noise >= 0:
        raise ProfileError(f"--noise must be >= 0, got {noise:g}")
    if noise_abs is not None and not (math.isfinite(noise_abs) and noise_abs > 0):
        raise ProfileError(f"--noise-abs must be a positive m/s^2 RMS, got {noise_abs:g}")
    if fidelity not in FIDELITIES:
        raise ProfileError(f"fidelity must be one of {', '.join(FIDELITIES)}, got '{fidelity}'")
    v = speed_kmh / 3.6
    dt = cfg.integrator.dt
    T = int(np.floor((end - start) / (v * dt) + 1e-9))
    if T < 2:
        raise ProfileError("the drive is shorter than two time steps")
    n = REFERENCE_OVERSAMPLE if fidelity == "reference" else 1
    sim_cfg = reference_config(cfg) if fidelity == "reference" else cfg
    x_local = simulation.constant_speed_positions(start - profile.sleeper_offset, v, T, dt)
    x_sim = simulation.constant_speed_positions(start - profile.sleeper_offset, v, T * n, dt / n)
    k = profile.stiffness
    irr = None
    if irregularity is not None and irregularity.chainage.size:
        irr = (irregularity.chainage - profile.sleeper_offset, irregularity.level)  # the model's frame
    state = simulation.static_state(k, x_sim[0], sim_cfg, irr)
    acc = np.zeros(T * n + 1)
    force = np.zeros(T * n + 1)
    disp = np.zeros((T * n + 1, 4))
    force[0] = cfg.vehicle.total_mass * GRAVITY
    lead = int(vehicle.model(cfg.vehicle).wheels[0])
    disp[0] = [state[0, 0], state[0, 1], state[0, lead], state[0, lead] - force[0] / cfg.vehicle.kH]
    chunk = 500 * n
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=T, unit="sample", desc=f"simulate ({fidelity})", leave=False)
    for s in range(0, T * n, chunk):
        e = min(T * n, s + chunk)
        run = simulation.simulate(k, x_sim[s : e + 1], sim_cfg, state, irr)
        state = run.state
        acc[s + 1 : e + 1] = run.bogie_acc
        force[s + 1 : e + 1] = run.contact_force
        disp[s + 1 : e + 1] = run.displacements
        if bar is not None:
            bar.update((e - s) // n)
    if bar is not None:
        bar.close()
    if n > 1:
        acc = front_end(acc, n / dt, 1.0 / dt)
        force, disp = force[::n], disp[::n]
    rng = np.random.default_rng(seed)
    sigma = noise * np.sqrt(np.mean(acc**2)) if noise_abs is None else noise_abs
    measured = acc + rng.normal(0.0, sigma, acc.size) if sigma > 0 else acc.copy()
    return Drive(np.arange(T + 1) * dt, x_local + profile.sleeper_offset, v, acc, measured, force, disp,
                 irregularity if irr is not None else None)


def recorded_from(drive: Drive, metres: float) -> Drive:
    """The drive as a recorder started ``metres`` after it would see it: the vehicle in motion."""
    cut = int(np.searchsorted(drive.chainage, drive.chainage[0] + metres))
    if cut >= drive.time_s.size - 2:
        raise ProfileError(f"the drive is shorter than {metres:g} m")
    keep = slice(cut, None)
    return Drive(drive.time_s[keep] - drive.time_s[cut], drive.chainage[keep], drive.speed, drive.clean_acc[keep],
                 drive.measured_acc[keep], drive.contact_force[keep], drive.displacements[keep], drive.irregularity)


def write_bag(drive: Drive, profile: Profile, out: str | Path, dt: float,
              imu_recorded: np.ndarray | None = None, t0_ns: int = T0_NS,
              odometry: tuple[float, float] = (0.0, 1.0), vehicle_id: str = "",
              measured_load: tuple[float, float] | None = None) -> None:
    """The drive as a rosbag2 bag folder: /bogie/imu 1 kHz, /odom 50 Hz, /tsma/true_stiffness once.

    ``imu_recorded`` (bool per sample) leaves out IMU samples, to record a sensor dropout;
    ``t0_ns`` is the recording's first stamp; ``odometry`` (offset m, scale) is the odometer's
    error: it reports (chainage - offset) / scale, and the speed divided by the scale.
    ``vehicle_id`` is recorded in the bag's custom data; ``measured_load`` (mass kg, sd kg, in
    ``vehicle.mc``'s terms) is written once as the train's load weighing, ``/vehicle/load``.
    """
    offset, scale = odometry
    with BagWriter(out) as bag:
        if vehicle_id:
            bag.set_custom_data({"vehicle_id": vehicle_id})
        bag.add_topic(IMU_TOPIC, "sensor_msgs/msg/Imu", SENSOR_QOS)
        bag.add_topic(ODOM_TOPIC, "nav_msgs/msg/Odometry", RELIABLE_QOS)
        bag.add_topic(TRUTH_TOPIC, "std_msgs/msg/Float64MultiArray", LATCHED_QOS)
        bag.write(TRUTH_TOPIC, messages.stiffness_array(profile.chainage, profile.stiffness,
                                                        np.zeros(profile.n_sleepers)), t0_ns)
        if drive.irregularity is not None:  # the rail's true vertical profile, for scoring
            bag.add_topic(GEOMETRY_TRUTH_TOPIC, "std_msgs/msg/Float64MultiArray", LATCHED_QOS)
            irr = drive.irregularity
            bag.write(GEOMETRY_TRUTH_TOPIC, messages.point_array([irr.chainage, irr.level],
                                                                 messages.GEOMETRY_TRUTH_LABELS), t0_ns)
        if measured_load is not None:
            bag.add_topic("/vehicle/load", "std_msgs/msg/Float64MultiArray", LATCHED_QOS)
            bag.write("/vehicle/load", {"layout": {"dim": [], "data_offset": 0},
                                        "data": [float(measured_load[0]), float(measured_load[1])]}, t0_ns)
        step_ns = int(round(dt * 1e9))
        for i in range(drive.time_s.size):
            t_ns = t0_ns + i * step_ns
            if i % ODOM_DECIMATION == 0 or i == drive.time_s.size - 1:
                bag.write(ODOM_TOPIC, messages.odometry(t_ns, (drive.chainage[i] - offset) / scale,
                                                        drive.speed / scale), t_ns)
            if imu_recorded is None or imu_recorded[i]:
                bag.write(IMU_TOPIC, messages.imu(t_ns, GRAVITY - drive.measured_acc[i]), t_ns)


def plot_drive(drive: Drive, profile: Profile, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    ax[0].plot(profile.chainage, profile.stiffness / 1e6, ".-", ms=3, lw=0.8)
    ax[0].set_ylabel("stiffness (MN/m)")
    ax[0].set_title(f"{profile.name}: {drive.speed * 3.6:.0f} km/h")
    ax[1].plot(drive.chainage, drive.clean_acc, lw=1.0, color="k", label="clean")
    ax[1].plot(drive.chainage, drive.measured_acc, lw=0.5, alpha=0.7, label="measured")
    ax[1].set_ylabel("bogie acc. (m/s², down)")
    ax[1].legend(loc="upper right")
    ax[2].plot(drive.chainage, drive.contact_force / 1e3, lw=0.8)
    ax[2].set_ylabel("contact force (kN)")
    ax[2].set_xlabel("chainage (m)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def loaded_level(profile: Profile, cfg: Config, irregularity: Irregularity | None, chainage: np.ndarray,
                 fidelity: str = "reference") -> np.ndarray:
    """The true loaded longitudinal level at ``chainage`` (m, positive down): the rail's own level
    plus the rail top's static deflection under the leading wheelset's static load, on the true
    support and the model of ``fidelity`` (what geometry.csv estimates)."""
    from .inference.rail_level import static_deflection

    sim_cfg = reference_config(cfg) if fidelity == "reference" else cfg
    x = np.asarray(chainage, float) - profile.sleeper_offset
    level = np.zeros(x.size) if irregularity is None else irregularity.at(chainage)
    return level + static_deflection(profile.stiffness, x, sim_cfg)
