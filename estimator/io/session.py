"""Read a recorded session (rosbag2 MCAP or SQLite3, ROS 1 .bag) into aligned ``Samples``.

The reader goes by header stamps, never by arrival: every stream is
validated message by message (``estimator.io.validate``), sorted by stamp,
de-duplicated, checked for gaps and (the device pose) relocalization jumps,
and then the robot side is interpolated at each accepted device stamp:

- joint positions linearly, per joint (joints no message names keep the
  config's standing pose), then ``footprint_T_mount(q)`` by the URDF;
- ``odom_T_footprint`` on SE(3) (no /odom topic: identity, the base did not move);
- ``odom_T_mount = odom_T_footprint * footprint_T_mount``;
- without ``robot.urdf``: ``odom_T_mount`` is the /mount/pose stream on SE(3);
- the floor: the config's plane, else the latest /floor message logged at or
  before the stamp, else the first one.

Device poses the robot side cannot answer are dropped and counted under the
device topic: ``outside_joint_span`` (before the first or after the last
joint state or odometry message), ``outside_mount_span`` (likewise for
/mount/pose), ``inside_gap`` (a robot stream was silent for more than
``validation.max_gap`` around the stamp), ``inside_relocalization_jump``
(between a jump away and the return). A new segment starts after a gap on any
stream and at each relocalization jump or return; a new map segment
(``Samples.map_segment``, what calibration keeps apart) only at the jumps and
returns. Other reasons
(``wrong_type``, ``malformed``, ``out_of_order``, ``duplicate_stamp``, and the
per-message ones of ``estimator.io.validate``) are counted under their own topic.
"""

from __future__ import annotations

import collections
import logging
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.serde import SerdeError

from estimator.config import Config, ValidationConfig
from estimator.core import poses
from estimator.core.events import DROPPED, Event, Reason
from estimator.core.kinematics import RobotModel
from estimator.core.samples import InputReport, Samples
from estimator.errors import SessionError
from estimator.io import cdrbatch, validate
from estimator.io import messages as msgs
from estimator.io.messages import JointValue, PoseValue

log = logging.getLogger(__name__)

Deserializer = Callable[[bytes, str], object]  # (raw bytes, message type) -> message

INITIAL_POSE_TOPIC = "/initialpose"  # the navigation map's anchor (RViz's "2D Pose Estimate"), optional

# What a damaged payload can make rosbags' deserialisers (CDR, ROS 1) raise.
_DECODE_ERRORS = (SerdeError, struct.error, ValueError, IndexError, KeyError, TypeError,
                  AttributeError, AssertionError, OverflowError, UnicodeDecodeError)


@dataclass
class _Raw:
    """The messages of one topic in arrival order: (log time [s], raw bytes, connection)."""

    expected: str
    items: list[tuple[float, bytes, object]] = field(default_factory=list)


@dataclass
class Stream:
    """One topic's accepted values, sorted by stamp, without duplicate stamps.

    Attributes:
        stamps: (K,) header stamps [s], strictly increasing, on the stream's own clock.
        values: the validated values (``io.messages.PoseValue`` or ``JointValue``), one per stamp.
        verdicts: the ``validate.StreamOrder`` verdict of each (``Event.OK``, ``GAP``, ``JUMP``, ``RETURN``).
    """

    stamps: np.ndarray
    values: list
    verdicts: list[Event]


@dataclass
class SessionStreams:
    """A session's validated streams before alignment: read once, aligned at any timing.

    Stamps are each stream's own (device clock for the device pose, robot
    clock for joints, odometry and /mount/pose). ``log_minus_stamp`` holds,
    per topic, the median of (bag log time - header stamp) [s]: a recorder's
    receive clock against each sender's clock, the only hint a bag carries
    of how its clocks relate (see ``estimator.timing.offline``).
    """

    path: Path
    robot: RobotModel | None
    device: Stream
    joints: Stream | None
    odom: Stream | None
    mount: Stream | None
    floor_times: np.ndarray | None  # (F,) bag log times [s] of the /floor messages; None: config floor or none
    floor_coefs: np.ndarray | None  # (F, 4)
    report: InputReport  # what reading, decoding and ordering rejected
    device_messages: int
    log_minus_stamp: dict[str, float] = field(default_factory=dict)


