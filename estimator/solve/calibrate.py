"""Offline motion-based calibration of X = mount_T_device (`slamcal calibrate`).

Pipeline (paper Sec. III, then beyond it):

1. motion pairs (``estimator.solve.pairs``): keyframes, pairs whose relative
   motion carries information (enough rotation or translation), classified as
   horizontal rotation, vertical rotation, forward translation or mixed; wheel
   odometry rescaled by the distance and turning scales the pairs show;
2. closed-form start from the pairs alone (Eqs. 8-13), the floor fixing what
   planar motion cannot (Eqs. 14-15); no guess needed;
3. refinement in GTSAM: hand-eye motion factors (AX = XB) and floor-contact
   factors, robust (Huber);
4. observability: from the information each kind of factor carries, each of
   tx..rz is marked motion, floor, prior or unobservable;
5. uncertainty: a first-order covariance that accounts for pairs sharing
   samples (a sandwich over the per-sample noise), scaled by how the
   residuals compare with the noise the config expects.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import gtsam
import numpy as np

import factors
from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import PARAMETERS, Calibration, covariance_in_mount_axes
from estimator.core.kinematics import RobotModel
from estimator.core.samples import Samples
from estimator.errors import CalibrationError, UndeterminedError
from estimator.io.calibfile import write_calibration
from estimator.solve.pairs import MotionPairs, keyframes, odometry_scales, rescale_odometry, select_pairs
from factors.world import world_error, world_factor

if TYPE_CHECKING:
    from estimator.timing.offline import Timing

log = logging.getLogger(__name__)

X_KEY = gtsam.symbol("x", 0)
DETERMINED_TRANSLATION = 0.02  # m: a parameter with a smaller std is determined
DETERMINED_ROTATION = 0.02  # rad
UNDETERMINED_VARIANCE = 1.0e6  # written for a parameter nothing determines
PRIOR_SIGMAS = np.array([0.2, 0.2, 0.2, 0.05, 0.05, 0.05])  # [rot rad; trans m] of extrinsic_guess
REGULARISER_SIGMA = 1.0e3  # keeps the solve defined along directions nothing determines
CHI6_MEDIAN_NORM = 2.3126  # median of |e| for a 6-D standard normal e (sqrt of chi2(6)'s median 5.348)
CHI3_MEDIAN_NORM = 1.5382  # median of |e| for a 3-D standard normal e (sqrt of chi2(3)'s median 2.366)
NOISE_REFIT_ROUNDS = 10  # at most this many refits at the noise the residuals show
NOISE_REFIT_TOLERANCE = 0.01  # stop when neither noise gain moves by more than this fraction (a fixed point)

# What would determine a parameter, by parameter: the hint in the exit-3 message.
HINTS = {
    "tx": "add a head rotation about a vertical or sideways axis",
    "ty": "add a horizontal head (or base) rotation",
    "tz": "add a vertical head rotation, or give the floor",
    "rx": "add a rotation about any axis other than x",
    "ry": "add a horizontal rotation or a forward drive",
    "rz": "add a vertical head rotation, or drive forward",
}


@dataclass
class CalibrationResult:
    """The calibration with what went into it."""

    calibration: Calibration
    pairs: MotionPairs
    closed_form: gtsam.Pose3
    residuals: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    timing: Timing | None = None  # the clock offset and joint latency the samples were aligned with
    samples: Samples | None = None  # set by calibrate_session: the aligned samples
    # The information on X (6x6, tx..rz, mount axes; the Y's marginalised out): unlike the
    # covariance, it keeps the couplings of what is undetermined (guided capture plans with it).
    information: np.ndarray | None = None

    @property
    def undetermined(self) -> list[str]:
        """Parameters marked unobservable."""
        return self.calibration.undetermined


def _device_sigmas(config: Config, gains: tuple[float, float] = (1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample noise sigmas [rot; trans] of the device pose and of odom_T_mount.

    Args:
        config: the slamcal config (its ``noise`` section).
        gains: (rotation, translation) factors on the configured sigmas: the
            noise the residuals showed (see ``_refit_noise``).
    """
    n = config.noise
    device = np.array([n.device_rotation] * 3 + [n.device_translation] * 3)
    # The mount pose through the kinematics: encoder noise on a few joints,
    # with lever arms of a few decimetres; odometry noise when the base moves.
    robot_rot = math.hypot(n.joint_position * math.sqrt(2.0), 0.0)
    robot = np.array([robot_rot] * 3 + [n.joint_position * 0.3] * 3)
    scale = np.array([gains[0]] * 3 + [gains[1]] * 3)
    return device * scale, robot * scale


