"""A navigation stack's view of slamcal's outputs over Zenoh: a tf2-like consumer, a pose collector, the truth.

Written from what tf2 and Nav2 do (the facts in the shared ROS 2 / Zenoh
notes: Nav2's TF tree ``map -> odom -> base_footprint``, the localizer
publishing ``map -> odom`` post-dated by a transform tolerance), not from
slamcal's code: it imports nothing of ``estimator``. Messages are decoded
with rosbags (CDR, ROS 2 Jazzy definitions), transforms computed with numpy
and scipy.

- ``TransformBuffer``: tf2's time cache of one parent -> child transform.
  A lookup at time t is answered as tf2's ``lookupTransform`` answers it:
  the transform stamped exactly t, or the two that bracket t interpolated
  (translation linearly, rotation by slerp); a t later than every buffered
  stamp is an extrapolation into the future, earlier than every one an
  extrapolation into the past (both fail in tf2; both are counted here).
  Transforms older than ``cache_time`` before the newest are dropped (tf2's
  default: 10 s).
- ``TfConsumer``: subscribes to ``<prefix>/tf`` (tf2_msgs/TFMessage) and
  ``<prefix>/odom`` (nav_msgs/Odometry, the robot's odometry as replayed);
  at every odometry message it looks up ``map -> odom`` at that odometry's
  stamp and records ``map -> footprint = map_T_odom * odom_T_footprint``
  with the stamp, or the failed lookup.
- ``PoseConsumer``: collects ``<prefix>/pose`` (PoseWithCovarianceStamped):
  stamp, planar pose, covariance.
- ``NavTruth`` (``load_truth``): a simulated navigate session's truth
  (``DIR/truth/footprint_map.tum``, ``map_odom.tum``, ``scenario.yaml``),
  at any stamp of the robot's clock; ``footprint_errors``,
  ``covariance_honesty`` and ``continuity_reference`` compare with it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation, Slerp

TYPES = get_typestore(Stores.ROS2_JAZZY)
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"

OK = "ok"
FUTURE = "future"  # the lookup time is later than every transform buffered: extrapolation into the future
PAST = "past"  # earlier than every one (or nothing buffered yet): extrapolation into the past


def stamp_ns(stamp: Any) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def matrix(translation: Any, rotation: Any) -> np.ndarray:
    """(4, 4) from ROS Vector3/Point and Quaternion fields."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([rotation.x, rotation.y, rotation.z, rotation.w]).as_matrix()
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def planar(T: np.ndarray) -> tuple[float, float, float]:
    """x, y [m] and yaw [rad] (about z) of a pose."""
    return float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0]))


def frame(name: str) -> str:
    """A frame id as tf2 compares them (no leading slash)."""
    return name.lstrip("/")


# --------------------------------------------------------------------------- messages, for hand-made streams


def _time(ns: int) -> Any:
    return TYPES.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(ns: int, frame_id: str) -> Any:
    return TYPES.types["std_msgs/msg/Header"](stamp=_time(ns), frame_id=frame_id)


def _tq(T: np.ndarray) -> tuple[Any, Any]:
    t = TYPES.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return (t["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def encode_tf(transforms: Iterable[tuple[int, str, str, np.ndarray]]) -> bytes:
    """A TFMessage (CDR) of (stamp [ns], parent, child, T) transforms."""
    t = TYPES.types
    out = []
    for ns, parent, child, T in transforms:
        v, q = _tq(T)
        out.append(t["geometry_msgs/msg/TransformStamped"](
            header=_header(ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](translation=v, rotation=q)))
    return bytes(TYPES.serialize_cdr(t[TF_MESSAGE](transforms=out), TF_MESSAGE))


def _pose(T: np.ndarray) -> Any:
    t = TYPES.types
    v, q = _tq(T)
    return t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=v.x, y=v.y, z=v.z), orientation=q)


def encode_odometry(ns: int, frame_id: str, child_frame_id: str, T: np.ndarray) -> bytes:
    """An Odometry (CDR): ``odom_T_footprint`` stamped ``ns``, no twist, zero covariances."""
    t = TYPES.types
    zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    msg = t[ODOMETRY](
        header=_header(ns, frame_id), child_frame_id=child_frame_id,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(T), covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                                          covariance=np.zeros(36)))
    return bytes(TYPES.serialize_cdr(msg, ODOMETRY))


