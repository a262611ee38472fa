"""``slamcal smooth`` and ``slamcal calibrate`` on several sessions: ``--jobs N`` worker processes.

Four sessions, one of them corrupt: three results, one clear error naming
the corrupt one, exit status 2, and nothing written for it (no file, no
partial file).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimator.io.calibfile import read_calibration
from estimator.io.trajectories import read_tum
from tests.support.paths import ROOT
from tests.support.processes import subprocess_env


def _sessions(simulated, tmp_path: Path) -> tuple[list[Path], Path, Path]:
    folders = [simulated("pepper", "bidir", seed) for seed in (0, 1, 2)]
    corrupt = tmp_path / "corrupt" / "session"
    shutil.copytree(folders[0] / "session", corrupt)
    mcap = next(corrupt.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 3] + bytes(200))  # cut short, then garbage
    sessions = [folders[0] / "session", folders[1] / "session", corrupt, folders[2] / "session"]
    return sessions, folders[0] / "config.yaml", corrupt


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "estimator.cli", *argv], cwd=ROOT, env=subprocess_env(),
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_smooth_four_sessions_one_corrupt_with_two_jobs(simulated, tmp_path):
    sessions, config, corrupt = _sessions(simulated, tmp_path)
    out = tmp_path / "smoothed"
    bags = tmp_path / "bags"
    run = _run("smooth", *map(str, sessions), "--config", str(config), "--out", str(out), "--bag", str(bags),
               "--jobs", "2")
    assert run.returncode == 2, run.stderr
    errors = [line for line in run.stderr.splitlines() if line.startswith("slamcal smooth: error:")]
    assert len(errors) == 1 and str(corrupt) in errors[0] and "not a readable bag" in errors[0], run.stderr
    assert "3 of 4 sessions done" in run.stdout
    written = sorted(p.name for p in out.iterdir())
    assert len(written) == 3 and all(name.endswith(".tum") for name in written), written
    assert not any("corrupt" in name for name in written)
    assert sorted(p.name for p in bags.iterdir() if not p.name.startswith(".")) == [n[:-4] for n in written]
    assert not [p for p in (*out.iterdir(), *bags.iterdir()) if p.name.startswith(".")]  # no partial file left
    # Each result is the session's own: the same as smoothing it alone.
    alone = tmp_path / "alone.tum"
    assert _run("smooth", str(sessions[1]), "--config", str(config), "--out", str(alone)).returncode == 0
    mine = next(p for p in out.iterdir() if p.name.startswith(sessions[1].parent.name))
    (sa, Ta), (sb, Tb) = read_tum(alone), read_tum(mine)
    assert np.array_equal(sa, sb) and np.array_equal(Ta, Tb)


@pytest.mark.slow
def test_calibrate_several_sessions_one_corrupt(simulated, tmp_path):
    sessions, config, corrupt = _sessions(simulated, tmp_path)
    out = tmp_path / "calibrations"
    run = _run("calibrate", *map(str, sessions), "--config", str(config), "--out", str(out), "--jobs", "2")
    assert run.returncode == 2, run.stderr
    assert sum(line.startswith("slamcal calibrate: error:") for line in run.stderr.splitlines()) == 1
    written = sorted(out.iterdir())
    assert len(written) == 3
    for path in written:
        read_calibration(path)  # complete, readable
    assert "3 of 4 sessions done" in run.stdout


def test_several_sessions_need_distinct_names_and_a_folder(simulated, tmp_path):
    folder = simulated("pepper", "bidir", 0)
    file_out = tmp_path / "file.tum"
    file_out.write_text("")
    run = _run("smooth", str(folder / "session"), str(folder / "session"), "--config", str(folder / "config.yaml"),
               "--out", str(tmp_path / "o"))
    assert run.returncode == 2 and "same result file" in run.stderr
    run = _run("smooth", str(folder / "session"), str(tmp_path / "x" / "session"), "--config",
               str(folder / "config.yaml"), "--out", str(file_out))
    assert run.returncode == 2 and "a folder" in run.stderr
