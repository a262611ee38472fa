"""Helpers of the reliability suite: the daemon in-process on loopback, test peers, sessions, errors.

Imported by the suite's modules as ``tests.reliability.rel_util`` (the repo
root is on pytest's python path).
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import socket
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

from estimator.wire import daemon as dm
from estimator.sim.metrics import horizontal_errors
from estimator.io import messages as msgs
from estimator.core import poses
from estimator.wire import zenoh_io as zio
from estimator.wire.zenoh_io import free_port
from estimator.config import Config, ZenohConfig
from estimator.io.calibfile import read_calibration
from estimator.wire.run import make_estimator
from estimator.sim.simulate import load_truth

ROOT = Path(__file__).resolve().parents[2]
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


def subprocess_env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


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


@dataclass
class DaemonRun:
    """A daemon running in a thread of the test process."""

    endpoint: str
    keys: zio.Keys
    thread: threading.Thread
    stop: threading.Event
    box: dict = field(default_factory=dict)

    @property
    def report(self) -> dm.DaemonReport:
        return self.box["report"]


@contextmanager
def running_daemon(config: Config, tmp_path: Path, *, listen: list[str] | None = None, **kwargs: Any):
    """``run_daemon`` in a thread; listens on a free port unless ``listen`` / ``connect`` say otherwise."""
    endpoint = listen[0] if listen else f"tcp/127.0.0.1:{free_port()}"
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


def truth_errors(folder: Path, stamps: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Horizontal footprint errors [m] against DIR/truth at the given device stamps."""
    truth = load_truth(folder)
    idx = np.clip(np.searchsorted(truth.stamps, stamps), 0, len(truth.stamps) - 1)
    assert np.allclose(truth.stamps[idx], stamps, atol=1e-6), "answers at stamps the truth does not have"
    return horizontal_errors(T, truth.map_T_footprint[idx], np.asarray(truth.scenario["floor_coef"]))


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


# --------------------------------------------------------------------------- fuzzing


