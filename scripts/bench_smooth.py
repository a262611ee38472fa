"""Smoothing benchmark: throughput of ``slamcal smooth`` beside the paper's per-frame adjustment alone.

On one simulated session (Pepper, ``drift``: an hour of ordinary work at 30 Hz
by default, the strap slipping by about 2 degrees), measured in the same run:

- **smoothing** (``estimator.solve.smooth.smooth``): the batch graph over the whole
  session, then the per-frame footprints with X(t), the floor alignment and
  the covariances;
- **Eq. 5 alone**: the paper's per-frame closed-form adjustment
  (``factors.align_to_floor_batch``, pivot = device, no projection) applied to
  the uncorrected footprints ``map_T_device * X^-1 * mount_T_footprint`` (their
  prediction is timed separately and not counted).

Both start from the session already read into samples (reading it is timed
and printed apart: it is common to both). Throughput is session seconds per
wall second (best of ``--repeat`` runs); the ratio is Eq. 5's over
smoothing's (how many times cheaper the closed form alone is). The horizontal
footprint errors against the truth say what each buys. X's prior is the true
X at the start (``truth/extrinsic.yaml``, std 1 cm / 10 mrad): the drift is
the smoother's to find.

Goal: smoothing faster than 100x real time. Smoothing is what a user re-runs
on a recording after every new calibration; at 100x an hour of session takes
under 36 s and a working day of recordings (8 h) under 5 minutes, so it can be
re-run at will rather than scheduled. The ratio to Eq. 5 alone says what the
graph over the whole session costs beyond the per-frame closed form.

Usage: python scripts/bench_smooth.py [--duration 3600] [--seed 0] [--repeat 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

import factors
from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session
from estimator.sim.metrics import horizontal_errors
from estimator.sim.simulate import SimOptions, load_truth, simulate
from estimator.solve import graph as g
from estimator.solve import smooth as sm

GOAL = 100.0  # x real time: an hour of session smoothed in under 36 s (see the docstring)


def _best(fn, repeat: int) -> tuple[float, object]:
    """The shortest wall time [s] of ``repeat`` calls, and that call's result."""
    best, out = math.inf, None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        value = fn()
        seconds = time.perf_counter() - t0
        if seconds < best:
            best, out = seconds, value
    return best, out


def eq5_alone(map_T_footprint: np.ndarray, map_T_device: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The paper's Eq. 5 per frame (vectorised): rotate each footprint about the device onto the floor normal."""
    return factors.align_to_floor_batch(map_T_footprint, map_T_device, None, floor[:, :3], floor[:, 3],
                                        pivot="device", project=False)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print throughputs, their ratio and the errors."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0, help="session length [s] (default one hour)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs of each method; the best counts")
    parser.add_argument("--out", type=Path, default=None, help="folder for the session (default: a temp folder)")
    args = parser.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="slamcal-bench-smooth-"))
    folder = out / f"pepper-drift-{args.seed}-{args.duration:g}s"

    t0 = time.perf_counter()
    reused = (folder / "session").exists()
    if not reused:
        simulate("pepper", "drift", args.seed, folder, SimOptions(duration=args.duration))
    t_sim = time.perf_counter() - t0
    config = Config.from_yaml(folder / "config.yaml")
    t0 = time.perf_counter()
    samples = read_session(folder / "session", config, RobotModel(config.robot))
    t_read = time.perf_counter() - t0
    truth = load_truth(folder)
    idx = np.searchsorted(truth.stamps, samples.stamps)
    truth_T = truth.map_T_footprint[idx]
    true_floor = np.asarray(truth.scenario["floor_coef"], dtype=float)
    calibration = read_calibration(folder / "truth" / "extrinsic.yaml")
    if samples.floor is None:
        raise SystemExit("bench_smooth: the session has no /floor (Eq. 5 needs one)")
    duration = samples.duration
    print(f"session: pepper drift, seed {args.seed}, {duration:.0f} s, {len(samples)} device poses "
          f"({len(samples) / max(duration, 1e-9):.0f} Hz); {'reused' if reused else f'simulated in {t_sim:.1f} s'}, "
          f"read in {t_read:.1f} s "
          f"({duration / max(t_read, 1e-9):.0f}x real time, common to both methods)")

    t_smooth, result = _best(lambda: sm.smooth(samples, config, calibration), args.repeat)
    X = np.asarray(calibration.mount_T_device.matrix(), dtype=float)
    t_pred, predicted = _best(lambda: g.predict_footprints(samples.map_T_device, X, samples.footprint_T_mount)[0],
                              args.repeat)
    floor = np.asarray(samples.floor, dtype=float)
    t_eq5, adjusted = _best(lambda: eq5_alone(predicted, samples.map_T_device, floor), args.repeat)

    rows = [
        ("smoothing (estimator.solve.smooth)", t_smooth, result.map_T_footprint),
        ("Eq. 5 alone (align_to_floor_batch)", t_eq5, adjusted),
        ("uncorrected prediction (not counted)", t_pred, predicted),
    ]
    print(f"{'method':<38} {'wall [s]':>9} {'session-s / wall-s':>19} {'RMS [cm]':>9} {'max [cm]':>9}")
    for name, seconds, T in rows:
        err = horizontal_errors(T, truth_T, true_floor)
        print(f"{name:<38} {seconds:>9.3f} {duration / max(seconds, 1e-9):>18.0f}x "
              f"{100 * math.sqrt(float(np.mean(err**2))):>9.2f} {100 * float(err.max()):>9.2f}")
    smooth_rate = duration / max(t_smooth, 1e-9)
    eq5_rate = duration / max(t_eq5, 1e-9)
    info = result.info
    print(f"smoothing's parts: graph {info.get('build_s', 0):.2f} s, solve {info.get('solve_s', 0):.2f} s, "
          f"covariance {info.get('covariance_s', 0):.2f} s, per-frame {info.get('per_frame_s', 0):.2f} s "
          f"({info.get('keyframes', 0)} keyframes, {info.get('iterations', 0)} iterations)")
    print(f"slamcal smooth end to end (read the session + smooth): {duration / max(t_read + t_smooth, 1e-9):.0f}x "
          f"real time")
    print(f"ratio: Eq. 5 alone / smoothing throughput = {eq5_rate / smooth_rate:.1f} "
          f"(smoothing {smooth_rate:.0f}x real time; goal > {GOAL:.0f}x: {'met' if smooth_rate > GOAL else 'NOT met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
