"""The slamcal config: typed, frozen dataclasses; YAML is only their file format.

Every section and key, with its default, is documented in
``config/default.yaml``. ``Config.from_yaml`` rejects unknown keys and wrong
types by name (``ConfigError``, exit status 2 in the CLI).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from estimator.core.plain import to_plain
from estimator.errors import ConfigError


@dataclass(frozen=True)
class RobotConfig:
    """Where the device is strapped and where the robot touches the floor."""

    urdf: Path | None = None  # resolved against the config file's folder
    mount_frame: str = "mount"
    footprint_frame: str = "footprint"
    # Joint values for joints that JointState does not report [rad, m].
    standing_pose: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ExtrinsicGuess:
    """Starting guess of X = mount_T_device."""

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, mount axes
    rotation_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class FloorConfig:
    """The floor plane n . p + d = 0 in the map frame, n pointing up."""

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0  # d [m]


@dataclass(frozen=True)
class TopicsConfig:
    """Session topic names (the Zenoh keys are the same names under the prefix)."""

    device_pose: str = "/device/pose"
    joint_states: str = "/joint_states"
    odom: str = "/odom"
    floor: str = "/floor"
    mount_pose: str = "/mount/pose"


@dataclass(frozen=True)
class NoiseConfig:
    """1-sigma measurement noise of the inputs."""

    device_translation: float = 0.001  # m, per SLAM pose
    device_rotation: float = 0.0005  # rad, per SLAM pose
    joint_position: float = 0.0005  # rad (or m), per encoder reading
    odom_translation: float = 0.002  # m, per relative odometry motion
    odom_rotation: float = 0.002  # rad, per relative odometry motion
    odom_distance_drift: float = 0.02  # fraction of the distance driven: wheel odometry's scale error, 1 sigma
    odom_turn_drift: float = 0.03  # fraction of the angle turned: likewise for turning
    floor_distance: float = 0.005  # m, footprint origin to floor plane
    floor_angle: float = 0.005  # rad, footprint z axis to floor normal
    motion_drift: float = 0.0  # fraction of a motion's length and angle that tracking drift adds as 1 sigma
    robust_k: float = 3.0  # Huber threshold, in sigmas


@dataclass(frozen=True)
class DriftConfig:
    """Random-walk rates of the attachment offset (strap slip)."""

    rotation_rate: float = 0.002  # rad / sqrt(s)
    translation_rate: float = 0.0002  # m / sqrt(s)


@dataclass(frozen=True)
class CalibrationConfig:
    """Offline calibration: how motion pairs are chosen."""

    min_rotation: float = 0.1  # rad: a rotation pair turns at least this much
    min_translation: float = 0.15  # m: a translation pair moves at least this far
    max_pairs: int = 400  # pairs kept after selection (evenly spread)
    max_iterations: int = 50


@dataclass(frozen=True)
class TimeConfig:
    """Clock offset and joint-state latency (``estimator.timing``).

    Signs: ``offset`` is device clock minus robot clock (calib.yaml's
    ``time_offset``): a robot stamp u is device time u + offset. A joint state
    stamped u reports the joints of robot time u - ``joint_latency``.
    """

    estimate: bool = True  # calibrate searches both; false: offset and joint_latency below are used as given
    offset: float = 0.0  # s, device minus robot clock: used until estimated, and when the data cannot tell
    joint_latency: float = 0.0  # s, joint states lag the joints: likewise
    max_offset: float = 7200.0  # s: the coarse search covers +-this
    max_joint_latency: float = 1.0  # s: a joint-only shift beyond this is taken for a clock offset
    max_std: float = 0.02  # s: an estimate less certain than this is not used (the value above stays)
    min_correlation: float = 0.3  # normalised rotation-speed correlation below this: no evidence, nothing changed
    online: bool = True  # the daemon re-estimates offset and latency as slowly varying values
    online_window: float = 30.0  # s of recent motion per online refinement
    online_interval: float = 10.0  # s (device time) between online refinements
    offset_walk: float = 1e-4  # s/sqrt(s): random walk of the clock offset
    latency_walk: float = 1e-4  # s/sqrt(s): random walk of the joint latency


@dataclass(frozen=True)
class ValidationConfig:
    """Input checks at the boundary (sessions and Zenoh)."""

    quaternion_tolerance: float = 0.01  # | |q| - 1 | below this: normalise; above: reject
    max_gap: float = 0.5  # s: a longer silence on a stream is reported as a gap
    jump_speed: float = 3.0  # m/s: device speed above this is a SLAM relocalization jump
    jump_angular_speed: float = 10.0  # rad/s: likewise for rotation


@dataclass(frozen=True)
class DaemonConfig:
    """The online estimator (`slamcal run`)."""

    prefix: str = "slamcal"
    keyframe_interval: float = 0.5  # s between keyframes in the graph
    lag: float = 30.0  # s of keyframes kept in the fixed-lag smoother
    state_file: str = ""  # empty: <prefix with / as _>.state.yaml in the working folder
    state_period: float = 10.0  # s between state saves
    status_period: float = 1.0  # s between status messages
    hold_back: float = 0.0  # s a device pose may wait for the joint states of its corrected time (0: none)


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session settings; `--connect`/`--listen` on the CLI add endpoints."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = True
    # A Zenoh JSON5 config file (TLS, authentication, access control, ...) loaded first, the keys above on top;
    # resolved against the config file's folder. `--zenoh-config` on the CLI overrides it.
    config_file: Path | None = None


@dataclass(frozen=True)
class NavConfig:
    """The navigation outputs: the floor-aligned ``map`` frame (REP-105) and what a navigation stack consumes."""

    map_frame: str = "map"  # the navigation map's frame name on the wire (z up, the floor at z = 0)
    transform_tolerance: float = 0.5  # s: map -> odom is stamped this far after the time it was computed for
    tf_rate: float = 20.0  # Hz: map -> odom is re-sent this often, whether or not a device pose came
    publish_odom: bool = False  # also publish a continuous odom -> footprint from the device


ROS_PROFILES = ("slamcal", "bridge", "rmw_zenoh")
SLAMCAL, BRIDGE, RMW_ZENOH = ROS_PROFILES


@dataclass(frozen=True)
class RosTopicsConfig:
    """The ROS topic name of each stream (bridge and rmw_zenoh profiles), under ``ros.namespace``."""

    device_pose: str = "/device/pose"  # in, geometry_msgs/msg/PoseStamped
    joint_states: str = "/joint_states"  # in, sensor_msgs/msg/JointState
    odom: str = "/odom"  # in, nav_msgs/msg/Odometry
    floor: str = "/floor"  # in, shape_msgs/msg/Plane
    initialpose: str = "/initialpose"  # in, geometry_msgs/msg/PoseWithCovarianceStamped
    device_points: str = "/device/points"  # in, sensor_msgs/msg/PointCloud2
    footprint_pose: str = "/footprint/pose"  # out, geometry_msgs/msg/PoseWithCovarianceStamped
    pose: str = "/pose"  # out, geometry_msgs/msg/PoseWithCovarianceStamped (latched)
    tf: str = "/tf"  # out, tf2_msgs/msg/TFMessage
    map: str = "/map"  # out, nav_msgs/msg/OccupancyGrid (latched)
    calibration: str = "/slamcal/calibration"  # out, geometry_msgs/msg/PoseWithCovarianceStamped (latched)
    status: str = "/slamcal/status"  # out, std_msgs/msg/String holding the status JSON


@dataclass(frozen=True)
class RosConfig:
    """How slamcal's streams meet ROS 2 on Zenoh."""

    profile: str = "slamcal"  # slamcal (<prefix>/... keys), bridge (zenoh-bridge-ros2dds) or rmw_zenoh
    namespace: str = ""  # the ROS namespace of slamcal's topics and node (bridge and rmw_zenoh)
    domain_id: int = 0  # ROS_DOMAIN_ID (rmw_zenoh)
    topics: RosTopicsConfig = field(default_factory=RosTopicsConfig)


