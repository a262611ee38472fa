import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11, numericalDerivative21, numericalDerivative22

from factors import (
    handeye_closed_form,
    handeye_error,
    handeye_factor,
    handeye_factor2,
    motion_covariance,
    motion_noise,
)
from tests.support.random_poses import random_pose

JAC_ATOL = 1e-7


def test_residual_zero_at_truth(rng):
    for _ in range(5):
        X_i = random_pose(rng, trans_scale=0.3)
        X_j = X_i.compose(gtsam.Pose3.Expmap(rng.normal(size=6) * 0.01))  # drift
        A = random_pose(rng)
        B = X_i.inverse().compose(A).compose(X_j)
        np.testing.assert_allclose(handeye_error(A, B, X_i, X_j), 0.0, atol=1e-12)
        B_rigid = X_i.inverse().compose(A).compose(X_i)
        np.testing.assert_allclose(handeye_error(A.matrix(), B_rigid.matrix(), X_i, X_i), 0.0, atol=1e-12)


def test_jacobians_match_numerical(rng):
    for _ in range(5):
        A, B = random_pose(rng), random_pose(rng)
        X_i, X_j = random_pose(rng), random_pose(rng)
        H: list = []
        handeye_error(A, B, X_i, X_j, H)
        f = lambda xi, xj: handeye_error(A, B, xi, xj)  # noqa: E731
        np.testing.assert_allclose(H[0], numericalDerivative21(f, X_i, X_j), atol=JAC_ATOL)
        np.testing.assert_allclose(H[1], numericalDerivative22(f, X_i, X_j), atol=JAC_ATOL)


def _unit_noise(dim: int) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Unit.Create(dim)


def test_one_key_factor_value_and_jacobian(rng):
    for _ in range(3):
        A, B, X = random_pose(rng), random_pose(rng), random_pose(rng)
        factor = handeye_factor(7, A, B, _unit_noise(6))
        values = gtsam.Values()
        values.insert(7, X)
        e = handeye_error(A, B, X, X)
        np.testing.assert_allclose(factor.unwhitenedError(values), e, atol=1e-12)
        lin = factor.linearize(values)
        J, b = lin.jacobian()
        num = numericalDerivative11(lambda x: handeye_error(A, B, x, x), X)
        np.testing.assert_allclose(J, num, atol=JAC_ATOL)
        np.testing.assert_allclose(b, -e, atol=1e-12)


def test_two_key_factor_value_and_jacobian(rng):
    A, B, X_i, X_j = (random_pose(rng) for _ in range(4))
    factor = handeye_factor2(1, 2, A, B, _unit_noise(6))
    values = gtsam.Values()
    values.insert(1, X_i)
    values.insert(2, X_j)
    J, b = factor.linearize(values).jacobian()
    f = lambda xi, xj: handeye_error(A, B, xi, xj)  # noqa: E731
    np.testing.assert_allclose(J[:, :6], numericalDerivative21(f, X_i, X_j), atol=JAC_ATOL)
    np.testing.assert_allclose(J[:, 6:], numericalDerivative22(f, X_i, X_j), atol=JAC_ATOL)
    np.testing.assert_allclose(b, -f(X_i, X_j), atol=1e-12)
    with pytest.raises(ValueError, match="distinct"):
        handeye_factor2(3, 3, A, B, _unit_noise(6))


def test_motion_noise_identity_motion():
    identity = gtsam.Pose3()
    s = motion_noise(identity, identity, 0.01, 0.02, 0.03, 0.04, identity)
    expected = np.sqrt(2.0 * np.array([0.01**2 + 0.03**2] * 3 + [0.02**2 + 0.04**2] * 3))
    np.testing.assert_allclose(s, expected, rtol=1e-12)


def test_motion_covariance_matches_monte_carlo(rng):
    X = random_pose(rng, trans_scale=0.2)
    T_om = [random_pose(rng, trans_scale=1.0) for _ in range(2)]
    A = T_om[0].inverse().compose(T_om[1])
    T_md = [T.compose(X) for T in T_om]  # map = odom here
    B = T_md[0].inverse().compose(T_md[1])
    sd_r, sd_t, sr_r, sr_t = 2e-4, 3e-4, 1e-4, 5e-4
    cov = motion_covariance(A, B, sd_r, sd_t, sr_r, sr_t, X)
    sig_d = np.array([sd_r] * 3 + [sd_t] * 3)
    sig_r = np.array([sr_r] * 3 + [sr_t] * 3)
    n_mc = 4000
    errs = np.empty((n_mc, 6))
    for k in range(n_mc):
        Tm = [T.compose(gtsam.Pose3.Expmap(rng.normal(size=6) * sig_r)) for T in T_om]
        Td = [T.compose(gtsam.Pose3.Expmap(rng.normal(size=6) * sig_d)) for T in T_md]
        errs[k] = handeye_error(Tm[0].between(Tm[1]), Td[0].between(Td[1]), X, X)
    emp = np.cov(errs.T)
    # Sample covariance of 4000 draws: ~ 2.2% relative error on the diagonal; 10% is > 4 sigma.
    np.testing.assert_allclose(np.diag(emp), np.diag(cov), rtol=0.1)
    np.testing.assert_allclose(emp, cov, atol=0.1 * np.sqrt(np.outer(np.diag(cov), np.diag(cov))).max())


def test_lm_recovers_X_within_noise(rng):
    X_true = gtsam.Pose3(gtsam.Rot3.Rodrigues(0.5, -0.5, -0.7), np.array([0.08, 0.03, 0.13]))
    s_rot, s_trans = 1e-3, 1e-3  # per pose, device and robot
    n_motions = 80
    As, Bs = [], []
    for _ in range(n_motions):
        # Independent pose pairs, so motions are independent and the factor noise is exact to first order.
        M_i = random_pose(rng, trans_scale=1.0)
        M_j = M_i.compose(random_pose(rng, rot_scale=0.8, trans_scale=0.3))
        D_i, D_j = M_i.compose(X_true), M_j.compose(X_true)
        nz = lambda: gtsam.Pose3.Expmap(rng.normal(size=6) * np.array([s_rot] * 3 + [s_trans] * 3))  # noqa: E731
        M_i, M_j, D_i, D_j = (T.compose(nz()) for T in (M_i, M_j, D_i, D_j))
        As.append(M_i.between(M_j))
        Bs.append(D_i.between(D_j))
    X0, diag = handeye_closed_form(As, Bs)
    assert diag.rotation.rank == 3 and diag.translation.null_directions.shape == (0, 3)
    graph = gtsam.NonlinearFactorGraph()
    for A, B in zip(As, Bs):
        sig = motion_noise(A, B, s_rot, s_trans, s_rot, s_trans, X0)
        graph.add(handeye_factor(0, A, B, gtsam.noiseModel.Diagonal.Sigmas(sig)))
    init = gtsam.Values()
    init.insert(0, X0.compose(gtsam.Pose3.Expmap(np.array([0.05, -0.05, 0.05, 0.02, 0.02, -0.02]))))
    result = gtsam.LevenbergMarquardtOptimizer(graph, init, gtsam.LevenbergMarquardtParams()).optimize()
    X_est = result.atPose3(0)
    cov = gtsam.Marginals(graph, result).marginalCovariance(0)
    err = X_est.localCoordinates(X_true)
    mahalanobis2 = float(err @ np.linalg.solve(cov, err))
    assert mahalanobis2 < 27.9  # chi2(6) at 1 - 1e-4
    # The bound above is the real test; this one documents the scale (sigma ~ 1e-4).
    assert np.all(np.abs(err) < 6.0 * np.sqrt(np.diag(cov)))
