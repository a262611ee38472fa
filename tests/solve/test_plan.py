"""`slamcal capture --plan`: which motions of a URDF determine which parameters (the paper's Fig. 4, computed)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from estimator import cli
from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.errors import ConfigError
from estimator.solve.plan import catalogue, make_plan

# The paper's Fig. 4: what each primitive motion determines.
FIG4 = {
    "horizontal_rotation": {"tx", "ty", "rx", "ry"},
    "vertical_rotation": {"tx", "tz", "rx", "rz"},
    "forward_translation": {"ry", "rz"},
}


def _config(robots_dir: Path, robot: str, **capture) -> Config:
    config = Config.from_yaml(robots_dir / f"{robot}.yaml")
    return dataclasses.replace(config, capture=dataclasses.replace(config.capture, **capture)) if capture else config


def _by_name(plan) -> dict[str, dict]:
    return {m["motion"]: m for m in plan.motions}


def test_pepper_plan_lists_the_head_and_base_motions_of_fig4_and_reaches_the_targets(robots_dir) -> None:
    config = _config(robots_dir, "pepper")
    plan = make_plan(RobotModel(config.robot), config, floor=True, base=True)
    motions = _by_name(plan)
    assert set(motions) == {"HeadYaw", "HeadPitch", "base_turn", "base_drive"}  # capture.joints in pepper.yaml
    assert motions["HeadYaw"]["fig4"] == "horizontal_rotation"
    assert motions["HeadPitch"]["fig4"] == "vertical_rotation"
    assert motions["base_turn"]["fig4"] == "horizontal_rotation"
    assert motions["base_drive"]["fig4"] == "forward_translation"
    for m in motions.values():
        assert set(m["determines"]) == FIG4[m["fig4"]], m["motion"]
    assert set(plan.floor_determines) == {"tz", "rx", "ry"}
    assert plan.reached and plan.undetermined == {}
    assert all(s <= 1e-3 for s in plan.sigmas.values())
    assert 5.0 < plan.seconds < 60.0


def test_rover_with_its_head_fixed_needs_the_floor_for_tz(robots_dir) -> None:
    config = _config(robots_dir, "rover", joints=())
    robot = RobotModel(config.robot)
    with_floor = make_plan(robot, config, floor=True, base=True)
    assert with_floor.reached and with_floor.undetermined == {}
    assert {m["motion"] for m in with_floor.motions} == {"base_turn", "base_drive"}
    without = make_plan(robot, config, floor=False, base=True)
    assert set(without.undetermined) == {"tz"}
    assert "no floor" in without.undetermined["tz"] and "give the floor" in without.undetermined["tz"]
    assert all(without.sigmas[p] <= 1e-3 for p in ("tx", "ty", "rx", "ry", "rz"))


def test_rover_tilt_determines_tz_without_the_floor(robots_dir) -> None:
    config = _config(robots_dir, "rover")
    plan = make_plan(RobotModel(config.robot), config, floor=False, base=True)
    assert _by_name(plan)["tilt"]["fig4"] == "vertical_rotation"
    assert plan.undetermined == {} and plan.reached


def test_a_joint_off_the_chain_is_refused_by_name(robots_dir) -> None:
    config = _config(robots_dir, "pepper", joints=("LShoulderPitch",))
    with pytest.raises(ConfigError, match="capture.joints: 'LShoulderPitch' is not on the"):
        catalogue(RobotModel(config.robot), config, base=False)


def test_the_cli_plan_says_tz_cannot_be_determined_on_the_rover_without_a_floor(robots_dir, tmp_path, capsys) -> None:
    config = tmp_path / "rover.yaml"
    config.write_text(f"robot:\n  urdf: {robots_dir / 'rover.urdf'}\n  mount_frame: pan_tilt_head\n"
                      "  footprint_frame: base_footprint\ncapture:\n  joints: []\n")
    assert cli.main(["capture", "--plan", "--config", str(config), "--no-floor"]) == 0
    out = capsys.readouterr().out
    assert "base_turn" in out and "horizontal_rotation" in out and "base_drive" in out
    assert "tz: cannot be determined" in out
    assert cli.main(["capture", "--plan", "--config", str(config)]) == 0
    assert "cannot be determined" not in capsys.readouterr().out


@pytest.mark.parametrize("robot", ["pepper", "rover", "ur5"])
def test_a_rotation_determines_what_is_orthogonal_to_its_axis_in_mount_axes(robots_dir, robot) -> None:
    """Fig. 4 generalised: a rotation about mount axis k determines the other two translations and rotations."""
    config = _config(robots_dir, robot)
    plan = make_plan(RobotModel(config.robot), config, floor=True, base=config.capture.base)
    names = ("x", "y", "z")
    checked = 0
    for m in plan.motions:
        if m["kind"] == "drive":
            continue
        k = int(abs(np.asarray(m["axis_mount"])).argmax())
        if abs(m["axis_mount"][k]) < 0.99:
            continue
        others = {f"t{a}" for a in names if a != names[k]} | {f"r{a}" for a in names if a != names[k]}
        assert set(m["determines"]) == others, (m["motion"], m["axis_mount"])
        checked += 1
    assert checked >= 2
    assert plan.reached and plan.undetermined == {}


def test_the_ur5_wrist_plan_turns_the_wrist_about_both_axes(robots_dir) -> None:
    config = _config(robots_dir, "ur5")
    plan = make_plan(RobotModel(config.robot), config, floor=False, base=config.capture.base)
    motions = _by_name(plan)
    assert set(motions) == {"wrist_2_joint", "wrist_3_joint"}  # capture.joints; the arm does not drive
    assert motions["wrist_2_joint"]["fig4"] == "horizontal_rotation"
    assert motions["wrist_3_joint"]["fig4"] == "vertical_rotation"
    assert {s["motion"] for s in plan.script} == {"wrist_2_joint", "wrist_3_joint"}
    assert plan.reached and plan.undetermined == {}
