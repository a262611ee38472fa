"""Batches of rigid transforms as (N, 4, 4) arrays, and their conversions.

Single poses inside graphs are ``gtsam.Pose3``; whole trajectories are numpy
batches so that 100k-pose sessions stay vectorised. Rotation algebra on the
batches is scipy's ``Rotation`` (quaternions are always named with their
order: ``quat_xyzw`` is ROS's and scipy's, gtsam's constructor is w-first).
"""

from __future__ import annotations

import math
from typing import Any

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def from_tq(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """Transforms from translations (..., 3) [m] and unit quaternions (..., 4) xyzw."""
    translation = np.asarray(translation, dtype=float)
    quat_xyzw = np.asarray(quat_xyzw, dtype=float)
    single = translation.ndim == 1
    t = translation.reshape(-1, 3)
    q = quat_xyzw.reshape(-1, 4)
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    out[:, :3, 3] = t
    return out[0] if single else out


def to_tq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translations (..., 3) and quaternions (..., 4) xyzw (w >= 0) of transforms."""
    T = np.asarray(T, dtype=float)
    single = T.ndim == 2
    Tb = T.reshape(-1, 4, 4)
    q = Rotation.from_matrix(Tb[:, :3, :3]).as_quat(canonical=True)
    t = Tb[:, :3, 3].copy()
    return (t[0], q[0]) if single else (t, q)


def to_tq_dict(T: np.ndarray) -> dict[str, list[float]]:
    """A transform as plain YAML data: ``{translation: [3], rotation_xyzw: [4]}`` (state files)."""
    t, q = to_tq(np.asarray(T, dtype=float))
    return {"translation": [float(v) for v in t], "rotation_xyzw": [float(v) for v in q]}


def from_tq_dict(d: dict) -> np.ndarray:
    """The inverse of ``to_tq_dict``; ValueError on non-finite values or a non-unit quaternion."""
    t = np.asarray(d["translation"], dtype=float).reshape(3)
    q = np.asarray(d["rotation_xyzw"], dtype=float).reshape(4)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise ValueError("translation / rotation_xyzw not finite or not a unit quaternion")
    return from_tq(t, q / np.linalg.norm(q))


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4, 4) or a batch (N, 4, 4) of rigid transforms."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def to_pose3(T: np.ndarray) -> gtsam.Pose3:
    """A (4, 4) transform as a gtsam.Pose3."""
    return gtsam.Pose3(np.asarray(T, dtype=float))


def rotvec(T: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of transforms."""
    T = np.asarray(T, dtype=float)
    return Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(T.shape[:-2] + (3,))


def interpolate(stamps: np.ndarray, T: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Interpolate transforms on SE(3) (slerp rotation, linear translation) at times ``at``.

    ``stamps`` must be strictly increasing and ``at`` inside their span.
    """
    stamps = np.asarray(stamps, dtype=float)
    at = np.asarray(at, dtype=float)
    if len(stamps) == 1:
        return np.repeat(T[:1], len(at), axis=0)
    rot = Slerp(stamps, Rotation.from_matrix(T[:, :3, :3]))(at)
    out = np.tile(np.eye(4), (len(at), 1, 1))
    out[:, :3, :3] = rot.as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(at, stamps, T[:, k, 3])
    return out


def angle_between(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] of T_a^-1 T_b, batched."""
    R = np.einsum("...ji,...jk->...ik", T_a[..., :3, :3], T_b[..., :3, :3])
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.arccos(cos)


# Single poses on the per-pose path: plain float math, a tenth of numpy's call overhead.


def matrix_from_tq(translation: Any, quat_xyzw: Any) -> np.ndarray:
    """(4, 4) from a translation [m] and a unit quaternion xyzw (plain math: the per-pose path)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    out = np.empty((4, 4))
    out[0] = (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), float(translation[0]))
    out[1] = (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), float(translation[1]))
    out[2] = (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), float(translation[2]))
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def tq_from_matrix(T: np.ndarray) -> tuple[list[float], list[float]]:
    """Translation and unit quaternion xyzw (w >= 0) of a (4, 4) rigid transform (Shepperd's method)."""
    (m00, m01, m02, tx), (m10, m11, m12, ty), (m20, m21, m22, tz) = T[:3].tolist()
    trace = m00 + m11 + m22
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = [0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s]
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = [(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = [(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s]
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[3] < 0 else 1.0
    return [tx, ty, tz], [sign * c / n for c in q]