def read_session(path: str | Path, config: Config, robot: RobotModel | None = None,
                 time_offset: float | None = None, joint_latency: float | None = None, *,
                 batched: bool = True) -> Samples:
    """Validated, time-aligned samples from a session file.

    Args:
        path: a rosbag2 folder (MCAP or SQLite3), a rosbag2 storage file, or a ROS 1 ``.bag``.
        config: the slamcal config (topics, robot, floor, validation, time).
        robot: the kinematics; built from ``config.robot`` when None and the
            config names a URDF.
        time_offset: device clock minus robot clock [s] (calib.yaml's
            ``time_offset``); None: ``config.time.offset``.
        joint_latency: how long joint states lag the real joints [s]
            (calib.yaml's ``joint_latency``); None: ``config.time.joint_latency``.
        batched: decode CDR streams per layout group (``io.cdrbatch``); False:
            rosbags per message (the same result, slower).

    Returns:
        One sample per accepted device pose; ``report`` holds every rejection.

    Raises:
        SessionError: the path is missing or not a readable bag, or it yields
            no usable device pose.
    """
    streams = read_streams(path, config, robot, batched=batched)
    return align(streams, config, time_offset, joint_latency)


def read_streams(path: str | Path, config: Config, robot: RobotModel | None = None, *,
                 batched: bool = True) -> SessionStreams:
    """Decode, validate, sort and de-duplicate a session's streams (no alignment yet).

    ``batched``: see ``read_session``.

    Raises:
        SessionError: the path is missing or not a readable bag, it has no
            usable device pose, or (no URDF) no usable /mount/pose.
    """
    path = Path(path)
    if not path.exists():
        raise SessionError(f"session not found: {path}")
    if robot is None and config.robot.urdf is not None:
        robot = RobotModel(config.robot)
    report = InputReport()
    raw, deserialize = _read_raw(path, _wanted(config, robot), report)
    return _streams(path, raw, deserialize, report, config, robot, batched)


def session_messages(path: str | Path) -> list[tuple[str, str, float, bytes]]:
    """Every message of a bag in log-time order: (topic, message type, log time [s], raw bytes).

    For replaying a session through logic that takes messages as they came
    (``slamcal capture --from-session``). Only rosbag2 (CDR) sessions.

    Raises:
        SessionError: missing, unreadable, or a ROS 1 bag.
    """
    path = Path(path)
    if not path.exists():
        raise SessionError(f"session not found: {path}")
    out = []
    try:
        with AnyReader([path], default_typestore=msgs.TYPESTORE) as reader:
            if not reader.is2:
                raise SessionError(f"{path}: a ROS 1 bag; replaying needs a rosbag2 session (CDR)")
            for conn, t_ns, data in reader.messages():
                out.append((conn.topic, conn.msgtype, t_ns / 1e9, bytes(data)))
    except SessionError:
        raise
    except Exception as exc:  # any failure of a foreign file format is the file's
        detail = " ".join(str(exc).split())[:160]
        raise SessionError(f"{path}: not a readable bag ({type(exc).__name__}: {detail})") from None
    return out


def _wanted(config: Config, robot: RobotModel | None) -> dict[str, str]:
    """The topics a session is read from, with their message types."""
    topics = config.topics
    wanted = {topics.device_pose: msgs.POSE_STAMPED}
    if robot is not None:
        wanted[topics.joint_states] = msgs.JOINT_STATE
        wanted[topics.odom] = msgs.ODOMETRY
    else:
        wanted[topics.mount_pose] = msgs.POSE_STAMPED
    if config.floor is None:
        wanted[topics.floor] = msgs.PLANE
    return wanted


