"""Synthetic sessions with their ground truth: ``slamcal simulate``.

A simulated robot (any URDF; Pepper and the rover ship) wears a SLAM device
strapped in front of its head like a HoloLens. The device publishes
``map_T_device = map_T_odom * odom_T_footprint * footprint_T_mount(q) * X(t)``
in a y-up map; the robot publishes its joints (lagged, on its own clock and
phase), its odometry (with a slow drift) and, where the scenario has one, the
floor plane seen by the device. Everything the estimators should recover is
written beside the session:

    DIR/session/                rosbag2 MCAP with CONTRACT.md's topics
    DIR/config.yaml             the slamcal config (robot.urdf copied to DIR/robot.urdf)
    DIR/truth/extrinsic.yaml    X = mount_T_device at the start (calib.yaml layout)
    DIR/truth/extrinsic.tum     X(t) at each device stamp (changes only by drift)
    DIR/truth/footprint.tum     map_T_footprint at each device stamp
    DIR/truth/scenario.yaml     seed, options, map_T_odom, floor, lag, clock offset,
                                faults, jumps and motion segments
    DIR/calibration_supplied.yaml   (swing only) a calibration about 1 deg and 5 mm off

Scenarios (the head joints are found in the URDF: the one nearest the mount
turning about up, and the one turning about a horizontal axis):

    bidir          head yaw sweeps +-1 rad twice, then pitch sweeps twice; base still (~42 s)
    rover          at five corners of a pentagon the base turns twice (net 72 deg) and
                   drives 0.7 m twice (0.3 m/s, 0.5 rad/s); head fixed; /odom and /floor (~79 s)
    rover-nofloor  the same without /floor (and none in the config)
    swing          standing still, the head swings +-1 rad yaw at 0.5 Hz and +-0.5 rad pitch
                   at 1 Hz; joint states lag 0.15 s; calibration_supplied.yaml (40 s)
    drift          head sweeps, base turns and drives, both at once now and then, while X
                   drifts smoothly by about 2 deg and a few mm: X(t) = X0 * drift(t) (600 s)
    faults         bidir plus every kind of bad input, each in truth/scenario.yaml's faults

``duration`` sets the length of swing and drift, and stretches or squeezes
the fixed choreographies of bidir, rover and faults (speeds scale with it).

Times: the device clock is the reference ("true time"). Robot stamps
(joints, odometry) are ``true time + clock_offset`` (plus ``clock_drift``
times the true time since the start: a robot clock that runs fast); a joint
state stamped ``s`` reports the joints at true time ``s - clock_offset - lag``
(with drift: the true time of ``s``, minus ``lag``). Stamps are
whole nanoseconds, and the truth is computed at exactly the written stamps.
Bag log times are true times, except where the faults scenario delays a
message to make log order differ from stamp order.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import yaml
from scipy.spatial.transform import Rotation

from estimator.core import poses
from estimator.core.plain import to_plain
from estimator.io.trajectories import read_tum
from estimator.io.bags import SessionWriter
from estimator.config import Config
from estimator.errors import ConfigError, InputError, SessionError
from estimator.core.kinematics import RobotModel

log = logging.getLogger(__name__)

SCENARIOS = ("bidir", "rover", "rover-nofloor", "swing", "drift", "faults")
ROBOTS = ("pepper", "rover")

# Nominal mounting: a HoloLens on the face (device x right, y up, z back toward
# the wearer) 9 cm in front of and 10 cm above the mount origin (mount x forward, z up).
NOMINAL_MOUNT_R_DEVICE = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
NOMINAL_MOUNT_P_DEVICE = np.array([0.09, 0.0, 0.10])

MAP_FRAME = "map"
ODOM_FRAME = "odom"
UNKNOWN_JOINT = "no_such_joint"

# Default length [s] of each scenario (bidir, rover and faults are fixed
# choreographies: --duration stretches or squeezes them).
DEFAULT_DURATION = {"bidir": None, "rover": None, "rover-nofloor": None, "swing": 40.0, "drift": 600.0, "faults": None}
MIN_DURATION = {"bidir": 5.0, "rover": 5.0, "rover-nofloor": 5.0, "swing": 8.0, "drift": 10.0, "faults": 12.0}


@dataclass(frozen=True)
class SimOptions:
    """How a session is simulated; every noise is 1 sigma, white unless said otherwise."""

    duration: float | None = None  # s; None: the scenario's own length
    device_rate: float = 30.0  # Hz, /device/pose
    joint_rate: float = 100.0  # Hz, /joint_states
    odom_rate: float = 50.0  # Hz, /odom
    floor_rate: float = 1.0  # Hz, /floor
    joint_phase: float | None = None  # s after the device grid; None: drawn per seed
    odom_phase: float | None = None  # s after the device grid; None: drawn per seed
    noise: bool = True  # master switch: False makes every measurement exact (drift of X stays)
    device_translation_noise: float = 0.001  # m, device frame
    device_rotation_noise: float = 0.0005  # rad, device frame
    joint_noise: float = 0.0005  # rad (m for prismatic), per encoder reading
    odom_translation_noise: float = 0.001  # m, white, on odom_T_footprint
    odom_rotation_noise: float = 0.001  # rad, white, on odom_T_footprint
    odom_drift: float = 0.005  # relative scale error of odometry distance and turning (sign per seed)
    floor_angle_noise: float = 0.001  # rad, tilt of each /floor normal
    floor_offset_noise: float = 0.001  # m, of each /floor d
    lag: float | None = None  # s the joint states lag the joints; None: 0.15 for swing, else 0
    clock_offset: float = 0.0  # s, robot stamps minus device stamps
    clock_drift: float = 0.0  # s/s: the robot clock runs this much fast (1e-4: 100 ppm), from the start
    start: float = 100.0  # s, the first device stamp (a simulation clock)
    yaw_joint: str | None = None  # the head joint turning about up; None: found in the URDF
    pitch_joint: str | None = None  # the head joint turning about a horizontal axis; None: found
    extrinsic_guess: bool = True  # write the nominal mounting as extrinsic_guess in config.yaml

    def check(self) -> None:
        """Reject option values that cannot make a session.

        Raises:
            InputError: naming the option and the value.
        """
        for name in ("device_rate", "joint_rate", "odom_rate", "floor_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"simulate: {name} must be a positive rate [Hz], got {value}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise InputError(f"simulate: {f.name} must be finite, got {value}")
            if f.name.endswith("_noise") and value < 0:
                raise InputError(f"simulate: {f.name} must be >= 0, got {value}")
        if self.odom_drift < 0 or self.odom_drift > 0.2:
            raise InputError(f"simulate: odom_drift must be in [0, 0.2], got {self.odom_drift}")
        if self.lag is not None and abs(self.lag) > 2.0:
            raise InputError(f"simulate: lag must be within 2 s, got {self.lag}")
        if abs(self.clock_offset) > 86400.0:
            raise InputError(f"simulate: clock_offset must be within a day (86400 s), got {self.clock_offset}")
        if abs(self.clock_drift) > 0.01:
            raise InputError(f"simulate: clock_drift must be within 0.01 s/s (10,000 ppm), got {self.clock_drift}")
        if self.start - abs(self.clock_offset) - abs(self.lag or 0.0) < 1.0:
            raise InputError(f"simulate: start {self.start} s leaves robot stamps at or below 0")
        if self.start > 4e9:
            raise InputError(f"simulate: start {self.start} s is beyond a 32-bit seconds stamp")


@dataclass(frozen=True)
class SimResult:
    """What ``simulate`` wrote."""

    out: Path
    device_poses: int
    joint_states: int
    odometry: int
    floors: int
    faults: int
    duration: float  # s, first to last device stamp


@dataclass
class Truth:
    """A simulated session's ground truth, read back from DIR/truth."""

    stamps: np.ndarray  # (N,) s, each device stamp
    map_T_footprint: np.ndarray  # (N, 4, 4)
    mount_T_device: np.ndarray  # (N, 4, 4) X(t)
    extrinsic: np.ndarray  # (4, 4) X at the start
    scenario: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- motion


