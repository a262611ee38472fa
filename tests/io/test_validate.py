"""Per-message checks: every reason, with its stamp; stream order, gaps and relocalization jumps."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from estimator.config import ValidationConfig
from estimator.core.events import Event
from estimator.core.samples import InputReport
from estimator.io import validate
from estimator.io.messages import JointValue, PlaneValue, PoseValue

CFG = ValidationConfig()
TOPIC = "/device/pose"


def pose(stamp: float = 12.5, t=(1.0, 2.0, 3.0), q=(0.0, 0.0, 0.6, 0.8), frame: str = "map") -> PoseValue:
    return PoseValue(stamp, frame, np.array(t, dtype=float), np.array(q, dtype=float))


def only_event(report: InputReport) -> tuple[str, str, float, str]:
    assert len(report.rejections) == 1, report.rejections
    r = report.rejections[0]
    return r.topic, r.reason, r.stamp, r.detail


# --- poses -------------------------------------------------------------------------------------------


def test_good_pose_passes_unchanged_and_silent():
    report = InputReport()
    value = pose()
    assert validate.check_pose(value, TOPIC, report, CFG) is value
    assert not report.counts


@pytest.mark.parametrize(
    "t, q, reason",
    [
        ((math.nan, 0.0, 0.0), (0, 0, 0, 1), "nan"),
        ((0.0, math.inf, 0.0), (0, 0, 0, 1), "nan"),
        ((0.0, 0.0, 0.0), (0, 0, math.nan, 1), "nan"),
        ((0.0, 0.0, 0.0), (0, 0, 0, 0), "zero_quaternion"),
        ((0.0, 0.0, 0.0), (0, 0, 0, 1.5), "quaternion_not_unit"),
        ((0.0, 0.0, 0.0), (0, 0, 0, 0.98), "quaternion_not_unit"),
    ],
)
def test_bad_pose_rejected_with_reason_and_stamp(t, q, reason):
    report = InputReport()
    assert validate.check_pose(pose(12.5, t, q), TOPIC, report, CFG) is None
    assert only_event(report)[:3] == (TOPIC, reason, 12.5)


def test_quaternion_within_tolerance_is_normalised_and_counted():
    report = InputReport()
    q = np.array([0.0, 0.0, 0.6, 0.8]) * 1.005
    out = validate.check_pose(pose(7.0, q=q), TOPIC, report, CFG)
    assert out is not None
    np.testing.assert_allclose(out.quat_xyzw, [0.0, 0.0, 0.6, 0.8], atol=1e-15)
    topic, reason, stamp, detail = only_event(report)
    assert (topic, reason, stamp) == (TOPIC, "quaternion_normalised", 7.0)
    assert "1.005" in detail


def test_float_noise_on_the_quaternion_is_normalised_silently():
    report = InputReport()
    q = np.array([0.0, 0.0, 0.6, 0.8]) * (1 + 3e-8)
    out = validate.check_pose(pose(q=q), TOPIC, report, CFG)
    assert out is not None and abs(np.linalg.norm(out.quat_xyzw) - 1) < 1e-15
    assert not report.counts


def test_tolerance_comes_from_the_config():
    report = InputReport()
    strict = ValidationConfig(quaternion_tolerance=1e-4)
    assert validate.check_pose(pose(q=(0, 0, 0, 1.005)), TOPIC, report, strict) is None
    assert report.count("quaternion_not_unit") == 1


def test_empty_frame_id_is_noted_and_kept():
    report = InputReport()
    assert validate.check_pose(pose(3.0, frame=""), TOPIC, report, CFG) is not None
    assert only_event(report)[:3] == (TOPIC, "empty_frame_id", 3.0)


@pytest.mark.parametrize("stamp, reason", [(-1.0, "bad_stamp"), (math.nan, "nan"), (math.inf, "nan")])
def test_bad_stamp_rejected(stamp, reason):
    report = InputReport()
    assert validate.check_pose(pose(stamp), TOPIC, report, CFG) is None
    assert only_event(report)[1] == reason


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=8, max_size=8))
def test_check_pose_never_raises_and_returns_unit_quaternions(values):
    report = InputReport()
    stamp, *rest = values
    out = validate.check_pose(pose(stamp, rest[:3], rest[3:]), TOPIC, report, CFG)
    if out is None:
        assert sum(report.counts.values()) >= 1
    else:
        assert abs(np.linalg.norm(out.quat_xyzw) - 1.0) < 1e-12
        assert np.all(np.isfinite(out.translation))


# --- joints ------------------------------------------------------------------------------------------


def joints(names, positions, stamp=4.25) -> JointValue:
    return JointValue(stamp, tuple(names), np.array(positions, dtype=float))


def test_good_joints_pass_unchanged():
    report = InputReport()
    value = joints(["a", "b"], [0.1, 0.2])
    assert validate.check_joints(value, "/joint_states", report, CFG, frozenset("ab")) is value
    assert not report.counts


def test_joint_length_mismatch():
    report = InputReport()
    assert validate.check_joints(joints(["a", "b"], [0.1]), "/joint_states", report, CFG) is None
    topic, reason, stamp, detail = only_event(report)
    assert (topic, reason, stamp) == ("/joint_states", "joint_length_mismatch", 4.25)
    assert "2 names but 1 positions" in detail


def test_empty_joint_state():
    report = InputReport()
    assert validate.check_joints(joints([], []), "/joint_states", report, CFG) is None
    assert only_event(report)[:3] == ("/joint_states", "empty_joint_state", 4.25)


def test_nan_joint_dropped_the_others_kept():
    report = InputReport()
    out = validate.check_joints(joints(["a", "b", "c"], [0.1, math.nan, 0.3]), "/joint_states", report, CFG)
    assert out is not None and out.names == ("a", "c")
    np.testing.assert_array_equal(out.positions, [0.1, 0.3])
    topic, reason, stamp, detail = only_event(report)
    assert (reason, stamp) == ("nan", 4.25) and "b" in detail


def test_unknown_joint_counted_by_name_known_kept():
    report = InputReport()
    out = validate.check_joints(
        joints(["HeadYaw", "Finger9", "HeadPitch"], [0.1, 0.2, 0.3]), "/joint_states", report, CFG,
        known=frozenset({"HeadYaw", "HeadPitch"}),
    )
    assert out is not None and out.names == ("HeadYaw", "HeadPitch")
    np.testing.assert_array_equal(out.positions, [0.1, 0.3])
    topic, reason, stamp, detail = only_event(report)
    assert (reason, stamp) == ("unknown_joint", 4.25) and "Finger9" in detail


def test_only_unknown_joints_gives_nothing():
    report = InputReport()
    assert validate.check_joints(joints(["x"], [0.1]), "/joint_states", report, CFG, frozenset({"a"})) is None
    assert report.count("unknown_joint", "/joint_states") == 1


def test_joint_named_twice_keeps_the_first():
    report = InputReport()
    out = validate.check_joints(joints(["a", "a"], [0.1, 0.9]), "/joint_states", report, CFG)
    assert out is not None and out.names == ("a",) and out.positions.tolist() == [0.1]
    assert only_event(report)[1] == "duplicate_joint"


# --- planes ------------------------------------------------------------------------------------------


def test_plane_scaled_to_unit_normal():
    report = InputReport()
    out = validate.check_plane(PlaneValue(np.array([0.0, 0.0, 2.0, -1.0])), "/floor", report, CFG, 9.0)
    assert out is not None
    np.testing.assert_allclose(out.coef, [0.0, 0.0, 1.0, -0.5], atol=1e-15)
    assert not report.counts


@pytest.mark.parametrize("coef, reason", [([0, 0, math.nan, 1], "nan"), ([0, 0, 0, 1], "zero_normal"),
                                          ([0, 1, 0, math.inf], "nan")])
def test_bad_plane_rejected(coef, reason):
    report = InputReport()
    assert validate.check_plane(PlaneValue(np.array(coef, dtype=float)), "/floor", report, CFG, 9.0) is None
    assert only_event(report)[:3] == ("/floor", reason, 9.0)


# --- stream order --------------------------------------------------------------------------------------


def test_duplicate_and_backward_stamps_dropped_gap_kept():
    report = InputReport()
    order = validate.StreamOrder("/joint_states", report, CFG)
    assert order.check(1.0) == Event.OK
    assert order.check(1.1) == Event.OK
    assert order.check(1.1) == Event.DUPLICATE
    assert order.check(1.05) == Event.OUT_OF_ORDER
    assert order.last_stamp == 1.1  # a dropped message leaves the state alone
    assert order.check(1.2) == Event.OK
    assert order.check(1.2 + CFG.max_gap + 0.01) == Event.GAP
    assert report.stamps("duplicate_stamp", "/joint_states") == [1.1]
    assert report.stamps("out_of_order", "/joint_states") == [1.05]
    assert report.stamps("gap", "/joint_states") == [1.2]  # where the silence began
    assert sum(report.counts.values()) == 3


def test_gap_exactly_max_gap_is_not_a_gap():
    report = InputReport()
    order = validate.StreamOrder("/odom", report, ValidationConfig(max_gap=0.25))
    order.check(1.0)
    assert order.check(1.25) == Event.OK
    assert not report.counts


def walk(n: int, rate: float = 30.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth device path: 1 m/s and 1 rad/s at most, far from the map origin."""
    rng = np.random.default_rng(seed)
    stamps = 100.0 + np.arange(n) / rate
    phase = rng.uniform(0, 2 * np.pi, 3)
    t = np.column_stack([5.0 + np.sin(0.5 * stamps + phase[0]), -3.0 + np.cos(0.7 * stamps + phase[1]),
                         1.2 + 0.1 * np.sin(stamps + phase[2])])
    rv = np.column_stack([0.2 * np.sin(0.3 * stamps), 0.1 * np.cos(0.4 * stamps), 0.8 * np.sin(0.6 * stamps)])
    return stamps, t, Rotation.from_rotvec(rv).as_quat()


