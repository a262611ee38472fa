"""Validated, time-aligned samples: what every estimator consumes.

A session (a bag file, two imported trajectories, or the daemon's input
streams) becomes one ``Samples``: for each accepted device pose, the robot
state at its stamp. Whatever was rejected on the way is in ``report``.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Rejection:
    """One input that was dropped or repaired, and why."""

    topic: str
    stamp: float  # s, the message's own stamp (NaN when it had none)
    reason: str  # a short, stable kind: an ``estimator.core.events.Reason`` ("nan", "quaternion_not_unit", ...)
    detail: str = ""


@dataclass
class InputReport:
    """Counts and examples of everything rejected, repaired or noticed at the boundary.

    ``rejections`` keeps every event (a session has few); ``counts`` is keyed
    by (topic, reason). Reasons are ``estimator.core.events.Reason`` members
    (a member equals its string: counting and looking up by plain string work alike).
    """

    rejections: list[Rejection] = field(default_factory=list)
    counts: collections.Counter = field(default_factory=collections.Counter)
    max_kept: int = 100_000

    def add(self, topic: str, stamp: float, reason: str, detail: str = "") -> None:
        """Record one event."""
        self.counts[(topic, reason)] += 1
        if len(self.rejections) < self.max_kept:
            self.rejections.append(Rejection(topic, float(stamp), reason, detail))

    def count(self, reason: str, topic: str | None = None) -> int:
        """How many events of a kind (on one topic, or on all)."""
        return sum(n for (t, r), n in self.counts.items() if r == reason and (topic is None or t == topic))

    def stamps(self, reason: str, topic: str | None = None) -> list[float]:
        """The stamps of the kept events of a kind."""
        return [x.stamp for x in self.rejections if x.reason == reason and (topic is None or x.topic == topic)]

    def merge(self, other: InputReport) -> None:
        """Add another report's events to this one."""
        self.counts.update(other.counts)
        self.rejections.extend(other.rejections[: max(0, self.max_kept - len(self.rejections))])

    def summary(self) -> str:
        """One line per (topic, reason) with its count and first stamps."""
        if not self.counts:
            return "input: nothing rejected"
        lines = []
        for (topic, reason), n in sorted(self.counts.items()):
            first = [f"{s:.3f}" for s in self.stamps(reason, topic)[:3]]
            lines.append(f"{topic}: {reason}: {n} (first at {', '.join(first)})")
        return "\n".join(lines)

    def as_dict(self) -> dict[str, dict[str, int]]:
        """Counts as {topic: {reason: n}}, plain strings (for YAML and status)."""
        out: dict[str, dict[str, int]] = {}
        for (topic, reason), n in sorted(self.counts.items()):
            out.setdefault(str(topic), {})[str(reason)] = n
        return out


@dataclass
class Samples:
    """Time-aligned samples, one per accepted device pose, in stamp order.

    Attributes:
        stamps: (N,) device stamps [s], strictly increasing.
        map_T_device: (N, 4, 4) the device pose in its map.
        odom_T_mount: (N, 4, 4) the mount link in the robot's odometry frame
            (odom_T_footprint * footprint_T_mount(q), or the /mount/pose stream).
        footprint_T_mount: (N, 4, 4) from the kinematics; None for two-trajectory sessions.
        floor: (N, 4) the floor plane [a, b, c, d] in map with a unit normal
            pointing up, per sample; None when neither config nor topic gives one.
        segment: (N,) int; a new segment starts after a SLAM relocalization
            jump or a gap. No smoothing or online motion step spans two segments.
        map_segment: (N,) int; a new one starts where the device's map frame
            may change: at a relocalization jump and at a return from one.
            A gap or a dropped pose does not start one (the same map holds),
            so calibration pairs samples across it and keeps one
            ``Y = map_T_odom`` for a still stretch around it. None: the
            segments (every break taken for a change of map).
        joint_names: the joints in ``joint_positions``' columns.
        joint_positions: (N, J) joint positions at the device stamps [rad, m].
        map_frame: the device pose's header.frame_id.
        mount_frame: the URDF link (or the mount stream's child frame).
        report: what was rejected on the way.
        stamps_ns: (N,) int64, the device stamps exactly [ns] (None: not known; ``stamps`` is
            their float seconds, about 240 ns coarse near epoch times).
    """

    stamps: np.ndarray
    map_T_device: np.ndarray
    odom_T_mount: np.ndarray
    footprint_T_mount: np.ndarray | None = None
    floor: np.ndarray | None = None
    segment: np.ndarray | None = None
    map_segment: np.ndarray | None = None
    joint_names: tuple[str, ...] = ()
    joint_positions: np.ndarray | None = None
    odom_T_footprint: np.ndarray | None = None
    map_frame: str = "map"
    mount_frame: str = "mount"
    report: InputReport = field(default_factory=InputReport)
    stamps_ns: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.segment is None:
            self.segment = np.zeros(len(self.stamps), dtype=int)
        if self.map_segment is None:
            self.map_segment = np.array(self.segment, dtype=int)

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last sample."""
        return float(self.stamps[-1] - self.stamps[0]) if len(self.stamps) else 0.0

    def select(self, mask: np.ndarray) -> Samples:
        """The samples where ``mask`` is true (same report)."""

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[mask]

        return Samples(
            stamps=self.stamps[mask],
            map_T_device=self.map_T_device[mask],
            odom_T_mount=self.odom_T_mount[mask],
            footprint_T_mount=pick(self.footprint_T_mount),
            floor=pick(self.floor),
            segment=pick(self.segment),
            map_segment=pick(self.map_segment),
            joint_names=self.joint_names,
            joint_positions=pick(self.joint_positions),
            odom_T_footprint=pick(self.odom_T_footprint),
            map_frame=self.map_frame,
            mount_frame=self.mount_frame,
            report=self.report,
            stamps_ns=pick(self.stamps_ns),
        )
