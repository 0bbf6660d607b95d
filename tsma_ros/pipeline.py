"""The one pipeline that both the ROS node and `tsma replay` run: measurements in, phases out.

It owns the phase stepper and the output folder. Whoever feeds it (a bag read whole, or a node
buffering live messages) calls ``ready`` for the next phase whose data are complete and ``run``
for it, so the same data give the same phases, seeds and profile either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .inference import metrics
from .inference.phases import SOLVERS, PhaseResult, PhaseSpec, PhaseStepper, first_sleeper, spec
from .io.measurements import Measurements
from .io.outputs import OutputDir


@dataclass
class Summary:
    sleepers: int = 0
    phases: int = 0
    inferred: int = 0
    skipped: int = 0
    failed: int = 0
    wall_s: float = 0.0
    track_m: float = 0.0
    train_time_s: float = 0.0
    e_rss: float | None = None
    rel_rms: float | None = None
    rejected: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def rtf(self) -> float:
        """Real-time factor: time the train took over the inferred track / time spent inferring."""
        return self.train_time_s / self.wall_s if self.wall_s > 0 else float("nan")

    def line(self) -> str:
        parts = [f"inferred {self.sleepers} sleepers in {self.inferred}/{self.phases} phases"
                 f" ({self.skipped} skipped, {self.failed} failed)"]
        if self.e_rss is not None:
            parts.append(f"E_RSS {self.e_rss:,.0f} N/m/m, relative RMS {100 * self.rel_rms:.2f}%")
        parts.append(f"wall {self.wall_s:.1f} s")
        parts.append(f"real-time factor {self.rtf:.2f}")
        rej = sum(self.rejected.values())
        if rej:
            parts.append("rejected samples " + ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v))
        return "; ".join(parts)


class Pipeline:
    def __init__(self, cfg: Config, out: OutputDir | None, seed: int = 0, solver: str = "ce") -> None:
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver '{solver}' (known: {', '.join(SOLVERS)})")
        self.cfg = cfg
        self.out = out
        self.stepper = PhaseStepper(cfg, seed, solver)
        self.results: list[PhaseResult] = []
        self.s_first: int | None = None
        self.next_index = 0
        self.summary = Summary()

    def ready(self, meas: Measurements) -> PhaseSpec | None:
        """The next phase if the measurements reach the end of its window, else None."""
        if meas.n == 0:
            return None
        if self.s_first is None:
            self.s_first = first_sleeper(float(meas.chainage[0]), self.cfg)
        return spec(self.next_index, self.s_first, meas.chainage, self.cfg, meas.j_base)

    def run(self, sp: PhaseSpec, meas: Measurements) -> PhaseResult:
        r = self.stepper.run(sp, meas)
        self.next_index = max(self.next_index, sp.index + 1)
        self.record(r, meas.time_ns(sp.j_obj1 - 1))
        return r

    def record(self, r: PhaseResult, time_ns: int) -> tuple[dict, dict] | None:
        self.results.append(r)
        s = self.summary
        s.phases += 1
        s.wall_s += r.wall_s
        if r.status == "inferred":
            s.inferred += 1
            s.sleepers += int(r.stiffness.size)
            s.track_m += r.length_m
            s.train_time_s += r.length_m / r.speed
        elif r.status == "skipped":
            s.skipped += 1
        else:
            s.failed += 1
        return self.out.phase_done(r, time_ns) if self.out is not None else None

    def score(self, truth: np.ndarray | None) -> None:
        """E_RSS and relative RMS over the inferred sleepers, when the truth is known."""
        if truth is None or self.out is None or len(self.out.profile) == 0:
            return
        c, k, _ = self.out.profile.arrays()
        kt = np.interp(c, truth[:, 0], truth[:, 1])
        self.summary.e_rss = metrics.e_rss(kt, k, self.cfg.track.sleeper_spacing)
        self.summary.rel_rms = metrics.relative_rms(kt, k)