def encode_pose(ns: int, frame_id: str, T: np.ndarray, covariance: np.ndarray) -> bytes:
    """A PoseWithCovarianceStamped (CDR), covariance (6, 6) in ROS order."""
    t = TYPES.types
    msg = t[POSE_WITH_COVARIANCE](header=_header(ns, frame_id), pose=t["geometry_msgs/msg/PoseWithCovariance"](
        pose=_pose(T), covariance=np.asarray(covariance, dtype=float).reshape(36)))
    return bytes(TYPES.serialize_cdr(msg, POSE_WITH_COVARIANCE))


def planar_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """(4, 4) of a planar pose."""
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


# --------------------------------------------------------------------------- tf2's time cache


class TransformBuffer:
    """The stamped transforms of one parent -> child pair, looked up as tf2 does.

    Args:
        cache_time: seconds of history kept behind the newest stamp (tf2's default 10 s).
    """

    def __init__(self, cache_time: float = 10.0) -> None:
        self.cache_ns = int(round(cache_time * 1e9))
        self.stamps: list[int] = []
        self.transforms: list[np.ndarray] = []

    def insert(self, stamp: int, T: np.ndarray) -> None:
        """Add a transform stamped ``stamp`` [ns]; one with the same stamp replaces it."""
        i = int(np.searchsorted(self.stamps, stamp))
        if i < len(self.stamps) and self.stamps[i] == stamp:
            self.transforms[i] = T
        else:
            self.stamps.insert(i, stamp)
            self.transforms.insert(i, T)
        cut = int(np.searchsorted(self.stamps, self.stamps[-1] - self.cache_ns))
        if cut:
            del self.stamps[:cut], self.transforms[:cut]

    @property
    def newest(self) -> int | None:
        """The newest stamp [ns], None when empty."""
        return self.stamps[-1] if self.stamps else None

    def lookup(self, at: int) -> tuple[np.ndarray | None, str]:
        """The transform at ``at`` [ns] and ``OK``, or None and ``FUTURE`` / ``PAST`` (an extrapolation)."""
        if not self.stamps:
            return None, PAST
        if at > self.stamps[-1]:
            return None, FUTURE
        if at < self.stamps[0]:
            return None, PAST
        i = int(np.searchsorted(self.stamps, at))
        if self.stamps[i] == at:
            return self.transforms[i], OK
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        A, B = self.transforms[i - 1], self.transforms[i]
        ratio = (at - t0) / (t1 - t0)
        T = np.eye(4)
        T[:3, 3] = A[:3, 3] + ratio * (B[:3, 3] - A[:3, 3])
        T[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))(ratio).as_matrix()
        return T, OK


# --------------------------------------------------------------------------- the consumers


@dataclass(frozen=True)
class TfSample:
    """One transform received on ``<prefix>/tf``."""

    stamp: int  # ns
    parent: str
    child: str
    T: np.ndarray
    received: float  # time.monotonic()


@dataclass(frozen=True)
class Lookup:
    """One odometry message and what the lookup of map -> odom at its stamp gave."""

    stamp: int  # ns, the odometry's stamp (the robot's clock)
    status: str  # OK, FUTURE or PAST
    map_T_footprint: np.ndarray | None  # map_T_odom(stamp) * odom_T_footprint; None when the lookup failed
    odom_T_footprint: np.ndarray
    newest_tf: int | None  # ns, the newest map -> odom stamp buffered at the time
    received: float  # time.monotonic()


