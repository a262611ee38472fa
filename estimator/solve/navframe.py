"""The navigation map: a floor-aligned ``map`` over the device's own maps, ``map -> odom``, tracking loss.

Frames (the interface reference, docs/interface.md, "Navigation"):
``device_map`` is the device's own map, a new one (a new *map segment*) after
each relocalization; ``map`` is the navigation map (REP-105: z up, the floor
at z = 0, named ``nav.map_frame``); ``odom`` and ``footprint`` are the
odometry's frames. The device's map may be called ``map`` too: the two are
told apart by role (a device pose is in ``device_map``, an initial pose and
every output here in ``map``), never by name.

Per map segment s, ``T_map_devicemap(s) = lift(P_s) * L_s``:

- ``L_s`` (levelling: tilt and height) turns the device map's floor plane
  ``n . p + d = 0`` into ``z = 0``: the smallest rotation taking n to +z,
  then d up. The plane is the mean of the floor messages seen in that map;
  until one comes, the mean of its first footprints' planes (a footprint
  stands on the floor, its z axis up).
- ``P_s`` (x, y, yaw) is a ``gtsam.Pose2`` variable, one per segment, in a
  small graph of its own (``NavGraph``), with built-in factors only:
  an *anchor* (``PriorFactorPose2``: an initial pose; else the first
  footprint, which defines the origin and heading; or a saved state) and
  *continuity links* (``BetweenFactorPose2``): when the device comes back
  in a new map, its first footprint is where odometry carried the last one
  of the old map, within the odometry's drift over the stretch. Factors are
  kept in the device maps' terms (footprints, odometry) and linearised with
  the current ``L_s`` at each solve, so a better floor never moves an anchor.

Why a graph of its own, not the online estimator's: the segments' variables
must live for the whole run (the online smoother marginalises everything
older than ``daemon.lag`` and starts its window over at a relocalization),
they depend on the estimator only through its footprints (X's error reaches
them as footprint noise, to first order), the pass-through estimator and
offline smoothing need the same frames, and the graph is tiny (a variable
per relocalization): a full Levenberg-Marquardt solve with marginals is
cheap enough to run whenever an anchor, a link or a floor changes.

Outputs per footprint (``NavFrame.on_footprint``): the planar footprint in
``map`` with the covariance of x, y and yaw (the footprint's own, turned
into map axes, plus ``P_s``'s, moved to the footprint by the SE(2) lever),
stamped on the robot's clock; and ``map -> odom`` =
``T_map_footprint * T_odom_footprint^-1`` with the odometry interpolated at
that stamp (held back until odometry covering it has come), stamped
``nav.transform_tolerance`` later. A robot without odometry gets
``map -> footprint``; ``nav.publish_odom`` adds a continuous
``odom -> footprint`` made of the device's own motion (``map -> odom`` then
absorbs every correction).

Tracking loss: device poses stop while the robot's clock (odometry or joint
stamps) runs on for more than ``validation.max_gap``, or nothing comes for
``LOST_WALL`` s. ``map -> odom`` stays as it was (the daemon keeps re-sending
it), so odometry carries the robot; ``/pose`` follows odometry, its
covariance grown by ``OdomDrift`` (wheel odometry's scale errors
``noise.odom_distance_drift`` / ``odom_turn_drift``, systematic: they grow
with the distance and the angle, not their square roots). When the device
comes back after a gap (or its clock reset) the footprint is tested against
the odometry prediction (``same_map``): within the evidence, the same map
(nothing re-anchored, the device's footprint wins); else a new segment,
linked by continuity. Relocalization jumps (``io.validate``) always start
one; a return goes back to the map before the jump. A floor message that
comes while tracking is lost belongs to the map the device comes back in.

Everything runs on the daemon's worker thread (``core.interface.Localizer``);
the per-pose path is plain float and 3x3 arithmetic.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

import factors
from estimator.config import Config
from estimator.core import poses
from estimator.core.events import Event, Reason
from estimator.core.interface import (
    FloorSample,
    FootprintEstimate,
    InitialPose,
    NavPose,
    NavTransform,
    NavUpdate,
    OdomSample,
)

log = logging.getLogger(__name__)

STATE_FORMAT = 1
ODOM_BUFFER = 10.0  # s of odometry kept (interpolation at device stamps, initial poses back to this old)
FOOTPRINT_HISTORY = 2.0  # s of footprints kept (an initial pose is referred to the nearest)
FOOTPRINT_LEVEL = 30  # footprints averaged for a segment's levelling until its first floor message
FLOOR_RELEVEL_ANGLE = 1e-4  # rad: a floor mean that moved more than this re-solves the graph
FLOOR_RELEVEL_OFFSET = 1e-4  # m
DEFINITION_SIGMA = 1e-4  # m and rad: the first footprint's anchor (a definition, not a measurement)
MIN_VARIANCE = 1e-10  # m^2, rad^2: initial-pose variances below this are taken as this
SAME_MAP_CHI2 = 16.27  # 3-dof chi-square at 0.999: farther from the odometry prediction is another map
SAME_MAP_DISTANCE = 0.05  # m: ... unless this close (model slack)
SAME_MAP_ANGLE = 0.02  # rad
MAX_HELD_FLOORS = 1000  # floor messages kept for the map the device comes back in (the first ones)
LOST_WALL = 1.0  # s without a device pose by the wall clock (robot clock silent too): tracking lost
DEFER_LIMIT = 0.5  # s of robot time a map -> odom may wait for odometry covering its stamp
RESTART_ODOM_SLACK = 0.1  # s: after a restart, odometry from this soon after a footprint tells where the robot went
ROS_PLANAR = (0, 1, 5)  # x, y, yaw in a ROS covariance


# --------------------------------------------------------------------------- planar poses (x, y, yaw) as floats


Planar = tuple[float, float, float]
IDENTITY: Planar = (0.0, 0.0, 0.0)


def wrap(a: float) -> float:
    """An angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def planar(T: np.ndarray) -> Planar:
    """(x, y, yaw) of a 4x4 pose: its position's x, y and its x axis' heading in the xy plane."""
    return float(T[0, 3]), float(T[1, 3]), math.atan2(float(T[1, 0]), float(T[0, 0]))


def lift(p: Planar) -> np.ndarray:
    """The 4x4 pose of (x, y, yaw): z = 0, no roll or pitch."""
    c, s = math.cos(p[2]), math.sin(p[2])
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3] = p[0], p[1]
    return T


def compose(a: Planar, b: Planar) -> Planar:
    """``a * b`` in SE(2)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])


def inverse(a: Planar) -> Planar:
    """``a^-1`` in SE(2)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return -c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2])


def between(a: Planar, b: Planar) -> Planar:
    """``a^-1 * b``."""
    return compose(inverse(a), b)


def interpolate(a: Planar, b: Planar, f: float) -> Planar:
    """Linear in x, y and (the short way) in yaw; ``f`` in [0, 1]."""
    return a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), wrap(a[2] + f * wrap(b[2] - a[2]))


def lever(at: Planar, to: Planar) -> np.ndarray:
    """K (3, 3): a map-axes perturbation (dx, dy, dyaw) of a pose at ``at`` seen at ``to`` rigidly attached to it."""
    return np.array(((1.0, 0.0, -(to[1] - at[1])), (0.0, 1.0, to[0] - at[0]), (0.0, 0.0, 1.0)))


