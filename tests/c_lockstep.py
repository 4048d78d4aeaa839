"""The generated C step and the Python runtime side by side, for the tests of the generated C
(tests/train/export/test_codegen_c.py, tests/runtime/controllers/test_c_policy*.py): the compilers, the
worked main.c of docs/embedded.md, lockstep closed loops over shared events, and the comparisons."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from runtime.contracts import SensorReading
from runtime.controllers.c_policy import CController, source_files
from runtime.controllers.onnx_policy import OnnxPolicy
from runtime.safety.supervisor import Supervisor, SupervisorConfig
from runtime.simulation import BatchSimulator
from tests.conftest import assert_sequences_equal, skip_or_fail_in_ci
from train.bench import c_controller as bench_c
from train.export import codegen_c

ROOT = Path(__file__).resolve().parents[1]


CC = shutil.which("cc") or shutil.which("gcc")


if CC is None:
    skip_or_fail_in_ci("no C compiler (apt-get install -y gcc)", allow_module_level=True)


COMMAND_TOL_MPS2 = 1e-4


def compile_c(out: Path, sources: list[Path], *flags: str, cc: str | None = None) -> Path:
    header, source = source_files()
    res = subprocess.run([cc or CC, *bench_c.STRICT_FLAGS, *flags, "-I", str(header.parent), *map(str, sources),
                          str(source), "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    return out


@pytest.fixture(scope="module")
def main_c(tmp_path_factory) -> Path:
    """The worked main.c of docs/embedded.md, taken from the document itself."""
    text = (ROOT / "docs" / "embedded.md").read_text()
    code = re.search(r"<!-- main.c -->\n```c\n(.*?)```", text, re.S)
    assert code, "docs/embedded.md lost its main.c block"
    path = tmp_path_factory.mktemp("main") / "main.c"
    path.write_text(code.group(1))
    return path


def run_main(exe: Path, readings: Path, runner: tuple[str, ...] = ()) -> str:
    res = subprocess.run([*runner, str(exe), str(readings)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and res.stderr == "", res.stderr[:2000]
    return res.stdout


def figure(name: str, value) -> None:
    """Print a measured figure (docs/embedded.md quotes them: ``pytest tests/runtime/controllers/test_c_policy.py
    tests/runtime/controllers/test_c_policy_can_faults.py -s | grep figure``)."""
    print(f"\nfigure: {name} = {value}")


def command_lines(output: str) -> list[list[str]]:
    return [line.split(",") for line in output.splitlines()[1:] if not line.startswith("#")]


# --- the Python runtime and the C step, side by side ---------------------------------------------
PY_REFERENCE = SupervisorConfig()


"""The Python supervisor the C step is compared with: its defaults, the safety envelope on, as the C's."""


ENVELOPE_REASONS = {"envelope_limit", "envelope_emergency", "envelope_release"}


class RecordingSupervisor(Supervisor):
    """The Python supervisor, keeping every reading and decision (state and reason per period)."""

    def __init__(self, config: SupervisorConfig = PY_REFERENCE, **kwargs) -> None:
        super().__init__(config, **kwargs)
        self.readings: list[SensorReading] = []
        self.decisions: list = []

    def check_input(self, reading):
        self.readings.append(reading)
        return super().check_input(reading)

    def decide(self, *args, **kwargs):
        d = super().decide(*args, **kwargs)
        self.decisions.append(d)
        return d


def python_step(sup: Supervisor, policy: OnnxPolicy, reading: SensorReading):
    """One period of runtime.loop.Loop: check, act when usable, decide."""
    verdict = sup.check_input(reading)
    raw = policy.act_one(*verdict.observation) if verdict.observation is not None else None
    return sup.decide(raw, verdict)