class TfConsumer:
    """tf2 in a navigation stack: ``<prefix>/tf`` into a buffer, a lookup at every ``<prefix>/odom``.

    Args:
        session: an open Zenoh session.
        prefix: the key prefix (``<prefix>/tf``, ``<prefix>/odom``).
        map_frame: the navigation map's frame id (``nav.map_frame``).
        cache_time: seconds of transforms kept (tf2's default 10 s).
        odom_key: the odometry's key, when not ``<prefix>/odom``.
    """

    def __init__(self, session: zenoh.Session, prefix: str, map_frame: str = "map", cache_time: float = 10.0,
                 odom_key: str | None = None) -> None:
        self.map_frame = frame(map_frame)
        self.cache_time = cache_time
        self.buffers: dict[tuple[str, str], TransformBuffer] = {}
        self.tf: list[TfSample] = []
        self.lookups: list[Lookup] = []
        self.errors: list[str] = []  # payloads that did not decode
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(f"{prefix}/tf", self._on_tf),
            session.declare_subscriber(odom_key or f"{prefix}/odom", self._on_odom),
        ]

    def _on_tf(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            msg = TYPES.deserialize_cdr(sample.payload.to_bytes(), TF_MESSAGE)
        except Exception as exc:  # noqa: BLE001 - a bad payload is recorded, never raised into Zenoh
            with self._lock:
                self.errors.append(f"tf: {exc}")
            return
        with self._lock:
            for t in msg.transforms:
                parent, child = frame(t.header.frame_id), frame(t.child_frame_id)
                T = matrix(t.transform.translation, t.transform.rotation)
                s = stamp_ns(t.header.stamp)
                self.buffers.setdefault((parent, child), TransformBuffer(self.cache_time)).insert(s, T)
                self.tf.append(TfSample(s, parent, child, T, now))

    def _on_odom(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            msg = TYPES.deserialize_cdr(sample.payload.to_bytes(), ODOMETRY)
        except Exception as exc:  # noqa: BLE001 - a bad payload is recorded, never raised into Zenoh
            with self._lock:
                self.errors.append(f"odom: {exc}")
            return
        odom_T_footprint = matrix(msg.pose.pose.position, msg.pose.pose.orientation)
        s = stamp_ns(msg.header.stamp)
        with self._lock:
            buffer = self.buffers.get((self.map_frame, frame(msg.header.frame_id)))
            if buffer is None:
                T, status, newest = None, PAST, None
            else:
                T, status = buffer.lookup(s)
                newest = buffer.newest
            self.lookups.append(Lookup(s, status, None if T is None else T @ odom_T_footprint, odom_T_footprint,
                                       newest, now))

    # Results.
    def snapshot(self) -> tuple[list[Lookup], list[TfSample]]:
        """Copies of the lookups and the transforms so far."""
        with self._lock:
            return list(self.lookups), list(self.tf)

    def extrapolations(self, t0: int | None = None, t1: int | None = None) -> dict[str, int]:
        """How many lookups (odometry stamps within [t0, t1] ns, when given) failed, by kind, and how many ran."""
        lookups, _ = self.snapshot()
        inside = [x for x in lookups if (t0 is None or x.stamp >= t0) and (t1 is None or x.stamp <= t1)]
        return {"lookups": len(inside), FUTURE: sum(x.status == FUTURE for x in inside),
                PAST: sum(x.status == PAST for x in inside)}

    def footprints(self) -> list[tuple[int, np.ndarray]]:
        """(odometry stamp [ns], map_T_footprint) of every lookup that succeeded."""
        lookups, _ = self.snapshot()
        return [(x.stamp, x.map_T_footprint) for x in lookups if x.map_T_footprint is not None]

    def transforms(self, parent: str, child: str) -> list[TfSample]:
        """Every ``parent -> child`` transform received, in arrival order."""
        _, tf = self.snapshot()
        return [x for x in tf if (x.parent, x.child) == (frame(parent), frame(child))]

    def wait(self, lookups: int, timeout: float = 10.0) -> bool:
        """Wait until at least ``lookups`` odometry messages were looked up; False on timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.lookups) >= lookups:
                    return True
            time.sleep(0.005)
        return False

    def close(self) -> None:
        """Undeclare the subscribers (the session stays open)."""
        for sub in self._subs:
            sub.undeclare()
        self._subs = []


@dataclass(frozen=True)
class PoseSample:
    """One ``<prefix>/pose``: stamp, frame, the pose and its covariance (ROS order x y z rx ry rz)."""

    stamp: int  # ns
    frame_id: str
    T: np.ndarray  # (4, 4)
    covariance: np.ndarray  # (6, 6)
    received: float  # time.monotonic()

    @property
    def xy_yaw(self) -> tuple[float, float, float]:
        return planar(self.T)


def decode_pose(payload: bytes, received: float = 0.0) -> PoseSample:
    """A PoseWithCovarianceStamped's values."""
    msg = TYPES.deserialize_cdr(payload, POSE_WITH_COVARIANCE)
    T = matrix(msg.pose.pose.position, msg.pose.pose.orientation)
    cov = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
    return PoseSample(stamp_ns(msg.header.stamp), msg.header.frame_id, T, cov, received)


class PoseConsumer:
    """Collects ``<prefix>/pose`` (PoseWithCovarianceStamped) for the covariance-honesty check.

    Args:
        session: an open Zenoh session.
        prefix: the key prefix.
    """

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.session = session
        self.key = f"{prefix}/pose"
        self.poses: list[PoseSample] = []
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(self.key, self._on_pose)

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            pose = decode_pose(sample.payload.to_bytes(), time.monotonic())
        except Exception as exc:  # noqa: BLE001 - recorded, never raised into Zenoh
            with self._lock:
                self.errors.append(str(exc))
            return
        with self._lock:
            self.poses.append(pose)

    def snapshot(self) -> list[PoseSample]:
        with self._lock:
            return list(self.poses)

    def latest(self, timeout: float = 2.0) -> PoseSample | None:
        """The pose kept for late joiners: a Zenoh get on the key (None when nobody answers)."""
        for reply in self.session.get(self.key, timeout=timeout):
            if reply.ok is not None:
                return decode_pose(reply.ok.payload.to_bytes(), time.monotonic())
        return None

    def close(self) -> None:
        self._sub.undeclare()


# --------------------------------------------------------------------------- the truth and the comparisons


def read_tum_ns(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps [ns, exact from the nine decimals] and poses (N, 4, 4) of a TUM file."""
    stamps, rows = [], []
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        sec, _, frac = parts[0].partition(".")
        stamps.append(int(sec) * 1_000_000_000 + int((frac + "000000000")[:9]))
        rows.append([float(v) for v in parts[1:8]])
    v = np.array(rows)
    T = np.tile(np.eye(4), (len(v), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(v[:, 3:7]).as_matrix()
    T[:, :3, 3] = v[:, :3]
    return np.array(stamps, dtype=np.int64), T


@dataclass
class NavTruth:
    """A navigate session's truth: the footprint in map on the device clock, map -> odom on the robot's."""

    stamps: np.ndarray  # (N,) ns, every device-grid stamp (the loss included)
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray  # unwrapped
    odom_stamps: np.ndarray  # (M,) ns, every odometry stamp (the robot's clock)
    map_T_odom: np.ndarray  # (M, 4, 4)
    clock_offset: float  # s, robot stamps minus device stamps at the start
    clock_drift: float  # s/s
    navigation: dict[str, Any] = field(default_factory=dict)

    def device_ns(self, robot_ns: np.ndarray | int) -> np.ndarray:
        """Device-clock nanoseconds of robot-clock stamps."""
        rel = np.asarray(robot_ns, dtype=np.int64) - self.stamps[0] - int(round(self.clock_offset * 1e9))
        return self.stamps[0] + np.rint(rel / (1.0 + self.clock_drift)).astype(np.int64)

    def robot_ns(self, device_ns: np.ndarray | int) -> np.ndarray:
        """Robot-clock nanoseconds of device-clock stamps."""
        rel = np.asarray(device_ns, dtype=np.int64) - self.stamps[0]
        return self.stamps[0] + int(round(self.clock_offset * 1e9)) + np.rint(rel * (1.0 + self.clock_drift)).astype(
            np.int64)

    def at(self, robot_ns: Sequence[int] | np.ndarray) -> np.ndarray:
        """True (x, y, yaw) (K, 3) at robot-clock stamps, interpolated; NaN outside the session."""
        d = self.device_ns(np.asarray(robot_ns, dtype=np.int64)).astype(float)
        s = self.stamps.astype(float)
        out = np.stack([np.interp(d, s, v) for v in (self.x, self.y, self.yaw)], axis=1)
        out[(d < s[0]) | (d > s[-1])] = np.nan
        return out

    def intervals(self, settle: float = 5.0) -> dict[str, tuple[int, int]]:
        """Named intervals [ns, robot clock]: ``before_loss``, ``loss``, ``after``, ``whole``.

        ``after`` runs from ``settle`` s after the relocalization to the end.
        """
        lost = self.navigation["tracking_loss"]
        last, first = int(self.robot_ns(lost["last_pose_ns"])), int(self.robot_ns(lost["first_pose_ns"]))
        start, end = int(self.robot_ns(self.stamps[0])), int(self.robot_ns(self.stamps[-1]))
        return {"before_loss": (start, last), "loss": (last, first),
                "after": (first + int(round(settle * 1e9)), end), "whole": (start, end)}


def load_truth(folder: str | Path) -> NavTruth:
    """The truth of a simulated navigate session folder (DIR/truth)."""
    truth = Path(folder) / "truth"
    stamps, T = read_tum_ns(truth / "footprint_map.tum")
    odom_stamps, map_T_odom = read_tum_ns(truth / "map_odom.tum")
    doc = yaml.safe_load((truth / "scenario.yaml").read_text())
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    return NavTruth(stamps, T[:, 0, 3], T[:, 1, 3], yaw, odom_stamps, map_T_odom, float(doc["clock_offset"]),
                    float(doc["clock_drift"]), doc.get("navigation") or {})


@dataclass(frozen=True)
class Errors:
    """Footprint errors over an interval: horizontal [m], yaw [deg]."""

    n: int
    rms: float
    max: float
    yaw_rms: float
    yaw_max: float

    def __str__(self) -> str:
        return (f"{self.n} poses: RMS {100 * self.rms:.2f} cm, max {100 * self.max:.2f} cm, "
                f"yaw RMS {self.yaw_rms:.3f} deg, max {self.yaw_max:.3f} deg")


def _errors(stamps: np.ndarray, est: np.ndarray, truth: NavTruth) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal [m] and yaw [rad] errors of estimates (K, 3) = (x, y, yaw) at robot-clock stamps."""
    true = truth.at(stamps)
    keep = np.isfinite(true).all(axis=1)
    dxy = np.hypot(est[keep, 0] - true[keep, 0], est[keep, 1] - true[keep, 1])
    dyaw = np.abs(np.remainder(est[keep, 2] - true[keep, 2] + np.pi, 2 * np.pi) - np.pi)
    return dxy, dyaw


def footprint_errors(samples: Iterable[tuple[int, np.ndarray]], truth: NavTruth,
                     intervals: dict[str, tuple[int, int]]) -> dict[str, Errors]:
    """Errors of (stamp [ns, robot clock], map_T_footprint) samples against the truth, per named interval [ns]."""
    rows = [(s, *planar(T)) for s, T in samples]
    data = np.array(rows, dtype=float).reshape(-1, 4)
    out = {}
    for name, (t0, t1) in intervals.items():
        inside = data[(data[:, 0] >= t0) & (data[:, 0] <= t1)]
        dxy, dyaw = _errors(inside[:, 0].astype(np.int64), inside[:, 1:], truth)
        if len(dxy) == 0:
            out[name] = Errors(0, math.nan, math.nan, math.nan, math.nan)
            continue
        out[name] = Errors(len(dxy), float(np.sqrt(np.mean(dxy**2))), float(dxy.max()),
                           math.degrees(float(np.sqrt(np.mean(dyaw**2)))), math.degrees(float(dyaw.max())))
    return out


def covariance_honesty(poses: Iterable[PoseSample], truth: NavTruth, t0: int | None = None,
                       t1: int | None = None, k: float = 3.0) -> tuple[float, int]:
    """The fraction of x and y errors (pooled) within ``k`` reported sigma, and how many errors that is.

    Poses stamped within [t0, t1] ns (robot clock), when given; the covariance's
    x and y variances are its ROS-order entries (0, 0) and (1, 1), map axes.
    """
    chosen = [p for p in poses if (t0 is None or p.stamp >= t0) and (t1 is None or p.stamp <= t1)]
    if not chosen:
        return math.nan, 0
    stamps = np.array([p.stamp for p in chosen], dtype=np.int64)
    true = truth.at(stamps)
    est = np.array([p.xy_yaw for p in chosen])
    sigma = np.sqrt(np.maximum([[p.covariance[0, 0], p.covariance[1, 1]] for p in chosen], 0.0))
    keep = np.isfinite(true).all(axis=1)
    err = np.abs(est[keep, :2] - true[keep, :2])
    within = err <= k * sigma[keep]
    return float(within.mean()), int(within.size)


def continuity_reference(truth: NavTruth, settle: float = 5.0) -> Errors:
    """The errors after the relocalization of a footprint anchored by dead reckoning over the loss.

    The ideal continuity anchor: the pose before the loss exact, the odometry
    carrying it to the first pose after (so the new map is off by
    ``E = map_T_odom(last) * map_T_odom(first)^-1``, the odometry's own drift
    over the loss), the device exact from then on. Its errors from ``settle``
    s after the relocalization to the end are what the odometry's drift over
    the loss costs any estimator that anchors by continuity.
    """
    lost = truth.navigation["tracking_loss"]
    a = int(np.argmin(np.abs(truth.odom_stamps - truth.robot_ns(lost["last_pose_ns"]))))
    b = int(np.argmin(np.abs(truth.odom_stamps - truth.robot_ns(lost["first_pose_ns"]))))
    E = truth.map_T_odom[a] @ np.linalg.inv(truth.map_T_odom[b])
    t0, t1 = truth.intervals(settle)["after"]
    device = truth.stamps[(truth.stamps >= truth.device_ns(t0)) & (truth.stamps <= truth.device_ns(t1))]
    samples = []
    for s in device:
        i = int(np.searchsorted(truth.stamps, s))
        samples.append((int(truth.robot_ns(s)), E @ planar_matrix(truth.x[i], truth.y[i], truth.yaw[i])))
    return footprint_errors(samples, truth, {"after": (t0, t1)})["after"]


__all__ = ["FUTURE", "OK", "PAST", "Errors", "Lookup", "NavTruth", "PoseConsumer", "PoseSample", "TfConsumer",
           "TfSample", "TransformBuffer", "continuity_reference", "covariance_honesty", "decode_pose",
           "encode_odometry", "encode_pose", "encode_tf", "footprint_errors", "load_truth", "matrix", "planar",
           "planar_matrix", "read_tum_ns", "stamp_ns"]
