"""``slamcal run``: the online estimator daemon over Zenoh.

The daemon is a shell around an ``Estimator``: Zenoh callbacks decode and
validate each input at once and enqueue it; ONE worker thread feeds the
estimator (so estimators need no locks) and publishes the footprint for every
device pose the moment it has it; the main thread publishes the status, saves
the state file and watches the worker.

Keys (CONTRACT.md): inputs ``<prefix>/device/pose``, ``<prefix>/joint_states``,
``<prefix>/odom``, ``<prefix>/floor``; outputs ``<prefix>/footprint/pose``,
``<prefix>/calibration`` (latched: late joiners get the last value, through a
``zenoh.ext`` advanced subscriber with history or a plain ``get``) and
``<prefix>/status``.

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
                         reasons counts under both); reasons are those of
                         ``estimator.io.validate`` (``nan``, ``quaternion_not_unit``,
                         ``duplicate_stamp``, ``out_of_order``, ...) plus
                         ``decode_error`` (not a CDR message of the key's type,
                         or larger than ``MAX_PAYLOAD``),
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
                         the last 2000 poses: ``p50``, ``p99``, ``max``, ``n``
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
=======================  ======================================================

Log: every rejection and note is logged too, under the key and the reason of
the status (``slamcal/device/pose: rejected (nan): <detail>``): the first of
each (key, reason) with its detail, then a count at most every ``LOG_PERIOD``
seconds (rejections, gaps, relocalizations and clock resets as warnings, other
notes as info), so that a flood of bad input cannot flood the log.

State file: YAML, written every ``daemon.state_period`` seconds and at
SIGTERM/SIGINT to a temporary file, fsynced and renamed over the old one (it
is always either the old or the new state, whenever the daemon is killed);
restored at start, when the temporaries a killed daemon left beside it are
removed. An unreadable state file is moved aside (``<file>.unreadable``) and
the daemon starts fresh.
"""

from __future__ import annotations

import collections
import glob
import json
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh

from estimator.config import Config
from estimator.core import poses
from estimator.core.events import DROPPED, Event
from estimator.core.files import atomic_write_text
from estimator.core.interface import (
    CalibrationEstimate,
    DevicePose,
    Estimator,
    FloorSample,
    FootprintEstimate,
    JointSample,
    OdomSample,
)
from estimator.core.kinematics import RobotModel
from estimator.core.plain import to_plain
from estimator.core.samples import InputReport
from estimator.io import messages as msgs
from estimator.io import validate
from estimator.wire import zenoh_io as zio

log = logging.getLogger(__name__)

STATE_FORMAT = 1
LATENCY_WINDOW = 2000
QUEUE_SIZE = 10000
CALIBRATION_PERIOD = 1.0  # s between /calibration messages when nothing changed
# A stamp this far [s] before the previous one on its stream is a restarted
# source (or a session replayed again), not an out-of-order message: the
# stream starts afresh and the sample carries the event "clock_reset".
CLOCK_RESET = 2.0
# So many messages in a row before the stream's last stamp (in order among themselves)
# are a source clock that stepped back by less than CLOCK_RESET: the stream starts afresh too.
CLOCK_RESET_RUN = 5
MAX_PAYLOAD = 1 << 20  # bytes: no input message of the contract comes near this
REPORT_DETAILS = 4  # rejection details kept per message (for the log)
LOG_PERIOD = 10.0  # s between log lines of one (key, reason) after its first
LOUD_NOTES = frozenset({Event.JUMP, Event.RETURN, Event.CLOCK_RESET, Event.GAP})


# --------------------------------------------------------------------------- the daemon


@dataclass
class _Input:
    kind: str  # relative key
    value: Any
    t_recv: float  # perf_counter at the callback


@dataclass
class DaemonReport:
    """What a daemon run did (returned by ``run_daemon``)."""

    outputs: dict[str, int] = field(default_factory=dict)
    inputs: dict[str, dict[str, int]] = field(default_factory=dict)
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    estimator_errors: dict[str, int] = field(default_factory=dict)
    state_file: Path | None = None
    state_saves: int = 0
    restored: bool = False
    last_status: dict[str, Any] = field(default_factory=dict)


