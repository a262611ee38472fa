"""``slamcal`` in a child process: its environment, ``slamcal run`` started, waiting until it listens."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from tests.support.paths import ROOT


def subprocess_env() -> dict[str, str]:
    """This environment with the checkout first on PYTHONPATH (``python -m estimator.cli`` from any folder)."""
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def start_run(config_path: Path, calibration: Path, port: int, state_file: Path, cwd: Path) -> subprocess.Popen:
    """``slamcal run`` listening on 127.0.0.1:``port``, its output piped (text)."""
    return subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "run", "--config", str(config_path), "--calibration", str(calibration),
         "--listen", f"tcp/127.0.0.1:{port}", "--state-file", str(state_file)],
        cwd=cwd, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_listening(proc: subprocess.Popen, port: int, timeout: float = 30.0) -> None:
    """Until the child accepts TCP connections on 127.0.0.1:``port``; fails if it exits first or takes too long."""
    deadline = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"the child never listened on port {port} ({timeout} s)"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
