"""The one pipeline that both the ROS node and `tsma replay` run: measurements in, phases out.

It owns the phase stepper and the output folder. Whoever feeds it (a bag read whole, or a node
buffering live messages) calls ``ready`` for the next phase whose data are complete and ``run``
for it, so the same data give the same phases, seeds and profile either way.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .inference import calibration, metrics
from .inference.map_prior import RunPrior
from .inference.phases import SOLVERS, PhaseResult, PhaseSpec, PhaseStepper, first_sleeper, spec
from .io.measurements import Measurements
from .io.outputs import OutputDir
from .model import simulation
from .trackmap.prior import MapPrior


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
    runs: int = 1
    already_done: int = 0  # phases an earlier process had recorded in the same output folder
    start_ns: int | None = None  # the recording's first stamp
    mean_speed: float | None = None  # m/s over the recording
    vehicle: str = ""  # the drift monitor's word when the vehicle no longer matches its parameters
    pass_data: object | None = None  # the replay's measurements for the track map (trackmap/passdata.py)
    alerts: int | None = None  # with a track map's prior: the zones found changed against it
    geometry_notes: list[str] = field(default_factory=list)  # the run's level solved along the run (replay)
    profile_notes: list[str] = field(default_factory=list)  # the run's support solved along the run (replay)
    run_solve_s: float = 0.0  # s spent on it, offline: not in wall_s, the train's path
    level_q: float = 0.0  # the rail level's amplitude^2 the phases read last (relative to the spectrum's)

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
        if self.alerts is not None:
            parts.append(f"{self.alerts} change alert{'s' if self.alerts != 1 else ''} against the map")
        if self.runs > 1:
            parts.append(f"{self.runs} runs (stamps jumped back)")
        if self.already_done:
            parts.append(f"resumed: {self.already_done} phases were already recorded")
        if self.vehicle:
            parts.append(self.vehicle)
        if self.profile_notes:
            parts.append("profile: " + "; ".join(self.profile_notes))
        if self.geometry_notes:
            parts.append("geometry: " + "; ".join(self.geometry_notes))
        rej = sum(self.rejected.values())
        if rej:
            parts.append("rejected samples " + ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v))
        return "; ".join(parts)


class Pipeline:
    """Phases are numbered on from what the output folder already holds, across runs.

    A run is one stretch of data with increasing stamps; a recording that restarts (a looped bag)
    or a restarted clock begins a new run, which starts afresh (new geometry, static start) and
    keeps every result of the runs before. When the output folder holds the results of an earlier
    process, phases whose data it already covers are passed over, so nothing is recorded twice,
    and the sleepers it inferred are the known sleepers of the first new phase.
    """

    def __init__(self, cfg: Config, out: OutputDir | None, seed: int = 0, solver: str = "ce",
                 keep_results: bool = True, collect_vehicle: bool = False, map_prior: MapPrior | None = None,
                 map_inflation: float = 1.0) -> None:
        """``keep_results`` keeps every PhaseResult (with its fitted acceleration) in ``results``,
        for replay's plot; the node, which runs all day, keeps only the summary. ``collect_vehicle``
        has every sleepers phase give its vehicle evidence (calibration) even when the vehicle's
        uncertainty terms are off. ``map_prior`` (trackmap/prior.py, the sleepers solver) is the
        track map's: each phase is checked against it (inference/map_prior.py), its sigma taken
        ``map_inflation`` times wider."""
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver '{solver}' (known: {', '.join(SOLVERS)})")
        self.cfg = cfg
        self.out = out
        self.seed = seed
        self.solver = solver
        self.results: list[PhaseResult] = []
        self.keep_results = keep_results
        self.summary = Summary()
        rec = out.recovered if out is not None else None
        self.number = rec.last_phase + 1 if rec is not None else 0  # the next phase's number
        self._done_until_ns = rec.last_time_ns if rec is not None else None
        self._done_spans = list(rec.spans) if rec is not None else []
        self.collect_vehicle = collect_vehicle
        if map_prior is not None and solver != "sleepers":
            raise ValueError("a track map's prior is the sleepers solver's (its unknowns are the map's sleepers)")
        self.map_prior, self.map_inflation = map_prior, map_inflation
        if map_prior is not None:
            self.summary.alerts = 0
        # does the vehicle still match its parameters (the node's /diagnostics, replay's summary)
        self.drift = calibration.DriftMonitor()
        self._measured_load: tuple[float, float] | None = None  # /vehicle/load: measured_load()
        self.reset_stepper()
        # before any data: the first phase must not pay for loading the compiled kernel
        simulation.warm_up(cfg)
        if out is not None and len(out.profile):
            c, k, _ = out.profile.arrays()
            sleeper = np.rint((c - cfg.track.sleeper_offset) / cfg.track.sleeper_spacing).astype(int)
            self.stepper.known.update({int(i): float(v) for i, v in zip(sleeper, k, strict=True)})
        self.s_first: int | None = None
        self._run_next = 0  # the next phase of this run, counted from the run's first
        self._run_note = ""

    def new_run(self, note: str, reset_stepper: bool = True) -> None:
        """Start a new run: fresh geometry and phase state; the results so far stay.

        The node resets the stepper itself (``reset_stepper=False``), in its worker, when the
        worker reaches the new run's first phase; phases of the old run may still be queued."""
        if reset_stepper:
            self.reset_stepper()
            self._run_note = note
        self.s_first = None
        self._run_next = 0
        self.summary.runs += 1

    def measured_load(self, load: tuple[float, float] | None) -> None:
        """The carriage's load the train measured (`/vehicle/load`, as
        io.measurements.relative_load gives it), for every level run begun from now on: this
        stepper's and those after a reset."""
        self._measured_load = load
        self.stepper.measured_load = load

    def reset_stepper(self) -> None:
        self.stepper = PhaseStepper(self.cfg, self.seed, self.solver)
        self.stepper.collect_vehicle = self.collect_vehicle
        self.stepper.measured_load = self._measured_load
        if self.map_prior is not None:  # a new run finds its frame in the map again
            self.stepper.map = RunPrior(self.map_prior, self.cfg, self.map_inflation)

    def ready(self, meas: Measurements) -> PhaseSpec | None:
        """The next phase if the measurements reach the end of its window, else None."""
        if meas.n == 0:
            return None
        if self.s_first is None:
            self.s_first = first_sleeper(float(meas.chainage[0]), self.cfg)
        ph, tr = self.cfg.phases, self.cfg.track
        while (sp := spec(self._run_next, self.s_first, meas.chainage, self.cfg, meas.j_base)) is not None:
            span = (round(float(tr.chainage(sp.s0 + ph.known)), 6), round(float(tr.chainage(sp.s0 + ph.known
                                                                                             + ph.kept)), 6))
            done = self._done_until_ns is not None and meas.time_ns(sp.j_obj1 - 1) <= self._done_until_ns
            if span in self._done_spans:  # recorded already; the spans before it are behind us too
                del self._done_spans[: self._done_spans.index(span) + 1]
                done = True
            if not done:  # the first phase not recorded: from here on everything is new
                self._done_until_ns = None
                self._done_spans = []
                return dataclasses.replace(sp, index=self.number)
            self._run_next += 1
            self.summary.already_done += 1
        return None

    def take(self, sp: PhaseSpec) -> None:
        """The phase from ``ready`` is handed on (run now, or queued by the node)."""
        self._run_next += 1
        self.number = sp.index + 1

    def run(self, sp: PhaseSpec, meas: Measurements) -> PhaseResult:
        self.take(sp)
        r = self.stepper.run(sp, meas)
        self.record(r, meas.time_ns(sp.j_obj1 - 1))
        return r

    def record(self, r: PhaseResult, time_ns: int) -> tuple[dict, dict] | None:
        if self._run_note:
            r.reason = "; ".join(x for x in (self._run_note, r.reason) if x)
            self._run_note = ""
        if self.keep_results:
            self.results.append(r)
        if r.status == "inferred":
            self.drift.add(r.objective, r.noise_floor, r.vehicle_evidence)
        s = self.summary
        if s.alerts is not None:
            s.alerts += len(r.alerts)
        s.phases += 1
        s.wall_s += r.wall_s
        s.sleepers += int(r.stiffness.size)
        if r.status == "inferred":
            s.inferred += 1
            s.track_m += r.length_m
            s.train_time_s += r.length_m / r.speed
        elif r.status == "skipped":
            s.skipped += 1
        else:
            s.failed += 1
        return self.out.phase_done(r, time_ns) if self.out is not None else None

    def finish(self, time_ns: int) -> tuple[PhaseResult | None, tuple[dict, dict] | None]:
        """The data end (or the node stops): the sleepers the smoother still holds are final as they
        stand, and recorded like a phase's (no row in phases.csv: no phase was solved)."""
        r = self.final_result()
        return r, (self.record_final(r, time_ns) if r is not None else None)

    def final_result(self) -> PhaseResult | None:
        """The smoothers' pending sleepers and level as a result of their own (None if there are
        none): the data end, so they are final as they stand."""
        final = self.stepper.flush()
        level = self.stepper.finish_level()
        if len(final) == 0 and len(level) == 0:
            return None
        tr = self.cfg.track
        c = tr.chainage(final.sleeper) if len(final) else np.zeros(0)
        self.summary.sleepers += int(final.stiffness.size) if len(final) else 0
        span = c if c.size else level[:, 0]
        return PhaseResult(max(self.number - 1, 0), float(span[0]), float(span[-1] + tr.sleeper_spacing), "inferred",
                           "end of data: the smoothers' last sleepers and level, final as they stand",
                           chainage=c, stiffness=final.stiffness if len(final) else np.zeros(0),
                           stddev=final.stddev if len(final) else np.zeros(0), geometry=level if len(level) else None)

    def record_final(self, r: PhaseResult, time_ns: int) -> tuple[dict, dict] | None:
        """Write the result of ``final_result`` to the output folder."""
        if self.out is None:
            return None
        if r.geometry is not None:
            self.out.geometry_done(r.geometry, None, time_ns)
        return self.out.sleepers_done(r.chainage, r.stiffness, r.stddev, time_ns)

    def score(self, truth: np.ndarray | None) -> None:
        """E_RSS and relative RMS over the inferred sleepers, when the truth is known."""
        if truth is None or self.out is None or len(self.out.profile) == 0:
            return
        c, k, _ = self.out.profile.arrays()
        kt = np.interp(c, truth[:, 0], truth[:, 1])
        self.summary.e_rss = metrics.e_rss(kt, k, self.cfg.track.sleeper_spacing)
        self.summary.rel_rms = metrics.relative_rms(kt, k)
