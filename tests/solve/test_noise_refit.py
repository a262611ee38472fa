"""The noise refit of offline calibration: rotation and translation each at the noise its residuals show."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from estimator.config import Config
from estimator.io.session import read_session
from estimator.solve.calibrate import calibrate


def _errors(X: gtsam.Pose3, X_true: np.ndarray) -> np.ndarray:
    """tx..rz errors in mount axes [m, rad]."""
    dt = np.asarray(X.translation()) - X_true[:3, 3]
    dr = gtsam.Rot3.Logmap(gtsam.Rot3(X.rotation().matrix() @ X_true[:3, :3].T))
    return np.r_[dt, dr]


def _tracker_pair(tmp_path: Path, seed: int, translation_noise: float) -> tuple:
    """Two rigidly attached trackers (60 s, 30 Hz) as a session: the device's path noisy, its turns as configured."""
    from scipy.spatial.transform import Rotation

    from estimator.io.trajectories import import_trajectories, write_tum

    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 60.0, 1 / 30)

    def wander(amplitude: float) -> np.ndarray:
        v = np.zeros((len(t), 3))
        for _ in range(6):
            f = rng.uniform(0.05, 0.4)
            v += rng.normal(0, amplitude, 3) * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, 3))
        return v

    odom_T_mount = np.tile(np.eye(4), (len(t), 1, 1))
    odom_T_mount[:, :3, :3] = Rotation.from_rotvec(wander(0.5)).as_matrix()
    odom_T_mount[:, :3, 3] = wander(0.5)
    X = np.eye(4)
    X[:3, :3] = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix()
    X[:3, 3] = [0.3, -0.1, 0.2]
    map_T_odom = np.eye(4)
    map_T_odom[:3, :3] = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    map_T_odom[:3, 3] = [1.0, 2.0, 3.0]
    noise = np.tile(np.eye(4), (len(t), 1, 1))
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.0005, (len(t), 3))).as_matrix()  # the configured 0.5 mrad
    noise[:, :3, 3] = rng.normal(0, translation_noise, (len(t), 3))
    map_T_device = map_T_odom @ odom_T_mount @ X @ noise
    write_tum(tmp_path / "mount.tum", t, odom_T_mount)
    write_tum(tmp_path / "device.tum", t, map_T_device)
    session = import_trajectories(tmp_path / "mount.tum", tmp_path / "device.tum", "tum", tmp_path / "out")
    config = Config.from_yaml(tmp_path / "out" / "config.yaml")
    return config, read_session(session, config), X


@pytest.mark.parametrize("seed", [0, 2])
def test_noisy_paths_do_not_drag_the_rotation(tmp_path: Path, seed: int) -> None:
    """Translations 20x noisier than configured, rotations as configured: each part gets its own noise gain.

    One gain for both (the 6-D residual's, about 12x) would weight the noisy
    translations 150x too heavily against the turns and pull the rotation
    through the lever arm: 0.09-0.14 deg off on these seeds, against 0.01-0.02.
    """
    from estimator.solve import calibrate as cal
    from estimator.solve.pairs import select_pairs

    config, samples, X_true = _tracker_pair(tmp_path, seed, translation_noise=0.02)
    result = calibrate(samples, config)
    res = result.residuals
    assert 12.0 < res["noise_scale_translation"] < 30.0  # 20x on the device path
    assert 0.4 < res["noise_scale_rotation"] < 0.9  # below 1: the config also expects 0.7 mrad of mount noise
    e = _errors(result.calibration.mount_T_device, X_true)
    # The single-gain refinement, for comparison.
    pairs = select_pairs(samples, config)
    X0, _ = cal.closed_form_start(samples, pairs, config)
    X1, terms = cal.refine(samples, pairs, X0, config)
    gain = terms.motion_whitened_median / cal.CHI6_MEDIAN_NORM
    X_single, _ = cal.refine(samples, pairs, X1, config, (gain, gain))
    e_single = _errors(X_single, X_true)
    assert np.linalg.norm(e[3:]) < math.radians(0.03)
    assert np.linalg.norm(e[3:]) < 0.3 * np.linalg.norm(e_single[3:])
    assert np.linalg.norm(e[:3]) < 0.012  # the lever arm: to about a centimetre, as with one gain
