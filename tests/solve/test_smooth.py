"""Offline smoothing (estimator.solve.smooth): accuracy against the simulator's truth, the CLI, its files.

Sessions and tolerances as in test_online.py (the drift session is 180 s long).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import pytest

from estimator.core.calibration import Calibration
from estimator.core.kinematics import RobotModel
from estimator.core.samples import Samples
from estimator.errors import ConfigError, SessionError, SlamcalError
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration
from estimator.sim.metrics import horizontal_errors
from estimator.sim.simulate import load_truth
from estimator.solve import graph as g
from estimator.solve import smooth as sm
from estimator.solve.online import run_online
from tests.support.loaded import DRIFT_DURATION, Loaded


def uncorrected(s: Loaded, calibration: Calibration) -> np.ndarray:
    X = np.asarray(calibration.mount_T_device.matrix())
    pred, _ = g.predict_footprints(s.samples.map_T_device, X, s.samples.footprint_T_mount)
    return pred


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


# ------------------------------------------------------------------ acceptance


def test_swing_smoothing_and_no_adjust(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    result = sm.smooth(swing.samples, swing.config, cal)
    err = horizontal_errors(result.map_T_footprint, swing.truth_footprint, swing.floor)
    assert err.max() < 0.05, f"smoothed max horizontal error {err.max():.3f} m"
    raw = sm.smooth(swing.samples, swing.config, cal, adjust=False)
    err_raw = horizontal_errors(raw.map_T_footprint, swing.truth_footprint, swing.floor)
    assert err_raw.max() > 0.30, f"--no-adjust max horizontal error {err_raw.max():.3f} m"
    # --no-adjust is exactly the calibration's X, no graph, no alignment.
    assert np.allclose(raw.map_T_footprint, uncorrected(swing, cal), atol=1e-12)
    assert not raw.adjusted and result.adjusted
    assert np.all(np.isfinite(result.covariance_ros))


def test_drift_smoothing_beats_online(drift):
    cal = read_calibration(drift.folder / "truth" / "extrinsic.yaml")
    result = sm.smooth(drift.samples, drift.config, cal)
    err = horizontal_errors(result.map_T_footprint, drift.truth_footprint, drift.floor)
    _, T_online, _ = run_online(drift.samples, drift.config, cal)
    err_online = horizontal_errors(T_online, drift.truth_footprint, drift.floor)
    assert rms(err) < 0.01, f"smoothed RMS {rms(err):.4f} m"
    assert rms(err) < rms(err_online), f"smoothed RMS {rms(err):.4f} m, online {rms(err_online):.4f} m"
    # X(t) follows the slip over the whole session, start and end alike.
    from estimator.core import poses

    ang = np.degrees(poses.angle_between(result.mount_T_device, drift.truth_X))
    assert ang.max() < 0.3, f"smoothed X(t) off by up to {ang.max():.3f} deg"
    assert result.info["keyframes"] == pytest.approx(DRIFT_DURATION / drift.config.daemon.keyframe_interval, rel=0.05)


# ------------------------------------------------------------------ CLI and files


def _args(session: Path, config: Path, out: Path, calibration: Path | None = None, no_adjust: bool = False,
          bag: Path | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sm.add_arguments(parser)
    argv = [str(session), "--config", str(config), "--out", str(out)]
    if calibration is not None:
        argv += ["--calibration", str(calibration)]
    if no_adjust:
        argv.append("--no-adjust")
    if bag is not None:
        argv += ["--bag", str(bag)]
    return parser.parse_args(argv)


def read_tum_like_evo(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM file as evo's file_interface.read_tum_trajectory_file does.

    Space-separated rows, '#' comments, 8 columns.
    """
    with open(path) as f:
        reader = csv.reader((line for line in f if not line.startswith("#")), delimiter=" ")
        rows = [row for row in reader if row]
    if not rows or any(len(row) != 8 for row in rows):
        raise ValueError("TUM trajectory files must have 8 entries per row")
    mat = np.array(rows, dtype=float)
    stamps, xyz = mat[:, 0], mat[:, 1:4]
    quat_wxyz = np.roll(mat[:, 4:], 1, axis=1)  # evo stores w first
    return stamps, xyz, quat_wxyz


