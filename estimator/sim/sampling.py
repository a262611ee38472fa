"""How a session is sampled: ``SimOptions`` (rates, noises, clocks), sample times, robot clocks, noise.

``SimOptions`` holds every rate, noise, lag and clock setting of ``slamcal simulate``.
Stamps are whole nanoseconds from the session start on exact integer grids
(``grid_ns``); a robot clock runs ``drift`` fast (``drifted_ns`` and its
inverse ``true_s``); ``written_ns`` is what a stamp is written as (itself:
stamps are written in integer nanoseconds). ``core_noise`` draws white noise so that the samples a synchronised
session has get the same values whatever margin a clock offset adds.

The pose helpers at the end (``planar``, ``perturb``, ``random_unit``,
``transform``) are generic rigid-transform math, kept here until
``estimator.core.poses`` takes them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.errors import InputError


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
    odom_drift: float | None = None  # relative scale error of odometry distance and turning (sign per seed);
    #   None: 0.005, and navigate draws 1-2 % distance, 1-3 % turning
    floor_angle_noise: float = 0.001  # rad, tilt of each /floor normal
    floor_offset_noise: float = 0.001  # m, of each /floor d
    lag: float | None = None  # s the joint states lag the joints; None: 0.15 for swing, else 0
    clock_offset: float = 0.0  # s, robot stamps minus device stamps
    clock_drift: float = 0.0  # s/s: the robot clock runs this much fast (1e-4: 100 ppm), from the start
    start: float = 100.0  # s, the first device stamp (a simulation clock)
    yaw_joint: str | None = None  # the head joint turning about up; None: found in the URDF
    pitch_joint: str | None = None  # the head joint turning about a horizontal axis; None: found
    extrinsic_guess: bool = True  # write the nominal mounting as extrinsic_guess in config.yaml
    tracking_loss: float = 8.0  # s (navigate): the device is lost this long, then relocalizes in a new map
    tracking_loss_at: float | None = None  # s after the start (navigate) the loss begins; None: centred on the
    #   leg of the tour whose middle is nearest halfway
    initial_pose: bool = True  # (navigate) write /initialpose: the true footprint in map early in the session

    # Fields only navigate uses: left out of other scenarios' truth/scenario.yaml.
    NAVIGATE_ONLY = ("tracking_loss", "tracking_loss_at", "initial_pose")

    def resolved_odom_drift(self) -> float:
        """``odom_drift``, None resolved to 0.005 (navigate draws its own when None)."""
        return 0.005 if self.odom_drift is None else self.odom_drift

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
        if self.odom_drift is not None and not 0 <= self.odom_drift <= 0.2:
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


def core_noise(ss: np.random.SeedSequence, t: np.ndarray, core: tuple[float, float],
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


def grid_ns(rate: float, t_from: float, t_to: float, phase: float) -> np.ndarray:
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


def drifted_ns(rel_ns: np.ndarray, drift: float) -> np.ndarray:
    """Robot-clock nanoseconds from the start for true ones: ``rel * (1 + drift)`` (exact when drift is 0)."""
    rel_ns = np.asarray(rel_ns, dtype=np.int64)
    if drift == 0.0:
        return rel_ns
    return rel_ns + np.rint(rel_ns * drift).astype(np.int64)


def true_s(robot_rel_ns: np.ndarray, drift: float) -> np.ndarray:
    """True seconds from the start of robot-clock nanoseconds from the start (``drifted_ns`` inverted)."""
    rel = np.asarray(robot_rel_ns, dtype=np.int64)
    return rel * 1e-9 if drift == 0.0 else rel * 1e-9 / (1.0 + drift)


def written_ns(ns: np.ndarray) -> np.ndarray:
    """The nanoseconds a stamp is written as: exactly these (``io.bags`` writes header stamps as integer nanoseconds).

    Kept as the one place that says so: sessions used to go through float
    seconds, which cannot hold a nanosecond near epoch times.
    """
    return np.asarray(ns, dtype=np.int64)

# --------------------------------------------------------------------------- pose helpers


def planar(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """odom_T_footprint (N, 4, 4) of a base at (x, y) [m] heading yaw [rad]."""
    T = np.tile(np.eye(4), (len(x), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3] = x, y
    return T


def perturb(T: np.ndarray, rng: np.random.Generator, sigma_rot: float, sigma_trans: float) -> np.ndarray:
    """T * exp(noise) with white body-frame noise (rotation [rad], translation [m])."""
    n = len(T)
    D = np.tile(np.eye(4), (n, 1, 1))
    D[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, sigma_rot, (n, 3))).as_matrix()
    D[:, :3, 3] = rng.normal(0.0, sigma_trans, (n, 3))
    return T @ D


def random_unit(rng: np.random.Generator) -> np.ndarray:
    """A random unit 3-vector (three normal draws from ``rng``, normalised)."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def transform(rotvec: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) from a rotation vector [rad] and a translation [m]."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = translation
    return T



__all__ = ["SimOptions", "core_noise", "drifted_ns", "grid_ns", "perturb", "planar", "random_unit", "transform",
           "true_s", "written_ns"]
