"""The vehicle models, displacements positive downwards.

``half_bogie`` (the paper's): carriage quarter, half bogie frame, one wheelset (3 DOFs).
``bogie``: the carriage's share 2 mc on the secondary 2 ks, 2 cs; the frame 2 mb, bouncing and
pitching; two wheelsets mw ``wheelbase`` apart, each on its own primary kp, cp and Hertzian kH
(5 DOFs). Pitch theta is positive when the leading end goes down: a point x from the frame centre
(positive toward the leading wheelset) moves by z_frame + x theta.

Everything the coupled simulation needs of a vehicle is in ``VehicleModel``: mass, stiffness and
damping of the suspension (the Hertzian springs couple to the rail and are added there), gravity,
which DOFs sit on the rail and where, the static wheel loads, and the sensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import GRAVITY, Vehicle

# Degree-of-freedom order of the half-bogie's vehicle block in the coupled system.
CARRIAGE, BOGIE, WHEELSET = 0, 1, 2
# ... and of the bogie's
FRAME, PITCH, LEADING, TRAILING = 1, 2, 3, 4


@dataclass(frozen=True)
class VehicleModel:
    M: np.ndarray  # (nv,) diagonal mass / inertia
    K: np.ndarray  # (nv, nv) suspension stiffness
    C: np.ndarray  # (nv, nv) suspension damping
    F: np.ndarray  # (nv,) gravity
    wheels: np.ndarray  # (nc,) int: the DOF of each wheelset on the rail, leading first
    offsets: np.ndarray  # (nc,) m behind the leading wheelset (the odometry's chainage)
    wheel_loads: np.ndarray  # (nc,) static load of each wheelset on the rail, N
    sensor: np.ndarray  # (nv,) the accelerometer: measured downward acceleration = sensor . a
    kH: float

    @property
    def nv(self) -> int:
        return self.M.size


def _spring(n: int, pairs: list[tuple[dict[int, float], float]]) -> np.ndarray:
    """Sum of springs k (sum_i c_i u_i)^2 / 2 over (coefficients {dof: c}, k)."""
    K = np.zeros((n, n))
    for coef, k in pairs:
        for i, ci in coef.items():
            for j, cj in coef.items():
                K[i, j] += k * ci * cj
    return K


def model(v: Vehicle) -> VehicleModel:
    if v.model == "half_bogie":
        ks = [({CARRIAGE: 1.0, BOGIE: -1.0}, v.ks), ({BOGIE: 1.0, WHEELSET: -1.0}, v.kp)]
        cs = [({CARRIAGE: 1.0, BOGIE: -1.0}, v.cs), ({BOGIE: 1.0, WHEELSET: -1.0}, v.cp)]
        M = np.array([v.mc, v.mb, v.mw])
        sensor = np.zeros(3)
        sensor[BOGIE] = 1.0
        return VehicleModel(M, _spring(3, ks), _spring(3, cs), GRAVITY * M, np.array([WHEELSET]), np.zeros(1),
                            np.array([v.total_mass * GRAVITY]), sensor, v.kH)
    a = v.wheelbase / 2.0
    sec = {CARRIAGE: 1.0, FRAME: -1.0}
    lead = {FRAME: 1.0, PITCH: a, LEADING: -1.0}
    trail = {FRAME: 1.0, PITCH: -a, TRAILING: -1.0}
    K = _spring(5, [(sec, 2 * v.ks), (lead, v.kp), (trail, v.kp)])
    C = _spring(5, [(sec, 2 * v.cs), (lead, v.cp), (trail, v.cp)])
    M = np.array([2 * v.mc, 2 * v.mb, v.frame_pitch_inertia, v.mw, v.mw])
    F = GRAVITY * np.array([2 * v.mc, 2 * v.mb, 0.0, v.mw, v.mw])
    sensor = np.zeros(5)
    sensor[FRAME], sensor[PITCH] = 1.0, v.sensor_x
    # the carriage's share sits at the frame centre: the two primaries carry equal loads
    loads = np.full(2, v.total_mass * GRAVITY)
    return VehicleModel(M, K, C, F, np.array([LEADING, TRAILING]), np.array([0.0, v.wheelbase]), loads, sensor,
                        v.kH)


def natural_frequencies_wheelset_held(v: Vehicle) -> np.ndarray:
    """Undamped natural frequencies (Hz) of the sprung DOFs with the wheelsets fixed."""
    m = model(v)
    free = np.setdiff1d(np.arange(m.nv), m.wheels)
    K = m.K[np.ix_(free, free)]
    w2 = np.linalg.eigvals(K / m.M[free][:, None]).real
    return np.sort(np.sqrt(w2)) / (2 * np.pi)


def natural_frequencies_rigid_rail(v: Vehicle) -> np.ndarray:
    """Undamped natural frequencies (Hz) with every wheelset on its Hertzian spring over a rigid rail."""
    m = model(v)
    K = m.K.copy()
    K[m.wheels, m.wheels] += m.kH
    w2 = np.linalg.eigvals(K / m.M[:, None]).real
    return np.sort(np.sqrt(w2)) / (2 * np.pi)
