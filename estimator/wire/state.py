"""The daemon's state file: what an estimator's ``state()`` is saved as, and read back from.

The file is YAML: ``slamcal_daemon_state`` (``STATE_FORMAT``), ``saved_at``
[s since the epoch], ``prefix``, ``estimator`` (its class name) and
``state`` (the estimator's ``state()``, as plain data) and, with a navigation
map, ``nav`` (its ``state()``: each map segment's ``T_map_devicemap`` and what
it is made of, the last footprint, the frames). The daemon writes it
every ``daemon.state_period`` seconds and at SIGTERM/SIGINT, through
``core.files.atomic_write_text``: to a temporary file beside it
(``.<name>.*.tmp``), fsynced and renamed over the old one, so it is always
either the old or the new state, whenever the daemon is killed. At start the
temporaries a killed daemon left are removed and the state is restored; an
unreadable file is moved aside (``<file>.unreadable``) and the daemon starts
fresh.

This module reads and writes the file; the daemon decides what to do and
logs it.
"""

from __future__ import annotations

import glob
import time
from pathlib import Path
from typing import Any

import yaml

from estimator.config import Config
from estimator.core.files import atomic_write_text
from estimator.core.plain import to_plain

STATE_FORMAT = 1


class StateFileError(Exception):
    """The state file cannot be written, or cannot be read as a daemon state (one line)."""


def default_state_file(config: Config, prefix: str) -> Path:
    """``daemon.state_file``, or ``<prefix with / as _>.state.yaml`` in the working folder."""
    if config.daemon.state_file:
        path = Path(config.daemon.state_file)
        if not path.is_absolute() and config.source is not None:
            path = Path(config.source).parent / path
        return path
    return Path(f"{prefix.replace('/', '_')}.state.yaml")


def write_state(path: Path, state: dict[str, Any], *, prefix: str, estimator: str,
                nav: dict[str, Any] | None = None) -> None:
    """Write the state file atomically (fsynced, renamed over the old one).

    Args:
        path: the state file.
        state: the estimator's ``state()``.
        prefix: the daemon's key prefix.
        estimator: the estimator's class name.
        nav: the navigation map's ``state()`` (each map segment's ``T_map_devicemap``), or None.

    Raises:
        StateFileError: the file cannot be written (the old one is untouched).
    """
    doc = {
        "slamcal_daemon_state": STATE_FORMAT,
        "saved_at": time.time(),
        "prefix": prefix,
        "estimator": estimator,
        "state": to_plain(state, nonfinite_as_none=True),
    }
    if nav is not None:
        doc["nav"] = to_plain(nav, nonfinite_as_none=True)
    try:
        atomic_write_text(path, yaml.safe_dump(doc, sort_keys=False))
    except (OSError, yaml.YAMLError) as exc:
        raise StateFileError(str(exc)) from exc


def read_state(path: Path) -> dict[str, Any]:
    """The state file's document (its ``state`` is a mapping).

    Raises:
        StateFileError: unreadable, not YAML, or not a slamcal daemon state of
            ``STATE_FORMAT`` (the message is one line).
    """
    try:
        doc = yaml.safe_load(path.read_text())
        if not isinstance(doc, dict) or doc.get("slamcal_daemon_state") != STATE_FORMAT:
            raise ValueError(f"not a slamcal daemon state file (format {STATE_FORMAT})")
        if not isinstance(doc.get("state"), dict):
            raise ValueError("no 'state' mapping")
    except (OSError, ValueError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise StateFileError(" ".join(str(exc).split())[:160]) from exc
    return doc


def move_aside(path: Path) -> Path:
    """Move an unreadable state file to ``<file>.unreadable`` (best effort); that path."""
    aside = path.with_name(path.name + ".unreadable")
    try:
        path.replace(aside)
    except OSError:
        pass
    return aside


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove the temporaries a killed daemon left beside its state file; those removed."""
    try:
        stale = list(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))
    except OSError:
        return []
    removed = []
    for tmp in stale:
        try:
            tmp.unlink()
        except OSError:
            continue
        removed.append(tmp)
    return removed


__all__ = ["STATE_FORMAT", "StateFileError", "default_state_file", "move_aside", "read_state",
           "remove_stale_temporaries", "write_state"]