def streams_from_messages(messages: list[tuple[str, float, bytes]], config: Config, robot: RobotModel | None = None,
                          name: str = "<messages>") -> SessionStreams:
    """``read_streams`` on messages held in memory: (topic, log time [s], CDR bytes), in arrival order.

    The messages a live recording has received so far (``slamcal capture``)
    become streams exactly as the bag it writes would; topics the session
    does not read are ignored.

    Raises:
        SessionError: no usable device pose (or, no URDF, no /mount/pose).
    """
    if robot is None and config.robot.urdf is not None:
        robot = RobotModel(config.robot)
    wanted = _wanted(config, robot)
    raw = {topic: _Raw(expected) for topic, expected in wanted.items()}
    for topic, log_time, data in messages:
        if topic in raw:
            raw[topic].items.append((float(log_time), data, None))

    def deserialize(data: bytes, typename: str) -> object:
        return msgs.TYPESTORE.deserialize_cdr(data, typename)

    deserialize.cdr = True  # type: ignore[attr-defined]
    return _streams(Path(name), raw, deserialize, InputReport(), config, robot)


def _streams(path: Path, raw: dict[str, _Raw], deserialize: Deserializer, report: InputReport, config: Config,
             robot: RobotModel | None, batched: bool = True) -> SessionStreams:
    """Decoded, validated, ordered streams from the raw messages of each topic."""
    topics = config.topics
    vcfg = config.validation
    lag: dict[str, float] = {}

    device_values = _decode(raw[topics.device_pose], topics.device_pose, deserialize, report, msgs.pose_from_msg,
                            vcfg, log_minus_stamp=lag, batched=batched)
    if not device_values:
        raise SessionError(
            f"{path}: no usable device pose on {topics.device_pose} "
            f"({len(raw[topics.device_pose].items)} messages){_why(report)}"
        )
    device = _order(device_values, topics.device_pose, report, vcfg, jumps=True)

    joints: Stream | None = None
    odom: Stream | None = None
    mount: Stream | None = None
    if robot is not None:
        known = frozenset(robot.joint_names)
        joint_values = _decode(raw[topics.joint_states], topics.joint_states, deserialize, report,
                               msgs.joints_from_msg, vcfg, known, log_minus_stamp=lag, batched=batched)
        if joint_values:
            joints = _order(joint_values, topics.joint_states, report, vcfg)
        else:
            report.add(topics.joint_states, float("nan"), Reason.NO_MESSAGES,
                       "no usable joint state: every joint keeps its standing pose")
        odom_values = _decode(raw[topics.odom], topics.odom, deserialize, report, msgs.pose_from_msg, vcfg,
                              log_minus_stamp=lag, batched=batched)
        if odom_values:
            odom = _order(odom_values, topics.odom, report, vcfg)
    else:
        mount_values = _decode(raw[topics.mount_pose], topics.mount_pose, deserialize, report, msgs.pose_from_msg,
                               vcfg, log_minus_stamp=lag, batched=batched)
        if not mount_values:
            raise SessionError(
                f"{path}: the config has no robot.urdf and the session has no usable "
                f"{topics.mount_pose} (T_odom_mount) message{_why(report)}"
            )
        mount = _order(mount_values, topics.mount_pose, report, vcfg)
    floor_times, floor_coefs = _decode_floor(raw.get(topics.floor), topics.floor, deserialize, report, config)
    return SessionStreams(path, robot, device, joints, odom, mount, floor_times, floor_coefs, report,
                          len(raw[topics.device_pose].items), lag)


