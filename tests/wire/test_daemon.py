"""The daemon end to end: real Zenoh peers on loopback, the rover URDF, the pass-through estimator."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.kinematics import RobotModel
from estimator.core.poses import matrix_from_tq, tq_from_matrix
from estimator.errors import ConfigError
from estimator.io import messages as msgs
from estimator.io.bags import SessionWriter
from estimator.io.calibfile import read_calibration, write_calibration
from estimator.sim.simulate import load_truth
from estimator.solve.passthrough import PassThroughEstimator
from estimator.wire import daemon as dm
from estimator.wire import echo as zecho
from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from estimator.wire.run import ESTIMATORS, make_estimator
from estimator.wire.zenoh_io import free_port
from tests.support.daemon import NO_SCOUTING, RawClient, running_daemon
from tests.support.paths import ROOT
from tests.support.processes import subprocess_env, wait_listening

GUESS_T = [0.09, 0.0, 0.10]
GUESS_Q = [0.5, -0.5, -0.5, 0.5]
CALIB_T = np.array([0.12, -0.01, 0.08])
CALIB_Q = np.array([0.5, -0.5, -0.5, 0.5])
JOINTS = {"pan": 0.3, "tilt": -0.2}


@pytest.fixture
def config(tmp_path) -> Config:
    data = {
        "robot": {"urdf": str(ROOT / "config" / "robots" / "rover.urdf"), "mount_frame": "pan_tilt_head",
                  "footprint_frame": "base_footprint"},
        "extrinsic_guess": {"translation": GUESS_T, "rotation_xyzw": GUESS_Q},
        "daemon": {"status_period": 0.1, "state_period": 0.2},
        "zenoh": {"multicast_scouting": False},
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    return Config.from_yaml(path)


@pytest.fixture
def calib_file(tmp_path) -> Path:
    X = gtsam.Pose3(gtsam.Rot3.Quaternion(CALIB_Q[3], *CALIB_Q[:3]), CALIB_T)
    cov = np.diag([1e-6, 2e-6, 3e-6, 1e-8, 2e-8, 3e-8])
    return write_calibration(Calibration("pan_tilt_head", X, cov), tmp_path / "calib.yaml")


def device_poses(n: int, t0: float = 50.0, dt: float = 1 / 30) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """A slow walk: (stamp, translation, quat_xyzw)."""
    out = []
    for i in range(n):
        yaw = 0.01 * i
        quat_xyzw = np.array([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
        out.append((t0 + i * dt, np.array([0.02 * i, 0.01 * i, 1.2]), quat_xyzw))
    return out


def write_session(path: Path, n: int = 30) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Write ``n`` device poses at 30 Hz with constant joints at 60 Hz (joints first at each instant)."""
    items = device_poses(n)
    with SessionWriter(path) as w:
        t = items[0][0] - 0.05
        while t < items[-1][0] + 0.05:
            w.joint_state("/joint_states", t, list(JOINTS), np.array(list(JOINTS.values())))
            t += 1 / 60
        for stamp, tr, q in items:
            w.device_pose("/device/pose", stamp, "hololens_map", tr, q)
        w.plane("/floor", items[0][0], np.array([0.0, 1.0, 0.0, 0.0]))
    return items


def expected_footprint(config: Config, t: np.ndarray, q: np.ndarray, X: np.ndarray) -> np.ndarray:
    robot = RobotModel(config.robot)
    return poses.from_tq(t, q) @ poses.inverse(X) @ poses.inverse(robot.footprint_T_mount(dict(JOINTS)))


