"""ROS 2 on Zenoh: the profiles that name each stream's key, and rmw_zenoh's graph tokens and attachments.

``ros.profile`` (``--ros-profile``) chooses how slamcal's streams meet ROS 2:

``slamcal``
    the interface's ``<prefix>/...`` keys (``wire.zenoh_io``); the status is JSON.
``bridge``
    the keys zenoh-bridge-ros2dds makes of ROS topics: the fully qualified
    topic name without its leading ``/`` (``robot1/joint_states``), CDR bytes
    with their 4-byte header; the status as ``std_msgs/msg/String``.
``rmw_zenoh``
    ROS 2's own Zenoh middleware (Jazzy and later): the data key
    ``<domain>/<topic>/<pkg>::msg::dds_::<Name>_/RIHS01_<hash>`` (the hash from
    ``io.rostypes``), a liveliness token for the node (``NN``) and one per
    publisher (``MP``) and subscription (``MS``) so that ``ros2 topic list``
    and ``ros2 node list`` see slamcal, and on every published sample the
    33-byte attachment a ROS subscriber needs (it drops samples without one):
    sequence number (int64 LE, from 1 per publisher), source timestamp
    (int64 LE, ns since the epoch), ``0x10`` and the publisher's GID (the
    XXH3-128 of its token, low 64 bits then high 64, each LE). Transient-local
    streams (``/pose``, ``/map``, ``/slamcal/calibration``) are advanced
    publishers with a cache of one, publisher detection and sporadic
    heartbeats, as rmw_zenoh makes them, so late subscribers get the last
    value. Subscriptions take any domain-local publisher of the topic, check
    the type named in the key, and accept any attachment or none.

Every stream has a ROS topic name (``ros.topics``, under ``ros.namespace``;
the table ``STREAMS`` gives its type, direction and durability). A topic is
always under the namespace: ``/tf`` of a robot in ``robot1`` is
``/robot1/tf``, which is what Nav2 in that namespace listens to when it
remaps ``/tf`` to ``tf``.

Token layout (rmw_zenoh's graph cache parses it; names mangled with ``%``
for ``/``, the root namespace and the default enclave are ``%``):

    @ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>
    @ros2_lv/<domain>/<zid>/<nid>/<eid>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<dds type>/<hash>/<qos>

QoS: ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``,
an empty field meaning rmw_zenoh's default. slamcal writes reliability,
durability, history and depth explicitly (the defaults changed between
rmw_zenoh releases) and leaves the rest empty (infinite, automatic).
"""

from __future__ import annotations

import itertools
import logging
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import xxhash
import zenoh
import zenoh.ext

from estimator.config import BRIDGE, RMW_ZENOH, ROS_PROFILES, SLAMCAL, RosConfig, TopicsConfig
from estimator.errors import ConfigError
from estimator.io import messages as msgs
from estimator.io.rostypes import dds_type_name, ros_type_name, type_hash
from estimator.wire import zenoh_io as zio

log = logging.getLogger(__name__)

PROFILES = ROS_PROFILES
NODE = "slamcal"  # the daemon's ROS node name (in ros.namespace)

# QoS policy values (rmw/types.h).
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
DEPTH = 10  # history depth of slamcal's volatile publishers and subscriptions

ADMIN_SPACE = "@ros2_lv"
HEARTBEAT_PERIOD = 0.5  # s: sporadic heartbeats of the transient-local publishers (lost-sample recovery)
ATTACHMENT_SIZE = 33
_ATTACHMENT_HEAD = struct.Struct("<qqB")  # sequence number, source timestamp, GID length (16, a one-byte varint)


@dataclass(frozen=True)
class Stream:
    """One of slamcal's streams.

    Attributes:
        relative: its key under the prefix in the slamcal profile (``wire.zenoh_io``).
        field: its ``ros.topics`` field.
        typename: its ROS type (the status: JSON in the slamcal profile, ``std_msgs/msg/String`` otherwise).
        output: slamcal publishes it (else subscribes).
        latched: transient local, depth 1: late joiners get the last value.
    """

    relative: str
    field: str
    typename: str
    output: bool
    latched: bool = False


