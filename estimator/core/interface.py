"""The estimator interface: what the daemon feeds an estimator and what it gets back.

The daemon (``wire.daemon``) and every estimator (``solve.passthrough``,
``solve.online``) depend on this module and it on neither. Samples are
validated before they arrive here (``io.validate``); poses are (4, 4)
homogeneous matrices, stamps seconds on the clock of the stream they came on.
Stamped samples also carry their header stamp exactly, as integer
nanoseconds (``stamp_ns``, None when unknown): float seconds resolve only
about 240 ns near today's epoch times, and an answer carries its input's
stamp to the nanosecond (``FootprintEstimate.stamp_ns``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from estimator.core.events import Event


@dataclass(frozen=True)
class DevicePose:
    """A validated device pose: ``map_T_device`` at ``stamp``.

    Attributes:
        stamp: header stamp [s].
        frame_id: the map frame (header.frame_id).
        map_T_device: (4, 4), unit rotation.
        event: ``io.validate`` stream verdict: ``ok``, ``gap``,
            ``relocalization_jump`` or ``relocalization_return``; or
            ``clock_reset`` (the stamps restarted more than ``CLOCK_RESET``
            seconds back: a new stream, history no longer applies).
        stamp_ns: the header stamp exactly [ns], or None.
    """

    stamp: float
    frame_id: str
    map_T_device: np.ndarray
    event: str = Event.OK
    stamp_ns: int | None = None


@dataclass(frozen=True)
class JointSample:
    """Validated joint positions by name [rad, m] (only joints the robot model has)."""

    stamp: float
    names: tuple[str, ...]
    positions: np.ndarray
    event: str = Event.OK
    stamp_ns: int | None = None  # the header stamp exactly [ns]


@dataclass(frozen=True)
class OdomSample:
    """Validated odometry: ``odom_T_footprint`` at ``stamp``."""

    stamp: float
    frame_id: str
    child_frame_id: str
    odom_T_footprint: np.ndarray
    event: str = Event.OK
    stamp_ns: int | None = None  # the header stamp exactly [ns]


@dataclass(frozen=True)
class FloorSample:
    """A floor plane in map, ``coef = [a, b, c, d]`` with a unit normal; ``stamp`` = arrival time [s]."""

    stamp: float
    coef: np.ndarray


@dataclass(frozen=True)
class FootprintEstimate:
    """The answer to one device pose.

    Attributes:
        stamp: the device stamp it answers [s].
        frame_id: the map frame.
        map_T_footprint: (4, 4).
        covariance_ros: (6, 6), ROS order (x, y, z, rot x, rot y, rot z), map axes.
        calibration_changed: X changed noticeably: publish /calibration now.
        stamp_ns: the device pose's ``stamp_ns`` it answers (exact); None: the
            daemon takes the pose's when ``stamp`` is the pose's.
        robot_stamp: the device stamp on the robot's clock (minus the clock offset in use) [s];
            None: the clocks are taken as one.
    """

    stamp: float
    frame_id: str
    map_T_footprint: np.ndarray
    covariance_ros: np.ndarray
    calibration_changed: bool = False
    stamp_ns: int | None = None
    robot_stamp: float | None = None


@dataclass(frozen=True)
class CalibrationEstimate:
    """The current X = mount_T_device (with drift).

    Attributes:
        stamp: the time it holds for [s] (the last device stamp; 0 before any).
        mount_frame: the URDF link X is expressed in.
        mount_T_device: (4, 4).
        covariance_ros: (6, 6), ROS order (tx, ty, tz, rx, ry, rz), mount axes
            (the layout of calib.yaml's ``covariance``).
        timing: the clock offset and joint latency in use (``PassThroughEstimator.timing``).
    """

    stamp: float
    mount_frame: str
    mount_T_device: np.ndarray
    covariance_ros: np.ndarray
    # time_offset_s, joint_latency_s, their stds, source: /calibration's attachment
    timing: dict[str, Any] | None = None


@dataclass(frozen=True)
class InitialPose:
    """A validated initial pose: where the robot's footprint is in the navigation map (RViz's "2D Pose Estimate").

    Attributes:
        stamp: header stamp on the robot's clock [s]; 0: now.
        frame_id: the navigation map frame (checked at the boundary).
        map_T_footprint: (4, 4), unit rotation.
        covariance_ros: (6, 6) ROS order (x, y, z, rot x, rot y, rot z), map axes; x, y and yaw are used.
    """

    stamp: float
    frame_id: str
    map_T_footprint: np.ndarray
    covariance_ros: np.ndarray


@dataclass(frozen=True)
class NavTransform:
    """One transform for ``<prefix>/tf``: ``parent_T_child`` at ``stamp`` (robot clock) [s]."""

    stamp: float
    parent: str
    child: str
    parent_T_child: np.ndarray


@dataclass(frozen=True)
class NavPose:
    """The planar footprint in the navigation map (``<prefix>/pose``).

    Attributes:
        stamp: on the robot's clock [s].
        frame_id: the navigation map frame.
        map_T_footprint: (4, 4), z = 0, no roll or pitch.
        covariance_ros: (6, 6) ROS order, map axes; x, y and yaw filled (their correlations too), the rest 0.
    """

    stamp: float
    frame_id: str
    map_T_footprint: np.ndarray
    covariance_ros: np.ndarray


@dataclass(frozen=True)
class NavUpdate:
    """What a ``Localizer`` call asks the daemon to do.

    Attributes:
        pose: publish on ``<prefix>/pose`` (kept for late joiners).
        transforms: publish on ``<prefix>/tf``, in order.
        resend: the transform the re-send timer repeats from now on (its stamp is replaced
            by the robot's latest time plus ``nav.transform_tolerance``); None: keep the last.
        map_segment: the device's map is now this map segment (a new one, or one seen
            before): the estimator is told (``on_map_segment``); None: unchanged.
        floors: floor planes held while tracking was lost, for the estimator now (they
            belong to the map the device came back in).
    """

    pose: NavPose | None = None
    transforms: tuple[NavTransform, ...] = ()
    resend: NavTransform | None = None
    map_segment: int | None = None
    floors: tuple[FloorSample, ...] = ()


@runtime_checkable
class Localizer(Protocol):
    """The navigation map over an estimator: what the daemon drives for ``<prefix>/tf``, ``/pose``, ``/initialpose``.

    Every method is called from the daemon's one worker thread, after the
    estimator has had the same input. Stamps: device stamps as the estimator
    gives them, robot stamps as the robot sent them. ``state()`` / ``restore()``
    as for ``Estimator``.
    """

    def on_footprint(self, answer: FootprintEstimate, event: str) -> NavUpdate:
        """The estimator's answer to a device pose (``event``: the pose's stream verdict)."""
        ...

    def on_odom(self, odom: OdomSample) -> NavUpdate | None:
        """Odometry in (robot clock)."""
        ...

    def on_robot_time(self, stamp: float) -> NavUpdate | None:
        """The robot's clock reached ``stamp`` (an odometry or joint-state stamp)."""
        ...

    def on_floor(self, floor: FloorSample) -> bool:
        """A floor plane in; True: hand it to the estimator now, False: held (tracking lost)."""
        ...

    def on_initial_pose(self, pose: InitialPose) -> tuple[NavUpdate | None, list[tuple[str, str]]]:
        """An initial pose in; the update and the notes on it as ``(reason, detail)``."""
        ...

    def tick(self, now: float) -> NavUpdate | None:
        """Called often (``now``: ``time.monotonic()``): tracking loss by the wall clock."""
        ...

    def state(self) -> dict[str, Any]:
        """What to save to resume later."""
        ...

    def restore(self, state: dict[str, Any]) -> None:
        """Resume from a saved state."""
        ...

    def health(self) -> dict[str, Any]:
        """For the status (``nav``): tracking, anchoring, segments."""
        ...


