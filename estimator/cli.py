"""The `slamcal` command: a thin layer over typed library calls.

Each subcommand lives in its own module, which provides
``add_arguments(parser)`` and ``main(args) -> int``; this file only wires
them and maps slamcal's errors to the contract's exit statuses.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from estimator.errors import SlamcalError

# (command, module, one-line help)
COMMANDS = [
    ("demo", "estimator.sim.demo", "the whole system on a simulated Pepper, in one command"),
    ("simulate", "estimator.sim.simulate", "write a synthetic session with its ground truth"),
    ("calibrate", "estimator.solve.calibrate", "offline motion-based calibration of X = mount_T_device"),
    ("smooth", "estimator.solve.smooth", "offline smoothing: the corrected footprint trajectory in map"),
    ("evaluate", "estimator.sim.evaluate", "footprint and calibration errors of a simulated session"),
    ("run", "estimator.wire.run", "the online estimator daemon over Zenoh"),
    ("replay", "estimator.wire.replay", "publish a session over Zenoh with its timing"),
    ("record", "estimator.wire.record", "write what is on the slamcal keys to rosbag2 MCAP"),
    ("echo", "estimator.wire.echo", "print decoded messages on a Zenoh key"),
    ("dashboard", "estimator.wire.dashboard", "the live web page of one robot or a fleet, over Zenoh"),
    ("import", "estimator.timing.importing", "two plain trajectories (TUM or CSV) into a session"),
    ("capture", "estimator.wire.capture", "guided calibration capture: the next motion, until every sigma is met"),
    ("verify", "estimator.solve.verify", "check a calibration on a session it was not fitted on"),
]


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only the chosen command's module is imported (fast start-up)."""
    parser = argparse.ArgumentParser(
        prog="slamcal",
        description="Calibrate a SLAM device strapped to a robot and turn its pose into the robot's footprint pose.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="log what is going on (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="errors only, no progress bars")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name != command:
            continue
        module = importlib.import_module(module_name)
        adder = getattr(module, f"add_{name}_arguments", None) or module.add_arguments
        adder(p)
        p.set_defaults(_main=getattr(module, f"main_{name}", None) or module.main)
    return parser


def _command_of(argv: list[str]) -> str | None:
    names = {name for name, _, _ in COMMANDS}
    return next((a for a in argv if a in names), None)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    level = logging.ERROR if args.quiet else [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args._main(args) or 0)
    except SlamcalError as exc:
        print(f"slamcal {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
