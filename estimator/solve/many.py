"""Several sessions through one per-session command: a process pool, one session per worker.

``slamcal smooth`` and ``slamcal calibrate`` given more than one session run
their single-session job once per session (``run_sessions``): ``--jobs N``
worker processes (spawned, so no thread state of the parent is inherited),
each session's printed lines kept together and shown in the order the
sessions were given. A session that fails is reported by its error line and
the rest are finished; the command's exit status is then the highest of the
failures' (2 for a bad session). Each result is written by the job itself,
atomically (``core.files``, ``io.bags``): a failed session leaves no file.

The per-session job is an ordinary function of an ``argparse.Namespace``:
the same job runs unchanged under any other scheduler (see the README).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import io
import multiprocessing
import sys
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from estimator.config import Config
from estimator.errors import ConfigError, SlamcalError


@dataclass(frozen=True)
class SessionRun:
    """What one session's job did: its exit status, what it printed, its error line (empty: none)."""

    session: Path
    status: int
    output: str
    error: str = ""


def session_names(sessions: Sequence[Path]) -> list[str]:
    """A file name per session, unique: its own name, or its last folders joined when names repeat.

    Raises:
        ConfigError: two sessions would still write the same file.
    """
    def name(path: Path, depth: int) -> str:
        parts = Path(path).resolve().parts[-depth:]
        return "-".join(p.removesuffix(".bag").removesuffix(".mcap").removesuffix(".db3") for p in parts)

    for depth in (1, 2, 3):
        names = [name(p, depth) for p in sessions]
        if len(set(names)) == len(names):
            return names
    raise ConfigError("sessions: two of them would write the same result file: "
                      + ", ".join(str(p) for p in sessions))


def main_sessions(args: argparse.Namespace, job: Callable[[argparse.Namespace], int], command: str,
                  outputs: dict[str, str]) -> int:
    """A command's ``main`` for one session or several: the single-session ``job`` once per session.

    Args:
        args: the command's arguments; ``args.session`` one path or a list, ``args.config``, ``args.jobs``.
        job: the single-session command (``main_one``).
        command: the command's name, for the report.
        outputs: the output options (``args.<name>``) that become a folder with several sessions,
            each mapped to the suffix of a session's file in it (``{"out": ".tum", "bag": ""}``);
            an output left as None stays None.

    Raises:
        ConfigError: a bad config (once, not per session), or an output that is a file.
    """
    sessions = list(args.session) if isinstance(args.session, list) else [args.session]
    if len(sessions) == 1:
        return job(argparse.Namespace(**{**vars(args), "session": sessions[0]}))
    Config.from_yaml(args.config)  # a bad config is one error, not one per session
    names = session_names(sessions)
    folders = {name: getattr(args, name) for name in outputs if getattr(args, name) is not None}
    for name, folder in folders.items():
        if folder.exists() and not folder.is_dir():
            raise ConfigError(f"--{name} {folder}: several sessions write a folder, and this is a file")
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)
    runs = [argparse.Namespace(**{**vars(args), "session": path,
                                  **{name: None if name not in folders else folders[name] / f"{session}{suffix}"
                                     for name, suffix in outputs.items()}})
            for path, session in zip(sessions, names, strict=True)]
    return run_sessions(job, runs, args.jobs, command)


def _run_one(job: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> SessionRun:
    """One session's job with its printed lines captured; any failure caught and named."""
    buffer = io.StringIO()
    status, error = 0, ""
    with contextlib.redirect_stdout(buffer):
        try:
            status = int(job(args) or 0)
        except SlamcalError as exc:
            status, error = exc.exit_status, str(exc)
        except Exception as exc:  # noqa: BLE001 - one session's bug must not end the others
            status = 1
            error = f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
            traceback.print_exc(file=sys.stderr)
    return SessionRun(args.session, status, buffer.getvalue(), error)


def run_sessions(job: Callable[[argparse.Namespace], int], runs: Sequence[argparse.Namespace], jobs: int,
                 command: str) -> int:
    """Run ``job`` on each namespace (one session each), ``jobs`` at a time; print the results in order.

    Args:
        job: the single-session command (a module-level function: it is sent to the workers by name).
        runs: one namespace per session (``session``, ``out`` and the rest filled in).
        jobs: worker processes; 1: one after the other in this process.
        command: the command's name, for the report lines.

    Returns:
        0 when every session succeeded, else the highest exit status of the failures.
    """
    if jobs < 1:
        raise ConfigError(f"--jobs: expected a number >= 1, got {jobs}")
    results: list[SessionRun | None] = [None] * len(runs)
    if jobs == 1 or len(runs) == 1:
        for k, args in enumerate(runs):
            results[k] = _run_one(job, args)
            _report(results[k], command)
    else:
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=min(jobs, len(runs)), mp_context=context) as pool:
            futures = [pool.submit(_run_one, job, args) for args in runs]
            for k, future in enumerate(futures):
                try:
                    results[k] = future.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died (killed, out of memory)
                    results[k] = SessionRun(runs[k].session, 1, "", f"the worker failed: {type(exc).__name__}: {exc}")
                _report(results[k], command)
    failed = [r for r in results if r is not None and r.status != 0]
    print(f"{command}: {len(runs) - len(failed)} of {len(runs)} sessions done"
          + (f"; failed: {', '.join(str(r.session) for r in failed)}" if failed else ""))
    return max((r.status for r in failed), default=0)


def _report(run: SessionRun | None, command: str) -> None:
    if run is None:
        return
    print(f"== {run.session}")
    if run.output:
        print(run.output, end="" if run.output.endswith("\n") else "\n")
    if run.error:
        named = run.error if str(run.session) in run.error else f"{run.session}: {run.error}"
        print(f"slamcal {command}: error: {named}", file=sys.stderr)
        print(f"error: {named}")
    sys.stdout.flush()


__all__ = ["SessionRun", "run_sessions", "session_names"]
