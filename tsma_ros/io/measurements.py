"""From bag messages to the measured signal the inference fits: 1 ms grid, chainage, speed.

- IMU samples are ordered by header stamp (never arrival time); duplicated stamps keep the first.
- Specific force (REP-145, +g at rest, z up) becomes the downward dynamic bogie acceleration
  a = g - f_z, which is what the model's bogie DOF (positive down) produces.
- Chainage comes from odometry position interpolated at each sample's stamp.
- The signal is linearly resampled onto the model's grid; grid points farther than half a step
  from any real sample are marked invalid, so dropouts are never filled in silently.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import GRAVITY
from .bag_reader import BagData, BagError, decoder
from .messages import parse_stiffness_array

MAX_ABS_SPECIFIC_FORCE = 50.0 * GRAVITY


@dataclass
class Samples:
    """IMU and odometry samples as arrays, by header stamp (ns)."""

    imu_t: np.ndarray
    imu_fz: np.ndarray
    odom_t: np.ndarray
    odom_x: np.ndarray
    odom_v: np.ndarray
    rejected: dict[str, int] = field(default_factory=dict)


@dataclass
class Measurements:
    """The measured signal on the model's grid. Grid point i is global index j_base + i, at time
    t0_ns + (j_base + i) * dt: a live buffer that drops old samples keeps the indices of a replay."""

    t0_ns: int
    dt: float
    acc: np.ndarray  # downward dynamic bogie acceleration on the grid, m/s^2
    valid: np.ndarray  # bool: a real sample within half a step
    chainage: np.ndarray  # m, of the measuring wheelset
    speed: np.ndarray  # m/s from odometry
    rejected: dict[str, int]
    odom_age: np.ndarray | None = None  # s from each grid point to the nearest odometry message
    truth: np.ndarray | None = None  # (N, 3) chainage, stiffness, stddev
    j_base: int = 0

    @property
    def n(self) -> int:
        return int(self.acc.size)

    def time_ns(self, j: int) -> int:
        """Stamp of global grid index j."""
        return self.t0_ns + int(round(j * self.dt * 1e9))


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def samples_from_bag(bag: BagData, imu_topic: str, odom_topic: str, imu_frame: str | None = None) -> Samples:
    """The samples of the bag's first run (see runs_from_bag)."""
    return runs_from_bag(bag, imu_topic, odom_topic, imu_frame)[0]


def run_starts(stamps: np.ndarray, jump_ns: int) -> np.ndarray:
    """Indices (in arrival order) where a new run starts: a stamp more than jump_ns before the
    latest one seen so far. Smaller steps back are only out of order, and get sorted."""
    if stamps.size == 0:
        return np.zeros(0, dtype=int)
    starts = []
    top = stamps[0]
    for i in range(1, stamps.size):  # a run's latest stamp restarts with the run
        if stamps[i] < top - jump_ns:
            starts.append(i)
            top = stamps[i]
        else:
            top = max(top, stamps[i])
    return np.array(starts, dtype=int)


