"""The safety scenario suite (runtime.scenarios.suite, cf-scenarios): the families' events, their
files with cf-runtime and cf-eval, and the envelope's promise on them for every controller."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime import constants as C
from runtime.cli import main as runtime_main
from runtime.data import load_events
from runtime.plant import PlantConfig
from runtime.safety.envelope import EnvelopeConfig
from runtime.scenarios.suite import (
    BRAKE_POINTS,
    KMH,
    STAND_S,
    braked,
    build,
    envelope_for,
    score_runs,
    started_unsafe,
    write_events,
)
from runtime.simulation import rollout
from train.evaluation import cli as eval_cli
from train.scenarios import cli as scenario_suite

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_euro_ncap_families_follow_the_protocol():
    ccrs, ccrm, ccrb = build(["ccrs", "ccrm", "ccrb"])
    assert [len(f.events) for f in (ccrs, ccrm, ccrb)] == [15, 11, 4]
    for f, target in ((ccrs, 0.0), (ccrm, 20.0 * KMH)):
        for e in f.events:
            m = e.matrix
            assert (m[:, 3] == target).all()
            assert m[0, 0] / (m[0, 1] - target) == pytest.approx(4.0)  # TTC 4 s at the start
    assert sorted(round(e.matrix[0, 1] / KMH) for e in ccrs.events) == list(range(10, 85, 5))
    for e in ccrb.events:
        m = e.matrix
        decel = -np.diff(m[:, 3]).min() / C.DT_S
        assert m[0, 1] == m[0, 3] == pytest.approx(50 * KMH) and m[0, 0] in (12.0, 40.0)
        assert decel == pytest.approx(2.0) or decel == pytest.approx(6.0)
        assert (m[-int(STAND_S / C.DT_S):, 3] == 0.0).all()


def test_queue_end_and_cut_in_start_partly_inside_the_unsafe_set():
    queue, cut = build(["queue_end", "cut_in"])
    assert (len(queue.events), len(cut.events)) == (40, 63) and queue.apart and cut.apart
    assert 0 < started_unsafe(queue).sum() < 40 and 0 < started_unsafe(cut).sum() < 63
    headways = sorted({round(e.matrix[0, 0] / e.matrix[0, 1], 3) for e in cut.events})
    assert headways == [0.5, 0.75, 1.0]


def test_braking_from_a_shared_event_keeps_its_start_and_stops_the_leader(event_from_leader):
    from runtime.data.events import Event

    m = event_from_leader(np.linspace(15.0, 18.0, 301), 15.0, 25.0)
    e = Event(m, "x", 0)
    for at in BRAKE_POINTS:
        b = braked(e, at, 8.0)
        tb = int(round(at * 300))
        np.testing.assert_array_equal(b[: tb + 1], m[: tb + 1])
        dv = np.diff(b[tb:, 3]) / C.DT_S
        assert dv.min() >= -8.0 - 1e-9 and (b[-int(STAND_S / C.DT_S):, 3] == 0.0).all()
    fam = build(["brake6", "sensor_delay_0.2", "sensor_noise"], [e, e])
    assert len(fam[0].events) == 2 * len(BRAKE_POINTS) and len(fam[1].events) == 2
    assert fam[1].plant.sensor_delay_s == 0.2 and fam[2].plant.gap_noise_m > 0
    told = envelope_for(fam[2], EnvelopeConfig())
    assert told.gap_error_m == 3 * fam[2].plant.gap_noise_m
    with pytest.raises(ValueError, match="shared events"):
        build(["brake8"])


def test_event_files_drive_cf_runtime_and_cf_eval(tmp_path, capsys):
    (ccrb,) = build(["ccrb"])
    path = write_events(ccrb, tmp_path / "ccrb.npy")
    loaded = load_events([path])
    assert [e.hash for e in loaded] == [e.hash for e in ccrb.events]
    out = tmp_path / "rt.json"
    assert runtime_main(["--source", "replay", "--events", str(path), "--controller", "acc", "--no-rerun",
                         "--no-progress", "--actuator-delay-s", "0.15", "--json", str(out)]) == 0
    s = json.loads(out.read_text())
    assert s["runs"] == 4 and s["collisions"] == 0 and s["envelope"]["steps"] > 0
    ev = tmp_path / "ev.json"
    assert eval_cli.main(["--events", str(path), "--split", "all", "--controllers", "acc,idm", "--json", str(ev),
                          "--no-progress", "--actuator-delay-s", "0.15"]) == 0
    body = json.loads(ev.read_text())
    assert body["plant"]["actuator_delay_s"] == 0.15
    assert all(c["collisions"] == 0 for c in body["controllers"].values())


@pytest.mark.parametrize("name", ["ddpg", "acc", "idm", "mpc"])
def test_envelope_stops_every_euro_ncap_car_to_car_rear_run(name):
    from runtime.controllers import make_controller

    for fam in build(["ccrs", "ccrm", "ccrb"]):
        traj = rollout(make_controller(name), list(fam.events), envelope=EnvelopeConfig(),
                       plant=PlantConfig(actuator_delay_s=0.15))
        s = score_runs(traj, fam)
        assert s["started_unsafe"] == 0 and s["collisions"] == 0 and s["min_gap_m"] > 0.9, fam.name
        assert s["hardest_brake_mps2"] >= -8.0


@pytest.mark.ngsim
def test_envelope_stops_eight_m_per_s2_braking_from_shared_events(ngsim_events):
    from runtime.controllers import make_controller

    (fam,) = build(["brake8"], ngsim_events.events[::60])
    for name in ("ddpg", "mpc"):
        on = score_runs(rollout(make_controller(name), list(fam.events), envelope=EnvelopeConfig(),
                                plant=PlantConfig(actuator_delay_s=0.15)), fam)
        off = score_runs(rollout(make_controller(name), list(fam.events), plant=PlantConfig(actuator_delay_s=0.15)),
                         fam)
        assert on["collisions_of_safe_starts"] == 0 and off["collisions"] > 0, name


def test_cf_scenarios_writes_the_table_files_and_figure(tmp_path, capsys):
    out = tmp_path / "suite"
    assert scenario_suite.main(["--out", str(out), "--families", "ccrb,cut_in", "--controllers", "acc,idm",
                                "--no-progress"]) == 0
    table = json.loads((out / "table.json").read_text())
    assert list(table["families"]) == ["ccrb", "cut_in"] and table["plant"]["actuator_delay_s"] == 0.15
    for fam in table["families"].values():
        for scores in fam["controllers"].values():
            assert set(scores) == {"off", "on"}
            assert scores["on"]["collisions_of_safe_starts"] == 0 and scores["off"]["intervention_share"] is None
    cut = table["families"]["cut_in"]["controllers"]["acc"]
    assert cut["on"]["started_unsafe"] == cut["off"]["started_unsafe"] > 0
    manifest = json.loads((out / "scenarios.json").read_text())
    assert manifest["ccrb"]["runs"] == 4 and "--actuator-delay-s 0.15" in manifest["ccrb"]["replay"]
    assert len(load_events([manifest["cut_in"]["file"]])) == 63
    md = (out / "table.md").read_text()
    assert "| ccrb | acc | 4 |" in md and "start inside the unsafe set" in md
    assert (out / "scenarios.png").read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize("args, needle", [
    (["--families", "ccrs,nope"], "--families"),
    (["--controllers", "acc,pid"], "--controllers"),
    (["--families", "brake8", "--events", "missing.csv"], "missing.csv"),
    (["--families", "brake8", "--events", "x", "--max-shared", "0"], "--max-shared"),
    (["--sensor-delay-s", "0.05"], "--sensor-delay-s"),
])
def test_cf_scenarios_bad_input_is_one_line_and_exit_2(args, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if "x" in args:
        (tmp_path / "x.csv").write_text("")
        args = [a if a != "x" else "x.csv" for a in args]
    assert scenario_suite.main(["--out", str(tmp_path / "o"), "--no-progress", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cf-scenarios: error:") and needle in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_events_given_to_families_that_do_not_use_them_are_refused(tmp_path, capsys):
    """``cf-scenarios --families ccrs --events BAD.npy`` ignored the file and exited 0."""
    from train.scenarios.cli import main as scenarios_main

    bad = tmp_path / "BAD.npy"
    bad.write_bytes(b"not an array")
    assert scenarios_main(["--out", str(tmp_path / "out"), "--families", "ccrs", "--events", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--events" in err[0] and "ccrs" in err[0]
    assert not (tmp_path / "out").exists()
