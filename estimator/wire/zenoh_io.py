"""Zenoh at slamcal's edge: sessions, the contract's keys, encodings, latched values.

Keys (the interface reference, docs/interface.md) live under a prefix,
``slamcal`` by default:

=========================  =====  ==============================================
key                        dir    type
=========================  =====  ==============================================
``<prefix>/device/pose``   in     geometry_msgs/msg/PoseStamped
``<prefix>/joint_states``  in     sensor_msgs/msg/JointState
``<prefix>/odom``          in     nav_msgs/msg/Odometry
``<prefix>/floor``         in     shape_msgs/msg/Plane
``<prefix>/footprint/pose`` out   geometry_msgs/msg/PoseWithCovarianceStamped
``<prefix>/calibration``   out    geometry_msgs/msg/PoseWithCovarianceStamped
``<prefix>/status``        out    JSON (application/json)
``<prefix>/initialpose``   in     geometry_msgs/msg/PoseWithCovarianceStamped
``<prefix>/tf``            out    tf2_msgs/msg/TFMessage
``<prefix>/pose``          out    geometry_msgs/msg/PoseWithCovarianceStamped
=========================  =====  ==============================================

Payloads are CDR bytes with the encoding ``application/cdr;<ros type>``.
Session files name the same streams by topic: the config's ``topics`` map to
the input keys (``topics.device_pose`` -> ``<prefix>/device/pose``, ...), the
outputs are ``/footprint/pose``, ``/calibration`` and ``/status``, and any
other topic ``/a/b`` is the key ``<prefix>/a/b``.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh
import zenoh.ext

from estimator.config import TopicsConfig, ZenohConfig
from estimator.errors import ConfigError
from estimator.io import messages as msgs

log = logging.getLogger(__name__)

# Keys relative to the prefix.
DEVICE_POSE = "device/pose"
JOINT_STATES = "joint_states"
ODOM = "odom"
FLOOR = "floor"
FOOTPRINT_POSE = "footprint/pose"
CALIBRATION = "calibration"
STATUS = "status"
MOUNT_POSE = "mount/pose"  # not a daemon input; replay/record carry it like any other stream
# The navigation streams.
INITIALPOSE = "initialpose"  # in: PoseWithCovarianceStamped in map (RViz's "2D Pose Estimate")
DEVICE_POINTS = "device/points"  # in: PointCloud2 in the device's map
TF = "tf"  # out: TFMessage, map -> odom
POSE = "pose"  # out: PoseWithCovarianceStamped, the planar footprint in map
MAP = "map"  # out: OccupancyGrid in map

INPUT_KEYS = (DEVICE_POSE, JOINT_STATES, ODOM, FLOOR)
NAV_INPUT_KEYS = (INITIALPOSE,)  # the daemon's inputs when it runs a navigation map (wire.run does)
OUTPUT_KEYS = (FOOTPRINT_POSE, CALIBRATION, STATUS, TF, POSE)

#: The ROS type of each contract key (``None``: JSON, not CDR).
KEY_TYPES: dict[str, str | None] = {
    DEVICE_POSE: msgs.POSE_STAMPED,
    JOINT_STATES: msgs.JOINT_STATE,
    ODOM: msgs.ODOMETRY,
    FLOOR: msgs.PLANE,
    MOUNT_POSE: msgs.POSE_STAMPED,
    FOOTPRINT_POSE: msgs.POSE_WITH_COVARIANCE,
    CALIBRATION: msgs.POSE_WITH_COVARIANCE,
    STATUS: None,
    INITIALPOSE: msgs.POSE_WITH_COVARIANCE,
    TF: msgs.TF_MESSAGE,
    POSE: msgs.POSE_WITH_COVARIANCE,
}

# TopicsConfig field -> key relative to the prefix.
_TOPIC_FIELDS = {
    "device_pose": DEVICE_POSE,
    "joint_states": JOINT_STATES,
    "odom": ODOM,
    "floor": FLOOR,
    "mount_pose": MOUNT_POSE,
}

CDR = "application/cdr"
JSON_ENCODING = zenoh.Encoding.APPLICATION_JSON

_log_initialised = False


def check_prefix(prefix: str, what: str = "daemon.prefix") -> str:
    """The prefix, checked to be a plain Zenoh key (no wildcards).

    Raises:
        ConfigError: empty, a leading/trailing '/', an empty chunk, a wildcard
            or a character Zenoh reserves.
    """
    if not isinstance(prefix, str) or not prefix:
        raise ConfigError(f"{what}: the Zenoh key prefix must not be empty")
    problem = None
    if prefix.startswith("/") or prefix.endswith("/"):
        problem = "no leading or trailing '/' allowed"
    elif "//" in prefix:
        problem = "empty chunk ('//')"
    elif any(c in prefix for c in "*$#?"):
        problem = "wildcards and the characters * $ # ? are not allowed"
    elif any(chunk.startswith("@") for chunk in prefix.split("/")):
        problem = "a chunk may not start with '@' (Zenoh reserves it)"
    elif any(c.isspace() for c in prefix):
        problem = "white space is not allowed"
    if problem is None:
        try:
            zenoh.KeyExpr(prefix)
        except zenoh.ZError as exc:
            problem = " ".join(str(exc).split())[:120]
    if problem:
        raise ConfigError(f"{what}: {prefix!r} is not a valid Zenoh key prefix: {problem}")
    return prefix


@dataclass(frozen=True)
class Keys:
    """The contract's keys under one prefix."""

    prefix: str = "slamcal"

    def __post_init__(self) -> None:
        check_prefix(self.prefix, "prefix")

    def key(self, relative: str) -> str:
        """``<prefix>/<relative>``."""
        return f"{self.prefix}/{relative.strip('/')}"

    def relative(self, key: str) -> str | None:
        """The key relative to the prefix, or None when it is not under it."""
        head = self.prefix + "/"
        return key[len(head):] if key.startswith(head) else None

    @property
    def all(self) -> str:
        """``<prefix>/**``: everything under the prefix."""
        return f"{self.prefix}/**"

    @property
    def device_pose(self) -> str:
        return self.key(DEVICE_POSE)

    @property
    def joint_states(self) -> str:
        return self.key(JOINT_STATES)

    @property
    def odom(self) -> str:
        return self.key(ODOM)

    @property
    def floor(self) -> str:
        return self.key(FLOOR)

    @property
    def footprint_pose(self) -> str:
        return self.key(FOOTPRINT_POSE)

    @property
    def calibration(self) -> str:
        return self.key(CALIBRATION)

    @property
    def status(self) -> str:
        return self.key(STATUS)

    @property
    def initialpose(self) -> str:
        return self.key(INITIALPOSE)

    @property
    def tf(self) -> str:
        return self.key(TF)

    @property
    def pose(self) -> str:
        return self.key(POSE)


