"""What the dashboard knows of each robot: the samples it hears on Zenoh, turned into views for a page.

``slamcal dashboard`` subscribes (nothing more) under a prefix pattern
(``fleet/*``: one robot per ``fleet/<name>``; ``**``: any prefix) to the keys
each daemon publishes and to its inputs, and keeps, per robot prefix:

- the footprint: its latest pose with covariance and a decimated
  trajectory, projected onto the floor for a top-down view (below);
- the planar pose in the navigation map (``<prefix>/pose``) when the daemon
  publishes one, and then that is what the map view shows, on the occupancy
  grid (``<prefix>/map``) when there is one;
- the device's latest pose (``<prefix>/device/pose``);
- X (``<prefix>/calibration``) with its std and the timing JSON of its
  attachment, and the drift: X's change since the first calibration heard,
  translation in mount axes and rotation as ``Log(R R0^T)`` (the perturbation
  of the interface reference), with the std at each time (a point at most
  every ``DRIFT_STEP_S`` s of wall-clock time, as heard);
- the last status JSON (``<prefix>/status``) and when it came (daemon
  restarts show as ``uptime_s`` going back);
- per input stream (when the dashboard hears the inputs: it is connected to
  their publishers, or through a router): arrivals, the last header stamp
  and how long ago it came;
- the last capture guidance JSON (``<prefix>/capture``).

Top-down view. The footprint is in the device's map, which may be y-up (a
HoloLens): positions are projected onto the floor plane, whose normal ``n``
comes from the ``<prefix>/floor`` stream, else the status' ``health.floor``,
else z-up. The view's axes are ``e1`` (the map axis x, or z when x is along
``n``, made orthogonal to ``n``) and ``e2 = n x e1``: a right-handed view from
above. The heading is the footprint's x axis in that view, the covariance
ellipse ``E^T C E`` (``E = [e1 e2]``, ``C`` the position block, map axes) and
the heading's sigma that of the rotation about ``n``. The navigation pose
(``<prefix>/pose``) is planar already: its x, y and yaw are used as they are.

The Zenoh callbacks only keep the latest sample of each robot and kind and
count arrivals (no decoding on Zenoh's threads: the dashboard drains its link
at once and never backs up a daemon); ``Fleet.process``, called by the
readers (the web server's push loop, every ``dashboard.PUSH_PERIOD`` s),
decodes and takes them in. Every method takes the one lock.
"""

from __future__ import annotations

import base64
import collections
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.core.plain import to_plain
from estimator.io import messages as msgs

# Keys relative to a robot's prefix that the dashboard subscribes to, longest suffix first (a key is
# classified by the longest of these it ends with, so that `<p>/footprint/pose` is not the `pose` of a
# robot `<p>/footprint`).
FOOTPRINT = "footprint/pose"
DEVICE = "device/pose"
POSE = "pose"
CALIBRATION = "calibration"
STATUS = "status"
MAP = "map"
CAPTURE = "capture"
JOINTS = "joint_states"
ODOM = "odom"
FLOOR = "floor"
KINDS = (FOOTPRINT, DEVICE, JOINTS, CALIBRATION, CAPTURE, STATUS, ODOM, FLOOR, POSE, MAP)
INPUTS = (DEVICE, JOINTS, ODOM, FLOOR)  # the daemon's inputs, in the status' order
CDR_TYPES = {
    FOOTPRINT: msgs.POSE_WITH_COVARIANCE,
    POSE: msgs.POSE_WITH_COVARIANCE,
    CALIBRATION: msgs.POSE_WITH_COVARIANCE,
    DEVICE: msgs.POSE_STAMPED,
    JOINTS: msgs.JOINT_STATE,
    ODOM: msgs.ODOMETRY,
    FLOOR: msgs.PLANE,
    MAP: msgs.OCCUPANCY_GRID,
}