def robot_noise(samples: Samples, robot: RobotModel, config: Config) -> np.ndarray | None:
    """Per-sample covariance (N, 6, 6) of ``odom_T_mount``'s noise from the joints, through the kinematics.

    Each reported joint on the footprint-mount chain carries
    ``noise.joint_position`` of encoder noise; it moves the mount by that
    joint's twist (rotation about its axis, and the lever arm from the axis to
    the mount), so the mount's noise is ``sigma^2 sum_j nu_j nu_j^T`` with
    ``nu_j = Log(T(q)^-1 T(q + d e_j)) / d`` in mount axes ([rot; trans], the
    right perturbation of ``odom_T_mount``). A robot whose legs or shoulders
    report noisy joints a metre below the mount moves it by millimetres; a
    wrist by a fraction of that; and the noise is along the joints' own
    directions, not the same in every axis. None without joint positions.
    """
    if samples.joint_positions is None or samples.footprint_T_mount is None or len(samples) == 0:
        return None
    names = tuple(samples.joint_names)
    cols = [i for i, name in enumerate(names) if name in robot.chain_joints]
    if not cols:
        return None
    step = 1e-5
    base = samples.footprint_T_mount
    base_inv = poses.inverse(base)
    out = np.zeros((len(samples), 6, 6))
    for i in cols:
        nudged = samples.joint_positions.copy()
        nudged[:, i] += step
        rel = np.einsum("nij,njk->nik", base_inv, robot.footprint_T_mount_batch(names, nudged))
        twist = np.concatenate([poses.rotvec(rel), rel[:, :3, 3]], axis=1) / step  # small: t ~ v
        out += np.einsum("ni,nj->nij", twist, twist)
    return out * config.noise.joint_position**2


def _robot_covariance(robot_cov: np.ndarray, k: int, s_rob: np.ndarray, gains: tuple[float, float]) -> np.ndarray:
    """Sample k's mount noise (6x6, [rot; trans]) at the noise gains, with a floor of a tenth of the isotropic model."""
    d = np.array([gains[0]] * 3 + [gains[1]] * 3)
    return robot_cov[k] * np.outer(d, d) + np.diag((0.1 * s_rob) ** 2)


def _pair_covariance(A: np.ndarray | gtsam.Pose3, B: np.ndarray | gtsam.Pose3, s_dev: np.ndarray, s_rob: np.ndarray,
                     X: gtsam.Pose3, config: Config, S_i: np.ndarray | None = None,
                     S_j: np.ndarray | None = None) -> np.ndarray:
    """Covariance of a pair's hand-eye residual: per-pose noise, plus drift in proportion to the motion.

    With ``S_i``, ``S_j`` (the two samples' mount noise, ``robot_noise``) the
    robot side is theirs, ``Ad(X^-1) (S_j + Ad(A^-1) S_i Ad(A^-1)^T) Ad(X^-1)^T``;
    else the isotropic ``s_rob``. Odometry and visual-inertial tracking drift
    by a fraction of the distance and angle travelled (``noise.motion_drift``);
    long motions get correspondingly larger sigmas, so they cannot drag the rotation.
    """
    if S_i is None or S_j is None:
        cov = factors.motion_covariance(A, B, s_dev[:3], s_dev[3:], s_rob[:3], s_rob[3:], X)
    else:
        A3 = poses.to_pose3(A) if isinstance(A, np.ndarray) else A
        Ad_Ainv = A3.inverse().AdjointMap()
        Ad_Xinv = X.inverse().AdjointMap()
        cov = (factors.motion_covariance(A, B, s_dev[:3], s_dev[3:], 0.0, 0.0, X)
               + Ad_Xinv @ (S_j + Ad_Ainv @ S_i @ Ad_Ainv.T) @ Ad_Xinv.T)
    drift = config.noise.motion_drift
    if drift > 0.0:
        B3 = poses.to_pose3(B) if isinstance(B, np.ndarray) else B
        length = float(np.linalg.norm(B3.translation()))
        angle = float(np.linalg.norm(gtsam.Rot3.Logmap(B3.rotation())))
        cov[:3, :3] += np.eye(3) * (drift * angle) ** 2
        cov[3:, 3:] += np.eye(3) * (drift * length) ** 2
    return cov


def closed_form_start(samples: Samples, pairs: MotionPairs, config: Config) -> tuple[gtsam.Pose3, dict]:
    """The paper's closed form (Eqs. 8-15) from the pairs, no guess needed."""
    cal = config.calibration
    prior_rot = None
    if config.extrinsic_guess is not None:
        q = config.extrinsic_guess.rotation_xyzw
        prior_rot = gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2])
    X0, diag = factors.handeye_closed_form(
        pairs.A, pairs.B, min_rotation=cal.min_rotation, min_translation=cal.min_translation,
        max_translation_rotation=0.5 * cal.min_rotation, prior_rotation=prior_rot,
    )
    info = {
        "rotation_rank": diag.rotation.rank,
        "translation_null_directions": diag.translation_null_directions.tolist(),
        "used_floor": False,
    }
    null = diag.translation_null_directions
    if len(null) and samples.floor is not None and samples.footprint_T_mount is not None:
        idx = np.linspace(0, len(samples) - 1, min(len(samples), 300)).round().astype(int)
        plane = np.median(samples.floor[idx], axis=0)
        fit = factors.height_from_floor(
            X0.rotation(), np.asarray(X0.translation()), null, plane[:3], float(plane[3]),
            samples.map_T_device[idx], poses.inverse(samples.footprint_T_mount[idx]),
        )
        X0 = gtsam.Pose3(X0.rotation(), fit.translation)
        info["used_floor"] = True
    return X0, info


@dataclass
class Stretches:
    """Stretches where the base stands still: one Y = map_T_odom each (AX = YB factors).

    Attributes:
        label: (N,) stretch number per sample, -1 outside any stretch.
        samples: indices of the samples that get a world factor.
        count: number of stretches.
    """

    label: np.ndarray
    samples: np.ndarray
    count: int


STILL_WINDOW = 0.5  # s: odometry averaged over this to tell a standing base from jitter
STILL_TRANSLATION = 0.002  # m: a standing base's averaged odometry stays within this ...
STILL_ROTATION = 0.002  # rad: ... and this


