"""calib.yaml: the calibration result file of CONTRACT.md, read and written.

Parameters are ``tx ty tz rx ry rz``: the translation of X = mount_T_device
[m] and a rotation vector [rad], both in mount axes. The covariance kept
beside them (key ``covariance``, slamcal's own) is in that order and those
axes too: a perturbation ``(dt, dr)`` moves X to ``(Exp(dr) R, t + dt)``.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import yaml

from estimator.errors import ConfigError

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


def write_calibration(calibration: Calibration, path: str | Path) -> Path:
    """Write calib.yaml atomically (temp file, fsync, rename)."""
    X = calibration.mount_T_device
    q = X.rotation().toQuaternion()
    data: dict[str, Any] = {
        "mount_frame": calibration.mount_frame,
        "translation": [float(v) for v in X.translation()],
        "rotation_xyzw": [float(q.x()), float(q.y()), float(q.z()), float(q.w())],
        "std": calibration.std,
        "observability": {p: calibration.observability.get(p, "unobservable") for p in PARAMETERS},
        "covariance": [[float(v) for v in row] for row in calibration.covariance],
    }
    data.update(_plain(calibration.extra))
    return atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write a text file so that it is either the old or the new file, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_calibration(path: str | Path) -> Calibration:
    """Read calib.yaml (CONTRACT layout; slamcal's extra keys are kept in ``extra``).

    Raises:
        ConfigError: missing file, not YAML, missing or malformed keys.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"calibration file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid YAML: {' '.join(str(exc).split())[:160]}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping")
    try:
        t = np.asarray(data["translation"], dtype=float).reshape(3)
        q = np.asarray(data["rotation_xyzw"], dtype=float).reshape(4)
    except KeyError as exc:
        raise ConfigError(f"{path}: missing key {exc.args[0]!r}") from None
    except (TypeError, ValueError):
        raise ConfigError(f"{path}: translation must be 3 numbers and rotation_xyzw 4") from None
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise ConfigError(f"{path}: translation / rotation_xyzw hold NaN or inf")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 0.01:
        raise ConfigError(f"{path}: rotation_xyzw is not a unit quaternion (norm {norm:.4f})")
    q = q / norm
    X = gtsam.Pose3(gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]), t)
    if "covariance" in data:
        cov = np.asarray(data["covariance"], dtype=float).reshape(6, 6)
    else:
        std = data.get("std") or {}
        cov = np.diag([float(std.get(p, 0.01)) ** 2 for p in PARAMETERS])
    obs = data.get("observability") or {}
    extra = {k: v for k, v in data.items() if k not in {
        "mount_frame", "translation", "rotation_xyzw", "std", "observability", "covariance"}}
    return Calibration(
        mount_frame=str(data.get("mount_frame", "mount")),
        mount_T_device=X,
        covariance=cov,
        observability={p: str(obs.get(p, "prior")) for p in PARAMETERS},
        extra=extra,
    )