TRACK_MAX = 5000  # trajectory points kept per robot
TRACK_STEP_M = 0.01  # a new trajectory point after this much motion [m] ...
TRACK_STEP_RAD = math.radians(2.0)  # ... or this much turning [rad] ...
TRACK_STEP_S = 1.0  # ... or this long [s, device stamps]
DRIFT_MAX = 3600  # drift points kept per robot
DRIFT_STEP_S = 0.5  # s (wall clock, as heard) between drift points
OFFLINE_MIN_S = 2.0  # a robot is offline when its last status is older than this, or than 3 status periods
BASIS_RESET_RAD = math.radians(1.0)  # a floor normal turned this much re-projects the trajectory
STD_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")
DETERMINED = (0.02, 0.02)  # m, rad: a parameter known better than this is determined (calib.yaml's rule)
CHI2_95_2D = 5.991  # the 95 % ellipse of a 2-D Gaussian: Mahalanobis distance squared
MAX_ROBOTS = 1000  # prefixes kept; samples of more are ignored (counted)
MAX_GRID_CELLS = 16_000_000  # a larger occupancy grid is not shown (counted as undecodable)


def split_key(key: str) -> tuple[str, str] | None:
    """(robot prefix, kind) of a full key, by the longest known suffix; None when it ends in none."""
    for kind in sorted(KINDS, key=len, reverse=True):
        if key.endswith("/" + kind) and len(key) > len(kind) + 1:
            return key[: -len(kind) - 1], kind
    return None


def floor_basis(normal: Any) -> np.ndarray:
    """(3, 3) rows ``e1, e2, n``: the top-down view's axes for a floor normal in map axes."""
    n = np.asarray(normal, dtype=float)[:3]
    norm = float(np.linalg.norm(n))
    if not math.isfinite(norm) or norm < 1e-9:
        n = np.array([0.0, 0.0, 1.0])
    else:
        n = n / norm
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = a - (a @ n) * n
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1), n])


def _yaw_of(quat_xyzw: np.ndarray) -> float:
    x, y, z, w = (float(v) for v in quat_xyzw)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _finite(*values: Any) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in values)


def _round(v: float, digits: int = 6) -> float | None:
    return round(float(v), digits) if math.isfinite(v) else None


def project_pose(translation: Any, quat_xyzw: Any, covariance_ros: Any, basis: np.ndarray) -> dict[str, Any]:
    """A 3-D pose in map (ROS covariance, map axes) seen from above: x, y, heading, the 2x2 covariance."""
    p = np.asarray(translation, dtype=float)
    R = Rotation.from_quat(np.asarray(quat_xyzw, dtype=float)).as_matrix()
    C = np.asarray(covariance_ros, dtype=float).reshape(6, 6)
    E = basis[:2].T  # (3, 2)
    n = basis[2]
    heading = R[:, 0]
    cov2 = E.T @ C[:3, :3] @ E
    var_yaw = float(n @ C[3:, 3:] @ n)
    return {
        "x": float(p @ basis[0]), "y": float(p @ basis[1]),
        "yaw": math.atan2(float(heading @ basis[1]), float(heading @ basis[0])),
        "height": float(p @ n),
        "cov": [[float(cov2[0, 0]), float(cov2[0, 1])], [float(cov2[1, 0]), float(cov2[1, 1])]],
        "sigma_yaw": math.sqrt(max(var_yaw, 0.0)),
    }


def planar_pose(translation: Any, quat_xyzw: Any, covariance_ros: Any) -> dict[str, Any]:
    """A planar pose in the navigation map (z up): x, y, yaw and their covariance, as they are."""
    p = np.asarray(translation, dtype=float)
    C = np.asarray(covariance_ros, dtype=float).reshape(6, 6)
    return {
        "x": float(p[0]), "y": float(p[1]), "yaw": _yaw_of(np.asarray(quat_xyzw, dtype=float)), "height": float(p[2]),
        "cov": [[float(C[0, 0]), float(C[0, 1])], [float(C[1, 0]), float(C[1, 1])]],
        "sigma_yaw": math.sqrt(max(float(C[5, 5]), 0.0)),
    }


def ellipse(cov: list[list[float]], chi2: float = CHI2_95_2D) -> dict[str, float] | None:
    """Semi-axes [m] and the angle of the major one [rad] of a 2x2 covariance's ellipse (95 % by default)."""
    c = np.asarray(cov, dtype=float)
    if not np.all(np.isfinite(c)):
        return None
    vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
    vals = np.clip(vals, 0.0, None)
    return {"a": math.sqrt(chi2 * vals[1]), "b": math.sqrt(chi2 * vals[0]),
            "angle": math.atan2(vecs[1, 1], vecs[0, 1])}


