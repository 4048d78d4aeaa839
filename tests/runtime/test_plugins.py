"""A third-party package adds a source and a controller through entry points alone, and
cf-runtime drives them by name (the package in tests/plugin_example is put on the path with
its own .dist-info, as pip would install it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

PLUGIN_DIR = Path(__file__).resolve().parents[2] / "tests" / "plugin_example"


def cf_runtime(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(PLUGIN_DIR), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "runtime.cli", *argv], capture_output=True, text=True, env=env,
                          timeout=120)


def test_cf_runtime_drives_a_third_party_source_and_controller(tmp_path):
    out = tmp_path / "summary.json"
    res = cf_runtime("--source", "tiny", "--tiny-steps", "30", "--controller", "tiny-gap", "--no-rerun",
                     "--json", str(out))
    assert res.returncode == 0, res.stderr
    s = json.loads(out.read_text())
    assert s["steps"] == 30 and s["runs"] == 1 and s["controller"] == "tiny-gap" and s["collisions"] == 0
    assert s["tiny"]["final_gap_m"] > 0  # the source's own summary, under its plugin name
    assert s["interventions"] == {}


def test_the_plugin_shows_in_help_and_its_options_belong_to_it(tmp_path):
    res = cf_runtime("--help")
    assert res.returncode == 0
    assert "'tiny': a steady leader" in " ".join(res.stdout.split()) and "--tiny-steps" in res.stdout
    assert "tiny-gap" in res.stdout  # the --controller choices
    res = cf_runtime("--source", "replay", "--tiny-steps", "5", "--no-rerun")
    assert res.returncode == 2 and "--tiny-steps: an option of the 'tiny' source" in res.stderr


def test_without_the_package_the_names_are_unknown():
    res = subprocess.run([sys.executable, "-m", "runtime.cli", "--source", "tiny", "--no-rerun"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "tiny" in res.stderr and "registered" in res.stderr