def test_cli_writes_a_tum_file_evo_reads_and_a_bag(swing, tmp_path, bag_messages):
    out = tmp_path / "traj.tum"
    bag = tmp_path / "smoothed"
    cal_path = swing.folder / "calibration_supplied.yaml"
    status = sm.main(_args(swing.folder / "session", swing.folder / "config.yaml", out, cal_path, bag=bag))
    assert status == 0
    stamps, xyz, quat = read_tum_like_evo(out)
    assert len(stamps) == len(swing.samples)
    assert np.all(np.diff(stamps) > 0)
    assert np.allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-9)
    # The CLI estimates the session's own timing (the swing's joints lag 0.15 s) before smoothing.
    calibration = read_calibration(cal_path)
    timed, timing = sm.read_timed_session(swing.folder / "session", swing.config, RobotModel(swing.config.robot),
                                          calibration)
    assert timing.joint_latency == pytest.approx(0.15, abs=1e-3)
    want = sm.smooth(timed, swing.config, calibration)
    assert np.allclose(xyz, want.map_T_footprint[:, :3, 3], atol=1e-9)
    assert np.allclose(stamps, swing.samples.stamps, atol=1e-9)
    # The bag: one footprint per pose in the map frame, X per keyframe in the mount frame.
    msgs_by_topic = bag_messages(bag)
    fp = msgs_by_topic[sm.FOOTPRINT_TOPIC]
    calib = msgs_by_topic[sm.CALIBRATION_TOPIC]
    assert len(fp) == len(swing.samples) and len(calib) == len(want.keyframe_stamps)
    assert {m.header.frame_id for _, m in fp} == {swing.samples.map_frame}
    assert {m.header.frame_id for _, m in calib} == {swing.samples.mount_frame}
    first = msgs.pose_from_msg(fp[0][1])
    assert np.allclose(first.translation, want.map_T_footprint[0, :3, 3], atol=1e-9)
    cov = np.asarray(fp[0][1].pose.covariance).reshape(6, 6)
    assert np.allclose(cov, want.covariance_ros[0]) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_cli_no_adjust_and_bad_input(swing, tmp_path):
    out = tmp_path / "raw.tum"
    cal_path = swing.folder / "calibration_supplied.yaml"
    assert sm.main(_args(swing.folder / "session", swing.folder / "config.yaml", out, cal_path, no_adjust=True)) == 0
    _, xyz, _ = read_tum_like_evo(out)
    assert np.allclose(xyz, uncorrected(swing, read_calibration(cal_path))[:, :3, 3], atol=1e-9)
    # Bad input: a SlamcalError (exit status 2 in the CLI), nothing written.
    missing = tmp_path / "nope.tum"
    with pytest.raises(ConfigError, match="calibration file not found"):
        sm.main(_args(swing.folder / "session", swing.folder / "config.yaml", missing, tmp_path / "none.yaml"))
    with pytest.raises(SlamcalError, match="session not found"):
        sm.main(_args(tmp_path / "no_session", swing.folder / "config.yaml", missing, cal_path))
    existing = tmp_path / "exists"
    existing.mkdir()
    with pytest.raises(ConfigError, match="exists already"):
        sm.main(_args(swing.folder / "session", swing.folder / "config.yaml", missing, cal_path, bag=existing))
    assert not missing.exists()
    other = tmp_path / "other_frame.yaml"
    other.write_text(cal_path.read_text().replace("mount_frame: Head", "mount_frame: Torso"))
    with pytest.raises(ConfigError, match="mount_frame"):
        sm.main(_args(swing.folder / "session", swing.folder / "config.yaml", missing, other))
    s = swing.samples
    with pytest.raises(SessionError, match="kinematics"):
        sm.smooth(Samples(s.stamps, s.map_T_device, s.odom_T_mount), swing.config, None)


