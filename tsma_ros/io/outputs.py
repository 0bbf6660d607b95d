"""Result files, written as each phase ends so that an interrupted run keeps what it finished.

DIR/profile.csv, DIR/phases.csv, DIR/geometry.csv (columns in CONVENTIONS.md), DIR/stiffness.mcap (+ metadata.yaml,
so DIR is also a rosbag2 bag of what the node publishes) and, at the end, DIR/profile.png.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import VEHICLE_PROPERTIES, Track, Vehicle, vehicle_label
from ..inference.phase import PhaseResult
from ..model import rail
from . import messages
from .bag_reader import BagError, read_bag
from .bag_writer import LATCHED_QOS, RELIABLE_QOS, BagWriter

# stiffness_n_per_m is the global support stiffness (the paper's k: on a two-layer track the
# railpad and the substructure in series); a two-layer track adds substructure_n_per_m, the
# ballast and subgrade under it
PROFILE_COLUMNS = ["chainage_m", "stiffness_n_per_m", "stddev_n_per_m"]
SUBSTRUCTURE_COLUMN = "substructure_n_per_m"
# CONVENTIONS.md's columns, then the provenance: which vehicle parameters the phase used
PHASE_COLUMNS = ["phase", "start_m", "end_m", "status", "reason", "objective", "generations", "simulations",
                 "wall_s", "vehicle_calibration"]
STIFFNESS_TOPIC, PROFILE_TOPIC, GEOMETRY_TOPIC = "/tsma/stiffness", "/tsma/profile", "/tsma/geometry"
ALERTS_TOPIC = "/tsma/alerts"
# with a track map's prior: the zones the pass finds changed against it (inference/map_prior.py)
ALERT_COLUMNS = ["chainage_m", "length_m", "change", "z"]
# the loaded longitudinal level under the pass's static wheel load, every 0.25 m (positive down)
GEOMETRY_COLUMNS = ["chainage_m", "level_m", "stddev_m"]
GEOMETRY_LABELS = ",".join(GEOMETRY_COLUMNS)


class ProfileStore:
    """The sleepers inferred so far, by chainage: all of them, or with ``window_m`` only those
    within that many metres of the latest one added (the node's bound on memory; the files keep
    every sleeper)."""

    def __init__(self, window_m: float | None = None) -> None:
        self._rows: dict[float, tuple[float, float]] = {}
        self.window_m = window_m
        self._order: deque[float] = deque()  # keys in the order they were added, for the window

    def add(self, r: PhaseResult) -> None:
        for c, k, s in zip(r.chainage, r.stiffness, r.stddev, strict=True):
            self.add_row(c, k, s)

    def add_row(self, chainage: float, stiffness: float, stddev: float) -> None:
        key = round(float(chainage), 6)
        if key not in self._rows:
            self._order.append(key)
        self._rows[key] = (float(stiffness), float(stddev))
        if self.window_m is not None:
            # the oldest first: on a line run in one direction they are also the farthest
            while self._order and abs(self._order[0] - key) > self.window_m:
                self._rows.pop(self._order.popleft(), None)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        keys = sorted(self._rows)
        k = np.array([self._rows[c][0] for c in keys])
        s = np.array([self._rows[c][1] for c in keys])
        return np.array(keys, dtype=float), k, s

    def __len__(self) -> int:
        return len(self._rows)


class GeometryStore(ProfileStore):
    """The loaded level measured so far by chainage, all of it or (``window_m``) the last metres:
    rows of (chainage, level, stddev), kept as the profile's are."""

    def message(self) -> dict:
        return messages.point_array(list(self.arrays()), GEOMETRY_LABELS)


def _fmt(v: float) -> str:
    return "" if isinstance(v, float) and math.isnan(v) else f"{v:.9g}"


def _repair_tail(path: Path) -> int:
    """Cut a last line that a crash left half written; returns the bytes removed."""
    if not path.exists() or path.stat().st_size == 0:
        return 0
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return 0
    keep = data.rfind(b"\n") + 1
    with path.open("r+b") as fh:
        fh.truncate(keep)
        fh.flush()
        os.fsync(fh.fileno())
    return len(data) - keep