def runs_from_bag(bag: BagData, imu_topic: str, odom_topic: str, imu_frame: str | None = None,
                  new_run_after_s: float = 1.0) -> list[Samples]:
    """IMU and odometry samples split into runs where the stamps jump back (a looped recording,
    a restarted clock) by more than new_run_after_s; the n-th IMU run goes with the n-th odometry
    run. Each run is cleaned on its own."""
    missing = [t for t in (imu_topic, odom_topic) if t not in bag.topics]
    if missing:
        found = ", ".join(f"{t} ({d.msgtype})" for t, d in sorted(bag.topics.items())) or "none"
        raise BagError(f"bag has no {' or '.join(missing)} topic; topics found: {found}")
    imu_td, odom_td = bag.topics[imu_topic], bag.topics[odom_topic]
    if imu_td.msgtype != "sensor_msgs/msg/Imu":
        raise BagError(f"{imu_topic} carries {imu_td.msgtype}, expected sensor_msgs/msg/Imu")
    if odom_td.msgtype != "nav_msgs/msg/Odometry":
        raise BagError(f"{odom_topic} carries {odom_td.msgtype}, expected nav_msgs/msg/Odometry")
    rejected = {"non_finite": 0, "absurd": 0, "wrong_frame": 0, "undecodable": 0}
    dec = decoder(imu_td)
    t, fz = [], []
    for payload in imu_td.payloads:
        try:
            m = dec(payload)
        except Exception:
            rejected["undecodable"] += 1
            continue
        if imu_frame is not None and m.header.frame_id != imu_frame:
            rejected["wrong_frame"] += 1
            continue
        t.append(_stamp_ns(m.header))
        fz.append(m.linear_acceleration.z)
    dec = decoder(odom_td)
    ot, ox, ov = [], [], []
    for payload in odom_td.payloads:
        try:
            m = dec(payload)
        except Exception:
            rejected["undecodable"] += 1
            continue
        x, v = m.pose.pose.position.x, m.twist.twist.linear.x
        if not (np.isfinite(x) and np.isfinite(v)):
            rejected["non_finite"] += 1
            continue
        ot.append(_stamp_ns(m.header))
        ox.append(x)
        ov.append(v)
    t, fz = np.array(t, dtype=np.int64), np.array(fz, dtype=float)
    ot, ox, ov = np.array(ot, dtype=np.int64), np.array(ox, dtype=float), np.array(ov, dtype=float)
    jump = int(new_run_after_s * 1e9)
    cut_i = np.r_[0, run_starts(t, jump), t.size]
    cut_o = np.r_[0, run_starts(ot, jump), ot.size]
    n = min(cut_i.size, cut_o.size) - 1
    if cut_i.size != cut_o.size:  # a run on one topic with nothing on the other: its samples are unusable
        rejected["unpaired_run"] = int(abs(cut_i.size - cut_o.size))
    runs = []
    for r in range(n):
        i0, i1 = cut_i[r], cut_i[r + 1]
        o0, o1 = cut_o[r], cut_o[r + 1]
        runs.append(clean(t[i0:i1], fz[i0:i1], ot[o0:o1], ox[o0:o1], ov[o0:o1], rejected if r == 0 else {}))
    return runs


def clean(imu_t: np.ndarray, imu_fz: np.ndarray, odom_t: np.ndarray, odom_x: np.ndarray,
          odom_v: np.ndarray, rejected: dict[str, int] | None = None) -> Samples:
    """Reject non-finite and absurd samples, order by stamp and drop duplicated stamps, counting each."""
    rejected = dict(rejected or {})
    for key in ("non_finite", "absurd", "duplicate_stamp"):
        rejected.setdefault(key, 0)
    finite = np.isfinite(imu_fz)
    rejected["non_finite"] += int(np.count_nonzero(~finite))
    absurd = finite & (np.abs(imu_fz) > MAX_ABS_SPECIFIC_FORCE)
    rejected["absurd"] += int(np.count_nonzero(absurd))
    keep = finite & ~absurd
    imu_t, imu_fz = imu_t[keep], imu_fz[keep]
    order = np.argsort(imu_t, kind="stable")
    imu_t, imu_fz = imu_t[order], imu_fz[order]
    dup = np.zeros(imu_t.size, dtype=bool)
    dup[1:] = imu_t[1:] == imu_t[:-1]
    rejected["duplicate_stamp"] += int(np.count_nonzero(dup))
    imu_t, imu_fz = imu_t[~dup], imu_fz[~dup]
    order = np.argsort(odom_t, kind="stable")
    odom_t, odom_x, odom_v = odom_t[order], odom_x[order], odom_v[order]
    dup = np.zeros(odom_t.size, dtype=bool)
    dup[1:] = odom_t[1:] == odom_t[:-1]
    odom_t, odom_x, odom_v = odom_t[~dup], odom_x[~dup], odom_v[~dup]
    return Samples(imu_t, imu_fz, odom_t, odom_x, odom_v, rejected)


