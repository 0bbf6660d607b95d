"""Coupled vehicle-track interaction (Section 2.3): the Python face of the compiled kernel.

Positions are those of the leading (measuring) wheelset, local to the modelled beam (0 at its first
sleeper) and given per time step, so the vehicle can be driven by any position-time history;
``constant_speed_positions`` makes the constant-speed one the paper uses. A bogie's trailing
wheelset runs ``vehicle.wheelbase`` behind.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from ..config import Config, Track, Vehicle
from . import kernel, rail, vehicle


class SimulationError(RuntimeError):
    """The simulation was asked for something outside the model (vehicle off the beam, bad k)."""


class WorkMeter:
    """The model steps run so far, one per candidate per step (a batch of P over T samples at
    s steps a sample is P T s): the unit in which a phase's work is budgeted (phases.work_budget),
    the same on any machine, so that the train's plan and an offline replay's are one plan."""

    def __init__(self) -> None:
        self.steps = 0


WORK = WorkMeter()


@lru_cache(maxsize=32)
def _vehicle(v: Vehicle) -> vehicle.VehicleModel:
    vm = vehicle.model(v)
    for arr in (vm.M, vm.K, vm.C, vm.F, vm.wheels, vm.offsets, vm.wheel_loads, vm.sensor):
        arr.setflags(write=False)
    return vm


def vehicle_dofs(v: Vehicle) -> int:
    return _vehicle(v).nv


def _veh_args(v: Vehicle) -> tuple:
    vm = _vehicle(v)
    return vm.M, vm.K, vm.C, vm.F, vm.wheels.astype(np.int64), vm.offsets


@lru_cache(maxsize=32)
def _bands(track: Track, n_sleepers: int) -> tuple[np.ndarray, np.ndarray]:
    Kb, Mb = rail.beam_bands(track, n_sleepers)
    Kb.setflags(write=False)
    Mb.setflags(write=False)
    return Kb, Mb


def n_dofs(n_sleepers: int, cfg: Config) -> int:
    """State size: the vehicle's DOFs, the rail's (w, r per node), on a two-layer track one per sleeper."""
    sleepers = n_sleepers if cfg.track.model == "two_layer" else 0
    return vehicle_dofs(cfg.vehicle) + 2 * rail.n_nodes(cfg.track, n_sleepers) + sleepers


def rail_dofs_per_sleeper(track: Track) -> int:
    """How far the rail's DOFs shift when the model moves on by one sleeper."""
    return 2 * track.elements_per_bay


def shift_state(state: np.ndarray, sleepers: int, cfg: Config) -> np.ndarray:
    """The state of a model moved on by ``sleepers``: the vehicle's DOFs kept, the rail's and the
    sleepers' moved back, the rail entering ahead at rest (zeros)."""
    nv = vehicle_dofs(cfg.vehicle)
    n = state.shape[-1]
    ns = 0
    if cfg.track.model == "two_layer":
        # n = nv + 2 ((N - 1) m + 1) + N
        ns = (n - nv - 2 + 2 * cfg.track.elements_per_bay) // (2 * cfg.track.elements_per_bay + 1)
    nt = n - nv - ns
    out = np.zeros_like(state)
    out[..., :nv] = state[..., :nv]
    moved = sleepers * rail_dofs_per_sleeper(cfg.track)
    out[..., nv : nv + nt - moved] = state[..., nv + moved : nv + nt]
    if ns:
        out[..., nv + nt : n - sleepers] = state[..., nv + nt + sleepers :]
    return out


def _layers(track: Track) -> tuple[float, float, float]:
    """(pad stiffness, pad damping, sleeper mass) as the kernel takes them; kp = 0 is one layer."""
    if track.model != "two_layer":
        return 0.0, 0.0, 0.0
    return float(track.pad_stiffness), float(track.pad_damping), float(track.sleeper_mass)


# A support can be no stiffer than its pad: a global k at or above it has no substructure. The
# solvers' candidates may step there (a CE sample, a Gauss-Newton trial); they are evaluated at
# this fraction of the pad (a substructure 99 times the pad's), which the fit then leaves.
MAX_SERIES_FRACTION = 0.99


