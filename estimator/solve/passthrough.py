"""The pass-through estimator: the uncorrected footprint with a fixed X.

``map_T_footprint = map_T_device * X^-1 * footprint_T_mount(q)^-1``, joints
interpolated at each device stamp; the base class of the online estimator
(``solve.online``), which shares its input buffers and timing.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from typing import Any

import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.events import Event
from estimator.core.interface import (
    CalibrationEstimate,
    DevicePose,
    FloorSample,
    FootprintEstimate,
    JointSample,
    OdomSample,
)
from estimator.core.kinematics import RobotModel
from estimator.errors import ConfigError
from estimator.timing.online import Shifts

log = logging.getLogger(__name__)

JOINTS_STOPPED = 1.0  # s without a joint state: hold-back stops waiting for them


def _X_matrix(calibration: Calibration) -> np.ndarray:
    return np.asarray(calibration.mount_T_device.matrix(), dtype=float)


class PassThroughEstimator:
    """The uncorrected footprint: ``map_T_footprint = map_T_device * X^-1 * footprint_T_mount(q)^-1``.

    X is fixed: from calib.yaml, else a restored state, else the config's
    ``extrinsic_guess`` (else identity). Joint positions are interpolated at
    each device stamp from a short buffer (the latest value of each joint is
    held beyond it; joints never reported stand at the config's standing pose).
    Odometry and floor are kept but not used.

    The footprint covariance is the device noise (config ``noise``) plus X's
    covariance turned into map axes (first order, lever-arm terms left out).

    Args:
        config: the slamcal config (robot, noise, extrinsic_guess).
        calibration: calib.yaml's content, or None.
        robot: the robot model (built from ``config.robot`` when None).
    """

    BUFFER_SECONDS = 2.0

    def __init__(self, config: Config, calibration: Calibration | None = None, robot: RobotModel | None = None) -> None:
        self.robot = robot or RobotModel(config.robot)
        self.mount_frame = config.robot.mount_frame
        self._explicit = calibration is not None
        if calibration is not None:
            if calibration.mount_frame and calibration.mount_frame != self.mount_frame:
                raise ConfigError(
                    f"calibration: mount_frame '{calibration.mount_frame}' differs from the config's "
                    f"robot.mount_frame '{self.mount_frame}'"
                )
            self.X = _X_matrix(calibration)
            self.X_cov = np.asarray(calibration.covariance, dtype=float).reshape(6, 6)
            self.source = "calibration"
        elif config.extrinsic_guess is not None:
            g = config.extrinsic_guess
            self.X = poses.from_tq(np.asarray(g.translation), np.asarray(g.rotation_xyzw))
            self.X_cov = np.diag([0.05**2] * 3 + [0.05**2] * 3)
            self.source = "extrinsic_guess"
        else:
            log.warning("no --calibration and no extrinsic_guess: X = identity")
            self.X = np.eye(4)
            self.X_cov = np.diag([0.1**2] * 3 + [0.1**2] * 3)
            self.source = "identity"
        self._X_inv = poses.inverse(self.X)
        # Robot stamps onto the device clock (the interface reference (docs/interface.md): device - robot
        # = time_offset); a joint state stamped u shows the joints of device time u + time_offset -
        # joint_latency. From calib.yaml when it has them (``Calibration.timing``), else the config's
        # time section.
        # Buffers keep robot stamps as they came; ``shifts`` (one tuple, swapped at once when an
        # online estimate changes) puts them on the device clock when they are looked up.
        self.time_offset = float(config.time.offset)
        self.joint_latency = float(config.time.joint_latency)
        self.time_offset_std: float | None = None
        self.joint_latency_std: float | None = None
        self.timing_source = "config"
        timing = calibration.timing if calibration is not None else None
        if timing is not None:
            self.time_offset = timing.time_offset
            self.joint_latency = timing.joint_latency
            self.time_offset_std = timing.time_offset_std
            self.joint_latency_std = timing.joint_latency_std
            self.timing_source = "calibration"
        self.shifts = Shifts(self.time_offset, self.time_offset - self.joint_latency)
        n = config.noise
        self._device_cov = np.diag([n.device_translation**2] * 3 + [n.device_rotation**2] * 3)
        self._joints: collections.deque[tuple[float, dict[str, float]]] = collections.deque(maxlen=1000)
        self._latest: dict[str, float] = {}
        self._last_joint_stamp: float | None = None
        self._last_joint_arrival = -math.inf  # time.monotonic() of the last joint state
        self._odom: OdomSample | None = None
        self._floor: list[float] | None = None
        self._map_segment = 0  # the device's map segment (``on_map_segment``); its floor in ``_floors``
        self._floors: dict[int, list[float]] = {}
        self._last_stamp = 0.0
        self._frame = "map"
        self.poses = 0
        self.restored_poses = 0

    # inputs

    def on_joints(self, joints: JointSample) -> None:
        """Buffer joint positions (a clock reset empties the buffer; the latest values stay held)."""
        if joints.event == Event.CLOCK_RESET:
            self._joints.clear()
        values = dict(zip(joints.names, (float(v) for v in joints.positions)))
        self._latest.update(values)
        self._last_joint_stamp = joints.stamp
        self._last_joint_arrival = time.monotonic()
        self._joints.append((joints.stamp, values))
        while len(self._joints) > 2 and self._joints[0][0] < joints.stamp - self.BUFFER_SECONDS:
            self._joints.popleft()

    def on_odom(self, odom: OdomSample) -> None:
        """Hold the latest odometry, robot stamp as it came (not used by the pass-through)."""
        self._odom = odom

    def on_floor(self, floor: FloorSample) -> None:
        """Hold the latest floor plane (not used by the pass-through), the current map segment's."""
        self._floor = [float(v) for v in floor.coef]
        self._floors[self._map_segment] = self._floor

    def on_map_segment(self, segment: int) -> None:
        """The device's map is now map segment ``segment``: the floor held is that map's (None before one came).

        ``_floor`` is replaced, never mutated (the online estimator's answer path keys its cache on it).
        """
        if segment == self._map_segment:
            return
        self._map_segment = int(segment)
        self._floor = self._floors.get(self._map_segment)

    def joints_at(self, stamp: float) -> dict[str, float]:
        """Joint positions at a device stamp: linear between buffered samples, else the latest held.

        The buffer holds robot stamps: the one looked up is ``stamp - shifts.joints_at(stamp)``.
        """
        values = dict(self._latest)
        stamp = stamp - self.shifts.joints_at(stamp)
        buf = self._joints
        if len(buf) >= 2 and buf[0][0] <= stamp <= buf[-1][0]:
            # Few entries (2 s of joint states): a backward walk is fine.
            for i in range(len(buf) - 1, 0, -1):
                t0, a = buf[i - 1]
                t1, b = buf[i]
                if t0 <= stamp <= t1:
                    f = 0.0 if t1 <= t0 else (stamp - t0) / (t1 - t0)
                    for name, va in a.items():
                        vb = b.get(name)
                        values[name] = va if vb is None else va + f * (vb - va)
                    break
        return values

    def on_device_pose(self, pose: DevicePose) -> FootprintEstimate:
        """The uncorrected footprint at the pose's stamp."""
        footprint_T_mount = self.robot.footprint_T_mount(self.joints_at(pose.stamp))
        map_T_mount = pose.map_T_device @ self._X_inv
        map_T_footprint = map_T_mount @ poses.inverse(footprint_T_mount)
        R = map_T_mount[:3, :3]
        J = np.zeros((6, 6))
        J[0:3, 0:3] = R
        J[3:6, 3:6] = R
        cov = self._device_cov + J @ self.X_cov @ J.T
        self.poses += 1
        self._last_stamp = pose.stamp
        self._frame = pose.frame_id or self._frame
        return FootprintEstimate(pose.stamp, self._frame, map_T_footprint, cov, stamp_ns=pose.stamp_ns,
                                 robot_stamp=pose.stamp - self.shifts.odom_at(pose.stamp))

    def covered(self, stamp: float) -> bool:
        """True when joint states up to a device stamp (on the device clock) have arrived.

        Also True when none are coming: none ever, or none for ``JOINTS_STOPPED`` seconds (a pose
        held back for them would only wait out the hold-back).
        """
        last = self._last_joint_stamp
        if last is None or time.monotonic() - self._last_joint_arrival > JOINTS_STOPPED:
            return True
        return last + self.shifts.joints_at(stamp) >= stamp

    def joints_age(self) -> float | None:
        """Device time of the last pose minus that of the last joint state [s] (None: no joints yet)."""
        if self._last_joint_stamp is None:
            return None
        return self._last_stamp - (self._last_joint_stamp + self.shifts.joints_at(self._last_stamp))

    # outputs

    def timing(self) -> dict[str, Any]:
        """Clock offset and joint latency in use [s], their stds (None: not measured) and source."""
        return {"time_offset_s": self.time_offset, "time_offset_std_s": self.time_offset_std,
                "joint_latency_s": self.joint_latency, "joint_latency_std_s": self.joint_latency_std,
                "source": self.timing_source}

    def calibration(self) -> CalibrationEstimate:
        """The fixed X and its covariance (mount axes)."""
        return CalibrationEstimate(self._last_stamp, self.mount_frame, self.X, self.X_cov, self.timing())

    def health(self) -> dict[str, Any]:
        """``waiting`` before the first pose, ``degraded`` without joint states, else ``ok``."""
        if self.poses == 0:
            state = "waiting"
        elif self._last_joint_stamp is None:
            state = "degraded"  # no joint states: the standing pose stands in
        else:
            state = "ok"
        return {
            "state": state,
            "kind": "pass-through (uncorrected footprint, fixed X)",
            "x_source": self.source,
            "poses": self.poses + self.restored_poses,
            "time_offset_s": self.time_offset,
            "joint_latency_s": self.joint_latency,
            "timing": self.timing(),
            "joints_age_s": self.joints_age(),
            "floor": self._floor,
            "residuals": {},
            "solver_failures": 0,
        }

    def state(self) -> dict[str, Any]:
        """X, its covariance, counts, the latest joints and floor."""
        return {
            "mount_T_device": poses.to_tq_dict(self.X),
            "covariance": [[float(v) for v in row] for row in self.X_cov],
            "x_source": self.source,
            "poses": self.poses + self.restored_poses,
            "last_stamp": self._last_stamp,
            "map_frame": self._frame,
            "joints": {k: float(v) for k, v in self._latest.items()},
            "floor": self._floor,
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Resume from ``state()``'s output; all or nothing (raises on a malformed state)."""
        X, cov, source = self.X, self.X_cov, self.source
        if not self._explicit:  # a calib.yaml given now wins over a saved X
            X = poses.from_tq_dict(state["mount_T_device"])
            cov = np.asarray(state["covariance"], dtype=float).reshape(6, 6)
            if not np.all(np.isfinite(cov)):
                raise ValueError("covariance not finite")
            source = f"state ({state.get('x_source', '?')})"
        restored_poses = int(state.get("poses", 0))
        last_stamp = float(state.get("last_stamp", 0.0))
        frame = str(state.get("map_frame", "map"))
        joints = state.get("joints") or {}
        latest = {str(k): float(v) for k, v in joints.items() if self.robot.has_joint(str(k))}
        floor = state.get("floor")
        floor = None if floor is None else [float(v) for v in floor]
        self.X, self.X_cov, self._X_inv, self.source = X, cov, poses.inverse(X), source
        self.restored_poses, self._last_stamp, self._frame = restored_poses, last_stamp, frame
        self._latest, self._floor = latest, floor


__all__ = ["JOINTS_STOPPED", "PassThroughEstimator"]
