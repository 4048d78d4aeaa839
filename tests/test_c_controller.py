"""The generated C controller (runtime/assets/c): generation, the rules of its build, its
embedded targets, and its equivalence with the Python runtime (ONNX policy + Python supervisor).

Real compilers throughout: the system cc for the binding, the sanitizers and the worked main.c
of docs/embedded.md; arm-linux-gnueabihf-gcc + qemu-arm (cross-ISA) and arm-none-eabi-gcc
(Cortex-M4F) where installed (.ci/run installs them; without them those tests skip locally and fail
under CI=true)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import IN_CI, assert_sequences_equal, skip_or_fail_in_ci

from runtime.contracts import ControllerState, SensorReading
from runtime.controllers import make_controller
from runtime.controllers.c_policy import (CController, CPolicy, default_source_dir, drive, source_files,
                                          write_readings_csv)
from runtime.controllers.onnx_policy import OnnxPolicy, default_model_path
from runtime.safety.envelope import OFF, EnvelopeConfig
from runtime.scenarios import scenario_events
from runtime.simulation import BatchSimulator
from runtime.safety.supervisor import Supervisor, SupervisorConfig
from train.bench import c_controller as bench_c
from train.export import codegen_c, parity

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
    """Print a measured figure (docs/embedded.md quotes them: pytest tests/test_c_controller.py -s | grep figure)."""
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


# --- generation ---------------------------------------------------------------------------------
def test_committed_c_is_a_fresh_generation_of_the_shipped_model():
    files = codegen_c.generate(default_model_path())
    for name, text in files.items():
        assert (default_source_dir() / name).read_text() == text, f"regenerate {name}: cf-export --target c " \
            "--from-onnx runtime/assets/ddpg_default.onnx --out runtime/assets/c"
    header = files["cf_controller.h"]
    sha = hashlib.sha256(default_model_path().read_bytes()).hexdigest()
    assert f'#define CF_MODEL_SHA256 "{sha}"' in header and OnnxPolicy().model_sha256 == sha
    assert "preset           default (seed 3; personality paper)" in header and "#define CF_DT_S 0.1f" in header
    assert "#define CF_ACCEL_MIN_MPS2 (-3e+00f)" in header and "[-3, 3] m/s^2" in header
    assert codegen_c.generate(default_model_path()) == files  # deterministic: same model, same bytes


def test_thresholds_come_from_the_supervisor_config():
    cfg = SupervisorConfig(stale_periods=5, max_spacing_m=123.5, fallback_accel_mps2=-1.75)
    source = codegen_c.generate(default_model_path(), cfg)["cf_controller.c"]
    assert "#define CF_STALE_PERIODS 5u" in source and "#define CF_MAX_SPACING_M 1.235e+02f" in source
    assert "#define CF_FALLBACK_ACCEL_MPS2 (-1.75e+00f)" in source
    default = codegen_c.generate(default_model_path())
    for field in dataclasses.fields(SupervisorConfig):  # every threshold is in the C, by name and value
        if field.name != "envelope":
            assert f"{field.name} = {getattr(SupervisorConfig(), field.name)!r}" in default["cf_controller.c"]
    for field in dataclasses.fields(EnvelopeConfig):  # and every assumption of the envelope, in the header
        assert f"{field.name} = {getattr(EnvelopeConfig(), field.name)!r}" in default["cf_controller.h"]
    # the envelope's numbers are envelope_params's, the float32 the Python rule computes with
    env = codegen_c.generate(default_model_path(), SupervisorConfig(envelope=EnvelopeConfig(
        min_gap_m=1.75, actuator_delay_s=0.3, enabled=False)))["cf_controller.c"]
    assert "#define CF_ENV_MIN_GAP_M 1.75e+00f" in env and "#define CF_ENV_HISTORY_PERIODS 3 " in env
    assert "#define CF_ENV_DELAY_S 3e-01f" in env and "#define CF_ENVELOPE_DEFAULT 0 " in env
    assert "#define CF_ENV_DT_S 1e-01f" in default["cf_controller.c"]

    @dataclasses.dataclass(frozen=True)
    class Grown(SupervisorConfig):
        new_rule_m: float = 1.0

    with pytest.raises(codegen_c.CodegenError, match="new_rule_m"):
        codegen_c.generate(default_model_path(), Grown())

    @dataclasses.dataclass(frozen=True)
    class GrownEnvelope(EnvelopeConfig):
        lateral_margin_m: float = 0.5

    with pytest.raises(codegen_c.CodegenError, match="lateral_margin_m"):
        codegen_c.generate(default_model_path(), SupervisorConfig(envelope=GrownEnvelope()))


def test_cf_export_target_c_writes_the_two_files(tmp_path, capsys):
    from train.export.cli import main

    assert main(["--target", "c", "--from-onnx", str(default_model_path()), "--out", str(tmp_path / "c")]) == 0
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["cf_controller.c", "cf_controller.h",
                                                                  "cf_controller.sha256"]
    assert (tmp_path / "c" / "cf_controller.c").read_bytes() == (default_source_dir() / "cf_controller.c").read_bytes()
    assert main(["--target", "c", "--checkpoint", "x.pt", "--out", str(tmp_path / "d")]) == 2
    assert "--from-onnx" in capsys.readouterr().err


# --- the float helpers -----------------------------------------------------------------------------
SQRT_HARNESS = r"""/* cf_sqrtf against the C library's sqrtf (correctly rounded by IEEE 754), bit for bit. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "cf_controller.c"

int main(int argc, char **argv)
{
    const uint32_t stride = argc > 1 ? (uint32_t)strtoul(argv[1], NULL, 10) : 1u;
    static const float special[] = {0.0f, -0.0f, 1.0f, 4.0f, 2.0f, 1e-45f, 1.1754942e-38f, 1.17549435e-38f,
                                    3.4028235e38f, 0.16f, 16.0f};
    unsigned long checked = 0, wrong = 0;
    uint64_t u;
    size_t i;
    for (u = 0; u <= 0x7f800000u; u += stride) { /* every stride-th non-negative float, +inf last */
        const float x = cf_float_of_bits((uint32_t)u);
        if (cf_bits_of_float(cf_sqrtf(x)) != cf_bits_of_float(sqrtf(x))) {
            if (wrong < 5) {
                printf("wrong %08lx\n", (unsigned long)u);
            }
            ++wrong;
        }
        ++checked;
    }
    for (i = 0; i < sizeof special / sizeof special[0]; ++i) {
        checked += 1;
        wrong += cf_bits_of_float(cf_sqrtf(special[i])) != cf_bits_of_float(sqrtf(special[i]));
    }
    checked += 2;
    wrong += cf_sqrtf(-1.0f) == cf_sqrtf(-1.0f); /* NaN */
    wrong += cf_sqrtf(cf_float_of_bits(0x7fc00000u)) == cf_sqrtf(cf_float_of_bits(0x7fc00000u));
    printf("%lu %lu\n", checked, wrong);
    return wrong != 0;
}
"""


def test_c_sqrt_is_correctly_rounded(tmp_path):
    """cf_sqrtf (integer digit-by-digit, no libm) gives the bits of the C library's sqrtf (IEEE 754:
    correctly rounded, as numpy's float32 sqrt) on every 97th non-negative float (22 million, subnormals,
    the largest float and +inf included), on special values, and NaN for a negative or NaN argument.
    (Run with stride 1 it checks all 2^31 - 2^23 + 1 of them: docs/embedded.md.)"""
    header, source = source_files()
    (tmp_path / "sqrt.c").write_text(SQRT_HARNESS)
    exe = tmp_path / "sqrt"
    res = subprocess.run([CC, *bench_c.STRICT_FLAGS, "-O2", "-I", str(source.parent), str(tmp_path / "sqrt.c"),
                          "-o", str(exe), "-lm"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    out = subprocess.run([str(exe), "97"], capture_output=True, text=True, timeout=300).stdout.split()
    assert int(out[0]) > 22_000_000 and out[1] == "0", out


# --- the rules of the build -----------------------------------------------------------------------
@pytest.mark.parametrize("opt", ["-O0", "-O2", "-Os"])
def test_strict_c99_build_without_libc_globals_recursion_or_vlas(tmp_path, opt):
    obj = compile_c(tmp_path / "cf.o", [], opt, "-c", "-fstack-usage", "-fcallgraph-info=su")
    nm = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    kinds = {line.split()[-2] for line in nm.splitlines()}
    assert "U" not in kinds, "calls something outside the file (libc, libm): " + nm
    assert not kinds & set("dDbBC"), "mutable (or relocated) data: " + nm
    graph = bench_c.call_graph(obj.with_suffix(".ci").read_text())
    assert set(graph.qualifiers.values()) == {"static"}  # no alloca, no VLA
    assert graph.external_calls == set()
    for fn in graph.stack_bytes:
        graph.worst_stack_bytes(fn)  # raises on recursion
    text = "".join((default_source_dir() / n).read_text() for n in ("cf_controller.c", "cf_controller.h"))
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)  # the code, not the comments
    for banned in ("malloc", "printf", "<math.h>", "<stdlib.h>", "<stdio.h>", "double"):
        assert banned not in text, banned


# --- the policy alone ---------------------------------------------------------------------------
def test_c_policy_matches_onnxruntime_on_the_parity_states(ngsim_events):
    """cf_policy_accel_mps2 against onnxruntime on every state of the shared events + 100,000 random ones."""
    states = parity.parity_states(ngsim_events)
    c, ort = CPolicy().act(states), OnnxPolicy().act(states)
    assert parity.max_abs_diff(c, ort) <= parity.PARITY_TOL_MPS2
    figure(f"C policy vs onnxruntime, {len(states)} states, max |diff| m/s^2", f"{parity.max_abs_diff(c, ort):.3g}")
    one = CPolicy()
    assert_sequences_equal([one.act_one(*map(float, s)) for s in states[:500]], c[:500].astype(np.float64).tolist(),
                           "act_one, act")
    assert make_controller("ddpg-c").name == "ddpg-c" and make_controller("ddpg-c").dt_s == pytest.approx(0.1)


# --- the supervisor, rule by rule -------------------------------------------------------------------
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


@pytest.mark.parametrize("override", [False, True])
@pytest.mark.parametrize("envelope", [True, False])
def test_every_supervisor_rule_matches_the_python_supervisor(override, envelope):
    readings = random_readings(6000, seed=int(override))
    config = SupervisorConfig(collision_override=override, envelope=EnvelopeConfig(enabled=envelope))
    ctl = CController(collision_override=override, envelope=envelope)
    sup, policy = Supervisor(config), OnnxPolicy()
    py = [python_step(sup, policy, r) for r in readings]
    c = [ctl.step(r) for r in readings]
    figure(f"rule by rule, override {override}, envelope {envelope}, max |diff| m/s^2",
           f"{assert_equivalent(py, c):.3g}")
    reasons = {d.reason for d in py}
    expected = ({None, *codegen_c.FAULT_NAMES, "weird_fault", "nonfinite", "negative_gap", "negative_speed",
                 "out_of_range", "no_lead", "stale"} | ({"collision_override"} if override else set())
                | (ENVELOPE_REASONS if envelope else set()))
    assert reasons == expected  # every rule fired, in both, at the same periods
    assert {d.state for d in py} == ({ControllerState.ACTIVE, ControllerState.FALLBACK}
                                     | ({ControllerState.OVERRIDE} if override or envelope else set()))
    # the fallback ramp was exercised: commands between 0 and -2 m/s^2 reached in 0.5 m/s^2 steps
    assert any(d.state == ControllerState.FALLBACK and -2.0 < d.accel_mps2 < 0.0 for d in c)
    # the Python supervisor on the C policy: the same float32 rules, so the very same decisions
    sup, policy = Supervisor(config), CPolicy()
    assert_identical([python_step(sup, policy, r) for r in readings], c)


def test_the_c_names_every_fault_the_sources_report():
    """The CAN receiver's faults (frame verdicts of interfaces.can.codec, period verdicts of
    interfaces.can.endpoint) and a failed read: the C knows each by name (no generic CF_FAULT_OTHER),
    and gives it as the reason, as the Python supervisor does."""
    from interfaces.can.codec import FAULT_OF_STATUS
    from interfaces.can.endpoint import BUS_FAULT, OVERLOAD_FAULT
    from runtime.contracts import SOURCE_ERROR_FAULT

    names = {*FAULT_OF_STATUS.values(), BUS_FAULT, OVERLOAD_FAULT, SOURCE_ERROR_FAULT}
    assert {"stale_age", "replayed", "impossible_loss", "rx_overload"} <= names
    ctl = CController()
    assert set(ctl.lib.faults[1:-1]) == names and ctl.lib.faults[-1] == codegen_c.FAULT_OTHER
    for name in sorted(names):
        ctl.reset()
        d = ctl.step(SensorReading(math.nan, math.nan, math.nan, fresh=False, fault=name))
        assert ctl.lib.reasons[ctl._decision.reason] == name == d.reason  # the C's own name, not the binding's
        assert d.state == ControllerState.FALLBACK


def test_worked_main_c_and_the_sanitizers_agree_with_the_binding(tmp_path, main_c):
    """docs/embedded.md's main.c, built plainly and under -fsanitize=address,undefined, on readings that
    hit every rule: the same output, no sanitizer report, and the binding's decisions bit for bit."""
    readings = random_readings(3000, seed=7)
    csv = write_readings_csv(tmp_path / "r.csv", [readings[:1500], readings[1500:]])
    plain = run_main(compile_c(tmp_path / "plain", [main_c], "-O2"), csv)
    sanitized = run_main(compile_c(tmp_path / "san", [main_c], "-O1", "-g", "-fsanitize=address,undefined",
                                   "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"), csv)
    assert_sequences_equal(sanitized.splitlines(), plain.splitlines(), "output lines (sanitized, plain)")
    ctl = CController()
    expected = []
    for run in (readings[:1500], readings[1500:]):
        ctl.reset()
        expected += [ctl.step(r) for r in run]
    lines = command_lines(plain)
    assert len(lines) == len(expected)
    for (_, accel, bits, mode, reason), d in zip(lines, expected):
        assert int(bits, 16) == int(np.float32(d.accel_mps2).view(np.uint32)) and np.float32(accel) == np.float32(d.accel_mps2)
        assert int(mode) == int(d.state)
        assert (reason or None) == (d.reason if d.reason != "weird_fault" else "fault")
    assert "# fallback_entries" in plain
    assert {line[4] for line in lines} >= ENVELOPE_REASONS  # the sanitizers saw the envelope act
    assert f"envelope_steps {sum(line[4] in ENVELOPE_REASONS for line in lines)}" in plain


