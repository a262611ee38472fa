"""Each ``scripts/bench_*.py`` runs small (importable ``main(argv)``) and prints its ratio."""

from __future__ import annotations

import importlib.util
import re

import pytest

from tests.support.paths import ROOT

SCRIPTS = ROOT / "scripts"

# Small arguments per script (a few seconds each); what each must print.
SMALL = {
    "bench_calibration": (["--runs", "1", "--duration", "8"], r"Error ratio to slamcal"),
    "bench_daemon": (["--duration", "60", "--poses", "40", "--rate", "30"], r"bare hop p50 \d.*last / first wall \d"),
    "bench_smooth": (["--duration", "30", "--repeat", "1"], r"ratio: Eq\. 5 alone / smoothing throughput = \d"),
}


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"_{name}", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", sorted(p.stem for p in SCRIPTS.glob("bench_*.py")))
def test_bench_script_runs_small_and_prints_its_ratio(name, tmp_path, capsys):
    if name not in SMALL:
        pytest.fail(f"scripts/{name}.py: no small arguments known: "
                    "add them to SMALL in tests/acceptance/test_bench_scripts.py")
    argv, expected = SMALL[name]
    module = load(name)
    assert module.main([*argv, "--out", str(tmp_path)]) in (0, None)
    out = capsys.readouterr().out
    assert re.search(expected, out), out


def test_bench_smooth_figures_hold_together(tmp_path, capsys):
    bench = load("bench_smooth")
    assert bench.main(["--duration", "30", "--repeat", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rates = {m.group(1).strip(): float(m.group(2))
             for m in re.finditer(r"^(\S.*?\))\s+\d+\.\d+\s+(\d+)x", out, re.M)}
    assert set(rates) >= {"smoothing (estimator.solve.smooth)", "Eq. 5 alone (align_to_floor_batch)"}, out
    ratio = float(re.search(r"throughput = (\d+\.\d+)", out).group(1))
    expected = rates["Eq. 5 alone (align_to_floor_batch)"] / rates["smoothing (estimator.solve.smooth)"]
    assert ratio == pytest.approx(expected, rel=0.02)


@pytest.mark.slow
def test_bench_daemon_compares_the_latency_with_a_dashboard_attached(tmp_path, capsys):
    bench = load("bench_daemon")
    argv = ["--duration", "30", "--poses", "30", "--rate", "30", "--dashboard", "--dashboard-rounds", "1"]
    assert bench.main([*argv, "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"ratio with a dashboard / neither: p50 \d+\.\d+x, p99 \d+\.\d+x", out), out
    pushed = int(re.search(r"the page got (\d+) messages", out).group(1))
    assert pushed > 0, out  # the dashboard really served a page while the daemon was measured
