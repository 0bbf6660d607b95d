"""What the track map keeps of a pass for a joint solve: its measurements on the model grid.

A joint solve (trackmap/joint.py) fits every pass's bogie acceleration again, so it needs the
pass's samples, not only its per-pass profile: each run's acceleration, which samples are real
(``valid``), the measuring wheelset's chainage per sample (the odometry: its speed is its slope),
the sample period and first stamp; the accelerometer's noise floor read from the data; the config
the pass was inferred with (its vehicle, its calibration, its track); and the pass's own loaded
level (geometry.csv), which aligns the passes before the solve. Stored compressed (the
acceleration as float32, far below the sensor's noise; the chainage as its steps about their mean in
float32, nanometres off when summed back): about 5 bytes a sample (noise does not compress), 0.3 MB for
2 km at 120 km/h.

An optional carriage load measured by the train (the air-spring pressure's load weighing) comes
with the pass as ``load``: (relative load, its standard deviation), relative to the vehicle's
``mc``; the solve then uses it as the load's prior (CONVENTIONS.md).
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

FORMAT = 1


@dataclass
class Run:
    t0_ns: int
    dt: float
    chainage: np.ndarray  # (T,) m, odometry, of the measuring wheelset
    acc: np.ndarray  # (T,) downward dynamic bogie acceleration, m/s^2
    valid: np.ndarray  # (T,) bool


@dataclass
class PassData:
    config: dict  # the pass's Config as a dict (dataclasses.asdict)
    noise_sd: float  # the accelerometer's noise floor read from the data, m/s^2 RMS
    runs: list[Run]
    geometry: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # chainage, level, sd
    load: tuple[float, float] | None = None  # measured relative carriage load and its sd
    quality: list[dict] = field(default_factory=list)  # its level graded (quality.csv's rows: replay)

    @property
    def samples(self) -> int:
        return int(sum(r.acc.size for r in self.runs))

    def to_blob(self) -> bytes:
        arrays = {"geometry": np.asarray(self.geometry, float)}
        for i, r in enumerate(self.runs):
            # the chainage as its first value and float32 steps (nearly constant: they compress;
            # summed back their error is nanometres over a pass)
            c = np.asarray(r.chainage, np.float64)
            d = np.diff(c)
            mean = float(d.mean()) if d.size else 0.0
            arrays[f"c{i}"] = np.array([c[0], mean]) if c.size else np.zeros(2)
            arrays[f"d{i}"] = (d - mean).astype(np.float32)  # about the mean step: float32 keeps them exact
            arrays[f"a{i}"] = np.asarray(r.acc, np.float32)
            arrays[f"v{i}"] = np.packbits(np.asarray(r.valid, bool))
        head = {"format": FORMAT, "noise_sd": self.noise_sd, "config": self.config, "load": self.load,
                "quality": self.quality,
                "runs": [{"t0_ns": int(r.t0_ns), "dt": float(r.dt), "n": int(r.acc.size)} for r in self.runs]}
        arrays["head"] = np.frombuffer(json.dumps(head, default=str).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_blob(cls, blob: bytes) -> PassData:
        with np.load(io.BytesIO(blob)) as z:
            head = json.loads(bytes(z["head"]).decode())
            if head.get("format") != FORMAT:
                raise ValueError(f"pass data of format {head.get('format')}, this tsma_ros reads {FORMAT}")
            runs = []
            for i, r in enumerate(head["runs"]):
                valid = np.unpackbits(z[f"v{i}"])[: r["n"]].astype(bool)
                c0, mean = z[f"c{i}"]
                c = c0 + np.concatenate([[0.0], np.cumsum(z[f"d{i}"].astype(np.float64) + mean)])[: r["n"]]
                runs.append(Run(int(r["t0_ns"]), float(r["dt"]), c, z[f"a{i}"].astype(float), valid))
            load = tuple(head["load"]) if head.get("load") else None
            return cls(head["config"], float(head["noise_sd"]), runs, z["geometry"].astype(float), load,
                       list(head.get("quality") or []))


def from_measurements(grids: list, cfg, geometry: np.ndarray | None = None,
                      load: tuple[float, float] | None = None) -> PassData:
    """The pass data of a replay: its runs on the model grid (io/measurements.Measurements)."""
    from ..inference import metrics

    runs = [Run(int(g.t0_ns), float(g.dt), np.asarray(g.chainage, float), np.asarray(g.acc, float),
                np.asarray(g.valid, bool)) for g in grids]
    acc = np.concatenate([r.acc[r.valid] for r in runs]) if runs else np.zeros(0)
    noise = math.sqrt(metrics.noise_variance(acc, runs[0].dt)) if acc.size >= 16 else float("nan")
    return PassData(asdict(cfg), noise, runs, np.zeros((0, 3)) if geometry is None else np.asarray(geometry, float),
                    load)
