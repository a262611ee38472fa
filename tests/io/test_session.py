"""Session reading: three bag formats alike, alignment against hand numbers, every rejection counted.

Bags are written with rosbags' own writers (rosbag2 MCAP and SQLite3, ROS 1),
kinematics are real Pinocchio on real URDFs (a tiny one written here, Pepper's).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from estimator.config import Config
from estimator.core import poses
from estimator.core.kinematics import RobotModel
from estimator.errors import SessionError
from estimator.io import messages as msgs
from estimator.io.bags import SessionWriter
from estimator.io.session import read_session
from estimator.sim.simulate import load_truth
from tests.support.paths import ROOT

ROS1 = get_typestore(Stores.ROS1_NOETIC)

# footprint --lift (prismatic z, at 1 m)--> torso --yaw (revolute z, at 0.2 m)--> head --fixed (0.1 m x)--> mount;
# and a wheel (continuous) off the chain. footprint_T_mount = [Rz(yaw), (0.1 cos yaw, 0.1 sin yaw, 1.2 + lift)].
TINY_URDF = """<?xml version="1.0"?>
<robot name="tiny">
  <link name="footprint"/><link name="torso"/><link name="head"/><link name="mount"/><link name="wheel"/>
  <joint name="lift" type="prismatic">
    <parent link="footprint"/><child link="torso"/><origin xyz="0 0 1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="0" upper="0.5" effort="10" velocity="1"/>
  </joint>
  <joint name="yaw" type="revolute">
    <parent link="torso"/><child link="head"/><origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <joint name="mount_fixed" type="fixed">
    <parent link="head"/><child link="mount"/><origin xyz="0.1 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="wheel" type="continuous">
    <parent link="footprint"/><child link="wheel"/><origin xyz="0 0.2 0.1" rpy="0 0 0"/><axis xyz="0 1 0"/>
  </joint>
