"""The generated C's cruise layer (cf_controller_set_cruise, cf_controller_step_driver): the set speed,
no lead as a mode, standstill and go, the ISO 15622 profile and the driver's state machine, against the
Python runtime's (runtime.safety.cruise, runtime.safety.driver, runtime.safety.supervisor) bit for bit: on
the maneuver suite closed loop, on readings and driver presses that hit every rule, on a scripted driver's
drive, and on 32-bit ARM under qemu-arm. Real compilers throughout, with the helpers of the C's other tests
(tests/c_lockstep.py); without cruise control the C is the paper's follower, which
tests/runtime/controllers/test_c_policy.py and the command-hash pins keep."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from tests.conftest import assert_sequences_equal, skip_or_fail_in_ci

from interfaces.replay import ReplaySource
from runtime.contracts import Command, ControllerState, SensorReading
from runtime.controllers.c_policy import CController, CPolicy
from runtime.controllers.onnx_policy import default_model_path
from runtime.safety.cruise import MODES, CruiseConfig
from runtime.safety.driver import DEFAULT_GAP, GAP_SETTINGS, AccState, DriverInput, DriverScript
from runtime.safety.envelope import EnvelopeConfig
from runtime.scenarios.maneuvers import MANEUVER_NAMES, maneuver_family
from runtime.safety.supervisor import Supervisor, SupervisorConfig
from train.bench import c_controller as bench_c
from train.export import codegen_c

from tests.c_lockstep import compile_c, figure, random_readings, run_main
from train.scenarios.run import SUITE_PLANT, family_plant


def bits(accel_mps2: float) -> int:
    return int(np.float32(accel_mps2).view(np.uint32))


class PythonCruise:
    """The Python runtime of one car with cruise control: the supervisor with its cruise layer and driver,
    the C policy behind it (the same float32 policy, so any difference is the layer's)."""

    def __init__(self, cruise: CruiseConfig, config: SupervisorConfig = SupervisorConfig()) -> None:
        self.sup = Supervisor(config, cruise=cruise)
        self.policy = CPolicy()

    def step(self, reading: SensorReading) -> tuple:
        """(command bits, state, reason, cruise mode, driver state, gap, set speed bits) of one period, as the C
        reports them."""
        before = Counter(self.sup.cruise_modes)
        verdict = self.sup.check_input(reading)
        raw = self.policy.act_one(*verdict.observation) if verdict.observation is not None else None
        d = self.sup.decide(raw, verdict)
        mode = [m for m in MODES if self.sup.cruise_modes[m] != before[m]]
        driver = self.sup.driver
        return (bits(d.accel_mps2), d.state, d.reason, mode[0] if mode else None,
                None if driver is None else driver.state, DEFAULT_GAP if driver is None else driver.gap,
                bits(self.sup.cruise.set_speed_mps[0]))


def c_row(d) -> tuple:
    return bits(d.accel_mps2), d.state, d.reason, d.cruise_mode, d.acc_state, d.gap, bits(d.set_speed_mps)


def drive_both(source: ReplaySource, cruise: CruiseConfig, set_speeds: np.ndarray | None = None,
               config: SupervisorConfig = SupervisorConfig()) -> tuple[list, list, list[SensorReading], PythonCruise]:
    """The source closed loop on the C step (its commands drive the car), each reading through the Python
    runtime too; ``set_speeds``: the set speed per row (the suite's schedule). Both sides' rows, the readings."""
    py, ctl = PythonCruise(cruise, config), CController(cruise=cruise, collision_override=config.collision_override,
                                                         envelope=config.envelope.enabled)
    py_rows, c_rows, readings = [], [], []
    while not source.finished:
        if set_speeds is not None:
            t = source.step_index
            py.sup.cruise.set_speed_mps[:] = set_speeds[t]
            ctl.set_speed(float(set_speeds[t]))
        r = source.read()
        c = ctl.step(r)
        py_rows.append(py.step(r))
        c_rows.append(c_row(c))
        readings.append(r)
        source.send(Command(c.accel_mps2, c.state))
    return py_rows, c_rows, readings, py


def assert_same(py_rows: list, c_rows: list, what: str) -> None:
    assert len(py_rows) == len(c_rows) > 0
    assert_sequences_equal(c_rows, py_rows, f"{what}: (command bits, state, reason, cruise mode, driver, gap, "
                                            "set speed bits) (C, Python)")


# --- generation ------------------------------------------------------------------------------------------
def test_the_c_cruise_numbers_are_runtime_cruises():
    source = codegen_c.generate(default_model_path())["cf_controller.c"]
    for macro, _, value in codegen_c.CRUISE_CONSTANTS:
        assert f"#define {macro} {codegen_c.c_macro_float(value)} " in source, macro
    assert "#define CF_CRUISE_GAIN_PER_S 4e-01f" in source and "#define CF_ISO_DECEL_MIN_MPS2 (-3.5e+00f)" in source
    header = codegen_c.generate(default_model_path())["cf_controller.h"]
    for i, m in enumerate(MODES):
        assert f"CF_CRUISE_MODE_{m.upper()} = {i}," in header
    for i, g in enumerate(GAP_SETTINGS):
        assert f"CF_GAP_{g.upper()} = {i}," in header
    assert "CF_MODE_DISENGAGED = 3" in header and int(ControllerState.DISENGAGED) == 3


def test_without_cruise_no_lead_is_still_a_fault_and_the_layer_silent():
    ctl = CController()
    ds = [ctl.step(SensorReading(40.0, 20.0, 0.0)) for _ in range(3)]
    d = ctl.step(SensorReading(200.0, 20.0, 0.0, lead_valid=False))
    assert d.reason == "no_lead" and d.state == ControllerState.FALLBACK  # as the Python supervisor without one
    assert all(x.cruise_mode is None and x.acc_state is None for x in [*ds, d])
    d = ctl.step(SensorReading(40.0, 20.0, 0.0, driver=DriverInput(brake=True)))  # no cruise: no driver either
    assert d.acc_state is None and d.state != ControllerState.DISENGAGED
    with pytest.raises(ValueError, match="refused"):
        ctl.set_speed(20.0)
    with pytest.raises(ValueError, match="refused"):
        CController(cruise=CruiseConfig(20.0)).set_speed(71.0)


# --- the maneuver suite, closed loop ---------------------------------------------------------------------
@pytest.mark.parametrize("iso_profile", [True, False], ids=["iso", "no-iso"])
def test_maneuver_suite_is_bit_identical_to_the_python_layer(iso_profile):
    """Every run of every maneuver family (cf-scenarios' set speed, lead appearing and leaving, cut-in,
    cut-out, stopped car, standstill and go, grade), closed loop on the C step with each run's set-speed
    schedule: every period's command (its bits), state, reason and cruise mode is the Python runtime's."""
    modes, steps, no_lead = Counter(), 0, 0
    for name in MANEUVER_NAMES if iso_profile else ("set_speed", "lead_appears", "stop_and_go", "cut_out"):
        fam = maneuver_family(name)
        for i, event in enumerate(fam.events):
            cruise = CruiseConfig(float(fam.set_speeds[i][0]), iso_profile)
            py, c, readings, _ = drive_both(ReplaySource(event, plant=family_plant(fam, SUITE_PLANT)), cruise,
                                            fam.set_speeds[i])
            assert_same(py, c, f"{name} run {i}")
            modes.update(row[3] for row in c)
            steps += len(c)
            no_lead += sum(not r.lead_valid for r in readings)
    # follow, cruise, stop, hold (and with the profile's rising start, launch): every step of the rule ran
    assert set(modes) == set(MODES) - (set() if iso_profile else {"launch"})
    assert no_lead > 1000 and steps > (20_000 if iso_profile else 5_000)
    figure(f"maneuver suite, ISO profile {'on' if iso_profile else 'off'}: steps bit-identical (no lead), modes",
           f"{steps} ({no_lead}), {dict(sorted(modes.items()))}")


# --- every rule, with the driver's presses ---------------------------------------------------------------
def random_presses(n: int, seed: int) -> list[DriverInput | None]:
    """The driver's controls per period: none at first, then presses and pedals held for stretches."""
    rng = np.random.default_rng(seed)
    out: list[DriverInput | None] = [None] * 20
    brake = gas = False
    while len(out) < n:
        if rng.random() < 0.03:
            brake = not brake
        if rng.random() < 0.04:
            gas = not gas
        press = rng.choice(["none"] * 20 + ["engage", "engage_at", "cancel", "resume", "set", "gap"])
        out.append(DriverInput(engage=press in ("engage", "engage_at"), cancel=press == "cancel",
                               resume=press == "resume", brake=brake, gas=gas,
                               set_speed_mps=float(rng.uniform(0.0, 40.0)) if press in ("engage_at", "set") else None,
                               gap=str(rng.choice(GAP_SETTINGS)) if press == "gap" else None))
    return out


@pytest.mark.parametrize("override, envelope", [(False, True), (True, True), (False, False)])
def test_every_rule_and_transition_matches_the_python_layer(override, envelope):
    """Readings that hit every supervisor rule (tests/runtime/controllers/test_c_policy.py's, with no-lead stretches and
    standstills added) and random driver presses: the same command bits, state, reason, cruise mode and
    driver state every period, and every transition of the state machine taken."""
    readings = random_readings(8000, seed=5)
    rng = np.random.default_rng(6)
    for k in range(0, len(readings), 400):  # the radar loses the lead, and the car stands behind a stopped one
        for j in range(k, k + 40):
            r = readings[j]
            readings[j] = SensorReading(math.nan, r.follower_speed_mps, math.nan, lead_valid=False, fresh=r.fresh,
                                        fault=r.fault)
        for j in range(k + 40, k + 70):
            readings[j] = SensorReading(float(rng.uniform(3, 16)), float(rng.choice([0.0, 0.02, 0.5])),
                                        float(rng.choice([0.0, -0.01, 0.3])))
    presses = random_presses(len(readings), seed=7)
    readings = [SensorReading(r.spacing_m, r.follower_speed_mps, r.relative_speed_mps, lead_valid=r.lead_valid,
                              fresh=r.fresh, fault=r.fault, driver=p) for r, p in zip(readings, presses)]
    config = SupervisorConfig(collision_override=override, envelope=EnvelopeConfig(enabled=envelope))
    cruise = CruiseConfig(25.0)
    py, ctl = PythonCruise(cruise, config), CController(cruise=cruise, collision_override=override, envelope=envelope)
    py_rows = [py.step(r) for r in readings]
    c_rows = [c_row(ctl.step(r)) for r in readings]
    assert_same(py_rows, c_rows, f"override {override}, envelope {envelope}")
    figure(f"cruise rule by rule, override {override}, envelope {envelope}: periods bit-identical, transitions",
           f"{len(c_rows)}, {dict(Counter(t[3] for t in py.sup.driver.transitions))}")
    assert {t[3] for t in py.sup.driver.transitions} == {"brake", "cancel", "engage", "resume", "gas", "gas_released"}
    assert {row[4] for row in c_rows} == {None, *AccState}
    assert {row[5] for row in c_rows} == set(GAP_SETTINGS)
    assert {row[1] for row in c_rows} >= {ControllerState.ACTIVE, ControllerState.FALLBACK,
                                         ControllerState.DISENGAGED}
    assert {row[3] for row in c_rows} >= {"follow", "cruise", "hold"}
    assert {row[2] for row in c_rows} >= {"stale", "nonfinite", "crc"} \
        | ({"envelope_limit"} if envelope else set()) | ({"collision_override"} if override else set())
    # what each state commands: disengaged nothing (0, no reason), gas override no braking
    for (accel, state, reason, _, acc, _, _) in c_rows:
        a = float(np.uint32(accel).view(np.float32))
        assert (state == ControllerState.DISENGAGED) == (acc == AccState.DISENGAGED)
        if acc == AccState.DISENGAGED:
            assert a == 0.0 and reason is None
        if acc == AccState.GAS_OVERRIDE:
            assert a >= 0.0


# --- a scripted driver, closed loop ------------------------------------------------------------------------
SCRIPT = [
    {"t_s": 1.0, "engage": True, "set_speed_mps": 22.0},
    {"t_s": 8.0, "set_speed_mps": 18.0},
    {"t_s": 12.0, "gap": "relaxed"},
    {"t_s": 15.0, "gas": True}, {"t_s": 18.0, "gas": False},
    {"t_s": 24.0, "brake": True}, {"t_s": 25.0, "brake": False},
    {"t_s": 28.0, "resume": True},
    {"t_s": 34.0, "cancel": True},
    {"t_s": 36.0, "engage": True},
    {"t_s": 40.0, "gap": "aggressive"},
]
"""Engage at a set speed, a lower one, the gap button, gas override, a brake press, resume, cancel, an engage
at the car's own speed."""


@pytest.mark.parametrize("family, run", [("steady", 0), ("cut_out", 0), ("lead_brake", 3), ("lead_appears", 0)])
def test_scripted_driver_drives_the_c_as_the_python_runtime(family, run):
    """The scripted driver of cf-runtime --driver-script (its pedals act on the car) over a maneuver run,
    closed loop on the C: the same command bits, states and driver state every period; brake press
    disengages at once, resume re-engages at the last set speed, gas override never brakes."""
    fam = maneuver_family(family)
    cruise = CruiseConfig(float(fam.set_speeds[run][0]))
    source = ReplaySource(fam.events[run], plant=family_plant(fam, SUITE_PLANT), driver=DriverScript(SCRIPT, 0.1))
    py, c, readings, runtime = drive_both(source, cruise)
    assert_same(py, c, family)
    assert not source.collided
    acc = [row[4] for row in c]
    assert acc[0] == AccState.DISENGAGED  # from the first controls on the driver engages it
    transitions = [(t, acc[t - 1], acc[t]) for t in range(1, len(acc)) if acc[t] != acc[t - 1]]
    assert transitions == [(step, AccState[a], AccState[b]) for step, a, b, _ in runtime.sup.driver.transitions]
    assert [t[3] for t in runtime.sup.driver.transitions] == ["engage", "gas", "gas_released", "brake", "resume",
                                                              "cancel", "engage"]
    speed = [float(np.uint32(row[6]).view(np.float32)) for row in c]
    assert acc[9] == AccState.DISENGAGED and acc[10] == AccState.ENGAGED and speed[10] == 22.0
    assert speed[80] == 18.0 and c[120][5] == "relaxed"
    assert all(row[4] == AccState.GAS_OVERRIDE and float(np.uint32(row[0]).view(np.float32)) >= 0.0
               for row in c[150:180])  # gas override: never braking
    assert acc[239] == AccState.ENGAGED and acc[240] == AccState.DISENGAGED  # the brake press, at once
    assert all(row[1] == ControllerState.DISENGAGED and row[0] == 0 and row[2] is None for row in c[240:280])
    assert acc[280] == AccState.ENGAGED and speed[280] == 18.0  # resumed at the last set speed
    assert acc[340] == AccState.DISENGAGED and acc[360] == AccState.ENGAGED
    assert speed[360] == np.float32(readings[360].follower_speed_mps)  # engaged at the car's own speed
    assert c[-1][5] == "aggressive"


# --- 32-bit ARM under qemu-arm ---------------------------------------------------------------------------
HARNESS = r"""/* The cruise layer over a CSV of readings, driver controls and set speeds: one decision per line. */
#include <stdio.h>
#include <stdlib.h>

#include "cf_controller.h"

static float next_float(char **p)
{
    const float x = (float)strtod(*p, p);
    ++*p;
    return x;
}

static int32_t next_int(char **p)
{
    const int32_t x = (int32_t)strtol(*p, p, 10);
    ++*p;
    return x;
}

int main(int argc, char **argv)
{
    static char line[1024];
    FILE *f = argc > 1 ? fopen(argv[1], "r") : 0;
    cf_state s;
    long event = -1;
    if (f == 0 || fgets(line, sizeof line, f) == 0) {
        return 2;
    }
    while (fgets(line, sizeof line, f) != 0) {
        char *p = line;
        cf_reading r;
        cf_driver d;
        cf_decision out;
        const long ev = next_int(&p);
        const float cruise_mps = next_float(&p);
        const int32_t iso = next_int(&p);
        int32_t has_driver;
        float wheel_mps;
        r.spacing_m = next_float(&p);
        r.follower_speed_mps = next_float(&p);
        r.relative_speed_mps = next_float(&p);
        r.lead_valid = next_int(&p);
        r.fresh = next_int(&p);
        r.fault = next_int(&p);
        has_driver = next_int(&p);
        d.engage = next_int(&p);
        d.cancel = next_int(&p);
        d.resume = next_int(&p);
        d.brake = next_int(&p);
        d.gas = next_int(&p);
        d.set_speed_mps = next_float(&p);
        d.gap = next_int(&p);
        wheel_mps = next_float(&p);
        if (ev != event) { /* a new run: a new controller */
            event = ev;
            if (cf_controller_init(&s) != CF_OK || cf_controller_set_cruise(&s, 1, cruise_mps, iso) != CF_OK) {
                return 3;
            }
        }
        if (wheel_mps == wheel_mps && cf_controller_set_speed(&s, wheel_mps) != CF_OK) {
            return 4;
        }
        cf_controller_step_driver(&s, &r, has_driver ? &d : 0, &out);
        {
            union {
                float f;
                uint32_t u;
            } b;
            b.f = out.accel_mps2;
            printf("%08lx,%d,%d,%d,%d,%d,", (unsigned long)b.u, (int)out.mode, (int)out.reason,
                   (int)out.cruise_mode, (int)out.acc_state, (int)out.gap);
            b.f = out.set_speed_mps;
            printf("%08lx\n", (unsigned long)b.u);
        }
    }
    fclose(f);
    return 0;
}
"""

HARNESS_COLUMNS = ("event", "cruise_mps", "iso", "spacing_m", "follower_speed_mps", "relative_speed_mps",
                   "lead_valid", "fresh", "fault", "driver", "engage", "cancel", "resume", "brake", "gas",
                   "set_speed_mps", "gap", "wheel_mps")


def harness_csv(path: Path, ctl: CController, runs: list[tuple[CruiseConfig, list[SensorReading], list]]) -> Path:
    """One line per period of each run (cruise config, readings, wheel set speeds: None for none)."""
    lines = [",".join(HARNESS_COLUMNS)]
    for event, (cruise, readings, wheel) in enumerate(runs):
        for r, w in zip(readings, wheel):
            d = r.driver
            drv = "0,0,0,0,0,0,nan,-1" if d is None else ",".join(
                [str(int(bool(x))) for x in (True, d.engage, d.cancel, d.resume, d.brake, d.gas)]
                + [repr(float("nan") if d.set_speed_mps is None else float(d.set_speed_mps)),
                   str(-1 if d.gap is None else GAP_SETTINGS.index(d.gap))])
            lines.append(f"{event},{cruise.set_speed_mps!r},{int(cruise.iso_profile)},{float(r.spacing_m)!r},"
                         f"{float(r.follower_speed_mps)!r},{float(r.relative_speed_mps)!r},{int(bool(r.lead_valid))},"
                         f"{int(bool(r.fresh))},{ctl.fault_code(r.fault)},{drv},{float('nan') if w is None else w!r}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_arm32_under_qemu_gives_bit_identical_cruise_commands(tmp_path):
    """The cruise layer cross-compiled for 32-bit ARM (hard float) and run under qemu-arm on the readings of
    maneuver runs (set-speed schedules, no lead, standstill and go) and a scripted driver's drive: output
    identical, byte for byte, to the x86-64 build's, and command for command the Python runtime's."""
    try:
        arm_cc, qemu = bench_c.require("arm-linux-gnueabihf-gcc"), bench_c.require("qemu-arm")
    except bench_c.ToolchainMissing as exc:
        skip_or_fail_in_ci(str(exc))
    runs, expected = [], []
    for name, i, iso, driver in (("set_speed", 0, True, None), ("set_speed", 3, True, None),
                                 ("cut_out", 0, False, None), ("cut_out", 1, True, None), ("grade_down", 2, True, None),
                                 ("stop_and_go", 1, True, None), ("steady", 0, True, SCRIPT)):
        fam = maneuver_family(name)
        cruise = CruiseConfig(float(fam.set_speeds[i][0]), iso_profile=iso)
        source = ReplaySource(fam.events[i], plant=family_plant(fam, SUITE_PLANT),
                              driver=None if driver is None else DriverScript(driver, 0.1))
        schedule = fam.set_speeds[i] if driver is None else None
        py, c, readings, _ = drive_both(source, cruise, schedule)
        assert_same(py, c, f"{name} run {i}")
        runs.append((cruise, readings, [None] * len(readings) if schedule is None
                     else [float(schedule[t]) for t in range(len(readings))]))
        expected += py
    csv = harness_csv(tmp_path / "cruise.csv", CController(), runs)
    (tmp_path / "harness.c").write_text(HARNESS)
    native = run_main(compile_c(tmp_path / "x86", [tmp_path / "harness.c"], "-O2"), csv)
    arm = run_main(compile_c(tmp_path / "arm", [tmp_path / "harness.c"], "-O2", "-static", cc=arm_cc), csv, (qemu,))
    assert_sequences_equal(arm.splitlines(), native.splitlines(), "output lines (arm32, x86-64)")
    figure("cruise layer, arm32 under qemu-arm: periods bit-identical to x86-64 and to Python", len(expected))
    got = [line.split(",") for line in native.splitlines()]
    reasons = CController().lib.reasons
    assert_sequences_equal(
        [(int(b, 16), ControllerState(int(m)), reasons[int(r)] or None, MODES[int(cm)] if int(cm) >= 0 else None,
          AccState(int(a)) if int(a) >= 0 else None, GAP_SETTINGS[int(g)], int(v, 16))
         for b, m, r, cm, a, g, v in got],
        expected, "decisions (arm32 harness, Python)")
    assert {row[3] for row in expected} == set(MODES) and {row[4] for row in expected} >= set(AccState)
    elf = (tmp_path / "arm").read_bytes()[:20]
    assert elf[:4] == b"\x7fELF" and elf[4] == 1 and int.from_bytes(elf[18:20], "little") == 40  # ELF32, EM_ARM
