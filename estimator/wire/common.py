"""What the Zenoh commands share: the common options, and the config, keys and session they name.

``slamcal run``, ``replay``, ``record`` and ``echo`` take ``--config``,
``--prefix``, ``--connect``, ``--listen``, ``--no-multicast``,
``--zenoh-config`` (a Zenoh JSON5 file, the config's ``zenoh.config_file``)
and ``--ros-profile`` (``ros.profile``: which keys, ``wire.ros``); SIGINT and
SIGTERM stop each of them cleanly.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import threading
from pathlib import Path

import zenoh

from estimator.config import ROS_PROFILES, Config
from estimator.wire import zenoh_io as zio


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """--config, --prefix, --connect, --listen, --no-multicast (the Zenoh tools and the daemon share them)."""
    parser.add_argument("--config", type=Path, help="slamcal config (topics, daemon.prefix, zenoh section)")
    parser.add_argument("--prefix", help="Zenoh key prefix (default: the config's daemon.prefix, 'slamcal')")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--no-multicast", action="store_true",
                        help="no multicast scouting (only the explicit endpoints)")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE",
                        help="a Zenoh JSON5 config file (TLS, authentication, access control, ...), loaded first; "
                             "the zenoh section and --connect/--listen go on top (default: zenoh.config_file)")
    parser.add_argument("--ros-profile", choices=ROS_PROFILES,
                        help="the keys: slamcal (<prefix>/...), bridge (zenoh-bridge-ros2dds: <namespace>/<topic>) "
                             "or rmw_zenoh (ROS 2's Zenoh middleware: its keys, graph tokens and attachments; "
                             "default: ros.profile)")


def config_from_args(args: argparse.Namespace) -> Config:
    """The config named by --config (or the defaults), with --no-multicast, --zenoh-config, --ros-profile applied."""
    config = Config.from_yaml(args.config) if getattr(args, "config", None) else Config()
    zenoh_section = config.zenoh
    if getattr(args, "no_multicast", False):
        zenoh_section = dataclasses.replace(zenoh_section, multicast_scouting=False)
    if getattr(args, "zenoh_config", None) is not None:
        zenoh_section = dataclasses.replace(zenoh_section, config_file=Path(args.zenoh_config))
    if getattr(args, "ros_profile", None) is not None:
        config = dataclasses.replace(config, ros=dataclasses.replace(config.ros, profile=args.ros_profile))
    return dataclasses.replace(config, zenoh=zenoh_section)


def keys_from_args(args: argparse.Namespace, config: Config) -> zio.Keys:
    """The prefix from --prefix or the config, checked."""
    prefix = args.prefix if getattr(args, "prefix", None) is not None else config.daemon.prefix
    zio.check_prefix(prefix, "--prefix" if getattr(args, "prefix", None) is not None else "daemon.prefix")
    return zio.Keys(prefix)


def open_from_args(args: argparse.Namespace, config: Config) -> zenoh.Session:
    """A Zenoh session from the config's zenoh section (and its config file) plus --connect/--listen."""
    return zio.open_session(config.zenoh, args.connect, args.listen)



def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (only possible from the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


__all__ = ["add_common_arguments", "config_from_args", "install_stop_handlers", "keys_from_args", "open_from_args"]
