"""The choreographies of the simulated scenarios: what the robot's head and base do, and when.

A ``Timeline`` is built from primitives (stand still, sweep a head joint,
turn or drive the base, turn while sweeping, swing the head) that append to
per-joint ``Channel``s (eased steps plus ramped sine waves) and to the base's
yaw channel and drives, and label each span of time with its motion kind
(``segments``). ``build_timeline`` makes each scenario's (the list is in
``estimator.sim.simulate``'s docstring); ``duration`` sets the length of swing,
drift and navigate (navigate's tour takes as many legs as fit, at the same
speeds) and stretches or squeezes the fixed choreographies of the others.
Nothing here is random.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from estimator.errors import ConfigError, InputError

SCENARIOS = ("bidir", "rover", "rover-nofloor", "swing", "drift", "faults", "navigate")

# Default length [s] of each scenario (bidir, rover and faults are fixed
# choreographies: --duration stretches or squeezes them).
DEFAULT_DURATION = {"bidir": None, "rover": None, "rover-nofloor": None, "swing": 40.0, "drift": 600.0, "faults": None,
                    "navigate": 240.0}
MIN_DURATION = {"bidir": 5.0, "rover": 5.0, "rover-nofloor": 5.0, "swing": 8.0, "drift": 10.0, "faults": 12.0,
                "navigate": 30.0}

# The navigate scenario's tour: legs (m) round a block of corridors, each followed by a left turn.
TOUR_LEGS = (8.0, 5.0, 8.0, 5.0)
TOUR_SPEED = 0.4  # m/s, peak of each leg
TOUR_TURN_SPEED = 0.5  # rad/s, peak of each corner's turn
# While driving the head scans: (amplitude [rad], frequency [Hz]) of the yaw and the pitch joint.
TOUR_SCAN = ((0.7, 0.08), (0.25, 0.13))


def ease(s: np.ndarray) -> np.ndarray:
    """Cosine ease from 0 to 1 over s in [0, 1] (zero velocity at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def eased_duration(delta: float, peak_speed: float) -> float:
    """Seconds an eased move of ``delta`` takes at ``peak_speed`` (units/s) at its middle."""
    return max(math.pi * abs(delta) / (2.0 * peak_speed), 0.3)


@dataclass
class Channel:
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
            out += delta * ease((t - t0) / (t1 - t0))
        for t0, t1, amplitude, frequency, ramp in self.waves:
            env = ease((t - t0) / ramp) * ease((t1 - t) / ramp)
            inside = (t >= t0) & (t <= t1)
            out += np.where(inside, amplitude * env * np.sin(2 * np.pi * frequency * (t - t0)), 0.0)
        return out

    def scaled(self, f: float) -> Channel:
        """The same channel played ``1/f`` times as fast (all times times f)."""
        return Channel(
            self.initial,
            [(a * f, b * f, d) for a, b, d in self.moves],
            [(a * f, b * f, amp, fr / f, r * f) for a, b, amp, fr, r in self.waves],
        )


@dataclass
class Limits:
    """A joint's position limits (infinite for a joint without them)."""

    lower: float
    upper: float

    def clip(self, value: float) -> float:
        """``value`` kept 5 % of the range inside the limits."""
        margin = 0.05 * (self.upper - self.lower) if math.isfinite(self.upper - self.lower) else 0.0
        return float(np.clip(value, self.lower + margin, self.upper - margin))


class Timeline:
    """A scenario's choreography: head joint channels, base yaw, drives, segments.

    Times are seconds from the session start. Base drives never overlap base
    turns, so the base path is a sum of straight eased moves.
    """

    def __init__(self, head: dict[str, float], limits: dict[str, Limits]) -> None:
        self.t = 0.0
        self.head = {name: Channel(value) for name, value in head.items()}
        self.limits = limits
        self.yaw = Channel(0.0)  # base heading in odom [rad]
        self.drives: list[tuple[float, float, float, float]] = []  # (t0, t1, distance [m], heading [rad])
        self.segments: list[tuple[str, float, float]] = []

    # The primitives; each appends its segments.
    def still(self, duration: float) -> None:
        """Stand still for ``duration`` s."""
        self.segments.append(("still", self.t, self.t + duration))
        self.t += duration

    def _leg(self, name: str, target: float, speed: float, t0: float) -> float:
        """One eased move of a head joint to ``target`` (kept inside its limits) from ``t0``; its end time."""
        channel = self.head[name]
        target = self.limits[name].clip(target)
        delta = target - channel.end()
        t1 = t0 + eased_duration(delta, speed)
        channel.moves.append((t0, t1, delta))
        return t1

    def sweep(self, name: str, targets: list[float], speed: float, kind: str, pause: float) -> None:
        """Move a head joint through ``targets`` at peak ``speed``, pausing ``pause`` s between legs."""
        for i, target in enumerate(targets):
            t1 = self._leg(name, target, speed, self.t)
            self.segments.append((kind, self.t, t1))
            self.t = t1
            if pause > 0 and i + 1 < len(targets):
                self.still(pause)

    def turn(self, dyaw: float, speed: float) -> None:
        """Turn the base in place by ``dyaw`` [rad] at peak ``speed`` [rad/s]."""
        t1 = self.t + eased_duration(dyaw, speed)
        self.yaw.moves.append((self.t, t1, dyaw))
        self.segments.append(("horizontal_rotation", self.t, t1))
        self.t = t1

    def drive(self, distance: float, speed: float) -> None:
        """Drive the base straight ahead by ``distance`` [m] at peak ``speed`` [m/s]."""
        t1 = self.t + eased_duration(distance, speed)
        self.drives.append((self.t, t1, distance, self.yaw.end()))
        self.segments.append(("forward_translation", self.t, t1))
        self.t = t1

    def turn_while_sweeping(
        self, dyaw: float, base_speed: float, name: str, targets: list[float], speed: float,
    ) -> None:
        """Turn the base while a head joint moves through ``targets``: one mixed segment."""
        t0 = self.t
        t_base = t0 + eased_duration(dyaw, base_speed)
        self.yaw.moves.append((t0, t_base, dyaw))
        t = t0
        for target in targets:
            t = self._leg(name, target, speed, t)
        t1 = max(t, t_base)
        self.segments.append(("mixed", t0, t1))
        self.t = t1

    def _waves(self, t0: float, t1: float, waves: dict[str, tuple[float, float]], ramp: float) -> None:
        """Sine waves ``{name: (amplitude, frequency)}`` on head joints over [t0, t1], kept inside the limits."""
        for name, (amplitude, frequency) in waves.items():
            center = self.head[name].end()
            lim = self.limits[name]
            room = min(lim.clip(center + 10.0) - center, center - lim.clip(center - 10.0))
            amplitude = float(min(amplitude, room))
            self.head[name].waves.append((t0, t1, amplitude, frequency, ramp))

    def swing(self, duration: float, waves: dict[str, tuple[float, float]], ramp: float) -> None:
        """Swing head joints as sine waves ``{name: (amplitude, frequency)}`` for ``duration`` s.

        The waves are kept inside the joint limits.
        """
        t0, t1 = self.t, self.t + duration
        self._waves(t0, t1, waves, ramp)
        self.segments.append(("mixed", t0, t1))
        self.t = t1

    def drive_scanning(self, distance: float, speed: float, waves: dict[str, tuple[float, float]]) -> None:
        """Drive straight ahead by ``distance`` [m] while head joints swing as ``waves``: one mixed segment."""
        t0 = self.t
        t1 = t0 + eased_duration(distance, speed)
        self.drives.append((t0, t1, distance, self.yaw.end()))
        self._waves(t0, t1, waves, ramp=min(2.0, (t1 - t0) / 4))
        self.segments.append(("mixed", t0, t1))
        self.t = t1

    def scaled(self, f: float) -> Timeline:
        """The same choreography played ``1/f`` times as fast (all times times f)."""
        out = Timeline({}, self.limits)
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
            step = distance * distance_scale * ease((t - t0) / (t1 - t0))
            x += step * np.cos(heading * yaw_scale)
            y += step * np.sin(heading * yaw_scale)
            path += step
        return x, y, yaw, path


def build_timeline(scenario: str, duration: float | None, yaw: str | None, pitch: str | None,
                    head: dict[str, float], limits: dict[str, Limits]) -> Timeline:
    """The choreography of a scenario (see the module docstring of each below)."""
    tl = Timeline(head, limits)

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
    elif scenario == "navigate":
        # A tour of a building: legs round a block of corridors, the head scanning
        # (yaw and pitch waves) while driving; at each corner a stop, a pitch sweep
        # and a left turn; as many legs as fit (the last one shortened), then still.
        total = duration if duration is not None else DEFAULT_DURATION["navigate"]
        (yaw_amp, yaw_freq), (pitch_amp, pitch_freq) = TOUR_SCAN
        scan = {need(yaw, "yaw"): (yaw_amp, yaw_freq), need(pitch, "pitch"): (pitch_amp, pitch_freq)}
        corner = [
            lambda: tl.still(1.0),
            pitch_sweep,
            lambda: tl.still(1.0),
            lambda: tl.turn(math.pi / 2, TOUR_TURN_SPEED),
            lambda: tl.still(1.0),
        ]
        tl.still(3.0)
        leg = 0
        while True:
            distance = TOUR_LEGS[leg % len(TOUR_LEGS)]
            room = total - 1.0 - tl.t
            if eased_duration(distance, TOUR_SPEED) > room:
                distance = 2.0 * TOUR_SPEED * room / math.pi  # the eased leg that just fits
                if distance >= 0.5:
                    tl.drive_scanning(distance, TOUR_SPEED, scan)
                break
            tl.drive_scanning(distance, TOUR_SPEED, scan)
            leg += 1
            saved = copy.deepcopy(tl.__dict__)
            for step in corner:
                step()
            if tl.t > total - 1.0:
                tl.__dict__.update(saved)
                break
        tl.still(total - tl.t)
        return tl
    else:
        raise ConfigError(f"simulate: unknown scenario '{scenario}' (known: {', '.join(SCENARIOS)})")
    if duration is not None:
        tl = tl.scaled(duration / tl.t)
    return tl


__all__ = ["DEFAULT_DURATION", "MIN_DURATION", "SCENARIOS", "TOUR_LEGS", "TOUR_SCAN", "TOUR_SPEED", "TOUR_TURN_SPEED",
           "Channel", "Limits", "Timeline", "build_timeline", "ease", "eased_duration"]
