"""The navigate scenario: a tour with drifting odometry, a y-up device map, a tracking loss and a new map.

Its truth must be self-consistent, checked from the bag (rosbags' AnyReader)
through RobotModel and numpy, independently of the session reader: the true
``map -> odom`` composed with the written /odom is the true footprint in the
navigation map; the device poses, with X and the kinematics, give the true
footprint in the device map current at their time, which is the navigation
map's footprint seen through that map's ``T_map_devicemap``.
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
from estimator.sim.robots import load_robot
from estimator.sim.scenarios import build_timeline
from estimator.sim.simulate import SimOptions, add_arguments, load_truth, main, read_tum, simulate

# Noise on, odometry and joints sampled on the device grid (so truths meet at the very stamps).
ALIGNED = {"duration": 60.0, "odom_rate": 30.0, "odom_phase": 0.0, "joint_rate": 90.0, "joint_phase": 0.0}
EXACT = {**ALIGNED, "noise": False}


def ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps [ns, exact] and poses (N, 4, 4) of a truth TUM file."""
    stamps = []
    for line in path.read_text().splitlines():
        sec, frac = line.split()[0].split(".")
        stamps.append(int(sec) * 1_000_000_000 + int(frac))
    return np.array(stamps), read_tum(path)[1]


def pose_of(p) -> np.ndarray:
    return poses.from_tq(np.array([p.position.x, p.position.y, p.position.z]),
                         np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]))


