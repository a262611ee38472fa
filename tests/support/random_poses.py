"""Random Lie-group samples for the factors tests (seeded by the caller's rng)."""

from __future__ import annotations

import gtsam
import numpy as np


def random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_rot(rng: np.random.Generator, scale: float = np.pi) -> gtsam.Rot3:
    return gtsam.Rot3.Expmap(random_unit(rng) * rng.uniform(0.0, scale))


def random_pose(rng: np.random.Generator, rot_scale: float = np.pi, trans_scale: float = 1.0) -> gtsam.Pose3:
    return gtsam.Pose3(random_rot(rng, rot_scale), rng.normal(size=3) * trans_scale)


def footprint_on_plane(rng: np.random.Generator, n: np.ndarray, d: float) -> gtsam.Pose3:
    """A random map_T_footprint with z = n and origin on the plane n.p + d = 0."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x)
    R0 = np.column_stack([x, np.cross(n, x), n])
    yaw = gtsam.Rot3.Expmap(n * rng.uniform(-np.pi, np.pi)).matrix()
    p = rng.normal(size=3) * 3.0
    p -= (n @ p + d) * n
    return gtsam.Pose3(gtsam.Rot3(yaw @ R0), p)


def tilted_normal(rng: np.random.Generator) -> np.ndarray:
    """A floor normal near map y (HoloLens-style y-up map), slightly tilted."""
    n = np.array([0.0, 1.0, 0.0]) + 0.1 * rng.normal(size=3)
    return n / np.linalg.norm(n)
