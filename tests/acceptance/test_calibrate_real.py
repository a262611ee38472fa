"""Calibration on real recordings made by other labs (shared/data/real): data nobody here made."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np

from estimator.config import Config
from estimator.io.session import read_session
from estimator.io.trajectories import import_trajectories
from estimator.solve.calibrate import calibrate
from tests.support.paths import REAL_DATA

REAL = REAL_DATA  # shared/data/real beside the checkout


def _calibrate(mount: Path, device: Path, fmt: str, out: Path):
    session = import_trajectories(mount, device, fmt, out)
    config = Config.from_yaml(out / "config.yaml")
    samples = read_session(session, config, None)
    return calibrate(samples, config)


def test_ethz_robot_arm_calibrates_with_small_residuals(tmp_path: Path) -> None:
    folder = REAL / "ethz_handeye_2017" / "robot_arm_real"
    result = _calibrate(folder / "robot_arm_complete_bag_color_and_ir_base_link_sr300_hinge.csv",
                        folder / "robot_arm_complete_bag_color_and_ir_target_ir.csv", "csv", tmp_path)
    res = result.residuals
    # Sub-degree, sub-centimetre: the median motion residual (RMS: 0.8 deg, 1.4 cm, outliers of
    # the target tracker included).
    assert res["motion_rotation_median"] < math.radians(1.0)
    assert res["motion_translation_median"] < 0.01
    assert res["motion_rotation_rms"] < math.radians(1.0)
    assert not result.calibration.undetermined


def test_jhu_arm_lands_near_the_published_solution(tmp_path: Path) -> None:
    folder = REAL / "jhu_camodocal_arm_artag"
    pairs = folder / "TransformPairsInput.yml"
    result = _calibrate(pairs, pairs, "opencv", tmp_path)
    published = np.array([
        [-0.98070575963746975, 0.18408167030060724, 0.06580388797960135, 0.0078462443596179002],
        [0.04992619906205302, -0.089600998786831365, 0.99472560822752454, 0.083531588496032982],
        [0.1890068455403392, 0.97881847125794519, 0.078681717464412104, -0.0087184693633301849],
        [0.0, 0.0, 0.0, 1.0]])
    X = result.calibration.mount_T_device
    dt = np.linalg.norm(np.asarray(X.translation()) - published[:3, 3])
    dr = np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(published[:3, :3]).between(X.rotation())))
    # The tag poses are noisy (degrees) and the published X is another solver's answer whose own
    # residuals are 4.4 deg / 18 mm (SOURCE.txt): a few degrees and centimetres, 10 deg / 3 cm.
    assert dt < 0.03 and dr < math.radians(10.0)
    # ... and slamcal's answer explains the motions better than the published one does.
    assert result.residuals["motion_rotation_median"] < math.radians(4.4)
    assert result.residuals["motion_translation_median"] < 0.018
