"""The timing search's screening: a fit stopped after a few iterations, then resumed, ends where one whole fit does."""

from __future__ import annotations

import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.io.session import read_session
from estimator.timing import search
from estimator.timing.tracks import RobotSide, track_from_quats


def test_a_resumed_fit_is_the_uninterrupted_fit(simulated):
    folder = simulated("pepper", "bidir", 0, lag=0.03, clock_offset=0.05)
    samples = read_session(folder / "session", Config.from_yaml(folder / "config.yaml"))
    _, q_dev = poses.to_tq(samples.map_T_device)
    _, q_mount = poses.to_tq(samples.odom_T_mount)
    device = track_from_quats(samples.stamps, q_dev.reshape(-1, 4), 0.5)
    robot = RobotSide([track_from_quats(samples.stamps, q_mount.reshape(-1, 4), 0.5)], ["robot"])
    problem = search.PairProblem(device, robot, search._device_pairs(device))
    S = np.ones((1, 1))
    start = np.array([0.04])
    whole = problem.fit(start, S, iterations=12)
    short = problem.fit(start, S, iterations=search.SCREEN_ITERATIONS)
    assert whole is not None and short is not None
    assert short.resume is not None  # it really stopped short
    resumed = problem.fit(short.shifts, S, iterations=12, resume=short)
    assert resumed is not None
    assert np.array_equal(resumed.shifts, whole.shifts)
    assert np.array_equal(resumed.R_X, whole.R_X)
    assert np.array_equal(resumed.cov, whole.cov)
    assert abs(short.shifts[0] - whole.shifts[0]) < 1e-3  # already close: enough to rank candidates
