"""Guided capture: watch a calibration session as it is recorded, say what to do next, stop when it is enough.

``Capture`` is fed the session's messages in arrival order (topic, log
time, CDR bytes): live from Zenoh (``slamcal capture``) or from a recorded
bag (``--from-session``), through the very same steps, so a recording
replayed gives the same guidance. Every ``capture.update_interval`` seconds
of device time (once a device pose ``TRIGGER_MARGIN`` later has come, so
that the robot streams around it are in) it looks at what is there:

1. a subsample of at most ``capture.update_samples`` device poses (robot
   streams thinned to about ``ROBOT_RATE``) through the session reader and
   ``solve.calibrate.calibrate``, each sample standing for the ones left out
   (``motion_weight``): X and each parameter's sigma, cheaply;
2. the parameters nothing this robot may do can determine
   (``solve.plan.Planner.blind``: the allowed motions, odometry if /odom
   comes, the floor if /floor comes or the config gives it);
3. the next motion: of the motions the URDF and ``capture`` allow
   (``solve.plan.catalogue``), the one whose forecast information brings the
   unmet parameters nearest their targets per second (``solve.plan.best_next``);
   "stand still" when only the floor's planes can help;
4. when every determinable parameter meets its target, the full calibration
   (timing search included) on everything recorded: if it agrees, capture is
   done (or, with blind parameters, done but undetermined: exit 3); if not,
   its sigmas correct the cheap ones from then on and capture goes on.

Each look yields a guidance dict (``<prefix>/capture``'s JSON; its fields in
docs/interface.md).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import PARAMETERS, Calibration
from estimator.core.kinematics import RobotModel
from estimator.errors import CalibrationError, SessionError
from estimator.io import messages as msgs
from estimator.io.session import align, streams_from_messages
from estimator.solve.calibrate import CalibrationResult, calibrate
from estimator.solve.plan import (
    PAUSE,
    Motion,
    Planner,
    best_next,
    catalogue,
    info_of,
    nominal_x,
    score,
    targets,
    why_undetermined,
)

log = logging.getLogger(__name__)

TRIGGER_MARGIN = 0.3  # s: a look at time T waits for a device pose this much later
ROBOT_RATE = 25.0  # Hz: joint states and odometry are thinned to about this for a look
CHEAP_PAIRS = 150  # motion pairs a look uses
CHEAP_ITERATIONS = 5  # Levenberg-Marquardt iterations a look allows (it starts from the closed form, near enough)
MIN_DATA = 2.0  # s of data before the first look
STATES = ("waiting", "capturing", "checking", "done", "undetermined", "stopped")


@dataclass
class CaptureResult:
    """How a capture ended."""

    state: str  # done, undetermined (blind parameters) or stopped (max_duration)
    result: CalibrationResult | None
    guidance: dict[str, Any]
    undetermined: dict[str, str] = field(default_factory=dict)  # parameter -> why
    unmet: list[str] = field(default_factory=list)  # determinable parameters above target at the end

    @property
    def calibration(self) -> Calibration | None:
        """The full calibration of everything recorded (None: too little motion to calibrate)."""
        return self.result.calibration if self.result is not None else None

    def message(self) -> str:
        """One line for the exit-3 message (empty when done)."""
        parts = list(self.undetermined.values())
        if self.unmet:
            g = self.guidance.get("parameters", {})
            parts += [f"{p}: sigma {g[p]['sigma']:.2e} above its target {g[p]['target']:.2e} after "
                      f"{self.guidance.get('elapsed_s', 0.0):.0f} s (capture.max_duration)" for p in self.unmet]
        return "; ".join(parts)


def _yaw(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


class Capture:
    """The capture's logic, fed message by message (see the module docstring).

    Args:
        config: the slamcal config (its ``capture`` section above all).
        robot: the kinematics (the config must name a URDF).
    """

    def __init__(self, config: Config, robot: RobotModel) -> None:
        self.config = config
        self.robot = robot
        cal = config.calibration
        self.cheap = dataclasses.replace(config, calibration=dataclasses.replace(
            cal, max_pairs=min(CHEAP_PAIRS, cal.max_pairs), max_iterations=min(CHEAP_ITERATIONS, cal.max_iterations)))
        self.planner = Planner(robot, config)
        self.goal = targets(config)
        self.messages: list[tuple[str, float, bytes]] = []
        self._device: list[tuple[int, float, float]] = []  # (index in messages, stamp, log time)
        self._t0: float | None = None
        self._next: float | None = None
        self.floor_seen = config.floor is not None
        self.odom_seen = False
        self.updates = 0
        self.corrections = np.ones(6)
        self.result: CaptureResult | None = None
        self.last: dict[str, Any] | None = None
        self._X = nominal_x(config)
        self._blind: dict[tuple[bool, bool], list[str]] = {}

    @property
    def finished(self) -> bool:
        """True once the capture has ended (``result`` is set)."""
        return self.result is not None

    def feed(self, topic: str, log_time: float, raw: bytes) -> dict[str, Any] | None:
        """One message as it arrived; the guidance when this message triggers a look, else None."""
        if self.result is not None:
            return None
        t = self.config.topics
        if topic == t.device_pose:
            try:
                stamp = msgs.seconds_of(msgs.deserialize(raw, msgs.POSE_STAMPED).header.stamp)
            except Exception:  # noqa: BLE001 - the session reader counts it; it triggers nothing
                self.messages.append((topic, log_time, raw))
                return None
            self.messages.append((topic, log_time, raw))
            if not math.isfinite(stamp):
                return None
            self._device.append((len(self.messages) - 1, stamp, log_time))
            if self._t0 is None:
                self._t0 = stamp
                self._next = stamp + max(MIN_DATA, self.config.capture.update_interval)
            assert self._next is not None
            if stamp >= self._next + TRIGGER_MARGIN:
                at = self._next
                step = self.config.capture.update_interval
                while self._next + TRIGGER_MARGIN <= stamp:
                    self._next += step
                return self.update(at)
            return None
        if topic == t.floor:
            self.floor_seen = True
            # A Plane has no stamp: put its receive time on the device clock, as the device
            # poses received around it show (the bag's log times and the device's may differ).
            recent = self._device[-50:]
            shift = float(np.median([s - lt for _, s, lt in recent])) if recent else 0.0
            self.messages.append((topic, log_time + shift, raw))
            return None
        if topic == t.odom:
            self.odom_seen = True
        if topic in (t.joint_states, t.odom):
            self.messages.append((topic, log_time, raw))
        return None

    # ------------------------------------------------------------------ a look

    def _subsample(self, until: float) -> tuple[list[tuple[str, float, bytes]], float]:
        """The messages a look reads, and how many device poses each kept one stands for."""
        t = self.config.topics
        device = [i for i, s, _ in self._device if s <= until]
        stride = max(1, math.ceil(len(device) / max(self.config.capture.update_samples, 1)))
        keep = set(device[::stride])
        span = max(until - (self._t0 or until), 1.0)
        counts = {t.joint_states: 0, t.odom: 0}
        for topic, _, _ in self.messages:
            if topic in counts:
                counts[topic] += 1
        strides = {k: max(1, int(n / span / ROBOT_RATE)) for k, n in counts.items()}
        seen = {k: 0 for k in counts}
        out = []
        for i, item in enumerate(self.messages):
            topic = item[0]
            if topic == t.device_pose:
                if i in keep:
                    out.append(item)
            elif topic in counts:
                if seen[topic] % strides[topic] == 0:
                    out.append(item)
                seen[topic] += 1
            else:
                out.append(item)
        return out, len(device) / max(len(keep), 1)

    def _cheap(self, until: float) -> tuple[CalibrationResult | None, Any]:
        messages, weight = self._subsample(until)
        try:
            streams = streams_from_messages(messages, self.config, self.robot, "<capture>")
            samples = align(streams, self.config)
            return calibrate(samples, self.cheap, motion_weight=weight, robot=self.robot), samples
        except (CalibrationError, SessionError) as exc:
            log.debug("capture: no estimate yet: %s", exc)
            return None, None

    def full(self) -> CalibrationResult | None:
        """The full calibration of everything received (timing search included); None: too little motion."""
        from estimator.timing.offline import estimate_timing

        try:
            streams = streams_from_messages(self.messages, self.config, self.robot, "<capture>")
            timing = estimate_timing(streams, self.config)
            samples = align(streams, self.config, timing.time_offset, timing.joint_latency)
            result = calibrate(samples, self.config, timing, robot=self.robot)
            result.samples = samples
            return result
        except (CalibrationError, SessionError) as exc:
            log.info("capture: the full calibration failed: %s", exc)
            return None

    def blind(self, base: bool) -> list[str]:
        """Parameters nothing allowed (with the floor if it is there) can determine."""
        key = (self.floor_seen, base)
        if key not in self._blind:
            options = catalogue(self.robot, self.config, base)
            self._blind[key] = self.planner.blind(options, self.floor_seen, self._X)
        return self._blind[key]

    @staticmethod
    def _information(cheap: CalibrationResult, sigma: np.ndarray) -> np.ndarray:
        """The look's information on X, to forecast what a motion adds.

        The information, not the reported covariance: it keeps the couplings
        of what is undetermined (a turn about an axis off the mount origin
        leaves rz free together with the translation across the axis), which
        the covariance drops, and which a forecast must not mistake for
        knowledge.
        """
        return cheap.information if cheap.information is not None else info_of(np.diag(sigma**2))

    def update(self, until: float) -> dict[str, Any]:
        """Look at the data up to device time ``until``: the guidance (and, at the end, ``result``)."""
        started = time.perf_counter()
        self.updates += 1
        cap = self.config.capture
        base = cap.base and self.odom_seen
        cheap, samples = self._cheap(until)
        blind = self.blind(base)
        skip = {PARAMETERS.index(p) for p in blind}
        if cheap is not None:
            self._X = cheap.calibration.mount_T_device
            cov = cheap.calibration.covariance * np.outer(self.corrections, self.corrections)
            sigma = np.sqrt(np.maximum(np.diag(cov), 0.0))
            H = self._information(cheap, sigma)
        else:
            sigma = np.full(6, math.inf)
            H = np.zeros((6, 6))
        heading = advance = 0.0
        if samples is not None and samples.odom_T_footprint is not None:
            first, last = samples.odom_T_footprint[0], samples.odom_T_footprint[-1]
            heading = _yaw(poses.inverse(first) @ last)
            advance = float((poses.inverse(first) @ last)[0, 3])
        options = catalogue(self.robot, self.config, base, heading, advance)
        floor_rate = self.planner.floor_rate(self._X) if self.floor_seen else None
        elapsed = until - (self._t0 or until)
        met = [bool(s <= g) for s, g in zip(sigma, self.goal)]
        all_met = cheap is not None and all(m or k in skip for k, m in enumerate(met))
        state = "waiting" if cheap is None else "capturing"
        motion: Motion | None = None
        result: CaptureResult | None = None
        check: dict[str, Any] | None = None
        if all_met or elapsed >= cap.max_duration:
            full = self.full()
            full_sigma = (np.array([full.calibration.std[p] for p in PARAMETERS]) if full is not None
                          else np.full(6, math.inf))
            full_met = [bool(s <= g) for s, g in zip(full_sigma, self.goal)]
            check = {"sigmas": {p: float(s) for p, s in zip(PARAMETERS, full_sigma)}}
            if all(m or k in skip for k, m in enumerate(full_met)):
                sigma, met = full_sigma, full_met
                state = "undetermined" if blind else "done"
            elif elapsed >= cap.max_duration:
                sigma, met = full_sigma, full_met
                state = "stopped"
            else:
                # The cheap look was optimistic: let the full one correct it from now on.
                ratio = np.where(np.isfinite(full_sigma) & (sigma > 0), full_sigma / np.maximum(sigma, 1e-12), 1.0)
                self.corrections = self.corrections * np.clip(ratio, 1.0, 4.0)
                sigma = np.maximum(sigma, full_sigma)
                met = [bool(s <= g) for s, g in zip(sigma, self.goal)]
                H = info_of(np.diag(np.maximum(sigma, 1e-9) ** 2))
                state = "capturing"
            if state in ("done", "undetermined", "stopped"):
                undetermined = {p: why_undetermined(p, options, self.floor_seen) for p in blind}
                unmet = [p for k, p in enumerate(PARAMETERS) if not met[k] and k not in skip]
                result = CaptureResult(state, full, {}, undetermined, unmet)
        if state in ("waiting", "capturing"):
            motion, _ = best_next(H, [(m, self.planner.info(m, self._X)) for m in options], floor_rate,
                                  self.goal, skip)
            if motion is None and options and cheap is None:
                motion = options[0]
        guidance = self._guidance(until, state, sigma, met, blind, options, motion, samples, cheap, check,
                                  floor_rate is not None and motion is None and state == "capturing")
        guidance["update_ms"] = round(1e3 * (time.perf_counter() - started), 1)
        if result is not None:
            result.guidance = guidance
            self.result = result
        self.last = guidance
        return guidance

    def _guidance(self, until: float, state: str, sigma: np.ndarray, met: list[bool], blind: list[str],
                  options: list[Motion], motion: Motion | None, samples: Any, cheap: CalibrationResult | None,
                  check: dict[str, Any] | None, floor_wait: bool) -> dict[str, Any]:
        """The guidance as plain data (``<prefix>/capture``'s JSON)."""
        units = ["m"] * 3 + ["rad"] * 3
        parameters = {}
        for k, p in enumerate(PARAMETERS):
            s = float(sigma[k])
            goal = float(self.goal[k])
            parameters[p] = {
                "sigma": s if math.isfinite(s) else None, "target": goal, "unit": units[k],
                "progress": float(min(1.0, goal / s)) if s > 0 and math.isfinite(s) else (1.0 if s == 0 else 0.0),
                "met": bool(met[k]), "determinable": p not in blind,
            }
        nxt = motion.as_dict() if motion is not None else None
        if floor_wait:
            nxt = {"motion": "still", "kind": "still", "targets": [], "start": 0.0, "speed": 0.0, "fig4": "none",
                   "axis_mount": [0.0, 0.0, 0.0], "duration_s": float(self.config.capture.update_interval + PAUSE),
                   "text": "stand still: only more floor planes help now"}
        if nxt is not None and state in ("waiting", "capturing"):
            nxt["improves"] = [p for k, p in enumerate(PARAMETERS) if not met[k] and p not in blind]
        messages = {
            "waiting": "waiting for motion: " + (nxt["text"] if nxt else "move the robot"),
            "capturing": (nxt["text"] if nxt else "keep going"),
            "done": "done: every parameter has reached its target",
            "undetermined": "done, but " + "; ".join(why_undetermined(p, options, self.floor_seen) for p in blind),
            "stopped": "stopped at capture.max_duration before every parameter reached its target",
        }
        out: dict[str, Any] = {
            "update": self.updates,
            "state": state,
            "data_until": float(until),
            "elapsed_s": float(until - (self._t0 or until)),
            "samples": sum(1 for _, s, _ in self._device if s <= until),
            "parameters": parameters,
            "coverage": self._coverage(options, samples),
            "next": nxt if state in ("waiting", "capturing") else None,
            "undetermined": {p: why_undetermined(p, options, self.floor_seen) for p in blind},
            "floor": bool(self.floor_seen),
            "odometry": bool(self.odom_seen),
            "message": messages[state],
            "score": float(score(info_of(np.diag(np.where(np.isfinite(sigma), sigma, 1e3) ** 2)), self.goal,
                                 {PARAMETERS.index(p) for p in blind})),
        }
        obs = dict(cheap.calibration.observability) if cheap is not None else {p: "unobservable" for p in PARAMETERS}
        out["observability"] = {p: ("unobservable" if p in blind else obs.get(p, "unobservable")) for p in PARAMETERS}
        if cheap is not None:
            X = cheap.calibration.mount_T_device
            q = X.rotation().toQuaternion()
            out["x"] = {"translation": [float(v) for v in X.translation()],
                        "rotation_xyzw": [float(q.x()), float(q.y()), float(q.z()), float(q.w())]}
        if check is not None:
            out["check"] = check
        return out

    def _coverage(self, options: list[Motion], samples: Any) -> dict[str, Any]:
        """Per motion: how much of it the data hold (joint range seen, base turned and driven)."""
        out: dict[str, Any] = {}
        for m in options:
            entry: dict[str, Any] = {"fig4": m.fig4}
            if samples is None:
                entry["fraction"] = 0.0
            elif m.kind == "joint" and samples.joint_positions is not None and m.name in samples.joint_names:
                col = samples.joint_positions[:, samples.joint_names.index(m.name)]
                lo, hi = float(col.min()), float(col.max())
                asked = (min(m.targets), max(m.targets))
                entry.update({"seen": [lo, hi], "asked": [float(asked[0]), float(asked[1])],
                              "fraction": float(np.clip((hi - lo) / max(asked[1] - asked[0], 1e-9), 0.0, 1.0))})
            elif m.kind in ("turn", "drive") and samples.odom_T_footprint is not None:
                odom = samples.odom_T_footprint
                if m.kind == "turn":
                    yaw = np.unwrap(np.arctan2(odom[:, 1, 0], odom[:, 0, 0]))
                    amount = float(np.sum(np.abs(np.diff(yaw))))
                else:
                    amount = float(np.sum(np.linalg.norm(np.diff(odom[:, :2, 3], axis=0), axis=1)))
                entry.update({"seen": amount, "asked": abs(m.targets[0]),
                              "fraction": float(min(1.0, amount / max(abs(m.targets[0]), 1e-9)))})
            else:
                entry["fraction"] = 0.0
            out[m.name] = entry
        return out


def format_guidance(g: dict[str, Any], width: int = 20) -> str:
    """The guidance for a terminal: a progress bar per parameter and the next motion."""
    lines = [f"[{g['elapsed_s']:6.1f} s, look {g['update']}] {g['state']}: {g['message']}"]
    for p, e in g["parameters"].items():
        scale = 1e3
        unit = "mm" if e["unit"] == "m" else "mrad"
        filled = int(round(e["progress"] * width))
        bar = "#" * filled + "." * (width - filled)
        s = "   --   " if e["sigma"] is None else f"{e['sigma'] * scale:8.3f}"
        mark = "ok" if e["met"] else ("blind" if not e["determinable"] else "")
        lines.append(f"  {p} [{bar}] {s} / {e['target'] * scale:g} {unit} {mark}")
    return "\n".join(lines)


__all__ = ["Capture", "CaptureResult", "ROBOT_RATE", "STATES", "TRIGGER_MARGIN", "format_guidance"]
