"""A ROS 2 node as rmw_zenoh makes one, and a robot behind zenoh-bridge-ros2dds, from the wire facts alone.

Written from rmw_zenoh's documented wire format (its design document and
sources, summarised with captured samples in the project's wire notes), NOT
from slamcal's code: this module imports nothing of ``estimator`` (a test
checks), so a test that passes against it tells that slamcal speaks
rmw_zenoh's protocol, not merely its own. It uses Zenoh, rosbags (CDR), xxhash
(GIDs) and the literal type hashes rosidl gives for the Jazzy definitions.

- ``open_router(port)``: a Zenoh session in router mode, as ``rmw_zenohd``.
- ``RosNode``: a node's liveliness token, publishers (``MP`` token, exact data
  key, the 33-byte attachment on every sample) and subscriptions (``MS``
  token; an advanced subscriber with history for transient-local topics).
- ``Graph``: the ROS graph as the tokens say (what ``ros2 topic list -t`` and
  ``ros2 node list`` show), parsed as rmw_zenoh's graph cache parses them.
- ``BridgeRobot``: the keys zenoh-bridge-ros2dds gives ROS topics
  (``<namespace>/<topic>``), CDR with its header, no attachment.
"""

from __future__ import annotations

import itertools
import json
import queue
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import xxhash
import zenoh
import zenoh.ext

# rosidl's RIHS01 hashes of the Jazzy definitions (REP-2016).
TYPE_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/PoseWithCovarianceStamped":
        "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "shape_msgs/msg/Plane": "RIHS01_dfbfe8314689c850615d4a727af017e9aa86c10e369a606c8c851ef8f16c58c8",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
}
NO_SCOUTING = {"scouting/multicast/enabled": False, "timestamping/enabled": True}


