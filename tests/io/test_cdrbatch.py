"""Batched CDR decoding (``io.cdrbatch``) gives the same ``Samples`` as rosbags per message, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimator.config import Config
from estimator.io import cdrbatch
from estimator.io import messages as msgs
from estimator.io.session import read_session


def _assert_same_samples(a, b) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "report":
            assert x.counts == y.counts
            assert x.rejections == y.rejections
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert x.tobytes() == y.tobytes(), f.name  # bit for bit
        else:
            assert x == y, f.name


@pytest.mark.parametrize("robot, scenario, seed", [("pepper", "faults", 0), ("pepper", "faults", 3),
                                                    ("pepper", "bidir", 1), ("rover", "rover", 0),
                                                    ("pepper", "drift", 2)])
def test_batched_reading_gives_the_same_samples_bit_for_bit(simulated, robot, scenario, seed):
    folder = simulated(robot, scenario, seed, **({"duration": 30} if scenario == "drift" else {}))
    config = Config.from_yaml(folder / "config.yaml")
    fast = read_session(folder / "session", config)
    slow = read_session(folder / "session", config, batched=False)
    _assert_same_samples(fast, slow)
    assert fast.stamps_ns is not None and len(fast.stamps) > 50
    if scenario == "faults":  # the faults were rejected the same way (compared above): there were some
        assert fast.report.count("nan") > 0 and fast.report.count("out_of_order") > 0


def test_groups_are_checked_and_odd_payloads_left_to_rosbags():
    ts = msgs.TYPESTORE
    good = [msgs.encode_pose_stamped(100.0 + i * 0.1, "map", np.array([i, 2.0, 3.0]), np.array([0, 0, 0, 1.0]))
            for i in range(5)]
    other_frame = msgs.encode_pose_stamped(7.0, "odom_longer", np.array([1.0, 2, 3]), np.array([0, 0, 1.0, 0]))
    truncated = good[0][:-9]
    big_endian = b"\x00\x00" + good[1][2:]
    payloads = [*good, other_frame, truncated, big_endian]
    values = cdrbatch.decode_batch(payloads, msgs.POSE_STAMPED, ts.deserialize_cdr)
    for p, v in zip(payloads[:6], values[:6], strict=True):
        ref = msgs.pose_from_msg(ts.deserialize_cdr(p, msgs.POSE_STAMPED))
        assert v is not None and v.stamp == ref.stamp and v.stamp_ns == ref.stamp_ns and v.frame_id == ref.frame_id
        assert v.translation.tobytes() == ref.translation.tobytes() and v.quat_xyzw.tobytes() == ref.quat_xyzw.tobytes()
    assert values[6] is None and values[7] is None  # no layout: the per-message path decides
    # Garbage numbers in the same layout decode as rosbags decodes them (NaN here), for validation to reject.
    garbage = [*good]
    garbage[-1] = garbage[-1][:20] + b"\xff" * (len(garbage[-1]) - 20)  # same length and frame
    values = cdrbatch.decode_batch(garbage, msgs.POSE_STAMPED, ts.deserialize_cdr)
    assert values[-1] is not None and np.isnan(values[-1].translation).all()

    # A group whose check against rosbags fails is left whole to rosbags.
    def refuses(data, typename):
        raise ValueError("no")

    def disagrees(data, typename):
        return ts.deserialize_cdr(good[0] if data == good[-1] else data, typename)

    assert cdrbatch.decode_batch(good, msgs.POSE_STAMPED, refuses) == [None] * 5
    assert cdrbatch.decode_batch(good, msgs.POSE_STAMPED, disagrees) == [None] * 5
