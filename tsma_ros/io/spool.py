"""The node's passes recorded for the track map (the ``pass_spool`` parameter), segment by segment.

A joint solve needs a pass's measurements, not only its profile (trackmap/passdata.py). The node
keeps only the last phases in memory, so it writes what the map needs as it goes: the samples on
the model grid (acceleration, which samples are real, chainage, odometry speed) by global grid
index, the sleepers it published, its loaded level, and its config. One file per segment of
``segment_phases`` phases, named ``<pass>.<segment>.npz``, written atomically (a temporary file,
fsync, rename, fsync of the folder): a SIGKILL loses at most the segment being written. One pass
is one run of the node's input (stamps that jump back start another).

`tsma map ingest` (trackmap/spool.py) puts a pass's segments together into the arrays `tsma batch`
takes from a replay, and ingests them by the same call: the ingest path is the batch path.
"""

from __future__ import annotations

import io
import json
import os
import threading
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..config import Config
from .measurements import Measurements, relative_load

FORMAT = 1
SEGMENT_PHASES = 10  # 82 m at 0.545 m sleepers: what a SIGKILL can cost


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` at ``path`` whole or not at all: a temporary file beside it, fsynced, renamed."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Pass:
    """One run's pass as it is being written."""

    def __init__(self, name: str, t0_ns: int, dt: float, j0: int) -> None:
        self.name, self.t0_ns, self.dt = name, t0_ns, dt
        self.seq = 0
        self.next_j = j0  # the next global grid index to record
        self.phases = 0  # phases whose samples are in the open segment
        self.open: dict[str, list] = _empty()
        self.loads: list[tuple[float, float]] = []  # the carriage's measured load while it ran: (kg, sd kg)


def _empty() -> dict[str, list]:
    return {"j": [], "acc": [], "valid": [], "chainage": [], "speed": [], "sleepers": [], "geometry": []}


class SpoolWriter:
    """The node's passes, written to ``directory`` a segment at a time. ``samples`` is fed from the
    input side (each phase as it is queued: so a phase the worker drops loses no samples), ``result``
    and ``end_pass`` from the worker (what it published, in order); each call names its input run,
    so a pass's last results still reach it after the next run has started."""

    def __init__(self, directory: str | Path, cfg: Config, vehicle_id: str = "", solver: str = "",
                 segment_phases: int = SEGMENT_PHASES) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cfg_dict = asdict(cfg)
        self.vehicle_id, self.solver, self.segment_phases = vehicle_id, solver, max(int(segment_phases), 1)
        self.error = ""  # the last write's failure (the node's /diagnostics); the segment is kept to retry
        self.segments = 0  # written by this writer
        self._lock = threading.Lock()
        self._runs: dict[int, _Pass] = {}
        self._load: tuple[float, float] | None = None  # the latest measured load, for a pass not yet begun

    def measured_load(self, mass_kg: float, sd_kg: float) -> None:
        """The carriage's load as the train measured it (/vehicle/load): every open pass's, and the
        next one's until another comes. The map's solve takes it as that pass's load prior."""
        with self._lock:
            self._load = (float(mass_kg), float(sd_kg))
            for p in self._runs.values():
                p.loads.append(self._load)

    def samples(self, run: int, meas: Measurements, upto_j: int) -> None:
        """The grid samples of input run ``run`` up to global index ``upto_j`` (exclusive) not yet
        recorded: those a queued phase was given (the node's buffer is trimmed behind it)."""
        with self._lock:
            p = self._runs.get(run)
            if p is None:
                name = f"{self.vehicle_id or 'tsma_node'}-{int(meas.t0_ns)}"
                p = self._runs[run] = _Pass(name, int(meas.t0_ns), float(meas.dt), meas.j_base)
                if self._load is not None:
                    p.loads.append(self._load)
            lo, hi = max(p.next_j, meas.j_base) - meas.j_base, min(upto_j, meas.j_base + meas.n) - meas.j_base
            if hi > lo:
                o = p.open
                o["j"].append(np.arange(lo, hi) + meas.j_base)
                o["acc"].append(meas.acc[lo:hi])
                o["valid"].append(meas.valid[lo:hi])
                o["chainage"].append(meas.chainage[lo:hi])
                o["speed"].append(meas.speed[lo:hi])
                p.next_j = hi + meas.j_base
            p.phases += 1
            if p.phases >= self.segment_phases:
                self._write(p)

    def result(self, run: int, chainage: np.ndarray, stiffness: np.ndarray, stddev: np.ndarray,
               geometry: np.ndarray | None) -> None:
        """Sleepers the node published for run ``run`` (and the loaded level of their phase)."""
        with self._lock:
            p = self._runs.get(run)
            if p is None:
                return
            if np.size(chainage):
                p.open["sleepers"].append(np.column_stack([chainage, stiffness, stddev]))
            if geometry is not None and len(geometry):
                p.open["geometry"].append(np.asarray(geometry, float).reshape(-1, 3))

    def end_pass(self, run: int) -> None:
        """Run ``run`` has ended and its last results are in: its final segment is written."""
        with self._lock:
            p = self._runs.get(run)
            if p is None:
                return
            self._write(p, final=True)
            if not self.error:
                del self._runs[run]

    def _relative_load(self, p: _Pass) -> list[float] | None:
        """The pass's measured load as the map keeps it (passdata.load), as a bag's gives it."""
        return list(relative_load(p.loads, self.cfg_dict["vehicle"]["mc"])) if p.loads else None

    def _write(self, p: _Pass, final: bool = False) -> None:
        arrays = {name: (np.concatenate(v) if v else np.zeros((0, 3) if name in ("sleepers", "geometry") else 0))
                  for name, v in p.open.items()}
        head = {"format": FORMAT, "pass": p.name, "segment": p.seq, "final": final, "t0_ns": p.t0_ns, "dt": p.dt,
                "vehicle_id": self.vehicle_id, "solver": self.solver, "config": self.cfg_dict,
                "load": self._relative_load(p)}
        arrays["head"] = np.frombuffer(json.dumps(head, default=str).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        try:
            write_atomic(self.dir / f"{p.name}.{p.seq:05d}.npz", buf.getvalue())
        except OSError as exc:  # the disk: kept in memory and tried again with the next segment
            self.error = f"pass spool {self.dir}: cannot write: {exc.strerror or exc}"
            return
        self.error = ""
        self.segments += 1
        p.seq += 1
        p.phases = 0
        p.open = _empty()


def read_segment(path: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(head, arrays) of one segment file; ValueError if it is not one this version reads."""
    try:
        with np.load(path) as z:
            head = json.loads(bytes(z["head"]).decode())
            arrays = {k: z[k] for k in z.files if k != "head"}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a pass spool segment ({exc.__class__.__name__}: {exc})") from exc
    if head.get("format") != FORMAT:
        raise ValueError(f"{path}: spool segment of format {head.get('format')}, this tsma_ros reads {FORMAT}")
    return head, arrays
