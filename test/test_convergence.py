"""The converged model: mesh and step convergence of the reference, the exact static deflection of a
beam on discrete supports, the inference model against the reference, the kernel against the dense
solve on every mesh."""

import numpy as np
import pytest

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.model import rail, reference, simulation

P = 166.8e3 / 2  # a wheel load, N (half the half-bogie's weight; statics are linear in it)


def _exact_static(k: float, x_load: float, n: int, base) -> float:
    """Rail deflection under a point load at x_load on n discrete springs, solved densely on a mesh
    with a node under the load (Hermite elements are then exact: unloaded spans are cubics)."""
    Ls = base.track.sleeper_spacing
    # enough elements per bay that a node falls on the load
    for m in (1, 2, 4, 8):
        if abs(x_load / (Ls / m) - round(x_load / (Ls / m))) < 1e-12:
            break
    else:
        raise AssertionError("no mesh puts a node under the load")
    cfg = base.replace(track={"elements_per_bay": m, "load_point_flexibility": False})
    K = rail.beam_stiffness_dense(cfg.track, n)
    sup = rail.support_dofs(cfg.track, n)
    K[sup, sup] += k
    f = np.zeros(K.shape[0])
    node = int(round(x_load / cfg.track.element_length))
    f[2 * node] = P
    return float(np.linalg.solve(K, f)[2 * node])


def _model_static(k: float, x_load: float, n: int, cfg) -> float:
    """The model's rail deflection under the wheel: nodal interpolation plus load-point flexibility."""
    K = rail.beam_stiffness_dense(cfg.track, n)
    sup = rail.support_dofs(cfg.track, n)
    K[sup, sup] += k
    N = rail.contact_vector(x_load, n, cfg.track)
    u = np.linalg.solve(K, P * N)
    return float(N @ u + P * rail.load_point_flexibility(x_load, cfg.track))


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("k", [20e6, 60e6, 100e6])
def test_static_deflection_is_exact_at_a_sleeper_and_at_mid_span(m, k):
    base = make_config({"track": {"elements_per_bay": m}})
    n, Ls = 81, base.track.sleeper_spacing
    for x in (40 * Ls, 40.5 * Ls, 40.25 * Ls, 40.125 * Ls):  # over a sleeper, mid-span, inside elements
        assert _model_static(k, x, n, base) == pytest.approx(_exact_static(k, x, n, base), rel=1e-3), (m, k, x / Ls)


@pytest.mark.parametrize("k", [20e6, 60e6, 100e6])
def test_the_rail_deflects_more_between_sleepers_than_over_one(k):
    """The sleeper-passing excitation has the right sign: the paper's one plain Hermite element per
    bay had the rail deflect less at mid-span than over a sleeper."""
    base = make_config()
    n, Ls = 81, base.track.sleeper_spacing
    mid = _exact_static(k, 40.5 * Ls, n, base) - _exact_static(k, 40 * Ls, n, base)
    assert mid > 0
    model = make_config()
    assert _model_static(k, 40.5 * Ls, n, model) - _model_static(k, 40 * Ls, n, model) == pytest.approx(mid, rel=1e-3)
    paper = make_config({"track": {"elements_per_bay": 1, "load_point_flexibility": False}})
    assert _model_static(k, 40.5 * Ls, n, paper) - _model_static(k, 40 * Ls, n, paper) < 0


@pytest.mark.parametrize("k", [20e6, 60e6])
def test_static_deflection_at_a_sleeper_matches_zimmermann(k):
    cfg = make_config()
    n, Ls = 121, cfg.track.sleeper_spacing
    assert _model_static(k, 60 * Ls, n, cfg) == pytest.approx(
        rail.zimmermann_deflection(P, cfg.track.EI, k, Ls), rel=0.01)


