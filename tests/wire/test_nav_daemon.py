"""The daemon's navigation outputs over real Zenoh: <prefix>/tf, /pose (latched), /initialpose, tracking loss, state."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml
import zenoh

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.kinematics import RobotModel
from estimator.io import messages as msgs
from estimator.solve import navframe as nf
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_estimator, make_localizer
from tests.support.daemon import Client, running_daemon
from tests.support.nav_world import tour, y_up
from tests.support.paths import ROOT

X_T = np.array([0.12, -0.01, 0.08])
X_Q = np.array([0.5, -0.5, -0.5, 0.5])
JOINTS = {"pan": 0.3, "tilt": -0.2}
DEVICE_MAP = y_up(0.7, (0.5, -1.2, 0.3))  # devicemap_T_map
MAP_T_ODOM = nf.lift((-1.0, 0.5, 0.4))  # the odometry's origin in map
ODOM_FRAME, BASE_FRAME = "wheel_odom", "base_link"  # named by the odometry messages, used on /tf


@pytest.fixture
def config(tmp_path) -> Config:
    data = {
        "robot": {"urdf": str(ROOT / "config" / "robots" / "rover.urdf"), "mount_frame": "pan_tilt_head",
                  "footprint_frame": "base_footprint"},
        "daemon": {"status_period": 0.1, "state_period": 0.2},
        "nav": {"tf_rate": 20.0, "transform_tolerance": 0.5},
        "zenoh": {"multicast_scouting": False},
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    return Config.from_yaml(path)


class Robot:
    """A rover driving ``tour`` in map, its odometry exact, its device in a y-up map; streams at its own pace."""

    def __init__(self, config: Config, start: float = 20.0) -> None:
        self.model = RobotModel(config.robot)
        self.X = poses.from_tq(X_T, X_Q)
        self.F = self.model.footprint_T_mount(JOINTS)
        self.start = start

    def truth(self, t: float) -> nf.Planar:
        return tour(t - self.start)

    def odom(self, t: float) -> np.ndarray:
        return poses.inverse(MAP_T_ODOM) @ nf.lift(self.truth(t))

    def device(self, t: float) -> np.ndarray:
        return DEVICE_MAP @ nf.lift(self.truth(t)) @ self.F @ self.X

    def send(self, client: Client, t0: float, t1: float, device: bool = True, pace: float = 1.0) -> None:
        """Odometry at 50 Hz and joints at 50 Hz from t0 to t1; device poses at 25 Hz when ``device``."""
        t = t0
        k = 0
        if device and t0 == self.start:
            # Joint states and device poses travel on separate keys: the first pose finds its joints.
            client.joints(t0 - 0.01, JOINTS)
            time.sleep(0.2)
        while t < t1 - 1e-6:
            client.joints(t, JOINTS)
            tr, q = poses.to_tq(self.odom(t))
            client.put(zio.ODOM, msgs.encode_odometry(t, ODOM_FRAME, BASE_FRAME, tr, q))
            if device and k % 2 == 0:
                tr, q = poses.to_tq(self.device(t))
                client.pose(t, tr, q, frame="map")  # the device calls its own map "map" too
            k += 1
            t += 0.02
            time.sleep(0.02 / pace)


class Listener:
    """/tf and /pose as they arrive."""

    def __init__(self, session: zenoh.Session, keys: zio.Keys) -> None:
        self.tf: list[tuple[float, msgs.TransformValue]] = []
        self.poses: list[object] = []
        self._lock = threading.Lock()

        def on_tf(sample: zenoh.Sample) -> None:
            values = msgs.transforms_from_msg(msgs.deserialize(sample.payload.to_bytes(), msgs.TF_MESSAGE))
            with self._lock:
                self.tf += [(time.monotonic(), v) for v in values]

        def on_pose(sample: zenoh.Sample) -> None:
            with self._lock:
                self.poses.append(msgs.deserialize(sample.payload.to_bytes(), msgs.POSE_WITH_COVARIANCE))

        self.subs = [session.declare_subscriber(keys.tf, on_tf), session.declare_subscriber(keys.pose, on_pose)]

    def map_odom(self) -> list[tuple[float, msgs.TransformValue]]:
        with self._lock:
            return [(r, v) for r, v in self.tf if v.child == ODOM_FRAME]

    def close(self) -> None:
        zio.close_quietly(*self.subs)


def calibration() -> Calibration:
    X = gtsam.Pose3(gtsam.Rot3.Quaternion(X_Q[3], *X_Q[:3]), X_T)
    return Calibration("pan_tilt_head", X, np.diag([1e-8] * 3 + [1e-10] * 3))


def initial_pose_payload(stamp: float, T: nf.Planar, frame: str = "map", sigma: float = 0.01) -> bytes:
    t, q = poses.tq_from_matrix(nf.lift(T))
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = cov[5, 5] = sigma**2
    return msgs.encode_pose_with_covariance(stamp, frame, np.array(t), np.array(q), cov)


def start(config: Config, tmp_path: Path, **kwargs):
    estimator = make_estimator("pass-through", config, calibration())
    return running_daemon(config, tmp_path, estimator=estimator, nav=make_localizer(config), **kwargs)


def test_map_odom_on_tf_composes_with_odometry_to_the_truth(config, tmp_path):
    robot = Robot(config)
    with start(config, tmp_path) as (endpoint, keys, box):
        client = Client(endpoint, keys)
        listener = Listener(client.session, keys)
        initial = client.session.declare_publisher(keys.initialpose)
        try:
            robot.send(client, 20.0, 20.5)
            initial.put(initial_pose_payload(20.48, robot.truth(20.48)), encoding=zio.cdr_encoding(
                msgs.POSE_WITH_COVARIANCE))
            robot.send(client, 20.5, 24.0)
            time.sleep(0.3)
            status = client.status_where(lambda s: s["nav"]["tracking"] == "ok" and s["nav"]["anchor"] == "initialpose")
        finally:
            listener.close()
            client.close()
    mo = listener.map_odom()
    assert mo, "no map -> odom on /tf"
    assert {v.parent for _, v in mo} == {"map"}
    later = [v for _, v in mo if v.stamp > 21.5 + 0.5]
    assert len(later) > 50
    for v in later:
        # The true map -> odom is constant (exact odometry): every map -> odom sent is it.
        T = nf.planar(poses.from_tq(v.translation, v.quat_xyzw))
        assert math.hypot(T[0] - nf.planar(MAP_T_ODOM)[0], T[1] - nf.planar(MAP_T_ODOM)[1]) < 2e-3
        assert abs(nf.wrap(T[2] - nf.planar(MAP_T_ODOM)[2])) < 1e-3
    # Per pose: the device stamp plus the tolerance; re-sends: the robot's latest time plus it. Never older
    # than the odometry sent so far: a consumer never extrapolates.
    stamps = sorted(v.stamp for _, v in mo)
    assert stamps[-1] == pytest.approx(24.0 - 0.02 + 0.5, abs=0.03)
    assert status["nav"]["frames"] == ["map", ODOM_FRAME]
    assert box["report"].outputs["tf"] >= len(stamps) - 5
    assert status["nav"]["map_T_devicemap"]["level"] == "footprints"
    M = poses.from_tq(np.array(status["nav"]["map_T_devicemap"]["translation"]),
                      np.array(status["nav"]["map_T_devicemap"]["rotation_xyzw"]))
    assert np.allclose(M, poses.inverse(DEVICE_MAP), atol=5e-3)


def test_pose_is_planar_in_map_and_kept_for_late_joiners(config, tmp_path):
    robot = Robot(config)
    with start(config, tmp_path) as (endpoint, keys, box):
        client = Client(endpoint, keys)
        try:
            robot.send(client, 20.0, 21.0)
            time.sleep(0.3)
            late = zio.open_session(config.zenoh, connect=[endpoint])
            try:
                replies = [r.ok for r in late.get(keys.pose, timeout=3.0) if r.ok is not None]
            finally:
                zio.close_quietly(late)
        finally:
            client.close()
    assert replies, "no /pose for a late joiner"
    msg = msgs.deserialize(replies[-1].payload.to_bytes(), msgs.POSE_WITH_COVARIANCE)
    v = msgs.pose_from_msg(msg)
    assert msg.header.frame_id == "map"
    assert v.translation[2] == 0.0
    T = poses.from_tq(v.translation, v.quat_xyzw)
    assert abs(T[2, 2] - 1.0) < 1e-12  # no roll or pitch
    cov = msgs.covariance_from_msg(msg)
    assert cov[0, 0] > 0 and cov[1, 1] > 0 and cov[5, 5] > 0 and cov[2, 2] == cov[3, 3] == cov[4, 4] == 0
    # No initial pose: the first footprint is the origin; this one is the truth seen from it.
    stamp = msgs.seconds_of(msg.header.stamp)
    expect = nf.between(robot.truth(20.0), robot.truth(stamp))
    assert math.hypot(T[0, 3] - expect[0], T[1, 3] - expect[1]) < 1e-3


def test_bad_initial_poses_are_named_rejections_and_a_good_one_reanchors(config, tmp_path):
    robot = Robot(config)
    with start(config, tmp_path) as (endpoint, keys, box):
        client = Client(endpoint, keys)
        listener = Listener(client.session, keys)
        initial = client.session.declare_publisher(keys.initialpose)
        enc = zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE)
        try:
            robot.send(client, 20.0, 20.6)
            initial.put(initial_pose_payload(20.5, robot.truth(20.5), frame="odom"), encoding=enc)
            initial.put(initial_pose_payload(20.5, (math.nan, 0.0, 0.0)), encoding=enc)
            bad_cov = msgs.encode_pose_with_covariance(20.5, "map", np.zeros(3), np.array([0, 0, 0, 1.0]),
                                                       -np.eye(6))
            initial.put(bad_cov, encoding=enc)
            initial.put(b"\x00\x01\x00\x00garbage", encoding=enc)
            initial.put(msgs.encode_plane(np.array([0, 0, 1.0, 0])), encoding=zio.cdr_encoding(msgs.PLANE))
            robot.send(client, 20.6, 21.2)
            initial.put(initial_pose_payload(21.18, robot.truth(21.18)), encoding=enc)
            robot.send(client, 21.2, 22.0)
            status = client.status_where(lambda s: s["nav"]["anchor"] == "initialpose"
                                         and s["rejected"].get("initialpose", {}).get("wrong_type"))
        finally:
            listener.close()
            client.close()
    rejected = status["rejected"]["initialpose"]
    assert rejected == {"wrong_frame": 1, "nan": 1, "bad_covariance": 1, "decode_error": 1, "wrong_type": 1}
    assert status["inputs"]["initialpose"] == {**status["inputs"]["initialpose"], "received": 6, "accepted": 1}
    assert status["estimator_errors"] == {}
    last = listener.poses[-1]
    T = nf.planar(poses.from_tq(*[getattr(msgs.pose_from_msg(last), k) for k in ("translation", "quat_xyzw")]))
    truth = robot.truth(msgs.seconds_of(last.header.stamp))
    assert math.hypot(T[0] - truth[0], T[1] - truth[1]) < 2e-3


def test_tracking_loss_keeps_tf_coming_and_status_says_lost(config, tmp_path):
    robot = Robot(config)
    with start(config, tmp_path) as (endpoint, keys, box):
        client = Client(endpoint, keys)
        listener = Listener(client.session, keys)
        try:
            robot.send(client, 20.0, 21.0)
            robot.send(client, 21.0, 23.0, device=False)  # the device is lost; the robot drives on
            status = client.status_where(lambda s: s["nav"]["tracking"] == "lost")
            assert status["nav"]["lost_for_s"] > 0.4
            robot.send(client, 23.0, 24.0)
            back = client.status_where(lambda s: s["nav"]["tracking"] == "ok" and s["nav"]["losses"] == 1)
        finally:
            listener.close()
            client.close()
    mo = listener.map_odom()
    during = [v for r, v in mo if 21.5 < v.stamp - 0.5 < 23.0]
    assert len(during) > 20  # re-sent through the loss (20 Hz, 2 s)
    # Stamped the robot's latest time plus the tolerance: they keep ahead of the odometry.
    assert max(v.stamp for v in during) > 22.9 + 0.5 - 0.1
    # The pose followed odometry meanwhile (exact odometry: exact), and its covariance grew.
    lost_poses = [p for p in listener.poses if 21.5 < msgs.seconds_of(p.header.stamp) < 23.0]
    assert len(lost_poses) > 10
    c0, c1 = (msgs.covariance_from_msg(lost_poses[i]) for i in (0, -1))
    assert c1[0, 0] + c1[1, 1] > c0[0, 0] + c0[1, 1]
    assert back["nav"]["relocalizations"] == 0 and back["nav"]["same_map_returns"] == 1


def test_the_navigation_map_is_saved_and_restored(config, tmp_path):
    robot = Robot(config)
    state_file = tmp_path / "nav.state.yaml"
    with start(config, tmp_path, state_file=state_file) as (endpoint, keys, box):
        client = Client(endpoint, keys)
        initial = client.session.declare_publisher(keys.initialpose)
        try:
            robot.send(client, 20.0, 20.5)
            initial.put(initial_pose_payload(20.48, robot.truth(20.48)),
                        encoding=zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE))
            robot.send(client, 20.5, 22.0)
            before = client.status_where(lambda s: s["nav"]["anchor"] == "initialpose" and s["state_saves"] >= 1)
        finally:
            client.close()
    saved = yaml.safe_load(state_file.read_text())
    assert saved["nav"]["segments"][0]["anchored_by"] == "initialpose"
    with start(config, tmp_path, state_file=state_file) as (endpoint, keys, box):
        client = Client(endpoint, keys)
        listener = Listener(client.session, keys)
        try:
            robot.send(client, 22.5, 23.5)
            after = client.status_where(lambda s: s["nav"]["tracking"] == "ok")
        finally:
            listener.close()
            client.close()
    assert after["nav"]["restored"] and after["nav"]["anchor"].startswith("state")
    assert after["nav"]["relocalizations"] == 0
    a, b = before["nav"]["map_T_devicemap"], after["nav"]["map_T_devicemap"]
    assert np.allclose(a["translation"], b["translation"], atol=1e-9)
    first = nf.planar(poses.from_tq(listener.map_odom()[0][1].translation, listener.map_odom()[0][1].quat_xyzw))
    assert math.hypot(first[0] - nf.planar(MAP_T_ODOM)[0], first[1] - nf.planar(MAP_T_ODOM)[1]) < 2e-3


def test_mutated_initial_poses_never_take_the_daemon_down(config, tmp_path):
    """Fuzzing: 600 mutated PoseWithCovarianceStamped payloads on <prefix>/initialpose, then a good one."""
    from tests.support.fuzz import mutate

    rng = np.random.default_rng(5)
    robot = Robot(config)
    seeds = [initial_pose_payload(float(rng.uniform(0, 100)), tuple(rng.normal(size=3)),
                                  frame=str(rng.choice(["map", "odom", ""]))) for _ in range(8)]
    with start(config, tmp_path) as (endpoint, keys, box):
        client = Client(endpoint, keys)
        initial = client.session.declare_publisher(keys.initialpose, congestion_control=zenoh.CongestionControl.BLOCK,
                                                   reliability=zenoh.Reliability.RELIABLE)
        enc = zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE)
        try:
            robot.send(client, 20.0, 20.4)
            for i in range(600):
                _, payload = mutate(seeds[i % len(seeds)], rng, seeds)
                initial.put(payload, encoding=enc)
            robot.send(client, 20.4, 20.8)
            initial.put(initial_pose_payload(20.78, robot.truth(20.78)), encoding=enc)
            robot.send(client, 20.8, 21.4)
            # (the status' nav block is the localizer's report of its last health call: wait for one after)
            status = client.status_where(lambda s: s["inputs"]["initialpose"]["received"] == 601
                                         and s["nav"].get("pose", {}).get("stamp", 0) > 21.2, timeout=20.0)
        finally:
            client.close()
    counts = status["inputs"]["initialpose"]
    assert counts["accepted"] + counts["rejected"] == 601
    assert status["estimator_errors"] == {} and status["last_error"] is None
    assert "internal_error" not in status["rejected"].get("initialpose", {})
    assert status["nav"]["tracking"] == "ok" and status["health"]["state"] == "ok"
    # The last (good) one anchors the map: the pose now is the truth.
    p = status["nav"]["pose"]
    truth = robot.truth(p["stamp"])
    assert math.hypot(p["x"] - truth[0], p["y"] - truth[1]) < 0.01, (p, truth)


def test_tf_and_pose_on_the_bridge_profile(tmp_path):
    """Under ``ros.profile: bridge`` the navigation streams are ROS topics: ``/robot1/tf``, ``/robot1/pose``."""
    data = {
        "robot": {"urdf": str(ROOT / "config" / "robots" / "rover.urdf"), "mount_frame": "pan_tilt_head",
                  "footprint_frame": "base_footprint"},
        "daemon": {"status_period": 0.1},
        "ros": {"profile": "bridge", "namespace": "robot1"},
        "zenoh": {"multicast_scouting": False},
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    config = Config.from_yaml(path)
    robot = Robot(config)
    bridge_keys = zio.Keys("robot1")  # the bridge's keys of /robot1/odom, /robot1/tf, ...: the same names
    with start(config, tmp_path) as (endpoint, _, box):
        client = Client(endpoint, bridge_keys)
        listener = Listener(client.session, bridge_keys)
        initial = client.session.declare_publisher(bridge_keys.initialpose)
        try:
            robot.send(client, 20.0, 20.5)
            initial.put(initial_pose_payload(20.48, robot.truth(20.48)),
                        encoding=zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE))
            robot.send(client, 20.5, 21.5)
            time.sleep(0.3)
        finally:
            listener.close()
            client.close()
    mo = [v for _, v in listener.map_odom() if v.stamp > 21.0 + 0.5]
    assert mo, "no map -> odom on robot1/tf"
    T = nf.planar(poses.from_tq(mo[-1].translation, mo[-1].quat_xyzw))
    assert math.hypot(T[0] - nf.planar(MAP_T_ODOM)[0], T[1] - nf.planar(MAP_T_ODOM)[1]) < 2e-3
    assert listener.poses and listener.poses[-1].header.frame_id == "map"
    assert box["report"].outputs["tf"] > 0 and box["report"].inputs["initialpose"]["accepted"] == 1
