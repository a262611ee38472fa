"""The simulator: sessions in the layout of docs/interface.md, whose truth the bag messages reproduce.

Checks go from the bag (rosbags' AnyReader) through RobotModel and numpy,
independently of the session reader.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from estimator.config import Config
from estimator.core import poses
from estimator.core.kinematics import RobotModel
from estimator.errors import ConfigError, InputError, SessionError
from estimator.sim.simulate import (
    NOMINAL_MOUNT_P_DEVICE,
    NOMINAL_MOUNT_R_DEVICE,
    SCENARIOS,
    SimOptions,
    add_arguments,
    load_truth,
    main,
    read_tum,
    simulate,
)

INTERFACE_TYPES = {
    "/device/pose": "geometry_msgs/msg/PoseStamped",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/odom": "nav_msgs/msg/Odometry",
    "/floor": "shape_msgs/msg/Plane",
    "/initialpose": "geometry_msgs/msg/PoseWithCovarianceStamped",
}
SHORT = {"bidir": 12.0, "rover": 15.0, "rover-nofloor": 15.0, "swing": 10.0, "drift": 20.0, "faults": 14.0,
         "navigate": 32.0}
SEGMENT_KINDS = {"horizontal_rotation", "vertical_rotation", "forward_translation", "still", "mixed"}
FAULT_KINDS = {
    "nan_pose", "inf_pose", "zero_quaternion", "quaternion_near_unit", "quaternion_far_from_unit",
    "unknown_joint", "duplicate_stamp", "out_of_order", "gap", "outside_joint_span", "relocalization_jump",
}
EXACT = {"noise": False, "device_rate": 30.0, "joint_rate": 90.0, "joint_phase": 0.0,
         "odom_rate": 30.0, "odom_phase": 0.0}


def ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def tum_ns(path: Path) -> list[int]:
    out = []
    for line in path.read_text().splitlines():
        sec, frac = line.split()[0].split(".")
        out.append(int(sec) * 1_000_000_000 + int(frac))
    return out


def device_poses(msgs_by_topic) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps [ns], poses (N, 4, 4) and raw quaternions of /device/pose, in stamp order."""
    rows = sorted(((ns(m.header.stamp), m) for _, m in msgs_by_topic["/device/pose"]), key=lambda r: r[0])
    t = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in rows])
    q = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                  for _, m in rows])
    good = np.isfinite(t).all(1) & np.isfinite(q).all(1) & (np.linalg.norm(q, axis=1) > 0.5)
    T = np.full((len(rows), 4, 4), np.nan)
    T[good] = poses.from_tq(t[good], q[good] / np.linalg.norm(q[good], axis=1, keepdims=True))
    return np.array([r[0] for r in rows]), T, q


def joints_at(msgs_by_topic, at_ns: np.ndarray) -> tuple[tuple[str, ...], np.ndarray]:
    """Joint positions linearly interpolated at stamps ``at_ns`` (stamps as exact integers)."""
    rows = sorted(((ns(m.header.stamp), m) for _, m in msgs_by_topic["/joint_states"]), key=lambda r: r[0])
    names = tuple(rows[0][1].name)
    stamps = np.array([r[0] for r in rows])
    values = np.array([[dict(zip(m.name, m.position))[n] for n in names] for _, m in rows])
    rel = (stamps - stamps[0]) * 1e-9
    at = (np.asarray(at_ns) - stamps[0]) * 1e-9
    return names, np.stack([np.interp(at, rel, values[:, i]) for i in range(len(names))], axis=1)


