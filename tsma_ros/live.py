"""Live inference without ROS: a buffer fed sample by sample, phases handed to a worker thread.

The ROS node is a thin adapter around this: its callbacks call ``add_imu``/``add_odom`` (O(1)
appends), a timer calls ``poll``. The worker runs the shared Pipeline one phase at a time, in
order, because each phase starts from the state and sleepers of the one before. The compiled
kernel releases the GIL, so a thread is enough and the executor keeps receiving meanwhile.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .inference import map_check
from .inference.phases import PhaseResult, PhaseSpec
from .io import messages
from .io.bag_reader import BagError
from .io.measurements import MAX_ABS_SPECIFIC_FORCE, Measurements, clean, to_grid
from .io.outputs import OutputDir, ProfileStore
from .io.spool import SpoolWriter
from .pipeline import Pipeline
from .trackmap.prior import MapPrior


@dataclass
class InputCounters:
    imu: int = 0
    odom: int = 0
    trimmed: int = 0  # IMU samples forgotten because no phase could use them (a long standstill)
    rejected: dict[str, int] = field(default_factory=lambda: {"non_finite": 0, "absurd": 0, "wrong_frame": 0,
                                                              "duplicate_stamp": 0})


class LiveInput:
    """IMU and odometry samples by header stamp, appended in O(1), trimmed as phases are taken."""

    def __init__(self, imu_frame: str = "", new_run_after_s: float = 1.0, max_buffer_s: float = 120.0) -> None:
        """``max_buffer_s`` bounds what is buffered while no phase completes (a train standing in a
        station with the IMU running): older samples are forgotten and counted. A phase needs its
        ~20 m window; at the lowest speed inferred (``phases.min_speed``, 1 m/s) that is 20 s, so
        120 s loses no phase that could be inferred."""
        self.imu_frame = imu_frame
        self.new_run_after_ns = int(new_run_after_s * 1e9)
        self.max_buffer_ns = int(max_buffer_s * 1e9)
        self.run = 1  # bumped when the stamps jump back: a looped bag, a restarted clock
        self.run_note = ""
        # latest stamp of this run, per topic: the two topics arrive through their own readers, and
        # one may lag the other (by over a second of stamps when a bag plays at 10x on a busy
        # machine), which is no jump of the clock
        self._latest = {"imu": -(2**62), "odom": -(2**62)}
        self._lock = threading.Lock()
        self._it: list[int] = []
        self._if: list[float] = []
        self._ot: list[int] = []
        self._ox: list[float] = []
        self._ov: list[float] = []
        self.counters = InputCounters()
        self._recent: deque[int] = deque(maxlen=1024)  # the last IMU stamps, to count repeats in O(1)
        self._recent_set: set[int] = set()
        self.max_odom_x = -math.inf

    def add_imu(self, t_ns: int, fz: float, frame_id: str = "") -> None:
        c = self.counters
        c.imu += 1
        if not math.isfinite(fz):
            c.rejected["non_finite"] += 1
            return
        if abs(fz) > MAX_ABS_SPECIFIC_FORCE:
            c.rejected["absurd"] += 1
            return
        if self.imu_frame and frame_id != self.imu_frame:
            c.rejected["wrong_frame"] += 1
            return
        with self._lock:
            self._check_run(t_ns, "imu")
            if t_ns in self._recent_set:  # a sample sent twice: counted here, not dropped unseen later
                c.rejected["duplicate_stamp"] += 1
                return
            if len(self._recent) == self._recent.maxlen:
                self._recent_set.discard(self._recent[0])
            self._recent.append(t_ns)
            self._recent_set.add(t_ns)
            self._it.append(t_ns)
            self._if.append(fz)
            if len(self._it) % 1024 == 0:  # checked now and then: a delete from the front is O(n)
                self._bound(t_ns)

    def _bound(self, t_ns: int) -> None:
        """Forget samples older than max_buffer_s behind t_ns (the lock is held)."""
        cut_ns = t_ns - self.max_buffer_ns
        if self._it and self._it[0] < cut_ns:
            k = bisect.bisect_left(self._it, cut_ns)
            del self._it[:k], self._if[:k]
            self.counters.trimmed += k
        if self._ot and self._ot[0] < cut_ns:
            k = max(0, bisect.bisect_left(self._ot, cut_ns) - 1)  # one before, to interpolate from
            del self._ot[:k], self._ox[:k], self._ov[:k]

    def add_odom(self, t_ns: int, x: float, v: float) -> None:
        self.counters.odom += 1
        if not (math.isfinite(x) and math.isfinite(v)):
            self.counters.rejected["non_finite"] += 1
            return
        with self._lock:
            self._check_run(t_ns, "odom")
            self._ot.append(t_ns)
            self._ox.append(x)
            self._ov.append(v)
            self.max_odom_x = max(self.max_odom_x, x)
            if len(self._ot) % 1024 == 0:  # odometry running on while the IMU is silent
                self._bound(t_ns)

    def _check_run(self, t_ns: int, topic: str) -> None:
        """A stamp far behind the latest one of its topic starts a new run: the buffers start again
        (the incomplete phase of the old run cannot be inferred; it is reported, not dropped
        silently)."""
        latest = self._latest[topic]
        if t_ns < latest - self.new_run_after_ns:
            self.run_note = (f"stamps jumped back {(latest - t_ns) / 1e9:.1f} s: run {self.run + 1} starts; "
                             f"{len(self._it)} buffered IMU samples of run {self.run}'s unfinished phase dropped")
            self.run += 1
            self._it.clear(), self._if.clear(), self._ot.clear(), self._ox.clear(), self._ov.clear()
            self._recent.clear(), self._recent_set.clear()
            self.max_odom_x = -math.inf
            # the other topic's next stamps are of the new run too: compared from there on
            self._latest = {"imu": -(2**62), "odom": -(2**62)}
            self._latest[topic] = t_ns
        else:
            self._latest[topic] = max(latest, t_ns)

    def snapshot(self, dt: float, t0_ns: int | None) -> tuple[int, Measurements | None]:
        """(run, measurements of the buffer on the grid), or (run, None) while there are too few."""
        with self._lock:
            run = self.run
            it, fz = np.array(self._it, dtype=np.int64), np.array(self._if)
            ot, ox, ov = np.array(self._ot, dtype=np.int64), np.array(self._ox), np.array(self._ov)
        try:
            return run, to_grid(clean(it, fz, ot, ox, ov), dt, t0_ns)
        except BagError:
            return run, None  # not enough data yet

    def trim_before(self, t_ns: int, run: int, odom_margin_ns: int = 1_000_000_000) -> None:
        """Forget IMU samples before t_ns and odometry well before it (if still in that run)."""
        with self._lock:
            if run != self.run:
                return
            k = int(np.searchsorted(np.array(self._it, dtype=np.int64), t_ns)) if self._it else 0
            del self._it[:k], self._if[:k]
            ot = np.array(self._ot, dtype=np.int64)
            k = max(0, int(np.searchsorted(ot, t_ns - odom_margin_ns)) - 1) if ot.size else 0
            del self._ot[:k], self._ox[:k], self._ov[:k]

    def __len__(self) -> int:
        return len(self._it)


M_MMAP_THRESHOLD, M_ARENA_MAX = -3, -8  # glibc's mallopt parameters
MMAP_THRESHOLD = 128 * 1024  # glibc's initial threshold, fixed


def _bounded_malloc() -> Callable[[], None]:
    """Hold the process's malloc to a day of phases; returns glibc's malloc_trim(0) (a no-op where
    there is no glibc).

    Measured (benchmarks/soak_node.py --accelerated, sleepers, field-like-7, smooth rail): the
    node's RSS grew by 45 KB a phase (11 MB a minute at 120 km/h) while Python's own heap
    (tracemalloc) did not, and malloc_trim after each phase alone did not change it. glibc raises
    its mmap threshold each time a large block is freed, so the next phases' arrays come from the
    threads' malloc arenas, which fragment and keep their pages: with the threshold fixed at its
    initial 128 KB, 7-11 KB a phase; with one arena as well, 2.3 KB a phase over phases 400-800
    (0.56 MB a minute at 120 km/h), at no cost in wall time (0.23 s a phase against 0.26-0.32)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim, mallopt = libc.malloc_trim, libc.mallopt
    except (OSError, AttributeError):
        return lambda: None
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    mallopt(M_ARENA_MAX, 1)
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: trim(0)


