"""The two-layer track (railpad, sleeper mass, substructure) against physics: the static series
stiffness, the sleeper's resonance between a blocked rail and the ballast, the heave modes of a rigid
rail on pads and sleepers, the exact condensation of the sleepers against a dense solve that keeps
them as DOFs, and the layer's effect on the bogie."""

import numpy as np
import pytest

from tsma_ros import profiles, synthetic
from tsma_ros.config import ConfigError, make_config, validate
from tsma_ros.model import rail, reference, simulation

LS = 0.545


def _two(**track):
    return make_config({"track": {"model": "two_layer", **track}})


def test_static_rail_deflection_is_that_of_the_series_stiffness():
    """Statically the pad and the substructure are two springs in series: the rail deflects as on one
    spring of 1 / (1/kp + 1/kb), and each sleeper sits where the pad's force equals the ballast's."""
    cfg = _two()
    n = 61
    k = 60e6 * (1 + 0.3 * np.sin(np.arange(n) / 3.0))  # the global (series) stiffness
    kp = cfg.track.pad_stiffness
    kb = 1 / (1 / k - 1 / kp)
    x0 = 30 * LS + 0.1
    two = simulation.static_state(k, x0, cfg)[0]
    one = simulation.static_state(k, x0, cfg.replace(track={"model": "single_layer"}))[0]
    nv = simulation.vehicle_dofs(cfg.vehicle)
    nr = one.size - nv
    assert np.max(np.abs(two[: nv + nr] - one)) < 1e-12 * np.max(np.abs(one))
    w = two[nv + rail.support_dofs(cfg.track, n)]
    s = two[nv + nr :]
    assert np.allclose(kp * (w - s), kb * s, rtol=1e-10, atol=0)  # pad force = substructure force
    dense = reference.static_state(k, x0, cfg)[0]  # the sleepers kept as DOFs, kb and kp apart
    assert np.max(np.abs(two - dense)) < 1e-10 * np.max(np.abs(dense))


def _free_vibration(cfg, n: int, u_rail: float, u_sleeper: float, omega: float, T: float, dt: float):
    """Displacement of the rail under the wheel over time T from a mode's shape (rail nodes all at
    u_rail, sleepers at u_sleeper, accelerations -omega^2 u), the vehicle on a vanishing contact."""
    c = cfg.replace(vehicle={"kH": 1e-6}, integrator={"dt": dt, "substeps": 1, "scheme": "newmark"})
    nv = simulation.vehicle_dofs(c.vehicle)
    st = np.zeros((3, simulation.n_dofs(n, c)))
    nr = 2 * rail.n_nodes(c.track, n)
    st[0, nv : nv + nr : 2] = u_rail
    st[0, nv + nr :] = u_sleeper
    st[2] = -(omega**2) * st[0]
    steps = int(round(T / dt))
    x = simulation.constant_speed_positions(0.2, 0.01, steps, dt)
    k = np.full(n, 60e6)
    return simulation.simulate(k, x, c, st).displacements[:, 3]


def _frequency(sig: np.ndarray, dt: float) -> float:
    """Frequency of a pure oscillation from the first and last upward zero crossings."""
    up = np.flatnonzero((sig[:-1] < 0) & (sig[1:] >= 0))
    t = (up + sig[up] / (sig[up] - sig[up + 1])) * dt  # interpolated crossings
    return float((up.size - 1) / (t[-1] - t[0]))


