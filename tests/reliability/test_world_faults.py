"""Faults of the world. After each, correct output resumes.

- the publisher dies and comes back (a new Zenoh session), with its stamps
  going on, and with its clock restarted;
- the daemon's Zenoh link is cut under it (a TCP proxy resets it) and comes
  back by itself; the peer the daemon connects to restarts;
- the input clock steps backwards, by less than ``CLOCK_RESET`` (a run of
  messages behind the stream) and by far more (a restarted source);
- SIGKILL: the state file is never left corrupt (a child process saving the
  daemon's state as fast as it can is killed at random moments again and
  again, the file parsed after each kill), and ``slamcal run`` killed with
  SIGKILL mid-run restarts from its state and answers right at once.

The inputs are a synthetic standing rover whose head pans and tilts
(``tests.support.daemon.Scene``), so every answer has a known true footprint; the daemon
runs the online estimator with the true X as its calibration.
"""

from __future__ import annotations

import json
import os
import queue
import random
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from estimator.core.interface import Estimator
from estimator.io.calibfile import read_calibration
from estimator.solve.passthrough import PassThroughEstimator
from estimator.wire import daemon as dm
from estimator.wire import zenoh_io as zio
from estimator.wire.inputs import CLOCK_RESET, CLOCK_RESET_RUN
from estimator.wire.run import make_estimator
from estimator.wire.zenoh_io import free_port
from tests.support.daemon import Client, Scene, running_daemon
from tests.support.processes import start_run, subprocess_env, wait_listening
from tests.support.proxy import TcpProxy, open_listener

RATE = 30.0  # Hz, device poses (and joint states at the same stamps)
TOL = 0.005  # m: the footprint of a clean, consistent stream with the true X


def _stream(client: Client, scene: Scene, t0: float, n: int, clock0: float | None = None,
            prime: Callable[[float], bool] | None = None) -> list[float]:
    """Stream ``n`` poses (with joints) from true time t0, stamped from clock0 (default t0); their stamps.

    The joints lead the poses by a step (they travel on another key: no order
    between the two). ``prime(stamp)`` tells when the daemon holds the joint
    state sent first (the first pose then finds it, whatever the two keys' delays).
    """
    out = []
    clock0 = t0 if clock0 is None else clock0
    client.joints(clock0, scene.joints(t0))
    if prime is not None:
        deadline = time.monotonic() + 5.0
        while not prime(clock0):
            assert time.monotonic() < deadline, "the first joint state never reached the daemon"
            time.sleep(0.005)
    for i in range(n):
        out.append(scene.send(client, t0 + i / RATE, clock0 + i / RATE, lead=1 / RATE))
        time.sleep(0.002)
    return out


def _answers(client: Client, stamps: list[float], timeout: float = 5.0) -> dict[float, object]:
    """The answers to ``stamps`` (by stamp) among what arrives until the last one came, or timeout."""
    got: dict[float, object] = {}
    deadline = time.monotonic() + timeout
    want = {round(s, 6) for s in stamps}
    last = round(stamps[-1], 6)
    while time.monotonic() < deadline and not want <= set(got):
        try:
            fp = client.footprints.get(timeout=0.1)
        except queue.Empty:
            continue
        got[round(fp.stamp, 6)] = fp
        if round(fp.stamp, 6) == last:  # answers come in order: nothing before it is still on its way
            deadline = min(deadline, time.monotonic() + 0.1)
    return got


def _online(config, calibration: Path) -> Estimator:
    return make_estimator("online", config, read_calibration(calibration))


def _holds(estimator: PassThroughEstimator) -> Callable[[float], bool]:
    """``prime`` for ``_stream``: the estimator has the joint state of that stamp."""
    return lambda stamp: estimator._last_joint_stamp is not None and abs(estimator._last_joint_stamp - stamp) < 1e-6