# --- closed loop on the shared events ---------------------------------------------------------------
def test_closed_loop_on_every_shared_event_matches_the_python_runtime(shared_runs):
    py, c, readings = shared_runs
    worst = max(assert_equivalent(p, q) for p, q in zip(py, c))
    assert 0.0 < worst  # float32 arithmetic in two engines: close, not identical
    assert sum(map(len, c)) > 100_000
    figure(f"closed loop, {len(c)} shared events, {sum(map(len, c))} steps, max |diff| m/s^2", f"{worst:.3g}")
    figure("envelope periods in it (by reason)", dict(Counter(d.reason for r in py for d in r if d.reason)))
    acted = {d.reason for run in py for d in run} & ENVELOPE_REASONS
    assert acted >= {"envelope_emergency", "envelope_release"}  # the envelope acted, and the same in both
    # the Python supervisor on the C policy, on the C run's readings: the very same decisions
    policy = CPolicy()
    for run, decisions in zip(readings, c):
        sup = Supervisor(PY_REFERENCE)
        assert_identical([python_step(sup, policy, r) for r in run], decisions)


@pytest.mark.parametrize("envelope", [
    EnvelopeConfig(actuator_delay_s=0.0),  # no pipeline: k = 0, rho = dt
    EnvelopeConfig(actuator_delay_s=0.2, sensor_delay_s=0.1, gap_error_m=0.5, relative_speed_error_mps=0.25,
                   min_gap_m=2.0, slack_rate=0.5, release_margin_m=1.0, release_jerk_mps3=5.0, leader_brake_mps2=9.0,
                   follower_brake_mps2=7.0, emergency_accel_mps2=-7.5),
], ids=["no-delay", "wide"])
def test_c_generated_from_another_envelope_config_computes_what_python_does(tmp_path, envelope):
    """The envelope's numbers come from the Python config: C generated from a non-default one (k = 0 and
    k = 3; every parameter changed) gives, on readings hitting every rule, the very decisions of the
    Python supervisor with that config on the same (C) policy."""
    config = SupervisorConfig(envelope=envelope)
    codegen_c.write_sources(default_model_path(), tmp_path, config)
    readings = random_readings(4000, seed=11)
    ctl, sup, policy = CController(tmp_path), Supervisor(config), CPolicy(tmp_path)
    c = [ctl.step(r) for r in readings]
    assert_identical([python_step(sup, policy, r) for r in readings], c)
    assert {d.reason for d in c} >= ENVELOPE_REASONS
    assert min(d.accel_mps2 for d in c) == envelope.emergency_accel_mps2