STREAMS: dict[str, Stream] = {s.relative: s for s in (
    Stream(zio.DEVICE_POSE, "device_pose", msgs.POSE_STAMPED, False),
    Stream(zio.JOINT_STATES, "joint_states", msgs.JOINT_STATE, False),
    Stream(zio.ODOM, "odom", msgs.ODOMETRY, False),
    Stream(zio.FLOOR, "floor", msgs.PLANE, False),
    Stream(zio.INITIALPOSE, "initialpose", msgs.POSE_WITH_COVARIANCE, False),
    Stream(zio.DEVICE_POINTS, "device_points", msgs.POINT_CLOUD2, False),
    Stream(zio.FOOTPRINT_POSE, "footprint_pose", msgs.POSE_WITH_COVARIANCE, True),
    Stream(zio.POSE, "pose", msgs.POSE_WITH_COVARIANCE, True, latched=True),
    Stream(zio.TF, "tf", msgs.TF_MESSAGE, True),
    Stream(zio.MAP, "map", msgs.OCCUPANCY_GRID, True, latched=True),
    Stream(zio.CALIBRATION, "calibration", msgs.POSE_WITH_COVARIANCE, True, latched=True),
    Stream(zio.STATUS, "status", msgs.STRING, True),
)}


# --------------------------------------------------------------------------- names, keys, tokens (pure)


def fully_qualified(namespace: str, topic: str) -> str:
    """``/<namespace>/<topic>``: a topic name under a namespace (both with or without their slashes)."""
    parts = [p for p in (namespace.strip("/"), topic.strip("/")) if p]
    return "/" + "/".join(parts)


def mangle(name: str) -> str:
    """A ROS name as one token chunk: every ``/`` becomes ``%``; the root (``/`` or empty) is ``%``."""
    return "%" if not name.strip("/") else name.replace("/", "%")


def qos_string(reliability: int | None = RELIABLE, durability: int | None = VOLATILE,
               history: int | None = KEEP_LAST, depth: int | None = DEPTH) -> str:
    """A token's QoS field; None leaves a field empty (rmw_zenoh's default); deadline, lifespan, liveliness empty."""
    def text(v: int | None) -> str:
        return "" if v is None else str(int(v))

    return f"{text(reliability)}:{text(durability)}:{text(history)},{text(depth)}:,:,:,,"


VOLATILE_QOS = qos_string(RELIABLE, VOLATILE, KEEP_LAST, DEPTH)
LATCHED_QOS = qos_string(RELIABLE, TRANSIENT_LOCAL, KEEP_LAST, 1)


def bridge_key(topic: str) -> str:
    """The key zenoh-bridge-ros2dds gives a fully qualified topic: the name without its leading ``/``."""
    return topic.strip("/")


def data_key(domain_id: int, topic: str, typename: str) -> str:
    """rmw_zenoh's data key of a topic: ``<domain>/<topic>/<dds type>/<RIHS01 hash>``."""
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash(typename)}"


def parse_data_key(key: str) -> tuple[int, str, str | None, str] | None:
    """``(domain, topic, ROS type or None, hash)`` of an rmw_zenoh data key; None when it is not one."""
    parts = str(key).split("/")
    if len(parts) < 4 or not parts[0].isdigit() or "" in parts:
        return None
    return int(parts[0]), "/" + "/".join(parts[1:-2]), ros_type_name(parts[-2]), parts[-1]


def node_token(domain_id: int, zid: str, nid: int, namespace: str, node: str, enclave: str = "/") -> str:
    """The liveliness token of a node (``NN``)."""
    return f"{ADMIN_SPACE}/{int(domain_id)}/{zid}/{nid}/{nid}/NN/{mangle(enclave)}/{mangle(namespace)}/{node}"


