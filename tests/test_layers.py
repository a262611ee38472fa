"""The house rule: estimator/'s subpackages import only downwards, and no module imports itself round a cycle.

Layers, bottom up (each may import those below it and its own):

    errors, progress                 the exception base, progress bars
    factors/                         residuals and closed forms: numpy and gtsam only
    core/, config                    the vocabulary: interface types, events, poses, samples, kinematics, calibration
    io/                              messages, validation, session files, calib.yaml, bags, trajectory formats
    timing/                          clock offset and joint latency, offline and online; `slamcal import`
    solve/                           graphs and solvers: pass-through, online, calibrate, smooth
    wire/                            Zenoh: keys, the daemon, replay / record / echo; only wire/run.py reaches solve/
    sim/                             simulator, evaluation, demo: nothing outside sim/ imports it
    cli                              the command table (imports by name, lazily)

Every import counts, lazy ones (inside functions) and ``TYPE_CHECKING`` ones included.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

from tests.support.paths import ROOT

PACKAGES = ("estimator", "factors")

RANK = {
    "estimator.errors": 0, "estimator.progress": 0,
    "factors": 1,
    "estimator.core": 2, "estimator.config": 2,
    "estimator.io": 3,
    "estimator.timing": 4,
    "estimator.solve": 5,
    "estimator.wire": 6,
    "estimator.sim": 7,
    "estimator.cli": 8,
    "estimator": 8,  # estimator/__init__.py
}
# The places the transport layer reaches the solvers: the daemon's estimator, the guided capture.
WIRE_TO_SOLVE = {"estimator.wire.run", "estimator.wire.capture"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> str:
    best = ""
    for name in RANK:
        if (module == name or module.startswith(name + ".")) and len(name) > len(best):
            best = name
    return best


def project_imports() -> dict[str, set[str]]:
    """Each project module -> the project modules it imports (anywhere in the file)."""
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    modules = {_module_name(p): p for p in files}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets: set[str] = set()
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                found = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for target in found:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    targets.add(target)
        graph[name] = targets
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Imports that break the layer order, one line each."""
    bad = []
    for src, targets in graph.items():
        ls = _layer(src)
        for dst in targets:
            ld = _layer(dst)
            if ls == ld:
                continue
            if RANK[ld] > RANK[ls]:
                bad.append(f"{src} imports {dst}: {ld} is above {ls}")
            elif ls == "estimator.wire" and ld == "estimator.solve" and src not in WIRE_TO_SOLVE:
                bad.append(f"{src} imports {dst}: only {', '.join(sorted(WIRE_TO_SOLVE))} may reach solve/")
            elif ls == "factors" and ld.startswith("estimator"):
                bad.append(f"{src} imports {dst}: factors/ knows nothing of estimator/")
    return sorted(bad)


def test_every_module_has_a_layer():
    graph = project_imports()
    assert graph, "no modules found"
    assert [m for m in graph if not _layer(m)] == []


def test_no_import_breaks_the_layer_order():
    assert layer_violations(project_imports()) == []


def test_no_import_cycle_lazy_imports_included():
    assert _cycles(project_imports()) == []


def test_the_rule_catches_an_upward_and_a_cyclic_import():
    graph = project_imports()
    graph["estimator.core.poses"] = graph["estimator.core.poses"] | {"estimator.wire.daemon"}
    assert any("estimator.core.poses imports estimator.wire.daemon" in line for line in layer_violations(graph))
    graph["estimator.wire.daemon"] = graph["estimator.wire.daemon"] | {"estimator.core.poses"}
    assert any({"estimator.core.poses", "estimator.wire.daemon"} <= set(c) for c in _cycles(graph))


def test_every_package_ships():
    """A plain (not editable) install carries every subpackage: pyproject lists them one by one."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {_module_name(p.parent) for pkg in PACKAGES for p in (ROOT / pkg).rglob("__init__.py")}
    assert found - listed == set()
