"""Plain pose trajectories (TUM, CSV, OpenCV station pairs) in and out, and two of them as a session.

Three formats: two with one pose per line (stamps in seconds, metres,
quaternion xyzw) and one of matrices:

- TUM: ``stamp tx ty tz qx qy qz qw``, whitespace-separated, ``#`` comments
  (what ``evo`` reads and writes);
- CSV: ``t, x, y, z, qx, qy, qz, qw``, comma-separated, no header (the
  layout of the ETH Zurich hand-eye datasets);
- OpenCV YAML station pairs (``opencv``): 4x4 matrices ``T1_i`` (mount)
  and ``T2_i`` (device) of static stations i, no stamps (CamOdoCal's
  ``TransformPairsInput.yml``); station i gets the stamp i seconds.

``import_trajectories`` (the ``slamcal import`` command is
``timing.importing``'s) turns two of them, the mount's (``T_odom_mount``) and
the device's (``T_map_device``), into a session that ``slamcal calibrate`` reads:
``DIR/session`` (rosbag2 MCAP: ``/device/pose`` in frame ``map``,
``/mount/pose`` in frame ``odom``) and ``DIR/config.yaml`` (no robot.urdf).
Rows are sorted by stamp and repeated stamps dropped (the first row kept);
both are counted and reported.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import yaml

from estimator.config import Config, TopicsConfig, ValidationConfig
from estimator.core import poses
from estimator.core.events import Reason
from estimator.core.files import atomic_write_text
from estimator.core.samples import InputReport
from estimator.errors import InputError, SessionError
from estimator.io import validate
from estimator.io.bags import SessionWriter
from estimator.io.messages import PoseValue

log = logging.getLogger(__name__)

FORMATS = ("tum", "csv", "opencv")
# In an OpenCV-YAML file of hand-eye station pairs (CamOdoCal's TransformPairsInput.yml),
# T1_i is the robot (mount in base) and T2_i the sensor side (tag in camera) of station i.
OPENCV_PREFIX = {"mount": "T1", "device": "T2"}
DEVICE_FRAME = "map"  # header.frame_id of the imported device poses
MOUNT_FRAME = "odom"  # header.frame_id of the imported mount poses


def _parse_opencv(path: Path, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """Rows (K, 8) of the matrices ``<prefix>_<i>`` of an OpenCV YAML file, stamp = i [s]."""
    from scipy.spatial.transform import Rotation

    class _Loader(yaml.SafeLoader):
        pass

    _Loader.add_constructor(
        "tag:yaml.org,2002:opencv-matrix", lambda loader, node: loader.construct_mapping(node, deep=True),
    )
    try:
        text = path.read_text()
    except (FileNotFoundError, OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    body = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        data = yaml.load(body, Loader=_Loader)  # noqa: S506 - a SafeLoader with one extra tag
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not OpenCV YAML: {' '.join(str(exc).split())[:120]}") from None
    rows, lines = [], []
    for key, value in (data or {}).items():
        if not (isinstance(key, str) and key.startswith(prefix + "_") and key[len(prefix) + 1:].isdigit()):
            continue
        try:
            M = np.asarray(value["data"], dtype=float).reshape(4, 4)
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{path}: {key} is not a 4x4 opencv-matrix") from None
        if not np.all(np.isfinite(M)):
            raise InputError(f"{path}: {key} holds NaN or inf")
        q = Rotation.from_matrix(M[:3, :3]).as_quat()  # the nearest rotation to a noisy matrix
        index = int(key[len(prefix) + 1:])
        rows.append([float(index), *M[:3, 3], *q])
        lines.append(index)
    if not rows:
        raise InputError(f"{path}: no matrices named {prefix}_<i>")
    order = np.argsort([r[0] for r in rows])
    return np.array(rows)[order], np.array(lines)[order]


def _parse_rows(path: Path, fmt: str, role: str = "mount") -> tuple[np.ndarray, np.ndarray]:
    """The rows of a pose file in file order: (K, 8) values and (K,) line numbers.

    Raises:
        InputError: the file is missing or a line is not 8 finite numbers.
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown trajectory format '{fmt}' (known: {', '.join(FORMATS)})")
    if fmt == "opencv":
        return _parse_opencv(path, OPENCV_PREFIX[role])
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"trajectory file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    rows: list[list[float]] = []
    lines: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        body = line.split("#", 1)[0].strip() if fmt == "tum" else line.strip()
        if not body:
            continue
        fields = body.split() if fmt == "tum" else [f.strip() for f in body.split(",")]
        if len(fields) != 8:
            layout = "stamp tx ty tz qx qy qz qw" if fmt == "tum" else "t, x, y, z, qx, qy, qz, qw"
            raise InputError(f"{path}:{number}: expected 8 values ({layout}), got {len(fields)}: {line.strip()[:80]!r}")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise InputError(f"{path}:{number}: not a number in {line.strip()[:80]!r}") from None
        if not all(np.isfinite(values)):
            raise InputError(f"{path}:{number}: NaN or infinite value in {line.strip()[:80]!r}")
        rows.append(values)
        lines.append(number)
    if not rows:
        raise InputError(f"{path}: no poses in the file")
    return np.array(rows), np.array(lines)


