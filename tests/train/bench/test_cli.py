"""Every `cf-bench` subcommand runs for real in a tiny configuration and prints its figures.

The figures are checked for presence and sense (finite, positive, ratios > 0), never against a
time: performance is what the benchmarks measure, not what the tests judge."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from train.bench import cli as bench

ROOT = Path(__file__).resolve().parents[3]
SMOKE_TESTS = {
    "train": "tests/train/bench/test_cli.py::test_cf_bench_train_times_the_population_and_sb3",
    "quality": "tests/train/bench/test_quality.py::test_candidates_are_held_to_their_bars_and_the_goal",
    "inference": "tests/train/bench/test_cli.py::test_cf_bench_inference_compares_onnxruntime_and_torch",
    "runtime": "tests/train/bench/test_cli.py::test_cf_bench_runtime_reports_jitter_compute_and_replay_rate",
    "memory": "tests/train/bench/test_cli.py::test_cf_bench_memory_reports_peak_rss_per_command",
    "c": "tests/train/bench/test_c_controller.py::test_cf_bench_c_reports_its_figures",
    "can-attacks": "tests/train/bench/test_soak_and_can_attacks.py::test_attack_benchmark_finds_every_attack_handled",
    "soak": "tests/train/bench/test_soak_and_can_attacks.py::test_soak_benchmark_reports_missed_steps_and_memory",
    "fuzz": "tests/train/export/test_c_checks.py::test_short_fuzz_finds_nothing",
    "codegen-fuzz": "tests/train/export/test_codegen_c_hostile.py::test_hostile_metadata_is_refused_or_changes_no_token_of_the_c",
    "mutation": "tests/train/bench/test_mutation.py::test_cf_bench_mutation_kills_and_reports_on_a_small_module",
    "string-frontier": "tests/train/bench/test_string_frontier.py::test_the_frontier_is_the_best_stable_law_on_the_split",
}
"""Where each subcommand's smoke test is."""


def finite_positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_every_subcommand_has_a_smoke_test():
    assert set(SMOKE_TESTS) == set(bench.SUBCOMMANDS)
    for where in SMOKE_TESTS.values():
        file, name = where.split("::")
        assert re.search(rf"^def {name}\(", (ROOT / file).read_text(), re.M), where


@pytest.mark.parametrize("name", sorted(bench.SUBCOMMANDS))
def test_every_subcommand_explains_its_options(name, capsys):
    with pytest.raises(SystemExit) as info:
        bench.main([name, "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert f"cf-bench {name}" in text and "--json" in text


def test_an_unknown_benchmark_exits_2(capsys):
    with pytest.raises(SystemExit) as info:
        bench.main(["nothing"])
    assert info.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_cf_bench_inference_compares_onnxruntime_and_torch(tmp_path, capsys):
    out = tmp_path / "inference.json"
    assert bench.main(["inference", "--calls", "200", "--warmup", "20", "--seconds", "0.05", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for side in ("onnx", "torch", "onnx_run", "idm"):
        assert 0 < r[f"{side}_p50_us"] <= r[f"{side}_p99_us"] <= r[f"{side}_max_us"] < math.inf, side
    for k in ("onnx_batch1000_states_per_s", "torch_batch1000_states_per_s", "torch_over_onnx_p50",
              "onnx_over_torch_batch1000"):
        assert finite_positive(r[k]), k
    assert r["calls"] == 200 and r["max_abs_diff_mps2"] < 1e-4  # both sides computed the same actor
    text = capsys.readouterr().out
    assert "torch / onnxruntime p50:" in text and "target one-state p99" in text
    assert bench.main(["inference", "--calls", "10"]) == 2


def test_cf_bench_runtime_reports_jitter_compute_and_replay_rate(tmp_path, capsys):
    out = tmp_path / "runtime.json"
    assert bench.main(["runtime", "--seconds", "0.5", "--replay-steps", "60", "--controller", "idm",
                       "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["realtime_steps"] == 5 and r["replay_steps"] == 60 and r["controller"] == "idm"
    for k in ("period_jitter_p99_ms", "compute_p50_ms", "compute_p99_ms", "controller_p99_ms"):
        assert math.isfinite(r[k]) and r[k] >= 0, k
    assert r["compute_p99_ms"] >= r["compute_p50_ms"] and finite_positive(r["replay_steps_per_s"])
    assert isinstance(r["overruns"], int) and r["overruns"] >= 0
    text = capsys.readouterr().out
    assert "period jitter p50/p99/max" in text and "x of budget" in text and "steps/s" in text


def test_cf_bench_memory_reports_peak_rss_per_command(tmp_path, capsys):
    from runtime.data.events import write_tidy
    from runtime.scenarios import hard_braking, pulling_away

    events = write_tidy([hard_braking(), pulling_away()], tmp_path / "events.csv")
    out = tmp_path / "memory.json"
    assert bench.main(["memory", "--steps", "300", "--events", str(events), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["steps"] == 300 and [(row["command"], row["exit"]) for row in r["rows"]] == [
        ("cf-calibrate", 0), ("cf-calibrate", 0), ("cf-eval", 0), ("cf-eval", 0)]
    assert all(finite_positive(row["peak_rss_bytes"]) for row in r["rows"])
    text = capsys.readouterr().out
    assert "cf-calibrate: the long event adds" in text and "the 1 GiB goal" in text
    assert bench.main(["memory", "--events", str(tmp_path / "none.csv")]) == 2
    assert "--events: no such file" in capsys.readouterr().err


def test_the_long_event_of_cf_bench_memory_is_a_valid_event():
    from runtime.data.events import validate_event

    m = bench.importlib.import_module("train.bench.memory").long_event(500)
    assert m.shape == (500, 4)
    validate_event(m, "long event", 0)
    np.testing.assert_allclose(m[:, 3] - m[:, 1], m[:, 2])


@pytest.mark.ngsim
def test_cf_bench_train_times_the_population_and_sb3(ngsim_files, tmp_path, capsys):
    out = tmp_path / "train.json"
    assert bench.main(["train", "--steps", "200", "--repeats", "1", "--populations", "1", "2",
                       "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["population_steps_per_s"]) == {"1", "2"} and r["repeats"] == 1 and r["steps_per_agent"] >= 200
    assert finite_positive(r["sb3_steps_per_s"])
    for k in ("ratio_k1", "ratio_k2"):
        assert finite_positive(r[k]), k
    assert r["ratio_k2"] == pytest.approx(r["population_steps_per_s"]["2"] / r["sb3_steps_per_s"])
    assert '"ratio_k2"' in capsys.readouterr().out
    assert bench.main(["train", "--populations", "0"]) == 2
