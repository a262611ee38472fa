"""calib.yaml: the calibration result file, read and written.

The keys are those of the interface reference (docs/interface.md):
``mount_frame``, ``translation``, ``rotation_xyzw``, ``std``,
``observability``; and slamcal's own: ``covariance`` (6x6 in the order and
axes of ``core.calibration``) and, kept in ``Calibration.extra``, motions,
residuals and the timing (``time_offset``, ``joint_latency``, their stds,
``time_sync``; read as ``Calibration.timing``, a
``core.calibration.CalibrationTiming``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import yaml

from estimator.core.calibration import PARAMETERS, Calibration
from estimator.core.files import atomic_write_text
from estimator.core.plain import to_plain
from estimator.errors import ConfigError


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
    data.update(to_plain(calibration.extra))
    return atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def read_calibration(path: str | Path) -> Calibration:
    """Read calib.yaml (the layout of the interface reference (docs/interface.md); slamcal's own keys go to ``extra``).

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
