"""Offline smoothing (`slamcal smooth`): the corrected footprint trajectory of a whole session.

The daemon's graph (``estimator.solve.graph``: X per keyframe with a random walk,
hand-eye motion and floor-contact factors, the calib.yaml prior) solved in
one batch over the whole session (Levenberg-Marquardt), so every keyframe
sees its past and its future. Then, per device pose, vectorised:

1. X(t) interpolated between the smoothed keyframes (SE(3), with its
   marginal covariance);
2. the predicted footprint ``map_T_device * X(t)^-1 * mount_T_footprint``;
3. the per-frame floor alignment about the mount origin (the paper's R_a,
   generalised), which removes the fast tilt errors (joint lag in a swing)
   that no slow estimate can follow. Offline, the floor planes are first
   averaged over a centred window (``FLOOR_WINDOW``): the floor is a fixed
   part of the map and each /floor message carries its own noise;
4. the footprint covariance (X's marginal + device noise, conditioned on the
   floor contact).

``--no-adjust`` gives the uncorrected footprint: the calibration's X, no
graph, no alignment.

Outputs: ``traj.tum`` (``stamp tx ty tz qx qy qz qw``, sorted; what evo
reads) and, with ``--bag``, a rosbag2 MCAP with ``/footprint/pose``
(PoseWithCovarianceStamped, frame = the map frame, one per device pose) and
``/calibration`` (PoseWithCovarianceStamped, frame = the mount frame, X(t) at
each keyframe; covariance tx..rz in mount axes, calib.yaml's layout).
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration, covariance_in_mount_axes
from estimator.core.kinematics import RobotModel
from estimator.core.samples import Samples
from estimator.errors import ConfigError, SessionError
from estimator.io.bags import SessionWriter
from estimator.io.calibfile import read_calibration
from estimator.io.trajectories import write_tum
from estimator.progress import ProgressBar, ProgressFn
from estimator.solve import graph as g

log = logging.getLogger(__name__)

FLOOR_WINDOW = 60.0  # s: centred window over which the /floor planes are averaged offline
MAX_ITERATIONS = 30  # Gauss-Newton
MAX_MARGINALS = 1000  # marginal covariances computed at most (evenly spread, interpolated between)
CHUNK = 10000  # device poses per vectorised block at least (a tenth of the session on long ones)
PROGRESS_POSES = 50000  # sessions this long log their progress (INFO, about every 10%)
FOOTPRINT_TOPIC = "/footprint/pose"
CALIBRATION_TOPIC = "/calibration"
TF_TOPIC = "/tf"


@dataclass
class SmoothResult:
    """The smoothed session.

    Attributes:
        stamps: (N,) device stamps [s].
        map_T_footprint: (N, 4, 4) the footprint in map.
        covariance_ros: (N, 6, 6) ROS order (x, y, z, rot x, rot y, rot z), map axes.
        mount_T_device: (N, 4, 4) X(t) used at each pose.
        keyframe_stamps: (K,) [s]; keyframe_X: (K, 4, 4); keyframe_covariance:
            (K, 6, 6) GTSAM tangent [rot; trans].
        adjusted: whether the graph and the per-frame alignment were applied.
        map_frame, mount_frame: frame names for writers.
        calibration: X at the last keyframe as a Calibration (observability from the prior).
        info: solver figures (keyframes, factors, iterations, errors, timings).
        stamps_ns: (N,) the device stamps exactly [ns] (None: not known).
    """

    stamps: np.ndarray
    map_T_footprint: np.ndarray
    covariance_ros: np.ndarray
    mount_T_device: np.ndarray
    keyframe_stamps: np.ndarray
    keyframe_X: np.ndarray
    keyframe_covariance: np.ndarray
    adjusted: bool
    map_frame: str
    mount_frame: str
    calibration: Calibration
    info: dict[str, Any] = field(default_factory=dict)
    stamps_ns: np.ndarray | None = None


def smooth_floor(stamps: np.ndarray, floor: np.ndarray | None, window: float = FLOOR_WINDOW) -> np.ndarray | None:
    """Per-sample floor planes (N, 4) averaged over a centred window of ``window`` s (unit normals).

    Constant floors come back unchanged; non-finite rows are left out of the averages.
    """
    if floor is None:
        return None
    F = np.asarray(floor, dtype=float)
    if len(F) == 0 or np.all(F == F[0]):
        return F.copy()
    ok = np.all(np.isfinite(F), axis=1)
    W = np.where(ok[:, None], F, 0.0)
    c = np.vstack([np.zeros((1, 4)), np.cumsum(W, axis=0)])
    n = np.concatenate([[0], np.cumsum(ok)])
    lo = np.searchsorted(stamps, stamps - window / 2, side="left")
    hi = np.searchsorted(stamps, stamps + window / 2, side="right")
    cnt = (n[hi] - n[lo])[:, None]
    out = np.where(cnt > 0, (c[hi] - c[lo]) / np.maximum(cnt, 1), F)
    norm = np.linalg.norm(out[:, :3], axis=1, keepdims=True)
    good = (norm[:, 0] > 1e-9) & np.all(np.isfinite(out), axis=1)
    out[good] /= norm[good]
    out[~good] = F[~good]
    return out


def _keyframes(samples: Samples, floor: np.ndarray | None, interval: float) -> tuple[np.ndarray, list[g.Keyframe]]:
    idx = g.select_keyframes(samples.stamps, interval, samples.segment)
    rates = g.mount_rates(samples.stamps, samples.footprint_T_mount)
    seg = np.asarray(samples.segment)
    F = samples.footprint_T_mount
    kfs = [
        g.Keyframe(
            float(samples.stamps[i]),
            samples.map_T_device[i],
            samples.odom_T_mount[i],
            None if F is None else F[i],
            None if floor is None else floor[i],
            int(seg[i]),
            float(rates[i]),
        )
        for i in idx
    ]
    return idx, kfs


def solve_keyframes(
    keyframes: list[g.Keyframe], calibration: Calibration, noise: g.GraphNoise,
    progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The batch solve: X at every keyframe and its marginal covariance.

    Returns:
        (X (K, 4, 4), covariance (K, 6, 6) GTSAM tangent, info).
    """
    t0 = time.perf_counter()
    X0 = calibration.mount_T_device
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(g.pose_prior(g.x_key(0), X0, g.prior_covariance(calibration)))
    K = len(keyframes)
    step = max(1, K // 10)
    prev: g.Keyframe | None = None
    kept = 0
    for k, kf in enumerate(keyframes):
        if not kf.finite():
            raise SessionError(f"keyframe at {kf.stamp:.3f} s holds NaN or inf "
                               "(the session reader should have dropped it)")
        key = g.x_key(k)
        part = g.keyframe_factors(None if prev is None else g.x_key(k - 1), key, prev, kf, X0, noise)
        graph.push_back(part)
        values.insert(key, X0)
        prev = kf
        kept += 1
        if (k + 1) % step == 0:
            if progress is not None:
                progress("graph", (k + 1) / K)
            if K * 15 >= PROGRESS_POSES:
                log.info("smooth: graph %d%% (%d of %d keyframes)", 100 * (k + 1) // K, k + 1, K)
    t_build = time.perf_counter() - t0
    if K * 15 >= PROGRESS_POSES:
        log.info("smooth: solving %d keyframes (%d factors)", K, graph.size())
    try:
        result, iterations, error0, error1 = gauss_newton(graph, values)
    except RuntimeError as exc:
        raise SessionError(f"smoothing failed to solve: {' '.join(str(exc).split())[:200]}") from None
    t_solve = time.perf_counter() - t0 - t_build
    log.info("smooth: solved %d keyframes (%d factors) in %d iterations, error %.4g -> %.4g",
             K, graph.size(), iterations, error0, error1)
    X = np.empty((K, 4, 4))
    for k in range(K):
        X[k] = result.atPose3(g.x_key(k)).matrix()
    cov = _marginals(graph, result, K)
    info = {
        "keyframes": K,
        "factors": int(graph.size()),
        "iterations": int(iterations),
        "error_initial": float(error0),
        "error_final": float(error1),
        "build_s": t_build,
        "solve_s": t_solve,
        "covariance_s": time.perf_counter() - t0 - t_build - t_solve,
    }
    return X, cov, info


def gauss_newton(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = MAX_ITERATIONS,
    relative_tol: float = 1e-6,
) -> tuple[gtsam.Values, int, float, float]:
    """Gauss-Newton with step halving (robust kernels reweight at each linearisation).

    GTSAM's own optimizers run an order of magnitude slower than
    linearise-and-solve on graphs of Python CustomFactors here; this loop does
    the same steps: linearise, solve the normal equations (multifrontal
    Cholesky), retract, and halve the step while the error grows.

    Returns:
        (values, iterations, initial error, final error).
    """
    error = graph.error(values)
    error0 = error
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        delta = graph.linearize(values).optimize()
        scale = 1.0
        for _ in range(8):
            step = delta if scale == 1.0 else _scaled(delta, scale)
            trial = values.retract(step)
            new_error = graph.error(trial)
            if math.isfinite(new_error) and (new_error <= error or not math.isfinite(error)):
                break
            scale *= 0.5
        else:
            break  # no step lowers the error: converged as far as it goes
        improvement = error - new_error
        values, error = trial, new_error
        if improvement <= relative_tol * max(error, 1e-12):
            break
    return values, iterations, float(error0), float(error)


def _scaled(delta: gtsam.VectorValues, scale: float) -> gtsam.VectorValues:
    out = gtsam.VectorValues()
    for key in delta.keys():
        out.insert(key, scale * delta.at(key))
    return out


def _marginals(graph: gtsam.NonlinearFactorGraph, result: gtsam.Values, K: int) -> np.ndarray:
    """Marginal covariances at the keyframes (at most ``MAX_MARGINALS``, interpolated between: X moves slowly)."""
    marginals = gtsam.Marginals(graph, result)
    at = np.unique(np.r_[np.arange(0, K, max(1, K // MAX_MARGINALS)), K - 1])
    C = np.array([marginals.marginalCovariance(g.x_key(int(k))) for k in at])
    if len(at) == K:
        return C
    out = np.empty((K, 6, 6))
    for i in range(6):
        for j in range(6):
            out[:, i, j] = np.interp(np.arange(K), at, C[:, i, j])
    return out


def smooth(
    samples: Samples, config: Config, calibration: Calibration | None, adjust: bool = True,
    progress: ProgressFn | None = None,
) -> SmoothResult:
    """Smooth a whole session: the corrected footprint at every device pose.

    Args:
        samples: the session, with kinematics (``footprint_T_mount``).
        config: the slamcal config (noise, drift, daemon.keyframe_interval).
        calibration: X's prior (calib.yaml); None: the config's guess, broad.
        adjust: False gives the uncorrected footprint from the calibration's X alone.
        progress: called with (stage, fraction done) as the work goes.

    Raises:
        SessionError: the samples have no kinematics, or the solve fails.
    """
    t0 = time.perf_counter()
    if samples.footprint_T_mount is None:
        raise SessionError("smoothing needs robot kinematics (a config with robot.urdf): this session has none")
    if len(samples) == 0:
        raise SessionError("smoothing: the session has no samples")
    if calibration is None:
        calibration = g.guess_calibration(config, samples.mount_frame)
        log.warning("smooth: no calibration given: starting from the config's extrinsic_guess with a broad prior")
    noise = g.GraphNoise.from_config(config)
    N = len(samples)
    X_cal = np.asarray(calibration.mount_T_device.matrix(), dtype=float)
    info: dict[str, Any] = {"samples": N}
    if not adjust:
        key_stamps = samples.stamps[:1].copy()
        key_X = X_cal[None]
        key_cov = g.prior_covariance(calibration)[None]
        floor = None
    else:
        floor = smooth_floor(samples.stamps, samples.floor)
        _, kfs = _keyframes(samples, floor, config.daemon.keyframe_interval)
        key_X, key_cov, solve_info = solve_keyframes(kfs, calibration, noise, progress)
        key_stamps = np.array([kf.stamp for kf in kfs])
        info.update(solve_info)
    out = np.empty((N, 4, 4))
    covs = np.empty((N, 6, 6))
    X_all = np.empty((N, 4, 4))
    rates = g.mount_rates(samples.stamps, samples.footprint_T_mount)
    t1 = time.perf_counter()
    chunk = max(CHUNK, -(-N // 10))
    for lo in range(0, N, chunk):
        hi = min(N, lo + chunk)
        sl = slice(lo, hi)
        X, C = g.interpolate_extrinsics(key_stamps, key_X, key_cov, samples.stamps[sl])
        F = samples.footprint_T_mount[sl]
        pred, map_T_mount = g.predict_footprints(samples.map_T_device[sl], X, F)
        fl = None if floor is None else floor[sl]
        T = g.correct_footprints(pred, map_T_mount, fl) if adjust else pred
        out[sl] = T
        covs[sl] = g.footprint_covariances(T, X, F, C, noise, fl if adjust else None, rates[sl])
        X_all[sl] = X
        if progress is not None:
            progress("footprints", hi / N)
        if N >= PROGRESS_POSES:
            log.info("smooth: footprints %d%% (%d of %d poses)", 100 * hi // N, hi, N)
    info["per_frame_s"] = time.perf_counter() - t1
    info["total_s"] = time.perf_counter() - t0
    X_end = gtsam.Pose3(key_X[-1])
    final = Calibration(
        calibration.mount_frame or samples.mount_frame,
        X_end,
        covariance_in_mount_axes(X_end, key_cov[-1]),
        dict(calibration.observability),
        {"source": "smooth" if adjust else "calibration", "stamp": float(key_stamps[-1])},
    )
    log.info("smooth: %d poses, %.1f s of session in %.2f s (%.0fx real time)", N, samples.duration,
             info["total_s"], samples.duration / max(info["total_s"], 1e-9))
    return SmoothResult(samples.stamps.copy(), out, covs, X_all, key_stamps, key_X, key_cov, adjust,
                        samples.map_frame, final.mount_frame, final, info,
                        None if samples.stamps_ns is None else samples.stamps_ns.copy())


def read_timed_session(path: str | Path, config: Config, robot: RobotModel,
                       calibration: Calibration | None, estimate: bool = True) -> tuple[Samples, Any]:
    """A session aligned on the device clock, with the clock offset and joint latency it shows.

    With ``estimate`` (and ``time.estimate``) the timing is estimated on the
    session itself; where its motion cannot tell, and without ``estimate``
    (``--no-adjust``: the data as calibrated), the calibration's
    ``time_offset`` and ``joint_latency`` stand, else the config's ``time``.
    """
    import dataclasses

    from estimator.io.session import align, read_streams
    from estimator.timing.offline import estimate_timing, timing_from_calibration

    if calibration is not None and "time_offset" in calibration.extra:
        known = timing_from_calibration(calibration)
        config = dataclasses.replace(config, time=dataclasses.replace(
            config.time, offset=known.time_offset, joint_latency=known.joint_latency))
    if not estimate:
        config = dataclasses.replace(config, time=dataclasses.replace(config.time, estimate=False))
    streams = read_streams(path, config, robot)
    timing = estimate_timing(streams, config)
    return align(streams, config, timing.time_offset, timing.joint_latency), timing


def write_bag(result: SmoothResult, path: str | Path) -> Path:
    """The smoothed session as rosbag2 MCAP: ``/footprint/pose`` per pose, ``/calibration`` per keyframe."""
    t, q = poses.to_tq(result.map_T_footprint)
    kt, kq = poses.to_tq(result.keyframe_X)
    t, q, kt, kq = t.reshape(-1, 3), q.reshape(-1, 4), kt.reshape(-1, 3), kq.reshape(-1, 4)
    with SessionWriter(path) as writer:
        for k in range(len(result.keyframe_stamps)):
            cov = covariance_in_mount_axes(gtsam.Pose3(result.keyframe_X[k]), result.keyframe_covariance[k])
            writer.pose_with_covariance(CALIBRATION_TOPIC, float(result.keyframe_stamps[k]), result.mount_frame,
                                        kt[k], kq[k], cov)
        for i in range(len(result.stamps)):
            writer.pose_with_covariance(FOOTPRINT_TOPIC, float(result.stamps[i]), result.map_frame, t[i], q[i],
                                        result.covariance_ros[i],
                                        None if result.stamps_ns is None else int(result.stamps_ns[i]))
    return Path(path)


def write_nav_bag(result: SmoothResult, nav: Any, path: str | Path, odom_frame: str, footprint_frame: str) -> Path:
    """``--frame map --bag``: ``/footprint/pose`` in the navigation map, ``/calibration``, and ``/tf``.

    ``/tf`` holds, per device pose, ``map -> odom`` and ``odom -> footprint`` (``map -> footprint`` without
    odometry), all stamped the device stamp: the session's robot moving in ``map``, for Foxglove or RViz.

    Args:
        result: the smoothed session (its ``/calibration``).
        nav: its ``estimator.solve.navframe.NavTrajectory``.
        path: the bag folder to write.
        odom_frame: the odometry frame's name on ``/tf``.
        footprint_frame: the footprint frame's name on ``/tf``.
    """
    kt, kq = poses.to_tq(result.keyframe_X)
    kt, kq = kt.reshape(-1, 3), kq.reshape(-1, 4)
    t, q = poses.to_tq(nav.map_T_footprint)
    t, q = t.reshape(-1, 3), q.reshape(-1, 4)
    with SessionWriter(path) as writer:
        for k in range(len(result.keyframe_stamps)):
            cov = covariance_in_mount_axes(gtsam.Pose3(result.keyframe_X[k]), result.keyframe_covariance[k])
            writer.pose_with_covariance(CALIBRATION_TOPIC, float(result.keyframe_stamps[k]), result.mount_frame,
                                        kt[k], kq[k], cov)
        for i in range(len(nav.stamps)):
            stamp = float(nav.stamps[i])
            writer.pose_with_covariance(FOOTPRINT_TOPIC, stamp, nav.map_frame, t[i], q[i], nav.covariance_ros[i])
            if nav.map_T_odom is None:
                items = [(stamp, nav.map_frame, footprint_frame, t[i], q[i])]
            else:
                mt, mq = poses.to_tq(nav.map_T_odom[i])
                odom_T_footprint = poses.inverse(nav.map_T_odom[i]) @ nav.map_T_footprint[i]
                ot, oq = poses.to_tq(odom_T_footprint)
                items = [(stamp, nav.map_frame, odom_frame, mt, mq), (stamp, odom_frame, footprint_frame, ot, oq)]
            writer.transforms(TF_TOPIC, stamp, items)
    return Path(path)


def write_tum_trajectory(result: SmoothResult, path: str | Path) -> Path:
    """``traj.tum``: ``stamp tx ty tz qx qy qz qw`` per device pose, sorted (atomic write)."""
    what = "corrected (smoothed X, floor alignment)" if result.adjusted else "uncorrected (calibration X)"
    header = f"slamcal smooth: map_T_footprint in {result.map_frame}, {what}\nstamp tx ty tz qx qy qz qw"
    if result.stamps_ns is not None:  # exact: nine decimals
        return write_tum(path, result.stamps_ns, result.map_T_footprint, header=header, stamps_ns=True)
    return write_tum(path, result.stamps, result.map_T_footprint, header=header)


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal smooth``."""
    parser.add_argument("session", type=Path, nargs="+",
                        help="the session (rosbag2 folder or file, or a ROS 1 .bag); several: one result each")
    parser.add_argument("--config", type=Path, required=True, help="the slamcal config (robot, noise, ...)")
    parser.add_argument("--calibration", type=Path,
                        help="calib.yaml: X's prior (default: the config's extrinsic_guess, broad)")
    parser.add_argument("--out", type=Path, required=True,
                        help="traj.tum to write (the footprint in map); several sessions: a folder, NAME.tum each")
    parser.add_argument("--no-adjust", action="store_true",
                        help="the uncorrected footprint: the calibration's X only, no smoothing or floor alignment")
    parser.add_argument("--bag", type=Path, help="also write rosbag2 MCAP with /footprint/pose and /calibration "
                        "(with --frame map: and /tf; several sessions: a folder, NAME each)")
    parser.add_argument("--frame", choices=("device_map", "map"), default="device_map",
                        help="device_map: the footprint in the device's own map (default); map: in the navigation "
                             "map (z up, the floor at z = 0), anchored by the session's /initialpose or "
                             "--initial-pose, else at the first footprint")
    parser.add_argument("--initial-pose", metavar="X,Y,YAW",
                        help="--frame map: the footprint's pose in map at the first device pose [m, m, rad] "
                             "(instead of the session's /initialpose)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="several sessions: N at a time, one per worker process (default 1)")


def main(args: argparse.Namespace) -> int:
    """``slamcal smooth``: one session, or several (``--jobs``; ``solve.many``)."""
    from estimator.solve import many

    return many.main_sessions(args, main_one, "smooth", {"out": ".tum", "bag": ""})


def main_one(args: argparse.Namespace) -> int:
    """``slamcal smooth`` of one session."""
    config = Config.from_yaml(args.config)
    if config.robot.urdf is None:
        raise ConfigError(f"{args.config}: smoothing needs robot.urdf (the footprint comes from the kinematics)")
    if args.bag is not None and Path(args.bag).exists():
        raise ConfigError(f"--bag {args.bag}: exists already (will not overwrite)")
    calibration = None
    if args.calibration is not None:
        calibration = read_calibration(args.calibration)
        if calibration.mount_frame and calibration.mount_frame != config.robot.mount_frame:
            raise ConfigError(f"{args.calibration}: mount_frame '{calibration.mount_frame}' differs from the "
                              f"config's robot.mount_frame '{config.robot.mount_frame}'")
    initial_pose = _parse_initial_pose(args.initial_pose) if getattr(args, "initial_pose", None) else None
    if initial_pose is not None and args.frame != "map":
        raise ConfigError("--initial-pose: only with --frame map")
    robot = RobotModel(config.robot)
    samples, timing = read_timed_session(args.session, config, robot, calibration, estimate=not args.no_adjust)
    print(timing.summary())
    bar = None if getattr(args, "quiet", False) or len(samples) < PROGRESS_POSES else ProgressBar()
    result = smooth(samples, config, calibration, adjust=not args.no_adjust, progress=bar)
    if args.frame == "map":
        return _main_in_map(args, config, samples, timing, result, initial_pose)
    write_tum_trajectory(result, args.out)
    print(f"{args.out}: {len(result.stamps)} footprints ({'corrected' if result.adjusted else 'uncorrected'}), "
          f"{samples.duration:.1f} s of session in {result.info['total_s']:.2f} s")
    if args.bag is not None:
        write_bag(result, args.bag)
        print(f"{args.bag}: {FOOTPRINT_TOPIC} ({len(result.stamps)}), {CALIBRATION_TOPIC} "
              f"({len(result.keyframe_stamps)})")
    return 0


def _parse_initial_pose(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--initial-pose {text!r}: expected X,Y,YAW (three finite numbers: m, m, rad)")
    return values  # type: ignore[return-value]


def in_map(samples: Samples, result: SmoothResult, config: Config, initial: list[Any]) -> Any:
    """The smoothed footprints in the navigation map (``navframe.navigate_offline``): a ``NavTrajectory``.

    Args:
        samples: the session (segments, odometry, floor).
        result: its smoothing.
        config: the slamcal config.
        initial: ``core.interface.InitialPose``s stamped on the device clock.
    """
    from estimator.solve.navframe import navigate_offline  # (same layer) the navigation map, when asked for

    seg = np.asarray(samples.segment)
    breaks = np.r_[False, seg[1:] != seg[:-1]]
    odom = samples.odom_T_footprint
    if odom is not None and np.allclose(odom, np.eye(4)):
        odom = None  # no /odom: the base stood (map -> footprint on /tf)
    return navigate_offline(config, result.stamps, result.map_T_footprint, result.covariance_ros, breaks, odom,
                            samples.floor, initial)


def _main_in_map(args: argparse.Namespace, config: Config, samples: Samples, timing: Any, result: SmoothResult,
                 initial_pose: tuple[float, float, float] | None) -> int:
    """``slamcal smooth --frame map``: the trajectory (and ``--bag``) in the navigation map."""
    from estimator.core.interface import InitialPose
    from estimator.core.samples import InputReport
    from estimator.io.session import INITIAL_POSE_TOPIC, read_initial_poses
    from estimator.solve import navframe as nf

    if initial_pose is not None:
        cov = np.diag([nf.DEFINITION_SIGMA**2] * 2 + [0.0] * 3 + [nf.DEFINITION_SIGMA**2])
        initial = [InitialPose(float(samples.stamps[0]), config.nav.map_frame, nf.lift(initial_pose), cov)]
        source = f"--initial-pose {args.initial_pose}"
    else:
        report = InputReport()
        found = read_initial_poses(args.session, config, report)
        for (topic, reason), n in sorted(report.counts.items()):
            print(f"{topic}: {n} rejected ({reason})")
        # On the device clock, as the samples are (a robot stamp u is device time u + time_offset).
        initial = [InitialPose(p.stamp + timing.time_offset if p.stamp > 0 else float(samples.stamps[0]),
                               p.frame_id, p.map_T_footprint, p.covariance_ros) for p in found]
        source = f"{len(found)} {INITIAL_POSE_TOPIC}" if found else "none: the first footprint is the origin"
    nav = in_map(samples, result, config, initial)
    header = (f"slamcal smooth --frame map: map_T_footprint in {nav.map_frame} (the navigation map, planar), "
              f"anchored by {source}\nstamp tx ty tz qx qy qz qw")
    write_tum(args.out, nav.stamps, nav.map_T_footprint, header=header)
    h = nav.health
    print(f"{args.out}: {len(nav.stamps)} footprints in {nav.map_frame} (anchor: {source}; "
          f"{h['map_segments']} device map segment(s), {h['relocalizations']} relocalization(s)), "
          f"{samples.duration:.1f} s of session")
    if args.bag is not None:
        write_nav_bag(result, nav, args.bag, "odom", config.robot.footprint_frame)
        print(f"{args.bag}: {FOOTPRINT_TOPIC} ({len(nav.stamps)}, in {nav.map_frame}), {TF_TOPIC} "
              f"({len(nav.stamps)}), {CALIBRATION_TOPIC} ({len(result.keyframe_stamps)})")
    return 0


__all__ = ["SmoothResult", "add_arguments", "in_map", "main", "main_one", "smooth", "smooth_floor", "solve_keyframes",
           "write_bag", "write_nav_bag", "write_tum_trajectory"]