def test_sleeper_between_a_blocked_rail_and_the_ballast_rings_at_its_formula():
    """f = sqrt((kp + kb) / ms) / 2 pi once the rail cannot move (here its mass is enormous): the
    sleeper on its pad above and its ballast below."""
    cfg = _two(mu_single=1e12, pad_damping=0.0, support_damping=0.0)
    dt = 1e-5
    n = 3
    kp, ms = cfg.track.pad_stiffness, cfg.track.sleeper_mass
    kb = 1 / (1 / 60e6 - 1 / kp)
    omega = np.sqrt((kp + kb) / ms)
    c = cfg.replace(vehicle={"kH": 1e-6}, integrator={"dt": dt, "substeps": 1, "scheme": "newmark"})
    nv = simulation.vehicle_dofs(c.vehicle)
    st = np.zeros((3, simulation.n_dofs(n, c)))
    st[0, -n:] = 1e-4
    st[2, -n:] = -(omega**2) * 1e-4
    x = simulation.constant_speed_positions(0.2, 0.01, 20000, dt)
    run = simulation.simulate(np.full(n, 60e6), x, c, st)
    s = run.state[0, -n:]
    assert np.all(np.abs(s) <= 1e-4 * (1 + 1e-6))  # undamped: the amplitude stays
    # the state after 20,000 steps is the cosine's phase there, which pins the frequency
    t = 20000 * dt
    # Newmark's period elongation at omega h: (omega h)^2 / 12 relative
    omega_n = omega / (1 + (omega * dt) ** 2 / 12)
    assert s[0] == pytest.approx(1e-4 * np.cos(omega_n * t), abs=2e-7)
    assert np.max(np.abs(run.state[0, nv : nv + 4])) < 1e-9  # the rail did not move


def test_rigid_rail_on_pads_and_sleepers_has_the_two_heave_modes_of_its_formula():
    """A rigid rail of one bay on two sleepers heaves as two masses on two springs: mr = mu Ls on 2 kp
    over 2 ms on 2 kb. Both roots of det(K - w^2 M) = 0 from each mode's shape."""
    cfg = _two(E=2.059e17, pad_damping=0.0, support_damping=0.0)  # a rail a million times stiffer
    kp, ms = cfg.track.pad_stiffness, cfg.track.sleeper_mass
    kb = 1 / (1 / 60e6 - 1 / kp)
    mr = cfg.track.mu * LS
    M = np.diag([mr, 2 * ms])
    K = np.array([[2 * kp, -2 * kp], [-2 * kp, 2 * (kp + kb)]])
    w2, vec = np.linalg.eig(np.linalg.solve(M, K))
    dt = 2e-6
    for i in range(2):
        omega = float(np.sqrt(w2[i].real))
        shape = vec[:, i].real / vec[0, i].real
        sig = _free_vibration(cfg, 2, 1e-5, 1e-5 * shape[1], omega, 40 * 2 * np.pi / omega, dt)
        f = _frequency(sig, dt)
        assert f == pytest.approx(omega / (2 * np.pi), rel=2e-3), (i, f, omega / (2 * np.pi))


@pytest.mark.parametrize("vehicle_model", ["half_bogie", "bogie"])
@pytest.mark.parametrize("m", [1, 2, 4])
def test_kernel_condenses_the_sleepers_exactly(vehicle_model, m):
    """One step and a whole run of the kernel against the dense Newmark solve that keeps the
    sleepers as DOFs, on every mesh; a population in lanes the same."""
    cfg = _two(elements_per_bay=m).replace(vehicle={"model": vehicle_model})
    n = 24
    k = 60e6 * (1 + 0.3 * np.sin(np.arange(n) / 2.0))
    x = simulation.constant_speed_positions(8 * LS + 0.1, 33.3, 60, cfg.integrator.dt)
    run = simulation.simulate(k, x[:41], cfg)
    fast = simulation.simulate(k, x[40:42], cfg, run.state).state
    dense = reference.step(run.state, x[40], x[41], k, cfg)
    for r in range(3):
        assert np.max(np.abs(fast[r] - dense[r])) < 1e-8 * np.max(np.abs(dense[r]))
    a_ref, _ = reference.simulate(k, x, cfg)
    acc, _ = simulation.simulate_batch(np.stack([k] * 9), x, cfg)
    assert np.max(np.abs(acc - a_ref[None, :])) < 1e-7 * np.max(np.abs(a_ref))


