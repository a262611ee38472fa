"""Clock offset and joint-state latency of a recorded session, estimated from its motion.

Signs (one convention everywhere in slamcal):

- ``time_offset`` [s] = device clock minus robot clock (calib.yaml; the
  interface reference (docs/interface.md)): a robot stamp ``u`` (joints,
  odometry, /mount/pose) is device time ``u + time_offset``. The simulator's
  ``SimOptions.clock_offset`` (and ``slamcal simulate --clock-offset``) is
  robot minus device: ``time_offset = -clock_offset``.
- ``joint_latency`` [s]: a joint state stamped ``u`` reports the joints of
  robot time ``u - joint_latency`` (the simulator's ``lag``, same sign).
- Internally a robot stream's *shift* is what is added to its stamps to put
  them on the device clock: ``time_offset`` for odometry and /mount/pose,
  ``time_offset - joint_latency`` for joint states
  (``estimator.io.session.align`` applies exactly these).

Method (``estimate_timing``; the search on the rotations is ``timing.search``'s):

1. One common shift first: the device orientation against the robot side's
   (odometry times the kinematics, or /mount/pose): the coarse search, its
   candidates and the configured value refined, the best one kept.
2. Joints vs odometry: with a URDF the mount turns by odometry and joints;
   when both turn, their shifts are separate parameters (clock offset and
   joint latency both observed). With the base still (or no /odom) only the
   joint stream's shift (offset - latency) is seen: it is split by the bag's
   own hint (the median of log time minus header stamp per topic: a
   recorder's clock against each sender's, good to the transport delay), and
   a joint shift more than ``time.max_joint_latency`` from that is taken for
   a clock offset. Two plain trajectories have one shift: the offset.
3. Weak evidence: a correlation below ``time.min_correlation``, too little
   rotation, or a refined std above ``time.max_std`` keeps the configured
   value (default 0: synchronised) and says why (calib.yaml ``time_sync.reason``).

calib.yaml (``Timing.as_extra``; read back by
``core.calibration.CalibrationTiming``): ``time_offset``,
``time_offset_std``, ``joint_latency``, ``joint_latency_std`` [s] (std null:
not measured from the motion), and ``time_sync``: where each value came from
(``motion``, ``log_times``, ``config``), the coarse correlation and
candidates, the median rotation residual of the fine pairs [rad], and their
R_X alone (``short_pair_rotation_xyzw``, a diagnostic).

Apart from ``apply_calibration_timing``, nothing here reads files:
``estimate_timing`` takes ``estimator.io.session.SessionStreams``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.config import Config
from estimator.core.calibration import Calibration, CalibrationTiming
from estimator.core.events import Event
from estimator.core.kinematics import RobotModel
from estimator.core.poses import max_angle_from_first
from estimator.core.samples import Samples
from estimator.io.session import SessionStreams, Stream, align, interpolate_joints, jump_stretches, read_streams
from estimator.timing.search import search_offset
from estimator.timing.tracks import RobotSide, RotationTrack

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Timing(CalibrationTiming):
    """How the robot streams are put on the device clock, where each value came from, and the evidence.

    The fields of ``core.calibration.CalibrationTiming`` (the offset and
    latency [s], their stds, their sources: ``motion``, ``log_times`` (the
    bag's receive times; the motion could not tell), ``config`` (kept: the
    configured value), ``none`` (no joint stream)), and:

    Attributes:
        details: diagnostics written under ``time_sync`` in calib.yaml.
    """

    details: dict[str, Any] = field(default_factory=dict)

    def as_extra(self) -> dict[str, Any]:
        """The calib.yaml keys (``Calibration.extra``)."""
        out: dict[str, Any] = {"time_offset": float(self.time_offset), "time_offset_std": _opt(self.time_offset_std)}
        if self.joint_latency_source != "none":
            out["joint_latency"] = float(self.joint_latency)
            out["joint_latency_std"] = _opt(self.joint_latency_std)
        out["time_sync"] = {"time_offset_source": self.time_offset_source,
                            "joint_latency_source": self.joint_latency_source, **self.details}
        return out

    def summary(self) -> str:
        """One line for the CLI."""
        def pm(std: float | None) -> str:
            return f" +- {std * 1e3:.2g} ms" if std is not None else ""

        line = (f"time offset (device - robot clock): {self.time_offset:+.4f} s{pm(self.time_offset_std)}"
                f" ({self.time_offset_source})")
        if self.joint_latency_source != "none":
            line += (f"; joint latency: {self.joint_latency:+.4f} s{pm(self.joint_latency_std)}"
                     f" ({self.joint_latency_source})")
        corr = self.details.get("correlation")
        if corr is not None:
            line += f"; rotation-speed correlation {corr:.2f}"
        return line


def _opt(v: float | None) -> float | None:
    return None if v is None else float(v)


def timing_from_calibration(calibration: Calibration | Mapping[str, Any]) -> Timing:
    """The timing a calibration holds (``time_offset``, ``joint_latency`` [s]; 0 when absent).

    Args:
        calibration: a ``core.calibration.Calibration`` or its ``extra`` mapping
            (read by ``core.calibration.CalibrationTiming.from_extra``).
    """
    extra = getattr(calibration, "extra", calibration) or {}
    return Timing(**dataclasses.asdict(CalibrationTiming.from_extra(extra)))


def apply_calibration_timing(session: str | Path | SessionStreams, config: Config,
                             calibration: Calibration | Mapping[str, Any], robot: RobotModel | None = None) -> Samples:
    """Samples of a session aligned with the clock offset and joint latency of a calibration.

    Args:
        session: a session path (bag) or ``estimator.io.session.SessionStreams``.
        config: the slamcal config.
        calibration: a ``core.calibration.Calibration`` (or its ``extra`` mapping).
        robot: the kinematics (built from the config when None).

    Returns:
        ``estimator.core.samples.Samples`` on the device clock.
    """
    streams = session if isinstance(session, SessionStreams) else read_streams(Path(session), config, robot)
    timing = timing_from_calibration(calibration)
    return align(streams, config, timing.time_offset, timing.joint_latency)


# --------------------------------------------------------------------------- sessions


def _device_track(streams: SessionStreams, max_gap: float) -> RotationTrack:
    """map_R_device at the device stamps, the poses inside relocalization jumps left out (every event a break)."""
    dev = streams.device
    keep = np.ones(len(dev.stamps), dtype=bool)
    for start, end in jump_stretches(dev):
        keep[start:end] = False  # in a wrong map frame
    breaks = np.array([v != Event.OK for v in dev.verdicts], dtype=bool)
    # A dropped stretch (inside a jump) is a break for the sample after it.
    dropped_before = np.zeros(len(keep), dtype=bool)
    dropped_before[1:] = ~keep[:-1]
    breaks |= dropped_before
    idx = np.flatnonzero(keep)
    quat = np.array([dev.values[i].quat_xyzw for i in idx])
    return RotationTrack(dev.stamps[idx], quat, breaks[idx], max_gap)


def _pose_track(stream: Stream, max_gap: float) -> RotationTrack:
    """parent_R_child of a pose stream at its stamps (a gap is a break)."""
    quat = np.array([v.quat_xyzw for v in stream.values])
    breaks = np.array([v == Event.GAP for v in stream.verdicts], dtype=bool)
    return RotationTrack(stream.stamps, quat, breaks, max_gap)


def _joint_track(stream: Stream, robot: RobotModel, max_gap: float) -> RotationTrack:
    """footprint_R_mount(q) at the joint stamps (thinned to 5 ms; a gap is a break)."""
    st = stream.stamps
    keep = np.ones(len(st), dtype=bool)
    if len(st) > 2:
        last = -np.inf
        for k, t in enumerate(st):
            if t - last >= 0.005:
                last = t
            else:
                keep[k] = False
    at = st[keep]
    names, q = interpolate_joints(stream, at)
    F = robot.footprint_T_mount_batch(names, q)
    breaks = np.array([v == Event.GAP for v in stream.verdicts], dtype=bool)[keep]
    return RotationTrack(at, Rotation.from_matrix(F[:, :3, :3]).as_quat(), breaks, max_gap)


def _moves(track: RotationTrack | None, min_rotation: float = 0.05) -> bool:
    """The track turns by at least ``min_rotation`` [rad] from its first orientation somewhere."""
    return track is not None and max_angle_from_first(track.quat_xyzw) >= min_rotation


def _log_hint(streams: SessionStreams, config: Config, robot_topic: str) -> float | None:
    """The time_offset [s] the bag's receive times suggest, or None."""
    lag = streams.log_minus_stamp
    dev_topic = config.topics.device_pose
    if dev_topic not in lag or robot_topic not in lag:
        return None
    # log - stamp = recorder - sender clock (+ transport): the difference is device - robot.
    return lag[robot_topic] - lag[dev_topic]


