"""The phase-start correction of the vehicle's state (inference/initial_state.py)."""

import copy

import numpy as np
import pytest
from helpers import dip_profile, fast_config, make_bag

from tsma_ros.inference import initial_state, metrics
from tsma_ros.inference.phases import PhaseStepper, first_sleeper, spec
from tsma_ros.io import bag_reader, measurements
from tsma_ros.model import simulation


def _error(n: int = len(initial_state.MODES)) -> np.ndarray:
    # the size of what a template fit on wandering track carries over (docs/method.md): tens of
    # micrometres and about a millimetre per second on bogie and wheelset
    return np.array([30e-6, 1.0e-3, 5e-6, 1.5e-3])[:n]


def test_a_wrong_start_state_is_recovered_exactly(cfg):
    """The coupled model is linear in its initial state: the correction undoes a known error."""
    prof = dip_profile(n=60, centre=30.0)
    v = 120 / 3.6
    x = 10.0 + v * 1e-3 * np.arange(300)
    # a state in motion: 0.2 s of the drive over the dip's flank
    lead = simulation.simulate(prof.stiffness, 6.0 + v * 1e-3 * np.arange(121), cfg)
    true_state = lead.state
    measured = simulation.simulate(prof.stiffness, x, cfg, true_state).bogie_acc
    carried = initial_state.perturbed(true_state, _error())
    w = np.ones(x.size - 1)

    def run(states):
        K = np.repeat(prof.stiffness[None, :], states.shape[0], axis=0)
        return simulation.simulate_batch(K, x, cfg, states)[0]

    acc0, G = initial_state.response(run, carried, w)
    r = acc0 - measured
    delta = initial_state.correction(G, r)
    assert delta == pytest.approx(-_error(), rel=1e-4, abs=1e-9)
    fixed = simulation.simulate(prof.stiffness, x, cfg, initial_state.perturbed(carried, delta)).bogie_acc
    assert np.max(np.abs(fixed - measured)) < 1e-6 * np.max(np.abs(measured))
    assert np.max(np.abs(r)) > 0.05 * np.max(np.abs(measured))  # the error was not negligible


def test_the_basis_projects_out_every_state_error(cfg):
    G = np.random.default_rng(0).normal(size=(200, 4)) * np.array([1e3, 1.0, 1e4, 10.0])
    Q = initial_state.basis(G)
    R = (G @ np.array([1.0, -2.0, 0.5, 3.0]))[None, :]
    assert np.max(np.abs(initial_state.project_out(R, Q))) < 1e-9 * np.max(np.abs(R))
    assert Q.shape == (200, 4) and np.allclose(Q.T @ Q, np.eye(4))


@pytest.fixture(scope="module")
def carried_error(tmp_path_factory):
    """Phase 1 of a dip, started from phase 0's carried state with a bogie and wheelset error."""
    d = tmp_path_factory.mktemp("carried")
    # a matched model: this tests the correction, not the model (the drive's own state is compared)
    prof, drive = make_bag(d / "bag", dip_profile(n=100, centre=52.0), noise=0.01, fidelity="inference")
    meas = measurements.to_grid(measurements.samples_from_bag(bag_reader.read_bag(d / "bag"), "/bogie/imu",
                                                              "/odom"), 1e-3)
    # every simulation on the model itself (no cheaper linearisation): the search then lands on the
    # same fit each time, and the test is of the correction alone (with linearisation_substeps 1 the
    # corrected phase ends 3.16 noise floors above, not below 3)
    cfg = fast_config(population=40, integrator={"linearisation_substeps": 0})
    st = PhaseStepper(cfg, seed=0)
    s_first = first_sleeper(meas.chainage[0], cfg)
    assert st.run(spec(0, s_first, meas.chainage, cfg), meas).status == "inferred"
    trusted = copy.deepcopy(st)
    st._state = initial_state.perturbed(st._state, _error())
    # as if phase 0 had not fitted its data to the noise: its state is then open to correction
    st._fitted_to_noise = False
    out = {}
    for on in (True, False):
        s = copy.deepcopy(st)
        s.cfg = cfg.replace(phases={"state_correction": on})
        r = s.run(spec(1, s_first, meas.chainage, cfg), meas)
        assert r.status == "inferred"
        kt = np.interp(r.chainage, prof.chainage, prof.stiffness)
        # what is carried on: the bogie and wheelset displacements against the drive's own
        carried_err = np.abs(s._state[0, 1:3] - drive.displacements[s._state_j, 1:3])
        out[on] = (metrics.relative_rms(kt, r.stiffness), r.objective / r.noise_floor, r.reason, carried_err)
    r = trusted.run(spec(1, s_first, meas.chainage, cfg), meas)
    out["trusted"] = r.reason
    return out


def test_the_correction_keeps_a_carried_error_out_of_the_stiffness(carried_error):
    (err_on, obj_on, reason, state_on), (_, obj_off, _, state_off) = carried_error[True], carried_error[False]
    assert "start state corrected" in reason
    assert obj_on < 3.0  # fitted to the noise
    assert obj_off > 10.0 * obj_on
    assert err_on < 0.01
    # the bogie arrives where the drive had it; the wheelset sits on the rail, whose deflection
    # also carries the inferred level's own error (under 10 um here, with or without the
    # correction: it is the level, not the state, that decides it)
    assert state_on[0] < 0.3 * state_off[0]
    assert state_on[1] < 15e-6


def test_a_state_carried_from_a_fit_to_the_noise_is_trusted(carried_error):
    assert "start state corrected" not in carried_error["trusted"]
