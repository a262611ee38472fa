"""Floor-contact residual (paper Sec. II, Eqs. 1-5) and the closed-form floor alignment.

Frames: `X = mount_T_device`; kinematics give `footprint_T_mount`; the device
gives `map_T_device`; the floor is `n . p + d = 0` in `map`, `n` unit, up.
Predicted footprint: `map_T_footprint = map_T_device * X^-1 * mount_T_footprint`.

Residual (3,):

- `r[0] = n . p + d` [m], `p` the footprint origin in `map` (signed height),
- `r[1:3] = T_n z` [rad, small-angle], `z` the footprint z axis in `map` and
  `T_n` (2x3) the fixed tangent basis `(b1, b2)` of `n` from `tangent_basis(n)`
  (`(b1, b2, n)` right-handed). `|r[1:3]| = sin(tilt)`, and a small rotation
  `phi` (map axes) of an upright footprint gives `r[1:3] = [phi . b2, -phi . b1]`.
  Note that a footprint upside down also has `r[1:3] = 0`: the residual is
  meant for the upright basin.

Jacobians are with respect to right perturbations: `X * Exp(xi)` (Pose3, 6
columns `[rot; trans]`) and, for the corrected variant, `R_c * Exp(w)` (Rot3,
3 columns).
"""

from __future__ import annotations

from functools import partial
from typing import Literal

import gtsam
import numpy as np

from ._lie import PoseLike, as_matrix_batch, as_pose3, min_rotation_batch, normalize_plane, tangent_basis

Pivot = Literal["mount", "device"]


def _jac_wrt_footprint(R: np.ndarray, n: np.ndarray, T_n: np.ndarray) -> np.ndarray:
    """The Jacobian d r / d eps for `map_T_footprint * Exp(eps)`, eps = [w; v] in footprint axes (3x6)."""
    J = np.zeros((3, 6))
    J[0, 3:] = n @ R  # p' = p + R v
    # z' = R (e3 + w x e3): dz/dw = [-R[:,1], R[:,0], 0]
    J[1:, 0] = -T_n @ R[:, 1]
    J[1:, 1] = T_n @ R[:, 0]
    return J