def test_c_command_hash_is_the_same_run_to_run(shared_runs, ngsim_events):
    _, c, _ = shared_runs
    events = list(ngsim_events)[:60]
    again, _ = lockstep(events, [CController().step for _ in events])

    def sha(runs):
        return hashlib.sha256(np.array([d.accel_mps2 for r in runs for d in r], dtype="<f4").tobytes()).hexdigest()

    assert sha(again) == sha(c[:60])


def test_ddpg_c_in_the_runtime_loop_and_cf_runtime(tmp_path):
    """make_controller("ddpg-c") in runtime.loop.Loop, and cf-runtime --controller ddpg-c, on the bundled
    scenarios: the C policy behind the Python supervisor behaves as ddpg does."""
    import json

    from interfaces.replay import ReplaySource
    from runtime.cli import main
    from runtime.loop import Loop

    def loop_runs(name: str, config: SupervisorConfig) -> list[RecordingSupervisor]:
        sups = []
        for ev in scenario_events():
            sups.append(RecordingSupervisor(config))
            with ReplaySource(ev) as src:
                Loop(make_controller(name), sups[-1]).run(src)
        return sups

    # envelope off, closed loop: each on its own trajectory, commands within the bound
    off = {name: loop_runs(name, SupervisorConfig(envelope=OFF)) for name in ("ddpg", "ddpg-c")}
    for a, b in zip(off["ddpg"], off["ddpg-c"]):
        assert_equivalent(a.decisions, b.decisions)
    # envelope on: on the same readings, commands within the bound and the same reasons; closed loop, the
    # same state and reason sequence and the same trajectory. (Closed loop the commands part by up to
    # 0.012 m/s^2 where the envelope holds a creeping follower behind the stopped leader of hard_braking:
    # there its barrier answers a 1e-5 m difference of gap with ~200 (m/s^2)/m, and the two policies'
    # 1e-5 m/s^2 difference has moved the trajectories by 1e-5 m. See docs/embedded.md.)
    on = {name: loop_runs(name, PY_REFERENCE) for name in ("ddpg", "ddpg-c")}
    acted, worst = set(), [0.0, 0.0, 0.0]
    for a, b in zip(on["ddpg"], on["ddpg-c"]):
        sup, policy = Supervisor(PY_REFERENCE), make_controller("ddpg-c")
        same = assert_equivalent(a.decisions, [python_step(sup, policy, r) for r in a.readings])
        assert_sequences_equal([(d.state, d.reason) for d in a.decisions], [(d.state, d.reason) for d in b.decisions],
                               "(state, reason) (ddpg, ddpg-c)")
        gap = np.array([[r.spacing_m for r in x.readings] for x in (a, b)])
        assert np.abs(gap[0] - gap[1]).max() <= 0.005
        acted |= {d.reason for d in a.decisions} & ENVELOPE_REASONS
        own = max(abs(x.accel_mps2 - y.accel_mps2) for x, y in zip(a.decisions, b.decisions))
        worst = [max(worst[0], same), max(worst[1], own), max(worst[2], float(np.abs(gap[0] - gap[1]).max()))]
    figure("bundled scenarios, envelope on, ddpg vs ddpg-c: same readings / closed loop max |diff| m/s^2, "
           "closed loop max gap |diff| m", " / ".join(f"{x:.3g}" for x in worst))
    assert "envelope_limit" in acted and sum(len(x.decisions) for x in on["ddpg"]) > 1000
    out = tmp_path / "s.json"
    assert main(["--source", "replay", "--controller", "ddpg-c", "--event", "0", "--no-rerun", "--no-progress",
                 "--json", str(out)]) == 0
    s = json.loads(out.read_text())
    assert s["controller"] == "ddpg-c" and s["steps"] > 0 and s["collisions"] == 0


