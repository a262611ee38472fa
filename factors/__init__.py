"""slamcal.factors: pure math for the SLAM-device / robot calibration.

Residuals with analytic Jacobians (GTSAM CustomFactors) and the paper's
closed-form solvers. Frames: `X = mount_T_device`; tangent order
`[rotation (rad); translation (m)]`, right perturbation `X * Exp(xi)`.
Nothing here reads files, YAML or Zenoh.
"""

from ._lie import min_rotation_batch, normalize_plane, tangent_basis
from .closed_form import (
    ClosedFormDiagnostics,
    HeightFit,
    RotationFit,
    TranslationFit,
    handeye_closed_form,
    height_from_floor,
    rotation_from_axes,
    translation_direction_pairs,
    translation_from_rotations,
)
from .floor import align_to_floor, align_to_floor_batch, floor_error, floor_factor, floor_factor_corrected
from .handeye import handeye_error, handeye_factor, handeye_factor2, motion_covariance, motion_noise

__all__ = [
    "ClosedFormDiagnostics",
    "HeightFit",
    "RotationFit",
    "TranslationFit",
    "align_to_floor",
    "align_to_floor_batch",
    "floor_error",
    "floor_factor",
    "floor_factor_corrected",
    "handeye_closed_form",
    "handeye_error",
    "handeye_factor",
    "handeye_factor2",
    "height_from_floor",
    "min_rotation_batch",
    "motion_covariance",
    "motion_noise",
    "normalize_plane",
    "rotation_from_axes",
    "tangent_basis",
    "translation_direction_pairs",
    "translation_from_rotations",
]
