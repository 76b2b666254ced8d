"""Data flows one way (issue 10): no import cycle among ccmbrl's modules, lower stages never import
higher ones, and the oracle's controller is built in one place."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Where each import name's files live (envs/ and agents/ install as ccmbrl.envs / ccmbrl.agents).
SOURCES = {
    "ccmbrl": ROOT / "ccmbrl",
    "ccmbrl.envs": ROOT / "envs",
    "ccmbrl.agents": ROOT / "agents",
}
#: Stages a lower stage must not import (lazily either): the flow of docs/architecture.md.
HIGHER = ("ccmbrl.evaluation", "ccmbrl.sweep", "ccmbrl.cli", "ccmbrl.report", "ccmbrl.compare")
LOWER = (
    "ccmbrl.envs", "ccmbrl.data", "ccmbrl.models", "ccmbrl.losses", "ccmbrl.training",
    "ccmbrl.planning", "ccmbrl.tasks", "ccmbrl.oracle", "ccmbrl.control", "ccmbrl.recipes",
)  # fmt: skip


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = [p for p in path.relative_to(folder).with_suffix("").parts if p != "__init__"]
            if pkg == "ccmbrl" and parts and parts[0] in ("envs", "agents"):
                continue  # a source-tree link, not a module of its own
            mods[".".join([pkg, *parts])] = path
    return mods


def _graph() -> dict[str, set[str]]:
    """Module → the ccmbrl modules it imports, anywhere in its body (function-level included).

    An edge between a package and its own submodules is left out (an ``__init__`` re-exports)."""
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for t in targets:
                dep = resolve(t) if t.startswith("ccmbrl") else None
                if (
                    dep
                    and dep != name
                    and not (dep.startswith(name + ".") or name.startswith(dep + "."))
                ):
                    deps.add(dep)
        graph[name] = deps
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle, or ``None``."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph.get(v, ())):
            if state.get(w) == 1:
                return path[path.index(w) :] + [w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = 2
        path.pop()
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_graph_sees_the_packages_split_in_issue_10():
    graph = _graph()
    for name in ("ccmbrl.evaluation.control", "ccmbrl.sweep.cells", "ccmbrl.cli.commands"):
        assert name in graph
    assert "ccmbrl.evaluation" in graph["ccmbrl.sweep.cells"]  # lazy imports count too


def test_no_import_cycle():
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " → ".join(cycle)


def test_lower_stages_never_import_higher_ones():
    graph = _graph()
    bad = [
        f"{m} imports {d}"
        for m, deps in graph.items()
        if m.startswith(LOWER)
        for d in deps
        if d.startswith(HIGHER)
    ]
    assert not bad, bad
    assert not any(d.startswith("ccmbrl.sweep") for d in graph["ccmbrl.report"])


def test_the_oracle_controller_is_built_in_one_place():
    # the CLI and the sweep score the oracle through ccmbrl.evaluation.oracle_controller only
    for package in ("cli", "sweep"):
        for path in (ROOT / "ccmbrl" / package).rglob("*.py"):
            text = path.read_text(encoding="utf-8")
            for name in ("StateOracle(", "import StateOracle", "oracle_cost", "oracle_latent_fn"):
                assert name not in text, f"{path.relative_to(ROOT)} uses {name}"
    # and nothing but the oracle controller builds the oracle's quadratic cost
    users = sorted(
        str(path.relative_to(ROOT))
        for folder in ("ccmbrl", "envs", "agents", "benchmarks", "examples")
        for path in (ROOT / folder).rglob("*.py")
        if "oracle_cost(" in path.read_text(encoding="utf-8")
        and "experiments" not in path.parts  # the lab notebook, kept as it was run
    )
    assert users == ["ccmbrl/evaluation/controllers.py"]