def hold_still_odometry(samples: Samples) -> Samples:
    """The samples with the odometry of each stretch where the base stands still replaced by its mean.

    Wheel odometry of a standing base is one pose, but a generator or a
    driver may publish it with white noise (jitter of a millimetre or so
    about a pose that does not move). Left in, the jitter breaks every still
    stretch (``static_stretches`` wants the base within 2 mm), so no
    robot-world factor is used, and it enters each sample's ``odom_T_mount``
    as robot noise the configured joint noise does not hold: the head-only
    calibration then reports some sigmas several times its errors and others
    below them. Averaged over ``STILL_WINDOW``, jitter falls well inside
    ``STILL_TRANSLATION`` / ``STILL_ROTATION`` while a base that moves does
    not; each run of samples whose averaged odometry stays within those of
    the run's mean gets that mean. Samples without jitter are returned as they are.
    """
    odom = samples.odom_T_footprint
    n = len(samples)
    if odom is None or samples.footprint_T_mount is None or n < 3:
        return samples
    t = samples.stamps
    x, y = odom[:, 0, 3], odom[:, 1, 3]
    yaw = np.unwrap(np.arctan2(odom[:, 1, 0], odom[:, 0, 0]))
    if np.ptp(x) == 0.0 and np.ptp(y) == 0.0 and np.ptp(yaw) == 0.0:
        return samples  # the base never moved, nor did its odometry
    lo = np.searchsorted(t, t - STILL_WINDOW / 2, side="left")
    hi = np.searchsorted(t, t + STILL_WINDOW / 2, side="right")

    def windowed(v: np.ndarray) -> np.ndarray:
        c = np.concatenate([[0.0], np.cumsum(v)])
        return (c[hi] - c[lo]) / (hi - lo)

    mx, my, myaw = windowed(x), windowed(y), windowed(yaw)
    out = odom.copy()
    changed = False
    start = 0
    while start < n:
        end = start + 1
        while (end < n and samples.map_segment[end] == samples.map_segment[start]
               and math.hypot(mx[end] - mx[start], my[end] - my[start]) <= STILL_TRANSLATION
               and abs(myaw[end] - myaw[start]) <= STILL_ROTATION):
            end += 1
        if t[end - 1] - t[start] >= 2.0 * STILL_WINDOW:
            sl = slice(start, end)
            cx, cy, cyaw = float(np.mean(x[sl])), float(np.mean(y[sl])), float(np.mean(yaw[sl]))
            c, s_ = math.cos(cyaw), math.sin(cyaw)
            out[sl] = np.eye(4)
            out[sl, 0, 0], out[sl, 0, 1], out[sl, 1, 0], out[sl, 1, 1] = c, -s_, s_, c
            out[sl, 0, 3], out[sl, 1, 3] = cx, cy
            out[sl, 2, 3] = float(np.mean(odom[sl, 2, 3]))
            changed = True
        start = end
    if not changed:
        return samples
    return dataclasses.replace(samples, odom_T_footprint=out, odom_T_mount=out @ samples.footprint_T_mount)


def static_stretches(samples: Samples, min_rotation: float, max_factors: int = 6000) -> Stretches:
    """Stretches of one map segment over which odometry stays within 2 mm / 2 mrad and the head turns.

    A gap or a dropped pose inside a stretch does not end it: the device's map
    and the base stand where they were, so one Y still holds (the odometry
    test sees a base that moved meanwhile). Only URDF sessions qualify (their
    odometry says when the base stands still); two plain trajectories may
    drift against each other, so they use motion pairs only.
    """
    n = len(samples)
    label = np.full(n, -1, dtype=int)
    if samples.footprint_T_mount is None:
        return Stretches(label, np.zeros(0, dtype=int), 0)
    odom = samples.odom_T_footprint if samples.odom_T_footprint is not None else np.tile(np.eye(4), (n, 1, 1))
    count = 0
    start = 0
    while start < n:
        ref = odom[start]
        end = start + 1
        while end < n and samples.map_segment[end] == samples.map_segment[start]:
            dt = np.linalg.norm(odom[end, :3, 3] - ref[:3, 3])
            dr = poses.angle_between(ref, odom[end])
            if dt > 0.002 or dr > 0.002:
                break
            end += 1
        idx = np.arange(start, end)
        turn = poses.angle_between(samples.odom_T_mount[start][None], samples.odom_T_mount[idx])
        if samples.stamps[end - 1] - samples.stamps[start] >= 3.0 and turn.max() >= min_rotation:
            label[idx] = count
            count += 1
        start = end
    chosen = np.flatnonzero(label >= 0)
    if len(chosen) > max_factors:
        chosen = chosen[np.linspace(0, len(chosen) - 1, max_factors).round().astype(int)]
    return Stretches(label, chosen, count)


def _y_key(s: int) -> int:
    return gtsam.symbol("y", s)


@dataclass
class _Terms:
    """Linearised pieces of the refined problem at the solution.

    Informations are over [X, Y_0 .. Y_S-1] (Pose3 tangents, 6 each); the
    covariance is X's alone (tangent [rot; trans]).
    """

    H_motion: np.ndarray
    H_floor: np.ndarray
    H_prior: np.ndarray
    covariance: np.ndarray
    chi2: float
    expected_chi2: float
    rotation_rms: float
    translation_rms: float
    floor_height_rms: float
    rotation_median: float = 0.0
    translation_median: float = 0.0
    motion_whitened_median: float = 0.0  # median of |e| whitened, motion factors (2.31 for chi2(6) data)
    rotation_whitened_median: float = 0.0  # the same for the rotation part alone, by its own 3x3 block (1.54: chi2(3))
    translation_whitened_median: float = 0.0  # and for the translation part


