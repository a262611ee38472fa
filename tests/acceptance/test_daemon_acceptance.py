"""The daemon end to end: simulated sessions replayed over real Zenoh into the daemon.

The daemon runs the online estimator (fixed-lag iSAM2) in-process, listening
on a free loopback port; the sessions are replayed faster than real time by
``wire.replay.replay``; the footprints are collected by a subscriber peer.
"""

from __future__ import annotations

import math
import signal
import subprocess
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml

from estimator.config import Config
from estimator.core import poses
from estimator.core.kinematics import RobotModel
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session
from estimator.sim.simulate import load_truth
from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_estimator
from estimator.wire.zenoh_io import free_port
from tests.support.daemon import RawClient, running_daemon, sim_config, split_session, write_config
from tests.support.loaded import truth_errors
from tests.support.processes import start_run, wait_listening


def _replay_into_daemon(folder: Path, config: Config, calibration_path: Path, tmp_path: Path, rate: float):
    """Replay DIR/session into an online daemon; (stamps, map_T_footprint) of every answer, and the last status."""
    calibration = read_calibration(calibration_path)
    estimator = make_estimator("online", config, calibration)
    with running_daemon(config, tmp_path, estimator=estimator) as (endpoint, keys, _):
        client = RawClient(endpoint, keys)
        try:
            result = zt.replay(folder / "session", keys, rate, client.session, wait_subscribers=5.0)
            answers = [client.footprint(timeout=10.0)[1] for _ in range(result.counts["device/pose"])]
            status = client.status_where(lambda s: s["outputs"].get("footprint/pose", 0) >= len(answers))
        finally:
            client.close()
    stamps = np.array([msgs.seconds_of(a.header.stamp) for a in answers])
    values = [msgs.pose_from_msg(a) for a in answers]
    T = poses.from_tq(np.array([v.translation for v in values]), np.array([v.quat_xyzw for v in values]))
    return stamps, T, status


def test_swing_through_the_daemon_with_a_wrong_calibration(simulated, tmp_path: Path) -> None:
    folder = simulated("pepper", "swing", 0)
    config = sim_config(folder)
    stamps, T, status = _replay_into_daemon(folder, config, folder / "calibration_supplied.yaml", tmp_path, rate=4.0)
    error = truth_errors(folder, stamps, T)
    # The uncorrected footprint on the same session, from the same wrong calibration.
    samples = read_session(folder / "session", config, RobotModel(config.robot))
    X = read_calibration(folder / "calibration_supplied.yaml").mount_T_device.matrix()
    uncorrected = samples.map_T_device @ poses.inverse(X)[None] @ poses.inverse(samples.footprint_T_mount)
    raw = truth_errors(folder, samples.stamps, uncorrected)
    assert len(stamps) == len(load_truth(folder).stamps)
    assert raw.max() > 0.30, raw.max()
    assert error.max() < 0.10, error.max()
    assert status["solver_failures"] == 0
    # The daemon's 3 cm bound on the lagging swing is asserted where the daemon
    # holds each pose back for the joints of its corrected time (daemon.hold_back, 5.7 mm there:
    # tests/timing/test_online_timing.py). Answering at once, as here, the latest joints stand in: 2.4 cm
    # on a quiet machine, more when joint states reach the worker late under load.
    print(f"\nswing daemon max {100 * error.max():.2f} cm at {stamps[int(np.argmax(error))]:.2f} s, "
          f"RMS {100 * math.sqrt(np.mean(error**2)):.2f} cm")


@pytest.mark.slow
def test_drift_through_the_daemon_tracks_the_strap(simulated, tmp_path: Path) -> None:
    folder = simulated("pepper", "drift", 0)  # ten minutes
    config = sim_config(folder)
    stamps, T, status = _replay_into_daemon(folder, config, folder / "truth" / "extrinsic.yaml", tmp_path, rate=10.0)
    error = truth_errors(folder, stamps, T)
    assert math.sqrt(np.mean(error**2)) < 0.02
    # The published calibration at the end against the true, drifted X.
    truth = load_truth(folder)
    X_end = np.eye(4)
    X_end[:3, 3] = status["calibration"]["translation"]
    q = status["calibration"]["rotation_xyzw"]
    X_end[:3, :3] = gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]).matrix()
    angle = poses.angle_between(X_end, truth.mount_T_device[-1])
    drifted = poses.angle_between(truth.mount_T_device[0], truth.mount_T_device[-1])
    assert drifted > math.radians(1.0)  # the strap really slipped
    assert angle < math.radians(0.3), math.degrees(angle)


def _connect(proc: subprocess.Popen, port: int, keys: zio.Keys) -> RawClient:
    wait_listening(proc, port, timeout=30.0)
    return RawClient(f"tcp/127.0.0.1:{port}", keys)


def test_sigterm_and_restart_resume_as_accurate(simulated, tmp_path: Path) -> None:
    folder = simulated("pepper", "drift", 1, duration=120.0)
    config = sim_config(folder)
    config_path = write_config(tmp_path / "config.yaml", folder)
    truth = load_truth(folder)
    first, second = split_session(folder / "session", float(truth.stamps[0] + 60.0), tmp_path)
    state_file = tmp_path / "state.yaml"
    keys = zio.Keys(config.daemon.prefix)
    errors = []
    for part in (first, second):
        port = free_port()
        proc = start_run(config_path, folder / "truth" / "extrinsic.yaml", port, state_file, tmp_path)
        try:
            client = _connect(proc, port, keys)
            try:
                result = zt.replay(part, keys, 10.0, client.session, wait_subscribers=5.0)
                answers = [client.footprint(timeout=10.0)[1] for _ in range(result.counts["device/pose"])]
            finally:
                client.close()
            proc.send_signal(signal.SIGTERM)
            _, stderr = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 0, stderr
        stamps = np.array([msgs.seconds_of(a.header.stamp) for a in answers])
        values = [msgs.pose_from_msg(a) for a in answers]
        T = poses.from_tq(np.array([v.translation for v in values]), np.array([v.quat_xyzw for v in values]))
        errors.append(truth_errors(folder, stamps, T))
    assert yaml.safe_load(state_file.read_text())["state"]
    # The first 10 s after the restart are as accurate as the last 10 s before the kill
    # (both well inside the drift session's 2 cm; "as accurate": within 1.5x or 5 mm).
    before = math.sqrt(np.mean(errors[0][-300:] ** 2))
    after = math.sqrt(np.mean(errors[1][:300] ** 2))
    assert after < max(1.5 * before, before + 0.005), (before, after)


def test_the_daemon_puts_robot_stamps_on_the_device_clock(simulated, tmp_path: Path) -> None:
    """With calib.yaml's time_offset the daemon's footprints are right on unsynchronised clocks."""
    from estimator.io.calibfile import write_calibration
    from estimator.solve.calibrate import calibrate_session

    folder = simulated("rover", "rover", 4, clock_offset=-35.0)
    config = sim_config(folder)
    result = calibrate_session(folder / "session", config, RobotModel(config.robot))
    assert result.calibration.extra["time_offset"] == pytest.approx(35.0, abs=2e-3)
    calib = write_calibration(result.calibration, tmp_path / "calib.yaml")
    stamps, T, status = _replay_into_daemon(folder, config, calib, tmp_path, rate=10.0)
    assert status["health"]["time_offset_s"] == pytest.approx(35.0, abs=2e-3)
    error = truth_errors(folder, stamps, T)
    assert np.median(error) < 0.01, np.median(error)