def lockstep(events, step_fns) -> tuple[list[list], list[list[SensorReading]]]:
    """Every event closed loop at once (one BatchSimulator slot each, the replay source's
    arithmetic): each period each active slot's reading goes through its own ``step_fns[i]``
    and the command moves that slot. Decisions and readings per event."""
    sim = BatchSimulator(list(events))
    sim.load_all()
    decisions: list[list] = [[] for _ in events]
    readings: list[list[SensorReading]] = [[] for _ in events]
    while sim.active.any():
        obs, leader = sim.observation(), sim.leader_speed_mps()
        accel = np.zeros(sim.n_slots)
        for i in np.flatnonzero(sim.active):
            r = SensorReading(float(obs[i, 0]), float(obs[i, 1]), float(obs[i, 2]),
                              leader_speed_mps=float(leader[i]))
            d = step_fns[i](r)
            readings[i].append(r)
            decisions[i].append(d)
            accel[i] = d.accel_mps2
        sim.step(accel)
    return decisions, readings


def assert_equivalent(py: list, c: list, tol: float = COMMAND_TOL_MPS2) -> float:
    """Same length, states and reasons; commands within ``tol``. Returns the max difference."""
    assert len(py) == len(c)
    assert_sequences_equal([d.state for d in c], [d.state for d in py], "states (C, Python)")
    assert_sequences_equal([d.reason for d in c], [d.reason for d in py], "reasons (C, Python)")
    diff = max((abs(a.accel_mps2 - b.accel_mps2) for a, b in zip(py, c)), default=0.0)
    assert diff <= tol, diff
    assert all(math.isfinite(d.accel_mps2) and -8.0 <= d.accel_mps2 <= 3.0 for d in c)
    return diff


def assert_identical(py: list, c: list) -> None:
    """The same decisions, commands equal as numbers (the C and Python computing one float32 rule)."""
    assert len(py) == len(c)
    def decisions(ds):
        return [(d.accel_mps2, d.state, d.reason) for d in ds]

    assert_sequences_equal(decisions(c), decisions(py), "decisions (C, Python)")


@pytest.fixture(scope="module")
def shared_runs(ngsim_events):
    """Every shared event closed loop, C step and Python runtime, each on its own trajectories."""
    policy = OnnxPolicy()
    sups = [Supervisor(PY_REFERENCE) for _ in ngsim_events]
    py, _ = lockstep(ngsim_events, [lambda r, s=s: python_step(s, policy, r) for s in sups])
    ctls = [CController() for _ in ngsim_events]
    c, readings = lockstep(ngsim_events, [c.step for c in ctls])
    return py, c, readings


def random_readings(n: int, seed: int) -> list[SensorReading]:
    """Readings that hit every input rule: faults (known and unknown names), NaN and inf, negative
    gap and speed, out of range, no leader, lost frames in runs (stale), and long clean stretches
    (recovery, and states where the stopping-distance override fires)."""
    rng = np.random.default_rng(seed)
    out, last = [], (30.0, 15.0, 0.0)
    for _ in range(n):
        kind = rng.choice(["ok"] * 14 + ["lost"] * 4 + [*codegen_c.FAULT_NAMES, "weird_fault", "nan", "inf",
                                                          "neg_gap", "neg_speed", "far", "fast", "no_lead", "close"])
        gap, v, rel = float(rng.uniform(2, 120)), float(rng.uniform(0, 35)), float(rng.uniform(-12, 12))
        fresh, lead, fault = True, True, None
        if kind == "lost":
            (gap, v, rel), fresh = last, False
        elif kind in (*codegen_c.FAULT_NAMES, "weird_fault"):
            (gap, v, rel), fresh, fault = last, False, kind
        elif kind == "nan":
            gap = math.nan
        elif kind == "inf":
            rel = -math.inf
        elif kind == "neg_gap":
            gap = -0.5
        elif kind == "neg_speed":
            v = -0.1
        elif kind == "far":
            gap = 250.5
        elif kind == "fast":
            rel = 50.25
        elif kind == "no_lead":
            lead = False
        elif kind == "close":
            gap, v, rel = float(rng.uniform(1, 8)), float(rng.uniform(15, 30)), float(rng.uniform(-8, 0))
        if kind == "ok" and rng.random() < 0.5:  # clean stretches: recovery happens
            gap, v, rel = last[0] + float(rng.normal(0, 0.3)), max(0.0, last[1] + float(rng.normal(0, 0.1))), last[2]
        if fresh and fault is None and kind in ("ok", "close"):
            last = (gap, v, rel)
        out.append(SensorReading(gap, v, rel, lead_valid=lead, fresh=fresh, fault=fault))
    return out
