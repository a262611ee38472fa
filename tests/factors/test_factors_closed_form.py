import gtsam
import numpy as np

from factors import (
    handeye_closed_form,
    height_from_floor,
    rotation_from_axes,
    translation_direction_pairs,
    translation_from_rotations,
)
from tests.support.random_poses import footprint_on_plane, random_pose, random_rot, random_unit

ATOL = 1e-9


def _motion_about(rng, axis_mount, X, angle=None, planar=False):
    """Robot motion rotating about a mount axis (random angle, random translation), and B = X^-1 A X."""
    angle = rng.uniform(0.2, 1.0) * rng.choice([-1.0, 1.0]) if angle is None else angle
    t = rng.normal(size=3) * 0.3
    if planar:
        t -= (t @ axis_mount) * axis_mount
    A = gtsam.Pose3(gtsam.Rot3.Expmap(axis_mount * angle), t)
    return A, X.inverse().compose(A).compose(X)


def _translation(rng, X, direction):
    A = gtsam.Pose3(gtsam.Rot3(), direction * rng.uniform(0.2, 1.0))
    return A, X.inverse().compose(A).compose(X)


def test_rotation_from_axes_full_rank(rng):
    R = random_rot(rng)
    k_s = np.array([random_unit(rng) for _ in range(6)])
    k_r = k_s @ R.matrix().T
    fit = rotation_from_axes(k_r, k_s)
    assert fit.rank == 3 and fit.null_axes.shape == (0, 3)
    np.testing.assert_allclose(fit.rotation.matrix(), R.matrix(), atol=ATOL)
    # Two non-parallel pairs already determine R (rank 2).
    fit2 = rotation_from_axes(k_r[:2] * 3.0, k_s[:2], weights=[1.0, 0.5])
    assert fit2.rank == 2
    np.testing.assert_allclose(fit2.rotation.matrix(), R.matrix(), atol=ATOL)


def test_rotation_from_axes_parallel_reports_rank_one(rng):
    R = random_rot(rng)
    k = random_unit(rng)
    k_s = np.array([k, k, -k])
    k_r = k_s @ R.matrix().T
    fit = rotation_from_axes(k_r, k_s)
    assert fit.rank == 1
    assert fit.null_axes.shape == (1, 3)
    np.testing.assert_allclose(abs(fit.null_axes[0] @ (R.matrix() @ k)), 1.0, atol=ATOL)
    np.testing.assert_allclose(fit.rotation.matrix() @ k, R.matrix() @ k, atol=ATOL)  # axis still aligned
    # A prior fills the free angle: of the solutions Exp(phi k_r) R, the one closest to the prior.
    prior = gtsam.Rot3.Expmap(R.matrix() @ k * 0.3).compose(R)
    fit_p = rotation_from_axes(k_r, k_s, prior=R)
    np.testing.assert_allclose(fit_p.rotation.matrix(), R.matrix(), atol=ATOL)
    fit_q = rotation_from_axes(k_r, k_s, prior=prior)
    np.testing.assert_allclose(fit_q.rotation.matrix(), prior.matrix(), atol=ATOL)
    assert rotation_from_axes(np.zeros((0, 3)), np.zeros((0, 3))).rank == 0


def test_closed_form_recovers_X_from_two_axes(rng):
    for _ in range(5):
        X = random_pose(rng, trans_scale=0.2)
        ax1, ax2 = random_unit(rng), random_unit(rng)
        motions = [_motion_about(rng, ax, X) for ax in (ax1, ax1, ax2, ax2)]
        X_est, diag = handeye_closed_form([m[0] for m in motions], [m[1].matrix() for m in motions])
        assert diag.rotation.rank >= 2 and diag.n_rotation_pairs == 4
        assert diag.translation_null_directions.shape == (0, 3)
        np.testing.assert_allclose(X_est.matrix(), X.matrix(), atol=ATOL)


