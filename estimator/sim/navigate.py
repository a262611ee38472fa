"""The navigate scenario's world: the navigation map, the device's maps, the tracking loss, the initial pose.

The robot tours a building (``estimator.sim.scenarios``) in the navigation
map ``map`` (REP-105: z up, the floor at z = 0); its wheel odometry drifts
(distance scale off by 1-2 %, turning by 1-3 %, each sign and size drawn
from the seed). The device works in maps of its own, each y-up with an
arbitrary origin and heading: about halfway (centred on the leg driven
then) it loses tracking (no device pose, no floor) and comes back in a new
map. ``NavDraws`` holds what the seed draws,
``TrackingLoss`` where the loss falls on the device grid; the functions
give each device stamp and each floor message its map segment, move poses
into the map current at their time, and compute the truths written beside
the session: ``map -> footprint`` at every device-grid stamp (the loss
included), ``map -> odom`` at every odometry stamp, the initial pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.core import poses
from estimator.errors import InputError
from estimator.sim.sampling import planar

INITIAL_POSE_TOPIC = "/initialpose"
NAV_MAP_FRAME = "map"  # nav.map_frame's default: the frame_id of /initialpose
INITIAL_POSE_AT = 1.0  # s after the start: the initial pose's time (the robot still stands)
INITIAL_POSE_STD = (0.01, 0.01, 0.01)  # m, m, rad: x, y, yaw sigma the initial pose claims (its value is exact)
DISTANCE_SCALE_ERROR = (0.01, 0.02)  # the odometry's distance scale is off by this much (drawn, signed)
TURNING_SCALE_ERROR = (0.01, 0.03)  # and its turning scale by this much
MIN_MAP_TURN = math.radians(30.0)  # the new device map turns at least this much from the old one
MAP_SHIFT = (1.0, 4.0)  # m: and its origin moves this far along the floor
MAP_RISE = (0.2, 1.0)  # m: and this far up or down (so the floor's height in it differs)


@dataclass(frozen=True)
class NavDraws:
    """What the seed decides for navigate (its own seed stream, drawn in this order by ``draw_navigation``)."""

    map_T_odom: np.ndarray  # (4, 4) planar: the odometry's origin in the navigation map (the start pose)
    devicemap_T_map: np.ndarray  # (2, 4, 4): the navigation map in each device map (y-up), before and after
    odom_scale: tuple[float, float]  # the odometry's distance and turning scale (1 + error)

    def floor_coef(self, segment: int) -> np.ndarray:
        """The true floor ``[a, b, c, d]`` in device map ``segment`` (unit normal up, the device map's +y)."""
        T = self.devicemap_T_map[segment]
        normal = T[:3, 2]
        return np.array([*normal, -normal @ T[:3, 3]])

    def map_T_devicemap(self, segment: int) -> np.ndarray:
        """T_map_devicemap of device map ``segment``."""
        return poses.inverse(self.devicemap_T_map[segment])


def _y_up(yaw: float, offset: np.ndarray) -> np.ndarray:
    """devicemap_T_map of a y-up device map: map's z goes to the device map's +y, then a yaw and an offset."""
    T = np.eye(4)
    T[:3, :3] = (Rotation.from_rotvec([-math.pi / 2, 0, 0]) * Rotation.from_rotvec([0, 0, yaw])).as_matrix()
    T[:3, 3] = offset
    return T


def draw_navigation(rng: np.random.Generator, signs: np.ndarray, odom_drift: float | None, noise: bool) -> NavDraws:
    """The navigation map's odometry origin, the two device maps and the odometry's scales, from ``rng``.

    Args:
        rng: navigate's own seed stream.
        signs: (2,) signs of the distance and turning scale errors (the seed's, as every scenario's).
        odom_drift: both scale errors' size when given; None: drawn (``DISTANCE_SCALE_ERROR``,
            ``TURNING_SCALE_ERROR``).
        noise: False: exact odometry (both scales 1).
    """
    map_T_odom = planar(np.array([rng.uniform(-5.0, 5.0)]), np.array([rng.uniform(-5.0, 5.0)]),
                        np.array([rng.uniform(-math.pi, math.pi)]))[0]
    yaw0 = rng.uniform(-math.pi, math.pi)
    offset0 = rng.uniform(-3.0, 3.0, 3)
    turn = rng.choice([-1.0, 1.0]) * rng.uniform(MIN_MAP_TURN, math.pi)
    along = rng.uniform(-math.pi, math.pi)  # the shift's direction along the floor (device map x-z)
    shift = rng.uniform(*MAP_SHIFT) * np.array([math.cos(along), 0.0, math.sin(along)])
    shift[1] = rng.choice([-1.0, 1.0]) * rng.uniform(*MAP_RISE)
    offset1 = offset0 + shift
    devicemap_T_map = np.stack([_y_up(yaw0, offset0), _y_up(yaw0 + turn, offset1)])
    distance = rng.uniform(*DISTANCE_SCALE_ERROR)
    turning = rng.uniform(*TURNING_SCALE_ERROR)
    if odom_drift is not None:
        distance = turning = odom_drift
    if not noise:
        distance = turning = 0.0
    scale = (1.0 + float(signs[0]) * distance, 1.0 + float(signs[1]) * turning)
    return NavDraws(map_T_odom, devicemap_T_map, scale)


@dataclass(frozen=True)
class TrackingLoss:
    """Where the device is lost: no device pose strictly between two device-grid stamps [ns from the start]."""

    last_ns: int  # the last device pose before the loss (in the first device map)
    first_ns: int  # the first device pose after it: the relocalization (in the new device map)

    def segment(self, rel_ns: np.ndarray) -> np.ndarray:
        """The device map segment (0 before, 1 from the relocalization on) of times [ns from the start]."""
        return (np.asarray(rel_ns) >= self.first_ns).astype(int)

    def lost(self, rel_ns: np.ndarray) -> np.ndarray:
        """True for times [ns from the start] inside the loss (no device pose, no floor)."""
        rel_ns = np.asarray(rel_ns)
        return (rel_ns > self.last_ns) & (rel_ns < self.first_ns)


def loss_start(drives: list[tuple[float, float, float, float]], t_end: float, seconds: float) -> float:
    """When the loss begins by default [s from the start]: centred on the leg whose middle is nearest halfway.

    While the base drives straight, so that the odometry carries the robot
    through the loss (a loss in a turn costs the turning scale's error instead).
    """
    if not drives:
        return t_end / 2 - seconds / 2
    middle = min(((a + b) / 2 for a, b, _, _ in drives), key=lambda m: abs(m - t_end / 2))
    return middle - seconds / 2


def tracking_loss(dev_rel: np.ndarray, t_end: float, seconds: float, at: float) -> TrackingLoss:
    """The loss: from the device stamp nearest ``at`` [s], ``seconds`` long (to the first stamp that far on).

    Raises:
        InputError: the loss is not within the session with 5 s of tracking before and after it.
    """
    if not (math.isfinite(seconds) and seconds > 0.0):
        raise InputError(f"simulate: tracking_loss must be a positive number of seconds, got {seconds}")
    if not (math.isfinite(at) and at >= 5.0 and at + seconds <= t_end - 5.0):
        raise InputError(f"simulate: tracking_loss {seconds:g} s from {at:.1f} s leaves less than 5 s of tracking "
                         f"before or after it in a {t_end:.1f} s session (tracking_loss_at, tracking_loss)")
    dev_rel = np.asarray(dev_rel, dtype=np.int64)
    last = int(dev_rel[np.argmin(np.abs(dev_rel - round(at * 1e9)))])
    first = int(dev_rel[min(np.searchsorted(dev_rel, last + round(seconds * 1e9)), len(dev_rel) - 1)])
    return TrackingLoss(last, first)


def into_device_maps(T: np.ndarray, segment: np.ndarray, draws: NavDraws) -> np.ndarray:
    """Poses (N, 4, 4) given in the first device map, each moved into the device map of its ``segment``."""
    out = T.copy()
    change = draws.devicemap_T_map[1] @ poses.inverse(draws.devicemap_T_map[0])
    later = np.asarray(segment) == 1
    out[later] = change @ T[later]
    return out


def map_odom_truth(draws: NavDraws, true_odom_T_footprint: np.ndarray, odom_T: np.ndarray) -> np.ndarray:
    """The true map -> odom (N, 4, 4) at each odometry message: the true footprint in map, the odometry undone."""
    return draws.map_T_odom @ true_odom_T_footprint @ poses.inverse(odom_T)


def initial_pose(draws: NavDraws, true_odom_T_footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The /initialpose: map_T_footprint (4, 4), exact, and its claimed 6x6 covariance (ROS order, map axes)."""
    cov = np.zeros((6, 6))
    sx, sy, syaw = INITIAL_POSE_STD
    cov[0, 0], cov[1, 1], cov[5, 5] = sx**2, sy**2, syaw**2
    return draws.map_T_odom @ true_odom_T_footprint, cov


def planar_of(T: np.ndarray) -> tuple[float, float, float]:
    """x, y [m] and yaw [rad] of a z-up pose."""
    return float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0]))


def odometry_drift(map_odom: np.ndarray, odom_T: np.ndarray, odom_rel_true: np.ndarray,
                   t_from: float, t_to: float) -> tuple[float, float]:
    """How far dead reckoning on the written odometry from ``t_from`` to ``t_to`` [s] ends from the truth.

    The footprint that keeps the true map -> odom of ``t_from`` against the one
    with the true map -> odom of ``t_to``, at ``t_to``: horizontal [m] and yaw
    [rad] error, taken at the odometry messages nearest the two times.
    """
    a = int(np.argmin(np.abs(odom_rel_true - t_from)))
    b = int(np.argmin(np.abs(odom_rel_true - t_to)))
    reckoned = map_odom[a] @ odom_T[b]
    true = map_odom[b] @ odom_T[b]
    xa, ya, yawa = planar_of(reckoned)
    xb, yb, yawb = planar_of(true)
    return math.hypot(xa - xb, ya - yb), abs(math.remainder(yawa - yawb, 2 * math.pi))


def navigation_doc(draws: NavDraws, loss: TrackingLoss, start_ns: int, end_ns: int, seconds: float,
                   drift: tuple[float, float], initial: dict[str, Any] | None) -> dict[str, Any]:
    """truth/scenario.yaml's ``navigation`` section (stamps in seconds, and in ns where exactness matters)."""
    last, first = start_ns + loss.last_ns, start_ns + loss.first_ns
    segments = [(start_ns, last), (first, end_ns)]
    return {
        "map_frame": NAV_MAP_FRAME,
        "map_T_odom_start": poses.to_tq_dict(draws.map_T_odom),
        "odom_scale": {"distance": draws.odom_scale[0], "turning": draws.odom_scale[1]},
        "device_maps": [
            {"segment": k, "t0": a / 1e9, "t1": b / 1e9, "t0_ns": int(a), "t1_ns": int(b),
             "T_map_devicemap": poses.to_tq_dict(draws.map_T_devicemap(k)),
             "floor_coef": [float(v) for v in draws.floor_coef(k)]}
            for k, (a, b) in enumerate(segments)
        ],
        "tracking_loss": {"last_pose": last / 1e9, "first_pose": first / 1e9, "last_pose_ns": int(last),
                          "first_pose_ns": int(first), "duration": float(seconds),
                          "odometry_drift": float(drift[0]), "odometry_yaw_drift": float(drift[1])},
        "relocalization": first / 1e9,
        "relocalization_ns": int(first),
        "initial_pose": initial,
    }


__all__ = ["INITIAL_POSE_TOPIC", "NAV_MAP_FRAME", "NavDraws", "TrackingLoss", "draw_navigation", "initial_pose",
           "into_device_maps", "loss_start", "map_odom_truth", "navigation_doc", "odometry_drift", "planar_of",
           "tracking_loss"]
