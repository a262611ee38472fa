"""TUM and CSV trajectories: exact round trips, bad lines named, `slamcal import` on real recordings."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.config import Config
from estimator.core import poses
from estimator.core.samples import InputReport
from estimator.errors import InputError, SessionError
from estimator.io.session import read_session
from estimator.io.trajectories import import_trajectories, read_trajectory, read_tum, write_tum
from estimator.timing import importing
from tests.support.paths import REAL_DATA

REAL = REAL_DATA / "ethz_handeye_2017"  # shared/data/real beside the checkout
ARM = REAL / "robot_arm_real"
ARM_MOUNT = ARM / "robot_arm_complete_bag_color_and_ir_base_link_sr300_hinge.csv"
ARM_DEVICE = ARM / "robot_arm_complete_bag_color_and_ir_target_ir.csv"
FALCON_MOUNT = REAL / "falcon_5" / "5_falcon_merged_vicon_falcon-2017-04-07-12-36-38.csv"
FALCON_DEVICE = REAL / "falcon_5" / "5_falcon_merged_odom_imu-2017-04-07-12-36-38.csv"


def random_trajectory(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = 1.7e9 + np.cumsum(rng.uniform(0.001, 0.1, n))
    T = poses.from_tq(rng.normal(size=(n, 3)) * 10, Rotation.random(n, random_state=seed).as_quat())
    return stamps, T


def test_tum_round_trip_is_exact(tmp_path):
    stamps, T = random_trajectory(500)
    path = write_tum(tmp_path / "traj.tum", stamps, T, header="footprint in map\nseconds, metres")
    lines = path.read_text().splitlines()
    assert lines[:2] == ["# footprint in map", "# seconds, metres"]
    assert all(len(line.split()) == 8 for line in lines[2:]) and len(lines) == 502
    # What evo reads: numpy's own loader.
    rows = np.loadtxt(path)
    assert rows.shape == (500, 8) and np.all(np.diff(rows[:, 0]) > 0)
    back_stamps, back_T = read_tum(path)
    np.testing.assert_array_equal(back_stamps, stamps)
    np.testing.assert_allclose(back_T, T, atol=1e-15)
    assert [p.name for p in tmp_path.iterdir()] == ["traj.tum"]  # no temp file left


def test_write_tum_replaces_atomically_and_checks_its_input(tmp_path):
    stamps, T = random_trajectory(5)
    path = tmp_path / "out" / "x.tum"
    write_tum(path, stamps, T)
    write_tum(path, stamps[:3], T[:3])
    assert len(path.read_text().splitlines()) == 3
    with pytest.raises(InputError, match="strictly increasing"):
        write_tum(path, stamps[::-1], T)
    with pytest.raises(InputError, match="5 stamps but 4 poses"):
        write_tum(path, stamps, T[:4])
    assert len(path.read_text().splitlines()) == 3  # a failed write leaves the old file


def test_tum_comments_blank_lines_unsorted_and_duplicates(tmp_path):
    path = tmp_path / "t.tum"
    path.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        "\n"
        "2.0 1 0 0 0 0 0 1\n"
        "1.0 0 0 0 0 0 0 1   # the first pose\n"
        "3.0 2 0 0 0 0 0 1.004\n"
        "2.0 9 9 9 0 0 0 1\n"
    )
    report = InputReport()
    stamps, T = read_tum(path, report)
    np.testing.assert_array_equal(stamps, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(T[:, 0, 3], [0.0, 1.0, 2.0])  # the first row of a repeated stamp kept
    np.testing.assert_allclose(T[2, :3, :3], np.eye(3), atol=1e-15)
    assert report.stamps("out_of_order", str(path)) == [1.0, 2.0]  # each row before an earlier one
    assert report.stamps("duplicate_stamp", str(path)) == [2.0]
    assert report.stamps("quaternion_normalised", str(path)) == [3.0]


@pytest.mark.parametrize(
    "line, fmt, message",
    [
        ("1.0 0 0 0 0 0 1", "tum", "expected 8 values"),
        ("1.0 0 0 zero 0 0 0 1", "tum", "not a number"),
        ("1.0 0 0 nan 0 0 0 1", "tum", "NaN or infinite"),
        ("1.0 0 0 0 0 0 0 0", "tum", "zero quaternion"),
        ("1.0 0 0 0 0 0 0 1.5", "tum", "quaternion not unit"),
        ("1.0, 0, 0, 0, 0, 0, 1", "csv", "expected 8 values"),
        ("1.0 0 0 0 0 0 0 1", "csv", "expected 8 values"),
    ],
)
def test_bad_line_named_by_file_and_number(tmp_path, line, fmt, message):
    good = "0.5 0 0 0 0 0 0 1" if fmt == "tum" else "0.5, 0, 0, 0, 0, 0, 0, 1"
    path = tmp_path / f"poses.{fmt}"
    path.write_text(f"{good}\n{good.replace('0.5', '0.7', 1)}\n{line}\n")
    with pytest.raises(InputError, match=rf"poses\.{fmt}:3: {message}"):
        read_trajectory(path, fmt)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(InputError, match="not found: .*nope.tum"):
        read_tum(tmp_path / "nope.tum")
    (tmp_path / "empty.tum").write_text("# nothing\n")
    with pytest.raises(InputError, match="no poses"):
        read_tum(tmp_path / "empty.tum")


def test_import_bad_line_writes_nothing(tmp_path):
    bad = tmp_path / "device.csv"
    bad.write_text("1.0, 0, 0, 0, 0, 0, 0, 1\n2.0, 0, 0, 0, 0, 0, 0\n")
    out = tmp_path / "out"
    with pytest.raises(InputError, match=r"device\.csv:2: expected 8 values"):
        import_trajectories(ARM_MOUNT, bad, "csv", out)
    assert not out.exists()


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    importing.add_arguments(parser)
    return parser.parse_args(argv)


def test_import_robot_arm_real(tmp_path, capsys):
    out = tmp_path / "arm"
    args = parse(["--mount", str(ARM_MOUNT), "--device", str(ARM_DEVICE), "--format", "csv", "--out", str(out)])
    assert importing.main(args) == 0
    printed = capsys.readouterr().out
    assert "nothing to fix" in printed and str(out / "session") in printed
    config = Config.from_yaml(out / "config.yaml")
    assert config.robot.urdf is None
    assert "slamcal import" in (out / "config.yaml").read_text()
    samples = read_session(out / "session", config)
    mount_rows = np.loadtxt(ARM_MOUNT, delimiter=",")
    device_rows = np.loadtxt(ARM_DEVICE, delimiter=",")
    inside = (device_rows[:, 0] >= mount_rows[0, 0]) & (device_rows[:, 0] <= mount_rows[-1, 0])
    assert len(samples) == int(inside.sum()) > 1500
    assert samples.report.count("outside_mount_span") == int((~inside).sum())
    assert samples.footprint_T_mount is None and samples.map_frame == "map"
    # The device poses went through unchanged (stamps at the nanosecond, poses to float precision).
    k = int(np.flatnonzero(inside)[100])
    np.testing.assert_allclose(samples.stamps[100], device_rows[k, 0], atol=1e-6)
    np.testing.assert_allclose(samples.map_T_device[100][:3, 3], device_rows[k, 1:4], atol=1e-12)
    # A rigid hand-eye pair moves alike: the mount and the camera turn by the same angles.
    a = poses.angle_between(samples.odom_T_mount[:-30], samples.odom_T_mount[30:])
    b = poses.angle_between(samples.map_T_device[:-30], samples.map_T_device[30:])
    assert np.median(np.abs(a - b)) < np.radians(1.0) and np.max(a) > np.radians(10)
    with pytest.raises(SessionError, match="exists already"):
        importing.main(args)
    assert importing.main(parse(["--mount", str(ARM_MOUNT), "--device", str(ARM_DEVICE), "--out", str(out),
                                    "--force"])) == 0  # csv inferred from the suffix


def test_import_reports_the_rows_it_fixed(tmp_path, capsys):
    """The falcon's on-board odometry file is neither sorted nor free of repeated stamps."""
    rows = np.loadtxt(FALCON_DEVICE, delimiter=",")
    running = np.maximum.accumulate(rows[:, 0])
    late = int(np.sum(rows[1:, 0] < running[:-1]))
    repeats = len(rows) - len(np.unique(rows[:, 0]))
    assert late > 1000 and repeats > 100
    report = InputReport()
    session = import_trajectories(FALCON_MOUNT, FALCON_DEVICE, "csv", tmp_path / "falcon", report=report)
    assert report.count("out_of_order", str(FALCON_DEVICE)) == late
    assert report.count("duplicate_stamp", str(FALCON_DEVICE)) == repeats
    assert report.count("out_of_order", str(FALCON_MOUNT)) == 0
    samples = read_session(session, Config.from_yaml(tmp_path / "falcon" / "config.yaml"))
    assert np.all(np.diff(samples.stamps) > 0) and len(samples) > 1000
    assert importing.main(parse(["--mount", str(FALCON_MOUNT), "--device", str(FALCON_DEVICE),
                                    "--out", str(tmp_path / "falcon"), "--force"])) == 0
    printed = capsys.readouterr().out
    assert f"{late} out of order, {repeats} duplicate stamp" in printed


