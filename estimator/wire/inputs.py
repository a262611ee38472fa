"""The daemon's inputs: a Zenoh sample to a validated value, and each stream's order and clock.

``InputDecoder`` runs on the Zenoh threads: it checks a sample's encoding and
size, decodes the CDR payload and validates the message (``io.validate``),
naming what was wrong in an ``InputReport`` (``core.events.Reason``).
``StreamClocks`` runs on the daemon's worker: each stream's order
(duplicates, out-of-order stamps, gaps, relocalization jumps) and its clock
resets (a source that restarted, or whose clock stepped back).
"""

from __future__ import annotations

import math
import time
from typing import Any

from estimator.config import ValidationConfig
from estimator.core.events import DROPPED, Event, Reason
from estimator.core.samples import InputReport
from estimator.io import messages as msgs
from estimator.io import validate
from estimator.wire import zenoh_io as zio

MAX_PAYLOAD = 1 << 20  # bytes: no input message of the interface comes near this
REPORT_DETAILS = 4  # rejection details kept per message (for the log)
# A stamp this far [s] before the previous one on its stream is a restarted
# source (or a session replayed again), not an out-of-order message: the
# stream starts afresh and the sample carries the event ``Event.CLOCK_RESET``.
CLOCK_RESET = 2.0
# So many messages in a row before the stream's last stamp (in order among themselves)
# are a source clock that stepped back by less than CLOCK_RESET: the stream starts afresh too.
CLOCK_RESET_RUN = 5


def one_line(exc: BaseException) -> str:
    """An exception as one short line: ``<type>: <message>``."""
    return f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"


class InputDecoder:
    """Zenoh samples on the input keys to validated values (``io.messages`` values).

    Args:
        validation: the config's validation thresholds.
        robot_joints: the robot model's joints (others are rejected), or None
            to take any.
        map_frame: the navigation map's frame (``nav.map_frame``): an initial pose must be in it.
    """

    def __init__(self, validation: ValidationConfig, robot_joints: frozenset[str] | None = None,
                 map_frame: str = "map") -> None:
        self.validation = validation
        self.robot_joints = robot_joints
        self.map_frame = map_frame  # the navigation map: an initial pose's frame

    def decode(self, kind: str, encoding: str, payload: bytes) -> tuple[Any, InputReport]:
        """The validated value of one sample (None: dropped) and the report of what was wrong.

        Args:
            kind: the input key, relative to the prefix.
            encoding: the sample's Zenoh encoding.
            payload: its bytes.
        """
        expected = zio.KEY_TYPES[kind]
        report = InputReport(max_kept=REPORT_DETAILS)
        named = zio.type_from_encoding(encoding)
        if named is not None and named != expected:
            report.add(kind, math.nan, Reason.WRONG_TYPE, f"encoding names {named}, expected {expected}")
        elif named is None and not (zio.is_cdr(encoding) or encoding.startswith("zenoh/bytes")):
            report.add(kind, math.nan, Reason.WRONG_TYPE, f"encoding {encoding}, expected application/cdr")
        elif len(payload) > MAX_PAYLOAD:
            report.add(kind, math.nan, Reason.DECODE_ERROR,
                       f"{len(payload)} bytes, more than any {expected} slamcal takes ({MAX_PAYLOAD})")
        else:
            try:
                msg = msgs.deserialize(payload, expected)  # type: ignore[arg-type]
                return self._validate(kind, msg, report), report
            except Exception as exc:  # noqa: BLE001 - whatever a damaged payload makes the decoder raise
                report.add(kind, math.nan, Reason.DECODE_ERROR, one_line(exc))
        return None, report

    def _validate(self, kind: str, msg: Any, report: InputReport) -> Any:
        vc = self.validation
        if kind == zio.DEVICE_POSE:
            return validate.check_pose(msgs.pose_from_msg(msg), zio.DEVICE_POSE, report, vc)
        if kind == zio.JOINT_STATES:
            return validate.check_joints(msgs.joints_from_msg(msg), zio.JOINT_STATES, report, vc,
                                         known=self.robot_joints)
        if kind == zio.ODOM:
            return validate.check_pose(msgs.pose_from_msg(msg), zio.ODOM, report, vc)
        if kind == zio.FLOOR:
            return validate.check_plane(msgs.plane_from_msg(msg), zio.FLOOR, report, vc, time.time())
        if kind == zio.INITIALPOSE:
            return validate.check_initial_pose(msgs.pose_from_msg(msg), msgs.covariance_from_msg(msg),
                                               zio.INITIALPOSE, report, vc, self.map_frame)
        raise KeyError(f"not an input key: {kind}")