</robot>
"""
LIFT = 0.1  # the standing pose of the lift, never reported


def hand_footprint_T_mount(yaw: float, lift: float = LIFT) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0, 0, yaw]).as_matrix()
    T[:3, 3] = [0.1 * math.cos(yaw), 0.1 * math.sin(yaw), 1.2 + lift]
    return T


def planar(x: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0, 0, yaw]).as_matrix()
    T[0, 3] = x
    return T


@pytest.fixture
def tiny_config(tmp_path: Path) -> Config:
    (tmp_path / "tiny.urdf").write_text(TINY_URDF)
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({"robot": {"urdf": "tiny.urdf", "mount_frame": "mount",
                                              "footprint_frame": "footprint", "standing_pose": {"lift": LIFT}}}))
    return Config.from_yaml(path)


@pytest.fixture
def hand_config(tiny_config: Config) -> Config:
    """The tiny robot, for the hand-number session: its joint states are 1 s apart."""
    return Config.from_dict({**tiny_config.to_dict(), "validation": {"max_gap": 3.5}})


# --- one small session, as a list of messages, written in any of the three formats -----------------

def device_q(k: int) -> np.ndarray:
    return Rotation.from_rotvec([0.0, 0.05 * k, 0.1]).as_quat()


# (kind, topic, stamp or log time [s], payload...)
SMALL = (
    [("pose", "/device/pose", s, "map", np.array([1.0 + 0.1 * k, 2.0, 0.5]), device_q(k))
     for k, s in enumerate([0.5, 1.0, 1.25, 2.5, 3.0, 3.5])]
    + [("joints", "/joint_states", 1.0, ["yaw"], [0.0]), ("joints", "/joint_states", 2.0, ["yaw"], [1.0]),
       ("joints", "/joint_states", 3.0, ["yaw"], [0.5])]
    + [("odom", "/odom", 0.5, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])),
       ("odom", "/odom", 3.5, np.array([3.0, 0.0, 0.0]), Rotation.from_rotvec([0, 0, 0.6]).as_quat())]
    + [("plane", "/floor", 1.1, np.array([0.0, 0.0, 2.0, 0.0])),
       ("plane", "/floor", 2.0, np.array([0.0, 0.0, 1.0, -0.1]))]
)
TYPES = {"pose": msgs.POSE_STAMPED, "joints": msgs.JOINT_STATE, "odom": msgs.ODOMETRY, "plane": msgs.PLANE}


def cdr(item) -> bytes:
    kind, _, stamp, *rest = item
    if kind == "raw":
        return rest[1]
    if kind == "pose":
        return msgs.encode_pose_stamped(stamp, rest[0], rest[1], rest[2])
    if kind == "joints":
        return msgs.encode_joint_state(stamp, rest[0], np.array(rest[1]))
    if kind == "odom":
        return msgs.encode_odometry(stamp, "odom", "footprint", rest[0], rest[1])
    return msgs.encode_plane(rest[0])


def ros1(item) -> bytes:
    """The same message as ROS 1 bytes (ROS 1 types: a Header with seq, no CDR)."""
    T = ROS1.types
    kind, _, stamp, *rest = item
    ns = int(round(stamp * 1e9))
    stamp_msg = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    header = T["std_msgs/msg/Header"](seq=0, stamp=stamp_msg,
                                      frame_id=rest[0] if kind == "pose" else "odom" if kind == "odom" else "")

    def pose(t, q):
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    if kind == "pose":
        msg = T[msgs.POSE_STAMPED](header=header, pose=pose(rest[1], rest[2]))
    elif kind == "joints":
        msg = T[msgs.JOINT_STATE](header=header, name=list(rest[0]), position=np.array(rest[1], dtype=float),
                                  velocity=np.zeros(0), effort=np.zeros(0))
    elif kind == "odom":
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = T[msgs.ODOMETRY](
            header=header, child_frame_id="footprint",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(rest[0], rest[1]), covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)))
    else:
        msg = T[msgs.PLANE](coef=np.array(rest[0], dtype=float))
    return bytes(ROS1.serialize_ros1(msg, TYPES[kind]))


def write_bag(path: Path, storage: str, items, log_times=None) -> Path:
    """Write messages (in list order, logged at their stamps unless given) as mcap, sqlite3 or ros1."""
    log_times = log_times or [item[2] for item in items]
    if storage == "ros1":
        path = path.with_suffix(".bag")
        writer = Ros1Writer(path)
        typestore, encode = ROS1, ros1
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Ros2Writer(path, version=9, storage_plugin=plugin)
        typestore, encode = msgs.TYPESTORE, cdr
    writer.open()
    conns = {}
    for item, log_time in zip(items, log_times):
        msgtype = item[3] if item[0] == "raw" else TYPES[item[0]]
        key = (item[1], msgtype)
        if key not in conns:
            conns[key] = writer.add_connection(item[1], msgtype, typestore=typestore)
        writer.write(conns[key], int(round(log_time * 1e9)), encode(item))
    writer.close()
    return path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_alignment_matches_hand_numbers(tmp_path, hand_config, storage):
    samples = read_session(write_bag(tmp_path / "s", storage, SMALL), hand_config)
    # Device poses at 0.5 and 3.5 are outside the joint span [1, 3].
    np.testing.assert_array_equal(samples.stamps, [1.0, 1.25, 2.5, 3.0])
    assert samples.report.stamps("outside_joint_span", "/device/pose") == [0.5, 3.5]
    assert samples.joint_names == ("yaw",)
    yaw = np.array([0.0, 0.25, 0.75, 0.5])  # linear between (1, 0), (2, 1), (3, 0.5)
    np.testing.assert_allclose(samples.joint_positions[:, 0], yaw, atol=1e-12)
    expect_fm = np.array([hand_footprint_T_mount(y) for y in yaw])
    np.testing.assert_allclose(samples.footprint_T_mount, expect_fm, atol=1e-12)
    # Odometry from (x 0, yaw 0) at 0.5 s to (x 3, yaw 0.6) at 3.5 s: x = t - 0.5, yaw = 0.2 (t - 0.5).
    expect_of = np.array([planar(t - 0.5, 0.2 * (t - 0.5)) for t in samples.stamps])
    np.testing.assert_allclose(samples.odom_T_footprint, expect_of, atol=1e-12)
    np.testing.assert_allclose(samples.odom_T_mount, expect_of @ expect_fm, atol=1e-12)
    # Floor: at 1.0 none logged yet (the first, normalised); then the latest at or before.
    np.testing.assert_allclose(samples.floor, [[0, 0, 1, 0], [0, 0, 1, 0], [0, 0, 1, -0.1], [0, 0, 1, -0.1]],
                               atol=1e-15)
    expect_md = poses.from_tq(np.array([[1.1, 2.0, 0.5], [1.2, 2.0, 0.5], [1.3, 2.0, 0.5], [1.4, 2.0, 0.5]]),
                              np.array([device_q(k) for k in (1, 2, 3, 4)]))
    np.testing.assert_allclose(samples.map_T_device, expect_md, atol=1e-15)
    assert samples.map_frame == "map" and samples.mount_frame == "mount"
    assert samples.segment.tolist() == [0, 0, 0, 0]


def test_three_formats_read_alike(tmp_path, hand_config):
    read = {s: read_session(write_bag(tmp_path / s, s, SMALL), hand_config) for s in ("mcap", "sqlite3", "ros1")}
    ref = read["mcap"]
    for storage in ("sqlite3", "ros1"):
        other = read[storage]
        for name in ("stamps", "map_T_device", "odom_T_mount", "footprint_T_mount", "floor", "joint_positions",
                     "segment"):
            np.testing.assert_array_equal(getattr(other, name), getattr(ref, name), err_msg=f"{storage}: {name}")
        assert other.report.as_dict() == ref.report.as_dict()


def test_config_floor_wins_and_no_odom_means_standing_base(tmp_path, hand_config):
    items = [i for i in SMALL if i[0] != "odom"]
    config = Config.from_dict({**hand_config.to_dict(), "floor": {"normal": [0, 2, 0], "offset": 1.0}})
    samples = read_session(write_bag(tmp_path / "s", "mcap", items), config)
    np.testing.assert_allclose(samples.floor, np.tile([0, 1, 0, 0.5], (len(samples), 1)))
    np.testing.assert_array_equal(samples.odom_T_footprint, np.tile(np.eye(4), (len(samples), 1, 1)))
    np.testing.assert_allclose(samples.odom_T_mount, samples.footprint_T_mount)


def test_stamp_order_not_arrival_order(tmp_path, hand_config):
    rng = np.random.default_rng(3)
    order = rng.permutation(len(SMALL))
    items = [SMALL[i] for i in order]
    log_times = [10.0 + 0.01 * k for k in range(len(items))]  # arrival order is the shuffled order
    path = write_bag(tmp_path / "s", "mcap", items, log_times)
    samples = read_session(path, hand_config)
    np.testing.assert_array_equal(samples.stamps, [1.0, 1.25, 2.5, 3.0])
    device_arrival = [i[2] for i in items if i[0] == "pose"]
    running = np.maximum.accumulate(device_arrival)
    late = [s for k, s in enumerate(device_arrival) if k and s < running[k - 1]]
    assert late and samples.report.stamps("out_of_order", "/device/pose") == late


# --- rejections in sessions -------------------------------------------------------------------------


def smooth_session(path: Path, n: int = 120, rate: float = 30.0, joint_rate: float = 50.0, extra=None):
    """A head yawing on the tiny robot, seen by a device far from the map origin."""
    with SessionWriter(path) as w:
        for k in range(int((n / rate + 0.2) * joint_rate) + 1):
            t = 9.9 + k / joint_rate
            w.joint_state("/joint_states", t, ["yaw", "wheel"], np.array([0.5 * math.sin(t), 7.0 * t]))
        for k in range(n):
            t = 10.0 + k / rate
            w.device_pose("/device/pose", t, "map", np.array([3.0 + 0.3 * math.sin(t), -2.0, 1.0]),
                          Rotation.from_rotvec([0, 0, 0.5 * math.sin(t)]).as_quat())
        if extra:
            extra(w)
    return path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_wrong_type_and_malformed_counted_at_log_time(tmp_path, hand_config, storage):
    items = SMALL + [
        ("raw", "/device/pose", 1.3, msgs.JOINT_STATE, msgs.encode_joint_state(1.3, ["yaw"], np.zeros(1))),
        ("raw", "/device/pose", 1.4, msgs.POSE_STAMPED, b"\x00\x01\x00\x00garbage"),
        ("raw", "/joint_states", 1.6, msgs.JOINT_STATE, b"\x00\x01"),
        ("raw", "/odom", 1.7, msgs.POSE_STAMPED,
         msgs.encode_pose_stamped(1.7, "odom", np.zeros(3), np.array([0, 0, 0, 1.0]))),
    ]
    samples = read_session(write_bag(tmp_path / "s", storage, items), hand_config)
    r = samples.report
    assert r.stamps("wrong_type", "/device/pose") == [1.3] and r.stamps("wrong_type", "/odom") == [1.7]
    details = {x.topic: x.detail for x in r.rejections if x.reason == "wrong_type"}
    assert details["/device/pose"] == "sensor_msgs/msg/JointState, expected geometry_msgs/msg/PoseStamped"
    assert r.stamps("malformed", "/device/pose") == [1.4]
    assert r.stamps("malformed", "/joint_states") == [1.6]
    np.testing.assert_array_equal(samples.stamps, [1.0, 1.25, 2.5, 3.0])  # the good messages all read


def test_duplicates_dropped_and_device_gap_starts_a_segment(tmp_path, tiny_config):
    def extra(w):
        w.device_pose("/device/pose", 10.5, "map", np.array([9.0, 9.0, 9.0]), np.array([0, 0, 0, 1.0]), log_time=10.6)

    path = tmp_path / "s"
    with SessionWriter(path) as w:
        for k in range(200):
            t = 9.9 + k / 50
            w.joint_state("/joint_states", t, ["yaw"], np.array([0.1 * t]))
        for t in [10.0 + k / 30 for k in range(30)] + [12.0 + k / 30 for k in range(30)]:
            w.device_pose("/device/pose", t, "map", np.array([1.0, 0.0, 1.0]), np.array([0, 0, 0, 1.0]))
        w.device_pose("/device/pose", 10.5, "map", np.array([9.0, 9.0, 9.0]), np.array([0, 0, 0, 1.0]), log_time=10.6)
    samples = read_session(path, tiny_config)
    assert len(samples) == 60
    assert samples.report.stamps("duplicate_stamp", "/device/pose") == [10.5]
    i = int(np.searchsorted(samples.stamps, 10.5))
    np.testing.assert_array_equal(samples.map_T_device[i][:3, 3], [1.0, 0.0, 1.0])  # the first one kept
    assert samples.report.stamps("gap", "/device/pose") == [pytest.approx(10.0 + 29 / 30)]
    assert samples.segment.tolist() == [0] * 30 + [1] * 30
    assert samples.map_segment.tolist() == [0] * 60  # the device kept its map through the silence


def test_joint_gap_drops_the_poses_inside_it(tmp_path, tiny_config):
    path = tmp_path / "s"
    with SessionWriter(path) as w:
        joint_t = [9.9 + k / 50 for k in range(60)] + [12.0 + k / 50 for k in range(60)]
        for t in joint_t:
            w.joint_state("/joint_states", t, ["yaw"], np.array([0.1 * t]))
        for k in range(90):
            t = 10.0 + k / 30
            w.device_pose("/device/pose", t, "map", np.array([1.0, 0.0, 1.0]), np.array([0, 0, 0, 1.0]))
    samples = read_session(path, tiny_config)
    last_before = joint_t[59]
    inside = [10.0 + k / 30 for k in range(90) if last_before < 10.0 + k / 30 < 12.0]
    np.testing.assert_allclose(samples.report.stamps("inside_gap", "/device/pose"), inside)
    assert samples.report.stamps("gap", "/joint_states") == [pytest.approx(last_before)]
    assert len(samples) == 90 - len(inside)
    assert samples.segment[0] == 0 and samples.segment[-1] == 1
    assert np.all(samples.stamps[samples.segment == 1] >= 12.0)
    assert not samples.map_segment.any()


def test_relocalization_jump_inside_dropped_segments_split(tmp_path, tiny_config):
    J = np.eye(4)
    J[:3, :3] = Rotation.from_rotvec([0, 0, 0.1]).as_matrix()
    J[:3, 3] = [0.5, -0.3, 0.0]
    path = tmp_path / "s"
    stamps = 10.0 + np.arange(150) / 30
    with SessionWriter(path) as w:
        for k in range(300):
            t = 9.9 + k / 50
            w.joint_state("/joint_states", t, ["yaw"], np.array([0.3 * math.sin(t)]))
        for k, t in enumerate(stamps):
            T = poses.from_tq(np.array([3.0 + 0.2 * math.sin(t), 1.0, 1.0]),
                              Rotation.from_rotvec([0, 0, 0.3 * math.sin(t)]).as_quat())
            if 50 <= k < 80:
                T = J @ T
            tr, q = poses.to_tq(T)
            w.device_pose("/device/pose", float(t), "map", tr, q)
    samples = read_session(path, tiny_config)
    r = samples.report
    assert r.stamps("relocalization_jump", "/device/pose") == [pytest.approx(stamps[50], abs=1e-9)]
    assert r.stamps("relocalization_return", "/device/pose") == [pytest.approx(stamps[80], abs=1e-9)]
    np.testing.assert_allclose(r.stamps("inside_relocalization_jump", "/device/pose"), stamps[50:80], atol=1e-9)
    assert len(samples) == 120
    assert samples.segment.tolist() == [0] * 50 + [1] * 70
    assert samples.map_segment.tolist() == [0] * 50 + [1] * 70


def test_unknown_and_continuous_joints(tmp_path, tiny_config):
    def extra(w):
        w.joint_state("/joint_states", 11.0 + 1 / 100, ["yaw", "not_in_urdf"], np.array([0.5 * math.sin(11.01), 1.0]))

    samples = read_session(smooth_session(tmp_path / "s", extra=extra), tiny_config)
    assert samples.report.count("unknown_joint", "/joint_states") == 1
    assert "not_in_urdf" in samples.report.rejections[0].detail
    assert samples.joint_names == ("yaw", "wheel")
    # The wheel turns 7 rad/s, reported unbounded: interpolated without wrapping, value = 7 t.
    np.testing.assert_allclose(samples.joint_positions[:, 1], 7.0 * samples.stamps, atol=1e-9)
    np.testing.assert_allclose(samples.joint_positions[:, 0], 0.5 * np.sin(samples.stamps), atol=1e-3)


def test_mount_stream_without_urdf(tmp_path):
    config_path = tmp_path / "config.yaml"
    config_path.write_text("robot:\n  urdf: null\n  mount_frame: hinge\nvalidation: {max_gap: 2.0}\n")
    config = Config.from_yaml(config_path)
    path = tmp_path / "s"
    with SessionWriter(path) as w:
        w.device_pose("/mount/pose", 1.0, "odom", np.zeros(3), np.array([0, 0, 0, 1.0]))
        w.device_pose("/mount/pose", 2.0, "odom", np.array([2.0, 0, 0]), Rotation.from_rotvec([0.4, 0, 0]).as_quat())
        for t in (0.9, 1.5, 1.75, 2.1):
            w.device_pose("/device/pose", t, "slam_map", np.array([t, 0, 0]), np.array([0, 0, 0, 1.0]))
    samples = read_session(path, config)
    np.testing.assert_array_equal(samples.stamps, [1.5, 1.75])
    assert samples.report.stamps("outside_mount_span", "/device/pose") == [0.9, 2.1]
    assert samples.footprint_T_mount is None and samples.floor is None
    expect = np.array([poses.from_tq(np.array([2 * f, 0, 0]), Rotation.from_rotvec([0.4 * f, 0, 0]).as_quat())
                       for f in (0.5, 0.75)])
    np.testing.assert_allclose(samples.odom_T_mount, expect, atol=1e-12)
    assert samples.map_frame == "slam_map" and samples.mount_frame == "hinge"


# --- errors -----------------------------------------------------------------------------------------


def test_missing_path(tmp_path, tiny_config):
    with pytest.raises(SessionError, match="session not found: .*nowhere"):
        read_session(tmp_path / "nowhere", tiny_config)


@pytest.mark.parametrize("make", ["empty_dir", "text_file_bag", "truncated_mcap"])
def test_unreadable_bag_named(tmp_path, tiny_config, make):
    if make == "empty_dir":
        path = tmp_path / "empty"
        path.mkdir()
    elif make == "text_file_bag":
        path = tmp_path / "notes.bag"
        path.write_text("not a bag at all\n")
    else:
        src = smooth_session(tmp_path / "good")
        path = tmp_path / "bad"
        path.mkdir()
        (path / "metadata.yaml").write_text((src / "metadata.yaml").read_text().replace("good", "bad"))
        data = (src / "good.mcap").read_bytes()
        (path / "bad.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(SessionError, match=f"{path.name}: not a readable bag"):
        read_session(path, tiny_config)


def test_no_device_pose(tmp_path, tiny_config):
    path = tmp_path / "s"
    with SessionWriter(path) as w:
        w.joint_state("/joint_states", 1.0, ["yaw"], np.zeros(1))
        w.device_pose("/device/pose", 1.0, "map", np.array([math.nan, 0, 0]), np.array([0, 0, 0, 1.0]))
    with pytest.raises(SessionError, match=r"no usable device pose on /device/pose \(1 messages\).*nan 1"):
        read_session(path, tiny_config)


def test_no_mount_stream_without_urdf(tmp_path):
    config_path = tmp_path / "config.yaml"
    config_path.write_text("robot: {urdf: null}\n")
    path = tmp_path / "s"
    with SessionWriter(path) as w:
        w.device_pose("/device/pose", 1.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]))
    with pytest.raises(SessionError, match="/mount/pose"):
        read_session(path, Config.from_yaml(config_path))


def test_clock_offset_hint_when_nothing_overlaps(tmp_path, tiny_config):
    path = tmp_path / "s"
    with SessionWriter(path) as w:
        w.joint_state("/joint_states", 100.0, ["yaw"], np.zeros(1))
        w.joint_state("/joint_states", 101.0, ["yaw"], np.zeros(1))
        w.device_pose("/device/pose", 1.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]))
    with pytest.raises(SessionError, match="clocks offset"):
        read_session(path, tiny_config)


# --- simulated sessions -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exact_bidir(simulated) -> Path:
    # Exact measurements; joint states at 300 Hz in phase with the 30 Hz device poses.
    return simulated("pepper", "bidir", 0, noise=False, joint_rate=300, joint_phase=0)


@pytest.fixture(scope="module")
def faults(simulated) -> Path:
    return simulated("pepper", "faults", 0)


def test_exact_session_gives_the_true_footprint(exact_bidir):
    """Acceptance: map_T_device * X^-1 * footprint_T_mount(q)^-1 is the true footprint, to 1e-9."""
    samples = read_session(exact_bidir / "session", Config.from_yaml(exact_bidir / "config.yaml"))
    truth = load_truth(exact_bidir)
    ext = yaml.safe_load((exact_bidir / "truth" / "extrinsic.yaml").read_text())
    X = poses.from_tq(np.array(ext["translation"]), np.array(ext["rotation_xyzw"]))
    assert len(samples) == len(truth.stamps) > 1000
    assert not samples.report.counts
    np.testing.assert_array_equal(samples.stamps, truth.stamps)
    map_T_footprint = samples.map_T_device @ poses.inverse(X) @ poses.inverse(samples.footprint_T_mount)
    assert np.abs(map_T_footprint - truth.map_T_footprint).max() < 1e-9


FAULT_REASONS = {  # scenario fault kind -> the reason the reader counts it under
    "nan_pose": "nan",
    "inf_pose": "nan",
    "zero_quaternion": "zero_quaternion",
    "quaternion_near_unit": "quaternion_normalised",
    "quaternion_far_from_unit": "quaternion_not_unit",
    "duplicate_stamp": "duplicate_stamp",
    "out_of_order": "out_of_order",
    "unknown_joint": "unknown_joint",
    "gap": "gap",
    "relocalization_jump": "relocalization_jump",
    "outside_joint_span": "outside_joint_span",
}


def test_every_fault_kind_has_a_reason(faults):
    scenario = yaml.safe_load((faults / "truth" / "scenario.yaml").read_text())
    assert {f["kind"] for f in scenario["faults"]} == set(FAULT_REASONS)


@pytest.fixture(scope="module")
def faults_read(faults):
    return read_session(faults / "session", Config.from_yaml(faults / "config.yaml")), load_truth(faults).scenario


@pytest.mark.parametrize("kind", sorted(FAULT_REASONS))
def test_fault_detected_with_its_stamp(faults_read, kind):
    samples, scenario = faults_read
    injected = [f for f in scenario["faults"] if f["kind"] == kind]
    assert injected
    reason = FAULT_REASONS[kind]
    same_reason = [f for f in scenario["faults"] if FAULT_REASONS[f["kind"]] == reason]  # nan and inf: "nan"
    for topic in {f["topic"] for f in injected}:
        want = sorted(f["stamp"] for f in same_reason if f["topic"] == topic)
        got = sorted(samples.report.stamps(reason, topic))
        np.testing.assert_allclose(got, want, atol=1e-9, err_msg=f"{kind} on {topic}")
        assert samples.report.count(reason, topic) == len(want)
    for stamp in (f["stamp"] for f in injected):  # a rejected pose never reaches the samples
        if reason not in ("quaternion_normalised", "duplicate_stamp", "out_of_order", "unknown_joint", "gap",
                          "relocalization_jump"):
            assert np.min(np.abs(samples.stamps - stamp)) > 1e-6


def test_relocalization_excursion_dropped_and_returned(faults_read):
    samples, scenario = faults_read
    (t0, t1), = scenario["jumps"]
    inside = samples.report.stamps("inside_relocalization_jump", "/device/pose")
    assert len(inside) > 30 and min(inside) == pytest.approx(t0) and max(inside) == pytest.approx(t1)
    assert not np.any((samples.stamps >= t0 - 1e-9) & (samples.stamps <= t1 + 1e-9))
    (back,) = samples.report.stamps("relocalization_return", "/device/pose")
    assert t1 < back < t1 + 0.05
    # Segments: before the gap, between the gap and the jump, after the return; map segments
    # only before the jump and after the return (the gap keeps the map).
    assert samples.segment[-1] == 2
    assert samples.map_segment.tolist() == (samples.stamps > t1).astype(int).tolist()


# --- speed ------------------------------------------------------------------------------------------


def test_100k_device_poses_in_seconds(tmp_path):
    """100k device poses (55 min at 30 Hz) with joints at 10 Hz, on Pepper."""
    n = 100_000
    config = Config.from_dict({"robot": {"urdf": str(ROOT / "config/robots/pepper.urdf"),
                                         "mount_frame": "Head", "footprint_frame": "base_footprint"}})
    path = tmp_path / "big"
    with SessionWriter(path) as w:
        quat = np.array([0.0, 0.0, 0.0, 1.0])
        for k in range(n):
            t = 1.0 + k / 30
            w.device_pose("/device/pose", t, "map", np.array([math.sin(0.1 * t), 0.0, 1.0]), quat)
        for k in range(n // 3 + 2):
            t = 0.95 + k / 10
            w.joint_state("/joint_states", t, ["HeadYaw", "HeadPitch"], np.array([0.5 * math.sin(0.1 * t), 0.1]))
    start = time.perf_counter()
    samples = read_session(path, config)
    elapsed = time.perf_counter() - start
    assert len(samples) == n and not samples.report.counts
    robot = RobotModel(config.robot)
    k = 77_777
    np.testing.assert_allclose(
        samples.footprint_T_mount[k],
        robot.footprint_T_mount({"HeadYaw": 0.5 * math.sin(0.1 * samples.stamps[k]), "HeadPitch": 0.1}), atol=1e-5)
    assert elapsed < 15.0, f"{elapsed:.1f} s"  # about 3 s here
