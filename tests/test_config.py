"""The config file: typed, every key documented, bad files named with exit status 2."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from estimator.cli import main as cli_main
from estimator.config import Config
from estimator.errors import ConfigError
from tests.support.paths import ROOT


def test_default_yaml_documents_every_key_with_its_default() -> None:
    config = Config.from_yaml(ROOT / "config" / "default.yaml")
    assert config == Config(source=config.source)
    documented = yaml.safe_load((ROOT / "config" / "default.yaml").read_text())
    assert set(documented) == set(Config().to_dict())
    for section, values in Config().to_dict().items():
        if isinstance(values, dict):
            assert set(documented[section]) == set(values), section


def test_shipped_robot_configs_load() -> None:
    for name in ("pepper", "rover"):
        config = Config.from_yaml(ROOT / "config" / "robots" / f"{name}.yaml")
        assert config.robot.urdf is not None and config.robot.urdf.is_file()


ROBOT_YAML = "robot:\n  urdf: robot.urdf\n  mount_frame: Head\n  footprint_frame: base_footprint\n"


@pytest.mark.parametrize("text, match", [
    (ROBOT_YAML + "robto: {}\n", "unknown key 'robto'"),
    (ROBOT_YAML + "noise:\n  device_rotaton: 1\n", "unknown key 'noise.device_rotaton'"),
    (ROBOT_YAML + "noise:\n  device_rotation: fast\n", "'noise.device_rotation' must be a finite number"),
    ("robot:\n  urdf: missing.urdf\n  mount_frame: Head\n", "robot.urdf: file not found: .*missing.urdf"),
    ("robot: [1, 2\n", "not valid YAML"),
    ("floor:\n  normal: [0, 0, 0]\n  offset: 1\n", "floor.normal: a zero vector"),
    ("extrinsic_guess:\n  translation: [0, 0, 0]\n  rotation_xyzw: [0, 0, 0, 2]\n", "not a unit quaternion"),
])
def test_bad_config_is_named(tmp_path: Path, text: str, match: str) -> None:
    (tmp_path / "robot.urdf").write_text((ROOT / "config" / "robots" / "pepper.urdf").read_text())
    path = tmp_path / "config.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        Config.from_yaml(path)


@pytest.mark.parametrize("change, named", [
    ({"robto": {}}, "unknown key 'robto'"),
    ({"robot": {"urdf": "nowhere.urdf", "mount_frame": "Head", "footprint_frame": "base_footprint"}}, "nowhere.urdf"),
    ({"robot": {"urdf": "robot.urdf", "mount_frame": "Hed", "footprint_frame": "base_footprint"}}, "no frame 'Hed'"),
    ({"robot": {"urdf": "robot.urdf", "mount_frame": "Head", "footprint_frame": "base_footprint",
                "standing_pose": {"Elbow": 0.1}}}, "no joint 'Elbow'"),
])
def test_cli_exits_2_naming_the_key_file_or_frame(simulated, tmp_path: Path, capsys, change: dict, named: str) -> None:
    folder = simulated("pepper", "bidir", 1)
    data = yaml.safe_load((folder / "config.yaml").read_text())
    data.update(change)
    (tmp_path / "robot.urdf").write_text((folder / "robot.urdf").read_text())
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "calib.yaml"
    status = cli_main(["calibrate", str(folder / "session"), "--config", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 2
    assert named in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_config_that_is_not_yaml_exits_2(simulated, tmp_path: Path, capsys) -> None:
    folder = simulated("pepper", "bidir", 1)
    path = tmp_path / "config.yaml"
    path.write_bytes(b"\x00\xff\xfe binary \x00")
    status = cli_main(["calibrate", str(folder / "session"), "--config", str(path), "--out", str(tmp_path / "c.yaml")])
    assert status == 2
    assert str(path) in capsys.readouterr().err
