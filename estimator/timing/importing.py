"""``slamcal import``: two plain trajectories into a session, the clock offset found if asked.

The formats and the session writing are ``io.trajectories``'; this command
sits above the timing layer because ``--time-offset auto`` runs its search.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from estimator.config import TimeConfig
from estimator.core.events import Reason
from estimator.core.samples import InputReport
from estimator.errors import InputError
from estimator.io.trajectories import FORMATS, import_trajectories, read_rows
from estimator.timing.search import OffsetEstimate, estimate_time_offset


def estimate_import_offset(
    mount: str | Path, device: str | Path, fmt: str, max_offset: float = 7200.0,
) -> OffsetEstimate:
    """The clock offset (device minus mount clock) between two trajectory files, from their rotations.

    Returns:
        ``timing.search.OffsetEstimate`` (``accepted`` false when the motion cannot tell).
    """
    m_stamps, _, m_q = read_rows(Path(mount), fmt, None, None, "mount")
    d_stamps, _, d_q = read_rows(Path(device), fmt, None, None, "device")
    return estimate_time_offset(d_stamps, d_q, m_stamps, m_q, TimeConfig(max_offset=max_offset))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `slamcal import`."""
    parser.add_argument("--mount", required=True, type=Path, help="T_odom_mount poses of the mount (robot side)")
    parser.add_argument("--device", required=True, type=Path, help="T_map_device poses of the SLAM device")
    parser.add_argument("--format", choices=FORMATS, default=None,
                        help="tum (stamp tx ty tz qx qy qz qw), csv (t, x, y, z, qx, qy, qz, qw, no header) or"
                             " opencv (YAML station pairs: T1_i for --mount, T2_i for --device; give the same file"
                             " twice); default: csv for .csv, opencv for .yml, else tum")
    parser.add_argument("--out", required=True, type=Path, help="folder for session/ and config.yaml")
    parser.add_argument("--force", action="store_true", help="replace an existing session and config")
    parser.add_argument("--time-offset", default=None, metavar="S|auto",
                        help="device clock minus mount clock [s]: the mount stamps are written on the device clock;"
                             " 'auto' finds it from the rotations (+-2 h); default: stamps as they are"
                             " (slamcal calibrate finds the offset itself)")


def main(args: argparse.Namespace) -> int:
    """`slamcal import`: print what was written and what was fixed on the way."""
    suffix = args.mount.suffix.lower()
    fmt = args.format or {".csv": "csv", ".yml": "opencv", ".yaml": "opencv"}.get(suffix, "tum")
    report = InputReport()
    offset = 0.0
    if args.time_offset is not None:
        if args.time_offset == "auto":
            est = estimate_import_offset(args.mount, args.device, fmt)
            if not est.accepted:
                raise InputError(f"--time-offset auto: {est.reason}; give the offset in seconds")
            offset = est.time_offset
            print(f"time offset (device - mount clock): {offset:+.4f} s +- {est.std * 1e3:.2f} ms "
                  f"(rotation-speed correlation {est.correlation:.2f}); mount stamps shifted by it")
        else:
            try:
                offset = float(args.time_offset)
            except ValueError:
                raise InputError(f"--time-offset: expected seconds or 'auto', got {args.time_offset!r}") from None
            if not np.isfinite(offset):
                raise InputError(f"--time-offset: expected a finite number, got {args.time_offset!r}")
    session = import_trajectories(args.mount, args.device, fmt, args.out, force=args.force, report=report,
                                  time_offset=offset)
    print(f"wrote {session} and {args.out / 'config.yaml'}")
    for path in (args.mount, args.device):
        fixed = {reason: report.count(reason, str(path))
                 for reason in (Reason.OUT_OF_ORDER, Reason.DUPLICATE_STAMP, Reason.QUATERNION_NORMALISED)}
        notes = ", ".join(f"{n} {reason.replace('_', ' ')}" for reason, n in fixed.items() if n)
        print(f"  {path}: {notes or 'nothing to fix'}")
    return 0


__all__ = ["add_arguments", "estimate_import_offset", "main"]
