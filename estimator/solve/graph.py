"""The graph pieces shared by the online estimator and offline smoothing.

Variables: one extrinsic per keyframe, ``X_k = mount_T_device`` at keyframe k
(key ``x(k)``), joined by a random walk. This is the design "X and a drift
offset ``D_k`` with ``X_k = X * D_k``, ``D_0 = I``" under a change of
variables: ``X = X_0`` carries the calib.yaml prior, and the random-walk
factor ``D_k^-1 D_{k+1}`` equals ``X_k^-1 X_{k+1}`` exactly, so both graphs
have the same factors, the same optimum and the same covariances. The chain
form needs two keys per factor instead of three (cheaper CustomFactors) and
lets a fixed-lag smoother marginalise old keyframes without a variable that
every factor of the whole run touches.

Factors per keyframe k (``keyframe_factors``):

- drift: ``BetweenFactorPose3(x(k-1), x(k), I)``, sigmas ``rate * sqrt(dt)``;
- hand-eye motion (paper Eqs. 6-7, ``factors.handeye_factor2``) between
  keyframes k-1 and k of one segment: ``A = odom_T_mount(k-1)^-1 odom_T_mount(k)``,
  ``B = map_T_device(k-1)^-1 map_T_device(k)``, covariance from
  ``factors.motion_covariance``, Huber-robust (``noise.robust_k``);
- floor contact (``factors.floor_factor``): height and two tilts, Huber-robust.

Fast errors (joint lag in a head swing) are not in the graph: each frame is
corrected on top of the slow estimate by the paper's R_a about the mount
origin (``factors.align_to_floor_batch``, pivot "mount"), in
``correct_footprints``. Kinematic noise grows with the mount's angular speed
(``MOUNT_TIMING_SIGMA``): a joint reading a few tens of milliseconds off its
stamp is an error proportional to how fast the joint turns, so fast swings
weigh little in the slow estimate.

Tangent convention (GTSAM): ``[rot (rad); trans (m)]``, right perturbation
``X * Exp(xi)``. Covariances published to ROS go through
``messages.covariance_to_ros``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

import factors
from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import PARAMETERS, Calibration
from factors import tangent_basis

# The mount pose from encoders: a few joints of noise `joint_position`, with
# lever arms of a few decimetres (as estimator.solve.calibrate models it).
JOINT_LEVER = 0.3  # m
# Uncertainty of the joint stamps relative to the device stamps [s]: a joint
# reading this far off its stamp is a mount error of `speed * MOUNT_TIMING_SIGMA`.
MOUNT_TIMING_SIGMA = 0.05
# Lever from the turning joints to the mount origin for that timing error [m]: head
# links sit on or near their joints (Pepper's Head origin is on the pitch axis).
TIMING_LEVER = 0.1
# A prior for what calib.yaml could not determine (or any variance beyond it).
BROAD_ROTATION = 0.2  # rad
BROAD_TRANSLATION = 0.1  # m
MIN_VARIANCE = 1e-12  # keeps priors positive definite


def x_key(k: int) -> int:
    """The key of the extrinsic at keyframe ``k``."""
    return gtsam.symbol("x", int(k))


@dataclass(frozen=True)
class GraphNoise:
    """Every sigma the graph uses, from one config (sigmas become noise models here).

    Attributes:
        device: (6,) per-pose sigmas of ``map_T_device`` [rot rad x3; trans m x3], device axes.
        robot: (6,) per-pose sigmas of ``odom_T_mount``, mount axes.
        floor: (3,) sigmas of the floor residual [m, rad, rad].
        drift_rotation: random-walk rate [rad / sqrt(s)].
        drift_translation: random-walk rate [m / sqrt(s)].
        robust_k: Huber threshold [sigmas].
        timing: joint-stamp uncertainty [s] (``MOUNT_TIMING_SIGMA``).
    """

    device: np.ndarray
    robot: np.ndarray
    floor: np.ndarray
    drift_rotation: float
    drift_translation: float
    robust_k: float
    timing: float = MOUNT_TIMING_SIGMA

    @classmethod
    def from_config(cls, config: Config) -> GraphNoise:
        """The noise of ``config.noise`` and ``config.drift``."""
        n = config.noise
        robot_rot = math.hypot(n.joint_position * math.sqrt(2.0), n.odom_rotation / math.sqrt(2.0))
        robot_trans = math.hypot(n.joint_position * JOINT_LEVER, n.odom_translation / math.sqrt(2.0))
        return cls(
            device=np.array([n.device_rotation] * 3 + [n.device_translation] * 3),
            robot=np.array([robot_rot] * 3 + [robot_trans] * 3),
            floor=np.array([n.floor_distance, n.floor_angle, n.floor_angle]),
            drift_rotation=float(config.drift.rotation_rate),
            drift_translation=float(config.drift.translation_rate),
            robust_k=float(n.robust_k),
        )

    def robust(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        """``base`` behind a Huber kernel at ``robust_k`` sigmas."""
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.robust_k), base)

    def robot_sigmas(self, mount_rate: float) -> np.ndarray:
        """Per-pose ``odom_T_mount`` sigmas when the mount turns at ``mount_rate`` [rad/s] on its base."""
        extra = abs(float(mount_rate)) * self.timing
        out = self.robot.copy()
        out[:3] = np.hypot(out[:3], extra)
        out[3:] = np.hypot(out[3:], extra * TIMING_LEVER)
        return out

    def floor_sigmas(self, mount_rate: float) -> np.ndarray:
        """Floor-residual sigmas [m, rad, rad] when the mount turns at ``mount_rate`` [rad/s] on its base.

        A timing error tilts the predicted footprint by ``rate * timing`` and
        moves its height by far less (second order): a lever of ``TIMING_LEVER``
        covers that.
        """
        extra = abs(float(mount_rate)) * self.timing
        return np.hypot(self.floor, [extra * TIMING_LEVER, extra, extra])

    def drift_sigmas(self, dt: float) -> np.ndarray:
        """(6,) random-walk sigmas over ``dt`` seconds [rot; trans]."""
        s = math.sqrt(max(float(dt), 1e-6))
        return np.array([self.drift_rotation * s] * 3 + [self.drift_translation * s] * 3)

    def device_covariance(self) -> np.ndarray:
        """(6, 6) per-pose covariance of ``map_T_device`` (device tangent)."""
        return np.diag(self.device**2)


@dataclass
class Keyframe:
    """What the graph needs of one device pose chosen as a keyframe.

    Attributes:
        stamp: device stamp [s].
        map_T_device: (4, 4).
        odom_T_mount: (4, 4).
        footprint_T_mount: (4, 4) or None (no kinematics: no floor factor).
        floor: (4,) plane [a, b, c, d] in map (unit normal, up) or None.
        segment: SLAM segment id; no motion factor joins two segments.
        mount_rate: angular speed of the mount in the footprint frame [rad/s].
    """

    stamp: float
    map_T_device: np.ndarray
    odom_T_mount: np.ndarray
    footprint_T_mount: np.ndarray | None = None
    floor: np.ndarray | None = None
    segment: int = 0
    mount_rate: float = 0.0

    def finite(self) -> bool:
        """True when every number in it is finite (GTSAM must never see NaN)."""
        parts = [np.asarray([self.stamp, self.mount_rate]), self.map_T_device, self.odom_T_mount]
        parts += [p for p in (self.footprint_T_mount, self.floor) if p is not None]
        return all(bool(np.all(np.isfinite(p))) for p in parts)


class KeyframeSelector:
    """Chooses keyframes from a stream of device stamps: one every ``interval`` s, and each new segment's first.

    The same rule serves the daemon (one stamp at a time) and smoothing
    (``select_keyframes``), so both see the same graph.
    """

    def __init__(self, interval: float) -> None:
        self.interval = float(interval)
        self._last: float | None = None
        self._segment: int | None = None

    def offer(self, stamp: float, segment: int = 0) -> bool:
        """True when the pose at ``stamp`` becomes a keyframe."""
        if self._last is None or segment != self._segment or stamp - self._last >= self.interval - 1e-9:
            self._last = float(stamp)
            self._segment = int(segment)
            return True
        if stamp < self._last:  # a clock jump back: start over from here
            self._last = float(stamp)
        return False

    def reset(self) -> None:
        """Forget the last keyframe (the next stamp is one)."""
        self._last = None
        self._segment = None


def select_keyframes(stamps: np.ndarray, interval: float, segment: np.ndarray | None = None) -> np.ndarray:
    """Indices of the keyframes of a session, by ``KeyframeSelector``'s rule."""
    sel = KeyframeSelector(interval)
    seg = np.zeros(len(stamps), dtype=int) if segment is None else np.asarray(segment)
    return np.array([i for i, (t, s) in enumerate(zip(stamps.tolist(), seg.tolist())) if sel.offer(t, s)], dtype=int)