@dataclass(frozen=True)
class CaptureTarget:
    """The 1-sigma each parameter of X must reach before a guided capture stops."""

    translation: float = 0.001  # m, for tx ty tz
    rotation: float = 0.001  # rad, for rx ry rz


@dataclass(frozen=True)
class CaptureConfig:
    """Guided capture (`slamcal capture`): the targets, the motions it may ask for, how often it looks."""

    target: CaptureTarget = field(default_factory=CaptureTarget)
    joints: tuple[str, ...] | None = None  # joints it may move; None: every joint on the footprint-mount chain
    base: bool = True  # it may ask the base to turn in place and drive (needs /odom)
    max_amplitude: float = 1.0  # rad (m for prismatic joints): a joint sweeps at most this far from standing
    turn_angle: float = 1.5708  # rad: one base turn in place
    drive_distance: float = 1.0  # m: one straight drive
    update_interval: float = 1.0  # s of data between guidance updates
    update_samples: int = 250  # device poses an update looks at (a subsample, so each costs little)
    max_duration: float = 300.0  # s of data: stop and say what was not reached


@dataclass(frozen=True)
class VerifyTolerance:
    """Pass / fail bounds of `slamcal verify`."""

    circle_radius: float = 0.005  # m: the footprint's circle radius during a turn in place
    closure: float = 0.02  # m: footprint closure error of a closed drive
    residual_ratio: float = 3.0  # hand-eye residuals (RMS, whitened) over the noise the calibration claims


