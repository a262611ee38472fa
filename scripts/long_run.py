"""Long run of the daemon: memory and per-keyframe update times over an hour of input.

A simulated Pepper session (``drift``: head sweeps, base turns and drives,
the strap slipping; device poses at 30 Hz, joint states at 100 Hz, odometry at
50 Hz, the floor at 1 Hz) is replayed over Zenoh at ``--rate`` times real
time into ``slamcal run``'s daemon (the online estimator) in a child process,
which is watched from outside:

- **memory**: the child's resident set size (``/proc/PID/status`` VmRSS),
  sampled twice a second; "start" is the median over 5-10 % of the run (the
  solver's window is full by then), "end" the median over the last 5 %;
- **update time**: the wall time of every keyframe update of the fixed-lag
  smoother (``OnlineEstimator.solve_seconds``, the samples behind
  ``health()["solve_ms_mean"]`` / ``["solve_ms_max"]``; the child keeps all of
  them, not only the last 2000): median, p99, max and max / median;
- **why an update was slow**: the updates over 4x the median wall time, and
  how many of them the OS preempted (an involuntary context switch of the
  solver thread: it waited for a CPU, it did not compute longer);
- **keeping up**: answers received / device poses sent, the replay's speed
  against the asked rate, the daemon's queue depth, pending and dropped
  keyframes (from its status), the answer latency inside the daemon.

Prints the figures; exit status 1 when a goal is missed (memory growth
< 20 MB, no update slower than 10x the median, every pose answered, no
keyframe dropped).

Why these goals: the daemon runs for as long as the robot works, unattended.
Its memory must level off once the smoother's window is full (a steady leak
shows as growth between the start and the end of the hour; 20 MB leaves room
for allocator noise, not for a leak that would reach gigabytes in days). A
fixed-lag smoother's work per update must not grow with the session: the
window slides, so the slowest update stays within 10x the median (a
solve that grows with history shows here long before it stalls the
keyframes). And keeping up means nothing is lost: every device pose gets its
footprint and no keyframe is dropped.

Usage: python scripts/long_run.py [--minutes 60] [--rate 12] [--seed 0] [--out DIR] [--session DIR]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import queue
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout that is not pip-installed
    sys.path.insert(0, str(ROOT))

MEMORY_GOAL_MB = 20.0
UPDATE_RATIO_GOAL = 10.0
SLOW_FACTOR = 4.0  # an update this many times the median wall time counts as slow (its cause is reported)


@dataclass
class LongRunResult:
    """The figures of one long run."""

    session_s: float  # s of session time replayed
    rate: float  # asked replay speed (x real time)
    achieved_rate: float  # session seconds per wall second of the replay
    device_poses: int
    answered: int
    rss_first_mb: float  # at the first sample (daemon up, nothing received)
    rss_start_mb: float  # median over 5-10 % of the run
    rss_end_mb: float  # median over the last 5 %
    rss_peak_mb: float
    updates: int
    update_ms_median: float
    update_ms_p99: float
    update_ms_max: float
    update_max_at_s: float  # s of session time (from the first keyframe) of the slowest update
    update_cpu_ms_median: float  # the solver thread's own CPU time per update (no waits for the GIL)
    update_cpu_ms_max: float
    update_cpu_ms_next: float  # the second slowest
    gc_max_ms: float  # the longest garbage collection (generation 1 or 2) in the daemon
    daemon_cpu_s: float  # CPU time the daemon process used over the replay (user + system)
    rejected: dict[str, dict[str, int]]  # the daemon's rejections by key and reason (queue_full: fell behind)
    queue_depth_max: int
    pending_keyframes_max: int
    dropped_keyframes: int
    solver_failures: int
    latency_ms_p99_max: float  # the worst p99 the status reported (in-daemon answer latency)
    horizontal_rms_m: float | None  # footprint error against the truth (a simulated session)
    rebuilds: int = 0  # smoother rebuilds (failures, empty-slot compactions), from the status
    slow_updates: int = 0  # updates slower than SLOW_FACTOR x the median (wall time)
    slow_preempted: int = 0  # of those, how many the OS preempted (an involuntary context switch)
    rss_samples: list[tuple[float, float]] = field(default_factory=list)  # (wall s, MB)

    @property
    def rss_growth_mb(self) -> float:
        return self.rss_end_mb - self.rss_start_mb

    @property
    def update_ratio(self) -> float:
        return self.update_ms_max / self.update_ms_median if self.update_ms_median > 0 else math.inf

    @property
    def cores(self) -> float:
        """CPU cores the daemon kept busy on average while the session was replayed."""
        return self.daemon_cpu_s / max(self.session_s / max(self.achieved_rate, 1e-9), 1e-9)

    @property
    def update_cpu_ratio(self) -> float:
        return self.update_cpu_ms_max / self.update_cpu_ms_median if self.update_cpu_ms_median > 0 else math.inf

    def goals_met(self) -> bool:
        return (self.rss_growth_mb < MEMORY_GOAL_MB and self.update_ratio <= UPDATE_RATIO_GOAL
                and self.answered == self.device_poses and self.dropped_keyframes == 0)

    def summary(self) -> str:
        lines = [
            f"session: {self.session_s / 60:.1f} min replayed at {self.rate:g}x (achieved {self.achieved_rate:.1f}x); "
            f"{self.answered} of {self.device_poses} device poses answered",
            f"memory (VmRSS): first {self.rss_first_mb:.1f} MB, start {self.rss_start_mb:.1f} MB, "
            f"end {self.rss_end_mb:.1f} MB, peak {self.rss_peak_mb:.1f} MB; growth {self.rss_growth_mb:+.1f} MB "
            f"(goal < {MEMORY_GOAL_MB:g} MB)",
            f"keyframe updates: {self.updates}; median {self.update_ms_median:.2f} ms, "
            f"p99 {self.update_ms_p99:.2f} ms, max {self.update_ms_max:.2f} ms (at {self.update_max_at_s:.0f} s); "
            f"ratio max/median {self.update_ratio:.1f} (goal <= {UPDATE_RATIO_GOAL:g})",
            f"  the solver thread's own CPU time per update: median {self.update_cpu_ms_median:.2f} ms, max "
            f"{self.update_cpu_ms_max:.2f} ms, ratio {self.update_cpu_ratio:.1f}, the next "
            f"{self.update_cpu_ms_next / max(self.update_cpu_ms_median, 1e-9):.1f} (wall time above counts the waits "
            f"for the GIL and the CPUs); longest garbage collection {self.gc_max_ms:.1f} ms",
            f"  updates slower than {SLOW_FACTOR:g}x the median (wall): {self.slow_updates}, "
            f"{self.slow_preempted} of them preempted by the OS (waiting for a CPU, not computing)",
            f"keeping up: queue depth max {self.queue_depth_max}, pending keyframes max {self.pending_keyframes_max}, "
            f"dropped keyframes {self.dropped_keyframes}, solver failures {self.solver_failures}, "
            f"rebuilds {self.rebuilds}, "
            f"in-daemon latency p99 up to {self.latency_ms_p99_max:.2f} ms; the daemon used "
            f"{self.daemon_cpu_s:.0f} s of CPU for {self.session_s / max(self.achieved_rate, 1e-9):.0f} s of replay "
            f"({self.cores:.2f} cores: one free core would carry about "
            f"{self.achieved_rate / max(self.cores, 1e-9):.0f}x)",
            f"rejected: {self.rejected or 'nothing'}",
        ]
        if self.horizontal_rms_m is not None:
            lines.append(f"footprint horizontal error RMS {100 * self.horizontal_rms_m:.2f} cm")
        lines.append("goals: " + ("met" if self.goals_met() else "NOT met"))
        return "\n".join(lines)


# --------------------------------------------------------------------------- the child: the daemon


def serve(config_path: Path, calibration: Path | None, listen: str, state_file: Path, times_path: Path) -> int:
    """Run the daemon until SIGTERM; then write every keyframe update time to ``times_path`` (JSON)."""
    from estimator.config import Config
    from estimator.io.calibfile import read_calibration
    from estimator.solve.online import OnlineEstimator
    from estimator.wire import daemon as dm
    from estimator.wire.common import install_stop_handlers

    config = Config.from_yaml(config_path)
    cal = read_calibration(calibration) if calibration is not None else None
    est = OnlineEstimator(config, cal)
    est.solve_seconds = collections.deque()  # every update, not only the last TIMING_WINDOW
    stamps: list[float] = []
    cpu: list[float] = []
    switches: list[tuple[int, int, float, int]] = []
    add = est._add_keyframe

    def timed_add(kf: Any) -> None:
        # The stamp of each update (where the slowest one was) and the solver thread's own CPU
        # time in it (solve_seconds is wall time: it counts the waits for the GIL too).
        stamps.append(float(kf.stamp))
        r0 = resource.getrusage(resource.RUSAGE_THREAD)
        c0 = time.thread_time()
        add(kf)
        cpu.append(time.thread_time() - c0)
        r1 = resource.getrusage(resource.RUSAGE_THREAD)
        # Why an update waited: voluntary switches (the GIL), involuntary ones (the CPUs); system
        # time and page faults (the kernel working for it).
        switches.append((r1.ru_nvcsw - r0.ru_nvcsw, r1.ru_nivcsw - r0.ru_nivcsw, r1.ru_stime - r0.ru_stime,
                         r1.ru_minflt - r0.ru_minflt))

    est._add_keyframe = timed_add  # type: ignore[method-assign]
    collections_log: list[tuple[int, float, float]] = []  # (generation, s of wall time, ms)
    gc_t0 = [0.0]
    t_start = time.monotonic()

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            gc_t0[0] = time.perf_counter()
        elif info.get("generation", 0) >= 1:
            collections_log.append((int(info["generation"]), time.monotonic() - t_start,
                                    1e3 * (time.perf_counter() - gc_t0[0])))

    import gc

    gc.callbacks.append(on_gc)
    stop = threading.Event()
    install_stop_handlers(stop)
    report = dm.run_daemon(config, est, listen=[listen], state_file=state_file, stop_event=stop)
    doc = {"solve_s": list(est.solve_seconds), "stamps": stamps[: len(est.solve_seconds)], "cpu_s": cpu,
           "switches": switches, "keyframes": est.keyframes, "outputs": report.outputs, "gc": collections_log}
    times_path.write_text(json.dumps(doc))
    return 0


# --------------------------------------------------------------------------- the parent: replay and watch


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far [s] (/proc/PID/stat)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _child_config(folder: Path, out: Path) -> Path:
    data = yaml.safe_load((folder / "config.yaml").read_text())
    data["robot"]["urdf"] = str((folder / "robot.urdf").resolve())
    data["zenoh"] = {"multicast_scouting": False}
    data.setdefault("daemon", {}).update({"status_period": 0.5, "state_period": 10.0})
    path = out / "long_run_config.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def long_run(session_folder: Path, rate: float, out: Path, calibration: Path | None = None,
             progress: Any = None) -> LongRunResult:
    """Replay a simulated session folder into a daemon child at ``rate`` and measure it.

    Args:
        session_folder: ``slamcal simulate --out DIR``'s DIR.
        rate: replay speed (x real time); 0 = as fast as it goes.
        out: scratch folder (config, state file, update times).
        calibration: X's prior; default DIR/truth/extrinsic.yaml.
        progress: called with one line now and then (None: quiet).
    """
    from estimator.config import ZenohConfig
    from estimator.io import messages as msgs
    from estimator.sim.metrics import horizontal_errors
    from estimator.sim.simulate import load_truth
    from estimator.wire import replay as zt
    from estimator.wire import zenoh_io as zio

    out.mkdir(parents=True, exist_ok=True)
    calibration = calibration or session_folder / "truth" / "extrinsic.yaml"
    config_path = _child_config(session_folder, out)
    port = zio.free_port()
    times_path = out / "update_times.json"
    times_path.unlink(missing_ok=True)
    state_file = out / "long_run.state.yaml"
    state_file.unlink(missing_ok=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--serve", "--config", str(config_path),
         "--calibration", str(calibration), "--listen", f"tcp/127.0.0.1:{port}", "--state-file", str(state_file),
         "--times", str(times_path)],
        cwd=out, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    truth = load_truth(session_folder)
    n_truth = len(truth.stamps)
    answer_stamps = np.empty(n_truth + 1000)
    answer_xyz = np.empty((n_truth + 1000, 3))
    count = [0]
    statuses: queue.SimpleQueue[dict] = queue.SimpleQueue()
    rss: list[tuple[float, float]] = []
    done = threading.Event()
    zs = None
    subs: list[Any] = []
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the daemon ended early: {proc.communicate()[1][-2000:]}")
            if time.monotonic() > deadline:
                raise RuntimeError("the daemon never came up")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        t_wall0 = time.monotonic()

        def sample_rss() -> None:
            while not done.is_set():
                value = _rss_mb(proc.pid)
                if value is not None:
                    rss.append((time.monotonic() - t_wall0, value))
                done.wait(0.5)

        threading.Thread(target=sample_rss, daemon=True, name="long-run-rss").start()
        keys = zio.Keys("slamcal")
        zs = zio.open_session(ZenohConfig(multicast_scouting=False), connect=[f"tcp/127.0.0.1:{port}"])

        def on_footprint(sample: Any) -> None:
            msg = msgs.deserialize(sample.payload.to_bytes(), msgs.POSE_WITH_COVARIANCE)
            i = count[0]
            if i < len(answer_stamps):
                answer_stamps[i] = msgs.seconds_of(msg.header.stamp)
                p = msg.pose.pose.position
                answer_xyz[i] = (p.x, p.y, p.z)
            count[0] = i + 1

        subs.append(zs.declare_subscriber(keys.footprint_pose, on_footprint))
        subs.append(zs.declare_subscriber(keys.status, lambda s: statuses.put(json.loads(s.payload.to_bytes()))))
        if progress:
            progress(f"daemon up (pid {proc.pid}); replaying {session_folder / 'session'} at {rate:g}x")
        cpu0 = _cpu_s(proc.pid)
        result = zt.replay(session_folder / "session", keys, rate, zs, wait_subscribers=20.0,
                           progress_period=30.0)
        cpu1 = _cpu_s(proc.pid)
        n_poses = result.counts.get("device/pose", 0)
        deadline = time.monotonic() + 30
        while count[0] < n_poses and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)  # a last status
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
        if proc.returncode != 0:
            raise RuntimeError(f"the daemon exited with {proc.returncode}: {stderr[-2000:]}")
    finally:
        done.set()
        if zs is not None:
            zio.close_quietly(*subs, zs)
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    times = json.loads(times_path.read_text())
    solve_ms = np.asarray(times["solve_s"], dtype=float) * 1e3
    cpu_ms = np.asarray(times["cpu_s"], dtype=float) * 1e3
    kf_stamps = np.asarray(times["stamps"], dtype=float)
    stats = []
    while True:
        try:
            stats.append(statuses.get_nowait())
        except queue.Empty:
            break
    n = min(count[0], len(answer_stamps))
    rms = None
    if n:
        idx = np.clip(np.searchsorted(truth.stamps, answer_stamps[:n]), 0, n_truth - 1)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, 3] = answer_xyz[:n]
        err = horizontal_errors(T, truth.map_T_footprint[idx], np.asarray(truth.scenario["floor_coef"]))
        rms = float(math.sqrt(np.mean(err**2)))
    walls = np.array([t for t, _ in rss])
    mbs = np.array([m for _, m in rss])
    span = walls[-1] if len(walls) else 1.0

    def median_between(a: float, b: float) -> float:
        sel = (walls >= a * span) & (walls <= b * span)
        return float(np.median(mbs[sel])) if np.any(sel) else float("nan")

    session_s = float(truth.stamps[-1] - truth.stamps[0])
    i_max = int(np.argmax(solve_ms)) if len(solve_ms) else 0
    switches = np.asarray(times.get("switches", []), dtype=float).reshape(-1, 4)[: len(solve_ms)]
    slow = solve_ms[: len(switches)] > SLOW_FACTOR * np.median(solve_ms) if len(switches) else np.zeros(0, bool)
    health = [s.get("health", {}) for s in stats]
    return LongRunResult(
        session_s=session_s,
        rate=rate,
        achieved_rate=session_s / max(result.duration, 1e-9),
        device_poses=n_poses,
        answered=count[0],
        rss_first_mb=float(mbs[0]) if len(mbs) else float("nan"),
        rss_start_mb=median_between(0.05, 0.10),
        rss_end_mb=median_between(0.95, 1.0),
        rss_peak_mb=float(mbs.max()) if len(mbs) else float("nan"),
        updates=len(solve_ms),
        update_ms_median=float(np.median(solve_ms)) if len(solve_ms) else float("nan"),
        update_ms_p99=float(np.percentile(solve_ms, 99)) if len(solve_ms) else float("nan"),
        update_ms_max=float(solve_ms.max()) if len(solve_ms) else float("nan"),
        update_max_at_s=float(kf_stamps[i_max] - kf_stamps[0]) if len(kf_stamps) > i_max else float("nan"),
        update_cpu_ms_median=float(np.median(cpu_ms)) if len(cpu_ms) else float("nan"),
        update_cpu_ms_max=float(cpu_ms.max()) if len(cpu_ms) else float("nan"),
        update_cpu_ms_next=float(np.sort(cpu_ms)[-2]) if len(cpu_ms) > 1 else float("nan"),
        gc_max_ms=max((float(ms) for _, _, ms in times["gc"]), default=0.0),
        daemon_cpu_s=cpu1 - cpu0,
        rejected=stats[-1].get("rejected", {}) if stats else {},
        queue_depth_max=max((int(s.get("queue_depth", 0)) for s in stats), default=0),
        pending_keyframes_max=max((int(h.get("pending_keyframes", 0) or 0) for h in health), default=0),
        dropped_keyframes=max((int(h.get("dropped_keyframes", 0) or 0) for h in health), default=0),
        solver_failures=max((int(s.get("solver_failures", 0) or 0) for s in stats), default=0),
        latency_ms_p99_max=max((float(s["latency_ms"]["p99"] or 0.0) for s in stats if s.get("latency_ms")),
                               default=0.0),
        horizontal_rms_m=rms,
        rebuilds=max((int(h.get("rebuilds", 0) or 0) for h in health), default=0),
        slow_updates=int(np.sum(slow)),
        slow_preempted=int(np.sum(slow & (switches[:, 1] > 0))) if len(switches) else 0,
        rss_samples=rss,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="session length (default 60)")
    parser.add_argument("--rate", type=float, default=12.0, help="replay speed, x real time; 0 = as fast as it goes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="work folder (default: a temporary one)")
    parser.add_argument("--session", type=Path, help="a simulated session folder to replay instead of simulating one")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    # the child's side
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--config", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--calibration", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--listen", help=argparse.SUPPRESS)
    parser.add_argument("--state-file", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--times", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve:
        return serve(args.config, args.calibration, args.listen, args.state_file, args.times)

    from estimator.sim.simulate import SimOptions, simulate

    with tempfile.TemporaryDirectory(prefix="slamcal-long-run-") as tmp:
        out = args.out or Path(tmp)
        folder = args.session
        if folder is None:
            folder = out / f"drift-{args.minutes:g}min-{args.seed}"
            if not (folder / "session").exists():
                print(f"simulating {args.minutes:g} min of Pepper (drift, seed {args.seed}) into {folder} ...",
                      flush=True)
                t0 = time.perf_counter()
                simulate("pepper", "drift", args.seed, folder, SimOptions(duration=60.0 * args.minutes))
                print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)
        result = long_run(folder, args.rate, out / "run", progress=lambda line: print(line, flush=True))
        print(result.summary())
        if args.json:
            args.json.write_text(json.dumps(asdict(result)))
    return 0 if result.goals_met() else 1


if __name__ == "__main__":
    sys.exit(main())
