"""rosbag2 MCAP writing, and opening any bag for reading (rosbags' AnyReader).

Writers write to ``<path>.partial`` and rename on close, so a session folder
that exists is always complete.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import TracebackType

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from estimator.io import messages as msgs
from estimator.errors import SessionError


class SessionWriter:
    """Write a session (rosbag2, MCAP storage, CDR) message by message.

    Messages may be written in any order; each is logged at its header stamp
    (or at ``log_time`` when given), so readers that go by stamp see them in
    stamp order whatever the writing order was.

    Args:
        path: the session folder to create; must not exist.
        overwrite: remove an existing folder first.
    """

    def __init__(self, path: str | Path, overwrite: bool = False) -> None:
        self.path = Path(path)
        if self.path.exists():
            if not overwrite:
                raise SessionError(f"{self.path} exists already: will not overwrite a session")
            shutil.rmtree(self.path)
        # The bag is written inside a hidden scratch folder, under its final
        # name (rosbag2 names the storage file after the folder), then moved.
        self._scratch = self.path.with_name(f".{self.path.name}.partial")
        if self._scratch.exists():
            shutil.rmtree(self._scratch)
        self._scratch.mkdir(parents=True)
        self._tmp = self._scratch / self.path.name
        self._writer = Writer(self._tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections: dict[str, object] = {}
        self.count = 0

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, kind: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()

    def connection(self, topic: str, msgtype: str) -> object:
        """The connection of a topic, added on first use."""
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=msgs.TYPESTORE)
            self._connections[topic] = conn
        return conn

    def write_raw(self, topic: str, msgtype: str, log_time: float, raw: bytes) -> None:
        """Write CDR bytes on a topic at a log time [s]."""
        t_ns = max(0, int(round(log_time * 1e9)))
        self._writer.write(self.connection(topic, msgtype), t_ns, raw)
        self.count += 1

    def device_pose(self, topic: str, stamp: float, frame_id: str, translation: np.ndarray,
                    quat_xyzw: np.ndarray, log_time: float | None = None) -> None:
        """A PoseStamped (``T_map_device``)."""
        raw = msgs.encode_pose_stamped(stamp, frame_id, translation, quat_xyzw)
        self.write_raw(topic, msgs.POSE_STAMPED, stamp if log_time is None else log_time, raw)

    def joint_state(self, topic: str, stamp: float, names: list[str] | tuple[str, ...],
                    positions: np.ndarray, log_time: float | None = None) -> None:
        """A JointState."""
        raw = msgs.encode_joint_state(stamp, names, positions)
        self.write_raw(topic, msgs.JOINT_STATE, stamp if log_time is None else log_time, raw)

    def odometry(self, topic: str, stamp: float, frame_id: str, child_frame_id: str,
                 translation: np.ndarray, quat_xyzw: np.ndarray, log_time: float | None = None) -> None:
        """An Odometry (``T_odom_footprint``)."""
        raw = msgs.encode_odometry(stamp, frame_id, child_frame_id, translation, quat_xyzw)
        self.write_raw(topic, msgs.ODOMETRY, stamp if log_time is None else log_time, raw)

    def plane(self, topic: str, log_time: float, coef: np.ndarray) -> None:
        """A Plane (it has no header: its time is the log time)."""
        self.write_raw(topic, msgs.PLANE, log_time, msgs.encode_plane(coef))

    def pose_with_covariance(self, topic: str, stamp: float, frame_id: str, translation: np.ndarray,
                             quat_xyzw: np.ndarray, covariance_ros: np.ndarray) -> None:
        """A PoseWithCovarianceStamped (covariance in ROS order and axes)."""
        raw = msgs.encode_pose_with_covariance(stamp, frame_id, translation, quat_xyzw, covariance_ros)
        self.write_raw(topic, msgs.POSE_WITH_COVARIANCE, stamp, raw)

    def close(self) -> Path:
        """Finish the file and move it into place."""
        self._writer.close()
        self._tmp.rename(self.path)
        self._scratch.rmdir()
        return self.path

    def abort(self) -> None:
        """Drop everything written (nothing half-written is left behind)."""
        try:
            self._writer.close()
        finally:
            shutil.rmtree(self._scratch, ignore_errors=True)