def test_publisher_dies_and_comes_back(rover_config, scene, scene_calibration, tmp_path):
    est = _online(rover_config, scene_calibration)
    with running_daemon(rover_config, tmp_path, estimator=est, state_file="") as run:
        first = Client(run.endpoint, run.keys)
        stamps = _stream(first, scene, 10.0, 30, prime=_holds(est))
        got = _answers(first, stamps)
        first.close()  # the publisher dies (its session with it)
        assert len(got) == 30 and max(scene.error(a) for a in got.values()) < TOL
        time.sleep(1.0)

        # It comes back and goes on where it was (a 1 s silence: a gap, noted).
        second = Client(run.endpoint, run.keys)
        stamps = _stream(second, scene, 12.0, 30, prime=_holds(est))
        got = _answers(second, stamps)
        assert len(got) == 30, sorted(got)
        assert max(scene.error(a) for a in got.values()) < TOL
        second.close()

        # It comes back with its clock restarted at 0 (a reboot): a fresh stream, answered at once.
        third = Client(run.endpoint, run.keys)
        stamps = _stream(third, scene, 14.0, 30, clock0=0.0, prime=_holds(est))
        got = _answers(third, stamps)
        status = third.status_where(lambda s: s["inputs"]["device/pose"]["received"] == 90)
        third.close()
    assert len(got) == 30, sorted(got)
    assert max(scene.error(a) for a in got.values()) < TOL
    assert status["notes"]["device/pose"]["gap"] == 1
    assert status["notes"]["device/pose"]["clock_reset"] == 1
    assert status["inputs"]["device/pose"]["rejected"] == 0


def test_the_link_is_cut_and_comes_back(rover_config, scene, scene_calibration, tmp_path):
    """The daemon connects through a proxy to a listening peer; the proxy resets the link twice."""
    target = f"tcp/127.0.0.1:{free_port()}"
    peer = open_listener(target)
    proxy = TcpProxy(int(target.rsplit(":", 1)[1]))
    try:
        est = _online(rover_config, scene_calibration)
        with running_daemon(rover_config, tmp_path, estimator=est, state_file="", connect=[proxy.endpoint]) as run:
            client = Client(target, run.keys, listen=True, session=peer, wait_match=10.0)
            t = 20.0
            for cut in range(2):
                stamps = _stream(client, scene, t, 15, prime=_holds(est))
                got = _answers(client, stamps)
                assert len(got) == 15 and max(scene.error(a) for a in got.values()) < TOL, cut
                t += 1.0
                proxy.cut()
                # Cut: nothing gets through (this pose is lost, not answered later)...
                time.sleep(0.2)
                lost = scene.send(client, t)
                assert not _answers(client, [lost], timeout=0.5)
                # ...until the daemon's peer has reconnected by itself.
                deadline = time.monotonic() + 15.0
                t += 1.0
                while True:
                    probe = scene.send(client, t)
                    t += 1 / RATE
                    if _answers(client, [probe], timeout=0.3):
                        break
                    assert time.monotonic() < deadline, "the daemon never reconnected"
                t += 1.0
            stamps = _stream(client, scene, t, 15, prime=_holds(est))
            got = _answers(client, stamps)
            status = client.status_where(lambda s: s["outputs"].get("footprint/pose", 0) >= 45)
            client.close(session=False)
    finally:
        proxy.close()
        zio.close_quietly(peer)
    assert proxy.accepted >= 3
    assert len(got) == 15 and max(scene.error(a) for a in got.values()) < TOL
    assert status["estimator_errors"] == {}


