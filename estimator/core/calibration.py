"""The calibration: X = mount_T_device with its covariance and what determined each parameter.

Parameters are ``tx ty tz rx ry rz``: the translation of X [m] and a
rotation vector [rad], both in mount axes. The covariance kept beside them is
in that order and those axes too: a perturbation ``(dt, dr)`` moves X to
``(Exp(dr) R, t + dt)``. The file format is ``io.calibfile``'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

PARAMETERS = ("tx", "ty", "tz", "rx", "ry", "rz")
OBSERVABILITY = ("motion", "floor", "prior", "unobservable")


@dataclass
class Calibration:
    """An extrinsic with its uncertainty and what determined each parameter."""

    mount_frame: str
    mount_T_device: gtsam.Pose3
    covariance: np.ndarray = field(default_factory=lambda: np.diag([0.01**2] * 3 + [0.01**2] * 3))
    observability: dict[str, str] = field(default_factory=lambda: {p: "prior" for p in PARAMETERS})
    extra: dict[str, Any] = field(default_factory=dict)  # motions, residuals, time offset, ...

    @property
    def std(self) -> dict[str, float]:
        """1-sigma per parameter [m, rad], mount axes."""
        return {p: float(math.sqrt(max(self.covariance[i, i], 0.0))) for i, p in enumerate(PARAMETERS)}

    @property
    def undetermined(self) -> list[str]:
        """Parameters the data did not determine."""
        return [p for p in PARAMETERS if self.observability.get(p) == "unobservable"]

    def tangent_covariance(self) -> np.ndarray:
        """The covariance in GTSAM's Pose3 tangent (body axes, [rot; trans])."""
        J = _mount_from_tangent(self.mount_T_device)
        Jinv = np.linalg.inv(J)
        return Jinv @ self.covariance @ Jinv.T


def _mount_from_tangent(X: gtsam.Pose3) -> np.ndarray:
    """d(tx..rz, mount axes) / d(xi = [w; v], body axes) at X, to first order."""
    R = X.rotation().matrix()
    J = np.zeros((6, 6))
    J[0:3, 3:6] = R  # t' = t + R v
    J[3:6, 0:3] = R  # R' = R Exp(w) = Exp(R w) R
    return J


def covariance_in_mount_axes(X: gtsam.Pose3, tangent_covariance: np.ndarray) -> np.ndarray:
    """A Pose3 tangent covariance ([rot; trans], body) as tx..rz in mount axes."""
    J = _mount_from_tangent(X)
    return J @ tangent_covariance @ J.T


__all__ = ["OBSERVABILITY", "PARAMETERS", "Calibration", "covariance_in_mount_axes"]
