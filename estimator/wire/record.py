"""``slamcal record``: everything under ``<prefix>/**`` to a rosbag2 MCAP session.

Each key becomes a topic: ``/`` + the key relative to the prefix, the config's
topic names for the inputs. CDR samples are written as they came (their type
from the encoding, or the key's); JSON and text (the status) as
``std_msgs/msg/String``. The session is written in splits
(``io.bags.SplitBagWriter``): finished storage files ``<name>_<i>.mcap`` are
listed in ``metadata.yaml`` (rewritten atomically after each split), the open
one lives in ``<out>/.partial/``. A recording killed with SIGKILL is
therefore a readable session up to its last finished split; rosbags' MCAP
reader needs the file's footer (it can scan a file without a summary, not one
without a footer), so the open split itself is lost.

Under the ``bridge`` and ``rmw_zenoh`` profiles (``ros.profile``) it records
every topic instead: under ``ros.namespace`` (bridge keys) or in
``ros.domain_id`` (rmw_zenoh data keys, the type read from the key, so the
robot's own ROS 2 traffic is recorded as it is published); slamcal's streams
are written under the session's topic names (``topics.*``, ``/footprint/pose``,
...), any other topic under its ROS name (``wire.ros``).
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from estimator.config import RosConfig, TopicsConfig
from estimator.errors import ConfigError, SessionError
from estimator.io import messages as msgs
from estimator.io.bags import SplitBagWriter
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

STRING = msgs.STRING  # the ROS type JSON and text samples are written as


@dataclass
class RecordResult:
    """What a recording wrote."""

    path: Path
    counts: dict[str, int] = field(default_factory=dict)  # relative key (ROS profiles: topic) -> messages written
    skipped: dict[str, int] = field(default_factory=dict)  # relative key (ROS profiles: topic) -> not storable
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
        ros: the ``ros`` config section: its profile names the keys (default: the slamcal profile).
    """

    def __init__(self, zsession: zenoh.Session, out: str | Path, keys: zio.Keys,
                 topics: TopicsConfig | None = None, split_every: float = 5.0, ros: RosConfig | None = None) -> None:
        self.zsession = zsession
        self.keys = keys
        self.topics = topics or TopicsConfig()
        self.profile = rosw.Profile(keys, ros, topics=self.topics)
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
        self._subscriber = self.zsession.declare_subscriber(self.profile.everything, self._on_sample)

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
        if self.profile.ros_profile:
            self._write_topic(key, payload, encoding, t_ns)
            return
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

    def _write_topic(self, key: str, payload: bytes, encoding: str, t_ns: int) -> None:
        """A sample on a ROS profile's key: its ROS type from the key (rmw_zenoh), the encoding or the stream."""
        topic, msgtype = self.profile.describe(key, encoding)
        if msgtype is None or msgtype not in msgs.TYPESTORE.types:
            self.skipped[topic] += 1
            if self.skipped[topic] == 1:
                log.warning("record: %s: no ROS type known for it (encoding %r); not written", key, encoding)
            return
        self.writer.write(topic, msgtype, t_ns, payload)
        self.counts[topic] += 1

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
    ros: RosConfig | None = None,
) -> RecordResult:
    """Record ``<prefix>/**`` (or a ROS profile's topics) to a rosbag2 MCAP session until ``stop`` or ``duration``.

    Args:
        zsession: an open Zenoh session (not closed here).
        out: the session folder to create.
        keys: the prefix (``<prefix>/**`` is recorded, under the slamcal profile).
        topics: the config's topic names (the inputs are written under them); None: the defaults.
        duration: seconds to record; None = until ``stop`` is set.
        stop: set it to end the recording (None: only ``duration`` ends it).
        split_every: seconds per storage file (see ``io.bags.SplitBagWriter``).
        ready: set once subscribed.
        ros: the ``ros`` config section (its profile names the keys).
    """
    stop = stop or threading.Event()
    recorder = Recorder(zsession, out, keys, topics, split_every, ros)
    recorder.start()
    if ready is not None:
        ready.set()
    try:
        stop.wait(duration)
    finally:
        result = recorder.stop()
    log.info("record: %d messages to %s", sum(result.counts.values()), result.path)
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal record``."""
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="the session folder to write")
    add_common_arguments(parser)
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: until SIGINT / SIGTERM)")
    parser.add_argument("--split", type=float, default=5.0, metavar="S",
                        help="seconds per storage file; a killed recording keeps all closed files (default 5)")


def main(args: argparse.Namespace) -> int:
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
                        split_every=args.split, ros=config.ros)
    finally:
        zio.close_quietly(zsession)
    named = keys.key if config.ros.profile == rosw.SLAMCAL else str
    for name, n in sorted(result.counts.items()):
        print(f"{named(name)}: {n}")
    for name, n in sorted(result.skipped.items()):
        print(f"{named(name)}: {n} not written (no ROS type)")
    print(f"total: {sum(result.counts.values())} messages in {result.path}")
    return 0


__all__ = ["STRING", "RecordResult", "Recorder", "add_arguments", "main", "record"]
