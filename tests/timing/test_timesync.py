"""Clock offset and joint-state latency (estimator/timing/), on synthetic, simulated and real data.

Signs: calib.yaml's ``time_offset`` is device minus robot clock; the
simulator's ``clock_offset`` is robot minus device, so ``time_offset =
-clock_offset``. ``joint_latency`` is the simulator's ``lag``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from estimator.config import Config, TimeConfig
from estimator.core import poses
from estimator.core.poses import quat_angle, quat_conj, quat_exp, quat_log, quat_mul
from estimator.errors import SessionError
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session, read_streams
from estimator.io.trajectories import import_trajectories
from estimator.sim.simulate import load_truth
from estimator.solve.calibrate import calibrate_session
from estimator.timing.offline import Timing, apply_calibration_timing, estimate_timing, timing_from_calibration
from estimator.timing.search import estimate_time_offset, refine_time_offset, refine_timing
from tests.support.paths import REAL_DATA

REAL = REAL_DATA  # shared/data/real beside the checkout
ETH = REAL / "ethz_handeye_2017"


def _errors(X: gtsam.Pose3, X_true: np.ndarray) -> tuple[float, float]:
    """|translation error| [m], |rotation error| [rad]."""
    dt = np.asarray(X.translation()) - X_true[:3, 3]
    dr = gtsam.Rot3.Logmap(gtsam.Rot3(X.rotation().matrix() @ X_true[:3, :3].T))
    return float(np.linalg.norm(dt)), float(np.linalg.norm(dr))


def _smooth_rotations(t: np.ndarray, seed: int) -> np.ndarray:
    """A random, smoothly turning orientation (quaternions xyzw) at times t [s]: sums of slow sines."""
    rng = np.random.default_rng(seed)
    rv = np.zeros((len(t), 3))
    for _ in range(6):
        f = rng.uniform(0.05, 0.6)
        rv += rng.normal(0, 0.4, 3) * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, 3))
    return Rotation.from_rotvec(rv).as_quat()


# --- pieces -----------------------------------------------------------------------------------------


def test_quaternion_helpers_match_scipy():
    a = Rotation.random(200, random_state=1)
    b = Rotation.random(200, random_state=2)
    np.testing.assert_allclose(Rotation.from_quat(quat_mul(a.as_quat(), b.as_quat())).as_matrix(),
                               (a * b).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(quat_conj(a.as_quat())).as_matrix(), a.inv().as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_log(a.as_quat()), a.as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(quat_exp(a.as_rotvec())).as_matrix(), a.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_angle(a.as_quat()), a.magnitude(), atol=1e-12)
    np.testing.assert_allclose(quat_log(quat_exp(np.array([[1e-13, 0.0, -2e-13]]))), [[1e-13, 0.0, -2e-13]], atol=1e-20)


@pytest.mark.parametrize("offset", [7000.0, -4458.26, 0.731])
def test_offset_found_without_a_guess_over_two_hours(offset):
    """Two rigidly attached bodies on clocks up to 2 h apart: the offset to well under 2 ms."""
    rng = np.random.default_rng(3)
    true_t = np.arange(0.0, 60.0, 1 / 30)
    robot_t = np.arange(-5.0, 65.0, 1 / 100) + 0.0037  # its own rate and phase
    X = Rotation.from_rotvec([0.3, -1.2, 2.0])
    q_robot = _smooth_rotations(robot_t, 7)
    mount = Rotation.from_quat(_smooth_rotations(true_t, 7))
    device = Rotation.from_rotvec(rng.normal(0, 0.0005, (len(true_t), 3)))  # 0.5 mrad noise
    q_device = (Rotation.from_rotvec([0.1, 0.2, 0.3]) * mount * X * device).as_quat()  # map frame rotated
    # device stamp = true time + 1000; robot stamp = true time + 1000 - offset (offset = device - robot).
    est = estimate_time_offset(true_t + 1000.0, q_device, robot_t + 1000.0 - offset, q_robot)
    assert est.accepted, est.reason
    assert abs(est.time_offset - offset) < 0.5e-3
    assert est.std is not None and est.std < 1e-3
    assert est.correlation > 0.9


def test_local_refinement_for_a_window_of_recent_data():
    """What the daemon calls on its buffers: from a nearby offset to the true one, and two streams apart."""
    true_t = np.arange(0.0, 30.0, 1 / 30)
    robot_t = np.arange(-2.0, 32.0, 1 / 100)
    X = Rotation.from_rotvec([0.3, -1.2, 2.0])
    base = Rotation.from_quat(_smooth_rotations(robot_t, 4))
    head = Rotation.from_quat(_smooth_rotations(robot_t, 5))
    offset, latency = 0.8, 0.12
    # device time = odom stamp + offset = joint stamp + offset - latency.
    mount = (Rotation.from_quat(_smooth_rotations(true_t, 4)) * Rotation.from_quat(_smooth_rotations(true_t, 5)))
    q_device = (mount * X).as_quat()
    t, std, median = refine_time_offset(true_t, q_device, robot_t - offset,
                                        (base * head).as_quat(), offset + 0.05)
    assert abs(t - offset) < 1e-3 and std is not None and median < 1e-3
    shifts, cov, _ = refine_timing(true_t, q_device, [(robot_t - offset, base.as_quat()),
                                                       (robot_t - offset + latency, head.as_quat())],
                                   [offset + 0.03, offset - latency - 0.03], separate=True)
    assert abs(shifts[0] - offset) < 1e-3 and abs(shifts[0] - shifts[1] - latency) < 1e-3
    assert cov is not None and cov.shape == (2, 2)


def test_weak_evidence_keeps_the_configured_offset():
    t = np.arange(0.0, 40.0, 1 / 30)
    # Unrelated motions: no correlation, nothing changed.
    est = estimate_time_offset(t, _smooth_rotations(t, 1), t + 3.0, _smooth_rotations(t, 2),
                               TimeConfig(offset=0.25))
    assert not est.accepted and est.time_offset == 0.25
    assert est.reason
    # A device that never turns: nothing to time.
    still = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1))
    est = estimate_time_offset(t, still, t, _smooth_rotations(t, 2))
    assert not est.accepted and est.time_offset == 0.0
    assert "rotation" in est.reason


def test_timing_keys_in_calib_yaml_and_back():
    timing = Timing(time_offset=-0.43, time_offset_std=0.004, joint_latency=0.15, joint_latency_std=0.001,
                    time_offset_source="motion", joint_latency_source="motion", details={"correlation": 0.95})
    extra = timing.as_extra()
    assert extra["time_offset"] == -0.43 and extra["time_offset_std"] == 0.004
    assert extra["joint_latency"] == 0.15 and extra["joint_latency_std"] == 0.001
    assert extra["time_sync"]["time_offset_source"] == "motion"
    back = timing_from_calibration(extra)
    assert (back.time_offset, back.joint_latency) == (-0.43, 0.15)
    assert "device - robot" in timing.summary()
    # Two plain trajectories have no joints: no latency key.
    assert "joint_latency" not in Timing(1.0, 0.001, joint_latency_source="none").as_extra()
    assert timing_from_calibration({}).time_offset == 0.0


# --- alignment --------------------------------------------------------------------------------------


def test_align_puts_robot_streams_on_the_device_clock(simulated):
    """Exact session, clocks 2 s apart, joints lagging 0.1 s: aligned by the truth, the footprint is exact."""
    out = simulated("pepper", "bidir", 0, duration=12.0, noise=False, joint_rate=300, joint_phase=0,
                    clock_offset=2.0, lag=0.1)
    config = Config.from_yaml(out / "config.yaml")
    truth = load_truth(out)
    X = truth.extrinsic
    samples = read_session(out / "session", config, time_offset=-2.0, joint_latency=0.1)
    assert len(samples) == len(truth.stamps)
    np.testing.assert_array_equal(samples.stamps, truth.stamps)
    footprint = samples.map_T_device @ poses.inverse(X) @ poses.inverse(samples.footprint_T_mount)
    assert np.abs(footprint - truth.map_T_footprint).max() < 1e-9
    naive = read_session(out / "session", config)
    wrong = naive.map_T_device @ poses.inverse(X) @ poses.inverse(naive.footprint_T_mount)
    assert np.abs(wrong[:, :3, 3] - truth.map_T_footprint[:, :3, 3]).max() > 0.05
    # The same through the config's time section, and through a calibration file.
    cfg = dataclasses.replace(config, time=TimeConfig(offset=-2.0, joint_latency=0.1))
    np.testing.assert_array_equal(read_session(out / "session", cfg).footprint_T_mount, samples.footprint_T_mount)
    via = apply_calibration_timing(out / "session", config, {"time_offset": -2.0, "joint_latency": 0.1})
    np.testing.assert_array_equal(via.footprint_T_mount, samples.footprint_T_mount)
    # Estimated from the data, noise-free: the joint stream's shift to microseconds.
    timing = estimate_timing(read_streams(out / "session", config), config)
    assert abs(timing.time_offset - timing.joint_latency - (-2.1)) < 1e-5


def test_unsynchronised_streams_that_never_overlap_say_so(tmp_path):
    folder = ETH / "tango_triplet_easy"
    session = import_trajectories(folder / "CALIGULA_2017-04-06-18-21-33.csv", folder / "MARS_2017-04-06-18-23-37.csv",
                                  "csv", tmp_path)
    with pytest.raises(SessionError, match="clocks offset"):
        read_session(session, Config.from_yaml(tmp_path / "config.yaml"))


def test_import_can_write_the_mount_on_the_device_clock(tmp_path, capsys):
    from estimator import cli

    folder = ETH / "tango_triplet_easy"
    mount, device = folder / "CALIGULA_2017-04-06-18-21-33.csv", folder / "MARS_2017-04-06-18-23-37.csv"
    assert cli.main(["import", "--mount", str(mount), "--device", str(device), "--out", str(tmp_path / "a"),
                     "--time-offset", "auto"]) == 0
    assert "time offset (device - mount clock): +126.83" in capsys.readouterr().out
    config = Config.from_yaml(tmp_path / "a" / "config.yaml")
    samples = read_session(tmp_path / "a" / "session", config)  # now synchronised
    assert len(samples) > 2000
    assert cli.main(["import", "--mount", str(mount), "--device", str(device), "--out", str(tmp_path / "b"),
                     "--time-offset", "soon"]) == 2


# --- simulated acceptance ---------------------------------------------------------------------------


def _calibrated(out: Path):
    """A simulated session folder and calibrate_session's result on it."""
    return out, calibrate_session(out / "session", Config.from_yaml(out / "config.yaml"))


