"""Daemon benchmark: answer latency beside a bare Zenoh hop, solver cost over an hour, resident memory.

On the shipped simulator (Pepper, ``drift``: ordinary work while the strap
slips), with ``slamcal run``'s machinery (``estimator.wire.daemon.run_daemon``,
online estimator) in this process on real Zenoh over loopback, measured in
one run:

(a) **Latency**: a peer publishes a device pose and waits for its footprint
    (p50, p99, max), beside a bare Zenoh hop measured alternately with it: the
    same peer publishes the same device-pose bytes to an echo peer, whose
    callback publishes a payload of the footprint's size straight back. Poses
    go out at ``--pace`` Hz with the session's joint states and odometry
    between them (the floor once first), so the estimator takes keyframes and
    solves in the background as it does in use. Ratio: daemon / bare hop.
(b) **Solver cost** over ``--duration`` s (an hour by default) of 30 Hz
    input: the session replayed into the daemon at ``--rate`` x real time,
    every stream (``--via daemon``, the default), or fed to ``OnlineEstimator``
    directly through ``estimator.solve.online.run_online`` (``--via estimator``:
    no Zenoh, solves inline). Per keyframe update (factors + iSAM2 + reading
    the estimate; wall and solver-thread CPU time) and per device pose answer
    (``on_device_pose``), the last ten minutes of session time against the
    first ten (ratio). Wall times through the daemon include waiting for the
    GIL behind the worker and the replay; the CPU column does not.
(c) **Resident memory** (``VmRSS``) before (b), after its first ten minutes
    and at its end.

Both peers and the daemon share this process (and its GIL): the bare hop
pays the same, so the ratio is what the daemon adds. The daemon runs with
its navigation map (``<prefix>/tf`` re-sent at ``nav.tf_rate``, ``/pose``),
as ``slamcal run`` does; ``--no-nav`` leaves it out (the same run without it,
for the ratio).

With ``--ros-profile bridge|rmw_zenoh`` the daemon and the peers use that
profile's keys (under rmw_zenoh: graph tokens, and the 33-byte attachment on
every footprint): what the profile costs on the per-pose path.

``--dashboard``: (a) again, in the same run, with a ``slamcal dashboard``
process attached to the daemon (connected to its endpoint, subscribed to what
it publishes, one page viewing the robot over a WebSocket, from a process of
its own), with a bare subscriber process on the same keys instead (the
control: what any one more subscriber costs) and with neither, in turn
(``--dashboard-rounds`` of each); the daemon's latency with / without. (The
dashboard hears the slamcal profile's keys: ``--ros-profile slamcal`` only.)

Usage: python scripts/bench_daemon.py [--duration 3600] [--via daemon|estimator] [--rate 20]
       [--poses 600] [--pace 30] [--seed 0] [--out DIR] [--ros-profile slamcal|bridge|rmw_zenoh] [--no-nav]
       [--dashboard [--dashboard-rounds 3]]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import dataclasses
import http.client
import json
import math
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.interface import DevicePose, FootprintEstimate
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session
from estimator.sim.simulate import SimOptions, simulate
from estimator.solve.online import OnlineEstimator, run_online
from estimator.wire import daemon as dm
from estimator.wire import replay as zt
from estimator.wire import ros
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_localizer

WINDOW = 600.0  # s of session time compared at each end of (b)
WARMUP = 20  # round trips of (a) not counted (routes and caches settle)
NAV = True  # the daemon runs its navigation map (--no-nav: without)


def rss_mb() -> float:
    """Resident set size of this process [MB] (``/proc/self/status`` VmRSS; the peak from ``resource`` elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def session_folder(out: Path, seed: int, duration: float) -> tuple[Path, bool]:
    """A Pepper ``drift`` session of ``duration`` s (simulated once, reused from ``out``)."""
    folder = out / f"pepper-drift-{seed}-{duration:g}s"
    reused = (folder / "session").exists()
    if not reused:
        simulate("pepper", "drift", seed, folder, SimOptions(duration=duration))
    return folder, reused


PROFILE = "slamcal"  # --ros-profile


def loopback(config: Config, status_period: float = 0.5) -> Config:
    """The session's config on loopback only (no multicast), with a quicker status, on the ``--ros-profile``."""
    return dataclasses.replace(
        config,
        zenoh=dataclasses.replace(config.zenoh, multicast_scouting=False, connect=(), listen=()),
        daemon=dataclasses.replace(config.daemon, status_period=status_period),
        ros=dataclasses.replace(config.ros, profile=PROFILE),
    )


class TimedEstimator(OnlineEstimator):
    """``OnlineEstimator`` that logs each keyframe update and each answer into preallocated arrays.

    ``marks``: session stamps at which to read the resident memory (once each,
    on the solve path).
    """

    def __init__(self, config: Config, calibration: Calibration | None, capacity: int, keyframes: int,
                 marks: tuple[float, ...] = (), background: bool = True) -> None:
        self.answer_log = np.full((capacity, 3), np.nan)  # (stamp, wall s, thread CPU s)
        self.update_log = np.full((keyframes, 3), np.nan)  # (stamp, wall s, thread CPU s)
        self.n_answers = 0
        self.n_updates = 0
        self.marks = {float(m): None for m in marks}
        super().__init__(config, calibration, background=background)

    def on_device_pose(self, pose: DevicePose) -> FootprintEstimate:
        t0, c0 = time.perf_counter(), time.thread_time()
        answer = super().on_device_pose(pose)
        i = self.n_answers
        if i < len(self.answer_log):
            self.answer_log[i] = (pose.stamp, time.perf_counter() - t0, time.thread_time() - c0)
            self.n_answers = i + 1
        return answer

    def _add_keyframe(self, kf: Any) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        super()._add_keyframe(kf)
        i = self.n_updates
        if i < len(self.update_log):
            self.update_log[i] = (kf.stamp, time.perf_counter() - t0, time.thread_time() - c0)
            self.n_updates = i + 1
        for m, v in self.marks.items():
            if v is None and kf.stamp >= m:
                self.marks[m] = rss_mb()


class DaemonRun:
    """``run_daemon`` on a free loopback port in a thread (``with``: up on entry, stopped on exit)."""

    def __init__(self, config: Config, estimator: Any) -> None:
        self.config = config
        self.estimator = estimator
        self.endpoint = f"tcp/127.0.0.1:{zio.free_port()}"
        self.keys = zio.Keys(config.daemon.prefix)
        self._stop = threading.Event()
        self._ready = threading.Event()
        self.box: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._target, name="bench-daemon", daemon=True)

    def _target(self) -> None:
        try:
            nav = make_localizer(self.config) if NAV else None
            self.box["report"] = dm.run_daemon(self.config, self.estimator, listen=[self.endpoint], state_file="",
                                               stop_event=self._stop, ready=self._ready, nav=nav)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            self.box["error"] = exc
            self._ready.set()

    def __enter__(self) -> DaemonRun:
        self._thread.start()
        if not self._ready.wait(20) or "error" in self.box:
            raise RuntimeError(f"the daemon did not come up: {self.box.get('error')}")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(20)
        if "error" in self.box:
            raise self.box["error"]

    @property
    def report(self) -> dm.DaemonReport:
        return self.box["report"]