@dataclass(frozen=True)
class VerifyConfig:
    """`slamcal verify`."""

    tolerance: VerifyTolerance = field(default_factory=VerifyTolerance)


@dataclass(frozen=True)
class Config:
    """A whole slamcal config file."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    extrinsic_guess: ExtrinsicGuess | None = None
    floor: FloorConfig | None = None
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    nav: NavConfig = field(default_factory=NavConfig)
    ros: RosConfig = field(default_factory=RosConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    source: Path | None = None  # the file this was read from (not a YAML key)

    @classmethod
    def from_yaml(cls, path: str | Path) -> Config:
        """Read and check a config file.

        Raises:
            ConfigError: the file is missing or not YAML, a key is unknown or
                of the wrong type, or the URDF it names does not exist.
        """
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {_first_line(exc)}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a text file") from None
        if data is None:
            data = {}
        return cls.from_dict(data, where=str(path), base=path.parent)

    @classmethod
    def from_dict(cls, data: Any, where: str = "<config>", base: Path | None = None) -> Config:
        """Build a config from a parsed YAML mapping (see ``from_yaml``)."""
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a mapping at the top level, got {type(data).__name__}")
        config = _build(cls, data, where, prefix="")
        robot = config.robot
        if robot.urdf is not None:
            urdf = robot.urdf if robot.urdf.is_absolute() or base is None else (base / robot.urdf)
            if not urdf.is_file():
                raise ConfigError(f"{where}: robot.urdf: file not found: {urdf}")
            robot = dataclasses.replace(robot, urdf=urdf.resolve())
        floor = config.floor
        if floor is not None:
            norm = math.sqrt(sum(c * c for c in floor.normal))
            if norm < 1e-9:
                raise ConfigError(f"{where}: floor.normal: a zero vector has no direction")
            floor = FloorConfig(tuple(c / norm for c in floor.normal), floor.offset / norm)  # type: ignore[arg-type]
        guess = config.extrinsic_guess
        if guess is not None:
            norm = math.sqrt(sum(c * c for c in guess.rotation_xyzw))
            if abs(norm - 1.0) > 0.01:
                raise ConfigError(
                    f"{where}: extrinsic_guess.rotation_xyzw: not a unit quaternion (norm {norm:.4f})"
                )
            guess = ExtrinsicGuess(guess.translation, tuple(c / norm for c in guess.rotation_xyzw))  # type: ignore[arg-type]
        zenoh = config.zenoh
        if zenoh.config_file is not None and base is not None and not zenoh.config_file.is_absolute():
            zenoh = dataclasses.replace(zenoh, config_file=base / zenoh.config_file)
        check_ros(config.ros, where)
        return dataclasses.replace(
            config, robot=robot, floor=floor, extrinsic_guess=guess, zenoh=zenoh,
            source=Path(where) if base is not None else None,
        )

    def to_dict(self) -> dict[str, Any]:
        """The config as plain YAML-ready data (paths as strings, tuples as lists)."""
        out = to_plain(self)
        out.pop("source", None)
        return out


def check_ros_name(name: str, what: str, *, namespace: bool = False) -> str:
    """A ROS name (a topic, or with ``namespace`` a namespace, which may be empty) checked by ROS's rules.

    Letters, digits, ``_`` and ``/`` separators; no empty token (``//``), no
    trailing ``/``, no token starting with a digit. Leading ``/`` optional.

    Raises:
        ConfigError: naming ``what``.
    """
    tokens = name.strip("/").split("/") if name.strip("/") else []
    problem = None
    if not tokens and not namespace:
        problem = "a topic name must not be empty"
    elif name.endswith("/") and name != "/":
        problem = "no trailing '/'"
    elif "//" in name:
        problem = "empty token ('//')"
    for token in tokens:
        if problem:
            break
        if not token or not all(c.isascii() and (c.isalnum() or c == "_") for c in token):
            problem = f"token {token!r}: only letters, digits and '_' allowed"
        elif token[0].isdigit():
            problem = f"token {token!r} starts with a digit"
    if problem:
        raise ConfigError(f"{what}: {name!r} is not a valid ROS {'namespace' if namespace else 'name'}: {problem}")
    return name


def check_ros(ros: RosConfig, where: str = "<config>") -> RosConfig:
    """The ``ros`` section checked: a known profile, ROS names, a domain id ROS accepts.

    Raises:
        ConfigError: naming the key.
    """
    if ros.profile not in ROS_PROFILES:
        raise ConfigError(f"{where}: ros.profile: expected one of {', '.join(ROS_PROFILES)}, got {ros.profile!r}")
    if not 0 <= ros.domain_id <= 232:
        raise ConfigError(f"{where}: ros.domain_id: expected 0 to 232 (ROS_DOMAIN_ID), got {ros.domain_id}")
    check_ros_name(ros.namespace, f"{where}: ros.namespace", namespace=True)
    for f in dataclasses.fields(RosTopicsConfig):
        check_ros_name(getattr(ros.topics, f.name), f"{where}: ros.topics.{f.name}")
    return ros


def _first_line(exc: Exception) -> str:
    return " ".join(str(exc).split())[:200]


def _build(cls: type, data: dict, where: str, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
    for key in data:
        if key not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(f"{where}: unknown key '{prefix}{key}' (known here: {known})")
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _coerce(hints[key], value, where, f"{prefix}{key}")
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, where: str, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if value is None:
            return None
        return _coerce(inner[0], value, where, key)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: '{key}' must be a mapping, got {_describe(value)}")
        return _build(hint, value, where, prefix=f"{key}.")
    if hint is Path:
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{where}: '{key}' must be a file path, got {_describe(value)}")
        return Path(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: '{key}' must be true or false, got {_describe(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where}: '{key}' must be a finite number, got {_describe(value)}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: '{key}' must be an integer, got {_describe(value)}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: '{key}' must be a string, got {_describe(value)}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: '{key}' must be a list, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: '{key}' must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(a, v, where, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: '{key}' must be a mapping, got {_describe(value)}")
        return {
            _coerce(args[0], k, where, f"{key} (a name)"): _coerce(args[1], v, where, f"{key}.{k}")
            for k, v in value.items()
        }
    raise TypeError(f"config field {key}: unsupported type {hint}")  # a programming error


def _describe(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text[:60]}"