def dds(typename: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_``."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangled(name: str) -> str:
    """``/a/b`` -> ``%a%b``; the root -> ``%``."""
    return name.replace("/", "%") if name.strip("/") else "%"


def data_key(domain: int, topic: str, typename: str) -> str:
    """``<domain>/<topic without its leading />/<dds type>/<hash>``."""
    return f"{domain}/{topic.strip('/')}/{dds(typename)}/{TYPE_HASHES[typename]}"


def session(mode: str, listen: list[str] = (), connect: list[str] = ()) -> zenoh.Session:  # type: ignore[assignment]
    """A Zenoh session on loopback, no multicast scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for key, value in NO_SCOUTING.items():
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


def open_router(port: int) -> zenoh.Session:
    """A router on 127.0.0.1:``port`` (what ``ros2 run rmw_zenoh_cpp rmw_zenohd`` runs)."""
    return session("router", listen=[f"tcp/127.0.0.1:{port}"])


@dataclass(frozen=True)
class Entity:
    """A liveliness token, parsed as rmw_zenoh's graph cache parses it."""

    token: str
    domain: int
    zid: str
    nid: str
    eid: str
    kind: str  # NN, MP, MS, SS, SC
    enclave: str
    namespace: str
    node: str
    topic: str = ""
    type: str = ""
    hash: str = ""
    qos: tuple[str, ...] = ()  # reliability, durability, history, depth (empty: rmw_zenoh's default)

    @property
    def gid(self) -> bytes:
        """XXH3-128 of the token, low 64 bits then high 64, little endian."""
        return xxhash.xxh3_128_intdigest(self.token.encode()).to_bytes(16, "little")


def parse_token(token: str) -> Entity | None:
    """A token's fields, or None when rmw_zenoh would refuse it (too few parts, an empty one, a bad QoS)."""
    parts = token.split("/")
    if len(parts) < 9 or parts[0] != "@ros2_lv" or any(not p for p in parts):
        return None
    kind = parts[5]
    demangle = lambda s: "/" if s == "%" else s.replace("%", "/")  # noqa: E731
    base = dict(token=token, domain=int(parts[1]), zid=parts[2], nid=parts[3], eid=parts[4], kind=kind,
                enclave=demangle(parts[6]), namespace=demangle(parts[7]), node=parts[8])
    if kind == "NN":
        return Entity(**base) if len(parts) == 9 else None
    if len(parts) != 13:
        return None
    qos = parts[12].split(":")
    if len(qos) != 6 or len(qos[2].split(",")) != 2:
        return None
    reliability, durability = qos[0], qos[1]
    history, depth = qos[2].split(",")
    if reliability not in ("", "0", "1", "2", "3") or durability not in ("", "0", "1", "2", "3"):
        return None  # 4 / 5 (BEST_AVAILABLE) and anything else: the parser throws
    return Entity(**base, topic=demangle(parts[9]), type=parts[10], hash=parts[11],
                  qos=(reliability, durability, history, depth))


class Graph:
    """The ROS graph of a domain, from liveliness tokens (current ones and those to come)."""

    def __init__(self, zsession: zenoh.Session, domain: int) -> None:
        self._lock = threading.Lock()
        self.alive: dict[str, Entity] = {}
        self.gone: list[str] = []
        self.refused: list[str] = []

        def on_token(sample: zenoh.Sample) -> None:
            token = str(sample.key_expr)
            with self._lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self.alive.pop(token, None)
                    self.gone.append(token)
                    return
                entity = parse_token(token)
                if entity is None:
                    self.refused.append(token)
                else:
                    self.alive[token] = entity

        self._sub = zsession.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", on_token, history=True)

    def entities(self, kind: str | None = None, node: str | None = None) -> list[Entity]:
        with self._lock:
            return [e for e in self.alive.values() if (kind is None or e.kind == kind)
                    and (node is None or e.node == node)]

    def wait(self, predicate: Any, timeout: float = 30.0) -> list[Entity]:
        """Until ``predicate(entities)`` holds; the entities then."""
        deadline = time.monotonic() + timeout
        while True:
            entities = self.entities()
            if predicate(entities):
                return entities
            assert time.monotonic() < deadline, f"the graph never got there: {sorted(e.token for e in entities)}"
            time.sleep(0.05)

    def close(self) -> None:
        self._sub.undeclare()


class RosPublisher:
    """An rmw_zenoh publisher: the exact data key, an MP token, the attachment on every sample."""

    def __init__(self, node: RosNode, topic: str, typename: str, qos: str) -> None:
        self.key = data_key(node.domain, topic, typename)
        eid = next(node.ids)
        self.token = (f"@ros2_lv/{node.domain}/{node.zid}/{node.nid}/{eid}/MP/%/{mangled(node.namespace)}/"
                      f"{node.name}/{mangled(topic)}/{dds(typename)}/{TYPE_HASHES[typename]}/{qos}")
        self.gid = xxhash.xxh3_128_intdigest(self.token.encode()).to_bytes(16, "little")
        self._pub = node.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                   reliability=zenoh.Reliability.RELIABLE)
        self._token = node.session.liveliness().declare_token(self.token)
        self.sequence = 0

    def publish(self, cdr: bytes) -> None:
        self.sequence += 1
        attachment = struct.pack("<qqB", self.sequence, time.time_ns(), 16) + self.gid
        self._pub.put(cdr, attachment=attachment)

    def close(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


class RosSubscription:
    """An rmw_zenoh subscription: the exact data key, an MS token; samples as (payload, attachment) on a queue.

    Transient local: an advanced subscriber with history and late-publisher
    detection, as rmw_zenoh declares it, so a latched value arrives at once.
    """

    def __init__(self, node: RosNode, topic: str, typename: str, transient_local: bool = False) -> None:
        self.key = data_key(node.domain, topic, typename)
        self.samples: queue.SimpleQueue[tuple[bytes, bytes | None]] = queue.SimpleQueue()
        qos = "1:1:1,1:,:,:,," if transient_local else "1:2:1,10:,:,:,,"
        eid = next(node.ids)
        self.token = (f"@ros2_lv/{node.domain}/{node.zid}/{node.nid}/{eid}/MS/%/{mangled(node.namespace)}/"
                      f"{node.name}/{mangled(topic)}/{dds(typename)}/{TYPE_HASHES[typename]}/{qos}")

        def on_sample(sample: zenoh.Sample) -> None:
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            self.samples.put((sample.payload.to_bytes(), attachment))

        if transient_local:
            self._sub = zenoh.ext.declare_advanced_subscriber(
                node.session, self.key, on_sample, subscriber_detection=True,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=zenoh.ext.RecoveryConfig(heartbeat=True))
        else:
            self._sub = node.session.declare_subscriber(self.key, on_sample)
        self._token = node.session.liveliness().declare_token(self.token)

    def get(self, timeout: float = 10.0) -> tuple[bytes, bytes | None]:
        return self.samples.get(timeout=timeout)

    def close(self) -> None:
        self._token.undeclare()
        self._sub.undeclare()


class RosNode:
    """A ROS 2 node on rmw_zenoh: ``NN`` token, then publishers and subscriptions."""

    def __init__(self, zsession: zenoh.Session, domain: int, namespace: str, name: str) -> None:
        self.session = zsession
        self.domain = domain
        self.namespace = namespace
        self.name = name
        self.zid = str(zsession.info.zid())
        self.nid = 0
        self.ids = itertools.count(10)  # rcl's own entities come first on a real node
        self.token = f"@ros2_lv/{domain}/{self.zid}/0/0/NN/%/{mangled(namespace)}/{name}"
        self._token = zsession.liveliness().declare_token(self.token)
        self.entities: list[Any] = []

    def topic(self, name: str) -> str:
        """A relative topic name under the node's namespace."""
        return "/" + "/".join(p for p in (self.namespace.strip("/"), name.strip("/")) if p)

    def publisher(self, name: str, typename: str, qos: str = "::,10:,:,:,,") -> RosPublisher:
        pub = RosPublisher(self, self.topic(name), typename, qos)
        self.entities.append(pub)
        return pub

    def subscription(self, name: str, typename: str, transient_local: bool = False) -> RosSubscription:
        sub = RosSubscription(self, self.topic(name), typename, transient_local)
        self.entities.append(sub)
        return sub

    def close(self) -> None:
        for e in reversed(self.entities):
            e.close()
        self._token.undeclare()


class BridgeRobot:
    """A DDS robot seen through zenoh-bridge-ros2dds: each topic ``/<ns>/<t>`` on the key ``<ns>/<t>``."""

    def __init__(self, zsession: zenoh.Session, namespace: str) -> None:
        self.session = zsession
        self.namespace = namespace.strip("/")
        self.pubs: dict[str, Any] = {}
        self.subs: list[Any] = []

    def key(self, topic: str) -> str:
        return "/".join(p for p in (self.namespace, topic.strip("/")) if p)

    def declare(self, topic: str) -> None:
        """The publisher of a topic (made on first use otherwise)."""
        key = self.key(topic)
        if key not in self.pubs:
            self.pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)

    def publish(self, topic: str, cdr: bytes) -> None:
        self.declare(topic)
        self.pubs[self.key(topic)].put(cdr)

    def subscription(self, topic: str, latched: bool = False) -> queue.SimpleQueue:
        samples: queue.SimpleQueue[tuple[bytes, bytes | None]] = queue.SimpleQueue()

        def on_sample(sample: zenoh.Sample) -> None:
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            samples.put((sample.payload.to_bytes(), attachment))

        if latched:
            sub = zenoh.ext.declare_advanced_subscriber(
                self.session, self.key(topic), on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1))
        else:
            sub = self.session.declare_subscriber(self.key(topic), on_sample)
        self.subs.append(sub)
        return samples

    def matched(self, topic: str) -> bool:
        pub = self.pubs.get(self.key(topic))
        return bool(pub is not None and pub.matching_status.matching)

    def close(self) -> None:
        for e in [*self.subs, *self.pubs.values()]:
            e.undeclare()