def _drive_acc(prof, cfg, m: int, oversample: int, kmh: float = 120.0) -> np.ndarray:
    """Bogie acceleration at 1 kHz of a Newmark run on m elements per bay, oversample steps per ms."""
    c = cfg.replace(track={"elements_per_bay": m}, integrator={"dt": 1e-3 / oversample, "scheme": "newmark"})
    v = kmh / 3.6
    x0, x1 = prof.chainage[15], prof.chainage[-16]
    T = int((x1 - x0) / (v * 1e-3))
    x = simulation.constant_speed_positions(x0, v, T * oversample, 1e-3 / oversample)
    return simulation.simulate(prof.stiffness, x, c).bogie_acc[oversample - 1 :: oversample]


def _rel_rms(a: np.ndarray, ref: np.ndarray) -> float:
    s = slice(100, None)  # past the static start's first 0.1 s
    return float(np.sqrt(np.mean((a[s] - ref[s]) ** 2) / np.mean(ref[s] ** 2)))


@pytest.fixture(scope="module")
def short_field():
    cfg = make_config()
    return cfg, profiles.field_like(cfg.track, length_m=60.0, seed=7)


def test_reference_fidelity_is_converged_in_mesh_and_step(short_field):
    cfg, prof = short_field
    ref = _drive_acc(prof, cfg, synthetic.REFERENCE_ELEMENTS, synthetic.REFERENCE_OVERSAMPLE)
    finer = _drive_acc(prof, cfg, 2 * synthetic.REFERENCE_ELEMENTS, 2 * synthetic.REFERENCE_OVERSAMPLE)
    assert _rel_rms(ref, finer) < 0.005


def test_inference_model_is_within_two_percent_of_the_reference(short_field):
    cfg, prof = short_field
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 0)  # reference fidelity, front end
    matched = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 0, fidelity="inference")
    assert _rel_rms(matched.clean_acc, drive.clean_acc) < 0.02
    paper = cfg.replace(track={"elements_per_bay": 1, "load_point_flexibility": False},
                        integrator={"scheme": "wilson", "substeps": 1})
    off = synthetic.simulate_drive(prof, paper, 120.0, 0.0, 0, fidelity="inference")
    assert _rel_rms(off.clean_acc, drive.clean_acc) > 0.10  # what the paper's model misses


def test_the_front_end_passes_the_band_and_keeps_the_phase():
    fs = 10_000.0
    t = np.arange(0, 1.0, 1 / fs)
    a = np.sin(2 * np.pi * 60 * t) + np.sin(2 * np.pi * 800 * t)
    out = synthetic.front_end(a, fs, 1000.0)
    want = np.sin(2 * np.pi * 60 * t[::10])
    inner = slice(50, -50)
    assert np.max(np.abs(out[inner] - want[inner])) < 0.01  # 60 Hz kept in place, 800 Hz removed


@pytest.mark.parametrize("m", [1, 2, 4])
@pytest.mark.parametrize("scheme, substeps", [("wilson", 1), ("newmark", 1), ("newmark", 2)])
def test_fast_kernel_matches_the_dense_solve_on_every_mesh(m, scheme, substeps):
    cfg = make_config({"track": {"elements_per_bay": m}, "integrator": {"scheme": scheme, "substeps": substeps}})
    n = 24
    k = 60e6 * (1 + 0.3 * np.sin(np.arange(n) / 2.0))
    x = simulation.constant_speed_positions(8 * 0.545 + 0.1, 33.3, 60, cfg.integrator.dt)
    run = simulation.simulate(k, x[:41], cfg)  # a dynamic state, mid-element
    fast = simulation.simulate(k, x[40:42], cfg, run.state).state
    dense = reference.step(run.state, x[40], x[41], k, cfg)
    for r in range(3):
        assert np.max(np.abs(fast[r] - dense[r])) < 1e-8 * np.max(np.abs(dense[r]))
    a_ref, _ = reference.simulate(k, x, cfg)
    assert np.max(np.abs(simulation.simulate(k, x, cfg).bogie_acc - a_ref)) < 1e-7 * np.max(np.abs(a_ref))
    st_fast = simulation.static_state(k, x[0], cfg)[0]
    st_dense = reference.static_state(k, x[0], cfg)[0]
    assert np.max(np.abs(st_fast - st_dense)) < 1e-10 * np.max(np.abs(st_dense))


