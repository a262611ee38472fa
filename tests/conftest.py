"""Fixtures shared by every test: simulated sessions, robot models, a tiny URDF, a bag reader.

``simulated(robot, scenario, seed, **options)`` writes a session once per
argument set for the whole test run (the folders live under pytest's
session tmp dir) and returns its folder DIR; see estimator/sim/simulate.py for
DIR's layout and ``estimator.sim.simulate.load_truth`` to read DIR/truth.
Sessions are shared: treat them as read-only.
"""

from __future__ import annotations

import collections
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from rosbags.highlevel import AnyReader

from estimator.sim.simulate import SimOptions, simulate
from tests.support.paths import ROOT

ROBOTS_DIR = ROOT / "config" / "robots"

# A two-joint robot with its own frame names and a tilted nod axis: the general case.
TINY_URDF = """<?xml version="1.0"?>
<robot name="tiny_turret">
  <link name="ground"/>
  <joint name="post" type="fixed">
    <parent link="ground"/><child link="column"/>
    <origin xyz="0.05 -0.02 0.40" rpy="0 0 0.3"/>
  </joint>
  <link name="column"/>
  <joint name="turn" type="revolute">
    <parent link="column"/><child link="yoke"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" effort="1" velocity="3"/>
  </joint>
  <link name="yoke"/>
  <joint name="nod" type="revolute">
    <parent link="yoke"/><child link="sensor_plate"/>
    <origin xyz="0.02 0 0.04" rpy="0 0 0"/>
    <axis xyz="0 0.8 0.6"/>
    <limit lower="-1.0" upper="1.0" effort="1" velocity="3"/>
  </joint>
  <link name="sensor_plate"/>
</robot>
"""


@pytest.fixture(scope="session")
def robots_dir() -> Path:
    """The shipped robot models (config/robots)."""
    return ROBOTS_DIR


@pytest.fixture(scope="session")
def tiny_robot_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A slamcal config (and URDF beside it) of a tiny two-joint turret.

    Frames: footprint ``ground``, mount ``sensor_plate``; joints ``turn``
    (about z) and ``nod`` (about (0, 0.8, 0.6) in the yoke: not horizontal, so
    the simulator does not take it for a pitch joint).
    """
    folder = tmp_path_factory.mktemp("tiny_robot")
    (folder / "tiny.urdf").write_text(TINY_URDF)
    config = folder / "tiny.yaml"
    config.write_text("robot:\n  urdf: tiny.urdf\n  mount_frame: sensor_plate\n  footprint_frame: ground\n")
    return config


@pytest.fixture(scope="session")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """A factory ``simulated(robot, scenario, seed, **options) -> DIR``, cached for the run.

    ``robot`` is a shipped robot name or a config path; ``options`` are
    ``estimator.sim.simulate.SimOptions`` fields (e.g. ``duration=12, noise=False``).
    """
    root = tmp_path_factory.mktemp("simulated")
    cache: dict[tuple, Path] = {}

    def make(robot: str | Path = "pepper", scenario: str = "bidir", seed: int = 0, **options: Any) -> Path:
        key = (str(robot), scenario, seed, tuple(sorted(options.items())))
        if key not in cache:
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{Path(str(robot)).stem}-{scenario}-{seed}-{len(cache)}")
            cache[key] = simulate(str(robot), scenario, seed, root / name, SimOptions(**options))
        return cache[key]

    return make


@pytest.fixture(scope="session")
def bag_messages() -> Callable[[Path], dict[str, list[tuple[int, Any]]]]:
    """A reader ``bag_messages(DIR or DIR/session) -> {topic: [(log time ns, message), ...]}``.

    Messages in the file's log-time order, decoded by rosbags' AnyReader from
    the bag's own type definitions.
    """

    def read(path: Path) -> dict[str, list[tuple[int, Any]]]:
        path = Path(path)
        if (path / "session").is_dir():
            path = path / "session"
        out: dict[str, list[tuple[int, Any]]] = collections.defaultdict(list)
        with AnyReader([path]) as reader:
            for connection, log_ns, raw in reader.messages():
                out[connection.topic].append((log_ns, reader.deserialize(raw, connection.msgtype)))
        return dict(out)

    return read