def default_state_file(config: Config, prefix: str) -> Path:
    """``daemon.state_file``, or ``<prefix with / as _>.state.yaml`` in the working folder."""
    if config.daemon.state_file:
        path = Path(config.daemon.state_file)
        if not path.is_absolute() and config.source is not None:
            path = Path(config.source).parent / path
        return path
    return Path(f"{prefix.replace('/', '_')}.state.yaml")


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"


class Daemon:
    """The daemon's moving parts: subscribers, the worker thread, publishers, counters.

    Use ``run_daemon``; this class is its machinery.
    """

    def __init__(self, config: Config, estimator: Estimator, keys: zio.Keys, zsession: zenoh.Session,
                 state_file: Path | None) -> None:
        self.config = config
        self.estimator = estimator
        self.keys = keys
        self.zsession = zsession
        self.state_file = state_file
        self.started = time.monotonic()
        self.queue: queue.Queue[_Input] = queue.Queue(maxsize=QUEUE_SIZE)
        self._lock = threading.Lock()  # counters shared by callbacks, worker and main thread
        self.received: collections.Counter[str] = collections.Counter()
        self.accepted: collections.Counter[str] = collections.Counter()
        self.rejected: collections.Counter[tuple[str, str]] = collections.Counter()
        self.dropped: collections.Counter[str] = collections.Counter()  # messages dropped, by key
        self.notes: collections.Counter[tuple[str, str]] = collections.Counter()
        self.outputs: collections.Counter[str] = collections.Counter()
        self.estimator_errors: collections.Counter[str] = collections.Counter()
        self.last_error: str | None = None
        self.latencies: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self.state_saves = 0
        self.state_errors = 0
        self.restored = False
        self.last_footprint_stamp: float | None = None
        self._health: dict[str, Any] = {}
        self._calibration: CalibrationEstimate | None = None
        self._pending_state: dict[str, Any] | None = None
        self._busy_since: float | None = None
        self._stop_worker = threading.Event()
        self._worker: threading.Thread | None = None
        self._rate_mark = (time.monotonic(), collections.Counter[str]())
        self._robot_joints: frozenset[str] | None = None
        self._last_joint_names: set[str] = set()
        self._behind: dict[str, tuple[int, float]] = {}  # key -> (run of stamps behind the stream, the last)
        self._log_marks: dict[tuple[str, str], tuple[float, int]] = {}  # (key, reason) -> (logged at, count then)
        # Hold-back (daemon.hold_back > 0 and an estimator that can tell): device poses waiting, in
        # order, for the joint states of their corrected time.
        self.hold_back = max(0.0, float(config.daemon.hold_back))
        self._covered = getattr(estimator, "covered", None) if self.hold_back > 0 else None
        self._held: collections.deque[tuple[DevicePose, float]] = collections.deque()
        self.held_waited = 0  # held, then answered once their joint states came
        self.held_expired = 0  # answered after hold_back without them (the latest joints held)
        robot = getattr(estimator, "robot", None)
        if isinstance(robot, RobotModel):
            self._robot_joints = frozenset(robot.joint_names)
        vc = config.validation
        order_report = InputReport(max_kept=0)
        self._order = {
            zio.DEVICE_POSE: validate.StreamOrder(zio.DEVICE_POSE, order_report, vc, jumps=True),
            zio.JOINT_STATES: validate.StreamOrder(zio.JOINT_STATES, order_report, vc),
            zio.ODOM: validate.StreamOrder(zio.ODOM, order_report, vc),
        }
        self.subscribers: list[Any] = []
        self.footprint_pub: Any = None
        self.calibration_pub: zio.LatchedPublisher | None = None
        self.status_pub: Any = None

    # ---- setup / teardown

    def declare(self) -> None:
        """Publishers first (answers can go out as soon as inputs come in), then subscribers."""
        z = self.zsession
        self.footprint_pub = z.declare_publisher(
            self.keys.footprint_pose, encoding=zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE),
            congestion_control=zenoh.CongestionControl.BLOCK, express=True,
        )
        self.calibration_pub = zio.LatchedPublisher(z, self.keys.calibration, zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE))
        self.status_pub = z.declare_publisher(self.keys.status, encoding=zio.JSON_ENCODING)
        decoders = {
            zio.DEVICE_POSE: self._decode_pose,
            zio.JOINT_STATES: self._decode_joints,
            zio.ODOM: self._decode_odom,
            zio.FLOOR: self._decode_floor,
        }
        for kind, decode in decoders.items():
            self.subscribers.append(z.declare_subscriber(self.keys.key(kind), self._callback(kind, decode)))

    def start_worker(self) -> None:
        """Start the one thread that calls the estimator."""
        self._stop_worker.clear()
        self._worker = threading.Thread(target=self._work, name="slamcal-daemon-worker", daemon=True)
        self._worker.start()

    def undeclare_inputs(self) -> None:
        """Stop receiving (first thing at shutdown)."""
        zio.close_quietly(*self.subscribers)
        self.subscribers = []

    def stop_worker(self, timeout: float = 5.0) -> bool:
        """Stop the worker; True when it has ended (the estimator is then free to call)."""
        self._stop_worker.set()
        if self._worker is not None:
            self._worker.join(timeout)
            return not self._worker.is_alive()
        return True

    def undeclare_outputs(self) -> None:
        """Stop publishing (last thing before the session closes)."""
        zio.close_quietly(self.footprint_pub, self.calibration_pub, self.status_pub)

    # ---- Zenoh callbacks (Zenoh threads: decode, validate, enqueue; nothing more)

    def _callback(self, kind: str, decode: Any) -> Any:
        expected = zio.KEY_TYPES[kind]

        def on_sample(sample: zenoh.Sample) -> None:
            t_recv = time.perf_counter()
            try:
                encoding = str(sample.encoding)
                payload = sample.payload.to_bytes()
                report = InputReport(max_kept=REPORT_DETAILS)
                value = None
                named = zio.type_from_encoding(encoding)
                if named is not None and named != expected:
                    report.add(kind, math.nan, "wrong_type", f"encoding names {named}, expected {expected}")
                elif named is None and not (zio.is_cdr(encoding) or encoding.startswith("zenoh/bytes")):
                    report.add(kind, math.nan, "wrong_type", f"encoding {encoding}, expected application/cdr")
                elif len(payload) > MAX_PAYLOAD:
                    report.add(kind, math.nan, "decode_error",
                               f"{len(payload)} bytes, more than any {expected} slamcal takes ({MAX_PAYLOAD})")
                else:
                    try:
                        msg = msgs.deserialize(payload, expected)  # type: ignore[arg-type]
                        value = decode(msg, report)
                    except Exception as exc:  # noqa: BLE001 - whatever a damaged payload makes the decoder raise
                        report.add(kind, math.nan, "decode_error", _one_line(exc))
                        value = None
                self._accept(kind, value, report, t_recv)
            except Exception as exc:  # noqa: BLE001 - a callback must never raise into Zenoh
                line = None
                with self._lock:
                    self.received[kind] += 1
                    self.dropped[kind] += 1
                    self.rejected[(kind, "internal_error")] += 1
                    line = self._log_line(kind, "internal_error", True, _one_line(exc))
                if line is not None:
                    log.warning(*line, exc_info=True)

        return on_sample

    def _accept(self, kind: str, value: Any, report: InputReport, t_recv: float) -> None:
        queued = False
        if value is not None:
            try:
                self.queue.put_nowait(_Input(kind, value, t_recv))
                queued = True
            except queue.Full:
                report.add(kind, math.nan, "queue_full", "the worker fell behind")
        lines = []
        with self._lock:
            self.received[kind] += 1
            target = self.notes if queued else self.rejected
            for (_, reason), n in report.counts.items():
                target[(kind, reason)] += n
            if not queued:
                self.dropped[kind] += 1
                if not report.counts:
                    self.rejected[(kind, "invalid")] += 1
                    report.add(kind, math.nan, "invalid", "dropped by validation")
            for (_, reason) in report.counts:
                detail = next((r.detail for r in report.rejections if r.reason == reason), "")
                line = self._log_line(kind, reason, not queued, detail)
                if line is not None:
                    lines.append(line)
        for line in lines:
            log.log(logging.WARNING if not queued else logging.INFO, *line)

    def _log_line(self, kind: str, reason: str, rejected: bool, detail: str) -> tuple[Any, ...] | None:
        """The log line due for one more (key, reason) event, or None (call with ``_lock`` held).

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
                    self.keys.key(kind), what, reason, detail or "-", "rejected" if rejected else "notes")
        t_last, n_last = seen
        if now - t_last < LOG_PERIOD:
            return None
        self._log_marks[mark] = (now, total)
        return ("%s: %s (%s): %d more in %.0f s (%d in all); the last: %s",
                self.keys.key(kind), what, reason, total - n_last, now - t_last, total, detail or "-")

    def _count_event(self, kind: str, reason: str, rejected: bool, detail: str) -> None:
        """Count one rejection or note of the worker (order, gaps, jumps) and log it when due."""
        with self._lock:
            (self.rejected if rejected else self.notes)[(kind, reason)] += 1
            if rejected:
                self.dropped[kind] += 1
            line = self._log_line(kind, reason, rejected, detail)
        if line is not None:
            log.log(logging.WARNING if rejected or reason in LOUD_NOTES else logging.INFO, *line)

    def _decode_pose(self, msg: Any, report: InputReport) -> Any:
        return validate.check_pose(msgs.pose_from_msg(msg), zio.DEVICE_POSE, report, self.config.validation)

    def _decode_odom(self, msg: Any, report: InputReport) -> Any:
        return validate.check_pose(msgs.pose_from_msg(msg), zio.ODOM, report, self.config.validation)

    def _decode_joints(self, msg: Any, report: InputReport) -> Any:
        return validate.check_joints(msgs.joints_from_msg(msg), zio.JOINT_STATES, report, self.config.validation,
                                     known=self._robot_joints)

    def _decode_floor(self, msg: Any, report: InputReport) -> Any:
        return validate.check_plane(msgs.plane_from_msg(msg), zio.FLOOR, report, self.config.validation, time.time())

    # ---- the worker thread (the only caller of the estimator)

    def _call(self, name: str, fn: Any, *args: Any) -> Any:
        self._busy_since = time.perf_counter()
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - the estimator must not take the daemon down
            with self._lock:
                self.estimator_errors[name] += 1
                n = self.estimator_errors[name]
                self.last_error = f"{name}: {type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
            if n <= 10 or n % 100 == 0:
                log.exception("estimator %s failed (%d so far); input dropped", name, n)
            return None
        finally:
            self._busy_since = None

    def _work(self) -> None:
        period = self.config.daemon
        next_health = 0.0
        next_calibration = 0.0
        next_state = time.monotonic() + period.state_period
        while not self._stop_worker.is_set():
            try:
                try:
                    item: _Input | None = self.queue.get(timeout=0.01 if self._held else 0.05)
                except queue.Empty:
                    item = None
                publish_calibration = False
                if item is not None:
                    publish_calibration = self._handle(item)
                if self._held:
                    publish_calibration |= self._release_held()
                now = time.monotonic()
                if now >= next_health:
                    health = self._call("health", self.estimator.health)
                    with self._lock:
                        self._health = health if isinstance(health, dict) else {"state": "failed"}
                    next_health = now + min(0.25, period.status_period / 2)
                if publish_calibration or now >= next_calibration:
                    self._publish_calibration()
                    next_calibration = now + CALIBRATION_PERIOD
                if now >= next_state and self.state_file is not None:
                    state = self._call("state", self.estimator.state)
                    if isinstance(state, dict):
                        with self._lock:
                            self._pending_state = state
                    next_state = now + period.state_period
            except Exception:  # noqa: BLE001 - keep working whatever happens
                log.exception("daemon worker: unexpected error")
        if self._held:  # stopping: every accepted pose still gets its answer
            try:
                self._release_held(everything=True)
            except Exception:  # noqa: BLE001
                log.exception("daemon worker: releasing held poses")

    def _handle(self, item: _Input) -> bool:
        kind, v = item.kind, item.value
        event = Event.OK
        order = self._order.get(kind)
        if order is not None:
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
                self._count_event(kind, event, True, f"stamp {v.stamp:.6f} s, the stream's last {last:.6f} s")
                return False
            self._behind.pop(kind, None)
            if reset:
                event = Event.CLOCK_RESET
            if event != Event.OK:
                detail = {
                    Event.CLOCK_RESET: f"stamps went back from {last} to {v.stamp:.6f} s: the stream starts afresh",
                    Event.GAP: f"nothing for {v.stamp - (last or v.stamp):.3f} s before {v.stamp:.6f} s",
                }.get(event, f"at {v.stamp:.6f} s")
                self._count_event(kind, event, False, detail)
        with self._lock:
            self.accepted[kind] += 1
        est = self.estimator
        if kind == zio.DEVICE_POSE:
            pose = DevicePose(v.stamp, v.frame_id, poses.matrix_from_tq(v.translation, v.quat_xyzw), event)
            if self._covered is not None and (self._held or not self._call("covered", self._covered, v.stamp)):
                self._held.append((pose, item.t_recv))  # answered by _release_held, in order
                return False
            return self._answer(pose, item.t_recv)
        elif kind == zio.JOINT_STATES:
            self._call("on_joints", est.on_joints, JointSample(v.stamp, v.names, v.positions, event))
        elif kind == zio.ODOM:
            self._call("on_odom", est.on_odom, OdomSample(
                v.stamp, v.frame_id, v.child_frame_id, poses.matrix_from_tq(v.translation, v.quat_xyzw), event))
        elif kind == zio.FLOOR:
            self._call("on_floor", est.on_floor, FloorSample(time.time(), v.coef))
        return False

    def _answer(self, pose: DevicePose, t_recv: float) -> bool:
        answer = self._call("on_device_pose", self.estimator.on_device_pose, pose)
        return False if answer is None else self._publish_footprint(answer, t_recv)

    def _release_held(self, everything: bool = False) -> bool:
        """Answer the held device poses whose joint states came, or that waited ``hold_back``."""
        changed = False
        now = time.perf_counter()
        held = self._held
        assert self._covered is not None
        while held:
            pose, t_recv = held[0]
            if self._call("covered", self._covered, pose.stamp):
                self.held_waited += 1
            elif everything or now - t_recv >= self.hold_back:
                self.held_expired += 1
            else:
                break
            held.popleft()
            changed |= self._answer(pose, t_recv)
        return changed

    def _publish_footprint(self, answer: FootprintEstimate, t_recv: float) -> bool:
        try:
            T = np.asarray(answer.map_T_footprint, dtype=float)
            cov = np.asarray(answer.covariance_ros, dtype=float).reshape(6, 6)
            if not (np.isfinite(T).all() and np.isfinite(cov).all()):
                raise ValueError("map_T_footprint or its covariance not finite")
            t, q = poses.tq_from_matrix(T)
            payload = msgs.encode_pose_with_covariance(answer.stamp, answer.frame_id, t, q, cov)
        except Exception as exc:  # noqa: BLE001 - a bad answer is the estimator's error
            with self._lock:
                self.estimator_errors["on_device_pose"] += 1
                self.last_error = f"on_device_pose: bad answer: {exc}"
            return False
        self.footprint_pub.put(payload)
        latency = time.perf_counter() - t_recv
        with self._lock:
            self.outputs[zio.FOOTPRINT_POSE] += 1
            self.latencies.append(latency)
            self.last_footprint_stamp = answer.stamp
        return bool(answer.calibration_changed)

    def _publish_calibration(self) -> None:
        cal = self._call("calibration", self.estimator.calibration)
        if cal is None:
            return
        try:
            X = np.asarray(cal.mount_T_device, dtype=float)
            cov = np.asarray(cal.covariance_ros, dtype=float).reshape(6, 6)
            if not (np.all(np.isfinite(X)) and np.all(np.isfinite(cov))):
                raise ValueError("X or its covariance not finite")
            t, q = poses.to_tq(X)
            payload = msgs.encode_pose_with_covariance(cal.stamp, cal.mount_frame, t, q, cov)
            attachment = None if cal.timing is None else json.dumps(to_plain(cal.timing, nonfinite_as_none=True)).encode()
        except Exception as exc:  # noqa: BLE001
            with self._lock:
                self.estimator_errors["calibration"] += 1
                self.last_error = f"calibration: bad answer: {exc}"
            return
        assert self.calibration_pub is not None
        self.calibration_pub.put(payload, attachment)
        with self._lock:
            self._calibration = cal
            self.outputs[zio.CALIBRATION] += 1

    # ---- main thread: status and state

    def status(self) -> dict[str, Any]:
        """The status message (see the module docstring)."""
        now = time.monotonic()
        with self._lock:
            received = collections.Counter(self.received)
            accepted = collections.Counter(self.accepted)
            rejected = collections.Counter(self.rejected)
            dropped = collections.Counter(self.dropped)
            notes = collections.Counter(self.notes)
            outputs = dict(self.outputs)
            errors = dict(self.estimator_errors)
            last_error = self.last_error
            lat = np.asarray(self.latencies, dtype=float) * 1e3
            health = dict(self._health)
            cal = self._calibration
            last_fp = self.last_footprint_stamp
        busy = self._busy_since
        mark_time, mark_counts = self._rate_mark
        dt = max(now - mark_time, 1e-6)
        self._rate_mark = (now, received)

        def by_key(counter: collections.Counter[tuple[str, str]]) -> dict[str, dict[str, int]]:
            out: dict[str, dict[str, int]] = {}
            for (k, reason), n in sorted(counter.items()):
                out.setdefault(k, {})[reason] = n
            return out

        inputs = {}
        for kind in zio.INPUT_KEYS:
            inputs[kind] = {
                "received": received[kind],
                "accepted": accepted[kind],
                "rejected": dropped[kind],
                "rate_hz": round((received[kind] - mark_counts[kind]) / dt, 3),
            }
        calibration = None
        if cal is not None:
            t, q = poses.to_tq(np.asarray(cal.mount_T_device, dtype=float))
            std = np.sqrt(np.clip(np.diag(np.asarray(cal.covariance_ros, dtype=float)), 0.0, None))
            calibration = {"mount_frame": cal.mount_frame, "translation": t, "rotation_xyzw": q,
                           "std": dict(zip(("tx", "ty", "tz", "rx", "ry", "rz"), std)),
                           "timing": cal.timing}
        return to_plain({
            "stamp": time.time(),
            "uptime_s": round(now - self.started, 3),
            "prefix": self.keys.prefix,
            "estimator": type(self.estimator).__name__,
            "inputs": inputs,
            "rejected": by_key(rejected),
            "notes": by_key(notes),
            "outputs": outputs,
            "latency_ms": {
                "p50": float(np.percentile(lat, 50)) if len(lat) else None,
                "p99": float(np.percentile(lat, 99)) if len(lat) else None,
                "max": float(lat.max()) if len(lat) else None,
                "n": int(len(lat)),
            },
            "queue_depth": self.queue.qsize(),
            "residuals": health.get("residuals", {}),
            "health": health,
            "solver_failures": int(health.get("solver_failures", 0) or 0),
            "estimator_errors": errors,
            "last_error": last_error,
            "estimator_busy_s": 0.0 if busy is None else round(time.perf_counter() - busy, 3),
            "calibration": calibration,
            "hold_back": {"seconds": self.hold_back, "held": len(self._held), "waited": self.held_waited,
                          "expired": self.held_expired},
            "last_footprint_stamp": last_fp,
            "state_file": None if self.state_file is None else str(self.state_file),
            "state_saves": self.state_saves,
            "state_errors": self.state_errors,
            "restored": self.restored,
        }, nonfinite_as_none=True)

    def publish_status(self) -> dict[str, Any]:
        """Publish one status message (and return it)."""
        with self._lock:
            self.outputs[zio.STATUS] += 1
        status = self.status()
        self.status_pub.put(json.dumps(status, separators=(",", ":")).encode())
        return status

    def take_pending_state(self) -> dict[str, Any] | None:
        """The worker's latest ``state()`` snapshot not yet written, if any."""
        with self._lock:
            state, self._pending_state = self._pending_state, None
        return state

    def save_state(self, state: dict[str, Any]) -> bool:
        """Write the state file atomically; False (logged, counted) on failure."""
        if self.state_file is None:
            return False
        doc = {
            "slamcal_daemon_state": STATE_FORMAT,
            "saved_at": time.time(),
            "prefix": self.keys.prefix,
            "estimator": type(self.estimator).__name__,
            "state": to_plain(state, nonfinite_as_none=True),
        }
        try:
            atomic_write_text(self.state_file, yaml.safe_dump(doc, sort_keys=False))
        except (OSError, yaml.YAMLError) as exc:
            self.state_errors += 1
            log.error("state file %s: cannot write: %s", self.state_file, exc)
            return False
        self.state_saves += 1
        return True

    def restore_state(self) -> bool:
        """Restore from the state file if there is one; True when restored."""
        path = self.state_file
        if path is not None:
            self._remove_stale_temporaries(path)
        if path is None or not path.exists():
            return False
        try:
            doc = yaml.safe_load(path.read_text())
            if not isinstance(doc, dict) or doc.get("slamcal_daemon_state") != STATE_FORMAT:
                raise ValueError("not a slamcal daemon state file (format 1)")
            state = doc.get("state")
            if not isinstance(state, dict):
                raise ValueError("no 'state' mapping")
        except (OSError, ValueError, yaml.YAMLError, UnicodeDecodeError) as exc:
            aside = path.with_name(path.name + ".unreadable")
            log.error("state file %s unreadable (%s): moved to %s, starting fresh", path,
                      " ".join(str(exc).split())[:160], aside)
            try:
                path.replace(aside)
            except OSError:
                pass
            return False
        if doc.get("estimator") != type(self.estimator).__name__:
            log.warning("state file %s is from a %s, not a %s: starting fresh", path, doc.get("estimator"),
                        type(self.estimator).__name__)
            return False
        try:
            self.estimator.restore(state)
        except Exception as exc:  # noqa: BLE001 - a stale state must not stop the daemon
            log.warning("state file %s: the estimator refused it (%s): starting fresh", path, exc)
            return False
        log.info("restored the state saved at %s from %s",
                 time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(doc.get("saved_at", 0)))), path)
        self.restored = True
        return True

    @staticmethod
    def _remove_stale_temporaries(path: Path) -> None:
        """Remove the temporaries a killed daemon left beside its state file (``atomic_write_text``'s)."""
        try:
            stale = list(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))
        except OSError:
            return
        for tmp in stale:
            try:
                tmp.unlink()
                log.info("removed %s, left by a daemon that was killed while saving", tmp)
            except OSError:
                pass

    def watch_worker(self) -> None:
        """Restart the worker if it ever died (it should not)."""
        if self._worker is not None and not self._worker.is_alive() and not self._stop_worker.is_set():
            log.error("daemon worker ended unexpectedly: restarting it")
            with self._lock:
                self.estimator_errors["worker"] += 1
            self.start_worker()


