"""The folders show the layers: train -> interfaces -> runtime, never the other way round,
and the base install (runtime, interfaces) needs no training stack.

Every import statement of every module is read with ``ast`` (module level and inside
functions alike), so a lazy import cannot hide a wrong direction.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("runtime", "interfaces", "train")
MAY_IMPORT = {
    "runtime": {"runtime"},
    "interfaces": {"runtime", "interfaces"},
    "train": {"runtime", "interfaces", "train"},
}
"""The project folders each layer may import (third-party packages aside)."""
FORBIDDEN = ("torch", "gymnasium", "pandas", "matplotlib")
"""Not in the base install: runtime/ and interfaces/ must run without them."""


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def violations(layer: str, root: Path = ROOT) -> list[str]:
    """'file:line imports X' for every import of a project folder that ``layer`` may not use,
    and of the training stack from the base layers."""
    bad = []
    for path in sorted((root / layer).rglob("*.py")):
        for line, top in imported_modules(path):
            wrong_layer = top in LAYERS and top not in MAY_IMPORT[layer]
            heavy = layer != "train" and top in FORBIDDEN
            if wrong_layer or heavy:
                bad.append(f"{path.relative_to(root)}:{line} imports {top}")
    return bad


@pytest.mark.parametrize("layer", LAYERS)
def test_every_import_goes_down_the_layers(layer):
    assert violations(layer) == []


def test_the_check_catches_an_upward_import(tmp_path):
    # a module of runtime/ that imports interfaces/ inside a function, and one importing torch
    (tmp_path / "runtime").mkdir()
    (tmp_path / "runtime" / "bad.py").write_text("def f():\n    from interfaces.replay import ReplaySource\n")
    (tmp_path / "runtime" / "heavy.py").write_text("import torch.nn\n")
    (tmp_path / "runtime" / "ok.py").write_text("import numpy\nfrom runtime import constants\n")
    assert violations("runtime", tmp_path) == ["runtime/bad.py:2 imports interfaces", "runtime/heavy.py:1 imports torch"]


PROBE = r"""
import importlib, json, pkgutil, sys
import runtime, interfaces
failed, names = {}, []
for pkg in (runtime, interfaces):
    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if info.name.endswith(".__main__"):
            continue  # importing it would run the program
        names.append(info.name)
        try:
            importlib.import_module(info.name)
        except Exception as exc:  # a module that cannot even import is a failure too
            failed[info.name] = f"{type(exc).__name__}: {exc}"
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(json.loads(sys.argv[1])))
print(json.dumps({"modules": names, "failed": failed, "loaded": loaded}))
"""


def test_runtime_and_interfaces_import_no_training_stack():
    # what the AST check promises, confirmed by importing every module in a clean interpreter
    out = subprocess.run([sys.executable, "-c", PROBE, json.dumps(FORBIDDEN)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert "runtime.reward" in result["modules"] and "runtime.data.events" in result["modules"]
    assert result["failed"] == {}
    assert result["loaded"] == [], f"runtime/interfaces pulled in {result['loaded']}"
