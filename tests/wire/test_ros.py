"""ROS 2 profiles: keys, liveliness tokens and attachments equal rmw_zenoh's literal examples; every stream mapped.

The literals are rmw_zenoh's design document's examples (the demo talker and
listener) and a Jazzy 0.2.13 talker captured on the wire (domain 87): its
token, and the attachment of its third sample.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import struct
import time
from pathlib import Path

import numpy as np
import pytest
import xxhash
import zenoh
import zenoh.ext

from estimator.config import Config, RosConfig, RosTopicsConfig
from estimator.errors import ConfigError
from estimator.io import messages as msgs
from estimator.wire import ros
from estimator.wire import zenoh_io as zio
from tests.support.daemon import NO_SCOUTING, running_daemon

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
CAPTURED_TOKEN = ("@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/"
                  f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
CAPTURED_ATTACHMENT = bytes.fromhex("0300000000000000dca5f02d39ace8181031b1bb10e2fda68e3b7018e216540748")
CAPTURED_GID = bytes.fromhex("31b1bb10e2fda68e3b7018e216540748")


# --------------------------------------------------------------------------- golden strings


def test_data_keys_equal_the_design_documents_examples() -> None:
    assert ros.data_key(0, "/chatter", msgs.STRING) == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert ros.data_key(0, ros.fully_qualified("/robot1", "chatter"), msgs.STRING) == \
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert ros.parse_data_key(f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}") == \
        (0, "/robot1/chatter", msgs.STRING, STRING_HASH)
    assert ros.parse_data_key("slamcal/device/pose") is None


def test_tokens_equal_the_design_documents_examples() -> None:
    listener_zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    assert ros.node_token(2, listener_zid, 0, "/", "listener") == f"@ros2_lv/2/{listener_zid}/0/0/NN/%/%/listener"
    defaults = {"reliability": None, "durability": None, "history": None}
    assert ros.entity_token("MS", 2, listener_zid, 0, 10, "/", "listener", "/chatter", msgs.STRING,
                            ros.qos_string(**defaults, depth=10)) == (
        f"@ros2_lv/2/{listener_zid}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
        "/::,10:,:,:,,")
    talker_zid = "8b20917502ee955ac4476e0266340d5c"
    assert ros.entity_token("MP", 2, talker_zid, 0, 10, "/", "talker", "/chatter", msgs.STRING,
                            ros.qos_string(**defaults, depth=7)) == (
        f"@ros2_lv/2/{talker_zid}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
        "/::,7:,:,:,,")


def test_the_captured_talkers_token_gid_and_attachment() -> None:
    token = ros.entity_token("MP", 87, "78cf7f7f723020cd89f943acf3eb2710", 0, 11, "/", "talker", "/chatter",
                             msgs.STRING, ros.qos_string(None, None, None, 7))
    assert token == CAPTURED_TOKEN
    assert ros.gid(token) == CAPTURED_GID
    sequence, stamp, gid = ros.parse_attachment(CAPTURED_ATTACHMENT)
    assert (sequence, gid) == (3, CAPTURED_GID)
    assert ros.attachment(3, stamp, ros.gid(token)) == CAPTURED_ATTACHMENT
    # Zenoh's own serializer lays the same fields out the same way (rmw_zenoh writes it with zenoh-cpp's).
    assert zenoh.ext.z_serialize((zenoh.ext.Int64(3), zenoh.ext.Int64(stamp), CAPTURED_GID)).to_bytes() == \
        CAPTURED_ATTACHMENT


def test_qos_strings_are_explicit_and_parseable() -> None:
    assert ros.VOLATILE_QOS == "1:2:1,10:,:,:,,"
    assert ros.LATCHED_QOS == "1:1:1,1:,:,:,,"
    for qos in (ros.VOLATILE_QOS, ros.LATCHED_QOS):
        fields = qos.split(":")
        assert len(fields) == 6  # reliability, durability, history+depth, deadline, lifespan, liveliness
        assert fields[0] in ("1", "2") and fields[1] in ("1", "2")  # never BEST_AVAILABLE (4, 5)
        assert [len(f.split(",")) for f in fields[2:]] == [2, 2, 2, 3]


def test_names_are_mangled_for_tokens() -> None:
    assert ros.mangle("/") == "%" and ros.mangle("") == "%"
    assert ros.mangle("/footprint/pose") == "%footprint%pose"
    assert ros.mangle("/robot1") == "%robot1"


# --------------------------------------------------------------------------- every stream mapped

ISSUE_TOPICS = {  # the stream and its default ROS topic (the interface's list)
    zio.DEVICE_POSE: "/device/pose", zio.JOINT_STATES: "/joint_states", zio.ODOM: "/odom", zio.FLOOR: "/floor",
    zio.INITIALPOSE: "/initialpose", zio.DEVICE_POINTS: "/device/points", zio.FOOTPRINT_POSE: "/footprint/pose",
    zio.POSE: "/pose", zio.TF: "/tf", zio.MAP: "/map", zio.CALIBRATION: "/slamcal/calibration",
    zio.STATUS: "/slamcal/status",
}


def test_every_stream_has_a_topic_a_type_and_a_key_on_each_profile() -> None:
    assert set(ros.STREAMS) == set(ISSUE_TOPICS)
    keys = zio.Keys("robots/r1")
    plain = ros.Profile(keys, RosConfig(namespace="robot1", domain_id=42))
    bridge = ros.Profile(keys, RosConfig(profile="bridge", namespace="robot1", domain_id=42))
    rmw = ros.Profile(keys, RosConfig(profile="rmw_zenoh", namespace="robot1", domain_id=42))
    for relative, topic in ISSUE_TOPICS.items():
        typename = ros.STREAMS[relative].typename
        assert plain.key(relative) == f"robots/r1/{relative}"
        assert rmw.topic(relative) == bridge.topic(relative) == "/robot1" + topic
        assert bridge.key(relative) == "robot1" + topic
        assert rmw.key(relative) == f"42/robot1{topic}/{ros.dds_type_name(typename)}/{ros.type_hash(typename)}"
        for key in (plain.key(relative), bridge.key(relative), rmw.key(relative), rmw.subscription_key(relative)):
            zenoh.KeyExpr(key)  # a valid key expression
        assert zenoh.KeyExpr(rmw.subscription_key(relative)).intersects(zenoh.KeyExpr(rmw.key(relative)))
        # What a received key says: the topic and the type (rmw_zenoh: from the key alone).
        assert rmw.received(rmw.key(relative), "zenoh/bytes") == ("/robot1" + topic, typename)
        assert bridge.received(bridge.key(relative), "zenoh/bytes") == ("/robot1" + topic, typename)
    assert ros.STREAMS[zio.TF].typename == msgs.TF_MESSAGE
    assert {r for r, s in ros.STREAMS.items() if s.latched} == {zio.POSE, zio.MAP, zio.CALIBRATION}
    assert plain.typename(zio.STATUS) is None and rmw.typename(zio.STATUS) == msgs.STRING


def test_the_root_namespace_and_renamed_topics() -> None:
    keys = zio.Keys()
    rmw = ros.Profile(keys, RosConfig(profile="rmw_zenoh", topics=RosTopicsConfig(odom="/wheel/odom", tf="tf")))
    assert rmw.topic(zio.ODOM) == "/wheel/odom" and rmw.topic(zio.TF) == "/tf"
    assert rmw.key(zio.TF).startswith("0/tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_e369d0f0")
    assert ros.Profile(keys, RosConfig(profile="bridge")).key(zio.JOINT_STATES) == "joint_states"
    # Session topics: slamcal's streams under the config's names, others as they are.
    assert rmw.session_topic("/wheel/odom") == "/odom"
    assert rmw.session_topic("/footprint/pose") == "/footprint/pose"
    assert rmw.session_topic("/rosout") == "/rosout"


@pytest.mark.parametrize("ros_section, named", [
    ({"profile": "rmw"}, "ros.profile"),
    ({"domain_id": 300}, "ros.domain_id"),
    ({"namespace": "robot 1"}, "ros.namespace"),
    ({"namespace": "robot1/"}, "ros.namespace"),
    ({"topics": {"tf": "/t%f"}}, "ros.topics.tf"),
    ({"topics": {"odom": ""}}, "ros.topics.odom"),
    ({"topics": {"map": "/a//b"}}, "ros.topics.map"),
    ({"topics": {"pose": "/2d/pose"}}, "ros.topics.pose"),
    ({"topics": {"poses": "/p"}}, "ros.topics.poses"),
])
def test_a_bad_ros_section_is_named(ros_section: dict, named: str) -> None:
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        Config.from_dict({"ros": ros_section})


# --------------------------------------------------------------------------- a Zenoh config file

SECRET = "s3cret-Pa55"


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, key", [
    ('{\n  mode: "client",\n  transport: { auth: { usrpwd: { user: "u", password: "' + SECRET + '" } } },\n'
     '  scoutin: { multicast: { enabled: false } },\n}\n', "key scoutin"),
    ('{\n  transport: { auth: { usrpwd: { user: "u", password: 1234567 } } },\n}\n',
     "key transport/auth/usrpwd/password"),
    ('{\n  connect: { endpoints: "tcp/' + SECRET + ':7447" },\n}\n', "key connect/endpoints"),
    ('{\n  mode: "' + SECRET + '",\n}\n', "key mode"),
    ('{\n  transport: { auth: { usrpwd: { password: "' + SECRET + '" } } }\n  mode: "client"\n}\n', "not valid JSON5"),
])
def test_config_file_errors_name_the_file_and_the_key_never_the_contents(tmp_path: Path, text: str,
                                                                          key: str) -> None:
    path = _write(tmp_path / "zenoh.json5", text)
    with pytest.raises(ConfigError) as info:
        zio.zenoh_config(Config().zenoh.__class__(config_file=path))
    message = str(info.value)
    assert str(path) in message and key in message, message
    assert SECRET not in message and "1234567" not in message, message
    assert len(message.splitlines()) == 1


def test_config_file_first_then_the_config_and_cli_on_top(tmp_path: Path) -> None:
    path = _write(tmp_path / "zenoh.json5",
                  '// the robot\'s session config\n{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] },'
                  ' scouting: { multicast: { enabled: false } }, transport: { auth: { usrpwd: '
                  '{ user: "u", password: "' + SECRET + '" } } } }\n')
    section = Config().zenoh.__class__(config_file=path, connect=("tcp/127.0.0.1:7448",))
    conf = zio.zenoh_config(section, connect=["tcp/127.0.0.1:7449"], listen=["tcp/127.0.0.1:0"])
    assert conf.get_json("mode") == '"client"'  # the file's mode stays (the section's is the default)
    assert conf.get_json("scouting/multicast/enabled") == "false"  # so does its scouting
    assert zio.json.loads(conf.get_json("connect/endpoints")) == [
        "tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"]
    assert zio.json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert conf.get_json("transport/auth/usrpwd/user") == '"u"'  # the rest of the file is there
    assert conf.get_json("timestamping/enabled") == "true"
    # Relative to the slamcal config that names it.
    (tmp_path / "c.yaml").write_text("zenoh:\n  config_file: zenoh.json5\n")
    assert Config.from_yaml(tmp_path / "c.yaml").zenoh.config_file == tmp_path / "zenoh.json5"


def test_cli_exits_2_on_a_bad_zenoh_config_file(tmp_path: Path, capsys) -> None:
    from estimator.cli import main as cli_main

    path = _write(tmp_path / "zenoh.json5", '{ transport: { auth: { usrpwd: { pasword: "' + SECRET + '" } } } }\n')
    status = cli_main(["echo", "status", "--zenoh-config", str(path), "--timeout", "0.1", "--no-multicast"])
    err = capsys.readouterr().err
    assert status == 2
    assert str(path) in err and "key transport/auth/usrpwd/pasword" in err and SECRET not in err, err
    assert len(err.strip().splitlines()) == 1
    status = cli_main(["echo", "status", "--zenoh-config", str(tmp_path / "missing.json5"), "--timeout", "0.1"])
    err = capsys.readouterr().err
    assert status == 2 and "missing.json5: file not found" in err


# --------------------------------------------------------------------------- on a real session


def test_rmw_publishers_attach_sequence_time_and_the_gid_of_their_token() -> None:
    port = zio.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    a = zio.open_session(zio.ZenohConfig(multicast_scouting=False), listen=[endpoint])
    b = zio.open_session(zio.ZenohConfig(multicast_scouting=False), connect=[endpoint])
    wire = ros.Wire(a, zio.Keys(), RosConfig(profile="rmw_zenoh", namespace="robot1", domain_id=5))
    got: list[tuple[str, bytes | None]] = []
    tokens: list[str] = []
    try:
        sub = b.declare_subscriber("5/**", lambda s: got.append((str(s.key_expr), None if s.attachment is None
                                                                 else s.attachment.to_bytes())))
        lv = b.liveliness().declare_subscriber("@ros2_lv/5/**", lambda s: tokens.append(str(s.key_expr)),
                                               history=True)
        out = wire.publisher(zio.FOOTPRINT_POSE)
        wire.subscriber(zio.ODOM, lambda enc, payload: None)
        deadline = time.monotonic() + 5
        while not out.matching:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        before = time.time_ns()
        for _ in range(3):
            out.put(b"\x00\x01\x00\x00payload", attachment=b"ignored")
        deadline = time.monotonic() + 5
        while len(got) < 3 or len(tokens) < 3:
            assert time.monotonic() < deadline, (got, tokens)
            time.sleep(0.01)
        zid = str(a.info.zid())
        node = f"@ros2_lv/5/{zid}/{wire.nid}/{wire.nid}/NN/%/%robot1/slamcal"
        assert node in tokens
        mp = next(t for t in tokens if "/MP/" in t)
        assert mp.endswith("/%robot1%footprint%pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/"
                           "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e/1:2:1,10:,:,:,,")
        assert mp.startswith(f"@ros2_lv/5/{zid}/{wire.nid}/") and mp == out.token
        ms = next(t for t in tokens if "/MS/" in t)
        assert "/%robot1%odom/nav_msgs::msg::dds_::Odometry_/" in ms
        gid = xxhash.xxh3_128_intdigest(mp.encode()).to_bytes(16, "little")
        for i, (key, att) in enumerate(got, start=1):
            assert key == wire.key(zio.FOOTPRINT_POSE)
            assert att is not None and len(att) == 33
            seq, stamp = struct.unpack_from("<qq", att)
            assert seq == i and att[16] == 16 and att[17:] == gid
            assert before <= stamp <= time.time_ns()
        zio.close_quietly(sub, lv)
    finally:
        wire.close()
        zio.close_quietly(b, a)


def test_rmw_subscriptions_take_any_attachment_and_name_a_wrong_type(tiny_robot_config: Path, tmp_path: Path) -> None:
    base = Config.from_yaml(tiny_robot_config)
    config = dataclasses.replace(base, zenoh=NO_SCOUTING, ros=RosConfig(profile="rmw_zenoh", domain_id=3))
    names = ros.Profile(zio.Keys(), config.ros)
    with running_daemon(config, tmp_path) as daemon:
        zs = zio.open_session(NO_SCOUTING, connect=[daemon.endpoint])
        answers: queue.SimpleQueue = queue.SimpleQueue()
        statuses: queue.SimpleQueue = queue.SimpleQueue()
        subs = [zs.declare_subscriber(names.key(zio.FOOTPRINT_POSE), lambda s: answers.put(s.payload.to_bytes())),
                zs.declare_subscriber(names.key(zio.STATUS), lambda s: statuses.put(s.payload.to_bytes()))]
        joints = zs.declare_publisher(names.key(zio.JOINT_STATES))
        pose = zs.declare_publisher(names.key(zio.DEVICE_POSE))
        # The same topic with another type in its key (a publisher of the wrong message on /device/pose).
        wrong = zs.declare_publisher(ros.data_key(3, "/device/pose", msgs.POSE_WITH_COVARIANCE))
        try:
            deadline = time.monotonic() + 5
            while not (joints.matching_status.matching and pose.matching_status.matching
                       and wrong.matching_status.matching):
                assert time.monotonic() < deadline
                time.sleep(0.01)
            joints.put(msgs.encode_joint_state(9.9, ["turn", "nod"], np.array([0.1, 0.2])))  # no attachment
            stamp_ns = 1_700_000_000_123_456_789
            q = np.array([0.0, 0.0, 0.0, 1.0])
            pose.put(msgs.encode_pose_stamped(0.0, "map", np.zeros(3), q, stamp_ns=stamp_ns), attachment=b"junk")
            wrong.put(msgs.encode_pose_with_covariance(10.1, "map", np.zeros(3), q, np.eye(6)),
                      attachment=ros.attachment(1, time.time_ns(), bytes(16)))
            pose.put(msgs.encode_pose_stamped(0.0, "map", np.zeros(3), q, stamp_ns=stamp_ns + 33_333_333))
            got = [msgs.nanoseconds_of(msgs.deserialize(answers.get(timeout=5), msgs.POSE_WITH_COVARIANCE).header.stamp)
                   for _ in range(2)]
            assert got == [stamp_ns, stamp_ns + 33_333_333]
            deadline = time.monotonic() + 10
            while True:
                status = json.loads(msgs.deserialize(statuses.get(timeout=5), msgs.STRING).data)
                if status["rejected"] or time.monotonic() > deadline:
                    break
            assert status["rejected"] == {"device/pose": {"wrong_type": 1}}
            assert status["inputs"]["device/pose"]["accepted"] == 2
        finally:
            zio.close_quietly(*subs, joints, pose, wrong, zs)
