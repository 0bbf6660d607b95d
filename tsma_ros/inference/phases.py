"""Stepping along the track in phases (Section 3.3), with the state carried between phases.

A thin loop over parts that each have their own module: a phase's geometry and checks
(inference/phase.py), the sleeper grid (grid.py) and its trials (grid_trials.py), the rail's
level (rail_level.py), the phase problem (problem.py) and the solvers (solve_sleepers.py,
solve_template.py), within the phase's work budget (budget.py).

The best fit's state at the last window sample is shifted back by ``kept`` sleepers (the rail
DOFs of model node j+15 become node j; the new nodes ahead start at rest, far from the wheel), so
the next phase starts in dynamic equilibrium. Phase 1, and the first phase after a skipped one,
start from static equilibrium on their candidate profile instead.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np

from ..config import SOLVERS, Config
from ..io.measurements import Measurements
from ..model import simulation
from . import map_check, metrics
from .budget import PhaseBudget
from .grid import SleeperGrid
from .grid_trials import GridTrials
from .level_smoother import LevelSmoother, load_prior
from .map_prior import RunPrior
from .phase import PhaseError, PhaseResult, PhaseSpec, check, first_sleeper, local, spec
from .problem import PhaseProblem
from .rail_level import LevelCheck, RailLevel, found_uneven
from .solve_sleepers import Final, SleepersSolver
from .solve_template import TemplateSolver

__all__ = ["SOLVERS", "PhaseResult", "PhaseSpec", "PhaseStepper", "first_sleeper", "spec"]


@dataclass
class PhaseData:
    """One phase's data in its model frame, and what the stepper starts its fit from."""

    s_model: np.ndarray  # the model's sleepers (global indices)
    x_odo: np.ndarray  # the wheelset's positions as the odometry gives them, m
    target: np.ndarray  # the measured acceleration over the objective
    mask: np.ndarray  # 1 where a sample is valid
    known: np.ndarray  # the known sleepers' stiffness (NaN where none)
    state: np.ndarray | None  # the carried state, or None: static equilibrium
    sigma2: float  # the noise variance
    correct: bool  # the start state is corrected
    kept_samples: int  # the objective's samples over the kept sleepers (the state is carried from the last)


