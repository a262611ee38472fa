"""Fuzzing the daemon's inputs: valid CDR payloads of each key, and seeded mutations of them."""

from __future__ import annotations

import numpy as np

from estimator.io import messages as msgs
from estimator.wire import zenoh_io as zio


def valid_payloads(kind: str, rng: np.random.Generator, joints: list[str], n: int = 8) -> list[bytes]:
    """A few valid CDR messages of the key's type (the seeds the mutations start from)."""
    out = []
    for _ in range(n):
        stamp = float(rng.uniform(0, 2e5))
        t = rng.normal(size=3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        frame = "map" * int(rng.integers(0, 4))
        if kind == zio.DEVICE_POSE:
            out.append(msgs.encode_pose_stamped(stamp, frame, t, q))
        elif kind == zio.JOINT_STATES:
            names = list(rng.choice(joints, size=int(rng.integers(1, len(joints) + 1)), replace=False))
            out.append(msgs.encode_joint_state(stamp, names, rng.normal(size=len(names))))
        elif kind == zio.ODOM:
            out.append(msgs.encode_odometry(stamp, frame, "base_footprint", t, q))
        else:
            n_ = rng.normal(size=3)
            out.append(msgs.encode_plane(np.r_[n_ / np.linalg.norm(n_), rng.normal()]))
    return out


_SPECIAL_U32 = (0, 1, 2, 3, 4, 7, 8, 0x7F, 0xFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFFFFFE)
_SPECIAL_F64 = (np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324, -0.0, 1e20, 1e9)


def mutate(seed: bytes, rng: np.random.Generator, others: list[bytes]) -> tuple[str, bytes]:
    """One damaged payload from a valid one: (mutation name, bytes).

    Truncations, bit flips, random bytes overwritten, 32-bit words (sequence
    and string lengths, stamps) set to edge values (huge lengths), 64-bit
    words set to NaN / inf / huge, bytes inserted or deleted, garbage after a
    valid message, a CDR header with the other byte order, a message of another
    type, pure random bytes, nothing at all.
    """
    b = bytearray(seed)
    kind = int(rng.integers(0, 12))
    if kind == 0:
        return "truncate", bytes(b[: int(rng.integers(0, len(b)))])
    if kind == 1:
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
        return "bit_flip", bytes(b)
    if kind == 2:
        i = int(rng.integers(0, len(b)))
        k = int(rng.integers(1, 17))
        b[i:i + k] = rng.integers(0, 256, size=len(b[i:i + k]), dtype=np.uint8).tobytes()
        return "random_bytes", bytes(b)
    if kind == 3:  # a length (or any aligned 32-bit word) set to an edge value
        words = max(1, (len(b) - 4) // 4)
        i = 4 + 4 * int(rng.integers(0, words))
        value = int(rng.choice(_SPECIAL_U32)) if rng.random() < 0.7 else int(rng.integers(0, 2**32))
        b[i:i + 4] = value.to_bytes(4, "little")
        return "length", bytes(b[: max(len(b), i + 4)])
    if kind == 4:  # an aligned 64-bit field set to NaN, inf, huge, denormal
        words = max(1, (len(b) - 4) // 8)
        for _ in range(int(rng.integers(1, 4))):
            i = 4 + 8 * int(rng.integers(0, words))
            b[i:i + 8] = np.float64(rng.choice(_SPECIAL_F64)).tobytes()
        return "float", bytes(b)
    if kind == 5:
        i = int(rng.integers(0, len(b) + 1))
        inserted = rng.integers(0, 256, size=int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
        return "insert", bytes(b[:i] + inserted + b[i:])
    if kind == 6:
        i = int(rng.integers(0, len(b)))
        return "delete", bytes(b[:i] + b[i + int(rng.integers(1, 9)):])
    if kind == 7:
        return "trailing", bytes(b) + rng.integers(0, 256, size=int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    if kind == 8:
        b[1] = int(rng.choice([0x00, 0x02, 0x03, 0xFF]))  # byte order / representation id
        return "header", bytes(b)
    if kind == 9:
        return "other_type", others[int(rng.integers(0, len(others)))]
    if kind == 10:
        if rng.random() < 0.05:
            return "empty", b""
        return "random", rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
    # a huge sequence length in the first length-looking word after the header
    i = 4 + 4 * int(rng.integers(0, max(1, min(8, (len(b) - 4) // 4))))
    b[i:i + 4] = (0xFFFFFFFF - int(rng.integers(0, 16))).to_bytes(4, "little")
    return "huge_length", bytes(b)
