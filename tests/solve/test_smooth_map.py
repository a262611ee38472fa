"""``slamcal smooth --frame map``: the smoothed trajectory in the navigation map, and ``--bag`` with ``/tf``."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from estimator.core import poses
from estimator.errors import ConfigError
from estimator.io import messages as msgs
from estimator.io.trajectories import read_tum
from estimator.solve import navframe as nf
from estimator.solve import smooth as sm
from tests.support import tf_consumer as tc


@pytest.fixture(scope="module")
def navigate(simulated) -> Path:
    return simulated("pepper", "navigate", 2, duration=60.0)


def _args(folder: Path, out: Path, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sm.add_arguments(parser)
    return parser.parse_args([str(folder / "session"), "--config", str(folder / "config.yaml"), "--calibration",
                              str(folder / "truth" / "extrinsic.yaml"), "--out", str(out), *extra])


def _errors(truth: tc.NavTruth, stamps: np.ndarray, T: np.ndarray, t0: float, t1: float) -> np.ndarray:
    keep = (stamps >= t0) & (stamps <= t1)
    ns = np.rint(stamps[keep] * 1e9).astype(np.int64)
    true = truth.at(truth.robot_ns(ns))
    return np.hypot(T[keep, 0, 3] - true[:, 0], T[keep, 1, 3] - true[:, 1])


def test_smooth_in_map_with_the_sessions_initial_pose_and_a_bag_with_tf(navigate, tmp_path, bag_messages):
    out, bag = tmp_path / "traj_map.tum", tmp_path / "map_bag"
    assert sm.main(_args(navigate, out, "--frame", "map", "--bag", str(bag))) == 0
    stamps, T = read_tum(out)
    truth = tc.load_truth(navigate)
    lost = truth.navigation["tracking_loss"]
    reference = tc.continuity_reference(truth)
    # The session's /initialpose anchors the whole trajectory (it comes first offline), the relocalization
    # by continuity: before the loss as the footprint (a few mm), after it as the odometry's drift allows.
    before = _errors(truth, stamps, T, stamps[0], lost["last_pose"])
    after = _errors(truth, stamps, T, lost["first_pose"] + 5.0, stamps[-1])
    print(f"\nsmooth --frame map: before the loss RMS {100 * np.sqrt(np.mean(before**2)):.2f} cm, max "
          f"{100 * before.max():.2f} cm; after RMS {100 * np.sqrt(np.mean(after**2)):.2f} cm "
          f"(continuity reference {reference})")
    assert np.sqrt(np.mean(before**2)) < 0.02 and before.max() < 0.05
    assert np.sqrt(np.mean(after**2)) < reference.rms + 0.02
    assert np.all(T[:, 2, 3] == 0.0) and np.allclose(T[:, 2, 2], 1.0)  # planar
    messages = bag_messages(bag)
    fp, tf = messages[sm.FOOTPRINT_TOPIC], messages[sm.TF_TOPIC]
    assert len(fp) == len(tf) == len(stamps)
    assert {m.header.frame_id for _, m in fp} == {"map"}
    # /tf: map -> odom, odom -> footprint per pose; composed, the footprint in map of the trajectory.
    k = len(tf) // 2
    tr = msgs.transforms_from_msg(tf[k][1])
    assert [(x.parent, x.child) for x in tr] == [("map", "odom"), ("odom", "base_footprint")]
    M = poses.from_tq(tr[0].translation, tr[0].quat_xyzw) @ poses.from_tq(tr[1].translation, tr[1].quat_xyzw)
    assert np.allclose(M, T[k], atol=1e-9)
    assert tr[0].stamp == pytest.approx(stamps[k], abs=1e-9)


def test_smooth_in_map_from_a_given_initial_pose(navigate, tmp_path):
    out = tmp_path / "traj_given.tum"
    assert sm.main(_args(navigate, out, "--frame", "map", "--initial-pose", "1.5,-2.0,0.5")) == 0
    stamps, T = read_tum(out)
    first = nf.planar(T[0])
    assert math.hypot(first[0] - 1.5, first[1] + 2.0) < 1e-3 and abs(nf.wrap(first[2] - 0.5)) < 1e-3


def test_smooth_in_map_refuses_a_bad_initial_pose(navigate, tmp_path):
    with pytest.raises(ConfigError, match="--initial-pose"):
        sm.main(_args(navigate, tmp_path / "x.tum", "--frame", "map", "--initial-pose", "1,2"))
    with pytest.raises(ConfigError, match="--initial-pose"):
        sm.main(_args(navigate, tmp_path / "x.tum", "--initial-pose", "1,2,3"))
    assert not (tmp_path / "x.tum").exists()