def align(streams: SessionStreams, config: Config, time_offset: float | None = None,
          joint_latency: float | None = None) -> Samples:
    """Samples at the device stamps from a session's streams, robot streams shifted in time first.

    A robot stamp ``u`` is device time ``u + time_offset``; a joint state
    stamped ``u`` reports the joints of device time ``u + time_offset -
    joint_latency``. Odometry and /mount/pose are shifted by the clock offset
    alone, joint states by the offset and the latency, before interpolation,
    span and gap checks. The samples keep the device stamps.

    Args:
        streams: from ``read_streams``.
        config: the slamcal config.
        time_offset: device clock minus robot clock [s]; None: ``config.time.offset``.
        joint_latency: joint states lag the joints [s]; None: ``config.time.joint_latency``.

    Raises:
        SessionError: no device pose lies inside the (shifted) robot streams.
    """
    time_offset = config.time.offset if time_offset is None else float(time_offset)
    joint_latency = config.time.joint_latency if joint_latency is None else float(joint_latency)
    topics = config.topics
    vcfg = config.validation
    path = streams.path
    robot = streams.robot
    report = InputReport()
    report.merge(streams.report)
    device = streams.device

    n = len(device.stamps)
    keep = np.ones(n, dtype=bool)
    breaks = np.array([v != Event.OK for v in device.verdicts], dtype=bool)
    _drop_inside_jumps(device, topics.device_pose, keep, report)

    stamps = device.stamps
    # Robot streams on the device clock: a robot stamp u is device time u + time_offset.
    joint_shift = time_offset - joint_latency
    joints = _shifted(streams.joints, joint_shift)
    odom = _shifted(streams.odom, time_offset)
    mount = _shifted(streams.mount, time_offset)
    robot_streams: list[tuple[str, Stream, Reason]] = []  # (topic, stream, span reason)
    if robot is not None:
        if joints is not None:
            robot_streams.append((topics.joint_states, joints, Reason.OUTSIDE_JOINT_SPAN))
        if odom is not None:
            robot_streams.append((topics.odom, odom, Reason.OUTSIDE_JOINT_SPAN))
    else:
        assert mount is not None
        robot_streams.append((topics.mount_pose, mount, Reason.OUTSIDE_MOUNT_SPAN))

    for topic, stream, span_reason in robot_streams:
        _drop_unanswered(stamps, stream, topic, span_reason, topics.device_pose, keep, breaks, report, vcfg)

    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        spans = "; ".join(f"{t} [{s.stamps[0]:.3f}, {s.stamps[-1]:.3f}]" for t, s, _ in robot_streams)
        timing = (f" with time_offset {time_offset:+.3f} s, joint_latency {joint_latency:+.3f} s"
                  if time_offset or joint_latency else "")
        raise SessionError(
            f"{path}: none of the {n} device poses lies inside the robot streams' span{timing} (device "
            f"[{stamps[0]:.3f}, {stamps[-1]:.3f}] s; {spans} s on the device clock: are the clocks offset? "
            f"`slamcal calibrate` estimates the offset){_why(report)}"
        )
    at = stamps[idx]
    map_T_device = poses.from_tq(
        np.array([device.values[i].translation for i in idx]), np.array([device.values[i].quat_xyzw for i in idx])
    ).reshape(-1, 4, 4)

    footprint_T_mount = None
    odom_T_footprint = None
    joint_names: tuple[str, ...] = ()
    joint_positions = None
    if robot is not None:
        joint_names, joint_positions = interpolate_joints(joints, at, joint_shift)
        footprint_T_mount = robot.footprint_T_mount_batch(joint_names, joint_positions)
        if odom is not None:
            odom_T_footprint = _interpolate_poses(odom, at)
        else:
            odom_T_footprint = np.tile(np.eye(4), (len(at), 1, 1))
        odom_T_mount = odom_T_footprint @ footprint_T_mount
        mount_frame = robot.mount_frame
    else:
        assert mount is not None
        odom_T_mount = _interpolate_poses(mount, at)
        mount_frame = config.robot.mount_frame

    floor = _floor(streams, config, at)
    segment = _segments(keep, breaks, idx)
    map_segment = _map_segments(device.verdicts, idx)
    frames = collections.Counter(device.values[i].frame_id for i in idx if device.values[i].frame_id)
    exact = [device.values[i].stamp_ns for i in idx]
    samples = Samples(
        stamps_ns=None if any(s is None for s in exact) else np.array(exact, dtype=np.int64),
        stamps=at,
        map_T_device=map_T_device,
        odom_T_mount=odom_T_mount,
        footprint_T_mount=footprint_T_mount,
        floor=floor,
        segment=segment,
        map_segment=map_segment,
        joint_names=joint_names,
        joint_positions=joint_positions,
        odom_T_footprint=odom_T_footprint,
        map_frame=frames.most_common(1)[0][0] if frames else "map",
        mount_frame=mount_frame,
        report=report,
    )
    rejected = ", ".join(f"{r} {k}" for r, k in sorted(_reason_totals(report).items())) or "nothing"
    log.info(
        "%s: %d device poses -> %d samples in %d segments over %.1f s; rejected or noted: %s",
        path, streams.device_messages, len(at), int(segment[-1]) + 1, samples.duration, rejected,
    )
    return samples