def test_daemon_answers_every_device_pose_of_a_session(config, tmp_path, calib_file):
    items = write_session(tmp_path / "session", n=30)
    with running_daemon(config, tmp_path, calibration=calib_file) as (endpoint, keys, box):
        client = RawClient(endpoint, keys)
        try:
            result = zt.replay(tmp_path / "session", keys, 4.0, client.session, wait_subscribers=5.0)
            assert result.matched and result.counts["device/pose"] == 30
            answers = [client.footprint()[1] for _ in range(30)]
            status = client.status_where(lambda s: s["outputs"].get("footprint/pose", 0) == 30)
        finally:
            client.close()
    X = poses.from_tq(CALIB_T, CALIB_Q)
    stamps = [msgs.seconds_of(a.header.stamp) for a in answers]
    assert stamps == pytest.approx([s for s, _, _ in items], abs=1e-9)
    for answer, (_, t, q) in zip(answers, items):
        assert answer.header.frame_id == "hololens_map"
        got = msgs.pose_from_msg(answer)
        want = expected_footprint(config, t, q, X)
        assert np.allclose(poses.from_tq(got.translation, got.quat_xyzw), want, atol=1e-6)
        cov = np.asarray(answer.pose.covariance).reshape(6, 6)
        assert np.all(np.diag(cov) > 0) and np.allclose(cov, cov.T)
    assert status["inputs"]["device/pose"]["accepted"] == 30
    assert status["rejected"] == {}
    assert status["latency_ms"]["n"] == 30 and status["latency_ms"]["p99"] < 50
    assert status["health"]["state"] == "ok"
    assert status["calibration"]["translation"] == pytest.approx(CALIB_T.tolist())
    assert box["report"].outputs["footprint/pose"] == 30


def test_fast_pose_conversions_match_scipy():
    rng = np.random.default_rng(0)
    quats = [np.eye(4)[i] for i in range(4)] + [q / np.linalg.norm(q) for q in rng.normal(size=(200, 4))]
    for q in quats:
        t = rng.normal(size=3)
        T = matrix_from_tq(t, q)
        assert np.allclose(T, poses.from_tq(t, q), atol=1e-12)
        t2, q2 = tq_from_matrix(T)
        assert np.allclose(t2, t, atol=1e-12)
        assert q2[3] >= 0 and np.linalg.norm(q2) == pytest.approx(1.0)
        assert np.allclose(poses.from_tq(t2, q2), T, atol=1e-9)


@pytest.mark.parametrize("kind", ESTIMATORS)
def test_daemon_answers_a_simulated_session_close_to_the_truth(simulated, tmp_path, kind):
    """A simulated rover session replayed at 5x: every device pose answered, near the true footprint."""
    folder = simulated("rover", "bidir", 0, duration=5.0, noise=False)
    config = Config.from_yaml(folder / "config.yaml")
    config = dataclasses.replace(config, zenoh=NO_SCOUTING)
    truth = load_truth(folder)
    calibration = read_calibration(folder / "truth" / "extrinsic.yaml")
    estimator = make_estimator(kind, config, calibration)
    with running_daemon(config, tmp_path, estimator=estimator) as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            result = zt.replay(folder / "session", keys, 5.0, client.session, wait_subscribers=5.0)
            answers = [client.footprint()[1] for _ in range(result.counts["device/pose"])]
        finally:
            client.close()
    assert result.counts["device/pose"] == len(truth.stamps)
    stamps = np.array([msgs.seconds_of(a.header.stamp) for a in answers])
    assert np.allclose(stamps, truth.stamps, atol=1e-9)
    got = np.array([msgs.pose_from_msg(a).translation for a in answers])
    error = np.linalg.norm(got - truth.map_T_footprint[:, :3, 3], axis=1)
    # Exact inputs: exact answers where joint states bracket the pose's stamp. A pose
    # that arrives before the next joint state uses the last one held (about 10 ms old
    # at 100 Hz, more when the loaded test machine delays a joint state); the 5 s
    # choreography sweeps the head about 8x faster than the real one (~4 cm per 10 ms).
    assert np.min(error) < 1e-6
    assert np.median(error) < 0.005, np.median(error)
    assert np.max(error) < 0.1, np.max(error)