class StreamClocks:
    """The order and the clock of each stamped input stream (device pose, joint states, odometry).

    Args:
        validation: the config's validation thresholds (gaps, jumps).
    """

    def __init__(self, validation: ValidationConfig) -> None:
        order_report = InputReport(max_kept=0)
        self._order = {
            zio.DEVICE_POSE: validate.StreamOrder(zio.DEVICE_POSE, order_report, validation, jumps=True),
            zio.JOINT_STATES: validate.StreamOrder(zio.JOINT_STATES, order_report, validation),
            zio.ODOM: validate.StreamOrder(zio.ODOM, order_report, validation),
        }
        self._behind: dict[str, tuple[int, float]] = {}  # key -> (run of stamps behind the stream, the last)
        self._last_joint_names: set[str] = set()

    def check(self, kind: str, value: Any) -> tuple[Event, str]:
        """The stream's verdict on one validated value, and a detail for the log.

        Returns:
            ``(event, detail)``: ``event`` in ``DROPPED`` drops the value; any
            other but ``Event.OK`` is a note (``Event.CLOCK_RESET`` when the
            stream starts afresh). The detail is "" for ``Event.OK``.
        """
        order = self._order.get(kind)
        if order is None:
            return Event.OK, ""
        v = value
        last = order.last_stamp
        reset = last is not None and v.stamp < last - CLOCK_RESET
        behind, behind_last = self._behind.get(kind, (0, -math.inf))
        if last is not None and not reset and v.stamp < last:
            # A run of messages all before the stream's last stamp, but in order among
            # themselves, is a source whose clock stepped back (NTP, a restart), not
            # stragglers: after CLOCK_RESET_RUN of them the stream starts afresh.
            behind = behind + 1 if behind and v.stamp > behind_last else 1
            self._behind[kind] = (behind, v.stamp)
            reset = behind >= CLOCK_RESET_RUN
        if reset:
            # The source restarted (or a session is replayed again): a fresh
            # stream, not a stream of out-of-order messages.
            order.reset()
        if kind == zio.DEVICE_POSE:
            event = order.check(v.stamp, v.translation, v.quat_xyzw)
        else:
            event = order.check(v.stamp)
        if kind == zio.JOINT_STATES:
            if event == Event.DUPLICATE and set(v.names) != self._last_joint_names:
                # Robots that publish joint groups separately (arm, head) share
                # stamps: a message with other joints is no duplicate.
                event = Event.OK
            if event not in DROPPED:
                self._last_joint_names = set(v.names)
        if event in DROPPED:
            return event, f"stamp {v.stamp:.6f} s, the stream's last {last:.6f} s"
        self._behind.pop(kind, None)
        if reset:
            event = Event.CLOCK_RESET
        if event == Event.OK:
            return event, ""
        detail = {
            Event.CLOCK_RESET: f"stamps went back from {last} to {v.stamp:.6f} s: the stream starts afresh",
            Event.GAP: f"nothing for {v.stamp - (last or v.stamp):.3f} s before {v.stamp:.6f} s",
        }.get(event, f"at {v.stamp:.6f} s")
        return event, detail


__all__ = ["CLOCK_RESET", "CLOCK_RESET_RUN", "MAX_PAYLOAD", "REPORT_DETAILS", "InputDecoder", "StreamClocks",
           "one_line"]