def valid_payloads(kind: str, rng: np.random.Generator, joints: list[str], n: int = 8) -> list[bytes]:
    """A few valid CDR messages of the key's type (the seeds the mutations start from)."""
    out = []
    for i in range(n):
        stamp = float(rng.uniform(0, 2e5))
        t = rng.normal(size=3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        frame = "map" * int(rng.integers(0, 4))
        if kind == zio.DEVICE_POSE:
            out.append(msgs.encode_pose_stamped(stamp, frame, t, q))
        elif kind == zio.JOINT_STATES:
            names = list(rng.choice(joints, size=int(rng.integers(1, len(joints) + 1)), replace=False))
            out.append(msgs.encode_joint_state(stamp, names, rng.normal(size=len(names))))
        elif kind == zio.ODOM:
            out.append(msgs.encode_odometry(stamp, frame, "base_footprint", t, q))
        else:
            n_ = rng.normal(size=3)
            out.append(msgs.encode_plane(np.r_[n_ / np.linalg.norm(n_), rng.normal()]))
    return out


_SPECIAL_U32 = (0, 1, 2, 3, 4, 7, 8, 0x7F, 0xFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFFFFFE)
_SPECIAL_F64 = (np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324, -0.0, 1e20, 1e9)


def mutate(seed: bytes, rng: np.random.Generator, others: list[bytes]) -> tuple[str, bytes]:
    """One damaged payload from a valid one: (mutation name, bytes).

    Truncations, bit flips, random bytes overwritten, 32-bit words (sequence
    and string lengths, stamps) set to edge values (huge lengths), 64-bit
    words set to NaN / inf / huge, bytes inserted or deleted, garbage after a
    valid message, a CDR header with the other byte order, a message of another
    type, pure random bytes, nothing at all.
    """
    b = bytearray(seed)
    kind = int(rng.integers(0, 12))
    if kind == 0:
        return "truncate", bytes(b[: int(rng.integers(0, len(b)))])
    if kind == 1:
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
        return "bit_flip", bytes(b)
    if kind == 2:
        i = int(rng.integers(0, len(b)))
        k = int(rng.integers(1, 17))
        b[i:i + k] = rng.integers(0, 256, size=len(b[i:i + k]), dtype=np.uint8).tobytes()
        return "random_bytes", bytes(b)
    if kind == 3:  # a length (or any aligned 32-bit word) set to an edge value
        words = max(1, (len(b) - 4) // 4)
        i = 4 + 4 * int(rng.integers(0, words))
        value = int(rng.choice(_SPECIAL_U32)) if rng.random() < 0.7 else int(rng.integers(0, 2**32))
        b[i:i + 4] = value.to_bytes(4, "little")
        return "length", bytes(b[: max(len(b), i + 4)])
    if kind == 4:  # an aligned 64-bit field set to NaN, inf, huge, denormal
        words = max(1, (len(b) - 4) // 8)
        for _ in range(int(rng.integers(1, 4))):
            i = 4 + 8 * int(rng.integers(0, words))
            b[i:i + 8] = np.float64(rng.choice(_SPECIAL_F64)).tobytes()
        return "float", bytes(b)
    if kind == 5:
        i = int(rng.integers(0, len(b) + 1))
        return "insert", bytes(b[:i] + rng.integers(0, 256, size=int(rng.integers(1, 9)), dtype=np.uint8).tobytes() + b[i:])
    if kind == 6:
        i = int(rng.integers(0, len(b)))
        return "delete", bytes(b[:i] + b[i + int(rng.integers(1, 9)):])
    if kind == 7:
        return "trailing", bytes(b) + rng.integers(0, 256, size=int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    if kind == 8:
        b[1] = int(rng.choice([0x00, 0x02, 0x03, 0xFF]))  # byte order / representation id
        return "header", bytes(b)
    if kind == 9:
        return "other_type", others[int(rng.integers(0, len(others)))]
    if kind == 10:
        if rng.random() < 0.05:
            return "empty", b""
        return "random", rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
    # a huge sequence length in the first length-looking word after the header
    i = 4 + 4 * int(rng.integers(0, max(1, min(8, (len(b) - 4) // 4))))
    b[i:i + 4] = (0xFFFFFFFF - int(rng.integers(0, 16))).to_bytes(4, "little")
    return "huge_length", bytes(b)


# --------------------------------------------------------------------------- a link that can be cut


class TcpProxy:
    """A loopback TCP forwarder to ``target_port``; ``cut()`` resets every link through it at once.

    Put it between two Zenoh peers (one connects to ``endpoint``, the other
    listens on the target) to cut their link without closing either session;
    the connecting peer then reconnects through the proxy by itself.
    """

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._closed = False
        self.accepted = 0
        self.refusing = threading.Event()
        threading.Thread(target=self._accept, daemon=True, name="test-proxy").start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            if self.refusing.is_set():
                _reset(conn)
                continue
            try:
                up = socket.create_connection(("127.0.0.1", self.target_port), timeout=2.0)
            except OSError:
                _reset(conn)
                continue
            with self._lock:
                if self._closed:
                    _reset(conn)
                    _reset(up)
                    return
                self._socks += [conn, up]
                self.accepted += 1
            for a, b in ((conn, up), (up, conn)):
                threading.Thread(target=_pump, args=(a, b), daemon=True, name="test-proxy-pump").start()

    def cut(self) -> None:
        """Reset every open link (RST: both ends see the connection die)."""
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            _reset(s)

    def close(self) -> None:
        with self._lock:
            self._closed = True
        try:
            self._server.close()
        except OSError:
            pass
        self.cut()


def _reset(s: socket.socket) -> None:
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    for s in (src, dst):
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


def open_listener(endpoint: str, gossip: bool = False) -> zenoh.Session:
    """A Zenoh peer listening on ``endpoint``, no scouting, gossip off (the proxy stays the only path)."""
    conf = zio.zenoh_config(NO_SCOUTING, listen=[endpoint])
    conf.insert_json5("scouting/gossip/enabled", json.dumps(gossip))
    return zenoh.open(conf)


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