def _floor_indices(samples: Samples, max_count: int = 300) -> np.ndarray:
    if samples.floor is None or samples.footprint_T_mount is None:
        return np.zeros(0, dtype=int)
    kf = keyframes(samples.stamps, 0.25)
    if len(kf) > max_count:
        kf = kf[np.linspace(0, len(kf) - 1, max_count).round().astype(int)]
    return kf


def _pairs_outside_stretches(pairs: MotionPairs, stretches: Stretches) -> np.ndarray:
    """Pairs whose two samples are not in one stretch (world factors already hold those)."""
    li, lj = stretches.label[pairs.i], stretches.label[pairs.j]
    return np.flatnonzero(~((li >= 0) & (li == lj)))


def refine(samples: Samples, pairs: MotionPairs, X0: gtsam.Pose3, config: Config,
           gains: tuple[float, float] = (1.0, 1.0), motion_weight: float = 1.0,
           robot_cov: np.ndarray | None = None) -> tuple[gtsam.Pose3, _Terms]:
    """Levenberg-Marquardt on world, hand-eye and floor factors, then the linearised terms.

    ``gains`` (rotation, translation) scale the configured per-sample sigmas (``_device_sigmas``);
    ``motion_weight`` is ``_linear_terms``'; ``robot_cov`` (``robot_noise``) the
    per-sample mount noise from the kinematics (None: the isotropic model).
    """
    noise = config.noise
    s_dev, s_rob = _device_sigmas(config, gains)
    floor_idx = _floor_indices(samples)
    floor_sigmas = np.array([noise.floor_distance, noise.floor_angle, noise.floor_angle])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(noise.robust_k)
    stretches = static_stretches(samples, config.calibration.min_rotation)
    use_pairs = _pairs_outside_stretches(pairs, stretches)
    world_model = gtsam.noiseModel.Robust.Create(
        huber, gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(s_dev**2 + s_rob**2)))
    guess = _guess_pose(config)

    def build(X_lin: gtsam.Pose3) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        for p in use_pairs:
            S_i = S_j = None
            if robot_cov is not None:
                S_i = _robot_covariance(robot_cov, pairs.i[p], s_rob, gains)
                S_j = _robot_covariance(robot_cov, pairs.j[p], s_rob, gains)
            cov = _pair_covariance(pairs.A[p], pairs.B[p], s_dev, s_rob, X_lin, config, S_i, S_j)
            model = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Gaussian.Covariance(cov))
            graph.add(factors.handeye_factor(X_KEY, pairs.A[p], pairs.B[p], model))
        Ad_Xinv = X_lin.inverse().AdjointMap()
        for k in stretches.samples:
            model_k = world_model
            if robot_cov is not None:
                S_k = _robot_covariance(robot_cov, k, s_rob, gains)
                model_k = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Gaussian.Covariance(
                    np.diag(s_dev**2) + Ad_Xinv @ S_k @ Ad_Xinv.T))
            graph.add(world_factor(_y_key(stretches.label[k]), X_KEY, samples.map_T_device[k],
                                   samples.odom_T_mount[k], model_k))
        floor_model = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(floor_sigmas))
        for k in floor_idx:
            plane = samples.floor[k]
            graph.add(factors.floor_factor(X_KEY, samples.map_T_device[k], samples.footprint_T_mount[k],
                                           plane[:3], float(plane[3]), floor_model))
        graph.add(gtsam.PriorFactorPose3(X_KEY, X0, gtsam.noiseModel.Isotropic.Sigma(6, REGULARISER_SIGMA)))
        if guess is not None:
            graph.add(gtsam.PriorFactorPose3(X_KEY, guess, gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)))
        return graph

    values = gtsam.Values()
    values.insert(X_KEY, X0)
    for s in range(stretches.count):
        k = int(np.flatnonzero(stretches.label == s)[0])
        map_T_odom = samples.map_T_device[k] @ poses.inverse(X0.matrix()) @ poses.inverse(samples.odom_T_mount[k])
        Y0 = poses.to_pose3(map_T_odom)
        values.insert(_y_key(s), Y0)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.calibration.max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    # Two rounds: the motion noise depends on X (lever arms), so rebuild once at the first answer.
    for _ in range(2):
        try:
            values = gtsam.LevenbergMarquardtOptimizer(build(values.atPose3(X_KEY)), values, params).optimize()
        except RuntimeError as exc:
            raise CalibrationError(f"the refinement failed: {exc}") from None
    X = values.atPose3(X_KEY)
    Ys = [values.atPose3(_y_key(s)) for s in range(stretches.count)]
    return X, _linear_terms(samples, pairs, use_pairs, stretches, Ys, floor_idx, X, config, floor_sigmas, gains,
                            motion_weight, robot_cov)


def _guess_pose(config: Config) -> gtsam.Pose3 | None:
    g = config.extrinsic_guess
    if g is None:
        return None
    q = g.rotation_xyzw
    return gtsam.Pose3(gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]), np.asarray(g.translation, dtype=float))


