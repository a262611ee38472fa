"""``slamcal run``: the online estimator daemon over Zenoh.

The daemon is a shell around an ``Estimator``: Zenoh callbacks decode and
validate each input at once (``wire.inputs``) and enqueue it; ONE worker
thread checks each stream's order and clock, feeds the estimator (so
estimators need no locks) and publishes the footprint for every device pose
the moment it has it; the main thread publishes the status, saves the state
file and watches the worker.

Keys (the interface reference, docs/interface.md): inputs
``<prefix>/device/pose``, ``<prefix>/joint_states``, ``<prefix>/odom``,
``<prefix>/floor``; outputs ``<prefix>/footprint/pose``,
``<prefix>/calibration`` (latched: late joiners get the last value, through a
``zenoh.ext`` advanced subscriber with history or a plain ``get``) and
``<prefix>/status`` (its fields: ``wire.status``). Under the ``bridge`` and
``rmw_zenoh`` profiles (``ros.profile``) the same streams are ROS topics
instead, with rmw_zenoh's tokens and attachments (``wire.ros``): the daemon
declares every input and output through a ``wire.ros.Wire``.

Stamps: each footprint carries its device pose's header stamp exactly
(integer nanoseconds, ``DevicePose.stamp_ns``), not the float seconds the
estimators compute with.

With a navigation map (a ``core.interface.Localizer``; ``slamcal run`` always
has one): input ``<prefix>/initialpose``, outputs ``<prefix>/pose`` (latched)
and ``<prefix>/tf``. The localizer runs on the worker after the estimator; a
thread of its own re-sends the latest ``map -> odom`` at ``nav.tf_rate`` Hz,
stamped the robot's latest time (its newest odometry or joint-state stamp)
plus ``nav.transform_tolerance`` (a re-send whose stamp would not be newer is
skipped: tf2 drops repeated stamps), and at once when the robot's clock comes
within half the tolerance of the newest stamp sent (odometry in a burst): it
reads the transform the worker last computed and the newest robot stamp the
Zenoh callbacks saw, and never waits for the worker (a busy worker delays the
transform's value, never its stamp).

Log: every rejection and note is logged too, the first of each key and
reason with its detail, then a count at most every ``wire.status.LOG_PERIOD``
seconds.

State file: ``wire.state`` (what it holds, how it is written); the daemon
saves it every ``daemon.state_period`` seconds and at SIGTERM/SIGINT, and
restores it at start.
"""

from __future__ import annotations

import collections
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
import zenoh

from estimator.config import Config
from estimator.core import poses
from estimator.core.events import DROPPED, Event, Reason
from estimator.core.interface import (
    DevicePose,
    Estimator,
    FloorSample,
    FootprintEstimate,
    InitialPose,
    JointSample,
    Localizer,
    NavTransform,
    NavUpdate,
    OdomSample,
)
from estimator.core.kinematics import RobotModel
from estimator.core.plain import to_plain
from estimator.core.samples import InputReport
from estimator.io import messages as msgs
from estimator.wire import ros
from estimator.wire import zenoh_io as zio
from estimator.wire.inputs import CLOCK_RESET, InputDecoder, StreamClocks, one_line
from estimator.wire.state import (
    StateFileError,
    default_state_file,
    move_aside,
    read_state,
    remove_stale_temporaries,
    write_state,
)
from estimator.wire.status import Counters, StatusSnapshot, build_status

log = logging.getLogger(__name__)

QUEUE_SIZE = 10000
CALIBRATION_PERIOD = 1.0  # s between /calibration messages when nothing changed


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


