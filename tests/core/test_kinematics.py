"""RobotModel (Pinocchio on the shipped URDFs) against transforms worked out by hand.

The hand numbers are read off the URDFs:
- rover.urdf: base_footprint -(0, 0, 0.10)-> base_link -(0.10, 0, 0.10)-> mast_link
  -(0, 0, 0.60), pan about z-> pan_link -(0.03, 0, 0.05), tilt about y-> pan_tilt_head;
  wheels at (0, +-0.22, 0) from base_link, continuous about y.
- pepper.urdf: base_footprint is a child of Tibia at (0, 0, -0.334); KneePitch
  (Pelvis -> Tibia) at (0, 0, -0.268) about y; HipPitch (Hip -> Pelvis) at
  (0, 0, -0.079) about y; HipRoll (torso -> Hip) at (2e-05, 0, -0.139) about x;
  HeadYaw (torso -> Neck) at (-0.038, 0, 0.1699) about z; HeadPitch (Neck -> Head)
  at the same point about y.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from estimator.config import Config, RobotConfig
from estimator.core.kinematics import RobotModel
from estimator.errors import ConfigError


def trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    return T


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    T[0:2, 0:2] = [[c, -s], [s, c]]
    return T


@pytest.fixture(scope="module")
def rover(robots_dir) -> RobotModel:
    return RobotModel(Config.from_yaml(robots_dir / "rover.yaml").robot)


@pytest.fixture(scope="module")
def pepper(robots_dir) -> RobotModel:
    return RobotModel(Config.from_yaml(robots_dir / "pepper.yaml").robot)


def rover_by_hand(pan: float, tilt: float) -> np.ndarray:
    return trans(0.10, 0, 0.80) @ rot_z(pan) @ trans(0.03, 0, 0.05) @ rot_y(tilt)


@pytest.mark.parametrize("pan, tilt", [(0.0, 0.0), (0.7, 0.0), (0.0, -0.5), (-1.9, 0.6), (2.5, -0.75)])
def test_rover_head_matches_the_urdf_numbers(rover, pan, tilt):
    got = rover.footprint_T_mount({"pan": pan, "tilt": tilt})
    np.testing.assert_allclose(got, rover_by_hand(pan, tilt), atol=1e-12)
    # The head origin stays on a 3 cm circle around the pan axis, 0.85 m up.
    np.testing.assert_allclose(got[:3, 3], [0.10 + 0.03 * math.cos(pan), 0.03 * math.sin(pan), 0.85], atol=1e-12)


def test_rover_chain_is_pan_then_tilt(rover):
    assert rover.chain_joints == ("pan", "tilt")
    assert set(rover.joint_names) == {"pan", "tilt", "wheel_left_joint", "wheel_right_joint"}


def test_pepper_head_neutral(pepper):
    got = pepper.footprint_T_mount({})
    # torso is 0.334 + 0.268 + 0.079 + 0.139 = 0.82 m up and 2e-05 m back; the head joints 0.1699 m above it.
    np.testing.assert_allclose(got, trans(-0.038 - 2e-05, 0, 0.82 + 0.1699), atol=1e-12)


@pytest.mark.parametrize("yaw, pitch", [(0.5, 0.0), (0.0, 0.4), (-1.2, -0.6), (2.0, 0.6)])
def test_pepper_head_turned(pepper, yaw, pitch):
    got = pepper.footprint_T_mount({"HeadYaw": yaw, "HeadPitch": pitch})
    want = trans(-0.03802, 0, 0.9899) @ rot_z(yaw) @ rot_y(pitch)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_pepper_legs_are_on_the_chain(pepper):
    """The footprint hangs below the legs: Hip/Knee joints move the head relative to it."""
    roll, hip, knee, yaw, pitch = 0.1, 0.2, -0.15, 0.3, -0.2
    got = pepper.footprint_T_mount(
        {"HipRoll": roll, "HipPitch": hip, "KneePitch": knee, "HeadYaw": yaw, "HeadPitch": pitch}
    )
    # Walk up from the footprint through each joint's inverse, then down to the head.
    footprint_T_tibia = trans(0, 0, 0.334)
    tibia_T_pelvis = np.linalg.inv(trans(0, 0, -0.268) @ rot_y(knee))
    pelvis_T_hip = np.linalg.inv(trans(0, 0, -0.079) @ rot_y(hip))
    hip_T_torso = np.linalg.inv(trans(2e-05, 0, -0.139) @ rot_x(roll))
    torso_T_head = trans(-0.038, 0, 0.1699) @ rot_z(yaw) @ rot_y(pitch)
    want = footprint_T_tibia @ tibia_T_pelvis @ pelvis_T_hip @ hip_T_torso @ torso_T_head
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert set(pepper.chain_joints) == {"HeadYaw", "HeadPitch", "HipRoll", "HipPitch", "KneePitch"}


def test_batch_matches_single_calls(pepper, rover):
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.5, 0.5, (6, 2))
    for model, names in ((pepper, ("HeadYaw", "HeadPitch")), (rover, ("pan", "tilt"))):
        batch = model.footprint_T_mount_batch(names, q)
        for row, T in zip(q, batch):
            np.testing.assert_allclose(T, model.footprint_T_mount(dict(zip(names, row))), atol=1e-12)


def test_unknown_frame_is_named(robots_dir):
    urdf = robots_dir / "rover.urdf"
    with pytest.raises(ConfigError, match="robot.mount_frame.*'head_that_is_not_there'"):
        RobotModel(RobotConfig(urdf=urdf, mount_frame="head_that_is_not_there", footprint_frame="base_footprint"))
    with pytest.raises(ConfigError, match="robot.footprint_frame.*'floor_link'"):
        RobotModel(RobotConfig(urdf=urdf, mount_frame="pan_tilt_head", footprint_frame="floor_link"))


def test_unknown_joint_is_named(rover, robots_dir):
    with pytest.raises(ConfigError, match="'elbow'"):
        rover.footprint_T_mount({"pan": 0.1, "elbow": 0.2})
    with pytest.raises(ConfigError, match="'elbow'"):
        rover.footprint_T_mount_batch(("pan", "elbow"), np.zeros((2, 2)))
    config = Config.from_yaml(robots_dir / "rover.yaml").robot
    with pytest.raises(ConfigError, match="standing_pose.*'elbow'"):
        RobotModel(dataclasses.replace(config, standing_pose={"elbow": 0.0}))


def test_continuous_wheels_take_two_values_and_one_angle(rover):
    """Wheels are Pinocchio's (cos, sin) joints; slamcal sets them by angle, any angle."""
    for name in ("wheel_left_joint", "wheel_right_joint"):
        jid = rover.model.getJointId(name)
        assert rover.model.nqs[jid] == 2 and rover.model.nvs[jid] == 1
    head = {"pan": 0.4, "tilt": -0.3}
    with_wheels = rover.footprint_T_mount({**head, "wheel_left_joint": 5.0, "wheel_right_joint": -12.0})
    np.testing.assert_allclose(with_wheels, rover_by_hand(0.4, -0.3), atol=1e-12)
    batch = rover.footprint_T_mount_batch(("wheel_left_joint", "pan", "tilt"), np.array([[7.0, 0.4, -0.3]]))
    np.testing.assert_allclose(batch[0], rover_by_hand(0.4, -0.3), atol=1e-12)
    q = rover.configuration({"wheel_left_joint": 2.0})
    idx = rover.model.idx_qs[rover.model.getJointId("wheel_left_joint")]
    np.testing.assert_allclose(q[idx:idx + 2], [math.cos(2.0), math.sin(2.0)], atol=1e-15)