def shifted(M: np.ndarray, t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses M * T (a relocalised map frame)."""
    R = Rotation.from_matrix(M[:3, :3])
    return (R.apply(t) + M[:3, 3]), (R * Rotation.from_quat(q)).as_quat()


def run(order: validate.StreamOrder, stamps, t, q) -> list[str]:
    return [order.check(s, a.tolist(), b.tolist()) for s, a, b in zip(stamps, t, q)]


def random_offset(rng: np.random.Generator) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    M[:3, 3] = rng.normal(size=3) * 1.5 + 0.5
    return M


def test_smooth_motion_has_no_jumps():
    report = InputReport()
    stamps, t, q = walk(3000)
    verdicts = run(validate.StreamOrder(TOPIC, report, CFG, jumps=True), stamps, t, q)
    assert set(verdicts) == {Event.OK}
    assert not report.counts


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("noisy", [False, True])
def test_jump_away_and_return_marked_with_their_stamps(seed, noisy):
    rng = np.random.default_rng(seed)
    stamps, t, q = walk(600, seed=seed)
    i, j = int(rng.integers(50, 250)), int(rng.integers(300, 550))
    t, q = t.copy(), q.copy()
    if noisy:  # SLAM-like noise: 1 mm, 0.5 mrad
        t += rng.normal(0.0, 0.001, t.shape)
        q = (Rotation.from_quat(q) * Rotation.from_rotvec(rng.normal(0.0, 0.0005, (len(q), 3)))).as_quat()
    t[i:j], q[i:j] = shifted(random_offset(rng), t[i:j], q[i:j])
    report = InputReport()
    order = validate.StreamOrder(TOPIC, report, CFG, jumps=True)
    verdicts = run(order, stamps, t, q)
    assert verdicts[i] == Event.JUMP and verdicts[j] == Event.RETURN
    assert report.stamps("relocalization_jump", TOPIC) == [stamps[i]]
    assert report.stamps("relocalization_return", TOPIC) == [stamps[j]]
    assert sum(v != Event.OK for v in verdicts) == 2
    assert not order.away


def test_permanent_relocalization_stays_away():
    rng = np.random.default_rng(11)
    stamps, t, q = walk(300)
    t, q = t.copy(), q.copy()
    t[100:], q[100:] = shifted(random_offset(rng), t[100:], q[100:])
    report = InputReport()
    order = validate.StreamOrder(TOPIC, report, CFG, jumps=True)
    verdicts = run(order, stamps, t, q)
    assert verdicts[100] == Event.JUMP and verdicts.count(Event.JUMP) == 1
    assert Event.RETURN not in verdicts
    assert order.away and order.away_since == stamps[100]


def test_two_jumps_then_one_return_to_the_first_frame():
    rng = np.random.default_rng(5)
    stamps, t, q = walk(400)
    t, q = t.copy(), q.copy()
    M1, M2 = random_offset(rng), random_offset(rng)
    t[100:200], q[100:200] = shifted(M1, t[100:200], q[100:200])
    t[200:300], q[200:300] = shifted(M2, t[200:300], q[200:300])
    report = InputReport()
    verdicts = run(validate.StreamOrder(TOPIC, report, CFG, jumps=True), stamps, t, q)
    assert [k for k, v in enumerate(verdicts) if v != Event.OK] == [100, 200, 300]
    assert verdicts[300] == Event.RETURN
    assert report.count("relocalization_jump") == 2 and report.count("relocalization_return") == 1


def test_a_small_rotation_jump_is_a_jump():
    stamps, t, q = walk(100)
    q = q.copy()
    q[50:] = (Rotation.from_rotvec([0, 0, 0.5]) * Rotation.from_quat(q[50:])).as_quat()
    report = InputReport()
    verdicts = run(validate.StreamOrder(TOPIC, report, CFG, jumps=True), stamps, t, q)
    assert verdicts[50] == Event.JUMP


def test_per_call_cost_is_microseconds():
    report = InputReport()
    cfg = CFG
    value = pose()
    order = validate.StreamOrder(TOPIC, report, cfg, jumps=True)
    j = joints(["a", "b", "c"], [0.1, 0.2, 0.3])
    known = frozenset("abc")
    n = 20000
    start = time.perf_counter()
    for k in range(n):
        v = validate.check_pose(value, TOPIC, report, cfg)
        order.check(k * 0.01, v.translation.tolist(), v.quat_xyzw.tolist())
        validate.check_joints(j, "/joint_states", report, cfg, known)
    per_call = (time.perf_counter() - start) / n
    assert not report.counts
    assert per_call < 50e-6  # about 3 us here; generous for slow CI machines
