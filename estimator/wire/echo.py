"""``slamcal echo``: decoded messages on a Zenoh key, one per line.

Each message is a YAML flow mapping on one line (stamp, frame, pose, ...);
JSON (the status) and text as they are. The last value of a latched key (the
calibration) comes at once. Under the ``bridge`` and ``rmw_zenoh`` profiles
(``ros.profile``) KEY names a ROS topic instead: one of slamcal's streams
(``footprint/pose``, ``status``: its ``ros.topics`` name), an absolute topic
(``/tf``), or a topic under ``ros.namespace`` (``tf``, ``'**'``); under
rmw_zenoh the type comes from each sample's key.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import zenoh
import zenoh.ext

from estimator.config import RosConfig
from estimator.errors import ConfigError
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
from estimator.wire.record import STRING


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
    if typename == msgs.TF_MESSAGE:
        parts = []
        for x in m.transforms:
            tr, rot = x.transform.translation, x.transform.rotation
            parts.append(f"{{stamp: {_stamp(x.header.stamp)}, frame: {json.dumps(x.header.frame_id)}, "
                         f"child: {json.dumps(x.child_frame_id)}, translation: {_vec([tr.x, tr.y, tr.z])}, "
                         f"quat_xyzw: {_vec([rot.x, rot.y, rot.z, rot.w])}}}")
        return f"{{transforms: [{', '.join(parts)}]}}"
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
    ros: RosConfig | None = None,
) -> int:
    """Hand one formatted line per message on ``key`` to ``sink``; the number of messages.

    The last value of a latched key (the calibration) comes at once (an
    advanced subscriber with history).

    Args:
        zsession: an open Zenoh session to subscribe on (not closed here).
        key: relative to the prefix (``footprint/pose``), or a full key under it;
            wildcards allowed (then each line starts with the relative key). Under
            a ROS profile: a stream's name, an absolute ROS topic or one under the
            namespace (wildcards allowed; then each line starts with the topic).
        keys: the prefix ``key`` is relative to.
        sink: called with each formatted line.
        count: stop after this many messages (0: no limit).
        timeout: stop after this long [s] (None: no limit).
        stop: set it to stop early (None: only ``count`` and ``timeout`` stop).
        ready: set once subscribed.
        ros: the ``ros`` config section (its profile names the keys).
    """
    profile = rosw.Profile(keys, ros)
    if profile.ros_profile:
        stream = key.strip("/")
        if stream in rosw.STREAMS and not key.startswith("/"):
            topic = profile.topic(stream)
        else:
            topic = key if key.startswith("/") else rosw.fully_qualified(profile.namespace, key)
        full = profile.topic_pattern(topic)
    else:
        key = key.strip("/")
        full = key if key == keys.prefix or key.startswith(keys.prefix + "/") else keys.key(key)
    try:
        zenoh.KeyExpr(full)
    except zenoh.ZError as exc:
        detail = " ".join(str(exc).split())[:100]
        raise ConfigError(f"key {full!r}: not a valid Zenoh key expression: {detail}") from None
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
            name, typename = profile.received(got_key, encoding)
            if not profile.ros_profile:
                name = keys.relative(got_key) or got_key
            line = format_message(typename, payload, encoding)
            sink(f"{name}: {line}" if wildcard else line)
            n += 1
    finally:
        zio.close_quietly(sub)
    return n


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal echo``."""
    parser.add_argument("key", help="key relative to the prefix, e.g. footprint/pose, status, '**'; under a ROS "
                                    "profile a stream (footprint/pose), a ROS topic (/tf) or one under the namespace")
    add_common_arguments(parser)
    parser.add_argument("--count", type=int, default=0, metavar="N", help="stop after N messages")
    parser.add_argument("--timeout", type=float, default=None, metavar="S", help="stop after S seconds")


def main(args: argparse.Namespace) -> int:
    """``slamcal echo``."""
    config = config_from_args(args)
    keys = keys_from_args(args, config)
    stop = threading.Event()
    install_stop_handlers(stop)
    zsession = open_from_args(args, config)
    try:
        echo(zsession, args.key, keys, lambda line: print(line, flush=True), count=args.count,
             timeout=args.timeout, stop=stop, ros=config.ros)
    finally:
        zio.close_quietly(zsession)
    return 0


__all__ = ["add_arguments", "echo", "format_message", "main"]