def test_import_tum_pair(tmp_path):
    stamps, T = random_trajectory(50, seed=3)
    X = poses.from_tq(np.array([0.1, 0.0, 0.05]), Rotation.from_rotvec([0.1, 0.2, 0.3]).as_quat())
    write_tum(tmp_path / "mount.tum", stamps, T)
    write_tum(tmp_path / "device.tum", stamps, T @ X)
    session = import_trajectories(tmp_path / "mount.tum", tmp_path / "device.tum", "tum", tmp_path / "out")
    config = Config.from_yaml(tmp_path / "out" / "config.yaml")
    samples = read_session(session, Config.from_dict({**config.to_dict(), "validation": {"max_gap": 1.0,
                                                                                          "jump_speed": 1e6,
                                                                                          "jump_angular_speed": 1e6}}))
    assert len(samples) == 50
    np.testing.assert_allclose(poses.inverse(samples.odom_T_mount) @ samples.map_T_device,
                               np.tile(X, (50, 1, 1)), atol=1e-9)


def test_fast_noisy_real_camera_loses_no_pose(tmp_path):
    """A hand-held camera tracked from a target: fast and noisy (single-pose spikes), never relocalised.

    Steps beyond the default jump speed may split segments, but no spurious
    return may be matched, so no pose is dropped as inside a jump.
    """
    folder = REAL / "prime_sense_1"
    session = import_trajectories(folder / "2017-04-09-18-13-10_vicon_prime_sense.csv",
                                  folder / "2017-04-09-18-13-10_W_camera_rgb_image_raw.csv", "csv", tmp_path / "ps")
    samples = read_session(session, Config.from_yaml(tmp_path / "ps" / "config.yaml"))
    assert samples.report.count("inside_relocalization_jump") == 0
    assert samples.report.count("relocalization_jump") >= 1  # the spikes are there
    assert len(samples) == 1533


def test_cli_bad_line_exit_status_2_nothing_written(tmp_path, capsys):
    from estimator import cli

    bad = tmp_path / "mount.tum"
    bad.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 not-a-number\n")
    out = tmp_path / "out"
    status = cli.main(["import", "--mount", str(bad), "--device", str(bad), "--format", "tum", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert err == [f"slamcal import: error: {bad}:2: not a number in '2.0 0 0 0 0 0 0 not-a-number'"]
    assert not out.exists()
