"""Stepping along the track in phases (Section 3.3), with the state carried between phases.

Geometry of phase p, in global sleeper indices (chainage = offset + s * Ls):
- the model is the 45 sleepers s0 .. s0+44 with s0 = first + p * kept;
- the first ``known`` (15) carry stiffness inferred before (or the baseline, in phase 1);
- the template spans the ``fitted`` (30) after them; the central ``kept`` (15) are kept;
- the measurement window is the samples whose wheelset chainage lies over the kept sleepers,
  [c(s0+15), c(s0+30)). The model runs from the state at the sample before the window.

The best fit's state at the last window sample is shifted back by ``kept`` sleepers (the rail DOFs
of model node j+15 become node j; the new nodes ahead start at rest, far from the wheel), so the
next phase starts in dynamic equilibrium. Phase 1, and the first phase after a skipped one, start
from static equilibrium on their candidate profile instead.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..config import SOLVERS, Config
from ..io.measurements import Measurements
from ..model import simulation
from . import calibration, metrics
from .budget import PhaseBudget
from .irregularity import RailLevel, RandomInput, refined
from .problem import PhaseProblem
from .solve_sleepers import Final, SleepersSolver
from .solve_template import TemplateSolver

__all__ = ["SOLVERS", "PhaseResult", "PhaseSpec", "PhaseStepper"]


# The sleeper grid's offset follows a robust straight line in the sleeper number from this many
# phase estimates on (the median before): an odometer's scale error of 0.3 % moves the grid by a
# sleeper in 180 m, and a median lagged it by 0.2 sleepers within 60 m (study 4.7, one pass 32.6 %
# off; 6.3-7.2 % from four estimates on; from three the line tilted on field-like-7's features).
MIN_SLOPE = 4
# scales of the level tried when the sleeper grid is read from the ripple (_sleeper_phase)
RIPPLE_SCALES = np.array([0.6, 0.8, 1.0, 1.25, 1.6])
# a phase whose own grid estimate after its fit moves the grid by more than this fraction of a
# sleeper spacing is fitted once more on the moved grid (8 mm at 0.545 m)
REGRID = 0.015
# The grid's uncertainty carried into the sigma (_grid_sd): a run's first estimates were measured
# 10-40 mm off on a two-layer track (the ripple's phase moves with the level)
GRID_SD_FIRST = 0.015
GRID_LEVEL_SD = 0.10  # relative: how well the level is known that the grid's phase is read at


@dataclass(frozen=True)
class PhaseSpec:
    index: int
    s0: int  # global index of the model's first sleeper
    j_win0: int  # first grid sample of the window
    j_win1: int  # one past the last kept-window sample: the state is carried from j_win1 - 1
    j_obj1: int  # one past the last sample of the objective (window plus window_extra sleepers)


@dataclass
class PhaseResult:
    index: int
    start_m: float
    end_m: float
    status: str  # inferred, skipped, failed
    reason: str
    objective: float = float("nan")
    generations: int = 0
    simulations: int = 0
    wall_s: float = 0.0
    chainage: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stiffness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stddev: np.ndarray = field(default_factory=lambda: np.zeros(0))
    params: np.ndarray | None = None
    noise_floor: float = float("nan")
    fit_t: np.ndarray | None = None  # grid indices of the fitted samples
    fit_acc: np.ndarray | None = None
    speed: float = float("nan")
    length_m: float = 0.0
    # sleepers solver: what the phase says about the vehicle (inference/calibration.py)
    vehicle_evidence: calibration.VehicleEvidence | None = None
    grid_shift_m: float = 0.0  # where the phase put the sleepers behind the odometry's grid, m
    score: float = float("nan")  # sleepers: misfit plus regulariser (noise energies)
    lam_relative: float = float("nan")  # sleepers: the smoothing weight it chose
    # the loaded longitudinal level over the kept sleepers: rows (chainage m, level m, stddev m)
    geometry: np.ndarray | None = None


class PhaseError(RuntimeError):
    """A phase cannot be inferred from the data it has; it is skipped with this reason."""


def first_sleeper(meas_start_chainage: float, cfg: Config) -> int:
    """Global index of phase 0's model start: the first sleeper the data fully covers, minus known."""
    Ls, off = cfg.track.sleeper_spacing, cfg.track.sleeper_offset
    return int(math.ceil((meas_start_chainage - off) / Ls - 1e-9)) - cfg.phases.known