@dataclass
class Attempt:
    """One fit of the phase, on one grid and one rail level."""

    sol: object  # the solver's Solution
    state: np.ndarray | None  # the state it starts from (after its own correction)
    objective: float
    simulations: int
    floor: float  # the objective's noise floor
    level: LevelCheck | None  # what its residual says about the rail's level (None: level off)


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
        self.grid = SleeperGrid(cfg)
        self.grid_trials = GridTrials()  # phases.grid_trial_m: steppers fitted alongside
        self.forced_shift: float | None = None  # a trial's grid, set by the stepper it runs beside
        self.budget: PhaseBudget | None = None  # a trial's: the budget the main fit gave it
        self._template = TemplateSolver(seed)  # the ce and lsq solvers' state along the run
        self._state: np.ndarray | None = None  # (3, n) at grid sample _state_j, for model start _state_s0
        self._state_j = -1
        self._state_s0 = 0
        # the sleepers solver's belief over the sleepers not yet final (the fixed-lag smoother)
        self._sleepers = SleepersSolver()
        # sleepers: also compute each phase's vehicle evidence when the vehicle terms are off (calibration)
        self.collect_vehicle = False
        self.level = RailLevel(cfg)  # the rail's unevenness: the solvers' random input, its level
        # the run's loaded level (geometry), fed every fitted phase's data; None between runs
        self.level_smoother: LevelSmoother | None = None
        self._sigma2: float | None = None  # the last fitted phase's sensor noise variance (tapered)
        self.level_notes: list[str] = []  # what the level's smoother said (replay's summary)
        # sums of ln (and counts of) the fitted phases' level amplitude^2 (run_q): over the run,
        # and over the level smoother's run
        self._lnq_run, self._lnq_level = [0.0, 0], [0.0, 0]
        # the carriage's load the train measured (/vehicle/load; ln of mass / vehicle.mc, its sd):
        # the prior of each level run begun after it came, else the vehicle's own 3 %
        self.measured_load: tuple[float, float] | None = None
        self.map: RunPrior | None = None  # the track map's prior (sleepers solver), in this run's frame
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
        self._sigma2 = None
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
            check(sp, meas, j_state, self.cfg)
            budget = self.budget if self.budget is not None else PhaseBudget.for_phase(
                ph.work_budget, sp.j_obj1 - j_state - 1, self.cfg.integrator.substeps, deadline)
            if self._mapped(sp, meas, j_state):
                # the track map knows this track: the phase is checked against it (its sleepers
                # the map updated by this pass, its changes alerted), not fitted as a new track
                flushed = flushed + self.flush()
                self._map_phase(sp, meas, res)
                res.status = "inferred"
            else:
                before = self.grid_trials.start(self)
                self._fit(sp, meas, j_state, carried, res, budget)
                res.status = "inferred"
                res = self.grid_trials.run(self, before, sp, meas, res, budget)
            if budget.note() and self.budget is None:
                res.reason = "; ".join(x for x in (res.reason, budget.note()) if x)
        except PhaseError as exc:
            res.status, res.reason = "skipped", str(exc)
            self._state = None  # the next phase restarts from static equilibrium
            flushed = flushed + self.flush()
        except Exception as exc:  # a fault must not stop the line: mark it and carry on
            res.status, res.reason = "failed", f"{exc.__class__.__name__}: {exc}".replace("\n", " ")
            self._state = None
            flushed = flushed + self.flush()
        self._level_run(sp, meas, res)
        if len(flushed):  # published with this phase, before its own
            res.chainage = np.concatenate([tr.chainage(flushed.sleeper), res.chainage])
            res.stiffness = np.concatenate([flushed.stiffness, res.stiffness])
            res.stddev = np.concatenate([flushed.stddev, res.stddev])
        res.wall_s = time.perf_counter() - t_start
        return res

    def _level_run(self, sp: PhaseSpec, meas: Measurements, res: PhaseResult) -> None:
        """The run's loaded level (inference/level_smoother.py): each fitted phase's new data fed
        to the run's smoother, its rows that became final given with the phase (and those nearer
        the train, as they stand); a phase not fitted, or a gap in the buffer, ends the level's run,
        its rows final as they stand. Given where the phases find the rail uneven, as before."""
        cfg = self.cfg
        if res.status == "inferred" and self.level.active:
            for acc in (self._lnq_run, self._lnq_level):
                acc[0] += self._phase_lnq()
                acc[1] += 1
        if cfg.geometry.smoother == "phase" or cfg.vehicle.model != "half_bogie" or not self.level.active:
            return
        try:
            self._level_phase(sp, meas, res)
        except Exception as exc:  # the level must not cost the line its stiffness: its run ends, said
            self.level_smoother = None
            res.reason = "; ".join(x for x in (res.reason, f"the level's smoother failed ({exc.__class__.__name__}: "
                                               f"{exc}); its run ends here") if x)

    def _phase_lnq(self) -> float:
        """ln of the rail level's amplitude^2 this phase read (the prior's where it read none)."""
        return math.log(max(self.level.q if self.level.q is not None else self.level.prior_q, 1e-12))

    def run_q(self, level_run: bool = False) -> float | None:
        """The rail level's amplitude^2 (relative to the spectrum's) over the run's fitted phases
        (``level_run``: over the level smoother's run's): their geometric mean. One phase reads it
        from 8 m, and its reading jumps by factors of 1.3-1.8 between phases; the level's smoother,
        which the spectrum's long waves go through, takes the run's (measured over 75 m runs: a
        run begun in motion 0.269 -> 0.231 of the truth's D1 off, 0.158 -> 0.132; begun at rest
        0.099 -> 0.089, 0.061 -> 0.050)."""
        total, n = self._lnq_level if level_run else self._lnq_run
        return math.exp(total / n) if n else None

    def _level_phase(self, sp: PhaseSpec, meas: Measurements, res: PhaseResult) -> None:
        cfg = self.cfg
        if res.status != "inferred":
            self._sigma2 = None
        sm = self.level_smoother
        rows = [np.zeros((0, 3))]
        gap = sm is not None and meas.j_base > sm.fed + 1
        if sm is not None and (self._sigma2 is None or gap):
            rows.append(self.finish_level())
            sm = None
        if self._sigma2 is not None:
            if sm is None:
                sm = self.level_smoother = LevelSmoother(cfg, cfg.geometry.lag_m, **load_prior(self.measured_load))
                self._lnq_level = [self._phase_lnq(), 1]  # this phase's, just read
            n = sp.j_obj1 - meas.j_base
            rows.append(sm.feed(meas.j_base, meas.chainage[:n], meas.speed[:n], meas.acc[:n], meas.valid[:n],
                                meas.dt, math.sqrt(self._sigma2), self.run_q(level_run=True),
                                emit=self.level.uneven))
            self.level_notes += sm.notes
            sm.notes.clear()
        if self.level.uneven:
            res.phase_geometry = res.geometry if res.geometry is not None else np.zeros((0, 3))
            res.geometry = np.concatenate(rows)
            res.geometry_ahead = sm.ahead if sm is not None else None

    def finish_level(self) -> np.ndarray:
        """The level's run ends: its rows not yet final, smoothed over all its data."""
        sm, self.level_smoother = self.level_smoother, None
        if sm is None or not self.level.uneven:  # rail found smooth: no level is wanted, nor said of it
            return np.zeros((0, 3))
        try:
            rows = sm.finish()
        except Exception as exc:  # as in _level_run: said, and the sleepers go on
            self.level_notes.append(f"the level's smoother failed at its run's end ({exc.__class__.__name__}: {exc}): "
                                    "its last rows are not given")
            return np.zeros((0, 3))
        self.level_notes += sm.notes
        return rows

    def _mapped(self, sp: PhaseSpec, meas: Measurements, j_state: int) -> bool:
        return (self.map is not None and self.solver == "sleepers" and self.forced_shift is None
                and self.map.covers(float(meas.chainage[j_state - meas.j_base]),
                                    float(meas.chainage[sp.j_obj1 - 1 - meas.j_base])))

    def _map_phase(self, sp_global: PhaseSpec, meas: Measurements, res: PhaseResult) -> None:
        """The phase checked against the track map (inference/map_check.py)."""
        cfg, ph, tr = self.cfg, self.cfg.phases, self.cfg.track
        sp = local(sp_global, meas)
        kept0 = sp.s0 + ph.known
        chk = map_check.check(self.map, meas, tr.chainage(kept0), tr.chainage(kept0 + ph.kept), sp.j_obj1, cfg)
        self._state = None  # a phase after the map's track starts from rest
        res.chainage = chk.chainage
        res.stiffness = np.exp(chk.ln_k)
        res.stddev = res.stiffness * chk.ln_k_sd
        res.alerts = list(chk.alerts)
        res.objective = res.score = chk.misfit
        res.noise_floor = 1.0
        res.simulations = chk.simulations
        res.fit_t, res.fit_acc = chk.fit_j + meas.j_base, chk.fit_acc
        res.speed = float(np.mean(meas.speed[sp.j_win0 : sp.j_obj1]))
        res.length_m = ph.kept * tr.sleeper_spacing
        res.reason = chk.note
        res.geometry = chk.geometry

    def flush(self) -> Final:
        """The sleepers the smoother still holds, final as they stand (the run breaks or ends)."""
        final = self._sleepers.flush()
        for s, k in zip(final.sleeper, final.stiffness, strict=True):
            self.known[int(s)] = float(k)
        return final

    def _data(self, sp: PhaseSpec, meas: Measurements, j_state: int, carried: bool) -> PhaseData:
        """The phase's data in its model frame (``sp`` and ``j_state`` local to the buffer)."""
        cfg, ph = self.cfg, self.cfg.phases
        s_model = np.arange(sp.s0, sp.s0 + ph.model_sleepers)
        x_odo = meas.chainage[j_state : sp.j_obj1] - cfg.track.chainage(sp.s0)
        target = meas.acc[j_state + 1 : sp.j_obj1]
        mask = meas.valid[j_state + 1 : sp.j_obj1].astype(float)
        known = np.array([self.known.get(int(s), np.nan) for s in s_model[: ph.known]])
        # On uneven rail a phase starts at rest on each candidate support, not from the state the
        # last fit carried: that state's rail sits on the last fit's sleepers, known there to tens of
        # percent, and a fit started from it read them again from the start transient (the next
        # phase's first sleeper came out at 5 % sigma, 150 % off). The bogie's motion at the start is
        # the level's behind the window (its nodes there) and the start-state correction's.
        state = self._state if carried and not self.level.uneven else None
        carried = carried and state is not None
        seen = target[mask > 0]
        # the sensor's noise as it is (the tapered estimate): the level's smoother takes it whichever
        # solver; the CE path's boxcar estimate holds the low band's leakage (metrics.noise_variance)
        tapered = metrics.noise_variance(seen, cfg.integrator.dt)
        sigma2 = tapered if self.solver == "sleepers" else metrics.noise_variance(seen, cfg.integrator.dt, taper=False)
        # a noiseless signal would give sigma ~ 0 and a target no model reaches in floating point
        floor = 1e-8 * float(np.mean(seen**2))
        sigma2 = max(sigma2, floor)
        # The start state is corrected unless it is the one a fit to the noise carried over: then
        # it is as good as the data can tell, and a correction would only take up some of the
        # signal of a change near the window's start (a dip's far flank).
        # On uneven rail a state carried from a fit whose sleepers are known to tens of percent is
        # corrected always: its rail sits on those sleepers, and a fit that trusts it reads them again
        # from the start transient (the next phase's first sleeper came out at 4 % sigma, 120 % off).
        correct = ph.state_correction and not (carried and self._fitted_to_noise and not self.level.uneven)
        self._sigma2 = max(tapered, floor)
        return PhaseData(s_model, x_odo, target, mask, known, state, sigma2, correct, sp.j_win1 - j_state - 1)

    def _fit(self, sp_global: PhaseSpec, meas: Measurements, j_state_global: int, carried: bool,
             res: PhaseResult, budget: PhaseBudget) -> None:
        cfg, ph = self.cfg, self.cfg.phases
        sp, j_state = local(sp_global, meas), j_state_global - meas.j_base
        d = self._data(sp, meas, j_state, carried)
        held = self.grid.held(ph.grid_shift_m)
        # on rail the run has found uneven the grid stays where its estimates (or the odometry) put it
        estimate = ph.sleeper_phase and self.forced_shift is None and not self.level.uneven
        if self.forced_shift is not None:  # a trial: its grid is given
            shift = self.grid.given(sp.s0, self.forced_shift)
        elif estimate:
            raw = self.grid.read(d.x_odo, d.target, d.mask, d.known, d.state, d.s_model, self._sleepers.posterior)
            shift = self.grid.track(sp.s0, raw)
        else:
            shift = held
        rough, q, nu, lin_k = self.level.phase_input(d.x_odo - shift, d.mask, d.sigma2, d.known, d.s_model.size, cfg)
        before = ((copy.deepcopy(self._sleepers), copy.deepcopy(self._template))
                  if estimate or rough is not None else None)
        refits = 0
        while True:
            x_local = d.x_odo - shift
            w0 = simulation.WORK.steps
            rough = self.level.exact(rough, q, lin_k, x_local, d.state, d.mask, d.sigma2, cfg)
            fit = self._attempt(sp, d, x_local, rough, q, nu, lin_k, budget)
            grid_moved, again = False, shift
            if estimate and fit.level is not None and found_uneven(fit.level.q):
                # the fit found the rail uneven (a run's first phase, fitted as on smooth rail):
                # the ripple did not tell the grid, which is held where the odometry puts it, and
                # the phase is refitted
                self.grid.drop_last()
                estimate, grid_moved, again = False, abs(held - shift) > 0, held
            elif estimate:
                # this phase's own estimate again, on its fitted profile: a feature in the window or
                # a level the earlier phases had wrong biases the one made before the fit (the
                # ripple's phase moves with both), and the later phases' grid is the line through these
                raw = shift + self.grid.ripple_offset(fit.sol.k, x_local, d.target, d.mask, fit.state)
                again = self.grid.retrack(sp.s0, raw)
                grid_moved = self.grid.moved(shift, again)
            # A refit at the rail level the fit found is not a refinement: a phase fitted as on
            # smooth rail where the rail is uneven took the level's response for support (measured:
            # 11.5 times the truth on study 4.10's rail once it was left out), so it always runs. A
            # refit on a moved grid (by more than REGRID) runs within the phase's budget.
            level_refit = fit.level is not None and fit.level.refit
            if refits or not (grid_moved or level_refit) or not (level_refit or budget.allows(
                    1.2 * (simulation.WORK.steps - w0), "a refit on the moved grid")):
                break
            self._sleepers, self._template = copy.deepcopy(before[0]), copy.deepcopy(before[1])
            if grid_moved:
                shift = again
            if level_refit:
                rough, lin_k = self.level.refit_input(rough, lin_k, fit.sol.k, q, fit.level.q, d.x_odo - shift, d.mask,
                                                      d.sigma2, cfg)
                q, nu = fit.level.q, fit.level.nu
            refits = 1
        res.grid_shift_m = shift
        if rough is not None:
            fit.sol.notes.append(fit.level.note)
            Ls = cfg.track.sleeper_spacing
            res.geometry = self.level.geometry(rough, fit.level.residual, d.mask, d.sigma2, q, nu, fit.sol.k,
                                               ph.known * Ls, (ph.known + ph.kept) * Ls, cfg.track.chainage(sp.s0))
        if note := self._grid_note(shift, estimate, raw if estimate else 0.0, refits):
            fit.sol.notes.append(note)
        self._publish(sp_global, sp, j_state, meas, d, d.x_odo - shift, fit, res)

    def _attempt(self, sp: PhaseSpec, d: PhaseData, x_local: np.ndarray, rough, q: float, nu: float,
                 lin_k: np.ndarray | None, budget: PhaseBudget) -> Attempt:
        """The phase fitted once on the grid x_local and the rail level (rough, q, nu)."""
        cfg, ph = self.cfg, self.cfg.phases
        pb = PhaseProblem(cfg, self.lin_cfg, d.s_model, d.known, x_local, d.target, d.mask, d.state, d.sigma2,
                          d.correct, d.kept_samples, budget.deadline,
                          self.grid.sd() if ph.sleeper_phase else 0.0,
                          white=None if rough is None else rough.whitening(q, nu))
        sol, state, objective, sims = self._solve(sp, pb)
        level = None
        if rough is not None:  # the amplitude the fitted residual says, carried to the next phase
            level = self.level.check(rough, sol.k, x_local, state, d.target, d.mask, d.sigma2, q, nu, lin_k, cfg)
        return Attempt(sol, state, objective, sims, pb.floor, level)

    def _grid_note(self, shift: float, estimate: bool, raw: float, refits: int) -> str:
        if self.forced_shift is not None:
            return f"sleepers {1e3 * shift:+.0f} mm from where the odometry puts them (a grid trial)"
        if estimate:
            return (f"sleepers {1e3 * shift:+.0f} mm from where the odometry puts them "
                    f"(this phase alone: {1e3 * raw:+.0f} mm{'; refitted on the moved grid' if refits else ''})")
        if self.cfg.phases.sleeper_phase:
            return (f"sleepers {1e3 * shift:+.0f} mm from where the odometry puts them (held: on uneven rail "
                    f"the ripple does not tell the grid)")
        return ""

    def _publish(self, sp_global: PhaseSpec, sp: PhaseSpec, j_state: int, meas: Measurements, d: PhaseData,
                 x_local: np.ndarray, fit: Attempt, res: PhaseResult) -> None:
        """The phase's fit made the run's: its state carried, its sleepers known, its result."""
        cfg, ph, sol = self.cfg, self.cfg.phases, fit.sol
        # a phase fitted to its noise suggests the next may be too: lsq then tries its fast path; and
        # only then is the state it carries trusted without a correction. The sleepers solver fits to
        # its noise, so a misfit above sleepers.trusted_misfit says its state is suspect too.
        trust = cfg.sleepers.trusted_misfit if self.solver == "sleepers" else cfg.ce.retry_factor
        self._fitted_to_noise = fit.objective <= trust * fit.floor
        run = simulation.simulate(sol.k, x_local[: sp.j_win1 - j_state], cfg, fit.state)
        self._carry(run.state, sp_global)
        final = self._remember(sp, d.s_model, sol.k, sol.stddev, sol.final)
        res.chainage = cfg.track.chainage(final.sleeper)
        res.stiffness = final.stiffness
        res.stddev = final.stddev
        res.params = sol.params
        res.score, res.lam_relative = sol.score, sol.lam_relative
        res.objective = fit.objective
        res.generations, res.simulations = sol.iterations, fit.simulations + 1
        res.noise_floor = fit.floor
        res.fit_t = np.arange(j_state + 1, sp.j_win1) + meas.j_base
        res.fit_acc = run.bogie_acc
        res.speed = float(np.mean(meas.speed[j_state : sp.j_obj1]))
        res.length_m = ph.kept * cfg.track.sleeper_spacing
        res.reason = "; ".join(sol.notes)
        res.vehicle_evidence = sol.evidence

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

    def _carry(self, state: np.ndarray, sp: PhaseSpec) -> None:
        ph = self.cfg.phases
        self._state = simulation.shift_state(state, ph.kept, self.cfg)
        self._state_j = sp.j_win1 - 1
        self._state_s0 = sp.s0 + ph.kept