def _rot3(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


def body_covariance(p: Planar, world: np.ndarray) -> np.ndarray:
    """A covariance of (x, y, yaw) in map axes at ``p`` as GTSAM's Pose2 tangent (body axes)."""
    R = _rot3(p[2])
    return R.T @ world @ R


def world_covariance(p: Planar, body: np.ndarray) -> np.ndarray:
    """Inverse of ``body_covariance``."""
    R = _rot3(p[2])
    return R @ body @ R.T


def pose2(p: Planar) -> gtsam.Pose2:
    return gtsam.Pose2(p[0], p[1], p[2])


def of_pose2(p: gtsam.Pose2) -> Planar:
    return float(p.x()), float(p.y()), float(p.theta())


def spd(C: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """A symmetric positive definite copy (eigenvalues clipped at ``floor``)."""
    C = 0.5 * (np.asarray(C, dtype=float) + np.asarray(C, dtype=float).T)
    w, V = np.linalg.eigh(C)
    if w.min() >= floor:
        return C
    return (V * np.maximum(w, floor)) @ V.T


def ros_planar(C3: np.ndarray) -> np.ndarray:
    """A 6x6 ROS covariance holding ``C3`` (x, y, yaw) and zeros elsewhere."""
    out = np.zeros((6, 6))
    for i, a in enumerate(ROS_PLANAR):
        for j, b in enumerate(ROS_PLANAR):
            out[a, b] = C3[i, j]
    return out


# --------------------------------------------------------------------------- levelling


def level_transform(plane: np.ndarray) -> np.ndarray:
    """``L`` (4, 4): the device map's floor ``n . p + d = 0`` (n up) onto ``z = 0``, n onto +z.

    The smallest rotation taking n to +z (``factors.min_rotation_batch``), then ``d`` along z.
    """
    n, d = factors.normalize_plane(np.asarray(plane[:3], dtype=float), float(plane[3]))
    L = np.eye(4)
    L[:3, :3] = factors.min_rotation_batch(n[None], np.array([0.0, 0.0, 1.0]))[0]
    L[2, 3] = d
    return L


def footprint_plane(F: np.ndarray) -> np.ndarray:
    """The floor a footprint stands on, [a, b, c, d]: its z axis as the normal, through its origin."""
    n = np.asarray(F[:3, 2], dtype=float)
    return np.array([*n, -float(n @ F[:3, 3])])


class PlaneMean:
    """The running mean of a map's floor planes (unit normals averaged, then normalised; offsets averaged)."""

    __slots__ = ("sum", "count")

    def __init__(self, plane: np.ndarray | None = None, count: int = 0) -> None:
        self.sum = np.zeros(4) if plane is None else np.asarray(plane, dtype=float) * max(count, 1)
        self.count = 0 if plane is None else max(count, 1)

    def add(self, plane: np.ndarray) -> None:
        n, d = factors.normalize_plane(np.asarray(plane[:3], dtype=float), float(plane[3]))
        self.sum[:3] += n
        self.sum[3] += d
        self.count += 1

    def plane(self) -> np.ndarray | None:
        if self.count == 0:
            return None
        n = self.sum[:3] / self.count
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            return None
        return np.array([*(n / norm), self.sum[3] / self.count / norm])


# --------------------------------------------------------------------------- odometry drift


class OdomDrift:
    """Odometry from a start: where it carried the footprint and how uncertain that is (start's axes).

    Wheel odometry errs mostly by scale: a distance scale error ``k_d`` moves
    the end by ``k_d`` times the displacement; a turning scale error ``k_t``
    turns every later step by ``k_t`` times the angle turned before it. Both
    are systematic, so the covariance is rank one in each (``a a^T``,
    ``b b^T``), growing with the distance and the angle, plus the per-motion
    noise once. Turns are accumulated by magnitude (left and right turns do not
    cancel: slip does not).

    Args:
        start: the odometry pose (planar, odom axes) at the start.
        distance_drift, turn_drift: ``k_d``, ``k_t`` (1 sigma fractions).
        translation, rotation: per-motion noise [m, rad] (``noise.odom_translation`` / ``odom_rotation``).
    """

    __slots__ = ("start", "last", "turned", "sx", "sy", "k_d", "k_t", "base")

    def __init__(self, start: Planar, distance_drift: float, turn_drift: float, translation: float,
                 rotation: float) -> None:
        self.start = start
        self.last = start
        self.turned = 0.0
        self.sx = 0.0
        self.sy = 0.0
        self.k_d = float(distance_drift)
        self.k_t = float(turn_drift)
        self.base = (translation * translation, rotation * rotation)

    def _step(self, o: Planar) -> tuple[Planar, float, float, float]:
        """(motion since the start, turned, S) after the odometry pose ``o``."""
        prev = between(self.start, self.last)
        now = between(self.start, o)
        dx, dy = now[0] - prev[0], now[1] - prev[1]
        turned = self.turned + abs(wrap(now[2] - prev[2]))
        # The step taken while the heading error was k_t * (the angle turned before it).
        return now, turned, self.sx - self.turned * dy, self.sy + self.turned * dx

    def extend(self, o: Planar) -> None:
        """Take the next odometry pose in."""
        _, self.turned, self.sx, self.sy = self._step(o)
        self.last = o

    def at(self, o: Planar) -> tuple[Planar, np.ndarray]:
        """(motion since the start, its covariance (3, 3) in the start's axes) at the odometry pose ``o``.

        ``o`` is the latest pose (or one between the last taken and the next): nothing is stored.
        """
        now, turned, sx, sy = self._step(o)
        a = np.array((now[0], now[1], 0.0))
        b = np.array((sx, sy, turned))
        C = self.k_d**2 * np.outer(a, a) + self.k_t**2 * np.outer(b, b)
        C[0, 0] += self.base[0]
        C[1, 1] += self.base[0]
        C[2, 2] += self.base[1]
        return now, C


def carried(start: Planar, start_cov: np.ndarray, motion: Planar, motion_cov: np.ndarray) -> tuple[Planar, np.ndarray]:
    """A map pose ``start`` (covariance in map axes) carried by ``motion`` (covariance in ``start``'s axes)."""
    end = compose(start, motion)
    K = lever(start, end)
    R = _rot3(start[2])
    return end, K @ start_cov @ K.T + R @ motion_cov @ R.T


# --------------------------------------------------------------------------- the graph


@dataclass
class Segment:
    """One device map: its levelling and its planar pose in ``map``.

    Attributes:
        id: the map segment id.
        floor: the mean of its floor messages.
        prints: the mean of its first footprints' planes (until a floor message).
        L: (4, 4) levelling (``level_transform``) in use.
        P: (x, y, yaw) of ``T_map_devicemap``'s planar part; None before the first solve.
        P_cov: (3, 3) its covariance, map axes at P.
        anchored_by: what fixes it: ``initialpose``, ``first_footprint``, ``continuity``, ``state``.
    """

    id: int
    floor: PlaneMean = field(default_factory=PlaneMean)
    prints: PlaneMean = field(default_factory=PlaneMean)
    L: np.ndarray | None = None
    P: Planar | None = None
    P_cov: np.ndarray = field(default_factory=lambda: np.eye(3))
    anchored_by: str = ""
    version: int = 0  # bumped when L or P change (the per-pose terms are recomputed)
    _terms: tuple[int, np.ndarray, np.ndarray] | None = None

    @property
    def level_source(self) -> str:
        return "floor" if self.floor.count else ("footprints" if self.prints.count else "none")

    def plane(self) -> np.ndarray | None:
        return self.floor.plane() if self.floor.count else self.prints.plane()

    def relevel(self) -> bool:
        """Recompute L from the planes; True when it moved noticeably."""
        plane = self.plane()
        if plane is None:
            return False
        L = level_transform(plane)
        if self.L is not None:
            d = poses.inverse(self.L) @ L
            if poses.rotation_angle(d) <= FLOOR_RELEVEL_ANGLE and abs(L[2, 3] - self.L[2, 3]) <= FLOOR_RELEVEL_OFFSET:
                return False
        self.L = L
        self.version += 1
        return True

    def leveled(self, F: np.ndarray) -> Planar:
        """The footprint ``F`` (device map) in the levelled device map, planar."""
        assert self.L is not None
        return planar(self.L @ F)

    def terms(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (3, 6): a device-map ROS covariance to map x, y, yaw; ``map_T_devicemap`` (4, 4))."""
        if self._terms is None or self._terms[0] != self.version:
            assert self.L is not None and self.P is not None
            M = lift(self.P) @ self.L
            R = M[:3, :3]
            A = np.zeros((3, 6))
            A[0, :3] = R[0]
            A[1, :3] = R[1]
            A[2, 3:] = R[2]
            self._terms = (self.version, A, M)
        return self._terms[1], self._terms[2]


@dataclass
class OdomSpan:
    """The odometry a factor's ``delta`` is made of: ``between(o0, o1)``, robot stamps u0, u1.

    An end whose odometry had not come yet (the footprint came first) holds the latest odometry instead
    and is not ``settled``: it is taken again once odometry covers it (``NavFrame.on_odom``).
    """

    u0: float
    o0: Planar
    final0: bool
    u1: float
    o1: Planar
    final1: bool

    @property
    def settled(self) -> bool:
        return self.final0 and self.final1

    @property
    def delta(self) -> Planar:
        return between(self.o0, self.o1)


@dataclass
class Anchor:
    """``P_s * f(F) * delta = T`` (a prior on P_s): the footprint ``F`` (device map), carried by ``delta``, is at ``T``.

    ``cov`` (3, 3) is T's uncertainty in map axes at T (the measurement's, the footprint's, the odometry's).
    ``kind``: ``initialpose``, ``first_footprint``; ``fixed``: a prior on P_s itself (a saved state; F unused).
    """

    segment: int
    F: np.ndarray | None
    delta: Planar
    T: Planar
    cov: np.ndarray
    kind: str
    span: OdomSpan | None = None  # the odometry delta is made of (None: identity, or not from odometry)


@dataclass
class Link:
    """``P_b * f(F_b) = P_a * f(F_a) * delta``: continuity across a change of map; ``cov`` in map axes at the end."""

    a: int
    F_a: np.ndarray
    b: int
    F_b: np.ndarray
    delta: Planar
    cov: np.ndarray
    span: OdomSpan | None = None


def _key(segment: int) -> int:
    return gtsam.symbol("m", int(segment))


class NavGraph:
    """The segments' planar poses in ``map``: anchors and links as built-in Pose2 factors, solved in full."""

    def __init__(self) -> None:
        self.segments: dict[int, Segment] = {}
        self.anchors: list[Anchor] = []
        self.links: list[Link] = []
        self.solves = 0
        self.failures = 0
        self.solve_ms: collections.deque[float] = collections.deque(maxlen=200)

    def segment(self, sid: int) -> Segment:
        seg = self.segments.get(sid)
        if seg is None:
            seg = self.segments[sid] = Segment(sid)
        return seg

    def component(self, sid: int) -> set[int]:
        """The segments joined to ``sid`` by links."""
        seen = {sid}
        todo = [sid]
        while todo:
            s = todo.pop()
            for link in self.links:
                for x, y in ((link.a, link.b), (link.b, link.a)):
                    if x == s and y not in seen:
                        seen.add(y)
                        todo.append(y)
        return seen

    def replace_anchors(self, anchor: Anchor) -> None:
        """The anchor wins over every other anchor of its segment's component (the latest word wins)."""
        comp = self.component(anchor.segment)
        self.anchors = [a for a in self.anchors if a.segment not in comp]
        self.anchors.append(anchor)

    def _factor_anchor(self, a: Anchor) -> tuple[gtsam.NonlinearFactor, Planar]:
        seg = self.segments[a.segment]
        if a.kind == "fixed":
            P = a.T
            C = body_covariance(P, a.cov)
        else:
            G = compose(seg.leveled(a.F), a.delta)  # type: ignore[arg-type]
            P = compose(a.T, inverse(G))
            Ad = pose2(G).AdjointMap()  # T * Exp(xi) * G^-1 = P * Exp(Ad(G) xi)
            C = Ad @ body_covariance(a.T, a.cov) @ Ad.T
        noise = gtsam.noiseModel.Gaussian.Covariance(spd(C))
        return gtsam.PriorFactorPose2(_key(a.segment), pose2(P), noise), P

    def _link_measurement(self, link: Link) -> Planar:
        """``P_a^-1 P_b`` as the link says (the current levelling)."""
        fa = self.segments[link.a].leveled(link.F_a)
        fb = self.segments[link.b].leveled(link.F_b)
        return compose(compose(fa, link.delta), inverse(fb))

    def _factor_link(self, link: Link, P_a: Planar) -> gtsam.NonlinearFactor:
        """The link as a BetweenFactorPose2; ``P_a``: the first end's pose (its heading turns the covariance)."""
        fa = self.segments[link.a].leveled(link.F_a)
        fb = self.segments[link.b].leveled(link.F_b)
        meas = self._link_measurement(link)
        # cov is in map axes at the end T_b = P_a f_a delta; P_b = T_b f_b^-1, so
        # T_b Exp(xi) f_b^-1 = P_b Exp(Ad(f_b) xi).
        T_b = compose(compose(P_a, fa), link.delta)
        Ad = pose2(fb).AdjointMap()
        C = Ad @ body_covariance(T_b, link.cov) @ Ad.T
        noise = gtsam.noiseModel.Gaussian.Covariance(spd(C))
        return gtsam.BetweenFactorPose2(_key(link.a), _key(link.b), pose2(meas), noise)

    def solve(self) -> bool:
        """Solve every segment that an anchor reaches; False (counted, estimates kept) on failure."""
        t0 = time.perf_counter()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        guesses: dict[int, Planar] = {}
        for a in self.anchors:
            if a.segment not in self.segments or self.segments[a.segment].L is None:
                continue
            f, P = self._factor_anchor(a)
            graph.add(f)
            guesses.setdefault(a.segment, self.segments[a.segment].P or P)
        links = [link for link in self.links
                 if self.segments[link.a].L is not None and self.segments[link.b].L is not None]
        for _ in range(len(links)):  # guesses along the links, in any order
            grown = False
            for link in links:
                if link.a in guesses and link.b not in guesses:
                    guesses[link.b] = self.segments[link.b].P or compose(guesses[link.a], self._link_measurement(link))
                    grown = True
                elif link.b in guesses and link.a not in guesses:
                    guesses[link.a] = self.segments[link.a].P or compose(guesses[link.b],
                                                                         inverse(self._link_measurement(link)))
                    grown = True
            if not grown:
                break
        for link in links:
            if link.a in guesses and link.b in guesses:
                graph.add(self._factor_link(link, guesses[link.a]))
        if not guesses:
            return False
        for sid, P in guesses.items():
            values.insert(_key(sid), pose2(P))
        try:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(50)
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
            marginals = gtsam.Marginals(graph, result)
            out = {}
            for sid in guesses:
                P = of_pose2(result.atPose2(_key(sid)))
                C = np.asarray(marginals.marginalCovariance(_key(sid)), dtype=float)
                if not (all(math.isfinite(v) for v in P) and np.all(np.isfinite(C))):
                    raise ValueError("non-finite estimate")
                out[sid] = (P, world_covariance(P, C))
        except (RuntimeError, ValueError) as exc:
            self.failures += 1
            log.warning("navigation map: the solve failed (%s): the last estimates stay",
                        " ".join(str(exc).split())[:160])
            return False
        for sid, (P, C) in out.items():
            seg = self.segments[sid]
            seg.P, seg.P_cov = P, 0.5 * (C + C.T)
            seg.version += 1
        self.solves += 1
        self.solve_ms.append(1e3 * (time.perf_counter() - t0))
        return True


# --------------------------------------------------------------------------- the localizer


@dataclass
class _Footprint:
    """A footprint as the localizer keeps it."""

    u: float  # robot clock [s]
    stamp: float  # device clock [s]
    segment: int
    F: np.ndarray  # (4, 4) device map
    C_dev: np.ndarray  # (6, 6) ROS, device-map axes
    T: Planar  # map
    C: np.ndarray  # (3, 3) map axes
    arrival: float  # time.monotonic()


class NavFrame:
    """The ``core.interface.Localizer`` of slamcal: the navigation map, ``map -> odom``, ``/pose``, tracking loss.

    Args:
        config: the slamcal config (``nav``, ``noise``, ``validation.max_gap``, ``robot.footprint_frame``).
    """

    def __init__(self, config: Config) -> None:
        nav = config.nav
        self.map_frame = nav.map_frame
        self.tolerance = float(nav.transform_tolerance)
        self.pose_period = 1.0 / nav.tf_rate if nav.tf_rate > 0 else 0.05
        self.publish_odom = bool(nav.publish_odom)
        n = config.noise
        self._drift_args = (n.odom_distance_drift, n.odom_turn_drift, n.odom_translation, n.odom_rotation)
        self.floor_sigmas = (n.floor_distance, n.floor_angle)
        self.max_gap = float(config.validation.max_gap)
        self.odom_frame = "odom"
        self.footprint_frame = config.robot.footprint_frame
        self.graph = NavGraph()
        self.current: int | None = None
        self._next_id = 0
        self._home: int | None = None  # the map before a relocalization jump (a return goes back to it)
        self.anchor = "none"
        self._pending_initial: tuple[Planar, np.ndarray, float] | None = None
        self._odom: collections.deque[tuple[float, Planar]] = collections.deque()
        self._odom_seen = False
        self._no_odom = False  # no odometry came for DEFER_LIMIT s after the first footprint: map -> footprint
        self._first_u: float | None = None
        self.robot_latest: float | None = None
        self._last: _Footprint | None = None
        self._history: collections.deque[_Footprint] = collections.deque()
        self._drift: OdomDrift | None = None  # odometry since the last footprint
        self._drift_provisional = False  # its start is not interpolated at the footprint yet
        self._unsettled = False  # some factor waits for odometry at one of its ends
        self._restored_last: _Footprint | None = None  # a saved last footprint, until the first one after a restart
        self._restored_odom: Planar | None = None  # odometry at it
        self.lost = False
        self._lost_since: float | None = None
        self._held_floors: list[FloorSample] = []  # while lost (or before the first footprint after a restart)
        self._early_floors: list[np.ndarray] = []  # before the first footprint (the estimator has them too)
        self._robot_mark = -math.inf  # the robot's latest time when the last footprint came
        self._deferred: collections.deque[tuple[float, Planar]] = collections.deque()
        self._last_lost_pose: float = -math.inf
        self._map_T_odom: Planar | None = None
        self._dev_odom: Planar | None = None  # publish_odom: the footprint in the device's odometry frame
        self._dev_prev: tuple[int, int, Planar, float] | None = None  # (segment, version, leveled footprint, u)
        # Counts (health).
        self.footprints = 0
        self.relocalizations = 0
        self.same_map_returns = 0
        self.losses = 0
        self.initial_poses = 0
        self.restored = False

    # ------------------------------------------------------------------ odometry and robot time

    def on_odom(self, odom: OdomSample) -> NavUpdate | None:
        """Odometry in: buffered (robot stamps), the drift since the last footprint extended."""
        u = float(odom.stamp)
        o = planar(np.asarray(odom.odom_T_footprint, dtype=float))
        if odom.frame_id:
            self.odom_frame = odom.frame_id
        if odom.child_frame_id:
            self.footprint_frame = odom.child_frame_id
        buf = self._odom
        if buf and u <= buf[-1][0]:
            buf.clear()  # a clock jump back: start over
            self._deferred.clear()
        buf.append((u, o))
        while len(buf) > 2 and buf[0][0] < u - ODOM_BUFFER:
            buf.popleft()
        self._odom_seen = True
        update = None
        if self._unsettled and self._settle():
            self._unsettled = any(f.span is not None and not f.span.settled
                                  for f in [*self.graph.anchors, *self.graph.links])
            if self.graph.solve() and not self.lost:
                update = self._reanchored()
        if self._drift is not None and self._last is not None and u > self._last.u:
            if self._drift_provisional:
                self._rebase_drift(self._last.u)  # now odometry brackets the footprint's stamp
            else:
                self._drift.extend(o)
        return self._merge(self._merge(update, self._release_deferred()), self.on_robot_time(u))

    def odom_at(self, u: float) -> tuple[Planar, bool]:
        """Odometry (planar) at robot time ``u``, interpolated; (nearest held, False) outside the buffer."""
        buf = self._odom
        if not buf:
            return IDENTITY, False
        if u <= buf[0][0]:
            return buf[0][1], u == buf[0][0]
        if u >= buf[-1][0]:
            return buf[-1][1], u == buf[-1][0]
        for i in range(len(buf) - 1, 0, -1):
            t0, o0 = buf[i - 1]
            if t0 <= u:
                t1, o1 = buf[i]
                return interpolate(o0, o1, (u - t0) / (t1 - t0)), True
        return buf[-1][1], False

    def _span(self, u0: float, u1: float, o0: Planar | None = None) -> OdomSpan:
        """The odometry between robot times u0 and u1 (``o0``: the start's, given)."""
        latest = self._odom[-1][0] if self._odom else -math.inf
        a = self.odom_at(u0)[0] if o0 is None else o0
        return OdomSpan(u0, a, o0 is not None or latest >= u0 or not self._odom_seen, u1, self.odom_at(u1)[0],
                        latest >= u1 or not self._odom_seen)

    def _settle(self) -> bool:
        """Take the odometry again at the ends of factors that came before it; True when a factor changed."""
        latest = self._odom[-1][0]
        changed = False
        for factor in [*self.graph.anchors, *self.graph.links]:
            span = factor.span
            if span is None or span.settled:
                continue
            if not span.final0 and latest >= span.u0:
                span.o0, span.final0 = self.odom_at(span.u0)[0], True
            if not span.final1 and latest >= span.u1:
                span.o1, span.final1 = self.odom_at(span.u1)[0], True
            if span.settled:
                factor.delta = span.delta
                changed = True
        return changed

    def on_robot_time(self, stamp: float) -> NavUpdate | None:
        """The robot's clock reached ``stamp``: tracking is lost once it runs ``max_gap`` past the last footprint."""
        u = float(stamp)
        if self.robot_latest is None or u > self.robot_latest or u < self.robot_latest - 2.0:
            self.robot_latest = u  # (a stamp far back is a clock reset: follow it)
        last = self._last
        if last is None:
            return None
        if not self.lost and self.robot_latest - self._robot_mark > self.max_gap:
            self._lose(last.u)
        update = None
        if self._deferred and self.robot_latest - self._deferred[0][0] > DEFER_LIMIT:
            update = self._release_deferred(force=True)
        if self.lost and self._odom_seen and self.robot_latest - self._last_lost_pose >= self.pose_period:
            update = self._merge(update, self._lost_pose())
        return update

    def _lose(self, since: float) -> None:
        self.lost = True
        self._lost_since = since
        self.losses += 1
        log.warning("navigation: tracking lost (no device pose since %.3f s, robot clock): odometry carries the "
                    "robot, map -> odom held", since)

    def _lost_pose(self) -> NavUpdate | None:
        """The odometry-carried footprint while tracking is lost (and, with ``publish_odom``, odom -> footprint)."""
        last = self._last
        if last is None or self._drift is None or self.robot_latest is None:
            return None
        u = self.robot_latest
        o, _ = self.odom_at(u)
        motion, C_motion = self._drift.at(o)
        T, C = carried(last.T, last.C, motion, C_motion)
        self._last_lost_pose = u
        transforms: tuple[NavTransform, ...] = ()
        if self.publish_odom and self._dev_odom is not None:
            dev = compose(self._dev_odom, motion)
            transforms = (NavTransform(u, self.odom_frame, self.footprint_frame, lift(dev)),)
        return NavUpdate(pose=NavPose(u, self.map_frame, lift(T), ros_planar(C)), transforms=transforms)

    def tick(self, now: float) -> NavUpdate | None:
        """Tracking lost by the wall clock too (device and robot both silent for ``LOST_WALL`` s)."""
        last = self._last
        if last is not None and not self.lost and now - last.arrival > max(LOST_WALL, 2 * self.max_gap):
            self._lose(last.u)
        return None

    # ------------------------------------------------------------------ floors

    def on_floor(self, floor: FloorSample) -> bool:
        """A floor plane of the device's current map; held (False) while tracking is lost."""
        coef = np.asarray(floor.coef, dtype=float)
        if not (np.all(np.isfinite(coef)) and np.linalg.norm(coef[:3]) > 1e-9):
            return True
        if self.lost or (self._last is None and self._restored_last is not None):
            if len(self._held_floors) < MAX_HELD_FLOORS:
                self._held_floors.append(floor)
            return False
        if self._last is None:
            self._early_floors.append(coef)  # given to the first footprint's segment
            return True
        self._add_floor(self.graph.segment(self._last.segment), coef)
        return True

    def _add_floor(self, seg: Segment, coef: np.ndarray) -> None:
        seg.floor.add(coef)
        if seg.relevel() and seg.P is not None:
            self.graph.solve()

    # ------------------------------------------------------------------ footprints

    def _new_segment(self) -> Segment:
        sid = self._next_id
        self._next_id += 1
        return self.graph.segment(sid)

    def _footprint_cov(self, seg: Segment, F_T: Planar, C_dev: np.ndarray) -> np.ndarray:
        A, _ = seg.terms()
        assert seg.P is not None
        K = lever(seg.P, F_T)
        C = A @ C_dev @ A.T + K @ seg.P_cov @ K.T
        return 0.5 * (C + C.T)

    def _prediction(self, last: _Footprint, u: float, o_last: Planar | None = None) -> tuple[Planar, np.ndarray]:
        """Where odometry carried the footprint ``last`` by robot time ``u`` (map), and how uncertain."""
        o_now, _ = self.odom_at(u)
        if self._drift is not None and last is self._last:
            motion, C_motion = self._drift.at(o_now)
        else:
            start = o_last if o_last is not None else self.odom_at(last.u)[0]
            drift = OdomDrift(start, *self._drift_args)
            motion, C_motion = drift.at(o_now)
        return carried(last.T, last.C, motion, C_motion)

    def same_map(self, seg: Segment, F: np.ndarray, C_dev: np.ndarray, predicted: Planar,
                 predicted_cov: np.ndarray) -> tuple[bool, float]:
        """Is the footprint ``F`` in ``seg``'s map where odometry predicted it? (answer, Mahalanobis distance^2)."""
        if seg.L is None or seg.P is None:
            return False, math.inf
        T = compose(seg.P, seg.leveled(F))
        e = np.array((T[0] - predicted[0], T[1] - predicted[1], wrap(T[2] - predicted[2])))
        C = predicted_cov + self._footprint_cov(seg, T, C_dev)
        try:
            d2 = float(e @ np.linalg.solve(spd(C), e))
        except np.linalg.LinAlgError:
            d2 = math.inf
        near = math.hypot(e[0], e[1]) <= SAME_MAP_DISTANCE and abs(e[2]) <= SAME_MAP_ANGLE
        return d2 <= SAME_MAP_CHI2 or near, d2

    def _link(self, seg: Segment, last: _Footprint, F: np.ndarray, C_dev: np.ndarray, u: float,
              o_last: Planar | None = None) -> None:
        """Anchor a new segment by continuity: its footprint ``F`` is where odometry carried ``last``.

        The link's noise: the odometry's drift over the stretch and both footprints' own noise, in map axes at
        the end (``last``'s segment's own uncertainty is the graph's).
        """
        span = self._span(last.u, u, o_last)
        if last is self._last and self._drift is not None and not self._drift_provisional:
            motion, C_motion = self._drift.at(span.o1)
        else:
            motion, C_motion = OdomDrift(span.o0, *self._drift_args).at(span.o1)
        predicted = compose(last.T, motion)
        R = _rot3(last.T[2])
        C = R @ C_motion @ R.T
        prev = self.graph.segments.get(last.segment)
        if prev is not None and prev.P is not None and prev.L is not None:
            A, _ = prev.terms()
            K = lever(last.T, predicted)
            C = C + K @ (A @ last.C_dev @ A.T) @ K.T
        assert seg.L is not None
        # The new footprint's own noise, in map axes as the link will place it (heading predicted).
        R_nd = (lift((0.0, 0.0, wrap(predicted[2] - seg.leveled(F)[2]))) @ seg.L)[:3, :3]
        A = np.zeros((3, 6))
        A[0, :3], A[1, :3], A[2, 3:] = R_nd[0], R_nd[1], R_nd[2]
        C = C + A @ C_dev @ A.T
        self.graph.links.append(Link(last.segment, last.F, seg.id, F, motion, spd(C), span))
        self._unsettled |= not span.settled
        seg.anchored_by = "continuity"

    def on_footprint(self, answer: FootprintEstimate, event: str) -> NavUpdate:
        """The estimator's footprint (device map) -> the footprint in ``map``, ``/pose`` and ``map -> odom``."""
        F = np.asarray(answer.map_T_footprint, dtype=float)
        C_dev = np.asarray(answer.covariance_ros, dtype=float).reshape(6, 6)
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(C_dev))):
            return NavUpdate()
        u = float(answer.stamp if answer.robot_stamp is None else answer.robot_stamp)
        held = tuple(self._held_floors)
        self._held_floors = []
        sid, changed, link_from = self._choose_segment(F, C_dev, u, event)
        self.current = sid
        seg = self.graph.segment(sid)
        early, self._early_floors = self._early_floors, []
        for coef in [*(np.asarray(fl.coef, dtype=float) for fl in held), *early]:
            seg.floor.add(coef)
        relevel = bool(held or early) or seg.L is None
        if not seg.floor.count and seg.prints.count < FOOTPRINT_LEVEL:
            seg.prints.add(footprint_plane(F))
            relevel |= seg.prints.count in (1, FOOTPRINT_LEVEL)
        releveled = relevel and seg.relevel()
        if link_from is not None:
            self._link(seg, link_from[0], F, C_dev, u, link_from[1])
            self.relocalizations += 1
            self.graph.solve()
        elif seg.P is None:
            self._anchor_first(seg, F, C_dev, u)
        elif releveled:
            self.graph.solve()
        f = seg.leveled(F)
        T = compose(seg.P, f)  # type: ignore[arg-type]
        C = self._footprint_cov(seg, T, C_dev)
        fp = _Footprint(u, float(answer.stamp), seg.id, F, C_dev, T, C, time.monotonic())
        self._last = fp
        self._robot_mark = self.robot_latest if self.robot_latest is not None and self.robot_latest > u else u
        self._history.append(fp)
        while self._history and self._history[0].u < u - FOOTPRINT_HISTORY:
            self._history.popleft()
        self._rebase_drift(u)
        if self.lost:
            log.info("navigation: tracking back after %.3f s", u - (self._lost_since or u))
        self.lost = False
        self._lost_since = None
        self.footprints += 1
        pose = NavPose(u, self.map_frame, lift(T), ros_planar(C))
        transforms = self._transforms(fp, seg, f)
        resend = next((t for t in transforms if t.parent == self.map_frame), None)
        return NavUpdate(pose=pose, transforms=transforms, resend=resend,
                         map_segment=sid if changed else None, floors=held)

    def _rebase_drift(self, u: float) -> None:
        """The odometry drift starts over at the footprint of robot time ``u`` (again once odometry covers it)."""
        o_now, _ = self.odom_at(u)
        self._drift = OdomDrift(o_now, *self._drift_args)
        later = []
        for t, o in reversed(self._odom):  # odometry here already beyond the footprint's stamp
            if t <= u:
                break
            later.append(o)
        for o in reversed(later):
            self._drift.extend(o)
        self._drift_provisional = not later  # no odometry after u yet: its start is the latest held, not at u

    def _choose_segment(self, F: np.ndarray, C_dev: np.ndarray, u: float,
                        event: str) -> tuple[int, bool, tuple[_Footprint, Planar | None] | None]:
        """The map segment of a footprint: (id, changed, (the footprint to link from, its odometry) for a new map)."""
        last = self._last
        if self._restored_last is not None:
            # The first footprints after a restart: the map saved, if odometry says so (until odometry
            # has come, provisionally: the device does not change its map because the daemon restarted).
            restored, o_last = self._restored_last, self._restored_odom
            seg = self.graph.segment(restored.segment)
            if o_last is not None and not (self._odom and self._odom[0][0] <= u + RESTART_ODOM_SLACK):
                return seg.id, last is None, None
            self._restored_last = self._restored_odom = None
            predicted, C_pred = self._prediction(restored, u, o_last)
            same, d2 = self.same_map(seg, F, C_dev, predicted, C_pred)
            if same:
                return seg.id, last is None, None
            log.warning("navigation: the device's map is not the one saved (Mahalanobis %.1f from the saved pose "
                        "carried by odometry): a new map segment, anchored by continuity", d2)
            return self._new_segment().id, True, (restored, o_last)
        if last is None:
            return (self.current if self.current is not None else self._new_segment().id), True, None
        if event == Event.OK and not self.lost:
            return last.segment, False, None
        if event == Event.RETURN and self._home is not None and self._home in self.graph.segments:
            home, self._home = self._home, None
            return home, home != last.segment, None
        if event in (Event.GAP, Event.CLOCK_RESET, Event.OK):  # OK: lost by the robot's clock, back without a gap
            predicted, C_pred = self._prediction(last, u)
            same, d2 = self.same_map(self.graph.segment(last.segment), F, C_dev, predicted, C_pred)
            if same:
                self.same_map_returns += 1
                return last.segment, False, None
            log.warning("navigation: the device came back in another map (Mahalanobis %.1f from odometry's "
                        "prediction): a new map segment, anchored by continuity", d2)
        elif event == Event.JUMP and self._home is None:
            self._home = last.segment
        return self._new_segment().id, True, (last, None)

    def _anchor_first(self, seg: Segment, F: np.ndarray, C_dev: np.ndarray, u: float) -> None:
        """The first footprint: anchored by an initial pose held for it, else defining the origin and heading."""
        pending = self._pending_initial
        self._pending_initial = None
        if pending is not None:
            T_ip, C_ip, u_ip = pending
            span = self._span(u, u_ip)
            motion, C_motion = OdomDrift(span.o0, *self._drift_args).at(span.o1)
            R = _rot3(T_ip[2])
            self.graph.replace_anchors(Anchor(seg.id, F, motion, T_ip, spd(C_ip + R @ C_motion @ R.T), "initialpose",
                                              span))
            self._unsettled |= not span.settled
            seg.anchored_by = self.anchor = "initialpose"
        else:
            cov = np.diag([DEFINITION_SIGMA**2] * 3)
            self.graph.replace_anchors(Anchor(seg.id, F, IDENTITY, IDENTITY, cov, "first_footprint"))
            seg.anchored_by = self.anchor = "first_footprint"
            log.info("navigation: no initial pose: the first footprint is the origin and heading of %s", self.map_frame)
        if not self.graph.solve():
            # Cannot happen with one prior; keep a usable frame anyway.
            seg.P = compose(IDENTITY, inverse(seg.leveled(F)))
            seg.P_cov = np.diag([DEFINITION_SIGMA**2] * 3)
            seg.version += 1

    # ------------------------------------------------------------------ transforms

    def _transforms(self, fp: _Footprint, seg: Segment, f: Planar) -> tuple[NavTransform, ...]:
        """The transforms of one footprint: map -> odom (held back until odometry covers it) or map -> footprint."""
        if self.publish_odom:
            dev = self._device_odom(fp, seg, f)
            map_T_odom = compose(fp.T, inverse(dev))
            self._map_T_odom = map_T_odom
            return (NavTransform(fp.u + self.tolerance, self.map_frame, self.odom_frame, lift(map_T_odom)),
                    NavTransform(fp.u, self.odom_frame, self.footprint_frame, lift(dev)))
        if self._first_u is None:
            self._first_u = fp.u
        if not self._odom_seen and fp.u - self._first_u > DEFER_LIMIT:
            self._no_odom = True  # no odometry in all this time: a robot without it
        if self._no_odom and not self._odom_seen:
            return (NavTransform(fp.u + self.tolerance, self.map_frame, self.footprint_frame, lift(fp.T)),)
        out: list[NavTransform] = []
        if self._deferred and fp.u - self._deferred[0][0] > DEFER_LIMIT:
            released = self._release_deferred(force=True)
            out.extend(released.transforms if released is not None else ())
        if self._odom and self._odom[-1][0] >= fp.u:
            out.append(self._map_odom(fp.u, fp.T))
        else:
            self._deferred.append((fp.u, fp.T))
        return tuple(out)

    def _map_odom(self, u: float, T: Planar) -> NavTransform:
        if not self._odom_seen:  # (released by force: no odometry came) a robot without it
            self._map_T_odom = None
            return NavTransform(u + self.tolerance, self.map_frame, self.footprint_frame, lift(T))
        o, _ = self.odom_at(u)
        map_T_odom = compose(T, inverse(o))
        self._map_T_odom = map_T_odom
        return NavTransform(u + self.tolerance, self.map_frame, self.odom_frame, lift(map_T_odom))

    def _release_deferred(self, force: bool = False) -> NavUpdate | None:
        """The ``map -> odom`` of the footprints whose odometry has come (``force``: with the latest held)."""
        if not self._deferred:
            return None
        latest = self._odom[-1][0] if self._odom else -math.inf
        out = []
        while self._deferred and (force or self._deferred[0][0] <= latest):
            u, T = self._deferred.popleft()
            out.append(self._map_odom(u, T))
        if not out:
            return None
        return NavUpdate(transforms=tuple(out), resend=out[-1])

    def _device_odom(self, fp: _Footprint, seg: Segment, f: Planar) -> Planar:
        """publish_odom: the footprint in the device's odometry frame, continuous across maps and anchors."""
        prev = self._dev_prev
        if self._dev_odom is None or prev is None:
            self._dev_odom = fp.T
        elif prev[0] == seg.id and prev[1] == seg.version:
            self._dev_odom = compose(self._dev_odom, between(prev[2], f))
        elif prev[0] == seg.id:  # re-levelled or re-solved: the device's motion in the old and new levelling
            self._dev_odom = compose(self._dev_odom, between(prev[2], f))
        else:  # another map: wheel odometry over the stretch, if any, else standing
            if self._odom_seen:
                step = between(self.odom_at(prev[3])[0], self.odom_at(fp.u)[0])
            else:
                step = IDENTITY
            self._dev_odom = compose(self._dev_odom, step)
        self._dev_prev = (seg.id, seg.version, f, fp.u)
        return self._dev_odom

    def resend(self) -> NavTransform | None:
        """The transform to re-send now (stamp to be replaced): the latest map -> odom (or map -> footprint)."""
        if self._map_T_odom is not None:
            return NavTransform(0.0, self.map_frame, self.odom_frame, lift(self._map_T_odom))
        if self._last is not None and self._no_odom and not self._odom_seen:
            return NavTransform(0.0, self.map_frame, self.footprint_frame, lift(self._last.T))
        return None

    @staticmethod
    def _merge(a: NavUpdate | None, b: NavUpdate | None) -> NavUpdate | None:
        if a is None:
            return b
        if b is None:
            return a
        return NavUpdate(pose=b.pose or a.pose, transforms=a.transforms + b.transforms, resend=b.resend or a.resend,
                         map_segment=b.map_segment if b.map_segment is not None else a.map_segment,
                         floors=a.floors + b.floors)

    # ------------------------------------------------------------------ initial pose

    def on_initial_pose(self, pose: InitialPose) -> tuple[NavUpdate | None, list[tuple[str, str]]]:
        """Anchor the navigation map: the footprint is at ``pose`` (its stamp's odometry carried to the reference).

        Returns the update (the re-anchored ``/pose`` and ``map -> odom``) and notes ``(reason, detail)``.
        The frame, NaN and covariance checks are done at the boundary (``wire.inputs``).
        """
        notes: list[tuple[str, str]] = []
        T_ip = planar(np.asarray(pose.map_T_footprint, dtype=float))
        cov = np.asarray(pose.covariance_ros, dtype=float).reshape(6, 6)
        C_ip = spd(np.array([[cov[a, b] for b in ROS_PLANAR] for a in ROS_PLANAR]), MIN_VARIANCE)
        u_ip = float(pose.stamp) if pose.stamp > 0 else (self.robot_latest or 0.0)
        self.initial_poses += 1
        if self._odom_seen and self._odom and not (
                self._odom[0][0] <= u_ip <= self._odom[-1][0] + self.max_gap):
            notes.append((Reason.OUTSIDE_ODOMETRY_SPAN,
                          f"stamp {u_ip:.3f} s, odometry held for [{self._odom[0][0]:.3f}, {self._odom[-1][0]:.3f}] s: "
                          "the nearest taken"))
        ref = self._last
        if ref is None:
            self._pending_initial = (T_ip, C_ip, u_ip)
            notes.append((Reason.BEFORE_FIRST_FOOTPRINT, "held until the first footprint"))
            return None, notes
        if self.lost:
            notes.append((Reason.WHILE_TRACKING_LOST,
                          f"tracking lost since {self._lost_since:.3f} s: referred to the last footprint by odometry"))
        else:
            ref = min(self._history, key=lambda fp: abs(fp.u - u_ip), default=ref)
        seg = self.graph.segment(ref.segment)
        span = self._span(ref.u, u_ip)
        motion, C_motion = OdomDrift(span.o0, *self._drift_args).at(span.o1)
        R = _rot3(T_ip[2])
        self.graph.replace_anchors(Anchor(seg.id, ref.F, motion, T_ip, spd(C_ip + R @ C_motion @ R.T), "initialpose",
                                          span))
        self._unsettled |= not span.settled
        for sid in self.graph.component(seg.id):
            self.graph.segments[sid].anchored_by = "initialpose" if sid == seg.id else "continuity"
        self.anchor = "initialpose"
        self.graph.solve()
        log.info("navigation: initial pose (%.3f, %.3f, %.3f rad) in %s anchors map segment %d", *T_ip,
                 self.map_frame, seg.id)
        return self._reanchored(), notes

    def _reanchored(self) -> NavUpdate | None:
        """``/pose`` and map -> odom at once after an anchor moved (the last footprint, or the lost pose)."""
        last = self._last
        if last is None:
            return None
        seg = self.graph.segment(last.segment)
        f = seg.leveled(last.F)
        T = compose(seg.P, f)  # type: ignore[arg-type]
        C = self._footprint_cov(seg, T, last.C_dev)
        last.T, last.C = T, C
        if self.lost:
            self._last_lost_pose = -math.inf
            update = self._lost_pose()
            o_last, _ = self.odom_at(last.u)
            self._map_T_odom = compose(T, inverse(o_last))
            now = self.robot_latest if self.robot_latest is not None else last.u
            tf = NavTransform(now + self.tolerance, self.map_frame, self.odom_frame, lift(self._map_T_odom))
            return self._merge(update, NavUpdate(transforms=(tf,), resend=tf))
        pose = NavPose(last.u, self.map_frame, lift(T), ros_planar(C))
        now = max(self.robot_latest or last.u, last.u)
        if self.publish_odom and self._dev_odom is not None:
            self._map_T_odom = compose(T, inverse(self._dev_odom))
        elif self._odom_seen:
            o, _ = self.odom_at(last.u)
            self._map_T_odom = compose(T, inverse(o))
        else:
            tf = NavTransform(now + self.tolerance, self.map_frame, self.footprint_frame, lift(T))
            return NavUpdate(pose=pose, transforms=(tf,), resend=tf)
        tf = NavTransform(now + self.tolerance, self.map_frame, self.odom_frame, lift(self._map_T_odom))
        return NavUpdate(pose=pose, transforms=(tf,), resend=tf)

    # ------------------------------------------------------------------ status and state

    def map_T_devicemap(self, sid: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """``T_map_devicemap`` of a segment (default: the current) and its ROS covariance (map axes), or None."""
        sid = self.current if sid is None else sid
        seg = self.graph.segments.get(sid) if sid is not None else None
        if seg is None or seg.P is None or seg.L is None:
            return None
        _, M = seg.terms()
        cov = np.zeros((6, 6))
        C = seg.P_cov
        for i, a in enumerate(ROS_PLANAR):
            for j, b in enumerate(ROS_PLANAR):
                cov[a, b] = C[i, j]
        fd, fa = self.floor_sigmas
        cov[2, 2] = fd * fd
        cov[3, 3] = cov[4, 4] = fa * fa
        return M, cov

    def health(self) -> dict[str, Any]:
        """The status' ``nav``: tracking, anchoring, the current map segment and its ``T_map_devicemap``."""
        last = self._last
        if last is None:
            tracking = "waiting"
        else:
            tracking = "lost" if self.lost else "ok"
        lost_for = None
        if self.lost and self.robot_latest is not None:
            lost_for = max(0.0, self.robot_latest - self._robot_mark)
        notes = {
            "none": "no footprint yet",
            "first_footprint": f"no initial pose: the first footprint is the origin and heading of {self.map_frame}",
            "initialpose": "anchored by an initial pose",
        }
        out: dict[str, Any] = {
            "tracking": tracking,
            "lost_for_s": lost_for,
            "anchor": self.anchor,
            "anchor_note": notes.get(self.anchor, f"restored ({self.anchor})"),
            "map_frame": self.map_frame,
            "frames": [self.map_frame,
                       self.odom_frame if (self._odom_seen or self.publish_odom) else self.footprint_frame],
            "map_segment": self.current,
            "map_segments": len(self.graph.segments),
            "relocalizations": self.relocalizations,
            "same_map_returns": self.same_map_returns,
            "losses": self.losses,
            "initial_poses": self.initial_poses,
            "footprints": self.footprints,
            "deferred_tf": len(self._deferred),
            "solves": self.graph.solves,
            "solve_failures": self.graph.failures,
            "solve_ms_max": max(self.graph.solve_ms) if self.graph.solve_ms else None,
            "restored": self.restored,
        }
        M = self.map_T_devicemap()
        if M is not None:
            seg = self.graph.segments[self.current]  # type: ignore[index]
            t, q = poses.to_tq(M[0])
            out["map_T_devicemap"] = {
                "translation": [float(v) for v in t], "rotation_xyzw": [float(v) for v in q],
                "std": {"x": math.sqrt(M[1][0, 0]), "y": math.sqrt(M[1][1, 1]), "yaw": math.sqrt(M[1][5, 5])},
                "level": seg.level_source, "anchored_by": seg.anchored_by,
            }
        if last is not None:
            out["pose"] = {"stamp": last.u, "x": last.T[0], "y": last.T[1], "yaw": last.T[2],
                           "std": {"x": math.sqrt(max(last.C[0, 0], 0.0)), "y": math.sqrt(max(last.C[1, 1], 0.0)),
                                   "yaw": math.sqrt(max(last.C[2, 2], 0.0))}}
        return out

    def state(self) -> dict[str, Any]:
        """Every solved segment's ``T_map_devicemap`` (and what it is made of), the last footprint, the frames."""
        segments = []
        for sid, seg in sorted(self.graph.segments.items()):
            M = self.map_T_devicemap(sid)
            if M is None:
                continue
            plane = seg.plane()
            segments.append({
                "id": sid,
                "map_T_devicemap": poses.to_tq_dict(M[0]),
                "covariance": [[float(v) for v in row] for row in M[1]],  # ROS order, map axes
                "planar": [float(v) for v in seg.P],  # type: ignore[union-attr]
                "planar_covariance": [[float(v) for v in row] for row in seg.P_cov],  # x, y, yaw, map axes
                "plane": None if plane is None else [float(v) for v in plane],
                "plane_count": int(seg.floor.count or seg.prints.count),
                "level_source": seg.level_source,
                "anchored_by": seg.anchored_by,
            })
        last = self._last or self._restored_last
        out: dict[str, Any] = {
            "format": STATE_FORMAT,
            "map_frame": self.map_frame,
            "odom_frame": self.odom_frame,
            "footprint_frame": self.footprint_frame,
            "current": self.current,
            "next_id": self._next_id,
            "anchor": self.anchor,
            "segments": segments,
            "map_T_odom": None if self._map_T_odom is None else [float(v) for v in self._map_T_odom],
            "last": None,
        }
        if last is not None:
            o = self._restored_odom if last is self._restored_last else (
                self.odom_at(last.u)[0] if self._odom_seen else None)
            out["last"] = {
                "robot_stamp": last.u, "stamp": last.stamp, "segment": last.segment,
                "footprint": poses.to_tq_dict(last.F),
                "footprint_covariance": [[float(v) for v in row] for row in last.C_dev],
                "planar": [float(v) for v in last.T],
                "planar_covariance": [[float(v) for v in row] for row in last.C],
                "odom": None if o is None else [float(v) for v in o],
            }
        return out

    def restore(self, state: dict[str, Any]) -> None:
        """Resume from ``state()``: each segment's pose in ``map`` as a prior, the last footprint for continuity.

        Raises ValueError (refused, nothing changed) for another format or bad numbers.
        """
        if int(state.get("format", -1)) != STATE_FORMAT:
            raise ValueError(f"navigation state format {state.get('format')!r}, expected {STATE_FORMAT}")
        graph = NavGraph()
        for item in state.get("segments") or []:
            sid = int(item["id"])
            P = tuple(float(v) for v in item["planar"])
            C = np.asarray(item["planar_covariance"], dtype=float).reshape(3, 3)
            if len(P) != 3 or not (all(math.isfinite(v) for v in P) and np.all(np.isfinite(C))):
                raise ValueError(f"segment {sid}: planar pose or covariance not finite")
            seg = graph.segment(sid)
            plane = item.get("plane")
            if plane is not None:
                plane = np.asarray(plane, dtype=float).reshape(4)
                count = int(item.get("plane_count", 1))
                if item.get("level_source") == "floor":
                    seg.floor = PlaneMean(plane, count)
                else:
                    seg.prints = PlaneMean(plane, max(count, FOOTPRINT_LEVEL))
                seg.relevel()
            if seg.L is None:
                raise ValueError(f"segment {sid}: no levelling")
            seg.P, seg.P_cov = P, spd(C)  # type: ignore[assignment]
            seg.anchored_by = f"state ({item.get('anchored_by', '?')})"
            graph.anchors.append(Anchor(sid, None, IDENTITY, P, spd(C), "fixed"))  # type: ignore[arg-type]
        current = state.get("current")
        last = state.get("last")
        restored_last = None
        restored_odom = None
        if last is not None and int(last["segment"]) in graph.segments:
            F = poses.from_tq_dict(last["footprint"])
            C_dev = np.asarray(last["footprint_covariance"], dtype=float).reshape(6, 6)
            T = tuple(float(v) for v in last["planar"])
            C = np.asarray(last["planar_covariance"], dtype=float).reshape(3, 3)
            restored_last = _Footprint(float(last["robot_stamp"]), float(last["stamp"]), int(last["segment"]), F,
                                       C_dev, T, C, time.monotonic())  # type: ignore[arg-type]
            o = last.get("odom")
            restored_odom = None if o is None else tuple(float(v) for v in o)
        self.graph = graph
        self.current = None if current is None or restored_last is None else int(current)
        self._next_id = max([int(state.get("next_id", 0)), *(s + 1 for s in graph.segments)])
        self.anchor = f"state ({state.get('anchor', '?')})"
        self.odom_frame = str(state.get("odom_frame") or self.odom_frame)
        self.footprint_frame = str(state.get("footprint_frame") or self.footprint_frame)
        m = state.get("map_T_odom")
        self._map_T_odom = None if m is None else tuple(float(v) for v in m)  # type: ignore[assignment]
        self._restored_last = restored_last
        self._restored_odom = restored_odom  # type: ignore[assignment]
        self.restored = True


# --------------------------------------------------------------------------- offline (slamcal smooth --frame map)


@dataclass
class NavTrajectory:
    """A session's footprints in the navigation map (``navigate_offline``).

    Attributes:
        stamps: (N,) the device stamps [s].
        map_T_footprint: (N, 4, 4) planar (z = 0, no roll or pitch) in ``map``.
        covariance_ros: (N, 6, 6) ROS order, map axes; x, y and yaw filled.
        map_T_odom: (N, 4, 4) ``T_map_footprint * T_odom_footprint^-1``; None without odometry.
        segment: (N,) the map segment of each.
        map_T_devicemap: {segment: (4, 4)} ``T_map_devicemap`` of each map segment.
        map_frame: the navigation map's frame name.
        health: the localizer's report at the end (anchor, relocalizations, ...).
    """

    stamps: np.ndarray
    map_T_footprint: np.ndarray
    covariance_ros: np.ndarray
    map_T_odom: np.ndarray | None
    segment: np.ndarray
    map_T_devicemap: dict[int, np.ndarray]
    map_frame: str
    health: dict[str, Any]


def navigate_offline(config: Config, stamps: np.ndarray, map_T_footprint: np.ndarray, covariance_ros: np.ndarray,
                     breaks: np.ndarray, odom_T_footprint: np.ndarray | None = None, floor: np.ndarray | None = None,
                     initial_poses: list[InitialPose] | tuple[InitialPose, ...] = ()) -> NavTrajectory:
    """A session's footprints (device map) into the navigation map, as the daemon's localizer places them.

    The samples go through ``NavFrame`` in stamp order on one clock (the device's: give initial poses
    on it too); the first initial pose comes before the first footprint (the whole session in its frame),
    later ones at their stamps. Then every footprint is placed again with its segment's final
    ``T_map_devicemap`` (offline, later evidence counts for earlier poses too).

    Args:
        config: the slamcal config (``nav``, ``noise``, ``validation``).
        stamps: (N,) [s], increasing.
        map_T_footprint: (N, 4, 4) the footprint in the device's map (smoothed).
        covariance_ros: (N, 6, 6) ROS order, device-map axes.
        breaks: (N,) bool: the device's stream broke before this sample (a gap or a relocalization jump):
            the map may have changed (odometry and the footprint tell).
        odom_T_footprint: (N, 4, 4) odometry at the stamps; None: the base did not move.
        floor: (N, 4) the floor plane in the device map at each stamp, or None.
        initial_poses: where the footprint was in ``map``, stamped on the same clock.
    """
    nav = NavFrame(config)
    pending = sorted(initial_poses, key=lambda p: p.stamp)
    if pending:
        nav.on_initial_pose(pending.pop(0))
    N = len(stamps)
    seg = np.zeros(N, dtype=int)
    last_floor: np.ndarray | None = None
    for k in range(N):
        t = float(stamps[k])
        if odom_T_footprint is not None:
            nav.on_odom(OdomSample(t, nav.odom_frame, nav.footprint_frame, odom_T_footprint[k]))
        if floor is not None and np.all(np.isfinite(floor[k])) and (last_floor is None
                                                                    or not np.array_equal(floor[k], last_floor)):
            nav.on_floor(FloorSample(t, floor[k]))
            last_floor = floor[k]
        event = Event.GAP if k and breaks[k] else Event.OK
        nav.on_footprint(FootprintEstimate(t, "", map_T_footprint[k], covariance_ros[k], robot_stamp=t), event)
        while pending and pending[0].stamp <= t:
            nav.on_initial_pose(pending.pop(0))
        seg[k] = nav.current if nav.current is not None else -1
    out = np.empty((N, 4, 4))
    covs = np.empty((N, 6, 6))
    for k in range(N):
        s = nav.graph.segments[int(seg[k])]
        T = compose(s.P, s.leveled(map_T_footprint[k]))  # type: ignore[arg-type]
        out[k] = lift(T)
        covs[k] = ros_planar(nav._footprint_cov(s, T, np.asarray(covariance_ros[k], dtype=float)))
    map_T_odom = None
    if odom_T_footprint is not None:
        map_T_odom = np.stack([lift(compose(planar(out[k]), inverse(planar(odom_T_footprint[k])))) for k in range(N)])
    devicemaps = {sid: nav.map_T_devicemap(sid)[0] for sid in nav.graph.segments  # type: ignore[index]
                  if nav.map_T_devicemap(sid) is not None}
    return NavTrajectory(np.asarray(stamps, dtype=float).copy(), out, covs, map_T_odom, seg, devicemaps,
                         nav.map_frame, nav.health())


__all__ = [
    "Anchor", "IDENTITY", "Link", "NavFrame", "NavGraph", "NavTrajectory", "OdomDrift", "OdomSpan", "PlaneMean",
    "Segment", "between", "carried", "compose", "footprint_plane", "interpolate", "inverse", "level_transform", "lift",
    "navigate_offline", "planar", "wrap",
]
