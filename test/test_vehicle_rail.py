"""Physics of the parts against closed forms: natural frequencies, Zimmermann, Table 3."""

import numpy as np
import pytest

from tsma_ros.model import rail, simulation, vehicle


def test_natural_frequencies_wheelset_held(cfg):
    f = vehicle.natural_frequencies_wheelset_held(cfg.vehicle)
    assert f[0] == pytest.approx(0.834, rel=0.01)
    assert f[1] == pytest.approx(5.25, rel=0.01)


def test_third_mode_on_hertz_spring_over_rigid_rail(cfg):
    f = vehicle.natural_frequencies_rigid_rail(cfg.vehicle)
    assert f[2] == pytest.approx(133.0, rel=0.01)


@pytest.mark.parametrize("k", [1e7, 2e7, 5e7, 1e8])
def test_static_deflection_matches_zimmermann(cfg, k):
    n = 121
    ks = np.full(n, k)
    P = cfg.vehicle.total_mass * 9.81
    state = simulation.static_state(ks, 60 * cfg.track.sleeper_spacing, cfg)
    u_rail = state[0, 3 + rail.support_dofs(cfg.track, n)[60]]  # rail deflection under the load, at a sleeper
    u0 = rail.zimmermann_deflection(P, cfg.track.EI, k, cfg.track.sleeper_spacing)
    assert u_rail == pytest.approx(u0, rel=0.01)
    # the weight passes whole through the Hertzian spring
    assert state[0, 2] - u_rail == pytest.approx(P / cfg.vehicle.kH, rel=1e-9)


def test_static_state_matches_dense_solve(cfg):
    from tsma_ros.model import reference

    k = 60e6 * (1 + 0.3 * np.sin(np.arange(45) / 3.0))
    x0 = 20.3 * cfg.track.sleeper_spacing
    fast = simulation.static_state(k, x0, cfg)[0]
    dense = reference.static_state(k, x0, cfg)[0]
    assert np.max(np.abs(fast - dense)) < 1e-10 * np.max(np.abs(dense))


@pytest.mark.parametrize(
    "k_kn, L_expected, six_L, sleepers",
    [(10_000_000, 0.232, 1.391, 3), (1_000_000, 0.412, 2.473, 5), (100_000, 0.733, 4.399, 8),
     (10_000, 1.303, 7.822, 15)],
)
def test_table3_characteristic_lengths(cfg, k_kn, L_expected, six_L, sleepers):
    assert cfg.track.EI / 1e3 == pytest.approx(13_248, rel=1e-4)
    L = rail.characteristic_length(cfg.track.EI, k_kn * 1e3, cfg.track.sleeper_spacing)
    assert L == pytest.approx(L_expected, abs=0.0015)
    assert 6 * L == pytest.approx(six_L, abs=0.005)
    # Table 3 rounds 6L/Ls inconsistently (8.07 -> 8 but 14.35 -> 15), so allow either neighbour
    assert abs(6 * L / cfg.track.sleeper_spacing - sleepers) < 1.0


def test_beam_element_is_exact_for_a_cantilever(cfg):
    # tip deflection of a cantilever P L^3 / (3 EI): Hermite elements are exact for this
    n = 11
    K = rail.beam_stiffness_dense(cfg.track, n)
    dofs = K.shape[0]
    free = np.arange(2, dofs)
    f = np.zeros(dofs)
    f[-2] = 1000.0
    u = np.linalg.solve(K[np.ix_(free, free)], f[free])
    L = (n - 1) * cfg.track.sleeper_spacing
    assert u[-2] == pytest.approx(1000.0 * L**3 / (3 * cfg.track.EI), rel=1e-10)


def test_band_storage_roundtrip(cfg):
    K, M = rail.beam_bands(cfg.track, 10)
    assert np.allclose(rail.band_to_dense(K), rail.beam_stiffness_dense(cfg.track, 10))
    assert np.allclose(rail.band_to_dense(M), rail.beam_mass_dense(cfg.track, 10))
    # consistent mass sums to the beam's mass (translational DOFs)
    Md = rail.beam_mass_dense(cfg.track, 10)
    w = np.zeros(Md.shape[0])
    w[0::2] = 1.0
    assert w @ Md @ w == pytest.approx(cfg.track.mu * 9 * cfg.track.sleeper_spacing, rel=1e-12)