def topic_to_relative(topic: str, topics: TopicsConfig | None = None) -> str:
    """The key (relative to the prefix) that carries a session topic.

    The config's ``topics`` name the inputs; any other topic ``/a/b`` is ``a/b``.
    """
    topics = topics or TopicsConfig()
    for name, relative in _TOPIC_FIELDS.items():
        if topic == getattr(topics, name):
            return relative
    relative = topic.strip("/")
    if not relative:
        raise ConfigError(f"topic {topic!r}: no Zenoh key for an empty topic name")
    return relative


def relative_to_topic(relative: str, topics: TopicsConfig | None = None) -> str:
    """The session topic of a key relative to the prefix (inverse of ``topic_to_relative``)."""
    topics = topics or TopicsConfig()
    for name, rel in _TOPIC_FIELDS.items():
        if relative == rel:
            return getattr(topics, name)
    return "/" + relative.strip("/")


def cdr_encoding(typename: str) -> zenoh.Encoding:
    """``application/cdr;<ros type>``."""
    return zenoh.Encoding.APPLICATION_CDR.with_schema(typename)


def type_from_encoding(encoding: zenoh.Encoding | str) -> str | None:
    """The ROS type named by ``application/cdr;<type>``, else None."""
    text = str(encoding)
    head, sep, schema = text.partition(";")
    if head.strip() == CDR and sep and schema.strip():
        return schema.strip()
    return None


