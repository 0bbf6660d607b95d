"""What one phase may spend on the train: its work in model steps, and its deadline.

A phase is due every 0.245 s at 120 km/h. Its update always runs: one fit of the window's
sleepers or of the template, and on uneven rail the exact responses to the rail's level and the
refit at the level the fit found (without them a phase took the level's response for support:
measured 0.5 to 11 times the truth off). The refinements (a refit on a moved sleeper grid, the grid
trials of a run's first phases) run only where the phase's budget still holds them, and each one
left out is said in phases.csv.

The budget is counted in model steps (model/simulation.WorkMeter: one per candidate per step), as
``phases.work_budget`` runs of the phase's own objective on the inference model: the same plan on
every machine and in every replay, so that an offline replay of a bag gives the profile the train
gave. Live, the phase's deadline (wall time) also holds: a machine slower than the one the budget
was set on gets fewer refinements, never a dropped phase.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from ..model import simulation


@dataclass
class PhaseBudget:
    steps: float  # model steps this phase may run (inf: no limit)
    deadline: float | None = None  # time.perf_counter() by which the phase must be done, live
    start_steps: int = field(default_factory=lambda: simulation.WORK.steps)
    start_s: float = field(default_factory=time.perf_counter)
    skipped: list[str] = field(default_factory=list)

    @classmethod
    def for_phase(cls, runs: float, samples: int, substeps: int, deadline: float | None) -> PhaseBudget:
        """``runs`` runs of ``samples`` on a model of ``substeps`` steps a sample."""
        return cls(runs * samples * substeps, deadline)

    @property
    def spent(self) -> int:
        return simulation.WORK.steps - self.start_steps

    def allows(self, steps: float, what: str) -> bool:
        """Does a step of ``steps`` model steps still fit? If not, it is recorded as skipped. Live,
        its time is estimated at this phase's own rate so far."""
        fits = self.spent + steps <= self.steps
        if fits and self.deadline is not None and self.spent > 0:
            rate = (time.perf_counter() - self.start_s) / self.spent
            fits = time.perf_counter() + rate * steps <= self.deadline
        if not fits:
            self.skipped.append(what)
        return fits

    def note(self) -> str:
        """phases.csv's words for what the budget left out ('' if nothing)."""
        if not self.skipped:
            return ""
        return "not within the phase's budget: " + ", ".join(dict.fromkeys(self.skipped))
