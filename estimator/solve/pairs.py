"""Motion pairs for calibration: keyframes, the pairs whose motion carries information, their kinds; odometry scales.

Step 1 of ``slamcal calibrate`` (``estimator.solve.calibrate``): keyframes
``KEYFRAME_SPACING`` apart; every ``ANCHOR_SPACING`` seconds an anchor keyframe
paired with the keyframes of its map segment within ``MAX_PAIR_SPAN`` whose
robot motion turns or moves enough; each pair classified as horizontal
rotation, vertical rotation, forward translation or mixed. And, before the
closed form, the distance and turning scales of wheel odometry, found from
invariants that do not involve X, and the samples re-integrated with them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.core.samples import Samples

KEYFRAME_SPACING = 0.1  # s between keyframes considered for pairs
ANCHOR_SPACING = 2.0  # s between anchor keyframes
MAX_PAIR_SPAN = 15.0  # s: longer pairs accumulate odometry drift


@dataclass
class MotionPairs:
    """Relative motions between sample pairs (i, j), i < j, in one map segment.

    Attributes:
        i, j: (P,) sample indices.
        A: (P, 4, 4) robot motions mount_i_T_mount_j.
        B: (P, 4, 4) device motions device_i_T_device_j.
        kind: (P,) str: horizontal_rotation, vertical_rotation, forward_translation, mixed.
        angle: (P,) robot rotation angle [rad]; distance: (P,) robot translation [m].
    """

    i: np.ndarray
    j: np.ndarray
    A: np.ndarray
    B: np.ndarray
    kind: np.ndarray
    angle: np.ndarray
    distance: np.ndarray

    def __len__(self) -> int:
        return len(self.i)

    def summary(self) -> dict[str, dict[str, float]]:
        """Counts and coverage per kind (angles [rad], distances [m])."""
        out: dict[str, dict[str, float]] = {}
        for kind in ("horizontal_rotation", "vertical_rotation", "forward_translation", "mixed"):
            m = self.kind == kind
            out[kind] = {
                "count": int(m.sum()),
                "max_angle": float(self.angle[m].max()) if m.any() else 0.0,
                "max_distance": float(self.distance[m].max()) if m.any() else 0.0,
            }
        return out


def keyframes(stamps: np.ndarray, spacing: float = KEYFRAME_SPACING) -> np.ndarray:
    """Indices of samples at least ``spacing`` seconds apart."""
    keep = []
    last = -np.inf
    for k, t in enumerate(stamps):
        if t - last >= spacing:
            keep.append(k)
            last = t
    return np.asarray(keep, dtype=int)


def select_pairs(samples: Samples, config: Config) -> MotionPairs:
    """Motion pairs that carry information: anchors paired with the keyframes around them.

    Every ANCHOR_SPACING seconds a keyframe becomes an anchor, paired with
    each keyframe of the same map segment (``Samples.map_segment``: a gap or
    a dropped pose leaves the map as it was) within MAX_PAIR_SPAN of it whose
    robot motion turns by ``min_rotation`` or moves by ``min_translation``. Pairs
    from one anchor share its noise, so the answer comes close to using every
    sample as an independent measurement; the covariance accounts for the
    samples that pairs share (see ``_linear_terms``).
    """
    cal = config.calibration
    kf = keyframes(samples.stamps)
    seg = samples.map_segment[kf]
    M = samples.odom_T_mount[kf]
    D = samples.map_T_device[kf]
    M_inv = poses.inverse(M)
    D_inv = poses.inverse(D)
    t = samples.stamps[kf]
    anchors = kf_positions(t, ANCHOR_SPACING)
    pairs_i, pairs_j = [], []
    for a in anchors:
        lo = np.searchsorted(t, t[a] - MAX_PAIR_SPAN, side="left")
        hi = np.searchsorted(t, t[a] + MAX_PAIR_SPAN, side="right")
        cand = np.arange(lo, hi)
        cand = cand[(seg[cand] == seg[a]) & (cand != a)]
        if len(cand) == 0:
            continue
        A = np.einsum("ij,njk->nik", M_inv[a], M[cand])
        ang = poses.angle_between(np.eye(4)[None], A)
        dist = np.linalg.norm(A[:, :3, 3], axis=1)
        informative = cand[(ang >= cal.min_rotation) | (dist >= cal.min_translation)]
        pairs_i.extend([a] * len(informative))
        pairs_j.extend(informative.tolist())
    if not pairs_i:
        return _empty_pairs()
    pi = np.asarray(pairs_i)
    pj = np.asarray(pairs_j)
    if len(pi) > cal.max_pairs:
        keep = np.unique(np.linspace(0, len(pi) - 1, cal.max_pairs).round().astype(int))
        pi, pj = pi[keep], pj[keep]
    A = np.einsum("nij,njk->nik", M_inv[pi], M[pj])
    B = np.einsum("nij,njk->nik", D_inv[pi], D[pj])
    angle = poses.angle_between(np.eye(4)[None], A)
    distance = np.linalg.norm(A[:, :3, 3], axis=1)
    kind = _classify(A, M[pi], angle, distance, cal.min_rotation, cal.min_translation)
    return MotionPairs(kf[pi], kf[pj], A, B, kind, angle, distance)


def kf_positions(stamps: np.ndarray, spacing: float) -> np.ndarray:
    """Positions in ``stamps`` at least ``spacing`` apart (the first included)."""
    return keyframes(stamps, spacing)


def _empty_pairs() -> MotionPairs:
    z = np.zeros(0)
    return MotionPairs(z.astype(int), z.astype(int), np.zeros((0, 4, 4)), np.zeros((0, 4, 4)),
                       np.zeros(0, dtype="<U20"), z, z)


def _classify(A: np.ndarray, odom_T_mount_i: np.ndarray, angle: np.ndarray, distance: np.ndarray,
              min_rotation: float, min_translation: float) -> np.ndarray:
    """Motion kinds, judged in the odometry frame (its z is the robot's up)."""
    axis_mount = poses.rotvec(A)
    norm = np.linalg.norm(axis_mount, axis=1, keepdims=True)
    axis_mount = axis_mount / np.maximum(norm, 1e-12)
    axis_odom = np.einsum("nij,nj->ni", odom_T_mount_i[:, :3, :3], axis_mount)
    up = np.abs(axis_odom[:, 2])
    kind = np.full(len(A), "mixed", dtype="<U20")
    rot = angle >= min_rotation
    kind[rot & (up > math.cos(math.radians(20)))] = "horizontal_rotation"
    kind[rot & (up < math.sin(math.radians(20)))] = "vertical_rotation"
    kind[(angle < 0.5 * min_rotation) & (distance >= min_translation)] = "forward_translation"
    return kind


def _planar_increments(odom_T_footprint: np.ndarray) -> np.ndarray | None:
    """(dx, dy, dyaw) between consecutive odometry poses, or None if the odometry is not planar."""
    if odom_T_footprint is None or len(odom_T_footprint) < 2:
        return None
    R = odom_T_footprint[:, :3, :3]
    climb = odom_T_footprint[:, 2, 3] - odom_T_footprint[0, 2, 3]
    if np.max(np.abs(R[:, 2, :2])) > 0.02 or np.max(np.abs(climb)) > 0.02:
        return None  # rolls, pitches or climbs: not a planar base
    rel = np.einsum("nji,njk->nik", odom_T_footprint[:-1], odom_T_footprint[1:])  # R^T of the first * second
    rel_t = np.einsum("nji,nj->ni", R[:-1], odom_T_footprint[1:, :3, 3] - odom_T_footprint[:-1, :3, 3])
    yaw = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
    return np.column_stack([rel_t[:, 0], rel_t[:, 1], yaw])


def _integrate(start: np.ndarray, inc: np.ndarray, distance_scale: float, turn_scale: float) -> np.ndarray:
    """Re-integrate planar odometry increments with scale factors, (N, 4, 4)."""
    yaw0 = math.atan2(start[1, 0], start[0, 0])
    yaw = yaw0 + np.concatenate([[0.0], np.cumsum(inc[:, 2] * turn_scale)])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    dx = distance_scale * (c * inc[:, 0] - s * inc[:, 1])
    dy = distance_scale * (s * inc[:, 0] + c * inc[:, 1])
    out = np.tile(np.eye(4), (len(yaw), 1, 1))
    out[:, 0, 3] = start[0, 3] + np.concatenate([[0.0], np.cumsum(dx)])
    out[:, 1, 3] = start[1, 3] + np.concatenate([[0.0], np.cumsum(dy)])
    out[:, 2, 3] = start[2, 3]
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    return out


def odometry_scales(samples: Samples, pairs: MotionPairs) -> tuple[float, float] | None:
    """Distance and turning scale of wheel odometry, from invariants that do not involve X.

    Whatever X is, a motion's rotation angle is the same for the robot and
    the device (A = X B X^-1), and a pure translation has the same length.
    Wheel odometry commonly turns and drives a fraction of a percent more or
    less than the base did; left alone, that error biases the lever arm of
    in-place turns by millimetres. Returns None when the base hardly moved
    or its odometry is not planar.
    """
    from scipy.optimize import least_squares

    inc = _planar_increments(samples.odom_T_footprint)
    if inc is None or samples.footprint_T_mount is None:
        return None
    odom = samples.odom_T_footprint
    base = np.einsum("nji,njk->nik", odom[pairs.i, :3, :3], odom[pairs.j, :3, :3])
    base_turn = np.abs(np.arctan2(base[:, 1, 0], base[:, 0, 0]))
    base_move = np.linalg.norm(odom[pairs.j, :3, 3] - odom[pairs.i, :3, 3], axis=1)
    turning = base_turn > 0.2
    driving = (base_turn < 0.01) & (base_move > 0.2) & (pairs.angle < 0.01)
    if turning.sum() < 3 and driving.sum() < 3:
        return None
    angle_B = poses.angle_between(np.eye(4)[None], pairs.B)
    length_B = np.linalg.norm(pairs.B[:, :3, 3], axis=1)
    F = samples.footprint_T_mount

    def residual(scales: np.ndarray) -> np.ndarray:
        odom_T_footprint = _integrate(odom[0], inc, scales[0], scales[1])
        M = odom_T_footprint @ F
        A = np.einsum("nji,njk->nik", M[pairs.i], M[pairs.j])[:, :3, :3]
        A_t = np.einsum("nji,nj->ni", M[pairs.i, :3, :3], M[pairs.j, :3, 3] - M[pairs.i, :3, 3])
        cos = np.clip((np.trace(A, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        r_turn = (np.arccos(cos) - angle_B)[turning] / 0.002
        r_drive = (np.linalg.norm(A_t, axis=1) - length_B)[driving] / 0.003
        return np.concatenate([r_turn, r_drive])

    fit = least_squares(residual, np.array([1.0, 1.0]), loss="huber", f_scale=3.0, bounds=([0.8, 0.8], [1.2, 1.2]))
    distance_scale = float(fit.x[0]) if driving.sum() >= 3 else 1.0
    turn_scale = float(fit.x[1]) if turning.sum() >= 3 else 1.0
    return distance_scale, turn_scale


def rescale_odometry(samples: Samples, distance_scale: float, turn_scale: float) -> Samples:
    """The samples with their odometry re-integrated at the given scales."""
    inc = _planar_increments(samples.odom_T_footprint)
    odom_T_footprint = _integrate(samples.odom_T_footprint[0], inc, distance_scale, turn_scale)
    odom_T_mount = odom_T_footprint @ samples.footprint_T_mount
    return dataclasses.replace(samples, odom_T_footprint=odom_T_footprint, odom_T_mount=odom_T_mount)


__all__ = ["ANCHOR_SPACING", "KEYFRAME_SPACING", "MAX_PAIR_SPAN", "MotionPairs", "keyframes", "kf_positions",
           "odometry_scales", "rescale_odometry", "select_pairs"]