@dataclass
class Recovered:
    """What an output folder already held when it was opened again (after a crash or a stop)."""

    phases: int = 0
    last_phase: int = -1  # the highest phase number recorded
    sleepers: int = 0
    messages: int = 0
    last_time_ns: int | None = None  # stamp of the last phase published: data up to it are done
    # every phase recorded, as (start_m, end_m) in file order: phases after the last published
    # one (skipped, failed, or published just before a crash cut the mcap) have no stamp on disk,
    # so a resumed run recognises them by their span
    spans: list[tuple[float, float]] = field(default_factory=list)
    notes: tuple[str, ...] = ()


class _CsvAppender:
    def __init__(self, path: Path, columns: list[str]) -> None:
        new = not path.exists() or path.stat().st_size == 0
        self._keep = len(columns)
        if not new:  # a file an older version began keeps its own columns (a prefix of ours)
            with path.open(newline="") as fh:
                header = next(csv.reader(fh), [])
            if header == columns[: len(header)]:
                self._keep = len(header)
        self._fh = path.open("a", newline="")
        self._w = csv.writer(self._fh)
        if new:
            self._w.writerow(columns)
            self.flush()

    def rows(self, rows: list[list]) -> None:
        self._w.writerows([r[: self._keep] for r in rows])
        self.flush()

    def flush(self) -> None:
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def substructure(stiffness: np.ndarray, track: Track) -> np.ndarray:
    """The substructure stiffness under each sleeper, from the global k and the pad: 1/kb = 1/k - 1/kp
    (NaN where k is not below the pad's: no substructure gives it); k itself on a single layer."""
    k = np.asarray(stiffness, dtype=float)
    return k if track.model != "two_layer" else rail.substructure_of(k, track.pad_stiffness)


