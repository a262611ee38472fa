"""rosbag2 writing, all of it: MCAP storage, CDR messages.

- ``SessionWriter`` writes a whole session (the simulator, ``slamcal import``,
  ``slamcal smooth``): inside a hidden ``.<name>.partial`` folder, renamed on
  close, so a session folder that exists is always complete.
- ``SplitBagWriter`` writes a session in closed splits (``slamcal record``):
  the folder exists from the start and its ``metadata.yaml`` lists the splits
  closed so far, so a recording killed at any moment is a readable session up
  to its last closed split.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import yaml
from rosbags.rosbag2 import StoragePlugin, Writer

from estimator.core.files import atomic_write_text
from estimator.core.plain import to_plain
from estimator.errors import SessionError
from estimator.io import messages as msgs

ROSBAG2_VERSION = 9  # the rosbag2 metadata version written


def _open_mcap(folder: Path) -> Writer:
    """An open rosbag2 writer (MCAP storage) of a new bag folder."""
    writer = Writer(folder, version=ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    return writer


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
        self._writer = _open_mcap(self._tmp)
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
                    quat_xyzw: np.ndarray, log_time: float | None = None, stamp_ns: int | None = None) -> None:
        """A PoseStamped (``map_T_device``); ``stamp_ns``: the header stamp exactly [ns] (else ``stamp`` rounded)."""
        raw = msgs.encode_pose_stamped(stamp, frame_id, translation, quat_xyzw, stamp_ns=stamp_ns)
        self.write_raw(topic, msgs.POSE_STAMPED, stamp if log_time is None else log_time, raw)

    def joint_state(self, topic: str, stamp: float, names: list[str] | tuple[str, ...],
                    positions: np.ndarray, log_time: float | None = None, stamp_ns: int | None = None) -> None:
        """A JointState (``stamp_ns``: as for ``device_pose``)."""
        raw = msgs.encode_joint_state(stamp, names, positions, stamp_ns=stamp_ns)
        self.write_raw(topic, msgs.JOINT_STATE, stamp if log_time is None else log_time, raw)

    def odometry(self, topic: str, stamp: float, frame_id: str, child_frame_id: str,
                 translation: np.ndarray, quat_xyzw: np.ndarray, log_time: float | None = None,
                 stamp_ns: int | None = None) -> None:
        """An Odometry (``odom_T_footprint``; ``stamp_ns``: as for ``device_pose``)."""
        raw = msgs.encode_odometry(stamp, frame_id, child_frame_id, translation, quat_xyzw, stamp_ns=stamp_ns)
        self.write_raw(topic, msgs.ODOMETRY, stamp if log_time is None else log_time, raw)

    def plane(self, topic: str, log_time: float, coef: np.ndarray) -> None:
        """A Plane (it has no header: its time is the log time)."""
        self.write_raw(topic, msgs.PLANE, log_time, msgs.encode_plane(coef))

    def pose_with_covariance(self, topic: str, stamp: float, frame_id: str, translation: np.ndarray,
                             quat_xyzw: np.ndarray, covariance_ros: np.ndarray, stamp_ns: int | None = None) -> None:
        """A PoseWithCovarianceStamped (covariance in ROS order and axes; ``stamp_ns`` as for ``device_pose``)."""
        raw = msgs.encode_pose_with_covariance(stamp, frame_id, translation, quat_xyzw, covariance_ros,
                                               stamp_ns=stamp_ns)
        self.write_raw(topic, msgs.POSE_WITH_COVARIANCE, stamp, raw)

    def transforms(self, topic: str, log_time: float,
                   transforms: list[tuple[float, str, str, np.ndarray, np.ndarray]]) -> None:
        """A TFMessage: (stamp, parent, child, translation, quaternion xyzw) each (``messages.encode_tf_message``)."""
        self.write_raw(topic, msgs.TF_MESSAGE, log_time, msgs.encode_tf_message(transforms))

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


class SplitBagWriter:
    """A rosbag2 MCAP session written in closed splits, readable after a crash.

    Finished splits ``<out>/<name>_<i>.mcap`` are listed in ``metadata.yaml``
    (rewritten atomically after each one); the open split is written inside
    ``<out>/.partial/`` and moved into place when closed.

    Args:
        out: the session folder to create (must not exist, or be empty).
        split_every: close a split after this many seconds [s]; 0 = one file,
            closed at the end only.
    """

    def __init__(self, out: str | Path, split_every: float = 5.0) -> None:
        self.out = Path(out)
        if self.out.exists() and (not self.out.is_dir() or any(self.out.iterdir())):
            raise SessionError(f"{self.out} exists already: will not overwrite a session")
        self.out.mkdir(parents=True, exist_ok=True)
        self.split_every = float(split_every)
        self._partial = self.out / ".partial"
        self._writer: Writer | None = None
        self._conns: dict[tuple[str, str], object] = {}
        self._index = 0
        self._opened_at = 0.0
        self._files: list[dict[str, Any]] = []  # the closed splits, as metadata.yaml lists them
        self._topics: dict[tuple[str, str], dict[str, Any]] = {}
        self.count = 0
        self._write_metadata()

    def _open_split(self) -> None:
        self._partial.mkdir(exist_ok=True)
        folder = self._partial / f"{self.out.name}_{self._index}"
        if folder.exists():
            shutil.rmtree(folder)
        self._writer = _open_mcap(folder)
        self._conns = {}
        self._opened_at = time.monotonic()

    def write(self, topic: str, msgtype: str, t_ns: int, raw: bytes) -> None:
        """One message at a log time [ns]."""
        if self._writer is None:
            self._open_split()
        assert self._writer is not None
        conn = self._conns.get((topic, msgtype))
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=msgs.TYPESTORE)
            self._conns[(topic, msgtype)] = conn
        self._writer.write(conn, max(0, int(t_ns)), raw)
        self.count += 1

    @property
    def files(self) -> int:
        """Storage files closed so far."""
        return len(self._files)

    def due(self) -> bool:
        """True when the open split is older than ``split_every``."""
        return (self._writer is not None and self.split_every > 0
                and time.monotonic() - self._opened_at >= self.split_every)

    def close_split(self) -> None:
        """Finish the open split, move it into place and list it in metadata.yaml."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        writer.close()
        folder = Path(writer.path)
        meta = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        name = f"{self.out.name}_{self._index}.mcap"
        (folder / f"{folder.name}.mcap").replace(self.out / name)
        shutil.rmtree(folder, ignore_errors=True)
        for entry in meta["topics_with_message_count"]:
            tm = entry["topic_metadata"]
            key = (tm["name"], tm["type"])
            if key in self._topics:
                self._topics[key]["message_count"] += entry["message_count"]
            else:
                self._topics[key] = {"topic_metadata": tm, "message_count": entry["message_count"]}
        file_entry = dict(meta["files"][0])
        file_entry["path"] = name
        self._files.append(file_entry)
        self._index += 1
        self._write_metadata()

    def _write_metadata(self) -> None:
        start = min((f["starting_time"]["nanoseconds_since_epoch"] for f in self._files), default=0)
        end = max((f["starting_time"]["nanoseconds_since_epoch"] + f["duration"]["nanoseconds"]
                   for f in self._files), default=0)
        info = {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "relative_file_paths": [f["path"] for f in self._files],
            "duration": {"nanoseconds": max(0, end - start)},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(f["message_count"] for f in self._files),
            "topics_with_message_count": list(self._topics.values()),
            "compression_format": "",
            "compression_mode": "",
            "files": self._files,
            "custom_data": None,
            "ros_distro": "rosbags",
        }
        atomic_write_text(self.out / "metadata.yaml",
                          yaml.safe_dump(to_plain({"rosbag2_bagfile_information": info}), sort_keys=False))

    def close(self) -> Path:
        """Finish the last split; the session folder is complete."""
        self.close_split()
        shutil.rmtree(self._partial, ignore_errors=True)
        return self.out


__all__ = ["ROSBAG2_VERSION", "SessionWriter", "SplitBagWriter"]