def estimate_timing(streams: SessionStreams, config: Config) -> Timing:
    """Clock offset and joint latency of a session's streams (``estimator.io.session.SessionStreams``).

    See the module docstring for the method and the rules for weak evidence.
    """
    tcfg = config.time
    has_joints = streams.robot is not None and streams.joints is not None
    no_latency = "config" if has_joints else "none"
    latency0 = tcfg.joint_latency if has_joints else 0.0

    def kept(details: dict[str, Any]) -> Timing:
        return Timing(tcfg.offset, None, latency0, None, "config", no_latency, details)

    if not tcfg.estimate:
        return kept({"estimated": False})
    max_gap = config.validation.max_gap
    device = _device_track(streams, max_gap)
    tracks: list[RotationTrack] = []
    names: list[str] = []
    if streams.robot is None:
        tracks.append(_pose_track(streams.mount, max_gap))
        names.append("mount")
    else:
        if streams.odom is not None:
            tracks.append(_pose_track(streams.odom, max_gap))
            names.append("odom")
        if streams.joints is not None:
            tracks.append(_joint_track(streams.joints, streams.robot, max_gap))
            names.append("joints")
    if not tracks:
        return kept({"reason": "no robot stream"})
    moving = dict(zip(names, (_moves(tr) for tr in tracks)))
    if not any(moving.values()):
        return kept({"reason": "the robot side never turns"})
    robot = RobotSide(tracks, names)
    # Prior shifts (stamp -> device time) of each stream: the configured timing.
    prior = {"mount": tcfg.offset, "odom": tcfg.offset, "joints": tcfg.offset - tcfg.joint_latency}
    first_moving = next(n for n in names if moving[n])
    # One common shift first: coarse search, candidates, the best refined.
    est, fit, problem = search_offset(device, robot, tcfg, prior[first_moving])
    details: dict[str, Any] = {
        "correlation": None if not math.isfinite(est.correlation) else round(float(est.correlation), 4),
        "candidates": [[round(o, 4), round(c, 4)] for o, c in est.candidates],
        "streams": names,
    }
    if fit is None or not est.accepted:
        details["reason"] = est.reason
        log.info("time offset not estimated: %s; keeping %.4f s", est.reason, tcfg.offset)
        return kept(details)
    details["rotation_residual_median"] = round(fit.median, 6)
    details["pairs"] = fit.valid_pairs
    details["short_pair_rotation_xyzw"] = [round(float(v), 6) for v in fit.mean_R_X]
    shift = float(fit.shifts[0])
    std = est.std
    if names == ["mount"]:
        return Timing(shift, std, 0.0, None, "motion", "none", details)
    if moving.get("odom") and moving.get("joints"):
        # Odometry and joints both turn the mount: their shifts apart (offset and latency both seen).
        fit2 = problem.fit(fit.shifts.copy(), np.eye(2), R_X0=fit.R_X)
        if fit2 is not None:
            C = fit2.cov
            sd = np.sqrt(np.maximum(np.diag(C), 0.0))
            lat_sd = math.sqrt(max(C[0, 0] + C[1, 1] - 2 * C[0, 1], 0.0))
            if sd[0] <= tcfg.max_std and lat_sd <= tcfg.max_std:
                details["rotation_residual_median"] = round(fit2.median, 6)
                details["separate_shifts"] = True
                s_odom, s_joint = float(fit2.shifts[0]), float(fit2.shifts[1])
                return Timing(s_odom, float(sd[0]), s_odom - s_joint, lat_sd, "motion", "motion", details)
            details["separate_shifts"] = False
            details["separate_std"] = [round(float(sd[0]), 6), round(lat_sd, 6)]
        details["latency_note"] = "odometry and joints could not be told apart: one common shift, the latency kept"
        return Timing(shift, std, latency0, None, "motion", "config", details)
    if moving.get("odom"):
        # Only the base turns: the offset is seen, the latency is not.
        return Timing(shift, std, latency0, None, "motion", no_latency, details)
    # Only the joints turn the mount: one shift, offset - latency; split by the bag's receive times.
    hint = _log_hint(streams, config, config.topics.joint_states)
    offset = hint if hint is not None else tcfg.offset
    source = "log_times" if hint is not None else "config"
    latency = offset - shift
    if abs(latency) > tcfg.max_joint_latency:
        details["latency_note"] = (f"joint shift {shift:+.4f} s is {latency:+.4f} s from the {source} offset, "
                                   f"beyond max_joint_latency: taken as a clock offset")
        return Timing(shift, std, latency0, None, "motion", "config", details)
    details["latency_note"] = ("no base rotation: only offset - latency is seen; the offset is "
                               + ("the bag's receive-time hint" if hint is not None else "the configured one"))
    return Timing(offset, None, latency, std, source, "motion", details)


__all__ = ["Timing", "apply_calibration_timing", "estimate_timing", "timing_from_calibration"]
