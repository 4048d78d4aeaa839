"""The static checks of the generated C: MISRA C:2012 (cppcheck's addon) against the deviation
record of docs/embedded.md, and Frama-C EVA's proof of the step (0 alarms, the command
bounded). Without cppcheck / frama-c these tests skip, and fail under CI=true."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from train.export import c_checks

DOCS = Path(__file__).resolve().parents[3] / "docs" / "embedded.md"


def documented_deviations() -> dict[str, tuple[str, int]]:
    """Rule -> (category, count) from the deviation record's table in docs/embedded.md."""
    rows = re.findall(r"^\| (\d+\.\d+) \| (mandatory|required|advisory) \| (\d+) \|", DOCS.read_text(), re.M)
    return {rule: (cat, int(n)) for rule, cat, n in rows}


def test_misra_findings_are_the_documented_deviations(need_tools):
    need_tools("cppcheck")
    found = c_checks.misra_findings()
    assert found, "cppcheck's MISRA addon reported nothing: is the addon installed?"
    unknown = set(found) - set(c_checks.MISRA_CATEGORY)
    assert not unknown, f"rules without a category in train/export/c_checks.py: {sorted(unknown)}"
    assert not [r for r in found if c_checks.MISRA_CATEGORY[r] == "mandatory"]
    documented = documented_deviations()
    assert {r: (c_checks.MISRA_CATEGORY[r], n) for r, n in found.items()} == documented


@pytest.mark.parametrize("any_bits", [False, True], ids=["valid_ranges", "any_bits"])
def test_eva_proves_the_step(need_tools, any_bits):
    """0 alarms and the bound proven; command_finite stays unknown (docs/embedded.md justifies it)."""
    need_tools("frama-c")
    r = c_checks.eva(any_bits=any_bits)
    assert r.alarms == 0, r.log[-3000:]
    assert r.assertions == {"command_finite": "unknown", "command_bounded": "valid"}, r.log[-3000:]


def test_short_fuzz_finds_nothing(need_tools, tmp_path):
    need_tools("clang")
    from train.bench import fuzz as bench_fuzz

    r = bench_fuzz.fuzz(None, 3000, 256, 1, tmp_path)
    assert r["runs"] == 3000 and r["exit_status"] == 0 and r["findings"] == []
    assert r["edges_covered"] > 50


def test_fuzz_target_aborts_on_a_contract_breach(need_tools, tmp_path):
    """The fuzz target is real: the same harness on a controller whose bound is broken reports it."""
    need_tools("clang")
    from runtime.controllers.c_policy import source_files
    from train.bench import fuzz as bench_fuzz

    header, source = source_files()
    broken = tmp_path / "c"
    broken.mkdir()
    (broken / header.name).write_text(header.read_text())
    text = source.read_text()
    assert "    out->accel_mps2 = accel;\n" in text
    (broken / source.name).write_text(text.replace("    out->accel_mps2 = accel;\n", "    out->accel_mps2 = accel * 4.0f;\n"))
    work = tmp_path / "w"
    work.mkdir()
    r = bench_fuzz.fuzz(broken, 200000, 256, 1, work)
    assert r["exit_status"] != 0 and r["findings"]
