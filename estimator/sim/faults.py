"""The faults scenario's bad input: bidir's session with every kind of fault injected, each recorded.

``inject_faults`` corrupts device poses (NaN, inf, a zero or a non-unit
quaternion), writes one twice, logs some out of stamp order, names a joint
the URDF does not have, drops a second of device poses (a gap), moves the
map for a moment (a SLAM relocalization jump) and leaves device poses
outside the joint span; ``truth/scenario.yaml`` lists each ``Fault`` by
stamp. Nothing here is random but the jump's direction, drawn by the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.core import poses
from estimator.sim.sampling import transform
from factors import tangent_basis

UNKNOWN_JOINT = "no_such_joint"


@dataclass
class Fault:
    """One injected fault: its kind, topic, stamp and what was done."""

    kind: str
    topic: str
    stamp_ns: int
    detail: str

    def as_dict(self) -> dict[str, Any]:
        """As truth/scenario.yaml lists it (stamp in seconds)."""
        return {"kind": self.kind, "topic": self.topic, "stamp": self.stamp_ns / 1e9, "detail": self.detail}


def inject_faults(device: list, joints: list, dev_t: np.ndarray, joint_true: np.ndarray, t_end: float,
                  start_ns: int, normal: np.ndarray, jump_dir: float) -> tuple[list, list[Fault], list[list[float]]]:
    """Every kind of bad input of the faults scenario, each recorded with its stamp.

    Args:
        device: device records ``[stamp ns, log ns, translation, quat_xyzw]``, changed in place
            (one duplicate appended).
        joints: joint-state records ``[stamp ns, log ns, names, values]``, changed in place.
        dev_t: (N,) true device times [s from the start], one per record of ``device``.
        joint_true: (M,) true joint-state times [s from the start], one per record of ``joints``.
        t_end: the session's length [s].
        start_ns: the first device stamp [ns].
        normal: the floor's unit normal in map.
        jump_dir: the jump's direction along the floor [rad].

    Returns:
        The device records left (the gap dropped), the faults, the jumps' [first, last] stamps [s].
    """
    faults: list[Fault] = []
    jumps: list[list[float]] = []
    topic_dev, topic_joint = "/device/pose", "/joint_states"

    def at(fraction: float) -> int:
        return int(np.argmin(np.abs(dev_t - fraction * t_end)))

    def record(kind: str, topic: str, stamp_ns: int, detail: str) -> None:
        faults.append(Fault(kind, topic, int(stamp_ns), detail))

    corrupt = [
        (0.15, "nan_pose", "position.x is NaN", lambda r: r[2].__setitem__(0, math.nan)),
        (0.20, "inf_pose", "position.y is +inf", lambda r: r[2].__setitem__(1, math.inf)),
        (0.25, "zero_quaternion", "orientation is (0, 0, 0, 0)", lambda r: r[3].__setitem__(slice(None), 0.0)),
        (0.30, "quaternion_near_unit", "|q| = 1.003: to be normalised", lambda r: r[3].__imul__(1.003)),
        (0.35, "quaternion_far_from_unit", "|q| = 1.25: to be rejected", lambda r: r[3].__imul__(1.25)),
    ]
    for fraction, kind, detail, change in corrupt:
        rec = device[at(fraction)]
        change(rec)
        record(kind, topic_dev, rec[0], detail)
    dup = device[at(0.40)]
    device.append([dup[0], dup[1] + 1_000_000, dup[2].copy(), dup[3].copy()])
    record("duplicate_stamp", topic_dev, dup[0], "the same PoseStamped written twice, 1 ms apart")
    late = device[at(0.45)]
    late[1] += 250_000_000
    record("out_of_order", topic_dev, late[0], "logged 0.25 s after its stamp, behind later poses")

    j_unknown = joints[int(np.argmin(np.abs(joint_true - 0.50 * t_end)))]
    j_unknown[2] = j_unknown[2] + [UNKNOWN_JOINT]
    j_unknown[3] = np.append(j_unknown[3], 0.3)
    record("unknown_joint", topic_joint, j_unknown[0], f"JointState names '{UNKNOWN_JOINT}', not in the URDF")
    j_late = joints[int(np.argmin(np.abs(joint_true - 0.55 * t_end)))]
    j_late[1] += 100_000_000
    record("out_of_order", topic_joint, j_late[0], "logged 0.1 s after its stamp, behind later joint states")

    # A 1 s gap in device poses.
    g = at(0.62)
    gap_from, gap_to = dev_t[g], dev_t[g] + 1.0
    dropped = {id(r) for r, t in zip(device, dev_t) if gap_from < t <= gap_to}
    nxt = next(t for t in dev_t if t > gap_to)
    record("gap", topic_dev, device[g][0],
           f"no device pose for {nxt - gap_from:.3f} s after this stamp (next at {(start_ns + nxt * 1e9) / 1e9:.9f})")

    # A SLAM relocalization jump: 0.4 m sideways along the floor and 3 deg about up, for 1.5 s.
    side = tangent_basis(normal)[0]
    side = Rotation.from_rotvec(normal * jump_dir).apply(side)
    j0 = at(0.80)
    # map' = J map: a 3 deg turn about the device's position at the jump, and a 0.4 m shift.
    pivot = device[j0][2]
    J = transform(normal * math.radians(3.0), side * 0.4 + pivot) @ transform(np.zeros(3), -pivot)
    jumped = [i for i, t in enumerate(dev_t) if dev_t[j0] <= t < dev_t[j0] + 1.5]
    for i in jumped:
        rec = device[i]
        T = J @ poses.from_tq(rec[2], rec[3])
        rec[2], rec[3] = poses.to_tq(T)
    jumps.append([device[jumped[0]][0] / 1e9, device[jumped[-1]][0] / 1e9])
    record("relocalization_jump", topic_dev, device[jumped[0]][0],
           f"map_T_device jumps 0.40 m and 3 deg for {len(jumped)} poses, then returns")

    # Poses outside the joint span (the joints start 0.5 s late and stop 0.5 s early).
    first, last = joint_true[0], joint_true[-1]
    for rec, t in zip(device, dev_t):
        if t < first or t > last:
            record("outside_joint_span", topic_dev, rec[0],
                   "before the first joint state" if t < first else "after the last joint state")
    return [r for r in device if id(r) not in dropped], faults, jumps


__all__ = ["UNKNOWN_JOINT", "Fault", "inject_faults"]
