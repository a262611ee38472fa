"""Synthetic sessions with their ground truth: ``slamcal simulate``.

A simulated robot (any URDF; Pepper and the rover ship) wears a SLAM device
strapped in front of its head like a HoloLens. The device publishes
``map_T_device = map_T_odom * odom_T_footprint * footprint_T_mount(q) * X(t)``
in a y-up map; the robot publishes its joints (lagged, on its own clock and
phase), its odometry (with a slow drift) and, where the scenario has one, the
floor plane seen by the device. Everything the estimators should recover is
written beside the session:

    DIR/session/                rosbag2 MCAP with the topics of the interface reference (docs/interface.md)
    DIR/config.yaml             the slamcal config (robot.urdf copied to DIR/robot.urdf)
    DIR/truth/extrinsic.yaml    X = mount_T_device at the start (calib.yaml layout)
    DIR/truth/extrinsic.tum     X(t) at each device stamp (changes only by drift)
    DIR/truth/footprint.tum     map_T_footprint at each device stamp
    DIR/truth/scenario.yaml     seed, options, map_T_odom, floor, lag, clock offset,
                                faults, jumps and motion segments (navigate: its navigation section)
    DIR/truth/footprint_map.tum (navigate) map_T_footprint in the navigation map (z up, the floor
                                at z = 0) at every device-grid stamp, the tracking loss included
    DIR/truth/map_odom.tum      (navigate) the true map -> odom at each /odom stamp: composed with
                                that /odom message it gives the true footprint in the navigation map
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
    navigate       the base tours a building (legs of 8 and 5 m round a block of corridors at
                   0.4 m/s, a stop, a pitch sweep and a left turn at each corner) while the
                   head scans; the odometry drifts (distance scale 1-2 % off, turning 1-3 %);
                   about halfway, centred on the leg then driven, the device loses tracking for
                   8 s (no device pose, no floor) and relocalizes in a new device map (y-up,
                   another origin and heading; the floor comes in the map current at its
                   time); /initialpose, the true footprint in the navigation map 1 s in (240 s)

``duration`` sets the length of swing, drift and navigate (navigate: as many
legs of the tour as fit), and stretches or squeezes the fixed choreographies
of bidir, rover and faults (speeds scale with it).

The navigate scenario has two maps besides odom: the navigation map ``map``
(z up, the floor at z = 0: what a navigation stack plans in; /initialpose is
in it) and the device's maps (``device_map``, each y-up, the frame of
/device/pose and /floor, whose frame_id is ``map`` too, as many devices name
it). ``truth/footprint.tum`` holds the footprint in the device map current at
each device stamp, ``truth/footprint_map.tum`` in the navigation map;
scenario.yaml's ``navigation`` section gives each device map's
``T_map_devicemap`` and floor, the loss (last and first device pose around
it, the odometry's own drift over it), the relocalization stamp and the
initial pose; its top-level ``map_T_odom`` and ``floor_coef`` are the first
device map's.

Times: the device clock is the reference ("true time"). Robot stamps
(joints, odometry) are ``true time + clock_offset`` (plus ``clock_drift``
times the true time since the start: a robot clock that runs fast); a joint
state stamped ``s`` reports the joints at true time ``s - clock_offset - lag``
(with drift: the true time of ``s``, minus ``lag``). Stamps are
whole nanoseconds, and the truth is computed at exactly the written stamps.
Bag log times are true times, except where the faults scenario delays a
message to make log order differ from stamp order.

The pieces: ``estimator.sim.scenarios`` (the choreographies),
``estimator.sim.robots`` (the robot models and what is found in a URDF),
``estimator.sim.sampling`` (``SimOptions``, stamps, clocks, noise), ``estimator.sim.faults``
(the faults scenario's bad input), ``estimator.sim.navigate`` (the navigate scenario's maps,
tracking loss and truth); this module draws the truth, makes the
streams, writes the folder, and is the command.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from estimator.config import Config
from estimator.core import poses
from estimator.core.plain import to_plain
from estimator.errors import ConfigError, InputError, SessionError
from estimator.io import messages as msgs
from estimator.io.bags import SessionWriter
from estimator.io.trajectories import format_tum, read_tum
from estimator.sim import navigate as nav
from estimator.sim.faults import Fault, inject_faults
from estimator.sim.robots import ROBOTS, SimRobot, load_robot, robot_config_path, robots_dir
from estimator.sim.sampling import (
    SimOptions,
    core_noise,
    drifted_ns,
    grid_ns,
    perturb,
    planar,
    random_unit,
    transform,
    true_s,
    written_ns,
)
from estimator.sim.scenarios import DEFAULT_DURATION, MIN_DURATION, SCENARIOS, Timeline, build_timeline, ease

log = logging.getLogger(__name__)

# Nominal mounting: a HoloLens on the face (device x right, y up, z back toward
# the wearer) 9 cm in front of and 10 cm above the mount origin (mount x forward, z up).
NOMINAL_MOUNT_R_DEVICE = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
NOMINAL_MOUNT_P_DEVICE = np.array([0.09, 0.0, 0.10])

MAP_FRAME = "map"
ODOM_FRAME = "odom"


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


# --------------------------------------------------------------------------- the steps of a session


@dataclass(frozen=True)
class _Draws:
    """What the seed decides before any noise (``truth_ss``'s stream, drawn in this order by ``_draw_truth``)."""

    nominal: np.ndarray  # (4, 4) the mounting the truth is drawn around
    X0: np.ndarray  # (4, 4) the true mount_T_device at the start
    map_T_odom: np.ndarray  # (4, 4)
    joint_phase: float  # s after the device grid
    odom_phase: float  # s after the device grid
    drift_dir_rot: np.ndarray  # (3,) unit: the strap's slip, rotation
    drift_dir_trans: np.ndarray  # (3,) unit: and translation
    drift_rot: float  # rad over the session
    drift_trans: float  # m over the session
    odom_signs: np.ndarray  # (2,) signs of the distance and turning scale errors
    supplied_rot_dir: np.ndarray  # (3,) unit: the supplied calibration's error directions (swing)
    supplied_trans_dir: np.ndarray  # (3,) unit
    jump_dir: float  # rad: the relocalization jump's direction along the floor (faults)

    @property
    def normal(self) -> np.ndarray:
        """The floor's unit normal in map (odom's z)."""
        return self.map_T_odom[:3, 2] / np.linalg.norm(self.map_T_odom[:3, 2])

    @property
    def floor_coef(self) -> np.ndarray:
        """The true floor ``[a, b, c, d]`` in map, unit normal up."""
        normal = self.normal
        return np.array([*normal, -normal @ self.map_T_odom[:3, 3]])


def _draw_truth(rng: np.random.Generator, rob: SimRobot, options: SimOptions) -> _Draws:
    """The true mounting, the map frame, the phases and the random directions, from the seed's truth stream."""
    # The true mounting: the HoloLens nominal (or the config's guess), a few degrees and 1-2 cm off.
    guess = rob.config.extrinsic_guess
    nominal = np.eye(4)
    if guess is not None:
        nominal = poses.from_tq(np.array(guess.translation), np.array(guess.rotation_xyzw))
    else:
        nominal[:3, :3], nominal[:3, 3] = NOMINAL_MOUNT_R_DEVICE, NOMINAL_MOUNT_P_DEVICE
    X0 = nominal @ transform(random_unit(rng) * math.radians(rng.uniform(2.0, 5.0)), np.zeros(3))
    X0[:3, 3] += random_unit(rng) * rng.uniform(0.01, 0.02)

    # The map is y-up like a HoloLens's: odom z goes to map +y, then a yaw and an offset.
    map_T_odom = np.eye(4)
    map_T_odom[:3, :3] = (Rotation.from_rotvec([-math.pi / 2, 0, 0])
                          * Rotation.from_rotvec([0, 0, rng.uniform(-math.pi, math.pi)])).as_matrix()
    map_T_odom[:3, 3] = rng.uniform(-3.0, 3.0, 3)

    joint_phase = options.joint_phase if options.joint_phase is not None else rng.uniform(0, 1 / options.joint_rate)
    odom_phase = options.odom_phase if options.odom_phase is not None else rng.uniform(0, 1 / options.odom_rate)
    drift_dir_rot, drift_dir_trans = random_unit(rng), random_unit(rng)
    drift_rot = math.radians(rng.uniform(1.5, 2.5))  # rad over the session
    drift_trans = rng.uniform(0.002, 0.005)  # m over the session
    odom_signs = rng.choice([-1.0, 1.0], 2)
    supplied_rot_dir, supplied_trans_dir = random_unit(rng), random_unit(rng)
    jump_dir = rng.uniform(0, 2 * math.pi)
    return _Draws(nominal, X0, map_T_odom, joint_phase, odom_phase, drift_dir_rot, drift_dir_trans, drift_rot,
                  drift_trans, odom_signs, supplied_rot_dir, supplied_trans_dir, jump_dir)


@dataclass(frozen=True)
class _Clock:
    """Where the streams sit in time: the first device stamp, the robot clock, the joint lag."""

    start_ns: int  # the first device stamp [ns]
    offset_ns: int  # robot stamps minus device stamps at the start [ns]
    drift: float  # s/s: the robot clock runs this much fast
    lag: float  # s the joint states lag the joints
    margin: float  # s the robot streams extend beyond the session at both ends
    core: tuple[float, float]  # the times [s from the start] whose noise matches a synchronised session's


@dataclass
class _Motion:
    """The true motion: the choreography on the robot, and the strap's slow slip (drift scenario only)."""

    scenario: str
    tl: Timeline
    rob: SimRobot
    draws: _Draws

    def joints_at(self, t: np.ndarray) -> np.ndarray:
        """True positions (N, len(reported)) of the reported joints at times t [s from start]."""
        cols = []
        x, y, yaw, path = self.tl.base(t)
        for name in self.rob.model.chain_joints:
            cols.append(self.tl.head[name].at(t) if name in self.tl.head else np.full(t.shape, self.rob.standing[name]))
        for w in self.rob.wheels:
            cols.append(w.sign * (path - yaw * w.lateral) / w.radius)
        return np.stack(cols, axis=1) if cols else np.zeros((len(t), 0))

    def drift_of(self, t: np.ndarray) -> np.ndarray:
        """X0^-1 X(t): the strap's slow slip (drift scenario only)."""
        D = np.tile(np.eye(4), (len(t), 1, 1))
        if self.scenario != "drift":
            return D
        t_end = self.tl.t
        d = self.draws
        s = ease((t - 0.1 * t_end) / (0.8 * t_end))
        D[:, :3, :3] = Rotation.from_rotvec(s[:, None] * d.drift_dir_rot * d.drift_rot).as_matrix()
        D[:, :3, 3] = s[:, None] * d.drift_dir_trans * d.drift_trans
        return D


def _device_truth(motion: _Motion, dev_t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """map_T_footprint, mount_T_device = X(t) and map_T_device (each (N, 4, 4)) at the device times."""
    rob = motion.rob
    q_dev = motion.joints_at(dev_t)
    footprint_T_mount = rob.model.footprint_T_mount_batch(tuple(rob.reported), q_dev)
    bx, by, byaw, _ = motion.tl.base(dev_t)
    odom_T_footprint = planar(bx, by, byaw)
    map_T_footprint = motion.draws.map_T_odom @ odom_T_footprint
    mount_T_device = motion.draws.X0 @ motion.drift_of(dev_t)
    map_T_device = map_T_footprint @ footprint_T_mount @ mount_T_device
    return map_T_footprint, mount_T_device, map_T_device


def _device_stream(map_T_device: np.ndarray, dev_stamp: np.ndarray, options: SimOptions,
                   ss: np.random.SeedSequence) -> list:
    """Device records ``[stamp ns, log ns, translation, quat_xyzw]``: the true poses with body-frame noise."""
    meas_T = map_T_device
    if options.noise:
        meas_T = perturb(map_T_device, np.random.default_rng(ss),
                         options.device_rotation_noise, options.device_translation_noise)
    dev_tr, dev_q = poses.to_tq(meas_T)
    return [[int(s), int(s), dev_tr[i].copy(), dev_q[i].copy()] for i, s in enumerate(dev_stamp)]


def _joint_stream(motion: _Motion, clock: _Clock, t_end: float, options: SimOptions,
                  ss: np.random.SeedSequence) -> tuple[list, np.ndarray]:
    """Joint-state records ``[stamp ns (robot clock), log ns (true time), names, values]`` and their true times [s].

    Their own phase, the robot clock, lagged, with encoder noise. Robot streams run
    ``|clock_offset|`` longer at both ends; the samples the synchronised session has get
    the very same noise (so that sessions differing only in offset compare fairly).
    """
    joint_rel = grid_ns(options.joint_rate, -clock.margin, t_end + clock.margin, motion.draws.joint_phase)  # true time
    joint_stamp = written_ns(clock.start_ns + clock.offset_ns + drifted_ns(joint_rel, clock.drift))
    joint_true = true_s(joint_stamp - clock.offset_ns - clock.start_ns, clock.drift)
    joint_values = motion.joints_at(joint_true - clock.lag)
    if options.noise and options.joint_noise > 0:
        joint_values = joint_values + core_noise(ss, joint_true, clock.core, options.joint_noise,
                                                 joint_values.shape[1])[0]
    if motion.scenario == "faults":
        # The joint states start late and stop early (outside_joint_span), cut from bidir's very
        # samples, noise and all: faults is bidir of the same seed with faults injected.
        keep = (joint_true >= 0.5 - 1e-9) & (joint_true <= t_end - 0.5 + 1e-9)
        joint_stamp, joint_true, joint_values = joint_stamp[keep], joint_true[keep], joint_values[keep]
    names = list(motion.rob.reported)
    joint_log = clock.start_ns + np.rint(joint_true * 1e9).astype(np.int64)
    joints = [[int(s), int(joint_log[i]), list(names), joint_values[i].copy()] for i, s in enumerate(joint_stamp)]
    return joints, joint_true


MOVING_BASE = ("rover", "rover-nofloor", "drift", "navigate")  # the scenarios with /odom


def _odom_scale(draws: _Draws, options: SimOptions) -> tuple[float, float]:
    """The odometry's distance and turning scale (1 + a signed error; 1 without noise)."""
    drift = options.resolved_odom_drift()
    signs = draws.odom_signs
    return (1.0 + (signs[0] * drift if options.noise else 0.0), 1.0 + (signs[1] * drift if options.noise else 0.0))


def _odom_stream(motion: _Motion, clock: _Clock, t_end: float, options: SimOptions, ss: np.random.SeedSequence,
                 scale: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Odometry stamps [ns, robot clock], log times [ns, true time], odom_T_footprint (N, 4, 4), true times [s].

    Drives and turns, with scale errors (``scale``: distance, turning; a slow
    drift) and white noise; none outside the scenarios with a moving base.
    """
    if motion.scenario not in MOVING_BASE:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)), np.zeros(0)
    odom_rel = grid_ns(options.odom_rate, -clock.margin, t_end + clock.margin, motion.draws.odom_phase)
    odom_stamp = written_ns(clock.start_ns + clock.offset_ns + drifted_ns(odom_rel, clock.drift))
    odom_true = true_s(odom_stamp - clock.offset_ns - clock.start_ns, clock.drift)
    odom_log = clock.start_ns + np.rint(odom_true * 1e9).astype(np.int64)  # received when sent
    scale_d, scale_r = scale
    ox, oy, oyaw, _ = motion.tl.base(odom_true, scale_d, scale_r)
    odom_T = planar(ox, oy, oyaw)
    if options.noise:
        nx, ny, nyaw = core_noise(ss, odom_true, clock.core,
                                  (options.odom_translation_noise, options.odom_translation_noise,
                                   options.odom_rotation_noise))
        odom_T = planar(ox + nx, oy + ny, oyaw + nyaw)
    return odom_stamp, odom_log, odom_T, odom_true


def _floor_stream(scenario: str, draws: _Draws, t_end: float, options: SimOptions, ss: np.random.SeedSequence,
                  navigation: tuple[nav.NavDraws, nav.TrackingLoss] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The floor as the device sees it: times [ns from the start] and planes (K, 4), tilted and offset by noise.

    A /floor message has no header: its time is its log time. None in
    rover-nofloor. With ``navigation`` (navigate): none during the tracking
    loss, each in the device map current at its time.
    """
    has_floor = scenario != "rover-nofloor"
    floor_rel = grid_ns(options.floor_rate, 0.0, t_end, 0.0) if has_floor else np.zeros(0, dtype=np.int64)
    floor_coefs = np.tile(draws.floor_coef, (len(floor_rel), 1))
    if navigation is not None:
        nav_draws, loss = navigation
        floor_rel = floor_rel[~loss.lost(floor_rel)]
        floor_coefs = np.stack([nav_draws.floor_coef(k) for k in loss.segment(floor_rel)])
    if options.noise and has_floor:
        f_rng = np.random.default_rng(ss)
        for i in range(len(floor_coefs)):
            normal, offset = floor_coefs[i, :3].copy(), floor_coefs[i, 3]
            tilt = f_rng.normal(0.0, options.floor_angle_noise, 3)
            tilt -= (tilt @ normal) * normal  # a tilt about a horizontal axis
            n = Rotation.from_rotvec(tilt).apply(normal)
            floor_coefs[i] = [*n, offset + f_rng.normal(0, options.floor_offset_noise)]
    return floor_rel, floor_coefs


def _scenario_doc(robot: str, rob: SimRobot, scenario: str, seed: int, options: SimOptions, tl: Timeline,
                  draws: _Draws, clock: _Clock, dev_stamp: np.ndarray, faults: list[Fault],
                  jumps: list[list[float]], navigation: dict[str, Any] | None = None) -> dict[str, Any]:
    """The contents of truth/scenario.yaml.

    The seed, the options as used, the frames, the true floor, clock and faults, the segments;
    ``navigation`` (navigate only) is written as its ``navigation`` section.
    """
    start_ns = clock.start_ns
    d = draws
    used = dataclasses.asdict(options)
    if scenario == "navigate":
        used["odom_drift"] = options.odom_drift  # None: drawn (navigation.odom_scale)
    else:
        used["odom_drift"] = options.resolved_odom_drift()
        for name in SimOptions.NAVIGATE_ONLY:
            del used[name]
    doc = {
        "robot": rob.name,
        "robot_config": str(robot_config_path(robot).resolve()),
        "scenario": scenario,
        "seed": int(seed),
        "options": {**used, "duration": float(tl.t), "lag": float(clock.lag),
                    "joint_phase": float(d.joint_phase), "odom_phase": float(d.odom_phase)},
        "map_frame": MAP_FRAME,
        "odom_frame": ODOM_FRAME,
        "mount_frame": rob.model.mount_frame,
        "footprint_frame": rob.model.footprint_frame,
        "start": dev_stamp[0] / 1e9,
        "end": dev_stamp[-1] / 1e9,
        "map_T_odom": poses.to_tq_dict(d.map_T_odom),
        "floor_coef": [float(v) for v in d.floor_coef],  # the true floor in map, unit normal up
        "floor_published": scenario != "rover-nofloor",
        "odom_published": scenario in MOVING_BASE,
        "joint_lag": float(clock.lag),  # s: a joint state reports the joints this long before its stamp
        "clock_offset": float(options.clock_offset),  # s: robot stamps minus device stamps (at the start)
        "clock_drift": float(options.clock_drift),  # s/s: robot clock rate minus 1
        "joints": {"reported": list(rob.reported), "yaw": rob.yaw, "pitch": rob.pitch,
                   "wheels": [w.name for w in rob.wheels]},
        "drift": {
            "rotvec": [float(v) for v in d.drift_dir_rot * d.drift_rot],
            "translation": [float(v) for v in d.drift_dir_trans * d.drift_trans],
        } if scenario == "drift" else None,
        "faults": [f.as_dict() for f in sorted(faults, key=lambda f: (f.stamp_ns, f.kind))],
        "jumps": jumps,
        "segments": [{"kind": k, "t0": (start_ns + a * 1e9) / 1e9, "t1": (start_ns + b * 1e9) / 1e9}
                     for k, a, b in tl.segments if b > a],
    }
    if navigation is not None:
        doc["navigation"] = navigation
    return doc


def _write_truth(folder: Path, rob: SimRobot, scenario: str, draws: _Draws, options: SimOptions,
                 kept_ns: np.ndarray, mount_T_device: np.ndarray, map_T_footprint: np.ndarray,
                 scenario_doc: dict[str, Any], extra: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> None:
    """robot.urdf, config.yaml, truth/ and (swing) calibration_supplied.yaml into ``folder``.

    The truth holds one line per device stamp written (the gap has none), each
    stamp exactly as written (nine decimals of whole nanoseconds); ``extra``
    adds more trajectories ``{file name: (stamps [ns], poses (N, 4, 4))}``.
    """
    (folder / "truth").mkdir()
    shutil.copyfile(rob.model.urdf, folder / "robot.urdf")
    (folder / "config.yaml").write_text(_config_yaml(rob, draws.nominal if options.extrinsic_guess else None))
    ext_doc = {"mount_frame": rob.model.mount_frame, **poses.to_tq_dict(draws.X0)}
    (folder / "truth" / "extrinsic.yaml").write_text(yaml.safe_dump(ext_doc, sort_keys=False, default_flow_style=None))
    for name, T in (("extrinsic.tum", mount_T_device), ("footprint.tum", map_T_footprint)):
        (folder / "truth" / name).write_text(format_tum(kept_ns, T, stamps_ns=True, decimals=12))
    for name, (stamps, T) in (extra or {}).items():
        (folder / "truth" / name).write_text(format_tum(stamps, T, stamps_ns=True, decimals=12))
    (folder / "truth" / "scenario.yaml").write_text(yaml.safe_dump(to_plain(scenario_doc), sort_keys=False,
                                                                   default_flow_style=None))
    if scenario == "swing":
        wrong = draws.X0 @ transform(draws.supplied_rot_dir * math.radians(1.0), draws.supplied_trans_dir * 0.005)
        (folder / "calibration_supplied.yaml").write_text(_supplied_yaml(rob.model.mount_frame, wrong))


# --------------------------------------------------------------------------- simulate


def simulate(robot: str, scenario: str, seed: int, out: str | Path, options: SimOptions | None = None,
             force: bool = False) -> Path:
    """Write a simulated session with its ground truth into the folder ``out``; returns ``out``.

    See ``write_session`` for the arguments and errors.
    """
    return write_session(robot, scenario, seed, out, options, force).out


def write_session(robot: str, scenario: str, seed: int, out: str | Path, options: SimOptions | None = None,
                  force: bool = False) -> SimResult:
    """Write a simulated session with its ground truth into the folder ``out``, and count what was written.

    The steps: the timeline (``build_timeline``), the truth the seed draws
    (``_draw_truth``), the true motion at the device stamps (``_device_truth``),
    the measured streams with their noise (``_device_stream``, ``_joint_stream``,
    ``_odom_stream``, ``_floor_stream``, each from a seed stream of its own),
    the faults (``inject_faults``), then the truth files and the bag, written
    into a scratch folder that is moved into place.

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
    rob = load_robot(robot, options.yaw_joint, options.pitch_joint)
    lag = options.lag if options.lag is not None else (0.15 if scenario == "swing" else 0.0)

    truth_ss, dev_ss, joint_ss, odom_ss, floor_ss, nav_ss = np.random.SeedSequence(seed).spawn(6)
    draws = _draw_truth(np.random.default_rng(truth_ss), rob, options)
    nav_draws = None
    odom_scale = _odom_scale(draws, options)
    if scenario == "navigate":
        # The device's first map is where odom lies through the navigation map; the odometry's scales are drawn.
        nav_draws = nav.draw_navigation(np.random.default_rng(nav_ss), draws.odom_signs, options.odom_drift,
                                        options.noise)
        draws = dataclasses.replace(draws, map_T_odom=nav_draws.devicemap_T_map[0] @ nav_draws.map_T_odom)
        odom_scale = nav_draws.odom_scale

    # The choreography.
    duration = options.duration if options.duration is not None else DEFAULT_DURATION[scenario]
    head = {n: rob.standing[n] for n in (rob.yaw, rob.pitch) if n is not None}
    tl = build_timeline(scenario, duration, rob.yaw, rob.pitch, head, rob.limits)
    t_end = tl.t
    clock = _Clock(start_ns=int(round(options.start * 1e9)), offset_ns=int(round(options.clock_offset * 1e9)),
                   drift=options.clock_drift, lag=lag, margin=0.05 + abs(options.clock_offset) + abs(lag),
                   core=(0.05 + abs(lag), t_end + 0.05 + abs(lag)))
    motion = _Motion(scenario, tl, rob, draws)

    # Device stamps [ns since start] and true states at them.
    dev_rel = written_ns(clock.start_ns + grid_ns(options.device_rate, 0.0, t_end, 0.0)) - clock.start_ns
    dev_t = dev_rel * 1e-9
    log.info("simulating %s/%s seed %d: %.1f s, %d device poses", rob.name, scenario, seed, t_end, len(dev_rel))
    map_T_footprint, mount_T_device, map_T_device = _device_truth(motion, dev_t)
    dev_stamp = clock.start_ns + dev_rel
    loss = None
    if nav_draws is not None:
        # About halfway the device is lost, then relocalizes in its second map.
        at = options.tracking_loss_at
        if at is None:
            at = nav.loss_start(tl.drives, t_end, options.tracking_loss)
        loss = nav.tracking_loss(dev_rel, t_end, options.tracking_loss, at)
        segment = loss.segment(dev_rel)
        map_T_footprint = nav.into_device_maps(map_T_footprint, segment, nav_draws)
        map_T_device = nav.into_device_maps(map_T_device, segment, nav_draws)

    # The measured streams, then the faults.
    device = _device_stream(map_T_device, dev_stamp, options, dev_ss)
    joints, joint_true = _joint_stream(motion, clock, t_end, options, joint_ss)
    odom_stamp, odom_log, odom_T, odom_true = _odom_stream(motion, clock, t_end, options, odom_ss, odom_scale)
    floor_rel, floor_coefs = _floor_stream(scenario, draws, t_end, options, floor_ss,
                                           None if loss is None else (nav_draws, loss))
    faults: list[Fault] = []
    jumps: list[list[float]] = []
    if scenario == "faults":
        device, faults, jumps = inject_faults(device, joints, dev_t, joint_true, t_end, clock.start_ns,
                                              draws.normal, draws.jump_dir)
    extra: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    initial: tuple[int, int, np.ndarray, np.ndarray] | None = None
    navigation = None
    if nav_draws is not None and loss is not None:
        device = [r for r, lost in zip(device, loss.lost(dev_rel)) if not lost]
        extra, initial, navigation = _navigation_truth(motion, nav_draws, loss, clock, options, dev_t, dev_stamp,
                                                       odom_stamp, odom_T, odom_true)

    # Truth at every device stamp written (one line per stamp; the gap has none).
    kept = np.array(sorted({r[0] for r in device}))
    index = np.searchsorted(dev_stamp, kept)
    scenario_doc = _scenario_doc(robot, rob, scenario, seed, options, tl, draws, clock, dev_stamp, faults, jumps,
                                 navigation)

    # Write everything into a scratch folder, then move it into place.
    out.parent.mkdir(parents=True, exist_ok=True)
    scratch = out.parent / f".{out.name}.partial-{os.getpid()}"
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.mkdir()
    try:
        _write_truth(scratch, rob, scenario, draws, options, kept, mount_T_device[index], map_T_footprint[index],
                     scenario_doc, extra)
        counts = _write_bag(scratch / "session", rob, device, joints, odom_stamp, odom_T, odom_log,
                            floor_rel + clock.start_ns, floor_coefs, initial)
        _move_into_place(scratch, out, force)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    device_span = (dev_stamp[-1] - dev_stamp[0]) / 1e9  # s, first to last device stamp
    result = SimResult(out, counts[0], counts[1], counts[2], counts[3], len(faults), device_span)
    log.info("wrote %s: %d device poses, %d joint states, %d odometry, %d floor, %d faults",
             out, *counts, len(faults))
    return result


def _navigation_truth(motion: _Motion, draws: nav.NavDraws, loss: nav.TrackingLoss, clock: _Clock,
                      options: SimOptions, dev_t: np.ndarray, dev_stamp: np.ndarray, odom_stamp: np.ndarray,
                      odom_T: np.ndarray, odom_true: np.ndarray) -> tuple[dict, tuple | None, dict[str, Any]]:
    """The navigate truth: footprint_map.tum, map_odom.tum, the /initialpose, scenario.yaml's navigation section."""
    tl = motion.tl
    true_base = planar(*tl.base(dev_t)[:3])
    map_odom = nav.map_odom_truth(draws, planar(*tl.base(odom_true)[:3]), odom_T)
    extra = {"footprint_map.tum": (dev_stamp, draws.map_T_odom @ true_base),
             "map_odom.tum": (odom_stamp, map_odom)}
    t_last, t_first = loss.last_ns * 1e-9, loss.first_ns * 1e-9
    drift = nav.odometry_drift(map_odom, odom_T, odom_true, t_last, t_first)
    initial = None
    initial_doc = None
    if options.initial_pose:
        at = nav.INITIAL_POSE_AT
        T, cov = nav.initial_pose(draws, planar(*tl.base(np.array([at]))[:3])[0])
        rel = int(round(at * 1e9))
        stamp = int(written_ns(np.array([clock.start_ns + clock.offset_ns + drifted_ns(np.array([rel]),
                                                                                      clock.drift)[0]]))[0])
        initial = (stamp, clock.start_ns + rel, T, cov)
        x, y, yaw = nav.planar_of(T)
        initial_doc = {"topic": nav.INITIAL_POSE_TOPIC, "frame_id": nav.NAV_MAP_FRAME, "stamp": stamp / 1e9,
                       "stamp_ns": stamp, "x": x, "y": y, "yaw": yaw,
                       "std": {"x": nav.INITIAL_POSE_STD[0], "y": nav.INITIAL_POSE_STD[1],
                               "yaw": nav.INITIAL_POSE_STD[2]}}
    doc = nav.navigation_doc(draws, loss, clock.start_ns, int(dev_stamp[-1]), options.tracking_loss, drift,
                             initial_doc)
    return extra, initial, doc


# --------------------------------------------------------------------------- the folder's files


def _config_yaml(rob: SimRobot, guess: np.ndarray | None) -> str:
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
        doc["extrinsic_guess"] = poses.to_tq_dict(guess)
    source, default = rob.config.to_dict(), Config().to_dict()
    for key in source:
        if key not in ("robot", "extrinsic_guess", "floor") and source[key] != default[key]:
            doc[key] = source[key]
    head = ("# slamcal config of a simulated session (slamcal simulate). The floor is on /floor\n"
            "# (none in rover-nofloor); extrinsic_guess is the nominal mounting, not the truth.\n")
    return head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def _supplied_yaml(mount_frame: str, mount_T_device: np.ndarray) -> str:
    """DIR/calibration_supplied.yaml (swing): a calibration about 1 deg and 5 mm off, with its std."""
    doc = {
        "mount_frame": mount_frame,
        **poses.to_tq_dict(mount_T_device),
        "std": {"tx": 0.002, "ty": 0.002, "tz": 0.002, "rx": 0.003, "ry": 0.003, "rz": 0.003},
        "observability": {k: "motion" for k in ("tx", "ty", "tz", "rx", "ry", "rz")},
    }
    return ("# A calibration supplied with the swing session: about 1 deg and 5 mm off the truth.\n"
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def _write_bag(path: Path, rob: SimRobot, device: list, joints: list, odom_stamp: np.ndarray, odom_T: np.ndarray,
               odom_log: np.ndarray, floor_log: np.ndarray, floor_coefs: np.ndarray,
               initial: tuple[int, int, np.ndarray, np.ndarray] | None = None) -> tuple[int, int, int, int]:
    """The session as rosbag2 MCAP, messages in log-time order.

    ``initial`` (navigate): the /initialpose as (stamp ns, log ns, map_T_footprint, covariance in ROS order).
    """
    topics = rob.config.topics
    records: list[tuple[int, int, int, int]] = []  # (log ns, kind, index, tie-break)
    records += [(r[1], 0, i, 0) for i, r in enumerate(device)]
    records += [(r[1], 1, i, 0) for i, r in enumerate(joints)]
    records += [(int(s), 2, i, 0) for i, s in enumerate(odom_log)]
    records += [(int(s), 3, i, 0) for i, s in enumerate(floor_log)]
    if initial is not None:
        records.append((initial[1], 4, 0, 0))
    records.sort()
    odom_t, odom_q = poses.to_tq(odom_T) if len(odom_T) else (np.zeros((0, 3)), np.zeros((0, 4)))
    total = len(records)
    step = max(total // 5, 1)
    with SessionWriter(path) as writer:
        for n, (log_ns, kind, i, _) in enumerate(records):
            log_s = log_ns / 1e9
            if kind == 0:
                stamp, _, t, q = device[i]
                writer.device_pose(topics.device_pose, stamp / 1e9, MAP_FRAME, t, q, log_time=log_s, stamp_ns=stamp)
            elif kind == 1:
                stamp, _, names, values = joints[i]
                writer.joint_state(topics.joint_states, stamp / 1e9, names, values, log_time=log_s, stamp_ns=stamp)
            elif kind == 2:
                writer.odometry(topics.odom, odom_stamp[i] / 1e9, ODOM_FRAME, rob.model.footprint_frame,
                                odom_t[i], odom_q[i], log_time=log_s, stamp_ns=int(odom_stamp[i]))
            elif kind == 3:
                writer.plane(topics.floor, log_s, floor_coefs[i])
            else:
                assert initial is not None
                stamp, _, T, cov = initial
                t, q = poses.to_tq(T)
                raw = msgs.encode_pose_with_covariance(stamp / 1e9, nav.NAV_MAP_FRAME, t, q, cov)
                writer.write_raw(nav.INITIAL_POSE_TOPIC, msgs.POSE_WITH_COVARIANCE, log_s, raw)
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
                        help="session length [s] (drift: 600; navigate: 240; swing: 40; others: their choreography,"
                             " stretched)")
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
                        help="odometry scale error of distance and turning (default 0.005; navigate: drawn,"
                             " 0.01-0.02 distance, 0.01-0.03 turning)")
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
    parser.add_argument("--tracking-loss", type=float, default=d.tracking_loss, metavar="S",
                        help="navigate: the device is lost this long, then relocalizes in a new map"
                             f" (default {d.tracking_loss:g})")
    parser.add_argument("--tracking-loss-at", type=float, metavar="S",
                        help="navigate: the loss begins S s after the start (default: centred on the leg of the"
                             " tour whose middle is nearest halfway)")
    parser.add_argument("--no-initial-pose", action="store_true", help="navigate: leave /initialpose out")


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
        tracking_loss=args.tracking_loss,
        tracking_loss_at=args.tracking_loss_at,
        initial_pose=not args.no_initial_pose,
    )


def main(args: argparse.Namespace) -> int:
    """``slamcal simulate``: write the session and say what was written."""
    robot = args.robot_config or args.robot
    result = write_session(robot, args.scenario, args.seed, Path(args.out), options_from_args(args), force=args.force)
    print(f"{result.out}: {args.scenario} on {Path(robot).stem}, seed {args.seed}, {result.duration:.1f} s: "
          f"{result.device_poses} device poses, {result.joint_states} joint states, {result.odometry} odometry, "
          f"{result.floors} floor, {result.faults} faults")
    return 0