def test_loopback_latency_of_the_pose_path(config, tmp_path):
    with running_daemon(config, tmp_path) as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            joints = msgs.encode_joint_state(9.0, list(JOINTS), np.array(list(JOINTS.values())))
            client.put(zio.JOINT_STATES, joints)
            rtt = []
            for stamp, t, q in device_poses(100, t0=10.0):
                sent = time.perf_counter()
                client.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(stamp, "map", t, q))
                received, answer = client.footprint()
                assert msgs.seconds_of(answer.header.stamp) == pytest.approx(stamp, abs=1e-9)
                rtt.append(received - sent)
            status = client.status_where(lambda s: s["latency_ms"]["n"] == 100)
        finally:
            client.close()
    rtt_ms = np.asarray(rtt) * 1e3
    print(f"\nround trip pose -> footprint: p50 {np.percentile(rtt_ms, 50):.2f} ms, "
          f"p99 {np.percentile(rtt_ms, 99):.2f} ms; in-daemon p50 {status['latency_ms']['p50']:.3f} ms, "
          f"p99 {status['latency_ms']['p99']:.3f} ms")
    # Both peers share this process (and its GIL): loose bounds, real figures are printed.
    assert np.percentile(rtt_ms, 50) < 20
    assert 0 < status["latency_ms"]["p50"] < 20 and status["latency_ms"]["max"] >= status["latency_ms"]["p99"]


def _wrong_type_payload(kind: str) -> tuple[bytes, str]:
    """A valid message of another type (with its encoding) for each input key."""
    if kind == zio.FLOOR:
        return msgs.encode_pose_stamped(1.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0])), msgs.POSE_STAMPED
    return msgs.encode_plane(np.array([0.0, 0.0, 1.0, 0.0])), msgs.PLANE


def test_bad_payloads_are_counted_and_the_daemon_keeps_answering(config, tmp_path):
    with running_daemon(config, tmp_path) as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            for kind in zio.INPUT_KEYS:
                client.put(kind, b"\x00\x01\x00\x00\xff\xff\xff")  # truncated CDR
                raw, typename = _wrong_type_payload(kind)
                client.put(kind, raw, typename)
                client.put(kind, b'{"x": 1}', encoding=zio.JSON_ENCODING)
            nan_pose = msgs.encode_pose_stamped(5.0, "map", np.array([np.nan, 0, 0]), np.array([0, 0, 0, 1.0]))
            client.put(zio.DEVICE_POSE, nan_pose)
            client.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(6.0, "map", np.zeros(3), np.array([0, 0, 0, 2.0])))
            client.put(zio.JOINT_STATES, msgs.encode_joint_state(6.0, ["no_such_joint"], np.array([1.0])))
            client.put(zio.FLOOR, msgs.encode_plane(np.array([0.0, 0.0, 0.0, 1.0])))
            good = msgs.encode_pose_stamped(7.0, "map", np.array([1.0, 2.0, 1.0]), np.array([0, 0, 0, 1.0]))
            client.put(zio.DEVICE_POSE, good)
            _, answer = client.footprint()
            assert msgs.seconds_of(answer.header.stamp) == pytest.approx(7.0)
            client.put(zio.DEVICE_POSE, good)  # a duplicate stamp: dropped, no answer
            later = msgs.encode_pose_stamped(7.1, "map", np.array([1.0, 2.0, 1.0]), np.array([0, 0, 0, 1.0]))
            client.put(zio.DEVICE_POSE, later)
            _, answer = client.footprint()
            assert msgs.seconds_of(answer.header.stamp) == pytest.approx(7.1)
            status = client.status_where(lambda s: s["inputs"]["device/pose"]["received"] == 8)
        finally:
            client.close()
    rejected = status["rejected"]
    for kind in zio.INPUT_KEYS:
        assert rejected[kind]["decode_error"] == 1, kind
        assert rejected[kind]["wrong_type"] == 2, kind
    assert rejected["device/pose"]["nan"] == 1
    assert rejected["device/pose"]["quaternion_not_unit"] == 1
    assert rejected["device/pose"]["duplicate_stamp"] == 1
    assert rejected["joint_states"]["unknown_joint"] == 1
    assert rejected["floor"]["zero_normal"] == 1
    assert status["inputs"]["device/pose"] == {"received": 8, "accepted": 2, "rejected": 6,
                                               "rate_hz": status["inputs"]["device/pose"]["rate_hz"]}
    assert status["outputs"]["footprint/pose"] == 2


