"""The folders show the layers: train -> interfaces -> runtime, never the other way round,
and the base install (runtime, interfaces) needs no training stack. Inside the layers the rooms
keep their own order (``ROOM_MAY_IMPORT``, ``TOP_ROOMS``; docs/architecture.md draws it), and
every command is its room's ``cli`` module.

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

ROOT = Path(__file__).resolve().parents[2]
LAYERS = ("runtime", "interfaces", "train")
MAY_IMPORT = {
    "runtime": {"runtime"},
    "interfaces": {"runtime", "interfaces"},
    "train": {"runtime", "interfaces", "train"},
}
"""The project folders each layer may import (third-party packages aside)."""
FORBIDDEN = ("torch", "gymnasium", "pandas", "matplotlib")
"""Not in the base install: runtime/ and interfaces/ must run without them."""


ROOM_MAY_IMPORT = {
    "train.rl": ("train.rl", "train.plotting"),
    "train.export": ("train.export", "train.rl.networks", "train.rl.checkpoint", "train.rl.config", "train.plotting"),
    "runtime.safety": ("runtime.safety", "runtime.constants", "runtime.contracts", "runtime.common"),
}
"""Room -> the only project modules (and the packages under them) it may import, within its own layer:
the learner stands alone in train/; the exporter reads a trained actor (its networks, its checkpoint, and
the config a run saved) and nothing else of the learner; the safety room (the supervisor, the envelope,
the cruise and the driver's state machine, twinned in the generated C) rests only on constants,
contracts and the shared helpers, so its rules can be read (and proved) alone."""
TOP_ROOMS = ("train.bench", "train.sweep", "train.scenarios", "train.ring")
"""Rooms on top: no module outside one of them imports it."""
TRAIN_TOP_MODULES = {"__init__.py", "plotting.py"}
"""train/'s own modules, beside its rooms: the package and the one helper every figure shares."""


def imported_names(path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every absolute import in ``path`` (``from a.b import c``: ``a.b.c``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in ``path``."""
    return sorted({(line, name.split(".")[0]) for line, name in imported_names(path)})


def _module(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _within(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def room_violations(root: Path = ROOT) -> list[str]:
    """'file:line imports X' for every import that breaks ``ROOM_MAY_IMPORT`` or ``TOP_ROOMS``."""
    bad = []
    for path in sorted(p for layer in LAYERS for p in (root / layer).rglob("*.py")):
        me = _module(path, root)
        for line, name in imported_names(path):
            same_layer = name.split(".")[0] == me.split(".")[0]
            wrong_room = any(_within(me, [room]) and same_layer and not _within(name, allowed)
                             for room, allowed in ROOM_MAY_IMPORT.items())
            below_top = any(_within(name, [room]) and not _within(me, [room]) for room in TOP_ROOMS)
            if wrong_room or below_top:
                bad.append(f"{path.relative_to(root)}:{line} imports {name}")
    return bad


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


def test_the_rooms_keep_their_order():
    assert room_violations() == []


def test_the_room_check_catches_a_wrong_import(tmp_path):
    for room in ("train/rl", "train/bench", "train/export", "runtime/safety"):
        (tmp_path / room).mkdir(parents=True)
    (tmp_path / "train" / "rl" / "loop.py").write_text("def f():\n    from train.evaluation.figures import g\n")
    (tmp_path / "train" / "export" / "graph.py").write_text("from train.rl.networks import Actor\n"
                                                            "from train.rl.ddpg import PopulationDDPG\n")
    (tmp_path / "runtime" / "safety" / "rule.py").write_text("from runtime.safety.envelope import F32\n"
                                                             "from runtime.plant import PlantConfig\n")
    (tmp_path / "train" / "bench" / "x.py").write_text("from train.bench.y import z\n")
    (tmp_path / "train" / "rl" / "cli.py").write_text("import train.bench.x\n")
    assert room_violations(tmp_path) == [
        "runtime/safety/rule.py:2 imports runtime.plant.PlantConfig",
        "train/export/graph.py:2 imports train.rl.ddpg.PopulationDDPG",
        "train/rl/cli.py:1 imports train.bench.x",
        "train/rl/loop.py:2 imports train.evaluation.figures.g",
    ]


def test_train_has_rooms_and_one_shared_helper():
    top = {p.name for p in (ROOT / "train").glob("*.py")}
    assert top == TRAIN_TOP_MODULES
    rooms = [p for p in (ROOT / "train").iterdir() if p.is_dir() and (p / "__init__.py").is_file()]
    assert len(rooms) >= 9


def test_every_command_is_its_rooms_cli():
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    assert len(scripts) >= 14
    for command, target in scripts.items():
        module, _, func = target.partition(":")
        assert module.endswith(".cli") and func == "main", f"{command} = {target}"
        assert (ROOT / module.replace(".", "/")).with_suffix(".py").is_file(), f"{command}: {module} is not a file"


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
    assert "runtime.scoring.reward" in result["modules"] and "runtime.data.events" in result["modules"]
    assert result["failed"] == {}
    assert result["loaded"] == [], f"runtime/interfaces pulled in {result['loaded']}"