def _errors_beside(out: Path, result, synced) -> tuple[float, float, float, float]:
    """(translation, rotation) errors of a result and of the synchronised session's, against their truths."""
    sync_out, sync = synced
    return (*_errors(result.calibration.mount_T_device, load_truth(out).extrinsic),
            *_errors(sync.calibration.mount_T_device, load_truth(sync_out).extrinsic))


@pytest.fixture(scope="module")
def synced_rover(simulated):
    return _calibrated(simulated("rover", "rover", 2))


@pytest.mark.parametrize("clock_offset", [0.2, 2.0, -35.0])
def test_rover_offset_recovered_and_calibration_as_good_as_synchronised(simulated, synced_rover, clock_offset):
    """The base turns: the motion fixes the offset (no hint used); same seed, same noise as the synced run."""
    out, result = _calibrated(simulated("rover", "rover", 2, clock_offset=clock_offset))
    timing = result.timing
    assert timing.time_offset_source == "motion"
    assert abs(timing.time_offset - (-clock_offset)) < 2e-3
    assert timing.time_offset_std is not None and timing.time_offset_std < 2e-3
    e_t, e_r, s_t, s_r = _errors_beside(out, result, synced_rover)
    assert abs(synced_rover[1].timing.time_offset) < 2e-3  # the synchronised session is found synchronised
    assert e_t <= 1.2 * s_t and e_r <= 1.2 * s_r


