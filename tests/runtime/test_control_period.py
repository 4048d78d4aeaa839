"""One dt rule (runtime.control_period) in every place a period enters: the ONNX policy, the C
generator, ddpg-c (the header's CF_DT_S), the run context of every source, and the replay
source, which refuses a controller whose period is not its events' row period."""

from __future__ import annotations

import shutil

import pytest

from runtime import constants as C
from runtime.contracts import RunContext
from runtime.control_period import DT_MAX_S, DT_MIN_S, PeriodError, check_dt_s, dt_text, parse_dt_s
from runtime.controllers.c_policy import CBuildError, CPolicy, default_source_dir
from runtime.controllers.onnx_policy import OnnxPolicy, PolicyLoadError
from tests.hostile_models import model_with, one_line_error, rewrite_manifest, runtime_main, scratch  # noqa: F401
from train.export import codegen_c
from train.export.cli import main as export_main

BAD = ["0", "nan", "inf", "-0.1", "1e-30", "1e6", "1000000", "1e-3", "\uff10.\uff11", "0.1 ", " 0.1", "0.1\n",
       ".1", "1.", "+0.1", "0x1p-3", "0,1", "", "0.0009", "1.0001", "0.1_0"]
"""Periods the rule refuses: full-width digits, spaces, zero, nan, negatives, 1e-30, 1e6, exponents, ..."""
GOOD = {"0.1": 0.1, "1": 1.0, "1.0": 1.0, "0.001": 0.001, "0.05": 0.05, "0.25": 0.25}


@pytest.mark.parametrize("text", BAD)
def test_the_rule_refuses(text):
    with pytest.raises(PeriodError, match="control period"):
        parse_dt_s(text)


def test_the_rule_accepts_plain_decimals_within_range():
    assert {t: parse_dt_s(t) for t in GOOD} == GOOD
    assert check_dt_s(DT_MIN_S) == DT_MIN_S and check_dt_s(DT_MAX_S) == DT_MAX_S
    for value in (True, "0.1", 0.0, float("nan"), -0.1, 1e6):
        with pytest.raises(PeriodError):
            check_dt_s(value)
    assert [dt_text(x) for x in (0.1, 1.0, 0.001, 0.025)] == ["0.1", "1.0", "0.001", "0.025"]


@pytest.mark.parametrize("text", ["0", "nan", "1e-30", "-0.1", "1e6", "\uff10.\uff11", "0.1 "])
def test_policy_and_generator_refuse_the_same_periods(scratch, capsys, text):  # noqa: F811
    path = model_with(scratch / "m.onnx", dt_s=text)
    with pytest.raises(PolicyLoadError, match="control period"):
        OnnxPolicy(path)
    assert export_main(["--target", "c", "--from-onnx", str(path), "--out", "c"]) == 2
    one_line_error(capsys, "dt_s", "control period")
    assert runtime_main(["--source", "replay", "--event", "0", "--model", str(path)]) == 2
    one_line_error(capsys, "control period")


@pytest.mark.parametrize("literal, match", [
    ("1000000.0f", "CF_DT_S: control period"), ("1e-01f", "CF_DT_S: control period"),
    ("0.0f", "CF_DT_S: control period"), ("(-0.1f)", "differs from the generator's"),  # a sign: other code
])
def test_ddpg_c_takes_cf_dt_s_by_the_same_rule(tmp_path, literal, match):
    d = tmp_path / "c"
    shutil.copytree(default_source_dir(), d)
    header = d / "cf_controller.h"
    header.write_text(header.read_text().replace("#define CF_DT_S 0.1f\n", f"#define CF_DT_S {literal}\n"))
    rewrite_manifest(d)
    with pytest.raises(CBuildError, match=match):
        CPolicy(d)


def test_the_generated_period_is_the_rule_s_plain_decimal(scratch):  # noqa: F811
    files = codegen_c.generate(model_with(scratch / "m.onnx", dt_s="0.05"))
    assert "#define CF_DT_S 0.05f\n" in files["cf_controller.h"]
    codegen_c.write_sources(scratch / "m.onnx", scratch / "c")
    assert CPolicy(scratch / "c").dt_s == OnnxPolicy(scratch / "m.onnx").dt_s == 0.05


def test_every_source_gets_a_period_within_the_rule():
    with pytest.raises(PeriodError):
        RunContext(dt_s=0.0, events=list)
    assert RunContext(dt_s=0.5, events=list).dt_s == 0.5


def test_replay_refuses_a_model_of_another_period(scratch, capsys):  # noqa: F811
    """An event holds one data row per C.DT_S (NGSIM's 10 Hz): a controller of another period would be
    stepped against the leader's rows at the wrong times (a 1.0 s model made a 22.7 s event last
    227 s), so the replay source refuses it rather than resample the data."""
    from interfaces.replay import PLUGIN
    from runtime.contracts import SourceOpenError

    with pytest.raises(SourceOpenError, match="differs from this source's 0.1 s"):
        next(PLUGIN.runs("replay", None, RunContext(dt_s=1.0, events=list)))
    assert runtime_main(["--source", "replay", "--event", "0", "--model",
                         str(model_with(scratch / "slow.onnx", dt_s="1.0"))]) == 2
    one_line_error(capsys, "--source replay", "1.0 s differs from this source's 0.1 s")
    assert C.DT_S == 0.1