def _wait_matching(publishers: list[Any], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in publishers):
        if time.monotonic() > deadline:
            raise RuntimeError("bench_daemon: no subscriber matched the benchmark's publishers")
        time.sleep(0.01)


def _percentiles(ms: np.ndarray) -> tuple[float, float, float]:
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99)), float(ms.max())


# ------------------------------------------------------------------ (a) latency


def measure_latency(folder: Path, poses_n: int, pace: float,
                    attach: Callable[[str, str], AbstractContextManager[Any]] | None = None) -> dict[str, Any]:
    """Round trips pose -> footprint (the daemon) and ping -> pong (an echo peer), alternately.

    ``attach(endpoint, prefix)``: a context entered once the daemon is up and
    left after the round trips (``dashboard_attached``); what it yields is
    returned as ``attached``.
    """
    config = loopback(Config.from_yaml(folder / "config.yaml"))
    calibration = read_calibration(folder / "truth" / "extrinsic.yaml")
    samples = read_session(folder / "session", config)
    n = min(len(samples), poses_n + WARMUP)
    t, q = poses.to_tq(samples.map_T_device[:n])
    pose_bytes = [msgs.encode_pose_stamped(float(samples.stamps[k]), samples.map_frame, t[k], q[k]) for k in range(n)]
    names = list(samples.joint_names)
    joint_bytes = [msgs.encode_joint_state(float(samples.stamps[k]), names, samples.joint_positions[k])
                   for k in range(n)]
    odom_bytes: list[bytes] = []
    if samples.odom_T_footprint is not None:
        to, qo = poses.to_tq(samples.odom_T_footprint[:n])
        odom_bytes = [msgs.encode_odometry(float(samples.stamps[k]), "odom", config.robot.footprint_frame, to[k], qo[k])
                      for k in range(n)]
    floor = None if samples.floor is None else msgs.encode_plane(samples.floor[0])
    # The echo's reply: a footprint message, as big as the daemon's.
    reply = msgs.encode_pose_with_covariance(1.0, samples.map_frame, t[0], q[0], np.eye(6) * 1e-4)

    estimator = OnlineEstimator(config, calibration)
    echo_ep = f"tcp/127.0.0.1:{zio.free_port()}"
    with DaemonRun(config, estimator) as run, \
            (attach(run.endpoint, run.keys.prefix) if attach else nullcontext()) as attached:
        echo = zio.open_session(config.zenoh, listen=[echo_ep])
        client = zio.open_session(config.zenoh, connect=[run.endpoint, echo_ep])
        entities: list[Any] = []
        try:
            enc = zio.cdr_encoding(msgs.POSE_WITH_COVARIANCE)
            pong_pub = echo.declare_publisher("bench/echo/pong", encoding=enc,
                                              congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            entities.append(pong_pub)
            entities.append(echo.declare_subscriber("bench/echo/ping", lambda s: pong_pub.put(reply)))
            pongs: queue.SimpleQueue[float] = queue.SimpleQueue()
            footprints: queue.SimpleQueue[float] = queue.SimpleQueue()
            entities.append(client.declare_subscriber("bench/echo/pong", lambda s: pongs.put(time.perf_counter())))
            names = ros.Profile(run.keys, config.ros)
            entities.append(client.declare_subscriber(names.key(zio.FOOTPRINT_POSE),
                                                      lambda s: footprints.put(time.perf_counter())))
            ping = client.declare_publisher("bench/echo/ping", encoding=zio.cdr_encoding(msgs.POSE_STAMPED))
            pubs = {k: client.declare_publisher(names.key(k), encoding=zio.cdr_encoding(zio.KEY_TYPES[k]))
                    for k in zio.INPUT_KEYS}
            entities += [ping, *pubs.values()]
            _wait_matching([ping, *pubs.values()])
            if floor is not None:
                pubs[zio.FLOOR].put(floor)
            time.sleep(0.2)  # the floor is in before the first pose
            bare, daemon = [], []
            period = 1.0 / pace if pace > 0 else 0.0

            def robot_side(k: int) -> None:
                if k < n:
                    pubs[zio.JOINT_STATES].put(joint_bytes[k])
                    if odom_bytes:
                        pubs[zio.ODOM].put(odom_bytes[k])

            robot_side(0)
            time.sleep(0.05)
            next_tick = time.perf_counter()
            for k in range(n):
                # Alternate which goes first; the next pose's joints and odometry go out after both,
                # so that the daemon takes them in while this loop waits for its tick.
                order = ("bare", "daemon") if k % 2 == 0 else ("daemon", "bare")
                for which in order:
                    sent = time.perf_counter()
                    if which == "bare":
                        ping.put(pose_bytes[k])
                        bare.append(pongs.get(timeout=5.0) - sent)
                    else:
                        pubs[zio.DEVICE_POSE].put(pose_bytes[k])
                        daemon.append(footprints.get(timeout=5.0) - sent)
                robot_side(k + 1)
                if period:
                    next_tick += period
                    delay = next_tick - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
        finally:
            zio.close_quietly(*entities, client, echo)
    status = run.report.last_status
    return {
        "n": n - WARMUP if n > WARMUP else n,
        "bare_ms": np.asarray(bare[WARMUP:] if n > WARMUP else bare) * 1e3,
        "daemon_ms": np.asarray(daemon[WARMUP:] if n > WARMUP else daemon) * 1e3,
        "in_daemon": status.get("latency_ms", {}),
        "keyframes": estimator.keyframes,
        "payloads": (len(pose_bytes[0]), len(reply)),
        "attached": attached,
    }


# ------------------------------------------------------------------ (a) with a dashboard attached


def _get_json(port: int, path: str) -> Any:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
    try:
        conn.request("GET", path)
        return json.loads(conn.getresponse().read())
    finally:
        conn.close()


@contextmanager
def dashboard_attached(endpoint: str, prefix: str) -> Iterator[dict[str, Any]]:
    """``slamcal dashboard`` connected to the daemon, hearing it, and one page viewing the robot.

    Yields a dict that counts the messages the page got, by type.
    """
    port = zio.free_port()
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "estimator.cli", "dashboard", "--no-multicast",
                             "--connect", endpoint, "--prefix", prefix, "--http", f"127.0.0.1:{port}"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    got: dict[str, Any] = {"messages": collections.Counter()}
    page: subprocess.Popen | None = None
    try:
        deadline = time.monotonic() + 30.0
        while True:  # up, and hearing the daemon's status
            if proc.poll() is not None:
                raise RuntimeError(f"bench_daemon: slamcal dashboard exited: {proc.communicate()[1][-500:]}")
            try:
                if any(r["prefix"] == prefix and r["status_age_s"] is not None
                       for r in _get_json(port, "/api/fleet")["robots"]):
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("bench_daemon: the dashboard never heard the daemon")
            time.sleep(0.1)

        # The page: a WebSocket client viewing the robot, in a process of its own (not on this one's GIL).
        page = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--page-client",
                                 f"http://127.0.0.1:{port}/ws", prefix],
                                env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        if page.stdout.readline().strip() != "viewing":
            raise RuntimeError("bench_daemon: the page client did not connect")
        time.sleep(0.5)
        yield got
    finally:
        if page is not None:
            out, _ = page.communicate("", timeout=10.0)  # stdin closed: it prints its counts and ends
            got["messages"].update(json.loads(out or "{}"))
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def page_client(url: str, prefix: str) -> int:
    """A dashboard page without a browser: view ``prefix`` until stdin closes, then print the messages by type."""
    import aiohttp

    counts: collections.Counter[str] = collections.Counter()

    async def view() -> None:
        loop = asyncio.get_running_loop()
        closed = loop.run_in_executor(None, sys.stdin.read)
        async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
            await ws.send_str(json.dumps({"type": "view", "prefix": prefix}))
            print("viewing", flush=True)
            while not closed.done():
                try:
                    msg = await ws.receive(timeout=0.2)
                except TimeoutError:
                    continue
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                counts[json.loads(msg.data)["type"]] += 1

    asyncio.run(view())
    print(json.dumps(counts), flush=True)
    return 0


