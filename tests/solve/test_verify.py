"""`slamcal verify`: a right calibration passes on a turn-in-place session, one 1 deg / 5 mm off fails."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from estimator import cli
from estimator.core import poses
from estimator.sim.simulate import load_truth


def _wrong(truth_extrinsic: np.ndarray, good: Path, out: Path) -> Path:
    """The good calibration with X moved by 1 deg about mount x and 5 mm along mount y."""
    E = np.eye(4)
    E[:3, :3] = Rotation.from_rotvec([np.radians(1.0), 0.0, 0.0]).as_matrix()
    E[:3, 3] = [0.0, 0.005, 0.0]
    t, q = poses.to_tq((truth_extrinsic @ E)[None])
    doc = yaml.safe_load(good.read_text())
    doc["translation"], doc["rotation_xyzw"] = t[0].tolist(), q[0].tolist()
    out.write_text(yaml.safe_dump(doc))
    return out


def test_verify_passes_a_right_calibration_and_fails_one_1deg_5mm_off(simulated, tmp_path, capsys) -> None:
    fit = simulated("pepper", "bidir", 0)  # the same seed: the same true X
    check = simulated("pepper", "rover", 0)  # five turns in place, a closed pentagon
    good = tmp_path / "calib.yaml"
    assert cli.main(["calibrate", str(fit / "session"), "--config", str(fit / "config.yaml"), "--out", str(good)]) == 0
    capsys.readouterr()
    args = ["verify", str(check / "session"), "--config", str(check / "config.yaml"), "--calibration"]
    assert cli.main([*args, str(good)]) == 0
    out = capsys.readouterr().out
    radii = [float(line.split("radius ")[1].split(" mm")[0]) for line in out.splitlines() if "circle radius" in line]
    assert len(radii) == 5 and max(radii) < 2.0  # device noise only (1 mm per pose)
    assert "closed drive" in out and out.rstrip().endswith("PASS")
    wrong = _wrong(load_truth(check).extrinsic, good, tmp_path / "wrong.yaml")
    assert cli.main([*args, str(wrong)]) == 1
    captured = capsys.readouterr()
    radii = [float(line.split("radius ")[1].split(" mm")[0]) for line in captured.out.splitlines()
             if "circle radius" in line]
    # 1 deg about a horizontal axis moves the footprint ~1.1 m below by ~19 mm: it circles at that radius.
    assert min(radii) > 10.0
    assert "FAIL" in captured.out and "check(s) failed" in captured.err
