"""The 3-DOF half-bogie vehicle: carriage, bogie and wheelset, displacements positive downwards."""

from __future__ import annotations

import numpy as np

from ..config import GRAVITY, Vehicle

# Degree-of-freedom order of the vehicle block in the coupled system.
CARRIAGE, BOGIE, WHEELSET = 0, 1, 2


def mass_matrix(v: Vehicle) -> np.ndarray:
    return np.diag([v.mc, v.mb, v.mw])


def _chain(upper: float, lower: float) -> np.ndarray:
    # carriage -(upper)- bogie -(lower)- wheelset
    return np.array([[upper, -upper, 0.0], [-upper, upper + lower, -lower], [0.0, -lower, lower]])


def stiffness_matrix(v: Vehicle) -> np.ndarray:
    """Suspension stiffness only; the Hertzian spring couples to the rail and is added there."""
    return _chain(v.ks, v.kp)


def damping_matrix(v: Vehicle) -> np.ndarray:
    return _chain(v.cs, v.cp)


def gravity_load(v: Vehicle) -> np.ndarray:
    return GRAVITY * np.array([v.mc, v.mb, v.mw])


def natural_frequencies_wheelset_held(v: Vehicle) -> np.ndarray:
    """Undamped natural frequencies (Hz) of carriage and bogie with the wheelset fixed."""
    K = stiffness_matrix(v)[:2, :2]
    M = mass_matrix(v)[:2, :2]
    w2 = np.linalg.eigvals(np.linalg.solve(M, K)).real
    return np.sort(np.sqrt(w2)) / (2 * np.pi)


def natural_frequencies_rigid_rail(v: Vehicle) -> np.ndarray:
    """Undamped natural frequencies (Hz) with the wheelset on the Hertzian spring over a rigid rail."""
    K = stiffness_matrix(v).copy()
    K[WHEELSET, WHEELSET] += v.kH
    w2 = np.linalg.eigvals(np.linalg.solve(mass_matrix(v), K)).real
    return np.sort(np.sqrt(w2)) / (2 * np.pi)
