"""A standing base whose odometry jitters still gets its robot-world factors (one Y per still stretch)."""

from __future__ import annotations

import dataclasses

import numpy as np

from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.solve.calibrate import hold_still_odometry, static_stretches
from estimator.solve.plan import catalogue, nominal_x, synthetic_samples


def _jittered(robots_dir, base: bool):
    config = Config.from_yaml(robots_dir / "pepper.yaml")
    robot = RobotModel(config.robot)
    motions = [m for m in catalogue(robot, config, base=True) if m.name in ("HeadPitch", "base_turn")]
    samples = synthetic_samples(robot, nominal_x(config), motions if base else motions[:1], floor=False)
    rng = np.random.default_rng(0)
    odom = samples.odom_T_footprint.copy()
    odom[:, :2, 3] += rng.normal(0.0, 0.001, (len(samples), 2))  # 1 mm white noise: a jittering standing base
    return samples, dataclasses.replace(samples, odom_T_footprint=odom,
                                        odom_T_mount=odom @ samples.footprint_T_mount)


def test_jitter_breaks_the_still_stretch_and_averaging_restores_it(robots_dir) -> None:
    clean, noisy = _jittered(robots_dir, base=False)
    assert static_stretches(clean, 0.1).count == 1
    assert static_stretches(noisy, 0.1).count == 0  # the jitter exceeds the 2 mm test somewhere
    held = hold_still_odometry(noisy)
    stretches = static_stretches(held, 0.1)
    assert stretches.count == 1 and len(stretches.samples) > 0.9 * len(held)
    # The mean replaces the jitter: within 1 mm / sqrt(N) of the true pose.
    np.testing.assert_allclose(held.odom_T_footprint[:, :2, 3], 0.0, atol=5e-4)


def test_a_moving_base_keeps_its_odometry(robots_dir) -> None:
    _, noisy = _jittered(robots_dir, base=True)
    held = hold_still_odometry(noisy)
    yaw = np.arctan2(held.odom_T_footprint[:, 1, 0], held.odom_T_footprint[:, 0, 0])
    turning = np.abs(np.gradient(np.unwrap(yaw), held.stamps)) > 0.05
    assert turning.sum() > 50
    np.testing.assert_array_equal(held.odom_T_footprint[turning], noisy.odom_T_footprint[turning])


def test_samples_without_odometry_noise_are_returned_as_they_are(robots_dir) -> None:
    clean, _ = _jittered(robots_dir, base=False)
    assert hold_still_odometry(clean) is clean
