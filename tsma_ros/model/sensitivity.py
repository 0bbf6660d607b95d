"""A run's derivatives in its local parameters, each column run only where its parameter acts.

A sleeper's support, or the rail's level at one node, moves the vehicle only while the wheels are
near it: the rail spreads a wheel load over about +-3 sleepers, and once the wheels have left a
parameter by DECAY_M the track under them has settled and the vehicle goes on as its own free
response. So a column of the Jacobian (the acceleration's derivative in one parameter) is run by
finite differences only from the base run's checkpoint before the wheels first feel its parameter
until DECAY_M after they have left it, on a beam of the rail within SUB_BEAM_M of the wheels (the
rest of the rail is at rest for the difference), and continued beyond as the vehicle's free
response from its state difference there. Before the checkpoint the column is zero.

It serves the track map's joint solve (trackmap/joint.py: a pass's segments). Every shortcut is
tested against the brute-force derivative (test_joint.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..config import Config
from . import kernel, simulation

FELT_SLEEPERS = 5  # the rail spreads a wheel load over +-3 sleepers: a sleeper is felt from 5 before
# m after the wheels leave a parameter: the track has settled, and the vehicle goes on as its free
# response (4 m gave the same columns to 0.02 %, at 110 and 130 km/h)
DECAY_M = 2.0
CHECKPOINT_M = 1.0  # m of travel between the base run's saved states (a column starts at one)
SUB_BEAM_M = 6.0  # m of rail kept beyond the wheels for a column's run (END_M of issue 25)


@dataclass(frozen=True)
class Local:
    """One parameter of the run: ``kind`` "k" scales the support of the beam's sleepers ``index``
    by exp(step) (one ln k), "r" raises the level at its points ``index`` by step (m); it is felt
    while the leading wheelset is between ``first`` and ``last`` (model-frame positions, m)."""

    kind: str
    index: tuple[int, ...]
    first: float
    last: float


def behind_of(cfg: Config) -> float:
    """How far the rearmost wheelset runs behind the leading one (m)."""
    return cfg.vehicle.wheelbase if cfg.vehicle.model == "bogie" else 0.0


def sleeper_local(sleepers: tuple[int, ...], cfg: Config) -> Local:
    """The ln k of the beam's ``sleepers`` (together), felt FELT_SLEEPERS before the first."""
    Ls = cfg.track.sleeper_spacing
    reach = FELT_SLEEPERS * Ls
    return Local("k", tuple(int(i) for i in sleepers), min(sleepers) * Ls - reach, max(sleepers) * Ls + reach)


def level_local(point: int, position: float, step: float) -> Local:
    """The level at one point (a hat one node wide on each side), felt one node before it."""
    return Local("r", (int(point),), position - step, position + step)


def sub_state(state: np.ndarray, i0: int, i1: int, n_b: int, cfg: Config) -> np.ndarray:
    """The state of the beam's sleepers i0..i1 alone: the vehicle's DOFs, the rail's nodes over
    them, their sleepers (two-layer)."""
    nv = simulation.vehicle_dofs(cfg.vehicle)
    m = cfg.track.elements_per_bay
    nt = 2 * ((n_b - 1) * m + 1)
    parts = [state[..., :nv], state[..., nv + 2 * i0 * m : nv + 2 * (i1 * m + 1)]]
    if cfg.track.model == "two_layer":
        parts.append(state[..., nv + nt + i0 : nv + nt + i1 + 1])
    return np.ascontiguousarray(np.concatenate(parts, axis=-1))