def test_a_restarted_clock_starts_a_fresh_stream(config, tmp_path):
    """Out of order by a little: dropped; far back (a session replayed again): answered."""
    with running_daemon(config, tmp_path, state_file="") as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            answered = []
            for stamp in (100.0, 100.1, 100.05, 3.0, 3.1):
                payload = msgs.encode_pose_stamped(stamp, "map", np.zeros(3), np.array([0, 0, 0, 1.0]))
                client.put(zio.DEVICE_POSE, payload)
            for _ in range(4):
                answered.append(msgs.seconds_of(client.footprint()[1].header.stamp))
            status = client.status_where(lambda s: s["inputs"]["device/pose"]["received"] == 5)
        finally:
            client.close()
    assert answered == pytest.approx([100.0, 100.1, 3.0, 3.1])
    assert status["rejected"]["device/pose"] == {"out_of_order": 1}
    assert status["notes"]["device/pose"]["clock_reset"] == 1


def test_joint_groups_sharing_a_stamp_are_not_duplicates(config, tmp_path):
    with running_daemon(config, tmp_path, state_file="") as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            for names, values in ((["pan"], [0.3]), (["tilt"], [-0.2]), (["tilt"], [-0.2])):
                client.put(zio.JOINT_STATES, msgs.encode_joint_state(5.0, names, np.array(values)))
            # Keys are separate streams (no order between them): the joints first, for sure.
            client.status_where(lambda s: s["inputs"]["joint_states"]["received"] == 3)
            stamp, t, q = device_poses(1, t0=5.0)[0]
            client.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(stamp, "map", t, q))
            _, answer = client.footprint()
            status = client.status_where(lambda s: s["inputs"]["device/pose"]["accepted"] == 1)
        finally:
            client.close()
    assert status["inputs"]["joint_states"]["accepted"] == 2
    assert status["rejected"]["joint_states"] == {"duplicate_stamp": 1}
    got = msgs.pose_from_msg(answer)
    want = expected_footprint(config, t, q, poses.from_tq(np.array(GUESS_T), np.array(GUESS_Q)))
    assert np.allclose(poses.from_tq(got.translation, got.quat_xyzw), want, atol=1e-6)


class FlakyEstimator(PassThroughEstimator):
    """Raises on every second device pose and in every health() call."""

    def on_device_pose(self, pose):
        if int(round(pose.stamp * 10)) % 2:
            raise RuntimeError("Indeterminant linear system")
        return super().on_device_pose(pose)

    def health(self):
        raise ZeroDivisionError("health is broken")


def test_estimator_exceptions_are_counted_not_fatal(config, tmp_path):
    estimator = FlakyEstimator(config)
    with running_daemon(config, tmp_path, estimator=estimator, state_file="") as (endpoint, keys, box):
        client = RawClient(endpoint, keys)
        try:
            for i in range(10):
                client.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(1.0 + 0.1 * i, "map", np.array([0.01 * i, 0, 1]),
                                                                     np.array([0, 0, 0, 1.0])))
            answers = [msgs.seconds_of(client.footprint()[1].header.stamp) for _ in range(5)]
            status = client.status_where(lambda s: s["estimator_errors"].get("on_device_pose") == 5)
        finally:
            client.close()
    assert answers == pytest.approx([1.0, 1.2, 1.4, 1.6, 1.8])
    assert status["estimator_errors"]["health"] >= 1
    assert "RuntimeError" in status["last_error"] or "ZeroDivisionError" in status["last_error"]
    assert status["health"] == {} or status["health"]["state"] == "failed"
    assert box["report"].state_file is None


def test_state_is_saved_on_stop_and_restored_on_start(config, tmp_path, calib_file):
    state_file = tmp_path / "robot.state.yaml"
    with running_daemon(config, tmp_path, calibration=calib_file, state_file=state_file) as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            for stamp, t, q in device_poses(5, t0=1.0):
                client.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(stamp, "map", t, q))
                client.footprint()
            client.status_where(lambda s: s["state_saves"] >= 1)  # the periodic save ran
        finally:
            client.close()
    saved = yaml.safe_load(state_file.read_text())
    assert saved["estimator"] == "PassThroughEstimator"
    assert saved["state"]["poses"] == 5
    assert saved["state"]["mount_T_device"]["translation"] == pytest.approx(CALIB_T.tolist())
    assert not list(tmp_path.glob(".robot.state.yaml.*"))  # no temporary left behind

    # Restart without --calibration: the saved X wins over the config's extrinsic_guess.
    with running_daemon(config, tmp_path, state_file=state_file) as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            stamp, t, q = device_poses(1, t0=2.0)[0]
            client.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(stamp, "map", t, q))
            _, answer = client.footprint()
            status = client.status_where(lambda s: s["health"].get("poses") == 6)
        finally:
            client.close()
    assert status["restored"] is True
    got = msgs.pose_from_msg(answer)
    want = poses.from_tq(t, q) @ poses.inverse(poses.from_tq(CALIB_T, CALIB_Q)) @ poses.inverse(
        RobotModel(config.robot).footprint_T_mount({}))
    assert np.allclose(poses.from_tq(got.translation, got.quat_xyzw), want, atol=1e-6)
    assert yaml.safe_load(state_file.read_text())["state"]["poses"] == 6


