"""The calibration: X = mount_T_device with its covariance, what determined each parameter, and its timing.

Parameters are ``tx ty tz rx ry rz``: the translation of X [m] and a
rotation vector [rad], both in mount axes. The covariance kept beside them is
in that order and those axes too: a perturbation ``(dt, dr)`` moves X to
``(Exp(dr) R, t + dt)``. The file format is ``io.calibfile``'s.

The clock offset and joint latency a calibration holds (calib.yaml's
``time_offset``, ``joint_latency``, their stds and ``time_sync``) are read
in one place, ``CalibrationTiming.from_extra``; ``Calibration.timing`` is
that value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

PARAMETERS = ("tx", "ty", "tz", "rx", "ry", "rz")
OBSERVABILITY = ("motion", "floor", "prior", "unobservable")


def _finite_or_none(value: Any) -> float | None:
    """A finite float, or None (absent, null, not a number, NaN or infinite)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class CalibrationTiming:
    """How a calibration puts the robot streams on the device clock: calib.yaml's timing keys, typed.

    Attributes:
        time_offset: device clock minus robot clock [s]: a robot stamp ``u``
            (joints, odometry, /mount/pose) is device time ``u + time_offset``.
        time_offset_std: 1 sigma [s]; None when not measured from the motion.
        joint_latency: how long joint states lag the joints [s]: a joint state
            stamped ``u`` reports the joints of robot time ``u - joint_latency``.
        joint_latency_std: 1 sigma [s]; None when not measured from the motion.
        time_offset_source: where the offset came from: ``motion`` (estimated
            from the motion), ``log_times`` (the bag's receive times), ``config``
            (the configured value, kept).
        joint_latency_source: ``motion``, ``config``, or ``none`` (no joint stream).
    """

    time_offset: float = 0.0
    time_offset_std: float | None = None
    joint_latency: float = 0.0
    joint_latency_std: float | None = None
    time_offset_source: str = "config"
    joint_latency_source: str = "config"

    @classmethod
    def from_extra(cls, extra: Mapping[str, Any]) -> CalibrationTiming:
        """The timing in calib.yaml's slamcal keys (``Calibration.extra``); 0 s and None where absent.

        Args:
            extra: the keys ``time_offset`` and ``joint_latency`` [s] (absent or
                null: 0), ``time_offset_std`` and ``joint_latency_std`` [s] (a
                finite number, else None), and ``time_sync``, a mapping whose
                ``time_offset_source`` and ``joint_latency_source`` default to ``config``.

        Raises:
            ValueError, TypeError: ``time_offset`` or ``joint_latency`` is not a number.
        """
        sync = extra.get("time_sync")
        sync = sync if isinstance(sync, Mapping) else {}
        return cls(
            time_offset=float(extra.get("time_offset") or 0.0),
            time_offset_std=_finite_or_none(extra.get("time_offset_std")),
            joint_latency=float(extra.get("joint_latency") or 0.0),
            joint_latency_std=_finite_or_none(extra.get("joint_latency_std")),
            time_offset_source=str(sync.get("time_offset_source", "config")),
            joint_latency_source=str(sync.get("joint_latency_source", "config")),
        )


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
    def timing(self) -> CalibrationTiming | None:
        """The clock offset and joint latency this calibration holds; None without a ``time_offset`` key.

        None means the calibration says nothing about the clocks: the config's
        ``time`` section stands.
        """
        if "time_offset" not in self.extra:
            return None
        return CalibrationTiming.from_extra(self.extra)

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


__all__ = ["OBSERVABILITY", "PARAMETERS", "Calibration", "CalibrationTiming", "covariance_in_mount_axes"]