@pytest.fixture(scope="module")
def synced_bidir(simulated):
    return _calibrated(simulated("pepper", "bidir", 1))


@pytest.mark.parametrize("clock_offset", [0.2, 2.0, -35.0])
def test_head_only_offset_recovered_and_calibration_as_good_as_synchronised(simulated, synced_bidir, clock_offset):
    """Head motion only: the motion fixes the joint stream's shift; the bag's receive times split it."""
    out = simulated("pepper", "bidir", 1, clock_offset=clock_offset)
    config = Config.from_yaml(out / "config.yaml")
    result = calibrate_session(out / "session", config)
    timing = result.timing
    # What the motion measures: the joint stream's shift, offset - latency.
    assert abs((timing.time_offset - timing.joint_latency) - (-clock_offset)) < 2e-3
    assert abs(timing.time_offset - (-clock_offset)) < 2e-3 and abs(timing.joint_latency) < 2e-3
    assert timing.time_offset_source == "log_times" and timing.joint_latency_source == "motion"
    e_t, e_r, s_t, s_r = _errors_beside(out, result, synced_bidir)
    assert e_t <= 1.2 * s_t and e_r <= 1.2 * s_r
    if clock_offset == 2.0:
        # Without receive times that tell the clocks apart (log time = stamp on every topic), a
        # joint-only shift beyond max_joint_latency is a clock offset; a smaller one a latency.
        streams = read_streams(out / "session", config)
        blind = dataclasses.replace(streams, log_minus_stamp={})
        t2 = estimate_timing(blind, config)
        assert abs(t2.time_offset + 2.0) < 2e-3 and t2.joint_latency == 0.0
        small = dataclasses.replace(config, time=TimeConfig(max_joint_latency=5.0))
        t3 = estimate_timing(blind, small)
        assert t3.time_offset == 0.0 and abs(t3.joint_latency - 2.0) < 2e-3


