"""The daemon in a thread of the test process, on loopback; test peers that feed it and collect its answers.

Also ``Scene``: consistent synthetic streams (a standing rover, its head
panning and tilting) whose every answer has a known footprint. Used by the
daemon's, the acceptance and the reliability tests. Free ports
come from ``estimator.wire.zenoh_io.free_port``; ``slamcal`` in a child
process from ``tests.support.processes``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh

from estimator.config import Config, ZenohConfig
from estimator.core import poses
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration
from estimator.wire import daemon as dm
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_estimator

NO_SCOUTING = ZenohConfig(multicast_scouting=False)


def sim_config(folder: Path, **daemon: Any) -> Config:
    """DIR/config.yaml without multicast scouting, ``daemon`` fields overridden."""
    config = Config.from_yaml(folder / "config.yaml")
    config = dataclasses.replace(config, zenoh=NO_SCOUTING)
    if daemon:
        config = dataclasses.replace(config, daemon=dataclasses.replace(config.daemon, **daemon))
    return config


def write_config(path: Path, folder: Path, **daemon: Any) -> Path:
    """A config file for a subprocess daemon: DIR/config.yaml with an absolute URDF, no scouting."""
    data = yaml.safe_load((folder / "config.yaml").read_text())
    data["robot"]["urdf"] = str(folder / "robot.urdf")
    data["zenoh"] = {"multicast_scouting": False}
    if daemon:
        data.setdefault("daemon", {}).update(daemon)
    path.write_text(yaml.safe_dump(data))
    return path


def split_session(session: Path, t_split: float, out: Path) -> tuple[Path, Path]:
    """A session cut in two at ``t_split`` (log time [s]), as two bags ``out/first`` and ``out/second``."""
    from rosbags.highlevel import AnyReader

    from estimator.io.bags import SessionWriter

    parts = (out / "first", out / "second")
    with AnyReader([session], default_typestore=msgs.TYPESTORE) as reader, \
            SessionWriter(parts[0]) as w1, SessionWriter(parts[1]) as w2:
        for conn, t_ns, raw in reader.messages():
            (w1 if t_ns * 1e-9 < t_split else w2).write_raw(conn.topic, conn.msgtype, t_ns * 1e-9, raw)
    return parts


@dataclass
class Footprint:
    """One answer: the device stamp it answers, map_T_footprint, its arrival time (perf_counter)."""

    stamp: float
    T: np.ndarray
    received: float


def decode_footprint(payload: bytes) -> Footprint:
    msg = msgs.deserialize(payload, msgs.POSE_WITH_COVARIANCE)
    v = msgs.pose_from_msg(msg)
    return Footprint(msgs.seconds_of(msg.header.stamp), poses.from_tq(v.translation, v.quat_xyzw), time.perf_counter())


class Client:
    """A test peer: publishes inputs (reliable, blocking), collects footprints and status messages.

    Args:
        endpoint: where to connect (``connect``) or listen (``listen=True``).
        keys: the daemon's keys.
        listen: listen on ``endpoint`` instead of connecting to it (the daemon connects).
        wait_match: wait until every input publisher has a subscriber.
        session: an open Zenoh session to use instead of opening one.
        raw: footprints as (arrival ``time.perf_counter()``, the decoded ROS message) instead of ``Footprint``.
    """

    def __init__(self, endpoint: str, keys: zio.Keys, listen: bool = False, wait_match: float = 5.0,
                 session: zenoh.Session | None = None, raw: bool = False) -> None:
        self.keys = keys
        if session is not None:
            self.session = session
        elif listen:
            self.session = zio.open_session(NO_SCOUTING, listen=[endpoint])
        else:
            self.session = zio.open_session(NO_SCOUTING, connect=[endpoint])
        self.footprints: queue.SimpleQueue = queue.SimpleQueue()
        self.statuses: queue.SimpleQueue[dict] = queue.SimpleQueue()

        def on_footprint(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if raw:  # (arrival time.perf_counter(), the PoseWithCovarianceStamped message)
                self.footprints.put((time.perf_counter(), msgs.deserialize(payload, msgs.POSE_WITH_COVARIANCE)))
            else:
                self.footprints.put(decode_footprint(payload))

        self.subs = [
            self.session.declare_subscriber(keys.footprint_pose, on_footprint),
            self.session.declare_subscriber(keys.status, lambda s: self.statuses.put(json.loads(s.payload.to_bytes()))),
        ]
        self.pubs = {
            k: self.session.declare_publisher(keys.key(k), congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE)
            for k in zio.INPUT_KEYS
        }
        if wait_match:
            self.wait_matched(wait_match)

    def wait_matched(self, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while not all(p.matching_status.matching for p in self.pubs.values()):
            assert time.monotonic() < deadline, "the daemon's subscribers never matched"
            time.sleep(0.01)

    def put(self, kind: str, payload: bytes, typename: str | None = None, encoding: object = None) -> None:
        enc = encoding if encoding is not None else zio.cdr_encoding(typename or zio.KEY_TYPES[kind])
        self.pubs[kind].put(payload, encoding=enc)

    def pose(self, stamp: float, t: Iterable[float], q: Iterable[float], frame: str = "map") -> None:
        self.put(zio.DEVICE_POSE, msgs.encode_pose_stamped(stamp, frame, np.asarray(t, float), np.asarray(q, float)))

    def joints(self, stamp: float, values: dict[str, float]) -> None:
        self.put(zio.JOINT_STATES, msgs.encode_joint_state(stamp, list(values), np.array(list(values.values()))))

    def footprint(self, timeout: float = 5.0) -> Footprint:
        return self.footprints.get(timeout=timeout)

    def drain(self, settle: float = 0.3) -> list[Footprint]:
        """Every footprint that arrives until none came for ``settle`` seconds."""
        out = []
        while True:
            try:
                out.append(self.footprints.get(timeout=settle))
            except queue.Empty:
                return out

    def footprint_at(self, stamp: float, timeout: float = 5.0) -> Footprint:
        """The answer to ``stamp`` (earlier answers are skipped)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            assert left > 0, f"no answer to the pose at {stamp}"
            try:
                fp = self.footprints.get(timeout=left)
            except queue.Empty:
                continue
            if abs(fp.stamp - stamp) < 1e-6:
                return fp

    def status_where(self, predicate: Callable[[dict], bool], timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            try:
                last = self.statuses.get(timeout=0.2)
            except queue.Empty:
                continue
            if predicate(last):
                return last
        raise AssertionError(f"no status matched; the last one: {json.dumps(last)[:3000]}")

    def close(self, session: bool = True) -> None:
        """Undeclare everything; close the session too unless ``session`` is False."""
        zio.close_quietly(*self.pubs.values(), *self.subs)
        if session:
            zio.close_quietly(self.session)


class RawClient(Client):
    """A ``Client`` whose footprints are (arrival ``time.perf_counter()``, the PoseWithCovarianceStamped message)."""

    def __init__(self, endpoint: str, keys: zio.Keys) -> None:
        super().__init__(endpoint, keys, raw=True)


@dataclass
class DaemonRun:
    """A daemon running in a thread of the test process."""

    endpoint: str
    keys: zio.Keys
    thread: threading.Thread
    stop: threading.Event
    box: dict = field(default_factory=dict)

    def __iter__(self):
        """``with running_daemon(...) as (endpoint, keys, box)``: where it listens, its keys, its result box."""
        return iter((self.endpoint, self.keys, self.box))

    @property
    def report(self) -> dm.DaemonReport:
        return self.box["report"]


@contextmanager
def running_daemon(config: Config, tmp_path: Path, *, listen: list[str] | None = None, **kwargs: Any):
    """``run_daemon`` in a thread; listens on a free port unless ``listen`` / ``connect`` say otherwise."""
    endpoint = listen[0] if listen else f"tcp/127.0.0.1:{zio.free_port()}"
    if listen is None:
        listen = [] if kwargs.get("connect") else [endpoint]
    stop = threading.Event()
    ready = threading.Event()
    box: dict = {}
    kwargs.setdefault("state_file", tmp_path / "daemon.state.yaml")
    calibration = kwargs.pop("calibration", None)
    estimator = kwargs.pop("estimator", None)
    if estimator is None:  # the pass-through, as `slamcal run --estimator pass-through` builds it
        if isinstance(calibration, (str, Path)):
            calibration = read_calibration(calibration)
        estimator = make_estimator("pass-through", config, calibration)

    def target() -> None:
        try:
            box["report"] = dm.run_daemon(config, estimator, listen=listen, stop_event=stop, ready=ready, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box["error"] = exc
            ready.set()

    th = threading.Thread(target=target, daemon=True, name="test-daemon")
    th.start()
    assert ready.wait(20)
    if "error" in box:
        raise box["error"]
    run = DaemonRun(endpoint, zio.Keys(kwargs.get("prefix") or config.daemon.prefix), th, stop, box)
    try:
        yield run
    finally:
        stop.set()
        th.join(20)
        assert not th.is_alive(), "the daemon did not stop"
    if "error" in box:
        raise box["error"]


def as_arrays(footprints: list[Footprint]) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,), map_T_footprint (N, 4, 4)) of answers, in arrival order."""
    if not footprints:
        return np.zeros(0), np.zeros((0, 4, 4))
    return np.array([f.stamp for f in footprints]), np.stack([f.T for f in footprints])


def rss_mb(pid: int | None = None) -> float:
    """Resident set size of a process [MB] (Linux /proc)."""
    path = f"/proc/{pid or os.getpid()}/status"
    with open(path) as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in " + path)


# --------------------------------------------------------------------------- consistent synthetic streams (rover)


@dataclass(frozen=True)
class Scene:
    """A standing rover whose head pans and tilts; the device strapped on with X.

    ``map_T_footprint`` is fixed; the device pose at time t is
    ``map_T_footprint * footprint_T_mount(q(t)) * X``.
    """

    robot: Any
    X: np.ndarray
    map_T_footprint: np.ndarray

    def joints(self, t: float) -> dict[str, float]:
        return {"pan": 0.3 * float(np.sin(0.2 * t)), "tilt": 0.1 * float(np.sin(0.15 * t + 0.3))}

    def device(self, t: float) -> np.ndarray:
        return self.map_T_footprint @ self.robot.footprint_T_mount(self.joints(t)) @ self.X

    def send(self, client: Client, t: float, clock: float | None = None, lead: float = 0.0) -> float:
        """The device pose of true time ``t`` stamped ``clock`` (default t), after the joints of ``t + lead``.

        Joint states and poses travel on separate keys (no order between them):
        joints a step ahead (``lead``) make sure the pose finds its joints buffered.

        Returns:
            The pose's stamp.
        """
        stamp = t if clock is None else clock
        client.joints(stamp + lead, self.joints(t + lead))
        tr, q = poses.to_tq(self.device(t))
        client.pose(stamp, tr, q)
        return stamp

    def error(self, answer: Footprint) -> float:
        """Position error of an answer [m]."""
        return float(np.linalg.norm(answer.T[:3, 3] - self.map_T_footprint[:3, 3]))
