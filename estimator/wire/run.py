"""``slamcal run``: the daemon with an estimator chosen by name.

The one place the transport layer (``wire``) reaches the solvers
(``solve``): the daemon itself drives any ``core.interface.Estimator`` and
``core.interface.Localizer``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import threading
from pathlib import Path

from estimator.config import Config
from estimator.core.calibration import Calibration
from estimator.core.interface import Estimator, Localizer
from estimator.errors import ConfigError
from estimator.io.calibfile import read_calibration
from estimator.solve.passthrough import PassThroughEstimator
from estimator.wire.common import add_common_arguments, config_from_args, install_stop_handlers, keys_from_args
from estimator.wire.daemon import run_daemon
from estimator.wire.ros import Profile

ESTIMATORS = ("pass-through", "online")


def make_estimator(kind: str, config: Config, calibration: Calibration | None) -> Estimator:
    """An estimator by name: ``pass-through`` (uncorrected, fixed X) or ``online`` (iSAM2, estimator.solve.online)."""
    if kind == "pass-through":
        return PassThroughEstimator(config, calibration)
    if kind == "online":
        # The solver stack loads only when asked for (lazy, same layer).
        from estimator.solve.online import OnlineEstimator

        return OnlineEstimator(config, calibration)
    raise ConfigError(f"--estimator: unknown estimator '{kind}' (known: {', '.join(ESTIMATORS)})")


def make_localizer(config: Config) -> Localizer:
    """The navigation map (``estimator.solve.navframe.NavFrame``): ``<prefix>/tf``, ``/pose``, ``/initialpose``."""
    from estimator.solve.navframe import NavFrame  # lazy, same layer: GTSAM loads with it

    return NavFrame(config)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``slamcal run``."""
    add_common_arguments(parser)
    parser.add_argument("--calibration", type=Path,
                        help="calib.yaml (default: the state file's X, else extrinsic_guess)")
    parser.add_argument("--state-file", type=Path,
                        help="state file (default: daemon.state_file, else <prefix>.state.yaml)")
    parser.add_argument("--estimator", choices=ESTIMATORS, default="online",
                        help="pass-through: the uncorrected footprint with a fixed X; online: iSAM2 with drift "
                             "(default online)")
    parser.add_argument("--hold-back", type=float, metavar="S",
                        help="a device pose waits up to S seconds for the joint states of its corrected time "
                             "(joints that lag arrive late; default daemon.hold_back, 0: answer at once)")


def main(args: argparse.Namespace) -> int:
    """``slamcal run``."""
    if args.config is None:
        raise ConfigError("slamcal run needs --config (the robot's URDF and frames)")
    config = config_from_args(args)
    if getattr(args, "hold_back", None) is not None:
        if not (math.isfinite(args.hold_back) and 0.0 <= args.hold_back <= 10.0):
            raise ConfigError(f"--hold-back: expected 0 to 10 s, got {args.hold_back}")
        config = dataclasses.replace(config, daemon=dataclasses.replace(config.daemon, hold_back=args.hold_back))
    keys = keys_from_args(args, config)
    stop = threading.Event()
    install_stop_handlers(stop)
    calibration = read_calibration(args.calibration) if args.calibration is not None else None
    estimator = make_estimator(args.estimator, config, calibration)
    report = run_daemon(config, estimator, prefix=keys.prefix, connect=args.connect, listen=args.listen,
                        state_file=args.state_file, stop_event=stop, nav=make_localizer(config))
    names = Profile(keys, config.ros)
    for kind, counts in sorted(report.inputs.items()):
        print(f"{names.name(kind)}: {counts.get('received', 0)} received, {counts.get('accepted', 0)} accepted, "
              f"{counts.get('rejected', 0)} rejected")
    for kind, n in sorted(report.outputs.items()):
        print(f"{names.name(kind)}: {n} published")
    if report.state_file is not None:
        print(f"state: {report.state_file} ({report.state_saves} saves)")
    return 0


__all__ = ["ESTIMATORS", "add_arguments", "main", "make_estimator", "make_localizer"]