def test_swing_latency_estimated(simulated):
    out = simulated("pepper", "swing", 0)  # joint states lag 0.15 s
    result = calibrate_session(out / "session", Config.from_yaml(out / "config.yaml"))
    timing = result.timing
    lag = load_truth(out).scenario["joint_lag"]
    assert lag == 0.15
    assert abs(timing.joint_latency - lag) < 0.010
    assert timing.joint_latency_std is not None and timing.joint_latency_std < 0.002
    assert abs(timing.time_offset) < 1e-3


def test_offset_and_latency_apart_when_base_and_head_both_turn(simulated):
    """Odometry and joints travel different paths: both shifts are seen, so both values."""
    out = simulated("pepper", "drift", 0, duration=60.0, clock_offset=0.3, lag=0.1)
    config = Config.from_yaml(out / "config.yaml")
    timing = estimate_timing(read_streams(out / "session", config), config)
    assert timing.details.get("separate_shifts") is True
    assert timing.time_offset_source == "motion" and timing.joint_latency_source == "motion"
    assert abs(timing.time_offset - (-0.3)) < 3e-3
    assert abs(timing.joint_latency - 0.1) < 3e-3


def test_cli_writes_and_prints_the_timing(simulated, tmp_path, capsys):
    from estimator import cli

    out = simulated("rover", "rover", 2, clock_offset=2.0)
    calib = tmp_path / "calib.yaml"
    status = cli.main(["calibrate", str(out / "session"), "--config", str(out / "config.yaml"), "--out", str(calib)])
    assert status == 0
    printed = capsys.readouterr().out
    assert "time offset (device - robot clock): -2.00" in printed
    data = yaml.safe_load(calib.read_text())
    assert abs(data["time_offset"] + 2.0) < 2e-3 and 0 < data["time_offset_std"] < 2e-3
    assert "joint_latency" in data and data["time_sync"]["time_offset_source"] == "motion"
    # Everything after reads it back: the samples at the calibrated timing.
    config = Config.from_yaml(out / "config.yaml")
    samples = apply_calibration_timing(out / "session", config, read_calibration(calib))
    exact = read_session(out / "session", config, time_offset=-2.0)
    assert len(samples) == len(exact)
    assert np.abs(samples.odom_T_mount[:, :3, 3] - exact.odom_T_mount[:, :3, 3]).max() < 1e-3


