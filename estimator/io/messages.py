"""ROS 2 messages of the interface reference (docs/interface.md), as CDR bytes and as plain numpy values.

One place turns messages into values and back, for session files and Zenoh
alike. Decoding here does not validate: ``estimator.io.validate`` does, so that
bag readers and the daemon reject the same things for the same reasons.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
ODOMETRY = "nav_msgs/msg/Odometry"
PLANE = "shape_msgs/msg/Plane"
POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
STRING = "std_msgs/msg/String"  # text (the status JSON) on ROS topics and in bags

_T = TYPESTORE.types
_Time = _T["builtin_interfaces/msg/Time"]
_Header = _T["std_msgs/msg/Header"]
_Point = _T["geometry_msgs/msg/Point"]
_Quaternion = _T["geometry_msgs/msg/Quaternion"]
_Pose = _T["geometry_msgs/msg/Pose"]
_PoseWithCovariance = _T["geometry_msgs/msg/PoseWithCovariance"]
_Twist = _T["geometry_msgs/msg/Twist"]
_TwistWithCovariance = _T["geometry_msgs/msg/TwistWithCovariance"]
_Vector3 = _T["geometry_msgs/msg/Vector3"]
_Transform = _T["geometry_msgs/msg/Transform"]
_TransformStamped = _T["geometry_msgs/msg/TransformStamped"]


class DecodeError(ValueError):
    """A payload that is not a valid CDR message of the expected type."""


@dataclass(frozen=True)
class PoseValue:
    """A stamped pose as sent: the quaternion is not yet checked or normalised."""

    stamp: float  # s
    frame_id: str
    translation: np.ndarray  # (3,) m
    quat_xyzw: np.ndarray  # (4,)
    child_frame_id: str = ""
    stamp_ns: int | None = None  # the header stamp exactly, in integer nanoseconds (None: not known)


@dataclass(frozen=True)
class JointValue:
    """A JointState as sent."""

    stamp: float
    names: tuple[str, ...]
    positions: np.ndarray  # (len(names),) rad or m
    stamp_ns: int | None = None  # the header stamp exactly [ns]


@dataclass(frozen=True)
class PlaneValue:
    """A floor plane as sent: coef = [a, b, c, d], a x + b y + c z + d = 0 in map."""

    coef: np.ndarray  # (4,)


def stamp_of(seconds: float, stamp_ns: int | None = None) -> object:
    """A builtin_interfaces Time: exactly ``stamp_ns`` [ns] when given, else ``seconds`` rounded to the nanosecond.

    Float seconds cannot hold a nanosecond near today's epoch times (their
    resolution there is about 240 ns): an answer that must carry its input's
    stamp exactly passes that stamp's integer nanoseconds.
    """
    ns = int(round(seconds * 1e9)) if stamp_ns is None else int(stamp_ns)
    return _Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def seconds_of(stamp: object) -> float:
    """Seconds from a builtin_interfaces Time."""
    return stamp.sec + stamp.nanosec * 1e-9  # type: ignore[attr-defined]


def nanoseconds_of(stamp: object) -> int:
    """Integer nanoseconds from a builtin_interfaces Time (exact)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)  # type: ignore[attr-defined]


def _pose_msg(translation: np.ndarray, quat_xyzw: np.ndarray) -> object:
    t = [float(v) for v in translation]
    q = [float(v) for v in quat_xyzw]
    return _Pose(position=_Point(x=t[0], y=t[1], z=t[2]), orientation=_Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _pose_values(pose: object) -> tuple[np.ndarray, np.ndarray]:
    p, o = pose.position, pose.orientation  # type: ignore[attr-defined]
    return np.array([p.x, p.y, p.z], dtype=float), np.array([o.x, o.y, o.z, o.w], dtype=float)


def encode_pose_stamped(stamp: float, frame_id: str, translation: np.ndarray, quat_xyzw: np.ndarray, *,
                        stamp_ns: int | None = None) -> bytes:
    """CDR bytes of a geometry_msgs/msg/PoseStamped (``stamp_ns``: the exact stamp, see ``stamp_of``)."""
    msg = _T[POSE_STAMPED](
        header=_Header(stamp=stamp_of(stamp, stamp_ns), frame_id=frame_id),
        pose=_pose_msg(translation, quat_xyzw),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, POSE_STAMPED))


