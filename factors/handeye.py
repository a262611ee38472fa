"""Hand-eye motion residual (paper Eqs. 6-7), with drift of the extrinsic.

Frames: `X = mount_T_device`. For samples i, j:

- `A = odom_T_mount(i)^-1 odom_T_mount(j)` = `mount_i_T_mount_j` (robot motion),
- `B = map_T_device(i)^-1 map_T_device(j)` = `device_i_T_device_j` (device motion),
- model `B = X_i^-1 A X_j` (`A X = X B` when `X_i = X_j`).

Residual `e = Logmap(B_meas^-1 X_i^-1 A X_j)` (6,), GTSAM tangent order
`[rotation (rad); translation (m)]`, expressed in `device_j` axes. Jacobians are
with respect to the right perturbation `X.retract(xi) = X * Exp(xi)`:

- `de/dX_j = Jr^-1(e)`,
- `de/dX_i = -Jr^-1(e) Ad(P^-1)` with `P = X_i^-1 A X_j` (predicted B),

where `Jr^-1` is `gtsam.Pose3.LogmapDerivative`.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import gtsam
import numpy as np

from ._lie import PoseLike, as_pose3

_I6 = np.eye(6)


def handeye_error(
    A: PoseLike,
    B: PoseLike,
    X_i: gtsam.Pose3,
    X_j: gtsam.Pose3,
    H: list | None = None,
) -> np.ndarray:
    """Generalised hand-eye residual `Logmap(B^-1 X_i^-1 A X_j)`.

    Args:
        A: robot motion `mount_i_T_mount_j` (Pose3 or 4x4) [m].
        B: measured device motion `device_i_T_device_j` (Pose3 or 4x4) [m].
        X_i: extrinsic `mount_T_device` at sample i.
        X_j: extrinsic `mount_T_device` at sample j.
        H: if not None, a list; `H[0]` receives `de/dX_i` (6x6) and `H[1]`
            `de/dX_j` (6x6), right-perturbation tangents `[rot; trans]`.

    Returns:
        e (6,): `[rotation (rad); translation (m)]` in `device_j` axes; zero
        when the motions agree exactly.
    """
    A = as_pose3(A)
    B_inv = as_pose3(B).inverse()
    P = X_i.inverse().compose(A).compose(X_j)
    if H is None:
        return gtsam.Pose3.Logmap(B_inv.compose(P))
    J = np.zeros((6, 6), order="F")
    e = gtsam.Pose3.Logmap(B_inv.compose(P), J)
    if len(H) < 2:
        H.extend([None] * (2 - len(H)))
    H[0] = -J @ P.inverse().AdjointMap()
    H[1] = J
    return e


def _error_one_key(
    A: gtsam.Pose3, B_inv: gtsam.Pose3, key: int, this: gtsam.CustomFactor, values: gtsam.Values, H: list | None
) -> np.ndarray:
    # Bound measurements: A and B^-1 are built once per factor, not per call.
    X = values.atPose3(key)
    P = X.inverse().compose(A).compose(X)
    if H is None:
        return gtsam.Pose3.Logmap(B_inv.compose(P))
    J = np.zeros((6, 6), order="F")
    e = gtsam.Pose3.Logmap(B_inv.compose(P), J)
    H[0] = J @ (_I6 - P.inverse().AdjointMap())
    return e


def _error_two_keys(
    A: gtsam.Pose3,
    B_inv: gtsam.Pose3,
    key_i: int,
    key_j: int,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    X_i = values.atPose3(key_i)
    X_j = values.atPose3(key_j)
    P = X_i.inverse().compose(A).compose(X_j)
    if H is None:
        return gtsam.Pose3.Logmap(B_inv.compose(P))
    J = np.zeros((6, 6), order="F")
    e = gtsam.Pose3.Logmap(B_inv.compose(P), J)
    H[0] = -J @ P.inverse().AdjointMap()
    H[1] = J
    return e


def handeye_factor(key_x: int, A: PoseLike, B: PoseLike, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Hand-eye factor on one extrinsic key (offline calibration, `X_i = X_j = X`).

    Residual `Logmap(B^-1 X^-1 A X)`, Jacobian `Jr^-1(e) (I - Ad(P^-1))`.

    Args:
        key_x: key of `X = mount_T_device` (Pose3).
        A: robot motion `mount_i_T_mount_j` (Pose3 or 4x4).
        B: device motion `device_i_T_device_j` (Pose3 or 4x4).
        noise: 6-D noise model on `[rot (rad); trans (m)]`, e.g. from `motion_noise`.
    """
    fn = partial(_error_one_key, as_pose3(A), as_pose3(B).inverse(), int(key_x))
    return gtsam.CustomFactor(noise, [int(key_x)], fn)