def read_rows(path: Path, fmt: str, report: InputReport | None,
          config: ValidationConfig | None, role: str = "mount") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps (N,), translations (N, 3) and unit quaternions xyzw (N, 4), sorted and unique."""
    config = config or ValidationConfig()
    report = report if report is not None else InputReport()
    rows, lines = _parse_rows(path, fmt, role)
    topic = str(path)
    stamps = rows[:, 0]
    running = np.maximum.accumulate(stamps)
    for i in np.flatnonzero(stamps[1:] < running[:-1]) + 1:
        report.add(topic, float(stamps[i]), Reason.OUT_OF_ORDER,
                   f"line {lines[i]} comes after stamp {running[i - 1]:.6f}; sorted by stamp")
    order = np.argsort(stamps, kind="stable")
    rows, lines = rows[order], lines[order]
    repeat = np.zeros(len(rows), dtype=bool)
    repeat[1:] = rows[1:, 0] == rows[:-1, 0]
    for i in np.flatnonzero(repeat):
        report.add(topic, float(rows[i, 0]), Reason.DUPLICATE_STAMP, f"line {lines[i]} repeats a stamp; dropped")
    rows, lines = rows[~repeat], lines[~repeat]
    quats = np.empty((len(rows), 4))
    for i, row in enumerate(rows):
        probe = InputReport()
        value = validate.check_pose(PoseValue(float(row[0]), "file", row[1:4], row[4:8]), topic, probe, config)
        if value is None:
            reason = probe.rejections[0]
            raise InputError(f"{path}:{lines[i]}: {reason.reason.replace('_', ' ')}: {reason.detail}")
        report.merge(probe)
        quats[i] = value.quat_xyzw
    return rows[:, 0].copy(), rows[:, 1:4].copy(), quats


def read_trajectory(
    path: str | Path, fmt: str = "tum", report: InputReport | None = None,
    config: ValidationConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory T_parent_child from a TUM or CSV file, sorted, one pose per stamp.

    Rows out of stamp order are sorted (counted as ``out_of_order``), repeated
    stamps dropped keeping the first row (``duplicate_stamp``), quaternions
    normalised within ``quaternion_tolerance`` (``quaternion_normalised``).
    Events go to ``report`` under the file's path, by stamp.

    Returns:
        stamps (N,) [s], strictly increasing, and T (N, 4, 4) [m].

    Raises:
        InputError: a line that is not 8 finite numbers, or a quaternion that
            is zero or too far from unit length (naming the file and line).
    """
    stamps, t, q = read_rows(Path(path), fmt, report, config)
    return stamps, poses.from_tq(t, q).reshape(-1, 4, 4)


