"""The C generator (train.export.codegen_c): the committed C is a fresh generation of the shipped model,
its thresholds come from the supervisor's config, its float helpers are correctly rounded, its build
follows the rules of docs/embedded.md (strict C99, no libc globals, recursion or VLAs), and its
Cortex-M4F object calls no double helper and allocates nothing. Real compilers throughout."""

from __future__ import annotations

import dataclasses
import hashlib
import re
import subprocess

import pytest

from runtime.controllers.c_policy import default_source_dir, source_files
from runtime.controllers.onnx_policy import OnnxPolicy, default_model_path
from runtime.safety.envelope import EnvelopeConfig
from runtime.safety.supervisor import SupervisorConfig
from tests.c_lockstep import (
    CC,
    compile_c,
)
from tests.conftest import skip_or_fail_in_ci
from train.bench import c_controller as bench_c
from train.export import codegen_c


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
