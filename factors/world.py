"""Robot-world hand-eye residual (AX = YB) for stretches where the base stands still.

While the base does not move, the robot's odometry frame and the device's map
are related by one fixed transform Y = map_T_odom, so every single sample k
gives ``map_T_device(k) = Y * odom_T_mount(k) * X``. Each residual then
carries one sample's noise only, with no differencing: the estimate uses
every sample as an independent measurement, which motion pairs cannot.

Residual ``e = Logmap(map_T_device^-1 * Y * odom_T_mount * X)`` (6,), GTSAM
order ``[rot (rad); trans (m)]`` in device axes. Right perturbations:
``de/dX = Jr^-1(e)``, ``de/dY = Jr^-1(e) Ad((odom_T_mount X)^-1)``.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from ._lie import PoseLike, as_pose3


def world_error(map_T_device: PoseLike, odom_T_mount: PoseLike, Y: gtsam.Pose3, X: gtsam.Pose3,
                H: list | None = None) -> np.ndarray:
    """``Logmap(map_T_device^-1 Y odom_T_mount X)``; ``H[0]`` = de/dY, ``H[1]`` = de/dX when asked."""
    return _error(as_pose3(map_T_device).inverse(), as_pose3(odom_T_mount), Y, X, H)


def _error(D_inv: gtsam.Pose3, M: gtsam.Pose3, Y: gtsam.Pose3, X: gtsam.Pose3, H: list | None) -> np.ndarray:
    MX = M.compose(X)
    E = D_inv.compose(Y).compose(MX)
    if H is None:
        return gtsam.Pose3.Logmap(E)
    J = np.zeros((6, 6), order="F")
    e = gtsam.Pose3.Logmap(E, J)
    if len(H) < 2:
        H.extend([None] * (2 - len(H)))
    H[0] = J @ MX.inverse().AdjointMap()
    H[1] = J
    return e


def _callback(D_inv: gtsam.Pose3, M: gtsam.Pose3, key_y: int, key_x: int,
              this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
    return _error(D_inv, M, values.atPose3(key_y), values.atPose3(key_x), H)


def world_factor(key_y: int, key_x: int, map_T_device: PoseLike, odom_T_mount: PoseLike,
                 noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """The AX = YB factor on Y = map_T_odom (key_y) and X = mount_T_device (key_x) for one sample."""
    fn = partial(_callback, as_pose3(map_T_device).inverse(), as_pose3(odom_T_mount), int(key_y), int(key_x))
    return gtsam.CustomFactor(noise, [int(key_y), int(key_x)], fn)
