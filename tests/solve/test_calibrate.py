"""Offline calibration on simulated sessions: accuracy, observability, honest uncertainty, no guess.

Bounds are the issue's: bidir < 1 mm and < 3e-4 rad (the paper's std: 2 mm,
4e-4 rad); rover with floor < 3 mm and < 1e-3 rad. The simulated noise is
1 mm / 0.5 mrad per device pose at 30 Hz and 0.5 mrad per encoder reading:
over ~1200 poses the expected errors are a few 1e-4 m and 1e-4 rad, so the
bounds hold with margin without being loose by orders of magnitude.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from estimator.cli import main as cli_main
from estimator.config import Config, ExtrinsicGuess
from estimator.core.calibration import PARAMETERS
from estimator.core.kinematics import RobotModel
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session
from estimator.sim.simulate import load_truth
from estimator.solve.calibrate import calibrate, static_stretches
from estimator.solve.pairs import select_pairs


def _load(folder: Path, guess: str = "config") -> tuple:
    config = Config.from_yaml(folder / "config.yaml")
    truth = load_truth(folder)
    if guess == "none":
        config = dataclasses.replace(config, extrinsic_guess=None)
    elif guess == "30deg":
        X = gtsam.Pose3(truth.extrinsic).compose(
            gtsam.Pose3(gtsam.Rot3.Rodrigues(np.array([1.0, 1.0, 0.0]) / math.sqrt(2) * math.radians(30)),
                        np.array([0.03, -0.02, 0.02])))
        q = X.rotation().toQuaternion()
        config = dataclasses.replace(config, extrinsic_guess=ExtrinsicGuess(
            tuple(X.translation()), (q.x(), q.y(), q.z(), q.w())))
    samples = read_session(folder / "session", config, RobotModel(config.robot))
    return config, samples, truth


def _errors(X: gtsam.Pose3, X_true: np.ndarray) -> np.ndarray:
    """tx..rz errors in mount axes [m, rad]."""
    dt = np.asarray(X.translation()) - X_true[:3, 3]
    dr = gtsam.Rot3.Logmap(gtsam.Rot3(X.rotation().matrix() @ X_true[:3, :3].T))
    return np.r_[dt, dr]


@pytest.mark.parametrize("robot", ["pepper", "rover"])
def test_bidir_is_accurate(simulated, robot: str) -> None:
    config, samples, truth = _load(simulated(robot, "bidir", 1))
    result = calibrate(samples, config)
    err = _errors(result.calibration.mount_T_device, truth.extrinsic)
    assert np.linalg.norm(err[:3]) < 1e-3
    assert np.linalg.norm(err[3:]) < 3e-4
    assert set(result.calibration.observability.values()) == {"motion"}
    summary = result.pairs.summary()
    assert summary["horizontal_rotation"]["count"] > 20 and summary["vertical_rotation"]["count"] > 20


@pytest.mark.parametrize("robot", ["pepper", "rover"])
def test_rover_with_floor_determines_all_six(simulated, robot: str) -> None:
    config, samples, truth = _load(simulated(robot, "rover", 2), guess="none")
    result = calibrate(samples, config)
    cal = result.calibration
    err = _errors(cal.mount_T_device, truth.extrinsic)
    assert np.linalg.norm(err[:3]) < 3e-3
    assert np.linalg.norm(err[3:]) < 1e-3
    assert cal.observability["tz"] == "floor"
    assert not cal.undetermined
    assert result.pairs.summary()["forward_translation"]["count"] > 10


def test_rover_without_floor_exits_3_and_names_tz(simulated, tmp_path: Path, capsys) -> None:
    folder = simulated("rover", "rover-nofloor", 2)
    config_path = tmp_path / "config.yaml"
    text = (folder / "config.yaml").read_text()
    # No guess either: nothing but motion, so tz must come out undetermined.
    without_guess = text.split("extrinsic_guess:")[0]
    config_path.write_text(without_guess.replace("urdf: robot.urdf", f"urdf: {folder / 'robot.urdf'}"))
    out = tmp_path / "calib.yaml"
    status = cli_main(["calibrate", str(folder / "session"), "--config", str(config_path), "--out", str(out)])
    assert status == 3
    message = capsys.readouterr().err
    assert "tz: not determined" in message and "floor" in message
    cal = read_calibration(out)
    assert cal.observability["tz"] == "unobservable"
    truth = load_truth(folder)
    err = _errors(cal.mount_T_device, truth.extrinsic)
    determined = [k for k, p in enumerate(PARAMETERS) if cal.observability[p] != "unobservable"]
    assert determined == [0, 1, 3, 4, 5]
    # Every determined parameter within the rover bounds.
    assert np.all(np.abs(err[[0, 1]]) < 3e-3) and np.all(np.abs(err[[3, 4, 5]]) < 1e-3)


@pytest.mark.slow
def test_uncertainty_is_honest_over_20_seeds(simulated) -> None:
    errs, stds = [], []
    for seed in range(20):
        config, samples, truth = _load(simulated("pepper", "bidir", 100 + seed), guess="none")
        cal = calibrate(samples, config).calibration
        errs.append(_errors(cal.mount_T_device, truth.extrinsic))
        stds.append([cal.std[p] for p in PARAMETERS])
    errs_a, stds_a = np.array(errs), np.array(stds)
    within = np.mean(np.abs(errs_a) <= 3.0 * stds_a, axis=0)
    assert np.all(within >= 0.95), dict(zip(PARAMETERS, within))
    spread = np.sqrt(np.mean(errs_a**2, axis=0))
    assert np.all(np.mean(stds_a, axis=0) <= 3.0 * spread), dict(zip(PARAMETERS, np.mean(stds_a, 0) / spread))


@pytest.mark.parametrize("scenario", ["bidir", "rover"])
def test_no_guess_needed(simulated, scenario: str) -> None:
    folder = simulated("pepper", scenario, 3)
    results = []
    for guess in ("none", "30deg"):
        config, samples, truth = _load(folder, guess=guess)
        cal = calibrate(samples, config).calibration
        results.append(_errors(cal.mount_T_device, truth.extrinsic))
    bound_t, bound_r = (1e-3, 3e-4) if scenario == "bidir" else (3e-3, 1e-3)
    for err in results:
        assert np.linalg.norm(err[:3]) < bound_t and np.linalg.norm(err[3:]) < bound_r
    # Same answer: the guess only weighs as a broad prior (20 cm, 0.05 rad) against millimetre data.
    assert np.max(np.abs(results[0] - results[1])) < 1e-4


def test_calibrate_cli_writes_contract_file(simulated, tmp_path: Path) -> None:
    folder = simulated("pepper", "bidir", 1)
    out = tmp_path / "calib.yaml"
    assert cli_main(["calibrate", str(folder / "session"), "--config", str(folder / "config.yaml"),
                     "--out", str(out)]) == 0
    import yaml

    data = yaml.safe_load(out.read_text())
    assert data["mount_frame"] == "Head"
    assert len(data["translation"]) == 3 and len(data["rotation_xyzw"]) == 4
    assert set(data["std"]) == set(PARAMETERS) and set(data["observability"]) == set(PARAMETERS)
    assert all(0 < v < 1e-3 for v in data["std"].values())
    assert data["motions"]["horizontal_rotation"]["count"] > 0


def test_too_little_motion_is_a_clear_error(simulated, tmp_path: Path, capsys) -> None:
    folder = simulated("pepper", "bidir", 1)
    config, samples, _ = _load(folder)
    still = samples.select(samples.stamps < samples.stamps[0] + 2.5)  # the robot stands still first
    from estimator.errors import CalibrationError

    with pytest.raises(CalibrationError, match="informative motion pairs"):
        calibrate(still, config)


def test_a_gap_costs_its_samples_and_nothing_more(simulated) -> None:
    """A gap keeps the device's map: one Y across it, pairs across it; only a relocalization splits.

    A second of Pepper bidir is dropped from the middle of a head sweep and
    the segments split there, as the session reader does at a gap. The
    calibration must be the very one of the same samples without the split.
    Splitting the map there too (what a relocalization would need) frees a
    second Y and loses what the samples on either side of the gap tell
    together: a larger std on tz, the parameter the head pitch determines.
    """
    config, samples, _ = _load(simulated("pepper", "bidir", 1))
    t_gap = samples.stamps[0] + 0.62 * samples.duration
    kept = samples.select(np.abs(samples.stamps - t_gap - 0.5) > 0.5)
    after = (kept.stamps > t_gap).astype(int)
    gap = dataclasses.replace(kept, segment=after, map_segment=np.zeros(len(kept), dtype=int))
    whole = dataclasses.replace(kept, segment=np.zeros(len(kept), dtype=int),
                                map_segment=np.zeros(len(kept), dtype=int))
    split = dataclasses.replace(kept, segment=after, map_segment=after)

    stretches = static_stretches(gap, config.calibration.min_rotation)
    assert stretches.count == 1 and len(stretches.samples) == len(gap)  # one Y, a world factor per sample
    pairs = select_pairs(gap, config)
    assert np.any(after[pairs.i] != after[pairs.j])  # pairs across the gap

    X_gap = calibrate(gap, config).calibration
    X_whole = calibrate(whole, config).calibration
    X_split = calibrate(split, config).calibration
    np.testing.assert_allclose(X_gap.mount_T_device.matrix(), X_whole.mount_T_device.matrix(), atol=1e-12)
    assert X_split.std["tz"] > 1.01 * X_gap.std["tz"]  # 1.023x at seeds 0, 1 and 3