def test_single_axis_leaves_translation_along_axis(rng):
    X = random_pose(rng, trans_scale=0.2)
    z = np.array([0.0, 0.0, 1.0])
    motions = [_motion_about(rng, z, X, planar=True) for _ in range(4)]
    motions += [_translation(rng, X, np.array([1.0, 0.0, 0.0])), _translation(rng, X, np.array([0.6, 0.8, 0.0]))]
    As, Bs = [m[0] for m in motions], [m[1] for m in motions]
    X_est, diag = handeye_closed_form(As, Bs)
    # Rotation: the axis plus the forward directions (Eq. 13) determine it fully.
    assert diag.n_rotation_pairs == 4 and diag.n_translation_pairs == 2
    assert diag.rotation.rank >= 2
    np.testing.assert_allclose(X_est.rotation().matrix(), X.rotation().matrix(), atol=ATOL)
    # Translation: a 1-D null space along the rotation axis (mount z).
    null = diag.translation_null_directions
    assert null.shape == (1, 3)
    np.testing.assert_allclose(abs(null[0] @ z), 1.0, atol=ATOL)
    assert diag.translation.singular_values[-1] < 1e-12
    np.testing.assert_allclose(X_est.translation()[:2], X.translation()[:2], atol=ATOL)
    assert abs(X_est.translation() @ z) < ATOL  # minimum norm along the null direction

    # The floor fixes the height (Eqs. 14-15).
    n = np.array([0.0, 1.0, 0.0])  # y-up map
    d = 0.4
    footprint_T_mount = gtsam.Pose3(gtsam.Rot3.Rz(0.2), np.array([0.02, 0.0, 1.1]))
    map_T_device, mount_T_footprint = [], []
    for _ in range(10):
        map_T_footprint = footprint_on_plane(rng, n, d)
        map_T_device.append(map_T_footprint.compose(footprint_T_mount).compose(X))
        mount_T_footprint.append(footprint_T_mount.inverse())
    h = height_from_floor(X_est.rotation(), X_est.translation(), null[0], n, d, map_T_device, mount_T_footprint)
    np.testing.assert_allclose(h.translation, X.translation(), atol=ATOL)
    assert h.residual_rms < ATOL and h.singular_values[0] > 1.0


def test_single_axis_rotation_only_reports_rotation_null(rng):
    X = random_pose(rng, trans_scale=0.2)
    z = np.array([0.0, 0.0, 1.0])
    motions = [_motion_about(rng, z, X, planar=True) for _ in range(4)]
    _, diag = handeye_closed_form([m[0] for m in motions], [m[1] for m in motions])
    assert diag.rotation.rank == 1
    np.testing.assert_allclose(abs(diag.rotation_null_axes[0] @ z), 1.0, atol=ATOL)


def test_translation_from_rotations_direct(rng):
    X = random_pose(rng, trans_scale=0.2)
    motions = [_motion_about(rng, random_unit(rng), X) for _ in range(3)]
    R_r = np.array([m[0].rotation().matrix() for m in motions])
    t_r = np.array([m[0].translation() for m in motions])
    t_s = np.array([m[1].translation() for m in motions])
    fit = translation_from_rotations(R_r, t_r, t_s, X.rotation())
    np.testing.assert_allclose(fit.translation, X.translation(), atol=ATOL)
    assert fit.null_directions.shape == (0, 3) and fit.residual_rms < ATOL


def test_translation_direction_pairs_selects_pure_translations(rng):
    X = random_pose(rng)
    m1 = _translation(rng, X, random_unit(rng))
    m2 = _motion_about(rng, random_unit(rng), X, angle=0.5)
    m3 = (gtsam.Pose3(), gtsam.Pose3())  # standing still
    k_r, k_s, mask = translation_direction_pairs([m1[0], m2[0], m3[0]], [m1[1], m2[1], m3[1]])
    assert mask.tolist() == [True, False, False]
    np.testing.assert_allclose(k_r[0], X.rotation().matrix() @ k_s[0], atol=ATOL)
