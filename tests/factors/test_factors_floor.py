import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11, numericalDerivative21, numericalDerivative22

from factors import (
    align_to_floor,
    align_to_floor_batch,
    floor_error,
    floor_factor,
    floor_factor_corrected,
    tangent_basis,
)
from tests.support.random_poses import footprint_on_plane, random_pose, random_rot, random_unit, tilted_normal

JAC_ATOL = 1e-7


def _scene(rng):
    """A consistent frame: footprint on the floor, kinematics, X, device pose."""
    n = tilted_normal(rng)
    d = rng.uniform(-1.0, 1.0)
    map_T_footprint = footprint_on_plane(rng, n, d)
    footprint_T_mount = gtsam.Pose3(random_rot(rng, 0.5), np.array([0.05, 0.0, 1.2]) + 0.05 * rng.normal(size=3))
    X = random_pose(rng, trans_scale=0.1)
    map_T_device = map_T_footprint.compose(footprint_T_mount).compose(X)
    return n, d, map_T_footprint, footprint_T_mount, X, map_T_device


def test_tangent_basis_right_handed(rng):
    for _ in range(5):
        n = random_unit(rng)
        b = tangent_basis(n)
        np.testing.assert_allclose(b @ b.T, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(np.cross(b[0], b[1]), n, atol=1e-12)


def test_residual_zero_at_truth(rng):
    for _ in range(5):
        n, d, _, F, X, D = _scene(rng)
        np.testing.assert_allclose(floor_error(D, X, F, n, d), 0.0, atol=1e-12)
        np.testing.assert_allclose(floor_error(D.matrix(), X, F.matrix(), 2.0 * n, 2.0 * d), 0.0, atol=1e-12)
        np.testing.assert_allclose(floor_error(D, X, F, n, d, R_c=gtsam.Rot3()), 0.0, atol=1e-12)


def test_residual_meaning(rng):
    n, d, M, F, X, D = _scene(rng)
    b1, b2 = tangent_basis(n)
    phi = 1e-4 * random_unit(rng)
    lift = 0.03
    # Rotate the upright footprint by phi (map axes) about its origin, then lift it along n.
    M_err = gtsam.Pose3(gtsam.Rot3.Expmap(phi), np.zeros(3))
    p = M.translation()
    M_bad = gtsam.Pose3(M_err.rotation().compose(M.rotation()), p + lift * n)
    D_bad = M_bad.compose(F).compose(X)
    r = floor_error(D_bad, X, F, n, d)
    np.testing.assert_allclose(r[0], lift, atol=1e-12)
    np.testing.assert_allclose(r[1:], [phi @ b2, -phi @ b1], atol=1e-8)


def test_jacobian_wrt_X(rng):
    for _ in range(5):
        n, d, _, F, _, _ = _scene(rng)
        D, X = random_pose(rng), random_pose(rng)
        H: list = []
        floor_error(D, X, F, n, d, H)
        num = numericalDerivative11(lambda x: floor_error(D, x, F, n, d), X)
        np.testing.assert_allclose(H[0], num, atol=JAC_ATOL)


def test_jacobians_corrected_variant(rng):
    for _ in range(5):
        n, d, _, F, _, _ = _scene(rng)
        D, X, R_c = random_pose(rng), random_pose(rng), random_rot(rng, 0.3)
        H: list = []
        floor_error(D, X, F, n, d, H, R_c=R_c)
        f = lambda x, rc: floor_error(D, x, F, n, d, R_c=rc)  # noqa: E731
        np.testing.assert_allclose(H[0], numericalDerivative21(f, X, R_c), atol=JAC_ATOL)
        np.testing.assert_allclose(H[1], numericalDerivative22(f, X, R_c), atol=JAC_ATOL)


def test_factors_match_function(rng):
    n, d, _, F, _, _ = _scene(rng)
    D, X, R_c = random_pose(rng), random_pose(rng), random_rot(rng, 0.3)
    values = gtsam.Values()
    values.insert(0, X)
    values.insert(1, R_c)
    unit = gtsam.noiseModel.Unit.Create(3)

    H: list = []
    e = floor_error(D, X, F, n, d, H)
    J, b = floor_factor(0, D, F, n, d, unit).linearize(values).jacobian()
    np.testing.assert_allclose(J, H[0], atol=1e-12)
    np.testing.assert_allclose(b, -e, atol=1e-12)

    H = []
    e = floor_error(D, X, F, n, d, H, R_c=R_c)
    J, b = floor_factor_corrected(0, 1, D, F, n, d, unit).linearize(values).jacobian()
    np.testing.assert_allclose(J, np.hstack(H), atol=1e-12)
    np.testing.assert_allclose(b, -e, atol=1e-12)


def _tilt_error(rng, n, pivot_point, angle):
    """A rotation by `angle` about an axis orthogonal to n, about `pivot_point`."""
    axis = np.cross(n, random_unit(rng))
    axis /= np.linalg.norm(axis)
    R_e = gtsam.Rot3.Expmap(axis * angle)
    return gtsam.Pose3(R_e, pivot_point - R_e.matrix() @ pivot_point)


@pytest.mark.parametrize("pivot", ["mount", "device"])
def test_align_removes_tilt_about_pivot_exactly(rng, pivot):
    for _ in range(5):
        n, d, M_true, F, X, D = _scene(rng)
        map_T_mount = D.compose(X.inverse())
        c = (map_T_mount if pivot == "mount" else D).translation()
        err = _tilt_error(rng, n, c, rng.uniform(0.01, 0.3))
        M_pred = err.compose(M_true)
        # The error moved the pivot frames rigidly with the footprint; their origin c is unchanged.
        out = align_to_floor(M_pred, err.compose(D), err.compose(map_T_mount), n, d, pivot=pivot)
        np.testing.assert_allclose(out.matrix(), M_true.matrix(), atol=1e-12)
        # Without projection too: a pure tilt about the pivot needs none.
        out2 = align_to_floor(M_pred, D, map_T_mount, n, d, pivot=pivot, project=False)
        np.testing.assert_allclose(out2.matrix(), M_true.matrix(), atol=1e-12)


def test_align_general_error_lands_upright_on_floor(rng):
    n, d, M_true, F, X, D = _scene(rng)
    M_pred = M_true.compose(random_pose(rng, rot_scale=0.5, trans_scale=0.2))
    out = align_to_floor(M_pred, D, None, n, d, pivot="device")
    np.testing.assert_allclose(out.rotation().matrix()[:, 2], n, atol=1e-12)
    np.testing.assert_allclose(n @ out.translation() + d, 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="map_T_mount"):
        align_to_floor(M_pred, D, None, n, d, pivot="mount")


def test_align_batch_equals_scalar(rng):
    n = tilted_normal(rng)
    d = 0.7
    N = 40
    M = np.array([random_pose(rng).matrix() for _ in range(N)])
    M[0] = footprint_on_plane(rng, n, d).matrix()  # already aligned
    flip = footprint_on_plane(rng, n, d).matrix()
    flip[:3, :3] = flip[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # upside down: antiparallel branch
    M[1] = flip
    Dm = np.array([random_pose(rng).matrix() for _ in range(N)])
    Mm = np.array([random_pose(rng).matrix() for _ in range(N)])
    for pivot in ("mount", "device"):
        batch = align_to_floor_batch(M, Dm, Mm, n, d, pivot=pivot)
        for k in range(N):
            scalar = align_to_floor(M[k], Dm[k], Mm[k], n, d, pivot=pivot)
            np.testing.assert_allclose(batch[k], scalar.matrix(), atol=1e-12)
        np.testing.assert_allclose(batch[:, :3, 2], np.broadcast_to(n, (N, 3)), atol=1e-12)
        # Rotations stay proper.
        np.testing.assert_allclose(np.linalg.det(batch[:, :3, :3]), 1.0, atol=1e-12)
    # Pivot origins as (N, 3) work the same.
    np.testing.assert_allclose(
        align_to_floor_batch(M, None, Mm[:, :3, 3], n, d), align_to_floor_batch(M, None, Mm, n, d), atol=0
    )