def _shifted(stream: Stream | None, shift: float) -> Stream | None:
    """The stream with its stamps moved by ``shift`` [s] (values keep their own stamps)."""
    if stream is None or shift == 0.0:
        return stream
    return Stream(stream.stamps + shift, stream.values, stream.verdicts)


def _reason_totals(report: InputReport) -> dict[str, int]:
    totals: collections.Counter = collections.Counter()
    for (_, reason), k in report.counts.items():
        totals[reason] += k
    return dict(totals)


def _why(report: InputReport) -> str:
    totals = _reason_totals(report)
    if not totals:
        return ""
    return "; input problems: " + ", ".join(f"{r} {k}" for r, k in sorted(totals.items()))


@dataclass(frozen=True)
class InitialPoseValue:
    """One validated ``/initialpose`` of a session: stamp on the robot clock [s], the pose, its covariance."""

    stamp: float
    frame_id: str
    map_T_footprint: np.ndarray  # (4, 4)
    covariance_ros: np.ndarray  # (6, 6) ROS order, map axes


def read_initial_poses(path: str | Path, config: Config,
                       report: InputReport | None = None) -> list[InitialPoseValue]:
    """The session's ``/initialpose`` messages (none: []), checked as the daemon checks them, sorted by stamp.

    Their frame must be the navigation map's (``nav.map_frame``); rejections go to ``report``.

    Raises:
        SessionError: the path is missing or not a readable bag.
    """
    path = Path(path)
    if not path.exists():
        raise SessionError(f"session not found: {path}")
    report = report if report is not None else InputReport()
    raw, deserialize = _read_raw(path, {INITIAL_POSE_TOPIC: msgs.POSE_WITH_COVARIANCE}, report)
    out = []
    for log_time, data, _conn in raw[INITIAL_POSE_TOPIC].items:
        try:
            msg = deserialize(data, msgs.POSE_WITH_COVARIANCE)
            value, cov = msgs.pose_from_msg(msg), msgs.covariance_from_msg(msg)
        except _DECODE_ERRORS as exc:
            report.add(INITIAL_POSE_TOPIC, log_time, Reason.MALFORMED,
                       f"not a valid {msgs.POSE_WITH_COVARIANCE} ({type(exc).__name__})")
            continue
        checked = validate.check_initial_pose(value, cov, INITIAL_POSE_TOPIC, report, config.validation,
                                              config.nav.map_frame)
        if checked is not None:
            pose, cov = checked
            out.append(InitialPoseValue(pose.stamp, pose.frame_id, poses.matrix_from_tq(pose.translation,
                                                                                           pose.quat_xyzw), cov))
    return sorted(out, key=lambda p: p.stamp)


