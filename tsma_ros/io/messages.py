"""Message layouts of the contract (CONVENTIONS.md), as plain dicts for the bag writer."""

from __future__ import annotations

import numpy as np

from .bag_writer import stamp

STIFFNESS_LABELS = "chainage_m,stiffness_n_per_m,stddev_n_per_m"


def table_array(columns: list[np.ndarray], row_label: str, labels: str) -> dict:
    """Float64MultiArray of N rows x len(columns), row-major: dim[0] ``row_label``, dim[1] the
    column labels (every array of the contract)."""
    n, m = int(len(columns[0])), len(columns)
    data = np.column_stack(columns).astype(float).ravel() if n else np.zeros(0)
    return {
        "layout": {
            "dim": [{"label": row_label, "size": n, "stride": m * n}, {"label": labels, "size": m, "stride": m}],
            "data_offset": 0,
        },
        "data": data.tolist(),
    }


def stiffness_array(chainage: np.ndarray, stiffness: np.ndarray, stddev: np.ndarray) -> dict:
    """Float64MultiArray of N sleepers x (chainage, stiffness, stddev), row-major."""
    return table_array([chainage, stiffness, stddev], "sleeper", STIFFNESS_LABELS)


ALERT_LABELS = "chainage_m,length_m,change,z"


def alert_array(rows: list[list[float]]) -> dict:
    """Float64MultiArray of N alerts x (chainage_m, length_m, change, z), row-major (/tsma/alerts):
    a zone of the track map's sleepers this pass finds changed (inference/map_prior.py)."""
    cols = np.asarray(rows, dtype=float).reshape(-1, 4).T
    return table_array(list(cols), "alert", ALERT_LABELS)


GEOMETRY_TRUTH_LABELS = "chainage_m,level_m"
GEOMETRY_LABELS = "chainage_m,level_m,stddev_m"


def point_array(columns: list[np.ndarray], labels: str) -> dict:
    """Float64MultiArray of N points x len(columns), row-major: dim[0] 'point', dim[1] the labels
    (/tsma/true_geometry, /tsma/geometry)."""
    return table_array(columns, "point", labels)


def parse_stiffness_array(layout_dims: list, data: np.ndarray) -> np.ndarray:
    """Inverse of ``stiffness_array``: (N, 3) rows, checking the layout instead of guessing."""
    if len(layout_dims) != 2 or layout_dims[1][1] != 3:
        raise ValueError("stiffness array layout is not N x 3")
    n = int(layout_dims[0][1])
    return np.asarray(data, dtype=float).reshape(n, 3)


def imu(t_ns: int, specific_force_z: float, frame_id: str = "bogie_imu") -> dict:
    return {
        "header": {"stamp": stamp(t_ns), "frame_id": frame_id},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "orientation_covariance": [-1.0] + [0.0] * 8,
        "angular_velocity": {"x": 0.0, "y": 0.0, "z": 0.0},
        "angular_velocity_covariance": [-1.0] + [0.0] * 8,
        "linear_acceleration": {"x": 0.0, "y": 0.0, "z": float(specific_force_z)},
        "linear_acceleration_covariance": [0.0] * 9,
    }


def odometry(t_ns: int, chainage: float, speed: float) -> dict:
    zero6 = [0.0] * 36
    return {
        "header": {"stamp": stamp(t_ns), "frame_id": "track"},
        "child_frame_id": "measuring_wheelset",
        "pose": {
            "pose": {"position": {"x": float(chainage), "y": 0.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "covariance": zero6,
        },
        "twist": {
            "twist": {"linear": {"x": float(speed), "y": 0.0, "z": 0.0},
                      "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
            "covariance": zero6,
        },
    }
