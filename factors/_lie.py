"""Small Lie-group and geometry helpers shared by the factor modules.

Internal: numpy and gtsam only, no frames of their own; callers name frames.
"""

from __future__ import annotations

import gtsam
import numpy as np

PoseLike = gtsam.Pose3 | np.ndarray
"""A pose as `gtsam.Pose3` or a 4x4 homogeneous numpy matrix."""

E3 = np.array([0.0, 0.0, 1.0])
_EX = np.array([1.0, 0.0, 0.0])
_EY = np.array([0.0, 1.0, 0.0])


def as_pose3(T: PoseLike) -> gtsam.Pose3:
    """Return `T` as a `gtsam.Pose3` (accepts a Pose3 or a 4x4 array)."""
    if isinstance(T, gtsam.Pose3):
        return T
    M = np.asarray(T, dtype=float)
    if M.shape != (4, 4):
        raise ValueError(f"expected a Pose3 or a 4x4 matrix, got shape {M.shape}")
    return gtsam.Pose3(gtsam.Rot3(M[:3, :3]), M[:3, 3])


def as_matrix_batch(Ts: object) -> np.ndarray:
    """Return poses as an (N, 4, 4) float array (accepts a sequence of Pose3 too)."""
    if isinstance(Ts, np.ndarray):
        M = np.asarray(Ts, dtype=float)
    else:
        M = np.array([as_pose3(T).matrix() for T in Ts], dtype=float)  # type: ignore[union-attr]
    if M.ndim == 2:
        M = M[None]
    if M.ndim != 3 or M.shape[1:] != (4, 4):
        raise ValueError(f"expected (N, 4, 4) poses, got shape {M.shape}")
    return M


def skew(v: np.ndarray) -> np.ndarray:
    """Return the 3x3 cross-product matrix [v]x, so that [v]x w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def normalize_plane(n: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    """Scale a plane `n . p + d = 0` so that `|n| = 1`.

    Args:
        n: plane normal (3,), any non-zero length.
        d: plane offset [m * |n|].

    Returns:
        (n_unit, d_scaled) describing the same plane, `d_scaled` in metres.
    """
    n = np.asarray(n, dtype=float).reshape(3)
    norm = float(np.linalg.norm(n))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"plane normal must be a finite non-zero 3-vector, got {n}")
    return n / norm, float(d) / norm


def tangent_basis(n: np.ndarray) -> np.ndarray:
    """Return a fixed orthonormal basis (2, 3) of the plane orthogonal to unit `n`; (N, 2, 3) for (N, 3).

    Rows `b1, b2` are such that `(b1, b2, n)` is right-handed: `b1 = n x h / |n x h|`
    and `b2 = n x b1`, with the helper `h = x` unless `|n_x| >= 0.9`, then `h = y`.
    The choice only depends on `n`, so residuals expressed in it are stable from
    call to call. The one rule for every floor-plane basis (the floor residual,
    the floor conditioning of footprint covariances, the simulator's sideways
    direction).
    """
    n = np.asarray(n, dtype=float)
    helper = np.where(np.abs(n[..., :1]) < 0.9, _EX, _EY)
    b1 = np.cross(n, helper)
    if b1.ndim == 1:
        b1 /= np.linalg.norm(b1)
    else:
        b1 /= np.linalg.norm(b1, axis=-1, keepdims=True)
    b2 = np.cross(n, b1)
    return np.stack([b1, b2], axis=-2)


def min_rotation_batch(z: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Smallest rotations taking unit vectors `z` (N, 3) onto unit `n` (3,) or (N, 3).

    The paper's Rodrigues form (Eqs. 2-4) with `a = z x n / |z x n|` and
    `theta = acos(n . z)`, rewritten as `R = c I + [v]x + v v^T / (1 + c)` with
    `v = z x n`, `c = n . z`, which needs no division by `|v|` and is exact for
    `v -> 0`. For antiparallel inputs (`c -> -1`) the rotation is a half turn
    about an axis orthogonal to `n`.

    Returns:
        (N, 3, 3) rotation matrices `R` with `R z = n`.
    """
    z = np.asarray(z, dtype=float)
    n = np.broadcast_to(np.asarray(n, dtype=float), z.shape)
    v = np.cross(z, n)
    c = np.einsum("ij,ij->i", z, n)
    N = z.shape[0]
    K = np.zeros((N, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    flip = c < -1.0 + 1e-9
    denom = np.where(flip, 1.0, 1.0 + c)
    R = c[:, None, None] * np.eye(3) + K + v[:, :, None] * v[:, None, :] / denom[:, None, None]
    if np.any(flip):
        for i in np.flatnonzero(flip):
            a = tangent_basis(n[i])[0]
            R[i] = 2.0 * np.outer(a, a) - np.eye(3)  # half turn about a, a orthogonal to n
    return R