@contextmanager
def subscriber_attached(endpoint: str, prefix: str) -> Iterator[dict[str, Any]]:
    """The control: a bare Zenoh subscriber process on the keys the dashboard hears, doing nothing with them."""
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--bare-subscriber", endpoint, prefix],
                            env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if proc.stdout.readline().strip() != "subscribed":
            raise RuntimeError("bench_daemon: the bare subscriber did not come up")
        time.sleep(0.5)
        yield {}
    finally:
        proc.communicate("", timeout=10.0)


def bare_subscriber(endpoint: str, prefix: str) -> int:
    """Subscribe to what the dashboard subscribes to, count the samples, until stdin closes."""
    from estimator.wire.fleet import KINDS

    zs = zio.open_session(dataclasses.replace(Config().zenoh, multicast_scouting=False), connect=[endpoint])
    heard = [0]
    subs = [zs.declare_subscriber(f"{prefix}/{kind}", lambda s: heard.__setitem__(0, heard[0] + 1)) for kind in KINDS]
    deadline = time.monotonic() + 10.0
    while heard[0] == 0 and time.monotonic() < deadline:  # hearing the daemon (its status comes every 0.5 s)
        time.sleep(0.05)
    print("subscribed", flush=True)
    sys.stdin.read()
    zio.close_quietly(*subs, zs)
    return 0


