"""The vehicle's state at a phase's start, corrected from the measured acceleration.

A later phase starts from the state the previous best fit carried into it (Section 3.3). That fit
is the template's, and on track whose stiffness wanders between the features the template
cannot follow, its carriage, bogie and wheelset arrive with the wrong displacements and
velocities (tens of micrometres, millimetres per second). Their free response then lasts the
whole window (the bogie's modes ring for 0.2-0.5 s), and a template fitted from the wrong state
bends its stiffness to mimic it: on field-like track the true profile scored 500 noise floors
from the carried state, and 1.6 once the state was corrected, against 28 for the wrong change
the fit had chosen.

For a given profile and vehicle path, the coupled model is linear in its initial state, so the
response to a correction of the displacement and velocity of bogie and wheelset is exactly
affine: r(delta) = r0 + G delta. Minimising Eq. 7 over delta in closed form is a variable
projection: the objective of a profile is the part of its residual outside the span of G. G
depends on the profile only weakly, so one G per baseline serves a whole population, and the
winner's own G gives its exact correction. The carriage is left out: its 1 Hz free response
looks like a wide stiffness change within one window (docs/method.md).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..config import Vehicle

# (row of the state, DOF): displacement and velocity of bogie and wheelset (the half-bogie's)
MODES: tuple[tuple[int, int], ...] = tuple((row, dof) for dof in (1, 2) for row in (0, 1))
# the full bogie's: frame bounce and pitch, and both wheelsets
BOGIE_MODES: tuple[tuple[int, int], ...] = tuple((row, dof) for dof in (1, 2, 3, 4) for row in (0, 1))
_NAMES = {"half_bogie": {1: "bogie", 2: "wheelset"},
          "bogie": {1: "frame", 2: "pitch", 3: "leading wheelset", 4: "trailing wheelset"}}
# unit sizes of the columns (m, m/s): the model is linear, these only keep G's columns comparable
_STEP = {0: 1.0e-5, 1: 1.0e-4}


def modes_for(vehicle: Vehicle) -> tuple[tuple[int, int], ...]:
    """The corrected DOFs of a vehicle model: every DOF but the carriage, displacement and velocity."""
    return BOGIE_MODES if vehicle.model == "bogie" else MODES


def describe(delta: np.ndarray, modes: tuple[tuple[int, int], ...] = MODES) -> str:
    """The correction in mm and mm/s (mrad and mrad/s for pitch), for phases.csv."""
    names = _NAMES["bogie" if modes == BOGIE_MODES else "half_bogie"]
    out = []
    for (row, dof), d in zip(modes, delta, strict=True):
        unit = ("mrad" if names[dof] == "pitch" else "mm") + ("/s" if row == 1 else "")
        out.append(f"{names[dof]} {1e3 * d:+.{3 if row == 0 else 2}f} {unit}")
    return ", ".join(out)


def perturbed(state: np.ndarray, delta: np.ndarray, modes: tuple[tuple[int, int], ...] = MODES) -> np.ndarray:
    """The state with the correction delta (one value per mode, in m and m/s) added."""
    out = np.array(state, dtype=float, copy=True)
    for (row, dof), d in zip(modes, delta, strict=True):
        out[row, dof] += d
    return out


def response(simulate: Callable[[np.ndarray], np.ndarray], state: np.ndarray,
             weight, modes: tuple[tuple[int, int], ...] = MODES) -> tuple[np.ndarray, np.ndarray]:
    """The acceleration from ``state`` (T,), and G (T, modes): the weighted acceleration's derivative
    in each correction.

    ``simulate`` maps a batch of start states (P, 3, n) to accelerations (P, T) on one profile;
    the base state and one perturbed state per mode run as one batch.
    """
    unit = np.eye(len(modes))
    states = [state] + [perturbed(state, _STEP[row] * unit[i], modes) for i, (row, _) in enumerate(modes)]
    acc = simulate(np.stack(states))
    steps = np.array([_STEP[row] for row, _ in modes])
    D = (acc[1:] - acc[:1]) / steps[:, None]
    # weight: per-sample weights (T,), or a Weight (problem.py) that also whitens
    return acc[0], (weight(D) if callable(weight) else D * weight[None, :]).T


# What a state error can plausibly be, per mode row: tens of micrometres and about a millimetre
# per second (what a template fit on wandering track carried over, docs/method.md); for the frame's
# pitch the same over a 1 m lever (rad, rad/s). A direction of the correction that the window
# determines no better than this is left alone: fitting it would only take up signal.
PRIOR = {0: 30e-6, 1: 1e-3}


def prior_scale(modes: tuple[tuple[int, int], ...] = MODES) -> np.ndarray:
    return np.array([PRIOR[row] for row, _ in modes])


def _kept(G: np.ndarray, scale: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SVD of G with its columns in prior units (G scale, in noise units), the directions the data
    determine better than the prior: singular value above 1 (a scale of None keeps every direction
    the window can see at all)."""
    Gs = G if scale is None else G * scale[None, :]
    U, s, Vt = np.linalg.svd(Gs, full_matrices=False)
    if not s.size or s[0] <= 0:
        keep = np.zeros(s.size, dtype=bool)
    elif scale is None:
        keep = s > 1e-9 * s[0]
    else:
        keep = s > 1.0
    return U[:, keep], s[keep], Vt[keep]


def basis(G: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """An orthonormal basis of the correctable part of G's columns (rank-revealing: a direction the
    window cannot see, or with ``scale`` (prior std over noise std per column) one it sees no better
    than the prior, drops)."""
    return _kept(G, scale)[0]


def project_out(R: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Residual rows R (P, T) with their best state correction removed: R - R Q Q^T."""
    return R - (R @ Q) @ Q.T


def correction(G: np.ndarray, r: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """The correction that minimises |r + G delta|^2 over the directions ``basis`` keeps."""
    if scale is None:
        delta, *_ = np.linalg.lstsq(G, -r, rcond=1e-9)
        return delta
    U, s, Vt = _kept(G, scale)
    return scale * (Vt.T @ ((U.T @ -r) / s))