def to_grid(s: Samples, dt: float, t0_ns: int | None = None) -> Measurements:
    """Resample onto a grid of step dt from the first IMU stamp inside the odometry span.

    With ``t0_ns`` the grid keeps that origin (global indices) and starts at its first point
    inside the data.
    """
    if s.imu_t.size < 2:
        raise BagError(f"too few usable IMU samples ({s.imu_t.size})")
    if s.odom_t.size < 2:
        raise BagError(f"too few usable odometry messages ({s.odom_t.size})")
    inside = (s.imu_t >= s.odom_t[0]) & (s.imu_t <= s.odom_t[-1])
    if np.count_nonzero(inside) < 2:
        raise BagError("IMU and odometry stamps do not overlap")
    t_imu = s.imu_t[inside]
    f = s.imu_fz[inside]
    step = int(round(dt * 1e9))
    t_origin = int(t_imu[0]) if t0_ns is None else int(t0_ns)
    j_base = 0 if t0_ns is None else max(0, -(-(int(t_imu[0]) - t_origin) // step))
    t0 = t_origin + j_base * step
    n = int((int(t_imu[-1]) - t0) // step) + 1
    if n < 2:
        raise BagError("too few IMU samples on the grid")
    rel_imu = (t_imu - t0).astype(float)
    tg = np.arange(n, dtype=float) * step
    acc = GRAVITY - np.interp(tg, rel_imu, f)
    idx = np.clip(np.searchsorted(rel_imu, tg), 1, rel_imu.size - 1)
    nearest = np.minimum(np.abs(rel_imu[idx] - tg), np.abs(rel_imu[idx - 1] - tg))
    valid = nearest <= 0.5 * step + 1.0
    rel_odom = (s.odom_t - t0).astype(float)
    chainage = np.interp(tg, rel_odom, s.odom_x)
    speed = np.interp(tg, rel_odom, s.odom_v)
    k = np.clip(np.searchsorted(rel_odom, tg), 1, rel_odom.size - 1)
    age = np.minimum(np.abs(rel_odom[k] - tg), np.abs(rel_odom[k - 1] - tg)) * 1e-9
    return Measurements(t_origin, dt, acc, valid, chainage, speed, dict(s.rejected), odom_age=age, j_base=j_base)


def truth_from_bag(bag: BagData, topic: str = "/tsma/true_stiffness") -> np.ndarray | None:
    td = bag.topics.get(topic)
    if td is None or not td.payloads:
        return None
    m = decoder(td)(td.payloads[-1])
    dims = [(d.label, d.size, d.stride) for d in m.layout.dim]
    return parse_stiffness_array(dims, np.asarray(m.data))


LOAD_TOPIC = "/vehicle/load"


def load_from_bag(bag: BagData, mc: float, topic: str = LOAD_TOPIC) -> tuple[float, float] | None:
    """A carriage load the train measured (its load weighing), as the joint solve's prior: the
    topic's std_msgs/msg/Float64MultiArray ``data = [mass_kg, stddev_kg]`` is the mass on the
    measuring bogie's secondary suspension in the model's terms (``vehicle.mc``), the median over
    the pass's messages. Returned as (ln of mass / mc, its sd in ln), or None (no topic, or a value
    that is not a positive mass: then the solve uses its own prior, and the bag reader has warned)."""
    td = bag.topics.get(topic)
    if td is None or not td.payloads:
        return None
    dec = decoder(td)
    vals = [v for v in (load_value(dec(p).data) for p in td.payloads) if v is not None]
    if not vals:
        bag.warnings.append(f"{topic}: no message holds [mass_kg > 0, stddev_kg > 0]; the load is not used")
        return None
    return relative_load(vals, mc)


def load_value(data) -> tuple[float, float] | None:
    """A /vehicle/load message's [mass_kg, stddev_kg], or None if it is not a positive mass and sd."""
    d = np.asarray(data, dtype=float)
    if d.size >= 2 and np.isfinite(d[:2]).all() and d[0] > 0 and d[1] > 0:
        return float(d[0]), float(d[1])
    return None


def relative_load(values: list[tuple[float, float]], mc: float) -> tuple[float, float]:
    """Measured loads (kg, sd kg) as the joint solve's load prior: ln of the median mass over
    ``mc``, and its sd in ln."""
    m, s = np.median(np.array(values, dtype=float), axis=0)
    return float(np.log(m / mc)), float(s / m)
