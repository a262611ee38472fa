"""A guided capture on loopback Zenoh with the simulated robot that follows it."""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.config import Config
from estimator.sim.driver import Driver
from estimator.wire import zenoh_io as zio
from estimator.wire.capture import live
from tests.support.daemon import NO_SCOUTING
from tests.support.paths import ROOT


@dataclass
class Captured:
    """What a capture with the simulated robot gave."""

    config: Config
    out: Path
    result: Any  # solve.capture.CaptureResult
    guidance: list[dict[str, Any]]
    driver: Driver

    def errors(self) -> np.ndarray:
        """The calibration's error against the driver's true X: tx..rz [m, rad], mount axes."""
        X = self.result.calibration.mount_T_device.matrix()
        truth = self.driver.X
        dr = Rotation.from_matrix(X[:3, :3] @ truth[:3, :3].T).as_rotvec()
        return np.concatenate([X[:3, 3] - truth[:3, 3], dr])

    def std(self) -> np.ndarray:
        return np.array(list(self.result.calibration.std.values()))


def robot_path(robot: str) -> Path:
    """A shipped robot's config in this tree."""
    return ROOT / "config" / "robots" / f"{robot}.yaml"


def robot_config(robot: str, **capture: Any) -> Config:
    """A shipped robot's config without scouting, ``capture`` fields overridden."""
    config = dataclasses.replace(Config.from_yaml(robot_path(robot)), zenoh=NO_SCOUTING)
    if capture:
        config = dataclasses.replace(config, capture=dataclasses.replace(config.capture, **capture))
    return config


def capture_with_driver(robot: str, out: Path, config: Config, *, floor: bool = True, seed: int = 3,
                        rate: float = 3.0, max_seconds: float = 150.0) -> Captured:
    """Run ``slamcal capture``'s live loop and the simulated robot on two peers of a loopback session."""
    endpoint = f"tcp/127.0.0.1:{zio.free_port()}"
    a = zio.open_session(NO_SCOUTING, listen=[endpoint])
    b = zio.open_session(NO_SCOUTING, connect=[endpoint])
    keys = zio.Keys("test/capture")
    stop = threading.Event()
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["result"] = live(config, keys, a, out, stop=stop, quiet=True)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            box["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    try:
        time.sleep(0.3)
        thread.start()
        time.sleep(0.3)
        driver = Driver(str(robot_path(robot)), b, keys, seed=seed, rate=rate, floor=floor)
        driver.run(max_seconds=max_seconds)
        thread.join(60.0)
        stop.set()
        thread.join(10.0)
    finally:
        stop.set()
        zio.close_quietly(b, a)
    if "error" in box:
        raise box["error"]
    result, guidance = box["result"]
    return Captured(config, out, result, guidance, driver)