def stream(by_topic, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamps [ns] and poses of /device/pose or /odom, in stamp order."""
    rows = sorted(((ns(m.header.stamp), m) for _, m in by_topic[topic]), key=lambda r: r[0])
    get = (lambda m: m.pose) if topic == "/device/pose" else (lambda m: m.pose.pose)
    return np.array([s for s, _ in rows]), np.stack([pose_of(get(m)) for _, m in rows])


def tq(d: dict) -> np.ndarray:
    return poses.from_tq(np.array(d["translation"]), np.array(d["rotation_xyzw"]))


def yaw_of(T: np.ndarray) -> np.ndarray:
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


# ----------------------------------------------------------------------------- the truth is self-consistent


@pytest.mark.parametrize("robot", ["pepper", "rover"])
def test_map_to_odom_composed_with_the_written_odometry_is_the_footprint_in_map(simulated, bag_messages, robot):
    out = simulated(robot, "navigate", 1, **ALIGNED)
    o_stamps, odom = stream(bag_messages(out), "/odom")
    m_stamps, map_odom = tum(out / "truth" / "map_odom.tum")
    np.testing.assert_array_equal(m_stamps, o_stamps)  # one true map -> odom per odometry message
    f_stamps, footprint = tum(out / "truth" / "footprint_map.tum")
    at = np.searchsorted(o_stamps, f_stamps)
    np.testing.assert_array_equal(o_stamps[at], f_stamps)  # the 30 Hz odometry holds every device stamp
    np.testing.assert_allclose(map_odom[at] @ odom[at], footprint, atol=1e-9)
    # The navigation map is z up with the floor at z = 0; map -> odom is planar too.
    for T in (footprint, map_odom):
        np.testing.assert_allclose(T[:, 2, 3], 0.0, atol=1e-12)
        np.testing.assert_allclose(T[:, :3, 2], np.tile([0.0, 0.0, 1.0], (len(T), 1)), atol=1e-12)
    # map -> odom changes as the odometry drifts: more than its white noise, by the end.
    assert np.linalg.norm(map_odom[-1, :2, 3] - map_odom[0, :2, 3]) > 0.02


@pytest.mark.parametrize("robot", ["pepper", "rover"])
def test_device_poses_give_the_footprint_in_the_device_map_current_at_their_time(simulated, bag_messages, robot):
    out = simulated(robot, "navigate", 2, **EXACT)
    by_topic = bag_messages(out)
    truth = load_truth(out)
    nav = truth.scenario["navigation"]
    model = RobotModel(Config.from_yaml(out / "config.yaml").robot)
    d_stamps, map_T_device = stream(by_topic, "/device/pose")
    assert {m.header.frame_id for _, m in by_topic["/device/pose"]} == {"map"}  # the device calls its map "map" too
    j_rows = sorted(((ns(m.header.stamp), m) for _, m in by_topic["/joint_states"]), key=lambda r: r[0])
    j_stamps = np.array([s for s, _ in j_rows])
    names = tuple(j_rows[0][1].name)
    at = np.searchsorted(j_stamps, d_stamps)
    np.testing.assert_array_equal(j_stamps[at], d_stamps)  # 90 Hz joints hold every device stamp
    q = np.array([j_rows[i][1].position for i in at])
    est = map_T_device @ poses.inverse(truth.mount_T_device) @ poses.inverse(model.footprint_T_mount_batch(names, q))
    t_stamps, footprint = tum(out / "truth" / "footprint.tum")
    np.testing.assert_array_equal(t_stamps, d_stamps)
    np.testing.assert_allclose(est, footprint, atol=1e-9)

    # ... which is the navigation map's footprint through each segment's T_map_devicemap.
    f_stamps, in_map = tum(out / "truth" / "footprint_map.tum")
    first = nav["tracking_loss"]["first_pose_ns"]
    assert nav["relocalization_ns"] == first
    segment = (d_stamps >= first).astype(int)
    assert set(segment) == {0, 1}
    T_map_devicemap = np.stack([tq(m["T_map_devicemap"]) for m in nav["device_maps"]])
    expected = poses.inverse(T_map_devicemap[segment]) @ in_map[np.searchsorted(f_stamps, d_stamps)]
    np.testing.assert_allclose(footprint, expected, atol=1e-9)
    for k, m in enumerate(nav["device_maps"]):
        inside = d_stamps[segment == k]
        assert (inside.min(), inside.max()) == (m["t0_ns"], m["t1_ns"])


def test_device_maps_are_y_up_and_the_floor_comes_in_the_map_of_its_time(simulated, bag_messages):
    out = simulated("pepper", "navigate", 3, duration=60.0)
    truth = load_truth(out)
    nav = truth.scenario["navigation"]
    maps = nav["device_maps"]
    T = [tq(m["T_map_devicemap"]) for m in maps]
    coef = [np.array(m["floor_coef"]) for m in maps]
    for k in range(2):
        np.testing.assert_allclose(T[k][:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # the device map's +y is up
        np.testing.assert_allclose(coef[k][:3], [0, 1, 0], atol=1e-12)
    # A new map: another heading (at least 30 deg) and origin (1-4 m along the floor, 0.2-1 m up or down).
    turn = math.degrees(poses.angle_between(T[0], T[1]))
    assert 30.0 - 1e-9 <= turn <= 180.0
    shift = poses.inverse(T[1])[:3, 3] - poses.inverse(T[0])[:3, 3]  # the navigation map's origin, seen from each
    assert 1.0 - 1e-9 <= math.hypot(shift[0], shift[2]) <= 4.0 + 1e-9
    assert 0.2 - 1e-9 <= abs(shift[1]) <= 1.0 + 1e-9
    assert abs(coef[0][3] - coef[1][3]) == pytest.approx(abs(shift[1]), abs=1e-12)  # so the floor moved as much
    np.testing.assert_allclose(truth.scenario["floor_coef"], coef[0], atol=1e-12)  # top level: the first map

    # The footprint in each device map lies on that map's floor.
    first = nav["tracking_loss"]["first_pose_ns"]
    stamps, footprint = tum(out / "truth" / "footprint.tum")
    segment = (stamps >= first).astype(int)
    for k in range(2):
        p = footprint[segment == k, :3, 3]
        np.testing.assert_allclose(p @ coef[k][:3] + coef[k][3], 0.0, atol=1e-9)

    # /floor at 1 Hz in the map current at its time, none while lost.
    last = nav["tracking_loss"]["last_pose_ns"]
    planes = [(t, np.array(m.coef)) for t, m in bag_messages(out)["/floor"]]
    before = [c for t, c in planes if t <= last]
    after = [c for t, c in planes if t >= first]
    assert len(before) + len(after) == len(planes) and len(before) >= 10 and len(after) >= 20
    start = stamps[0]
    lost_seconds = [k for k in range(61) if last < start + k * 1_000_000_000 < first]
    assert len(planes) == 61 - len(lost_seconds) and len(lost_seconds) >= 7  # 1 Hz, none of the loss's
    assert np.abs(np.array(before) - coef[0]).max() < 0.006  # 1 mrad and 1 mm of noise
    assert np.abs(np.array(after) - coef[1]).max() < 0.006
    assert not any(last < t < first for t, _ in planes)


def test_the_device_is_lost_for_the_time_asked_while_the_base_drives(simulated, bag_messages):
    for loss, at, out in ((8.0, None, simulated("rover", "navigate", 3, duration=60.0)),
                          (5.0, None, simulated("rover", "navigate", 3, duration=60.0, tracking_loss=5.0)),
                          (8.0, 36.0, simulated("rover", "navigate", 3, duration=60.0, tracking_loss_at=36.0))):
        truth = load_truth(out)
        nav = truth.scenario["navigation"]
        lost = nav["tracking_loss"]
        d_stamps = np.array(sorted(ns(m.header.stamp) for _, m in bag_messages(out)["/device/pose"]))
        steps = np.diff(d_stamps)
        i = int(np.argmax(steps))
        assert (d_stamps[i], d_stamps[i + 1]) == (lost["last_pose_ns"], lost["first_pose_ns"])
        assert steps[i] == round(loss * 1e9) and lost["duration"] == loss
        assert np.all(np.delete(steps, i) < 0.04e9)  # nothing else missing
        t_last = (lost["last_pose_ns"] - d_stamps[0]) * 1e-9
        f_stamps, in_map = tum(out / "truth" / "footprint_map.tum")
        inside = (f_stamps > lost["last_pose_ns"]) & (f_stamps < lost["first_pose_ns"])
        moved = np.linalg.norm(np.diff(in_map[inside, :2, 3], axis=0), axis=1).sum()
        if at is None:
            # By default centred on the leg of the tour nearest halfway: the base drives straight through it.
            legs = [(s["t0"], s["t1"]) for s in truth.scenario["segments"] if s["kind"] == "mixed"]
            middle = min(((a + b) / 2 - 100.0 for a, b in legs), key=lambda m: abs(m - 30.0))
            assert abs(t_last + loss / 2 - middle) < 0.02
            turned = abs(np.diff(np.unwrap(yaw_of(in_map[inside])))).sum()
            assert moved > 0.5 * loss * 0.4 and turned < 1e-9
        else:
            assert abs(t_last - at) < 0.02
        # The truth in the navigation map goes on through the loss; the device-map truth has no line there.
        assert np.all(np.diff(f_stamps) < 0.04e9) and len(f_stamps) == 1801
        t_stamps, _ = tum(out / "truth" / "footprint.tum")
        np.testing.assert_array_equal(t_stamps, d_stamps)


def test_odometry_drifts_visibly_by_its_drawn_scales(simulated, bag_messages):
    out = simulated("rover", "navigate", 4, duration=120.0)
    nav = load_truth(out).scenario["navigation"]
    distance, turning = nav["odom_scale"]["distance"], nav["odom_scale"]["turning"]
    assert 0.01 - 1e-12 <= abs(distance - 1) <= 0.02 + 1e-12 and 0.01 - 1e-12 <= abs(turning - 1) <= 0.03 + 1e-12

    # Odometry alone, started at the true pose, ends far off the truth.
    o_stamps, odom = stream(bag_messages(out), "/odom")
    m_stamps, map_odom = tum(out / "truth" / "map_odom.tum")
    f_stamps, footprint = tum(out / "truth" / "footprint_map.tum")
    reckoned = map_odom[0] @ odom[np.searchsorted(o_stamps, f_stamps)]
    error = np.linalg.norm(reckoned[:, :2, 3] - footprint[:, :2, 3], axis=1)
    travelled = np.linalg.norm(np.diff(footprint[:, :2, 3], axis=0), axis=1).sum()
    assert travelled > 15.0
    assert error.max() > 0.2, error.max()  # 1-2 % of 20 m, and 1-3 % of each 90 deg turn at lever arms of metres

    # The measured turning: the odometry's heading change over the session is turning x the true one.
    true_turn = np.unwrap(yaw_of(footprint))
    odom_turn = np.unwrap(yaw_of(odom[np.searchsorted(o_stamps, f_stamps)]))
    assert abs(true_turn[-1] - true_turn[0]) > math.pi / 2 - 0.01
    assert abs((odom_turn[-1] - odom_turn[0]) / (true_turn[-1] - true_turn[0]) - turning) < 0.002

    # scenario.yaml's drift over the loss is dead reckoning from the last pose before it to the first after.
    lost = nav["tracking_loss"]
    a = int(np.argmin(np.abs(o_stamps - lost["last_pose_ns"])))
    b = int(np.argmin(np.abs(o_stamps - lost["first_pose_ns"])))
    gap = np.linalg.norm((map_odom[a] @ odom[b])[:2, 3] - (map_odom[b] @ odom[b])[:2, 3])
    assert abs(gap - lost["odometry_drift"]) < 1e-9


def test_initial_pose_is_the_true_footprint_in_map_early_on(simulated, bag_messages):
    out = simulated("pepper", "navigate", 5, duration=40.0)
    nav = load_truth(out).scenario["navigation"]
    [(log_ns, msg)] = bag_messages(out)["/initialpose"]
    assert msg.header.frame_id == "map" == nav["initial_pose"]["frame_id"]
    f_stamps, footprint = tum(out / "truth" / "footprint_map.tum")
    assert ns(msg.header.stamp) == f_stamps[0] + 1_000_000_000 == log_ns == nav["initial_pose"]["stamp_ns"]
    T = footprint[np.searchsorted(f_stamps, ns(msg.header.stamp))]
    np.testing.assert_allclose(pose_of(msg.pose.pose), T, atol=1e-9)
    np.testing.assert_allclose(footprint[0], T, atol=1e-12)  # the robot still stands there
    cov = np.array(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(np.diag(cov), [1e-4, 1e-4, 0, 0, 0, 1e-4])
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
    assert (nav["initial_pose"]["x"], nav["initial_pose"]["y"]) == pytest.approx((T[0, 3], T[1, 3]), abs=1e-12)

    # --no-initial-pose: none.
    out = simulated("pepper", "navigate", 5, duration=40.0, initial_pose=False)
    assert "/initialpose" not in bag_messages(out)
    assert load_truth(out).scenario["navigation"]["initial_pose"] is None


# ----------------------------------------------------------------------------- the tour


@pytest.mark.parametrize("robot", ["pepper", "rover"])
def test_the_default_tour_drives_turns_stops_and_scans_for_four_minutes(robot):
    rob = load_robot(robot)
    head = {n: rob.standing[n] for n in (rob.yaw, rob.pitch)}
    tl = build_timeline("navigate", None, rob.yaw, rob.pitch, head, rob.limits)
    assert tl.t == pytest.approx(240.0)
    kinds = [k for k, _, _ in tl.segments]
    assert kinds.count("mixed") >= 6 and kinds.count("horizontal_rotation") >= 5  # legs (driving, scanning), corners
    assert kinds.count("vertical_rotation") >= 15 and "still" in kinds
    t = np.linspace(0.0, tl.t, 24001)
    x, y, yaw, path = tl.base(t)
    assert path[-1] > 35.0 and np.abs(np.diff(x) / np.diff(t)).max() < 0.41  # 0.4 m/s at most
    assert abs(yaw[-1] - yaw[0]) > 5 * math.pi / 2 - 1e-6  # a loop round the block and more, turning left
    moving = np.abs(np.gradient(path, t)) > 0.05
    for name in (rob.yaw, rob.pitch):
        q = tl.head[name].at(t)
        lim = rob.limits[name]
        assert lim.lower < q.min() and q.max() < lim.upper
        assert np.ptp(q[moving]) > (1.0 if name == rob.yaw else 0.3)  # the head scans while the base drives
    # A shorter tour keeps the speeds: fewer legs, none faster.
    short = build_timeline("navigate", 60.0, rob.yaw, rob.pitch, head, rob.limits)
    assert short.t == pytest.approx(60.0)
    _, _, _, p = short.base(np.linspace(0, 60.0, 6001))
    assert np.abs(np.diff(p) / 0.01).max() < 0.41


def test_seeds_draw_other_maps_and_repeat_to_the_byte(simulated, tmp_path):
    a = simulated("rover", "navigate", 6, duration=32.0)
    b = simulated("rover", "navigate", 7, duration=32.0)
    again = simulate("rover", "navigate", 6, tmp_path / "again", SimOptions(duration=32.0))
    for name in ("footprint.tum", "footprint_map.tum", "map_odom.tum", "extrinsic.tum", "scenario.yaml"):
        assert (a / "truth" / name).read_bytes() == (again / "truth" / name).read_bytes()
    assert (a / "session" / "session.mcap").read_bytes() == (again / "session" / "session.mcap").read_bytes()
    na, nb = (load_truth(x).scenario["navigation"] for x in (a, b))
    for key in ("map_T_odom_start",):
        assert np.abs(np.subtract(na[key]["translation"], nb[key]["translation"])).max() > 0.01
    assert na["odom_scale"] != nb["odom_scale"]
    assert na["device_maps"][1]["T_map_devicemap"] != nb["device_maps"][1]["T_map_devicemap"]


def test_cli_options_of_navigate(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="slamcal simulate")
    add_arguments(parser)
    out = tmp_path / "nav"
    args = parser.parse_args(["--robot", "rover", "--scenario", "navigate", "--seed", "2", "--out", str(out),
                              "--duration", "32", "--tracking-loss", "6", "--no-initial-pose", "--odom-drift", "0.03"])
    assert main(args) == 0
    assert "navigate on rover, seed 2, 32.0 s" in capsys.readouterr().out
    doc = yaml.safe_load((out / "truth" / "scenario.yaml").read_text())
    nav = doc["navigation"]
    assert nav["tracking_loss"]["duration"] == 6.0 and nav["initial_pose"] is None
    assert [abs(v - 1) for v in nav["odom_scale"].values()] == pytest.approx([0.03, 0.03])
    assert (doc["options"]["tracking_loss"], doc["options"]["initial_pose"], doc["options"]["odom_drift"]) == (
        6.0, False, 0.03)
    # Other scenarios' scenario.yaml do not name navigate's options.
    bidir = simulate("rover", "bidir", 2, tmp_path / "bidir", SimOptions(duration=6.0))
    options = load_truth(bidir).scenario["options"]
    assert "tracking_loss" not in options and "initial_pose" not in options and options["odom_drift"] == 0.005
