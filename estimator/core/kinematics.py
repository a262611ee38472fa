"""Robot kinematics from a URDF, through Pinocchio: footprint_T_mount(q).

Joints are looked up by name, never by order; continuous joints (wheels)
take two configuration values (cos, sin) in Pinocchio and one angle here.
Joints a JointState does not report keep the config's ``standing_pose``
value, else Pinocchio's neutral value.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pinocchio as pin

from estimator.config import RobotConfig
from estimator.errors import ConfigError

log = logging.getLogger(__name__)


class RobotModel:
    """The kinematic chain between the footprint and the mount link.

    Args:
        config: the ``robot`` section of the config (urdf, frame names, standing pose).
    """

    def __init__(self, config: RobotConfig) -> None:
        if config.urdf is None:
            raise ConfigError("robot.urdf: no URDF given (two-trajectory sessions have no kinematics)")
        self.urdf = Path(config.urdf)
        try:
            self.model = pin.buildModelFromUrdf(str(self.urdf))
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"robot.urdf: cannot load {self.urdf}: {str(exc).splitlines()[0][:160]}") from None
        self.data = self.model.createData()
        self.mount_frame = config.mount_frame
        self.footprint_frame = config.footprint_frame
        self._mount_id = self._frame_id(config.mount_frame, "robot.mount_frame")
        self._footprint_id = self._frame_id(config.footprint_frame, "robot.footprint_frame")
        # Name -> (first configuration index, number of configuration values).
        self._joints: dict[str, tuple[int, int]] = {}
        for jid in range(1, self.model.njoints):
            nq = self.model.nqs[jid]
            if nq in (1, 2) and self.model.nvs[jid] == 1:
                self._joints[self.model.names[jid]] = (self.model.idx_qs[jid], nq)
        self._q0 = pin.neutral(self.model)
        for name, value in config.standing_pose.items():
            if name not in self._joints:
                raise ConfigError(f"robot.standing_pose: the URDF {self.urdf.name} has no joint '{name}'")
            self._set(self._q0, name, float(value))
        self.chain_joints = self._chain_joints()

    def _frame_id(self, name: str, key: str) -> int:
        if not self.model.existFrame(name):
            raise ConfigError(f"{key}: the URDF {self.urdf.name} has no frame '{name}'")
        return self.model.getFrameId(name)

    def _chain_joints(self) -> tuple[str, ...]:
        """Names of the joints between the footprint and the mount (those that move X's base)."""

        def ancestors(frame_id: int) -> list[int]:
            out = []
            jid = self.model.frames[frame_id].parentJoint
            while jid > 0:
                out.append(jid)
                jid = self.model.parents[jid]
            return out

        a = set(ancestors(self._mount_id))
        b = set(ancestors(self._footprint_id))
        return tuple(self.model.names[j] for j in sorted(a ^ b) if self.model.names[j] in self._joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Every 1-DoF joint of the model (revolute, prismatic, continuous)."""
        return tuple(self._joints)

    def has_joint(self, name: str) -> bool:
        """True when the URDF has a 1-DoF joint of this name."""
        return name in self._joints

    def _set(self, q: np.ndarray, name: str, value: float) -> None:
        idx, nq = self._joints[name]
        if nq == 1:
            q[idx] = value
        else:
            q[idx] = np.cos(value)
            q[idx + 1] = np.sin(value)

    def configuration(self, positions: dict[str, float]) -> np.ndarray:
        """A Pinocchio configuration vector from joint positions by name.

        Raises:
            ConfigError: a name the URDF lacks.
        """
        q = self._q0.copy()
        for name, value in positions.items():
            if name not in self._joints:
                raise ConfigError(f"joint '{name}' is not in the URDF {self.urdf.name}")
            self._set(q, name, value)
        return q

    def footprint_T_mount(self, positions: dict[str, float] | np.ndarray) -> np.ndarray:
        """The mount link in the footprint frame, (4, 4), for one set of joint positions.

        Args:
            positions: joint positions by name [rad, m], or a full Pinocchio
                configuration vector.
        """
        q = positions if isinstance(positions, np.ndarray) else self.configuration(positions)
        pin.framesForwardKinematics(self.model, self.data, q)
        world_T_mount = self.data.oMf[self._mount_id]
        world_T_footprint = self.data.oMf[self._footprint_id]
        return (world_T_footprint.actInv(world_T_mount)).homogeneous

    def chain_positions(self, positions: dict[str, float]) -> np.ndarray:
        """The positions of ``chain_joints`` (in that order): given by name, else the standing pose."""
        out = np.empty(len(self.chain_joints))
        for i, name in enumerate(self.chain_joints):
            if name in positions:
                out[i] = float(positions[name])
                continue
            idx, nq = self._joints[name]
            out[i] = self._q0[idx] if nq == 1 else math.atan2(self._q0[idx + 1], self._q0[idx])
        return out

    def footprint_T_mount_batch(self, names: tuple[str, ...], positions: np.ndarray) -> np.ndarray:
        """footprint_T_mount for N samples of the same joints, (N, 4, 4).

        Args:
            names: the joint names, one per column of ``positions``.
            positions: (N, len(names)) [rad, m].
        """
        for name in names:
            if name not in self._joints:
                raise ConfigError(f"joint '{name}' is not in the URDF {self.urdf.name}")
        positions = np.asarray(positions, dtype=float)
        out = np.empty((len(positions), 4, 4))
        # Only the joints on the footprint-mount chain change the answer.
        cols = [(i, self._joints[n]) for i, n in enumerate(names) if n in self.chain_joints]
        q = self._q0.copy()
        for k, row in enumerate(positions):
            for i, (idx, nq) in cols:
                if nq == 1:
                    q[idx] = row[i]
                else:
                    q[idx] = np.cos(row[i])
                    q[idx + 1] = np.sin(row[i])
            out[k] = self.footprint_T_mount(q)
        return out
