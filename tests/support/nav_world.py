"""A synthetic world for the navigation map: a robot driving in ``map``, its odometry, the device's maps.

The robot's footprint follows a planar path in the navigation map (a drive
with turns); its wheel odometry integrates the true steps with scale errors
(distance, turning); the device sees the footprint in y-up device maps
(``devicemap_T_map``), one per map segment. Everything is exact unless noise
is asked for, so a test can tell the localizer's arithmetic from its
estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.core.events import Event
from estimator.core.interface import FloorSample, FootprintEstimate, InitialPose, OdomSample
from estimator.solve import navframe as nf

FOOTPRINT_COV = np.diag([1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6])  # ROS order, device-map axes: 1 mm, 1 mrad


def y_up(yaw: float, offset: tuple[float, float, float]) -> np.ndarray:
    """``devicemap_T_map`` of a y-up device map: map's z is the device map's +y, turned by ``yaw``, moved."""
    T = np.eye(4)
    T[:3, :3] = (Rotation.from_rotvec([-math.pi / 2, 0, 0]) * Rotation.from_rotvec([0, 0, yaw])).as_matrix()
    T[:3, 3] = offset
    return T


def floor_of(devicemap_T_map: np.ndarray) -> np.ndarray:
    """The floor ``z = 0`` of map in a device map, [a, b, c, d], normal up."""
    n = devicemap_T_map[:3, 2]
    return np.array([*n, -float(n @ devicemap_T_map[:3, 3])])


def tour(t: float) -> nf.Planar:
    """The true footprint in map at time t [s from the start]: still 2 s, then a drive that curves, at 0.4 m/s."""
    s = max(t - 2.0, 0.0)
    yaw0 = 0.3
    # Heading: a slow left turn, then right: yaw(s) = yaw0 + 0.6 sin(0.1 s).
    yaw = yaw0 + 0.6 * math.sin(0.1 * s)
    # Position: integrate 0.4 m/s along the heading (closed form by fine sums is enough for a test).
    n = max(int(s / 0.01), 0)
    x, y = 1.0, 2.0
    if n:
        ss = (np.arange(n) + 0.5) * (s / n)
        h = yaw0 + 0.6 * np.sin(0.1 * ss)
        x += float(np.sum(0.4 * np.cos(h)) * (s / n))
        y += float(np.sum(0.4 * np.sin(h)) * (s / n))
    return x, y, nf.wrap(yaw)


@dataclass
class World:
    """Streams of one run: odometry at ``odom_rate``, footprints at ``device_rate`` with maps and losses.

    Attributes:
        start: the first stamp [s] (robot and device clocks are one).
        duration: s.
        maps: ``devicemap_T_map`` of each map segment.
        switches: stamps [s] from which the next map holds.
        losses: (t0, t1): no footprint in [t0, t1).
        distance_scale, turning_scale: the odometry's (1 + error).
    """

    start: float = 50.0
    duration: float = 40.0
    device_rate: float = 30.0
    odom_rate: float = 50.0
    odom_phase: float = 0.007
    maps: list[np.ndarray] = field(default_factory=lambda: [y_up(0.7, (0.5, -1.2, 0.3))])
    switches: list[float] = field(default_factory=list)
    losses: list[tuple[float, float]] = field(default_factory=list)
    distance_scale: float = 1.0
    turning_scale: float = 1.0

    def truth(self, t: float) -> nf.Planar:
        return tour(t - self.start)

    def odometry(self) -> list[tuple[float, nf.Planar]]:
        """(stamp, odom_T_footprint planar) at ``odom_rate``: true steps scaled, integrated from the origin."""
        stamps = self.start + self.odom_phase + np.arange(0.0, self.duration, 1.0 / self.odom_rate)
        out = [(float(stamps[0]), nf.IDENTITY)]
        prev = self.truth(float(stamps[0]))
        for t in stamps[1:]:
            cur = self.truth(float(t))
            d = nf.between(prev, cur)
            d = (d[0] * self.distance_scale, d[1] * self.distance_scale, d[2] * self.turning_scale)
            out.append((float(t), nf.compose(out[-1][1], d)))
            prev = cur
        return out

    def map_index(self, t: float) -> int:
        return sum(t >= s for s in self.switches)

    def footprint(self, t: float) -> np.ndarray:
        """``T_devicemap_footprint`` at t, in the map current then."""
        return self.maps[self.map_index(t)] @ nf.lift(self.truth(t))

    def device_stamps(self) -> list[float]:
        stamps = self.start + np.arange(0.0, self.duration, 1.0 / self.device_rate)
        return [float(t) for t in stamps if not any(a <= t < b for a, b in self.losses)]

    def events(self) -> list[tuple[float, str, object]]:
        """Every input in stamp order: ("odom", OdomSample) and ("pose", (FootprintEstimate, event))."""
        items: list[tuple[float, str, object]] = []
        for t, o in self.odometry():
            items.append((t, "odom", OdomSample(t, "odom", "base_footprint", nf.lift(o))))
        prev = None
        for t in self.device_stamps():
            event = Event.GAP if prev is not None and t - prev > 0.5 else Event.OK
            prev = t
            items.append((t, "pose", (FootprintEstimate(t, "map", self.footprint(t), FOOTPRINT_COV, robot_stamp=t),
                                      event)))
        items.sort(key=lambda x: (x[0], x[1] != "odom"))
        return items

    def initial_pose(self, t: float, sigma: float = 0.01) -> InitialPose:
        cov = np.zeros((6, 6))
        cov[0, 0] = cov[1, 1] = cov[5, 5] = sigma**2
        return InitialPose(t, "map", nf.lift(self.truth(t)), cov)

    def floor(self, t: float) -> FloorSample:
        return FloorSample(t, floor_of(self.maps[self.map_index(t)]))


def run(nav: nf.NavFrame, world: World, *, initial_at: float | None = None, floors: float | None = None,
        until: float | None = None, on_update=None) -> list[tuple[float, str, object]]:
    """Feed a world to a localizer (the daemon's order: odometry, then poses, robot time from odometry).

    Args:
        nav: the localizer.
        world: the streams.
        initial_at: send an initial pose of the truth stamped then, right after the first footprint at or after it.
        floors: period [s] of floor messages (each the map current then), or None.
        until: stop at this stamp.
        on_update: called with (stamp, kind, update) for every update.

    Returns:
        (stamp, kind, update) of every non-empty update.
    """
    out = []
    next_floor = world.start if floors is not None else math.inf
    sent_initial = initial_at is None
    for t, kind, item in world.events():
        if until is not None and t >= until:
            break
        if t >= next_floor:
            if not any(a <= t < b for a, b in world.losses):  # the device sees no floor while lost
                nav.on_floor(world.floor(t))
            next_floor += floors  # type: ignore[operator]
        if kind == "odom":
            upd = nav.on_odom(item)  # type: ignore[arg-type]
        else:
            answer, event = item  # type: ignore[misc]
            upd = nav.on_footprint(answer, event)
            if not sent_initial and t >= initial_at:  # type: ignore[operator]
                sent_initial = True
                out.append((t, "initial", nav.on_initial_pose(world.initial_pose(initial_at))))  # type: ignore[arg-type]
        if upd is not None:
            out.append((t, kind, upd))
            if on_update is not None:
                on_update(t, kind, upd)
    return out


__all__ = ["FOOTPRINT_COV", "World", "floor_of", "run", "tour", "y_up"]
