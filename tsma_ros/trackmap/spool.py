"""`tsma map ingest`: the node's spooled passes (io/spool.py) into the track map, as `tsma batch` would.

A pass's segments are put together by global grid index into one run of measurements on the model
grid (a missing segment splits it into runs, and is said), its published sleepers into its profile
(a sleeper published twice keeps its last value, as profile.csv does), its loaded level into its
geometry; then the same ``passdata.from_measurements`` and ``service.ingest`` calls as a batch's.
Idempotent: a pass is known by the hash of its segments' bytes, and one already in the track is
not added again. A pass whose segments cannot be read is reported and the others go on.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import make_config
from ..io.measurements import Measurements
from ..io.outputs import ProfileStore
from ..io.spool import read_segment
from . import passdata, service
from .batch import BatchResult
from .store import MapStore


def segments_in(paths: list[str]) -> list[Path]:
    """Segment files named, or in the folders named (FileNotFoundError if a path does not exist)."""
    out: list[Path] = []
    for name in paths:
        p = Path(name)
        if p.is_file():
            out.append(p)
        elif p.is_dir():
            out += sorted(q for q in p.glob("*.npz") if not q.name.startswith("."))
        else:
            raise FileNotFoundError(f"no spool at '{p}'")
    return out


@dataclass
class SpooledPass:
    name: str
    head: dict
    measurements: list[Measurements]
    chainage: np.ndarray
    k: np.ndarray
    sd: np.ndarray
    geometry: np.ndarray
    digest: str
    notes: list[str]
    load: tuple[float, float] | None = None  # the measured load (passdata.load), from its last segment

    @property
    def mean_speed(self) -> float:
        v = np.concatenate([m.speed for m in self.measurements])
        return float(np.mean(v)) if v.size else float("nan")


def assemble(name: str, files: list[Path], skipped: list[tuple[str, str]] | None = None) -> SpooledPass:
    """One pass's segments as the arrays a replay has. A segment that cannot be read, a second copy
    of one, or one written under another vehicle or config than the pass's first is left out, with
    its reason in ``skipped`` (file, reason), and the pass is split where it was."""
    skipped = [] if skipped is None else skipped
    read = []
    for f in files:
        try:
            read.append(read_segment(f) + (f,))
        except ValueError as exc:
            skipped.append((str(f), str(exc)))
    if not read:
        raise ValueError(f"pass {name}: none of its segments can be read")
    read.sort(key=lambda s: (s[0]["segment"], s[2].name))
    first = read[0][0]
    segs, seen = [], {}
    for head, arrays, f in read:
        same = {k: head.get(k) for k in ("vehicle_id", "config", "dt", "t0_ns")}
        if same != {k: first.get(k) for k in same}:
            which = [k for k in same if head.get(k) != first.get(k)]
            skipped.append((str(f), f"written under another {' and '.join(which)} than pass {name}'s first segment"))
            continue
        digest = hashlib.sha256(f.read_bytes()).hexdigest()
        if head["segment"] in seen:
            why = "a copy of" if seen[head["segment"]] == digest else "a second, different"
            skipped.append((str(f), f"{why} segment {head['segment']} of pass {name}"))
            continue
        seen[head["segment"]] = digest
        segs.append((head, arrays, f))
    files = [s[2] for s in segs]
    head = segs[0][0]
    notes = []
    seqs = [s[0]["segment"] for s in segs]
    missing = sorted(set(range(max(seqs) + 1)) - set(seqs))
    if missing:
        notes.append(f"pass {name}: segment(s) {', '.join(map(str, missing))} missing: its samples are split there")
    if not segs[-1][0].get("final"):
        notes.append(f"pass {name}: no final segment (the node stopped without ending the pass); ingested as far as "
                     f"it was written")
    cat = {k: np.concatenate([s[1][k] for s in segs]) for k in ("j", "acc", "valid", "chainage", "speed")}
    order = np.argsort(cat["j"], kind="stable")
    cat = {k: v[order] for k, v in cat.items()}
    j = cat["j"].astype(np.int64)
    breaks = np.flatnonzero(np.diff(j) != 1) + 1
    dt, t0 = float(head["dt"]), int(head["t0_ns"])
    runs = []
    for a, b in zip(np.r_[0, breaks], np.r_[breaks, j.size], strict=True):
        if b - a < 2:
            continue
        runs.append(Measurements(t0 + int(round(int(j[a]) * dt * 1e9)), dt, cat["acc"][a:b].astype(float),
                                 cat["valid"][a:b].astype(bool), cat["chainage"][a:b].astype(float),
                                 cat["speed"][a:b].astype(float), {}))
    if not runs:
        raise ValueError(f"pass {name}: no samples in its segments")
    prof = ProfileStore()
    for s in segs:
        for c, k, sd in s[1]["sleepers"].reshape(-1, 3):
            prof.add_row(c, k, sd)
    c, k, sd = prof.arrays()
    if c.size == 0:
        raise ValueError(f"pass {name}: no sleepers were published in the segments written: nothing aligns it")
    geo = np.concatenate([s[1]["geometry"].reshape(-1, 3) for s in segs])
    if geo.size:  # as geometry.csv: by chainage, the last phase's value where two gave one
        keep: dict[float, np.ndarray] = {round(float(r[0]), 6): r for r in geo}
        geo = np.array([keep[x] for x in sorted(keep)])
    digest = hashlib.sha256()
    for f in sorted(files, key=lambda p: p.name):
        digest.update(f.read_bytes())
    load = segs[-1][0].get("load")
    return SpooledPass(name, head, runs, c, k, sd, geo, "spool:" + digest.hexdigest(), notes,
                       tuple(load) if load else None)


def ingest(paths: list[str], map_db: str, track_id: str, vehicle_id: str | None = None) -> tuple[BatchResult, int]:
    """Every spooled pass in ``paths`` into track ``track_id`` of ``map_db``."""
    by_pass: dict[str, list[Path]] = defaultdict(list)
    res = BatchResult()
    for f in segments_in(paths):
        name = f.name.rsplit(".", 2)[0] if f.name.count(".") >= 2 else f.stem
        by_pass[name].append(f)
    store = MapStore(map_db)
    try:
        for name, files in sorted(by_pass.items()):
            try:
                p = assemble(name, files, res.skipped)
            except ValueError as exc:
                res.failed.append((name, str(exc)))
                continue
            res.notes += p.notes
            cfg = make_config(dict(p.head["config"]))
            geometry = p.geometry if p.geometry.size else None
            data = passdata.from_measurements(p.measurements, cfg, geometry, p.load)
            pid, al = service.ingest(store, track_id, p.digest, f"spool:{name}", vehicle_id or p.head["vehicle_id"],
                                     p.measurements[0].t0_ns, p.mean_speed, p.head["solver"], cfg, p.chainage, p.k,
                                     p.sd, refresh=False, data=data)
            if pid is None:
                res.already += 1
            else:
                res.ingested += 1
                res.not_fused += 0 if al.ok else 1
        if res.ingested:
            service.refresh_alerts(store, track_id, make_config().track.sleeper_spacing)
    finally:
        store.close()
    return res, len(by_pass)