def entity_token(kind: str, domain_id: int, zid: str, nid: int, eid: int, namespace: str, node: str, topic: str,
                 typename: str, qos: str, enclave: str = "/") -> str:
    """The liveliness token of a publisher (``MP``) or subscription (``MS``) of a node."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"entity kind {kind!r}: expected MP or MS")
    return (f"{ADMIN_SPACE}/{int(domain_id)}/{zid}/{nid}/{eid}/{kind}/{mangle(enclave)}/{mangle(namespace)}/{node}/"
            f"{mangle(topic)}/{dds_type_name(typename)}/{type_hash(typename)}/{qos}")


def gid(token: str) -> bytes:
    """A publisher's 16-byte GID: XXH3-128 (seed 0) of its token, low 64 bits then high 64, each little endian."""
    return xxhash.xxh3_128_intdigest(token.encode("utf-8")).to_bytes(16, "little")


def attachment(sequence: int, source_timestamp_ns: int, publisher_gid: bytes) -> bytes:
    """The 33-byte attachment rmw_zenoh puts on every sample."""
    if len(publisher_gid) != 16:
        raise ValueError(f"a GID has 16 bytes, got {len(publisher_gid)}")
    return _ATTACHMENT_HEAD.pack(sequence, source_timestamp_ns, 16) + bytes(publisher_gid)


def parse_attachment(raw: bytes | None) -> tuple[int, int, bytes] | None:
    """``(sequence, source timestamp [ns], GID)`` of an rmw_zenoh attachment; None when it is not one."""
    if raw is None or len(raw) != ATTACHMENT_SIZE or raw[16] != 16:
        return None
    sequence, stamp, _ = _ATTACHMENT_HEAD.unpack_from(raw)
    return sequence, stamp, bytes(raw[17:])


# --------------------------------------------------------------------------- runtime: one program's streams

_NODE_IDS = itertools.count(0)  # node and entity ids: unique within this process, so within any of its sessions
_ENTITY_IDS = itertools.count(1)


class Outlet:
    """A publisher of one stream or topic under a profile: ``put(payload, attachment=None)``.

    Under ``rmw_zenoh`` every sample gets the rmw attachment instead of the
    one given (the calibration's timing JSON rides only on slamcal's keys).
    """

    def __init__(self, key: str, inner: Any, token: str | None = None, liveliness: Any = None) -> None:
        self.key = key
        self.token = token
        self.gid = gid(token) if token is not None else None
        self._inner = inner
        self._liveliness = liveliness
        self._sequence = 0
        self._lock = threading.Lock()

    def put(self, payload: bytes, attachment: bytes | None = None, encoding: zenoh.Encoding | None = None) -> None:
        """Publish one sample (from any thread: under rmw_zenoh the sequence numbers leave in order)."""
        if self.gid is None:
            self._put(payload, attachment, encoding)
            return
        with self._lock:
            self._sequence += 1
            self._put(payload, _ATTACHMENT_HEAD.pack(self._sequence, time.time_ns(), 16) + self.gid, encoding)

    def _put(self, payload: bytes, attachment: bytes | None, encoding: zenoh.Encoding | None) -> None:
        if encoding is None:
            self._inner.put(payload, attachment=attachment)
        else:
            self._inner.put(payload, attachment=attachment, encoding=encoding)

    @property
    def encoding(self) -> zenoh.Encoding:
        """The samples' encoding."""
        return self._inner.encoding

    @property
    def sequence(self) -> int:
        """Samples published (the last sequence number)."""
        return self._sequence

    @property
    def matching(self) -> bool:
        """A subscriber is there (always True for a latched publisher: late joiners are served)."""
        status = getattr(self._inner, "matching_status", None)
        return True if status is None else bool(status.matching)

    @property
    def last(self) -> bytes | None:
        """The last value of a latched publisher (None for others, or before any)."""
        return getattr(self._inner, "last", None)

    def undeclare(self) -> None:
        """Stop publishing; the token goes last."""
        zio.close_quietly(self._inner, self._liveliness)