def _ease(s: np.ndarray) -> np.ndarray:
    """Cosine ease from 0 to 1 over s in [0, 1] (zero velocity at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def _eased_duration(delta: float, peak_speed: float) -> float:
    """Seconds an eased move of ``delta`` takes at ``peak_speed`` (units/s) at its middle."""
    return max(math.pi * abs(delta) / (2.0 * peak_speed), 0.3)


@dataclass
class _Channel:
    """One degree of freedom over time: eased steps plus ramped sine waves."""

    initial: float
    moves: list[tuple[float, float, float]] = field(default_factory=list)  # (t0, t1, delta)
    # (t0, t1, amplitude, frequency [Hz], ramp [s])
    waves: list[tuple[float, float, float, float, float]] = field(default_factory=list)

    def end(self) -> float:
        """The value after every move (waves end where they began)."""
        return self.initial + sum(d for _, _, d in self.moves)

    def busy_until(self) -> float:
        """When the last move or wave ends."""
        return max([m[1] for m in self.moves] + [w[1] for w in self.waves] + [0.0])

    def at(self, t: np.ndarray) -> np.ndarray:
        """Values at times ``t`` [s from the session start]."""
        t = np.asarray(t, dtype=float)
        out = np.full(t.shape, self.initial)
        for t0, t1, delta in self.moves:
            out += delta * _ease((t - t0) / (t1 - t0))
        for t0, t1, amplitude, frequency, ramp in self.waves:
            env = _ease((t - t0) / ramp) * _ease((t1 - t) / ramp)
            inside = (t >= t0) & (t <= t1)
            out += np.where(inside, amplitude * env * np.sin(2 * np.pi * frequency * (t - t0)), 0.0)
        return out

    def scaled(self, f: float) -> _Channel:
        return _Channel(
            self.initial,
            [(a * f, b * f, d) for a, b, d in self.moves],
            [(a * f, b * f, amp, fr / f, r * f) for a, b, amp, fr, r in self.waves],
        )


@dataclass
class _Limits:
    lower: float
    upper: float

    def clip(self, value: float) -> float:
        margin = 0.05 * (self.upper - self.lower) if math.isfinite(self.upper - self.lower) else 0.0
        return float(np.clip(value, self.lower + margin, self.upper - margin))


class _Timeline:
    """A scenario's choreography: head joint channels, base yaw, drives, segments.

    Times are seconds from the session start. Base drives never overlap base
    turns, so the base path is a sum of straight eased moves.
    """

    def __init__(self, head: dict[str, float], limits: dict[str, _Limits]) -> None:
        self.t = 0.0
        self.head = {name: _Channel(value) for name, value in head.items()}
        self.limits = limits
        self.yaw = _Channel(0.0)  # base heading in odom [rad]
        self.drives: list[tuple[float, float, float, float]] = []  # (t0, t1, distance [m], heading [rad])
        self.segments: list[tuple[str, float, float]] = []

    # The primitives; each appends its segments.
    def still(self, duration: float) -> None:
        self.segments.append(("still", self.t, self.t + duration))
        self.t += duration

    def _leg(self, name: str, target: float, speed: float, t0: float) -> float:
        channel = self.head[name]
        target = self.limits[name].clip(target)
        delta = target - channel.end()
        t1 = t0 + _eased_duration(delta, speed)
        channel.moves.append((t0, t1, delta))
        return t1

    def sweep(self, name: str, targets: list[float], speed: float, kind: str, pause: float) -> None:
        for i, target in enumerate(targets):
            t1 = self._leg(name, target, speed, self.t)
            self.segments.append((kind, self.t, t1))
            self.t = t1
            if pause > 0 and i + 1 < len(targets):
                self.still(pause)

    def turn(self, dyaw: float, speed: float) -> None:
        t1 = self.t + _eased_duration(dyaw, speed)
        self.yaw.moves.append((self.t, t1, dyaw))
        self.segments.append(("horizontal_rotation", self.t, t1))
        self.t = t1

    def drive(self, distance: float, speed: float) -> None:
        t1 = self.t + _eased_duration(distance, speed)
        self.drives.append((self.t, t1, distance, self.yaw.end()))
        self.segments.append(("forward_translation", self.t, t1))
        self.t = t1

    def turn_while_sweeping(self, dyaw: float, base_speed: float, name: str, targets: list[float], speed: float) -> None:
        t0 = self.t
        t_base = t0 + _eased_duration(dyaw, base_speed)
        self.yaw.moves.append((t0, t_base, dyaw))
        t = t0
        for target in targets:
            t = self._leg(name, target, speed, t)
        t1 = max(t, t_base)
        self.segments.append(("mixed", t0, t1))
        self.t = t1

    def swing(self, duration: float, waves: dict[str, tuple[float, float]], ramp: float) -> None:
        t0, t1 = self.t, self.t + duration
        for name, (amplitude, frequency) in waves.items():
            center = self.head[name].end()
            lim = self.limits[name]
            room = min(lim.clip(center + 10.0) - center, center - lim.clip(center - 10.0))
            amplitude = float(min(amplitude, room))
            self.head[name].waves.append((t0, t1, amplitude, frequency, ramp))
        self.segments.append(("mixed", t0, t1))
        self.t = t1

    def scaled(self, f: float) -> _Timeline:
        """The same choreography played ``1/f`` times as fast (all times times f)."""
        out = _Timeline({}, self.limits)
        out.t = self.t * f
        out.head = {n: c.scaled(f) for n, c in self.head.items()}
        out.yaw = self.yaw.scaled(f)
        out.drives = [(a * f, b * f, d, h) for a, b, d, h in self.drives]
        out.segments = [(k, a * f, b * f) for k, a, b in self.segments]
        return out

    # Evaluation.
    def base(self, t: np.ndarray, distance_scale: float = 1.0, yaw_scale: float = 1.0) -> tuple[np.ndarray, ...]:
        """Base x, y [m], heading [rad] and signed path length [m] in odom at times t.

        ``distance_scale`` and ``yaw_scale`` turn the true motion into odometry
        that drifts (a wheel radius or a gyro scale slightly wrong).
        """
        yaw = self.yaw.at(t) * yaw_scale
        x = np.zeros_like(yaw)
        y = np.zeros_like(yaw)
        path = np.zeros_like(yaw)
        for t0, t1, distance, heading in self.drives:
            step = distance * distance_scale * _ease((t - t0) / (t1 - t0))
            x += step * np.cos(heading * yaw_scale)
            y += step * np.sin(heading * yaw_scale)
            path += step
        return x, y, yaw, path


def _build_timeline(scenario: str, duration: float | None, yaw: str | None, pitch: str | None,
                    head: dict[str, float], limits: dict[str, _Limits]) -> _Timeline:
    """The choreography of a scenario (see the module docstring of each below)."""
    tl = _Timeline(head, limits)

    def need(name: str | None, what: str) -> str:
        if name is None:
            raise InputError(f"simulate: scenario {scenario} needs a head {what} joint, and the robot's "
                             f"footprint-mount chain has none (give --{what}-joint)")
        return name

    def yaw_sweep() -> None:
        tl.sweep(need(yaw, "yaw"), [1.0, -1.0, 0.0], 0.9, "horizontal_rotation", 1.0)

    def pitch_sweep() -> None:
        tl.sweep(need(pitch, "pitch"), [0.4, -0.45, 0.0], 0.7, "vertical_rotation", 1.0)

    if scenario in ("bidir", "faults"):
        # Head yaw sweeps twice, then pitch sweeps twice; the base stands still.
        tl.still(3.0)
        for _ in range(2):
            yaw_sweep()
            tl.still(2.0)
        for _ in range(2):
            pitch_sweep()
            tl.still(2.0)
        tl.still(1.0)
    elif scenario in ("rover", "rover-nofloor"):
        # At five places around a pentagon: turn twice (net 72 deg), drive twice.
        tl.still(2.0)
        for _ in range(5):
            tl.turn(1.0, 0.5)
            tl.still(1.0)
            tl.turn(2 * math.pi / 5 - 1.0, 0.5)
            tl.still(1.0)
            for _ in range(2):
                tl.drive(0.7, 0.3)
                tl.still(1.0)
        tl.still(1.0)
    elif scenario == "swing":
        # Standing still, the head swings hard in yaw and pitch.
        total = duration if duration is not None else DEFAULT_DURATION["swing"]
        waves = {need(yaw, "yaw"): (1.0, 0.5), need(pitch, "pitch"): (0.5, 1.0)}
        tl.still(2.0)
        tl.swing(total - 4.0, waves, ramp=min(2.0, (total - 4.0) / 4))
        tl.still(total - tl.t)
        return tl
    elif scenario == "drift":
        # Head scanning, base turning and driving now and then, as long as asked.
        total = duration if duration is not None else DEFAULT_DURATION["drift"]
        steps = [
            yaw_sweep,
            lambda: tl.still(1.5),
            lambda: tl.turn(2 * math.pi / 5, 0.5),
            lambda: tl.still(1.0),
            pitch_sweep,
            lambda: tl.still(1.0),
            lambda: tl.drive(1.0, 0.3),
            lambda: tl.still(1.0),
            lambda: tl.turn_while_sweeping(0.6, 0.5, need(yaw, "yaw"), [-0.8, 0.0], 1.0),
            lambda: tl.still(1.0),
            lambda: tl.turn_while_sweeping(-0.6, 0.5, need(yaw, "yaw"), [0.8, 0.0], 1.0),
            lambda: tl.still(2.0),
        ]
        tl.still(2.0)
        i = 0
        while True:
            saved = copy.deepcopy(tl.__dict__)
            steps[i % len(steps)]()
            if tl.t > total - 1.0:
                tl.__dict__.update(saved)
                break
            i += 1
        tl.still(total - tl.t)
        return tl
    else:
        raise ConfigError(f"simulate: unknown scenario '{scenario}' (known: {', '.join(SCENARIOS)})")
    if duration is not None:
        tl = tl.scaled(duration / tl.t)
    return tl


# --------------------------------------------------------------------------- robot


@dataclass(frozen=True)
class _Wheel:
    name: str
    sign: float  # +1 when the joint axis is footprint +y (forward rolling is a positive angle)
    lateral: float  # m, y of the wheel in footprint (left > 0)
    radius: float  # m, height of the axle above the footprint


@dataclass
class _Robot:
    name: str
    config: Config
    model: RobotModel
    yaw: str | None
    pitch: str | None
    wheels: list[_Wheel]
    standing: dict[str, float]
    limits: dict[str, _Limits]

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
        return Path(__file__).resolve().parent.parent / "config" / "robots"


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
    out = []
    jid = pm.frames[frame_id].parentJoint
    while jid > 0:
        out.append(jid)
        jid = pm.parents[jid]
    return out


def _load_robot(robot: str, options: SimOptions) -> _Robot:
    """The robot model, its head yaw/pitch joints and its wheels, found from the URDF."""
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

    yaw = options.yaw_joint
    pitch = options.pitch_joint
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
            wheels.append(_Wheel(pm.names[jid], float(np.sign(a[1])), float(p[1]), float(p[2])))
    if not (any(w.lateral > 0 for w in wheels) and any(w.lateral < 0 for w in wheels)):
        wheels = []  # not a differential drive we understand: report no wheels
    standing = {name: float(config.robot.standing_pose.get(name, 0.0)) for name in model.chain_joints}
    limits = {}
    for name in model.chain_joints:
        jid = pm.getJointId(name)
        lo, hi = pm.lowerPositionLimit[pm.idx_qs[jid]], pm.upperPositionLimit[pm.idx_qs[jid]]
        ok = pm.nqs[jid] == 1 and math.isfinite(lo) and math.isfinite(hi) and hi > lo
        limits[name] = _Limits(float(lo), float(hi)) if ok else _Limits(-math.inf, math.inf)
    label = robot if path.parent == robots_dir() and path.stem == robot else path.stem
    return _Robot(label, config, model, yaw, pitch, wheels, standing, limits)


# --------------------------------------------------------------------------- clocks


def _core_noise(ss: np.random.SeedSequence, t: np.ndarray, core: tuple[float, float],
                sigma: float | tuple[float, ...], columns: int | None = None) -> list[np.ndarray]:
    """White noise at times t [s]: inside [-core[0], core[1]] drawn first from ``ss``, as if alone.

    With ``sigma`` a float: one (N, columns) array; with a tuple: one (N,) array per sigma, drawn
    in turn. Times outside the core (the extra margin of a clock offset) draw from a stream of
    their own, so the core samples get the same values whatever the margin.
    """
    inside = (t >= -core[0] - 1e-9) & (t <= core[1] + 1e-9)
    rng = np.random.default_rng(ss)
    extra = np.random.default_rng(np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, 1_000_003)))
    sigmas = (sigma,) if not isinstance(sigma, tuple) else sigma
    out = []
    for sig in sigmas:
        shape = (len(t), columns) if not isinstance(sigma, tuple) else (len(t),)
        n = np.empty(shape)
        n[inside] = rng.normal(0.0, sig, (int(inside.sum()),) + shape[1:])
        n[~inside] = extra.normal(0.0, sig, (int((~inside).sum()),) + shape[1:])
        out.append(n)
    return out


def _grid_ns(rate: float, t_from: float, t_to: float, phase: float) -> np.ndarray:
    """Sample times [ns from the start] ``phase + k / rate`` within [t_from, t_to] s.

    Exact integer arithmetic, so that two rates with a common multiple hit the
    very same nanoseconds (a 90 Hz grid holds every stamp of a 30 Hz grid).
    """
    r = Fraction(str(rate))
    p, q = r.numerator, r.denominator  # period = q / p s
    phase_ns = int(round(phase * 1e9))
    k0 = math.floor((t_from - phase) * rate) - 1
    k1 = math.ceil((t_to - phase) * rate) + 1
    k = np.arange(k0, k1 + 1, dtype=np.int64)
    ns = phase_ns + (2 * k * 1_000_000_000 * q + p) // (2 * p)
    lo, hi = int(round(t_from * 1e9)), int(round(t_to * 1e9))
    return ns[(ns >= lo) & (ns <= hi)]


def _drifted_ns(rel_ns: np.ndarray, drift: float) -> np.ndarray:
    """Robot-clock nanoseconds from the start for true ones: ``rel * (1 + drift)`` (exact when drift is 0)."""
    rel_ns = np.asarray(rel_ns, dtype=np.int64)
    if drift == 0.0:
        return rel_ns
    return rel_ns + np.rint(rel_ns * drift).astype(np.int64)


def _true_s(robot_rel_ns: np.ndarray, drift: float) -> np.ndarray:
    """True seconds from the start of robot-clock nanoseconds from the start (``_drifted_ns`` inverted)."""
    rel = np.asarray(robot_rel_ns, dtype=np.int64)
    return rel * 1e-9 if drift == 0.0 else rel * 1e-9 / (1.0 + drift)


def _written_ns(ns: np.ndarray) -> np.ndarray:
    """The nanoseconds a stamp of ``ns * 1e-9`` seconds is written as (messages.stamp_of).

    Identity for simulation clocks (small starts); for large starts it snaps
    each stamp to one that survives the seconds round trip, so the truth is
    computed at the stamp really written.
    """
    out = np.asarray(ns, dtype=np.int64)
    for _ in range(3):
        back = np.rint((out / 1e9) * 1e9).astype(np.int64)
        if np.array_equal(back, out):
            break
        out = back
    return out


def _tum_stamp(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def _write_tum(path: Path, stamps_ns: np.ndarray, T: np.ndarray) -> None:
    t, q = poses.to_tq(T)
    lines = [
        f"{_tum_stamp(int(s))} " + " ".join(f"{v:.12f}" for v in (*tt, *qq))
        for s, tt, qq in zip(stamps_ns, t, q)
    ]
    path.write_text("\n".join(lines) + "\n")


def load_truth(out: str | Path) -> Truth:
    """The ground truth of a simulated session folder (DIR/truth)."""
    truth = Path(out) / "truth"
    stamps, map_T_footprint = read_tum(truth / "footprint.tum")
    x_stamps, mount_T_device = read_tum(truth / "extrinsic.tum")
    if not np.array_equal(stamps, x_stamps):
        raise InputError(f"{truth}: footprint.tum and extrinsic.tum have different stamps")
    ext = yaml.safe_load((truth / "extrinsic.yaml").read_text())
    extrinsic = poses.from_tq(np.array(ext["translation"]), np.array(ext["rotation_xyzw"]))
    scenario = yaml.safe_load((truth / "scenario.yaml").read_text())
    return Truth(stamps, map_T_footprint, mount_T_device, extrinsic, scenario)


# --------------------------------------------------------------------------- geometry


def _planar(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """odom_T_footprint (N, 4, 4) of a base at (x, y) [m] heading yaw [rad]."""
    T = np.tile(np.eye(4), (len(x), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3] = x, y
    return T


def _perturb(T: np.ndarray, rng: np.random.Generator, sigma_rot: float, sigma_trans: float) -> np.ndarray:
    """T * exp(noise) with white body-frame noise (rotation [rad], translation [m])."""
    n = len(T)
    D = np.tile(np.eye(4), (n, 1, 1))
    D[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, sigma_rot, (n, 3))).as_matrix()
    D[:, :3, 3] = rng.normal(0.0, sigma_trans, (n, 3))
    return T @ D


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _transform(rotvec: np.ndarray, translation: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = translation
    return T


def _tq_dict(T: np.ndarray) -> dict[str, list[float]]:
    t, q = poses.to_tq(T)
    return {"translation": [float(v) for v in t], "rotation_xyzw": [float(v) for v in q]}


# --------------------------------------------------------------------------- simulate


@dataclass
class _Fault:
    kind: str
    topic: str
    stamp_ns: int
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "topic": self.topic, "stamp": self.stamp_ns / 1e9, "detail": self.detail}


def simulate(robot: str, scenario: str, seed: int, out: str | Path, options: SimOptions | None = None,
             force: bool = False) -> Path:
    """Write a simulated session with its ground truth into the folder ``out``; returns ``out``.

    See ``write_session`` for the arguments and errors.
    """
    return write_session(robot, scenario, seed, out, options, force).out


def write_session(robot: str, scenario: str, seed: int, out: str | Path, options: SimOptions | None = None,
                  force: bool = False) -> SimResult:
    """Write a simulated session with its ground truth into the folder ``out``, and count what was written.

    Args:
        robot: a shipped robot (``pepper``, ``rover``) or the path of a slamcal
            config YAML whose robot section names any URDF and frames.
        scenario: one of SCENARIOS.
        seed: everything random (true X, map frame, phases, noise) follows from it.
        out: the session folder DIR (see the module docstring for its layout).
        options: rates, noises, lag, clock offset, duration.
        force: replace an existing DIR/session (and the files beside it).

    Raises:
        SessionError: DIR/session exists and ``force`` is false.
        ConfigError: unknown robot or scenario, a bad robot config.
        InputError: option values that cannot make a session.
    """
    options = options or SimOptions()
    options.check()
    out = Path(out)
    if scenario not in SCENARIOS:
        raise ConfigError(f"simulate: unknown scenario '{scenario}' (known: {', '.join(SCENARIOS)})")
    if (out / "session").exists() and not force:
        raise SessionError(f"{out / 'session'} exists already: will not overwrite a session (use --force)")
    if options.duration is not None and options.duration < MIN_DURATION[scenario]:
        raise InputError(f"simulate: scenario {scenario} needs a duration of at least "
                         f"{MIN_DURATION[scenario]} s, got {options.duration}")
    rob = _load_robot(robot, options)
    lag = options.lag if options.lag is not None else (0.15 if scenario == "swing" else 0.0)
    noise = options.noise

    truth_ss, dev_ss, joint_ss, odom_ss, floor_ss = np.random.SeedSequence(seed).spawn(5)
    rng = np.random.default_rng(truth_ss)

    # The true mounting: the HoloLens nominal (or the config's guess), a few degrees and 1-2 cm off.
    guess = rob.config.extrinsic_guess
    nominal = np.eye(4)
    if guess is not None:
        nominal = poses.from_tq(np.array(guess.translation), np.array(guess.rotation_xyzw))
    else:
        nominal[:3, :3], nominal[:3, 3] = NOMINAL_MOUNT_R_DEVICE, NOMINAL_MOUNT_P_DEVICE
    X0 = nominal @ _transform(_random_unit(rng) * math.radians(rng.uniform(2.0, 5.0)), np.zeros(3))
    X0[:3, 3] += _random_unit(rng) * rng.uniform(0.01, 0.02)

    # The map is y-up like a HoloLens's: odom z goes to map +y, then a yaw and an offset.
    map_T_odom = np.eye(4)
    map_T_odom[:3, :3] = (Rotation.from_rotvec([-math.pi / 2, 0, 0])
                          * Rotation.from_rotvec([0, 0, rng.uniform(-math.pi, math.pi)])).as_matrix()
    map_T_odom[:3, 3] = rng.uniform(-3.0, 3.0, 3)
    normal = map_T_odom[:3, 2] / np.linalg.norm(map_T_odom[:3, 2])
    floor_coef = np.array([*normal, -normal @ map_T_odom[:3, 3]])

    joint_phase = options.joint_phase if options.joint_phase is not None else rng.uniform(0, 1 / options.joint_rate)
    odom_phase = options.odom_phase if options.odom_phase is not None else rng.uniform(0, 1 / options.odom_rate)
    drift_dir_rot, drift_dir_trans = _random_unit(rng), _random_unit(rng)
    drift_rot = math.radians(rng.uniform(1.5, 2.5))  # rad over the session
    drift_trans = rng.uniform(0.002, 0.005)  # m over the session
    odom_signs = rng.choice([-1.0, 1.0], 2)
    supplied_rot_dir, supplied_trans_dir = _random_unit(rng), _random_unit(rng)
    jump_dir = rng.uniform(0, 2 * math.pi)

    # The choreography.
    duration = options.duration if options.duration is not None else DEFAULT_DURATION[scenario]
    head = {n: rob.standing[n] for n in (rob.yaw, rob.pitch) if n is not None}
    tl = _build_timeline(scenario, duration, rob.yaw, rob.pitch, head, rob.limits)
    t_end = tl.t
    start_ns = int(round(options.start * 1e9))
    offset_ns = int(round(options.clock_offset * 1e9))

    # Device stamps [ns since start] and true states at them.
    dev_rel = _written_ns(start_ns + _grid_ns(options.device_rate, 0.0, t_end, 0.0)) - start_ns
    dev_t = dev_rel * 1e-9
    n_dev = len(dev_rel)
    log.info("simulating %s/%s seed %d: %.1f s, %d device poses", rob.name, scenario, seed, t_end, n_dev)

    def joints_at(t: np.ndarray) -> np.ndarray:
        """True positions (N, len(reported)) of the reported joints at times t [s from start]."""
        cols = []
        x, y, yaw, path = tl.base(t)
        for name in rob.model.chain_joints:
            cols.append(tl.head[name].at(t) if name in tl.head else np.full(t.shape, rob.standing[name]))
        for w in rob.wheels:
            cols.append(w.sign * (path - yaw * w.lateral) / w.radius)
        return np.stack(cols, axis=1) if cols else np.zeros((len(t), 0))

    def drift_of(t: np.ndarray) -> np.ndarray:
        """X0^-1 X(t): the strap's slow slip (drift scenario only)."""
        D = np.tile(np.eye(4), (len(t), 1, 1))
        if scenario != "drift":
            return D
        s = _ease((t - 0.1 * t_end) / (0.8 * t_end))
        D[:, :3, :3] = Rotation.from_rotvec(s[:, None] * drift_dir_rot * drift_rot).as_matrix()
        D[:, :3, 3] = s[:, None] * drift_dir_trans * drift_trans
        return D

    names = tuple(rob.reported)
    q_dev = joints_at(dev_t)
    footprint_T_mount = rob.model.footprint_T_mount_batch(names, q_dev)
    bx, by, byaw, _ = tl.base(dev_t)
    odom_T_footprint = _planar(bx, by, byaw)
    map_T_footprint = map_T_odom @ odom_T_footprint
    mount_T_device = X0 @ drift_of(dev_t)
    map_T_device = map_T_footprint @ footprint_T_mount @ mount_T_device
    meas_T = map_T_device
    if noise:
        meas_T = _perturb(map_T_device, np.random.default_rng(dev_ss),
                          options.device_rotation_noise, options.device_translation_noise)

    # Joint states: own phase, robot clock, lagged, encoder noise.
    margin = 0.05 + abs(options.clock_offset) + abs(lag)
    joint_rel = _grid_ns(options.joint_rate, -margin, t_end + margin, joint_phase)  # true time
    joint_stamp = _written_ns(start_ns + offset_ns + _drifted_ns(joint_rel, options.clock_drift))
    joint_true = _true_s(joint_stamp - offset_ns - start_ns, options.clock_drift)
    joint_values = joints_at(joint_true - lag)
    # Robot streams run |clock_offset| longer at both ends; the samples the synchronised session
    # has get the very same noise (so that sessions differing only in offset compare fairly).
    core = (0.05 + abs(lag), t_end + 0.05 + abs(lag))
    if noise and options.joint_noise > 0:
        joint_values = joint_values + _core_noise(joint_ss, joint_true, core, options.joint_noise,
                                                  joint_values.shape[1])[0]
    if scenario == "faults":
        # The joint states start late and stop early (outside_joint_span), cut from bidir's very
        # samples, noise and all: faults is bidir of the same seed with faults injected.
        keep = (joint_true >= 0.5 - 1e-9) & (joint_true <= t_end - 0.5 + 1e-9)
        joint_stamp, joint_true, joint_values = joint_stamp[keep], joint_true[keep], joint_values[keep]

    # Odometry: drives and turns, with scale errors (slow drift) and white noise.
    has_odom = scenario in ("rover", "rover-nofloor", "drift")
    odom_stamp = np.zeros(0, dtype=np.int64)
    odom_log = np.zeros(0, dtype=np.int64)  # ns, true time (received when sent)
    odom_T = np.zeros((0, 4, 4))
    if has_odom:
        odom_rel = _grid_ns(options.odom_rate, -margin, t_end + margin, odom_phase)
        odom_stamp = _written_ns(start_ns + offset_ns + _drifted_ns(odom_rel, options.clock_drift))
        odom_true = _true_s(odom_stamp - offset_ns - start_ns, options.clock_drift)
        odom_log = start_ns + np.rint(odom_true * 1e9).astype(np.int64)
        scale_d = 1.0 + (odom_signs[0] * options.odom_drift if noise else 0.0)
        scale_r = 1.0 + (odom_signs[1] * options.odom_drift if noise else 0.0)
        ox, oy, oyaw, _ = tl.base(odom_true, scale_d, scale_r)
        odom_T = _planar(ox, oy, oyaw)
        if noise:
            nx, ny, nyaw = _core_noise(odom_ss, odom_true, core,
                                       (options.odom_translation_noise, options.odom_translation_noise,
                                        options.odom_rotation_noise))
            odom_T = _planar(ox + nx, oy + ny, oyaw + nyaw)

    # The floor as the device sees it, ~1 Hz (no header: its time is the log time).
    has_floor = scenario != "rover-nofloor"
    floor_rel = _grid_ns(options.floor_rate, 0.0, t_end, 0.0) if has_floor else np.zeros(0, dtype=np.int64)
    floor_coefs = np.tile(floor_coef, (len(floor_rel), 1))
    if noise and has_floor:
        f_rng = np.random.default_rng(floor_ss)
        for i in range(len(floor_coefs)):
            tilt = f_rng.normal(0.0, options.floor_angle_noise, 3)
            tilt -= (tilt @ normal) * normal  # a tilt about a horizontal axis
            n = Rotation.from_rotvec(tilt).apply(normal)
            floor_coefs[i] = [*n, floor_coef[3] + f_rng.normal(0, options.floor_offset_noise)]

    # Device records [stamp ns, log ns, translation, quat_xyzw] and their faults.
    dev_tr, dev_q = poses.to_tq(meas_T)
    dev_stamp = start_ns + dev_rel
    device = [[int(s), int(s), dev_tr[i].copy(), dev_q[i].copy()] for i, s in enumerate(dev_stamp)]
    # [stamp ns (robot clock), log ns (true = device clock: received when sent), names, values]
    joint_log = start_ns + np.rint(joint_true * 1e9).astype(np.int64)
    joints = [[int(s), int(joint_log[i]), list(names), joint_values[i].copy()] for i, s in enumerate(joint_stamp)]
    faults: list[_Fault] = []
    jumps: list[list[float]] = []
    if scenario == "faults":
        device = _inject_faults(device, joints, dev_t, joint_true, t_end, start_ns, faults, jumps,
                                normal, jump_dir)

    # Truth at every device stamp written (one line per stamp; the gap has none).
    kept = sorted({r[0] for r in device})
    index = np.searchsorted(dev_stamp, kept)

    scenario_doc = {
        "robot": rob.name,
        "robot_config": str(robot_config_path(robot).resolve()),
        "scenario": scenario,
        "seed": int(seed),
        "options": {**dataclasses.asdict(options), "duration": float(t_end), "lag": float(lag),
                    "joint_phase": float(joint_phase), "odom_phase": float(odom_phase)},
        "map_frame": MAP_FRAME,
        "odom_frame": ODOM_FRAME,
        "mount_frame": rob.model.mount_frame,
        "footprint_frame": rob.model.footprint_frame,
        "start": dev_stamp[0] / 1e9,
        "end": dev_stamp[-1] / 1e9,
        "map_T_odom": _tq_dict(map_T_odom),
        "floor_coef": [float(v) for v in floor_coef],  # the true floor in map, unit normal up
        "floor_published": has_floor,
        "odom_published": has_odom,
        "joint_lag": float(lag),  # s: a joint state reports the joints this long before its stamp
        "clock_offset": float(options.clock_offset),  # s: robot stamps minus device stamps (at the start)
        "clock_drift": float(options.clock_drift),  # s/s: robot clock rate minus 1
        "joints": {"reported": list(names), "yaw": rob.yaw, "pitch": rob.pitch,
                   "wheels": [w.name for w in rob.wheels]},
        "drift": {"rotvec": [float(v) for v in drift_dir_rot * drift_rot],
                  "translation": [float(v) for v in drift_dir_trans * drift_trans]} if scenario == "drift" else None,
        "faults": [f.as_dict() for f in sorted(faults, key=lambda f: (f.stamp_ns, f.kind))],
        "jumps": jumps,
        "segments": [{"kind": k, "t0": (start_ns + a * 1e9) / 1e9, "t1": (start_ns + b * 1e9) / 1e9}
                     for k, a, b in tl.segments if b > a],
    }

    # Write everything into a scratch folder, then move it into place.
    out.parent.mkdir(parents=True, exist_ok=True)
    scratch = out.parent / f".{out.name}.partial-{os.getpid()}"
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.mkdir()
    try:
        (scratch / "truth").mkdir()
        shutil.copyfile(rob.model.urdf, scratch / "robot.urdf")
        (scratch / "config.yaml").write_text(_config_yaml(rob, nominal if options.extrinsic_guess else None))
        ext_doc = {"mount_frame": rob.model.mount_frame, **_tq_dict(X0)}
        (scratch / "truth" / "extrinsic.yaml").write_text(yaml.safe_dump(ext_doc, sort_keys=False, default_flow_style=None))
        _write_tum(scratch / "truth" / "extrinsic.tum", np.array(kept), mount_T_device[index])
        _write_tum(scratch / "truth" / "footprint.tum", np.array(kept), map_T_footprint[index])
        (scratch / "truth" / "scenario.yaml").write_text(yaml.safe_dump(to_plain(scenario_doc), sort_keys=False, default_flow_style=None))
        if scenario == "swing":
            wrong = X0 @ _transform(supplied_rot_dir * math.radians(1.0), supplied_trans_dir * 0.005)
            (scratch / "calibration_supplied.yaml").write_text(_supplied_yaml(rob.model.mount_frame, wrong))
        counts = _write_bag(scratch / "session", rob, device, joints, odom_stamp, odom_T, odom_log,
                            floor_rel + start_ns, floor_coefs)
        _move_into_place(scratch, out, force)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    result = SimResult(out, counts[0], counts[1], counts[2], counts[3], len(faults), (dev_stamp[-1] - dev_stamp[0]) / 1e9)
    log.info("wrote %s: %d device poses, %d joint states, %d odometry, %d floor, %d faults",
             out, *counts, len(faults))
    return result