def test_cf_eval_metrics_of_ddpg_c_equal_ddpg(ngsim_events):
    from train.evaluation.evaluate import evaluate

    m = evaluate(ngsim_events, ["ddpg", "ddpg-c"], progress=False, envelope=EnvelopeConfig()).metrics
    assert m["ddpg"]["envelope_intervention_share"] > 0  # the envelope on, and acting
    for key, value in m["ddpg"].items():
        if isinstance(value, float) and math.isfinite(value):
            assert m["ddpg-c"][key] == pytest.approx(value, abs=1e-3), key
        else:
            assert m["ddpg-c"][key] == value, key
    figure(f"cf-eval ddpg vs ddpg-c, {len(ngsim_events)} events, envelope on, max metric |diff|",
           f"{max(abs(m['ddpg'][k] - m['ddpg-c'][k]) for k in m['ddpg'] if isinstance(m['ddpg'][k], float)):.3g}")


# --- under CAN fault injection -------------------------------------------------------------------------
CAN_CASES = {
    "injected": dict(steps=700, sensor_faults=lambda F: [
        F.corrupt_crc(start=100), F.freeze_counter(start=150, frames=3), F.nan_payload(start=200, frames=2),
        F.wrong_dlc(start=250), F.unknown_id(start=300), F.duplicate(start=350), F.delay(start=400, by=1),
        F.outage(start=500, frames=10)]),
    "drops": dict(steps=1000, sensor_faults=lambda F: [F.drop(0.10)], seed=3),
    "runtime_bus_closed": dict(steps=400, command_faults=lambda F: [F.close_bus(at=300)]),
    "vehicle_bus_closed": dict(steps=400, sensor_faults=lambda F: [F.close_bus(at=300)]),
}


