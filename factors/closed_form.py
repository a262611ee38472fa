"""Closed-form start for X = mount_T_device (paper Sec. III, Eqs. 8-15), no initial guess needed.

Motions: `A = {R_r, t_r}` = `mount_i_T_mount_j`, `B = {R_s, t_s}` =
`device_i_T_device_j`, and `A X = X B`:

- rotation: `k_r = R_hat k_s` for rotation axes (Eq. 8) and, for near-pure
  translations, for translation directions (Eq. 13); solved by weighted
  Kabsch/SVD,
- translation: `(I - R_r) t = t_r - R_hat t_s` (Eqs. 9-12) stacked over all
  motions; solved by SVD, minimum norm along the undetermined directions,
- height: the floor fixes what remains along a null direction (Eqs. 14-15).

All directions (axes, null spaces) are in `mount` axes unless said otherwise;
translations in metres, angles in radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from ._lie import PoseLike, as_matrix_batch, normalize_plane, skew


@dataclass(frozen=True)
class RotationFit:
    """Result of `rotation_from_axes`.

    Attributes:
        rotation: `mount_R_device` (Rot3).
        rank: rank of the weighted correlation of the direction pairs (0..3);
            3 or 2 means the rotation is determined, 1 leaves the rotation
            about `null_axes` free, 0 means no information.
        singular_values: (3,) singular values of `sum w k_r k_s^T`, descending.
        null_axes: undetermined rotation axes in mount axes: (1, 3) for
            rank 1, (3, 3) for rank 0, else (0, 3).
    """

    rotation: gtsam.Rot3
    rank: int
    singular_values: np.ndarray
    null_axes: np.ndarray


@dataclass(frozen=True)
class TranslationFit:
    """Result of `translation_from_rotations`.

    Attributes:
        translation: (3,) `t` in mount axes [m]; zero component along `null_directions`.
        singular_values: (3,) singular values of the stacked `(I - R_r)`, descending.
        null_directions: (k, 3) unit directions (mount axes) that the motions
            do not determine, e.g. the axis of a single rotation direction.
        residual_rms: RMS of the stacked residual [m].
    """

    translation: np.ndarray
    singular_values: np.ndarray
    null_directions: np.ndarray
    residual_rms: float


@dataclass(frozen=True)
class HeightFit:
    """Result of `height_from_floor`.

    Attributes:
        translation: (3,) completed `t` in mount axes [m].
        coefficients: (k,) amounts added along each given null direction [m].
        singular_values: (k,) singular values of the floor system [unitless, grows with sqrt(N)].
        residual_rms: RMS footprint height above the floor after the fit [m].
    """

    translation: np.ndarray
    coefficients: np.ndarray
    singular_values: np.ndarray
    residual_rms: float


@dataclass(frozen=True)
class ClosedFormDiagnostics:
    """Diagnostics of `handeye_closed_form`.

    Attributes:
        n_rotation_pairs: motions used as rotation-axis pairs (Eq. 8).
        n_translation_pairs: motions used as translation-direction pairs (Eq. 13).
        rotation: the `RotationFit` (rank, singular values, free rotation axes in mount).
        translation: the `TranslationFit` (singular values, null directions in mount).
    """

    n_rotation_pairs: int
    n_translation_pairs: int
    rotation: RotationFit
    translation: TranslationFit
    used_rotation: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, bool))
    used_translation: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, bool))

    @property
    def rotation_null_axes(self) -> np.ndarray:
        """Rotation axes (mount) left undetermined, (k, 3)."""
        return self.rotation.null_axes

    @property
    def translation_null_directions(self) -> np.ndarray:
        """Translation directions (mount) left undetermined, (k, 3)."""
        return self.translation.null_directions


def _unit_rows(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("direction vectors must be non-zero")
    return v / norm


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    return gtsam.Rot3.Expmap(np.asarray(axis, dtype=float) * angle).matrix()


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit a onto unit b."""
    v = np.cross(a, b)
    s, c = float(np.linalg.norm(v)), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        helper = np.zeros(3)
        helper[int(np.argmin(np.abs(a)))] = 1.0
        axis = np.cross(a, helper)
        return _rot_about(axis / np.linalg.norm(axis), np.pi)
    return _rot_about(v / s, np.arctan2(s, c))