def compare_dashboard(folder: Path, poses_n: int, pace: float, first: dict[str, Any],
                      rounds_n: int) -> tuple[float, float]:
    """(a) again with a dashboard attached, with a bare subscriber (the control) and with neither, in turn.

    ``first``: the first round with neither. Returns the dashboard's ratios to neither (p50, p99).
    """
    names = ("neither", "a bare subscriber", "a dashboard")
    attach = {"neither": None, "a bare subscriber": subscriber_attached, "a dashboard": dashboard_attached}
    rounds: dict[str, list[np.ndarray]] = {name: [] for name in names}
    rounds["neither"].append(first["daemon_ms"])
    pushed: collections.Counter[str] = collections.Counter()
    order = [n for _ in range(rounds_n) for n in names][1:]
    for name in order:
        lat = measure_latency(folder, poses_n, pace, attach[name])
        rounds[name].append(lat["daemon_ms"])
        if name == "a dashboard":
            pushed.update(lat["attached"]["messages"])
    print(f"(a) with a dashboard attached (slamcal dashboard connected to the daemon, one page viewing the robot from "
          f"a process of its own), with a bare subscriber process instead (the control: any one more subscriber), "
          f"and with neither; {rounds_n} rounds of each in turn, {poses_n} round trips each:")
    print(f"    {'daemon (device pose -> footprint), with':<46} {'p50 [ms]':>9} {'p99 [ms]':>9} {'max [ms]':>9}")
    stats = {}
    for name in names:
        ms = np.concatenate(rounds[name])
        stats[name] = _percentiles(ms)
        per_round = ", ".join(f"{np.percentile(r, 50):.3f}" for r in rounds[name])
        print(f"    {name:<46} {stats[name][0]:>9.3f} {stats[name][1]:>9.3f} {stats[name][2]:>9.3f}"
              f"   (p50 per round: {per_round})")
    r50 = _ratio(stats["a dashboard"][0], stats["neither"][0])
    r99 = _ratio(stats["a dashboard"][1], stats["neither"][1])
    c50 = _ratio(stats["a bare subscriber"][0], stats["neither"][0])
    c99 = _ratio(stats["a bare subscriber"][1], stats["neither"][1])
    print(f"    ratio with a dashboard / neither: p50 {r50:.2f}x, p99 {r99:.2f}x (a bare subscriber / neither: "
          f"p50 {c50:.2f}x, p99 {c99:.2f}x); the page got {sum(pushed.values())} messages "
          f"({', '.join(f'{k} {n}' for k, n in sorted(pushed.items()))})")
    return r50, r99