def is_cdr(encoding: zenoh.Encoding | str) -> bool:
    """True for ``application/cdr`` with or without a schema."""
    return str(encoding).partition(";")[0].strip() == CDR


def zenoh_config(
    config: ZenohConfig | None = None,
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
) -> zenoh.Config:
    """A zenoh.Config from the config's ``zenoh`` section plus CLI endpoints.

    With ``zenoh.config_file`` the Zenoh JSON5 file is loaded first (TLS,
    authentication, access control, anything Zenoh takes); the section goes
    on top: its endpoints and the CLI's are added to the file's, its ``mode``
    and ``multicast_scouting`` replace the file's only when they differ from
    slamcal's defaults (``client``; ``false``), so a file that sets them
    keeps them. Timestamping is on: the late-joiner publishers need it.

    Raises:
        ConfigError: an unknown mode, a malformed endpoint, or a config file
            that is missing or that Zenoh refuses (naming the file and the
            key; never quoting the file, which may hold a password).
    """
    config = config or ZenohConfig()
    if config.mode not in ("peer", "client"):
        raise ConfigError(f"zenoh.mode: expected 'peer' or 'client', got {config.mode!r}")
    for ep in [*config.connect, *connect, *config.listen, *listen]:
        if not isinstance(ep, str) or "/" not in ep:
            raise ConfigError(f"zenoh endpoint {ep!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if config.config_file is None:
        conf = zenoh.Config()
        mode = config.mode
        file_connect: list[str] = []
        file_listen: list[str] = []
        settings = {"mode": config.mode, "scouting/multicast/enabled": bool(config.multicast_scouting)}
    else:
        conf = load_config_file(config.config_file)
        mode = str(json.loads(conf.get_json("mode"))) if config.mode == "peer" else config.mode
        file_connect = _file_endpoints(conf, "connect/endpoints", mode)
        file_listen = _file_endpoints(conf, "listen/endpoints", mode)
        settings = {}
        if config.mode != "peer":
            settings["mode"] = config.mode
        if not config.multicast_scouting:
            settings["scouting/multicast/enabled"] = False
    connect_eps = list(dict.fromkeys([*file_connect, *config.connect, *connect]))
    listen_eps = list(dict.fromkeys([*file_listen, *config.listen, *listen]))
    if config.config_file is None or connect_eps != file_connect:
        settings["connect/endpoints"] = connect_eps
    if config.config_file is None or listen_eps != file_listen:
        settings["listen/endpoints"] = listen_eps
    settings["timestamping/enabled"] = True
    try:
        for key, value in settings.items():
            conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        where = f"zenoh config {config.config_file}" if config.config_file else "zenoh config"
        raise ConfigError(f"{where}: {' '.join(str(exc).split())[:200]}") from None
    return conf


def _file_endpoints(conf: zenoh.Config, key: str, mode: str) -> list[str]:
    """A config file's endpoints (a list, or the list of ``mode`` in a per-mode mapping)."""
    value = json.loads(conf.get_json(key))
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(v) for v in value] if isinstance(value, list) else []


