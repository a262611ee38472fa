"""Decode many CDR messages of one stream at once: a structured-dtype view per layout.

A stream's messages usually share one layout: the same frame names, the same
joint names, the same sequence lengths, so the same byte offset for every
number. Messages are grouped by their length and the bytes that fix the
layout (everything between the stamp and the numbers); each group becomes one
``numpy`` array of a structured dtype whose fields sit at those offsets, read
in one pass. Each group is checked against rosbags' decoder (its first and
last message decoded both ways must give the same values, stamps exactly), and
a group that fails the check, or a message that fits no layout, is left to
rosbags, message by message (``None`` in the result), as are big-endian CDR
and ROS 1 payloads.

Values are built with the same floating-point operations as
``io.messages.pose_from_msg`` / ``joints_from_msg``, so they are the same,
bit for bit.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence

import numpy as np

from estimator.io import messages as msgs
from estimator.io.messages import JointValue, PoseValue

_LE = b"\x00\x01"  # CDR little-endian encapsulation


def _u32(data: bytes, at: int) -> int:
    return int.from_bytes(data[at:at + 4], "little")


def _align(raw_offset: int, n: int) -> int:
    """``raw_offset`` (counting the 4-byte encapsulation) aligned to ``n`` within the CDR body."""
    body = raw_offset - 4
    return 4 + (body + n - 1) // n * n


def _string_end(data: bytes, at: int) -> int | None:
    """Offset after the CDR string at ``at`` (aligned to 4 first); None: it does not fit."""
    at = _align(at, 4)
    if at + 4 > len(data):
        return None
    end = at + 4 + _u32(data, at)
    return end if end <= len(data) else None


def _pose_layout(data: bytes, odometry: bool) -> tuple[tuple, int] | None:
    """(group key, offset of the position) of a PoseStamped or Odometry; None: no fixed layout."""
    if len(data) < 16 or data[:2] != _LE:
        return None
    end = _string_end(data, 12)  # header.frame_id
    if end is None:
        return None
    if odometry:
        end = _string_end(data, end)  # child_frame_id
        if end is None:
            return None
    at = _align(end, 8)
    size = (7 + 36 + 6 + 36) * 8 if odometry else 7 * 8
    if not (0 <= len(data) - (at + size) <= 3):
        return None
    return (len(data), data[12:at]), at


def _joint_layout(data: bytes) -> tuple[tuple, int, int] | None:
    """(group key, offset of the positions, how many) of a JointState; None: no fixed layout."""
    if len(data) < 16 or data[:2] != _LE:
        return None
    end = _string_end(data, 12)
    if end is None:
        return None
    at = _align(end, 4)
    if at + 4 > len(data):
        return None
    names = _u32(data, at)
    end = at + 4
    if names > len(data):
        return None
    for _ in range(names):
        end = _string_end(data, end)
        if end is None:
            return None
    at = _align(end, 4)
    if at + 4 > len(data):
        return None
    count = _u32(data, at)
    start = _align(at + 4, 8) if count else at + 4
    # The velocity and effort counts fix where the message ends: part of the key.
    tail = _align(start + 8 * count, 4)
    if tail + 4 > len(data):
        return None
    nv = _u32(data, tail)
    e_at = _align((_align(tail + 4, 8) if nv else tail + 4) + 8 * nv, 4)
    if e_at + 4 > len(data):
        return None
    ne = _u32(data, e_at)
    end = (_align(e_at + 4, 8) if ne else e_at + 4) + 8 * ne
    if not (0 <= len(data) - end <= 3):
        return None
    return (len(data), data[12:start], nv, ne), start, count


def _stamps(view: np.ndarray) -> tuple[list[float], list[int]]:
    sec = view["sec"].astype(np.int64)
    nsec = view["nanosec"].astype(np.int64)
    seconds = (sec.astype(float) + nsec.astype(float) * 1e-9).tolist()
    exact = (sec * 1_000_000_000 + nsec).tolist()
    return seconds, exact


def _same(a: PoseValue | JointValue, b: PoseValue | JointValue) -> bool:
    if type(a) is not type(b) or a.stamp != b.stamp or a.stamp_ns != b.stamp_ns:
        return False
    if isinstance(a, PoseValue):
        return (a.frame_id == b.frame_id and a.child_frame_id == b.child_frame_id  # type: ignore[union-attr]
                and np.array_equal(a.translation, b.translation, equal_nan=True)  # type: ignore[union-attr]
                and np.array_equal(a.quat_xyzw, b.quat_xyzw, equal_nan=True))  # type: ignore[union-attr]
    return (a.names == b.names  # type: ignore[union-attr]
            and np.array_equal(a.positions, b.positions, equal_nan=True))  # type: ignore[union-attr]


def _layout(data: bytes, msgtype: str) -> tuple[tuple, int, int, list[tuple[int, int]]] | None:
    """(group key, offset of the numbers, how many, the byte ranges that fix the layout); None: none."""
    if msgtype == msgs.JOINT_STATE:
        layout = _joint_layout(data)
        if layout is None:
            return None
        key, start, count = layout
        nv_at = _align(start + 8 * count, 4)
        e_at = _align((_align(nv_at + 4, 8) if key[2] else nv_at + 4) + 8 * key[2], 4)
        return key, start, count, [(0, 2), (12, start), (nv_at, nv_at + 4), (e_at, e_at + 4)]
    pose = _pose_layout(data, msgtype == msgs.ODOMETRY)
    if pose is None:
        return None
    key, start = pose
    return key, start, 7, [(0, 2), (12, start)]


def _groups(payloads: Sequence[bytes], msgtype: str) -> list[tuple[list[int], int, int, bytes]]:
    """Payloads of one layout: (indices, offset of the numbers, how many, their bytes joined); the rest left out.

    Payloads of one length are stacked as rows of bytes; the first row's
    layout is parsed and every row with the same bytes where the layout is
    fixed joins it; the rest are parsed again, until none is left.
    """
    by_length: dict[int, list[int]] = collections.defaultdict(list)
    for i, data in enumerate(payloads):
        by_length[len(data)].append(i)
    out = []
    for length, members in by_length.items():
        joined = b"".join(payloads[i] for i in members)
        rows = np.frombuffer(joined, dtype=np.uint8).reshape(len(members), length)
        left = np.arange(len(members))
        while left.size:
            head = members[left[0]]
            layout = _layout(payloads[head], msgtype)
            if layout is None:
                left = left[1:]
                continue
            _key, start, count, ranges = layout
            whole = left.size == len(members)
            sub = rows if whole else rows[left]
            same = np.ones(left.size, dtype=bool)
            for lo, hi in ranges:
                same &= (sub[:, lo:hi] == sub[0, lo:hi]).all(axis=1)
            chosen = left[same]
            if whole and same.all():  # the usual case: one layout for the whole stream, no copy
                out.append((members, start, count, joined))
                break
            out.append(([members[k] for k in chosen], start, count, rows[chosen].tobytes()))
            left = left[~same]
    return out


def decode_batch(payloads: Sequence[bytes], msgtype: str,
                 deserialize: Callable[[bytes, str], object]) -> list[PoseValue | JointValue | None]:
    """The values of many CDR messages of one type, decoded per layout group.

    Args:
        payloads: raw CDR messages (with their 4-byte encapsulation header).
        msgtype: their type: PoseStamped, Odometry or JointState (any other: all None).
        deserialize: rosbags' decoder ``(bytes, type) -> message``, the reference each group is checked against.

    Returns:
        One value per payload, as ``pose_from_msg`` / ``joints_from_msg`` give
        it; None where the payload is left to the per-message path.
    """
    out: list[PoseValue | JointValue | None] = [None] * len(payloads)
    if msgtype not in (msgs.POSE_STAMPED, msgs.ODOMETRY, msgs.JOINT_STATE):
        return out
    convert = msgs.joints_from_msg if msgtype == msgs.JOINT_STATE else msgs.pose_from_msg
    for members, start, count, buffer in _groups(payloads, msgtype):
        length = len(payloads[members[0]])
        try:
            reference = convert(deserialize(payloads[members[0]], msgtype))
            last = convert(deserialize(payloads[members[-1]], msgtype))
        except Exception:  # noqa: BLE001 - whatever it is, the per-message path reports it
            continue
        dtype = np.dtype({"names": ["sec", "nanosec", "numbers"],
                          "formats": ["<i4", "<u4", ("<f8", (count,))],
                          "offsets": [4, 8, start], "itemsize": length})
        view = np.frombuffer(buffer, dtype=dtype)
        seconds, exact = _stamps(view)
        numbers = np.array(view["numbers"], dtype=float).reshape(len(members), count)
        values: list[PoseValue | JointValue] = []
        if msgtype == msgs.JOINT_STATE:
            names = reference.names  # type: ignore[union-attr]
            values = [JointValue(seconds[k], names, row, exact[k]) for k, row in enumerate(numbers)]
        else:
            frame = reference.frame_id  # type: ignore[union-attr]
            child = reference.child_frame_id  # type: ignore[union-attr]
            t = numbers[:, :3].copy()
            q = numbers[:, 3:7].copy()
            values = [PoseValue(seconds[k], frame, t[k], q[k], child, exact[k]) for k in range(len(members))]
        if not (_same(values[0], reference) and _same(values[-1], last)):
            continue
        for k, i in enumerate(members):
            out[i] = values[k]
    return out


__all__ = ["decode_batch"]
