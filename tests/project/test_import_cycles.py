"""No import cycles among the project's modules, module-level or lazy: no import of a module, at
its top or inside a function (``if TYPE_CHECKING:`` blocks aside), leads back to it. A module-level
cycle works only by import order and loads more than the importer asked for (``import
train.export.graph`` once loaded the whole ``cf-export`` command); a lazy one hides two modules that
need each other, whose shared part belongs in a third (``runtime.scenarios.family``, once a private
function of the suite that the maneuvers imported late)."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("runtime", "interfaces", "train")


def _modules(root: Path, packages=PACKAGES) -> dict[str, Path]:
    mods = {}
    for pkg in packages:
        for path in (root / pkg).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return mods


def _imports(tree: ast.Module) -> Iterator[tuple[str, str | None]]:
    """(module, name or None) of every absolute import, at the top or in a function; not those in an
    ``if TYPE_CHECKING:`` block, which never run."""
    guarded = [node for node in ast.walk(tree)
               if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)]
    skipped = {id(n) for node in guarded for n in ast.walk(node)}
    for n in ast.walk(tree):
        if id(n) in skipped:
            continue
        if isinstance(n, ast.Import):
            yield from ((a.name, None) for a in n.names)
        elif isinstance(n, ast.ImportFrom) and n.level == 0 and n.module:
            yield from ((n.module, a.name) for a in n.names)


def import_graph(root: Path, packages=PACKAGES) -> dict[str, set[str]]:
    """Module -> the project modules its import runs: each imported module and, as Python does, the
    packages above it (but not the importer's own packages, which are already being imported)."""
    mods = _modules(root, packages)
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps = set()
        for module, attr in _imports(ast.parse(path.read_text(encoding="utf-8"))):
            target = f"{module}.{attr}" if attr and f"{module}.{attr}" in mods else module
            while target and target not in mods:
                target = target.rpartition(".")[0]
            while target:
                if target != name and not name.startswith(target + "."):
                    deps.add(target)
                target = target.rpartition(".")[0]
        graph[name] = {d for d in deps if d in mods}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_project_has_no_import_cycles():
    graph = import_graph(ROOT)
    assert len(graph) > 100 and "train.rl.training_loop" in graph  # it read the project
    assert "runtime.loop" in graph["runtime.cli"]
    assert cycles(graph) == []


def test_a_cycle_through_a_package_init_is_found(tmp_path):
    pkg = tmp_path / "runtime"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from runtime.sub.cli import main\n")  # the eager import
    (pkg / "sub" / "cli.py").write_text("import json\n\ndef main():\n    from runtime.a import x\n")
    (pkg / "sub" / "graph.py").write_text("from runtime import sub\n")
    (pkg / "a.py").write_text("from runtime.sub.graph import y\n")
    # importing runtime.sub.graph runs runtime/sub/__init__.py first, which imports cli, whose main imports a
    found = [["runtime.a", "runtime.sub", "runtime.sub.cli"]]
    assert cycles(import_graph(tmp_path, ("runtime",))) == found  # a lazy import closes a cycle too
    (pkg / "sub" / "cli.py").write_text("from runtime.a import x\n")
    assert cycles(import_graph(tmp_path, ("runtime",))) == found
    (pkg / "sub" / "cli.py").write_text("from typing import TYPE_CHECKING\n"
                                        "if TYPE_CHECKING:\n    from runtime.a import x\n")
    assert cycles(import_graph(tmp_path, ("runtime",))) == []  # never runs
