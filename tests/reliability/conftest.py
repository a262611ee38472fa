"""Fixtures of the reliability suite; helpers live in ``tests.support``.

The simulated sessions come from the top-level ``simulated`` fixture
(tests/conftest.py), shared with the rest of the test run.
"""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.kinematics import RobotModel
from estimator.io.calibfile import write_calibration
from tests.support.daemon import Scene
from tests.support.paths import ROOT

# The true mounting of the synthetic rover scenes: the shipped guess, a few degrees and 1-2 cm off.
SCENE_X_T = np.array([0.10, 0.015, 0.115])
SCENE_X_Q = np.array([0.51, -0.49, -0.5, 0.5]) / np.linalg.norm([0.51, -0.49, -0.5, 0.5])


@pytest.fixture
def rover_config(tmp_path: Path) -> Config:
    """The shipped rover (config/robots/rover.yaml) as a config file in tmp_path: no scouting, fast status and saves."""
    data = yaml.safe_load((ROOT / "config" / "robots" / "rover.yaml").read_text())
    data["robot"]["urdf"] = str(ROOT / "config" / "robots" / "rover.urdf")
    data["zenoh"] = {"multicast_scouting": False}
    data["daemon"] = {"status_period": 0.2, "state_period": 0.2}
    path = tmp_path / "rover.yaml"
    path.write_text(yaml.safe_dump(data))
    return Config.from_yaml(path)


@pytest.fixture
def scene(rover_config: Config) -> Scene:
    """A standing rover, its head panning and tilting, the device on it with ``SCENE_X``."""
    map_T_footprint = poses.from_tq(np.array([1.5, -0.5, 0.0]), np.array([0, 0, np.sin(0.4), np.cos(0.4)]))
    return Scene(RobotModel(rover_config.robot), poses.from_tq(SCENE_X_T, SCENE_X_Q), map_T_footprint)


@pytest.fixture
def scene_calibration(tmp_path: Path, scene: Scene) -> Path:
    """calib.yaml of the scene's true X (1 mm / 1 mrad)."""
    X = gtsam.Pose3(scene.X)
    cov = np.diag([1e-6] * 3 + [1e-6] * 3)
    return write_calibration(Calibration("pan_tilt_head", X, cov), tmp_path / "scene_calib.yaml")
