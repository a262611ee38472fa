"""Rotation tracks: a body's orientation over time on one clock, and the robot side as a product of them.

What the offset search (``timing.search``) samples: ``RotationTrack``
(stamps [s] and unit quaternions xyzw, slerp between neighbours, never
across a gap or a relocalization) and ``RobotSide`` (odom_R_mount as the
product of robot tracks, each shifted onto the device clock by its own
shift [s]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.core.poses import quat_mul, quat_slerp, quat_unwrap


@dataclass
class RotationTrack:
    """The orientation of one body over time, on one clock.

    Attributes:
        stamps: (N,) strictly increasing [s].
        quat_xyzw: (N, 4) unit quaternions (parent_R_body).
        breaks: (N,) True where a sample starts a new piece (gap, relocalization): no
            interpolation across the interval before it.
        max_gap: [s] no interpolation across a longer interval.
    """

    stamps: np.ndarray
    quat_xyzw: np.ndarray
    breaks: np.ndarray | None = None
    max_gap: float = 0.5

    def __post_init__(self) -> None:
        self.stamps = np.asarray(self.stamps, dtype=float)
        q = np.asarray(self.quat_xyzw, dtype=float).reshape(-1, 4)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        # Consecutive quaternions on one hemisphere (the shorter way between neighbours).
        self.quat_xyzw = quat_unwrap(q)
        if self.breaks is None:
            self.breaks = np.zeros(len(self.stamps), dtype=bool)
        self.breaks = np.asarray(self.breaks, dtype=bool)
        bad = np.zeros(len(self.stamps), dtype=bool)  # bad[k]: interval (k-1, k) not to be crossed
        if len(self.stamps) > 1:
            bad[1:] = (np.diff(self.stamps) > self.max_gap) | self.breaks[1:]
        self.bad = bad

    @property
    def span(self) -> tuple[float, float]:
        """The first and last stamp [s]."""
        return float(self.stamps[0]), float(self.stamps[-1])

    def subset(self, mask: np.ndarray) -> RotationTrack:
        """The samples where ``mask`` holds (a dropped stretch is a break)."""
        idx = np.flatnonzero(mask)
        breaks = self.breaks[idx].copy()
        if len(idx) > 1:
            breaks[1:] |= np.diff(idx) > 1
        return RotationTrack(self.stamps[idx], self.quat_xyzw[idx], breaks, self.max_gap)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Quaternions (len(t), 4) at times ``t`` (slerp between neighbours) and which are valid."""
        t = np.asarray(t, dtype=float)
        st = self.stamps
        if len(st) < 2:
            return np.tile(self.quat_xyzw[:1], (len(t), 1)), np.abs(t - st[0]) < 1e-12
        valid = (t >= st[0]) & (t <= st[-1])
        hi = np.clip(np.searchsorted(st, t, side="right"), 1, len(st) - 1)
        lo = hi - 1
        valid &= ~self.bad[hi]
        frac = np.clip((t - st[lo]) / np.maximum(st[hi] - st[lo], 1e-12), 0.0, 1.0)
        return quat_slerp(self.quat_xyzw[lo], self.quat_xyzw[hi], frac), valid


class RobotSide:
    """odom_R_mount at device times as the product of robot tracks, each with its own shift.

    ``tracks`` are composed left to right (odometry, then the kinematics);
    track k is sampled at ``t - shift_k`` (its stamps + shift_k = device time).
    """

    def __init__(self, tracks: list[RotationTrack], names: list[str]) -> None:
        self.tracks = tracks
        self.names = names

    def at(self, t: np.ndarray, shifts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """odom_R_mount quaternions (len(t), 4) at device times ``t`` and which are valid."""
        q = None
        valid = np.ones(len(t), dtype=bool)
        for track, s in zip(self.tracks, shifts):
            qk, vk = track.sample(t - s)
            q = qk if q is None else quat_mul(q, qk)
            valid &= vk
        return q, valid

    def own_clock_grid(self, step: float) -> np.ndarray:
        """A uniform grid [s] over the tracks' common span on the robot clock (empty if too short)."""
        lo = max(tr.span[0] for tr in self.tracks)
        hi = min(tr.span[1] for tr in self.tracks)
        if hi - lo < 4 * step:
            return np.zeros(0)
        return np.arange(lo, hi, step)


def track_from_quats(stamps: np.ndarray, quat_xyzw: np.ndarray, max_gap: float = 0.5,
                     breaks: np.ndarray | None = None) -> RotationTrack:
    """A rotation track from stamps (N,) [s] and quaternions (N, 4) xyzw, sorted and de-duplicated."""
    stamps = np.asarray(stamps, dtype=float)
    quat_xyzw = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
    order = np.argsort(stamps, kind="stable")
    stamps, quat_xyzw = stamps[order], quat_xyzw[order]
    keep = np.ones(len(stamps), dtype=bool)
    keep[1:] = np.diff(stamps) > 0
    b = None if breaks is None else np.asarray(breaks, dtype=bool)[order][keep]
    return RotationTrack(stamps[keep], quat_xyzw[keep], b, max_gap)


__all__ = ["RobotSide", "RotationTrack", "track_from_quats"]