def test_cli_writes_the_device_stamps_to_the_nanosecond(simulated, tmp_path, bag_messages):
    # Epoch-sized stamps (1.7e9 s): float seconds are about 240 ns coarse there, the files must not be.
    folder = simulated("pepper", "bidir", 1, duration=12.0, start=1.7e9)
    out, bag = tmp_path / "traj.tum", tmp_path / "smoothed"
    assert sm.main(_args(folder / "session", folder / "config.yaml", out, None, no_adjust=True, bag=bag)) == 0
    device = [m.header.stamp for _, m in bag_messages(folder)["/device/pose"]]
    lines = [line.split()[0] for line in out.read_text().splitlines() if not line.startswith("#")]
    assert lines == [f"{t.sec}.{t.nanosec:09d}" for t in device]
    assert any(round((t.sec + t.nanosec * 1e-9) * 1e9) != t.sec * 10**9 + t.nanosec for t in device)
    written = [m.header.stamp for _, m in bag_messages(bag)[sm.FOOTPRINT_TOPIC]]
    assert [(t.sec, t.nanosec) for t in written] == [(t.sec, t.nanosec) for t in device]


# ------------------------------------------------------------------ pieces


def test_smooth_floor_averages_noisy_planes_and_keeps_a_constant_one():
    stamps = np.arange(0.0, 100.0, 0.1)
    constant = np.tile([0.0, 1.0, 0.0, -1.5], (len(stamps), 1))
    assert np.array_equal(sm.smooth_floor(stamps, constant), constant)
    rng = np.random.default_rng(0)
    noisy = constant.copy()
    noisy[:, [0, 2]] += rng.normal(0, 1e-3, (len(stamps), 2))
    noisy[:, :3] /= np.linalg.norm(noisy[:, :3], axis=1, keepdims=True)
    out = sm.smooth_floor(stamps, noisy)
    assert np.allclose(np.linalg.norm(out[:, :3], axis=1), 1.0)
    tilt_in = np.linalg.norm(noisy[:, [0, 2]], axis=1).mean()
    tilt_out = np.linalg.norm(out[:, [0, 2]], axis=1).mean()
    assert tilt_out < tilt_in / 5
    assert sm.smooth_floor(stamps, None) is None


def test_gauss_newton_matches_levenberg_marquardt(swing):
    """The hand-rolled loop reaches GTSAM's own optimum on the smoothing graph."""
    import gtsam

    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    noise = g.GraphNoise.from_config(swing.config)
    _, kfs = sm._keyframes(swing.samples, swing.samples.floor, swing.config.daemon.keyframe_interval)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(g.pose_prior(g.x_key(0), cal.mount_T_device, g.prior_covariance(cal)))
    for k, kf in enumerate(kfs):
        prev = kfs[k - 1] if k else None
        graph.push_back(g.keyframe_factors(g.x_key(k - 1) if k else None, g.x_key(k), prev, kf,
                                           cal.mount_T_device, noise))
        values.insert(g.x_key(k), cal.mount_T_device)
    ours, _, e0, e1 = sm.gauss_newton(graph, values)
    lm = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    assert e1 < e0 and e1 == pytest.approx(graph.error(lm), rel=1e-4)
    for k in range(len(kfs)):
        d = gtsam.Pose3.Logmap(ours.atPose3(g.x_key(k)).between(lm.atPose3(g.x_key(k))))
        assert np.abs(d).max() < 1e-4


def test_swing_smoothing_with_the_estimated_joint_latency(swing):
    """With the latency found on the session itself, smoothing's max error < 2 cm."""
    calibration = read_calibration(swing.folder / "calibration_supplied.yaml")
    timed, timing = sm.read_timed_session(swing.folder / "session", swing.config, RobotModel(swing.config.robot),
                                          calibration)
    assert timing.joint_latency == pytest.approx(0.15, abs=1e-3)
    result = sm.smooth(timed, swing.config, calibration)
    truth = load_truth(swing.folder)
    idx = np.searchsorted(truth.stamps, timed.stamps)
    error = horizontal_errors(result.map_T_footprint, truth.map_T_footprint[idx],
                                np.asarray(truth.scenario["floor_coef"]))
    assert error.max() < 0.02, error.max()
