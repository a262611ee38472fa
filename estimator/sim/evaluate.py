"""``slamcal evaluate DIR``: slamcal's outputs in a simulated session folder against its ground truth.

DIR is a folder written by ``slamcal simulate`` (``DIR/session``,
``DIR/config.yaml``, ``DIR/truth/``). slamcal's outputs are looked for
beside them under these names (each can be pointed elsewhere with an option):

=========================  ==============================  ========================================
file                       option                          what writes it
=========================  ==============================  ========================================
``DIR/calib.yaml``         ``--calibration FILE``          ``slamcal calibrate``
``DIR/traj.tum``           ``--traj FILE``                 ``slamcal smooth`` (with adjustment)
``DIR/traj_noadjust.tum``  ``--traj-noadjust FILE``        ``slamcal smooth --no-adjust``
``DIR/daemon.tum``         ``--daemon FILE``               the footprints ``slamcal run`` published
                                                           (``slamcal demo`` writes it; a bag
                                                           recorded with ``slamcal record``, or
                                                           ``smooth --bag``, works too: its
                                                           ``/footprint/pose``)
``DIR/online.tum``         ``--online FILE``               the online estimator fed in-process
                                                           (``--run`` writes it)
=========================  ==============================  ========================================

``--trajectory LABEL=FILE`` adds any other footprint trajectory (TUM or bag).
With ``--run``, what is missing is computed in-process first and written
under the names above: the calibration (``slamcal calibrate`` on
``DIR/session``, unless a calibration is found: ``--calibration``, then
``DIR/calib.yaml``, then the swing scenario's ``DIR/calibration_supplied.yaml``),
``traj.tum`` and ``traj_noadjust.tum`` (``estimator.solve.smooth`` with that
calibration) and ``online.tum`` (``estimator.solve.online.run_online``).

What it reports:

- per footprint trajectory, the **horizontal error** at each device stamp
  that the truth has: the footprint position error with its component along
  the true floor normal removed (the floor of ``truth/scenario.yaml``; the
  map is y-up), its max and RMS [m, printed in cm];
- the **calibration error** of ``--calibration``, else ``DIR/calib.yaml``
  (with ``--run``: the calibration it used, which may be the supplied one),
  against ``truth/extrinsic.yaml`` (X at the session start): the translation error
  ``|t - t_true|`` [mm] and the rotation angle of ``R_true^T R`` [mrad, deg],
  and per parameter in mount axes (``t - t_true``; the rotation vector of
  ``R R_true^T``: the layout of calib.yaml's ``std``), with the reported std;
- a PNG (``DIR/evaluation.png``, ``--plot FILE``): the horizontal footprint
  error over time [cm] against the session time [s] for every trajectory
  (with and without adjustment: the paper's Fig. 8), and the calibration
  error per parameter [mm, mrad] with the reported 1-sigma.

Exit status 2 (one line) when DIR is not a simulated session folder or
holds nothing to evaluate.
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import PARAMETERS
from estimator.errors import InputError, SessionError
from estimator.io.calibfile import read_calibration, write_calibration
from estimator.sim.metrics import CalibrationErrors, calibration_errors, horizontal_errors

log = logging.getLogger(__name__)

CALIBRATION_NAME = "calib.yaml"
SUPPLIED_NAME = "calibration_supplied.yaml"
PLOT_NAME = "evaluation.png"
# (key, default file name, label in the table and the plot legend)
TRAJECTORIES = (
    ("uncorrected", "traj_noadjust.tum", "without adjustment (smooth --no-adjust)"),
    ("smoothed", "traj.tum", "with adjustment: smoothing (slamcal smooth)"),
    ("daemon", "daemon.tum", "with adjustment: daemon (slamcal run)"),
    ("online", "online.tum", "with adjustment: online estimator, in-process"),
)
STAMP_TOLERANCE = 1e-6  # s: an estimate this close to a truth stamp answers it
FOOTPRINT_TOPIC = "/footprint/pose"


@dataclass
class TrajectoryErrors:
    """Horizontal footprint errors of one trajectory against the truth.

    Attributes:
        label: what it is (legend text).
        path: the file read.
        stamps: (M,) the matched device stamps [s].
        horizontal: (M,) horizontal position error at them [m].
        poses: poses in the file; truth_poses: poses in the truth.
    """

    label: str
    path: Path
    stamps: np.ndarray
    horizontal: np.ndarray
    poses: int
    truth_poses: int

    @property
    def max(self) -> float:
        """Max horizontal error [m]."""
        return float(np.max(self.horizontal))

    @property
    def rms(self) -> float:
        """RMS horizontal error [m]."""
        return float(np.sqrt(np.mean(self.horizontal**2)))


@dataclass
class Evaluation:
    """What ``evaluate`` found in a session folder."""

    folder: Path
    scenario: dict[str, Any]
    trajectories: list[TrajectoryErrors] = field(default_factory=list)
    calibration: CalibrationErrors | None = None
    plot: Path | None = None

    def by_label(self, label: str) -> TrajectoryErrors:
        """The trajectory with this label (KeyError if none)."""
        for t in self.trajectories:
            if t.label == label:
                return t
        raise KeyError(label)


# --------------------------------------------------------------------------- footprint trajectories


def read_footprints(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A footprint trajectory: a TUM file, or a bag's ``/footprint/pose`` (rosbag2 folder, .mcap, ROS 1 .bag).

    Returns:
        stamps (N,) [s], sorted, and map_T_footprint (N, 4, 4).

    Raises:
        InputError: missing or malformed file, no footprints in a bag.
    """
    path = Path(path)
    if path.is_dir() or path.suffix in (".mcap", ".bag", ".db3"):
        return _bag_footprints(path)
    from estimator.io.trajectories import read_tum

    return read_tum(path)