# ------------------------------------------------------------------ (b) solver cost


def run_hour(folder: Path, via: str, rate: float, window: float) -> dict[str, Any]:
    """The long session through the daemon (replayed) or straight into the estimator; logs and memory."""
    config = loopback(Config.from_yaml(folder / "config.yaml"))
    calibration = read_calibration(folder / "truth" / "extrinsic.yaml")
    info: dict[str, Any] = {"via": via}
    samples = read_session(folder / "session", config) if via == "estimator" else None
    if samples is not None:
        t_first, t_last, n_poses = float(samples.stamps[0]), float(samples.stamps[-1]), len(samples)
    else:
        from estimator.sim.simulate import load_truth

        stamps = load_truth(folder).stamps
        t_first, t_last, n_poses = float(stamps[0]), float(stamps[-1]), len(stamps)
    duration = t_last - t_first
    n_kf = int(duration / config.daemon.keyframe_interval) + 100
    est = TimedEstimator(config, calibration, n_poses + 100, n_kf, marks=(t_first + window,),
                         background=(via == "daemon"))
    info["rss_start"] = rss_mb()
    t0 = time.perf_counter()
    if samples is not None:
        run_online(samples, config, calibration, estimator=est)
        info["wall"] = time.perf_counter() - t0
        info["answered"] = est.n_answers
    else:
        with DaemonRun(config, est) as run:
            zs = zio.open_session(config.zenoh, connect=[run.endpoint])
            got = [0]
            names = ros.Profile(run.keys, config.ros)
            sub = zs.declare_subscriber(names.key(zio.FOOTPRINT_POSE), lambda s: got.__setitem__(0, got[0] + 1))
            try:
                result = zt.replay(folder / "session", run.keys, rate, zs, wait_subscribers=10.0, ros=config.ros)
                published = result.counts.get(names.name(zio.DEVICE_POSE) if names.ros_profile else zio.DEVICE_POSE, 0)
                seen, quiet = -1, time.monotonic()
                while got[0] < published and time.monotonic() - quiet < 5.0:
                    if got[0] != seen:
                        seen, quiet = got[0], time.monotonic()
                    time.sleep(0.05)
                info["wall"] = time.perf_counter() - t0
                info["replay_s"] = result.duration
            finally:
                zio.close_quietly(sub, zs)
            est.close()  # the solver thread (run_daemon closes it too)
        status = run.report.last_status
        info["answered"] = got[0]
        info["published"] = published
        info["rejected"] = status.get("rejected", {})
        info["queue_full"] = sum(v.get("queue_full", 0) for v in info["rejected"].values())
        info["in_daemon"] = status.get("latency_ms", {})
    info["rss_end"] = rss_mb()
    info["rss_mid"] = est.marks[t_first + window]
    info["duration"] = duration
    info["poses"] = n_poses
    info["answers"] = est.answer_log[: est.n_answers]
    info["updates"] = est.update_log[: est.n_updates]
    info["t_first"], info["t_last"] = t_first, t_last
    info["solver_failures"] = est.solver_failures
    info["rebuilds"] = est.rebuilds
    info["dropped_keyframes"] = est.dropped_keyframes
    info["factor_slots"] = None if est._smoother is None else int(est._smoother.getFactors().size())
    return info


