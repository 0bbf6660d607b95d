"""Plain dense reference of the coupled simulation: the oracle the fast kernel is tested against.

It rebuilds the full coupled stiffness K_g(x) at every step, as the paper describes, and solves the
Wilson-theta step densely with numpy. Slow by design; it shares no solver code with the kernel.
"""

from __future__ import annotations

import numpy as np

from ..config import Config
from . import rail, vehicle


def coupled_matrices(k: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global M, C and the contact-free K of vehicle plus rail."""
    N = k.size
    n = 3 + 2 * N
    M = np.zeros((n, n))
    C = np.zeros((n, n))
    K = np.zeros((n, n))
    M[:3, :3] = vehicle.mass_matrix(cfg.vehicle)
    C[:3, :3] = vehicle.damping_matrix(cfg.vehicle)
    K[:3, :3] = vehicle.stiffness_matrix(cfg.vehicle)
    M[3:, 3:] = rail.beam_mass_dense(cfg.track, N)
    K[3:, 3:] = rail.beam_stiffness_dense(cfg.track, N)
    w = 3 + 2 * np.arange(N)
    K[w, w] += k
    C[w, w] += cfg.track.support_damping
    return M, C, K


def contact_stiffness(x: float, N: int, cfg: Config) -> np.ndarray:
    g = np.zeros(3 + 2 * N)
    g[2] = 1.0
    g[3:] = -rail.contact_vector(x, N, cfg.track.sleeper_spacing)
    return cfg.vehicle.kH * np.outer(g, g)


def static_state(k: np.ndarray, x0: float, cfg: Config) -> np.ndarray:
    _, _, K = coupled_matrices(k, cfg)
    F = np.zeros(K.shape[0])
    F[:3] = vehicle.gravity_load(cfg.vehicle)
    state = np.zeros((3, K.shape[0]))
    state[0] = np.linalg.solve(K + contact_stiffness(x0, k.size, cfg), F)
    return state


def step(state: np.ndarray, x0: float, x1: float, k: np.ndarray, cfg: Config) -> np.ndarray:
    """One Wilson-theta step from positions x0 to x1, rebuilding and solving the full system."""
    dt, th = cfg.integrator.dt, cfg.integrator.theta
    M, C, K = coupled_matrices(k, cfg)
    K = K + contact_stiffness(x0 + th * (x1 - x0), k.size, cfg)
    u, v, a = state
    tdt = th * dt
    F = np.zeros(K.shape[0])
    F[:3] = vehicle.gravity_load(cfg.vehicle)
    Khat = K + 6 / tdt**2 * M + 3 / tdt * C
    Rhat = F + M @ (6 / tdt**2 * u + 6 / tdt * v + 2 * a) + C @ (3 / tdt * u + 2 * v + tdt / 2 * a)
    u_th = np.linalg.solve(Khat, Rhat)
    a_th = 6 / tdt**2 * (u_th - u) - 6 / tdt * v - 2 * a
    a_new = a + (a_th - a) / th
    v_new = v + dt / 2 * (a + a_new)
    u_new = u + dt * v + dt**2 / 6 * (a_new + 2 * a)
    return np.stack([u_new, v_new, a_new])


def simulate(
    k: np.ndarray, x: np.ndarray, cfg: Config, state: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Bogie acceleration at steps 1..T and the final state."""
    st = static_state(k, x[0], cfg) if state is None else np.array(state, dtype=float)
    acc = np.empty(x.size - 1)
    for t in range(x.size - 1):
        st = step(st, x[t], x[t + 1], k, cfg)
        acc[t] = st[2, 1]
    return acc, st