CAN_CLOSED_LOOP_TOL_MPS2 = 0.05
"""Closed loop over CAN the two runs part ways by a quantum: the DBC sends the command in 0.001
m/s^2 and the gap in 0.01 m, so a 1e-6 m/s^2 difference that crosses a quantum moves the vehicle
differently, and the next readings differ by 0.01 m (measured: at most 0.013 m/s^2)."""


@pytest.mark.parametrize("case", sorted(CAN_CASES))
def test_can_fault_injection_matches_the_python_runtime(case):
    """The fault-injection runs of tests/test_runtime_can.py with the Python runtime (ddpg behind the
    Python supervisor, closed loop through the vehicle simulator): the C step on the same readings
    gives the same states and reasons and commands within 1e-4 m/s^2; and the C step closed loop
    through its own vehicle simulator gives the same state and reason sequence."""
    import itertools

    import can

    from interfaces.can.codec import COMMAND_FRAME_ID
    from interfaces.can.source import CanSource
    from interfaces.can.faults import Fault, FaultyBus
    from interfaces.can.vehicle_sim import VehicleSim
    from runtime.loop import Loop
    from runtime.scenarios import SCENARIOS

    spec = CAN_CASES[case]
    counter = itertools.count()

    def run(with_c: bool):
        ch = f"cf_c_{case}_{with_c}_{next(counter)}"
        vbus = FaultyBus(can.Bus(channel=ch, interface="virtual"), spec.get("sensor_faults", lambda F: [])(Fault),
                         seed=spec.get("seed", 0))
        rbus = FaultyBus(can.Bus(channel=ch, interface="virtual"), spec.get("command_faults", lambda F: [])(Fault),
                         target_id=COMMAND_FRAME_ID)
        sim = VehicleSim(ch, "virtual", [SCENARIOS["stop_and_go"]()], 0, bus=vbus)
        src = CanSource(ch, "virtual", bus=rbus)
        try:
            if with_c:
                return drive(src, CController(), max_steps=spec["steps"], peers=[sim], stop=lambda: sim.finished)
            sup = RecordingSupervisor()
            Loop(make_controller("ddpg"), sup).run(src, max_steps=spec["steps"], peers=[sim],
                                                   stop=lambda: sim.finished)
            return sup
        finally:
            src.close()
            sim.close()

    py = run(False)
    assert len(py.decisions) == spec["steps"]
    assert {d.reason for d in py.decisions} - {None}, "the faults reached the supervisor"
    ctl = CController()
    same = assert_equivalent(py.decisions, [ctl.step(r) for r in py.readings])
    own = assert_equivalent(py.decisions, run(True), tol=CAN_CLOSED_LOOP_TOL_MPS2)
    figure(f"CAN {case}: same readings / C closed loop, max |diff| m/s^2; reasons",
           f"{same:.3g} / {own:.3g}; {dict(Counter(d.reason for d in py.decisions if d.reason))}")