@runtime_checkable
class Estimator(Protocol):
    """What the daemon drives. Every method is called from the one worker thread.

    ``health()`` and ``calibration()`` are called often (several times per
    second): keep them cheap. ``state()`` returns plain YAML-able data (dicts,
    lists, floats, ints, strings); ``restore(state)`` takes what ``state()``
    gave (possibly from an older run) and may raise to refuse it. Unexpected
    exceptions from any method are counted and logged; the input is dropped
    and the daemon goes on.
    """

    def on_device_pose(self, pose: DevicePose) -> FootprintEstimate | None:
        """A device pose in; the footprint at its stamp out (None: no answer yet)."""
        ...

    def on_joints(self, joints: JointSample) -> None:
        """Joint positions in."""
        ...

    def on_odom(self, odom: OdomSample) -> None:
        """Odometry in."""
        ...

    def on_floor(self, floor: FloorSample) -> None:
        """A floor plane in."""
        ...

    def calibration(self) -> CalibrationEstimate:
        """The current X with its covariance."""
        ...

    def state(self) -> dict[str, Any]:
        """What to save to resume later."""
        ...

    def restore(self, state: dict[str, Any]) -> None:
        """Resume from a saved state."""
        ...

    def health(self) -> dict[str, Any]:
        """Health for the status.

        Returns:
            ``state`` (ok | waiting | degraded | failed), ``residuals`` (dict),
            ``solver_failures`` (int), anything else useful.
        """
        ...


# An estimator may also have ``close()`` (threads of its own to stop): the
# daemon calls it last, after the final ``state()``; and ``on_map_segment(segment)``:
# the device's map changed (a ``Localizer`` decided it), so a floor seen in another
# map does not hold.


__all__ = [
    "CalibrationEstimate", "DevicePose", "Estimator", "FloorSample", "FootprintEstimate", "InitialPose", "JointSample",
    "Localizer", "NavPose", "NavTransform", "NavUpdate", "OdomSample",
]