def mount_rates(stamps: np.ndarray, footprint_T_mount: np.ndarray | None) -> np.ndarray:
    """(N,) angular speed of the mount in the footprint frame [rad/s], from each sample and the one before.

    The online estimator computes the same step by step (``mount_rate_step``);
    the first sample has rate 0.
    """
    N = len(stamps)
    out = np.zeros(N)
    if footprint_T_mount is None or N < 2:
        return out
    ang = poses.angle_between(footprint_T_mount[:-1], footprint_T_mount[1:])
    out[1:] = ang / np.maximum(np.diff(stamps), 1e-3)
    return out


def mount_rate_step(stamp_prev: float, F_prev: np.ndarray | None, stamp: float, F: np.ndarray | None) -> float:
    """Angular speed of the mount between two kinematics samples [rad/s] (online, one step)."""
    if F_prev is None or F is None:
        return 0.0
    dt = max(stamp - stamp_prev, 1e-3)
    # poses.angle_between for one pair, in plain floats: trace(Ra^T Rb) = sum of Ra * Rb.
    a = F_prev[:3, :3].tolist()
    b = F[:3, :3].tolist()
    tr = sum(a[j][i] * b[j][i] for i in range(3) for j in range(3))
    return math.acos(min(1.0, max(-1.0, (tr - 1.0) / 2.0))) / dt


