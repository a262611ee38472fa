"""Session files to Zenoh and back: ``slamcal replay``, ``slamcal record``, ``slamcal echo``.

- ``replay`` publishes a bag's messages (rosbag2 MCAP or SQLite3, ROS 1) on
  the contract's keys with the session's timing: raw CDR bytes, encoding
  ``application/cdr;<type>``, in log-time order.
- ``record`` writes everything under ``<prefix>/**`` to a rosbag2 MCAP
  session (topic = ``/`` + the key relative to the prefix; the config's topic
  names for the inputs). It writes the session in splits: finished storage
  files ``<name>_<i>.mcap`` are listed in ``metadata.yaml`` (rewritten
  atomically after each split), the open one lives in ``<out>/.partial/``.
  A recording killed with SIGKILL is therefore a readable session up to its
  last finished split; rosbags' MCAP reader needs the file's footer (it can
  scan a file without a summary, not one without a footer), so the open
  split itself is lost.
- ``echo`` prints decoded messages on a key, one per line (a YAML flow mapping
  per message; status JSON as it is).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
import zenoh.ext
from rosbags.highlevel import AnyReader

from estimator.io import messages as msgs
from estimator.io.bags import SplitBagWriter
from estimator.wire import zenoh_io as zio
from estimator.config import Config, TopicsConfig
from estimator.errors import ConfigError, SessionError

log = logging.getLogger(__name__)

STRING = "std_msgs/msg/String"


# --------------------------------------------------------------------------- shared CLI bits


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """--config, --prefix, --connect, --listen (the Zenoh tools and the daemon share them)."""
    parser.add_argument("--config", type=Path, help="slamcal config (topics, daemon.prefix, zenoh section)")
    parser.add_argument("--prefix", help="Zenoh key prefix (default: the config's daemon.prefix, 'slamcal')")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--no-multicast", action="store_true",
                        help="no multicast scouting (only the explicit endpoints)")


def config_from_args(args: argparse.Namespace) -> Config:
    """The config named by --config (or the defaults), with --no-multicast applied."""
    config = Config.from_yaml(args.config) if getattr(args, "config", None) else Config()
    if getattr(args, "no_multicast", False):
        import dataclasses

        config = dataclasses.replace(config, zenoh=dataclasses.replace(config.zenoh, multicast_scouting=False))
    return config


def keys_from_args(args: argparse.Namespace, config: Config) -> zio.Keys:
    """The prefix from --prefix or the config, checked."""
    prefix = args.prefix if getattr(args, "prefix", None) is not None else config.daemon.prefix
    zio.check_prefix(prefix, "--prefix" if getattr(args, "prefix", None) is not None else "daemon.prefix")
    return zio.Keys(prefix)


def open_from_args(args: argparse.Namespace, config: Config) -> zenoh.Session:
    """A Zenoh session from the config's zenoh section plus --connect/--listen."""
    return zio.open_session(config.zenoh, args.connect, args.listen)


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (only possible from the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


# --------------------------------------------------------------------------- replay


@dataclass
class ReplayResult:
    """What a replay published."""

    counts: dict[str, int] = field(default_factory=dict)  # relative key -> messages
    skipped: dict[str, int] = field(default_factory=dict)  # topic -> messages not published
    duration: float = 0.0  # s of wall time spent publishing
    matched: bool = True  # every publisher had a subscriber before the first message


def replay(
    session: str | Path,
    keys: zio.Keys,
    rate: float,
    zsession: zenoh.Session,
    *,
    topics: TopicsConfig | None = None,
    only: Iterable[str] | None = None,
    include_outputs: bool = False,
    wait_subscribers: float = 0.0,
    stop: threading.Event | None = None,
    progress_period: float = 5.0,
) -> ReplayResult:
    """Publish a session's messages on their keys with the session's timing.

    Args:
        session: a rosbag2 folder (MCAP or SQLite3) or a ROS 1 ``.bag``.
        keys: the prefix to publish under.
        rate: playback speed (1 = the session's timing, 2 = twice as fast);
            0 = as fast as possible.
        zsession: an open Zenoh session.
        topics: the config's topic names of the inputs (default topics otherwise).
        only: publish just these session topics.
        include_outputs: also publish the daemon's output topics
            (/footprint/pose, /calibration, /status), skipped by default.
        wait_subscribers: wait up to this long [s] until every publisher has a
            subscriber before starting.
        stop: set to end early.

    Raises:
        SessionError: the session cannot be read.
    """
    if not (rate >= 0.0 and math.isfinite(rate)):
        raise ConfigError(f"--rate: expected a number >= 0, got {rate}")
    stop = stop or threading.Event()
    path = Path(session)
    result = ReplayResult()
    only_set = set(only) if only is not None else None
    try:
        reader = AnyReader([path], default_typestore=msgs.TYPESTORE)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds
        raise SessionError(f"{path}: cannot read the session: {' '.join(str(exc).split())[:200]}") from None
    publishers: dict[str, zenoh.Publisher] = {}
    try:
        conns = []
        routes: dict[tuple[str, str], tuple[Any, zenoh.Encoding | None, str]] = {}  # (topic, type) -> (publisher, encoding, key)
        for conn in reader.connections:
            relative = zio.topic_to_relative(conn.topic, topics)
            wanted = (only_set is None or conn.topic in only_set) and (
                include_outputs or relative not in zio.OUTPUT_KEYS
            )
            if not wanted:
                result.skipped[conn.topic] = result.skipped.get(conn.topic, 0) + conn.msgcount
                continue
            conns.append(conn)
            encoding: zenoh.Encoding | None = None
            if relative not in publishers:
                publishers[relative] = zsession.declare_publisher(
                    keys.key(relative),
                    encoding=zio.cdr_encoding(conn.msgtype),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
            elif str(publishers[relative].encoding) != str(zio.cdr_encoding(conn.msgtype)):
                encoding = zio.cdr_encoding(conn.msgtype)  # a second type on the same key
            routes[(conn.topic, conn.msgtype)] = (publishers[relative], encoding, relative)
        if wait_subscribers > 0 and publishers:
            result.matched = _wait_matching(publishers.values(), wait_subscribers, stop)
            if not result.matched:
                missing = [k for k, p in publishers.items() if not p.matching_status.matching]
                log.warning("replay: no subscriber after %.1f s on %s; publishing anyway", wait_subscribers,
                            ", ".join(keys.key(k) for k in missing))
        if not conns:
            log.warning("replay: %s has no topic to publish", path)
            return result
        start_wall = time.monotonic()
        first_log: int | None = None
        last_progress = start_wall
        total = sum(c.msgcount for c in conns)
        sent = 0
        for conn, t_ns, raw in reader.messages(connections=conns):
            if stop.is_set():
                break
            if first_log is None:
                first_log = t_ns
            if rate > 0:
                due = start_wall + (t_ns - first_log) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            payload = raw if reader.is2 else reader.typestore.ros1_to_cdr(raw, conn.msgtype)
            pub, encoding, relative = routes[(conn.topic, conn.msgtype)]
            if encoding is None:
                pub.put(bytes(payload))
            else:
                pub.put(bytes(payload), encoding=encoding)
            result.counts[relative] = result.counts.get(relative, 0) + 1
            sent += 1
            now = time.monotonic()
            if now - last_progress >= progress_period:
                last_progress = now
                log.info("replay: %d / %d messages, %.1f s of session time", sent, total,
                         (t_ns - first_log) * 1e-9)
        result.duration = time.monotonic() - start_wall
        log.info("replay: %d messages in %.2f s", sent, result.duration)
        return result
    finally:
        zio.close_quietly(*publishers.values())
        try:
            reader.close()
        except Exception:  # noqa: BLE001
            pass


def _wait_matching(publishers: Iterable[Any], timeout: float, stop: threading.Event) -> bool:
    publishers = list(publishers)
    deadline = time.monotonic() + timeout
    while True:
        if all(p.matching_status.matching for p in publishers):
            return True
        if time.monotonic() >= deadline or stop.wait(0.01):
            return False


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal replay``."""
    parser.add_argument("session", type=Path, help="rosbag2 folder (MCAP, SQLite3) or ROS 1 .bag")
    add_common_arguments(parser)
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed; 0 = as fast as possible (default 1)")
    parser.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds for a subscriber on every key before publishing")
    parser.add_argument("--topic", action="append", dest="topics", metavar="T",
                        help="replay only this session topic (repeatable)")
    parser.add_argument("--include-outputs", action="store_true",
                        help="also replay /footprint/pose, /calibration, /status")


def main_replay(args: argparse.Namespace) -> int:
    """``slamcal replay``."""
    config = config_from_args(args)
    keys = keys_from_args(args, config)
    if not args.session.exists():
        raise SessionError(f"session not found: {args.session}")
    stop = threading.Event()
    install_stop_handlers(stop)
    zsession = open_from_args(args, config)
    try:
        result = replay(args.session, keys, args.rate, zsession, topics=config.topics, only=args.topics,
                        include_outputs=args.include_outputs, wait_subscribers=args.wait_subscribers, stop=stop)
    finally:
        zio.close_quietly(zsession)
    for relative, n in sorted(result.counts.items()):
        print(f"{keys.key(relative)}: {n}")
    print(f"total: {sum(result.counts.values())} messages in {result.duration:.2f} s")
    return 0


# --------------------------------------------------------------------------- record


@dataclass
class RecordResult:
    """What a recording wrote."""

    path: Path
    counts: dict[str, int] = field(default_factory=dict)  # relative key -> messages written
    skipped: dict[str, int] = field(default_factory=dict)  # relative key -> messages not storable
    files: int = 0


class Recorder:
    """Subscribe to ``<prefix>/**`` and write every sample to a session.

    The Zenoh callback only enqueues (key, payload, encoding, receive time); a
    writer thread decodes the type and writes. Start with ``start()``, end with
    ``stop()`` (which writes out everything received so far).

    Args:
        zsession: an open Zenoh session.
        out: the session folder to create.
        keys: the prefix.
        topics: the config's topic names (the inputs are written under them).
        split_every: seconds per storage file (see ``io.bags.SplitBagWriter``).
    """

    def __init__(self, zsession: zenoh.Session, out: str | Path, keys: zio.Keys,
                 topics: TopicsConfig | None = None, split_every: float = 5.0) -> None:
        self.zsession = zsession
        self.keys = keys
        self.topics = topics or TopicsConfig()
        self.writer = SplitBagWriter(out, split_every)
        self.counts: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self._queue: queue.SimpleQueue[tuple[str, bytes, str, int] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="slamcal-record-writer", daemon=True)
        self._subscriber: Any = None
        self._error: BaseException | None = None

    def start(self) -> None:
        """Start the writer thread and subscribe."""
        self._thread.start()
        self._subscriber = self.zsession.declare_subscriber(self.keys.all, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # On a Zenoh thread: copy out and hand over, nothing else.
        self._queue.put((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns()))

    def _run(self) -> None:
        try:
            while True:
                try:
                    item = self._queue.get(timeout=0.05)
                except queue.Empty:
                    item = ()  # type: ignore[assignment]
                if item is None:
                    break
                if item:
                    self._write(*item)
                if self.writer.due():
                    self.writer.close_split()
        except BaseException as exc:  # noqa: BLE001 - reported by stop()
            log.exception("record: writer failed")
            self._error = exc

    def _write(self, key: str, payload: bytes, encoding: str, t_ns: int) -> None:
        relative = self.keys.relative(key) or key
        msgtype = zio.type_from_encoding(encoding)
        raw = payload
        if msgtype is None:
            head = encoding.partition(";")[0]
            if head in ("application/json", "text/json", "text/plain", "zenoh/string") or (
                relative == zio.STATUS and not zio.is_cdr(encoding)
            ):
                # JSON and text (the status) go in as std_msgs/msg/String.
                text = payload.decode("utf-8", errors="replace")
                msg = msgs.TYPESTORE.types[STRING](data=text)
                raw = bytes(msgs.TYPESTORE.serialize_cdr(msg, STRING))
                msgtype = STRING
            else:
                msgtype = zio.KEY_TYPES.get(relative)
        if msgtype is None or msgtype not in msgs.TYPESTORE.types:
            self.skipped[relative] += 1
            log.warning("record: %s: no ROS type for encoding %r; not written", key, encoding)
            return
        self.writer.write(zio.relative_to_topic(relative, self.topics), msgtype, t_ns, raw)
        self.counts[relative] += 1

    def stop(self) -> RecordResult:
        """Unsubscribe, write what is queued, finish the session."""
        zio.close_quietly(self._subscriber)
        self._subscriber = None
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        if self._error is not None:
            raise SessionError(f"record: writing {self.writer.out} failed: {self._error}")
        self.writer.close()
        return RecordResult(self.writer.out, dict(self.counts), dict(self.skipped), self.writer.files)


def record(
    zsession: zenoh.Session,
    out: str | Path,
    keys: zio.Keys,
    *,
    topics: TopicsConfig | None = None,
    duration: float | None = None,
    stop: threading.Event | None = None,
    split_every: float = 5.0,
    ready: threading.Event | None = None,
) -> RecordResult:
    """Record ``<prefix>/**`` to a rosbag2 MCAP session until ``stop`` or ``duration``.

    Args:
        duration: seconds to record; None = until ``stop`` is set.
        ready: set once subscribed.
    """
    stop = stop or threading.Event()
    recorder = Recorder(zsession, out, keys, topics, split_every)
    recorder.start()
    if ready is not None:
        ready.set()
    try:
        stop.wait(duration)
    finally:
        result = recorder.stop()
    log.info("record: %d messages to %s", sum(result.counts.values()), result.path)
    return result


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal record``."""
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="the session folder to write")
    add_common_arguments(parser)
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: until SIGINT / SIGTERM)")
    parser.add_argument("--split", type=float, default=5.0, metavar="S",
                        help="seconds per storage file; a killed recording keeps all closed files (default 5)")


def main_record(args: argparse.Namespace) -> int:
    """``slamcal record``."""
    config = config_from_args(args)
    keys = keys_from_args(args, config)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: expected seconds > 0, got {args.duration}")
    stop = threading.Event()
    install_stop_handlers(stop)
    zsession = open_from_args(args, config)
    try:
        result = record(zsession, args.out, keys, topics=config.topics, duration=args.duration, stop=stop,
                        split_every=args.split)
    finally:
        zio.close_quietly(zsession)
    for relative, n in sorted(result.counts.items()):
        print(f"{keys.key(relative)}: {n}")
    for relative, n in sorted(result.skipped.items()):
        print(f"{keys.key(relative)}: {n} not written (no ROS type)")
    print(f"total: {sum(result.counts.values())} messages in {result.path}")
    return 0


# --------------------------------------------------------------------------- echo


def _num(v: float, fmt: str = ".6f") -> str:
    return format(float(v), fmt) if math.isfinite(v) else str(float(v))


def _vec(values: Iterable[float], fmt: str = ".6f") -> str:
    return "[" + ", ".join(_num(v, fmt) for v in values) + "]"


def _stamp(stamp: object) -> str:
    return f"{stamp.sec}.{stamp.nanosec:09d}"  # type: ignore[attr-defined]


def _pose(pose: object) -> str:
    p, o = pose.position, pose.orientation  # type: ignore[attr-defined]
    return f"position: {_vec([p.x, p.y, p.z])}, quat_xyzw: {_vec([o.x, o.y, o.z, o.w])}"


def format_message(typename: str | None, payload: bytes, encoding: str = "") -> str:
    """One line for a message: a YAML flow mapping, or the JSON/text itself.

    Args:
        typename: the ROS type (None: not CDR).
        payload: the bytes as received.
        encoding: the Zenoh encoding (used when ``typename`` is None).
    """
    if typename is None:
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError:
            return f"{{encoding: {json.dumps(encoding)}, bytes: {len(payload)}}}"
        return " ".join(text.split()) if text.lstrip().startswith(("{", "[")) else json.dumps(text)
    try:
        msg = msgs.deserialize(payload, typename)
    except msgs.DecodeError as exc:
        return f"{{error: {json.dumps(str(exc))}, type: {typename}, bytes: {len(payload)}}}"
    except KeyError:
        return f"{{type: {typename}, bytes: {len(payload)}}}"
    m: Any = msg
    if typename == msgs.POSE_STAMPED:
        return f"{{stamp: {_stamp(m.header.stamp)}, frame: {json.dumps(m.header.frame_id)}, {_pose(m.pose)}}}"
    if typename == msgs.POSE_WITH_COVARIANCE:
        diag = np.asarray(m.pose.covariance, dtype=float).reshape(6, 6).diagonal()
        return (f"{{stamp: {_stamp(m.header.stamp)}, frame: {json.dumps(m.header.frame_id)}, {_pose(m.pose.pose)}, "
                f"cov_diag: {_vec(diag, '.3e')}}}")
    if typename == msgs.ODOMETRY:
        return (f"{{stamp: {_stamp(m.header.stamp)}, frame: {json.dumps(m.header.frame_id)}, "
                f"child: {json.dumps(m.child_frame_id)}, {_pose(m.pose.pose)}}}")
    if typename == msgs.JOINT_STATE:
        return (f"{{stamp: {_stamp(m.header.stamp)}, names: [{', '.join(json.dumps(n) for n in m.name)}], "
                f"position: {_vec(m.position)}}}")
    if typename == msgs.PLANE:
        return f"{{coef: {_vec(m.coef)}}}"
    if typename == STRING:
        return " ".join(m.data.split()) if m.data.lstrip().startswith("{") else json.dumps(m.data)
    return f"{{type: {typename}, bytes: {len(payload)}}}"


def echo(
    zsession: zenoh.Session,
    key: str,
    keys: zio.Keys,
    sink: Callable[[str], None],
    *,
    count: int = 0,
    timeout: float | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> int:
    """Hand one formatted line per message on ``key`` to ``sink``; the number of messages.

    The last value of a latched key (the calibration) comes at once (an
    advanced subscriber with history).

    Args:
        key: relative to the prefix (``footprint/pose``), or a full key under it;
            wildcards allowed (then each line starts with the relative key).
        count: stop after this many messages (0: no limit).
        timeout: stop after this long [s] (None: no limit).
    """
    key = key.strip("/")
    full = key if key == keys.prefix or key.startswith(keys.prefix + "/") else keys.key(key)
    try:
        zenoh.KeyExpr(full)
    except zenoh.ZError as exc:
        raise ConfigError(f"key {full!r}: not a valid Zenoh key expression: {' '.join(str(exc).split())[:100]}") from None
    wildcard = "*" in full
    stop = stop or threading.Event()
    lines: queue.SimpleQueue[tuple[str, bytes, str]] = queue.SimpleQueue()
    sub = zenoh.ext.declare_advanced_subscriber(
        zsession, full,
        lambda s: lines.put((str(s.key_expr), s.payload.to_bytes(), str(s.encoding))),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
    )
    if ready is not None:
        ready.set()
    n = 0
    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        while not stop.is_set() and (count <= 0 or n < count):
            wait = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
            if wait <= 0:
                break
            try:
                got_key, payload, encoding = lines.get(timeout=wait)
            except queue.Empty:
                continue
            relative = keys.relative(got_key) or got_key
            typename = zio.type_from_encoding(encoding)
            if typename is None and (zio.is_cdr(encoding) or encoding.startswith("zenoh/bytes")):
                typename = zio.KEY_TYPES.get(relative)
            line = format_message(typename, payload, encoding)
            sink(f"{relative}: {line}" if wildcard else line)
            n += 1
    finally:
        zio.close_quietly(sub)
    return n


def add_echo_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal echo``."""
    parser.add_argument("key", help="key relative to the prefix, e.g. footprint/pose, status, '**'")
    add_common_arguments(parser)
    parser.add_argument("--count", type=int, default=0, metavar="N", help="stop after N messages")
    parser.add_argument("--timeout", type=float, default=None, metavar="S", help="stop after S seconds")


def main_echo(args: argparse.Namespace) -> int:
    """``slamcal echo``."""
    config = config_from_args(args)
    keys = keys_from_args(args, config)
    stop = threading.Event()
    install_stop_handlers(stop)
    zsession = open_from_args(args, config)
    try:
        echo(zsession, args.key, keys, lambda line: print(line, flush=True), count=args.count,
             timeout=args.timeout, stop=stop)
    finally:
        zio.close_quietly(zsession)
    return 0
