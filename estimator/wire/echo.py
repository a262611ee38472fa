"""``slamcal echo``: decoded messages on a Zenoh key, one per line.

Each message is a YAML flow mapping on one line (stamp, frame, pose, ...);
JSON (the status) and text as they are. The last value of a latched key (the
calibration) comes at once.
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

from estimator.errors import ConfigError
from estimator.io import messages as msgs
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
        zsession: an open Zenoh session to subscribe on (not closed here).
        key: relative to the prefix (``footprint/pose``), or a full key under it;
            wildcards allowed (then each line starts with the relative key).
        keys: the prefix ``key`` is relative to.
        sink: called with each formatted line.
        count: stop after this many messages (0: no limit).
        timeout: stop after this long [s] (None: no limit).
        stop: set it to stop early (None: only ``count`` and ``timeout`` stop).
        ready: set once subscribed.
    """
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal echo``."""
    parser.add_argument("key", help="key relative to the prefix, e.g. footprint/pose, status, '**'")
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
             timeout=args.timeout, stop=stop)
    finally:
        zio.close_quietly(zsession)
    return 0


__all__ = ["add_arguments", "echo", "format_message", "main"]