def _read_raw(path: Path, wanted: dict[str, str], report: InputReport) -> tuple[dict[str, _Raw], Deserializer]:
    """Every message of the wanted topics, raw, plus the deserialiser of the bag's format.

    Messages of another type on a wanted topic are counted as ``wrong_type``.
    """
    raw = {topic: _Raw(expected) for topic, expected in wanted.items()}
    try:
        reader = AnyReader([path], default_typestore=msgs.TYPESTORE)
        with reader:
            good = []
            wrong = []
            for conn in reader.connections:
                expected = wanted.get(conn.topic)
                if expected is None:
                    continue
                (good if conn.msgtype == expected else wrong).append(conn)
            if good:
                for conn, t_ns, data in reader.messages(connections=good):
                    raw[conn.topic].items.append((t_ns / 1e9, bytes(data), conn))
            if wrong:
                for conn, t_ns, _ in reader.messages(connections=wrong):
                    report.add(conn.topic, t_ns / 1e9, Reason.WRONG_TYPE,
                               f"{conn.msgtype}, expected {wanted[conn.topic]}")
            typestore = reader.typestore
            is2 = reader.is2
    except SessionError:
        raise
    except Exception as exc:  # any failure of a foreign file format is the file's
        detail = " ".join(str(exc).split())[:160]
        raise SessionError(f"{path}: not a readable bag ({type(exc).__name__}: {detail})") from None
    if is2:
        def deserialize(data: bytes, typename: str) -> object:
            return typestore.deserialize_cdr(data, typename)

        deserialize.cdr = True  # type: ignore[attr-defined]
    else:
        def deserialize(data: bytes, typename: str) -> object:
            return typestore.deserialize_ros1(data, typename)
    return raw, deserialize


def _decode(raw: _Raw, topic: str, deserialize: Deserializer, report: InputReport,
            convert: Callable[[object], PoseValue | JointValue], vcfg: ValidationConfig,
            known: frozenset[str] | None = None, log_minus_stamp: dict[str, float] | None = None,
            batched: bool = True) -> list:
    """Decoded, validated values of a topic in arrival order; failures counted.

    ``batched``: CDR payloads decoded per layout group (``io.cdrbatch``),
    rosbags' per-message decoder for the rest; False: all per message.

    ``log_minus_stamp`` (when given) receives the median of bag log time minus
    header stamp over the accepted values, under the topic.
    """
    out = []
    diffs: list[float] = []
    is_joint = raw.expected == msgs.JOINT_STATE
    check_pose = validate.check_pose
    check_joints = validate.check_joints
    batch: list = [None] * len(raw.items)
    if getattr(deserialize, "cdr", False) and batched:
        batch = cdrbatch.decode_batch([data for _, data, _ in raw.items], raw.expected, deserialize)
    for (log_time, data, _conn), value in zip(raw.items, batch, strict=True):
        try:
            if value is None:
                value = convert(deserialize(data, raw.expected))
        except _DECODE_ERRORS as exc:
            report.add(topic, log_time, Reason.MALFORMED,
                       f"not a valid {raw.expected} ({type(exc).__name__}: {' '.join(str(exc).split())[:80]})")
            continue
        if is_joint:
            value = check_joints(value, topic, report, vcfg, known)
        else:
            value = check_pose(value, topic, report, vcfg)
        if value is not None:
            out.append(value)
            diffs.append(log_time - value.stamp)
    if log_minus_stamp is not None and diffs:
        log_minus_stamp[topic] = float(np.median(diffs))
    return out


def _order(values: list, topic: str, report: InputReport, vcfg: ValidationConfig, jumps: bool = False) -> Stream:
    """Sort by header stamp, count out-of-order arrivals, drop duplicates, find gaps (and jumps)."""
    arrival = np.array([v.stamp for v in values])
    running = np.maximum.accumulate(arrival)
    late = np.flatnonzero(arrival[1:] < running[:-1]) + 1
    for i in late:
        report.add(topic, float(arrival[i]), Reason.OUT_OF_ORDER,
                   f"arrived after stamp {running[i - 1]:.6f} s; reordered by stamp")
    order = np.argsort(arrival, kind="stable")
    checker = validate.StreamOrder(topic, report, vcfg, jumps=jumps)
    stamps: list[float] = []
    kept: list = []
    verdicts: list[Event] = []
    for i in order:
        v = values[i]
        if jumps:
            verdict = checker.check(v.stamp, v.translation.tolist(), v.quat_xyzw.tolist())
        else:
            verdict = checker.check(v.stamp)
        if verdict in DROPPED:
            continue
        stamps.append(v.stamp)
        kept.append(v)
        verdicts.append(verdict)
    return Stream(np.array(stamps), kept, verdicts)


