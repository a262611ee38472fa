"""The navigation outputs end to end, through a navigation stack's view of them.

``slamcal run`` in a child process, a navigate session replayed at 2x, ``<prefix>/tf`` and ``<prefix>/pose``
seen as tf2 and Nav2 see them (``tests.support.tf_consumer``, written from what they do, not from slamcal's
code) and compared with the session's truth in ``map``.

The session's initial pose comes 1 s after its start (the robot still stands): before it, the first
footprint is the origin (as the status says) and ``map -> odom`` is stamped ``nav.transform_tolerance``
ahead, so errors count from that long after the initial pose on. The daemon runs with
``daemon.hold_back: 0.3`` (each pose waits for the joint states of its time): the head scans while the base
drives, and on a loaded machine a joint state late by a few tens of milliseconds turns the footprint by as
much as the head turned meanwhile.
"""

from __future__ import annotations

import math
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from estimator.wire.zenoh_io import free_port
from tests.support import tf_consumer as tc
from tests.support.daemon import Client, split_session, write_config
from tests.support.processes import start_run, wait_listening

RATE = 2.0
TOLERANCE = 0.5  # nav.transform_tolerance's default
S = 1_000_000_000


def _start(folder: Path, tmp_path: Path, state_file: Path) -> tuple[subprocess.Popen, int, Path]:
    config_path = write_config(tmp_path / "config.yaml", folder, hold_back=0.3, status_period=0.5)
    port = free_port()
    proc = start_run(config_path, folder / "truth" / "extrinsic.yaml", port, state_file, tmp_path)
    wait_listening(proc, port, timeout=60.0)
    return proc, port, config_path


def _stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    try:
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    return stderr


def _replay(session: Path, port: int, keys: zio.Keys):
    """Replay a session into the daemon at RATE; (tf consumer, pose consumer, last status)."""
    client = Client(f"tcp/127.0.0.1:{port}", keys)
    tfc = tc.TfConsumer(client.session, keys.prefix)
    pc = tc.PoseConsumer(client.session, keys.prefix)
    try:
        result = zt.replay(session, keys, RATE, client.session, wait_subscribers=10.0)
        time.sleep(1.0)
        n = result.counts["device/pose"]
        status = client.status_where(lambda s: s["outputs"].get("footprint/pose", 0) >= n, timeout=20.0)
    finally:
        tfc.close()
        pc.close()
        client.close()
    return tfc, pc, status


def _intervals(truth: tc.NavTruth) -> dict[str, tuple[int, int]]:
    iv = truth.intervals(settle=5.0)
    start = int(truth.robot_ns(truth.navigation["initial_pose"]["stamp_ns"])) + int((TOLERANCE + 0.5) * S)
    iv["before_loss"] = (start, iv["before_loss"][1])
    iv["whole"] = (start, iv["whole"][1])
    return iv


@pytest.mark.slow
def test_navigate_through_a_tf_consumer(simulated, tmp_path: Path) -> None:
    folder = simulated("pepper", "navigate", 0, duration=150.0)
    truth = tc.load_truth(folder)
    keys = zio.Keys("slamcal")
    proc, port, _ = _start(folder, tmp_path, tmp_path / "state.yaml")
    try:
        tfc, pc, status = _replay(folder / "session", port, keys)
    finally:
        _stop(proc)
    iv = _intervals(truth)
    tf_errors = tc.footprint_errors(tfc.footprints(), truth, iv)
    pose_errors = tc.footprint_errors([(p.stamp, p.T) for p in pc.snapshot()], truth, iv)
    reference = tc.continuity_reference(truth, settle=5.0)
    extrapolations = tfc.extrapolations(*iv["whole"])
    honesty, n_honest = tc.covariance_honesty(pc.snapshot(), truth, *iv["whole"])
    loss = iv["loss"]
    during_loss = [x for x in tfc.transforms("map", "odom") if loss[0] < x.stamp - TOLERANCE * S < loss[1]]
    nav = status["nav"]
    print(f"\nnavigate (150 s, 2x) through the TF consumer: before the loss {tf_errors['before_loss']}; "
          f"after the relocalization (+5 s) {tf_errors['after']} (continuity reference {reference}); "
          f"extrapolations {extrapolations}; map -> odom during the {(loss[1] - loss[0]) / S:.1f} s loss: "
          f"{len(during_loss)}; /pose: before {pose_errors['before_loss']}, after {pose_errors['after']}; "
          f"x and y within 3 sigma: {100 * honesty:.1f} % of {n_honest}; status nav: {nav}")
    before = tf_errors["before_loss"]
    assert before.rms < 0.03 and before.max < 0.06 and before.yaw_rms < 0.5, before
    assert tf_errors["after"].rms < reference.rms + 0.02, (tf_errors["after"], reference)
    assert extrapolations["future"] == 0 and extrapolations["past"] == 0, extrapolations
    assert len(during_loss) >= 0.8 * (loss[1] - loss[0]) / S / RATE * 20.0  # nav.tf_rate: 20 Hz of wall time
    assert honesty >= 0.9, honesty
    assert nav["relocalizations"] == 1 and nav["anchor"] == "initialpose" and nav["losses"] >= 1
    assert status["rejected"] == {} and status["estimator_errors"] == {}