# --- other ISAs -------------------------------------------------------------------------------------------
def test_arm32_under_qemu_gives_bit_identical_commands(tmp_path, main_c, shared_runs):
    """The worked main.c, cross-compiled for 32-bit ARM (hard float) and run under qemu-arm, on the
    readings of every shared event's closed loop: output identical, byte for byte, to the x86-64
    build's (and so, period by period, the same commands would have driven the same trajectories)."""
    try:
        arm_cc, qemu = bench_c.require("arm-linux-gnueabihf-gcc"), bench_c.require("qemu-arm")
    except bench_c.ToolchainMissing as exc:
        skip_or_fail_in_ci(str(exc))
    _, c, readings = shared_runs
    csv = write_readings_csv(tmp_path / "shared.csv", readings)
    native = run_main(compile_c(tmp_path / "x86", [main_c], "-O2"), csv)
    arm = run_main(compile_c(tmp_path / "arm", [main_c], "-O2", "-static", cc=arm_cc), csv, (qemu,))
    assert_sequences_equal(arm.splitlines(), native.splitlines(), "output lines (arm32, x86-64)")
    lines = command_lines(native)
    assert_sequences_equal([int(line[2], 16) for line in lines],
                           np.array([d.accel_mps2 for r in c for d in r], dtype=np.float32).view(np.uint32).tolist(),
                           "command bits (main.c, binding)")
    figure("arm32 under qemu-arm: commands bit-identical to x86-64", len(lines))
    elf = (tmp_path / "arm").read_bytes()[:20]
    assert elf[:4] == b"\x7fELF" and elf[4] == 1 and int.from_bytes(elf[18:20], "little") == 40  # ELF32, EM_ARM