# ---------------------------------------------------------------- factors


def drift_factor(key_i: int, key_j: int, dt: float, noise: GraphNoise) -> gtsam.BetweenFactorPose3:
    """The random walk of the extrinsic between two keyframes ``dt`` s apart."""
    model = gtsam.noiseModel.Diagonal.Sigmas(noise.drift_sigmas(dt))
    return gtsam.BetweenFactorPose3(key_i, key_j, gtsam.Pose3(), model)


def motion_factor(
    key_i: int, key_j: int, prev: Keyframe, kf: Keyframe, X_guess: gtsam.Pose3, noise: GraphNoise
) -> gtsam.CustomFactor:
    """Hand-eye factor (``B = X_i^-1 A X_j``) between two keyframes of one segment."""
    A = poses.inverse(prev.odom_T_mount) @ kf.odom_T_mount
    B = poses.inverse(prev.map_T_device) @ kf.map_T_device
    s_rob = np.maximum(noise.robot_sigmas(prev.mount_rate), noise.robot_sigmas(kf.mount_rate))
    cov = factors.motion_covariance(A, B, noise.device[:3], noise.device[3:], s_rob[:3], s_rob[3:], X_guess)
    cov = 0.5 * (cov + cov.T) + MIN_VARIANCE * np.eye(6)
    model = noise.robust(gtsam.noiseModel.Gaussian.Covariance(cov))
    return factors.handeye_factor2(key_i, key_j, A, B, model)


def floor_contact_factor(key: int, kf: Keyframe, noise: GraphNoise) -> gtsam.CustomFactor | None:
    """Floor-contact factor (height, two tilts) on one keyframe; None without floor or kinematics."""
    if kf.floor is None or kf.footprint_T_mount is None:
        return None
    model = noise.robust(gtsam.noiseModel.Diagonal.Sigmas(noise.floor_sigmas(kf.mount_rate)))
    return factors.floor_factor(key, kf.map_T_device, kf.footprint_T_mount, kf.floor[:3], float(kf.floor[3]), model)


