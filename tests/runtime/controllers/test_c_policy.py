"""The generated C as the runtime's ``ddpg-c`` (runtime.controllers.c_policy): its policy against
onnxruntime, every supervisor rule against the Python supervisor, the worked main.c and the
sanitizers, closed loop on every shared event, in the runtime loop and cf-runtime, in cf-eval, and
on 32-bit ARM under qemu-arm (bit for bit). Real compilers throughout: the system cc for the
binding; arm-linux-gnueabihf-gcc + qemu-arm where installed (.ci/run installs them; without them
those tests skip locally and fail under CI=true)."""

from __future__ import annotations

import hashlib
import math
from collections import Counter

import numpy as np
import pytest

from runtime.contracts import ControllerState, SensorReading
from runtime.controllers import make_controller
from runtime.controllers.c_policy import CController, CPolicy, write_readings_csv
from runtime.controllers.onnx_policy import OnnxPolicy, default_model_path
from runtime.safety.envelope import OFF, EnvelopeConfig
from runtime.safety.supervisor import Supervisor, SupervisorConfig
from runtime.scenarios import scenario_events
from tests.c_lockstep import (  # noqa: F401 (fixtures)
    ENVELOPE_REASONS,
    PY_REFERENCE,
    RecordingSupervisor,
    assert_equivalent,
    assert_identical,
    command_lines,
    compile_c,
    figure,
    lockstep,
    main_c,
    python_step,
    random_readings,
    run_main,
    shared_runs,
)
from tests.conftest import assert_sequences_equal, skip_or_fail_in_ci
from train.bench import c_controller as bench_c
from train.export import codegen_c, parity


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