def _inject_faults(device: list, joints: list, dev_t: np.ndarray, joint_true: np.ndarray, t_end: float,
                   start_ns: int, faults: list[_Fault], jumps: list[list[float]], normal: np.ndarray,
                   jump_dir: float) -> list:
    """Every kind of bad input of the faults scenario, each recorded with its stamp."""
    topic_dev, topic_joint = "/device/pose", "/joint_states"

    def at(fraction: float) -> int:
        return int(np.argmin(np.abs(dev_t - fraction * t_end)))

    def record(kind: str, topic: str, stamp_ns: int, detail: str) -> None:
        faults.append(_Fault(kind, topic, int(stamp_ns), detail))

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
    side = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    side = Rotation.from_rotvec(normal * jump_dir).apply(side)
    j0 = at(0.80)
    # map' = J map: a 3 deg turn about the device's position at the jump, and a 0.4 m shift.
    pivot = device[j0][2]
    J = _transform(normal * math.radians(3.0), side * 0.4 + pivot) @ _transform(np.zeros(3), -pivot)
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
    return [r for r in device if id(r) not in dropped]


def _config_yaml(rob: _Robot, guess: np.ndarray | None) -> str:
    """DIR/config.yaml: the robot (URDF copied beside it), the guess, the source's non-default sections."""
    doc: dict[str, Any] = {
        "robot": {
            "urdf": "robot.urdf",
            "mount_frame": rob.model.mount_frame,
            "footprint_frame": rob.model.footprint_frame,
            "standing_pose": {k: float(v) for k, v in rob.config.robot.standing_pose.items()},
        }
    }
    if guess is not None:
        doc["extrinsic_guess"] = _tq_dict(guess)
    source, default = rob.config.to_dict(), Config().to_dict()
    for key in source:
        if key not in ("robot", "extrinsic_guess", "floor") and source[key] != default[key]:
            doc[key] = source[key]
    head = ("# slamcal config of a simulated session (slamcal simulate). The floor is on /floor\n"
            "# (none in rover-nofloor); extrinsic_guess is the nominal mounting, not the truth.\n")
    return head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def _supplied_yaml(mount_frame: str, mount_T_device: np.ndarray) -> str:
    doc = {
        "mount_frame": mount_frame,
        **_tq_dict(mount_T_device),
        "std": {"tx": 0.002, "ty": 0.002, "tz": 0.002, "rx": 0.003, "ry": 0.003, "rz": 0.003},
        "observability": {k: "motion" for k in ("tx", "ty", "tz", "rx", "ry", "rz")},
    }
    return ("# A calibration supplied with the swing session: about 1 deg and 5 mm off the truth.\n"
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def _write_bag(path: Path, rob: _Robot, device: list, joints: list, odom_stamp: np.ndarray, odom_T: np.ndarray,
               odom_log: np.ndarray, floor_log: np.ndarray, floor_coefs: np.ndarray) -> tuple[int, int, int, int]:
    """The session as rosbag2 MCAP, messages in log-time order."""
    topics = rob.config.topics
    records: list[tuple[int, int, int, int]] = []  # (log ns, kind, index, tie-break)
    records += [(r[1], 0, i, 0) for i, r in enumerate(device)]
    records += [(r[1], 1, i, 0) for i, r in enumerate(joints)]
    records += [(int(s), 2, i, 0) for i, s in enumerate(odom_log)]
    records += [(int(s), 3, i, 0) for i, s in enumerate(floor_log)]
    records.sort()
    odom_t, odom_q = poses.to_tq(odom_T) if len(odom_T) else (np.zeros((0, 3)), np.zeros((0, 4)))
    total = len(records)
    step = max(total // 5, 1)
    with SessionWriter(path) as writer:
        for n, (log_ns, kind, i, _) in enumerate(records):
            log_s = log_ns / 1e9
            if kind == 0:
                stamp, _, t, q = device[i]
                writer.device_pose(topics.device_pose, stamp / 1e9, MAP_FRAME, t, q, log_time=log_s)
            elif kind == 1:
                stamp, _, names, values = joints[i]
                writer.joint_state(topics.joint_states, stamp / 1e9, names, values, log_time=log_s)
            elif kind == 2:
                writer.odometry(topics.odom, odom_stamp[i] / 1e9, ODOM_FRAME, rob.model.footprint_frame,
                                odom_t[i], odom_q[i], log_time=log_s)
            else:
                writer.plane(topics.floor, log_s, floor_coefs[i])
            if total > 20_000 and (n + 1) % step == 0:
                log.info("writing %s: %d%% of %d messages", path.name, 100 * (n + 1) // total, total)
    return len(device), len(joints), len(odom_stamp), len(floor_log)


def _move_into_place(scratch: Path, out: Path, force: bool) -> None:
    """Move the scratch folder's contents into ``out`` (a rename when ``out`` is new)."""
    if not out.exists():
        scratch.rename(out)
        return
    for item in scratch.iterdir():
        target = out / item.name
        if target.exists():
            if not force:
                raise SessionError(f"{target} exists already: will not overwrite (use --force)")
            if target.is_dir():
                shutil.rmtree(target)
            else:
                target.unlink()
        item.rename(target)


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal simulate``."""
    which = parser.add_mutually_exclusive_group()
    shipped = sorted(p.stem for p in robots_dir().glob("*.yaml")) or list(ROBOTS)
    which.add_argument("--robot", choices=shipped, default="pepper", help="a shipped robot (default pepper)")
    which.add_argument("--robot-config", metavar="PATH", help="a slamcal config naming any URDF and frames")
    parser.add_argument("--scenario", choices=SCENARIOS, default="bidir", help="what the robot does (default bidir)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (true X, map frame, noise)")
    parser.add_argument("--out", required=True, metavar="DIR", help="the session folder to write")
    parser.add_argument("--force", action="store_true", help="replace an existing DIR/session")
    d = SimOptions()
    parser.add_argument("--duration", type=float, metavar="S",
                        help="session length [s] (drift: 600; swing: 40; others: their choreography, stretched)")
    parser.add_argument("--device-rate", type=float, default=d.device_rate, metavar="HZ")
    parser.add_argument("--joint-rate", type=float, default=d.joint_rate, metavar="HZ")
    parser.add_argument("--odom-rate", type=float, default=d.odom_rate, metavar="HZ")
    parser.add_argument("--floor-rate", type=float, default=d.floor_rate, metavar="HZ")
    parser.add_argument("--joint-phase", type=float, metavar="S", help="joint sampling after the device grid")
    parser.add_argument("--odom-phase", type=float, metavar="S", help="odometry sampling after the device grid")
    parser.add_argument("--no-noise", action="store_true", help="exact measurements (the strap's drift stays)")
    parser.add_argument("--device-translation-noise", type=float, default=d.device_translation_noise, metavar="M")
    parser.add_argument("--device-rotation-noise", type=float, default=d.device_rotation_noise, metavar="RAD")
    parser.add_argument("--joint-noise", type=float, default=d.joint_noise, metavar="RAD")
    parser.add_argument("--odom-translation-noise", type=float, default=d.odom_translation_noise, metavar="M")
    parser.add_argument("--odom-rotation-noise", type=float, default=d.odom_rotation_noise, metavar="RAD")
    parser.add_argument("--odom-drift", type=float, default=d.odom_drift, metavar="FRACTION",
                        help="odometry scale error of distance and turning")
    parser.add_argument("--floor-angle-noise", type=float, default=d.floor_angle_noise, metavar="RAD")
    parser.add_argument("--floor-offset-noise", type=float, default=d.floor_offset_noise, metavar="M")
    parser.add_argument("--lag", type=float, metavar="S", help="joint states lag the joints (swing: 0.15, else 0)")
    parser.add_argument("--clock-offset", type=float, default=d.clock_offset, metavar="S",
                        help="robot stamps minus device stamps (calib.yaml's time_offset is minus this);"
                             " beyond --start - 1 s also raise --start")
    parser.add_argument("--clock-drift", type=float, default=d.clock_drift, metavar="S_PER_S",
                        help="the robot clock runs fast by this (1e-4 = 100 ppm: the offset grows 6 ms a minute)")
    parser.add_argument("--start", type=float, default=d.start, metavar="S", help="first device stamp")
    parser.add_argument("--yaw-joint", metavar="NAME", help="head joint turning about up (default: found)")
    parser.add_argument("--pitch-joint", metavar="NAME", help="head joint turning about a horizontal axis")
    parser.add_argument("--no-extrinsic-guess", action="store_true", help="leave extrinsic_guess out of config.yaml")


def options_from_args(args: argparse.Namespace) -> SimOptions:
    """SimOptions from parsed ``slamcal simulate`` arguments."""
    return SimOptions(
        duration=args.duration,
        device_rate=args.device_rate,
        joint_rate=args.joint_rate,
        odom_rate=args.odom_rate,
        floor_rate=args.floor_rate,
        joint_phase=args.joint_phase,
        odom_phase=args.odom_phase,
        noise=not args.no_noise,
        device_translation_noise=args.device_translation_noise,
        device_rotation_noise=args.device_rotation_noise,
        joint_noise=args.joint_noise,
        odom_translation_noise=args.odom_translation_noise,
        odom_rotation_noise=args.odom_rotation_noise,
        odom_drift=args.odom_drift,
        floor_angle_noise=args.floor_angle_noise,
        floor_offset_noise=args.floor_offset_noise,
        lag=args.lag,
        clock_offset=args.clock_offset,
        clock_drift=args.clock_drift,
        start=args.start,
        yaw_joint=args.yaw_joint,
        pitch_joint=args.pitch_joint,
        extrinsic_guess=not args.no_extrinsic_guess,
    )


def main(args: argparse.Namespace) -> int:
    """``slamcal simulate``: write the session and say what was written."""
    robot = args.robot_config or args.robot
    result = write_session(robot, args.scenario, args.seed, Path(args.out), options_from_args(args), force=args.force)
    print(f"{result.out}: {args.scenario} on {Path(robot).stem}, seed {args.seed}, {result.duration:.1f} s: "
          f"{result.device_poses} device poses, {result.joint_states} joint states, {result.odometry} odometry, "
          f"{result.floors} floor, {result.faults} faults")
    return 0