def write_profile(path: str | Path, chainage: np.ndarray, stiffness: np.ndarray, stddev: np.ndarray,
                  track: Track) -> None:
    """profile.csv written whole, atomically (a temporary file, fsync, rename): a replay's profile
    replaced by the run's solve (trackmap/run_support.py) is either the old one or the new one."""
    path = Path(path)
    two = track.model == "two_layer"
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PROFILE_COLUMNS + ([SUBSTRUCTURE_COLUMN] if two else []))
        sub = substructure(stiffness, track)
        for c, k, s, b in zip(chainage, stiffness, stddev, sub, strict=True):
            w.writerow([_fmt(float(c)), _fmt(float(k)), _fmt(float(s))] + ([_fmt(float(b))] if two else []))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class OutputDir:
    """The output folder of a replay or of the node."""

    def __init__(self, path: str | Path, profile_window_m: float | None = None,
                 profile_every_s: float | None = None, vehicle: Vehicle | None = None,
                 track: Track | None = None, alerts: bool = False) -> None:
        """Open the folder, new or not. What it already holds is kept and appended to: a node
        restarted after a crash (or a resumed replay) continues the same files, the phase numbers
        go on from the last one, and ``recovered.last_time_ns`` tells the pipeline which data are
        done, so no phase is recorded twice.

        ``profile_window_m`` bounds the profile kept in memory (and published) to the sleepers
        within that distance of the latest; ``profile_every_s`` records /tsma/profile into
        stiffness.mcap at most once per that many seconds of stamps (and at close), instead of
        after every phase. Both are the node's, for a day of service; replay keeps everything.
        ``vehicle`` is recorded as provenance: its calibration id in every phases.csv row, and its
        id and values in stiffness.mcap's custom data. ``alerts`` (a run with a track map's prior)
        writes alerts.csv, with its header from the start, and records /tsma/alerts."""
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.track = track or Track()
        self.profile = ProfileStore(profile_window_m)
        self.geometry = GeometryStore(profile_window_m)
        self.last_geometry: dict | None = None  # the /tsma/geometry message of the last phase that had one
        self._profile_every_ns = None if profile_every_s is None else int(profile_every_s * 1e9)
        self._profile_last_ns: int | None = None
        self._profile_pending: tuple[dict, int] | None = None
        # /tsma/geometry, the loaded level's window, is recorded as /tsma/profile is: at most once a
        # period (each phase's 2 km window was 24,000 numbers: 0.8 MB a second at 120 km/h)
        self._geometry_last_ns: int | None = None
        self._geometry_pending: tuple[dict, int] | None = None
        self.recovered = self._recover()
        two = self.track.model == "two_layer"
        self._profile_csv = _CsvAppender(self.path / "profile.csv",
                                         PROFILE_COLUMNS + ([SUBSTRUCTURE_COLUMN] if two else []))
        self._phases_csv = _CsvAppender(self.path / "phases.csv", PHASE_COLUMNS)
        self._geometry_csv = _CsvAppender(self.path / "geometry.csv", GEOMETRY_COLUMNS)
        self._alerts_csv = _CsvAppender(self.path / "alerts.csv", ALERT_COLUMNS) if alerts else None
        old = self._old_messages()
        self._bag = BagWriter(self.path, atomic=False, chunk_size=64 * 1024, file_name="stiffness.mcap")
        self.vehicle_calibration = vehicle_label(vehicle or Vehicle())
        if vehicle is not None:
            self._bag.set_custom_data({"vehicle_calibration": self.vehicle_calibration,
                                       "vehicle": json.dumps({n: getattr(vehicle, n) for n in VEHICLE_PROPERTIES})})
        self._bag.add_topic(STIFFNESS_TOPIC, "std_msgs/msg/Float64MultiArray", RELIABLE_QOS)
        self._bag.add_topic(PROFILE_TOPIC, "std_msgs/msg/Float64MultiArray", LATCHED_QOS)
        self._bag.add_topic(GEOMETRY_TOPIC, "std_msgs/msg/Float64MultiArray", LATCHED_QOS)
        if alerts or any(t == ALERTS_TOPIC for t, _, _ in old or []):
            self._bag.add_topic(ALERTS_TOPIC, "std_msgs/msg/Float64MultiArray", RELIABLE_QOS)
        if old is not None:
            for topic, t_ns, data in old:
                self._bag.write_raw(topic, data, t_ns)
            self._bag.flush()
            (self.path / "stiffness.mcap.recovering").unlink()

    def _recover(self) -> Recovered:
        notes = []
        for name in ("profile.csv", "phases.csv", "geometry.csv"):
            cut = _repair_tail(self.path / name)
            if cut:
                notes.append(f"{name}: cut a half-written last line ({cut} bytes)")
        rec = Recovered(notes=tuple(notes))
        prof = self.path / "profile.csv"
        if prof.exists():
            with prof.open(newline="") as fh:
                for row in csv.DictReader(fh):
                    try:
                        self.profile.add_row(float(row["chainage_m"]), float(row["stiffness_n_per_m"]),
                                             float(row["stddev_n_per_m"] or "nan"))
                        rec.sleepers += 1
                    except (KeyError, TypeError, ValueError):
                        continue
        phases = self.path / "phases.csv"
        if phases.exists():
            with phases.open(newline="") as fh:
                for row in csv.DictReader(fh):
                    try:
                        rec.last_phase = max(rec.last_phase, int(row["phase"]))
                        rec.phases += 1
                        span = (round(float(row["start_m"]), 6), round(float(row["end_m"]), 6))
                    except (KeyError, TypeError, ValueError):
                        continue
                    rec.spans.append(span)
        geo = self.path / "geometry.csv"
        if geo.exists():
            # rows past the last phase phases.csv holds belong to a phase a crash cut short: it is
            # inferred again on resume, and its level written again (not twice)
            done = max((end for _, end in rec.spans), default=float("-inf"))
            with geo.open(newline="") as fh:
                lines = fh.read().splitlines(keepends=True)
            kept = lines[:1]
            for line in lines[1:]:
                try:
                    c, z, sd = (float(v or "nan") for v in line.strip().split(","))
                except ValueError:
                    continue
                if c < done - 1e-9:
                    kept.append(line)
                    self.geometry.add_row(c, z, sd)
            if len(kept) < len(lines):
                geo.write_text("".join(kept))
        return rec

    def _old_messages(self) -> list[tuple[str, int, bytes]] | None:
        """The messages of a stiffness.mcap left by an earlier process, to be copied into the new one.

        The old file is renamed first; until the copy is flushed, the renamed file is the one a
        second crash would recover from."""
        current, moving = self.path / "stiffness.mcap", self.path / "stiffness.mcap.recovering"
        if current.exists() and not moving.exists():
            current.rename(moving)
        if not moving.exists():
            return None
        try:
            data = read_bag(moving)
        except BagError:
            self.recovered.notes += ("stiffness.mcap of the earlier run was unreadable and is not carried over",)
            return []
        old = []
        for topic in (STIFFNESS_TOPIC, PROFILE_TOPIC, GEOMETRY_TOPIC, ALERTS_TOPIC):
            td = data.topics.get(topic)
            if td is not None:
                old += [(topic, t, p) for t, p in zip(td.log_times, td.payloads, strict=True)]
        old.sort(key=lambda m: m[1])
        self.recovered.messages = len(old)
        if old:
            self.recovered.last_time_ns = max(t for _, t, _ in old)
        return old

    def phase_done(self, r: PhaseResult, time_ns: int) -> tuple[dict, dict] | None:
        """Record a finished phase; returns the (stiffness, profile) messages if it made sleepers
        final (an inferred phase, or a skipped one that ended the smoother's window)."""
        self._phases_csv.rows([[r.index, _fmt(r.start_m), _fmt(r.end_m), r.status, r.reason, _fmt(r.objective),
                                r.generations, r.simulations, f"{r.wall_s:.3f}", self.vehicle_calibration]])
        self.last_geometry = None
        if r.alerts and self._alerts_csv is not None:
            rows = [a.row() for a in r.alerts]
            self._alerts_csv.rows([[f"{c:.3f}", f"{n:.3f}", f"{d:.4f}", f"{z:.2f}"] for c, n, d, z in rows])
            self._bag.write(ALERTS_TOPIC, messages.alert_array(rows), time_ns)
        if r.geometry is not None and (r.geometry.size or (r.geometry_ahead is not None and r.geometry_ahead.size)):
            self.geometry_done(r.geometry, r.geometry_ahead, time_ns)
        return self.sleepers_done(r.chainage, r.stiffness, r.stddev, time_ns)

    def geometry_done(self, rows: np.ndarray, ahead: np.ndarray | None, time_ns: int) -> None:
        """Record the level's final rows (geometry.csv) and the /tsma/geometry window: the final
        rows of the last profile_window_m, then ``ahead``, the rows nearer the train as they stand
        (a later message revises them)."""
        self._geometry_csv.rows([[_fmt(c), _fmt(z), _fmt(s)] for c, z, s in rows])
        for c, z, s in rows:
            self.geometry.add_row(c, z, s)
        if ahead is not None and ahead.size:
            arrays = [np.concatenate([a, b]) for a, b in zip(self.geometry.arrays(), ahead.T, strict=True)]
            self.last_geometry = messages.point_array(arrays, GEOMETRY_LABELS)
        else:
            self.last_geometry = self.geometry.message()
        every, last = self._profile_every_ns, self._geometry_last_ns
        if every is None or last is None or time_ns - last >= every:
            self._bag.write(GEOMETRY_TOPIC, self.last_geometry, time_ns)
            self._geometry_last_ns, self._geometry_pending = time_ns, None
            self._bag.flush()
        else:
            self._geometry_pending = (self.last_geometry, time_ns)

    def sleepers_done(self, chainage: np.ndarray, stiffness: np.ndarray, stddev: np.ndarray,
                      time_ns: int) -> tuple[dict, dict] | None:
        """Record sleepers that are final (a phase's, or the smoother's last ones when the data
        end); returns the (stiffness, profile) messages, None if there are none."""
        if np.size(chainage) == 0:
            return None
        for c, k, s in zip(chainage, stiffness, stddev, strict=True):
            self.profile.add_row(c, k, s)
        sub = substructure(stiffness, self.track)
        self._profile_csv.rows([[_fmt(c), _fmt(k), _fmt(s), _fmt(b)] for c, k, s, b in
                                zip(chainage, stiffness, stddev, sub, strict=True)])
        stiff = messages.stiffness_array(chainage, stiffness, stddev)
        prof = messages.stiffness_array(*self.profile.arrays())
        self._bag.write(STIFFNESS_TOPIC, stiff, time_ns)
        every = self._profile_every_ns
        if every is None or self._profile_last_ns is None or time_ns - self._profile_last_ns >= every:
            self._bag.write(PROFILE_TOPIC, prof, time_ns)
            self._profile_last_ns, self._profile_pending = time_ns, None
        else:
            self._profile_pending = (prof, time_ns)
        self._bag.flush()
        return stiff, prof

    def close(self) -> None:
        self._profile_csv.close()
        self._phases_csv.close()
        self._geometry_csv.close()
        if self._alerts_csv is not None:
            self._alerts_csv.close()
        if self._profile_pending is not None:  # the last profile is always recorded
            self._bag.write(PROFILE_TOPIC, *self._profile_pending)
            self._profile_pending = None
        if self._geometry_pending is not None:  # and the last level
            self._bag.write(GEOMETRY_TOPIC, *self._geometry_pending)
            self._geometry_pending = None
        self._bag.close()