def _unit_states(st0: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """st0 and st0 with a unit displacement and velocity of each vehicle DOF in turn (P, 3, n),
    the units, and the (row, DOF) of each."""
    nv = simulation.vehicle_dofs(cfg.vehicle)
    modes = tuple((row, dof) for dof in range(nv) for row in (0, 1))
    unit = np.array([1e-5 if row == 0 else 1e-4 for row, _ in modes])
    starts = [np.array(st0, dtype=float, copy=True)]
    for u, (row, dof) in zip(unit, modes, strict=True):
        s = np.array(st0, dtype=float, copy=True)
        s[row, dof] += u
        starts.append(s)
    return np.stack(starts), unit, np.array([m[0] for m in modes]), np.array([m[1] for m in modes])


def free_response(k: np.ndarray, x: np.ndarray, cfg: Config, st0: np.ndarray,
                  level: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vehicle's free response from a unit displacement and velocity of each of its DOFs
    (T, as rows): what a column continues as beyond its horizon; and the rows and DOFs of it."""
    S, unit, rows, dofs = _unit_states(st0, cfg)
    free = simulation.simulate_batch(np.repeat(k[None, :], S.shape[0], axis=0), x, cfg, S, level)[0]
    return (free[1:] - free[:1]) / unit[:, None], rows, dofs


def free_chain(k: np.ndarray, x: np.ndarray, cfg: Config, st0: np.ndarray,
               level: tuple[np.ndarray, np.ndarray] | None, n_ck: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """free_response over x, and its state (the vehicle's DOFs, displacement and velocity) after
    each n_ck samples: Phi^m (nd, nd), m = 0.. (the state's own transition, on a settled track)."""
    S, unit, rows, dofs = _unit_states(st0, cfg)
    K = np.repeat(k[None, :], S.shape[0], axis=0)
    T = x.size - 1
    acc = np.zeros((S.shape[0], T))
    powers = [np.eye(unit.size)]
    for a in range(0, T, n_ck):
        b = min(a + n_ck, T)
        out, S = simulation.simulate_batch(K, x[a : b + 1], cfg, S, level)
        acc[:, a:b] = out
        if b - a == n_ck:
            powers.append(((S[1:, rows, dofs] - S[:1, rows, dofs]) / unit[:, None]).T)
    return (acc[1:] - acc[:1]) / unit[:, None], rows, dofs, powers


def jacobian(k: np.ndarray, x: np.ndarray, cfg: Config, st0: np.ndarray,
             level: tuple[np.ndarray, np.ndarray] | None, params: list[Local], steps: dict[str, float],
             start: Callable[[np.ndarray, np.ndarray | None], np.ndarray] | None = None,
             base: tuple[np.ndarray, dict[int, np.ndarray], int] | None = None,
             handover_m: float | None = None) -> tuple:
    """The acceleration (T,) of profile k from state st0 over positions x[0..T] on ``level``
    (points, heights; None: smooth, and no "r" parameters), and its derivatives (T, len(params))
    in each parameter, by finite differences of ``steps[kind]``, as a sparse matrix (CSC: a column
    is non-zero only from where its parameter is first felt); and the simulations run.

    ``start(K, Y)`` is the state a column's candidate starts from when it starts at the run's first
    sample (a static start depends on the parameter); None: st0 for every one (a carried state).
    ``base`` is a base run already made (acc, the states at its checkpoints, their spacing in
    samples), from ``checkpoints``.

    ``handover_m``: each column's tail runs only to the next of the points every ``handover_m``
    of travel, where its vehicle state is handed over to a chain (``Chain``, returned fourth): the
    tails of every column continue from there as one state carried along the run. The normal
    equations then stay banded along the track (the map's sparse solve, trackmap/joint.py).
    Without it, each tail runs to the end of the run."""
    from scipy import sparse

    T = x.size - 1
    sims = 0
    Ls = cfg.track.sleeper_spacing
    behind = behind_of(cfg)
    if base is None:
        base = checkpoints(k, x, cfg, st0, level)
        sims += len(base[1])
    acc0, states, n_ck = base
    cks = sorted(a for a in states if a < T)
    first_row = np.zeros(len(params), dtype=np.int64)  # column c is vals[c] over rows first_row[c]..
    vals: list[np.ndarray] = [np.zeros(0)] * len(params)

    def start_index(pos: float) -> int:
        j = int(np.searchsorted(x, pos, side="right")) - 1
        return max(min((j // n_ck) * n_ck, cks[-1]), 0)

    def end_index(pos: float) -> int:
        return min(int(np.searchsorted(x, pos + behind + DECAY_M)) + 1, T)

    # the columns in batches that fill the kernel's wide groups (one lane is the reference run),
    # each from the checkpoint before its first column is felt: a column started up to a metre or
    # two early costs less than a group's lanes left empty (19 columns a metre in 32 lanes)
    starts = [start_index(p.first) for p in params]
    by_start = sorted(range(len(params)), key=lambda c: (starts[c], params[c].first))
    groups: dict[int, list[int]] = {}
    fill = kernel.WIDE - 1
    for i in range(0, len(by_start), fill):
        cs = by_start[i : i + fill]
        groups.setdefault(starts[cs[0]], []).extend(cs)
    free = rows_t = dofs_t = None
    chain = None
    if handover_m is not None:
        n_z = max(int(round(handover_m / CHECKPOINT_M)), 1) * n_ck
        chain = Chain(n_z, [])
    n_b = k.size
    ix, iy = level if level is not None else (np.zeros(0), np.zeros(0))
    for a, cs in sorted(groups.items()):
        b = max(end_index(params[c].last) for c in cs)
        b = min(-(-b // n_ck) * n_ck, T)  # on a checkpoint, whose base state is saved
        if b <= a:
            continue
        P = len(cs)
        K = np.repeat(k[None, :], P, axis=0)
        Y = np.repeat(iy[None, :], P, axis=0)
        for j, c in enumerate(cs):
            p = params[c]
            if p.kind == "k":
                K[j, list(p.index)] *= math.exp(steps["k"])
            else:
                Y[j, list(p.index)] += steps["r"]
        lv = (ix, Y) if level is not None else None
        if a == 0:
            sts = (np.stack([start(K[j], Y[j] if level is not None else None) for j in range(P)])
                   if start is not None else st0)
            acc, fin = simulation.simulate_batch(K, x[: b + 1], cfg, sts, lv)
            ref, ref_state = acc0[:b], states.get(b)
        else:
            # on a beam of its own: the rail within SUB_BEAM_M of the wheels while the column runs
            # (the rest of the rail is at rest for it), with the unperturbed run as its reference
            i0 = max(int(math.floor((x[a] - behind - SUB_BEAM_M) / Ls)), 0)
            i1 = min(int(math.ceil((x[b] + SUB_BEAM_M) / Ls)), n_b - 1)
            sub = sub_state(states[a], i0, i1, n_b, cfg)
            Ks = np.concatenate([k[None, i0 : i1 + 1], K[:, i0 : i1 + 1]])
            Ys = np.concatenate([iy[None, :], Y])
            lv_s = (ix - i0 * Ls, Ys) if level is not None else None
            acc_s, fin = simulation.simulate_batch(Ks, x[a : b + 1] - i0 * Ls, cfg, sub, lv_s)
            ref, ref_state, acc, fin = acc_s[0], fin[0], acc_s[1:], fin[1:]
            sims += 1
        sims += P
        tail = b < T and ref_state is not None
        if tail and free is None:
            if chain is None:
                free, rows_t, dofs_t = free_response(k, x, cfg, st0, level)
            else:
                free, rows_t, dofs_t, chain.powers = free_chain(k, x[: min(chain.spacing, T) + 1], cfg, st0, level,
                                                                n_ck)
                chain.f, chain.rows, chain.dofs = free, rows_t, dofs_t
            sims += free.shape[0] + 1
        for j, c in enumerate(cs):
            step = steps[params[c].kind]
            first_row[c] = a
            head = (acc[j] - ref) / step
            if not tail:
                vals[c] = head
                continue
            du = (fin[j, rows_t, dofs_t] - ref_state[rows_t, dofs_t]) / step
            h = T if chain is None else -(-b // chain.spacing) * chain.spacing  # the next handover point
            if h >= T:
                vals[c] = np.concatenate([head, du @ free[:, : T - b]])
                continue
            vals[c] = np.concatenate([head, du @ free[:, : h - b]])
            chain.handovers.append((c, h // chain.spacing, chain.power((h - b) // n_ck) @ du))
    lengths = np.array([v.size for v in vals], dtype=np.int64)
    indptr = np.concatenate([[0], np.cumsum(lengths)])
    rows = (np.concatenate([f + np.arange(n) for f, n in zip(first_row, lengths, strict=True)])
            if params else np.zeros(0, dtype=np.int64))
    J = sparse.csc_matrix((np.concatenate(vals) if params else np.zeros(0), rows, indptr), shape=(T, len(params)))
    if chain is not None:
        chain.T = T
        return acc0, J, sims, chain
    return acc0, J, sims


@dataclass
class Chain:
    """The columns' tails as one vehicle state carried along the run: z_i at the handover points
    i * spacing (samples), z_i = Phi z_(i-1) + the state differences of the columns handed over at
    i (per unit of their parameter), and the acceleration over the samples from point i to the
    next is z_i applied to f (nd, spacing). A linear chain: in the normal equations it is a banded
    block beside the parameters it came from, where the tails themselves coupled every parameter
    with every later one."""

    spacing: int  # samples between handover points
    handovers: list  # (column, point index, state difference (nd,))
    f: np.ndarray | None = None  # (nd, spacing) the free response from a unit of each state
    powers: list | None = None  # Phi^m over m checkpoints, m = 0..spacing / checkpoint
    T: int = 0
    rows: np.ndarray | None = None  # the state's (row, DOF) of each of its nd entries
    dofs: np.ndarray | None = None

    def power(self, m: int) -> np.ndarray:
        return self.powers[m]

    @property
    def phi(self) -> np.ndarray:
        return self.powers[-1]

    @property
    def points(self) -> int:
        """The handover points 0..points-1 cover the run (point 0, its start, gets none)."""
        return -(-self.T // self.spacing)

    def expand(self, J: np.ndarray, weight: np.ndarray | float = 1.0) -> np.ndarray:
        """The columns with their tails carried along the chain: the dense Jacobian it stands for
        (J's rows weighted by ``weight``)."""
        out = J.toarray() if hasattr(J, "toarray") else np.array(J, dtype=float, copy=True)
        wt = np.broadcast_to(np.asarray(weight, dtype=float), (self.T,))
        sp, T = self.spacing, self.T
        for c, i, du in self.handovers:
            z = du
            for p in range(i, self.points):
                t = np.arange(p * sp, min((p + 1) * sp, T))
                out[t, c] += wt[t] * (z @ self.f[:, t - p * sp])
                z = self.phi @ z
        return out


def checkpoints(k: np.ndarray, x: np.ndarray, cfg: Config, st0: np.ndarray,
                level: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, dict[int, np.ndarray], int]:
    """The base run of profile k, its state saved every CHECKPOINT_M of travel: (acc (T,), the
    state at each checkpoint's first sample, the checkpoints' spacing in samples)."""
    T = x.size - 1
    n_ck = max(int(round(CHECKPOINT_M / max(abs(float(x[-1] - x[0])) / T, 1e-9))), 1)
    states: dict[int, np.ndarray] = {}
    acc = np.zeros(T)
    st = st0
    for a in range(0, T, n_ck):
        b = min(a + n_ck, T)
        states[a] = st
        out, fin = simulation.simulate_batch(k[None, :], x[a : b + 1], cfg, st, level)
        acc[a:b] = out[0]
        st = fin[0]
    states[T] = st
    return acc, states, n_ck
