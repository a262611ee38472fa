"""``slamcal replay``: a session's messages to Zenoh, with the session's timing.

A bag's messages (rosbag2 MCAP or SQLite3, ROS 1) are published on the
interface's keys (the interface reference, docs/interface.md): raw CDR bytes,
encoding ``application/cdr;<type>``, in log-time order. The config's topic
names map to the input keys, any other topic ``/a/b`` to ``<prefix>/a/b``;
the daemon's outputs are skipped unless asked for. Under the ``bridge`` and
``rmw_zenoh`` profiles (``ros.profile``) each topic goes to its ROS topic
(slamcal's streams to ``ros.topics``, any other under ``ros.namespace``), as
a ROS node ``slamcal_replay`` would publish it under rmw_zenoh (graph tokens,
an attachment on every sample; ``wire.ros``).
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from rosbags.highlevel import AnyReader

from estimator.config import RosConfig, TopicsConfig
from estimator.errors import ConfigError, SessionError
from estimator.io import messages as msgs
from estimator.wire import ros as rosw
from estimator.wire import zenoh_io as zio
from estimator.wire.common import (
    add_common_arguments,
    config_from_args,
    install_stop_handlers,
    keys_from_args,
    open_from_args,
)

log = logging.getLogger(__name__)


@dataclass
class ReplayResult:
    """What a replay published."""

    counts: dict[str, int] = field(default_factory=dict)  # relative key (ROS profiles: ROS topic) -> messages
    skipped: dict[str, int] = field(default_factory=dict)  # topic -> messages not published
    duration: float = 0.0  # s of wall time spent publishing
    flushed: float = 0.0  # s waited after the last message for the transmit queues to drain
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
    ros: RosConfig | None = None,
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
        progress_period: log progress (messages sent, session time reached) at most this often [s].
        ros: the ``ros`` config section: its profile names the keys (default: the slamcal profile).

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
    publishers: dict[str, Any] = {}  # key -> zenoh.Publisher (slamcal profile) or wire.ros.Outlet
    wire = None
    if ros is not None and ros.profile != rosw.SLAMCAL:
        wire = rosw.Wire(zsession, keys, ros, node="slamcal_replay", topics=topics)
    try:
        conns = []
        # (topic, type) -> (publisher, encoding for a second type on its key, name in the counts)
        routes: dict[tuple[str, str], tuple[Any, zenoh.Encoding | None, str]] = {}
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
            if wire is None:
                name = key = relative
                if key not in publishers:
                    publishers[key] = zsession.declare_publisher(
                        keys.key(relative),
                        encoding=zio.cdr_encoding(conn.msgtype),
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
            else:
                name = wire.ros_topic_of(conn.topic)
                key = wire.topic_key(name, conn.msgtype)
                if key not in publishers:
                    publishers[key] = wire.topic_publisher(name, conn.msgtype)
            if str(publishers[key].encoding) != str(zio.cdr_encoding(conn.msgtype)):
                encoding = zio.cdr_encoding(conn.msgtype)  # a second type on the same key
            routes[(conn.topic, conn.msgtype)] = (publishers[key], encoding, name)
        if wait_subscribers > 0 and publishers:
            result.matched = _wait_matching(publishers.values(), wait_subscribers, stop)
            if not result.matched:
                missing = [k for k, p in publishers.items() if not _matching(p)]
                log.warning("replay: no subscriber after %.1f s on %s; publishing anyway", wait_subscribers,
                            ", ".join(keys.key(k) if wire is None else k for k in missing))
        if not conns:
            log.warning("replay: %s has no topic to publish", path)
            return result
        start_wall = time.monotonic()
        first_log: int | None = None
        last_progress = start_wall
        total = sum(c.msgcount for c in conns)
        sent = 0
        sent_bytes = 0
        put_time = 0.0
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
            put_start = time.perf_counter()
            if encoding is None:
                pub.put(bytes(payload))
            else:
                pub.put(bytes(payload), encoding=encoding)
            put_time += time.perf_counter() - put_start
            result.counts[relative] = result.counts.get(relative, 0) + 1
            sent += 1
            sent_bytes += len(payload)
            now = time.monotonic()
            if now - last_progress >= progress_period:
                last_progress = now
                log.info("replay: %d / %d messages, %.1f s of session time", sent, total,
                         (t_ns - first_log) * 1e-9)
        result.duration = time.monotonic() - start_wall
        result.flushed = _flush(sent_bytes, put_time, stop)
        log.info("replay: %d messages in %.2f s (then %.2f s for the last of them to leave)", sent,
                 result.duration, result.flushed)
        return result
    finally:
        zio.close_quietly(*publishers.values())
        if wire is not None:
            wire.close()
        try:
            reader.close()
        except Exception:  # noqa: BLE001
            pass


FLUSH_BYTES = 4 << 20  # bytes that can sit in Zenoh's transmit queues and the socket buffers
FLUSH_MIN = 0.25  # s
FLUSH_MAX = 15.0  # s


def _flush(sent_bytes: int, put_time: float, stop: threading.Event) -> float:
    """Wait until what was put last has left, before the publishers and the session close.

    Zenoh has no flush: closing a session drops what its transmit queues
    still hold. A reliable, blocking publisher's ``put`` waits while the
    queues are full (in bursts, a batch at a time), so the bytes put per
    second spent inside ``put`` over the whole replay is the rate at which the
    queues drain (the slowest subscriber's pace); waiting for ``FLUSH_BYTES``
    at that rate (at least ``FLUSH_MIN``, at most ``FLUSH_MAX``) lets the tail
    out. Puts that never waited (a paced replay, fast subscribers) give a
    high rate, hence the short minimum. Returns the seconds waited.
    """
    if sent_bytes == 0:
        return 0.0
    rate = sent_bytes / put_time if put_time > 0 else math.inf  # bytes per second of put
    wait = FLUSH_BYTES / rate
    wait = min(FLUSH_MAX, max(FLUSH_MIN, wait))
    start = time.monotonic()
    stop.wait(wait)
    return time.monotonic() - start


def _matching(publisher: Any) -> bool:
    if isinstance(publisher, rosw.Outlet):
        return publisher.matching
    return bool(publisher.matching_status.matching)


def _wait_matching(publishers: Iterable[Any], timeout: float, stop: threading.Event) -> bool:
    publishers = list(publishers)
    deadline = time.monotonic() + timeout
    while True:
        if all(_matching(p) for p in publishers):
            return True
        if time.monotonic() >= deadline or stop.wait(0.01):
            return False


def add_arguments(parser: argparse.ArgumentParser) -> None:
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


def main(args: argparse.Namespace) -> int:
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
                        include_outputs=args.include_outputs, wait_subscribers=args.wait_subscribers, stop=stop,
                        ros=config.ros)
    finally:
        zio.close_quietly(zsession)
    for name, n in sorted(result.counts.items()):
        print(f"{keys.key(name) if config.ros.profile == rosw.SLAMCAL else name}: {n}")
    print(f"total: {sum(result.counts.values())} messages in {result.duration:.2f} s "
          f"(flushed in {result.flushed:.2f} s)")
    return 0


__all__ = ["ReplayResult", "add_arguments", "main", "replay"]
