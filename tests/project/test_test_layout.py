"""The tests mirror the packages: the test of module ``a/b/m.py`` is ``tests/a/b/test_m.py``, or
``tests/a/b/test_m_<aspect>.py`` for one aspect of it (``test_source_two_process.py``: the CAN
source across two processes). Tests that span the project (the layering, the docs, the command
hashes, what every command shares) live in ``tests/project/``. Helpers that tests share are
modules of ``tests/`` whose names do not start with ``test_``."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TESTS = ROOT / "tests"
PACKAGES = ("runtime", "interfaces", "train")
CROSS_CUTTING = "project"
"""The folder of the tests that span the project."""


def module_under_test(test: Path, root: Path = ROOT) -> Path | None:
    """The module (or package) ``test`` is named after, where it exists; None otherwise (and for
    the cross-cutting folder, whose tests are named after what they check)."""
    rel = test.relative_to(root / "tests")
    folder, name = rel.parent, rel.stem[len("test_"):]
    if not folder.parts or folder.parts[0] not in PACKAGES:
        return None
    package = root / folder
    candidates = [p for p in package.iterdir() if (p.suffix == ".py" and p.stem != "__init__")
                  or (p.is_dir() and (p / "__init__.py").is_file())] if package.is_dir() else []
    matches = [p for p in candidates if name == p.stem or name.startswith(p.stem + "_")]
    return max(matches, key=lambda p: len(p.stem)) if matches else None


def misplaced(root: Path = ROOT) -> list[str]:
    """Every test module that neither mirrors a module nor sits in the cross-cutting folder."""
    bad = []
    for test in sorted((root / "tests").rglob("test_*.py")):
        rel = test.relative_to(root / "tests")
        if "plugin_example" in rel.parts:
            continue
        if rel.parts[0] == CROSS_CUTTING and len(rel.parts) == 2:
            continue
        if module_under_test(test, root) is None:
            bad.append(str(rel))
    return bad


def test_every_test_module_mirrors_a_module_or_spans_the_project():
    tests = list(TESTS.rglob("test_*.py"))
    assert len(tests) > 70  # it read the suite
    assert misplaced() == []


def test_the_mirror_check_finds_a_test_named_after_nothing(tmp_path):
    (tmp_path / "runtime" / "safety").mkdir(parents=True)
    (tmp_path / "runtime" / "safety" / "__init__.py").write_text("")
    (tmp_path / "runtime" / "safety" / "envelope.py").write_text("")
    (tmp_path / "tests" / "runtime" / "safety").mkdir(parents=True)
    (tmp_path / "tests" / CROSS_CUTTING).mkdir()
    for name in ("test_envelope.py", "test_envelope_worst_case.py", "test_supervisor.py"):
        (tmp_path / "tests" / "runtime" / "safety" / name).write_text("")
    (tmp_path / "tests" / "test_flat.py").write_text("")
    (tmp_path / "tests" / CROSS_CUTTING / "test_docs.py").write_text("")
    assert misplaced(tmp_path) == ["runtime/safety/test_supervisor.py", "test_flat.py"]
    found = module_under_test(tmp_path / "tests" / "runtime" / "safety" / "test_envelope_worst_case.py", tmp_path)
    assert found == tmp_path / "runtime" / "safety" / "envelope.py"

