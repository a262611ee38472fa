"""What the daemon reports: its counters, the status message made of them, and the log of rejections.

Status (``<prefix>/status``, encoding ``application/json``, one JSON object
every ``daemon.status_period`` seconds and once more at shutdown):

=======================  ======================================================
field                    meaning
=======================  ======================================================
``stamp``                wall-clock time of the message [s since the epoch]
``uptime_s``             seconds since the daemon started
``prefix``               the key prefix
``estimator``            the estimator's class name
``inputs``               per input key (``device/pose``, ``joint_states``,
                         ``odom``, ``floor``): ``received`` (samples that
                         arrived), ``accepted`` (handed to the estimator),
                         ``rejected`` (messages dropped; received = accepted
                         + rejected + those still queued), ``rate_hz``
                         (arrivals per second since the previous status)
``rejected``             dropped inputs by key and reason:
                         ``{key: {reason: n}}`` (a message dropped for two
                         reasons counts under both); reasons are
                         ``core.events.Reason`` members: those of
                         ``io.validate`` (``nan``, ``quaternion_not_unit``,
                         ``duplicate_stamp``, ``out_of_order``, ...) plus
                         ``decode_error`` (not a CDR message of the key's type,
                         or larger than ``wire.inputs.MAX_PAYLOAD``),
                         ``wrong_type`` (the encoding names another type or is
                         not CDR), ``queue_full`` (the worker fell behind),
                         ``invalid`` (dropped without a named reason) and
                         ``internal_error``
``notes``                inputs kept with a remark, same layout
                         (``quaternion_normalised``, ``gap``,
                         ``relocalization_jump``, ``empty_frame_id``,
                         ``clock_reset``: stamps restarted more than 2 s back,
                         or 5 messages in a row came before the stream's last
                         stamp: the stream starts afresh, ...)
``outputs``              messages published: ``footprint/pose``,
                         ``calibration``, ``status``
``latency_ms``           per-pose path, from the device pose's arrival in the
                         Zenoh callback to its footprint handed to Zenoh, over
                         the last ``LATENCY_WINDOW`` (2000) poses: ``p50``,
                         ``p99``, ``max``, ``n``
``queue_depth``          inputs waiting for the worker
``residuals``            the estimator's residuals (``health()["residuals"]``;
                         ``{}`` when it has none)
``health``               the estimator's own ``health()`` dict; ``state`` is
                         ``ok``, ``waiting`` (no input yet), ``degraded`` or
                         ``failed``
``solver_failures``      solver failures the estimator recovered from
                         (``health()["solver_failures"]``)
``estimator_errors``     unexpected exceptions raised by the estimator, by
                         method (the input was dropped, the daemon went on)
``last_error``           the last such exception, one line (or null)
``estimator_busy_s``     how long the current estimator call has been running
                         (0 when idle): a stuck solver shows here
``calibration``          the current X: ``translation`` [m], ``rotation_xyzw``,
                         ``std`` (tx..rz, [m, rad], mount axes), and
                         ``timing``: the clock offset and joint latency in
                         use (``time_offset_s``, ``time_offset_std_s``,
                         ``joint_latency_s``, ``joint_latency_std_s`` [s],
                         std null when not measured, ``source``:
                         ``config``, ``calibration``, ``online``, ``state
                         (...)``); the same JSON rides on every
                         ``<prefix>/calibration`` sample as its Zenoh
                         attachment
``hold_back``            ``seconds`` (``daemon.hold_back``), ``held`` (poses
                         waiting now for the joint states of their corrected
                         time), ``waited`` (poses that waited, then were
                         answered once those came), ``expired`` (answered
                         after waiting ``seconds``, with the latest joints);
                         poses whose joints were there already are answered
                         at once and counted in neither
``last_footprint_stamp`` device stamp of the last footprint published [s]
``state_file``           the state file, ``state_saves`` (writes so far),
                         ``state_errors``, ``restored`` (state was restored
                         at start)
``nav``                  the navigation map (null without one): ``tracking``
                         (``waiting``, ``ok``, ``lost``) and ``lost_for_s``,
                         ``anchor`` (``first_footprint``: no initial pose,
                         the first footprint is the origin and heading;
                         ``initialpose``; ``state (...)``) with
                         ``anchor_note``, ``frames`` (the parent and child
                         of ``<prefix>/tf``), ``map_segment`` and
                         ``map_T_devicemap`` (translation, rotation_xyzw,
                         std of x, y, yaw, ``level``: ``floor`` or
                         ``footprints``), ``pose`` (the last, with std),
                         counts (``relocalizations``, ``same_map_returns``,
                         ``losses``, ``initial_poses``, ``solves``, ...)
=======================  ======================================================

``Counters`` holds the counts (the Zenoh callbacks, the worker and the main
thread share them, under one lock); ``build_status`` makes the message from a
``StatusSnapshot`` of them.

Log: every rejection and note is logged too, under the key and the reason of
the status (``slamcal/device/pose: rejected (nan): <detail>``): the first of
each (key, reason) with its detail, then a count at most every ``LOG_PERIOD``
seconds (rejections, gaps, relocalizations and clock resets as warnings, other
notes as info), so that a flood of bad input cannot flood the log. ``Counters``
says which lines are due; the daemon logs them, on its own logger.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.core import poses
from estimator.core.events import Event, Reason
from estimator.core.interface import CalibrationEstimate
from estimator.core.plain import to_plain
from estimator.core.samples import InputReport
from estimator.wire import zenoh_io as zio

LATENCY_WINDOW = 2000  # device poses the latency percentiles are taken over
STD_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")  # the calibration's std, ROS covariance order
LOG_PERIOD = 10.0  # s between log lines of one (key, reason) after its first
LOUD_NOTES = frozenset({Event.JUMP, Event.RETURN, Event.CLOCK_RESET, Event.GAP})  # notes logged as warnings

# A log line: (level, (format, *args)), for ``logging.Logger.log(level, *args)``.
LogLine = tuple[int, tuple[Any, ...]]


class Counters:
    """The daemon's counts, shared by the Zenoh callbacks, the worker and the main thread.

    Read and change them with ``lock`` held. The methods that count a
    rejection or a note take the lock themselves and return the log lines
    due, for the caller to log outside the lock.

    Args:
        keys: the daemon's keys (the log names the full key).
        name: what the log calls a stream (default: its full key; under a ROS
            profile its ROS topic, ``wire.ros.Profile.name``).
    """

    def __init__(self, keys: zio.Keys, name: Callable[[str], str] | None = None) -> None:
        self.keys = keys
        self.name = name or keys.key
        self.lock = threading.Lock()
        self.received: collections.Counter[str] = collections.Counter()
        self.accepted: collections.Counter[str] = collections.Counter()
        self.rejected: collections.Counter[tuple[str, str]] = collections.Counter()
        self.dropped: collections.Counter[str] = collections.Counter()  # messages dropped, by key
        self.notes: collections.Counter[tuple[str, str]] = collections.Counter()
        self.outputs: collections.Counter[str] = collections.Counter()
        self.estimator_errors: collections.Counter[str] = collections.Counter()
        self.last_error: str | None = None
        self.latencies: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self.last_footprint_stamp: float | None = None
        self.health: dict[str, Any] = {}
        self.calibration: CalibrationEstimate | None = None
        self.nav: dict[str, Any] | None = None  # the localizer's health (None: no navigation map)
        self._log_marks: dict[tuple[str, str], tuple[float, int]] = {}  # (key, reason) -> (logged at, count then)

    def count_input(self, kind: str, report: InputReport, queued: bool) -> list[LogLine]:
        """One message that arrived: queued (its report's remarks are notes) or dropped (rejections).

        A message dropped without a named reason counts as ``Reason.INVALID``.
        """
        lines = []
        level = logging.INFO if queued else logging.WARNING
        with self.lock:
            self.received[kind] += 1
            target = self.notes if queued else self.rejected
            for (_, reason), n in report.counts.items():
                target[(kind, reason)] += n
            if not queued:
                self.dropped[kind] += 1
                if not report.counts:
                    self.rejected[(kind, Reason.INVALID)] += 1
                    report.add(kind, math.nan, Reason.INVALID, "dropped by validation")
            for (_, reason) in report.counts:
                detail = next((r.detail for r in report.rejections if r.reason == reason), "")
                line = self._log_line(kind, reason, not queued, detail)
                if line is not None:
                    lines.append((level, line))
        return lines

    def count_internal_error(self, kind: str, detail: str) -> LogLine | None:
        """One message dropped by an unexpected error in its callback; the log line due."""
        with self.lock:
            self.received[kind] += 1
            self.dropped[kind] += 1
            self.rejected[(kind, Reason.INTERNAL_ERROR)] += 1
            line = self._log_line(kind, Reason.INTERNAL_ERROR, True, detail)
        return None if line is None else (logging.WARNING, line)

    def count_event(self, kind: str, reason: str, rejected: bool, detail: str) -> LogLine | None:
        """One rejection or note of the worker (order, gaps, jumps, clock resets); the log line due."""
        with self.lock:
            (self.rejected if rejected else self.notes)[(kind, reason)] += 1
            if rejected:
                self.dropped[kind] += 1
            line = self._log_line(kind, reason, rejected, detail)
        if line is None:
            return None
        return (logging.WARNING if rejected or reason in LOUD_NOTES else logging.INFO), line

    def count_estimator_error(self, name: str, line: str | None = None) -> int:
        """One unexpected estimator error (``line``: its one-line message, kept as the last); how many so far."""
        with self.lock:
            self.estimator_errors[name] += 1
            if line is not None:
                self.last_error = line
            return self.estimator_errors[name]

    def _log_line(self, kind: str, reason: str, rejected: bool, detail: str) -> tuple[Any, ...] | None:
        """The log line due for one more (key, reason) event, or None (call with ``lock`` held).

        The first event of each (key, reason) is logged with its detail; later
        ones as a count, at most every ``LOG_PERIOD`` seconds per (key, reason).
        """
        now = time.monotonic()
        mark = (kind, reason)
        counter = self.rejected if rejected else self.notes
        total = counter[mark]
        seen = self._log_marks.get(mark)
        what = "rejected" if rejected else "noted"
        if seen is None:
            self._log_marks[mark] = (now, total)
            return ("%s: %s (%s): %s [first of its kind; counted under the status' %s]",
                    self.name(kind), what, reason, detail or "-", "rejected" if rejected else "notes")
        t_last, n_last = seen
        if now - t_last < LOG_PERIOD:
            return None
        self._log_marks[mark] = (now, total)
        return ("%s: %s (%s): %d more in %.0f s (%d in all); the last: %s",
                self.name(kind), what, reason, total - n_last, now - t_last, total, detail or "-")

    def snapshot(self) -> dict[str, Any]:
        """A copy of the counts, as ``StatusSnapshot`` fields."""
        with self.lock:
            return dict(
                received=collections.Counter(self.received),
                accepted=collections.Counter(self.accepted),
                dropped=collections.Counter(self.dropped),
                rejected=collections.Counter(self.rejected),
                notes=collections.Counter(self.notes),
                outputs=dict(self.outputs),
                estimator_errors=dict(self.estimator_errors),
                last_error=self.last_error,
                latencies_s=np.asarray(self.latencies, dtype=float),
                health=dict(self.health),
                calibration=self.calibration,
                last_footprint_stamp=self.last_footprint_stamp,
                nav=None if self.nav is None else dict(self.nav),
            )


@dataclass
class StatusSnapshot:
    """What one status message is made of: the daemon's counters at one moment.

    Attributes:
        stamp: wall-clock time [s since the epoch].
        uptime_s: seconds since the daemon started.
        prefix: the key prefix.
        estimator: the estimator's class name.
        input_keys: the input keys, in the order the status lists them.
        received: messages that arrived, per input key.
        accepted: messages handed to the estimator, per input key.
        dropped: messages dropped, per input key.
        rate_interval_s: seconds since the previous status.
        received_before: ``received`` at the previous status.
        rejected: dropped inputs by (key, reason).
        notes: inputs kept with a remark, by (key, reason).
        outputs: messages published, by key.
        latencies_s: per-pose latencies [s], the last ``LATENCY_WINDOW``.
        queue_depth: inputs waiting for the worker.
        health: the estimator's ``health()``.
        estimator_errors: unexpected estimator exceptions, by method.
        last_error: the last one, one line.
        busy_s: how long the current estimator call has been running [s].
        calibration: the last calibration published.
        hold_back: the hold-back's ``seconds``, ``held``, ``waited``, ``expired``.
        last_footprint_stamp: device stamp of the last footprint published [s].
        state_file: the state file (None: none).
        state_saves: writes of the state file so far.
        state_errors: failed writes.
        restored: the state was restored at start.
        nav: the navigation map's report (``core.interface.Localizer.health``); None without one.
    """

    stamp: float
    uptime_s: float
    prefix: str
    estimator: str
    input_keys: tuple[str, ...]
    received: Mapping[str, int]
    accepted: Mapping[str, int]
    dropped: Mapping[str, int]
    rate_interval_s: float
    received_before: Mapping[str, int]
    rejected: Mapping[tuple[str, str], int]
    notes: Mapping[tuple[str, str], int]
    outputs: dict[str, int]
    latencies_s: np.ndarray
    queue_depth: int
    health: dict[str, Any]
    estimator_errors: dict[str, int]
    last_error: str | None
    busy_s: float
    calibration: CalibrationEstimate | None
    hold_back: dict[str, Any]
    last_footprint_stamp: float | None
    state_file: str | None
    state_saves: int
    state_errors: int
    restored: bool
    nav: dict[str, Any] | None = None


def by_key(counter: Mapping[tuple[str, str], int]) -> dict[str, dict[str, int]]:
    """Counts by (key, reason) as ``{key: {reason: n}}``, sorted."""
    out: dict[str, dict[str, int]] = {}
    for (key, reason), n in sorted(counter.items()):
        out.setdefault(key, {})[reason] = n
    return out


def latency_ms(latencies_s: np.ndarray) -> dict[str, Any]:
    """``p50``, ``p99`` and ``max`` [ms] (None before the first pose) and ``n``."""
    lat = np.asarray(latencies_s, dtype=float) * 1e3
    return {
        "p50": float(np.percentile(lat, 50)) if len(lat) else None,
        "p99": float(np.percentile(lat, 99)) if len(lat) else None,
        "max": float(lat.max()) if len(lat) else None,
        "n": int(len(lat)),
    }


def calibration_status(cal: CalibrationEstimate | None) -> dict[str, Any] | None:
    """The status' ``calibration``: ``mount_T_device`` as translation and quaternion, its std, the timing."""
    if cal is None:
        return None
    t, q = poses.to_tq(np.asarray(cal.mount_T_device, dtype=float))
    std = np.sqrt(np.clip(np.diag(np.asarray(cal.covariance_ros, dtype=float)), 0.0, None))
    return {"mount_frame": cal.mount_frame, "translation": t, "rotation_xyzw": q,
            "std": dict(zip(STD_NAMES, std)), "timing": cal.timing}


def build_status(snap: StatusSnapshot) -> dict[str, Any]:
    """The status message (the fields of the module docstring), as plain JSON-able data."""
    dt = max(snap.rate_interval_s, 1e-6)
    inputs = {}
    for kind in snap.input_keys:
        received = snap.received.get(kind, 0)
        inputs[kind] = {
            "received": received,
            "accepted": snap.accepted.get(kind, 0),
            "rejected": snap.dropped.get(kind, 0),
            "rate_hz": round((received - snap.received_before.get(kind, 0)) / dt, 3),
        }
    health = snap.health
    return to_plain({
        "stamp": snap.stamp,
        "uptime_s": round(snap.uptime_s, 3),
        "prefix": snap.prefix,
        "estimator": snap.estimator,
        "inputs": inputs,
        "rejected": by_key(snap.rejected),
        "notes": by_key(snap.notes),
        "outputs": snap.outputs,
        "latency_ms": latency_ms(snap.latencies_s),
        "queue_depth": snap.queue_depth,
        "residuals": health.get("residuals", {}),
        "health": health,
        "solver_failures": int(health.get("solver_failures", 0) or 0),
        "estimator_errors": snap.estimator_errors,
        "last_error": snap.last_error,
        "estimator_busy_s": round(snap.busy_s, 3),
        "calibration": calibration_status(snap.calibration),
        "hold_back": snap.hold_back,
        "last_footprint_stamp": snap.last_footprint_stamp,
        "state_file": snap.state_file,
        "state_saves": snap.state_saves,
        "state_errors": snap.state_errors,
        "restored": snap.restored,
        "nav": snap.nav,
    }, nonfinite_as_none=True)


__all__ = ["LATENCY_WINDOW", "LOG_PERIOD", "LOUD_NOTES", "Counters", "LogLine", "StatusSnapshot", "build_status",
           "by_key", "calibration_status", "latency_ms"]
