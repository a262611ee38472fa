"""Which motions of a robot determine which parameters of X, before it moves (`slamcal capture --plan`).

The paper's Fig. 4 (a rotation determines the translation and rotation
orthogonal to its axis; a straight translation the rotation about the two
axes orthogonal to it; the floor the height and the tilt) is computed here
for any robot rather than read off a table:

1. the motions capture may ask for (``catalogue``): a sweep of each joint on
   the footprint-mount chain that ``capture.joints`` allows (to its
   ``capture.max_amplitude`` either side of standing, inside its URDF limits
   and back), and with a moving base (``capture.base`` and odometry) a turn
   in place and a straight drive;
2. each motion's noise-free samples through the URDF's kinematics
   (``synthetic_samples``) at a nominal X (``extrinsic_guess``, else a device
   10 cm in front of and above the mount), and their information and
   sandwich covariance exactly as ``slamcal calibrate`` would linearise them
   (``solve.calibrate.information_at``); the floor's information per second
   likewise, from a robot standing on it;
3. what each motion alone determines (a parameter whose std is below
   calibrate's 2 cm / 0.02 rad), the null directions that are left, and
   a script: motions added greedily by how much each second of them brings
   every parameter towards ``capture.target``, with the time it takes.

Information adds over motions (the still stretches between them are
separate), so the script's sigmas are a forecast, not a promise; capture
measures the real ones as the data come.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import PARAMETERS, covariance_in_mount_axes
from estimator.core.kinematics import RobotModel
from estimator.core.samples import Samples
from estimator.errors import ConfigError
from estimator.solve.calibrate import (
    DETERMINED_ROTATION,
    DETERMINED_TRANSLATION,
    HINTS,
    REGULARISER_SIGMA,
    _floor_indices,
    _schur_x,
    information_at,
)

JOINT_SPEED = 0.8  # rad/s (m/s x 0.125 for prismatic joints): peak speed of a sweep
PRISMATIC_SPEED = 0.1  # m/s
TURN_SPEED = 0.5  # rad/s: peak speed of a base turn in place
DRIVE_SPEED = 0.3  # m/s: peak speed of a straight drive
PAUSE = 1.0  # s of standing still after each motion (the device settles; a still stretch ends)
PLAN_RATE = 30.0  # Hz: device poses of the synthetic samples
NOMINAL_X = (np.array([0.1, 0.0, 0.1]), np.array([0.0, 0.0, 0.0, 1.0]))  # without extrinsic_guess
MAX_SCRIPT = 40  # motions at most in a script
REUSE_TRANSLATION = 0.005  # m: a motion's information is reused while X stays this near (and REUSE_ROTATION)
REUSE_ROTATION = 0.005  # rad
THRESHOLDS = np.array([DETERMINED_TRANSLATION] * 3 + [DETERMINED_ROTATION] * 3)


def leg_duration(delta: float, speed: float) -> float:
    """Seconds a cosine-eased move of ``delta`` takes at a peak ``speed`` (the simulator's law too)."""
    return max(math.pi * abs(delta) / (2.0 * speed), 0.3)


def _ease(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


@dataclass(frozen=True)
class Motion:
    """One motion capture may ask for.

    Attributes:
        name: the joint's name, ``base_turn`` or ``base_drive``.
        kind: ``joint``, ``turn`` or ``drive``.
        targets: joint: the positions to move through, in turn [rad, m]; turn:
            (angle [rad],), positive to the left; drive: (distance [m],), positive forward.
        start: joint: the position it starts from (and ends at).
        speed: peak speed [rad/s, m/s].
        fig4: the paper's class of the motion: ``horizontal_rotation`` (about
            the up axis), ``vertical_rotation`` (about a horizontal axis),
            ``forward_translation``, ``vertical_translation`` or ``mixed``.
        axis: rotation axis (or, for a translation, its direction) in mount axes at standing.
    """

    name: str
    kind: str
    targets: tuple[float, ...]
    start: float = 0.0
    speed: float = JOINT_SPEED
    fig4: str = "mixed"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    prismatic: bool = False

    @property
    def duration(self) -> float:
        """Seconds the motion takes (not counting the pause after it)."""
        if self.kind == "joint":
            total, at = 0.0, self.start
            for target in self.targets:
                total += leg_duration(target - at, self.speed)
                at = target
            return total
        return leg_duration(self.targets[0], self.speed)

    @property
    def key(self) -> tuple:
        """What makes two motions the same (cache key of their information)."""
        return (self.name, self.kind, tuple(round(t, 4) for t in self.targets), round(self.start, 4))

    def text(self) -> str:
        """The instruction, for an operator."""
        if self.kind == "turn":
            side = "left" if self.targets[0] > 0 else "right"
            return f"turn the base {math.degrees(abs(self.targets[0])):.0f} deg in place (to the {side})"
        if self.kind == "drive":
            way = "forward" if self.targets[0] > 0 else "back"
            return f"drive {abs(self.targets[0]):.2f} m {way}, straight"
        unit = "m" if self.prismatic else "rad"
        legs = ", to ".join(f"{t:+.2f} {unit}" for t in self.targets[:-1])
        what = self.fig4.replace("_", " ")
        return f"move {self.name} ({what}) to {legs} and back to {self.targets[-1]:+.2f} {unit}"

    def as_dict(self) -> dict[str, Any]:
        """The motion as plain data (``<prefix>/capture``'s ``next``)."""
        return {
            "motion": self.name, "kind": self.kind, "targets": [float(t) for t in self.targets],
            "start": float(self.start), "speed": float(self.speed), "fig4": self.fig4,
            "axis_mount": [float(a) for a in self.axis], "duration_s": float(self.duration), "text": self.text(),
        }


def nominal_x(config: Config) -> gtsam.Pose3:
    """The X the plan linearises at: ``extrinsic_guess``, else a device 10 cm in front of and above the mount."""
    g = config.extrinsic_guess
    t, q = (np.asarray(g.translation), np.asarray(g.rotation_xyzw)) if g is not None else NOMINAL_X
    return poses.to_pose3(poses.from_tq(t, q))


def _classify_axis(axis_footprint: np.ndarray, rotation: bool) -> str:
    up = abs(float(axis_footprint[2]))
    if rotation:
        if up > math.cos(math.radians(20)):
            return "horizontal_rotation"
        if up < math.sin(math.radians(20)):
            return "vertical_rotation"
        return "mixed"
    if up < math.sin(math.radians(20)):
        return "forward_translation"
    if up > math.cos(math.radians(20)):
        return "vertical_translation"
    return "mixed"


def allowed_joints(robot: RobotModel, config: Config) -> tuple[str, ...]:
    """The chain joints capture may move (``capture.joints``; None: all of them).

    Raises:
        ConfigError: a named joint is not on the footprint-mount chain.
    """
    chosen = config.capture.joints
    if chosen is None:
        return tuple(robot.chain_joints)
    for name in chosen:
        if name not in robot.chain_joints:
            raise ConfigError(f"capture.joints: '{name}' is not on the {robot.footprint_frame}-{robot.mount_frame} "
                              f"chain (chain: {', '.join(robot.chain_joints) or 'none'})")
    return tuple(chosen)


def catalogue(robot: RobotModel, config: Config, base: bool, heading: float = 0.0, advance: float = 0.0,
              standing: dict[str, float] | None = None) -> list[Motion]:
    """The motions capture may ask for: a sweep per allowed joint, and with ``base`` a turn and a drive.

    Args:
        robot: the kinematics.
        config: its ``capture`` section says which joints and how far.
        base: the base may move (odometry is there).
        heading: the base's heading so far [rad] (a turn goes back towards 0).
        advance: how far the base has driven forward so far [m] (a drive goes back towards 0).
        standing: joint positions to sweep about (default: the standing pose).
    """
    cap = config.capture
    standing = standing or {}
    q_stand = robot.chain_positions(standing)
    names = tuple(robot.chain_joints)
    base_T = robot.footprint_T_mount_batch(names, q_stand[None])[0]
    out: list[Motion] = []
    pm = robot.model
    for name in allowed_joints(robot, config):
        i = names.index(name)
        jid = pm.getJointId(name)
        nudged = q_stand.copy()
        nudged[i] += 1e-4
        moved = robot.footprint_T_mount_batch(names, nudged[None])[0]
        rel = poses.inverse(base_T) @ moved  # mount_T_mount'
        w = poses.rotvec(rel[None])[0] / 1e-4
        v = rel[:3, 3] / 1e-4
        rotation = bool(np.linalg.norm(w) > 0.5)
        axis_mount = w / np.linalg.norm(w) if rotation else v / max(np.linalg.norm(v), 1e-12)
        axis_footprint = base_T[:3, :3] @ axis_mount
        s = float(q_stand[i])
        lo, hi = -math.inf, math.inf
        if pm.nqs[jid] == 1:
            lo, hi = float(pm.lowerPositionLimit[pm.idx_qs[jid]]), float(pm.upperPositionLimit[pm.idx_qs[jid]])
        amp = cap.max_amplitude
        if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
            margin = 0.05 * (hi - lo)
            up, down = min(s + amp, hi - margin), max(s - amp, lo + margin)
        else:
            up, down = s + amp, s - amp
        if up - down < 0.05:
            continue  # a joint that cannot move (or is pinned at a limit)
        speed = JOINT_SPEED if rotation else PRISMATIC_SPEED
        out.append(Motion(name, "joint", (up, down, s), s, speed, _classify_axis(axis_footprint, rotation),
                          tuple(float(a) for a in axis_mount), not rotation))
    if base:
        up_mount = base_T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        fwd_mount = base_T[:3, :3].T @ np.array([1.0, 0.0, 0.0])
        turn = -cap.turn_angle if heading > 0.1 else cap.turn_angle
        drive = -cap.drive_distance if advance > 0.1 else cap.drive_distance
        out.append(Motion("base_turn", "turn", (turn,), 0.0, TURN_SPEED, "horizontal_rotation",
                          tuple(float(a) for a in up_mount)))
        out.append(Motion("base_drive", "drive", (drive,), 0.0, DRIVE_SPEED, "forward_translation",
                          tuple(float(a) for a in fwd_mount)))
    return out


def trajectory(motion: Motion, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The motion at times ``t`` [s from its start]: joint value (joint motions), base yaw [rad], base advance [m]."""
    zero = np.zeros_like(t)
    if motion.kind == "turn":
        return zero, motion.targets[0] * _ease(t / motion.duration), zero
    if motion.kind == "drive":
        return zero, zero, motion.targets[0] * _ease(t / motion.duration)
    value = np.full_like(t, motion.start)
    t0, at = 0.0, motion.start
    for target in motion.targets:
        d = leg_duration(target - at, motion.speed)
        value += (target - at) * _ease((t - t0) / d)
        t0, at = t0 + d, target
    return value, zero, zero


def synthetic_samples(robot: RobotModel, X: gtsam.Pose3, motions: list[Motion], floor: bool,
                      standing: dict[str, float] | None = None, rate: float = PLAN_RATE,
                      still: float = PAUSE) -> Samples:
    """Noise-free samples of the motions in turn (each followed by ``still`` s), as a session would give them.

    The device's map is the odometry frame; with ``floor`` every sample sees
    the floor z = 0, a new plane message each second (as a device publishes
    one), so that its information counts per message as in a session.
    """
    names = tuple(robot.chain_joints)
    q_stand = robot.chain_positions(standing or {})
    pieces_t, pieces_q, pieces_yaw, pieces_adv = [], [], [], []
    t_at, yaw_at, adv_at, heading_at = 0.0, 0.0, 0.0, 0.0
    xs, ys = [], []
    for motion in [None, *motions]:
        span = (motion.duration if motion is not None else 0.0) + still
        t = np.arange(0.0, span, 1.0 / rate)
        q = np.tile(q_stand, (len(t), 1))
        yaw = np.full(len(t), yaw_at)
        adv = np.zeros(len(t))
        if motion is not None:
            value, dyaw, dadv = trajectory(motion, np.minimum(t, motion.duration))
            if motion.kind == "joint":
                q[:, names.index(motion.name)] = value
            yaw = yaw_at + dyaw
            adv = dadv
        x = np.cumsum(np.diff(adv, prepend=0.0) * np.cos(heading_at))
        y = np.cumsum(np.diff(adv, prepend=0.0) * np.sin(heading_at))
        xs.append((xs[-1][-1] if xs else 0.0) + x)
        ys.append((ys[-1][-1] if ys else 0.0) + y)
        pieces_t.append(t_at + t)
        pieces_q.append(q)
        pieces_yaw.append(yaw)
        pieces_adv.append(adv_at + adv)
        t_at += span
        yaw_at = float(yaw[-1])
        heading_at = yaw_at
        adv_at += float(adv[-1])
    stamps = np.concatenate(pieces_t)
    positions = np.concatenate(pieces_q)
    yaw = np.concatenate(pieces_yaw)
    bx, by = np.concatenate(xs), np.concatenate(ys)
    footprint_T_mount = robot.footprint_T_mount_batch(names, positions)
    odom_T_footprint = np.tile(np.eye(4), (len(stamps), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    odom_T_footprint[:, 0, 0], odom_T_footprint[:, 0, 1] = c, -s
    odom_T_footprint[:, 1, 0], odom_T_footprint[:, 1, 1] = s, c
    odom_T_footprint[:, 0, 3], odom_T_footprint[:, 1, 3] = bx, by
    odom_T_mount = odom_T_footprint @ footprint_T_mount
    map_T_device = odom_T_mount @ X.matrix()
    planes = None
    if floor:
        planes = np.zeros((len(stamps), 4))
        planes[:, 2] = 1.0
        planes[:, 3] = np.floor(stamps) * 1e-12  # one plane message a second (a negligible offset tells them apart)
    return Samples(stamps=stamps + 1.0, map_T_device=map_T_device, odom_T_mount=odom_T_mount,
                   footprint_T_mount=footprint_T_mount, floor=planes, joint_names=names, joint_positions=positions,
                   odom_T_footprint=odom_T_footprint, mount_frame=robot.mount_frame)


def information(robot: RobotModel, config: Config, X: gtsam.Pose3, motions: list[Motion], floor: bool,
                standing: dict[str, float] | None = None) -> np.ndarray:
    """The information (6x6, tx..rz, mount axes) calibration would draw from these motions."""
    samples = synthetic_samples(robot, X, motions, floor, standing)
    return _mount_information(X, information_at(samples, X, config, robot=robot))


def _mount_information(X: gtsam.Pose3, terms: Any) -> np.ndarray:
    """The information on X of linearised terms (the Y's marginalised out), as tx..rz in mount axes.

    The information, not the sandwich covariance: the sandwich is zero along
    directions no factor touches, where the information says plainly "nothing".
    """
    H_tangent = _schur_x(terms.H_motion + terms.H_floor)
    cov_tangent = np.linalg.inv(H_tangent + np.eye(6) / REGULARISER_SIGMA**2)
    return info_of(covariance_in_mount_axes(X, cov_tangent))


def info_of(covariance: np.ndarray) -> np.ndarray:
    """The information of a covariance (undetermined directions carry the regulariser's nothing)."""
    cov = 0.5 * (covariance + covariance.T) + np.eye(6) * 1e-14
    return np.linalg.inv(cov)


def sigmas(H: np.ndarray) -> np.ndarray:
    """Per-parameter 1 sigma of an information matrix (regularised where it is blind)."""
    cov = np.linalg.inv(H + np.eye(6) / REGULARISER_SIGMA**2)
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def targets(config: Config) -> np.ndarray:
    """capture.target per parameter (tx..rz)."""
    t = config.capture.target
    return np.array([t.translation] * 3 + [t.rotation] * 3)


def determined(H: np.ndarray) -> list[str]:
    """Parameters this information determines (std below calibrate's 2 cm / 0.02 rad)."""
    return [p for p, s, th in zip(PARAMETERS, sigmas(H), THRESHOLDS) if s < th]


def fig4(H: np.ndarray) -> list[str]:
    """What one motion determines as the paper's Fig. 4 counts it: the translations with the rotation known.

    A rotation about an axis that misses the mount origin leaves free the
    rotation about that axis, which moves the origin sideways: taken alone,
    the translation across it looks undetermined too. Fig. 4 (an axis
    through the origin) counts it determined, as it is once another motion
    fixes the rotation; so translations are judged on their own block.
    """
    rot = sigmas(H)[3:]
    trans = np.sqrt(np.maximum(np.diag(np.linalg.inv(H[:3, :3] + np.eye(3) / REGULARISER_SIGMA**2)), 0.0))
    s = np.concatenate([trans, rot])
    return [p for p, v, th in zip(PARAMETERS, s, THRESHOLDS) if v < th]


def null_directions(H: np.ndarray) -> list[np.ndarray]:
    """Unit 6-vectors (tx..rz) that the information leaves free (eigenvalue below the thresholds')."""
    scale = np.diag(THRESHOLDS)
    Hs = scale @ H @ scale  # in units of the thresholds: eigenvalue < 1 means std > threshold
    vals, vecs = np.linalg.eigh(0.5 * (Hs + Hs.T))
    out = []
    for k in np.flatnonzero(vals < 1.0):
        v = scale @ vecs[:, k]
        out.append(v / np.linalg.norm(v))
    return out


def score(H: np.ndarray, goal: np.ndarray, skip: set[int]) -> float:
    """How far from the targets: the sum of squared excess of sigma over target (0 when all are met)."""
    s = sigmas(H) / goal
    return float(sum(max(r, 1.0) ** 2 - 1.0 for k, r in enumerate(s) if k not in skip))


def best_next(H: np.ndarray, options: list[tuple[Motion, np.ndarray]], floor_rate: np.ndarray | None,
              goal: np.ndarray, skip: set[int]) -> tuple[Motion | None, float]:
    """The motion whose each second brings the parameters nearest their targets, and its gain per second.

    ``floor_rate`` is the floor's information per second (None: no floor);
    ``skip`` the parameters nothing can determine. Ties go to the earlier option.
    """
    now = score(H, goal, skip)
    best, gain = None, 0.0
    for motion, H_m in options:
        seconds = motion.duration + PAUSE
        H_next = H + H_m + (floor_rate * seconds if floor_rate is not None else 0.0)
        g = (now - score(H_next, goal, skip)) / seconds
        if g > gain * (1.0 + 1e-9):
            best, gain = motion, g
    return best, gain


@dataclass
class Plan:
    """What ``slamcal capture --plan`` says."""

    motions: list[dict[str, Any]]  # per motion: its dict, ``determines``, ``leaves_free``
    floor: bool
    base: bool
    floor_determines: list[str]
    script: list[dict[str, Any]] = field(default_factory=list)  # step: motion text, seconds, sigmas after
    seconds: float = 0.0
    sigmas: dict[str, float] = field(default_factory=dict)
    undetermined: dict[str, str] = field(default_factory=dict)  # parameter -> why
    reached: bool = False

    def as_dict(self) -> dict[str, Any]:
        """Plain data (``--plan --json``)."""
        return {"floor": self.floor, "base": self.base, "motions": self.motions,
                "floor_determines": self.floor_determines, "script": self.script, "seconds": self.seconds,
                "sigmas": self.sigmas, "undetermined": self.undetermined, "reached": self.reached}


def why_undetermined(p: str, options: list[Motion], floor: bool) -> str:
    """One line: why nothing this robot may do determines parameter ``p``, and what would."""
    kinds = ", ".join(f"{m.name} ({m.fig4.replace('_', ' ')})" for m in options) or "none"
    floor_text = "with the floor" if floor else "and there is no floor (neither /floor nor the config's floor)"
    return f"{p}: cannot be determined: no motion this robot may make determines it (motions: {kinds}), " \
           f"{floor_text}; {HINTS[p]}"


class Planner:
    """The information of a robot's motions, computed once per motion and reused (plan and capture)."""

    def __init__(self, robot: RobotModel, config: Config) -> None:
        self.robot = robot
        self.config = config
        self._cache: dict[tuple, tuple[gtsam.Pose3, np.ndarray]] = {}
        self._floor: np.ndarray | None = None

    def info(self, motion: Motion, X: gtsam.Pose3) -> np.ndarray:
        """The information of one motion (alone, no floor) at X, cached by the motion while X stays near.

        What a motion leaves free depends on X (a rotation's free direction
        moves the device origin about the axis), so the information is
        recomputed once X has moved by more than ``REUSE_TRANSLATION`` /
        ``REUSE_ROTATION`` from where it was computed.
        """
        key = motion.key
        cached = self._cache.get(key)
        if cached is not None:
            X_at, H = cached
            moved = X_at.between(X)
            if (np.linalg.norm(moved.translation()) <= REUSE_TRANSLATION
                    and np.linalg.norm(gtsam.Rot3.Logmap(moved.rotation())) <= REUSE_ROTATION):
                return H
        H = information(self.robot, self.config, X, [motion], floor=False)
        self._cache[key] = (X, H)
        return H

    def floor_rate(self, X: gtsam.Pose3) -> np.ndarray:
        """The floor's information per second of standing on it (a plane message a second)."""
        if self._floor is None:
            seconds = 10.0
            samples = synthetic_samples(self.robot, X, [], True, still=seconds)
            # The information counts each floor keyframe; the plane's own error is shared by the
            # keyframes of one message (the sandwich knows): count it per message.
            per_message = len(np.unique(samples.floor[:, 3])) / max(len(_floor_indices(samples)), 1)
            self._floor = _mount_information(X, information_at(samples, X, self.config)) * per_message / seconds
        return self._floor

    def blind(self, options: list[Motion], floor: bool, X: gtsam.Pose3) -> list[str]:
        """Parameters that no amount of these motions (and the floor) determines."""
        H = sum((self.info(m, X) * 100.0 for m in options), np.zeros((6, 6)))
        if floor:
            H = H + self.floor_rate(X) * 1000.0
        got = determined(H)
        return [p for p in PARAMETERS if p not in got]


def make_plan(robot: RobotModel, config: Config, floor: bool, base: bool) -> Plan:
    """The plan for a robot: what each motion determines, the script to the targets and its length."""
    X = nominal_x(config)
    planner = Planner(robot, config)
    options = catalogue(robot, config, base)
    motions = []
    for m in options:
        H = planner.info(m, X)
        free = [[round(float(c), 3) for c in v] for v in null_directions(H)]
        motions.append({**m.as_dict(), "determines": fig4(H), "leaves_free": free})
    floor_rate = planner.floor_rate(X) if floor else None
    floor_determines = fig4(floor_rate * 60.0) if floor_rate is not None else []
    blind = planner.blind(options, floor, X)
    skip = {PARAMETERS.index(p) for p in blind}
    goal = targets(config)
    plan = Plan(motions, floor, base, floor_determines,
                undetermined={p: why_undetermined(p, options, floor) for p in blind})
    H = np.zeros((6, 6))
    turn_sign = advance = 0.0
    for _ in range(MAX_SCRIPT):
        if score(H, goal, skip) <= 0.0:
            plan.reached = True
            break
        options = catalogue(robot, config, base, heading=turn_sign, advance=advance)
        motion, gain = best_next(H, [(m, planner.info(m, X)) for m in options], floor_rate, goal, skip)
        if motion is None:
            break
        seconds = motion.duration + PAUSE
        H = H + planner.info(motion, X) + (floor_rate * seconds if floor_rate is not None else 0.0)
        if motion.kind == "turn":
            turn_sign += motion.targets[0]
        if motion.kind == "drive":
            advance += motion.targets[0]
        plan.seconds += seconds
        plan.script.append({"motion": motion.name, "text": motion.text(), "seconds": round(seconds, 2),
                            "sigmas": {p: float(s) for p, s in zip(PARAMETERS, sigmas(H))}})
    plan.sigmas = {p: float(s) for p, s in zip(PARAMETERS, sigmas(H))}
    return plan


def format_plan(plan: Plan, config: Config) -> str:
    """The plan as text, for the terminal."""
    lines = [f"motions this robot may make (base {'moves' if plan.base else 'stays'}; floor "
             f"{'there' if plan.floor else 'absent'}):"]
    width = max([len(m["motion"]) for m in plan.motions] + [5])
    for m in plan.motions:
        det = " ".join(m["determines"]) or "nothing"
        lines.append(f"  {m['motion']:<{width}} {m['fig4']:<20} determines {det:<12} ({m['duration_s']:.1f} s)")
    if plan.floor:
        lines.append(f"  {'floor':<{width}} {'(a plane a second)':<20} determines {' '.join(plan.floor_determines)}")
    t = config.capture.target
    lines.append(f"script to {t.translation * 1e3:g} mm / {t.rotation * 1e3:g} mrad (forecast):")
    for i, step in enumerate(plan.script, 1):
        lines.append(f"  {i:2d}. {step['text']} ({step['seconds']:.1f} s)")
    lines.append(f"about {plan.seconds:.0f} s; forecast sigma: "
                 + ", ".join(f"{p} {s * 1e3:.2f}" for p, s in plan.sigmas.items()) + " (mm, mrad)")
    for why in plan.undetermined.values():
        lines.append(why)
    return "\n".join(lines)


__all__ = ["Motion", "Plan", "Planner", "best_next", "catalogue", "determined", "fig4", "format_plan", "information",
           "info_of", "leg_duration", "make_plan", "nominal_x", "score", "sigmas", "synthetic_samples",
           "targets", "trajectory", "why_undetermined"]