class Profile:
    """The names of slamcal's streams under a profile: topics, keys, and what a received key is.

    Pure (no session): ``Wire`` adds the publishers, subscriptions and tokens.

    Args:
        keys: the prefix (the slamcal profile's keys).
        ros: the ``ros`` config section (profile, namespace, domain, topics).
        profile: overrides ``ros.profile``.
        topics: the session topics of the inputs (``Config.topics``), for record and replay.
    """

    def __init__(self, keys: zio.Keys, ros: RosConfig | None = None, *, profile: str | None = None,
                 topics: TopicsConfig | None = None) -> None:
        self.keys = keys
        self.ros = ros or RosConfig()
        self.profile = profile or self.ros.profile
        if self.profile not in PROFILES:
            raise ConfigError(f"ros.profile: expected one of {', '.join(PROFILES)}, got {self.profile!r}")
        self.topics = topics or TopicsConfig()
        self.domain = int(self.ros.domain_id)
        self.namespace = fully_qualified(self.ros.namespace, "")
        self._encodings: dict[str, str] = {}  # rmw data key -> the encoding its type makes (cache)

    @property
    def ros_profile(self) -> bool:
        """True under ``bridge`` and ``rmw_zenoh`` (CDR status, ROS topic names)."""
        return self.profile != SLAMCAL

    def topic(self, relative: str) -> str:
        """The fully qualified ROS topic of a stream (``ros.topics``, under the namespace)."""
        return fully_qualified(self.namespace, getattr(self.ros.topics, STREAMS[relative].field))

    def name(self, relative: str) -> str:
        """What a stream is called under this profile: its key (slamcal) or its ROS topic."""
        return self.topic(relative) if self.ros_profile else self.keys.key(relative)

    def typename(self, relative: str) -> str | None:
        """A stream's type on this profile (None: the slamcal profile's JSON status)."""
        if relative == zio.STATUS and not self.ros_profile:
            return None
        stream = STREAMS.get(relative)
        return stream.typename if stream is not None else zio.KEY_TYPES.get(relative)

    def key(self, relative: str) -> str:
        """The key a stream is published on under this profile."""
        if self.profile == SLAMCAL:
            return self.keys.key(relative)
        return self.topic_key(self.topic(relative), STREAMS[relative].typename)

    def topic_key(self, topic: str, typename: str) -> str:
        """The key of any ROS topic (fully qualified) of a type under this profile (not the slamcal profile)."""
        if self.profile == BRIDGE:
            return bridge_key(topic)
        return data_key(self.domain, topic, typename)

    def subscription_key(self, relative: str) -> str:
        """The key expression slamcal subscribes to for an input stream.

        rmw_zenoh: any type and hash in the domain (the type is checked from
        each sample's key, so a wrong one is a named rejection, not silence).
        """
        if self.profile == RMW_ZENOH:
            return self.topic_pattern(self.topic(relative))
        return self.key(relative)

    def topic_pattern(self, topic: str) -> str:
        """The key expression of a ROS topic (or a pattern of them, ``*`` and ``**``) of any type."""
        body = topic.strip("/")
        if self.profile == BRIDGE:
            return body or "**"
        if not body:
            return f"{self.domain}/**"
        return f"{self.domain}/{body}" if body.endswith("**") else f"{self.domain}/{body}/*/*"

    @property
    def everything(self) -> str:
        """The key expression of every topic of this profile (record's subscription)."""
        if self.profile == SLAMCAL:
            return self.keys.all
        if self.profile == RMW_ZENOH:
            return f"{self.domain}/**"
        return f"{self.namespace.strip('/')}/**" if self.namespace.strip("/") else "**"

    def encoding_of(self, key: str, encoding: str) -> str:
        """A received sample's encoding, with the ROS type an rmw_zenoh data key names (its samples carry none)."""
        if self.profile != RMW_ZENOH:
            return encoding
        known = self._encodings.get(key)
        if known is None:
            parsed = parse_data_key(key)
            named = (parsed[2] if parsed is not None else None) or (key.split("/")[-2] if "/" in key else key)
            known = f"{zio.CDR};{named}"
            if len(self._encodings) < 1024:
                self._encodings[key] = known
        return known

    def session_topic(self, topic: str) -> str:
        """The session (bag) topic of a ROS topic: the config's names for slamcal's streams, else the topic itself."""
        for relative in STREAMS:
            if self.topic(relative) == topic:
                return zio.relative_to_topic(relative, self.topics)
        return topic

    def ros_topic_of(self, session_topic: str) -> str:
        """The ROS topic a session topic is replayed on: a stream's when it is one, else it under the namespace."""
        relative = zio.topic_to_relative(session_topic, self.topics)
        if relative in STREAMS:
            return self.topic(relative)
        return fully_qualified(self.namespace, session_topic)

    def received(self, key: str, encoding: str) -> tuple[str, str | None]:
        """``(name, ROS type or None)`` of a sample on any key of this profile: its ROS topic, or (slamcal) its key.

        The type: the one an rmw_zenoh key names, else the encoding's, else the stream's.
        """
        if self.profile == SLAMCAL:
            relative = self.keys.relative(key) or key
            typename = zio.type_from_encoding(encoding)
            if typename is None and (zio.is_cdr(encoding) or encoding.startswith("zenoh/bytes")):
                typename = zio.KEY_TYPES.get(relative)
            return key, typename
        if self.profile == RMW_ZENOH:
            parsed = parse_data_key(key)
            if parsed is not None:
                return parsed[1], parsed[2]
            return "/" + key.strip("/"), zio.type_from_encoding(encoding)
        topic = "/" + key.strip("/")
        typename = zio.type_from_encoding(encoding)
        if typename is None:
            for relative, stream in STREAMS.items():
                if self.topic(relative) == topic:
                    typename = stream.typename
        return topic, typename

    def describe(self, key: str, encoding: str) -> tuple[str, str | None]:
        """``(session topic, ROS type or None)`` of a sample received on any key of this profile (record)."""
        name, typename = self.received(key, encoding)
        if self.profile == SLAMCAL:
            return zio.relative_to_topic(self.keys.relative(key) or key, self.topics), typename
        return self.session_topic(name), typename