@pytest.mark.slow
def test_restart_restores_the_navigation_map(simulated, tmp_path: Path) -> None:
    """SIGTERM halfway, start again: T_map_devicemap from the state file, map -> odom where it was."""
    folder = simulated("pepper", "navigate", 1, duration=70.0, tracking_loss_at=8.0)  # the loss in the first half
    truth = tc.load_truth(folder)
    half = float(truth.stamps[0] / S + 35.0)
    first, second = split_session(folder / "session", half, tmp_path)
    keys = zio.Keys("slamcal")
    state_file = tmp_path / "state.yaml"
    proc, port, _ = _start(folder, tmp_path, state_file)
    try:
        tfc1, _, status1 = _replay(first, port, keys)
    finally:
        _stop(proc)
    saved = yaml.safe_load(state_file.read_text())["nav"]
    proc, port, _ = _start(folder, tmp_path, state_file)
    try:
        tfc2, _, status2 = _replay(second, port, keys)
    finally:
        _stop(proc)
    before = tfc1.transforms("map", "odom")[-1]
    # The first map -> odom computed after the restart (the saved one, re-sent until then, is the state
    # file's ``map_T_odom`` to the last bit).
    saved_mo = np.array(saved["map_T_odom"])
    fresh = [x for x in tfc2.transforms("map", "odom") if not np.allclose(tc.planar(x.T), saved_mo, atol=1e-9)]
    resent = len(tfc2.transforms("map", "odom")) - len(fresh)
    after = fresh[0]
    d = math.hypot(*(after.T[:2, 3] - before.T[:2, 3]))
    dyaw = abs(math.remainder(tc.planar(after.T)[2] - tc.planar(before.T)[2], 2 * math.pi))
    M1, M2 = status1["nav"]["map_T_devicemap"], status2["nav"]["map_T_devicemap"]
    print(f"\nrestart: map -> odom moved {100 * d:.2f} cm, {math.degrees(dyaw):.3f} deg across it "
          f"({resent} re-sends of the saved one first); "
          f"T_map_devicemap before {M1}, after {M2}")
    assert status2["nav"]["restored"] and status2["nav"]["anchor"].startswith("state")
    assert status2["nav"]["map_segment"] == saved["current"] and status2["nav"]["relocalizations"] == 0
    # The map segment saved goes on (its floor mean takes the new floor messages in: millimetres).
    assert M2["anchored_by"].startswith("state")
    assert np.allclose(M1["translation"], M2["translation"], atol=5e-3)
    assert np.allclose(M1["rotation_xyzw"], M2["rotation_xyzw"], atol=2e-3)
    assert d < 0.02 and dyaw < math.radians(0.5), (d, dyaw)
    iv = {"after": (int(half * S) + 2 * S, int(truth.robot_ns(truth.stamps[-1])))}
    errors = tc.footprint_errors(tfc2.footprints(), truth, iv)["after"]
    reference = tc.continuity_reference(truth, settle=5.0)
    assert errors.rms < reference.rms + 0.02, (errors, reference)