def substructure(k: np.ndarray, track: Track) -> np.ndarray:
    """The substructure stiffness under each sleeper whose series with the pad is the global k:
    1 / kb = 1 / k - 1 / kp (k itself on a single-layer track)."""
    k = np.asarray(k, dtype=float)
    if track.model != "two_layer":
        return k
    return rail.substructure_of(np.minimum(k, MAX_SERIES_FRACTION * track.pad_stiffness), track.pad_stiffness)


def _mesh(track: Track) -> tuple[float, int, float]:
    """(element length, elements per bay, load-point flexibility scale Le^3 / (3 EI) or 0)."""
    Le = track.element_length
    cflex = Le**3 / (3.0 * track.EI) if track.load_point_flexibility else 0.0
    return Le, track.elements_per_bay, cflex


def _scheme(cfg: Config) -> tuple[float, int, int, float]:
    it = cfg.integrator
    return it.dt, it.substeps, kernel.NEWMARK if it.scheme == "newmark" else kernel.WILSON, it.theta


def constant_speed_positions(x0: float, speed: float, n_steps: int, dt: float) -> np.ndarray:
    """Positions at steps 0..n_steps for a vehicle at constant speed."""
    return x0 + speed * dt * np.arange(n_steps + 1)


def _check(k: np.ndarray, x: np.ndarray, n_sleepers: int, cfg: Config) -> None:
    Ls = cfg.track.sleeper_spacing
    if n_sleepers < 2:
        raise SimulationError("the modelled rail needs at least two sleepers")
    if not np.all(np.isfinite(k)) or np.any(k <= 0):
        raise SimulationError("support stiffness must be finite and > 0")
    behind = float(np.max(_vehicle(cfg.vehicle).offsets))
    if x.size < 2 or x.min() - behind < 0 or x.max() > (n_sleepers - 1) * Ls:
        raise SimulationError(
            f"vehicle positions {x.min() - behind:.3f}..{x.max():.3f} m leave the beam "
            f"(0..{(n_sleepers - 1) * Ls:.3f} m)")


_SMOOTH = (np.zeros(0), np.zeros(0))