@dataclass
class Stream:
    """One input stream as the dashboard hears it."""

    count: int = 0
    arrived: float | None = None  # time.time() of the last arrival
    stamp: float | None = None  # the header stamp of the last arrival [s] (of a device pose with finite values)


@dataclass
class Robot:
    """Everything the dashboard keeps of one robot prefix (read and change it with the fleet's lock held)."""

    prefix: str
    first_seen: float
    version: int = 0
    last_seen: float = 0.0
    seen: dict[str, float] = field(default_factory=dict)  # kind -> time.time() of its last sample
    status: dict[str, Any] | None = None
    status_version: int = 0  # bumped with each status taken in
    status_at: float | None = None
    status_periods: collections.deque = field(default_factory=lambda: collections.deque(maxlen=10))
    restarts: int = 0
    restarted_at: float | None = None
    footprint: dict[str, Any] | None = None  # the latest, 3-D: stamp, frame, t, q, cov
    nav_pose: dict[str, Any] | None = None
    device: dict[str, Any] | None = None
    floor: list[float] | None = None
    floor_source: str = "default (z up)"
    basis: np.ndarray = field(default_factory=lambda: floor_basis([0.0, 0.0, 1.0]))
    track: collections.deque = field(default_factory=lambda: collections.deque(maxlen=TRACK_MAX))
    track_source: str | None = None
    track_epoch: int = 0
    track_next: int = 0  # id of the next trajectory point
    calibration: dict[str, Any] | None = None
    calibration_first: dict[str, Any] | None = None
    drift: collections.deque = field(default_factory=lambda: collections.deque(maxlen=DRIFT_MAX))
    drift_next: int = 0
    grid: dict[str, Any] | None = None
    grid_version: int = 0
    capture: dict[str, Any] | None = None
    capture_at: float | None = None
    streams: dict[str, Stream] = field(default_factory=lambda: {k: Stream() for k in INPUTS})
    errors: collections.Counter = field(default_factory=collections.Counter)  # kind -> undecodable samples
    last_error: str | None = None