def test_the_peer_the_daemon_connects_to_restarts(rover_config, scene, scene_calibration, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    est = _online(rover_config, scene_calibration)
    with running_daemon(rover_config, tmp_path, estimator=est, state_file="", connect=[endpoint]) as run:
        t = 30.0
        for restart in range(3):
            peer = Client(endpoint, run.keys, listen=True, wait_match=15.0)
            try:
                stamps = _stream(peer, scene, t, 15, prime=_holds(est))
                got = _answers(peer, stamps)
            finally:
                peer.close()
            assert len(got) == 15, (restart, sorted(got))
            assert max(scene.error(a) for a in got.values()) < TOL, restart
            t += 2.0


@pytest.mark.parametrize("back", [1.0, 600.0])
def test_the_input_clock_steps_back(rover_config, scene, scene_calibration, tmp_path, back):
    """The publisher's clock steps back by ``back`` s mid-stream (joints and poses alike)."""
    est = _online(rover_config, scene_calibration)
    with running_daemon(rover_config, tmp_path, estimator=est, state_file="") as run:
        client = Client(run.endpoint, run.keys)
        try:
            before = _stream(client, scene, 1000.0, 30, prime=_holds(est))
            assert len(_answers(client, before)) == 30
            t_step = 1000.0 + 30 / RATE
            after = _stream(client, scene, t_step, 60, clock0=t_step - back)
            got = _answers(client, after)
            status = client.status_where(lambda s: s["inputs"]["device/pose"]["received"] == 90)
        finally:
            client.close()
    # Answered again within CLOCK_RESET_RUN poses (a small step) or at once (a large one), and right.
    missing = [s for s in after if round(s, 6) not in got]
    assert len(missing) <= (CLOCK_RESET_RUN - 1 if back < CLOCK_RESET else 0), missing
    assert missing == after[:len(missing)]
    assert max(scene.error(a) for a in got.values()) < TOL
    assert status["notes"]["device/pose"]["clock_reset"] == 1
    assert status["notes"]["joint_states"]["clock_reset"] == 1
    print(f"\nclock {back:g} s back: {len(missing)} poses unanswered, then right "
          f"(max error {1e3 * max(scene.error(a) for a in got.values()):.2f} mm)")


# --------------------------------------------------------------------------- SIGKILL


HAMMER = textwrap.dedent("""
    import json, os, random, signal, sys, time
    from pathlib import Path
    import yaml
    from estimator.wire import daemon as dm
    from estimator.wire import zenoh_io as zio
    from estimator.config import Config
    from estimator.solve.passthrough import PassThroughEstimator

    config = Config.from_yaml(sys.argv[1])
    path = Path(sys.argv[2])
    rounds = int(sys.argv[3])
    est = PassThroughEstimator(config)
    daemon = dm.Daemon(config, est, zio.Keys("hammer"), None, path)
    rng = random.Random(6)
    results = []
    for r in range(rounds):
        pid = os.fork()
        if pid == 0:  # the child saves, as fast as it can, a state that grows each time
            i = 0
            while True:
                state = est.state()
                state["round"], state["save"] = r, i
                state["filler"] = [float(k) for k in range(200 + (i % 50) * 40)]
                daemon.save_state(state)
                i += 1
        time.sleep(rng.uniform(0.005, 0.08))
        os.kill(pid, signal.SIGKILL)  # our own child, by its pid
        os.waitpid(pid, 0)
        temps = [p.name for p in path.parent.glob("." + path.name + ".*")]
        try:
            doc = yaml.safe_load(path.read_text()) if path.exists() else None
            # Whole: the format, a round that was reached, a filler as long as its save said.
            ok = doc is None or (doc["slamcal_daemon_state"] == 1 and doc["state"]["round"] <= r
                                 and len(doc["state"]["filler"]) == 200 + (doc["state"]["save"] % 50) * 40)
            error = None
        except Exception as exc:
            ok, error = False, repr(exc)[:200]
        results.append({"ok": bool(ok), "error": error, "temps": len(temps),
                        "round": None if not ok or doc is None else doc["state"]["round"],
                        "save": None if not ok or doc is None else doc["state"]["save"]})
    print(json.dumps(results))
""")


def test_the_state_file_survives_sigkill_during_saves(rover_config, scene, scene_calibration, tmp_path):
    state_file = tmp_path / "robot.state.yaml"
    rounds = 60
    proc = subprocess.run([sys.executable, "-c", HAMMER, str(rover_config.source), str(state_file), str(rounds)],
                          cwd=tmp_path, env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    bad = [r for r in results if not r["ok"]]
    killed_mid_write = sum(1 for r in results if r["temps"])
    print(f"\nstate file: {rounds} SIGKILLs during saves, {len(bad)} corrupt, {killed_mid_write} left a temporary "
          f"(killed mid-write), saves per round up to {max(r['save'] or 0 for r in results)}")
    assert not bad, bad[:3]
    # The hammer really hit: kills landed mid-write, and saves completed in most rounds (a round the
    # machine gave too little time leaves the previous round's file, which is the point: old or new).
    fresh = sum(1 for r, res in enumerate(results) if res["round"] == r)
    assert killed_mid_write > 0 and fresh >= rounds // 2, (killed_mid_write, fresh)
    # Each save replaces the file by a rename (a new inode), never writes into it.
    est = PassThroughEstimator(rover_config)
    daemon = dm.Daemon(rover_config, est, zio.Keys("x"), None, state_file)
    inode = state_file.stat().st_ino
    assert daemon.save_state(est.state()) and state_file.stat().st_ino != inode
    # A temporary a kill left behind is removed when the daemon starts; the state is restored.
    (tmp_path / f".{state_file.name}.stale.tmp").write_text("half a stat")
    with running_daemon(rover_config, tmp_path, state_file=state_file) as run:
        client = Client(run.endpoint, run.keys)
        try:
            status = client.status_where(lambda s: True)
        finally:
            client.close()
    assert status["restored"] is True
    assert not list(tmp_path.glob(f".{state_file.name}.*"))


def _connect(proc: subprocess.Popen, port: int, keys: zio.Keys) -> Client:
    wait_listening(proc, port, timeout=30.0)
    return Client(f"tcp/127.0.0.1:{port}", keys, wait_match=15.0)


def test_slamcal_run_killed_with_sigkill_restarts_from_its_state(rover_config, scene, scene_calibration, tmp_path):
    state_file = tmp_path / "run.state.yaml"
    keys = zio.Keys(rover_config.daemon.prefix)
    rng = random.Random(4)
    t = 100.0
    saves = []
    for round_ in range(3):
        port = free_port()
        proc = start_run(rover_config.source, scene_calibration, port, state_file, tmp_path)
        try:
            client = _connect(proc, port, keys)
            try:
                first_joint = lambda _: bool(client.status_where(  # noqa: E731 - one process per round
                    lambda s: s["inputs"]["joint_states"]["received"] >= 1, timeout=10))
                stamps = _stream(client, scene, t, 20, prime=first_joint)
                got = _answers(client, stamps)
                # A save that holds these answers: statuses queue up, so first one that counts
                # the 20 answers, then one whose save counter moved on after it.
                after = client.status_where(lambda s: s["outputs"].get("footprint/pose", 0) >= 20, timeout=10)
                status = client.status_where(lambda s: s["state_saves"] > after["state_saves"], timeout=10)
                # Keep it busy, then kill it at a random moment (state saves every 0.2 s).
                more = _stream(client, scene, t + 1.0, int(rng.uniform(3, 30)))
            finally:
                client.close()
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == -signal.SIGKILL
        assert len(got) == 20 and max(scene.error(a) for a in got.values()) < TOL, round_
        assert round_ == 0 or status["restored"] is True
        doc = yaml.safe_load(state_file.read_text())  # never corrupt
        assert doc["slamcal_daemon_state"] == 1 and doc["estimator"] == "OnlineEstimator"
        saves.append(doc["state"]["poses"])
        t += 5.0 + len(more) / RATE
    assert saves == sorted(saves) and saves[-1] > saves[0]