def _residual(M: gtsam.Pose3, n: np.ndarray, d: float, T_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Mm = M.matrix()
    R = Mm[:3, :3]
    r = np.empty(3)
    r[0] = n @ Mm[:3, 3] + d
    r[1:] = T_n @ R[:, 2]
    return r, R


def floor_error(
    map_T_device: PoseLike,
    X: gtsam.Pose3,
    footprint_T_mount: PoseLike,
    n: np.ndarray,
    d: float,
    H: list | None = None,
    R_c: gtsam.Rot3 | None = None,
) -> np.ndarray:
    """Floor-contact residual of the predicted footprint (module docstring for the definition).

    `map_T_footprint = map_T_device * X^-1 * Pose3(R_c, 0) * mount_T_footprint`
    (`R_c = I` when omitted).

    Args:
        map_T_device: device pose in `map` (Pose3 or 4x4) [m].
        X: extrinsic `mount_T_device`.
        footprint_T_mount: mount pose in `footprint` from kinematics (Pose3 or 4x4) [m].
        n: floor normal in `map` (3,), normalised here.
        d: floor offset [m] (for unit `n`).
        H: if not None, a list; `H[0]` receives `dr/dX` (3x6), and `H[1]`
            `dr/dR_c` (3x3) when `R_c` is given.
        R_c: optional correction rotation `mount_R_mount'` about the mount origin.

    Returns:
        r (3,): `[height (m); tilt components (rad)]`, zero on the floor, upright.
    """
    n, d = normalize_plane(n, d)
    T_n = tangent_basis(n)
    D = as_pose3(map_T_device)
    F_inv = as_pose3(footprint_T_mount).inverse()
    C_F = F_inv if R_c is None else gtsam.Pose3(R_c, np.zeros(3)).compose(F_inv)
    Q = X.inverse().compose(C_F)  # device_T_footprint
    r, R = _residual(D.compose(Q), n, d, T_n)
    if H is not None:
        J = _jac_wrt_footprint(R, n, T_n)
        want = 1 if R_c is None else 2
        if len(H) < want:
            H.extend([None] * (want - len(H)))
        H[0] = -J @ Q.inverse().AdjointMap()
        if R_c is not None:
            H[1] = J @ as_pose3(footprint_T_mount).AdjointMap()[:, :3]
    return r


def _floor_cb(
    D: gtsam.Pose3,
    F_inv: gtsam.Pose3,
    n: np.ndarray,
    d: float,
    T_n: np.ndarray,
    key_x: int,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    Q = values.atPose3(key_x).inverse().compose(F_inv)
    r, R = _residual(D.compose(Q), n, d, T_n)
    if H is not None:
        H[0] = -_jac_wrt_footprint(R, n, T_n) @ Q.inverse().AdjointMap()
    return r


def _floor_corrected_cb(
    D: gtsam.Pose3,
    F_inv: gtsam.Pose3,
    Ad_F_rot: np.ndarray,
    n: np.ndarray,
    d: float,
    T_n: np.ndarray,
    key_x: int,
    key_c: int,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    C = gtsam.Pose3(values.atRot3(key_c), np.zeros(3))
    Q = values.atPose3(key_x).inverse().compose(C).compose(F_inv)
    r, R = _residual(D.compose(Q), n, d, T_n)
    if H is not None:
        J = _jac_wrt_footprint(R, n, T_n)
        H[0] = -J @ Q.inverse().AdjointMap()
        H[1] = J @ Ad_F_rot
    return r


def floor_factor(
    key_x: int,
    map_T_device: PoseLike,
    footprint_T_mount: PoseLike,
    n: np.ndarray,
    d: float,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """Floor-contact factor on `X = mount_T_device` (key of a Pose3) for one frame.

    Args:
        key_x: key of X.
        map_T_device: device pose in `map` at this frame.
        footprint_T_mount: kinematics at this frame.
        n: floor normal in `map` (3,).
        d: floor offset [m]: the floor is `n . p + d = 0` in `map`.
        noise: 3-D noise model on `[height (m); tilt (rad) x2]`.
    """
    n, d = normalize_plane(n, d)
    fn = partial(
        _floor_cb, as_pose3(map_T_device), as_pose3(footprint_T_mount).inverse(), n, d, tangent_basis(n), int(key_x)
    )
    return gtsam.CustomFactor(noise, [int(key_x)], fn)


def floor_factor_corrected(
    key_x: int,
    key_c: int,
    map_T_device: PoseLike,
    footprint_T_mount: PoseLike,
    n: np.ndarray,
    d: float,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """Floor-contact factor with a per-frame correction rotation about the mount origin.

    `map_T_footprint = map_T_device * X^-1 * Pose3(R_c, 0) * mount_T_footprint`.
    `R_c` (key `key_c`, a `gtsam.Rot3`) is `mount_R_mount'`: it models joint lag
    and fast head errors as a rotation of the kinematic chain about the mount
    origin; keep it near identity with a prior / between factors. A Rot3 (not a
    Pose3) because the error it models is rotational and 3 DoF are what the
    floor (height + 2 tilts) can constrain at most.

    Args:
        key_x: key of X (Pose3).
        key_c: key of R_c (Rot3).
        map_T_device: device pose in `map` at this frame.
        footprint_T_mount: kinematics at this frame.
        n: floor normal in `map` (3,).
        d: floor offset [m]: the floor is `n . p + d = 0` in `map`.
        noise: 3-D noise model on `[height (m); tilt (rad) x2]`.
    """
    n, d = normalize_plane(n, d)
    F = as_pose3(footprint_T_mount)
    fn = partial(
        _floor_corrected_cb,
        as_pose3(map_T_device),
        F.inverse(),
        np.ascontiguousarray(F.AdjointMap()[:, :3]),
        n,
        d,
        tangent_basis(n),
        int(key_x),
        int(key_c),
    )
    return gtsam.CustomFactor(noise, [int(key_x), int(key_c)], fn)


def _pivot_point(map_T_device: PoseLike | None, map_T_mount: PoseLike | None, pivot: Pivot) -> np.ndarray:
    if pivot not in ("mount", "device"):
        raise ValueError(f"pivot must be 'mount' or 'device', got {pivot!r}")
    T = map_T_mount if pivot == "mount" else map_T_device
    if T is None:
        raise ValueError(f"pivot={pivot!r} needs map_T_{pivot}")
    return np.asarray(as_pose3(T).translation(), dtype=float)


def align_to_floor(
    map_T_footprint_pred: PoseLike,
    map_T_device: PoseLike | None,
    map_T_mount: PoseLike | None,
    n: np.ndarray,
    d: float,
    pivot: Pivot = "mount",
    project: bool = True,
) -> gtsam.Pose3:
    """Per-frame closed-form floor adjustment (paper Eqs. 1-5, generalised).

    `R_a` is the smallest rotation taking the predicted footprint z axis onto
    `n` (Rodrigues, Eqs. 2-4). It is applied about the pivot `c` (map):
    `R' = R_a R`, `p' = c + R_a (p - c)`; then the origin is projected onto
    the plane, `p'' = p' - (n . p' + d) n`. With `pivot="device"` and no
    projection this is the paper's Eq. 5. The yaw about `n` is left as is.

    Args:
        map_T_footprint_pred: predicted footprint in `map` (Pose3 or 4x4).
        map_T_device: device pose in `map` (needed for `pivot="device"`, else may be None).
        map_T_mount: mount pose in `map`, `map_T_device * X^-1` (needed for `pivot="mount"`).
        n: floor normal in `map` (3,).
        d: floor offset [m]: the floor is `n . p + d = 0` in `map`.
        pivot: which origin the rotation is about, "mount" (default) or "device".
        project: project the origin onto the plane afterwards.

    Returns:
        The adjusted `map_T_footprint` (Pose3): z axis along `n`, origin on the floor.
    """
    M = as_pose3(map_T_footprint_pred).matrix()[None]
    c = _pivot_point(map_T_device, map_T_mount, pivot)[None]
    out = _align_core(M, c, n, d, project)[0]
    return gtsam.Pose3(gtsam.Rot3(out[:3, :3]), out[:3, 3])


def align_to_floor_batch(
    map_T_footprint_pred: np.ndarray,
    map_T_device: np.ndarray | None,
    map_T_mount: np.ndarray | None,
    n: np.ndarray,
    d: float,
    pivot: Pivot = "mount",
    project: bool = True,
) -> np.ndarray:
    """Vectorised `align_to_floor` over N frames.

    Args:
        map_T_footprint_pred: (N, 4, 4) predicted footprints in `map`.
        map_T_device: (N, 4, 4) device poses, or (N, 3) origins; None if unused.
        map_T_mount: (N, 4, 4) mount poses, or (N, 3) origins; None if unused.
        n: floor normal in `map`, (3,) or (N, 3) one per frame.
        d: floor offset [m]: the floor is `n . p + d = 0` in `map`; with an (N, 3) `n`,
            a float for all frames or (N,) one per frame.
        pivot: which origin the rotation is about, "mount" (default) or "device".
        project: project the origins onto the plane afterwards.

    Returns:
        (N, 4, 4) adjusted `map_T_footprint`.
    """
    if pivot not in ("mount", "device"):
        raise ValueError(f"pivot must be 'mount' or 'device', got {pivot!r}")
    T = map_T_mount if pivot == "mount" else map_T_device
    if T is None:
        raise ValueError(f"pivot={pivot!r} needs map_T_{pivot}")
    M = as_matrix_batch(map_T_footprint_pred)
    T = np.asarray(T, dtype=float)
    c = T[..., :3, 3] if T.ndim == 3 else T.reshape(-1, 3)
    if c.shape[0] != M.shape[0]:
        raise ValueError(f"expected {M.shape[0]} pivot poses, got {c.shape[0]}")
    return _align_core(M, c, n, d, project)


def _align_core(M: np.ndarray, c: np.ndarray, n: np.ndarray, d: float | np.ndarray, project: bool) -> np.ndarray:
    if np.ndim(n) == 2:  # one plane per frame
        n = np.asarray(n, dtype=float)
        norm = np.linalg.norm(n, axis=1)
        if n.shape != (M.shape[0], 3) or np.any(~np.isfinite(norm)) or np.any(norm < 1e-12):
            raise ValueError(f"per-frame plane normals must be ({M.shape[0]}, 3), finite and non-zero")
        d = np.broadcast_to(np.asarray(d, dtype=float), (M.shape[0],)) / norm
        n = n / norm[:, None]
    else:
        n, d = normalize_plane(n, d)
    R = M[:, :3, :3]
    p = M[:, :3, 3]
    z = R[:, :, 2] / np.linalg.norm(R[:, :, 2], axis=1, keepdims=True)
    R_a = min_rotation_batch(z, n)
    out = np.zeros_like(M)
    out[:, 3, 3] = 1.0
    out[:, :3, :3] = R_a @ R
    p_new = c + np.einsum("nij,nj->ni", R_a, p - c)
    if project:
        if n.ndim == 2:
            p_new -= (np.einsum("ij,ij->i", p_new, n) + d)[:, None] * n
        else:
            p_new -= (p_new @ n + d)[:, None] * n
    out[:, :3, 3] = p_new
    return out