def jump_stretches(device: Stream) -> list[tuple[int, int]]:
    """The device poses in a wrong map frame: index ranges ``[start, end)``, each from a jump away to its return.

    A relocalization jump (``Event.JUMP``) moves the device's map frame until
    the device finds its old map again (``Event.RETURN``, the first pose back
    in it, so ``end`` is outside the range); a jump with no return after it
    re-anchored the map for good and starts no range.

    Args:
        device: the device pose stream (``SessionStreams.device``).

    Returns:
        ``(start, end)`` index pairs into ``device.stamps``, in stamp order.
    """
    out: list[tuple[int, int]] = []
    start: int | None = None
    for i, verdict in enumerate(device.verdicts):
        if verdict == Event.JUMP and start is None:
            start = i
        elif verdict == Event.RETURN and start is not None:
            out.append((start, i))
            start = None
    return out


def _drop_inside_jumps(device: Stream, topic: str, keep: np.ndarray, report: InputReport) -> None:
    """Drop the device poses between each jump away and its return (they are in a wrong map frame)."""
    for start, end in jump_stretches(device):
        t0, t1 = device.stamps[start], device.stamps[end]
        for k in range(start, end):
            report.add(topic, float(device.stamps[k]), Reason.INSIDE_RELOCALIZATION_JUMP,
                       f"between the jump at {t0:.6f} s and the return at {t1:.6f} s")
        keep[start:end] = False


def _drop_unanswered(stamps: np.ndarray, stream: Stream, topic: str, span_reason: Reason, device_topic: str,
                     keep: np.ndarray, breaks: np.ndarray, report: InputReport, vcfg: ValidationConfig) -> None:
    """Drop device stamps outside a robot stream's span or inside one of its gaps."""
    st = stream.stamps
    outside = (stamps < st[0]) | (stamps > st[-1])
    for i in np.flatnonzero(outside & keep):
        report.add(device_topic, float(stamps[i]), span_reason,
                   f"outside the {topic} span [{st[0]:.6f}, {st[-1]:.6f}] s")
    keep &= ~outside
    # A stream's gap starts a new segment even when no device pose falls inside it.
    for k in np.flatnonzero(np.array([v == Event.GAP for v in stream.verdicts], dtype=bool)):
        after = np.searchsorted(stamps, st[k], side="left")
        if after < len(breaks):
            breaks[after] = True
    hi = np.clip(np.searchsorted(st, stamps, side="right"), 1, len(st) - 1) if len(st) > 1 else None
    if hi is None:
        return
    left, right = st[hi - 1], st[hi]
    inside = (right - left > vcfg.max_gap) & (stamps != left) & (stamps != right) & ~outside
    for i in np.flatnonzero(inside & keep):
        report.add(device_topic, float(stamps[i]), Reason.INSIDE_GAP,
                   f"{topic} silent from {left[i]:.6f} to {right[i]:.6f} s")
    keep &= ~inside