@pytest.mark.parametrize("angle", [0.0, 1.0, math.pi, 4.0, -7.0, 20.0])
def test_a_wheel_as_the_mount_turns_by_its_angle(robots_dir, angle):
    """With a wheel link as the mount, the (cos, sin) pair must give back the angle."""
    wheel = RobotModel(RobotConfig(urdf=robots_dir / "rover.urdf", mount_frame="wheel_left_link",
                                   footprint_frame="base_footprint"))
    assert wheel.chain_joints == ("wheel_left_joint",)
    got = wheel.footprint_T_mount({"wheel_left_joint": angle})
    np.testing.assert_allclose(got, trans(0, 0.22, 0.10) @ rot_y(angle), atol=1e-12)
    batch = wheel.footprint_T_mount_batch(("wheel_left_joint",), np.array([[angle]]))
    np.testing.assert_allclose(batch[0], got, atol=1e-12)


def test_pepper_omni_wheels_do_not_move_the_head(pepper):
    wheels = {"WheelFL": 1.0, "WheelFR": -2.0, "WheelB": 3.5}
    for name in wheels:
        assert pepper.model.nqs[pepper.model.getJointId(name)] == 2
    np.testing.assert_allclose(pepper.footprint_T_mount({"HeadYaw": 0.3, **wheels}),
                               pepper.footprint_T_mount({"HeadYaw": 0.3}), atol=1e-12)


@pytest.mark.parametrize("name", ["pepper", "rover"])
def test_shipped_guess_is_a_hololens_in_front_of_the_head(robots_dir, name):
    """Device x = -mount y, device y = mount z, device z = -mount x; 9 cm ahead, 10 cm up."""
    guess = Config.from_yaml(robots_dir / f"{name}.yaml").extrinsic_guess
    x, y, z, w = guess.rotation_xyzw
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(guess.translation, [0.09, 0.0, 0.10])