def spec(index: int, s_first: int, chainage: np.ndarray, cfg: Config, j_base: int = 0) -> PhaseSpec | None:
    """Phase ``index`` if the data reach the end of its window, else None (grid indices global)."""
    ph, tr = cfg.phases, cfg.track
    s0 = s_first + index * ph.kept
    lo = tr.chainage(s0 + ph.known)
    hi = tr.chainage(s0 + ph.known + ph.kept)
    hi_obj = tr.chainage(s0 + ph.known + ph.kept + ph.window_extra)
    if chainage.size == 0 or np.max(chainage) < hi_obj:
        return None
    reach = np.maximum.accumulate(chainage)
    j0 = int(np.searchsorted(reach, lo - 1e-9, side="left"))
    j1 = int(np.searchsorted(reach, hi - 1e-9, side="left"))
    j2 = int(np.searchsorted(reach, hi_obj - 1e-9, side="left"))
    return PhaseSpec(index, s0, j0 + j_base, j1 + j_base, j2 + j_base)


class PhaseStepper:
    """TSMA state between phases: known sleepers, the baseline and the carried dynamic state."""

    def __init__(self, cfg: Config, seed: int = 0, solver: str = "ce") -> None:
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver '{solver}' (known: {', '.join(SOLVERS)})")
        self.cfg = cfg
        self.seed = seed
        self.solver = solver
        self._fitted_to_noise = False
        self.known: dict[int, float] = {}
        self._grid_history: list[tuple[float, float]] = []  # (phase start sleeper, sleeper offset, m)
        self._grid_level_slope = 0.0  # m of grid per unit ln level, at the last reading
        # the grid trials (phases.grid_trial_m): steppers fitted alongside on the grid moved by
        # their offset, with their summed score, over a run's first phases; the main one's score
        self._trials: list[list] = []
        self._trial_phases = 0
        self._score = 0.0
        self._forced_shift: float | None = None  # a trial's grid, set by the stepper it runs beside
        self._budget: PhaseBudget | None = None  # a trial's: the budget the main fit gave it
        self._template = TemplateSolver(seed)  # the ce and lsq solvers' state along the run
        self._state: np.ndarray | None = None  # (3, n) at grid sample _state_j, for model start _state_s0
        self._state_j = -1
        self._state_s0 = 0
        # the sleepers solver's belief over the sleepers not yet final (the fixed-lag smoother)
        self._sleepers = SleepersSolver()
        # sleepers: also compute each phase's vehicle evidence when the vehicle terms are off (calibration)
        self.collect_vehicle = False
        self._level = RailLevel(cfg)  # the rail's unevenness: the solvers' random input, its level
        self._lin: tuple[Config, Config] | None = None  # (the config, its linearisation model)

    @property
    def lin_cfg(self) -> Config:
        """The model the solvers linearise and screen candidates on: the inference model with
        ``integrator.linearisation_substeps`` steps per sample (the same mesh, so the same states).

        The inference model's step is its accuracy (the sleeper-passing ripple, docs/method.md);
        a Jacobian need not be as accurate as the residuals it multiplies. So Jacobians, candidate
        batches, grids and start levels run on the cheaper step, and every iterate is re-anchored
        to the model itself (sleepers.fit, surrogate.linearise): the fit converges on the model.
        """
        it = self.cfg.integrator
        sub = it.linearisation_substeps or it.substeps
        if sub == it.substeps:
            return self.cfg
        if self._lin is None or self._lin[0] is not self.cfg:
            self._lin = (self.cfg, self.cfg.replace(integrator={"substeps": sub}))
        return self._lin[1]

    # -- checks before fitting -------------------------------------------------
    def _check(self, sp: PhaseSpec, meas: Measurements, j_state: int) -> None:
        ph = self.cfg.phases
        sp, j_state = _local(sp, meas), j_state - meas.j_base
        if sp.j_win1 - sp.j_win0 < 3:
            raise PhaseError("window has fewer than 3 samples")
        valid = meas.valid[j_state : sp.j_obj1]
        if not np.all(valid):
            run = longest_run(~valid)
            if run > ph.max_gap_samples:
                raise PhaseError(f"IMU gap of {run} samples (> {ph.max_gap_samples})")
        v = meas.speed[j_state : sp.j_obj1]
        if np.any(np.diff(meas.chainage[j_state : sp.j_obj1]) < 0) or np.min(v) < 0:
            raise PhaseError("chainage decreases within the phase (reversing)")
        if np.min(v) < ph.min_speed:
            raise PhaseError(f"speed {np.min(v):.2f} m/s below the minimum {ph.min_speed:g} m/s")
        if meas.odom_age is not None:
            gap = 2.0 * float(np.max(meas.odom_age[j_state : sp.j_obj1]))  # the farthest point is mid-gap
            if gap > ph.max_odom_gap_s:
                raise PhaseError(f"odometry gap: {gap:.2f} s without odometry (> {ph.max_odom_gap_s:g} s)")
        dt = self.cfg.integrator.dt
        # the chainage must move as the odometry's own speed says; a jump (a reset, a correction)
        # would put the wheel metres from where it was
        moved = np.diff(meas.chainage[j_state : sp.j_obj1]) / dt
        v_mid = 0.5 * (v[1:] + v[:-1])
        bad = np.abs(moved - v_mid) > np.maximum(0.5 * np.abs(v_mid), 2.0)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise PhaseError(f"odometry jump: chainage moves at {moved[i]:.1f} m/s where the odometry speed is "
                             f"{v_mid[i]:.1f} m/s")
        change = (np.max(v) - np.min(v)) / max(float(np.mean(v)), 1e-9)
        if change > ph.max_speed_change:
            raise PhaseError(f"speed changes by {100 * change:.0f}% within the phase (> {100 * ph.max_speed_change:g}%,"
                             " the range the constant-speed studies validate)")

    # -- one phase -------------------------------------------------------------
    def run(self, sp: PhaseSpec, meas: Measurements, cfg: Config | None = None,
            solver: str | None = None, deadline: float | None = None) -> PhaseResult:
        """Infer one phase; ``cfg`` and ``solver`` solve it with other solver settings, or another
        solver, on the same model (the node's cheaper solves when it falls behind). The solvers
        share the known sleepers and the carried state; each keeps its own warm starts, which it
        only uses when they belong to the phase just before."""
        if cfg is not None or solver is not None:
            saved = self.cfg, self.solver
            self.cfg, self.solver = cfg or self.cfg, solver or self.solver
            try:
                return self.run(sp, meas, deadline=deadline)
            finally:
                self.cfg, self.solver = saved
        ph, tr = self.cfg.phases, self.cfg.track
        t_start = time.perf_counter()
        kept_s = np.arange(sp.s0 + ph.known, sp.s0 + ph.known + ph.kept)
        res = PhaseResult(sp.index, tr.chainage(kept_s[0]), tr.chainage(kept_s[-1] + 1), "skipped", "")
        carried = self._state is not None and self._state_j == sp.j_win0 - 1 and self._state_s0 == sp.s0
        j_state = sp.j_win0 - 1 if carried else sp.j_win0
        if j_state < meas.j_base:
            # the node forgot the start of this phase's data (a standstill longer than its buffer)
            res.reason = "the phase's first samples are no longer buffered (a long standstill within it)"
            self._state = None
            res.wall_s = time.perf_counter() - t_start
            return res
        # the smoother's window is one run of sleepers phases: any other phase ends it first
        flushed = Final()
        if self.solver != "sleepers" or not self._sleepers.follows(sp.s0 + ph.known):
            flushed = self.flush()
        try:
            self._check(sp, meas, j_state)
            budget = self._budget if self._budget is not None else PhaseBudget.for_phase(
                ph.work_budget, sp.j_obj1 - j_state - 1, self.cfg.integrator.substeps, deadline)
            before = self._trial_start()
            self._fit(sp, meas, j_state, carried, res, budget)
            res.status = "inferred"
            res = self._run_trials(before, sp, meas, res, budget)
            if budget.note() and self._budget is None:
                res.reason = "; ".join(x for x in (res.reason, budget.note()) if x)
        except PhaseError as exc:
            res.status, res.reason = "skipped", str(exc)
            self._state = None  # the next phase restarts from static equilibrium
            flushed = flushed + self.flush()
        except Exception as exc:  # a fault must not stop the line: mark it and carry on
            res.status, res.reason = "failed", f"{exc.__class__.__name__}: {exc}".replace("\n", " ")
            self._state = None
            flushed = flushed + self.flush()
        if len(flushed):  # published with this phase, before its own
            res.chainage = np.concatenate([tr.chainage(flushed.sleeper), res.chainage])
            res.stiffness = np.concatenate([flushed.stiffness, res.stiffness])
            res.stddev = np.concatenate([flushed.stddev, res.stddev])
        res.wall_s = time.perf_counter() - t_start
        return res

    # -- the grid trials ----------------------------------------------------------
    def _trying(self) -> bool:
        ph = self.cfg.phases
        return (self.solver == "sleepers" and ph.sleeper_phase and ph.grid_trial_m > 0 and not self._level.uneven
                and self._forced_shift is None and self._trial_phases < ph.grid_trial_phases)

    def _trial_start(self) -> PhaseStepper | None:
        """The stepper as it is before a run's first phase, for the trials to start from."""
        if not self._trying() or self._trials or self._trial_phases:
            return None
        return copy.deepcopy(self)

    def _run_trials(self, before: PhaseStepper | None, sp: PhaseSpec, meas: Measurements, res: PhaseResult,
                    budget: PhaseBudget) -> PhaseResult:
        """Fit this phase on each trial grid (the main fit's grid moved by +-grid_trial_m) at the
        main fit's smoothing weight; go on with a trial whose score, summed over the run's phases so
        far, is lower by more than one noise energy. Returns the result to publish for this phase."""
        if not self._trying() or not math.isfinite(res.score):
            return res
        ph = self.cfg.phases
        if before is not None:
            self._trials = [[copy.deepcopy(before), b, 0.0] for b in (-ph.grid_trial_m, ph.grid_trial_m)]
            self._score = 0.0
        if not budget.allows(1.2 * budget.spent * len(self._trials), "the grid trials"):
            self._trials, self._trial_phases = [], ph.grid_trial_phases  # no room: the main fit stands
            return res
        self._trial_phases += 1
        self._score += res.score
        fixed = self.cfg.replace(sleepers={"lambda_min": res.lam_relative, "lambda_max": res.lam_relative,
                                           "lambda_count": 1})
        best = None
        for trial in self._trials:
            st, bias = trial[0], trial[1]
            st._forced_shift = res.grid_shift_m + bias
            st._trial_phases = ph.grid_trial_phases  # a trial runs no trials of its own
            st._budget = PhaseBudget(float("inf"), budget.deadline)  # already paid for
            r = st.run(sp, meas, cfg=fixed, deadline=budget.deadline)
            st._forced_shift, st._budget = None, None
            trial[2] += r.score if r.status == "inferred" and math.isfinite(r.score) else float("inf")
            if trial[2] < self._score - 1.0 and (best is None or trial[2] < best[0][2]):
                best = (trial, r)
        if best is not None:  # go on as the trial: its state, its belief, its grid
            trial, r = best
            st = trial[0]
            st._trials, st._trial_phases, st._score = [], ph.grid_trial_phases, trial[2]
            st.cfg, st.solver, st.collect_vehicle = self.cfg, self.solver, self.collect_vehicle
            self.__dict__.update(st.__dict__)
            r.reason += f"; the grid trial {1e3 * trial[1]:+.0f} mm fitted the run so far better"
            return r
        if self._trial_phases >= ph.grid_trial_phases:
            self._trials = []
        return res

    def flush(self) -> Final:
        """The sleepers the smoother still holds, final as they stand (the run breaks or ends)."""
        final = self._sleepers.flush()
        for s, k in zip(final.sleeper, final.stiffness, strict=True):
            self.known[int(s)] = float(k)
        return final

    def _fit(self, sp_global: PhaseSpec, meas: Measurements, j_state_global: int, carried: bool,
             res: PhaseResult, budget: PhaseBudget) -> None:
        cfg, ph = self.cfg, self.cfg.phases
        sp, j_state = _local(sp_global, meas), j_state_global - meas.j_base
        s_model = np.arange(sp.s0, sp.s0 + ph.model_sleepers)
        x_local = meas.chainage[j_state : sp.j_obj1] - cfg.track.chainage(sp.s0)
        target = meas.acc[j_state + 1 : sp.j_obj1]
        mask = meas.valid[j_state + 1 : sp.j_obj1].astype(float)
        known = np.array([self.known.get(int(s), np.nan) for s in s_model[: ph.known]])
        # On uneven rail a phase starts at rest on each candidate support, not from the state the
        # last fit carried: that state's rail sits on the last fit's sleepers, known there to tens of
        # percent, and a fit started from it read them again from the start transient (the next
        # phase's first sleeper came out at 5 % sigma, 150 % off). The bogie's motion at the start is
        # the level's behind the window (its nodes there) and the start-state correction's.
        state = self._state if carried and not self._level.uneven else None
        carried = carried and state is not None
        sigma2 = metrics.noise_variance(target[mask > 0], cfg.integrator.dt, taper=self.solver == "sleepers")
        # a noiseless signal would give sigma ~ 0 and a target no model reaches in floating point
        sigma2 = max(sigma2, 1e-8 * float(np.mean(target[mask > 0] ** 2)))
        x_odo, shift, refits = x_local, ph.grid_shift_m, 0
        held = shift if not self._grid_history else self._grid_history[-1][1]
        # on rail the run has found uneven the grid stays where its estimates (or the odometry) put it
        estimate = ph.sleeper_phase and self._forced_shift is None and not self._level.uneven
        if self._forced_shift is not None:  # a trial: its grid is given
            shift = self._forced_shift
            self._grid_history.append((float(sp.s0), shift))
        elif estimate:
            raw = self._sleeper_phase(x_local, target, mask, known, state, s_model)
            shift = self._grid_track(sp.s0, raw)
        else:
            shift = held
        rough, q, nu, lin_k = self._rough_input(x_odo - shift, mask, sigma2, known, s_model)
        level_note = ""
        # The start state is corrected unless it is the one a fit to the noise carried over: then
        # it is as good as the data can tell, and a correction would only take up some of the
        # signal of a change near the window's start (a dip's far flank).
        # On uneven rail a state carried from a fit whose sleepers are known to tens of percent is
        # corrected always: its rail sits on those sleepers, and a fit that trusts it reads them again
        # from the start transient (the next phase's first sleeper came out at 4 % sigma, 120 % off).
        correct = cfg.phases.state_correction and not (carried and self._fitted_to_noise and not self._level.uneven)
        before = ((copy.deepcopy(self._sleepers), copy.deepcopy(self._template))
                  if estimate or rough is not None else None)
        while True:
            x_local = x_odo - shift
            w0 = simulation.WORK.steps
            if rough is not None and q > 0 and not rough.exact:
                # on uneven rail the level's response at every node, on the profile it is linearised at
                # (not within the budget's choice: with the impulse responses alone study 4.10's rail
                # came out 0.5 to 1.7 times the truth off, against 0.17)
                rough = refined(rough, lin_k, x_local, state, mask, sigma2, cfg, self._level.responses)
            pb = PhaseProblem(cfg, self.lin_cfg, s_model, known, x_local, target, mask, state, sigma2, correct,
                              sp.j_win1 - j_state - 1, budget.deadline, self._grid_sd() if ph.sleeper_phase else 0.0,
                              white=None if rough is None else rough.whitening(q, nu))
            floor = pb.floor
            sol, fit_state, objective_value, sims = self._solve(sp, pb)
            best_k, stddev, gens, notes, params, final = (sol.k, sol.stddev, sol.iterations, sol.notes,
                                                          sol.params, sol.final)
            level_refit = False
            if rough is not None:  # the amplitude the fitted residual says, carried to the next phase
                fitted = simulation.simulate_batch(best_k[None, :], x_local, cfg, fit_state)[0][0]
                residual = target - fitted
                q_after, nu_after, level_refit, level_note = self._level.after_fit(rough, residual, mask, sigma2, q, nu)
                # the level's response was computed on lin_k: a fit far from it is made again there
                moved = q > 0 and self._level.moved(lin_k, best_k)
                level_refit = level_refit or moved
            grid_moved = False
            if estimate and rough is not None and self._rough_now(q_after):
                # the fit found the rail uneven (a run's first phase, fitted as on smooth rail):
                # the ripple did not tell the grid, which is held where the odometry puts it, and
                # the phase is refitted
                self._grid_history.pop()
                estimate, grid_moved, again = False, abs(held - shift) > 0, held
            elif estimate:
                # this phase's own estimate again, on its fitted profile: a feature in the window or
                # a level the earlier phases had wrong biases the one made before the fit (the
                # ripple's phase moves with both), and the later phases' grid is the line through these
                raw = shift + self._ripple_offset(best_k, x_local, target, mask, fit_state)
                self._grid_history[-1] = (float(sp.s0), raw)
                again = self._grid_track_at(sp.s0)
                grid_moved = abs(again - shift) > REGRID * cfg.track.sleeper_spacing
            # a grid that moved by more than REGRID, or a rail level whose amplitude the fit found far
            # from the one it used, is fitted once more, from the solvers' state before this phase,
            # if the deadline leaves the time the first fit took
            # A refit at the rail level the fit found is not a refinement: a phase fitted as on
            # smooth rail where the rail is uneven took the level's response for support (measured:
            # 11.5 times the truth on study 4.10's rail once it was left out), so it always runs. A
            # refit on a moved grid runs within the phase's budget.
            if refits or not (grid_moved or level_refit) or not (level_refit or budget.allows(
                    1.2 * (simulation.WORK.steps - w0), "a refit on the moved grid")):
                break
            self._sleepers, self._template = copy.deepcopy(before[0]), copy.deepcopy(before[1])
            if grid_moved:
                shift = again
            if level_refit:
                # found uneven after a fit as on smooth rail: the responses on the prior's level
                # (that fit took the level's response for support); else on the fit's profile
                fresh = q == 0 and self._rough_now(q_after)
                q, nu = q_after, nu_after
                new_k = np.full(best_k.size, cfg.ce.D_mean) if fresh else best_k.copy()
                rough = self._level.relinearised(rough, lin_k, new_k, x_odo - shift, mask, sigma2)
                lin_k = new_k
            refits = 1
        state = fit_state
        res.grid_shift_m = shift
        if rough is not None:
            notes.append(level_note)
            Ls = cfg.track.sleeper_spacing
            res.geometry = self._level.geometry(rough, residual, mask, sigma2, q, nu, best_k, ph.known * Ls,
                                                (ph.known + ph.kept) * Ls, cfg.track.chainage(sp.s0))
        if self._forced_shift is not None:
            notes.append(f"sleepers {1e3 * shift:+.0f} mm from where the odometry puts them (a grid trial)")
        elif estimate:
            notes.append(f"sleepers {1e3 * shift:+.0f} mm from where the odometry puts them "
                         f"(this phase alone: {1e3 * raw:+.0f} mm{'; refitted on the moved grid' if refits else ''})")
        elif ph.sleeper_phase:
            notes.append(f"sleepers {1e3 * shift:+.0f} mm from where the odometry puts them (held: on uneven rail "
                         f"the ripple does not tell the grid)")
        # a phase fitted to its noise suggests the next may be too: lsq then tries its fast path; and
        # only then is the state it carries trusted without a correction. The sleepers solver fits to
        # its noise, so a misfit above sleepers.trusted_misfit says its state is suspect too.
        trust = cfg.sleepers.trusted_misfit if self.solver == "sleepers" else cfg.ce.retry_factor
        self._fitted_to_noise = objective_value <= trust * floor
        run = simulation.simulate(best_k, x_local[: sp.j_win1 - j_state], cfg, state)
        self._carry(run.state, sp_global)
        final = self._remember(sp, s_model, best_k, stddev, final)
        res.chainage = cfg.track.chainage(final.sleeper)
        res.stiffness = final.stiffness
        res.stddev = final.stddev
        res.params = params
        res.score, res.lam_relative = sol.score, sol.lam_relative
        res.objective = objective_value
        res.generations, res.simulations = gens, sims + 1
        res.noise_floor = floor
        res.fit_t = np.arange(j_state + 1, sp.j_win1) + meas.j_base
        res.fit_acc = run.bogie_acc
        res.speed = float(np.mean(meas.speed[j_state : sp.j_obj1]))
        res.length_m = ph.kept * cfg.track.sleeper_spacing
        res.reason = "; ".join(notes)
        res.vehicle_evidence = sol.evidence

    def _rough_input(self, x_local: np.ndarray, mask: np.ndarray, sigma2: float, known: np.ndarray,
                     s_model: np.ndarray) -> tuple[RandomInput | None, float, float, np.ndarray | None]:
        """The rail level as this phase's random input (None with track.irregularity none), the
        amplitude^2 and noise excess its fit uses, and the profile the level's response is computed
        on: the sleepers known, then the level they end at."""
        if not self._level.active:
            return None, 0.0, 1.0, None
        ok = np.isfinite(known)
        level = float(np.median(known[ok])) if np.any(ok) else self.cfg.ce.D_mean
        k0 = np.full(s_model.size, float(known[ok][-1]) if np.any(ok) else level)
        k0[: known.size][ok] = known[ok]
        return (*self._level.prepare(x_local, mask, sigma2, level), k0)

    @staticmethod
    def _rough_now(q: float) -> bool:
        from .irregularity import Q_GRID_OFF

        return q > Q_GRID_OFF

    def _solve(self, sp: PhaseSpec, pb: PhaseProblem) -> tuple:
        """The phase's solver on its problem, and the winner's own start-state correction: (the
        solution, the state it starts from, its objective, the simulations run)."""
        if self.solver == "sleepers":
            sol = self._sleepers.solve(pb, self.cfg.phases.lag, self.collect_vehicle)
        else:
            sol = self._template.solve(sp, pb, self.solver, self._fitted_to_noise)
        fit_state, objective_value, sims = pb.state, sol.objective, sol.simulations
        if pb.correct:
            # the winner's own exact correction (the search used one basis for all candidates)
            fit_state, objective_value, note = pb.corrected_state(sol.k)
            sol.notes.append(note)
            sims += len(pb.modes()) + 1
        return sol, fit_state, objective_value, sims

    def _remember(self, sp: PhaseSpec, s_model: np.ndarray, best_k: np.ndarray, stddev: np.ndarray,
                  final: Final | None) -> Final:
        """The known sleepers after this phase; returns the sleepers it made final."""
        ph = self.cfg.phases
        kept = slice(ph.known, ph.known + ph.kept)
        if final is None:  # the template solvers: the kept sleepers are final at once
            final = Final(s_model[kept], best_k[kept].copy(), stddev[kept])
        else:  # the smoother's sleepers not yet final: their latest value, for whoever reads them
            for s, k in zip(s_model[:ph.known + ph.kept], best_k[:ph.known + ph.kept], strict=True):
                if int(s) >= sp.s0 + ph.known - ph.lag * ph.kept:
                    self.known[int(s)] = float(k)
        for s, k in zip(final.sleeper, final.stiffness, strict=True):
            self.known[int(s)] = float(k)
        # later phases start further on, and read only the sleepers from their own start: a day's
        # worth of sleepers must not pile up here (the files and the profile keep them)
        for s in [s for s in self.known if s < sp.s0]:
            del self.known[s]
        return final

    def _grid_sd(self) -> float:
        """How well the grid this phase uses is known (m): the scatter of the run's estimates about
        their line (a robust std), and at least what a level known to GRID_LEVEL_SD moves the
        ripple's phase by (the estimates share that bias: measured +3 ... +7 mm on field-like-11 at
        120 km/h on a two-layer track, +15 mm at 160, where the ripple's phase moves 2 and 1.5 mm
        per percent of level; a quarter of that on a single layer); GRID_SD_FIRST before three."""
        y = np.array([h[1] for h in self._grid_history])
        if y.size < 3:
            return GRID_SD_FIRST
        x = np.array([h[0] for h in self._grid_history])
        fit = np.polyfit(x, y, 1) if y.size >= MIN_SLOPE else np.array([0.0, np.median(y)])
        r = y - np.polyval(fit, x)
        return float(max(1.4826 * np.median(np.abs(r - np.median(r))), GRID_LEVEL_SD * self._grid_level_slope))

    def _grid_track_at(self, s0: int) -> float:
        """The grid's offset at s0 from the estimates so far, the last one included (it is made on
        the phase's fitted profile)."""
        hist = self._grid_history
        last = hist.pop()
        got = self._grid_track(s0, last[1])
        if len(hist) < MIN_SLOPE:  # too few for a line: the median with this phase's estimate in
            got = float(np.median([h[1] for h in hist]))
        return got

    def _grid_track(self, s0: int, raw: float) -> float:
        """The sleeper grid's offset at this phase from every estimate of the run so far: a robust
        straight line in the sleeper number (an odometer's offset is constant and its scale error
        makes it drift linearly), so one phase's estimate, which a uniform-track ripple model
        biases where the stiffness changes, does not move the grid alone."""
        Ls = self.cfg.track.sleeper_spacing
        hist = self._grid_history
        if hist:  # the estimate is modulo one sleeper: take the one nearest the last
            last = hist[-1][1]
            raw = last + (raw - last + Ls / 2) % Ls - Ls / 2
        hist.append((float(s0), raw))
        del hist[:-12]  # the last dozen phases (100 m): enough to average, short enough to follow
        x = np.array([h[0] for h in hist])
        y = np.array([h[1] for h in hist])
        if y.size < MIN_SLOPE:  # too few for a slope that one bad estimate cannot tilt: the median of
            # the earlier phases' estimates, each made on its fitted profile (this one's is made before
            # its fit, and biased where the level or a feature is not yet known: 40 mm seen)
            return float(np.median(y[:-1] if y.size > 1 else y))
        # Siegel's repeated median: for each estimate the median of its slopes to the others, then
        # the median of those; its breakdown point is a half (Theil-Sen's, 29 %, let one phase's
        # estimate in four tilt the line), and the median intercept
        with np.errstate(divide="ignore", invalid="ignore"):
            pair = (y[None, :] - y[:, None]) / (x[None, :] - x[:, None])
        np.fill_diagonal(pair, np.nan)
        slope = float(np.median(np.nanmedian(pair, axis=1)))
        return float(np.median(y - slope * x) + slope * s0)

    def _sleeper_phase(self, x_local: np.ndarray, target: np.ndarray, mask: np.ndarray, known: np.ndarray,
                       state: np.ndarray | None, s_model: np.ndarray | None = None) -> float:
        """Where the sleepers are against the odometry, from the sleeper-passing ripple.

        An odometer knows the chainage to metres, but the model must know where each sleeper is
        to a few centimetres: the stiffness is read from the ripple the sleepers excite, and a
        fraction of a sleeper's offset puts it out of phase (80-90 % error at a 0.47-sleeper
        offset). The ripple's phase against the odometry's chainage, measured and simulated on a
        uniform track at the known level, gives the offset modulo one sleeper: the model's
        positions are moved by it. Returns the shift (m) to subtract from the positions."""
        level = float(np.nanmedian(known)) if np.isfinite(known).any() else self.cfg.ce.D_mean
        k = np.full(self.cfg.phases.model_sleepers, level)
        nk = self.cfg.phases.known
        k[:nk] = np.where(np.isfinite(known), known, level)
        post = self._sleepers.posterior
        if post is not None and s_model is not None:
            # the sleepers ahead as the previous phase's fit saw them (its look-ahead is this phase's
            # kept section): a feature there would otherwise pull the ripple's phase toward it
            ahead = [post[1][post[0][int(s)]] if int(s) in post[0] else np.nan for s in s_model[nk:]]
            ahead = np.exp(np.array(ahead))
            last = k[nk - 1]
            for i, a in enumerate(ahead):
                last = a if np.isfinite(a) else last
                k[nk + i] = last
        return self._ripple_offset(k, x_local, target, mask, state)

    def _ripple_offset(self, k: np.ndarray, x_local: np.ndarray, target: np.ndarray, mask: np.ndarray,
                       state: np.ndarray | None) -> float:
        """The shift (m) of the sleeper grid that puts the ripple of profile k (its level scaled to
        the data's ripple amplitude) in phase with the data's."""
        Ls = self.cfg.track.sleeper_spacing
        # The ripple's phase depends on the level as well as on where the sleepers are: on a
        # two-layer track by 2 mm per percent of level at 120 km/h (the sleepers' inertia, w^2 ms
        # at 61 Hz, is of the order of the support), so a level 7 % off put the grid 15-30 mm off.
        # The ripple's amplitude grows with the level at 2 % per percent: the profile is scaled
        # until the model's amplitude is the data's, and the phase read at that scale.
        scales = RIPPLE_SCALES
        K = k[None, :] * scales[:, None]
        if state is None:
            states = None
        else:  # the carried state, its static part moved to each scaled profile's equilibrium
            x0 = x_local[0]
            base = simulation.static_state(k, x0, self.cfg)[0]
            states = np.repeat(state[None], scales.size, axis=0)
            for i, kk in enumerate(K):
                states[i, 0] += simulation.static_state(kk, x0, self.cfg)[0] - base
        acc = simulation.simulate_batch(K, x_local, self.cfg, states)[0]
        ph = np.exp(-2j * np.pi * x_local[1:] / Ls) * mask
        zm = np.sum((acc - np.mean(acc, axis=1, keepdims=True)) * ph[None, :], axis=1)
        zd = np.sum((target - np.sum(target * mask) / max(mask.sum(), 1.0)) * ph)
        if np.any(np.abs(zm) == 0) or abs(zd) == 0:
            return 0.0
        amp = np.log(np.abs(zm))
        angle = np.unwrap(np.angle(zm))
        # how far the grid read here moves per unit of ln level (m): what a level error costs it
        self._grid_level_slope = float(abs(angle[-1] - angle[0]) / math.log(scales[-1] / scales[0])
                                       * Ls / (2 * np.pi))
        if np.all(np.diff(amp) > 0):  # the amplitude rises with the level: read the phase where it meets the data's
            at = float(np.clip(np.log(abs(zd)), amp[0], amp[-1]))
            model_angle = float(np.interp(at, amp, angle))
        else:
            model_angle = float(angle[int(np.flatnonzero(scales == 1.0)[0])])
        return float(-((np.angle(zd) - model_angle + np.pi) % (2 * np.pi) - np.pi) * Ls / (2 * np.pi))

    def _carry(self, state: np.ndarray, sp: PhaseSpec) -> None:
        ph = self.cfg.phases
        self._state = simulation.shift_state(state, ph.kept, self.cfg)
        self._state_j = sp.j_win1 - 1
        self._state_s0 = sp.s0 + ph.kept


def _local(sp: PhaseSpec, meas: Measurements) -> PhaseSpec:
    b = meas.j_base
    return PhaseSpec(sp.index, sp.s0, sp.j_win0 - b, sp.j_win1 - b, sp.j_obj1 - b)


def longest_run(flags: np.ndarray) -> int:
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best