def run_daemon(
    config: Config,
    estimator: Estimator,
    *,
    prefix: str | None = None,
    connect: tuple[str, ...] | list[str] = (),
    listen: tuple[str, ...] | list[str] = (),
    state_file: str | Path | None = None,
    stop_event: threading.Event | None = None,
    ready: threading.Event | None = None,
    zsession: zenoh.Session | None = None,
) -> DaemonReport:
    """Run the daemon until ``stop_event`` is set (tests run it in a thread).

    Args:
        config: the slamcal config (robot, daemon, zenoh, validation, noise).
        estimator: the estimator to drive (``wire.run.make_estimator`` builds one by name).
        prefix: key prefix (default ``config.daemon.prefix``).
        connect, listen: Zenoh endpoints added to the config's.
        state_file: where the state is saved and restored (default
            ``default_state_file``); pass ``""`` for no state file.
        stop_event: set it to stop (the state is saved first).
        ready: set once subscribed (inputs are being received).
        zsession: an open Zenoh session to use (not closed at the end).

    Raises:
        ConfigError: bad prefix, endpoints or robot model.
    """
    stop_event = stop_event or threading.Event()
    prefix = config.daemon.prefix if prefix is None else prefix
    keys = zio.Keys(zio.check_prefix(prefix, "prefix"))
    if state_file is None:
        path: Path | None = default_state_file(config, keys.prefix)
    else:
        path = Path(state_file) if str(state_file) else None
    try:
        return _serve(config, estimator, keys, path, connect, listen, stop_event, ready, zsession)
    finally:
        close = getattr(estimator, "close", None)
        if callable(close):
            try:
                close()
            except Exception:  # noqa: BLE001
                log.exception("closing the estimator failed")