def test_estimate_off_uses_the_configured_timing(simulated):
    out = simulated("rover", "rover", 2, clock_offset=2.0)
    config = Config.from_yaml(out / "config.yaml")
    fixed = dataclasses.replace(config, time=TimeConfig(estimate=False, offset=-1.5, joint_latency=0.02))
    timing = estimate_timing(read_streams(out / "session", fixed), fixed)
    assert (timing.time_offset, timing.joint_latency, timing.time_offset_source) == (-1.5, 0.02, "config")


# --- real data --------------------------------------------------------------------------------------

PHONES = ("CALIGULA", "MARS", "NERO")  # 0, 1, 2
# Offsets of SOURCE.txt (device - robot clock for mount i, device j): t_MARS = t_CALIGULA + 126.83 s, ...
SOURCE_OFFSETS = {"tango_triplet_easy": {(0, 1): 126.83, (1, 2): 107.74},
                  "tango_triplet_hard": {(0, 1): 125.15, (1, 2): 4458.26}}


def _triplet(folder: str, tmp: Path) -> dict:
    files = {f.name.split("_")[0]: f for f in (ETH / folder).glob("*.csv")}
    out = {}
    for i, j in ((0, 1), (1, 2), (2, 0)):
        where = tmp / f"{folder}_{i}{j}"
        session = import_trajectories(files[PHONES[i]], files[PHONES[j]], "csv", where)
        out[(i, j)] = calibrate_session(session, Config.from_yaml(where / "config.yaml"))
    return out


