"""Guided capture end to end: a simulated robot that follows `<prefix>/capture` over Zenoh.

Pepper reaches 1 mm / 1 mrad on every parameter in under 60 s of motion,
the result within 3 sigma of the truth, and the same session replayed with
``--from-session`` gives the same guidance; the rover with its head fixed
reaches its targets with the floor, and without it stops with exit status 3
naming tz.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimator import cli
from estimator.wire.capture import from_session
from tests.support.capture import capture_with_driver, robot_config

pytestmark = pytest.mark.slow


def _decisions(guidance: list[dict]) -> list[tuple]:
    return [(g["update"], g["state"], g["data_until"], (g["next"] or {}).get("motion"),
             tuple(np.round((g["next"] or {}).get("targets", []), 6))) for g in guidance]


def test_pepper_follows_the_capture_to_1mm_1mrad_and_a_replay_gives_the_same_guidance(tmp_path) -> None:
    config = robot_config("pepper")
    cap = capture_with_driver("pepper", tmp_path / "live", config)
    assert cap.result.state == "done", cap.result.message()
    assert np.all(cap.std() <= 1e-3), cap.std()
    assert np.all(np.abs(cap.errors()) <= 3.0 * cap.std()), (cap.errors(), cap.std())
    assert cap.driver.motion_seconds < 60.0
    assert {m["motion"] for m in cap.driver.motions} & {"HeadYaw", "HeadPitch"}
    assert (tmp_path / "live" / "calib.yaml").is_file() and (tmp_path / "live" / "session" / "metadata.yaml").is_file()
    looks = [g["update_ms"] for g in cap.guidance[1:-1]]
    assert np.median(looks) < 500.0  # a look is cheap (the last one runs the full calibration)

    replay, guidance = from_session(tmp_path / "live" / "session", config, tmp_path / "replay", quiet=True)
    assert _decisions(guidance) == _decisions(cap.guidance)
    assert replay.state == "done"
    np.testing.assert_allclose(list(replay.calibration.std.values()), cap.std(), rtol=1e-6)


def test_rover_reaches_its_targets_with_the_floor_and_names_tz_without(tmp_path, capsys) -> None:
    config = robot_config("rover", joints=())  # the head stays put: base turns and drives only
    with_floor = capture_with_driver("rover", tmp_path / "floor", config, floor=True)
    assert with_floor.result.state == "done", with_floor.result.message()
    assert np.all(with_floor.std() <= 1e-3)
    assert np.all(np.abs(with_floor.errors()) <= 3.0 * with_floor.std())
    assert {m["kind"] for m in with_floor.driver.motions} >= {"turn", "drive"}

    without = capture_with_driver("rover", tmp_path / "nofloor", config, floor=False)
    assert without.result.state == "undetermined"
    assert set(without.result.undetermined) == {"tz"}
    std = without.std()
    assert np.all(np.delete(std, 2) <= 1e-3) and std[2] > 1.0  # tz: the undetermined variance
    assert without.guidance[-1]["parameters"]["tz"]["determinable"] is False

    config_file = tmp_path / "rover.yaml"
    config_file.write_text(f"robot:\n  urdf: {config.robot.urdf}\n  mount_frame: pan_tilt_head\n"
                           "  footprint_frame: base_footprint\ncapture:\n  joints: []\n")
    status = cli.main(["-q", "capture", "--config", str(config_file), "--out", str(tmp_path / "again"),
                       "--from-session", str(tmp_path / "nofloor" / "session")])
    assert status == 3
    err = capsys.readouterr().err
    assert "tz: cannot be determined" in err and "floor" in err
