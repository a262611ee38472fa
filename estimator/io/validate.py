"""Per-message input checks, shared by the session reader and the daemon.

Each ``check_*`` function takes a decoded value (``estimator.io.messages``), the
topic it came on, an ``InputReport`` and the ``ValidationConfig``; it returns
the clean value (normalised where the interface reference (docs/interface.md)
allows it) or ``None``, and records every rejection or repair in the report as
(topic, stamp, reason, detail). Reasons are ``estimator.core.events.Reason``
members, short stable names (``StreamOrder``'s verdicts are ``Event`` members
under the same names):

==========================  ===============================================
reason                      meaning (kept / dropped)
==========================  ===============================================
``nan``                     a NaN or inf component (dropped; for joints only
                            the affected joints are dropped)
``bad_stamp``               a negative or non-finite header stamp (dropped)
``out_of_range``            a finite number no robot can mean: a position or
                            plane offset beyond ``MAX_POSITION``, a joint
                            beyond ``MAX_JOINT`` (dropped; for joints only
                            the affected joints are dropped): such values
                            overflow the products downstream
``zero_quaternion``         a quaternion of (near) zero length (dropped)
``quaternion_not_unit``     | |q| - 1 | beyond ``quaternion_tolerance`` (dropped)
``quaternion_normalised``   | |q| - 1 | within the tolerance but above 1e-6:
                            normalised (kept)
``empty_frame_id``          a pose whose header.frame_id is empty (kept)
``joint_length_mismatch``   JointState names and positions differ in length
                            (dropped)
``empty_joint_state``       a JointState without any joint (dropped)
``duplicate_joint``         a joint named twice in one message (first kept)
``unknown_joint``           joints the URDF lacks, named in the detail (those
                            joints dropped, the known ones kept)
``zero_normal``             a floor plane with a zero normal (dropped)
``duplicate_stamp``         a stamp equal to the previous one on the stream
                            (dropped; ``StreamOrder``)
``out_of_order``            a stamp before the previous one (dropped online;
                            ``StreamOrder``)
``gap``                     a silence longer than ``max_gap``, reported at the
                            stamp where it began (the message after it is
                            kept and starts a new segment)
``relocalization_jump``     the device pose jumps away faster than
                            ``jump_speed`` / ``jump_angular_speed`` (kept)
``relocalization_return``   the device pose jumps back where it was before
                            the jump away (kept)
==========================  ===============================================

Everything here runs per message in the daemon: plain Python floats and
``math``, no numpy or scipy objects on the common path.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.config import ValidationConfig
from estimator.core import poses
from estimator.core.events import Event, Reason
from estimator.core.poses import quat_angle_between
from estimator.core.samples import InputReport
from estimator.io.messages import JointValue, PlaneValue, PoseValue

# A quaternion closer than this to unit length is normalised without a note
# (float32 sources and text files differ from 1 by ~1e-7).
UNIT_QUIET = 1e-6
# Below these a step is never a relocalization jump, whatever its speed: at
# high message rates, sensor noise alone can exceed the speed limits [m, rad].
MIN_JUMP_TRANSLATION = 0.02
MIN_JUMP_ROTATION = 0.02
# A jump step is also this many times longer than the device's last normal step.
JUMP_FACTOR = 3.0
# Beyond these a finite value is damage, not a measurement: 10,000 km [m] for positions
# and plane offsets (any map or odometry frame on Earth), 1e9 for joints [rad, m]
# (a wheel's continuous joint counts radians for ever: 1e9 rad is 100,000 km driven).
MAX_POSITION = 1e7
MAX_JOINT = 1e9


def _all_finite(values: list[float]) -> bool:
    for v in values:
        if not math.isfinite(v):
            return False
    return True


def _stamp_ok(stamp: float, topic: str, report: InputReport) -> bool:
    if not math.isfinite(stamp):
        report.add(topic, float("nan"), Reason.NAN, f"header stamp is {stamp}")
        return False
    if stamp < 0.0:
        report.add(topic, stamp, Reason.BAD_STAMP, f"negative header stamp {stamp:.9f} s")
        return False
    return True


def check_pose(value: PoseValue, topic: str, report: InputReport, config: ValidationConfig) -> PoseValue | None:
    """A pose (T_frame_id_child: translation [m], quaternion xyzw) checked and normalised.

    Returns:
        The pose with a unit quaternion (the same object when nothing changed),
        or None when it is rejected.
    """
    stamp = value.stamp
    if not _stamp_ok(stamp, topic, report):
        return None
    t = value.translation.tolist()
    q = value.quat_xyzw.tolist()
    if len(t) != 3 or len(q) != 4:
        report.add(topic, stamp, Reason.NAN, f"expected 3 + 4 pose values, got {len(t)} + {len(q)}")
        return None
    if not (_all_finite(t) and _all_finite(q)):
        report.add(topic, stamp, Reason.NAN, f"position {t}, orientation xyzw {q}")
        return None
    if abs(t[0]) > MAX_POSITION or abs(t[1]) > MAX_POSITION or abs(t[2]) > MAX_POSITION:
        report.add(topic, stamp, Reason.OUT_OF_RANGE, f"position {t} [m]: beyond +-{MAX_POSITION:g} m")
        return None
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if norm < 1e-9:
        report.add(topic, stamp, Reason.ZERO_QUATERNION, "orientation is (0, 0, 0, 0)")
        return None
    off = abs(norm - 1.0)
    if off > config.quaternion_tolerance:
        report.add(topic, stamp, Reason.QUATERNION_NOT_UNIT,
                   f"|q| = {norm:.6f}, expected 1 +- {config.quaternion_tolerance}")
        return None
    if not value.frame_id:
        report.add(topic, stamp, Reason.EMPTY_FRAME_ID, "header.frame_id is empty")
    if off <= 1e-15:
        return value
    if off > UNIT_QUIET:
        report.add(topic, stamp, Reason.QUATERNION_NORMALISED, f"|q| = {norm:.6f}, normalised")
    quat = np.array([q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm])
    return PoseValue(stamp, value.frame_id, value.translation, quat, value.child_frame_id, value.stamp_ns)


def check_initial_pose(value: PoseValue, covariance: np.ndarray, topic: str, report: InputReport,
                       config: ValidationConfig, map_frame: str) -> tuple[PoseValue, np.ndarray] | None:
    """An initial pose (PoseWithCovarianceStamped in the navigation map) checked: frame, pose, covariance.

    Its frame must be ``map_frame`` (``Reason.WRONG_FRAME``: an initial pose is in the navigation map by role,
    whatever the device calls its own map); the pose as ``check_pose``; the covariance finite with
    non-negative x, y and yaw variances (``Reason.BAD_COVARIANCE``).

    Returns:
        (the checked pose, the (6, 6) covariance), or None when it is rejected.
    """
    stamp = value.stamp
    if value.frame_id != map_frame:
        report.add(topic, stamp, Reason.WRONG_FRAME, f"frame_id {value.frame_id!r}, expected {map_frame!r}")
        return None
    pose = check_pose(value, topic, report, config)
    if pose is None:
        return None
    cov = np.asarray(covariance, dtype=float)
    if cov.size != 36 or not np.all(np.isfinite(cov)):
        report.add(topic, stamp, Reason.NAN, "covariance holds NaN or inf")
        return None
    cov = cov.reshape(6, 6)
    diag = [float(cov[0, 0]), float(cov[1, 1]), float(cov[5, 5])]
    if min(diag) < 0.0 or max(abs(float(v)) for v in cov.flat) > MAX_POSITION:
        report.add(topic, stamp, Reason.BAD_COVARIANCE, f"x, y, yaw variances {diag}: negative or out of range")
        return None
    return pose, cov


def check_joints(
    value: JointValue,
    topic: str,
    report: InputReport,
    config: ValidationConfig,
    known: frozenset[str] | set[str] | None = None,
) -> JointValue | None:
    """A JointState checked: the joints that are finite and known, by name [rad, m].

    Args:
        value: the message as decoded (stamp [s], names, positions [rad, m]).
        topic: the message's topic, for the report.
        report: where rejections and notes are recorded.
        config: the validation settings (as for ``check_pose``); none of them applies to joint states.
        known: the joint names the robot model has; None accepts any name.

    Returns:
        The message restricted to its good joints (the same object when all are
        good), or None when nothing usable is left.
    """
    stamp = value.stamp
    if not _stamp_ok(stamp, topic, report):
        return None
    names = value.names
    positions = value.positions.tolist()
    if len(names) != len(positions):
        report.add(topic, stamp, Reason.JOINT_LENGTH_MISMATCH,
                   f"{len(names)} names but {len(positions)} positions")
        return None
    if not names:
        report.add(topic, stamp, Reason.EMPTY_JOINT_STATE, "no joints in the message")
        return None
    bad_nan: list[str] = []
    bad_range: list[str] = []
    unknown: list[str] = []
    seen: set[str] = set()
    duplicate: list[str] = []
    keep: list[int] = []
    for i, name in enumerate(names):
        if name in seen:
            duplicate.append(name)
            continue
        seen.add(name)
        if known is not None and name not in known:
            unknown.append(name)
        elif not math.isfinite(positions[i]):
            bad_nan.append(name)
        elif abs(positions[i]) > MAX_JOINT:
            bad_range.append(name)
        else:
            keep.append(i)
    if duplicate:
        report.add(topic, stamp, Reason.DUPLICATE_JOINT, "named twice: " + ", ".join(duplicate))
    if unknown:
        report.add(topic, stamp, Reason.UNKNOWN_JOINT, "not in the robot model: " + ", ".join(unknown))
    if bad_nan:
        report.add(topic, stamp, Reason.NAN, "position not finite: " + ", ".join(bad_nan))
    if bad_range:
        report.add(topic, stamp, Reason.OUT_OF_RANGE, f"position beyond +-{MAX_JOINT:g}: " + ", ".join(bad_range))
    if not keep:
        return None
    if len(keep) == len(names):
        return value
    return JointValue(stamp, tuple(names[i] for i in keep), np.array([positions[i] for i in keep]), value.stamp_ns)


def check_plane(
    value: PlaneValue, topic: str, report: InputReport, config: ValidationConfig, stamp: float
) -> PlaneValue | None:
    """A floor plane [a, b, c, d] (a x + b y + c z + d = 0 in map) scaled to a unit normal.

    Args:
        value: the message as decoded (``coef`` [a, b, c, d], any normal length).
        topic: the message's topic, for the report.
        report: where rejections are recorded.
        config: the validation settings (as for ``check_pose``); none of them applies to planes.
        stamp: the time to report it under [s] (a Plane has no header: the log time).

    Returns:
        The plane with a unit normal (the same object when it has one already),
        or None when it is rejected.
    """
    coef = value.coef.tolist()
    if len(coef) != 4 or not _all_finite(coef):
        report.add(topic, stamp, Reason.NAN, f"plane coefficients {coef}")
        return None
    norm = math.sqrt(coef[0] * coef[0] + coef[1] * coef[1] + coef[2] * coef[2])
    if norm < 1e-9:
        report.add(topic, stamp, Reason.ZERO_NORMAL, f"plane normal ({coef[0]}, {coef[1]}, {coef[2]}) has no direction")
        return None
    if not math.isfinite(norm) or abs(coef[3]) > MAX_POSITION * norm:
        report.add(topic, stamp, Reason.OUT_OF_RANGE, f"plane coefficients {coef}: offset beyond +-{MAX_POSITION:g} m")
        return None
    if abs(norm - 1.0) <= 1e-15:
        return value
    return PlaneValue(np.array([c / norm for c in coef]))


# The common verdict, bound once: an Enum member lookup through its class is slow in
# CPython 3.11, and ``StreamOrder.check`` runs per message.
_OK = Event.OK


class StreamOrder:
    """Stamp order, gaps and (for the device pose) relocalization jumps on one stream.

    Feed every message of a stream, in arrival order, to ``check``; drop it
    when the verdict is in ``estimator.core.events.DROPPED``. Events go to the
    report under the stream's topic.

    Jumps: a SLAM relocalization shifts the device's map frame, so the pose
    leaps by an offset ``M`` (map_T_device becomes ``M * map_T_device``) and,
    when the device finds its old map again, leaps back by ``M^-1``. A jump is
    a step faster than ``jump_speed`` [m/s] or ``jump_angular_speed`` [rad/s]
    that is also larger than ``MIN_JUMP_TRANSLATION`` / ``MIN_JUMP_ROTATION``
    and ``JUMP_FACTOR`` times the device's last normal step (fast but smooth
    motion is not a jump). While ``away`` (after a jump), a jump whose offset
    undoes the accumulated offsets is a return: to within what the device
    itself moves in those steps (judged from its last normal step), and never
    leaving half the offset. Poses between the jump away and the return are in
    a wrong frame; if no return comes, the jump re-anchored the map for good.

    Args:
        topic: the stream's topic, for the report.
        report: where events are recorded.
        config: max_gap [s], jump_speed [m/s], jump_angular_speed [rad/s].
        jumps: detect relocalization jumps (pass translation and quaternion to ``check``).
    """

    __slots__ = ("topic", "report", "max_gap", "speed", "angular_speed", "jumps",
                 "last_stamp", "_t", "_q", "away", "away_since", "_offset", "_anchor", "_slack_t", "_slack_r",
                 "_v", "_w")

    def __init__(self, topic: str, report: InputReport, config: ValidationConfig, jumps: bool = False) -> None:
        self.topic = topic
        self.report = report
        self.max_gap = config.max_gap
        self.speed = config.jump_speed
        self.angular_speed = config.jump_angular_speed
        self.jumps = jumps
        self.last_stamp: float | None = None  # s, the last accepted stamp
        self._t: tuple[float, ...] = ()
        self._q: tuple[float, ...] = ()
        self.away = False  # between a jump away and its return
        self.away_since: float | None = None  # s, the stamp of the jump away
        self._offset: np.ndarray | None = None  # (4, 4) accumulated left offset of the jumps while away
        self._anchor: np.ndarray | None = None  # (3,) m, the device position before the jump away
        self._slack_t = 0.0  # m the device itself may have moved in the steps inside the offset
        self._slack_r = 0.0  # rad, likewise
        self._v = 0.0  # m/s, the device's speed in its last normal step
        self._w = 0.0  # rad/s, likewise

    def reset(self) -> None:
        """Forget the stream's history (after a clock jump, say)."""
        self.last_stamp = None
        self._t = ()
        self._q = ()
        self._v = 0.0
        self._w = 0.0
        self._end_away()

    def _end_away(self) -> None:
        self.away = False
        self.away_since = None
        self._offset = None
        self._anchor = None
        self._slack_t = 0.0
        self._slack_r = 0.0

    def check(self, stamp: float, translation: object = None, quat_xyzw: object = None) -> Event:
        """The verdict on the next message (an ``Event``).

        OK, GAP, JUMP, RETURN (kept) or DUPLICATE, OUT_OF_ORDER (drop).

        Args:
            stamp: the message's header stamp [s].
            translation: (3,) [m] of the pose, when ``jumps`` is on.
            quat_xyzw: (4,) unit quaternion of the pose, when ``jumps`` is on.
        """
        last = self.last_stamp
        if last is not None:
            if stamp == last:
                self.report.add(self.topic, stamp, Reason.DUPLICATE_STAMP, f"stamp {stamp:.9f} s repeated")
                return Event.DUPLICATE
            if stamp < last:
                self.report.add(self.topic, stamp, Reason.OUT_OF_ORDER,
                                f"stamp {stamp:.9f} s is {last - stamp:.6f} s before the previous one")
                return Event.OUT_OF_ORDER
        verdict = _OK
        dt = 0.0 if last is None else stamp - last
        if last is not None and dt > self.max_gap:
            # Reported where the silence began, like a fault one points at on a plot.
            self.report.add(self.topic, last, Reason.GAP, f"{dt:.3f} s without messages, until {stamp:.6f} s")
            verdict = Event.GAP
        self.last_stamp = stamp
        if not self.jumps:
            return verdict
        t = tuple(translation)  # type: ignore[arg-type]
        q = tuple(quat_xyzw)  # type: ignore[arg-type]
        if self._t:
            dist = math.dist(t, self._t)
            angle = quat_angle_between(q, self._q)
            # A jump is fast and a discontinuity: far beyond the last normal step too
            # (a device whipped around fast, but smoothly, is not relocalising).
            fast = (dist > self.speed * dt and dist > MIN_JUMP_TRANSLATION
                    and dist > JUMP_FACTOR * self._v * dt) or (
                angle > self.angular_speed * dt and angle > MIN_JUMP_ROTATION
                and angle > JUMP_FACTOR * self._w * dt
            )
            if fast:
                verdict = self._jump(stamp, dt, t, q, dist, angle)
            elif dt > 0.0:
                self._v = dist / dt
                self._w = angle / dt
        self._t = t
        self._q = q
        return verdict

    def _jump(self, stamp: float, dt: float, t: tuple[float, ...], q: tuple[float, ...],
              dist: float, angle: float) -> Event:
        """Classify a fast step as a jump away or a return (rare: numpy is fine here)."""
        before = poses.matrix_from_tq(self._t, self._q)
        after = poses.matrix_from_tq(t, q)
        step = after @ poses.inverse(before)  # left offset of this step, map axes
        # What the device itself moved in this step, guessed from its last normal step.
        slack_t = self._slack_t + self._v * dt
        slack_r = self._slack_r + self._w * dt
        if self.away and self._offset is not None and self._anchor is not None:
            # For a map shift M, the offsets are M * D_away and D_return * M^-1: their product
            # is only the device's own motion in those steps.
            residual = step @ self._offset
            point = np.asarray(t)
            lever = float(np.linalg.norm(point - self._anchor))
            moved = float(np.linalg.norm(residual[:3, :3] @ point + residual[:3, 3] - point))
            res_angle = poses.rotation_angle(residual)
            # A return undoes most of the offset: never accept a residual half as large as the
            # offset itself, whatever the device's own motion (noisy poses would match anything).
            offset_moved = float(np.linalg.norm(self._offset[:3, :3] @ point + self._offset[:3, 3] - point))
            offset_angle = poses.rotation_angle(self._offset)
            tol_angle = min(3.0 * slack_r, 0.5 * offset_angle) + MIN_JUMP_ROTATION
            tol_dist = min(3.0 * (slack_t + slack_r * lever), 0.5 * offset_moved) + MIN_JUMP_TRANSLATION
            if res_angle <= tol_angle and moved <= tol_dist:
                since = self.away_since
                self.report.add(self.topic, stamp, Reason.RELOCALIZATION_RETURN,
                                f"back to {moved:.3f} m / {res_angle:.4f} rad of the map before the jump at "
                                f"{since:.6f} s ({stamp - since:.3f} s away)")
                self._end_away()
                return Event.RETURN
            self._offset = step @ self._offset
            self._slack_t, self._slack_r = slack_t, slack_r
            self.report.add(self.topic, stamp, Reason.RELOCALIZATION_JUMP,
                            f"{dist:.3f} m / {angle:.4f} rad in {dt:.4f} s (while away since {self.away_since:.6f} s)")
            return Event.JUMP
        self.away = True
        self.away_since = stamp
        self._offset = step
        self._anchor = np.asarray(self._t)
        self._slack_t, self._slack_r = slack_t, slack_r
        self.report.add(self.topic, stamp, Reason.RELOCALIZATION_JUMP, f"{dist:.3f} m / {angle:.4f} rad in {dt:.4f} s")
        return Event.JUMP