def keyframe_factors(
    key_prev: int | None, key: int, prev: Keyframe | None, kf: Keyframe, X_guess: gtsam.Pose3, noise: GraphNoise
) -> gtsam.NonlinearFactorGraph:
    """Every factor a new keyframe brings: drift from the previous one, hand-eye motion, floor contact."""
    graph = gtsam.NonlinearFactorGraph()
    if prev is not None and key_prev is not None:
        graph.add(drift_factor(key_prev, key, kf.stamp - prev.stamp, noise))
        if prev.segment == kf.segment:
            graph.add(motion_factor(key_prev, key, prev, kf, X_guess, noise))
    floor = floor_contact_factor(key, kf, noise)
    if floor is not None:
        graph.add(floor)
    return graph


# ---------------------------------------------------------------- priors


def spd(cov: np.ndarray, floor: float = MIN_VARIANCE) -> np.ndarray:
    """A symmetric positive definite copy of a covariance (eigenvalues at least ``floor``)."""
    cov = np.asarray(cov, dtype=float)
    cov = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(cov)
    if np.all(w >= floor):
        return cov
    return (V * np.maximum(w, floor)) @ V.T


def prior_covariance(calibration: Calibration) -> np.ndarray:
    """The calib.yaml covariance as a GTSAM tangent covariance, broad where undetermined.

    A parameter marked ``unobservable`` (or with a variance beyond the broad
    prior) gets the broad sigma (``BROAD_ROTATION`` / ``BROAD_TRANSLATION``)
    and no correlation: the data then decide it, if they can.
    """
    cov = np.array(calibration.covariance, dtype=float, copy=True)
    broad = np.array([BROAD_TRANSLATION] * 3 + [BROAD_ROTATION] * 3) ** 2
    for i, p in enumerate(PARAMETERS):
        if calibration.observability.get(p) == "unobservable" or not np.isfinite(cov[i, i]) or cov[i, i] > broad[i]:
            cov[i, :] = 0.0
            cov[:, i] = 0.0
            cov[i, i] = broad[i]
    cov[~np.isfinite(cov)] = 0.0
    tmp = Calibration(calibration.mount_frame, calibration.mount_T_device, spd(cov), calibration.observability)
    return spd(tmp.tangent_covariance())


def guess_calibration(config: Config, mount_frame: str = "") -> Calibration:
    """A calibration from ``config.extrinsic_guess`` (identity without one), every parameter broad."""
    g = config.extrinsic_guess
    t = np.zeros(3) if g is None else np.asarray(g.translation, dtype=float)
    q = np.array([0.0, 0.0, 0.0, 1.0]) if g is None else np.asarray(g.rotation_xyzw, dtype=float)
    X = gtsam.Pose3(gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]), t)
    cov = np.diag([BROAD_TRANSLATION**2] * 3 + [BROAD_ROTATION**2] * 3)
    return Calibration(mount_frame or config.robot.mount_frame, X, cov, {p: "prior" for p in PARAMETERS},
                       {"source": "extrinsic_guess"})


def pose_prior(key: int, X: gtsam.Pose3, tangent_covariance: np.ndarray) -> gtsam.PriorFactorPose3:
    """A Gaussian prior on an extrinsic (covariance in the GTSAM tangent)."""
    return gtsam.PriorFactorPose3(key, X, gtsam.noiseModel.Gaussian.Covariance(spd(tangent_covariance)))


# ---------------------------------------------------------------- per frame


