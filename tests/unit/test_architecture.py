"""The package's structure as docs/architecture.md states it, read from the source's imports (those at
the top of a module and those inside functions alike): no import cycles between modules, zenoh
imported by the bus alone, and the dependency direction between the parts."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PARTS = {"po4ao.common": "common", "po4ao.plant": "plant", "po4ao.actor": "actor", "po4ao.learner": "learner",
         "po4ao.analysis": "analysis", "po4ao.compose": "compose", "po4ao.console": "console"}
"""The packages and their folders (pyproject.toml's package-dir, one folder per part)."""


def _modules() -> dict[str, Path]:
    out = {}
    for package, folder in PARTS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The modules of ours and the outside packages that `name` imports, anywhere in its source."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = {f"{base}.{a.name}" for a in node.names}
            submodules = names & MODULES.keys()  # `from . import service`: that module, not the package
            out.update(submodules if submodules == names else {base} | submodules)
    return out


def _graph() -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (a package's import counts as its __init__)."""
    graph = {}
    for name, path in MODULES.items():
        graph[name] = {m for m in _imports(name, path) if m in MODULES and m != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _part(module: str) -> str:
    return next(p for p in PARTS if module == p or module.startswith(p + "."))


def test_the_reader_finds_our_modules_and_their_imports():
    graph = _graph()
    assert "po4ao.common.transport.bus" in graph and "po4ao.actor.service" in graph
    assert "po4ao.common.transport.bus" in graph["po4ao.actor.service"]  # its lazy import, inside _serve
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_zenoh_is_imported_by_the_bus_alone():
    users = sorted(n for n, p in MODULES.items() if any(m == "zenoh" or m.startswith("zenoh.") for m in _imports(n, p)))
    assert users == ["po4ao.common.transport.bus"]


@pytest.mark.parametrize("part,allowed", [
    ("po4ao.common", set()),
    ("po4ao.plant", {"po4ao.common"}),
    ("po4ao.actor", {"po4ao.common"}),
    ("po4ao.learner", {"po4ao.common"}),
])
def test_dependency_direction(part, allowed):
    """common imports none of the others; the three services import common and never each other."""
    crossing = sorted((n, m) for n, deps in _graph().items() if _part(n) == part
                      for m in deps if _part(m) not in allowed | {part})
    assert crossing == []


def test_analysis_imports_common_alone():
    crossing = sorted((n, m) for n, deps in _graph().items() if _part(n) == "po4ao.analysis"
                      for m in deps if _part(m) not in ("po4ao.common", "po4ao.analysis"))
    assert crossing == []


def test_compose_takes_from_the_services_their_options_alone():
    """The supervisor starts the services as processes: of theirs it imports the options (their command
    lines) and the learner's checkpoint layout (where a run's replay episodes are), nothing that runs."""
    allowed = {f"po4ao.{s}.options" for s in ("plant", "actor", "learner")} | {"po4ao.learner.checkpoint"}
    crossing = sorted((n, m) for n, deps in _graph().items() if _part(n) == "po4ao.compose"
                      for m in deps if _part(m) in ("po4ao.plant", "po4ao.actor", "po4ao.learner") and m not in allowed)
    assert crossing == []