def rotation_from_axes(
    k_r: np.ndarray,
    k_s: np.ndarray,
    weights: np.ndarray | Sequence[float] | None = None,
    prior: gtsam.Rot3 | None = None,
    rtol: float = 1e-4,
) -> RotationFit:
    """Least-squares `R` with `k_r = R k_s` (Eq. 8, Eq. 13) by weighted Kabsch/SVD.

    Minimises `sum_i w_i |k_r_i - R k_s_i|^2` over rotations. Inputs are
    normalised. Rank is the number of singular values of `sum w k_r k_s^T`
    above `rtol * s_max`. Two non-parallel pairs (rank 2) determine R fully.
    With rank 1 (all pairs parallel) R is free about the common axis `k_r`:
    the returned R is the one closest to `prior` (Frobenius) if given, else the
    smallest rotation taking the dominant `k_s` direction onto the dominant
    `k_r` direction (first singular pair).

    Args:
        k_r: (N, 3) directions in mount axes (robot rotation axes / translation directions).
        k_s: (N, 3) matching directions in device axes.
        weights: (N,) non-negative weights, default ones.
        prior: optional `mount_R_device` guess used only to fill the free DoF.
        rtol: relative singular-value threshold for the rank.

    Returns:
        RotationFit with `rotation = mount_R_device`.
    """
    k_r = np.atleast_2d(np.asarray(k_r, dtype=float))
    k_s = np.atleast_2d(np.asarray(k_s, dtype=float))
    if k_r.shape != k_s.shape or k_r.shape[-1] != 3:
        raise ValueError(f"k_r and k_s must both be (N, 3), got {k_r.shape} and {k_s.shape}")
    N = k_r.shape[0]
    w = np.ones(N) if weights is None else np.asarray(weights, dtype=float).reshape(N)
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite and >= 0")
    if N == 0 or float(w.sum()) <= 0.0:
        R0 = prior if prior is not None else gtsam.Rot3()
        return RotationFit(R0, 0, np.zeros(3), np.eye(3))
    k_r, k_s = _unit_rows(k_r), _unit_rows(k_s)
    C = (k_r * w[:, None]).T @ k_s  # sum w k_r k_s^T
    U, S, Vt = np.linalg.svd(C)
    rank = int(np.sum(S > rtol * S[0])) if S[0] > 0 else 0
    if rank >= 2:
        D = np.diag([1.0, 1.0, -1.0 if np.linalg.det(U @ Vt) < 0 else 1.0])  # proper rotation
        R = U @ D @ Vt
        null = np.zeros((0, 3))
    else:
        # One direction pair (up to noise): align it, then fill the free angle.
        # C ~ s0 u v^T with s0 > 0 and R v = u, so the pair (v, u) has consistent signs.
        a_r, a_s = U[:, 0], Vt[0]
        R = _min_rotation(a_s, a_r)
        if prior is not None:
            # max_phi trace(Rp^T Exp(phi a_r) R): closed form in (cos phi, sin phi).
            W = R @ prior.matrix().T
            kWk = a_r @ W @ a_r
            cross_term = float(np.trace(skew(a_r) @ W))
            phi = np.arctan2(cross_term, np.trace(W) - kWk)
            R = _rot_about(a_r, phi) @ R
        null = a_r[None]
    return RotationFit(gtsam.Rot3(R), rank, S, null)


def translation_from_rotations(
    R_r: np.ndarray | Sequence[np.ndarray],
    t_r: np.ndarray,
    t_s: np.ndarray,
    R_hat: gtsam.Rot3 | np.ndarray,
    rtol: float = 1e-3,
) -> TranslationFit:
    """Least-squares `t` from `(I - R_r) t = t_r - R_hat t_s` (Eqs. 9-12) over all motions.

    The stacked (3N x 3) system is solved by SVD; directions whose singular
    value is below `rtol * sqrt(N)` (a rotation of angle theta contributes
    `2 sin(theta/2)` across its axis, 0 along it) are reported as null
    directions and get a zero component (minimum-norm solution, Eq. 10-12's
    `a k_r` term left for `height_from_floor` or a prior).

    Args:
        R_r: (N, 3, 3) robot rotations `mount_i_R_mount_j`.
        t_r: (N, 3) robot translations [m] (mount_i axes).
        t_s: (N, 3) device translations [m] (device_i axes).
        R_hat: `mount_R_device` (Rot3 or 3x3).
        rtol: threshold on singular values, relative to sqrt(N).

    Returns:
        TranslationFit (t in mount axes, singular values, null directions, residual RMS).
    """
    R_r = np.asarray(R_r, dtype=float).reshape(-1, 3, 3)
    N = R_r.shape[0]
    t_r = np.asarray(t_r, dtype=float).reshape(N, 3)
    t_s = np.asarray(t_s, dtype=float).reshape(N, 3)
    Rh = R_hat.matrix() if isinstance(R_hat, gtsam.Rot3) else np.asarray(R_hat, dtype=float)
    if N == 0:
        return TranslationFit(np.zeros(3), np.zeros(3), np.eye(3), 0.0)
    Cm = (np.eye(3) - R_r).reshape(3 * N, 3)
    rhs = (t_r - t_s @ Rh.T).reshape(3 * N)
    U, S, Vt = np.linalg.svd(Cm, full_matrices=False)
    keep = S > rtol * np.sqrt(N)
    t = Vt[keep].T @ ((U[:, keep].T @ rhs) / S[keep])
    res = Cm @ t - rhs
    return TranslationFit(t, S, Vt[~keep], float(np.sqrt(np.mean(res**2))))


