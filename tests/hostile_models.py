"""Shared by the tests of hostile models (test_codegen_hostile.py, test_control_period.py): a model
with chosen metadata, the one-line refusal check, cf-runtime in-process, a scratch working folder."""

from __future__ import annotations

from pathlib import Path

import onnx
import pytest

from runtime.controllers.onnx_policy import default_model_path
from train.export import codegen_c


def model_with(path: Path, **metadata: str | None) -> Path:
    """The shipped model with these metadata values (None: the key removed)."""
    m = onnx.load(str(default_model_path()))
    kept = [(p.key, p.value) for p in m.metadata_props if p.key not in metadata]
    del m.metadata_props[:]
    for key, value in kept + [(k, v) for k, v in metadata.items() if v is not None]:
        entry = m.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(m, str(path))
    return path


def one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


def runtime_main(argv: list[str]) -> int:
    from runtime.cli import main

    return main(["--no-rerun", "--no-progress", *argv])


@pytest.fixture
def scratch(tmp_path, monkeypatch) -> Path:
    """A scratch folder outside the repository as the working folder, with its own C build cache."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CF_C_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path


def rewrite_manifest(folder: Path) -> None:
    (folder / codegen_c.MANIFEST).write_text(codegen_c.manifest_text(
        {n: (folder / n).read_text() for n in ("cf_controller.h", "cf_controller.c")}))