def _bag_footprints(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from rosbags.highlevel import AnyReader

    from estimator.io import messages as msgs

    rows: dict[float, np.ndarray] = {}
    try:
        with AnyReader([path], default_typestore=msgs.TYPESTORE) as reader:
            conns = [c for c in reader.connections if c.topic == FOOTPRINT_TOPIC]
            for conn, _, raw in reader.messages(connections=conns):
                value = msgs.pose_from_msg(reader.deserialize(raw, conn.msgtype))
                rows.setdefault(value.stamp, np.r_[value.translation, value.quat_xyzw])
    except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds
        raise InputError(f"{path}: cannot read the bag: {' '.join(str(exc).split())[:200]}") from None
    if not rows:
        raise InputError(f"{path}: no {FOOTPRINT_TOPIC} messages in the bag")
    stamps = np.array(sorted(rows))
    tq = np.array([rows[s] for s in stamps])
    return stamps, poses.from_tq(tq[:, :3], tq[:, 3:]).reshape(-1, 4, 4)


def trajectory_errors(
    label: str, path: str | Path, truth_stamps: np.ndarray, truth_map_T_footprint: np.ndarray, floor_coef: np.ndarray,
) -> TrajectoryErrors:
    """Horizontal errors of a footprint trajectory at the truth stamps it answers.

    Estimates with no truth pose within ``STAMP_TOLERANCE`` are left out (and logged).

    Raises:
        InputError: unreadable file, or no estimate at any truth stamp.
    """
    path = Path(path)
    stamps, T = read_footprints(path)
    idx = np.clip(np.searchsorted(truth_stamps, stamps), 1, len(truth_stamps) - 1)
    near = np.where(np.abs(truth_stamps[idx - 1] - stamps) <= np.abs(truth_stamps[idx] - stamps), idx - 1, idx)
    ok = np.abs(truth_stamps[near] - stamps) <= STAMP_TOLERANCE
    if not np.any(ok):
        raise InputError(f"{path}: none of its {len(stamps)} stamps is a device stamp of the session")
    if not np.all(ok):
        log.warning("%s: %d of %d poses are at no device stamp of the session: left out",
                    path, int(np.sum(~ok)), len(ok))
    err = horizontal_errors(T[ok], truth_map_T_footprint[near[ok]], floor_coef)
    return TrajectoryErrors(label, path, truth_stamps[near[ok]], err, len(stamps), len(truth_stamps))


# --------------------------------------------------------------------------- the evaluation


def default_paths(folder: Path) -> dict[str, Path]:
    """Where evaluate looks for each output in a session folder (keys: ``calibration`` and ``TRAJECTORIES``'s)."""
    out = {"calibration": folder / CALIBRATION_NAME}
    out.update({key: folder / name for key, name, _ in TRAJECTORIES})
    return out


def _check_folder(folder: Path) -> None:
    for need in ("truth/footprint.tum", "truth/extrinsic.yaml", "truth/extrinsic.tum", "truth/scenario.yaml"):
        if not (folder / need).is_file():
            raise SessionError(f"{folder}: not a simulated session folder ({need} is missing; see slamcal simulate)")


def evaluate(
    folder: str | Path,
    *,
    calibration: str | Path | None = None,
    trajectories: list[tuple[str, str | Path]] | None = None,
    plot: str | Path | None = None,
    title: str | None = None,
) -> Evaluation:
    """Evaluate slamcal's outputs in a simulated session folder against its truth.

    Args:
        folder: the session folder DIR (``slamcal simulate --out DIR``).
        calibration: the calib.yaml to compare with the true X (default
            ``DIR/calib.yaml`` if it exists; ``""``: none).
        trajectories: (label, file) pairs of footprint trajectories (TUM or
            bag); default: those of ``TRAJECTORIES`` found in DIR.
        plot: the PNG to write (default ``DIR/evaluation.png``; ``""``: none).
        title: the plot's title (default: robot, scenario and seed).

    Raises:
        SessionError: DIR is not a simulated session folder, or holds nothing to evaluate.
        InputError, ConfigError: an unreadable output file.
    """
    from estimator.sim.simulate import load_truth

    folder = Path(folder)
    _check_folder(folder)
    truth = load_truth(folder)
    floor = np.asarray(truth.scenario["floor_coef"], dtype=float)
    paths = default_paths(folder)
    if trajectories is None:
        trajectories = [(label, paths[key]) for key, _, label in TRAJECTORIES if paths[key].exists()]
    cal_path: Path | None
    if calibration is None:
        cal_path = paths["calibration"] if paths["calibration"].is_file() else None
    else:
        cal_path = Path(calibration) if str(calibration) else None
    if not trajectories and cal_path is None:
        names = ", ".join([CALIBRATION_NAME] + [name for _, name, _ in TRAJECTORIES])
        raise SessionError(f"{folder}: nothing to evaluate (none of {names}); run slamcal calibrate / smooth, "
                           f"or slamcal evaluate --run")
    result = Evaluation(folder, truth.scenario)
    for label, path in trajectories:
        result.trajectories.append(trajectory_errors(label, path, truth.stamps, truth.map_T_footprint, floor))
    if cal_path is not None:
        result.calibration = calibration_errors(read_calibration(cal_path), truth.extrinsic, cal_path)
    if plot is None:
        plot = folder / PLOT_NAME
    if str(plot):
        result.plot = plot_evaluation(result, plot, title)
    return result


def _default_title(scenario: dict[str, Any]) -> str:
    opts = scenario.get("options") or {}
    return (f"{scenario.get('robot', '?')} / {scenario.get('scenario', '?')}, seed {scenario.get('seed', '?')}, "
            f"{float(opts.get('duration', 0.0)):.0f} s")


def _plot_footprints(ax: Any, evaluation: Evaluation) -> None:
    """Horizontal footprint error [cm] over the session time [s], one curve per trajectory."""
    if not evaluation.trajectories:
        ax.text(0.5, 0.5, "nothing to plot", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return
    start = float(evaluation.scenario.get("start", 0.0))
    colours = {"without": "tab:red", "smoothing": "tab:blue", "daemon": "tab:green", "online": "tab:olive"}
    for i, t in enumerate(evaluation.trajectories):
        colour = next((c for k, c in colours.items() if k in t.label), f"C{(i + 4) % 10}")
        dashed = "daemon" in t.label or "online" in t.label  # drawn over smoothing's curve, which it nearly follows
        ax.plot(t.stamps - start, 100.0 * t.horizontal, lw=1.0, color=colour, ls="--" if dashed else "-",
                label=f"{t.label}: max {100 * t.max:.1f} cm, RMS {100 * t.rms:.1f} cm")
    ax.set_xlabel("time since the session start [s]")
    ax.set_ylabel("horizontal footprint error [cm]")
    top = max(float(np.max(t.horizontal)) for t in evaluation.trajectories)
    ax.set_ylim(0.0, 100.0 * top * (1.15 + 0.1 * len(evaluation.trajectories)) + 1e-3)  # room for the legend
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("footprint error with and without adjustment", fontsize=10)


def _plot_calibration(ax_t: Any, ax_r: Any, cal: CalibrationErrors) -> None:
    """Calibration error per parameter [mm, mrad] with the reported 1-sigma as whiskers."""
    for axis, names, unit in ((ax_t, PARAMETERS[:3], "mm"), (ax_r, PARAMETERS[3:], "mrad")):
        values = [1e3 * cal.per_parameter[p] for p in names]
        # An undetermined parameter (variance 1e6) gets no whisker.
        sigma = [1e3 * cal.std[p] if 0.0 < cal.std.get(p, 0.0) < 1.0 else math.nan for p in names]
        axis.bar(names, values, yerr=sigma, capsize=4, color="tab:gray", ecolor="black",
                 label="estimate - truth; whiskers: reported 1 sigma")
        axis.axhline(0.0, color="black", lw=0.8)
        axis.set_ylabel(f"calibration error [{unit}]")
        axis.grid(True, axis="y", alpha=0.3)
    ax_t.set_title(f"translation: {1e3 * cal.translation:.2f} mm", fontsize=10)
    ax_r.set_title(f"rotation: {1e3 * cal.rotation:.2f} mrad ({math.degrees(cal.rotation):.3f} deg)", fontsize=10)
    ax_t.legend(loc="best", fontsize=7)


def build_figure(evaluation: Evaluation, title: str | None = None) -> Any:
    """The evaluation figure (a matplotlib ``Figure`` on an Agg canvas: no display, no global pyplot state).

    Top: the horizontal footprint error [cm] over the session time [s], one
    labelled curve per trajectory (with and without adjustment). Bottom, with
    a calibration: its error per parameter [mm, mrad], whiskers the reported 1 sigma.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cal = evaluation.calibration
    rows = [r for r, present in (("footprint", bool(evaluation.trajectories) or cal is None),
                                 ("calibration", cal is not None)) if present]
    heights = {"footprint": 1.7, "calibration": 1.0}
    fig = Figure(figsize=(10, 1.0 + 2.4 * sum(heights[r] for r in rows)), dpi=110)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(len(rows), 2, height_ratios=[heights[r] for r in rows], hspace=0.5, wspace=0.3)
    if rows[0] == "footprint":
        _plot_footprints(fig.add_subplot(grid[0, :]), evaluation)
    if cal is not None:
        _plot_calibration(fig.add_subplot(grid[-1, 0]), fig.add_subplot(grid[-1, 1]), cal)
    fig.suptitle(title or _default_title(evaluation.scenario), fontsize=11)
    fig.subplots_adjust(top=0.8 if len(rows) == 1 else 0.88, bottom=0.08 if len(rows) == 2 else 0.12)
    return fig


def plot_evaluation(evaluation: Evaluation, path: str | Path, title: str | None = None) -> Path:
    """Write ``build_figure``'s PNG to ``path`` (atomically: a temporary file renamed)."""
    path = Path(path)
    fig = build_figure(evaluation, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    tmp.replace(path)
    return path


def format_summary(evaluation: Evaluation) -> str:
    """The printed summary: one table of footprint errors, one of the calibration error."""
    s = evaluation.scenario
    opts = s.get("options") or {}
    lines = [f"{evaluation.folder}: {s.get('robot', '?')} {s.get('scenario', '?')}, seed {s.get('seed', '?')}, "
             f"{float(opts.get('duration', 0.0)):.1f} s"]
    if evaluation.trajectories:
        head = "horizontal footprint error"
        width = max(len(head), *(len(t.label) + 2 for t in evaluation.trajectories))
        lines.append(f"{head:<{width}}  {'max [cm]':>8}  {'RMS [cm]':>8}  {'poses':>11}  file")
        for t in evaluation.trajectories:
            poses_text = f"{len(t.stamps)}/{t.truth_poses}"
            lines.append(f"{'  ' + t.label:<{width}}  {100 * t.max:>8.2f}  {100 * t.rms:>8.2f}  {poses_text:>11}"
                         f"  {t.path}")
    c = evaluation.calibration
    if c is not None:
        lines.append(f"calibration error ({c.path} vs truth/extrinsic.yaml): translation {1e3 * c.translation:.3f} mm, "
                     f"rotation {1e3 * c.rotation:.3f} mrad ({math.degrees(c.rotation):.4f} deg)")
        parts = []
        for p in PARAMETERS:
            unit, scale = ("mm", 1e3) if p.startswith("t") else ("mrad", 1e3)
            std = c.std.get(p, math.nan)
            sig = f", {abs(c.per_parameter[p]) / std:.1f} sigma" if std > 0 else ""
            parts.append(f"  {p} {scale * c.per_parameter[p]:+8.3f} {unit:<4} (std {scale * std:.3f}{sig}; "
                         f"{c.observability.get(p, '?')})")
        lines.extend(parts)
    if evaluation.plot is not None:
        lines.append(f"plot: {evaluation.plot}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- --run


def find_calibration(folder: Path, calibration: str | Path | None = None) -> Path | None:
    """The calibration ``--run`` uses: ``calibration``, else DIR/calib.yaml, else DIR/calibration_supplied.yaml."""
    if calibration is not None and str(calibration):
        return Path(calibration)
    for name in (CALIBRATION_NAME, SUPPLIED_NAME):
        if (folder / name).is_file():
            return folder / name
    return None


def compute_outputs(folder: str | Path, calibration: str | Path | None = None, *, online: bool = True,
                    force: bool = False) -> dict[str, Path]:
    """Compute the missing outputs of a session folder in-process (``--run``); returns what it wrote.

    The calibration: ``find_calibration``, else ``slamcal calibrate`` on
    DIR/session written to DIR/calib.yaml. Then ``traj.tum`` and
    ``traj_noadjust.tum`` (``estimator.solve.smooth``) and, with ``online``,
    ``online.tum`` (``estimator.solve.online.run_online``), each only when missing
    (all with ``force``).
    """
    from estimator.core.kinematics import RobotModel
    from estimator.io.trajectories import write_tum
    from estimator.solve import smooth as sm

    folder = Path(folder)
    _check_folder(folder)
    paths = default_paths(folder)
    wanted = ["smoothed", "uncorrected"] + (["online"] if online else [])
    todo = [k for k in wanted if force or not paths[k].exists()]
    cal_path = find_calibration(folder, calibration)
    if not todo and cal_path is not None:
        return {}
    config = Config.from_yaml(folder / "config.yaml")
    robot = RobotModel(config.robot)
    written: dict[str, Path] = {}
    if cal_path is None:
        from estimator.solve.calibrate import calibrate_session

        log.info("evaluate --run: calibrating %s", folder / "session")
        cal = calibrate_session(folder / "session", config, robot).calibration  # its timing first
        cal_path = write_calibration(cal, paths["calibration"])
        written["calibration"] = cal_path
    else:
        cal = read_calibration(cal_path)
    # As `slamcal smooth` reads a session: the smoothed output with the session's own timing, the
    # uncorrected and online ones with the calibration's (``read_timed_session``).
    as_calibrated, _ = sm.read_timed_session(folder / "session", config, robot, cal, estimate=False)
    for key in todo:
        if key == "online":
            from estimator.solve.online import run_online

            log.info("evaluate --run: online estimator over %s", folder / "session")
            stamps, T, _ = run_online(as_calibrated, config, cal)
            exact = as_calibrated.stamps_ns  # the device stamps to the nanosecond: nine decimals
            written[key] = write_tum(paths[key], stamps if exact is None else exact, T, stamps_ns=exact is not None,
                                     header=f"slamcal evaluate --run: online estimator (run_online), {cal_path.name}")
        else:
            log.info("evaluate --run: smoothing %s (%s)", folder / "session", key)
            adjust = key == "smoothed"
            samples = sm.read_timed_session(folder / "session", config, robot, cal)[0] if adjust else as_calibrated
            result = sm.smooth(samples, config, cal, adjust=adjust)
            written[key] = sm.write_tum_trajectory(result, paths[key])
    return written


# --------------------------------------------------------------------------- CLI


def _labelled(text: str) -> tuple[str, str]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"expected LABEL=FILE, got {text!r}")
    return label, path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal evaluate``."""
    parser.description = ("Errors of slamcal's outputs in a simulated session folder against its truth: the "
                          "horizontal footprint error with and without adjustment (max, RMS, a plot over time) "
                          "and the calibration error.")
    parser.add_argument("folder", type=Path, metavar="DIR", help="a session folder written by slamcal simulate")
    parser.add_argument("--calibration", type=Path, metavar="FILE", help=f"calib.yaml (default DIR/{CALIBRATION_NAME})")
    for key, name, label in TRAJECTORIES:
        option = {"smoothed": "--traj", "uncorrected": "--traj-noadjust"}.get(key, f"--{key}")
        parser.add_argument(option, dest=key, type=Path, metavar="FILE",
                            help=f"{label} (default DIR/{name}; TUM or a bag with {FOOTPRINT_TOPIC})")
    parser.add_argument("--trajectory", action="append", type=_labelled, default=[], metavar="LABEL=FILE",
                        help="another footprint trajectory to evaluate (repeatable)")
    parser.add_argument("--plot", type=Path, metavar="FILE", help=f"the PNG to write (default DIR/{PLOT_NAME})")
    parser.add_argument("--no-plot", action="store_true", help="print the summary only")
    parser.add_argument("--run", action="store_true",
                        help="compute what is missing first: the calibration (calibrate DIR/session unless "
                             f"DIR/{CALIBRATION_NAME} or DIR/{SUPPLIED_NAME} exists), traj.tum, "
                             "traj_noadjust.tum (smooth) and online.tum (the online estimator, in-process)")


def main(args: argparse.Namespace) -> int:
    """``slamcal evaluate``."""
    folder: Path = args.folder
    if not folder.is_dir():
        raise SessionError(f"session folder not found: {folder}")
    _check_folder(folder)
    calibration = args.calibration
    if args.run:
        written = compute_outputs(folder, calibration)
        for key, path in written.items():
            print(f"computed {key}: {path}")
        if calibration is None:
            calibration = find_calibration(folder)
    paths = default_paths(folder)
    trajectories: list[tuple[str, str | Path]] = []
    for key, _, label in TRAJECTORIES:
        given = getattr(args, key)
        if given is not None:
            if not Path(given).exists():
                raise InputError(f"trajectory file not found: {given}")
            trajectories.append((label, given))
        elif paths[key].exists():
            trajectories.append((label, paths[key]))
    for label, path in args.trajectory:
        if not Path(path).exists():
            raise InputError(f"trajectory file not found: {path}")
        trajectories.append((label, path))
    if calibration is not None and not Path(calibration).is_file():
        raise InputError(f"calibration file not found: {calibration}")
    if args.plot is not None and not args.no_plot and (args.plot.name == "" or args.plot.is_dir()):
        raise InputError(f"--plot {str(args.plot)!r}: give a PNG file name (or --no-plot)")
    plot = "" if args.no_plot else args.plot
    result = evaluate(folder, calibration=calibration, trajectories=trajectories, plot=plot)
    print(format_summary(result))
    return 0


__all__ = [
    "Evaluation", "TrajectoryErrors", "add_arguments", "build_figure", "compute_outputs",
    "default_paths", "evaluate", "find_calibration", "format_summary", "main",
    "plot_evaluation", "read_footprints", "trajectory_errors",
]
