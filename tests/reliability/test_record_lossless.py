"""``slamcal record`` loses nothing.

- Everything published while a recording runs is in the file, counted: a
  simulated ``faults`` session (bad payloads included, byte for byte)
  replayed as fast as it goes into the daemon, the daemon's own outputs
  (every footprint it published, calibration, status), JSON and unknown
  keys; the recording split every 0.1 s so that many splits roll over under
  load.
- ``slamcal record`` killed with SIGKILL mid-stream leaves a readable
  session holding an unbroken prefix of what was published: everything up to
  its last closed split (``--split``), nothing out of order or missing
  inside it. Stopped with SIGTERM, it holds everything.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from rosbags.highlevel import AnyReader

from estimator.io import messages as msgs
from estimator.wire import record as zrec
from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_estimator
from estimator.wire.zenoh_io import free_port
from tests.support.daemon import NO_SCOUTING, Client, running_daemon, sim_config
from tests.support.paths import ROOT
from tests.support.processes import subprocess_env, wait_listening


def _read(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    with AnyReader([path], default_typestore=msgs.TYPESTORE) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(bytes(raw))
    return out


def test_everything_published_while_recording_is_in_the_file(simulated, tmp_path):
    folder = simulated("pepper", "faults", 0)
    config = sim_config(folder)
    original = _read(folder / "session")
    estimator = make_estimator("pass-through", config, None)
    # Peers do not route for each other: the recorder listens, the daemon and the replaying client
    # connect to it (and the client to the daemon).
    rec_ep = f"tcp/127.0.0.1:{free_port()}"
    recorder_session = zio.open_session(NO_SCOUTING, listen=[rec_ep])
    with running_daemon(config, tmp_path, estimator=estimator, state_file="", connect=[rec_ep],
                        listen=[f"tcp/127.0.0.1:{free_port()}"]) as run:
        keys = run.keys
        stop = threading.Event()
        ready = threading.Event()
        box: dict = {}
        th = threading.Thread(target=lambda: box.setdefault("result", zrec.record(
            recorder_session, tmp_path / "rec", keys, topics=config.topics, stop=stop, split_every=0.1, ready=ready)))
        th.start()
        assert ready.wait(5)
        client = Client(run.endpoint, keys, session=zio.open_session(NO_SCOUTING, connect=[run.endpoint, rec_ep]))
        block = zenoh.CongestionControl.BLOCK
        extra = client.session.declare_publisher(keys.key("notes/json"), congestion_control=block)
        odd = client.session.declare_publisher(keys.key("mystery/blob"), congestion_control=block)
        try:
            deadline = time.monotonic() + 5
            while not (extra.matching_status.matching and odd.matching_status.matching):
                assert time.monotonic() < deadline
                time.sleep(0.01)
            time.sleep(0.3)  # the recorder's subscription has reached every peer
            result = zt.replay(folder / "session", keys, 0.0, client.session, wait_subscribers=5.0)
            for i in range(200):
                extra.put(json.dumps({"i": i}).encode(), encoding=zio.JSON_ENCODING)
                odd.put(bytes([i % 256, 1, 2]))
            n_poses = result.counts["device/pose"]
            # Every pose received, and the worker's queue drained: each accepted pose answered.
            client.status_where(lambda s: s["inputs"]["device/pose"]["received"] == n_poses and s["queue_depth"] == 0
                                and s["outputs"].get("footprint/pose", 0) == s["inputs"]["device/pose"]["accepted"],
                                timeout=30)
            time.sleep(0.5)  # the last outputs travel to the recorder
        finally:
            zio.close_quietly(extra, odd)
            client.close()
            stop.set()
            th.join(30)
            zio.close_quietly(recorder_session)
        assert not th.is_alive()
    report = run.report
    rec = box["result"]
    got = _read(rec.path)
    # Every input replayed, byte for byte, in order (the faults' bad payloads too).
    for topic, payloads in original.items():
        assert got[topic] == payloads, topic
    assert rec.counts["device/pose"] == len(original["/device/pose"])
    # Every output the daemon published while the recording ran.
    assert rec.counts["footprint/pose"] == report.outputs["footprint/pose"] == len(got["/footprint/pose"])
    assert rec.counts["notes/json"] == 200 and len(got["/notes/json"]) == 200
    notes = [json.loads(msgs.TYPESTORE.deserialize_cdr(r, zrec.STRING).data) for r in got["/notes/json"]]
    assert [note["i"] for note in notes] == list(range(200))
    assert rec.skipped == {"mystery/blob": 200}
    assert rec.counts["status"] >= 1 and rec.counts["calibration"] >= 1
    total = sum(rec.counts.values())
    meta = yaml.safe_load((rec.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == total == sum(len(v) for v in got.values())
    assert rec.files >= 5  # it really rolled over under load
    print(f"\nrecord: {total} messages in {rec.files} splits, nothing lost "
          f"({len(got['/footprint/pose'])} footprints, {rec.counts['device/pose']} device poses)")


RATE = 400.0  # Hz of sequenced poses
SPLIT = 0.3  # s


def _sequenced(stamp_seq: int) -> bytes:
    return msgs.encode_pose_stamped(float(stamp_seq), "map", np.array([stamp_seq, 0.0, 0.0]), np.array([0, 0, 0, 1.0]))


@pytest.mark.parametrize("how", ["SIGKILL", "SIGKILL-again", "SIGTERM"])
def test_a_killed_recording_is_readable_up_to_its_last_split(tmp_path, how):
    port = free_port()
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "record", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}",
         "--no-multicast", "--split", str(SPLIT)],
        cwd=ROOT, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rng = random.Random(how)
    sent_at: list[float] = []
    try:
        deadline = time.monotonic() + 30
        session = None
        while session is None:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "slamcal record never came up"
            try:
                import socket

                with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                    pass
                session = zio.open_session(NO_SCOUTING, connect=[f"tcp/127.0.0.1:{port}"])
            except OSError:
                time.sleep(0.05)
        keys = zio.Keys("slamcal")
        pub = session.declare_publisher(keys.device_pose, encoding=zio.cdr_encoding(msgs.POSE_STAMPED),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            while not pub.matching_status.matching:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            time.sleep(0.2)
            t0 = time.monotonic()
            kill_after = rng.uniform(1.5, 3.0)
            i = 0
            while time.monotonic() - t0 < kill_after:
                pub.put(_sequenced(i))
                sent_at.append(time.monotonic())
                i += 1
                time.sleep(max(0.0, t0 + i / RATE - time.monotonic()))
            if how == "SIGTERM":
                time.sleep(0.3)  # what was sent reaches the recorder
                proc.send_signal(signal.SIGTERM)
            else:
                proc.send_signal(signal.SIGKILL)  # our own child, by its pid
            t_end = time.monotonic()
            stdout, stderr = proc.communicate(timeout=20)
        finally:
            zio.close_quietly(pub, session)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    got = _read(out)  # readable, whatever happened
    seqs = [int(msgs.seconds_of(msgs.deserialize(r, msgs.POSE_STAMPED).header.stamp))
            for r in got.get("/device/pose", [])]
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == len(seqs)
    assert seqs == list(range(len(seqs)))  # an unbroken prefix, in order
    if how == "SIGTERM":
        assert proc.returncode == 0, stderr
        assert len(seqs) == len(sent_at)
        assert f"slamcal/device/pose: {len(sent_at)}" in stdout
    else:
        assert proc.returncode == -signal.SIGKILL
        # Everything sent before the last split could close is there (one split period, plus slack).
        due = sum(1 for t in sent_at if t < t_end - SPLIT - 0.5)
        assert len(seqs) >= due, (len(seqs), due, len(sent_at))
    print(f"\nrecord {how}: {len(sent_at)} sent, {len(seqs)} in the file ({meta['message_count']} listed, "
          f"{len(meta['relative_file_paths'])} splits)")


@pytest.mark.slow
def test_replay_at_full_speed_into_record_delivers_every_message(simulated, tmp_path):
    """``slamcal replay --rate 0`` exits only once every message is out: the recording holds them all."""
    folder = simulated("pepper", "faults", 0, duration=40)
    original = _read(folder / "session")
    port = free_port()
    out = tmp_path / "rec"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "record", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}",
         "--no-multicast", "--config", str(folder / "config.yaml")],
        cwd=ROOT, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_listening(recorder, port)
        time.sleep(0.5)  # the recorder's subscription is declared
        replay = subprocess.run(
            [sys.executable, "-m", "estimator.cli", "replay", str(folder / "session"), "--rate", "0",
             "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast", "--wait-subscribers", "10",
             "--config", str(folder / "config.yaml")],
            cwd=ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        time.sleep(0.3)  # what arrived is handed to the writer
        recorder.send_signal(signal.SIGTERM)
        stdout, stderr = recorder.communicate(timeout=30)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.communicate()
    assert recorder.returncode == 0, stderr
    total = sum(len(v) for v in original.values())
    assert f"total: {total} messages" in replay.stdout, replay.stdout  # it says how many it sent
    got = _read(out)
    for topic, payloads in original.items():
        assert len(got.get(topic, [])) == len(payloads), (topic, len(got.get(topic, [])), len(payloads))
        assert got[topic] == payloads, topic
    print(f"\nreplay at full speed: {total} messages sent, "
          + ", ".join(f"{t} {len(got[t])}/{len(p)}" for t, p in sorted(original.items())))
