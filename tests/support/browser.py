"""Headless Chromium for the dashboard's browser tests, and ``slamcal dashboard`` in a child process.

Chromium is Debian's (``/usr/bin/chromium``, ``.ci/run`` installs it), driven
by Playwright's Python package (``executable_path``: Playwright never
downloads a browser of its own). Without it the browser tests skip, except in
CI (``CI`` set), where they fail.
"""

from __future__ import annotations

import http.client
import os
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.support.processes import subprocess_env

CHROMIUM = os.environ.get("SLAMCAL_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
# A closed network: no background connections, no updates, no sync (each would be refused, many at a time).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-quic"]


def need_browser() -> None:
    """Skip (fail in CI) when Chromium or Playwright is missing."""
    problem = None
    if not Path(CHROMIUM).exists():
        problem = f"no Chromium at {CHROMIUM} (apt-get install chromium)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            problem = "no playwright (pip install playwright)"
    if problem:
        if os.environ.get("CI"):
            pytest.fail(problem)
        pytest.skip(problem)


@contextmanager
def chromium_page(width: int = 1400, height: int = 1000):
    """A page of a fresh headless Chromium; its console errors and uncaught exceptions in ``page.errors``."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(f"uncaught: {exc}"))
            page.on("console", lambda m: errors.append(f"console: {m.text}") if m.type == "error" else None)
            page.errors = errors  # type: ignore[attr-defined]
            yield page
        finally:
            browser.close()


def http_status(port: int, path: str = "/", headers: dict | None = None) -> int | None:
    """The status of GET ``path`` on 127.0.0.1:``port``, or None when nothing answers."""
    try:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
        conn.request("GET", path, headers=headers or {})
        status = conn.getresponse().status
        conn.close()
        return status
    except OSError:
        return None


def start_dashboard(http_port: int, *args: str, cwd: Path | None = None) -> subprocess.Popen:
    """``slamcal dashboard --http 127.0.0.1:PORT --no-multicast ARGS``, up (its page answers) when this returns."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "dashboard", "--no-multicast", "--http", f"127.0.0.1:{http_port}",
         *args],
        cwd=cwd, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30.0
    while http_status(http_port) is None:
        if proc.poll() is not None:
            raise AssertionError(f"slamcal dashboard exited: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("slamcal dashboard never answered on its port")
        time.sleep(0.1)
    return proc


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str, str]:
    """SIGTERM, then wait; (exit status, stdout, stderr). Killed if it does not end in time."""
    proc.terminate()
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err
