"""Rigid transforms and rotations: (N, 4, 4) batches, quaternion batches, single poses in plain floats.

Three paths, one library:

- batches of transforms as (N, 4, 4) arrays (whole trajectories: 100k-pose
  sessions stay vectorised), their algebra through scipy's ``Rotation``;
- batches of unit quaternions (..., 4) xyzw in plain numpy (``quat_mul``,
  ``quat_log``, ...): the timing search composes many small batches, where
  building a ``Rotation`` per batch would cost more than the products;
- single poses on the daemon's per-pose path (``matrix_from_tq``,
  ``tq_from_matrix``, ``quat_angle_between``): Python floats and ``math``.

Single poses inside graphs are ``gtsam.Pose3``. Quaternions are always named
with their order: ``quat_xyzw`` is ROS's and scipy's, gtsam's constructor is
w-first. Angles are in radians, translations in metres.
"""

from __future__ import annotations

import math
from typing import Any

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

# --------------------------------------------------------------------------- transform batches (N, 4, 4)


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


# --------------------------------------------------------------------------- quaternion batches (xyzw)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a * b`` of quaternions (..., 4) xyzw (broadcasting)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """The inverses of unit quaternions (..., 4) xyzw."""
    return np.asarray(q) * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of unit quaternions (..., 4) xyzw (angle <= pi)."""
    q = np.asarray(q)
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    w = q[..., 3:4]
    angle = 2.0 * np.arctan2(n, w)
    scale = np.where(n > 1e-12, angle / np.maximum(n, 1e-300), 2.0 / np.maximum(w, 1e-300))
    return v * scale


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) xyzw of rotation vectors (..., 3) [rad]."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    k = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-300), 0.5)
    return np.concatenate([rotvec * k, np.cos(half)], axis=-1)


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angles (...,) [rad] of unit quaternions (..., 4) xyzw, in [0, pi]."""
    q = np.asarray(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def quat_unwrap(q: np.ndarray) -> np.ndarray:
    """A sequence of quaternions (N, 4) xyzw with signs chosen so that neighbours lie on one hemisphere.

    Each quaternion keeps its rotation; ``q[k]`` and ``q[k + 1]`` then have a
    non-negative dot product (the shorter way between them), as ``quat_slerp`` needs.
    """
    if len(q) <= 1:
        return q
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    sign = np.ones(len(q))
    sign[1:] = np.cumprod(np.where(dots < 0, -1.0, 1.0))
    return q * sign[:, None]


def quat_slerp(q0: np.ndarray, q1: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions xyzw, pair by pair.

    Args:
        q0: (N, 4) the start of each arc, taken as it is (no sign flip): pass
            neighbours on one hemisphere (``quat_unwrap``) for the shorter arc.
        q1: (N, 4) the end of each arc, likewise taken as it is.
        frac: (N,) in [0, 1]: 0 gives ``q0``, 1 gives ``q1``.

    Returns:
        (N, 4) unit quaternions xyzw.
    """
    dot = np.clip(np.einsum("ij,ij->i", q0, q1), -1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    small = s < 1e-9
    s_safe = np.where(small, 1.0, s)
    w0 = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * theta) / s_safe)
    w1 = np.where(small, frac, np.sin(frac * theta) / s_safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def max_angle_from_first(quat_xyzw: np.ndarray) -> float:
    """How far [rad] a sequence of orientations (N, 4) xyzw turns from its first one, at most (0 for N < 2)."""
    q = np.asarray(quat_xyzw, dtype=float)
    if len(q) < 2:
        return 0.0
    return float(np.max(quat_angle(quat_mul(quat_conj(q[:1]), q))))


# --------------------------------------------------------------------------- single poses (plain floats)
# The daemon's per-pose path: Python floats and ``math``, no numpy call per element.


def matrix_from_tq(translation: Any, quat_xyzw: Any) -> np.ndarray:
    """(4, 4) from a translation [m] and a unit quaternion xyzw (plain math: the per-pose path)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    out = np.empty((4, 4))
    out[0] = (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), float(translation[0]))
    out[1] = (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), float(translation[1]))
    out[2] = (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), float(translation[2]))
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def quat_angle_between(q1: Any, q2: Any) -> float:
    """Rotation angle [rad] between two unit quaternions xyzw, either order (plain math: the per-pose path)."""
    dot = abs(q1[0] * q2[0] + q1[1] * q2[1] + q1[2] * q2[2] + q1[3] * q2[3])
    return 2.0 * math.acos(min(1.0, dot))


def rotation_angle(T: np.ndarray) -> float:
    """Rotation angle [rad] of one (4, 4) transform or (3, 3) rotation, in [0, pi]."""
    return math.acos(max(-1.0, min(1.0, (np.trace(T[:3, :3]) - 1.0) / 2.0)))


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
