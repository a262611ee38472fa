"""replay / record / echo over real Zenoh sessions (peers on loopback, no multicast)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from estimator.config import TopicsConfig
from estimator.errors import ConfigError, SessionError
from estimator.io import messages as msgs
from estimator.io.bags import SessionWriter, SplitBagWriter
from estimator.wire import echo as zecho
from estimator.wire import record as zrec
from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from tests.support.daemon import NO_SCOUTING
from tests.support.paths import ROOT
from tests.support.processes import subprocess_env, wait_listening


@pytest.fixture
def peers():
    """Two Zenoh peers on loopback: (listener, connector, endpoint)."""
    ep = f"tcp/127.0.0.1:{zio.free_port()}"
    a = zio.open_session(NO_SCOUTING, listen=[ep])
    b = zio.open_session(NO_SCOUTING, connect=[ep])
    yield a, b, ep
    zio.close_quietly(b, a)


def wait_matched(*publishers, timeout: float = 5.0) -> None:
    """Wait until every publisher sees a subscriber (declarations travel asynchronously)."""
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in publishers):
        assert time.monotonic() < deadline, "no subscriber matched"
        time.sleep(0.01)


def get_until_replied(session: zenoh.Session, key: str, timeout: float = 5.0) -> list:
    """``session.get`` until a queryable answers (its declaration travels asynchronously)."""
    deadline = time.monotonic() + timeout
    while True:
        replies = [r.ok for r in session.get(key, timeout=1.0) if r.ok is not None]
        if replies or time.monotonic() > deadline:
            return replies
        time.sleep(0.02)


def write_session(path: Path, n: int = 40, dt: float = 0.02, storage: StoragePlugin = StoragePlugin.MCAP) -> Path:
    """A small session: n device poses and joint states, odometry, one floor."""
    rng = np.random.default_rng(0)
    t0 = 1000.0
    items = []
    for i in range(n):
        t = t0 + i * dt
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        items.append(("/device/pose", msgs.POSE_STAMPED, t,
                      msgs.encode_pose_stamped(t, "map", rng.normal(size=3), q)))
        items.append(("/joint_states", msgs.JOINT_STATE, t + 0.001,
                      msgs.encode_joint_state(t + 0.001, ["pan", "tilt"], rng.normal(size=2))))
        if i % 4 == 0:
            items.append(("/odom", msgs.ODOMETRY, t + 0.002,
                          msgs.encode_odometry(t + 0.002, "odom", "base_footprint", rng.normal(size=3), [0, 0, 0, 1])))
    items.append(("/floor", msgs.PLANE, t0, msgs.encode_plane(np.array([0.0, 0.0, 1.0, 0.0]))))
    if storage == StoragePlugin.MCAP:
        with SessionWriter(path) as w:
            for topic, typ, t, raw in items:
                w.write_raw(topic, typ, t, raw)
    else:
        with Writer(path, version=9, storage_plugin=storage) as w:
            conns = {}
            for topic, typ, t, raw in items:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, typ, typestore=msgs.TYPESTORE)
                w.write(conns[topic], int(round(t * 1e9)), raw)
    return path


def read_raw(path: Path) -> dict[str, list[bytes]]:
    """Payloads per topic, in log-time order."""
    out: dict[str, list[bytes]] = {}
    with AnyReader([path], default_typestore=msgs.TYPESTORE) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(bytes(raw))
    return out


# --------------------------------------------------------------------------- zenoh_io


@pytest.mark.parametrize("prefix", ["", "/slamcal", "slamcal/", "a//b", "robots/*", "a/**", "x$y", "@admin", "a b"])
def test_bad_prefix_is_a_config_error(prefix):
    with pytest.raises(ConfigError, match="prefix") as info:
        zio.check_prefix(prefix)
    assert info.value.exit_status == 2


def test_keys_and_topic_mapping():
    keys = zio.Keys("robots/pepper1")
    assert keys.device_pose == "robots/pepper1/device/pose"
    assert keys.footprint_pose == "robots/pepper1/footprint/pose"
    assert keys.calibration == "robots/pepper1/calibration"
    assert keys.status == "robots/pepper1/status"
    assert keys.relative("robots/pepper1/joint_states") == "joint_states"
    assert keys.relative("other/joint_states") is None
    topics = TopicsConfig(device_pose="/hololens/pose", joint_states="/robot/joints")
    assert zio.topic_to_relative("/hololens/pose", topics) == "device/pose"
    assert zio.topic_to_relative("/robot/joints", topics) == "joint_states"
    assert zio.topic_to_relative("/footprint/pose", topics) == "footprint/pose"
    assert zio.topic_to_relative("/calibration", topics) == "calibration"
    assert zio.topic_to_relative("/extra/thing", topics) == "extra/thing"
    assert zio.relative_to_topic("device/pose", topics) == "/hololens/pose"
    assert zio.relative_to_topic("odom", topics) == "/odom"
    assert zio.relative_to_topic("status", topics) == "/status"


def test_encoding_names_the_ros_type():
    enc = zio.cdr_encoding(msgs.POSE_STAMPED)
    assert str(enc) == "application/cdr;geometry_msgs/msg/PoseStamped"
    assert zio.type_from_encoding(enc) == msgs.POSE_STAMPED
    assert zio.type_from_encoding("application/cdr") is None
    assert zio.type_from_encoding("application/json") is None
    assert zio.is_cdr("application/cdr") and not zio.is_cdr("zenoh/bytes")


def test_bad_endpoint_is_a_config_error():
    with pytest.raises(ConfigError, match="endpoint"):
        zio.open_session(NO_SCOUTING, connect=["nonsense"])


def test_a_port_in_use_is_a_config_error(peers):
    _, _, endpoint = peers
    with pytest.raises(ConfigError, match="Address already in use"):
        zio.open_session(NO_SCOUTING, listen=[endpoint])


def test_latched_value_reaches_a_late_get(peers):
    a, b, _ = peers
    pub = zio.LatchedPublisher(a, "slamcal/calibration", zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE))
    try:
        raw = msgs.encode_pose_with_covariance(1.0, "head", np.array([0.1, 0.2, 0.3]), np.array([0, 0, 0, 1.0]),
                                               np.eye(6) * 1e-4)
        pub.put(raw)
        replies = get_until_replied(b, "slamcal/calibration")
        assert [bytes(r.payload.to_bytes()) for r in replies] == [raw]
        assert zio.type_from_encoding(replies[0].encoding) == msgs.POSE_WITH_COVARIANCE
    finally:
        pub.undeclare()


# --------------------------------------------------------------------------- replay / record


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_replay_record_round_trip_loses_nothing(tmp_path, peers, storage):
    a, b, _ = peers
    session = write_session(tmp_path / "in", n=40, storage=storage)
    keys = zio.Keys("slamcal")
    recorder = zrec.Recorder(a, tmp_path / "rec", keys, split_every=0.1)
    recorder.start()
    try:
        result = zt.replay(session, keys, 2.0, b, wait_subscribers=3.0)
        assert result.matched
        deadline = time.monotonic() + 5
        while sum(recorder.counts.values()) < sum(result.counts.values()) and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        recorded = recorder.stop()
    original = read_raw(session)
    assert result.counts == {"device/pose": 40, "joint_states": 40, "odom": 10, "floor": 1}
    assert recorded.counts == result.counts
    assert recorded.files > 1  # the 0.4 s replay spans several 0.1 s splits
    assert read_raw(recorded.path) == original  # same payload bytes, same order per topic
    meta = yaml.safe_load((recorded.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == 91
    assert not (recorded.path / ".partial").exists()


def test_replay_at_full_speed_loses_nothing_to_a_slow_subscriber_when_it_closes(tmp_path, peers):
    """A subscriber slower than replay: the tail still queued when replay returns gets out before the close."""
    a, _, ep = peers
    names = [f"joint_{k:03d}" for k in range(400)]  # ~7 kB a message: megabytes queue up behind the subscriber
    rng = np.random.default_rng(1)
    n = 1500
    with SessionWriter(tmp_path / "in") as w:
        for i in range(n):
            t = 1000.0 + i * 0.01
            w.write_raw("/joint_states", msgs.JOINT_STATE, t, msgs.encode_joint_state(t, names, rng.normal(size=400)))
    keys = zio.Keys("slamcal")
    got = {"n": 0, "last": time.monotonic()}

    def slow(_sample):  # ~300 us a message: far slower than a replay at full speed
        got["n"] += 1
        got["last"] = time.monotonic()
        until = time.perf_counter() + 300e-6
        while time.perf_counter() < until:
            pass

    sub = a.declare_subscriber(keys.all, slow)
    b = zio.open_session(NO_SCOUTING, connect=[ep])
    try:
        result = zt.replay(tmp_path / "in", keys, 0.0, b, wait_subscribers=5.0)
    finally:
        zio.close_quietly(b)  # what the command does next
    sent = sum(result.counts.values())
    deadline = time.monotonic() + 30
    while got["n"] < sent and time.monotonic() < deadline and time.monotonic() - got["last"] < 2.0:
        time.sleep(0.05)
    zio.close_quietly(sub)
    assert sent == n
    assert got["n"] == sent, f"{sent - got['n']} of {sent} lost (flushed {result.flushed:.2f} s)"
    assert result.flushed >= zt.FLUSH_MIN


def test_replay_keeps_the_session_timing(tmp_path, peers):
    a, b, _ = peers
    session = write_session(tmp_path / "in", n=26, dt=0.02)  # 0.5 s of session
    keys = zio.Keys("slamcal")
    got: list[float] = []
    sub = a.declare_subscriber(keys.device_pose, lambda s: got.append(time.monotonic()))
    rest = a.declare_subscriber(keys.all, lambda s: None)
    try:
        timed = zt.replay(session, keys, 1.0, b, wait_subscribers=3.0)
        fast = zt.replay(session, keys, 0.0, b)
        time.sleep(0.1)
    finally:
        zio.close_quietly(sub, rest)
    assert timed.matched
    assert 0.45 <= timed.duration < 1.0
    assert fast.duration < 0.3
    assert len(got) == 52
    spacing = np.diff(got[:26])
    assert np.median(spacing) == pytest.approx(0.02, abs=0.006)


def test_replay_without_subscriber_warns_and_publishes(tmp_path, peers):
    _, b, _ = peers
    session = write_session(tmp_path / "in", n=5)
    result = zt.replay(session, zio.Keys("nobody/here"), 0.0, b, wait_subscribers=0.2)
    assert not result.matched
    assert result.counts["device/pose"] == 5


def test_replay_skips_outputs_unless_asked(tmp_path, peers):
    _, b, _ = peers
    path = tmp_path / "out"
    with SessionWriter(path) as w:
        w.device_pose("/device/pose", 1.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]))
        w.pose_with_covariance("/footprint/pose", 1.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]), np.eye(6))
    keys = zio.Keys("slamcal")
    default = zt.replay(path, keys, 0.0, b)
    assert default.counts == {"device/pose": 1} and default.skipped == {"/footprint/pose": 1}
    both = zt.replay(path, keys, 0.0, b, include_outputs=True)
    assert both.counts == {"device/pose": 1, "footprint/pose": 1}


def test_replay_of_a_missing_or_broken_session_is_a_session_error(tmp_path, peers):
    _, b, _ = peers
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("not: [a, bag")
    with pytest.raises(SessionError):
        zt.replay(broken, zio.Keys("slamcal"), 0.0, b)
    with pytest.raises(SessionError):
        zt.replay(tmp_path / "missing", zio.Keys("slamcal"), 0.0, b)


def test_record_refuses_an_existing_session(tmp_path):
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "metadata.yaml").write_text("x")
    with pytest.raises(SessionError, match="exists"):
        SplitBagWriter(tmp_path / "rec")


def test_record_stores_json_status_and_odd_payloads(tmp_path, peers):
    a, b, _ = peers
    keys = zio.Keys("slamcal")
    recorder = zrec.Recorder(a, tmp_path / "rec", keys, split_every=0)
    recorder.start()
    pubs = [b.declare_publisher(k) for k in (keys.status, keys.device_pose, keys.key("mystery/blob"))]
    try:
        wait_matched(*pubs)
        pubs[0].put(b'{"uptime_s": 1.5}', encoding=zio.JSON_ENCODING)
        pubs[1].put(b"\x00\x01\x00\x00garbage", encoding=zio.cdr_encoding(msgs.POSE_STAMPED))
        pubs[2].put(b"\x01\x02")  # no type known: counted, not written
        deadline = time.monotonic() + 3
        while sum(recorder.counts.values()) + sum(recorder.skipped.values()) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        zio.close_quietly(*pubs)
        result = recorder.stop()
    assert result.counts == {"status": 1, "device/pose": 1}
    assert result.skipped == {"mystery/blob": 1}
    got = read_raw(result.path)
    assert got["/device/pose"] == [b"\x00\x01\x00\x00garbage"]  # recorded as received
    status = msgs.TYPESTORE.deserialize_cdr(got["/status"][0], zrec.STRING)
    assert status.data == '{"uptime_s": 1.5}'


def _slamcal(*argv: str) -> subprocess.Popen:
    """``slamcal ARGV`` in a child process (so that it can be signalled or killed)."""
    return subprocess.Popen([sys.executable, "-m", "estimator.cli", *argv], cwd=ROOT, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_record_process_survives_termination(tmp_path, how):
    port = zio.free_port()
    out = tmp_path / "rec"
    proc = _slamcal("record", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast",
                    "--split", "0.2")
    try:
        wait_listening(proc, port, timeout=20.0)
        session = write_session(tmp_path / "in", n=40, dt=0.02)
        zs = zio.open_session(NO_SCOUTING, connect=[f"tcp/127.0.0.1:{port}"])
        try:
            zt.replay(session, zio.Keys("slamcal"), 1.0, zs, wait_subscribers=10.0)
        finally:
            zio.close_quietly(zs)
        if how == "SIGKILL":
            # Wait until at least one split is listed, then kill without warning.
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
                if meta["message_count"] >= 60:
                    break
                time.sleep(0.05)
            proc.kill()
        else:
            time.sleep(0.3)
            proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    original = read_raw(session)
    got = read_raw(out)
    if how == "SIGTERM":
        assert proc.returncode == 0, stderr
        assert got == original
        assert "slamcal/device/pose: 40" in stdout
    else:
        assert proc.returncode == -signal.SIGKILL
        n = sum(len(v) for v in got.values())
        assert n >= 60  # everything up to the last closed split
        for topic, payloads in got.items():
            assert payloads == original[topic][: len(payloads)]


# --------------------------------------------------------------------------- echo


def _echo_in_thread(session: zenoh.Session, key: str, keys: zio.Keys, **kw):
    lines: list[str] = []
    ready = threading.Event()
    box: dict[str, int] = {}
    th = threading.Thread(target=lambda: box.setdefault("n", zecho.echo(session, key, keys, lines.append,
                                                                      ready=ready, **kw)))
    th.start()
    assert ready.wait(5)
    return th, lines, box


def test_echo_prints_a_decoded_pose(peers):
    a, b, _ = peers
    keys = zio.Keys("slamcal")
    th, lines, box = _echo_in_thread(a, "device/pose", keys, count=1, timeout=5.0)
    pub = b.declare_publisher(keys.device_pose, encoding=zio.cdr_encoding(msgs.POSE_STAMPED))
    raw = msgs.encode_pose_stamped(12.5, "hololens_map", np.array([1.0, -2.0, 0.25]), np.array([0, 0, 0.6, 0.8]))
    while th.is_alive():
        pub.put(raw)
        th.join(0.05)
    pub.undeclare()
    assert box["n"] == 1
    parsed = yaml.safe_load(lines[0])
    assert parsed["stamp"] == pytest.approx(12.5)
    assert parsed["frame"] == "hololens_map"
    assert parsed["position"] == pytest.approx([1.0, -2.0, 0.25])
    assert parsed["quat_xyzw"] == pytest.approx([0, 0, 0.6, 0.8])


def test_echo_gets_the_latched_calibration_at_once(peers):
    a, b, _ = peers
    keys = zio.Keys("slamcal")
    pub = zio.LatchedPublisher(a, keys.calibration, zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE))
    cov = np.diag([1e-6, 4e-6, 9e-6, 1e-8, 4e-8, 9e-8])
    pub.put(msgs.encode_pose_with_covariance(
        3.0, "Head", np.array([0.09, 0.0, 0.1]), np.array([0.5, -0.5, -0.5, 0.5]), cov,
    ))
    try:
        lines: list[str] = []
        n = zecho.echo(b, "calibration", keys, lines.append, count=1, timeout=5.0)
    finally:
        pub.undeclare()
    assert n == 1
    parsed = yaml.safe_load(lines[0])
    assert parsed["frame"] == "Head"
    assert parsed["cov_diag"] == pytest.approx(np.diag(cov).tolist(), rel=1e-3)


def test_format_message_never_raises_on_bad_payloads():
    assert "error" in zecho.format_message(msgs.POSE_STAMPED, b"\x00\x01\x00\x00zz")
    assert zecho.format_message(None, b'{"a": 1,\n "b": 2}', "application/json") == '{"a": 1, "b": 2}'
    assert "bytes: 2" in zecho.format_message(None, b"\xff\xfe", "zenoh/bytes")
    line = zecho.format_message(msgs.JOINT_STATE, msgs.encode_joint_state(2.0, ["pan"], np.array([0.5])))
    assert yaml.safe_load(line) == {"stamp": 2.0, "names": ["pan"], "position": [0.5]}
    line = zecho.format_message(msgs.PLANE, msgs.encode_plane(np.array([0.0, 1.0, 0.0, -1.2])))
    assert yaml.safe_load(line) == {"coef": [0.0, 1.0, 0.0, -1.2]}
