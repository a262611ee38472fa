"""ROS 2 without a bridge (rmw_zenoh) and with one (zenoh-bridge-ros2dds), end to end over real Zenoh.

The robot side is ``tests.support.ros_node``: a ROS node written from the
wire facts alone, not from slamcal's code, behind a Zenoh router as
``rmw_zenohd`` would run it. It publishes a simulated rover session (stamps
near 1.7e9 s, ``slamcal simulate --start 1700000000``) the rmw_zenoh way;
``slamcal run --ros-profile rmw_zenoh``, a client of the router, answers;
the node finds slamcal in the ROS graph (liveliness tokens, types, QoS),
takes its footprints with well-formed attachments and late-joins its
calibration; ``slamcal record`` records the robot's traffic and the recording
calibrates. Not verified here: a live ROS 2 (none can be installed on these
machines); the node stands in for one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from estimator.config import Config, RosConfig
from estimator.wire import echo as echo_mod
from estimator.wire import record as record_mod
from estimator.wire import replay as replay_mod
from estimator.wire import zenoh_io as zio
from estimator.wire.common import add_common_arguments, config_from_args
from tests.support import ros_node as rn
from tests.support.daemon import running_daemon, sim_config
from tests.support.processes import subprocess_env

TS = get_typestore(Stores.ROS2_JAZZY)
PWC = "geometry_msgs/msg/PoseWithCovarianceStamped"
START = 1_700_000_000.0
DOMAIN = 42
NAMESPACE = "robot1"
TOPIC_TYPES = {"/device/pose": "geometry_msgs/msg/PoseStamped", "/joint_states": "sensor_msgs/msg/JointState",
               "/odom": "nav_msgs/msg/Odometry", "/floor": "shape_msgs/msg/Plane"}


def _session_messages(folder: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time ns, CDR) of every message of DIR/session, in log-time order (rosbags, not slamcal)."""
    with AnyReader([folder / "session"]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _stamp_ns(typename: str, raw: bytes) -> int:
    msg = TS.deserialize_cdr(raw, typename)
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _write_run_config(folder: Path, path: Path, **ros: object) -> Path:
    data = yaml.safe_load((folder / "config.yaml").read_text())
    data["robot"]["urdf"] = str(folder / "robot.urdf")
    data["zenoh"] = {"mode": "client", "multicast_scouting": False}
    data["ros"] = {"namespace": NAMESPACE, "domain_id": DOMAIN, **ros}
    path.write_text(yaml.safe_dump(data))
    return path


def _slamcal(*args: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "estimator.cli", *args], cwd=cwd, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[int, str, str]:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def _wait(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: slamcal exited: {proc.communicate()}")
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def _check_attachment(att: bytes | None, gid: bytes, sequence: int, t0: int) -> None:
    assert att is not None and len(att) == 33, att
    seq, stamp = np.frombuffer(att[:16], dtype="<i8")
    assert int(seq) == sequence and att[16] == 16 and att[17:] == gid
    assert t0 <= int(stamp) <= time.time_ns()


def _publish(messages, publish, rate: float, stop_at: float | None = None) -> Counter:
    """Publish (topic, log ns, raw) at ``rate`` x the session's timing; counts per topic."""
    sent: Counter = Counter()
    first = messages[0][1]
    t_start = time.monotonic()
    for topic, t_ns, raw in messages:
        if stop_at is not None and (t_ns - first) * 1e-9 > stop_at:
            break
        delay = t_start + (t_ns - first) * 1e-9 / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        publish(topic, raw)
        sent[topic] += 1
    return sent


def test_the_ros_node_is_independent_of_slamcals_code() -> None:
    source = Path(rn.__file__).read_text()
    assert "estimator" not in source.replace('"""', "").split("Written from")[0]
    assert not [line for line in source.splitlines() if line.startswith(("import estimator", "from estimator"))]


@pytest.mark.slow
def test_rmw_zenoh_robot_hears_slamcal_and_slamcal_hears_the_robot(simulated, tmp_path: Path) -> None:
    folder = simulated("rover", "rover", 3, start=START)
    messages = _session_messages(folder)
    poses_sent = [_stamp_ns(TOPIC_TYPES["/device/pose"], raw) for topic, _, raw in messages if topic == "/device/pose"]
    assert min(poses_sent) >= START * 1e9
    config_path = _write_run_config(folder, tmp_path / "run.yaml")
    mount = yaml.safe_load(config_path.read_text())["robot"]["mount_frame"]
    port = zio.free_port()
    router_ep = f"tcp/127.0.0.1:{port}"
    router = rn.open_router(port)
    robot_session = rn.session("peer", connect=[router_ep])
    graph = rn.Graph(robot_session, DOMAIN)
    node = rn.RosNode(robot_session, DOMAIN, f"/{NAMESPACE}", "robot")
    run = record = None
    try:
        # slamcal record first (it hears everything in the domain), then slamcal run, both clients of the router.
        record = _slamcal("record", "--out", str(tmp_path / "recorded"), "--config", str(config_path),
                          "--ros-profile", "rmw_zenoh", "--connect", router_ep, cwd=tmp_path)
        probe = robot_session.declare_publisher(rn.data_key(DOMAIN, "/robot1/probe", "std_msgs/msg/String"))
        _wait(lambda: probe.matching_status.matching, 30, "slamcal record never subscribed", record)
        probe.undeclare()
        run = _slamcal("run", "--config", str(config_path), "--ros-profile", "rmw_zenoh", "--connect", router_ep,
                       "--state-file", str(tmp_path / "state.yaml"), cwd=tmp_path)

        # The ROS graph: slamcal's node, its subscriptions and publishers, with types and QoS.
        def slamcal_ready(entities) -> bool:
            mine = [e for e in entities if e.node == "slamcal"]
            return {e.kind for e in mine} == {"NN", "MS", "MP"} and len([e for e in mine if e.kind == "MS"]) >= 4 \
                and len([e for e in mine if e.kind == "MP"]) >= 3

        _wait(lambda: slamcal_ready(graph.entities()), 60, "slamcal never joined the ROS graph", run)
        assert not graph.refused, graph.refused
        mine = {e.kind + " " + (e.topic or e.node): e for e in graph.entities(node="slamcal")}
        assert mine["NN slamcal"].namespace == "/robot1"
        for topic, typename in TOPIC_TYPES.items():
            e = mine[f"MS /robot1{topic}"]
            assert (e.type, e.hash) == (rn.dds(typename), rn.TYPE_HASHES[typename])
            assert e.qos == ("1", "2", "1", "10") and e.namespace == "/robot1" and e.zid == mine["NN slamcal"].zid
        footprint_entity = mine["MP /robot1/footprint/pose"]
        assert (footprint_entity.type, footprint_entity.hash) == (rn.dds(PWC), rn.TYPE_HASHES[PWC])
        assert footprint_entity.qos == ("1", "2", "1", "10")
        calibration_entity = mine["MP /robot1/slamcal/calibration"]
        assert calibration_entity.qos == ("1", "1", "1", "1")  # reliable, transient local, keep last 1
        assert mine["MP /robot1/slamcal/status"].type == rn.dds("std_msgs/msg/String")
        optional = {"/robot1/tf": "tf2_msgs/msg/TFMessage", "/robot1/pose": PWC}  # the navigation outputs
        for topic, typename in optional.items():
            if f"MP {topic}" in mine:
                assert mine[f"MP {topic}"].type == rn.dds(typename)
        eids = [(e.nid, e.eid) for e in graph.entities() if e.zid == mine["NN slamcal"].zid and e.kind != "NN"]
        assert len(eids) == len(set(eids))  # entity ids unique within slamcal's session

        # The robot: its publishers (rmw_zenoh's default QoS fields), slamcal's outputs taken as ROS would.
        footprints = node.subscription("footprint/pose", PWC)
        status = node.subscription("slamcal/status", "std_msgs/msg/String")
        pubs = {topic: node.publisher(topic.strip("/"), typename) for topic, typename in TOPIC_TYPES.items()}
        _wait(lambda: all(p._pub.matching_status.matching for p in pubs.values()), 30,
              "slamcal's subscriptions never matched the robot's publishers", run)
        t0 = time.time_ns()
        sent = _publish(messages, lambda topic, raw: pubs[topic].publish(raw), rate=10.0)
        assert sent["/device/pose"] == len(poses_sent)

        # Every pose answered, with its stamp to the nanosecond, each sample with a well-formed attachment.
        answers = []
        deadline = time.monotonic() + 60
        while len(answers) < len(poses_sent):
            assert time.monotonic() < deadline, f"{len(answers)} footprints for {len(poses_sent)} poses"
            try:
                answers.append(footprints.get(timeout=1.0))
            except Exception:  # noqa: BLE001 - queue.Empty: keep waiting
                assert run.poll() is None, run.communicate()
        for i, (_, att) in enumerate(answers, start=1):
            _check_attachment(att, footprint_entity.gid, i, t0)
        stamps = [_stamp_ns(PWC, payload) for payload, _ in answers]
        assert stamps == poses_sent  # in order, each exactly its device pose's stamp
        frames = {TS.deserialize_cdr(p, PWC).header.frame_id for p, _ in answers[:5]}
        assert len(frames) == 1

        # Late join: a subscription declared now gets the calibration at once (transient local).
        late = node.subscription("slamcal/calibration", PWC, transient_local=True)
        payload, att = late.get(timeout=15)
        assert TS.deserialize_cdr(payload, PWC).header.frame_id == mount
        assert att is not None and len(att) == 33 and att[17:] == calibration_entity.gid
        deadline = time.monotonic() + 10
        while True:  # the status (a std_msgs/String of JSON) counts every pose accepted
            report = json.loads(TS.deserialize_cdr(status.get(timeout=10)[0], "std_msgs/msg/String").data)
            if report["inputs"]["device/pose"]["accepted"] == len(poses_sent) or time.monotonic() > deadline:
                break
        assert report["inputs"]["device/pose"]["accepted"] == len(poses_sent)
        assert report["outputs"]["footprint/pose"] == len(poses_sent) and not report["rejected"], report

        # slamcal echo on the rmw_zenoh keys: the latched calibration, decoded.
        echo = subprocess.run([sys.executable, "-m", "estimator.cli", "echo", "calibration", "--config",
                               str(config_path), "--ros-profile", "rmw_zenoh", "--connect", router_ep, "--count", "1",
                               "--timeout", "30"], cwd=tmp_path, env=subprocess_env(), capture_output=True,
                              text=True, timeout=60)
        assert echo.returncode == 0 and f'frame: "{mount}"' in echo.stdout, echo

        # slamcal leaves the graph when it stops.
        code, out, err = _stop(run)
        assert code == 0, err
        assert "/robot1/footprint/pose:" in out, out
        _wait(lambda: not graph.entities(node="slamcal"), 10, "slamcal's tokens outlived it")
        run = None
        code, out, err = _stop(record)
        assert code == 0, err
        record = None
    finally:
        for proc in (run, record):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.communicate()
        node.close()
        graph.close()
        zio.close_quietly(robot_session, router)

    # The recording holds the robot's traffic under the session's topic names, byte for byte, and calibrates.
    recorded = {}
    with AnyReader([tmp_path / "recorded"]) as reader:
        for c, _, raw in reader.messages():
            recorded.setdefault(c.topic, []).append(bytes(raw))
    for topic in TOPIC_TYPES:
        assert recorded[topic] == [raw for t, _, raw in messages if t == topic], topic
    assert len(recorded["/footprint/pose"]) == len(poses_sent)
    cal = subprocess.run([sys.executable, "-m", "estimator.cli", "calibrate", str(tmp_path / "recorded"), "--config",
                          str(config_path), "--out", str(tmp_path / "calib.yaml")], cwd=tmp_path,
                         env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert cal.returncode in (0, 3), cal.stderr
    got = yaml.safe_load((tmp_path / "calib.yaml").read_text())
    truth = yaml.safe_load((folder / "truth" / "extrinsic.yaml").read_text())
    error = np.linalg.norm(np.subtract(got["translation"], truth["translation"]))
    assert error < 5 * max(np.linalg.norm([got["std"][k] for k in ("tx", "ty")]), 1e-3), (got, truth)


def test_bridge_robot_hears_slamcal_and_slamcal_hears_the_robot(simulated, tmp_path: Path) -> None:
    folder = simulated("rover", "rover", 3, start=START)
    messages = _session_messages(folder)
    base = sim_config(folder)
    ros = RosConfig(profile="bridge", namespace=NAMESPACE)
    config = dataclasses.replace(base, ros=ros)
    keys = zio.Keys()
    with running_daemon(config, tmp_path) as daemon:
        zs = zio.open_session(zio.ZenohConfig(multicast_scouting=False), connect=[daemon.endpoint])
        robot = rn.BridgeRobot(zs, NAMESPACE)
        recorder = record_mod.Recorder(zs, tmp_path / "recorded", keys, config.topics, ros=ros)
        recorder.start()
        try:
            footprints = robot.subscription("footprint/pose")
            for topic in TOPIC_TYPES:  # the robot's publishers first: wait until slamcal subscribes to each
                robot.declare(topic)
            _wait(lambda: all(robot.matched(t) for t in TOPIC_TYPES), 10, "slamcal never subscribed")
            sent = _publish(messages, robot.publish, rate=20.0, stop_at=20.0)
            poses_sent = [_stamp_ns(TOPIC_TYPES["/device/pose"], raw) for t, _, raw in messages
                          if t == "/device/pose"][: sent["/device/pose"]]
            answers = [footprints.get(timeout=10) for _ in poses_sent]
            assert [_stamp_ns(PWC, p) for p, _ in answers] == poses_sent  # exact stamps, in order
            late = robot.subscription("slamcal/calibration", latched=True)
            assert TS.deserialize_cdr(late.get(timeout=10)[0], PWC).header.frame_id == config.robot.mount_frame
            replies = list(zs.get(robot.key("slamcal/calibration"), timeout=5.0))  # a plain get works too
            assert replies and replies[0].ok is not None
            status = robot.subscription("slamcal/status")
            deadline = time.monotonic() + 10
            while True:
                report = json.loads(TS.deserialize_cdr(status.get(timeout=10)[0], "std_msgs/msg/String").data)
                if report["inputs"]["device/pose"]["accepted"] == len(poses_sent) or time.monotonic() > deadline:
                    break
            assert report["inputs"]["device/pose"]["accepted"] == len(poses_sent)
            lines: list[str] = []
            echo_mod.echo(zs, "calibration", keys, lines.append, count=1, timeout=10, ros=ros)
            assert lines and f'frame: "{config.robot.mount_frame}"' in lines[0]
            lines = []
            echo_mod.echo(zs, "/robot1/slamcal/status", keys, lines.append, count=1, timeout=10, ros=ros)
            assert lines and json.loads(lines[0])["prefix"] == keys.prefix
        finally:
            result = recorder.stop()
            robot.close()
            zio.close_quietly(zs)
    assert result.counts["/device/pose"] == len(poses_sent)
    assert result.counts["/footprint/pose"] == len(poses_sent)
    with AnyReader([tmp_path / "recorded"]) as reader:
        got = [bytes(raw) for c, _, raw in reader.messages() if c.topic == "/device/pose"]
    assert got == [raw for t, _, raw in messages if t == "/device/pose"][: len(poses_sent)]


def test_slamcal_profile_footprints_carry_their_poses_stamps_to_the_nanosecond(simulated, tmp_path: Path) -> None:
    folder = simulated("rover", "rover", 3, start=START)
    config = sim_config(folder)
    keys = zio.Keys()
    with running_daemon(config, tmp_path) as daemon:
        zs = zio.open_session(zio.ZenohConfig(multicast_scouting=False), connect=[daemon.endpoint])
        got: list[int] = []
        lock = threading.Lock()

        def on_footprint(sample) -> None:
            with lock:
                got.append(_stamp_ns(PWC, sample.payload.to_bytes()))

        sub = zs.declare_subscriber(keys.footprint_pose, on_footprint)
        try:
            result = replay_mod.replay(folder / "session", keys, 40.0, zs, topics=config.topics,
                                       wait_subscribers=5.0)
            _wait(lambda: len(got) >= result.counts["device/pose"], 20, "not every pose answered")
        finally:
            zio.close_quietly(sub, zs)
    sent = [_stamp_ns(TOPIC_TYPES["/device/pose"], raw) for t, _, raw in _session_messages(folder)
            if t == "/device/pose"]
    assert got == sent
    # Through float seconds these would not all survive: the check has teeth.
    assert any(int(round((s // 1_000_000_000 + (s % 1_000_000_000) * 1e-9) * 1e9)) != s for s in sent)


def test_a_config_names_the_profile_and_the_cli_overrides_it(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    (tmp_path / "c.yaml").write_text("ros:\n  profile: bridge\n  namespace: robot1\n")
    args = parser.parse_args(["--config", str(tmp_path / "c.yaml")])
    assert config_from_args(args).ros.profile == "bridge"
    args = parser.parse_args(["--config", str(tmp_path / "c.yaml"), "--ros-profile", "rmw_zenoh",
                              "--zenoh-config", "z.json5"])
    config = config_from_args(args)
    assert config.ros.profile == "rmw_zenoh" and config.ros.namespace == "robot1"
    assert config.zenoh.config_file == Path("z.json5")
    assert Config().ros.profile == "slamcal"
