"""Closed vocabularies: stream events and rejection reasons.

A ``StrEnum`` member is its string, so the status JSON, the logs and the
session reports carry the same words as before.
"""

from __future__ import annotations

from enum import StrEnum


class Event(StrEnum):
    """What a stream's order check says of one message (``io.validate.StreamOrder``), or the daemon's clock check."""

    OK = "ok"
    GAP = "gap"
    JUMP = "relocalization_jump"
    RETURN = "relocalization_return"
    DUPLICATE = "duplicate_stamp"
    OUT_OF_ORDER = "out_of_order"
    CLOCK_RESET = "clock_reset"


# Verdicts that drop the message.
DROPPED = frozenset({Event.DUPLICATE, Event.OUT_OF_ORDER})

__all__ = ["DROPPED", "Event"]
