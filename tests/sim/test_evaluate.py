"""``slamcal evaluate``: the printed numbers against a direct computation, the plot, --run, bad input.

One short Pepper swing session (10 s, joint states 0.15 s late), copied per
test into a scratch folder (evaluate writes its PNG beside the session).
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from estimator import cli
from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session
from estimator.sim import evaluate as ev
from estimator.solve import smooth as sm

SWING_DURATION = 10.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def swing_source(simulated) -> Path:
    return simulated("pepper", "swing", 3, duration=SWING_DURATION)


@pytest.fixture(scope="module")
def smoothed(swing_source, tmp_path_factory) -> Path:
    """The swing session with traj.tum and traj_noadjust.tum (supplied calibration) and calib.yaml beside it."""
    folder = tmp_path_factory.mktemp("evaluate") / "swing"
    shutil.copytree(swing_source, folder)
    config = Config.from_yaml(folder / "config.yaml")
    samples = read_session(folder / "session", config, RobotModel(config.robot))
    cal = read_calibration(folder / "calibration_supplied.yaml")
    sm.write_tum_trajectory(sm.smooth(samples, config, cal), folder / "traj.tum")
    sm.write_tum_trajectory(sm.smooth(samples, config, cal, adjust=False), folder / "traj_noadjust.tum")
    shutil.copyfile(folder / "calibration_supplied.yaml", folder / "calib.yaml")
    return folder


@pytest.fixture
def folder(smoothed, tmp_path) -> Path:
    out = tmp_path / "swing"
    shutil.copytree(smoothed, out)
    return out


def direct_horizontal(folder: Path, name: str) -> np.ndarray:
    """Horizontal errors [m] computed here from the files alone: plain numpy, no slamcal code."""
    est = np.loadtxt(folder / name, comments="#")
    truth = np.loadtxt(folder / "truth" / "footprint.tum")
    n = np.array(yaml.safe_load((folder / "truth" / "scenario.yaml").read_text())["floor_coef"][:3])
    n /= np.linalg.norm(n)
    idx = np.searchsorted(truth[:, 0], est[:, 0] - 1e-7)
    assert np.allclose(truth[idx, 0], est[:, 0], atol=1e-6)
    e = est[:, 1:4] - truth[idx, 1:4]
    e -= np.outer(e @ n, n)
    return np.linalg.norm(e, axis=1)


def direct_calibration(folder: Path) -> tuple[float, float]:
    """Translation [m] and rotation [rad] error of calib.yaml against truth/extrinsic.yaml."""
    est = yaml.safe_load((folder / "calib.yaml").read_text())
    true = yaml.safe_load((folder / "truth" / "extrinsic.yaml").read_text())
    dt = np.linalg.norm(np.subtract(est["translation"], true["translation"]))
    dr = (Rotation.from_quat(true["rotation_xyzw"]).inv() * Rotation.from_quat(est["rotation_xyzw"])).magnitude()
    return float(dt), float(dr)


def printed_row(out: str, label_start: str) -> tuple[float, float, str]:
    """(max [cm], RMS [cm], poses) of the summary row whose label starts with ``label_start``."""
    for line in out.splitlines():
        if line.strip().startswith(label_start):
            m = re.search(r"\s(\d+\.\d+)\s+(\d+\.\d+)\s+(\d+/\d+)\s", line)
            assert m, line
            return float(m.group(1)), float(m.group(2)), m.group(3)
    raise AssertionError(f"no row '{label_start}' in:\n{out}")


def test_evaluate_prints_the_numbers_a_direct_computation_gives_and_writes_the_plot(folder, capsys):
    assert cli.main(["-q", "evaluate", str(folder)]) == 0
    out = capsys.readouterr().out
    n_truth = len(np.loadtxt(folder / "truth" / "footprint.tum"))
    for label, name in (("without adjustment", "traj_noadjust.tum"), ("with adjustment: smoothing", "traj.tum")):
        mx, rms, poses = printed_row(out, label)
        e = direct_horizontal(folder, name)
        assert mx == pytest.approx(100 * e.max(), abs=0.006)
        assert rms == pytest.approx(100 * np.sqrt(np.mean(e**2)), abs=0.006)
        assert poses == f"{len(e)}/{n_truth}"
    # The supplied calibration is 1 deg and 5 mm off; the printout says so to the printed digits.
    dt, dr = direct_calibration(folder)
    m = re.search(r"translation (\d+\.\d+) mm, rotation (\d+\.\d+) mrad \((\d+\.\d+) deg\)", out)
    assert m, out
    assert float(m.group(1)) == pytest.approx(1e3 * dt, abs=6e-4)
    assert float(m.group(2)) == pytest.approx(1e3 * dr, abs=6e-4)
    assert float(m.group(3)) == pytest.approx(np.degrees(dr), abs=6e-5)
    assert dt == pytest.approx(0.005, rel=1e-3) and np.degrees(dr) == pytest.approx(1.0, rel=1e-3)
    for p in ("tx", "ty", "tz", "rx", "ry", "rz"):
        assert re.search(rf"^\s+{p}\s+[+-]\d+\.\d+ (mm|mrad)", out, re.M), p
    png = folder / "evaluation.png"
    assert f"plot: {png}" in out
    data = png.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 20_000


def test_the_figure_has_both_curves_labelled_with_units(folder):
    result = ev.evaluate(folder, plot="")
    assert result.plot is None and not (folder / "evaluation.png").exists()
    fig = ev.build_figure(result)
    top = fig.axes[0]
    labels = [t.get_text() for t in top.get_legend().get_texts()]
    assert any(s.startswith("without adjustment") and "cm" in s for s in labels), labels
    assert any(s.startswith("with adjustment") and "cm" in s for s in labels), labels
    assert len(top.get_lines()) == 2
    assert "[s]" in top.get_xlabel() and "[cm]" in top.get_ylabel()
    units = {ax.get_ylabel() for ax in fig.axes[1:]}
    assert units == {"calibration error [mm]", "calibration error [mrad]"}
    # The plotted curve is the error in cm over time from the session start.
    x, y = top.get_lines()[0].get_data()
    e = direct_horizontal(folder, "traj_noadjust.tum")
    assert np.allclose(y, 100 * e) and x[0] == pytest.approx(0.0, abs=1e-6)
    assert x[-1] == pytest.approx(SWING_DURATION, abs=0.05)


def test_run_computes_what_is_missing(swing_source, tmp_path, capsys):
    folder = tmp_path / "swing"
    shutil.copytree(swing_source, folder)
    plot = tmp_path / "elsewhere" / "fig.png"
    assert cli.main(["-q", "evaluate", str(folder), "--run", "--plot", str(plot)]) == 0
    out = capsys.readouterr().out
    for name in ("traj.tum", "traj_noadjust.tum", "online.tum"):
        assert (folder / name).is_file() and f"{folder / name}" in out
    assert not (folder / "calib.yaml").exists()  # the supplied calibration was used, not a new one
    assert "calibration_supplied.yaml vs truth" in out
    raw_max, _, _ = printed_row(out, "without adjustment")
    smooth_max, _, _ = printed_row(out, "with adjustment: smoothing")
    online_max, _, _ = printed_row(out, "with adjustment: online")
    assert smooth_max < raw_max / 4 and online_max < raw_max / 4
    assert plot.read_bytes().startswith(PNG_MAGIC)


def test_a_footprint_bag_reads_like_its_tum(smoothed, tmp_path):
    config = Config.from_yaml(smoothed / "config.yaml")
    samples = read_session(smoothed / "session", config, RobotModel(config.robot))
    result = sm.smooth(samples, config, read_calibration(smoothed / "calib.yaml"))
    sm.write_bag(result, tmp_path / "footprints")
    stamps, T = ev.read_footprints(tmp_path / "footprints")
    assert np.allclose(stamps, result.stamps, atol=1e-9)
    assert np.allclose(T, result.map_T_footprint, atol=1e-6)


def test_bad_folders_are_one_line_errors(tmp_path, smoothed, capsys):
    assert cli.main(["evaluate", str(tmp_path / "missing")]) == 2
    assert "session folder not found" in capsys.readouterr().err
    (tmp_path / "plain").mkdir()
    assert cli.main(["evaluate", str(tmp_path / "plain")]) == 2
    assert "not a simulated session folder" in capsys.readouterr().err
    bare = tmp_path / "bare"
    shutil.copytree(smoothed / "truth", bare / "truth")
    assert cli.main(["evaluate", str(bare)]) == 2
    err = capsys.readouterr().err
    assert "nothing to evaluate" in err and "--run" in err and len(err.strip().splitlines()) == 1
    assert cli.main(["evaluate", str(smoothed), "--traj", str(tmp_path / "none.tum"), "--no-plot"]) == 2
    assert "none.tum" in capsys.readouterr().err


def test_run_on_unsynchronised_clocks_finds_their_offset(simulated, tmp_path, capsys):
    """--run calibrates with the session's own timing (a robot clock 2 s ahead), and smooths with it."""
    folder = tmp_path / "rover"
    shutil.copytree(simulated("rover", "rover", 3, clock_offset=2.0), folder)
    assert cli.main(["-q", "evaluate", str(folder), "--run", "--no-plot"]) == 0
    cal = read_calibration(folder / "calib.yaml")
    assert cal.extra["time_offset"] == pytest.approx(-2.0, abs=2e-3)
    smooth_max, _, _ = printed_row(capsys.readouterr().out, "with adjustment: smoothing")
    assert smooth_max < 1.0  # cm; 2 s of misalignment would leave metres
