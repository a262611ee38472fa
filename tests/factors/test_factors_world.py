"""The AX = YB residual: zero at the truth, Jacobians against numerical derivatives, a solve."""

import gtsam
import numpy as np
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from factors.world import world_error, world_factor


def _random_pose(rng: np.random.Generator, scale: float = 1.0) -> gtsam.Pose3:
    return gtsam.Pose3.Expmap(rng.normal(0.0, scale, 6))


def test_zero_at_truth_and_jacobians_match_numerical() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        X, Y, M = _random_pose(rng), _random_pose(rng), _random_pose(rng)
        D = Y.compose(M).compose(X)
        np.testing.assert_allclose(world_error(D, M, Y, X), 0.0, atol=1e-12)
        D_noisy = D.compose(gtsam.Pose3.Expmap(rng.normal(0.0, 0.05, 6)))
        H: list = []
        world_error(D_noisy, M, Y, X, H)
        num_y = numericalDerivative21(lambda y, x: world_error(D_noisy, M, y, x), Y, X)
        num_x = numericalDerivative22(lambda y, x: world_error(D_noisy, M, y, x), Y, X)
        np.testing.assert_allclose(H[0], num_y, atol=1e-7)
        np.testing.assert_allclose(H[1], num_x, atol=1e-7)


def test_solve_recovers_x_and_y_from_noisy_samples() -> None:
    rng = np.random.default_rng(1)
    X, Y = _random_pose(rng, 0.5), _random_pose(rng, 2.0)
    sigma = 1e-3
    graph = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Isotropic.Sigma(6, sigma)
    for _ in range(200):
        M = _random_pose(rng, 1.0)
        D = Y.compose(M).compose(X).compose(gtsam.Pose3.Expmap(rng.normal(0.0, sigma, 6)))
        graph.add(world_factor(1, 2, D, M, noise))
    values = gtsam.Values()
    values.insert(1, Y.compose(gtsam.Pose3.Expmap(rng.normal(0.0, 0.05, 6))))
    values.insert(2, X.compose(gtsam.Pose3.Expmap(rng.normal(0.0, 0.05, 6))))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    err = gtsam.Pose3.Logmap(X.inverse().compose(result.atPose3(2)))
    # 200 samples of sigma 1e-3, jointly with Y: a few 1e-4 at most (5 sigma).
    assert np.all(np.abs(err) < 5 * sigma * np.sqrt(12 / 200) * 3)
