"""``slamcal demo``: the whole system on a simulated Pepper, in one command.

With nothing but the install, into ``--out DIR`` (default: a new temporary folder):

1. ``DIR/bidir``: a Pepper ``bidir`` session (the head turns horizontally,
   then vertically; ``slamcal simulate``), calibrated (``slamcal calibrate``
   -> ``DIR/bidir/calib.yaml``) and compared with the true X;
2. ``DIR/swing``: a Pepper ``swing`` session of the same robot and strap (the
   same seed: the same true X; the head swings hard while the joint states
   lag 0.15 s, the paper's Fig. 8 experiment);
3. the daemon (``estimator.wire.daemon.run_daemon`` with the online estimator, in a
   thread) on Zenoh: a peer listening on loopback on a free TCP port,
   multicast scouting off; a second peer replays the swing session into it
   (``estimator.wire.replay.replay``, ``--rate`` times real time) and collects
   every footprint on ``<prefix>/footprint/pose`` (-> ``daemon.tum``);
4. the same swing session smoothed offline (``estimator.solve.smooth``, ->
   ``traj.tum``) and left uncorrected (the calibration's X, no adjustment, ->
   ``traj_noadjust.tum``);
5. all of it evaluated against the truth (``estimator.sim.evaluate``:
   ``DIR/swing/evaluation.png``, the paper's Fig. 8).

Steps 3-5 run twice: with the bidir calibration (what a user does) and with
the swing scenario's supplied calibration, about 1 deg and 5 mm off
(``calibration_supplied.yaml``: the daemon's acceptance test; files
``*_supplied.tum``, ``evaluation_supplied.png``); ``--calibration
bidir|supplied`` runs only one. The table says which calibration each row used.

Exit status: 0 done; 1 the demo itself failed (the daemon did not answer, a
step raised); 2 bad options (an ``--out`` that holds a demo already, without
``--force``).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from estimator.errors import ConfigError, SlamcalError

if TYPE_CHECKING:
    from estimator.config import Config
    from estimator.core.calibration import Calibration

log = logging.getLogger(__name__)

ROBOT = "pepper"
DEFAULT_SEED = 7
DEFAULT_RATE = 4.0  # replay speed: the 40 s swing session in 10 s
QUICK_BIDIR = 20.0  # s: --quick squeezes the bidir choreography (42 s) to this
QUICK_SWING = 12.0  # s
QUICK_RATE = 6.0
PREFIX = "slamcal/demo"
ANSWER_TIMEOUT = 10.0  # s after the replay for the last footprints
CALIBRATIONS = ("bidir", "supplied")
# The goals shown beside the figures (max horizontal error [cm]): the paper's bounds, and smoothing's own.
GOALS = {("supplied", "uncorrected"): "> 30", ("supplied", "daemon"): "< 10", ("supplied", "smoothing"): "< 5"}


class DemoError(SlamcalError):
    """The demo could not complete a step (the daemon did not answer, ...)."""

    exit_status = 1


@dataclass
class FootprintRun:
    """One swing run with one calibration: errors [m] of each way of getting the footprint."""

    calibration: str  # "bidir" | "supplied"
    calibration_file: Path
    rows: dict[str, tuple[float, float, int, int]] = field(default_factory=dict)  # name -> (max, rms, answered, poses)
    plot: Path | None = None
    daemon_seconds: float = 0.0
    daemon_rejected: dict[str, dict[str, int]] = field(default_factory=dict)


@dataclass
class DemoResult:
    """What ``run_demo`` found."""

    out: Path
    seed: int
    bidir_duration: float
    swing_duration: float
    calibration_translation: float = math.nan  # m
    calibration_rotation: float = math.nan  # rad
    rate: float = DEFAULT_RATE
    runs: list[FootprintRun] = field(default_factory=list)
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)


class _Progress:
    def __init__(self, say: Callable[[str], None]) -> None:
        self.say = say
        self.t0 = time.perf_counter()

    def __call__(self, text: str) -> None:
        self.say(f"[{time.perf_counter() - self.t0:5.1f} s] {text}")


def _daemon_footprints(folder: Path, config: Config, calibration: Calibration, rate: float, port: int,
                       prefix: str) -> tuple[np.ndarray, np.ndarray, int, dict[str, Any]]:
    """Run the daemon (online estimator) on loopback, replay the session into it, collect its footprints.

    Returns:
        (stamps (M,) exact [ns], map_T_footprint (M, 4, 4), device poses replayed, the daemon's report as a dict).
    """
    from estimator.config import ZenohConfig
    from estimator.core import poses
    from estimator.io import messages as msgs
    from estimator.solve.online import OnlineEstimator
    from estimator.wire import daemon as dm
    from estimator.wire import replay as zt
    from estimator.wire import zenoh_io as zio

    zenoh_conf = ZenohConfig(mode="peer", multicast_scouting=False)
    config = dataclasses.replace(config, zenoh=zenoh_conf)
    keys = zio.Keys(zio.check_prefix(prefix, "--prefix"))
    stop = threading.Event()
    box: dict[str, Any] = {}
    for attempt in range(3):
        # A free port can be taken between looking and listening: try another (when the port was ours to pick).
        endpoint = f"tcp/127.0.0.1:{port or zio.free_port()}"
        ready = threading.Event()
        box.clear()
        estimator = OnlineEstimator(config, calibration)

        def serve(endpoint: str = endpoint, ready: threading.Event = ready, estimator: Any = estimator) -> None:
            try:
                box["report"] = dm.run_daemon(config, estimator, prefix=keys.prefix, listen=[endpoint],
                                              state_file="", stop_event=stop, ready=ready)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                box["error"] = exc
                ready.set()

        thread = threading.Thread(target=serve, name="slamcal-demo-daemon", daemon=True)
        thread.start()
        if not ready.wait(20.0):
            stop.set()
            raise DemoError("the daemon did not start within 20 s")
        if "error" not in box:
            break
        thread.join(5.0)
        if port or attempt == 2 or not isinstance(box["error"], ConfigError):
            raise box["error"]
        log.info("demo: could not listen on %s (%s): trying another port", endpoint, box["error"])
    lock = threading.Lock()
    got: dict[int, np.ndarray] = {}  # exact stamp [ns] -> translation and quaternion
    last_arrival = [time.monotonic()]

    def on_footprint(sample: Any) -> None:
        try:
            value = msgs.pose_from_msg(msgs.deserialize(sample.payload.to_bytes(), msgs.POSE_WITH_COVARIANCE))
        except Exception:  # noqa: BLE001 - a bad message is not ours to crash on
            return
        with lock:
            got[value.stamp_ns] = np.r_[value.translation, value.quat_xyzw]
            last_arrival[0] = time.monotonic()

    client = None
    sub = None
    try:
        client = zio.open_session(zenoh_conf, connect=[endpoint])
        sub = client.declare_subscriber(keys.footprint_pose, on_footprint)
        result = zt.replay(folder / "session", keys, rate, client, topics=config.topics, wait_subscribers=10.0)
        if not result.matched:
            raise DemoError(f"the daemon's subscribers on {endpoint} never matched the replay's publishers")
        sent = int(result.counts.get(zio.DEVICE_POSE, 0))
        deadline = time.monotonic() + ANSWER_TIMEOUT
        while time.monotonic() < deadline:
            with lock:
                n, quiet = len(got), time.monotonic() - last_arrival[0]
            if n >= sent or (n > 0 and quiet > 3.0):
                break
            time.sleep(0.05)
    finally:
        zio.close_quietly(sub, client)
        stop.set()
        thread.join(30.0)
    if "error" in box:
        raise box["error"]
    report = box.get("report")
    if not got:
        raise DemoError(f"the daemon published no footprint on {keys.footprint_pose} for {sent} device poses")
    stamps = np.array(sorted(got), dtype=np.int64)
    tq = np.array([got[s] for s in stamps.tolist()])
    info = {"rejected": getattr(report, "rejected", {}), "outputs": getattr(report, "outputs", {})}
    return stamps, poses.from_tq(tq[:, :3], tq[:, 3:]).reshape(-1, 4, 4), sent, info


def run_demo(
    out: Path,
    *,
    seed: int = DEFAULT_SEED,
    bidir_duration: float | None = None,
    swing_duration: float | None = None,
    rate: float = DEFAULT_RATE,
    calibrations: tuple[str, ...] = CALIBRATIONS,
    port: int = 0,
    prefix: str = PREFIX,
    force: bool = False,
    say: Callable[[str], None] = print,
) -> DemoResult:
    """Simulate, calibrate, run the daemon over Zenoh, smooth, evaluate; see the module docstring.

    Args:
        out: the folder to write into (``out/bidir``, ``out/swing``).
        seed: the simulator's seed (both sessions: the same true X).
        bidir_duration: the bidir session's length [s] (None: the scenario's own, 42 s).
        swing_duration: the swing session's length [s] (None: the scenario's own, 40 s).
        rate: replay speed of the swing session into the daemon (1 = real time).
        calibrations: which swing runs: ``bidir`` (the demo's own calibration), ``supplied`` (1 deg, 5 mm off).
        port: the daemon's TCP port on 127.0.0.1 (0: a free one).
        prefix: the Zenoh key prefix.
        force: replace the sessions of an earlier demo in ``out``.
        say: where progress lines go.

    Raises:
        DemoError: a step failed; ConfigError: bad options.
    """
    from estimator.config import Config
    from estimator.core.kinematics import RobotModel
    from estimator.io.calibfile import read_calibration, write_calibration
    from estimator.io.session import read_session
    from estimator.io.trajectories import write_tum
    from estimator.sim import evaluate as ev
    from estimator.sim.simulate import SimOptions, load_truth, simulate
    from estimator.solve import smooth as sm
    from estimator.solve.calibrate import calibrate

    for c in calibrations:
        if c not in CALIBRATIONS:
            raise ConfigError(f"--calibration: unknown '{c}' (known: {', '.join(CALIBRATIONS)})")
    if not (rate > 0 and math.isfinite(rate)):
        raise ConfigError(f"--rate: expected a positive number, got {rate}")
    t_start = time.perf_counter()
    progress = _Progress(say)
    out = Path(out)
    bidir_dir, swing_dir = out / "bidir", out / "swing"
    result = DemoResult(out, seed, 0.0, 0.0, rate=rate)

    def timed(name: str, t0: float) -> None:
        result.timings[name] = result.timings.get(name, 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    progress(f"simulating a Pepper bidir session (seed {seed}) -> {bidir_dir}")
    simulate(ROBOT, "bidir", seed, bidir_dir, SimOptions(duration=bidir_duration), force=force)
    progress(f"simulating a Pepper swing session (seed {seed}: the same strap) -> {swing_dir}")
    simulate(ROBOT, "swing", seed, swing_dir, SimOptions(duration=swing_duration), force=force)
    timed("simulate", t0)

    t0 = time.perf_counter()
    progress("calibrating the bidir session (slamcal calibrate)...")
    config_b = Config.from_yaml(bidir_dir / "config.yaml")
    samples_b = read_session(bidir_dir / "session", config_b, RobotModel(config_b.robot))
    result.bidir_duration = samples_b.duration
    cal_result = calibrate(samples_b, config_b)
    if cal_result.undetermined:
        raise DemoError(f"the bidir calibration left {', '.join(cal_result.undetermined)} undetermined")
    calib_path = write_calibration(cal_result.calibration, bidir_dir / ev.CALIBRATION_NAME)
    cal_err = ev.calibration_errors(cal_result.calibration, load_truth(bidir_dir).extrinsic, calib_path)
    result.calibration_translation, result.calibration_rotation = cal_err.translation, cal_err.rotation
    ev.evaluate(bidir_dir, calibration=calib_path, trajectories=[])  # bidir/evaluation.png: the calibration error
    progress(f"  X: translation error {1e3 * cal_err.translation:.2f} mm, rotation {1e3 * cal_err.rotation:.3f} mrad "
             f"-> {calib_path}")
    timed("calibrate", t0)

    config_s = Config.from_yaml(swing_dir / "config.yaml")
    samples_s = read_session(swing_dir / "session", config_s, RobotModel(config_s.robot))
    result.swing_duration = samples_s.duration
    shutil.copyfile(calib_path, swing_dir / ev.CALIBRATION_NAME)
    for which in calibrations:
        suffix = "" if which == "bidir" else "_supplied"
        cal_file = swing_dir / (ev.CALIBRATION_NAME if which == "bidir" else ev.SUPPLIED_NAME)
        cal = read_calibration(cal_file)
        run = FootprintRun(which, cal_file)
        what = "the bidir calibration" if which == "bidir" else "the supplied calibration (1 deg, 5 mm off)"

        t0 = time.perf_counter()
        progress(f"daemon with {what}: Zenoh peer on loopback, replaying the swing session at {rate:g}x...")
        t_daemon = time.perf_counter()
        stamps, T, sent, info = _daemon_footprints(swing_dir, config_s, cal, rate, port, prefix)
        run.daemon_seconds = time.perf_counter() - t_daemon
        run.daemon_rejected = info["rejected"]
        daemon_file = write_tum(swing_dir / f"daemon{suffix}.tum", stamps, T, stamps_ns=True,
                                header=f"slamcal demo: footprints the daemon published on {prefix}/footprint/pose "
                                       f"({cal_file.name})")
        progress(f"  {len(stamps)} footprints for {sent} device poses in {run.daemon_seconds:.1f} s -> {daemon_file}")
        timed("daemon", t0)

        t0 = time.perf_counter()
        progress("smoothing the swing session offline (slamcal smooth, and --no-adjust)...")
        # As `slamcal smooth` does: the session's own clock offset and joint latency first.
        timed_s, timing = sm.read_timed_session(swing_dir / "session", config_s, RobotModel(config_s.robot), cal)
        progress(f"  {timing.summary()}")
        smoothed = sm.write_tum_trajectory(sm.smooth(timed_s, config_s, cal), swing_dir / f"traj{suffix}.tum")
        raw = sm.write_tum_trajectory(sm.smooth(samples_s, config_s, cal, adjust=False),
                                      swing_dir / f"traj_noadjust{suffix}.tum")
        timed("smooth", t0)

        t0 = time.perf_counter()
        labels = {"uncorrected": "without adjustment: the calibration's X (uncorrected)",
                  "daemon": "with adjustment: daemon (slamcal run over Zenoh)",
                  "smoothing": "with adjustment: smoothing (slamcal smooth)"}
        files = {"uncorrected": raw, "daemon": daemon_file, "smoothing": smoothed}
        evaluation = ev.evaluate(
            swing_dir, calibration=cal_file,
            trajectories=[(labels[k], files[k]) for k in labels],
            plot=swing_dir / f"evaluation{suffix}.png",
            title=f"Pepper swing, seed {seed}: horizontal footprint error, calibration {cal_file.name}",
        )
        for name, t in zip(labels, evaluation.trajectories):
            run.rows[name] = (t.max, t.rms, len(t.stamps), t.truth_poses)
        run.plot = evaluation.plot
        timed("evaluate", t0)
        result.runs.append(run)
    result.seconds = time.perf_counter() - t_start
    progress("done")
    return result


def format_table(result: DemoResult) -> str:
    """The demo's table: the calibration error, then the swing footprint errors per calibration."""
    lines = [
        f"slamcal demo: Pepper, seed {result.seed}, {result.seconds:.0f} s; files in {result.out}",
        "",
        f"calibration from bidir ({result.bidir_duration:.0f} s): translation error "
        f"{1e3 * result.calibration_translation:.2f} mm, rotation error {1e3 * result.calibration_rotation:.3f} mrad",
        "",
        f"swing ({result.swing_duration:.0f} s, joint states 0.15 s late): horizontal footprint error",
        f"  {'calibration':<30} {'footprint':<34} {'max [cm]':>8} {'RMS [cm]':>8} {'poses':>10} {'goal':>6}",
    ]
    for run in result.runs:
        cal = "bidir calib.yaml" if run.calibration == "bidir" else "supplied (1 deg, 5 mm off)"
        names = {"uncorrected": "uncorrected (its X, no adjustment)", "daemon": "daemon (slamcal run, Zenoh)",
                 "smoothing": "smoothing (slamcal smooth)"}
        for name, (mx, rms, n, total) in run.rows.items():
            goal = GOALS.get((run.calibration, name), "")
            lines.append(f"  {cal:<30} {names[name]:<34} {100 * mx:>8.1f} {100 * rms:>8.1f} {f'{n}/{total}':>10} "
                         f"{goal:>6}")
            cal = ""
    if any(GOALS.get((r.calibration, "daemon")) for r in result.runs):
        lines.append("  goal: the max footprint error slamcal holds itself to with a calibration 1 deg / 5 mm off "
                     "(the paper: < 10 cm corrected where the uncorrected one exceeds 60 cm)")
    if result.timings:
        lines += ["", "time: " + ", ".join(f"{k} {v:.1f} s" for k, v in result.timings.items())
                  + f" (the daemon: {len(result.runs)} replays of {result.swing_duration:.0f} s at {result.rate:g}x)"]
    plots = [str(r.plot) for r in result.runs if r.plot is not None]
    lines += ["", "plots: " + ", ".join(plots + [str(result.out / "bidir" / "evaluation.png")])]
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal demo``."""
    parser.description = (
        "The whole system on a simulated Pepper, in one command: simulate a bidir session and calibrate it; "
        "start the daemon on Zenoh (a peer on loopback, a free port, no multicast scouting); replay a swing session "
        "(the head swings hard, joint states 0.15 s late) into it and collect the footprints; smooth the same "
        "session offline; print a table of the calibration error and of the horizontal footprint error "
        "uncorrected / daemon / smoothing (with the bidir calibration, and with the swing session's supplied "
        "calibration, 1 deg and 5 mm off), and where the plots are. About half a minute.")
    parser.add_argument("--out", type=Path, metavar="DIR", help="folder to write into (default: a new temp folder)")
    parser.add_argument("--force", action="store_true", help="replace the sessions of an earlier demo in --out")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"simulator seed (default {DEFAULT_SEED})")
    parser.add_argument("--calibration", choices=(*CALIBRATIONS, "both"), default="both",
                        help="the swing runs: with the bidir calibration, the supplied one, or both (default)")
    parser.add_argument("--rate", type=float, default=None,
                        help=f"replay speed of the swing session into the daemon (default {DEFAULT_RATE:g}; "
                             f"--quick {QUICK_RATE:g})")
    parser.add_argument("--swing-duration", type=float, metavar="S", help="swing session length (default 40 s)")
    parser.add_argument("--bidir-duration", type=float, metavar="S", help="bidir session length (default ~42 s)")
    parser.add_argument("--quick", action="store_true",
                        help=f"short sessions (bidir {QUICK_BIDIR:g} s, swing {QUICK_SWING:g} s, replay at "
                             f"{QUICK_RATE:g}x): a smoke test in a few seconds")
    parser.add_argument("--port", type=int, default=0, help="the daemon's TCP port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--prefix", default=PREFIX, help=f"Zenoh key prefix (default {PREFIX})")


def main(args: argparse.Namespace) -> int:
    """``slamcal demo``."""
    if not getattr(args, "verbose", 0):
        # The demo prints its own progress; the package's INFO lines would drown it (-v brings them back).
        logging.getLogger("estimator").setLevel(logging.WARNING)
    out = args.out
    if out is None:
        out = Path(tempfile.mkdtemp(prefix="slamcal-demo-"))
    elif not args.force and ((out / "bidir").exists() or (out / "swing").exists()):
        raise ConfigError(f"--out {out}: holds a demo already (use --force to replace it)")
    bidir = args.bidir_duration if args.bidir_duration is not None else (QUICK_BIDIR if args.quick else None)
    swing = args.swing_duration if args.swing_duration is not None else (QUICK_SWING if args.quick else None)
    rate = args.rate if args.rate is not None else (QUICK_RATE if args.quick else DEFAULT_RATE)
    calibrations = CALIBRATIONS if args.calibration == "both" else (args.calibration,)
    try:
        result = run_demo(out, seed=args.seed, bidir_duration=bidir, swing_duration=swing, rate=rate,
                          calibrations=calibrations, port=args.port, prefix=args.prefix, force=args.force,
                          say=lambda text: print(text, flush=True))
    except SlamcalError:
        raise
    except Exception as exc:  # a bug or an environment problem: say which step, keep the traceback in the log
        log.debug("demo failed", exc_info=True)
        raise DemoError(f"failed: {type(exc).__name__}: {' '.join(str(exc).split())[:300]} (rerun with -v for "
                        f"the traceback)") from exc
    print()
    print(format_table(result))
    return 0


__all__ = ["DemoError", "DemoResult", "FootprintRun", "add_arguments", "format_table", "main", "run_demo"]
