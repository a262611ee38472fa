"""ROS 2 type identities on the wire: the RIHS01 type hash and the DDS type name.

rmw_zenoh puts both in every data key and liveliness token
(``<domain>/<topic>/<pkg>::msg::dds_::<Name>_/RIHS01_<64 hex>``), and a
subscriber only hears a publisher whose hash matches, so they are computed
here from the message definitions the typestore (``io.messages.TYPESTORE``,
ROS 2 Jazzy) holds, by rosidl's rule (REP-2016, ``rosidl_generator_type_description``):

- per type, ``{"type_name": "pkg/msg/Name", "fields": [...]}`` with the
  fields in declaration order and no constants; a field is ``{"name",
  "type": {"type_id", "capacity", "string_capacity", "nested_type_name"}}``;
  a type without fields gets rosidl's placeholder field
  ``structure_needs_at_least_one_member`` (uint8);
- type ids: the scalar's id (``FIELD_TYPE_IDS``, a nested type 1), plus 48
  for a fixed array, 96 for a bounded sequence, 144 for an unbounded one;
  a bounded string is id 21 with its bound as ``string_capacity``;
- the description is ``{"type_description": <the type>,
  "referenced_type_descriptions": [every type it refers to, directly or not,
  sorted by name]}``, dumped as JSON with ``", "`` and ``": "`` separators in
  that key order, and the hash is ``RIHS01_`` + the SHA-256 of its UTF-8 bytes.

The hash changes only when a field's name, type or order changes somewhere
in the types involved.
"""

from __future__ import annotations

import functools
import hashlib
import json
from typing import Any

from rosbags.interfaces import Nodetype

from estimator.io.messages import TYPESTORE

#: rosidl's type ids of the scalar and string field types (rosidl's ``FIELD_TYPE_NAME_TO_ID``).
FIELD_TYPE_IDS = {
    "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
    "float32": 10, "float64": 11, "float128": 12, "char": 13, "wchar": 14, "bool": 15, "byte": 16,
    "string": 17, "wstring": 18, "bounded_string": 21, "bounded_wstring": 22,
}
NESTED_TYPE_ID = 1
ARRAY_OFFSET = 48  # a fixed-size array T[N]
BOUNDED_SEQUENCE_OFFSET = 96  # a sequence T[<=N]
SEQUENCE_OFFSET = 144  # a sequence T[]
EMPTY_STRUCT_FIELD = "structure_needs_at_least_one_member"  # rosidl's placeholder in a type without fields


def _field_type(desc: Any) -> tuple[dict[str, Any], str | None]:
    """The ``type`` entry of a field and the nested type it names (or None), from a typestore field description."""
    offset, capacity = 0, 0
    kind, rest = desc
    if kind == Nodetype.ARRAY:
        (kind, rest), capacity = rest
        offset = ARRAY_OFFSET
    elif kind == Nodetype.SEQUENCE:
        (kind, rest), bound = rest
        offset, capacity = (BOUNDED_SEQUENCE_OFFSET, bound) if bound else (SEQUENCE_OFFSET, 0)
    nested = ""
    string_capacity = 0
    if kind == Nodetype.NAME:
        type_id = NESTED_TYPE_ID
        nested = str(rest)
    else:
        scalar, bound = rest
        if scalar in ("string", "wstring") and bound:
            type_id, string_capacity = FIELD_TYPE_IDS[f"bounded_{scalar}"], int(bound)
        else:
            type_id = FIELD_TYPE_IDS[scalar]
    entry = {"type_id": type_id + offset, "capacity": int(capacity), "string_capacity": string_capacity,
             "nested_type_name": nested}
    return entry, nested or None


def _individual(typename: str) -> tuple[dict[str, Any], list[str]]:
    """One type's own description and the types its fields name."""
    try:
        _, fields = TYPESTORE.fielddefs[typename]
    except KeyError:
        raise KeyError(f"{typename}: not a message type the typestore knows") from None
    entries, nested = [], []
    for name, desc in fields or [(EMPTY_STRUCT_FIELD, (Nodetype.BASE, ("uint8", 0)))]:
        entry, sub = _field_type(desc)
        entries.append({"name": name, "type": entry})
        if sub is not None:
            nested.append(sub)
    return {"type_name": typename, "fields": entries}, nested


def type_description(typename: str) -> dict[str, Any]:
    """The type description rosidl makes of a message type (``pkg/msg/Name``): it and every type it refers to.

    Raises:
        KeyError: the typestore does not know the type (or one it refers to).
    """
    top, pending = _individual(typename)
    referenced: dict[str, dict[str, Any]] = {}
    while pending:
        name = pending.pop()
        if name in referenced or name == typename:
            continue
        referenced[name], more = _individual(name)
        pending.extend(more)
    return {"type_description": top,
            "referenced_type_descriptions": [referenced[name] for name in sorted(referenced)]}


def description_json(typename: str) -> str:
    """The exact text rosidl hashes for a type."""
    return json.dumps(type_description(typename), separators=(", ", ": "), sort_keys=False)


@functools.cache
def type_hash(typename: str) -> str:
    """``RIHS01_<sha256 hex>`` of a message type, as rmw_zenoh puts it in keys and tokens."""
    return "RIHS01_" + hashlib.sha256(description_json(typename).encode("utf-8")).hexdigest()


def dds_type_name(typename: str) -> str:
    """``pkg/msg/Name`` as DDS (and rmw_zenoh) names it: ``pkg::msg::dds_::Name_``."""
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str | None:
    """``pkg::msg::dds_::Name_`` back to ``pkg/msg/Name``; None when it is not of that form."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or len(parts[3]) < 2:
        return None
    if not parts[0] or not parts[1]:
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


__all__ = ["FIELD_TYPE_IDS", "dds_type_name", "description_json", "ros_type_name", "type_description", "type_hash"]