def _window_stats(log: np.ndarray, lo: float, hi: float, column: int) -> np.ndarray:
    sel = (log[:, 0] >= lo) & (log[:, 0] < hi)
    return log[sel, column]


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.nan


# ------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print figures and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3600.0, help="session length of (b) [s] (default one hour)")
    parser.add_argument("--via", choices=("daemon", "estimator"), default="daemon",
                        help="(b): replay into the daemon over Zenoh, or run_online straight into the estimator")
    parser.add_argument("--rate", type=float, default=20.0, help="(b) --via daemon: replay speed [x real time]")
    parser.add_argument("--poses", type=int, default=600, help=f"(a): round trips measured (after {WARMUP} warm-up)")
    parser.add_argument("--pace", type=float, default=30.0, help="(a): device poses per second (0: back to back)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed")
    parser.add_argument("--out", type=Path, default=None, help="folder for the sessions (default: a temp folder)")
    parser.add_argument("--ros-profile", choices=ros.PROFILES, default="slamcal",
                        help="the keys the daemon and the peers use (default slamcal)")
    parser.add_argument("--no-nav", action="store_true",
                        help="the daemon without its navigation map (<prefix>/tf, /pose): for the ratio")
    parser.add_argument("--dashboard", action="store_true",
                        help="(a) also with a slamcal dashboard attached, alternately with and without")
    parser.add_argument("--dashboard-rounds", type=int, default=3, metavar="N",
                        help="--dashboard: rounds of (a) with a dashboard, with a bare subscriber and with neither "
                             "(default 3 each)")
    parser.add_argument("--page-client", nargs=2, metavar=("URL", "PREFIX"), help=argparse.SUPPRESS)
    parser.add_argument("--bare-subscriber", nargs=2, metavar=("EP", "PREFIX"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.page_client:
        return page_client(*args.page_client)
    if args.bare_subscriber:
        return bare_subscriber(*args.bare_subscriber)
    if args.dashboard and args.ros_profile != "slamcal":
        parser.error("--dashboard: the dashboard hears the slamcal profile's keys; use --ros-profile slamcal")
    global PROFILE, NAV
    PROFILE = args.ros_profile
    NAV = not args.no_nav
    print(f"daemon {'with' if NAV else 'without'} its navigation map (<prefix>/tf at nav.tf_rate, /pose)")
    out = args.out or Path(tempfile.mkdtemp(prefix="slamcal-bench-daemon-"))
    rss_process = rss_mb()

    # (a)
    short = max(20.0, (args.poses + WARMUP) / 30.0 + 5.0)
    lat_folder, _ = session_folder(out, args.seed, short)
    lat = measure_latency(lat_folder, args.poses, args.pace)
    b50, b99, bmax = _percentiles(lat["bare_ms"])
    d50, d99, dmax = _percentiles(lat["daemon_ms"])
    ind = lat["in_daemon"]
    print(f"profile {PROFILE}")
    print(f"(a) latency, {lat['n']} round trips at {args.pace:g} Hz (joint states and odometry streaming, "
          f"online estimator, {lat['keyframes']} keyframes solved meanwhile), payloads {lat['payloads'][0]} B out, "
          f"{lat['payloads'][1]} B back:")
    print(f"    {'path':<46} {'p50 [ms]':>9} {'p99 [ms]':>9} {'max [ms]':>9}")
    print(f"    {'bare Zenoh hop (publish -> echo -> back)':<46} {b50:>9.3f} {b99:>9.3f} {bmax:>9.3f}")
    print(f"    {'daemon (device pose -> footprint)':<46} {d50:>9.3f} {d99:>9.3f} {dmax:>9.3f}")
    if ind.get("p50") is not None:
        print(f"    {'inside the daemon (status latency_ms)':<46} {ind['p50']:>9.3f} {ind['p99']:>9.3f} "
              f"{ind['max']:>9.3f}")
    lat_p50, lat_p99 = _ratio(d50, b50), _ratio(d99, b99)
    print(f"    ratio daemon / bare hop: p50 {lat_p50:.2f}x, p99 {lat_p99:.2f}x "
          f"(the daemon adds {d50 - b50:.3f} ms at p50)")
    dash_ratios = (compare_dashboard(lat_folder, args.poses, args.pace, lat, args.dashboard_rounds)
                   if args.dashboard else None)

    # (b)
    folder, reused = session_folder(out, args.seed, args.duration)
    window = min(WINDOW, args.duration / 3.0)
    info = run_hour(folder, args.via, args.rate, window)
    duration = info["duration"]
    if args.via == "daemon":
        how = (f"replayed into the daemon over Zenoh at {args.rate:g}x (achieved "
               f"{duration / max(info['replay_s'], 1e-9):.1f}x; {info['answered']} / {info['published']} poses "
               f"answered, {info['queue_full']} queue_full rejections, rejected {info['rejected'] or '{}'})")
    else:
        how = (f"fed to OnlineEstimator through estimator.solve.online.run_online (no Zenoh), "
               f"{duration / max(info['wall'], 1e-9):.0f}x real time")
    print(f"(b) solver cost over {duration:.0f} s of 30 Hz input ({info['poses']} poses, {len(info['updates'])} "
          f"keyframe updates; session {'reused' if reused else 'simulated'}): {how}")
    lo = (info["t_first"], info["t_first"] + window)
    hi = (info["t_last"] - window, info["t_last"] + 1.0)
    print(f"    {'':<14} {'keyframe updates [ms]':>45}   {'answers, on_device_pose [us]':>37}")
    print(f"    {'':<14} {'n':>6} {'wall mean':>10} {'p50':>7} {'p99':>7} {'max':>7} {'cpu mean':>9}   "
          f"{'n':>6} {'wall mean':>10} {'p99':>7} {'cpu mean':>9}")
    stats = {}
    for name, (a, b) in ((f"first {window:.0f} s", lo), (f"last {window:.0f} s", hi)):
        wall = _window_stats(info["updates"], a, b, 1) * 1e3
        cpu = _window_stats(info["updates"], a, b, 2) * 1e3
        ans = _window_stats(info["answers"], a, b, 1) * 1e6
        ans_cpu = _window_stats(info["answers"], a, b, 2) * 1e6
        stats[name[:4]] = (wall, cpu, ans, ans_cpu)
        print(f"    {name:<14} {len(wall):>6} {wall.mean():>10.3f} {np.percentile(wall, 50):>7.3f} "
              f"{np.percentile(wall, 99):>7.3f} {wall.max():>7.2f} {cpu.mean():>9.3f}   {len(ans):>6} "
              f"{ans.mean():>10.1f} {np.percentile(ans, 99):>7.1f} {ans_cpu.mean():>9.1f}")
    (w0, c0, a0, ac0), (w1, c1, a1, ac1) = stats["firs"], stats["last"]
    upd_ratio = _ratio(w1.mean(), w0.mean())
    print(f"    ratio last / first: update wall mean {upd_ratio:.2f}, p99 "
          f"{_ratio(np.percentile(w1, 99), np.percentile(w0, 99)):.2f}, cpu mean {_ratio(c1.mean(), c0.mean()):.2f}; "
          f"answer wall mean {_ratio(a1.mean(), a0.mean()):.2f}, cpu mean {_ratio(ac1.mean(), ac0.mean()):.2f}")
    allw = info["updates"][:, 1] * 1e3
    print(f"    whole run: update mean {allw.mean():.3f} ms, max {allw.max():.1f} ms "
          f"(includes the smoother's compactions: {info['rebuilds']} rebuilds, {info['solver_failures']} failures, "
          f"{info['dropped_keyframes']} keyframes dropped); factor slots at the end {info['factor_slots']}")

    # (c)
    r0, r_mid, r1 = info["rss_start"], info["rss_mid"], info["rss_end"]
    mid = f"{r_mid:.1f} MB" if r_mid is not None else "n/a"
    growth = f"{r1 - r_mid:+.1f} MB" if r_mid is not None else "n/a"
    print(f"(c) resident memory (VmRSS): process start {rss_process:.1f} MB; (b) start {r0:.1f} MB, after its first "
          f"{window:.0f} s {mid}, end {r1:.1f} MB: end / start {_ratio(r1, r0):.3f}, end - after first window {growth}")
    dash = "" if dash_ratios is None else (f"; latency with / without a dashboard p50 {dash_ratios[0]:.2f}x "
                                           f"p99 {dash_ratios[1]:.2f}x")
    print(f"ratios: latency daemon / bare hop p50 {lat_p50:.2f}x p99 {lat_p99:.2f}x; solver update last / first "
          f"wall {upd_ratio:.2f} cpu {_ratio(c1.mean(), c0.mean()):.2f}; memory end / start {_ratio(r1, r0):.3f}{dash}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