def test_moving_the_model_on_shifts_the_sleepers_with_the_rail():
    cfg = _two()
    n = 20
    k = np.linspace(40e6, 80e6, n)
    st = simulation.static_state(k, 12 * LS, cfg)
    moved = simulation.shift_state(st, 3, cfg)
    nv = simulation.vehicle_dofs(cfg.vehicle)
    nr = 2 * rail.n_nodes(cfg.track, n)
    assert np.array_equal(moved[:, :nv], st[:, :nv])
    shift = 3 * 2 * cfg.track.elements_per_bay  # three sleepers of rail DOFs
    assert np.array_equal(moved[:, nv : nv + nr - shift], st[:, nv + shift : nv + nr])
    assert np.array_equal(moved[:, nv + nr : nv + nr + n - 3], st[:, nv + nr + 3 :])
    assert np.all(moved[:, -3:] == 0)


def test_the_sleepers_inertia_changes_the_bogie_response():
    """At 120 km/h the sleeper-passing ripple is at 61 Hz, where a 300 kg sleeper's inertia
    (w^2 ms = 44 MN/m) is of the order of the support itself: the bogie acceleration differs from
    the single spring of the same static stiffness by several percent."""
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=60.0, seed=7)
    two = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 0, fidelity="inference").clean_acc
    one = synthetic.simulate_drive(prof, cfg.replace(track={"model": "single_layer"}), 120.0, 0.0, 0,
                                   fidelity="inference").clean_acc
    s = slice(100, None)
    rel = np.sqrt(np.mean((two[s] - one[s]) ** 2) / np.mean(one[s] ** 2))
    assert 0.03 < rel < 0.5, rel


@pytest.mark.parametrize("key, value", [("pad_stiffness", 0.0), ("pad_stiffness", float("inf")),
                                        ("sleeper_mass", -1.0), ("sleeper_mass", float("nan")),
                                        ("pad_damping", -5.0), ("model", "three_layer")])
def test_a_bad_pad_or_sleeper_is_refused(key, value):
    with pytest.raises(ConfigError, match=f"track.{key}"):
        validate(make_config({"track": {key: value}}))


def test_grid_trials_keep_the_level_at_160_kmh(tmp_path):
    """At 160 km/h on a two-layer track the ripple's first harmonic no longer tells the level, and
    the grid read from its phase set the first phases (and every later one) on a wrong level:
    field-like-7 was 30 % off. Fitted beside grids 5 mm either way over the first phases, the run
    goes on with the one its phases fit best (measured 7.9 %). Since the fit keeps its Jacobian
    while it predicts the steps (issue 32), the run without trials reads 8.3 % and with them 7.2 %:
    the trials must still keep the level, and not make it worse."""
    from tsma_ros.replay import replay

    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=75.0, seed=7)
    drive = synthetic.simulate_drive(prof, cfg, 160.0, 0.03, 1000)
    bag = tmp_path / "bag"
    synthetic.write_bag(drive, prof, bag, cfg.integrator.dt)
    errs = {}
    for trial in (0.0, cfg.phases.grid_trial_m):
        out = tmp_path / f"out-{trial}"
        # the phases' profile, which the trials are for (not the run's solve of it)
        replay(bag, out, cfg.replace(phases={"grid_trial_m": trial}, sleepers={"smoother": "phase"}),
               solver="sleepers", progress=False)
        d = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
        kt = np.interp(d["chainage_m"], prof.chainage, prof.stiffness)
        errs[trial] = float(np.sqrt(np.mean((d["stiffness_n_per_m"] / kt - 1) ** 2)))
    assert errs[cfg.phases.grid_trial_m] < 0.1 and errs[cfg.phases.grid_trial_m] <= errs[0.0] + 0.005, errs


@pytest.mark.parametrize("text", ["track: {pad_stiffness: 0}", "track: {sleeper_mass: .inf}",
                                  "track: {pad_stiffness: -6.0e8}"])
def test_the_command_line_refuses_a_bad_pad_in_one_line(text, tmp_path, capsys):
    from tsma_ros.cli import main

    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text + "\n")
    code = main(["simulate", "--profile", "idealised-140m", "--out", str(tmp_path / "d"), "--config", str(cfg),
                 "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "track." in err[0], err
