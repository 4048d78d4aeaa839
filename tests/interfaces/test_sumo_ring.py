"""SUMO's ring road (interfaces.sumo_ring, cf-ring) on a short ring: waves form among the human
drivers, and a controlled car is driven by our controller through TraCI."""

from __future__ import annotations

import json
import os

import pytest

try:
    import traci  # noqa: F401

    from interfaces.sumo_ring import RingConfig, run_ring
except ImportError:  # the sumo extra: `make test` installs it
    if os.environ.get("CI") == "true":
        raise
    pytest.skip("needs the sumo extra (pip install -e '.[sumo]'); CI installs it and fails without it",
                allow_module_level=True)

from runtime.controllers.acc import AccController
from train.ring import cli as ring_cli

SHORT = RingConfig(warmup_s=40.0, measure_s=20.0)


def test_waves_form_among_human_drivers_and_not_without_imperfection():
    waves = run_ring(SHORT).summary
    calm = run_ring(RingConfig(warmup_s=40.0, measure_s=20.0, sigma=0.0)).summary
    assert waves["speed_std_mps"] > 0.5 > calm["speed_std_mps"]
    assert waves["collisions"] == calm["collisions"] == 0
    assert waves["fuel_g_per_km"] > 0


def test_controlled_car_is_driven_by_the_controller():
    ring = RingConfig(warmup_s=40.0, measure_s=20.0, controlled=1)
    human = run_ring(SHORT)
    ours = run_ring(ring, AccController())
    k = ours.controlled[0]
    assert ring.controlled_ids() == ["car0"] and k == 0
    warm = int(40.0 / 0.1)
    # same seed: identical until the controller takes over, different after
    assert (human.speed_mps[:warm] == ours.speed_mps[:warm]).all()
    assert (human.speed_mps[warm + 20:, k] != ours.speed_mps[warm + 20:, k]).any()


def test_cli_table_and_json(tmp_path, capsys):
    out = tmp_path / "ring.json"
    assert ring_cli.main(["--controller", "acc", "--warmup-s", "20", "--measure-s", "10", "--json", str(out),
                          "--figure", str(tmp_path / "ring.png")]) == 0
    rows = json.loads(out.read_text())["rings"]
    assert [r["ring"] for r in rows] == ["all human", "1 x acc"]
    assert "speed std" in capsys.readouterr().out
    assert (tmp_path / "ring.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_input_is_one_line_and_exit_2(capsys):
    assert ring_cli.main(["--controlled", "0"]) == 2
    assert ring_cli.main(["--sigma", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("cf-ring: error:") for e in err)
