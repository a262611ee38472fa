"""Closed vocabularies: stream events and the reasons an input is rejected or noted.

A ``StrEnum`` member is its string (``Reason.NAN == "nan"``, and it formats
and JSON-encodes as ``nan``), so the status JSON, the logs and the session
reports carry the same words as the plain strings did. YAML needs plain
strings: ``core.plain.to_plain`` turns members into them.
"""

from __future__ import annotations

from enum import StrEnum


class Event(StrEnum):
    """A stream's verdict on one message (``io.validate.StreamOrder``), or the daemon's clock check."""

    OK = "ok"
    GAP = "gap"
    JUMP = "relocalization_jump"
    RETURN = "relocalization_return"
    DUPLICATE = "duplicate_stamp"
    OUT_OF_ORDER = "out_of_order"
    CLOCK_RESET = "clock_reset"


# Verdicts that drop the message.
DROPPED = frozenset({Event.DUPLICATE, Event.OUT_OF_ORDER})


class Reason(StrEnum):
    """Why an input was rejected, repaired or remarked on (``core.samples.InputReport``, the daemon's status).

    The stream events (``Event``) other than ``ok`` are reasons too, under the same strings.
    """

    # one message's content (io.validate)
    NAN = "nan"
    BAD_STAMP = "bad_stamp"
    OUT_OF_RANGE = "out_of_range"
    ZERO_QUATERNION = "zero_quaternion"
    QUATERNION_NOT_UNIT = "quaternion_not_unit"
    QUATERNION_NORMALISED = "quaternion_normalised"
    EMPTY_FRAME_ID = "empty_frame_id"
    JOINT_LENGTH_MISMATCH = "joint_length_mismatch"
    EMPTY_JOINT_STATE = "empty_joint_state"
    DUPLICATE_JOINT = "duplicate_joint"
    UNKNOWN_JOINT = "unknown_joint"
    ZERO_NORMAL = "zero_normal"
    # a stream's order (io.validate.StreamOrder; the same strings as Event)
    DUPLICATE_STAMP = "duplicate_stamp"
    OUT_OF_ORDER = "out_of_order"
    GAP = "gap"
    RELOCALIZATION_JUMP = "relocalization_jump"
    RELOCALIZATION_RETURN = "relocalization_return"
    CLOCK_RESET = "clock_reset"
    # session files (io.session)
    NO_MESSAGES = "no_messages"
    WRONG_TYPE = "wrong_type"
    MALFORMED = "malformed"
    INSIDE_RELOCALIZATION_JUMP = "inside_relocalization_jump"
    INSIDE_GAP = "inside_gap"
    OUTSIDE_JOINT_SPAN = "outside_joint_span"
    OUTSIDE_MOUNT_SPAN = "outside_mount_span"
    # the daemon's boundary (wire.daemon)
    DECODE_ERROR = "decode_error"
    QUEUE_FULL = "queue_full"
    INVALID = "invalid"
    INTERNAL_ERROR = "internal_error"
    # the navigation map's inputs (wire.inputs, solve.navframe)
    WRONG_FRAME = "wrong_frame"  # an initial pose not in the navigation map frame (dropped)
    BAD_COVARIANCE = "bad_covariance"  # an initial pose covariance not finite or with a negative variance (dropped)
    WHILE_TRACKING_LOST = "while_tracking_lost"  # an initial pose while the device is lost: odometry carries it (kept)
    BEFORE_FIRST_FOOTPRINT = "before_first_footprint"  # an initial pose held until the first footprint (kept)
    OUTSIDE_ODOMETRY_SPAN = "outside_odometry_span"  # odometry at its stamp not held: the nearest taken (kept)


__all__ = ["DROPPED", "Event", "Reason"]
