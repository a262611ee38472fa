"""The robots the simulator drives: the shipped models, and what it finds in any URDF.

``load_robot`` reads a slamcal config (a shipped robot by name, or any
config naming a URDF and its frames) and finds, from the kinematics, the head
joints nearest the mount (one turning about up, one about a horizontal
axis), the wheels of a differential drive (continuous joints on the base
turning about its y axis, on both sides), the standing pose and the joint
limits.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.errors import ConfigError
from estimator.sim.scenarios import Limits

ROBOTS = ("pepper", "rover")


@dataclass(frozen=True)
class Wheel:
    """A wheel of a differential drive."""

    name: str
    sign: float  # +1 when the joint axis is footprint +y (forward rolling is a positive angle)
    lateral: float  # m, y of the wheel in footprint (left > 0)
    radius: float  # m, height of the axle above the footprint


@dataclass
class SimRobot:
    """A robot as the simulator drives it: its config and model, head joints, wheels, standing pose, limits."""

    name: str
    config: Config
    model: RobotModel
    yaw: str | None
    pitch: str | None
    wheels: list[Wheel]
    standing: dict[str, float]
    limits: dict[str, Limits]

    @property
    def reported(self) -> list[str]:
        """The joints each JointState carries: the chain, then the wheels."""
        return list(self.model.chain_joints) + [w.name for w in self.wheels]


def robots_dir() -> Path:
    """The folder of the shipped robot models (config/robots, or the installed slamcal_config)."""
    try:
        import slamcal_config  # type: ignore[import-not-found]

        return Path(slamcal_config.__file__).resolve().parent / "robots"
    except ImportError:
        return Path(__file__).resolve().parents[2] / "config" / "robots"


def robot_config_path(robot: str) -> Path:
    """The config of a shipped robot by name, or ``robot`` itself when it is a path to a YAML file."""
    if robot.endswith((".yaml", ".yml")) or os.sep in robot:
        return Path(robot)
    path = robots_dir() / f"{robot}.yaml"
    if not path.is_file():
        shipped = sorted(p.stem for p in robots_dir().glob("*.yaml"))
        raise ConfigError(f"simulate: no shipped robot '{robot}' (shipped: {', '.join(shipped)}; "
                          "or give --robot-config PATH)")
    return path


def _ancestors(pm: pin.Model, frame_id: int) -> list[int]:
    """The joints from a frame up to the root (nearest first)."""
    out = []
    jid = pm.frames[frame_id].parentJoint
    while jid > 0:
        out.append(jid)
        jid = pm.parents[jid]
    return out


def load_robot(robot: str, yaw_joint: str | None = None, pitch_joint: str | None = None) -> SimRobot:
    """The robot model, its head yaw/pitch joints and its wheels, found from the URDF.

    Args:
        robot: a shipped robot's name, or the path of a slamcal config YAML.
        yaw_joint: the head yaw joint to use; None: found in the URDF.
        pitch_joint: the head pitch joint to use; None: found in the URDF.

    Raises:
        ConfigError: no such robot, a bad config, or a given joint not on the footprint-mount chain.
    """
    path = robot_config_path(robot)
    config = Config.from_yaml(path)
    model = RobotModel(config.robot)
    pm = model.model
    data = pm.createData()
    q0 = model.configuration({})
    pin.computeJointJacobians(pm, data, q0)
    pin.updateFramePlacements(pm, data)
    world_T_footprint = data.oMf[pm.getFrameId(model.footprint_frame)]
    footprint_R_world = world_T_footprint.rotation.T
    mount_side = _ancestors(pm, pm.getFrameId(model.mount_frame))
    footprint_side = set(_ancestors(pm, pm.getFrameId(model.footprint_frame)))

    def axis(jid: int) -> np.ndarray | None:
        """The joint's rotation axis in footprint axes, None for a prismatic joint."""
        J = pin.getJointJacobian(pm, data, jid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        w = J[3:, pm.idx_vs[jid]]
        if np.linalg.norm(w) < 0.5:
            return None
        return footprint_R_world @ (w / np.linalg.norm(w))

    yaw = yaw_joint
    pitch = pitch_joint
    for name in (yaw, pitch):
        if name is not None and name not in model.chain_joints:
            raise ConfigError(f"simulate: joint '{name}' is not on the {model.footprint_frame}-"
                              f"{model.mount_frame} chain (chain: {', '.join(model.chain_joints) or 'none'})")
    # The head joints nearest the mount: one turning about up, one about a horizontal axis.
    for jid in mount_side:
        name = pm.names[jid]
        if jid in footprint_side or name not in model.chain_joints:
            continue
        a = axis(jid)
        if a is None:
            continue
        if abs(a[2]) > 0.9 and yaw is None:
            yaw = name
        elif abs(a[2]) < 0.3 and pitch is None:
            pitch = name
    wheels = []
    for jid in range(1, pm.njoints):
        # A wheel: a continuous joint on the base itself (no joint between it
        # and the footprint), turning about the footprint's y axis.
        if pm.nqs[jid] != 2 or pm.nvs[jid] != 1 or jid in mount_side:
            continue
        if pm.parents[jid] != 0 and pm.parents[jid] not in footprint_side:
            continue
        a = axis(jid)
        p = world_T_footprint.actInv(data.oMi[jid]).translation
        if a is not None and abs(a[1]) > 0.95 and 0.01 < p[2] < 0.5:
            wheels.append(Wheel(pm.names[jid], float(np.sign(a[1])), float(p[1]), float(p[2])))
    if not (any(w.lateral > 0 for w in wheels) and any(w.lateral < 0 for w in wheels)):
        wheels = []  # not a differential drive we understand: report no wheels
    standing = {name: float(config.robot.standing_pose.get(name, 0.0)) for name in model.chain_joints}
    limits = {}
    for name in model.chain_joints:
        jid = pm.getJointId(name)
        lo, hi = pm.lowerPositionLimit[pm.idx_qs[jid]], pm.upperPositionLimit[pm.idx_qs[jid]]
        ok = pm.nqs[jid] == 1 and math.isfinite(lo) and math.isfinite(hi) and hi > lo
        limits[name] = Limits(float(lo), float(hi)) if ok else Limits(-math.inf, math.inf)
    label = robot if path.parent == robots_dir() and path.stem == robot else path.stem
    return SimRobot(label, config, model, yaw, pitch, wheels, standing, limits)



__all__ = ["ROBOTS", "SimRobot", "Wheel", "load_robot", "robot_config_path", "robots_dir"]
