"""``slamcal demo`` end to end: a subprocess of the CLI, real Zenoh on loopback (a free port, no scouting).

``--quick`` runs the whole chain on short sessions (bidir 20 s, swing 12 s,
replayed at 6x): simulate, calibrate, the daemon over Zenoh with the online
estimator, smoothing, evaluation. The default demo (42 s + 40 s sessions) is
the same code with longer sessions.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from estimator import cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_demo(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "estimator.cli", "demo", *argv], capture_output=True, text=True,
                          timeout=timeout)


def rows(out: str) -> dict[tuple[str, str], tuple[float, float, int, int]]:
    """The swing table: (calibration, footprint) -> (max [cm], RMS [cm], answered, poses)."""
    table: dict[tuple[str, str], tuple[float, float, int, int]] = {}
    cal = ""
    for line in out.splitlines():
        m = re.match(r"^  (\S.{29}|\s{30}) (uncorrected|daemon|smoothing) .*?\s(\d+\.\d)\s+(\d+\.\d)\s+(\d+)/(\d+)",
                     line)
        if m:
            cal = m.group(1).strip() or cal
            table[("bidir" if cal.startswith("bidir") else "supplied", m.group(2))] = (
                float(m.group(3)), float(m.group(4)), int(m.group(5)), int(m.group(6)))
    return table


def test_quick_demo_runs_end_to_end_and_prints_its_table(tmp_path):
    out_dir = tmp_path / "demo"
    proc = run_demo("--quick", "--out", str(out_dir))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    for step in ("simulating", "calibrating", "daemon", "replaying", "smoothing", "done"):
        assert step in out, step
    m = re.search(r"translation error (\d+\.\d+) mm, rotation error (\d+\.\d+) mrad", out)
    assert m, out
    # The bidir bounds: 1 mm, 0.3 mrad (+ a short session's margin).
    assert float(m.group(1)) < 1.0 and float(m.group(2)) < 0.5
    table = rows(out)
    assert set(table) == {(c, f) for c in ("bidir", "supplied") for f in ("uncorrected", "daemon", "smoothing")}, out
    for (cal, kind), (mx, rms, answered, poses) in table.items():
        assert answered == poses == 361, (cal, kind)  # the daemon answered every device pose of the 12 s session
        assert rms <= mx
    for cal in ("bidir", "supplied"):
        assert table[(cal, "daemon")][0] < 10.0 and table[(cal, "smoothing")][0] < 5.0
        assert table[(cal, "uncorrected")][0] > 3 * table[(cal, "daemon")][0]
    plots = re.search(r"^plots: (.+)$", out, re.M).group(1).split(", ")
    assert len(plots) == 3
    for p in plots:
        assert Path(p).read_bytes().startswith(PNG_MAGIC)
    for name in ("daemon.tum", "traj.tum", "traj_noadjust.tum", "daemon_supplied.tum", "traj_supplied.tum",
                 "calib.yaml"):
        assert (out_dir / "swing" / name).is_file(), name
    # A second run into the same folder refuses (exit 2) unless --force.
    again = run_demo("--quick", "--out", str(out_dir), "--calibration", "bidir")
    assert again.returncode == 2 and "--force" in again.stderr and len(again.stderr.strip().splitlines()) == 1


def test_demo_help_explains(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["demo", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for word in ("--quick", "--out", "--rate", "--calibration", "Zenoh", "swing", "bidir", "supplied"):
        assert word in text, word


def test_bad_demo_options_are_usage_errors(tmp_path, capsys):
    assert cli.main(["demo", "--rate", "0", "--out", str(tmp_path / "d")]) == 2
    assert "--rate" in capsys.readouterr().err