def test_an_unreadable_state_file_is_moved_aside(config, tmp_path):
    state_file = tmp_path / "robot.state.yaml"
    state_file.write_text("slamcal_daemon_state: [unterminated")
    with running_daemon(config, tmp_path, state_file=state_file) as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            status = client.status_where(lambda s: True)
        finally:
            client.close()
    assert status["restored"] is False
    assert (tmp_path / "robot.state.yaml.unreadable").read_text() == "slamcal_daemon_state: [unterminated"
    assert yaml.safe_load(state_file.read_text())["slamcal_daemon_state"] == 1


def test_calibration_is_latched_for_late_joiners(config, tmp_path, calib_file):
    with running_daemon(config, tmp_path, calibration=calib_file, prefix="robots/rover1") as (endpoint, keys, _):
        time.sleep(0.2)  # the daemon has published /calibration before this peer exists
        late = zio.open_session(NO_SCOUTING, connect=[endpoint])
        try:
            deadline = time.monotonic() + 5
            replies: list = []
            while not replies and time.monotonic() < deadline:  # the queryable's declaration travels too
                replies = [r.ok for r in late.get(keys.calibration, timeout=1.0) if r.ok is not None]
            lines: list[str] = []
            zecho.echo(late, "calibration", keys, lines.append, count=1, timeout=3.0)
        finally:
            zio.close_quietly(late)
    assert len(replies) == 1
    msg = msgs.deserialize(replies[0].payload.to_bytes(), msgs.POSE_WITH_COVARIANCE)
    assert msg.header.frame_id == "pan_tilt_head"
    value = msgs.pose_from_msg(msg)
    assert value.translation == pytest.approx(CALIB_T)
    assert np.diag(np.asarray(msg.pose.covariance).reshape(6, 6)) == pytest.approx([1e-6, 2e-6, 3e-6, 1e-8, 2e-8, 3e-8])
    assert yaml.safe_load(lines[0])["frame"] == "pan_tilt_head"


def test_bad_prefix_and_mismatched_calibration_are_config_errors(config, tmp_path, calib_file):
    with pytest.raises(ConfigError, match="prefix"):
        dm.run_daemon(config, make_estimator("pass-through", config, None), prefix="bad//prefix",
                      stop_event=threading.Event())
    other = tmp_path / "other.yaml"
    data = yaml.safe_load(calib_file.read_text())
    data["mount_frame"] = "base_link"
    other.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="mount_frame"):
        make_estimator("pass-through", config, read_calibration(other))


def test_the_run_command_stops_cleanly_on_sigterm(config, tmp_path):
    port = free_port()
    state_file = tmp_path / "cli.state.yaml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "run", "--config", str(config.source),
         "--listen", f"tcp/127.0.0.1:{port}", "--state-file", str(state_file), "--prefix", "cli/test"],
        cwd=tmp_path, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_listening(proc, port, timeout=20.0)
        client = RawClient(f"tcp/127.0.0.1:{port}", zio.Keys("cli/test"))
        try:
            client.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(3.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0])))
            _, answer = client.footprint(timeout=5)
            assert msgs.seconds_of(answer.header.stamp) == pytest.approx(3.0)
        finally:
            client.close()
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert "cli/test/footprint/pose: 1 published" in stdout
    assert yaml.safe_load(state_file.read_text())["state"]["poses"] == 1