def encode_joint_state(stamp: float, names: list[str] | tuple[str, ...], positions: np.ndarray, *,
                       stamp_ns: int | None = None) -> bytes:
    """CDR bytes of a sensor_msgs/msg/JointState (positions only)."""
    msg = _T[JOINT_STATE](
        header=_Header(stamp=stamp_of(stamp, stamp_ns), frame_id=""),
        name=list(names),
        position=np.asarray(positions, dtype=np.float64),
        velocity=np.zeros(0, dtype=np.float64),
        effort=np.zeros(0, dtype=np.float64),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE))


def encode_odometry(
    stamp: float, frame_id: str, child_frame_id: str, translation: np.ndarray, quat_xyzw: np.ndarray, *,
    stamp_ns: int | None = None,
) -> bytes:
    """CDR bytes of a nav_msgs/msg/Odometry carrying odom_T_footprint (zero twist)."""
    zero = _Vector3(x=0.0, y=0.0, z=0.0)
    msg = _T[ODOMETRY](
        header=_Header(stamp=stamp_of(stamp, stamp_ns), frame_id=frame_id),
        child_frame_id=child_frame_id,
        pose=_PoseWithCovariance(pose=_pose_msg(translation, quat_xyzw), covariance=np.zeros(36)),
        twist=_TwistWithCovariance(twist=_Twist(linear=zero, angular=zero), covariance=np.zeros(36)),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, ODOMETRY))


def encode_plane(coef: np.ndarray) -> bytes:
    """CDR bytes of a shape_msgs/msg/Plane."""
    msg = _T[PLANE](coef=np.asarray(coef, dtype=np.float64))
    return bytes(TYPESTORE.serialize_cdr(msg, PLANE))


def encode_pose_with_covariance(
    stamp: float, frame_id: str, translation: np.ndarray, quat_xyzw: np.ndarray, covariance_ros: np.ndarray, *,
    stamp_ns: int | None = None,
) -> bytes:
    """CDR bytes of a geometry_msgs/msg/PoseWithCovarianceStamped.

    Args:
        stamp: the header stamp [s] (rounded to the nanosecond, unless ``stamp_ns`` gives it exactly).
        frame_id: the header's frame, the parent the pose is given in.
        translation: (3,) the child's origin in the parent [m].
        quat_xyzw: (4,) the child's orientation in the parent, written as given.
        covariance_ros: (6, 6) in ROS order (x, y, z, rot x, rot y, rot z), parent axes.
        stamp_ns: the exact stamp [ns] (an answer carries its input's); None: ``stamp`` rounded.
    """
    msg = _T[POSE_WITH_COVARIANCE](
        header=_Header(stamp=stamp_of(stamp, stamp_ns), frame_id=frame_id),
        pose=_PoseWithCovariance(
            pose=_pose_msg(translation, quat_xyzw),
            covariance=np.asarray(covariance_ros, dtype=np.float64).reshape(36),
        ),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, POSE_WITH_COVARIANCE))


@dataclass(frozen=True)
class TransformValue:
    """One TransformStamped of a TFMessage: ``parent_T_child`` at ``stamp``."""

    stamp: float
    parent: str
    child: str
    translation: np.ndarray  # (3,) m
    quat_xyzw: np.ndarray  # (4,)


def encode_tf_message(transforms: list[tuple[float, str, str, np.ndarray, np.ndarray]]) -> bytes:
    """CDR bytes of a tf2_msgs/msg/TFMessage.

    Args:
        transforms: (stamp [s], parent frame, child frame, translation (3,), quaternion xyzw (4,)) each.
    """
    items = []
    for stamp, parent, child, t, q in transforms:
        tv = [float(v) for v in t]
        qv = [float(v) for v in q]
        items.append(_TransformStamped(
            header=_Header(stamp=stamp_of(stamp), frame_id=parent),
            child_frame_id=child,
            transform=_Transform(translation=_Vector3(x=tv[0], y=tv[1], z=tv[2]),
                                 rotation=_Quaternion(x=qv[0], y=qv[1], z=qv[2], w=qv[3])),
        ))
    msg = _T[TF_MESSAGE](transforms=items)
    return bytes(TYPESTORE.serialize_cdr(msg, TF_MESSAGE))


