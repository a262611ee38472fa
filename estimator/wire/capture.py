"""``slamcal capture``: guided calibration capture, live over Zenoh or from a recorded session; ``--plan``.

Live, it records ``<prefix>/**`` to ``DIR/session`` (``wire.record``'s
recorder: closed splits, readable after a crash) and feeds the input streams,
as they are written, to ``solve.capture.Capture``, which looks at them every
``capture.update_interval`` s of device time; each look's guidance is
printed (a bar per parameter, the next motion) and published as JSON on
``<prefix>/capture`` (latched: a late joiner gets the last one by a get);
with ``--command``, a joint motion is also sent as a
``trajectory_msgs/msg/JointTrajectory`` on ``<prefix>/joint_command``. It
stops when every parameter has reached ``capture.target`` (exit 0) or when
what is left cannot be determined with this robot or in
``capture.max_duration`` (exit 3, naming each and why), and writes
``DIR/calib.yaml`` from the full calibration of everything recorded.

``--from-session S`` feeds a recorded session's messages in their logged
order through the same steps (the same guidance), writes the messages it
used to ``DIR/session`` and the calibration to ``DIR/calib.yaml``.

``--plan`` needs no robot: ``solve.plan``'s table of motions and what each
determines, the suggested script and its length.

This module and ``wire.run`` are the places ``wire`` reaches ``solve``.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from estimator.config import Config
from estimator.core.kinematics import RobotModel
from estimator.errors import ConfigError, SessionError, UndeterminedError
from estimator.io import messages as msgs
from estimator.io.bags import SessionWriter
from estimator.io.calibfile import write_calibration
from estimator.io.session import session_messages
from estimator.solve.capture import Capture, CaptureResult, format_guidance
from estimator.solve.plan import format_plan, make_plan
from estimator.wire import zenoh_io as zio
from estimator.wire.common import add_common_arguments, install_stop_handlers, keys_from_args, open_from_args
from estimator.wire.record import Recorder

log = logging.getLogger(__name__)

CAPTURE = "capture"  # out: the guidance JSON
JOINT_COMMAND = "joint_command"  # out (--command): trajectory_msgs/msg/JointTrajectory
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"


def joint_trajectory(guidance: dict[str, Any], stamp: float) -> bytes | None:
    """The next motion as a JointTrajectory (CDR), or None when it is not a joint motion."""
    nxt = guidance.get("next")
    if not nxt or nxt.get("kind") != "joint":
        return None
    from estimator.solve.plan import leg_duration

    T = msgs.TYPESTORE.types
    points = []
    at, t = nxt["start"], 0.0
    for target in nxt["targets"]:
        t += leg_duration(target - at, nxt["speed"])
        at = target
        sec = int(t)
        points.append(T["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.array([target], dtype=np.float64), velocities=np.array([0.0]),
            accelerations=np.zeros(0), effort=np.zeros(0),
            time_from_start=T["builtin_interfaces/msg/Duration"](sec=sec, nanosec=int(round((t - sec) * 1e9)))))
    header = T["std_msgs/msg/Header"](stamp=msgs.stamp_of(stamp), frame_id="")
    msg = T[JOINT_TRAJECTORY](header=header, joint_names=[nxt["motion"]], points=points)
    return bytes(msgs.TYPESTORE.serialize_cdr(msg, JOINT_TRAJECTORY))


class _TapRecorder(Recorder):
    """The recorder, also handing each input message (topic, log time, bytes) to the capture as it is written."""

    def __init__(self, *args: Any, sink: queue.SimpleQueue, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sink = sink
        self._last_ns = 0

    def _write(self, key: str, payload: bytes, encoding: str, t_ns: int) -> None:
        # Log times strictly increasing in the order the capture sees the messages (Zenoh's
        # threads may stamp them out of order): the bag replays in the very same order.
        t_ns = max(int(t_ns), self._last_ns + 1)
        self._last_ns = t_ns
        super()._write(key, payload, encoding, t_ns)
        relative = self.keys.relative(key)
        if relative in zio.INPUT_KEYS:
            self.sink.put((zio.relative_to_topic(relative, self.topics), t_ns / 1e9, payload))


def _robot(config: Config) -> RobotModel:
    if config.robot.urdf is None:
        raise ConfigError("capture: the config names no robot.urdf (capture plans the motions of a URDF)")
    return RobotModel(config.robot)


def _write(result: CaptureResult | None, out: Path) -> None:
    """DIR/calib.yaml from the full calibration, when there is one."""
    if result is not None and result.calibration is not None:
        write_calibration(result.calibration, out / "calib.yaml")


def _finish(result: CaptureResult | None, out: Path, printer: Any) -> int:
    """Say how it ended (calib.yaml is written), and the exit status."""
    if result is None:
        raise SessionError("capture: stopped before any motion could be calibrated: nothing written but the session")
    if result.calibration is None:
        raise SessionError(f"capture: {result.state}, but the session holds too few motions to calibrate")
    std = result.calibration.std
    printer(f"{result.state}: wrote {out / 'calib.yaml'}; std " + ", ".join(f"{p} {s:.2e}" for p, s in std.items()))
    if result.state != "done":
        raise UndeterminedError(result.message())
    return 0


def from_session(session: Path, config: Config, out: Path, printer: Any = print,
                 quiet: bool = False) -> tuple[CaptureResult | None, list[dict[str, Any]]]:
    """Feed a recorded session through the capture; write DIR/session (the messages used) and DIR/calib.yaml.

    Returns how it ended and every guidance.
    """
    robot = _robot(config)
    capture = Capture(config, robot)
    items = session_messages(session)
    guidance: list[dict[str, Any]] = []
    used = 0
    for topic, _msgtype, log_time, raw in items:
        used += 1
        g = capture.feed(topic, log_time, raw)
        if g is not None:
            guidance.append(g)
            if not quiet:
                printer(format_guidance(g))
        if capture.finished:
            break
    if capture.result is None:
        # The session ended first: the last look, then the full calibration of it all.
        full = capture.full()
        last = guidance[-1] if guidance else {}
        capture.result = CaptureResult("stopped", full, last, {}, [
            p for p, e in last.get("parameters", {}).items() if not e["met"] and e["determinable"]])
    with SessionWriter(out / "session") as writer:
        for topic, msgtype, log_time, raw in items[:used]:
            writer.write_raw(topic, msgtype, log_time, raw)
    _write(capture.result, out)
    return capture.result, guidance


def live(config: Config, keys: zio.Keys, zsession: zenoh.Session, out: Path, *, command: bool = False,
         stop: threading.Event | None = None, printer: Any = print, quiet: bool = False,
         split_every: float = 5.0) -> tuple[CaptureResult | None, list[dict[str, Any]]]:
    """Record DIR/session and guide until the capture ends or ``stop`` is set; then DIR/calib.yaml.

    Returns how it ended and every guidance.
    """
    robot = _robot(config)
    capture = Capture(config, robot)
    stop = stop or threading.Event()
    sink: queue.SimpleQueue = queue.SimpleQueue()
    publisher = zio.LatchedPublisher(zsession, keys.key(CAPTURE), zio.JSON_ENCODING)
    commander = (zsession.declare_publisher(keys.key(JOINT_COMMAND), encoding=zio.cdr_encoding(JOINT_TRAJECTORY))
                 if command else None)
    recorder = _TapRecorder(zsession, out / "session", keys, config.topics, split_every, sink=sink)
    recorder.start()
    guidance: list[dict[str, Any]] = []
    last_motion: Any = None
    try:
        while not stop.is_set() and not capture.finished:
            try:
                topic, log_time, raw = sink.get(timeout=0.1)
            except queue.Empty:
                continue
            g = capture.feed(topic, log_time, raw)
            if g is None:
                continue
            g["stamp"] = time.time()
            guidance.append(g)
            publisher.put(json.dumps(g).encode())
            if not quiet:
                printer(format_guidance(g))
            nxt = g.get("next")
            motion = (nxt or {}).get("motion"), tuple((nxt or {}).get("targets", ()))
            if commander is not None and nxt and motion != last_motion:
                payload = joint_trajectory(g, g["data_until"])
                if payload is not None:
                    commander.put(payload)
            last_motion = motion
    finally:
        recorder.stop()
        zio.close_quietly(commander)
        publisher.undeclare()
    if capture.result is None and capture.updates:
        full = capture.full()
        last = capture.last or {}
        capture.result = CaptureResult("stopped", full, last, {}, [
            p for p, e in last.get("parameters", {}).items() if not e["met"] and e["determinable"]])
    _write(capture.result, out)
    return capture.result, guidance


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal capture``."""
    add_common_arguments(parser)
    parser.add_argument("--out", "-o", type=Path, metavar="DIR", help="folder for session/ and calib.yaml")
    parser.add_argument("--from-session", type=Path, metavar="S", help="replay a recorded session through the capture")
    parser.add_argument("--command", dest="send_commands", action="store_true",
                        help="also send joint motions as trajectory_msgs/JointTrajectory on <prefix>/joint_command")
    parser.add_argument("--plan", action="store_true", help="no robot: which motions determine which parameters")
    floor = parser.add_mutually_exclusive_group()
    floor.add_argument("--floor", dest="floor", action="store_true", default=None,
                       help="--plan: the floor will be there (/floor); default: assumed, unless --no-floor")
    floor.add_argument("--no-floor", dest="floor", action="store_false", help="--plan: no floor (no /floor)")
    parser.add_argument("--no-base", action="store_true", help="--plan: the base does not move (no /odom)")
    parser.add_argument("--json", action="store_true", help="--plan: print the plan as JSON")