class Fleet:
    """The robots heard under a prefix pattern; fed by Zenoh callbacks, read by the web server.

    Args:
        clock: wall-clock time [s] (tests pass their own).
    """

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self.clock = clock
        self.lock = threading.Lock()
        self.robots: dict[str, Robot] = {}
        self.version = 0  # bumped when a robot appears
        self.samples = 0
        self.ignored = 0  # samples whose key names no robot kind
        self._splits: dict[str, tuple[str, str]] = {}  # key -> (prefix, kind), ("", "") for none
        self._pending: dict[tuple[str, str], tuple[bytes, bytes | None, float]] = {}
        self._arrivals: collections.Counter[tuple[str, str]] = collections.Counter()
        self._process_lock = threading.Lock()

    # ------------------------------------------------------------------ input (Zenoh threads)

    def on_sample(self, key: str, payload: bytes, attachment: bytes | None = None,
                  expected_kind: str | None = None) -> bool:
        """One sample heard on Zenoh: kept as it came, for ``process``; False when it is not one of a robot's keys.

        ``expected_kind``: the kind the subscriber that heard it listens to;
        a key that classifies as another kind (``<p>/footprint/pose`` heard
        by a ``**/pose`` subscriber) is left to that kind's subscriber.
        Nothing is decoded here (Zenoh's thread goes back to the link at once):
        per robot and kind, the latest sample waits for ``process``, and the
        arrivals are counted.
        """
        split = self._splits.get(key)
        if split is None:
            split = split_key(key) or ("", "")
            if len(self._splits) < 100_000:
                self._splits[key] = split
        if not split[1] or (expected_kind is not None and split[1] != expected_kind):
            with self.lock:
                self.ignored += 1
            return False
        if split[0] not in self.robots and len(self.robots) >= MAX_ROBOTS:
            with self.lock:
                self.ignored += 1
            return False
        now = self.clock()
        with self.lock:
            self.samples += 1
            self._pending[split] = (payload, attachment, now)
            self._arrivals[split] += 1
        return True

    def process(self) -> None:
        """Decode and take in the samples heard since the last call (the latest of each robot and kind).

        The readers below call it first; the web server's push loop runs every
        ``dashboard.PUSH_PERIOD`` s, so a stream is sampled at that rate (the
        trajectory too), and its arrivals are all counted. Undecodable samples
        are counted on the robot, never raised.
        """
        with self._process_lock:
            with self.lock:
                pending, self._pending = self._pending, {}
                arrivals = dict(self._arrivals)
            for (prefix, kind), (payload, attachment, at) in pending.items():
                try:
                    value = self._decode(kind, payload, attachment)
                    error = None
                except Exception as exc:  # noqa: BLE001 - a bad sample is counted, never raised
                    value, error = None, f"{kind}: {type(exc).__name__}: {str(exc)[:160]}"
                with self.lock:
                    robot = self._robot(prefix, at)
                    robot.last_seen = max(robot.last_seen, at)
                    robot.seen[kind] = at
                    if kind in robot.streams:
                        robot.streams[kind].count = arrivals.get((prefix, kind), 0)
                        robot.streams[kind].arrived = at
                    if error is not None:
                        robot.errors[kind] += 1
                        robot.last_error = error
                    else:
                        getattr(self, "_on_" + kind.replace("/", "_"))(robot, value, at)
                    robot.version += 1

    def _robot(self, prefix: str, now: float) -> Robot:
        robot = self.robots.get(prefix)
        if robot is None:
            robot = self.robots[prefix] = Robot(prefix, first_seen=now, last_seen=now)
            self.version += 1
        return robot

    @staticmethod
    def _decode(kind: str, payload: bytes, attachment: bytes | None) -> Any:
        """The sample's value, outside the lock: a message, a JSON document, or (message, attachment JSON)."""
        if kind in (STATUS, CAPTURE):
            doc = json.loads(payload.decode("utf-8"))
            if not isinstance(doc, dict):
                raise ValueError(f"expected a JSON object, got {type(doc).__name__}")
            return doc
        msg = msgs.deserialize(payload, CDR_TYPES[kind])
        if kind == CALIBRATION:
            timing = None
            if attachment:
                try:
                    timing = to_plain(json.loads(attachment.decode("utf-8")), nonfinite_as_none=True)
                except (UnicodeDecodeError, json.JSONDecodeError):
                    timing = None
            return msg, timing
        if kind == MAP:
            return _grid_of(msg)
        return msg

    # ------------------------------------------------------------------ per kind (lock held)

    def _on_status(self, robot: Robot, doc: dict[str, Any], now: float) -> None:
        old = robot.status
        if old is not None:
            up_old, up_new = old.get("uptime_s"), doc.get("uptime_s")
            if isinstance(up_old, (int, float)) and isinstance(up_new, (int, float)) and up_new < up_old:
                robot.restarts += 1
                robot.restarted_at = now
            if robot.status_at is not None:
                robot.status_periods.append(now - robot.status_at)
        robot.status = to_plain(doc, nonfinite_as_none=True)
        robot.status_version += 1
        robot.status_at = now
        floor = (doc.get("health") or {}).get("floor") if isinstance(doc.get("health"), dict) else None
        if robot.floor_source != "floor stream" and isinstance(floor, (list, tuple)) and len(floor) >= 3:
            self._set_floor(robot, floor, "status health.floor")

    def _on_floor(self, robot: Robot, msg: Any, now: float) -> None:
        self._stream(robot, FLOOR, None, now)
        self._set_floor(robot, list(msgs.plane_from_msg(msg).coef), "floor stream")

    def _set_floor(self, robot: Robot, coef: list[float], source: str) -> None:
        if not _finite(coef[:3]) or np.linalg.norm(np.asarray(coef[:3], dtype=float)) < 1e-9:
            return
        robot.floor = [float(v) for v in coef]
        robot.floor_source = source
        basis = floor_basis(coef[:3])
        if float(basis[2] @ robot.basis[2]) < math.cos(BASIS_RESET_RAD):
            robot.basis = basis
            if robot.track_source == FOOTPRINT:
                self._reproject(robot)

    def _reproject(self, robot: Robot) -> None:
        """The footprint trajectory in the current basis (a new epoch: clients take it whole)."""
        kept = list(robot.track)
        robot.track.clear()
        robot.track_epoch += 1
        for point in kept:
            p = np.asarray(point["p"], dtype=float)
            x, y = float(p @ robot.basis[0]), float(p @ robot.basis[1])
            h = np.asarray(point["h"], dtype=float)
            robot.track.append({**point, "x": x, "y": y,
                                "yaw": math.atan2(float(h @ robot.basis[1]), float(h @ robot.basis[0]))})

    def _on_footprint_pose(self, robot: Robot, msg: Any, now: float) -> None:
        v = msgs.pose_from_msg(msg)
        cov = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
        if not _finite(v.translation, v.quat_xyzw) or np.linalg.norm(v.quat_xyzw) < 1e-9:
            robot.errors[FOOTPRINT] += 1
            robot.last_error = "footprint/pose: not finite"
            return
        robot.footprint = {"stamp": v.stamp, "frame": v.frame_id, "t": v.translation, "q": v.quat_xyzw, "cov": cov}
        if robot.nav_pose is None:
            self._track(robot, FOOTPRINT, v.stamp, v.translation, v.quat_xyzw)

    def _on_pose(self, robot: Robot, msg: Any, now: float) -> None:
        v = msgs.pose_from_msg(msg)
        cov = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
        if not _finite(v.translation, v.quat_xyzw) or np.linalg.norm(v.quat_xyzw) < 1e-9:
            robot.errors[POSE] += 1
            robot.last_error = "pose: not finite"
            return
        robot.nav_pose = {"stamp": v.stamp, "frame": v.frame_id, "t": v.translation, "q": v.quat_xyzw, "cov": cov}
        self._track(robot, POSE, v.stamp, v.translation, v.quat_xyzw)

    def _track(self, robot: Robot, source: str, stamp: float, t: np.ndarray, q: np.ndarray) -> None:
        if robot.track_source != source:  # the navigation pose takes over from the footprint: a new trajectory
            robot.track.clear()
            robot.track_source = source
            robot.track_epoch += 1
        if source == POSE:
            x, y, yaw = float(t[0]), float(t[1]), _yaw_of(q)
            h = [math.cos(yaw), math.sin(yaw), 0.0]
        else:
            h = Rotation.from_quat(q).as_matrix()[:, 0]
            x, y = float(t @ robot.basis[0]), float(t @ robot.basis[1])
            yaw = math.atan2(float(h @ robot.basis[1]), float(h @ robot.basis[0]))
        if robot.track:
            last = robot.track[-1]
            turn = abs(math.remainder(yaw - last["yaw"], math.tau))
            if (math.hypot(x - last["x"], y - last["y"]) < TRACK_STEP_M and turn < TRACK_STEP_RAD
                    and 0.0 <= stamp - last["stamp"] < TRACK_STEP_S):
                return
        robot.track.append({"id": robot.track_next, "stamp": float(stamp), "x": x, "y": y, "yaw": yaw,
                            "p": [float(v) for v in t], "h": [float(v) for v in h]})
        robot.track_next += 1

    def _on_device_pose(self, robot: Robot, msg: Any, now: float) -> None:
        v = msgs.pose_from_msg(msg)
        good = _finite(v.translation, v.quat_xyzw) and np.linalg.norm(v.quat_xyzw) > 1e-9
        self._stream(robot, DEVICE, v.stamp if good else None, now)  # the daemon rejects it: its stamp neither
        if good:
            robot.device = {"stamp": v.stamp, "frame": v.frame_id, "t": v.translation, "q": v.quat_xyzw}

    def _on_joint_states(self, robot: Robot, msg: Any, now: float) -> None:
        self._stream(robot, JOINTS, msgs.seconds_of(msg.header.stamp), now)

    def _on_odom(self, robot: Robot, msg: Any, now: float) -> None:
        self._stream(robot, ODOM, msgs.seconds_of(msg.header.stamp), now)

    @staticmethod
    def _stream(robot: Robot, kind: str, stamp: float | None, now: float) -> None:
        if stamp is not None and math.isfinite(stamp):
            robot.streams[kind].stamp = stamp

    def _on_calibration(self, robot: Robot, value: tuple[Any, Any], now: float) -> None:
        msg, timing = value
        v = msgs.pose_from_msg(msg)
        cov = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
        if not _finite(v.translation, v.quat_xyzw) or np.linalg.norm(v.quat_xyzw) < 1e-9:
            robot.errors[CALIBRATION] += 1
            robot.last_error = "calibration: not finite"
            return
        R = Rotation.from_quat(v.quat_xyzw)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        cal = {"stamp": v.stamp, "frame": v.frame_id, "t": v.translation, "q": v.quat_xyzw, "R": R, "std": std,
               "timing": timing, "at": now}
        if robot.calibration_first is None:
            robot.calibration_first = cal
        first = robot.calibration_first
        robot.calibration = cal
        if robot.drift and 0.0 <= now - robot.drift[-1]["at"] < DRIFT_STEP_S:
            return
        dt = v.translation - first["t"]
        dr = (R * first["R"].inv()).as_rotvec()
        robot.drift.append({"id": robot.drift_next, "at": now, "stamp": float(v.stamp),
                            "d": [float(x) for x in (*dt, *dr)], "std": [_round(s, 12) for s in std]})
        robot.drift_next += 1

    def _on_map(self, robot: Robot, grid: dict[str, Any], now: float) -> None:
        robot.grid = grid
        robot.grid_version += 1

    def _on_capture(self, robot: Robot, doc: dict[str, Any], now: float) -> None:
        robot.capture = to_plain(doc, nonfinite_as_none=True)
        robot.capture_at = now

    # ------------------------------------------------------------------ output (the web server)

    def offline_after(self, robot: Robot) -> float:
        """Seconds without a status after which a robot counts as offline: 3 status periods, at least 2 s."""
        periods = sorted(robot.status_periods)
        period = periods[len(periods) // 2] if periods else 1.0
        return max(OFFLINE_MIN_S, 3.0 * period)

    def state_of(self, robot: Robot, now: float) -> str:
        """``offline`` (no status lately), ``no status`` (other keys only), else the status' health state."""
        if robot.status is None:
            return "no status" if now - robot.last_seen < OFFLINE_MIN_S else "offline"
        if now - (robot.status_at or 0.0) > self.offline_after(robot):
            return "offline"
        health = robot.status.get("health")
        state = health.get("state") if isinstance(health, dict) else None
        return str(state) if state else "unknown"

    def versions(self) -> tuple[int, dict[str, int]]:
        """The fleet's version and each robot's (a client re-sends what changed)."""
        self.process()
        with self.lock:
            return self.version, {p: r.version for p, r in self.robots.items()}

    def summaries(self) -> list[dict[str, Any]]:
        """One line per robot for the fleet overview, sorted by prefix."""
        self.process()
        now = self.clock()
        with self.lock:
            return [self._summary(r, now) for _, r in sorted(self.robots.items())]

    def _summary(self, robot: Robot, now: float) -> dict[str, Any]:
        status = robot.status or {}
        inputs = status.get("inputs") if isinstance(status.get("inputs"), dict) else {}
        device = inputs.get(DEVICE) if isinstance(inputs.get(DEVICE), dict) else {}
        rejected = status.get("rejected") if isinstance(status.get("rejected"), dict) else {}
        latency = status.get("latency_ms") if isinstance(status.get("latency_ms"), dict) else {}
        pose = self._pose_view(robot)
        return to_plain({
            "prefix": robot.prefix,
            "state": self.state_of(robot, now),
            "tracking": _tracking_text(status.get("tracking")),
            "last_seen_age_s": round(now - robot.last_seen, 2),
            "status_age_s": None if robot.status_at is None else round(now - robot.status_at, 2),
            "estimator": status.get("estimator"),
            "uptime_s": status.get("uptime_s"),
            "restarts": robot.restarts,
            "device_rate_hz": device.get("rate_hz"),
            "footprints": (status.get("outputs") or {}).get(FOOTPRINT) if isinstance(status.get("outputs"), dict)
            else None,
            "rejected": sum(n for reasons in rejected.values() if isinstance(reasons, dict)
                            for n in reasons.values() if isinstance(n, (int, float))),
            "latency_p50_ms": latency.get("p50"),
            "latency_p99_ms": latency.get("p99"),
            "position": None if pose is None else {"x": _round(pose["x"], 3), "y": _round(pose["y"], 3),
                                                    "source": pose["source"]},
            "capture": robot.capture is not None and now - (robot.capture_at or 0.0) < 10.0,
        }, nonfinite_as_none=True)

    def _pose_view(self, robot: Robot) -> dict[str, Any] | None:
        """The pose the map view shows: the navigation pose when there is one, else the footprint seen from above."""
        if robot.nav_pose is not None:
            p = robot.nav_pose
            view = planar_pose(p["t"], p["q"], p["cov"])
            source = POSE
        elif robot.footprint is not None:
            p = robot.footprint
            view = project_pose(p["t"], p["q"], p["cov"], robot.basis)
            source = FOOTPRINT
        else:
            return None
        return {**view, "source": source, "stamp": p["stamp"], "frame": p["frame"],
                "position": [float(v) for v in p["t"]], "quat_xyzw": [float(v) for v in p["q"]],
                "ellipse": ellipse(view["cov"])}

    def detail(self, prefix: str, track_after: tuple[int, int] | None = None,
               drift_after: int | None = None, status_after: int | None = None) -> dict[str, Any] | None:
        """Everything the robot view shows, or None for an unknown prefix.

        Args:
            prefix: the robot's prefix.
            track_after: (epoch, id) of the last trajectory point the client has:
                only newer points are sent (all of them for another epoch, ``reset``).
            drift_after: id of the last drift point the client has (likewise).
            status_after: the ``status_version`` the client has: ``status`` is
                left out when it is still the same (the page keeps its last).
        """
        self.process()
        now = self.clock()
        with self.lock:
            robot = self.robots.get(prefix)
            if robot is None:
                return None
            detail = self._detail(robot, now, track_after, drift_after)
            if status_after is not None and status_after == robot.status_version:
                del detail["status"]
            return detail

    def _detail(self, robot: Robot, now: float, track_after: tuple[int, int] | None,
                drift_after: int | None) -> dict[str, Any]:
        reset = track_after is None or track_after[0] != robot.track_epoch
        last_id = -1 if reset else track_after[1]  # type: ignore[index]
        points = [[p["id"], round(p["x"], 5), round(p["y"], 5), round(p["yaw"], 5), p["stamp"]]
                  for p in robot.track if p["id"] > last_id]
        drift_reset = drift_after is None
        drift_last = -1 if drift_reset else drift_after
        drift = [[d["id"], round(d["at"], 3), d["d"], d["std"], d["stamp"]]
                 for d in robot.drift if d["id"] > drift_last]
        device = None
        if robot.device is not None:
            d = robot.device
            view = project_pose(d["t"], d["q"], np.zeros((6, 6)), robot.basis)
            device = {"stamp": d["stamp"], "frame": d["frame"], "position": d["t"], "quat_xyzw": d["q"],
                      "x": view["x"], "y": view["y"], "shown": robot.nav_pose is None}
        newest_device = robot.streams[DEVICE].stamp
        streams = {}
        for kind, s in robot.streams.items():
            streams[kind] = {
                "heard": s.count,
                "arrived_age_s": None if s.arrived is None else round(now - s.arrived, 3),
                "stamp": s.stamp,
                "stamp_behind_device_s": None if s.stamp is None or newest_device is None or kind == FLOOR
                else round(newest_device - s.stamp, 4),
            }
        cal = None
        if robot.calibration is not None:
            c = robot.calibration
            std = dict(zip(STD_NAMES, (float(s) for s in c["std"])))
            cal = {"stamp": c["stamp"], "frame": c["frame"], "translation": c["t"], "rotation_xyzw": c["q"],
                   "rotvec": c["R"].as_rotvec(), "std": std, "timing": c["timing"], "age_s": round(now - c["at"], 2),
                   "observability": self._observability(robot, std),
                   "first": {"stamp": robot.calibration_first["stamp"],  # type: ignore[index]
                             "translation": robot.calibration_first["t"]}}  # type: ignore[index]
        grid = None
        if robot.grid is not None:
            grid = {k: v for k, v in robot.grid.items() if k != "data"} | {"version": robot.grid_version}
        b = robot.basis
        detail = {
            "prefix": robot.prefix,
            "state": self.state_of(robot, now),
            "now": now,
            "first_seen_age_s": round(now - robot.first_seen, 2),
            "last_seen_age_s": round(now - robot.last_seen, 2),
            "status_age_s": None if robot.status_at is None else round(now - robot.status_at, 2),
            "offline_after_s": self.offline_after(robot),
            "restarts": robot.restarts,
            "restarted_age_s": None if robot.restarted_at is None else round(now - robot.restarted_at, 2),
            "keys": {k: round(now - t, 2) for k, t in sorted(robot.seen.items())},
            "pose": self._pose_view(robot),
            "device": device,
            "floor": {"coef": robot.floor, "source": robot.floor_source,
                      "e1": b[0], "e2": b[1], "normal": b[2]},
            "streams": streams,
            "calibration": cal,
            "grid": grid,
            "capture_age_s": None if robot.capture_at is None else round(now - robot.capture_at, 2),
            "dashboard_errors": dict(robot.errors),
            "dashboard_last_error": robot.last_error,
        }
        # The status, the capture and the points are plain already (made so as they came): not walked again.
        return to_plain(detail, nonfinite_as_none=True) | {
            "status": robot.status, "status_version": robot.status_version, "capture": robot.capture,
            "track": {"epoch": robot.track_epoch, "reset": reset, "source": robot.track_source, "points": points},
            "drift": {"reset": drift_reset, "points": drift},
        }

    @staticmethod
    def _observability(robot: Robot, std: dict[str, float]) -> dict[str, dict[str, str]]:
        """Per parameter: what the daemon or the capture says, else whether the live sigma determines it."""
        said: dict[str, Any] = {}
        for doc in (robot.capture, (robot.status or {}).get("calibration")):
            if isinstance(doc, dict) and isinstance(doc.get("observability"), dict):
                said = doc["observability"]
                break
        out = {}
        for i, name in enumerate(STD_NAMES):
            if name in said:
                out[name] = {"value": str(said[name]), "source": "reported"}
            else:
                limit = DETERMINED[0] if i < 3 else DETERMINED[1]
                out[name] = {"value": "determined" if std[name] < limit else "undetermined", "source": "sigma"}
        return out

    def grid_payload(self, prefix: str) -> dict[str, Any] | None:
        """The robot's occupancy grid with its cells (base64 of the int8 values, row-major from the origin)."""
        with self.lock:
            robot = self.robots.get(prefix)
            if robot is None or robot.grid is None:
                return None
            return {**robot.grid, "version": robot.grid_version}

    def snapshot(self) -> dict[str, Any]:
        """The whole fleet, summaries and details (for ``/api/fleet``)."""
        summaries = self.summaries()
        now = self.clock()
        with self.lock:
            details = {p: self._detail(r, now, None, None) for p, r in sorted(self.robots.items())}
            counts = {"samples": self.samples, "ignored": self.ignored}
        return {"robots": summaries, "details": details, "counts": counts}


def _grid_of(msg: Any) -> dict[str, Any]:
    """An OccupancyGrid's meta data and cells (base64), checked for consistency."""
    info = msg.info
    width, height = int(info.width), int(info.height)
    data = np.asarray(msg.data, dtype=np.int8)
    if width <= 0 or height <= 0 or data.size != width * height:
        raise ValueError(f"occupancy grid of {width} x {height} cells with {data.size} values")
    if data.size > MAX_GRID_CELLS:
        raise ValueError(f"occupancy grid of {width} x {height} cells: more than {MAX_GRID_CELLS} to show")
    resolution = float(info.resolution)
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"occupancy grid resolution {resolution}")
    o = info.origin
    origin = [float(o.position.x), float(o.position.y),
              _yaw_of(np.array([o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w]))]
    if not _finite(origin):
        raise ValueError("occupancy grid origin not finite")
    return {"frame": msg.header.frame_id, "stamp": msgs.seconds_of(msg.header.stamp), "width": width,
            "height": height, "resolution": resolution, "origin": origin,
            "data": base64.b64encode(data.tobytes()).decode("ascii")}


def _tracking_text(value: Any) -> str | None:
    """The status' ``tracking`` field, whatever its shape, as a short text (None when absent)."""
    if value is None:
        return None
    if isinstance(value, dict):
        state = value.get("state") or value.get("status")
        lost = value.get("lost_s") or value.get("for_s")
        return f"{state}" + (f" ({lost:.1f} s)" if isinstance(lost, (int, float)) and lost else "")
    return str(value)


__all__ = ["Fleet", "KINDS", "Robot", "ellipse", "floor_basis", "planar_pose", "project_pose", "split_key"]
