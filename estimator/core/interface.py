"""The estimator interface: what the daemon feeds an estimator and what it gets back.

The daemon (``wire.daemon``) and every estimator (``solve.passthrough``,
``solve.online``) depend on this module and it on neither. Samples are
validated before they arrive here (``io.validate``); poses are (4, 4)
homogeneous matrices, stamps seconds on the clock of the stream they came on.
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
    """

    stamp: float
    frame_id: str
    map_T_device: np.ndarray
    event: str = Event.OK


@dataclass(frozen=True)
class JointSample:
    """Validated joint positions by name [rad, m] (only joints the robot model has)."""

    stamp: float
    names: tuple[str, ...]
    positions: np.ndarray
    event: str = Event.OK


@dataclass(frozen=True)
class OdomSample:
    """Validated odometry: ``odom_T_footprint`` at ``stamp``."""

    stamp: float
    frame_id: str
    child_frame_id: str
    odom_T_footprint: np.ndarray
    event: str = Event.OK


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
    """

    stamp: float
    frame_id: str
    map_T_footprint: np.ndarray
    covariance_ros: np.ndarray
    calibration_changed: bool = False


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
# daemon calls it last, after the final ``state()``.


__all__ = [
    "CalibrationEstimate", "DevicePose", "Estimator", "FloorSample", "FootprintEstimate", "JointSample", "OdomSample",
]