# the stiffness's accuracy with the grid found: the two-layer track's level is read from a ripple
# half as strong (the sleepers' inertia): measured 4.6 % here (0.2 % at offset 0, 2.5 % at -0.25 m)
# against 0.9 % on the single layer
ACCURACY = {"single_layer": 0.04, "two_layer": 0.05}


@pytest.mark.parametrize("offset, track_model", [(0.0, "two_layer"), (0.12, "two_layer"), (-0.25, "two_layer"),
                                                 (0.12, "single_layer")])
def test_the_sleeper_grid_is_found_from_the_ripple_when_the_odometry_is_off(offset, track_model, tmp_path):
    """The odometer puts the wheelset `offset` m behind where it is (a fraction of a sleeper):
    the phases find the sleepers from the sleeper-passing ripple, and the stiffness stays right."""
    from tsma_ros.replay import replay

    # smooth rail, known smooth: with track.irregularity auto a grid trusted 0.12 m off reads as an
    # uneven rail (its misfit is a level's), and the sleepers then fall back to their prior (7 %
    # off here instead of 75 %): the cost of trusting the odometry is the paper's model's
    # (the phases' profile: the run's solve reads the grid along the whole run, test_run_support.py)
    cfg = make_config({"track": {"model": track_model, "irregularity": "none"}, "sleepers": {"smoother": "phase"}})
    prof = profiles.field_like(cfg.track, length_m=60.0, seed=7)
    drive = synthetic.simulate_drive(prof, cfg, 120.0, 0.02, 11)
    bag = tmp_path / "bag"
    synthetic.write_bag(drive, prof, bag, cfg.integrator.dt, odometry=(offset, 1.0))
    errs = {}
    for on in (True, False):
        out = tmp_path / f"out-{on}"
        replay(bag, out, cfg.replace(phases={"sleeper_phase": on}), solver="sleepers", progress=False)
        d = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
        # found, the model's sleepers are the real ones (the offset is under half a sleeper here);
        # trusted, each sleeper is where the odometry put it, `offset` from the real one
        c_true = d["chainage_m"] + (0.0 if on else offset)
        k_true = np.interp(c_true, prof.chainage, prof.stiffness)
        errs[on] = float(np.sqrt(np.mean((d["stiffness_n_per_m"] / k_true - 1) ** 2)))
        if on:
            import csv

            shifts = [float(r["reason"].split("sleepers ")[1].split(" mm")[0]) / 1e3
                      for r in csv.DictReader(open(out / "phases.csv"))]
            assert np.max(np.abs(np.array(shifts) + offset)) < 0.02  # within 2 cm of the truth
    assert errs[True] < ACCURACY[track_model], errs
    if abs(offset) > 0.1:
        assert errs[False] > 3 * errs[True]  # what trusting the odometry costs


def test_the_sleeper_grid_follows_an_odometer_scale_error_and_one_bad_estimate_does_not_tilt_it():
    """SleeperGrid.track: a 0.3 % scale error drifts the grid by 1.6 mm a sleeper; the track follows the
    drift from four estimates on, and one phase's estimate 100 mm off (a feature in its window)
    among them moves it by under 5 mm."""
    from tsma_ros.inference.grid import SleeperGrid

    cfg = make_config()
    drift = 0.003 * cfg.track.sleeper_spacing  # m per sleeper
    starts = np.arange(0, 15 * 8, 15)  # phase start sleepers, one phase each
    true = -0.10 + drift * starts
    st = SleeperGrid(cfg)
    got = [st.track(float(s), float(t)) for s, t in zip(starts, true, strict=True)]
    # from the fourth phase on, the line (a median of five would lag by two phases, 49 mm)
    assert np.max(np.abs(np.array(got[3:]) - true[3:])) < 1e-3
    bad = SleeperGrid(cfg)
    raw = true.copy()
    raw[3] -= 0.10
    out = [bad.track(float(s), float(t)) for s, t in zip(starts, raw, strict=True)]
    assert abs(out[3] - true[3]) < 5e-3, out[3] - true[3]  # the fourth estimate is the bad one
    assert np.max(np.abs(np.array(out[4:]) - true[4:])) < 5e-3