class Wire(Profile):
    """One program's streams on a Zenoh session under a profile: publishers, subscriptions, rmw_zenoh tokens.

    Args:
        zsession: an open session (timestamping on, as ``zenoh_io.open_session`` sets).
        keys, ros, profile, topics: as for ``Profile``.
        node: the ROS node name under rmw_zenoh (``slamcal``; the tools use their own).
    """

    def __init__(self, zsession: zenoh.Session, keys: zio.Keys, ros: RosConfig | None = None, *,
                 profile: str | None = None, node: str = NODE, topics: TopicsConfig | None = None) -> None:
        super().__init__(keys, ros, profile=profile, topics=topics)
        self.zsession = zsession
        self.node = node
        self._outlets: list[Outlet] = []
        self._subscribers: list[Any] = []
        self._tokens: list[Any] = []
        self.zid = ""
        self.nid = -1
        self.node_token: str | None = None
        if self.profile == RMW_ZENOH:
            self.zid = str(zsession.info.zid())
            self.nid = next(_NODE_IDS)
            self.node_token = node_token(self.domain, self.zid, self.nid, self.namespace, node)
            self._tokens.append(zsession.liveliness().declare_token(self.node_token))

    # ---- publishers and subscribers

    def publisher(self, relative: str, *, express: bool = False) -> Outlet:
        """A publisher of one of slamcal's output streams (latched when the stream is)."""
        stream = STREAMS[relative]
        typename = self.typename(relative)
        if self.profile == SLAMCAL:
            return self._declare(self.keys.key(relative), typename, stream.latched, express, None)
        return self.topic_publisher(self.topic(relative), stream.typename, latched=stream.latched, express=express)

    def topic_publisher(self, topic: str, typename: str, *, latched: bool = False, express: bool = False) -> Outlet:
        """A publisher of any fully qualified ROS topic (bridge and rmw_zenoh profiles)."""
        key = self.topic_key(topic, typename)
        token = None
        if self.profile == RMW_ZENOH:
            token = entity_token("MP", self.domain, self.zid, self.nid, next(_ENTITY_IDS), self.namespace,
                                 self.node, topic, typename, LATCHED_QOS if latched else VOLATILE_QOS)
        return self._declare(key, typename, latched, express, token)

    def _declare(self, key: str, typename: str | None, latched: bool, express: bool, token: str | None) -> Outlet:
        encoding = zio.JSON_ENCODING if typename is None else zio.cdr_encoding(typename)
        inner: Any
        if latched:
            inner = zio.LatchedPublisher(self.zsession, key, encoding,
                                         heartbeat=HEARTBEAT_PERIOD if token is not None else None)
        else:
            inner = self.zsession.declare_publisher(key, encoding=encoding, express=express,
                                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                                    reliability=zenoh.Reliability.RELIABLE)
        liveliness = None if token is None else self.zsession.liveliness().declare_token(token)
        outlet = Outlet(key, inner, token, liveliness)
        self._outlets.append(outlet)
        return outlet

    def subscriber(self, relative: str, callback: Callable[[str, bytes], None]) -> Any:
        """Subscribe to an input stream; ``callback(encoding, payload)`` on Zenoh's threads.

        The encoding names the ROS type: the sample's own, or under rmw_zenoh
        the one its key names. Attachments are not looked at.
        """
        key = self.subscription_key(relative)
        if self.profile == RMW_ZENOH:
            def on_sample(sample: zenoh.Sample) -> None:
                callback(self.encoding_of(str(sample.key_expr), str(sample.encoding)), sample.payload.to_bytes())
        else:
            def on_sample(sample: zenoh.Sample) -> None:
                callback(str(sample.encoding), sample.payload.to_bytes())
        subscriber = self.zsession.declare_subscriber(key, on_sample)
        self._subscribers.append(subscriber)
        if self.profile == RMW_ZENOH:
            stream = STREAMS[relative]
            token = entity_token("MS", self.domain, self.zid, self.nid, next(_ENTITY_IDS), self.namespace,
                                 self.node, self.topic(relative), stream.typename, VOLATILE_QOS)
            self._tokens.append(self.zsession.liveliness().declare_token(token))
        return subscriber

    def encode_status(self, text: str) -> bytes:
        """The status payload: JSON text (slamcal profile) or a ``std_msgs/msg/String`` holding it (ROS profiles)."""
        return msgs.encode_string(text) if self.ros_profile else text.encode("utf-8")

    def close_inputs(self) -> None:
        """Undeclare the subscribers (first thing at shutdown)."""
        zio.close_quietly(*self._subscribers)
        self._subscribers = []

    def close(self) -> None:
        """Undeclare everything: subscribers, publishers, then the tokens (the node's last)."""
        self.close_inputs()
        zio.close_quietly(*self._outlets)
        self._outlets = []
        zio.close_quietly(*reversed(self._tokens))
        self._tokens = []


__all__ = [
    "ATTACHMENT_SIZE", "LATCHED_QOS", "NODE", "PROFILES", "STREAMS", "VOLATILE_QOS", "Outlet", "Profile", "Stream",
    "Wire",
    "attachment", "bridge_key", "data_key", "entity_token", "fully_qualified", "gid", "mangle", "node_token",
    "parse_attachment", "parse_data_key", "qos_string",
]
