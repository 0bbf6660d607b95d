"""The phase's budget: heavy steps run only within it, what is left out is said, and it is the same
plan on any machine (counted in model steps, not seconds)."""

import time

import numpy as np

from tsma_ros.config import make_config
from tsma_ros.inference.budget import PhaseBudget
from tsma_ros.model import simulation


def test_the_work_meter_counts_candidates_steps_and_substeps():
    cfg = make_config()
    k = np.full(cfg.phases.model_sleepers, 60e6)
    x = simulation.constant_speed_positions(10.0, 30.0, 50, cfg.integrator.dt)
    before = simulation.WORK.steps
    simulation.simulate_batch(np.stack([k, k, k]), x, cfg)
    assert simulation.WORK.steps - before == 3 * 50 * cfg.integrator.substeps
    simulation.simulate(k, x, cfg)
    assert simulation.WORK.steps - before == 4 * 50 * cfg.integrator.substeps


def test_a_step_beyond_the_budget_is_left_out_and_said():
    cfg = make_config()
    k = np.full(cfg.phases.model_sleepers, 60e6)
    x = simulation.constant_speed_positions(10.0, 30.0, 100, cfg.integrator.dt)
    b = PhaseBudget.for_phase(3.0, 100, cfg.integrator.substeps, None)
    simulation.simulate_batch(np.stack([k, k]), x, cfg)  # two of the three runs
    assert b.allows(0.5 * 100 * cfg.integrator.substeps, "half a run")
    assert not b.allows(2 * 100 * cfg.integrator.substeps, "the grid trials")
    assert b.note() == "not within the phase's budget: the grid trials"


def test_live_a_deadline_that_has_passed_leaves_out_what_the_work_would_allow():
    cfg = make_config()
    k = np.full(cfg.phases.model_sleepers, 60e6)
    x = simulation.constant_speed_positions(10.0, 30.0, 100, cfg.integrator.dt)
    b = PhaseBudget.for_phase(1e6, 100, cfg.integrator.substeps, time.perf_counter() + 1e-3)
    simulation.simulate(k, x, cfg)
    time.sleep(2e-3)
    assert not b.allows(1, "a refit on the moved grid")
    assert "a refit on the moved grid" in b.note()


def test_a_replay_whose_budget_holds_no_refinement_records_what_it_left_out(tmp_path):
    from helpers import make_bag

    from tsma_ros import profiles
    from tsma_ros.replay import replay

    cfg = make_config({"phases": {"work_budget": 30.0}})
    prof = profiles.field_like(cfg.track, length_m=45.0, seed=7)
    make_bag(tmp_path / "bag", prof, noise=0.03, seed=1)
    s = replay(tmp_path / "bag", tmp_path / "out", cfg, solver="sleepers", progress=False)
    assert s.inferred == s.phases > 0  # every phase still gets its first fit
    rows = (tmp_path / "out" / "phases.csv").read_text()
    assert "not within the phase's budget: the grid trials" in rows