@pytest.fixture(scope="module")
def tango(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tango")
    return {folder: _triplet(folder, tmp) for folder in ("tango_triplet_easy", "tango_triplet_hard")}


def _loop(results: dict) -> tuple[float, float]:
    L = results[(0, 1)].calibration.mount_T_device.compose(results[(1, 2)].calibration.mount_T_device).compose(
        results[(2, 0)].calibration.mount_T_device)
    return math.degrees(np.linalg.norm(gtsam.Rot3.Logmap(L.rotation()))), float(np.linalg.norm(L.translation()))


@pytest.mark.parametrize("folder", ["tango_triplet_easy", "tango_triplet_hard"])
def test_tango_offsets_found_from_minutes_to_over_an_hour(tango, folder):
    results = tango[folder]
    for pair, expected in SOURCE_OFFSETS[folder].items():
        timing = results[pair].timing
        assert timing.time_offset_source == "motion"
        assert abs(timing.time_offset - expected) < 0.01  # SOURCE.txt gives 10 ms
        assert timing.time_offset_std < 2e-3
    # The three clocks close: o01 + o12 + o20 = 0.
    assert abs(sum(results[p].timing.time_offset for p in results)) < 3e-3


@pytest.mark.parametrize("folder", ["tango_triplet_easy", "tango_triplet_hard"])
def test_tango_loop_closes_in_translation(tango, folder):
    _, dt = _loop(tango[folder])
    assert dt < 0.03


def test_tango_hard_loop_closes_in_rotation(tango):
    dr, _ = _loop(tango["tango_triplet_hard"])
    assert dr < 0.2


def test_tango_easy_loop_closes_in_rotation(tango):
    # 0.19 deg (0.28 deg when one noise gain served rotation and translation alike: the phones'
    # paths disagree 8x the configured noise, their turns 4-6x; see calibrate._refit_noise).
    dr, _ = _loop(tango["tango_triplet_easy"])
    assert dr < 0.2


@pytest.mark.xfail(strict=True, reason="easy vs hard differ by 4.1, 3.9, 1.2 deg and 3.7, 3.2, 1.5 cm (X01, X12, X20): "
                                       "the rig changed between the recordings (2017-04-05 and 04-06): X01 and X12 "
                                       "change by one rotation of MARS (4.1 and 3.8 deg about its x axis, 1.1 deg "
                                       "apart), X20 without MARS by 1.2 deg, while each recording's halves agree to "
                                       "0.1-0.7 deg; SOURCE.txt's own X01 translations differ by 3.7 cm: not met")
def test_tango_easy_and_hard_agree(tango):
    for pair in ((0, 1), (1, 2), (2, 0)):
        a = tango["tango_triplet_easy"][pair].calibration.mount_T_device
        b = tango["tango_triplet_hard"][pair].calibration.mount_T_device
        d = a.between(b)
        assert math.degrees(np.linalg.norm(gtsam.Rot3.Logmap(d.rotation()))) < 0.5
        assert np.linalg.norm(a.translation() - b.translation()) < 0.03


def test_tango_easy_and_hard_differ_by_one_phone_reseated(tango):
    """Why the recordings cannot agree: MARS (phone 1) sits about 4 deg differently in the rig.

    If MARS turns by D in its holder, X01 = T_CALIGULA_MARS becomes X01 D and X12 = T_MARS_NERO
    becomes D^-1 X12, while X20 keeps its value: both changes must be one and the same D.
    """
    easy, hard = tango["tango_triplet_easy"], tango["tango_triplet_hard"]
    R = {name: {p: r.calibration.mount_T_device.rotation() for p, r in res.items()}
         for name, res in (("easy", easy), ("hard", hard))}
    d01 = R["easy"][(0, 1)].between(R["hard"][(0, 1)])  # X01e^-1 X01h
    d12 = R["easy"][(1, 2)].compose(R["hard"][(1, 2)].inverse())  # X12e X12h^-1

    def deg(rot: gtsam.Rot3) -> float:
        return math.degrees(np.linalg.norm(gtsam.Rot3.Logmap(rot)))

    assert 3.0 < deg(d01) < 5.5 and 3.0 < deg(d12) < 5.5  # 4.1 and 3.8 deg
    assert deg(d01.between(d12)) < 1.5  # the same turn of MARS (1.1 deg apart)
    assert deg(R["easy"][(2, 0)].between(R["hard"][(2, 0)])) < 1.5  # the pair without MARS: 1.2 deg


@pytest.fixture(scope="module")
def falcon(tmp_path_factory):
    folder = ETH / "falcon_5"
    out = tmp_path_factory.mktemp("falcon")
    # The Vicon body in the Vicon world is the robot side (T_odom_mount), the IMU in the on-board
    # odometry frame the device (T_map_device); X = T_falcon_imu.
    session = import_trajectories(folder / "5_falcon_merged_vicon_falcon-2017-04-07-12-36-38.csv",
                                  folder / "5_falcon_merged_odom_imu-2017-04-07-12-36-38.csv", "csv", out)
    return calibrate_session(session, Config.from_yaml(out / "config.yaml"))


def test_falcon_offset_of_a_few_tenths_of_a_second(falcon):
    timing = falcon.timing
    assert timing.time_offset_source == "motion"
    assert -0.5 < timing.time_offset < -0.4  # -0.434 s: the IMU clock is behind the Vicon's
    assert timing.time_offset_std < 0.01
    # Short motion pairs (0.2-1 s) at that offset: about a degree (median).
    assert timing.details["rotation_residual_median"] < math.radians(1.1)


@pytest.mark.xfail(strict=True, reason="calibrate's motion residual is 1.65 deg median on falcon_5 and no X does "
                                       "better on its pairs (the lowest median over all rotations is 1.63 deg): the "
                                       "VIO and Vicon turns differ by 0.85 deg in angle alone (median, X-free; 45% of "
                                       "pairs over 1 deg), 0.88 deg already at 0.2 s; a clock offset of its own per "
                                       "10 s window takes off 0.07 deg only: not met")
def test_falcon_calibration_residuals_below_a_degree(falcon):
    assert falcon.residuals["motion_rotation_median"] < math.radians(1.0)