def main(args: argparse.Namespace) -> int:
    """``slamcal capture``."""
    if args.config is None:
        raise ConfigError("capture: --config is required")
    config = Config.from_yaml(args.config)
    if args.no_multicast:
        import dataclasses

        config = dataclasses.replace(config, zenoh=dataclasses.replace(config.zenoh, multicast_scouting=False))
    quiet = bool(getattr(args, "quiet", False))
    if args.plan:
        floor = config.floor is not None or args.floor is not False
        plan = make_plan(_robot(config), config, floor, base=config.capture.base and not args.no_base)
        print(json.dumps(plan.as_dict(), indent=1) if args.json else format_plan(plan, config))
        return 0
    if args.out is None:
        raise ConfigError("capture: --out DIR is required (or --plan)")
    out = Path(args.out)
    if (out / "session").exists() or (out / "calib.yaml").exists():
        raise SessionError(f"{out}: holds a session or calib.yaml already: will not overwrite")
    out.mkdir(parents=True, exist_ok=True)
    if args.from_session is not None:
        result, _ = from_session(args.from_session, config, out, quiet=quiet)
        return _finish(result, out, print)
    keys = keys_from_args(args, config)
    stop = threading.Event()
    install_stop_handlers(stop)
    zsession = open_from_args(args, config)
    try:
        print(f"capture: listening on {keys.all}; guidance on {keys.key(CAPTURE)}", file=sys.stderr)
        result, _ = live(config, keys, zsession, out, command=args.send_commands, stop=stop, quiet=quiet)
    finally:
        zio.close_quietly(zsession)
    return _finish(result, out, print)


__all__ = ["CAPTURE", "JOINT_COMMAND", "add_arguments", "from_session", "joint_trajectory", "live", "main"]