def handeye_factor2(
    key_i: int, key_j: int, A: PoseLike, B: PoseLike, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """Hand-eye factor between two extrinsic keys (drifting X), model `B = X_i^-1 A X_j`.

    Args:
        key_i: key of `X_i = mount_T_device` at sample i (Pose3).
        key_j: key of `X_j` at sample j (Pose3); must differ from `key_i`.
        A: robot motion `mount_i_T_mount_j` (Pose3 or 4x4).
        B: device motion `device_i_T_device_j` (Pose3 or 4x4).
        noise: 6-D noise model on `[rot (rad); trans (m)]`.
    """
    if int(key_i) == int(key_j):
        raise ValueError("handeye_factor2 needs two distinct keys; use handeye_factor for one")
    fn = partial(_error_two_keys, as_pose3(A), as_pose3(B).inverse(), int(key_i), int(key_j))
    return gtsam.CustomFactor(noise, [int(key_i), int(key_j)], fn)


def _sigma3(s: float | Sequence[float]) -> np.ndarray:
    v = np.broadcast_to(np.asarray(s, dtype=float), (3,))
    if np.any(~np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"sigmas must be finite and >= 0, got {s}")
    return v


def _relative_covariance(T_rel: gtsam.Pose3, sigma_rot: np.ndarray, sigma_trans: np.ndarray) -> np.ndarray:
    """Covariance of `T_i^-1 T_j` (right tangent at j) from independent right noise on T_i, T_j."""
    S = np.diag(np.concatenate([sigma_rot, sigma_trans]) ** 2)
    Ad = T_rel.inverse().AdjointMap()
    return S + Ad @ S @ Ad.T


def motion_covariance(
    A: PoseLike,
    B: PoseLike,
    sigma_device_rot: float | Sequence[float],
    sigma_device_trans: float | Sequence[float],
    sigma_robot_rot: float | Sequence[float],
    sigma_robot_trans: float | Sequence[float],
    X: PoseLike,
) -> np.ndarray:
    """First-order 6x6 covariance of the hand-eye residual of one motion.

    Model: each absolute pose carries independent right-perturbation noise,
    `map_T_device(k) Exp(eta_k)` with sigmas in device axes and
    `odom_T_mount(k) Exp(nu_k)` with sigmas in mount axes. Then

    - `B_meas = B Exp(eta_j - Ad(B^-1) eta_i)`, `Cov_B = S_d + Ad(B^-1) S_d Ad(B^-1)^T`,
    - the same for `A` with `S_r`,
    - `e ~= -(eta_B) + Ad(X^-1) nu_A`, so `Cov_e = Cov_B + Ad(X^-1) Cov_A Ad(X^-1)^T`.

    The rotation noise of pose i reaches the translation through the lever arm
    `t_B`, so long motions get larger translation sigmas. Correlations between
    motions that share a sample are ignored.

    Args:
        A: robot motion `mount_i_T_mount_j`.
        B: device motion `device_i_T_device_j`.
        sigma_device_rot: per-pose device rotation noise [rad], scalar or (3,).
        sigma_device_trans: per-pose device translation noise [m], scalar or (3,).
        sigma_robot_rot: per-pose `odom_T_mount` rotation noise [rad], scalar or (3,).
        sigma_robot_trans: per-pose `odom_T_mount` translation noise [m], scalar or (3,).
        X: current guess of `mount_T_device` (only its rotation and lever arm matter).

    Returns:
        (6, 6) covariance of `[rot (rad); trans (m)]` in `device_j` axes.
    """
    cov_B = _relative_covariance(as_pose3(B), _sigma3(sigma_device_rot), _sigma3(sigma_device_trans))
    cov_A = _relative_covariance(as_pose3(A), _sigma3(sigma_robot_rot), _sigma3(sigma_robot_trans))
    Ad = as_pose3(X).inverse().AdjointMap()
    return cov_B + Ad @ cov_A @ Ad.T


def motion_noise(
    A: PoseLike,
    B: PoseLike,
    sigma_device_rot: float | Sequence[float],
    sigma_device_trans: float | Sequence[float],
    sigma_robot_rot: float | Sequence[float],
    sigma_robot_trans: float | Sequence[float],
    X: PoseLike,
) -> np.ndarray:
    """Diagonal 1-sigma of the hand-eye residual: `sqrt(diag(motion_covariance(...)))`.

    See `motion_covariance` for the first-order model; the off-diagonal terms
    are dropped. Use with `gtsam.noiseModel.Diagonal.Sigmas(...)`.

    Returns:
        (6,) sigmas `[rot (rad) x3; trans (m) x3]` in `device_j` axes, each > 0.
    """
    cov = motion_covariance(A, B, sigma_device_rot, sigma_device_trans, sigma_robot_rot, sigma_robot_trans, X)
    return np.sqrt(np.maximum(np.diag(cov), 1e-24))
