"""Error metrics against a simulated session's ground truth.

The horizontal footprint error (the paper's measure: the position error with
its component along the floor normal removed) and the calibration error of a
calib.yaml against the true X. ``slamcal evaluate`` reports them; tests and
benchmark scripts use them directly. Nothing outside ``sim`` imports them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.core.calibration import PARAMETERS, Calibration


def horizontal_errors(map_T_footprint: np.ndarray, truth_map_T_footprint: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Footprint position errors with their component along the floor normal removed [m].

    Args:
        map_T_footprint: (N, 4, 4) estimated footprint poses in map [m].
        truth_map_T_footprint: (N, 4, 4) the true footprint poses in map, pose by pose [m].
        floor: the floor plane ``[a, b, c, d]`` in map, (4,) one for all or (N, 4)
            one per pose (only the normal is used).
    """
    floor = np.asarray(floor, dtype=float)
    e = np.asarray(map_T_footprint)[:, :3, 3] - np.asarray(truth_map_T_footprint)[:, :3, 3]
    if floor.ndim == 1:
        n = floor[:3] / np.linalg.norm(floor[:3])
        e = e - (e @ n)[:, None] * n
    else:
        n = floor[:, :3] / np.linalg.norm(floor[:, :3], axis=1, keepdims=True)
        e = e - np.einsum("ij,ij->i", e, n)[:, None] * n
    return np.linalg.norm(e, axis=1)


@dataclass
class CalibrationErrors:
    """A calibration against the true X.

    Attributes:
        path: the calib.yaml (None: given in memory).
        translation: ``|t - t_true|`` [m].
        rotation: angle of ``R_true^T R`` [rad].
        per_parameter: tx ty tz [m] (``t - t_true``) and rx ry rz [rad]
            (rotation vector of ``R R_true^T``), mount axes.
        std: the calibration's reported 1-sigma per parameter [m, rad].
        observability: per parameter, as in calib.yaml.
    """

    path: Path | None
    translation: float
    rotation: float
    per_parameter: dict[str, float]
    std: dict[str, float]
    observability: dict[str, str]


def calibration_errors(
    calibration: Calibration, true_mount_T_device: np.ndarray, path: Path | None = None,
) -> CalibrationErrors:
    """The calibration error against the true X (see ``CalibrationErrors``)."""
    X = np.asarray(calibration.mount_T_device.matrix(), dtype=float)
    T = np.asarray(true_mount_T_device, dtype=float)
    dt = X[:3, 3] - T[:3, 3]
    dr = Rotation.from_matrix(X[:3, :3] @ T[:3, :3].T).as_rotvec()
    per = {p: float(v) for p, v in zip(PARAMETERS, np.r_[dt, dr])}
    return CalibrationErrors(path, float(np.linalg.norm(dt)), float(np.linalg.norm(dr)), per,
                             calibration.std, dict(calibration.observability))


__all__ = ["CalibrationErrors", "calibration_errors", "horizontal_errors"]