def _segments(keep: np.ndarray, breaks: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Segment numbers of the kept samples: a new one at a break or after dropped poses."""
    event = np.cumsum(breaks | ~keep)
    flag = np.zeros(len(idx), dtype=int)
    if len(idx) > 1:
        flag[1:] = (event[idx[1:]] - event[idx[:-1]]) > 0
    return np.cumsum(flag)


def _map_segments(verdicts: list[Event], idx: np.ndarray) -> np.ndarray:
    """Map segment numbers of the kept samples: a new one at each relocalization jump or return.

    Only these change the device's map frame; a gap or a dropped pose leaves
    it as it was. A jump whose pose was dropped still counts.
    """
    change = np.cumsum([v in (Event.JUMP, Event.RETURN) for v in verdicts])
    return np.unique(change[idx], return_inverse=True)[1].astype(int)


def interpolate_joints(joints: Stream | None, at: np.ndarray, shift: float = 0.0
                       ) -> tuple[tuple[str, ...], np.ndarray]:
    """Joint positions at the stamps ``at``, linear per joint.

    Each joint is interpolated over the messages that name it (a joint no
    message names is left out); a continuous joint wrapping around is
    unwrapped first. Outside a joint's span its first or last value holds.

    Args:
        joints: the joint state stream (``SessionStreams.joints``), or None.
        at: (N,) stamps [s] on the clock the result is wanted on.
        shift: [s] added to each joint state's own stamp first (the stream's
            clock onto the clock of ``at``: ``time_offset - joint_latency`` for the device clock).

    Returns:
        The joint names, in the order first reported, and their positions
        (N, J) [rad, m]; ``()`` and (N, 0) for no stream.
    """
    if joints is None:
        return (), np.zeros((len(at), 0))
    groups: dict[tuple[str, ...], list[JointValue]] = collections.defaultdict(list)
    for v in joints.values:
        groups[v.names].append(v)
    series: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    for names, group in groups.items():
        st = np.array([v.stamp for v in group]) + shift
        pos = np.array([v.positions for v in group])
        for j, name in enumerate(names):
            s = series.setdefault(name, ([], []))
            s[0].append(st)
            s[1].append(pos[:, j])
    names_out = tuple(series)
    out = np.empty((len(at), len(names_out)))
    for j, name in enumerate(names_out):
        st = np.concatenate(series[name][0])
        val = np.concatenate(series[name][1])
        order = np.argsort(st, kind="stable")
        st, val = st[order], val[order]
        # No joint moves by more than pi between two readings: a larger step is
        # a continuous joint wrapping around, which interpolation must not cross.
        out[:, j] = np.interp(at, st, np.unwrap(val))
    return names_out, out


def _interpolate_poses(stream: Stream, at: np.ndarray) -> np.ndarray:
    """A pose stream (T_parent_child) interpolated on SE(3) at the stamps ``at``, (N, 4, 4)."""
    T = poses.from_tq(np.array([v.translation for v in stream.values]),
                      np.array([v.quat_xyzw for v in stream.values])).reshape(-1, 4, 4)
    return poses.interpolate(stream.stamps, T, np.clip(at, stream.stamps[0], stream.stamps[-1]))


def _decode_floor(raw: _Raw | None, topic: str, deserialize: Deserializer, report: InputReport,
                  config: Config) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The /floor messages' log times (F,) [s] and coefficients (F, 4), sorted; (None, None) when none."""
    if config.floor is not None or raw is None:
        return None, None
    times: list[float] = []
    coefs: list[np.ndarray] = []
    for log_time, data, _conn in raw.items:
        try:
            value = msgs.plane_from_msg(deserialize(data, raw.expected))
        except _DECODE_ERRORS as exc:
            report.add(topic, log_time, Reason.MALFORMED, f"not a valid {raw.expected} ({type(exc).__name__})")
            continue
        value = validate.check_plane(value, topic, report, config.validation, log_time)
        if value is not None:
            times.append(log_time)
            coefs.append(value.coef)
    if not coefs:
        return None, None
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], np.asarray(coefs)[order]


def _floor(streams: SessionStreams, config: Config, at: np.ndarray) -> np.ndarray | None:
    """The floor [a, b, c, d] in map (unit normal) at each stamp, (N, 4); None when there is none.

    The config's plane, else the latest /floor message logged at or before
    the stamp, else the first one. (The floor is the device's, in map: its
    log time is not shifted.)
    """
    if config.floor is not None:
        coef = np.array([*config.floor.normal, config.floor.offset], dtype=float)
        return np.tile(coef, (len(at), 1))
    if streams.floor_times is None:
        return None
    ft, fc = streams.floor_times, streams.floor_coefs
    pick = np.clip(np.searchsorted(ft, at, side="right") - 1, 0, len(ft) - 1)
    return fc[pick]