def plot_profile(path: str | Path, profile: ProfileStore, truth: np.ndarray | None,
                 acc_chainage: np.ndarray, acc: np.ndarray, fits: list[tuple[np.ndarray, np.ndarray]],
                 title: str, geometry: GeometryStore | None = None, quality: list | None = None) -> None:
    """profile.png: the stiffness (with the truth when the bag has one), the loaded level when the
    phases measured it (with ``quality``, inference/quality.Grade, its D1 band and each segment's
    measures), and the bogie acceleration with the fits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c, k, s = profile.arrays()
    level = geometry is not None and len(geometry) > 0
    rows = 3 if level else 2
    fig, ax = plt.subplots(rows, 1, figsize=(11, 7 + 2.5 * (rows - 2)), sharex=True,
                           gridspec_kw={"height_ratios": [3, 2, 2][:rows]})
    if truth is not None:
        ax[0].plot(truth[:, 0], truth[:, 1] / 1e6, "k-", lw=1.2, label="true")
    if c.size:
        ax[0].fill_between(c, (k - s) / 1e6, (k + s) / 1e6, color="C1", alpha=0.3, label="±1σ")
        ax[0].plot(c, k / 1e6, "C1.-", ms=3, lw=1.0, label="inferred")
        pad = 5.0
        ax[0].set_xlim(c.min() - pad, c.max() + pad)
    ax[0].set_ylabel("stiffness per sleeper (MN/m)")
    ax[0].set_title(title)
    ax[0].legend(loc="best")
    if level:
        gc, gz, gs = geometry.arrays()
        ax[1].fill_between(gc, 1e3 * (gz - gs), 1e3 * (gz + gs), color="C0", alpha=0.3, label="±1σ")
        ax[1].plot(gc, 1e3 * gz, "C0-", lw=1.0, label="loaded level")
        if quality:
            from ..model.irregularity import Irregularity, band_passed

            ax[1].plot(gc, 1e3 * (band_passed(Irregularity(gc, gz)) + np.mean(gz)), "C2-", lw=0.8,
                       label="D1 (3-25 m), about the mean")
            for g in quality:
                if g.band != "D1":
                    continue
                if np.isfinite(g.std):
                    ax[1].plot([g.peak_at_m], [1e3 * (g.peak + np.mean(gz))], "rv", ms=6)
                    ax[1].annotate(f"D1 σ {1e3 * g.std:.2f}±{1e3 * g.std_sd:.2f} mm, largest "
                                   f"{1e3 * g.peak:+.2f}±{1e3 * g.peak_sd:.2f} mm", (g.peak_at_m, 1e3 * np.mean(gz)),
                                   fontsize=7, color="r", xytext=(5, 5), textcoords="offset points")
                else:
                    ax[1].annotate(f"{g.start_m:.0f}-{g.end_m:.0f} m: {g.note}",
                                   (max(g.start_m, gc[0]), 1e3 * np.mean(gz)), fontsize=7, color="0.4")
        ax[1].invert_yaxis()  # positive down: a dip in the rail is drawn as one
        ax[1].set_ylabel("level (mm, down)")
        ax[1].legend(loc="upper right")
    ax[-1].plot(acc_chainage, acc, lw=0.5, color="0.4", label="measured")
    for i, (fc, fa) in enumerate(fits):
        ax[-1].plot(fc, fa, lw=0.9, color="C1", label="best fit" if i == 0 else None)
    ax[-1].set_ylabel("bogie acc. (m/s², down)")
    ax[-1].set_xlabel("chainage (m)")
    ax[-1].legend(loc="upper right")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