def footprint_from_bag(session: Path, msgs_by_topic, shift_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """map_T_footprint = map_T_device X(t)^-1 footprint_T_mount(q)^-1, q read at stamp + shift."""
    truth = load_truth(session)
    model = RobotModel(Config.from_yaml(session / "config.yaml").robot)
    stamps, map_T_device, _ = device_poses(msgs_by_topic)
    names, q = joints_at(msgs_by_topic, stamps + shift_ns)
    assert np.array_equal(stamps, tum_ns(session / "truth" / "footprint.tum"))
    est = map_T_device @ poses.inverse(truth.mount_T_device) @ poses.inverse(model.footprint_T_mount_batch(names, q))
    return est, truth.map_T_footprint


# ----------------------------------------------------------------------------- layout


@pytest.mark.parametrize("robot", ["pepper", "rover"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_scenario_writes_contract_topics_and_truth(simulated, bag_messages, robot, scenario):
    out = simulated(robot, scenario, 0, duration=SHORT[scenario])
    by_topic = bag_messages(out)
    from rosbags.highlevel import AnyReader

    with AnyReader([out / "session"]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert reader.message_count == sum(len(v) for v in by_topic.values())
    for topic, msgtype in types.items():
        assert INTERFACE_TYPES[topic] == msgtype
    assert ("/odom" in types) == (scenario in ("rover", "rover-nofloor", "drift", "navigate"))
    assert ("/floor" in types) == (scenario != "rover-nofloor")
    assert ("/initialpose" in types) == (scenario == "navigate")
    assert {"/device/pose", "/joint_states"} <= set(types)
    assert {m.header.frame_id for _, m in by_topic["/device/pose"]} == {"map"}
    for _, m in by_topic.get("/odom", []):
        assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_footprint")

    # Config: loads, the URDF is the copy beside it, no floor in it.
    config = Config.from_yaml(out / "config.yaml")
    assert config.robot.urdf == (out / "robot.urdf").resolve()
    assert config.floor is None
    model = RobotModel(config.robot)
    assert model.mount_frame == {"pepper": "Head", "rover": "pan_tilt_head"}[robot]
    names = tuple(by_topic["/joint_states"][0][1].name)
    assert set(model.chain_joints) <= set(names)

    # Truth: one line per device stamp, X(t) and the footprint, the scenario file.
    truth = load_truth(out)
    stamps = sorted({ns(m.header.stamp) for _, m in by_topic["/device/pose"]})
    assert tum_ns(out / "truth" / "footprint.tum") == stamps == tum_ns(out / "truth" / "extrinsic.tum")
    assert abs(truth.stamps[-1] - truth.stamps[0] - SHORT[scenario]) < 0.05
    np.testing.assert_allclose(truth.mount_T_device[0], truth.extrinsic, atol=1e-9)
    doc = truth.scenario
    assert (doc["robot"], doc["scenario"], doc["seed"]) == (robot, scenario, 0)
    for key in ("options", "map_T_odom", "floor_coef", "joint_lag", "clock_offset", "faults", "jumps", "segments"):
        assert key in doc
    assert {s["kind"] for s in doc["segments"]} <= SEGMENT_KINDS
    assert all(s["t0"] < s["t1"] for s in doc["segments"])
    assert doc["joint_lag"] == (0.15 if scenario == "swing" else 0.0)
    assert bool(doc["faults"]) == (scenario == "faults")
    assert (out / "calibration_supplied.yaml").exists() == (scenario == "swing")


def test_segments_name_the_motions(simulated):
    kinds = lambda out: [s["kind"] for s in load_truth(out).scenario["segments"]]  # noqa: E731
    bidir = kinds(simulated("pepper", "bidir", 0, duration=SHORT["bidir"]))
    moving = [k for k in bidir if k != "still"]
    assert moving == ["horizontal_rotation"] * 6 + ["vertical_rotation"] * 6
    rover = kinds(simulated("rover", "rover", 0, duration=SHORT["rover"]))
    assert rover.count("horizontal_rotation") == 10 and rover.count("forward_translation") == 10
    drift = kinds(simulated("rover", "drift", 0, duration=60.0))
    assert {"horizontal_rotation", "vertical_rotation", "forward_translation", "mixed"} <= set(drift)


# ----------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("robot, scenario", [("pepper", "bidir"), ("rover", "rover"), ("rover", "drift")])
def test_noise_off_bag_reproduces_the_footprint(simulated, bag_messages, robot, scenario):
    out = simulated(robot, scenario, 1, duration=SHORT[scenario], **EXACT)
    est, truth = footprint_from_bag(out, bag_messages(out))
    assert np.abs(est[:, :3, 3] - truth[:, :3, 3]).max() < 1e-9
    assert np.abs(est[:, :3, :3] - truth[:, :3, :3]).max() < 1e-9


def test_noise_off_odometry_is_the_true_base(simulated, bag_messages):
    out = simulated("rover", "rover", 1, duration=SHORT["rover"], **EXACT)
    by_topic = bag_messages(out)
    truth = load_truth(out)
    m = truth.scenario["map_T_odom"]
    map_T_odom = poses.from_tq(np.array(m["translation"]), np.array(m["rotation_xyzw"]))
    odom = {ns(x.header.stamp): x.pose.pose for _, x in by_topic["/odom"]}
    stamps = tum_ns(out / "truth" / "footprint.tum")
    pose = [odom[s] for s in stamps]  # the 30 Hz odometry grid holds every device stamp
    odom_T_footprint = poses.from_tq(np.array([[p.position.x, p.position.y, p.position.z] for p in pose]),
                                     np.array([[p.orientation.x, p.orientation.y, p.orientation.z,
                                                p.orientation.w] for p in pose]))
    np.testing.assert_allclose(map_T_odom @ odom_T_footprint, truth.map_T_footprint, atol=1e-9)
    # The base really went round the pentagon, 10 drives of 0.7 m.
    p = odom_T_footprint[:, :2, 3]
    assert abs(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() - 7.0) < 1e-6
    assert np.linalg.norm(p[-1] - p[0]) < 1e-6


def test_joint_lag_and_clock_offset(simulated, bag_messages):
    """A joint state stamped s reports the joints at device time s - offset - lag."""
    out = simulated("pepper", "swing", 0, duration=SHORT["swing"], noise=False, joint_rate=60.0,
                    joint_phase=0.0, lag=0.15, clock_offset=0.1)
    by_topic = bag_messages(out)
    doc = load_truth(out).scenario
    assert (doc["joint_lag"], doc["clock_offset"]) == (0.15, 0.1)
    est, truth = footprint_from_bag(out, by_topic, shift_ns=250_000_000)
    assert np.abs(est[:, :3, 3] - truth[:, :3, 3]).max() < 1e-9
    naive, _ = footprint_from_bag(out, by_topic)
    assert np.abs(naive[:, :3, 3] - truth[:, :3, 3]).max() > 0.05


def test_swing_is_hard_and_lags_by_default(simulated, bag_messages):
    out = simulated("pepper", "swing", 0, duration=SHORT["swing"])
    by_topic = bag_messages(out)
    assert load_truth(out).scenario["joint_lag"] == 0.15
    yaw = np.array([dict(zip(m.name, m.position))["HeadYaw"] for _, m in by_topic["/joint_states"]])
    pitch = np.array([dict(zip(m.name, m.position))["HeadPitch"] for _, m in by_topic["/joint_states"]])
    assert 0.9 < np.abs(yaw).max() < 1.05 and 0.45 < np.abs(pitch).max() < 0.55


def test_general_urdf_with_its_own_frames(simulated, bag_messages, tiny_robot_config):
    out = simulated(tiny_robot_config, "bidir", 2, duration=12.0, pitch_joint="nod", **EXACT)
    doc = load_truth(out).scenario
    assert (doc["joints"]["yaw"], doc["joints"]["pitch"]) == ("turn", "nod")
    assert (doc["mount_frame"], doc["footprint_frame"]) == ("sensor_plate", "ground")
    est, truth = footprint_from_bag(out, bag_messages(out))
    assert np.abs(est[:, :3, 3] - truth[:, :3, 3]).max() < 1e-9


def test_stamps_stay_exact_with_an_epoch_start(simulated, bag_messages):
    out = simulated("rover", "bidir", 0, duration=SHORT["bidir"], start=1.7e9, **EXACT)
    by_topic = bag_messages(out)
    stamps = sorted(ns(m.header.stamp) for _, m in by_topic["/device/pose"])
    assert stamps == tum_ns(out / "truth" / "footprint.tum")
    assert stamps[0] // 1_000_000_000 == 1_700_000_000
    est, truth = footprint_from_bag(out, by_topic)
    assert np.abs(est[:, :3, 3] - truth[:, :3, 3]).max() < 1e-9


# ----------------------------------------------------------------------------- the world


def test_true_extrinsic_is_a_hololens_in_front_of_the_head(simulated):
    seen = []
    for seed in range(4):
        X = load_truth(simulated("rover", "bidir", seed, duration=SHORT["bidir"])).extrinsic
        angle = math.degrees(np.arccos(np.clip((np.trace(NOMINAL_MOUNT_R_DEVICE.T @ X[:3, :3]) - 1) / 2, -1, 1)))
        offset = np.linalg.norm(X[:3, 3] - NOMINAL_MOUNT_P_DEVICE)
        assert 1.9 < angle < 5.1 and 0.0099 < offset < 0.0201
        seen.append(X)
    assert all(np.abs(a - b).max() > 1e-3 for i, a in enumerate(seen) for b in seen[i + 1:])


def test_map_is_y_up_and_the_floor_holds_the_footprint(simulated, bag_messages):
    out = simulated("pepper", "rover", 3, duration=SHORT["rover"])
    truth = load_truth(out)
    coef = np.array(truth.scenario["floor_coef"])
    n, d = coef[:3], coef[3]
    np.testing.assert_allclose(n, [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(truth.map_T_footprint[:, :3, 3] @ n + d, 0.0, atol=1e-9)
    np.testing.assert_allclose(truth.map_T_footprint[:, :3, 2], np.tile(n, (len(truth.stamps), 1)), atol=1e-9)
    planes = np.array([m.coef for _, m in bag_messages(out)["/floor"]])
    assert len(planes) == 16  # 1 Hz over 15 s, both ends
    assert np.abs(planes - coef).max() < 0.006  # 1 mrad and 1 mm of noise
    assert np.abs(planes - coef).max() > 1e-5  # ... but noisy


def test_seeds_differ_and_repeat(simulated, tmp_path):
    a = simulated("pepper", "bidir", 5, duration=SHORT["bidir"])
    b = simulated("pepper", "bidir", 6, duration=SHORT["bidir"])
    again = simulate("pepper", "bidir", 5, tmp_path / "again", SimOptions(duration=SHORT["bidir"]))
    for name in ("footprint.tum", "extrinsic.tum", "scenario.yaml"):
        assert (a / "truth" / name).read_bytes() == (again / "truth" / name).read_bytes()
    assert (a / "session" / "session.mcap").read_bytes() == (again / "session" / "session.mcap").read_bytes()
    ta, tb = load_truth(a).scenario["map_T_odom"], load_truth(b).scenario["map_T_odom"]
    assert np.abs(np.subtract(ta["translation"], tb["translation"])).max() > 0.01


def test_noise_has_the_asked_size(simulated, bag_messages):
    out = simulated("rover", "bidir", 0, duration=30.0, joint_rate=90.0, joint_phase=0.0, joint_noise=0.0)
    by_topic = bag_messages(out)
    truth = load_truth(out)
    model = RobotModel(Config.from_yaml(out / "config.yaml").robot)
    stamps, measured, _ = device_poses(by_topic)
    names, q = joints_at(by_topic, stamps)
    predicted = truth.map_T_footprint @ model.footprint_T_mount_batch(names, q) @ truth.mount_T_device
    delta = poses.inverse(predicted) @ measured  # body-frame noise
    sigma_t = delta[:, :3, 3].std(axis=0)
    sigma_r = poses.rotvec(delta).std(axis=0)
    assert np.all((0.0008 < sigma_t) & (sigma_t < 0.0012)), sigma_t
    assert np.all((0.0004 < sigma_r) & (sigma_r < 0.0006)), sigma_r


def test_odometry_drifts_slowly_when_the_base_moves(simulated, bag_messages):
    out = simulated("rover", "drift", 0, duration=120.0)
    by_topic = bag_messages(out)
    truth = load_truth(out)
    m = truth.scenario["map_T_odom"]
    odom_T_map = poses.inverse(poses.from_tq(np.array(m["translation"]), np.array(m["rotation_xyzw"])))
    true_xy = (odom_T_map @ truth.map_T_footprint)[:, :2, 3]
    odom = sorted(((ns(x.header.stamp), x.pose.pose.position) for _, x in by_topic["/odom"]), key=lambda r: r[0])
    o_stamps = np.array([s for s, _ in odom])
    o_xy = np.array([[p.x, p.y] for _, p in odom])
    t_stamps = np.array(tum_ns(out / "truth" / "footprint.tum"))
    at = np.searchsorted(o_stamps, t_stamps[-1])
    error = np.linalg.norm(o_xy[min(at, len(o_xy) - 1)] - true_xy[-1])
    travelled = np.linalg.norm(np.diff(true_xy, axis=0), axis=1).sum()
    assert travelled > 2.0
    assert 0.001 < error < 0.03 * travelled


def test_rover_wheels_roll_with_the_base(simulated, bag_messages):
    out = simulated("rover", "rover", 1, duration=SHORT["rover"], **EXACT)
    by_topic = bag_messages(out)
    first, last = by_topic["/joint_states"][0][1], by_topic["/joint_states"][-1][1]
    first_position, last_position = dict(zip(first.name, first.position)), dict(zip(last.name, last.position))
    left = last_position["wheel_left_joint"] - first_position["wheel_left_joint"]
    right = last_position["wheel_right_joint"] - first_position["wheel_right_joint"]
    # 7 m driven and one full turn: (l + r) r / 2 = path, (r - l) r / (2 * 0.22) = 2 pi.
    assert abs((left + right) * 0.10 / 2 - 7.0) < 1e-9
    assert abs((right - left) * 0.10 / 0.44 - 2 * math.pi) < 1e-9


def test_drift_moves_the_extrinsic_smoothly(simulated):
    truth = load_truth(simulated("pepper", "drift", 0, duration=SHORT["drift"]))
    X = truth.mount_T_device
    total = math.degrees(poses.angle_between(X[0], X[-1]))
    shift = np.linalg.norm(X[-1, :3, 3] - X[0, :3, 3])
    assert 1.4 < total < 2.6 and 0.001 < shift < 0.015
    steps = poses.angle_between(X[:-1], X[1:])
    assert steps.max() < 3 * math.radians(2.5) / (0.8 * SHORT["drift"] * 30)  # smooth: no step
    doc = truth.scenario["drift"]
    assert abs(np.linalg.norm(doc["rotvec"]) - math.radians(total)) < 1e-6


def test_swing_supplies_a_slightly_wrong_calibration(simulated):
    out = simulated("rover", "swing", 4, duration=SHORT["swing"])
    supplied = yaml.safe_load((out / "calibration_supplied.yaml").read_text())
    assert set(supplied) >= {"mount_frame", "translation", "rotation_xyzw", "std", "observability"}
    assert supplied["mount_frame"] == "pan_tilt_head"
    assert set(supplied["observability"].values()) == {"motion"}
    assert set(supplied["std"]) == set(supplied["observability"]) == {"tx", "ty", "tz", "rx", "ry", "rz"}
    wrong = poses.from_tq(np.array(supplied["translation"]), np.array(supplied["rotation_xyzw"]))
    X = load_truth(out).extrinsic
    assert abs(math.degrees(poses.angle_between(X, wrong)) - 1.0) < 1e-6
    assert abs(np.linalg.norm(wrong[:3, 3] - X[:3, 3]) - 0.005) < 0.0005


# ----------------------------------------------------------------------------- faults


def test_faults_session_holds_every_kind_of_bad_input(simulated, bag_messages):
    out = simulated("pepper", "faults", 0, duration=SHORT["faults"])
    by_topic = bag_messages(out)
    truth = load_truth(out)
    faults = truth.scenario["faults"]
    assert {f["kind"] for f in faults} == FAULT_KINDS
    by_kind: dict[str, list[dict]] = {}
    for f in faults:
        by_kind.setdefault(f["kind"], []).append(f)
        assert set(f) == {"kind", "topic", "stamp", "detail"}

    stamps, _, quats = device_poses(by_topic)
    raw = {ns(m.header.stamp): m for _, m in by_topic["/device/pose"]}

    def device_at(fault):
        return raw[int(round(fault["stamp"] * 1e9))]

    assert math.isnan(device_at(by_kind["nan_pose"][0]).pose.position.x)
    assert math.isinf(device_at(by_kind["inf_pose"][0]).pose.position.y)
    o = device_at(by_kind["zero_quaternion"][0]).pose.orientation
    assert (o.x, o.y, o.z, o.w) == (0.0, 0.0, 0.0, 0.0)
    for kind, norm in (("quaternion_near_unit", 1.003), ("quaternion_far_from_unit", 1.25)):
        o = device_at(by_kind[kind][0]).pose.orientation
        assert abs(math.sqrt(o.x ** 2 + o.y ** 2 + o.z ** 2 + o.w ** 2) - norm) < 1e-9

    dup = int(round(by_kind["duplicate_stamp"][0]["stamp"] * 1e9))
    assert list(stamps).count(dup) == 2

    def unordered(topic):
        in_log_order = [ns(m.header.stamp) for _, m in by_topic[topic]]
        return any(b < a for a, b in zip(in_log_order, in_log_order[1:]))

    assert {f["topic"] for f in by_kind["out_of_order"]} == {"/device/pose", "/joint_states"}
    assert unordered("/device/pose") and unordered("/joint_states")

    unknown = int(round(by_kind["unknown_joint"][0]["stamp"] * 1e9))
    msg = next(m for _, m in by_topic["/joint_states"] if ns(m.header.stamp) == unknown)
    assert "no_such_joint" in msg.name and len(msg.name) == len(msg.position)

    gaps = np.diff(np.unique(stamps)) * 1e-9
    assert 0.95 < gaps.max() < 1.1 and (gaps > 0.1).sum() == 1
    assert int(round(by_kind["gap"][0]["stamp"] * 1e9)) == np.unique(stamps)[np.argmax(gaps)]

    j_stamps = [ns(m.header.stamp) for _, m in by_topic["/joint_states"]]
    outside = [int(round(f["stamp"] * 1e9)) for f in by_kind["outside_joint_span"]]
    assert sum(s < min(j_stamps) for s in stamps) == sum(s < min(j_stamps) for s in outside) >= 10
    assert sum(s > max(j_stamps) for s in stamps) == sum(s > max(j_stamps) for s in outside) >= 10

    # The jump: measured poses 0.4 m off the truth for 1.5 s, then back.
    [[t0, t1]] = truth.scenario["jumps"]
    assert abs(t1 - t0 - 1.5) < 0.05
    model = RobotModel(Config.from_yaml(out / "config.yaml").robot)
    unique, first = np.unique(stamps, return_index=True)
    _, measured, _ = device_poses(by_topic)
    measured = measured[first]
    inside_joints = (unique >= min(j_stamps)) & (unique <= max(j_stamps))
    names, q = joints_at(by_topic, unique[inside_joints])
    predicted = truth.map_T_footprint[inside_joints] @ model.footprint_T_mount_batch(names, q) \
        @ truth.mount_T_device[inside_joints]
    off = np.linalg.norm(measured[inside_joints][:, :3, 3] - predicted[:, :3, 3], axis=1)
    t = unique[inside_joints] * 1e-9
    jumped = (t >= t0 - 1e-6) & (t <= t1 + 1e-6)
    finite = np.isfinite(off)
    assert np.all(np.abs(off[jumped & finite] - 0.4) < 0.1)
    assert np.all(off[~jumped & finite] < 0.02)


# ----------------------------------------------------------------------------- CLI and errors


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="slamcal simulate")
    add_arguments(parser)
    return parser.parse_args(argv)


def test_cli_writes_a_session_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["--robot", "rover", "--scenario", "swing", "--seed", "3", "--out", str(out), "--duration", "9",
            "--no-noise", "--lag", "0.05", "--clock-offset", "-0.2", "--device-rate", "15", "--joint-rate", "45"]
    assert main(parse(argv)) == 0
    assert "136 device poses" in capsys.readouterr().out
    doc = load_truth(out).scenario
    options = doc["options"]
    used = (options["noise"], options["lag"], options["clock_offset"], options["device_rate"])
    assert used == (False, 0.05, -0.2, 15.0)
    before = (out / "truth" / "footprint.tum").read_bytes()
    with pytest.raises(SessionError, match="exists already"):
        main(parse(argv))
    assert (out / "truth" / "footprint.tum").read_bytes() == before
    assert main(parse(argv[:5] + ["4"] + argv[6:] + ["--force"])) == 0
    assert (out / "truth" / "footprint.tum").read_bytes() != before
    assert [p.name for p in tmp_path.iterdir()] == ["cli"]  # no scratch folder left


def test_cli_robot_config(tmp_path, tiny_robot_config):
    out = tmp_path / "tiny"
    assert main(parse(["--robot-config", str(tiny_robot_config), "--scenario", "swing", "--out", str(out),
                       "--duration", "8", "--pitch-joint", "nod"])) == 0
    assert load_truth(out).scenario["robot"] == "tiny"
    stamps, T = read_tum(out / "truth" / "footprint.tum")
    assert len(stamps) == 241 and T.shape == (241, 4, 4)


@pytest.mark.parametrize("robot, scenario, options, error, match", [
    ("marvin", "bidir", {}, ConfigError, "no shipped robot 'marvin'"),
    ("pepper", "dance", {}, ConfigError, "unknown scenario 'dance'"),
    ("pepper", "faults", {"duration": 4.0}, InputError, "at least 12.0 s"),
    ("pepper", "bidir", {"device_rate": -30.0}, InputError, "device_rate"),
    ("pepper", "bidir", {"joint_noise": -1.0}, InputError, "joint_noise"),
    ("pepper", "bidir", {"lag": math.nan}, InputError, "lag"),
    ("pepper", "bidir", {"yaw_joint": "LShoulderPitch"}, ConfigError, "'LShoulderPitch' is not on the"),
    ("pepper", "navigate", {"duration": 20.0}, InputError, "at least 30.0 s"),
    ("pepper", "navigate", {"duration": 30.0, "tracking_loss": 20.0}, InputError, "leaves less than 5 s"),
    ("pepper", "navigate", {"duration": 30.0, "tracking_loss_at": 2.0}, InputError, "leaves less than 5 s"),
    ("pepper", "navigate", {"tracking_loss": 0.0}, InputError, "tracking_loss must be a positive"),
    ("pepper", "navigate", {"odom_drift": 0.5}, InputError, "odom_drift"),
])
def test_bad_requests_are_named(tmp_path, robot, scenario, options, error, match):
    with pytest.raises(error, match=match):
        simulate(robot, scenario, 0, tmp_path / "x", SimOptions(**options))
    assert not (tmp_path / "x").exists()


def test_a_scenario_needing_a_joint_the_robot_lacks(tmp_path, tiny_robot_config):
    with pytest.raises(InputError, match="needs a head pitch joint"):
        simulate(str(tiny_robot_config), "bidir", 0, tmp_path / "x", SimOptions(duration=10.0))
    # ... while the rover scenario needs no head joint at all.
    out = simulate(str(tiny_robot_config), "rover", 0, tmp_path / "y", SimOptions(duration=10.0))
    assert load_truth(out).scenario["joints"]["pitch"] is None


def test_faults_joint_states_are_bidirs_own_samples(simulated, bag_messages) -> None:
    """The faults session is bidir of the same seed with faults injected.

    The joint states it keeps are bidir's, noise and all.
    """
    def joints(folder):
        out = {}
        for _, m in bag_messages(folder)["/joint_states"]:
            out.setdefault((m.header.stamp.sec, m.header.stamp.nanosec), []).append((tuple(m.name), tuple(m.position)))
        return out

    f, b = joints(simulated("pepper", "faults", 0)), joints(simulated("pepper", "bidir", 0))
    common = [k for k in f if k in b]
    assert len(common) > 0.9 * len(f)
    same = sum(1 for k in common if f[k][0] in b[k])
    assert same >= len(common) - 3, (same, len(common))  # the few the faults rewrote (unknown joint, ...)


def test_a_drifting_robot_clock(simulated, bag_messages) -> None:
    drift, offset = 1e-3, 0.25
    folder = simulated("rover", "rover", 0, duration=20.0, clock_offset=offset, clock_drift=drift, noise=False)
    for topic in ("/joint_states", "/odom"):
        rows = bag_messages(folder)[topic]
        log = np.array([t for t, _ in rows]) * 1e-9  # true time
        stamp = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in rows])
        # robot stamp = true + offset + drift * (true - start)
        assert np.allclose(stamp - log, offset + drift * (log - 100.0), atol=2e-9), topic
