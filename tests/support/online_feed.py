"""Feed a recorded session to an ``OnlineEstimator`` in log (arrival) order, as the daemon would, without Zenoh.

The daemon's own path (Zenoh, validation, hold-back) is tested through real
sessions elsewhere; this drives the estimator alone, synchronously (solve and
timing refinement after every pose), so that a test can follow the estimates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from estimator.config import Config
from estimator.core.calibration import Calibration
from estimator.core.interface import DevicePose, FloorSample, JointSample, OdomSample
from estimator.core.poses import matrix_from_tq
from estimator.io import messages as msgs
from estimator.solve.online import OnlineEstimator
from tests.support.loaded import truth_errors


@dataclass
class Fed:
    estimator: OnlineEstimator
    stamps: np.ndarray
    map_T_footprint: np.ndarray
    # (device stamp, time_offset, joint_latency, offset std, latency std) after each change
    trace: list[tuple[float, float, float, float, float]] = field(default_factory=list)

    def horizontal_errors(self, folder: Path) -> np.ndarray:
        return truth_errors(folder, self.stamps, self.map_T_footprint)


def feed_session(folder: Path, config: Config, calibration: Calibration | None,
                 estimator: OnlineEstimator | None = None, first_event: str = "ok") -> Fed:
    """The answers to every device pose; ``first_event`` marks the first of each stream (e.g. ``clock_reset``)."""
    est = estimator or OnlineEstimator(config, calibration, background=False)
    first = {topics_key: first_event for topics_key in ("joints", "odom", "device")}
    topics = config.topics
    stamps, answers, trace = [], [], []
    with AnyReader([Path(folder) / "session"]) as reader:
        for con, _, raw in reader.messages():
            m = reader.deserialize(raw, con.msgtype)
            if con.topic == topics.joint_states:
                est.on_joints(JointSample(msgs.seconds_of(m.header.stamp), tuple(m.name),
                                          np.asarray(m.position, dtype=float), first.pop("joints", "ok")))
            elif con.topic == topics.odom:
                p = msgs.pose_from_msg(m)
                est.on_odom(OdomSample(msgs.seconds_of(m.header.stamp), "odom", "base_footprint",
                                       matrix_from_tq(p.translation, p.quat_xyzw), first.pop("odom", "ok")))
            elif con.topic == topics.floor:
                est.on_floor(FloorSample(0.0, np.asarray(m.coef, dtype=float)))
            elif con.topic == topics.device_pose:
                p = msgs.pose_from_msg(m)
                stamp = msgs.seconds_of(m.header.stamp)
                answer = est.on_device_pose(DevicePose(stamp, "map", matrix_from_tq(p.translation, p.quat_xyzw),
                                                       first.pop("device", "ok")))
                stamps.append(stamp)
                answers.append(answer.map_T_footprint)
                est.solve()
                if est.update_timing():
                    trace.append((stamp, est.time_offset, est.joint_latency, *est.clock.stds()))
    return Fed(est, np.array(stamps), np.array(answers), trace)