def _serve(config: Config, estimator: Estimator, keys: zio.Keys, path: Path | None,
           connect: tuple[str, ...] | list[str], listen: tuple[str, ...] | list[str],
           stop_event: threading.Event, ready: threading.Event | None,
           zsession: zenoh.Session | None) -> DaemonReport:
    own_session = zsession is None
    zs = zsession if zsession is not None else zio.open_session(config.zenoh, connect, listen)
    daemon = Daemon(config, estimator, keys, zs, path)
    report = DaemonReport(state_file=path)
    try:
        daemon.restore_state()
        daemon.declare()
        daemon.start_worker()
        log.info("slamcal daemon up on %s/** (%s)", keys.prefix, type(estimator).__name__)
        if ready is not None:
            ready.set()
        period = config.daemon
        next_status = time.monotonic() + period.status_period
        while not stop_event.wait(min(0.05, period.status_period)):
            daemon.watch_worker()
            pending = daemon.take_pending_state()
            if pending is not None:
                daemon.save_state(pending)
            if time.monotonic() >= next_status:
                try:
                    daemon.publish_status()
                except Exception:  # noqa: BLE001 - status must not stop the daemon
                    log.exception("status failed")
                next_status += period.status_period
                if next_status < time.monotonic():
                    next_status = time.monotonic() + period.status_period
    finally:
        daemon.undeclare_inputs()
        if daemon.stop_worker():
            state = daemon._call("state", estimator.state)
            if isinstance(state, dict):
                daemon.save_state(state)
        else:
            log.error("daemon worker did not stop in time: the state file keeps its last save")
        try:
            report.last_status = daemon.publish_status()
        except Exception:  # noqa: BLE001
            log.exception("final status failed")
        daemon.undeclare_outputs()
        if own_session:
            zio.close_quietly(zs)
    report.outputs = dict(daemon.outputs)
    report.inputs = report.last_status.get("inputs", {})
    report.rejected = report.last_status.get("rejected", {})
    report.estimator_errors = dict(daemon.estimator_errors)
    report.state_saves = daemon.state_saves
    report.restored = daemon.restored
    return report


__all__ = ["Daemon", "DaemonReport", "default_state_file", "run_daemon"]