def translation_direction_pairs(
    As: Sequence[PoseLike] | np.ndarray,
    Bs: Sequence[PoseLike] | np.ndarray,
    max_rotation: float = 0.02,
    min_distance: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Direction pairs from near-pure translations for `rotation_from_axes` (Eq. 13).

    With `R_r ~ I`, `t_r = R_hat t_s`; the normalised translations are a pair
    `(k_r, k_s)` just like rotation axes.

    Args:
        As: N robot motions `mount_i_T_mount_j` (Pose3 / 4x4 / (N,4,4)).
        Bs: N device motions `device_i_T_device_j`.
        max_rotation: largest robot and device rotation angle to count as pure translation [rad].
        min_distance: smallest robot and device translation to use [m].

    Returns:
        (k_r (M,3) mount axes, k_s (M,3) device axes, mask (N,) of the motions used).
    """
    A = as_matrix_batch(As)
    B = as_matrix_batch(Bs)
    ang_r = _angles(A[:, :3, :3])
    ang_s = _angles(B[:, :3, :3])
    tr, ts = A[:, :3, 3], B[:, :3, 3]
    mask = (
        (ang_r < max_rotation)
        & (ang_s < max_rotation)
        & (np.linalg.norm(tr, axis=1) > min_distance)
        & (np.linalg.norm(ts, axis=1) > min_distance)
    )
    return _unit_rows(tr[mask]) if mask.any() else np.zeros((0, 3)), (
        _unit_rows(ts[mask]) if mask.any() else np.zeros((0, 3))
    ), mask


def _angles(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def height_from_floor(
    R_hat: gtsam.Rot3 | np.ndarray,
    t_partial: np.ndarray,
    null_directions: np.ndarray,
    n: np.ndarray,
    d: float,
    map_T_device: Sequence[PoseLike] | np.ndarray,
    mount_T_footprint: Sequence[PoseLike] | np.ndarray,
) -> HeightFit:
    """Complete `t` along null directions so the footprint origin lies on the floor (Eqs. 14-15).

    With `t = t_partial + U c` (`U` the null directions as columns), the
    footprint origin in map is `p_k = R_Dk R_hat^T (p_fk - t) + t_Dk`
    (`p_fk` the footprint origin in mount), and `n . p_k + d = 0` is linear in
    `c`: `(n^T R_Dk R_hat^T U) c = n . (R_Dk R_hat^T (p_fk - t_partial) + t_Dk) + d`,
    solved in least squares over the samples.

    Args:
        R_hat: `mount_R_device` (Rot3 or 3x3).
        t_partial: (3,) translation from the motions [m], mount axes.
        null_directions: (3,) or (k, 3) unit directions in mount axes to solve along.
        n: floor normal in `map` (3,).
        d: floor offset [m]: the floor is `n . p + d = 0` in `map`.
        map_T_device: N device poses in `map`.
        mount_T_footprint: N kinematic footprint poses in mount (only origins used).

    Returns:
        HeightFit (completed t, coefficients along the directions, singular values, RMS height).
    """
    n, d = normalize_plane(n, d)
    Rh = R_hat.matrix() if isinstance(R_hat, gtsam.Rot3) else np.asarray(R_hat, dtype=float)
    U = np.atleast_2d(np.asarray(null_directions, dtype=float)).T  # (3, k)
    t0 = np.asarray(t_partial, dtype=float).reshape(3)
    D = as_matrix_batch(map_T_device)
    Fm = as_matrix_batch(mount_T_footprint)
    if D.shape[0] != Fm.shape[0]:
        raise ValueError(f"need as many footprint samples as device samples: {Fm.shape[0]} vs {D.shape[0]}")
    # n^T R_D R_hat^T x == g . x with g = R_hat R_D^T n (rows g_k)
    g = np.einsum("nji,j->ni", D[:, :3, :3], n) @ Rh.T
    Amat = g @ U  # (N, k)
    b = np.einsum("ni,ni->n", g, Fm[:, :3, 3] - t0) + D[:, :3, 3] @ n + d
    coef, *_ = np.linalg.lstsq(Amat, b, rcond=None)
    S = np.linalg.svd(Amat, compute_uv=False)
    t = t0 + U @ coef
    res = b - Amat @ coef
    return HeightFit(t, coef, S, float(np.sqrt(np.mean(res**2))))


def handeye_closed_form(
    As: Sequence[PoseLike] | np.ndarray,
    Bs: Sequence[PoseLike] | np.ndarray,
    min_rotation: float = 0.05,
    max_translation_rotation: float = 0.02,
    min_translation: float = 0.05,
    translation_weight: float = 1.0,
    prior_rotation: gtsam.Rot3 | None = None,
) -> tuple[gtsam.Pose3, ClosedFormDiagnostics]:
    """Closed-form X from motions: axes + translation directions, then translation LS.

    1. Rotation pairs (Eq. 8): motions with robot and device angle > `min_rotation`
       give `(k_r, k_s)` = normalised rotation vectors, weight = robot angle [rad]
       (capped at 1) since larger rotations have better-defined axes.
    2. Direction pairs (Eq. 13): near-pure translations (`translation_direction_pairs`),
       weight `translation_weight`.
    3. `R_hat` by `rotation_from_axes` on both sets.
    4. `t` by `translation_from_rotations` over all motions.

    Args:
        As: N robot motions `mount_i_T_mount_j` (Pose3 / 4x4 / (N,4,4)).
        Bs: N device motions `device_i_T_device_j`.
        min_rotation: smallest angle to use a motion's rotation axis [rad].
        max_translation_rotation: largest angle for a pure translation [rad].
        min_translation: smallest length for a pure translation [m].
        translation_weight: weight of a direction pair relative to a 1 rad rotation pair.
        prior_rotation: optional `mount_R_device` guess to fill a free rotation DoF.

    Returns:
        (X = mount_T_device, diagnostics). Undetermined translation directions get a
        zero component; see `diagnostics.translation_null_directions`.
    """
    A = as_matrix_batch(As)
    B = as_matrix_batch(Bs)
    if A.shape != B.shape:
        raise ValueError(f"As and Bs must have the same length, got {A.shape[0]} and {B.shape[0]}")
    w_r = np.array([gtsam.Rot3.Logmap(gtsam.Rot3(R)) for R in A[:, :3, :3]]).reshape(-1, 3)
    w_s = np.array([gtsam.Rot3.Logmap(gtsam.Rot3(R)) for R in B[:, :3, :3]]).reshape(-1, 3)
    ang_r = np.linalg.norm(w_r, axis=1)
    ang_s = np.linalg.norm(w_s, axis=1)
    use_rot = (ang_r > min_rotation) & (ang_s > min_rotation)
    k_r = w_r[use_rot] / ang_r[use_rot, None]
    k_s = w_s[use_rot] / ang_s[use_rot, None]
    wt = np.minimum(ang_r[use_rot], 1.0)
    d_r, d_s, use_tr = translation_direction_pairs(A, B, max_translation_rotation, min_translation)
    rot = rotation_from_axes(
        np.vstack([k_r, d_r]),
        np.vstack([k_s, d_s]),
        np.concatenate([wt, np.full(d_r.shape[0], float(translation_weight))]),
        prior=prior_rotation,
    )
    tra = translation_from_rotations(A[:, :3, :3], A[:, :3, 3], B[:, :3, 3], rot.rotation)
    X = gtsam.Pose3(rot.rotation, tra.translation)
    diag = ClosedFormDiagnostics(int(use_rot.sum()), int(use_tr.sum()), rot, tra, use_rot, use_tr)
    return X, diag