def transforms_from_msg(msg: object) -> list[TransformValue]:
    """Values of a TFMessage's transforms."""
    out = []
    for ts in msg.transforms:  # type: ignore[attr-defined]
        tr, rot = ts.transform.translation, ts.transform.rotation
        out.append(TransformValue(seconds_of(ts.header.stamp), ts.header.frame_id, ts.child_frame_id,
                                  np.array([tr.x, tr.y, tr.z], dtype=float),
                                  np.array([rot.x, rot.y, rot.z, rot.w], dtype=float)))
    return out


def covariance_from_msg(msg: object) -> np.ndarray:
    """The (6, 6) covariance of a PoseWithCovarianceStamped (or Odometry) message, ROS order."""
    return np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)  # type: ignore[attr-defined]


def encode_string(text: str) -> bytes:
    """CDR bytes of a std_msgs/msg/String."""
    return bytes(TYPESTORE.serialize_cdr(_T[STRING](data=text), STRING))


def deserialize(raw: bytes | memoryview, typename: str) -> object:
    """A message object from CDR bytes; any failure is a DecodeError."""
    try:
        return TYPESTORE.deserialize_cdr(bytes(raw), typename)
    except (
        SerdeError, ValueError, IndexError, KeyError, TypeError, AssertionError, OverflowError, UnicodeDecodeError,
    ) as exc:
        raise DecodeError(f"not a valid {typename} CDR payload ({type(exc).__name__}: {str(exc)[:80]})") from None


def pose_from_msg(msg: object) -> PoseValue:
    """Values of a PoseStamped, Odometry or PoseWithCovarianceStamped message."""
    header = msg.header  # type: ignore[attr-defined]
    pose = msg.pose  # type: ignore[attr-defined]
    if hasattr(pose, "pose"):  # Odometry / PoseWithCovarianceStamped
        pose = pose.pose
    t, q = _pose_values(pose)
    return PoseValue(seconds_of(header.stamp), header.frame_id, t, q, getattr(msg, "child_frame_id", ""),
                     nanoseconds_of(header.stamp))


def joints_from_msg(msg: object) -> JointValue:
    """Values of a JointState message."""
    return JointValue(
        seconds_of(msg.header.stamp),  # type: ignore[attr-defined]
        tuple(msg.name),  # type: ignore[attr-defined]
        np.asarray(msg.position, dtype=float),  # type: ignore[attr-defined]
        nanoseconds_of(msg.header.stamp),  # type: ignore[attr-defined]
    )


def plane_from_msg(msg: object) -> PlaneValue:
    """Values of a Plane message."""
    return PlaneValue(np.asarray(msg.coef, dtype=float))  # type: ignore[attr-defined]


def covariance_to_ros(world_R_body: np.ndarray, covariance_gtsam: np.ndarray) -> np.ndarray:
    """A Pose3 covariance (body tangent, [rot, trans]) as ROS's (parent axes, [trans, rot]).

    To first order a body perturbation [w, v] moves the pose by R v and turns it
    by R w in the parent frame, so the covariance is rotated block-wise.
    """
    R = np.asarray(world_R_body, dtype=float)
    J = np.zeros((6, 6))
    J[0:3, 3:6] = R  # translation (parent) from body v
    J[3:6, 0:3] = R  # rotation (parent) from body w
    return J @ np.asarray(covariance_gtsam, dtype=float) @ J.T


def covariance_from_ros(world_R_body: np.ndarray, covariance_ros: np.ndarray) -> np.ndarray:
    """Inverse of ``covariance_to_ros``."""
    R = np.asarray(world_R_body, dtype=float)
    J = np.zeros((6, 6))
    J[0:3, 3:6] = R
    J[3:6, 0:3] = R
    Jinv = J.T  # J is orthogonal
    return Jinv @ np.asarray(covariance_ros, dtype=float) @ Jinv.T