class Daemon:
    """The daemon's moving parts: subscribers, the worker thread, publishers, counters.

    Use ``run_daemon``; this class is its machinery.
    """

    def __init__(self, config: Config, estimator: Estimator, keys: zio.Keys, zsession: zenoh.Session,
                 state_file: Path | None, nav: Localizer | None = None) -> None:
        self.config = config
        self.estimator = estimator
        self.nav = nav
        self.keys = keys
        self.zsession = zsession
        self.state_file = state_file
        self.started = time.monotonic()
        self.queue: queue.Queue[_Input] = queue.Queue(maxsize=QUEUE_SIZE)
        self.counts = Counters(keys, ros.Profile(keys, config.ros).name)  # shared by callbacks, worker, main thread
        self._lock = self.counts.lock  # guards the counts and _pending_state
        self.state_saves = 0
        self.state_errors = 0
        self.restored = False
        self._pending_state: dict[str, Any] | None = None
        self._pending_nav: dict[str, Any] | None = None
        self._busy_since: float | None = None
        self._stop_worker = threading.Event()
        self._worker: threading.Thread | None = None
        self._rate_mark = (time.monotonic(), collections.Counter[str]())
        # Hold-back (daemon.hold_back > 0 and an estimator that can tell): device poses waiting, in
        # order, for the joint states of their corrected time.
        self.hold_back = max(0.0, float(config.daemon.hold_back))
        self._covered = getattr(estimator, "covered", None) if self.hold_back > 0 else None
        self._held: collections.deque[tuple[DevicePose, float]] = collections.deque()
        self.held_waited = 0  # held, then answered once their joint states came
        self.held_expired = 0  # answered after hold_back without them (the latest joints held)
        robot = getattr(estimator, "robot", None)
        robot_joints = frozenset(robot.joint_names) if isinstance(robot, RobotModel) else None
        self._decoder = InputDecoder(config.validation, robot_joints, config.nav.map_frame)  # on the Zenoh threads
        self._clocks = StreamClocks(config.validation)  # on the worker
        self.wire: ros.Wire | None = None  # the streams' keys under ros.profile, made in declare()
        self.footprint_pub: ros.Outlet | None = None
        self.calibration_pub: ros.Outlet | None = None
        self.status_pub: ros.Outlet | None = None
        # The navigation map's outputs. The re-send thread reads _resend (replaced in one assignment
        # by the worker) and _robot_latest (set by the odometry and joint callbacks), nothing else.
        self.tf_pub: ros.Outlet | None = None
        self.pose_pub: ros.Outlet | None = None
        self.input_keys = zio.INPUT_KEYS + (zio.NAV_INPUT_KEYS if nav is not None else ())
        self._resend: NavTransform | None = None
        self._robot_latest: float | None = None
        self._robot_lock = threading.Lock()  # two Zenoh callback threads set _robot_latest
        self._last_tf_stamp = -math.inf  # the newest stamp on <prefix>/tf (re-sends are never older)
        self._tf_lock = threading.Lock()  # orders the worker's and the re-send thread's TF puts
        self._stop_tf = threading.Event()
        self._tf_wake = threading.Event()  # set by the callbacks when a re-send is due before its period
        self._tf_ahead = 0.5 * float(config.nav.transform_tolerance)  # s: how close the robot may come to it
        self._tf_thread: threading.Thread | None = None
        self.tf_skipped = 0  # re-sends skipped: the robot's clock had not moved on

    # ---- setup / teardown

    def declare(self) -> None:
        """Publishers first (answers can go out as soon as inputs come in), then subscribers."""
        wire = self.wire = ros.Wire(self.zsession, self.keys, self.config.ros)
        self.footprint_pub = wire.publisher(zio.FOOTPRINT_POSE, express=True)
        self.calibration_pub = wire.publisher(zio.CALIBRATION)  # latched
        self.status_pub = wire.publisher(zio.STATUS)
        if self.nav is not None:
            self.tf_pub = wire.publisher(zio.TF, express=True)
            self.pose_pub = wire.publisher(zio.POSE)  # latched
        for kind in self.input_keys:
            wire.subscriber(kind, self._callback(kind))

    def start_worker(self) -> None:
        """Start the one thread that calls the estimator (and the TF re-send thread, with a navigation map)."""
        self._stop_worker.clear()
        self._worker = threading.Thread(target=self._work, name="slamcal-daemon-worker", daemon=True)
        self._worker.start()
        if self.nav is not None and self._tf_thread is None and self.config.nav.tf_rate > 0:
            resend = getattr(self.nav, "resend", None)
            if callable(resend) and self._resend is None:
                self._resend = resend()  # a restored map -> odom goes out as soon as the robot's clock runs
            self._stop_tf.clear()
            self._tf_thread = threading.Thread(target=self._tf_loop, name="slamcal-daemon-tf", daemon=True)
            self._tf_thread.start()

    def undeclare_inputs(self) -> None:
        """Stop receiving (first thing at shutdown)."""
        if self.wire is not None:
            self.wire.close_inputs()

    def stop_worker(self, timeout: float = 5.0) -> bool:
        """Stop the worker (and the TF re-send thread); True when it has ended (the estimator is then free to call)."""
        self._stop_tf.set()
        self._tf_wake.set()
        if self._tf_thread is not None:
            self._tf_thread.join(timeout)
            self._tf_thread = None
        self._stop_worker.set()
        if self._worker is not None:
            self._worker.join(timeout)
            return not self._worker.is_alive()
        return True

    def undeclare_outputs(self) -> None:
        """Stop publishing and leave the ROS graph (last thing before the session closes)."""
        if self.wire is not None:
            self.wire.close()

    # ---- Zenoh callbacks (Zenoh threads: decode, validate, enqueue; nothing more)

    def _callback(self, kind: str) -> Any:
        def on_sample(encoding: str, payload: bytes) -> None:
            t_recv = time.perf_counter()
            try:
                value, report = self._decoder.decode(kind, encoding, payload)
                self._accept(kind, value, report, t_recv)
            except Exception as exc:  # noqa: BLE001 - a callback must never raise into Zenoh
                line = self.counts.count_internal_error(kind, one_line(exc))
                if line is not None:
                    log.log(line[0], *line[1], exc_info=True)

        return on_sample

    def _accept(self, kind: str, value: Any, report: InputReport, t_recv: float) -> None:
        if self.nav is not None and value is not None and kind in (zio.ODOM, zio.JOINT_STATES):
            self._robot_time(float(value.stamp))  # here, not on the worker: re-sends never lag a busy worker
        queued = False
        if value is not None:
            try:
                self.queue.put_nowait(_Input(kind, value, t_recv))
                queued = True
            except queue.Full:
                report.add(kind, math.nan, Reason.QUEUE_FULL, "the worker fell behind")
        for level, line in self.counts.count_input(kind, report, queued):
            log.log(level, *line)

    def _count_event(self, kind: str, reason: str, rejected: bool, detail: str) -> None:
        """Count one rejection or note of the worker (order, gaps, jumps) and log it when due."""
        line = self.counts.count_event(kind, reason, rejected, detail)
        if line is not None:
            log.log(line[0], *line[1])

    # ---- the worker thread (the only caller of the estimator)

    def _call(self, name: str, fn: Any, *args: Any) -> Any:
        self._busy_since = time.perf_counter()
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - the estimator must not take the daemon down
            n = self.counts.count_estimator_error(name, f"{name}: {one_line(exc)}")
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
                    nav_health = self._nav_call("health", self.nav.health) if self.nav is not None else None
                    with self._lock:
                        self.counts.health = health if isinstance(health, dict) else {"state": "failed"}
                        if self.nav is not None:
                            self.counts.nav = nav_health if isinstance(nav_health, dict) else {"tracking": "failed"}
                    if self.nav is not None:
                        self._publish_nav(self._nav_call("tick", self.nav.tick, now))
                    next_health = now + min(0.25, period.status_period / 2)
                if publish_calibration or now >= next_calibration:
                    self._publish_calibration()
                    next_calibration = now + CALIBRATION_PERIOD
                if now >= next_state and self.state_file is not None:
                    state = self._call("state", self.estimator.state)
                    if isinstance(state, dict):
                        nav_state = self._nav_call("state", self.nav.state) if self.nav is not None else None
                        with self._lock:
                            self._pending_state = state
                            self._pending_nav = nav_state if isinstance(nav_state, dict) else None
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
        event, detail = self._clocks.check(kind, v)
        if event in DROPPED:
            self._count_event(kind, event, True, detail)
            return False
        if event != Event.OK:
            self._count_event(kind, event, False, detail)
        with self._lock:
            self.counts.accepted[kind] += 1
        est = self.estimator
        nav = self.nav
        if kind == zio.DEVICE_POSE:
            pose = DevicePose(v.stamp, v.frame_id, poses.matrix_from_tq(v.translation, v.quat_xyzw), event, v.stamp_ns)
            if self._covered is not None and (self._held or not self._call("covered", self._covered, v.stamp)):
                self._held.append((pose, item.t_recv))  # answered by _release_held, in order
                return False
            return self._answer(pose, item.t_recv)
        elif kind == zio.JOINT_STATES:
            self._call("on_joints", est.on_joints, JointSample(v.stamp, v.names, v.positions, event, v.stamp_ns))
            if nav is not None:
                self._publish_nav(self._nav_call("on_robot_time", nav.on_robot_time, v.stamp))
        elif kind == zio.ODOM:
            odom = OdomSample(v.stamp, v.frame_id, v.child_frame_id, poses.matrix_from_tq(v.translation, v.quat_xyzw),
                              event, v.stamp_ns)
            self._call("on_odom", est.on_odom, odom)
            if nav is not None:
                self._publish_nav(self._nav_call("on_odom", nav.on_odom, odom))
        elif kind == zio.FLOOR:
            floor = FloorSample(time.time(), v.coef)
            if nav is None or self._nav_call("on_floor", nav.on_floor, floor) is not False:
                self._call("on_floor", est.on_floor, floor)
        elif kind == zio.INITIALPOSE and nav is not None:
            pose_value, cov = v
            initial = InitialPose(pose_value.stamp, pose_value.frame_id,
                                  poses.matrix_from_tq(pose_value.translation, pose_value.quat_xyzw), cov)
            result = self._nav_call("on_initial_pose", nav.on_initial_pose, initial)
            if result is not None:
                update, notes = result
                for reason, detail in notes:
                    self._count_event(kind, reason, False, detail)
                self._publish_nav(update)
        return False

    # ---- the navigation map (worker thread)

    def _nav_call(self, name: str, fn: Any, *args: Any) -> Any:
        """A localizer call, guarded like an estimator call (counted under ``nav.<name>``)."""
        return self._call(f"nav.{name}", fn, *args)

    def _robot_time(self, stamp: float) -> None:
        """The robot's latest time: its newest odometry or joint-state stamp as it arrives (Zenoh threads).

        A stamp more than ``wire.inputs.CLOCK_RESET`` s back is a robot clock that restarted: it starts over.
        """
        with self._robot_lock:
            latest = self._robot_latest
            if latest is None or stamp > latest:
                self._robot_latest = stamp
            elif stamp < latest - CLOCK_RESET:
                self._robot_latest = stamp
                with self._tf_lock:
                    self._last_tf_stamp = -math.inf
        if stamp + self._tf_ahead > self._last_tf_stamp and self._resend is not None:
            self._tf_wake.set()  # the robot's clock closes in on the newest map -> odom: re-send now

    def _publish_nav(self, update: NavUpdate | None) -> None:
        """Publish what a localizer call asked for: ``/pose``, ``/tf``; tell the estimator of a new map."""
        if update is None or not isinstance(update, NavUpdate):
            return
        if update.map_segment is not None:
            hook = getattr(self.estimator, "on_map_segment", None)
            if callable(hook):
                self._call("on_map_segment", hook, update.map_segment)
        for floor in update.floors:
            self._call("on_floor", self.estimator.on_floor, floor)
        try:
            if update.pose is not None:
                p = update.pose
                t, q = poses.tq_from_matrix(np.asarray(p.map_T_footprint, dtype=float))
                cov = np.asarray(p.covariance_ros, dtype=float).reshape(6, 6)
                if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q)) and np.all(np.isfinite(cov))):
                    raise ValueError("pose or its covariance not finite")
                assert self.pose_pub is not None
                self.pose_pub.put(msgs.encode_pose_with_covariance(p.stamp, p.frame_id, t, q, cov))
                with self._lock:
                    self.counts.outputs[zio.POSE] += 1
            if update.transforms:
                self._put_tf(update.transforms)
        except Exception as exc:  # noqa: BLE001 - a bad answer is the localizer's error
            self.counts.count_estimator_error("nav", f"nav: bad answer: {one_line(exc)}")
        if update.resend is not None:
            self._resend = update.resend

    def _put_tf(self, transforms: tuple[NavTransform, ...] | list[NavTransform]) -> None:
        items = []
        for tr in transforms:
            T = np.asarray(tr.parent_T_child, dtype=float)
            if not (np.all(np.isfinite(T)) and math.isfinite(tr.stamp)):
                raise ValueError(f"{tr.parent} -> {tr.child} not finite")
            t, q = poses.tq_from_matrix(T)
            items.append((tr.stamp, tr.parent, tr.child, t, q))
        payload = msgs.encode_tf_message(items)
        with self._tf_lock:
            self.tf_pub.put(payload)
            self._last_tf_stamp = max(self._last_tf_stamp, max(tr.stamp for tr in transforms))
        with self._lock:
            self.counts.outputs[zio.TF] += 1

    def _tf_loop(self) -> None:
        """Re-send the latest map -> odom at ``nav.tf_rate``, stamped the robot's latest time plus the tolerance."""
        period = 1.0 / self.config.nav.tf_rate
        tolerance = float(self.config.nav.transform_tolerance)
        next_t = time.monotonic()
        while not self._stop_tf.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (a stalled process): no burst of re-sends
                next_t = time.monotonic() + period
                delay = period
            if self._tf_wake.wait(max(delay, 0.0)):
                self._tf_wake.clear()
                next_t = time.monotonic()  # the period runs from this re-send
            if self._stop_tf.is_set():
                break
            resend, latest = self._resend, self._robot_latest
            if resend is None or latest is None:
                continue
            stamp = latest + tolerance
            try:
                T = np.asarray(resend.parent_T_child, dtype=float)
                t, q = poses.tq_from_matrix(T)
                payload = msgs.encode_tf_message([(stamp, resend.parent, resend.child, t, q)])
                with self._tf_lock:
                    if stamp <= self._last_tf_stamp:
                        self.tf_skipped += 1
                        continue
                    self.tf_pub.put(payload)
                    self._last_tf_stamp = stamp
                with self._lock:
                    self.counts.outputs[zio.TF] += 1
            except Exception:  # noqa: BLE001 - the re-send thread must survive anything
                log.exception("TF re-send failed")

    def _answer(self, pose: DevicePose, t_recv: float) -> bool:
        answer = self._call("on_device_pose", self.estimator.on_device_pose, pose)
        if answer is None:
            return False
        changed = self._publish_footprint(answer, t_recv, pose)
        if self.nav is not None:  # after the footprint went out: its latency is not the map's
            self._publish_nav(self._nav_call("on_footprint", self.nav.on_footprint, answer, pose.event))
        return changed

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

    def _publish_footprint(self, answer: FootprintEstimate, t_recv: float, pose: DevicePose) -> bool:
        try:
            map_T_footprint = np.asarray(answer.map_T_footprint, dtype=float)
            cov = np.asarray(answer.covariance_ros, dtype=float).reshape(6, 6)
            if not (np.isfinite(map_T_footprint).all() and np.isfinite(cov).all()):
                raise ValueError("map_T_footprint or its covariance not finite")
            t, q = poses.tq_from_matrix(map_T_footprint)
            stamp_ns = answer.stamp_ns
            if stamp_ns is None and answer.stamp == pose.stamp:
                stamp_ns = pose.stamp_ns  # the answer to this pose: its exact stamp
            payload = msgs.encode_pose_with_covariance(answer.stamp, answer.frame_id, t, q, cov, stamp_ns=stamp_ns)
        except Exception as exc:  # noqa: BLE001 - a bad answer is the estimator's error
            self.counts.count_estimator_error("on_device_pose", f"on_device_pose: bad answer: {exc}")
            return False
        assert self.footprint_pub is not None
        self.footprint_pub.put(payload)
        latency = time.perf_counter() - t_recv
        with self._lock:
            self.counts.outputs[zio.FOOTPRINT_POSE] += 1
            self.counts.latencies.append(latency)
            self.counts.last_footprint_stamp = answer.stamp
        return bool(answer.calibration_changed)

    def _publish_calibration(self) -> None:
        cal = self._call("calibration", self.estimator.calibration)
        if cal is None:
            return
        try:
            mount_T_device = np.asarray(cal.mount_T_device, dtype=float)
            cov = np.asarray(cal.covariance_ros, dtype=float).reshape(6, 6)
            if not (np.all(np.isfinite(mount_T_device)) and np.all(np.isfinite(cov))):
                raise ValueError("X or its covariance not finite")  # the status' last_error: keep the words
            t, q = poses.to_tq(mount_T_device)
            payload = msgs.encode_pose_with_covariance(cal.stamp, cal.mount_frame, t, q, cov)
            attachment = (None if cal.timing is None
                          else json.dumps(to_plain(cal.timing, nonfinite_as_none=True)).encode())
        except Exception as exc:  # noqa: BLE001
            self.counts.count_estimator_error("calibration", f"calibration: bad answer: {exc}")
            return
        assert self.calibration_pub is not None
        self.calibration_pub.put(payload, attachment)
        with self._lock:
            self.counts.calibration = cal
            self.counts.outputs[zio.CALIBRATION] += 1

    # ---- main thread: status and state

    def status(self) -> dict[str, Any]:
        """The status message (its fields: ``wire.status``)."""
        now = time.monotonic()
        counts = self.counts.snapshot()
        busy = self._busy_since
        mark_time, mark_counts = self._rate_mark
        self._rate_mark = (now, counts["received"])
        return build_status(StatusSnapshot(
            stamp=time.time(),
            uptime_s=now - self.started,
            prefix=self.keys.prefix,
            estimator=type(self.estimator).__name__,
            input_keys=self.input_keys,
            rate_interval_s=now - mark_time,
            received_before=mark_counts,
            queue_depth=self.queue.qsize(),
            busy_s=0.0 if busy is None else time.perf_counter() - busy,
            hold_back={"seconds": self.hold_back, "held": len(self._held), "waited": self.held_waited,
                       "expired": self.held_expired},
            state_file=None if self.state_file is None else str(self.state_file),
            state_saves=self.state_saves,
            state_errors=self.state_errors,
            restored=self.restored,
            **counts,
        ))

    def publish_status(self) -> dict[str, Any]:
        """Publish one status message (and return it)."""
        with self._lock:
            self.counts.outputs[zio.STATUS] += 1
        status = self.status()
        assert self.wire is not None and self.status_pub is not None
        self.status_pub.put(self.wire.encode_status(json.dumps(status, separators=(",", ":"))))
        return status

    def take_pending_state(self) -> tuple[dict[str, Any], dict[str, Any] | None] | None:
        """The worker's latest (estimator ``state()``, navigation map ``state()``) not yet written, if any."""
        with self._lock:
            state, self._pending_state = self._pending_state, None
            nav, self._pending_nav = self._pending_nav, None
        return None if state is None else (state, nav)

    def save_state(self, state: dict[str, Any], nav: dict[str, Any] | None = None) -> bool:
        """Write the state file atomically (``wire.state``); False (logged, counted) on failure."""
        if self.state_file is None:
            return False
        try:
            write_state(self.state_file, state, prefix=self.keys.prefix, estimator=type(self.estimator).__name__,
                        nav=nav)
        except StateFileError as exc:
            self.state_errors += 1
            log.error("state file %s: cannot write: %s", self.state_file, exc)
            return False
        self.state_saves += 1
        return True

    def restore_state(self) -> bool:
        """Restore from the state file if there is one; True when restored."""
        path = self.state_file
        if path is None:
            return False
        for tmp in remove_stale_temporaries(path):
            log.info("removed %s, left by a daemon that was killed while saving", tmp)
        if not path.exists():
            return False
        try:
            doc = read_state(path)
        except StateFileError as exc:
            aside = move_aside(path)
            log.error("state file %s unreadable (%s): moved to %s, starting fresh", path, exc, aside)
            return False
        state = doc["state"]
        nav_state = doc.get("nav")
        if self.nav is not None and isinstance(nav_state, dict):
            try:
                self.nav.restore(nav_state)
                log.info("state file %s: the navigation map restored", path)
            except Exception as exc:  # noqa: BLE001 - a stale state must not stop the daemon
                log.warning("state file %s: the navigation map refused it (%s): starting without", path, exc)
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

    def watch_worker(self) -> None:
        """Restart the worker if it ever died (it should not)."""
        if self._worker is not None and not self._worker.is_alive() and not self._stop_worker.is_set():
            log.error("daemon worker ended unexpectedly: restarting it")
            self.counts.count_estimator_error("worker")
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
    nav: Localizer | None = None,
) -> DaemonReport:
    """Run the daemon until ``stop_event`` is set (tests run it in a thread).

    Args:
        config: the slamcal config (robot, daemon, zenoh, validation, noise).
        estimator: the estimator to drive (``wire.run.make_estimator`` builds one by name).
        prefix: key prefix (default ``config.daemon.prefix``).
        connect: Zenoh endpoints to connect to, added to the config's (unused with ``zsession``).
        listen: Zenoh endpoints to listen on, added to the config's (unused with ``zsession``).
        state_file: where the state is saved and restored (default
            ``default_state_file``); pass ``""`` for no state file.
        stop_event: set it to stop (the state is saved first).
        ready: set once subscribed (inputs are being received).
        zsession: an open Zenoh session to use (not closed at the end).
        nav: the navigation map (``<prefix>/tf``, ``/pose``, ``/initialpose``); None: none
            (``wire.run.make_localizer`` builds slamcal's).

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
        return _serve(config, estimator, keys, path, connect, listen, stop_event, ready, zsession, nav)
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
           zsession: zenoh.Session | None, nav: Localizer | None = None) -> DaemonReport:
    own_session = zsession is None
    zs = zsession if zsession is not None else zio.open_session(config.zenoh, connect, listen)
    daemon = Daemon(config, estimator, keys, zs, path, nav)
    report = DaemonReport(state_file=path)
    try:
        daemon.restore_state()
        daemon.declare()
        daemon.start_worker()
        if config.ros.profile == ros.SLAMCAL:
            log.info("slamcal daemon up on %s/** (%s)", keys.prefix, type(estimator).__name__)
        else:
            log.info("slamcal daemon up: ROS 2 profile %s, node %s, domain %d (%s)", config.ros.profile,
                     ros.fully_qualified(config.ros.namespace, ros.NODE), config.ros.domain_id,
                     type(estimator).__name__)
        if ready is not None:
            ready.set()
        period = config.daemon
        next_status = time.monotonic() + period.status_period
        while not stop_event.wait(min(0.05, period.status_period)):
            daemon.watch_worker()
            pending = daemon.take_pending_state()
            if pending is not None:
                daemon.save_state(*pending)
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
                nav_state = daemon._nav_call("state", nav.state) if nav is not None else None
                daemon.save_state(state, nav_state if isinstance(nav_state, dict) else None)
        else:
            log.error("daemon worker did not stop in time: the state file keeps its last save")
        try:
            report.last_status = daemon.publish_status()
        except Exception:  # noqa: BLE001
            log.exception("final status failed")
        daemon.undeclare_outputs()
        if own_session:
            zio.close_quietly(zs)
    report.outputs = dict(daemon.counts.outputs)
    report.inputs = report.last_status.get("inputs", {})
    report.rejected = report.last_status.get("rejected", {})
    report.estimator_errors = dict(daemon.counts.estimator_errors)
    report.state_saves = daemon.state_saves
    report.restored = daemon.restored
    return report


__all__ = ["Daemon", "DaemonReport", "run_daemon"]
