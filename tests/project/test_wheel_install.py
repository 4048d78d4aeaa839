"""The project as a user installs it: a wheel built from the committed files, installed with pip
into a fresh virtual environment, run from a folder outside the source tree. A module or a data
file that ``[tool.setuptools]`` does not ship (the models, the generated C, the DBC, the export
templates, the firmware) fails here, where an editable install would not notice.

The fresh environment gets its third-party libraries (numpy, onnxruntime, torch, ...) from this
environment's site-packages through a plain path in a ``.pth`` file: such a path adds the folder
only, so the editable install's own ``.pth`` hook there is never run, and the project's packages
come from the wheel alone."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _committed_tree(to: Path) -> Path:
    """The files git tracks, copied to ``to``: what a fresh clone builds from."""
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for rel in filter(None, listed.decode().split("\0")):
        src = ROOT / rel
        if src.is_file():
            (to / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, to / rel)
    return to


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv holding the wheel; returns its bin folder."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout (the wheel is built from the committed files)")
    base = tmp_path_factory.mktemp("wheel")
    tree = _committed_tree(base / "tree")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(base / "dist"), str(tree)], check=True, timeout=300)
    wheel, = (base / "dist").glob("cf_velocity_control-*.whl")
    env_dir = base / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    new_python = env_dir / "bin" / "python"
    new_site = Path(subprocess.run([str(new_python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                   capture_output=True, text=True, check=True).stdout.strip())
    (new_site / "third_party.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(new_python), "install", "--quiet", "--no-deps",
                    str(wheel)], check=True, timeout=300)
    return env_dir / "bin"


def _run(bin_dir: Path, cwd: Path, *argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(bin_dir / argv[0]), *argv[1:]], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_the_packages_come_from_the_wheel(installed, tmp_path):
    where = _run(installed, tmp_path, "python", "-c",
                 "import runtime, train, interfaces; print(runtime.__file__, train.__file__, interfaces.__file__)")
    assert where.returncode == 0, where.stderr
    files = where.stdout.split()
    assert len(files) == 3 and all(f.startswith(str(installed.parent)) for f in files), files


def test_cf_runtime_runs_the_shipped_model_from_the_wheel(installed, tmp_path):
    proc = _run(installed, tmp_path, "cf-runtime", "--source", "replay", "--no-rerun", "--no-progress",
                "--json", str(tmp_path / "run.json"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "run.json").read_text())
    assert summary["steps"] > 0 and summary["collisions"] == 0
    assert summary["model"]["model_path"].startswith(str(installed.parent))  # the wheel's own asset


def test_cf_export_writes_the_c_from_the_wheel(installed, tmp_path):
    """The shipped model, read from the wheel's assets, regenerated into the shipped C."""
    where = "import pathlib, runtime; print(pathlib.Path(runtime.__file__).parent / 'assets' / 'ddpg_default.onnx')"
    asset = _run(installed, tmp_path, "python", "-c", where)
    model = Path(asset.stdout.strip())
    assert asset.returncode == 0 and model.is_file() and str(model).startswith(str(installed.parent)), asset
    proc = _run(installed, tmp_path, "cf-export", "--target", "c", "--from-onnx", str(model),
                "--out", str(tmp_path / "c"))
    assert proc.returncode == 0, proc.stderr
    for name in ("cf_controller.c", "cf_controller.h", "cf_controller.sha256"):
        assert (tmp_path / "c" / name).read_bytes() == (ROOT / "runtime" / "assets" / "c" / name).read_bytes(), name