def load_config_file(path: str | Path) -> zenoh.Config:
    """A Zenoh JSON5 config file, read by Zenoh.

    Raises:
        ConfigError: the file is missing, or Zenoh refuses it: one line naming
            the file, the key (found from the position Zenoh reports) and what
            is wrong, without quoting the file's text or values (it may hold a
            password).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"zenoh config {path}: file not found")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config {path}: {_config_file_problem(path, str(exc))}") from None


_MSG = re.compile(r'msg: "((?:[^"\\]|\\.)*)"')
_LOCATION = re.compile(r"line: (\d+), column: (\d+)")
_SYNTAX_AT = re.compile(r"-->\s*(\d+):(\d+)")
_SYNTAX_WHAT = re.compile(r"^\s*=\s*(.+?)\s*(?: at \S+:\d+\.?)?$", re.MULTILINE)
_VALUE = re.compile(r'(invalid (?:type|value|length): [a-z0-9 ]+?) (?:"(?:[^"\\]|\\.)*"|`[^`]*`|[^,\s]+)(?=,|$)')
_VARIANT = re.compile(r"unknown variant `[^`]*`")


def _config_file_problem(path: Path, error: str) -> str:
    """What Zenoh found wrong in a config file, as ``key <k> (line L, column C): <what>``, values left out."""
    line = column = None
    m = _MSG.search(error)
    if m:
        what = m.group(1).replace('\\"', '"')
        at = _LOCATION.search(error)
        if at:
            line, column = int(at.group(1)), int(at.group(2))
    elif _SYNTAX_AT.search(error):
        at = _SYNTAX_AT.search(error)
        assert at is not None
        line, column = int(at.group(1)), int(at.group(2))
        said = _SYNTAX_WHAT.findall(error)
        what = f"not valid JSON5 ({said[-1]})" if said else "not valid JSON5"
    else:  # no position (an I/O error): the first line, which quotes nothing of the file
        what = error.splitlines()[0].split(" at /")[0] if error else "refused"
    what = _VARIANT.sub("unknown variant", _VALUE.sub(r"\1", what))
    if line is None:
        return what[:300]
    try:
        key = config_key_at(path.read_text(errors="replace"), line, column or 1)
    except OSError:
        key = None
    place = f"line {line}, column {column}"
    return (f"key {key} ({place}): {what}" if key else f"{place}: {what}")[:300]


def config_key_at(text: str, line: int, column: int) -> str | None:
    """The key path (``a/b/c``) of the JSON5 value or key at a 1-based line and column, or None.

    A small scan of JSON5's structure (objects, arrays, quoted and bare keys,
    strings, comments), enough to name the key Zenoh complains about.
    """
    lines = text.split("\n")
    if not 1 <= line <= len(lines):
        return None
    stop = sum(len(x) + 1 for x in lines[: line - 1]) + max(column - 1, 0)
    stack: list[list[str | None]] = []  # per open object: [its current key]; per array: [None]
    arrays: list[bool] = []
    i, n = 0, len(text)
    last_token: str | None = None
    while i < n:
        c = text[i]
        if c in " \t\r\n,":
            i += 1
            continue
        if text.startswith("//", i):
            i = text.find("\n", i)
            i = n if i < 0 else i
            continue
        if text.startswith("/*", i):
            i = text.find("*/", i + 2)
            i = n if i < 0 else i + 2
            continue
        start = i
        if c in "{[":
            stack.append([None])
            arrays.append(c == "[")
            i += 1
        elif c in "}]":
            if stack:
                stack.pop()
                arrays.pop()
            i += 1
        elif c == ":":
            if stack and not arrays[-1] and last_token is not None:
                stack[-1][0] = last_token
            i += 1
        elif c in "\"'":
            j = i + 1
            while j < n and text[j] != c:
                j += 2 if text[j] == "\\" else 1
            last_token = text[i + 1:j]
            i = j + 1
        else:
            j = i
            while j < n and text[j] not in " \t\r\n,:{}[]\"'/":
                j += 1
            last_token = text[i:j] if j > i else None
            i = max(j, i + 1)
        if start >= stop:
            # The error is at this token: a key (followed by ':') names itself.
            rest = text[i:].lstrip()
            keys = [k for frame, arr in zip(stack, arrays) if not arr for k in frame if k]
            if c not in "{}[]:" and rest.startswith(":") and (not stack or not arrays[-1]):
                keys = [k for frame, arr in zip(stack[:-1], arrays[:-1]) if not arr for k in frame if k]
                keys.append(last_token or "")
            return "/".join(keys) or None
    keys = [k for frame, arr in zip(stack, arrays) if not arr for k in frame if k]
    return "/".join(keys) or None


def open_session(
    config: ZenohConfig | None = None,
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
) -> zenoh.Session:
    """Open a Zenoh session (a peer by default) with the given endpoints.

    Raises:
        ConfigError: a malformed endpoint, a port already taken, an unknown mode.
    """
    global _log_initialised
    if not _log_initialised:
        # Zenoh's own (Rust) log goes to stderr only when RUST_LOG asks for it.
        try:
            zenoh.try_init_log_from_env()
        except Exception:  # noqa: BLE001 - logging setup is best effort
            pass
        _log_initialised = True
    conf = zenoh_config(config, connect, listen)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        eps = ", ".join([*(config.connect if config else ()), *connect, *(config.listen if config else ()), *listen])
        detail = " ".join(str(exc).split())[:200]
        raise ConfigError(f"cannot open a Zenoh session ({eps or 'no endpoints'}): {detail}") from None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that nothing listens on now (for a loopback endpoint ``tcp/<host>:<port>``)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def close_quietly(*entities: object) -> None:
    """Undeclare subscribers/publishers/queryables and close sessions; never raises."""
    for entity in entities:
        if entity is None:
            continue
        try:
            if isinstance(entity, zenoh.Session):
                entity.close()
            else:
                entity.undeclare()  # type: ignore[attr-defined]
        except Exception as exc:  # noqa: BLE001 - shutdown must go on
            log.debug("closing %r: %s", entity, exc)


class LatchedPublisher:
    """A publisher whose last value late joiners get too.

    Two ways in: a ``zenoh.ext`` advanced subscriber with history gets it from
    the advanced publisher's cache; anyone else can ``session.get(key)``, which
    a queryable on the key answers with the last value.

    Args:
        session: an open session (with timestamping on, as ``open_session`` sets).
        key: the full key.
        encoding: the payloads' encoding.
        heartbeat: seconds between sporadic heartbeats (the last sequence number,
            sent when it changed) so that advanced subscribers with recovery
            notice a lost last sample; None: none.
    """

    def __init__(self, session: zenoh.Session, key: str, encoding: zenoh.Encoding,
                 heartbeat: float | None = None) -> None:
        self.key = key
        self.encoding = encoding
        self._lock = threading.Lock()
        self._last: bytes | None = None
        self._last_attachment: bytes | None = None
        miss = None if heartbeat is None else zenoh.ext.MissDetectionConfig(sporadic_heartbeat=heartbeat)
        self._publisher = zenoh.ext.declare_advanced_publisher(
            session, key, encoding=encoding, cache=zenoh.ext.CacheConfig(1), publisher_detection=True,
            sample_miss_detection=miss,
        )
        self._queryable = session.declare_queryable(key, self._on_query, complete=True)

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            last, attachment = self._last, self._last_attachment
        if last is not None:
            try:
                query.reply(self.key, last, encoding=self.encoding, attachment=attachment)
            except zenoh.ZError as exc:
                log.debug("reply on %s: %s", self.key, exc)

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish a value (with an optional attachment) and keep both for late joiners."""
        with self._lock:
            self._last = bytes(payload)
            self._last_attachment = None if attachment is None else bytes(attachment)
        self._publisher.put(payload, attachment=attachment)

    @property
    def last(self) -> bytes | None:
        """The last value published, if any."""
        with self._lock:
            return self._last

    def undeclare(self) -> None:
        """Stop publishing and answering queries."""
        close_quietly(self._queryable, self._publisher)