def adjoint_batch(T: np.ndarray) -> np.ndarray:
    """(N, 6, 6) adjoints of (N, 4, 4) poses in the GTSAM tangent order [rot; trans]."""
    R = T[:, :3, :3]
    t = T[:, :3, 3]
    K = np.zeros((len(T), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    out = np.zeros((len(T), 6, 6))
    out[:, :3, :3] = R
    out[:, 3:, 3:] = R
    out[:, 3:, :3] = K @ R
    return out


def _broadcast(T: np.ndarray, N: int) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    return np.broadcast_to(T, (N, 4, 4)) if T.ndim == 2 else T


def predict_footprints(
    map_T_device: np.ndarray, mount_T_device: np.ndarray, footprint_T_mount: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Uncorrected footprints ``map_T_device * X^-1 * mount_T_footprint`` and the mount poses, batched.

    Args:
        map_T_device: (N, 4, 4).
        mount_T_device: (4, 4) one X for all, or (N, 4, 4) per frame.
        footprint_T_mount: (N, 4, 4) kinematics.

    Returns:
        (map_T_footprint, map_T_mount), both (N, 4, 4).
    """
    N = len(map_T_device)
    map_T_mount = map_T_device @ poses.inverse(_broadcast(mount_T_device, N))
    return map_T_mount @ poses.inverse(footprint_T_mount), map_T_mount


def correct_footprints(map_T_footprint: np.ndarray, map_T_mount: np.ndarray, floor: np.ndarray | None) -> np.ndarray:
    """The per-frame floor alignment about the mount origin (paper's R_a, generalised), batched.

    Frames without a finite floor are returned as they are.

    Args:
        map_T_footprint: (N, 4, 4) predicted footprints.
        map_T_mount: (N, 4, 4) mount poses (the pivots).
        floor: (N, 4) planes [a, b, c, d] or (4,) one plane, or None.
    """
    if floor is None:
        return map_T_footprint.copy()
    N = len(map_T_footprint)
    planes = np.broadcast_to(np.asarray(floor, dtype=float), (N, 4))
    out = map_T_footprint.copy()
    ok = np.all(np.isfinite(planes), axis=1) & (np.linalg.norm(planes[:, :3], axis=1) > 1e-9)
    if not np.any(ok):
        return out
    idx = np.flatnonzero(ok)
    out[idx] = factors.align_to_floor_batch(
        map_T_footprint[idx], None, map_T_mount[idx], planes[idx, :3], planes[idx, 3], pivot="mount"
    )
    return out


def footprint_covariances(
    map_T_footprint: np.ndarray,
    mount_T_device: np.ndarray,
    footprint_T_mount: np.ndarray,
    extrinsic_covariance: np.ndarray,
    noise: GraphNoise,
    floor: np.ndarray | None = None,
    mount_rate: np.ndarray | None = None,
) -> np.ndarray:
    """ROS covariances (N, 6, 6) of footprints: X, device and kinematics noise, then the floor.

    ``map_T_footprint = map_T_device * X^-1 * mount_T_footprint``: right
    perturbations of the device pose (``eta``), of X (``xi``) and of the
    kinematics ``F = footprint_T_mount`` (``zeta``, mount axes) move the
    footprint by ``Ad(F X) (eta - xi) - Ad(F) zeta`` in its own axes. The
    kinematics noise grows with the mount's angular rate (``GraphNoise.robot_sigmas``:
    joint timing). That covariance goes to ROS order and map axes (``messages.covariance_to_ros``);
    with a floor, it is then conditioned on the floor contact (height along
    ``n`` and the two tilts, with the floor noise): what the per-frame
    alignment enforces.

    Args:
        map_T_footprint: (N, 4, 4) the published footprints (for the axes).
        mount_T_device: (4, 4) or (N, 4, 4) the X used.
        footprint_T_mount: (N, 4, 4).
        extrinsic_covariance: (6, 6) or (N, 6, 6) X's marginal covariance (GTSAM tangent).
        noise: device and floor sigmas.
        floor: (N, 4) or (4,) planes, or None (no conditioning).
        mount_rate: (N,) mount angular rates [rad/s] (None: 0).
    """
    N = len(map_T_footprint)
    FX = footprint_T_mount @ _broadcast(mount_T_device, N)
    Ad = adjoint_batch(FX)
    S = np.broadcast_to(np.asarray(extrinsic_covariance, dtype=float), (N, 6, 6)) + noise.device_covariance()
    body = Ad @ S @ np.swapaxes(Ad, 1, 2)
    rate = np.zeros(N) if mount_rate is None else np.abs(np.asarray(mount_rate, dtype=float)).reshape(N)
    extra = rate * noise.timing
    kin = np.zeros((N, 6))
    kin[:, :3] = np.hypot(noise.robot[None, :3], extra[:, None])
    kin[:, 3:] = np.hypot(noise.robot[None, 3:], extra[:, None] * TIMING_LEVER)
    AdF = adjoint_batch(footprint_T_mount)
    body += (AdF * kin[:, None, :] ** 2) @ np.swapaxes(AdF, 1, 2)
    J = np.zeros((N, 6, 6))
    R = map_T_footprint[:, :3, :3]
    J[:, 0:3, 3:6] = R
    J[:, 3:6, 0:3] = R
    ros = J @ body @ np.swapaxes(J, 1, 2)  # same as messages.covariance_to_ros, batched
    if floor is None:
        return 0.5 * (ros + np.swapaxes(ros, 1, 2))
    planes = np.broadcast_to(np.asarray(floor, dtype=float), (N, 4))
    ok = np.all(np.isfinite(planes), axis=1) & (np.linalg.norm(planes[:, :3], axis=1) > 1e-9)
    if np.any(ok):
        n = planes[ok, :3] / np.linalg.norm(planes[ok, :3], axis=1, keepdims=True)
        H = np.zeros((len(n), 3, 6))
        H[:, 0, :3] = n
        # Tilt: rotations about the horizontal directions (any basis of them will do).
        basis = tangent_basis(n)
        H[:, 1, 3:] = basis[:, 0]
        H[:, 2, 3:] = basis[:, 1]
        P = ros[ok]
        Rm = np.diag(noise.floor**2)
        PHt = P @ np.swapaxes(H, 1, 2)
        Sm = H @ PHt + Rm
        K = np.swapaxes(np.linalg.solve(Sm, np.swapaxes(PHt, 1, 2)), 1, 2)
        ros = ros.copy()
        ros[ok] = P - K @ np.swapaxes(PHt, 1, 2)
    return 0.5 * (ros + np.swapaxes(ros, 1, 2))


# ---------------------------------------------------------------- per frame, one pose (the daemon's answer path)
#
# The batch functions above called with N = 1 spend most of their time in numpy's
# per-call overhead (broadcasting, cross products, norms of 1-row arrays). The
# daemon answers one pose at a time, so it has a path of its own: the same
# arithmetic on plain 3x3 / 4x4 / 6x6 arrays and Python floats, with what depends
# only on X (``mount_covariance``) or only on the floor (``FloorTerms``) computed
# once per estimate or per plane. ``footprint_one`` equals ``correct_footprints``
# + ``footprint_covariances`` to rounding (tests/test_online.py checks 1e-9).


def mount_covariance(mount_T_device: np.ndarray, extrinsic_covariance: np.ndarray, noise: GraphNoise) -> np.ndarray:
    """``Ad(X) (Sigma_X + Sigma_device) Ad(X)^T`` (6, 6): X's and the device's noise in the mount tangent.

    ``Ad(F X) = Ad(F) Ad(X)``, so ``footprint_covariances``'s ``Ad(F X) S Ad(F X)^T``
    is ``Ad(F) mount_covariance Ad(F)^T``: the X part is computed once per estimate.
    """
    Ad = adjoint_batch(np.asarray(mount_T_device, dtype=float)[None])[0]
    S = np.asarray(extrinsic_covariance, dtype=float) + noise.device_covariance()
    return Ad @ S @ Ad.T


@dataclass(frozen=True)
class FloorTerms:
    """What the per-pose path needs of one floor plane (``FloorTerms.of``; None for an unusable plane).

    Attributes:
        plane: (4,) the plane as given.
        n: (3,) unit normal; d: offset for the unit normal [m].
        n_tuple: ``n`` as floats.
        H: (3, 6) the floor-contact rows in ROS order [height along n; tilt about b1, b2]
            (``footprint_covariances``'s basis).
        Ht: (6, 3) ``H.T``, contiguous.
        flip: (3, 3) the half turn ``min_rotation_batch`` uses for an upside-down footprint.
        R_noise: (3, 3) ``diag(noise.floor**2)``.
    """

    plane: np.ndarray
    n: np.ndarray
    d: float
    n_tuple: tuple[float, float, float]
    H: np.ndarray
    Ht: np.ndarray
    flip: np.ndarray
    R_noise: np.ndarray

    @classmethod
    def of(cls, plane: np.ndarray | None, noise: GraphNoise) -> FloorTerms | None:
        """The terms of a plane [a, b, c, d].

        None when the plane is missing, not finite or has no normal (the frames
        the batch functions leave unaligned and unconditioned).
        """
        if plane is None:
            return None
        plane = np.array(plane, dtype=float).reshape(4)
        norm = float(np.linalg.norm(plane[:3]))
        if not (np.all(np.isfinite(plane)) and norm > 1e-9):
            return None
        n = plane[:3] / norm
        d = float(plane[3]) / norm
        b1, b2 = tangent_basis(n)
        H = np.zeros((3, 6))
        H[0, :3] = n
        H[1, 3:] = b1
        H[2, 3:] = b2
        flip = 2.0 * np.outer(b1, b1) - np.eye(3)
        return cls(plane, n, d, (float(n[0]), float(n[1]), float(n[2])), H, np.ascontiguousarray(H.T), flip,
                   np.diag(noise.floor**2))


def _inverse_one(T: np.ndarray) -> np.ndarray:
    out = np.empty((4, 4))
    Rt = T[:3, :3].T
    out[:3, :3] = Rt
    out[:3, 3] = -(Rt @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def footprint_one(
    map_T_device: np.ndarray,
    footprint_T_mount: np.ndarray,
    device_T_mount: np.ndarray,
    mount_cov: np.ndarray,
    noise: GraphNoise,
    floor: FloorTerms | None = None,
    mount_rate: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One footprint and its ROS covariance: ``correct_footprints`` + ``footprint_covariances`` for N = 1.

    Args:
        map_T_device: (4, 4).
        footprint_T_mount: (4, 4) kinematics.
        device_T_mount: (4, 4) ``X^-1``.
        mount_cov: (6, 6) ``mount_covariance(X, Sigma_X, noise)``.
        noise: the graph noise (kinematics, timing).
        floor: the floor's terms: align to it and condition on it; None: neither.
        mount_rate: the mount's angular rate [rad/s].

    Returns:
        (map_T_footprint (4, 4), covariance (6, 6) ROS order, map axes).
    """
    map_T_mount = map_T_device @ device_T_mount
    P = map_T_mount @ _inverse_one(footprint_T_mount)
    if floor is None:
        out = P
    else:
        # factors.floor._align_core, pivot = the mount origin, projected onto the plane.
        R_p = P[:3, :3]
        (z0, z1, z2) = R_p[:, 2].tolist()
        zn = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
        z0, z1, z2 = z0 / zn, z1 / zn, z2 / zn
        n0, n1, n2 = floor.n_tuple
        v0, v1, v2 = z1 * n2 - z2 * n1, z2 * n0 - z0 * n2, z0 * n1 - z1 * n0
        c = z0 * n0 + z1 * n1 + z2 * n2
        if c < -1.0 + 1e-9:
            R_a = floor.flip
        else:
            k = 1.0 / (1.0 + c)
            R_a = np.array((
                (c + v0 * v0 * k, -v2 + v0 * v1 * k, v1 + v0 * v2 * k),
                (v2 + v1 * v0 * k, c + v1 * v1 * k, -v0 + v1 * v2 * k),
                (-v1 + v2 * v0 * k, v0 + v2 * v1 * k, c + v2 * v2 * k),
            ))
        out = np.empty((4, 4))
        out[:3, :3] = R_a @ R_p
        pivot = map_T_mount[:3, 3]
        p = pivot + R_a @ (P[:3, 3] - pivot)
        p -= (p @ floor.n + floor.d) * floor.n
        out[:3, 3] = p
        out[3] = (0.0, 0.0, 0.0, 1.0)
    # Covariance: mount tangent [rot; trans] -> footprint tangent (Ad(F)) -> ROS order, map axes (J):
    # J Ad(F) = [[R [t_F]x R_F, R R_F], [R R_F, 0]].
    extra = abs(float(mount_rate)) * noise.timing
    r = noise.robot
    S = mount_cov.copy()
    S.flat[::7] += r * r if extra == 0.0 else _kin_variances(r, extra, extra * TIMING_LEVER)  # the diagonal
    R_F = footprint_T_mount[:3, :3]
    (t0, t1, t2) = footprint_T_mount[:3, 3].tolist()
    K_F = np.array(((0.0, -t2, t1), (t2, 0.0, -t0), (-t1, t0, 0.0)))
    R = out[:3, :3]
    G = R @ R_F
    T = np.zeros((6, 6))
    T[:3, :3] = R @ (K_F @ R_F)
    T[:3, 3:] = G
    T[3:, :3] = G
    ros = T @ S @ T.T
    if floor is not None:
        PHt = ros @ floor.Ht
        Sm = floor.H @ PHt + floor.R_noise
        ros = ros - PHt @ _inverse_sym3(Sm) @ PHt.T
    return out, 0.5 * (ros + ros.T)


def _inverse_sym3(S: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite 3x3 (adjugate over determinant; a few flops, no LAPACK call)."""
    (a, b, c), (_, d, e), (_, _, f) = S.tolist()
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    return np.array(((A, B, C), (B, D, E), (C, E, F))) / det


def _kin_variances(robot: np.ndarray, extra: float, lever: float) -> np.ndarray:
    """(6,) kinematics variances at a timing error ``extra`` [rad] (``footprint_covariances``'s ``kin**2``)."""
    out = np.empty(6)
    for i in range(3):
        out[i] = math.hypot(float(robot[i]), extra) ** 2
        out[i + 3] = math.hypot(float(robot[i + 3]), lever) ** 2
    return out


def interpolate_extrinsics(
    key_stamps: np.ndarray, key_X: np.ndarray, key_cov: np.ndarray, stamps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """X(t) and its covariance at ``stamps``, interpolated between keyframes (held beyond the ends).

    Args:
        key_stamps: (K,) keyframe stamps [s], increasing.
        key_X: (K, 4, 4) extrinsics at the keyframes.
        key_cov: (K, 6, 6) their tangent covariances.
        stamps: (N,) where to evaluate.
    """
    at = np.clip(stamps, key_stamps[0], key_stamps[-1])
    if len(key_stamps) == 1:
        return np.repeat(key_X[:1], len(stamps), axis=0), np.repeat(key_cov[:1], len(stamps), axis=0)
    X = poses.interpolate(key_stamps, key_X, at)
    j = np.clip(np.searchsorted(key_stamps, at, side="right"), 1, len(key_stamps) - 1)
    w = ((at - key_stamps[j - 1]) / np.maximum(key_stamps[j] - key_stamps[j - 1], 1e-12))[:, None, None]
    cov = (1.0 - w) * key_cov[j - 1] + w * key_cov[j]
    return X, cov


def pose3_matrix(X: gtsam.Pose3) -> np.ndarray:
    """A Pose3 as a (4, 4) array."""
    return np.asarray(X.matrix(), dtype=float)


def tangent_of(X_ref: gtsam.Pose3, X: gtsam.Pose3) -> np.ndarray:
    """``Logmap(X_ref^-1 X)`` [rot; trans]: how far X is from a reference."""
    return np.asarray(gtsam.Pose3.Logmap(X_ref.between(X)), dtype=float)


__all__ = [
    "FloorTerms",
    "GraphNoise",
    "Keyframe",
    "KeyframeSelector",
    "adjoint_batch",
    "correct_footprints",
    "drift_factor",
    "floor_contact_factor",
    "footprint_covariances",
    "footprint_one",
    "guess_calibration",
    "interpolate_extrinsics",
    "keyframe_factors",
    "motion_factor",
    "mount_covariance",
    "mount_rate_step",
    "mount_rates",
    "pose_prior",
    "predict_footprints",
    "prior_covariance",
    "select_keyframes",
    "spd",
    "x_key",
]