def _irr(irregularity: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """The rail-top irregularity as the kernel takes it: (positions in the model's frame, level m,
    positive down), or none (smooth rail)."""
    if irregularity is None:
        return _SMOOTH
    ix, iy = irregularity
    return np.ascontiguousarray(ix, dtype=float), np.ascontiguousarray(iy, dtype=float)


def static_state(k: np.ndarray, x0: float, cfg: Config,
                 irregularity: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """State (u, v, a) at rest in static equilibrium with the contact at x0; ``irregularity`` is
    the rail top's level (positions in the model's frame, m positive down)."""
    kb = np.ascontiguousarray(substructure(k, cfg.track), dtype=float)
    Kb, _ = _bands(cfg.track, kb.size)
    vm = _vehicle(cfg.vehicle)
    state = np.zeros((3, n_dofs(kb.size, cfg)))
    state[0] = kernel.static_state(kb, Kb, vm.M, vm.K, vm.F, vm.wheels.astype(np.int64), vm.offsets, vm.wheel_loads,
                                   vm.kH, float(x0), *_mesh(cfg.track), *_irr(irregularity), _layers(cfg.track)[0])
    return state


@dataclass
class Run:
    """One simulated crossing: outputs at steps 1..T and the state after the last step."""

    bogie_acc: np.ndarray  # (T,) downward acceleration at the sensor, m/s^2
    displacements: np.ndarray  # (T, 4) carriage, bogie frame, leading wheelset, rail under it, m
    contact_force: np.ndarray  # (T,) N at the leading wheelset, compression positive
    state: np.ndarray  # (3, n) final u, v, a


def simulate(k: np.ndarray, x: np.ndarray, cfg: Config, state: np.ndarray | None = None,
             irregularity: tuple[np.ndarray, np.ndarray] | None = None) -> Run:
    """Simulate one profile k (N/m per sleeper) over positions x[0..T]; static start if no state;
    the wheels ride on the rail top's ``irregularity`` (model frame, m positive down) if given."""
    k = np.ascontiguousarray(k, dtype=float)
    x = np.ascontiguousarray(x, dtype=float)
    _check(k, x, k.size, cfg)
    Kb, Mb = _bands(cfg.track, k.size)
    st = static_state(k, x[0], cfg, irregularity) if state is None else np.array(state, dtype=float, copy=True)
    T = x.size - 1
    acc = np.zeros(T)
    rec = np.zeros((T, 5))
    c_sup = np.full(k.size, cfg.track.support_damping)
    vm = _vehicle(cfg.vehicle)
    kb = np.ascontiguousarray(substructure(k, cfg.track), dtype=float)
    WORK.steps += T * cfg.integrator.substeps
    kernel.run_one(kb, c_sup, Kb, Mb, *_veh_args(cfg.vehicle), vm.sensor, vm.kH, x, *_mesh(cfg.track),
                   *_irr(irregularity), *_layers(cfg.track), *_scheme(cfg), st, acc, rec)
    return Run(acc, rec[:, :4].copy(), rec[:, 4].copy(), st)


def warm_up(cfg: Config) -> None:
    """Load the compiled kernel (from numba's disk cache) for every signature the phases use, and
    the phase model's beam bands.

    Run once at start-up, so that the first phase is not late: the first call of each signature
    otherwise costs a tenth of a second or more inside that phase.
    """
    k = np.full(cfg.phases.model_sleepers, cfg.ce.D_mean)
    x = constant_speed_positions(10.0, 30.0, 3, cfg.integrator.dt)
    state = static_state(k, x[0], cfg)
    simulate(k, x, cfg)
    simulate(k, x, cfg, state)
    K = np.stack([k, k])
    simulate_batch(K, x, cfg)
    simulate_batch(K, x, cfg, state)
    simulate_batch(K, x, cfg, np.stack([state, state]))


def simulate_batch(
    K: np.ndarray, x: np.ndarray, cfg: Config, states: np.ndarray | None = None,
    irregularity: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate a population of profiles K (P, N) over the same positions.

    ``states`` is (3, n) shared by all, (P, 3, n), or None for static equilibrium of each.
    ``irregularity`` is (positions, level): the level (points,) shared by all, or (P, points), a
    level for each candidate.
    Returns the bogie accelerations (P, T) and the final states (P, 3, n).
    """
    K = np.ascontiguousarray(K, dtype=float)
    x = np.ascontiguousarray(x, dtype=float)
    P, N = K.shape
    _check(K, x, N, cfg)
    Kb, Mb = _bands(cfg.track, N)
    n = n_dofs(N, cfg)
    if states is None:
        st = np.zeros((P, 3, n))
        static = True
    else:
        # order "C": a copy of a broadcast in numpy's default order "K" puts the population axis
        # innermost, which strides every state access of the kernel (and compiles a second signature)
        st = np.array(np.broadcast_to(states, (P, 3, n)), dtype=float, order="C")
        static = False
    acc = np.empty((P, x.size - 1))
    c_sup = np.full(N, cfg.track.support_damping)
    vm = _vehicle(cfg.vehicle)
    Kb_sub = np.ascontiguousarray(substructure(K, cfg.track), dtype=float)
    ix, iy = _irr(irregularity)
    iy = np.ascontiguousarray(np.atleast_2d(iy) if iy.size else np.zeros((1, 0)), dtype=float)
    if iy.shape[0] not in (1, P):
        raise ValueError(f"{iy.shape[0]} rail levels for {P} candidates (give one, or one per candidate)")
    WORK.steps += P * (x.size - 1) * cfg.integrator.substeps
    kernel.run_batch(Kb_sub, c_sup, Kb, Mb, *_veh_args(cfg.vehicle), vm.wheel_loads, vm.sensor, vm.kH, x,
                     *_mesh(cfg.track), ix, iy, *_layers(cfg.track), *_scheme(cfg), st, static, acc,
                     numba.get_num_threads())
    return acc, st
