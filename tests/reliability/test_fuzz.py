"""10,000 random and mutated payloads on each input key; the daemon stays up and answers.

Seeded mutations of valid CDR messages (``tests.support.fuzz.mutate``: truncations, bit
flips, lengths set to edge values and huge sequence lengths, NaN / inf / huge
float fields, inserted and deleted bytes, trailing garbage, another byte
order, messages of another type, random bytes, empty and oversize payloads),
published in bursts over real Zenoh (reliable, blocking: nothing lost on the
way) into the daemon in this process. Between bursts a valid device pose
probes the daemon: each must be answered. At the end every payload must be
accounted for in the status (received = sent, accepted + rejected =
received), each rejection under a named reason (never ``internal_error``),
the estimator must not have raised, and a clean pose must be answered right.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest

from estimator.core import poses
from estimator.core.kinematics import RobotModel
from estimator.wire import zenoh_io as zio
from estimator.wire.inputs import MAX_PAYLOAD
from estimator.wire.run import make_estimator
from tests.support.daemon import Client, running_daemon
from tests.support.fuzz import mutate, valid_payloads

PER_KEY = 10_000
BURST = 500
OVERSIZE = 3  # payloads beyond daemon.MAX_PAYLOAD per key (part of the 10,000)
NAMED = {
    "decode_error", "wrong_type", "nan", "bad_stamp", "out_of_range", "zero_quaternion", "quaternion_not_unit",
    "joint_length_mismatch", "empty_joint_state", "unknown_joint", "zero_normal", "duplicate_stamp",
    "out_of_order", "queue_full",
}


@pytest.mark.parametrize("kind", ["pass-through", "online"])
def test_fuzzed_inputs_never_stop_the_daemon(rover_config, tmp_path, caplog, kind):
    caplog.set_level(logging.INFO, logger="estimator.wire.daemon")
    config = rover_config
    robot = RobotModel(config.robot)
    estimator = make_estimator(kind, config, None)
    joints = list(robot.joint_names)
    rng = np.random.default_rng(6)
    probes: list[float] = []
    mutations: dict[str, int] = {}
    t0 = time.perf_counter()
    with running_daemon(config, tmp_path, estimator=estimator, state_file="") as run:
        client = Client(run.endpoint, run.keys)
        try:
            stamp = 5e5  # probes live far beyond the fuzz stamps (mostly < 2e5 s): fresh, never behind
            for key in zio.INPUT_KEYS:
                seeds = valid_payloads(key, rng, joints)
                others = [p for k in zio.INPUT_KEYS if k != key for p in valid_payloads(k, rng, joints, 2)]
                for i in range(PER_KEY):
                    if i < OVERSIZE:
                        name, payload = "oversize", seeds[0] + bytes(MAX_PAYLOAD)
                    else:
                        name, payload = mutate(seeds[i % len(seeds)], rng, others)
                    mutations[name] = mutations.get(name, 0) + 1
                    client.put(key, payload)
                    if (i + 1) % BURST == 0:
                        stamp += 1.0
                        client.pose(stamp, [1.0, 2.0, 1.2], [0, 0, 0, 1])
                        probes.append(stamp)
                        answer = client.footprint_at(stamp, timeout=10.0)
                        assert np.all(np.isfinite(answer.T)), (key, i)
            # Clean inputs again: every joint, then a pose (far ahead: a fresh stream for both).
            stamp = 1e6
            values = {name: 0.1 * (i + 1) for i, name in enumerate(joints)}
            client.joints(stamp - 0.01, values)
            client.joints(stamp + 0.01, values)
            client.status_where(lambda s: s["inputs"]["joint_states"]["received"] == PER_KEY + 2, timeout=10)
            client.pose(stamp, [1.0, 2.0, 1.2], [0, 0, 0, 1])
            last = client.footprint_at(stamp, timeout=10.0)
            sent = {k: PER_KEY for k in zio.INPUT_KEYS}
            sent[zio.DEVICE_POSE] += len(probes) + 1
            sent[zio.JOINT_STATES] += 2
            status = client.status_where(
                lambda s: all(s["inputs"][k]["received"] == n for k, n in sent.items())
                and s["outputs"].get("footprint/pose", 0) >= len(probes) + 1, timeout=20)
        finally:
            client.close()
        assert run.thread.is_alive()
    elapsed = time.perf_counter() - t0
    accepted = {k: v["accepted"] for k, v in status["inputs"].items()}
    print(f"\nfuzz ({kind}): {4 * PER_KEY} payloads in {elapsed:.1f} s; mutations {mutations}; "
          f"accepted {accepted}; solver failures {status['solver_failures']}")
    assert elapsed < 60
    for key, counts in status["inputs"].items():
        assert counts["received"] == sent[key], key
        assert counts["accepted"] + counts["rejected"] == counts["received"], key
        assert counts["rejected"] > PER_KEY // 2, key  # the fuzz really hit the decoders
        reasons = set(status["rejected"][key])
        assert reasons <= NAMED, (key, reasons - NAMED)
        assert status["rejected"][key]["decode_error"] >= OVERSIZE, key
        # and the log names them too
        assert any(f"{run.keys.key(key)}: rejected (decode_error)" in r.getMessage() for r in caplog.records), key
    assert status["estimator_errors"] == {}, status["last_error"]
    assert status["health"]["state"] in ("ok", "degraded")
    if kind == "pass-through":
        # The clean pose after the fuzz is answered exactly.
        X = estimator.X
        want = poses.from_tq(np.array([1.0, 2.0, 1.2]), np.array([0, 0, 0, 1.0])) @ poses.inverse(X) @ poses.inverse(
            robot.footprint_T_mount(values))
        assert np.allclose(last.T, want, atol=1e-9)
    else:
        assert math.isfinite(float(np.linalg.norm(last.T)))


def test_fuzzed_messages_in_a_session_file_are_counted_not_fatal(simulated, tmp_path):
    """The same mutations inside a bag: the session reader counts each and never crashes."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer

    from estimator.config import Config
    from estimator.errors import SlamcalError
    from estimator.io import messages as msgs
    from estimator.io.session import read_session
    from estimator.solve.calibrate import calibrate

    folder = simulated("pepper", "bidir", 0)
    config = Config.from_yaml(folder / "config.yaml")
    rng = np.random.default_rng(7)
    with AnyReader([folder / "session"], default_typestore=msgs.TYPESTORE) as reader:
        items = [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]
    t0, t1 = items[0][2], items[-1][2]
    joints = list(RobotModel(config.robot).joint_names)
    per_topic = 2500
    for topic, _ in (("/device/pose", zio.DEVICE_POSE), ("/joint_states", zio.JOINT_STATES), ("/floor", zio.FLOOR)):
        seeds = [raw for tp, _, _, raw in items if tp == topic][:64]
        others = valid_payloads(zio.ODOM, rng, joints, 2)
        msgtype = next(ty for tp, ty, _, _ in items if tp == topic)
        for i in range(per_topic):
            _, payload = mutate(seeds[i % len(seeds)], rng, others)
            items.append((topic, msgtype, int(rng.integers(t0, t1)), payload))
    bag = tmp_path / "fuzzed"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns: dict = {}
        for topic, msgtype, t, raw in sorted(items, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=msgs.TYPESTORE)
            w.write(conns[topic], t, raw)
    samples = read_session(bag, config)
    reasons = {r for (_, r) in samples.report.counts}
    offline_named = NAMED - {"decode_error", "wrong_type", "queue_full"} | {
        "malformed", "gap", "relocalization_jump", "relocalization_return", "quaternion_normalised", "empty_frame_id",
        "duplicate_joint", "inside_gap", "inside_relocalization_jump", "outside_joint_span"}
    assert reasons <= offline_named, reasons - offline_named
    assert samples.report.count("malformed") > per_topic  # the mutations really hit the decoder
    assert len(samples) > 300
    print(f"\nfuzzed bag: {3 * per_topic} damaged messages; {len(samples)} samples; {samples.report.as_dict()}")
    try:
        calibrate(samples, config)
    except SlamcalError:
        pass  # a named failure (too little left, say) is fine; a crash is not
