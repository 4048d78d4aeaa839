"""`cf-sweep` on a real local Ray: the tiny sweep's table, and a driver killed mid-sweep and resumed.

Ray comes with the ``sweep`` extra (``make test`` installs it); without it these tests skip
locally and fail in CI. Ray is kept small for the 2-core machine: 2 CPUs, no dashboard, no
worker logs, an 80 MiB object store. Each sweep runs as its own ``cf-sweep`` process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

try:
    import ray  # noqa: F401
except ImportError:
    from tests.conftest import skip_or_fail_in_ci

    skip_or_fail_in_ci("Ray Tune is not installed (pip install -e '.[sweep]')", allow_module_level=True)

import pandas as pd  # noqa: E402

from runtime.controllers.onnx_policy import OnnxPolicy  # noqa: E402
from train.sweep import reaper  # noqa: E402
from train.sweep import trial as sweep_trial  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
TINY = ROOT / "examples" / "sweep-tiny.yaml"
CF_SWEEP = Path(sys.executable).with_name("cf-sweep")
SMALL_RAY = ["--num-cpus", "2", "--object-store-mb", "80", "--no-progress"]
COLUMNS = ["trial_id", "seed", "preset", "personality", "actor_lr",
           "val_mean_step_reward", "val_min_ttc_below_5s_share", "val_headway_1_2s_share", "val_jerk_abs_p99_mps3",
           "test_mean_step_reward", "test_min_ttc_below_5s_share", "test_headway_1_2s_share",
           "test_jerk_abs_p99_mps3", "collisions", "train_wall_s", "status"]
SWEEP_TIMEOUT_S = 300


def _command(out: Path) -> list[str]:
    return [str(CF_SWEEP), "--config", str(TINY), "--out", str(out), *SMALL_RAY]


def _run(out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(_command(out), cwd=ROOT, capture_output=True, text=True, timeout=SWEEP_TIMEOUT_S)


@pytest.fixture(scope="module")
def uninterrupted(ngsim_files, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "tiny"
    proc = _run(out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_tiny_sweep_writes_the_table_best_model_and_figure(uninterrupted):
    table = pd.read_csv(uninterrupted / "trials.csv")
    assert list(table.columns) == COLUMNS and len(table) == 4
    assert list(table["trial_id"]) == [f"trial_{i:04d}" for i in range(4)]
    assert sorted(zip(table["seed"], table["actor_lr"])) == [(1, 1e-4), (1, 3e-4), (2, 1e-4), (2, 3e-4)]
    assert set(table["status"]) == {"finished"} and set(table["personality"]) == {"paper"}
    assert table[COLUMNS[5:-1]].notna().all().all()
    parquet = pd.read_parquet(uninterrupted / "trials.parquet")
    assert list(parquet.columns) == COLUMNS
    pd.testing.assert_frame_equal(parquet, table, check_dtype=False)
    # every trial trained once, on validation events the trainer never trained on
    for trial in table["trial_id"]:
        events = [a["event"] for a in sweep_trial.attempts(uninterrupted / "trials" / trial)]
        assert events == ["start", "end"]
    final = json.loads((uninterrupted / "trials" / "trial_0000" / "final.json").read_text())
    assert final["train_events"] + final["validation_events"] + final["test_events"] == 24
    # the best trial, chosen on validation, is an ONNX model the runtime loads, with its card
    best = json.loads((uninterrupted / "best" / "paper" / "trial.json").read_text())
    scores = {t: sweep_trial.selection_score(json.loads((uninterrupted / "trials" / t / "final.json").read_text()))
              for t in table["trial_id"]}
    assert scores[best["trial_id"]] == max(scores.values())
    policy = OnnxPolicy(uninterrupted / "best" / "paper" / "ddpg.onnx")
    assert policy.act([[20.0, 10.0, 0.0]]).shape == (1,)
    card = (uninterrupted / "best" / "paper" / "MODEL_CARD.md").read_text()
    assert best["trial_id"] in card and "validation split" in card
    assert (uninterrupted / "sweep.png").stat().st_size > 10_000


RAY_GONE_S = reaper.GRACE_S + 20
"""Longest a killed driver's Ray may outlive it (its watchdog's SIGTERM, then SIGKILL)."""


def _kill_when(proc: subprocess.Popen, marker: Path, timeout_s: float) -> tuple[dict[int, int], dict[int, str]]:
    """SIGKILL the driver alone (``kill -9 PID``) once ``marker`` exists; returns the processes it
    had started (Ray's among them), which its watchdog is then to end, and their command lines."""
    deadline = time.monotonic() + timeout_s
    while not marker.exists():
        if proc.poll() is not None:
            pytest.fail(f"cf-sweep ended (rc {proc.returncode}) before {marker} appeared")
        if time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"{marker} did not appear in {timeout_s} s")
        time.sleep(0.2)
    started = reaper.descendants(proc.pid)
    names = {pid: reaper.command_line(pid) for pid in started}
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    return started, names


def _ray_ends_with_its_driver(started: dict[int, int], names: dict[int, str]) -> None:
    assert any("raylet" in n for n in names.values()), names  # Ray was running
    deadline = time.monotonic() + RAY_GONE_S
    while reaper.alive(started) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = reaper.alive(started)
    reaper.end(left, grace_s=1.0)  # the next sweep of this module gets the machine's CPUs either way
    assert not left, {pid: names.get(pid, "?")[:80] for pid in left}


def test_killed_sweep_resumes_and_each_trial_runs_to_the_end_once(uninterrupted, tmp_path):
    out = tmp_path / "tiny"
    with open(tmp_path / "killed.log", "w") as log:
        proc = subprocess.Popen(_command(out), cwd=ROOT, stdout=log, stderr=log, start_new_session=True)
        # Two trials run at once: once trial_0002 has finished the first of its two episodes
        # (its state.pt is written then), trials 0 and 1 are done and 2 and 3 are mid-run.
        started, names = _kill_when(proc, out / "trials" / "trial_0002" / sweep_trial.TRAINER_DIR / "state.pt",
                                    SWEEP_TIMEOUT_S)
    _ray_ends_with_its_driver(started, names)
    assert not (out / "trials.csv").exists()
    done_before = [t for t in ("trial_0000", "trial_0001") if (out / "trials" / t / sweep_trial.FINAL_FILE).exists()]
    assert done_before, "no trial had finished when the driver was killed"

    resumed = _run(out)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming" in resumed.stderr
    table = pd.read_csv(out / "trials.csv")
    assert list(table.columns) == COLUMNS and len(table) == 4 and set(table["status"]) == {"finished"}
    for trial in table["trial_id"]:
        events = [a["event"] for a in sweep_trial.attempts(out / "trials" / trial)]
        assert events.count("end") == 1, (trial, events)  # trained to the end exactly once
        if trial in done_before:  # finished before the kill: not trained again
            assert events.count("start") == 1, (trial, events)
    resumed_trial = sweep_trial.attempts(out / "trials" / "trial_0002")
    assert [a["event"] for a in resumed_trial] == ["start", "start", "end"] and resumed_trial[1]["resume"] is True
    # the same table as the uninterrupted sweep's, wall times aside
    reference = pd.read_csv(uninterrupted / "trials.csv")
    pd.testing.assert_frame_equal(table.drop(columns="train_wall_s"), reference.drop(columns="train_wall_s"))