def _huber_weight(whitened_norm: float, k: float) -> float:
    return 1.0 if whitened_norm <= k else k / whitened_norm


def _schur_x(H: np.ndarray) -> np.ndarray:
    """The information on X (first 6) with the Y's marginalised out."""
    if len(H) == 6:
        return H
    Hyy = H[6:, 6:] + np.eye(len(H) - 6) / REGULARISER_SIGMA**2
    return H[:6, :6] - H[:6, 6:] @ np.linalg.solve(Hyy, H[6:, :6])


def _linear_terms(samples: Samples, pairs: MotionPairs, use_pairs: np.ndarray, stretches: Stretches,
                  Ys: list[gtsam.Pose3], floor_idx: np.ndarray, X: gtsam.Pose3, config: Config,
                  floor_sigmas: np.ndarray, gains: tuple[float, float] = (1.0, 1.0),
                  motion_weight: float = 1.0, robot_cov: np.ndarray | None = None) -> _Terms:
    """Information per factor kind and the sandwich covariance of X at the solution.

    ``motion_weight``: each sample stands for this many (the samples are a
    subsample of a session's): the motion information and the motion part of
    the sandwich count that many times. The floor's does not: its error is
    the plane messages', and a subsample keeps every plane.

    A pair's residual depends on the noise of its two samples,
    e ~= -(eta_j - Ad(B^-1) eta_i) + Ad(X^-1) (nu_j - Ad(A^-1) nu_i) (eta the
    device, nu the mount pose noise); a world factor's on its one sample,
    e ~= -eta + Ad(X^-1) nu; a floor factor's on its sample's device noise
    (dr/deta = -dr/dX) and on the floor's own error. Summing each sample's
    influence over its factors before squaring gives the covariance of the
    weighted least-squares answer with the correlations of shared samples.
    """
    k_huber = config.noise.robust_k
    s_dev, s_rob = _device_sigmas(config, gains)
    S_dev = np.diag(s_dev**2)
    S_rob = np.diag(s_rob**2)
    S_rob_n = None  # per-sample mount noise (robot_noise), else the isotropic S_rob for every sample
    if robot_cov is not None:
        S_rob_n = np.stack([_robot_covariance(robot_cov, k, s_rob, gains) for k in range(len(samples))])
    dim = 6 + 6 * stretches.count
    Ad_Xinv = X.inverse().AdjointMap()
    n_samples = len(samples)
    infl_dev = np.zeros((n_samples, dim, 6))
    infl_rob = np.zeros((n_samples, dim, 6))
    H_motion = np.zeros((dim, dim))
    totals = {"chi2": 0.0, "expected": 0.0}
    rot_res: list[float] = []
    tra_res: list[float] = []
    whitened: list[float] = []
    whitened_parts: list[tuple[float, float]] = []

    def add_motion(e: np.ndarray, J: np.ndarray, W: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """Add one motion residual (Huber-weighted) to the information; its weighted J^T W."""
        nonlocal H_motion
        m2 = float(e @ W @ e)
        whitened.append(math.sqrt(m2))
        whitened_parts.append((math.sqrt(float(e[:3] @ np.linalg.solve(cov[:3, :3], e[:3]))),
                               math.sqrt(float(e[3:] @ np.linalg.solve(cov[3:, 3:], e[3:])))))
        w = _huber_weight(math.sqrt(m2), k_huber)
        JW = w * J.T @ W
        H_motion += motion_weight * (JW @ J)
        totals["chi2"] += w * m2
        totals["expected"] += w * 6.0
        rot_res.append(float(np.linalg.norm(e[:3])))
        tra_res.append(float(np.linalg.norm(e[3:])))
        return JW * math.sqrt(motion_weight)  # the influence: its square counts motion_weight times

    for p in use_pairs:
        A = poses.to_pose3(pairs.A[p])
        B = poses.to_pose3(pairs.B[p])
        S_i = S_j = None
        if S_rob_n is not None:
            S_i, S_j = S_rob_n[pairs.i[p]], S_rob_n[pairs.j[p]]
        cov_e = _pair_covariance(A, B, s_dev, s_rob, X, config, S_i, S_j)
        W = np.linalg.inv(cov_e)
        Hl: list = []
        e = factors.handeye_error(A, B, X, X, Hl)
        J = np.zeros((6, dim))
        J[:, :6] = Hl[0] + Hl[1]
        JW = add_motion(e, J, W, cov_e)
        i, j = pairs.i[p], pairs.j[p]
        infl_dev[j] -= JW
        infl_dev[i] += JW @ B.inverse().AdjointMap()
        infl_rob[j] += JW @ Ad_Xinv
        infl_rob[i] -= JW @ Ad_Xinv @ A.inverse().AdjointMap()
    cov_world = np.diag(s_dev**2 + s_rob**2)
    W_world = np.linalg.inv(cov_world)
    for k in stretches.samples:
        s = stretches.label[k]
        Hl = []
        e = world_error(samples.map_T_device[k], samples.odom_T_mount[k], Ys[s], X, Hl)
        J = np.zeros((6, dim))
        J[:, :6] = Hl[1]
        J[:, 6 + 6 * s: 12 + 6 * s] = Hl[0]
        if S_rob_n is not None:
            cov_k = np.diag(s_dev**2) + Ad_Xinv @ S_rob_n[k] @ Ad_Xinv.T
            JW = add_motion(e, J, np.linalg.inv(cov_k), cov_k)
        else:
            JW = add_motion(e, J, W_world, cov_world)
        infl_dev[k] -= JW
        infl_rob[k] += JW @ Ad_Xinv
    chi2, expected = totals["chi2"], totals["expected"]
    H_floor = np.zeros((dim, dim))
    # The floor's own error (the plane as the device maps it) is shared by every
    # sample that uses the same plane message: accumulate per plane, then square.
    floor_groups: dict[bytes, np.ndarray] = {}
    heights = []
    Wf = np.diag(1.0 / floor_sigmas**2)
    for k in floor_idx:
        plane = samples.floor[k]
        Hl = []
        r = factors.floor_error(samples.map_T_device[k], X, samples.footprint_T_mount[k], plane[:3],
                                float(plane[3]), Hl)
        J = np.zeros((3, dim))
        J[:, :6] = Hl[0]
        m2 = float(r @ Wf @ r)
        w = _huber_weight(math.sqrt(m2), k_huber)
        JW = w * J.T @ Wf
        H_floor += JW @ J
        chi2 += w * m2
        expected += w * 3.0
        heights.append(r[0])
        group = plane.tobytes()
        floor_groups[group] = floor_groups.get(group, 0.0) + JW
        infl_dev[k] -= JW @ Hl[0]  # D Exp(eta) X^-1 = D (X Exp(-eta))^-1
    H_prior = np.zeros((dim, dim))
    if config.extrinsic_guess is not None:
        H_prior[:6, :6] = np.diag(1.0 / PRIOR_SIGMAS**2)
    H_total = H_motion + H_floor + H_prior + np.eye(dim) / REGULARISER_SIGMA**2
    meat = (np.einsum("nij,jk,nlk->il", infl_dev, S_dev, infl_dev)
            + (np.einsum("nij,njk,nlk->il", infl_rob, S_rob_n, infl_rob) if S_rob_n is not None
               else np.einsum("nij,jk,nlk->il", infl_rob, S_rob, infl_rob)) + H_prior)
    for G in floor_groups.values():
        meat += G @ np.diag(floor_sigmas**2) @ G.T
    H_inv = np.linalg.inv(H_total)
    covariance = (H_inv @ meat @ H_inv)[:6, :6]
    return _Terms(
        H_motion=H_motion, H_floor=H_floor, H_prior=H_prior, covariance=covariance,
        chi2=chi2, expected_chi2=expected,
        rotation_rms=float(np.sqrt(np.mean(np.square(rot_res)))) if rot_res else 0.0,
        translation_rms=float(np.sqrt(np.mean(np.square(tra_res)))) if tra_res else 0.0,
        floor_height_rms=float(np.sqrt(np.mean(np.square(heights)))) if heights else float("nan"),
        rotation_median=float(np.median(rot_res)) if rot_res else 0.0,
        translation_median=float(np.median(tra_res)) if tra_res else 0.0,
        motion_whitened_median=float(np.median(whitened)) if whitened else 0.0,
        rotation_whitened_median=float(np.median([w[0] for w in whitened_parts])) if whitened_parts else 0.0,
        translation_whitened_median=float(np.median([w[1] for w in whitened_parts])) if whitened_parts else 0.0,
    )


def information_at(samples: Samples, X: gtsam.Pose3, config: Config, motion_weight: float = 1.0,
                   robot: RobotModel | None = None) -> _Terms:
    """The linearised terms of the refined problem at a given X, without solving (noise-free samples).

    Each still stretch's ``Y = map_T_odom`` is taken from its first sample, as
    the refinement starts it: exact when the samples are noise-free (a plan's
    synthetic motions), so the information and the sandwich covariance are
    those a calibration would report on such a motion.
    """
    pairs = select_pairs(samples, config)
    stretches = static_stretches(samples, config.calibration.min_rotation)
    use_pairs = _pairs_outside_stretches(pairs, stretches)
    Ys = []
    for s in range(stretches.count):
        k = int(np.flatnonzero(stretches.label == s)[0])
        Ys.append(poses.to_pose3(samples.map_T_device[k] @ poses.inverse(X.matrix())
                                 @ poses.inverse(samples.odom_T_mount[k])))
    noise = config.noise
    floor_sigmas = np.array([noise.floor_distance, noise.floor_angle, noise.floor_angle])
    robot_cov = robot_noise(samples, robot, config) if robot is not None else None
    return _linear_terms(samples, pairs, use_pairs, stretches, Ys, _floor_indices(samples), X, config, floor_sigmas,
                         motion_weight=motion_weight, robot_cov=robot_cov)


def _refit_noise(samples: Samples, pairs: MotionPairs, X: gtsam.Pose3, terms: _Terms,
                 config: Config, motion_weight: float = 1.0,
                 robot_cov: np.ndarray | None = None) -> tuple[gtsam.Pose3, _Terms, tuple[float, float]]:
    """Refine again at the noise the residuals show, rotation and translation each by its own residuals.

    Noise the config did not expect (a noisier device, a tag tracker, a drifting
    VIO) is rarely off by one factor for both parts: two trackers that agree on
    their turns to a tenth of a degree can disagree on their paths by
    centimetres. One factor for both, set by the 6-D residual, would weight the
    translations (and the lever arm they pull the rotation with) by the square
    of that mismatch. So the per-sample rotation sigmas are scaled by the median
    whitened rotation residual over its chi(3) median (1.54), the translation
    sigmas by the translation's, and the refinement repeats until neither gain
    moves by more than NOISE_REFIT_TOLERANCE (at most NOISE_REFIT_ROUNDS times).
    Nothing changes when the residuals fit the configured noise within 2x.

    Returns:
        X, its terms, and the (rotation, translation) gains on the configured sigmas.
    """
    def steps(t: _Terms) -> tuple[float, float]:
        r = t.rotation_whitened_median / CHI3_MEDIAN_NORM
        s = t.translation_whitened_median / CHI3_MEDIAN_NORM
        return (r if r > 0.0 else 1.0, s if s > 0.0 else 1.0)

    gains = (1.0, 1.0)
    whole = terms.motion_whitened_median / CHI6_MEDIAN_NORM
    step = steps(terms)
    if not (whole > 2.0 or 0.0 < whole < 0.5 or any(g > 2.0 or g < 0.5 for g in step)):
        return X, terms, gains
    for _ in range(NOISE_REFIT_ROUNDS):
        if gains != (1.0, 1.0) and all(abs(g - 1.0) <= NOISE_REFIT_TOLERANCE for g in step):
            break
        gains = (gains[0] * step[0], gains[1] * step[1])
        log.info("the motion residuals are %.2f x (rotation) and %.2f x (translation) the configured noise: "
                 "refining again with that noise", *gains)
        X, terms = refine(samples, pairs, X, config, gains, motion_weight, robot_cov)
        step = steps(terms)
    return X, terms, gains


def observability(X: gtsam.Pose3, terms: _Terms) -> dict[str, str]:
    """Per parameter (mount axes): the first source whose information determines it.

    The information on X (the Y's marginalised out) of motion, then motion +
    floor, then + prior, is inverted (with a regulariser standing for
    "nothing") and each parameter's std is compared with
    DETERMINED_TRANSLATION / DETERMINED_ROTATION.
    """
    levels = [
        ("motion", terms.H_motion),
        ("floor", terms.H_motion + terms.H_floor),
        ("prior", terms.H_motion + terms.H_floor + terms.H_prior),
    ]
    thresholds = np.array([DETERMINED_TRANSLATION] * 3 + [DETERMINED_ROTATION] * 3)
    result = {p: "unobservable" for p in PARAMETERS}
    for name, H in levels:
        H_x = _schur_x(H)
        cov = covariance_in_mount_axes(X, np.linalg.inv(H_x + np.eye(6) / REGULARISER_SIGMA**2))
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        for k, p in enumerate(PARAMETERS):
            if result[p] == "unobservable" and std[k] < thresholds[k]:
                result[p] = name
    return result


def calibrate_session(path: str | Path, config: Config, robot: RobotModel | None = None) -> CalibrationResult:
    """Read a session, find its clock offset and joint latency, align it with them, and calibrate.

    The timing search (``estimator.timing.offline.estimate_timing``) always runs
    when ``config.time.estimate`` is on; when the motion cannot tell, the
    configured values (default 0: synchronised) stay, and calib.yaml says so
    (``time_sync``). ``time_offset`` (device minus robot clock [s]),
    ``joint_latency`` [s] and their std go into calib.yaml.

    Raises:
        SessionError: unreadable session, or no device pose inside the robot streams at the found timing.
        CalibrationError: too few informative motions.
    """
    from estimator.io.session import align, read_streams
    from estimator.timing.offline import estimate_timing

    start = time.perf_counter()
    streams = read_streams(path, config, robot)
    timing = estimate_timing(streams, config)
    log.info("%s (%.2f s)", timing.summary(), time.perf_counter() - start)
    samples = align(streams, config, timing.time_offset, timing.joint_latency)
    result = calibrate(samples, config, timing, robot=streams.robot)
    result.samples = samples
    return result


def calibrate(samples: Samples, config: Config, timing: Timing | None = None,
              motion_weight: float = 1.0, robot: RobotModel | None = None) -> CalibrationResult:
    """Estimate X = mount_T_device from a session's motions (and floor).

    Args:
        samples: aligned samples (``estimator.io.session.read_session`` / ``align``).
        config: the slamcal config.
        timing: the ``estimator.timing.offline.Timing`` the samples were aligned with
            (its keys go into calib.yaml: ``time_offset``, ``joint_latency``, ...).
        motion_weight: the samples are a subsample, each standing for this many
            of the session's (guided capture's cheap look): the motion
            information counts that many times, the floor's once.
        robot: the kinematics: the mount's noise from each reported joint
            through it (``robot_noise``); None: an isotropic model of a few
            joints with lever arms of a few decimetres.

    Raises:
        CalibrationError: too few informative motions to start.
    """
    start = time.perf_counter()
    samples = hold_still_odometry(samples)
    pairs = select_pairs(samples, config)
    summary = pairs.summary()
    log.info("motion pairs: %s", ", ".join(f"{k} {v['count']}" for k, v in summary.items()))
    if len(pairs) < 3:
        raise CalibrationError(
            f"only {len(pairs)} informative motion pairs in {len(samples)} samples: the robot must turn "
            f"(>= {config.calibration.min_rotation} rad) or drive (>= {config.calibration.min_translation} m)"
        )
    scales = odometry_scales(samples, pairs)
    if scales is not None and (abs(scales[0] - 1.0) > 1e-4 or abs(scales[1] - 1.0) > 1e-4):
        log.info("odometry scales: distance %.5f, turning %.5f", *scales)
        samples = rescale_odometry(samples, *scales)
        pairs = select_pairs(samples, config)
    X0, cf_info = closed_form_start(samples, pairs, config)
    robot_cov = robot_noise(samples, robot, config) if robot is not None else None
    X, terms = refine(samples, pairs, X0, config, motion_weight=motion_weight, robot_cov=robot_cov)
    X, terms, gains = _refit_noise(samples, pairs, X, terms, config, motion_weight, robot_cov)
    obs = observability(X, terms)
    scale = terms.chi2 / max(terms.expected_chi2 - 6.0, 1.0)
    # The residuals say how good the noise settings were: scale the covariance by it.
    cov = covariance_in_mount_axes(X, terms.covariance) * max(scale, 0.05)
    for k, p in enumerate(PARAMETERS):
        if obs[p] == "unobservable":
            cov[k, :] = 0.0
            cov[:, k] = 0.0
            cov[k, k] = UNDETERMINED_VARIANCE
    residuals = {
        "motion_rotation_rms": terms.rotation_rms,
        "motion_translation_rms": terms.translation_rms,
        "motion_rotation_median": terms.rotation_median,
        "motion_translation_median": terms.translation_median,
        "floor_height_rms": terms.floor_height_rms,
        "noise_scale": float(math.sqrt(max(scale, 0.0) * gains[0] * gains[1])),
        "noise_scale_rotation": float(math.sqrt(max(scale, 0.0)) * gains[0]),
        "noise_scale_translation": float(math.sqrt(max(scale, 0.0)) * gains[1]),
    }
    extra = {
        "motions": summary,
        "residuals": residuals,
        "closed_form": {"translation": list(map(float, X0.translation())),
                        "rotation_rank": cf_info["rotation_rank"], "used_floor": cf_info["used_floor"]},
        "samples": len(samples),
    }
    if scales is not None:
        extra["odometry"] = {"distance_scale": scales[0], "turn_scale": scales[1]}
    if timing is not None:
        extra.update(timing.as_extra())
    calibration = Calibration(samples.mount_frame, X, cov, obs, extra)
    H_x = _schur_x(terms.H_motion + terms.H_floor + terms.H_prior)
    cov_x = covariance_in_mount_axes(X, np.linalg.inv(H_x + np.eye(6) / REGULARISER_SIGMA**2))
    elapsed = time.perf_counter() - start
    log.info("calibrated in %.2f s from %d pairs; observability %s", elapsed, len(pairs), obs)
    return CalibrationResult(calibration, pairs, X0, residuals, elapsed, timing, information=np.linalg.inv(cov_x))


def undetermined_message(calibration: Calibration) -> str:
    """The exit-3 message: each undetermined parameter and the motion that would determine it."""
    parts = [f"{p}: not determined: {HINTS[p]}" for p in calibration.undetermined]
    return "; ".join(parts)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `slamcal calibrate`."""
    parser.add_argument("session", type=Path, nargs="+",
                        help="recorded session: rosbag2 folder (MCAP or SQLite3) or ROS 1 .bag; several: one result "
                        "each")
    parser.add_argument("--config", "-c", type=Path, required=True, help="slamcal config YAML")
    parser.add_argument("--out", "-o", type=Path, required=True,
                        help="calib.yaml to write; several sessions: a folder, NAME.yaml each")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="several sessions: N at a time, one per worker process (default 1)")


def main(args: argparse.Namespace) -> int:
    """`slamcal calibrate SESSION... --config C --out calib.yaml` (several sessions: ``solve.many``)."""
    from estimator.solve import many

    return many.main_sessions(args, main_one, "calibrate", {"out": ".yaml"})


def main_one(args: argparse.Namespace) -> int:
    """`slamcal calibrate` of one session."""
    from estimator.core.kinematics import RobotModel

    config = Config.from_yaml(args.config)
    robot = RobotModel(config.robot) if config.robot.urdf is not None else None
    result = calibrate_session(args.session, config, robot)
    samples = result.samples
    if samples is not None and samples.report.counts:
        print(samples.report.summary())
    write_calibration(result.calibration, args.out)
    if result.timing is not None:
        print(result.timing.summary())
        note = result.timing.details.get("reason") or result.timing.details.get("latency_note")
        if note:
            print(f"  ({note})")
    cal = result.calibration
    X = cal.mount_T_device
    print("motion pairs: " + ", ".join(f"{k} {v['count']}" for k, v in result.pairs.summary().items()))
    print(f"X = mount_T_device: translation {np.round(X.translation(), 5).tolist()} m, "
          f"rotation vector {np.round(gtsam.Rot3.Logmap(X.rotation()), 5).tolist()} rad")
    print("std: " + ", ".join(f"{p} {s:.2e}" for p, s in cal.std.items()))
    print("observability: " + ", ".join(f"{p} {o}" for p, o in cal.observability.items()))
    res = result.residuals
    print(f"motion residuals: RMS {res['motion_rotation_rms']:.2e} rad, {res['motion_translation_rms']:.2e} m; "
          f"median {res['motion_rotation_median']:.2e} rad, {res['motion_translation_median']:.2e} m")
    print(f"wrote {args.out} in {result.seconds:.2f} s")
    if cal.undetermined:
        raise UndeterminedError(undetermined_message(cal))
    return 0