def degraded_config(cfg: Config, solver: str) -> Config:
    """The cheaper solve a phase gets when inference falls behind: the same model (so the carried
    state and the known sleepers stay valid) and the same uncertainty terms, less search. Sleepers:
    at most 2 Gauss-Newton iterations over 5 lambdas (about twice as fast, as accurate). CE and
    lsq: population 25, at most two linearisations, two runs, no retries (1.1-1.5 times as fast:
    most of CE's time is the grid and the linearisations, which it keeps; fitting one baseline
    only, or no single-sleeper starts, cost 10-30 points). Measured beside the full solve in
    benchmarks/bench_degraded.py."""
    if solver == "sleepers":
        return cfg.replace(sleepers={"max_iterations": 2, "lambda_count": 5})
    return cfg.replace(ce={"population": 25, "elite": 5, "surrogate_iterations": 2, "max_runs": 2,
                           "max_retries": 0})


class LiveInference:
    """Queues ready phases and runs them in order. When the queue reaches ``degrade_at`` pending
    phases, the next ones get the cheaper solve of ``degraded_config``; one more pending, and they
    get the cheapest: the sleepers solver's cheaper solve (about 0.05 s a phase at 120 km/h, as
    accurate as its full one), whatever the node's solver. Both are marked in phases.csv. Only a
    phase that finds the queue full (``backlog``) is dropped, the oldest first, with a reason."""

    def __init__(self, cfg: Config, out: OutputDir | None, seed: int = 0, backlog: int = 4, solver: str = "ce",
                 on_result: Callable[[PhaseResult, tuple[dict, dict] | None], None] | None = None,
                 degrade_at: int = 2, profile_window_m: float | None = None, spool: SpoolWriter | None = None,
                 map_prior: MapPrior | None = None) -> None:
        self.cfg = cfg
        self._release = _bounded_malloc()  # a day in service: see its measurement
        # the passes recorded for the track map (pass_spool): samples as phases are queued, the
        # sleepers as they are published
        self.spool = spool
        self._last_meas: tuple[int, Measurements] | None = None  # the latest snapshot: a pass's tail
        self.pipeline = Pipeline(cfg, out, seed=seed, solver=solver, keep_results=False, map_prior=map_prior,
                                 map_inflation=cfg.sleepers.map_inflation)
        self.backlog = backlog
        self.degrade_at = degrade_at
        self._degraded_cfg = degraded_config(cfg, solver)
        self._cheapest_cfg = degraded_config(cfg, "sleepers")
        self.on_result = on_result
        self.dropped = 0
        self.degraded = 0
        self.last_solve_s = float("nan")
        self.output_error: str | None = None
        # what was published, kept even when the disk fails; bounded like the output's
        self._published = ProfileStore(profile_window_m)
        self._t0_ns: int | None = None
        self._run = 1  # the input run the queued phases come from
        self._worker_run = 1  # the run of the phases the worker is on
        self._run_notes: dict[int, str] = {}
        self._next_end_m: float | None = None  # odometry must pass this before the next phase is ready
        # (run, phase, its data, when its data were complete: time.perf_counter())
        self._queue: deque[tuple[int, PhaseSpec, Measurements, float]] = deque()
        self._cv = threading.Condition()
        self._record_lock = threading.Lock()
        self._stop = False
        self._busy = False
        self._last_t_ns = 0  # the stamp of the last phase recorded
        self._worker = threading.Thread(target=self._work, name="tsma-worker", daemon=True)
        self._worker.start()

    # -- feeding ---------------------------------------------------------------------------
    def _end_of(self, sp: PhaseSpec) -> float:
        ph, tr = self.cfg.phases, self.cfg.track
        return tr.chainage(sp.s0 + ph.kept + ph.known + ph.kept + ph.window_extra)

    def poll(self, inp: LiveInput) -> int:
        """Queue every phase whose data are complete; returns how many were queued."""
        if inp.run != self._run:  # the stamps jumped back: a new run, on a new grid
            self._spool_tail()
            self._run = inp.run
            self._run_notes[inp.run] = inp.run_note
            self._t0_ns = None
            self._next_end_m = None
            self.pipeline.new_run(inp.run_note, reset_stepper=False)
        if self._next_end_m is not None and inp.max_odom_x < self._next_end_m:
            return 0
        run, meas = inp.snapshot(self.cfg.integrator.dt, self._t0_ns)
        if meas is None or run != self._run:
            return 0
        if self._t0_ns is None:
            self._t0_ns = meas.t0_ns
        self._last_meas = (run, meas)
        queued = 0
        while (sp := self.pipeline.ready(meas)) is not None:
            self.pipeline.take(sp)
            if self.spool is not None:
                self.spool.samples(run, meas, sp.j_obj1)
            self._enqueue(run, sp, meas)
            queued += 1
            self._next_end_m = self._end_of(sp)
            # keep what the next phase needs: from its state sample on, and with a track map's
            # prior the data its check reads behind its sleepers (inference/map_check.py)
            keep_j = sp.j_win1 - 2
            if self.pipeline.map_prior is not None:
                c = meas.chainage
                back = float(c[sp.j_win1 - 1 - meas.j_base]) - map_check.history_m(self.cfg)
                keep_j = min(keep_j, meas.j_base + int(np.searchsorted(c, back)))
            inp.trim_before(self._t0_ns + keep_j * int(round(self.cfg.integrator.dt * 1e9)), run)
        return queued

    def _enqueue(self, run: int, sp: PhaseSpec, meas: Measurements) -> None:
        with self._cv:
            if len(self._queue) >= self.backlog:
                _, old, _, _ = self._queue.popleft()
                self.dropped += 1
                self._record(self._dropped_result(old, "backlog full: inference fell behind, oldest pending "
                                                       "phase dropped"), None)
            self._queue.append((run, sp, meas, time.perf_counter()))
            self._cv.notify()

    def _dropped_result(self, sp: PhaseSpec, reason: str) -> PhaseResult:
        ph, tr = self.cfg.phases, self.cfg.track
        first = sp.s0 + ph.known
        return PhaseResult(sp.index, tr.chainage(first), tr.chainage(first + ph.kept), "skipped", reason)

    def budget(self, sp: PhaseSpec, meas: Measurements) -> float:
        """Seconds a phase may take from when its data are complete: the train's time over one
        phase (when the next phase's data will be), less ``phases.deadline_margin`` of it for
        recording, publishing and the rest of the computer's work."""
        ph = self.cfg.phases
        if not ph.deadline:
            return float("inf")
        j0, j1 = sp.j_win0 - meas.j_base, sp.j_obj1 - meas.j_base
        v = float(np.mean(meas.speed[max(j0, 0) : max(j1, 1)])) if meas.n else 0.0
        if not v > 0:
            return float("inf")
        return ph.kept * self.cfg.track.sleeper_spacing / v * (1.0 - ph.deadline_margin)

    # -- the worker --------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait()
                if self._stop:  # stop() has taken the pending phases
                    return
                # the phases still waiting behind this one: at degrade_at, this one is solved cheaply
                behind = len(self._queue) - 1
                run, sp, meas, t_ready = self._queue.popleft()
                self._busy = True
            try:
                note = ""
                if run != self._worker_run:  # the first phase of a new run starts afresh
                    self._finish(self._last_t_ns)
                    if self.spool is not None:
                        self.spool.end_pass(self._worker_run)
                    self._worker_run = run
                    self.pipeline.reset_stepper()
                    note = self._run_notes.pop(run, "")
                cheap = self.degrade_at > 0 and behind + 1 >= self.degrade_at
                cheapest = cheap and behind >= self.degrade_at
                budget = self.budget(sp, meas)
                deadline = t_ready + budget if math.isfinite(budget) else None
                # never raises: faults come back as 'failed'
                if cheapest:
                    r = self.pipeline.stepper.run(sp, meas, self._cheapest_cfg, "sleepers", deadline=deadline)
                else:
                    r = self.pipeline.stepper.run(sp, meas, self._degraded_cfg if cheap else None, deadline=deadline)
                if cheap:
                    self.degraded += 1
                    how = "the sleepers solver's cheaper solve" if cheapest else "cheaper solve"
                    note = "; ".join(x for x in (note, f"degraded: {behind} more phase(s) waiting, {how}") if x)
                if note:
                    r.reason = "; ".join(x for x in (note, r.reason) if x)
                self.last_solve_s = r.wall_s
                self._last_t_ns = meas.time_ns(sp.j_obj1 - 1)
                self._record(r, self._last_t_ns)
            except Exception as exc:  # the worker must outlive any fault in recording
                self.output_error = f"{exc.__class__.__name__}: {exc}"
            finally:
                self._release()  # the phase's freed pages back to the system (_bounded_malloc)
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _record(self, r: PhaseResult, t_ns: int | None) -> None:
        self._deliver(r, lambda: self.pipeline.record(r, t_ns or 0))

    def _finish(self, t_ns: int) -> None:
        """The smoother's sleepers not yet final are recorded and published as they stand."""
        r = self.pipeline.final_result()
        if r is not None:
            self._deliver(r, lambda: self.pipeline.record_final(r, t_ns))

    def _deliver(self, r: PhaseResult, write: Callable[[], tuple[dict, dict] | None]) -> None:
        """Record a result with ``write`` and publish it; a disk that cannot be written is reported
        and the result is published all the same."""
        with self._record_lock:
            msgs = None
            try:
                msgs = write()
                self.output_error = None
            except OSError as exc:  # disk full or unwritable: report it, keep inferring and publishing
                self.output_error = f"cannot write outputs: {exc.strerror or exc}"
            if r.chainage.size:
                self._published.add(r)
                if self.spool is not None:
                    self.spool.result(self._worker_run, r.chainage, r.stiffness, r.stddev,
                                     r.geometry if r.phase_geometry is None else r.phase_geometry)
                if msgs is None:
                    msgs = (messages.stiffness_array(r.chainage, r.stiffness, r.stddev),
                            messages.stiffness_array(*self._published.arrays()))
        if self.on_result is not None:
            try:
                self.on_result(r, msgs)
            except Exception as exc:  # a publishing fault must not stop the worker
                self.output_error = f"publishing failed: {exc}"

    # -- state -------------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        with self._cv:
            return len(self._queue) + (1 if self._busy else 0)

    def wait_idle(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cv:
            while self._queue or self._busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def stop(self, timeout: float = 30.0, inp: LiveInput | None = None) -> None:
        """Finish the phase in progress; record every phase still pending as skipped. ``inp``, the
        input, gives the pass spool the samples after the last phase."""
        with self._cv:
            pending = list(self._queue)
            self._queue.clear()
            self._stop = True
            self._cv.notify_all()
        self._worker.join(timeout)
        for _, sp, _, _ in pending:
            self._record(self._dropped_result(sp, "node shut down before this phase was inferred"), None)
        self._finish(self._last_t_ns)
        if self.spool is not None:
            if inp is not None:
                run, meas = inp.snapshot(self.cfg.integrator.dt, self._t0_ns)
                if meas is not None and run == self._run:
                    self._last_meas = (run, meas)
            self._spool_tail()
            for run in {self._worker_run, self._run}:
                self.spool.end_pass(run)

    def _spool_tail(self) -> None:
        """The samples after the run's last phase, as far as the data went (a replay's pass data
        hold them too). A run that ends by its stamps jumping back has had its buffer cleared: its
        pass ends at the last phase's data."""
        if self.spool is not None and self._last_meas is not None:
            run, meas = self._last_meas
            self.spool.samples(run, meas, meas.j_base + meas.n)

