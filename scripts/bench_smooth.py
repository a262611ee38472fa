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
and printed apart: it is common to both). Reading is measured both ways in
the same run: rosbags' decoder message by message (``batched=False``) and the
batched decoder (``io.cdrbatch``, the default), whole reads
(``io.session.read_streams``: bag, decoding, validation, ordering) and the
decoding step alone (the same payloads), with their ratios; the two reads
must give the same streams. End to end is what ``slamcal smooth`` does:
read, the timing search, alignment, smoothing. Throughput is session seconds per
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
from rosbags.highlevel import AnyReader

import factors
from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.io import cdrbatch
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session, read_streams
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


def _reading(session: Path, config: Config, repeat: int) -> list[str]:
    """Reading per message against batched, in this run: lines to print."""
    robot = RobotModel(config.robot)
    t_slow, slow = _best(lambda: read_streams(session, config, robot, batched=False), repeat)
    t_fast, fast = _best(lambda: read_streams(session, config, robot, batched=True), repeat)
    same = all(np.array_equal(getattr(slow, s).stamps, getattr(fast, s).stamps)
               for s in ("device", "joints", "odom") if getattr(slow, s) is not None)
    same = same and slow.report.counts == fast.report.counts
    wanted = {config.topics.device_pose: msgs.POSE_STAMPED, config.topics.joint_states: msgs.JOINT_STATE,
              config.topics.odom: msgs.ODOMETRY}
    payloads: dict[str, list[bytes]] = {t: [] for t in wanted}
    with AnyReader([session], default_typestore=msgs.TYPESTORE) as reader:
        conns = [c for c in reader.connections if wanted.get(c.topic) == c.msgtype]
        for conn, _, raw in reader.messages(connections=conns):
            payloads[conn.topic].append(bytes(raw))
    ts = msgs.TYPESTORE
    convert = {msgs.POSE_STAMPED: msgs.pose_from_msg, msgs.ODOMETRY: msgs.pose_from_msg,
               msgs.JOINT_STATE: msgs.joints_from_msg}

    def per_message():
        return [[convert[wanted[t]](ts.deserialize_cdr(p, wanted[t])) for p in ps] for t, ps in payloads.items()]

    def batched():
        return [cdrbatch.decode_batch(ps, wanted[t], ts.deserialize_cdr) for t, ps in payloads.items()]

    d_slow, _ = _best(per_message, repeat)
    d_fast, values = _best(batched, repeat)
    n = sum(len(ps) for ps in payloads.values())
    left = sum(v is None for vs in values for v in vs)
    return [
        f"reading: per message (rosbags) {t_slow:.2f} s, batched {t_fast:.2f} s: {t_slow / max(t_fast, 1e-9):.1f}x "
        f"faster (same streams and rejections: {'yes' if same else 'NO'})",
        f"decoding alone ({n} messages): per message {d_slow:.2f} s ({1e6 * d_slow / max(n, 1):.1f} us each), "
        f"batched {d_fast:.3f} s: {d_slow / max(d_fast, 1e-9):.1f}x faster ({left} left to rosbags)",
    ]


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
    read_rows = _reading(folder / "session", config, args.repeat)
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

    for line in read_rows:
        print(line)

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
    print(f"read the session + smooth: {duration / max(t_read + t_smooth, 1e-9):.0f}x real time")
    robot = RobotModel(config.robot)

    def end_to_end():
        timed, timing = sm.read_timed_session(folder / "session", config, robot, calibration)
        return sm.smooth(timed, config, calibration), timing

    t0 = time.perf_counter()
    timed, timing = sm.read_timed_session(folder / "session", config, robot, calibration)
    t_timed = time.perf_counter() - t0
    t_e2e, (e2e, _timing) = _best(end_to_end, 1)
    same = len(e2e.stamps) == len(result.stamps) and np.array_equal(e2e.stamps, result.stamps)
    diff = float(np.abs(e2e.map_T_footprint[:, :3, 3] - result.map_T_footprint[:, :3, 3]).max()) if same else math.nan
    print(f"slamcal smooth end to end (read, timing search, align, smooth): {t_e2e:.2f} s, "
          f"{duration / max(t_e2e, 1e-9):.0f}x real time (read + timing search + align {t_timed:.2f} s; "
          f"{timing.summary()}; vs smoothing the plain read: max |dt| {diff:.2e} m)")
    print(f"ratio: Eq. 5 alone / smoothing throughput = {eq5_rate / smooth_rate:.1f} "
          f"(smoothing {smooth_rate:.0f}x real time; goal > {GOAL:.0f}x: {'met' if smooth_rate > GOAL else 'NOT met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
