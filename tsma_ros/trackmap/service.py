"""The track map's operations over the store: ingest a pass, the fused profile, the alerts.

One module for what the command line (``tsma replay --map``, ``tsma map ...``) and, later, the node
and a batch on a cluster call, so they never disagree.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .. import __version__
from ..config import Config, vehicle_label
from . import fusion
from .passdata import PassData
from .store import MapStore, PassRecord

WINDOW_DAYS = 30.0  # the latest window of the change analysis
SOFT_SPOT_FRACTION = 0.7  # as the node's soft_spot_fraction


def utc(t_ns: int) -> str:
    return dt.datetime.fromtimestamp(t_ns / 1e9, tz=dt.timezone.utc).isoformat(timespec="seconds")


def config_hash(cfg: Config) -> str:
    return hashlib.sha256(json.dumps(asdict(cfg), sort_keys=True, default=str).encode()).hexdigest()[:16]


REFERENCE_PASSES = 20  # a new pass is aligned to the map of the latest this many passes


def _grid(store: MapStore, track_id: str, spacing: float,
          last: int | None = None) -> tuple[np.ndarray, list[tuple[PassRecord, tuple]]]:
    """The track's sleeper grid (the first fused pass's frame) and each fused pass on it (the
    latest ``last`` only, if given)."""
    aligned = []
    fused_passes = [p for p in store.passes(track_id) if p.fused]
    first = fused_passes[:1]
    if last is not None:
        fused_passes = first + [p for p in fused_passes[-last:] if p not in first]
    for p in fused_passes:
        rows = np.array(store.estimates(p.id), dtype=float).reshape(-1, 4)
        c = p.scale * rows[:, 0] + p.shift_m
        aligned.append((p, (c, rows[:, 1], rows[:, 2])))
    if not aligned:
        return np.zeros(0), []
    lo = min(float(a[1][0].min()) for a in aligned)
    hi = max(float(a[1][0].max()) for a in aligned)
    ref = float(aligned[0][1][0][0])  # sleepers of the track's frame sit where the first pass's do
    i0 = int(np.floor((lo - ref) / spacing + 0.5))
    i1 = int(np.floor((hi - ref) / spacing + 0.5))
    return ref + spacing * np.arange(i0, i1 + 1), aligned


def fused(store: MapStore, track_id: str, spacing: float, since: str | None = None,
          until: str | None = None, last: int | None = None) -> fusion.Fused:
    grid, aligned = _grid(store, track_id, spacing, last)
    keep = [a for p, a in aligned
            if (since is None or p.start_utc >= since) and (until is None or p.start_utc <= until)]
    return fusion.fuse(grid, keep, spacing)


def _pass_record(track_id: str, source_hash: str, source: str, vehicle_id: str, start_ns: int,
                 mean_speed: float | None, solver: str, cfg: Config, shift_m: float | None, scale: float | None,
                 fused: bool, reason: str) -> dict:
    """A pass's row of the store, with its provenance (software, config, vehicle calibration)."""
    return {"track_id": track_id, "source_hash": source_hash, "source": source, "vehicle_id": vehicle_id,
            "start_utc": utc(start_ns), "mean_speed_m_s": mean_speed, "solver": solver,
            "config_hash": config_hash(cfg), "software": f"tsma_ros {__version__}", "shift_m": shift_m,
            "scale": scale, "fused": int(fused), "reason": reason,
            "ingested_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "vehicle_calibration": vehicle_label(cfg.vehicle)}


def ingest(store: MapStore, track_id: str, source_hash: str, source: str, vehicle_id: str, start_ns: int,
           mean_speed: float | None, solver: str, cfg: Config, chainage: np.ndarray, k: np.ndarray,
           sd: np.ndarray, refresh: bool = True, data: PassData | None = None
           ) -> tuple[int | None, fusion.Alignment | None]:
    """Align the pass to the map (of the latest REFERENCE_PASSES passes, so a pass costs the same
    however long the track's history), write it in one transaction, and refresh the track's
    alerts unless ``refresh`` is False (a batch refreshes once at its end).

    ``data``, the pass's measurements (trackmap/passdata.py), are stored with it for a joint solve.

    Returns (pass id, alignment); (None, None) when the source was already in the track."""
    if store.has_pass(track_id, source_hash):
        return None, None
    spacing = cfg.track.sleeper_spacing
    have = store.passes(track_id)
    if not any(p.fused for p in have):
        al = fusion.Alignment(0.0, 1.0, 1.0, int(chainage.size), True, "defines the track's frame")
    else:
        m = fused(store, track_id, spacing, last=REFERENCE_PASSES)
        ok = np.isfinite(m.stiffness)
        al = fusion.align(chainage, k, m.chainage[ok], m.stiffness[ok], spacing)
    rec = _pass_record(track_id, source_hash, str(source), vehicle_id, start_ns, mean_speed, solver, cfg,
                       al.shift_m, al.scale, al.ok, "" if al.ok and not al.reason else al.reason)
    quality = np.full(chainage.size, al.correlation if np.isfinite(al.correlation) else np.nan)
    blob = None if data is None else data.to_blob()
    pid = store.add_pass(rec, [tuple(map(float, r)) for r in zip(chainage, k, sd, quality, strict=True)], blob,
                         0 if data is None else data.samples)
    if pid is not None and refresh:
        refresh_alerts(store, track_id, spacing)
    return pid, al


def solution_profile(store: MapStore, sol: dict) -> fusion.Fused:
    """A joint solution as the map's profile (every sleeper told by all its passes at once)."""
    rows = store.solution_rows(int(sol["id"]))
    return fusion.Fused(rows[:, 0], rows[:, 1], rows[:, 2], np.full(rows.shape[0], int(sol["passes"])))


def latest_solution(store: MapStore, track_id: str, until: str | None = None) -> dict | None:
    sols = [s for s in store.solutions(track_id) if until is None or s["last_pass_utc"] <= until]
    return sols[-1] if sols else None


def _solution_alerts(store: MapStore, track_id: str, sols: list[dict]) -> list[dict]:
    """The latest solution against the latest one whose passes all came before its first: a loss
    or gain where both solutions say so significantly; soft spots of the latest."""
    after_sol = sols[-1]
    after = solution_profile(store, after_sol)
    alerts: list[dict] = []
    summary = json.loads(after_sol["summary"])
    earlier = [s for s in sols[:-1] if s["last_pass_utc"] < after_sol["first_pass_utc"]]
    if summary.get("update"):
        # the belief updated: each new pass's innovation against it (trackmap/belief.py), over the
        # updates of the last WINDOW_DAYS; a change stays an alert after the pass that found it,
        # seen last by the latest pass over it (the next passes agree with the belief that took it in)
        last = dt.datetime.fromisoformat(after_sol["last_pass_utc"])
        cut = (last - dt.timedelta(days=WINDOW_DAYS)).isoformat(timespec="seconds")
        keys = ("chainage_m", "start_m", "end_m", "kind", "change_fraction", "z", "first_seen_utc", "last_seen_utc")
        for sol in sols:
            sm = json.loads(sol["summary"])
            if not sm.get("update") or sol["last_pass_utc"] < cut:
                continue
            for a in sm.get("innovation", []):
                a = {k: a[k] for k in keys}
                a["last_seen_utc"] = after_sol["last_pass_utc"]
                alerts.append(a)
    elif earlier:
        b = solution_profile(store, earlier[-1])
        # each window's frame is its own passes' mean odometry: the earlier solution is put onto the
        # latest's (unaligned, a hanging sleeper one sleeper off read as a loss and a gain)
        spacing = float(np.median(np.diff(after.chainage))) if after.chainage.size > 1 else 0.545
        al = fusion.align(b.chainage, b.stiffness, after.chainage, after.stiffness, spacing)
        if al.ok:
            b = fusion.Fused(al.scale * b.chainage + al.shift_m, b.stiffness, b.stddev, b.passes)
        inside = (after.chainage >= b.chainage[0] - 1e-6) & (after.chainage <= b.chainage[-1] + 1e-6)
        before = fusion.Fused(after.chainage, np.where(inside, np.interp(after.chainage, b.chainage, b.stiffness),
                                                       np.nan),
                              np.where(inside, np.interp(after.chainage, b.chainage, b.stddev), np.nan), after.passes)
        alerts += fusion.change_alerts(before, after, after_sol["first_pass_utc"], after_sol["last_pass_utc"])
    alerts += fusion.soft_spot_alerts(after, SOFT_SPOT_FRACTION, after_sol["first_pass_utc"],
                                      after_sol["last_pass_utc"])
    return alerts


def refresh_alerts(store: MapStore, track_id: str, spacing: float, window_days: float = WINDOW_DAYS) -> list[dict]:
    """Changes of the latest window against the passes before it, and soft spots of the whole map.
    Where the track has joint solutions (`tsma map solve`), from them: the latest solution against
    the one before its window."""
    sols = store.solutions(track_id)
    if sols:
        alerts = _solution_alerts(store, track_id, sols)
        store.replace_alerts(track_id, alerts)
        return alerts
    passes = [p for p in store.passes(track_id) if p.fused]
    alerts: list[dict] = []
    if passes:
        last = dt.datetime.fromisoformat(passes[-1].start_utc)
        cut = (last - dt.timedelta(days=window_days)).isoformat(timespec="seconds")
        first_seen, last_seen = passes[0].start_utc, passes[-1].start_utc
        recent = [p for p in passes if p.start_utc > cut]
        earlier = [p for p in passes if p.start_utc <= cut]
        if recent and earlier:
            before = fused(store, track_id, spacing, until=cut)
            after = fused(store, track_id, spacing, since=cut)
            first_seen = recent[0].start_utc
            alerts += fusion.change_alerts(before, after, first_seen, last_seen)
        alerts += fusion.soft_spot_alerts(fused(store, track_id, spacing), SOFT_SPOT_FRACTION, passes[0].start_utc,
                                          last_seen)
    store.replace_alerts(track_id, alerts)
    return alerts


def write_csv(path: str | Path, columns: list[str], rows: list[list]) -> None:
    import csv

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        w.writerows(rows)


class LiveIngest:
    """The node's pass into the track map, phase by phase as each ends.

    The pass's row is written with its first phase; every inferred phase appends its sleepers (one
    transaction each). The first pass of a track defines its frame at once; a later pass is aligned
    to the map when it has ``align_after`` sleepers (alignment needs 40 overlapping ones), and
    re-aligned every ``align_after`` more until it aligns. A store that cannot be opened or written
    is reported in ``error`` (the node's ERROR on /diagnostics) and the phases it could not take
    wait in ``pending`` to be written at the next phase: nothing inferred is lost to a store that
    comes back, and the node keeps inferring and keeps its files either way.
    """

    def __init__(self, path: str | Path, track_id: str, vehicle_id: str, solver: str, cfg: Config,
                 align_after: int = 60) -> None:
        import threading

        self.path, self.track_id, self.vehicle_id, self.solver, self.cfg = Path(path), track_id, vehicle_id, solver, cfg
        self.align_after = align_after
        self.store: MapStore | None = None
        self.pass_id: int | None = None
        self.fused = False
        self.written = 0  # sleepers in the store
        self._next_align = 0
        self.pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.error = ""
        self.reason = ""
        self._speeds: list[float] = []
        self._start_ns: int | None = None  # the first phase's first stamp: the pass's start
        self._lock = threading.Lock()

    def add(self, chainage: np.ndarray, k: np.ndarray, sd: np.ndarray, start_ns: int, speed: float) -> None:
        with self._lock:
            self.pending.append((np.asarray(chainage, float), np.asarray(k, float), np.asarray(sd, float)))
            self._speeds.append(float(speed))
            if self._start_ns is None:
                self._start_ns = int(start_ns)
            self._flush()

    def _flush(self) -> None:
        import sqlite3

        from .store import StoreError

        try:
            if self.store is None:
                self.store = MapStore(self.path, any_thread=True)
            if self.pass_id is None:
                self.pass_id = self.store.open_pass(_pass_record(
                    self.track_id, f"live:{self.vehicle_id}:{self._start_ns}", "tsma_node", self.vehicle_id,
                    self._start_ns, float(np.mean(self._speeds)), self.solver, self.cfg, None, None, False,
                    "live: not aligned yet"))
                self._next_align = 0
            while self.pending:
                c, k, sd = self.pending[0]
                self.store.append(self.pass_id, [(float(a), float(b), float(e), None) for a, b, e in zip(c, k, sd,
                                                                                                        strict=True)])
                self.pending.pop(0)
                self.written += c.size
            if not self.fused and self.written >= self._next_align:
                self._align()
            self.error = ""
        except (sqlite3.Error, StoreError, OSError) as exc:
            self.error = f"track map '{self.path}' cannot be written: {str(exc).splitlines()[0]}"

    def _align(self) -> None:
        spacing = self.cfg.track.sleeper_spacing
        others = [p for p in self.store.passes(self.track_id) if p.fused and p.id != self.pass_id]
        rows = np.array(self.store.estimates(self.pass_id), dtype=float).reshape(-1, 4)
        if not others:
            al = fusion.Alignment(0.0, 1.0, 1.0, int(rows.shape[0]), True, "defines the track's frame")
        else:
            if rows.shape[0] < self.align_after:
                self._next_align = self.align_after
                return
            m = fused(self.store, self.track_id, spacing, last=REFERENCE_PASSES)
            ok = np.isfinite(m.stiffness)
            al = fusion.align(rows[:, 0], rows[:, 1], m.chainage[ok], m.stiffness[ok], spacing)
        q = al.correlation if np.isfinite(al.correlation) else None
        if al.ok:
            self.store.set_alignment(self.pass_id, al.shift_m, al.scale, True, al.reason or "", q)
            self.fused = True
        else:
            self.store.set_alignment(self.pass_id, None, None, False, f"live: not aligned yet ({al.reason})")
            self._next_align = self.written + self.align_after
        self.reason = al.reason

    def close(self) -> None:
        """Write what is pending, refresh the track's alerts, close the store."""
        with self._lock:
            if self.store is None and not self.pending:
                return
            if self.pending:
                self._flush()
            if self.store is not None:
                try:
                    if self.fused:
                        refresh_alerts(self.store, self.track_id, self.cfg.track.sleeper_spacing)
                    self.store.close()
                except Exception as exc:  # the files hold everything; a map that cannot refresh is reported
                    self.error = f"track map '{self.path}': alerts not refreshed: {str(exc).splitlines()[0]}"
                self.store = None