def read_tum(path: str | Path, report: InputReport | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A TUM file (``stamp tx ty tz qx qy qz qw``) as stamps (N,) [s] and T (N, 4, 4).

    See ``read_trajectory`` for sorting, duplicates and errors.
    """
    return read_trajectory(path, "tum", report)


def format_tum(
    stamps: np.ndarray, T: np.ndarray, header: str = "", *, stamps_ns: bool = False,
    decimals: int | None = None, name: str = "TUM",
) -> str:
    """The text of a TUM file (``stamp tx ty tz qx qy qz qw``, one pose per line): what ``write_tum`` writes.

    Args:
        stamps: (N,) [s], strictly increasing; with ``stamps_ns``, integer
            nanoseconds, written exactly as seconds with nine decimals.
        T: (N, 4, 4) transforms [m].
        header: optional comment text (each line written after ``# ``).
        stamps_ns: the stamps are integer nanoseconds.
        decimals: translations and quaternions in fixed point with this many
            decimals; None: the shortest form that reads back to the same float.
        name: the file named in errors.

    Raises:
        InputError: stamps not strictly increasing, or shapes that disagree.
    """
    stamps = np.asarray(stamps, dtype=np.int64 if stamps_ns else float).reshape(-1)
    T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
    if len(stamps) != len(T):
        raise InputError(f"{name}: {len(stamps)} stamps but {len(T)} poses")
    if np.any(np.diff(stamps) <= 0):
        raise InputError(f"{name}: TUM stamps must be strictly increasing")
    t, q = poses.to_tq(T)
    values = np.column_stack([t.reshape(-1, 3), q.reshape(-1, 4)]).tolist()
    if stamps_ns:
        stamp_text = [f"{s // 1_000_000_000}.{s % 1_000_000_000:09d}" for s in stamps.tolist()]
    else:
        stamp_text = [repr(s) for s in stamps.tolist()]
    number = repr if decimals is None else (lambda v: f"{v:.{decimals}f}")
    out = [f"# {line}\n" for line in header.splitlines()]
    out.extend(f"{s} " + " ".join(map(number, row)) + "\n" for s, row in zip(stamp_text, values))
    return "".join(out)


def write_tum(
    path: str | Path, stamps: np.ndarray, T: np.ndarray, header: str = "", *, stamps_ns: bool = False,
    decimals: int | None = None,
) -> Path:
    """Write a trajectory T_parent_child as TUM, atomically (temp file + rename).

    Numbers are written in the shortest form that reads back to the same
    float, so a round trip is exact (``format_tum`` for the other forms).

    Args:
        path: the file to write (replaced if it exists).
        stamps: (N,) [s], strictly increasing (integer nanoseconds with ``stamps_ns``).
        T: (N, 4, 4) transforms [m].
        header: optional comment text (each line written after ``# ``).
        stamps_ns: the stamps are integer nanoseconds, written exactly as seconds with nine decimals.
        decimals: translations and quaternions in fixed point with this many
            decimals; None: the shortest form that reads back to the same float.

    Raises:
        InputError: stamps not strictly increasing, or shapes that disagree.
    """
    path = Path(path)
    atomic_write_text(path, format_tum(stamps, T, header, stamps_ns=stamps_ns, decimals=decimals, name=str(path)))
    return path


def import_trajectories(
    mount: str | Path, device: str | Path, fmt: str, out: str | Path, force: bool = False,
    report: InputReport | None = None, time_offset: float = 0.0,
) -> Path:
    """Two trajectories into a session ``out/session`` and its config ``out/config.yaml``.

    Args:
        mount: T_odom_mount, the robot side (a file in ``fmt``).
        device: T_map_device, the SLAM device (a file in ``fmt``).
        fmt: ``tum`` or ``csv``.
        out: the folder to write into (created).
        force: replace an existing ``session`` and ``config.yaml`` there.
        report: filled with the rows sorted, de-duplicated or normalised.
        time_offset: device clock minus mount clock [s] (calib.yaml's ``time_offset``):
            the mount stamps are written plus this, on the device clock. 0: as they are
            (``slamcal calibrate`` finds the offset itself); see ``timing.importing.estimate_import_offset``.

    Returns:
        The session folder.

    Raises:
        InputError: a bad line (file and line named); nothing is written.
        SessionError: the output exists and ``force`` is off.
    """
    mount, device, out = Path(mount), Path(device), Path(out)
    report = report if report is not None else InputReport()
    session = out / "session"
    config_path = out / "config.yaml"
    if not force:
        for existing in (session, config_path):
            if existing.exists():
                raise SessionError(f"{existing} exists already (use --force to replace it)")
    mount_stamps, mount_t, mount_q = read_rows(mount, fmt, report, None, "mount")
    device_stamps, device_t, device_q = read_rows(device, fmt, report, None, "device")
    mount_stamps = mount_stamps + float(time_offset)
    topics = TopicsConfig()
    out.mkdir(parents=True, exist_ok=True)
    with SessionWriter(session, overwrite=force) as writer:
        for topic, frame, stamps, t, q in (
            (topics.device_pose, DEVICE_FRAME, device_stamps, device_t, device_q),
            (topics.mount_pose, MOUNT_FRAME, mount_stamps, mount_t, mount_q),
        ):
            for k in range(len(stamps)):
                writer.device_pose(topic, float(stamps[k]), frame, t[k], q[k])
    text = (
        "# slamcal config of a session made by `slamcal import` from two plain trajectories:\n"
        f"#   {topics.mount_pose} (T_odom_mount, frame '{MOUNT_FRAME}'): {mount.resolve()}\n"
        f"#   {topics.device_pose} (T_map_device, frame '{DEVICE_FRAME}'): {device.resolve()}\n"
        "# There is no robot.urdf, so no footprint: only `slamcal calibrate` applies.\n"
    )
    if time_offset:
        text += f"# The mount stamps were written plus {float(time_offset):.6f} s (device - mount clock).\n"
    body = {"robot": {"urdf": None, "mount_frame": "mount"},
            "topics": {"device_pose": topics.device_pose, "mount_pose": topics.mount_pose}}
    if fmt == "opencv":
        # Static stations one second apart: neither a gap nor a jump between them.
        text += "# Static stations (stamp = station number, s): gaps and jump checks relaxed.\n"
        body["validation"] = {"max_gap": 1.5, "jump_speed": 1.0e6, "jump_angular_speed": 1.0e6}
    atomic_write_text(config_path, text + yaml.safe_dump(body, sort_keys=False))
    Config.from_yaml(config_path)  # what we wrote must read back
    log.info("imported %d mount and %d device poses into %s", len(mount_stamps), len(device_stamps), session)
    return session


__all__ = ["FORMATS", "format_tum", "import_trajectories", "read_rows", "read_trajectory", "read_tum", "write_tum"]
