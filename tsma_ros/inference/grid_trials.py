"""The grid trials: a run's first phases fitted also on the sleeper grid moved either side.

A phase alone cannot tell a grid read a few millimetres off from a level a little off (the
ripple's phase moves with both, docs/method.md); the run's objective summed over its phases can.
Over a run's first ``phases.grid_trial_phases`` phases the sleepers solver fits each phase also on
the main fit's grid moved by +-``phases.grid_trial_m``, at the main fit's smoothing weight, each
trial a stepper of its own carried alongside; a trial whose summed score is lower by more than one
noise energy takes the main stepper's place. They run within the phase's work budget only.
"""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING

from .budget import PhaseBudget
from .phase import PhaseResult, PhaseSpec

if TYPE_CHECKING:
    from ..io.measurements import Measurements
    from .phases import PhaseStepper


class GridTrials:
    """The trial steppers of a run, each with its grid's offset and summed score, and the main
    stepper's summed score."""

    def __init__(self) -> None:
        self.trials: list[list] = []  # [stepper, grid offset m, summed score]
        self.phases = 0  # the run's phases the trials have run over
        self.score = 0.0  # the main fit's summed score

    def active(self, stepper: PhaseStepper) -> bool:
        ph = stepper.cfg.phases
        return (stepper.solver == "sleepers" and ph.sleeper_phase and ph.grid_trial_m > 0
                and not stepper.level.uneven and stepper.forced_shift is None and self.phases < ph.grid_trial_phases)

    def start(self, stepper: PhaseStepper) -> PhaseStepper | None:
        """The stepper as it is before a run's first phase, for the trials to start from."""
        if not self.active(stepper) or self.trials or self.phases:
            return None
        return copy.deepcopy(stepper)

    def run(self, stepper: PhaseStepper, before: PhaseStepper | None, sp: PhaseSpec, meas: Measurements,
            res: PhaseResult, budget: PhaseBudget) -> PhaseResult:
        """Fit this phase on each trial grid; go on with a trial whose score, summed over the run's
        phases so far, is lower by more than one noise energy. Returns the result to publish."""
        if not self.active(stepper) or not math.isfinite(res.score):
            return res
        ph = stepper.cfg.phases
        if before is not None:
            self.trials = [[copy.deepcopy(before), b, 0.0] for b in (-ph.grid_trial_m, ph.grid_trial_m)]
            self.score = 0.0
        if not budget.allows(1.2 * budget.spent * len(self.trials), "the grid trials"):
            self.trials, self.phases = [], ph.grid_trial_phases  # no room: the main fit stands
            return res
        self.phases += 1
        self.score += res.score
        fixed = stepper.cfg.replace(sleepers={"lambda_min": res.lam_relative, "lambda_max": res.lam_relative,
                                              "lambda_count": 1})
        best = None
        for trial in self.trials:
            st, bias = trial[0], trial[1]
            st.forced_shift = res.grid_shift_m + bias
            st.grid_trials.phases = ph.grid_trial_phases  # a trial runs no trials of its own
            st.budget = PhaseBudget(float("inf"), budget.deadline)  # already paid for
            r = st.run(sp, meas, cfg=fixed, deadline=budget.deadline)
            st.forced_shift, st.budget = None, None
            trial[2] += r.score if r.status == "inferred" and math.isfinite(r.score) else float("inf")
            if trial[2] < self.score - 1.0 and (best is None or trial[2] < best[0][2]):
                best = (trial, r)
        if best is not None:  # go on as the trial: its state, its belief, its grid
            trial, r = best
            st = trial[0]
            st.grid_trials = GridTrials()
            st.grid_trials.phases, st.grid_trials.score = ph.grid_trial_phases, trial[2]
            st.cfg, st.solver, st.collect_vehicle = stepper.cfg, stepper.solver, stepper.collect_vehicle
            stepper.__dict__.update(st.__dict__)
            r.reason += f"; the grid trial {1e3 * trial[1]:+.0f} mm fitted the run so far better"
            return r
        if self.phases >= ph.grid_trial_phases:
            self.trials = []
        return res
