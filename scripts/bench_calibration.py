"""Calibration benchmark: slamcal beside OpenCV's calibrateHandEye, and the paper's Table I.

Runs on sessions from the shipped simulator (seeds 0..runs-1):

- per session: each method's translation and rotation error against the
  truth, as a ratio to slamcal's, and its wall time;
- the paper's Table I: mean and std over the runs of the estimated X
  (x y z [m], axis-angle: angle [rad], axis rx ry rz), bi-directional
  rotation (`bidir`) against horizontal movement (`rover`), for Pepper.

OpenCV (`opencv-python-headless`, the `bench` extra) gets the same samples
as slamcal, thinned to keyframes (its solvers form motions between
consecutive poses).

Usage: python scripts/bench_calibration.py [--runs 5] [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np
import yaml

from estimator.config import Config
from estimator.core import poses
from estimator.core.kinematics import RobotModel
from estimator.io.session import read_session
from estimator.sim.simulate import simulate
from estimator.solve.calibrate import calibrate
from estimator.solve.pairs import keyframes

OPENCV_METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")


def true_extrinsic(folder: Path) -> gtsam.Pose3:
    """The simulator's true X."""
    data = yaml.safe_load((folder / "truth" / "extrinsic.yaml").read_text())
    t = np.asarray(data["translation"], dtype=float)
    q = np.asarray(data["rotation_xyzw"], dtype=float)
    return gtsam.Pose3(gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]), t)


def errors(X: gtsam.Pose3, X_true: gtsam.Pose3) -> tuple[float, float]:
    """Translation [m] and rotation [rad] error of X."""
    dt = float(np.linalg.norm(np.asarray(X.translation()) - np.asarray(X_true.translation())))
    dr = float(np.linalg.norm(gtsam.Rot3.Logmap(X_true.rotation().between(X.rotation()))))
    return dt, dr


def opencv_calibrations(samples, spacing: float = 0.5) -> dict[str, tuple[gtsam.Pose3 | None, float]]:
    """X from each OpenCV hand-eye method, with its wall time [s]."""
    import cv2

    kf = keyframes(samples.stamps, spacing)
    M = samples.odom_T_mount[kf]  # gripper in base
    T = poses.inverse(samples.map_T_device[kf])  # target (map) in camera (device)
    out: dict[str, tuple[gtsam.Pose3 | None, float]] = {}
    for name in OPENCV_METHODS:
        start = time.perf_counter()
        try:
            R, t = cv2.calibrateHandEye(
                [m[:3, :3] for m in M], [m[:3, 3] for m in M], [x[:3, :3] for x in T], [x[:3, 3] for x in T],
                method=getattr(cv2, f"CALIB_HAND_EYE_{name}"),
            )
            X = gtsam.Pose3(gtsam.Rot3(np.asarray(R)), np.asarray(t).reshape(3))
        except cv2.error:
            X = None
        out[name] = (X, time.perf_counter() - start)
    return out


def _row(X: gtsam.Pose3) -> np.ndarray:
    w = gtsam.Rot3.Logmap(X.rotation())
    angle = float(np.linalg.norm(w))
    return np.r_[X.translation(), angle, w / angle]


def table_row(pairs: list[tuple[gtsam.Pose3, gtsam.Pose3]]) -> tuple[np.ndarray, np.ndarray]:
    """Mean of x y z angle rx ry rz over runs, and the std of their errors.

    The simulator draws a new true X per seed, so the spread that compares
    with the paper's (one real X, five runs) is that of estimate - truth.
    """
    est = np.array([_row(X) for X, _ in pairs])
    err = est - np.array([_row(T) for _, T in pairs])
    return est.mean(axis=0), err.std(axis=0, ddof=1) if len(pairs) > 1 else np.zeros(7)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="seeds per scenario (the paper: five runs)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the sessions (default: a temp folder)")
    parser.add_argument("--duration", type=float, default=None, help="session length override [s]")
    args = parser.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="slamcal-bench-"))
    cases = [("pepper", "bidir"), ("rover", "bidir"), ("pepper", "rover"), ("rover", "rover")]
    ratios: dict[tuple[str, str], list[tuple[float, float]]] = {}
    times: dict[tuple[str, str], list[float]] = {}
    table: dict[str, list[tuple[gtsam.Pose3, gtsam.Pose3]]] = {"bi-directional rotation": [], "horizontal movement": []}
    print(f"{'session':<22} {'method':<11} {'t err [mm]':>11} {'r err [mrad]':>13} {'t ratio':>8} {'r ratio':>8}"
          f" {'time [s]':>9}")
    for robot, scenario in cases:
        for seed in range(args.runs):
            options = {} if args.duration is None else {"duration": args.duration}
            from estimator.sim.simulate import SimOptions

            folder = simulate(robot, scenario, seed, out / f"{robot}-{scenario}-{seed}", SimOptions(**options))
            config = Config.from_yaml(folder / "config.yaml")
            samples = read_session(folder / "session", config, RobotModel(config.robot))
            X_true = true_extrinsic(folder)
            start = time.perf_counter()
            ours = calibrate(samples, config).calibration.mount_T_device
            t_ours = time.perf_counter() - start
            e_ours = errors(ours, X_true)
            results = {"slamcal": (ours, t_ours), **opencv_calibrations(samples)}
            if robot == "pepper":
                row = "bi-directional rotation" if scenario == "bidir" else "horizontal movement"
                table[row].append((ours, X_true))
            for name, (X, seconds) in results.items():
                times.setdefault((scenario, name), []).append(seconds)
                if X is None:
                    print(f"{robot + '/' + scenario + '/' + str(seed):<22} {name:<11} {'failed':>11}")
                    continue
                e = errors(X, X_true)
                ratio = (e[0] / max(e_ours[0], 1e-12), e[1] / max(e_ours[1], 1e-12))
                ratios.setdefault((scenario, name), []).append(ratio)
                print(f"{robot + '/' + scenario + '/' + str(seed):<22} {name:<11} {e[0] * 1e3:>11.3f} "
                      f"{e[1] * 1e3:>13.4f} {ratio[0]:>8.1f} {ratio[1]:>8.1f} {seconds:>9.3f}")
    print("\nError ratio to slamcal (median over sessions of both robots; > 1 means worse than slamcal), "
          "median wall time.\nOn rover sessions (planar motion) OpenCV cannot determine tz: slamcal takes it "
          "from the floor.")
    for (scenario, name), rs in ratios.items():
        r = np.array(rs)
        print(f"  {scenario:<6} {name:<11} translation x{np.median(r[:, 0]):9.1f}"
              f"  rotation x{np.median(r[:, 1]):8.1f}  time {np.median(times[(scenario, name)]):.3f} s")
    print("\nTable I (Pepper; mean over runs, std of the error): x y z [m], angle [rad], axis rx ry rz")
    print(f"{'':<26}{'':<6}" + "".join(f"{h:>11}" for h in ("x", "y", "z", "angle", "rx", "ry", "rz")))
    for name, runs in table.items():
        if not runs:
            continue
        mean, std = table_row(runs)
        print(f"{name:<26}{'mean':<6}" + "".join(f"{v:>11.6f}" for v in mean))
        print(f"{'':<26}{'std':<6}" + "".join(f"{v:>11.6f}" for v in std))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