def test_cortex_m4_object_calls_no_double_helper_and_allocates_nothing(tmp_path):
    try:
        build = bench_c.build_m4(default_source_dir(), tmp_path)
    except bench_c.ToolchainMissing as exc:
        skip_or_fail_in_ci(str(exc))
    assert build.undefined == [], build.undefined  # no __aeabi_d*, no malloc/free/sbrk, no memset, no libm
    assert not [n for _, n in build.symbols if n.startswith("__aeabi_d")]
    assert build.static_ram_bytes == 0  # no .data, no .bss: nothing mutable but the caller's cf_state
    assert set(build.graph.qualifiers.values()) == {"static"}
    assert build.flash_bytes <= bench_c.TARGET_FLASH_BYTES and build.ram_bytes <= bench_c.TARGET_RAM_BYTES
    assert 0 < build.state_bytes < 512


def test_cf_bench_c_reports_its_figures(tmp_path):
    from train.bench.cli import main

    out = tmp_path / "c.json"
    assert main(["c", "--calls", "2000", "--batch", "100", "--onnx-calls", "200", "--rounds", "1",
                 "--json", str(out)]) == 0
    import json

    r = json.loads(out.read_text())
    for key in ("c_step_p50_us", "c_step_p99_us", "c_step_no_envelope_p99_us", "c_policy_p99_us", "onnx_p99_us",
                "onnx_over_c_step_p99"):
        assert r[key] > 0, key
    assert ("m4_flash_bytes" in r) != ("m4_skipped" in r)
    assert "m4_flash_bytes" in r or not IN_CI, r["m4_skipped"]
