"""``slamcal verify``: check a calibration on a session it was not fitted on.

Three checks, each against ``verify.tolerance``:

- **circle radius**: while the base turns in place (odometry turns by at
  least ``MIN_TURN`` and moves less than ``MAX_TURN_DRIFT``, the chain joints
  still), the footprint the calibration gives (``map_T_device * X^-1 *
  mount_T_footprint``) should stay on the spot. With X off, it traces a
  circle about the turning centre: ``p(t) = c + R(yaw(t)) e`` in the floor
  plane, fitted by linear least squares; the radius is ``|e|`` (a device
  calibrated 40 cm off the turning centre traces a 40 cm circle);
- **closure**: where the odometry says the base came back to where it was
  (within ``CLOSE_DISTANCE`` and ``CLOSE_ANGLE``) after driving at least
  ``MIN_LOOP``, standing still at both ends (a closed drive: from a mark on
  the floor and back to it), how far apart
  the footprint's two poses are in the floor plane: the device's drift over
  the loop, and what X does at the two headings (the odometry's own
  closure is printed beside it: wheels drift more than a SLAM map);
- **residuals**: the hand-eye residuals of the session's motion pairs at
  the calibration's X, whitened by the noise the calibration claims (the
  config's noise times its ``noise_scale_*``, plus X's own covariance): their
  median over that of a 6-D standard normal (1 when the claim holds).

Exit status 0 when every check that the session allows passes, 1 when one
fails; a session that allows none is bad input (2).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import factors
from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.kinematics import RobotModel
from estimator.core.samples import Samples
from estimator.errors import ConfigError, SessionError, SlamcalError
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session
from estimator.solve.calibrate import (
    CHI6_MEDIAN_NORM,
    _device_sigmas,
    _pair_covariance,
    _robot_covariance,
    robot_noise,
)
from estimator.solve.pairs import select_pairs

MIN_TURN = 0.5  # rad: a turn in place this long is checked
MAX_TURN_DRIFT = 0.02  # m: the base moves less than this during a turn in place
TURN_RATE = 0.05  # rad/s: the base turns when odometry's yaw rate is above this
JOINTS_STILL = 0.01  # rad: chain joints move less than this during a turn in place
MIN_LOOP = 1.0  # m driven before a return counts as a closed drive
CLOSE_DISTANCE = 0.05  # m: odometry back within this of an earlier pose ...
CLOSE_ANGLE = 0.1  # rad: ... and its heading within this


class VerifyFailed(SlamcalError):
    """A check failed: the calibration does not hold on this session."""

    exit_status = 1


@dataclass
class Verification:
    """What ``verify`` found; ``passed`` when every check it could make passed."""

    turns: list[dict[str, float]] = field(default_factory=list)  # per turn in place: t0, t1, angle, radius [m]
    closures: list[dict[str, float]] = field(default_factory=list)  # per closed drive: t0, t1, path, error [m]
    residual_ratio: float | None = None
    pairs: int = 0
    tolerance: dict[str, float] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def as_dict(self) -> dict[str, Any]:
        """Plain data."""
        return {"passed": self.passed, "turns": self.turns, "closures": self.closures,
                "residual_ratio": self.residual_ratio, "pairs": self.pairs, "tolerance": self.tolerance,
                "failures": self.failures}


def _horizontal_basis(samples: Samples, map_T_footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up (the floor's normal, else the footprints' mean z axis) and two horizontal unit vectors, in map."""
    if samples.floor is not None:
        up = np.median(samples.floor[:, :3], axis=0)
    else:
        up = np.mean(map_T_footprint[:, :3, 2], axis=0)
    up = up / np.linalg.norm(up)
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u1 = a - (a @ up) * up
    u1 /= np.linalg.norm(u1)
    return up, u1, np.cross(up, u1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index ranges (end exclusive) where ``mask`` holds."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def turn_circles(samples: Samples, map_T_footprint: np.ndarray) -> list[dict[str, float]]:
    """The footprint's circle during each turn in place (see the module docstring)."""
    if samples.odom_T_footprint is None or len(samples) < 10:
        return []
    odom = samples.odom_T_footprint
    t = samples.stamps
    yaw = np.unwrap(np.arctan2(odom[:, 1, 0], odom[:, 0, 0]))
    rate = np.gradient(yaw, t)
    _, u1, u2 = _horizontal_basis(samples, map_T_footprint)
    P = np.column_stack([map_T_footprint[:, :3, 3] @ u1, map_T_footprint[:, :3, 3] @ u2])
    out = []
    for a, b in _runs(np.abs(rate) > TURN_RATE):
        a = int(np.searchsorted(t, t[a] - 0.5))
        b = int(np.searchsorted(t, t[b - 1] + 0.5))
        idx = np.arange(a, b)
        turned = float(abs(yaw[idx[-1]] - yaw[idx[0]]))
        drift = float(np.max(np.linalg.norm(odom[idx, :2, 3] - odom[idx[0], :2, 3], axis=1)))
        joints_move = 0.0
        if samples.joint_positions is not None and samples.joint_positions.shape[1]:
            chain = samples.joint_positions[idx]
            joints_move = float(np.max(np.ptp(chain, axis=0)))
        if turned < MIN_TURN or drift > MAX_TURN_DRIFT or joints_move > JOINTS_STILL:
            continue
        c, s = np.cos(yaw[idx]), np.sin(yaw[idx])
        A = np.zeros((2 * len(idx), 4))
        A[0::2, 0], A[1::2, 1] = 1.0, 1.0
        A[0::2, 2], A[0::2, 3] = c, -s
        A[1::2, 2], A[1::2, 3] = s, c
        sol, *_ = np.linalg.lstsq(A, P[idx].reshape(-1), rcond=None)
        out.append({"t0": float(t[idx[0]]), "t1": float(t[idx[-1]]), "angle": turned,
                    "radius": float(np.hypot(sol[2], sol[3])), "poses": int(len(idx))})
    return out


def closures(samples: Samples, map_T_footprint: np.ndarray) -> list[dict[str, float]]:
    """The footprint's closure error of each closed drive (see the module docstring)."""
    if samples.odom_T_footprint is None or len(samples) < 10:
        return []
    odom = samples.odom_T_footprint
    t = samples.stamps
    step = np.linalg.norm(np.diff(odom[:, :2, 3], axis=0), axis=1)
    path = np.concatenate([[0.0], np.cumsum(step)])
    yaw = np.arctan2(odom[:, 1, 0], odom[:, 0, 0])
    _, u1, u2 = _horizontal_basis(samples, map_T_footprint)
    P = np.column_stack([map_T_footprint[:, :3, 3] @ u1, map_T_footprint[:, :3, 3] @ u2])
    # Standing: over half a second the base moves < 5 mm and turns < 5 mrad (odometry's noise averages out).
    uyaw = np.unwrap(yaw)
    ahead, behind = np.minimum(t + 0.25, t[-1]), np.maximum(t - 0.25, t[0])
    moved = np.hypot(np.interp(ahead, t, odom[:, 0, 3]) - np.interp(behind, t, odom[:, 0, 3]),
                     np.interp(ahead, t, odom[:, 1, 3]) - np.interp(behind, t, odom[:, 1, 3]))
    still = (moved < 0.005) & (np.abs(np.interp(ahead, t, uyaw) - np.interp(behind, t, uyaw)) < 0.005)
    out = []
    i = 0
    n = len(samples)
    while i < n:
        if not still[i]:
            i += 1
            continue
        later = np.flatnonzero(still & (path - path[i] >= MIN_LOOP)
                               & (np.linalg.norm(odom[:, :2, 3] - odom[i, :2, 3], axis=1) < CLOSE_DISTANCE)
                               & (np.abs(np.angle(np.exp(1j * (yaw - yaw[i])))) < CLOSE_ANGLE))
        later = later[later > i]
        if len(later) == 0:
            i += max(1, n // 200)
            continue
        run = later[: int(np.argmax(np.diff(np.concatenate([later, [later[-1] + 2]])) > 1)) + 1]
        j = int(run[np.argmin(np.linalg.norm(odom[run, :2, 3] - odom[i, :2, 3], axis=1))])  # nearest the start
        error = float(np.linalg.norm(P[j] - P[i]))
        odom_error = float(np.linalg.norm(odom[j, :2, 3] - odom[i, :2, 3]))
        out.append({"t0": float(t[i]), "t1": float(t[j]), "path": float(path[j] - path[i]), "error": error,
                    "odometry_error": odom_error})
        i = int(np.searchsorted(path, path[j] + 1e-9))  # the next loop starts after this one
    return out


def residual_ratio(samples: Samples, calibration: Calibration, config: Config,
                   robot: RobotModel | None = None) -> tuple[float | None, int]:
    """Median whitened hand-eye residual at the calibration's X over the chi(6) median, and the pair count.

    With ``robot`` the mount's noise is the kinematics' (``solve.calibrate.robot_noise``), as calibrate's.
    """
    pairs = select_pairs(samples, config)
    if len(pairs) == 0:
        return None, 0
    res = calibration.extra.get("residuals") or {}
    gains = (float(res.get("noise_scale_rotation") or 1.0), float(res.get("noise_scale_translation") or 1.0))
    s_dev, s_rob = _device_sigmas(config, gains)
    X = calibration.mount_T_device
    cov_X = calibration.tangent_covariance()
    undetermined = np.diag(cov_X) > 1.0
    cov_X = np.where(np.outer(undetermined, undetermined) | np.outer(undetermined, ~undetermined)
                     | np.outer(~undetermined, undetermined), 0.0, cov_X)
    robot_cov = robot_noise(samples, robot, config) if robot is not None else None
    norms = []
    for p in range(len(pairs)):
        A = poses.to_pose3(pairs.A[p])
        B = poses.to_pose3(pairs.B[p])
        H: list = []
        e = factors.handeye_error(A, B, X, X, H)
        J = H[0] + H[1]
        S_i = S_j = None
        if robot_cov is not None:
            S_i = _robot_covariance(robot_cov, pairs.i[p], s_rob, gains)
            S_j = _robot_covariance(robot_cov, pairs.j[p], s_rob, gains)
        cov = _pair_covariance(A, B, s_dev, s_rob, X, config, S_i, S_j) + J @ cov_X @ J.T
        norms.append(math.sqrt(float(e @ np.linalg.solve(cov, e))))
    return float(np.median(norms) / CHI6_MEDIAN_NORM), len(pairs)


def verify(samples: Samples, calibration: Calibration, config: Config,
           robot: RobotModel | None = None) -> Verification:
    """Every check the session allows, against ``config.verify.tolerance``."""
    if samples.footprint_T_mount is None:
        raise ConfigError("verify: the config names no robot.urdf (the footprint needs the kinematics)")
    tol = config.verify.tolerance
    X_inv = poses.inverse(calibration.mount_T_device.matrix())
    map_T_footprint = samples.map_T_device @ X_inv @ poses.inverse(samples.footprint_T_mount)
    out = Verification(tolerance={"circle_radius": tol.circle_radius, "closure": tol.closure,
                                  "residual_ratio": tol.residual_ratio})
    out.turns = turn_circles(samples, map_T_footprint)
    out.closures = closures(samples, map_T_footprint)
    out.residual_ratio, out.pairs = residual_ratio(samples, calibration, config, robot)
    for turn in out.turns:
        if turn["radius"] > tol.circle_radius:
            out.failures.append(f"turn in place at {turn['t0']:.1f}-{turn['t1']:.1f} s: the footprint circles at "
                                f"radius {turn['radius'] * 1e3:.1f} mm (tolerance {tol.circle_radius * 1e3:g} mm)")
    for loop in out.closures:
        if loop["error"] > tol.closure:
            out.failures.append(f"closed drive {loop['t0']:.1f}-{loop['t1']:.1f} s: closure error "
                                f"{loop['error'] * 1e3:.1f} mm (tolerance {tol.closure * 1e3:g} mm)")
    if out.residual_ratio is not None and out.residual_ratio > tol.residual_ratio:
        out.failures.append(f"hand-eye residuals are {out.residual_ratio:.1f} x the noise the calibration claims "
                            f"(tolerance {tol.residual_ratio:g})")
    if not out.turns and not out.closures and out.residual_ratio is None:
        raise SessionError("verify: nothing to check in this session: no turn in place, no closed drive, "
                           "no motion pair")
    return out


def format_verification(v: Verification) -> str:
    """The checks as text."""
    lines = []
    for turn in v.turns:
        lines.append(f"turn in place {turn['t0']:.1f}-{turn['t1']:.1f} s ({math.degrees(turn['angle']):.0f} deg): "
                     f"footprint circle radius {turn['radius'] * 1e3:.2f} mm")
    for loop in v.closures:
        lines.append(f"closed drive {loop['t0']:.1f}-{loop['t1']:.1f} s ({loop['path']:.2f} m): "
                     f"closure error {loop['error'] * 1e3:.2f} mm (odometry's {loop['odometry_error'] * 1e3:.1f} mm)")
    if v.residual_ratio is not None:
        lines.append(f"hand-eye residuals over the claimed noise: {v.residual_ratio:.2f} ({v.pairs} pairs)")
    if not v.turns:
        lines.append("(no turn in place in this session)")
    lines.append("PASS" if v.passed else "FAIL: " + "; ".join(v.failures))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal verify``."""
    parser.add_argument("session", type=Path, help="a session the calibration was not fitted on")
    parser.add_argument("--calibration", type=Path, required=True, help="calib.yaml to check")
    parser.add_argument("--config", "-c", type=Path, required=True, help="slamcal config (must name robot.urdf)")


def main(args: argparse.Namespace) -> int:
    """``slamcal verify SESSION --calibration calib.yaml --config C``: exit 0 pass, 1 fail."""
    config = Config.from_yaml(args.config)
    if config.robot.urdf is None:
        raise ConfigError(f"{args.config}: verify needs robot.urdf (the footprint comes from the kinematics)")
    calibration = read_calibration(args.calibration)
    if calibration.mount_frame and calibration.mount_frame != config.robot.mount_frame:
        raise ConfigError(f"{args.calibration}: mount_frame '{calibration.mount_frame}' differs from the "
                          f"config's robot.mount_frame '{config.robot.mount_frame}'")
    timing = calibration.timing
    robot = RobotModel(config.robot)
    samples = read_session(args.session, config, robot,
                           timing.time_offset if timing else None, timing.joint_latency if timing else None)
    result = verify(samples, calibration, config, robot)
    print(format_verification(result))
    if not result.passed:
        raise VerifyFailed(f"{len(result.failures)} check(s) failed")
    return 0


__all__ = ["Verification", "VerifyFailed", "closures", "format_verification", "main", "residual_ratio",
           "turn_circles", "verify"]
