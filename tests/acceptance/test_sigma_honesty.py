"""Honest sigma on three robots, the UR5 arm (a real URDF the calibration was not tuned for) among them: `bidir`.

Over SEEDS seeds (24 s sessions), each parameter's reported sigma must be
between 0.5x and 2x the RMS of its errors against the truth, its mean error
within 3 / sqrt(20) = 0.67 sigma (three standard errors of a mean over 20
seeds: no bias), and at most 2 of the 120 errors beyond 3 sigma (a normal
puts 0.3 % there).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.sim.simulate import load_truth
from estimator.solve.calibrate import calibrate_session
from tests.support.paths import ROOT

pytestmark = pytest.mark.slow

SEEDS = range(200, 220)


@pytest.mark.parametrize("robot", ["ur5", "pepper", "rover"])
def test_bidir_sigmas_match_the_spread_of_the_errors(simulated, robot: str) -> None:
    errors, sigmas = [], []
    for seed in SEEDS:
        folder = simulated(ROOT / "config" / "robots" / f"{robot}.yaml", "bidir", seed, duration=24.0)
        config = Config.from_yaml(folder / "config.yaml")
        result = calibrate_session(folder / "session", config, RobotModel(config.robot))
        X = result.calibration.mount_T_device.matrix()
        truth = load_truth(folder).extrinsic
        dr = Rotation.from_matrix(X[:3, :3] @ truth[:3, :3].T).as_rotvec()
        errors.append(np.concatenate([X[:3, 3] - truth[:3, 3], dr]))
        sigmas.append(list(result.calibration.std.values()))
    E, S = np.array(errors), np.array(sigmas)
    ratio = S.mean(axis=0) / np.sqrt((E**2).mean(axis=0))
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    assert np.all(np.abs(E.mean(axis=0)) <= 3.0 / np.sqrt(len(SEEDS)) * S.mean(axis=0)), E.mean(axis=0) / S.mean(axis=0)
    assert (np.abs(E / S) > 3.0).sum() <= 2
