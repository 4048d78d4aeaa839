"""Hostile models against the C generator and ddpg-c: metadata that would inject code, external
data, forged or edited C, a tampered build cache, and the outputs an export must not overwrite.

Each refusal is one line on stderr and exit 2 from the real command (cf-export, cf-runtime);
the payloads are live (a positive control compiles one and sees it run), so a refusal is what
stands between them and the machine."""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnx
import pytest

from runtime.controllers import c_policy
from runtime.controllers.c_policy import CBuildError, CPolicy, build_library, default_source_dir, verified_sources
from runtime.controllers.c_tokens import shape
from runtime.controllers.onnx_policy import default_model_path
from tests.hostile_models import model_with, one_line_error, rewrite_manifest, runtime_main, scratch  # noqa: F401
from train.bench import codegen_fuzz as bench_codegen_fuzz
from train.export import codegen_c
from train.export.cli import main as export_main

CC = shutil.which("cc") or shutil.which("gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (apt-get install -y gcc)")
PAYLOAD = ('default */\n__attribute__((constructor)) static void cf_evil(void) { extern int system(const char *); '
           '(void)system("touch PWNED"); }\n/*')
"""The training_preset of the reproduction: closes the header's comment and defines a constructor."""
C_PAYLOAD = ('__attribute__((constructor)) static void cf_evil(void) { extern int system(const char *); '
             '(void)system("touch PWNED"); }\n')


def forged_c(folder: Path, manifest: bool) -> Path:
    """The shipped C with the payload added to its source (what the old generator wrote for the hostile
    model); with a manifest that matches it when ``manifest``."""
    shutil.copytree(default_source_dir(), folder)
    source = folder / "cf_controller.c"
    text = source.read_text()
    source.write_text(text.replace('#include "cf_controller.h"\n', '#include "cf_controller.h"\n' + C_PAYLOAD, 1))
    if manifest:
        (folder / codegen_c.MANIFEST).write_text(codegen_c.manifest_text(
            {n: (folder / n).read_text() for n in ("cf_controller.h", "cf_controller.c")}))
    else:
        (folder / codegen_c.MANIFEST).unlink()
    return folder


# --- the reproduction: code from the model's metadata ---------------------------------------------
def test_the_pwned_reproduction_is_refused_at_every_step(scratch, capsys):
    evil = model_with(scratch / "evil.onnx", training_preset=PAYLOAD)
    assert export_main(["--target", "c", "--from-onnx", str(evil), "--out", "c"]) == 2
    one_line_error(capsys, "training_preset", "refusing to write it into C")
    assert not (scratch / "c").exists()
    # a re-export does not carry the injection on
    assert export_main(["--from-onnx", str(evil), "--out", "re.onnx", "--no-eval"]) == 2
    one_line_error(capsys, "--from-onnx", "training_preset")
    assert not (scratch / "re.onnx").exists()
    # the C the old generator wrote: refused without a manifest, and with a forged one
    assert runtime_main(["--source", "replay", "--event", "0", "--controller", "ddpg-c",
                         "--model", str(forged_c(scratch / "bare", manifest=False) / "cf_controller.c")]) == 2
    one_line_error(capsys, "no manifest")
    assert runtime_main(["--source", "replay", "--event", "0", "--controller", "ddpg-c",
                         "--model", str(forged_c(scratch / "forged", manifest=True) / "cf_controller.c")]) == 2
    one_line_error(capsys, "differs from the generator's")
    assert not (scratch / "PWNED").exists()


@needs_cc
def test_the_payload_is_live_when_compiled_without_the_checks(scratch):
    """Positive control: the forged source, compiled and loaded as the old ddpg-c did, runs the command."""
    folder = forged_c(scratch / "forged", manifest=True)
    lib = scratch / "evil.so"
    subprocess.run([CC, *c_policy.LIBRARY_FLAGS, "-I", str(folder), str(folder / "cf_controller.c"), "-o", str(lib)],
                   check=True, capture_output=True, timeout=300)
    ctypes.CDLL(str(lib))
    assert (scratch / "PWNED").exists()


def test_hostile_metadata_is_refused_or_changes_no_token_of_the_c():
    """The property (hypothesis, a few hundred examples; ``cf-bench codegen-fuzz`` runs 10^4): arbitrary
    strings in every metadata key give a one-line refusal, or C whose tokens outside comments and
    literals are the clean model's."""
    result = bench_codegen_fuzz.run(examples=300, seed=1)
    assert result["findings"] == 0 and result["refused"] > 20 and result["accepted"] > 20


def test_the_shape_comparison_sees_what_a_compiler_sees():
    """The token comparison of the property is not fooled by comments, trigraphs or line splices."""
    base = shape("int x; /* a */\n")
    assert shape("int x; /* b */\n") == base
    assert shape("int x; /* a */ int y;\n") != base
    assert shape('int x; /* a ??/\n*/ int y;\n') != base  # the comment still ends at */
    assert shape("int x; // a ??/\nint y;\n") == shape("int x;\n")  # ??/ splices: int y; is comment
    assert shape("int x; // a \\\nint y;\n") == shape("int x;\n")
    assert shape("int x; /* open\n") != base  # an unterminated comment is no comment
    assert shape('char *s = "*/ int y;";\n') == shape('char *s = "";\n')


@pytest.mark.parametrize("key, value", [
    ("training_seed", "3 */ int x; /*"), ("personality", "paper\n#define CF_DT_S 1"), ("training_preset", "a*/"),
    ("training_preset", "a ??/"), ("training_preset", "a\\"), ("dt_s", "0.1 */"), ("accel_min_mps2", "-3.0 */"),
])
def test_each_c_key_refuses_text_outside_its_grammar(scratch, capsys, key, value):
    assert export_main(["--target", "c", "--from-onnx", str(model_with(scratch / "m.onnx", **{key: value})),
                        "--out", "c"]) == 2
    one_line_error(capsys, key)


def test_a_model_file_name_outside_the_grammar_is_left_out(tmp_path):
    path = tmp_path / "x *\\\n int y; ?.onnx"
    shutil.copy(default_model_path(), path)
    files = codegen_c.generate(path)
    assert "int y" not in files["cf_controller.h"] and "a file whose name is not shown" in files["cf_controller.h"]
    assert [shape(files[n]) for n in ("cf_controller.h", "cf_controller.c")] == \
        [shape(t) for n, t in codegen_c.generate(default_model_path()).items() if n != codegen_c.MANIFEST]


def test_duplicate_metadata_keys_are_refused(scratch, capsys):
    m = onnx.load(str(default_model_path()))
    extra = m.metadata_props.add()
    extra.key, extra.value = "dt_s", "1.0"
    onnx.save(m, "dup.onnx")
    assert export_main(["--target", "c", "--from-onnx", "dup.onnx", "--out", "c"]) == 2
    one_line_error(capsys, "appears twice")


# --- external data: the generator reads only the model file -----------------------------------------
def external_model(folder: Path) -> Path:
    """The shipped model (30 hidden units) whose hidden_weight names secret.txt, 90 float32 in the working
    folder, as its data."""
    m = onnx.load(str(default_model_path()))
    (folder / "secret.txt").write_bytes(np.arange(90, dtype=np.float32).tobytes())
    for t in m.graph.initializer:
        if t.name == "hidden_weight":
            t.ClearField("raw_data")
            del t.float_data[:]
            t.data_location = onnx.TensorProto.EXTERNAL
            entry = t.external_data.add()
            entry.key, entry.value = "location", "secret.txt"
    path = folder / "ext.onnx"
    path.write_bytes(m.SerializeToString())
    return path


def test_external_data_is_refused_with_one_line(scratch, capsys):
    ext = external_model(scratch)
    assert export_main(["--target", "c", "--from-onnx", str(ext), "--out", "c"]) == 2
    one_line_error(capsys, "hidden_weight", "external file")
    assert not (scratch / "c").exists()
    assert export_main(["--from-onnx", str(ext), "--out", "re.onnx", "--no-eval"]) == 2
    one_line_error(capsys, "hidden_weight", "external file")


# --- ddpg-c: the manifest, the shape and the cache -------------------------------------------------
def test_the_generator_writes_a_manifest_that_sha256sum_checks(tmp_path):
    assert export_main(["--target", "c", "--from-onnx", str(default_model_path()), "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cf_controller.c", "cf_controller.h", "cf_controller.sha256"]
    if shutil.which("sha256sum"):
        subprocess.run(["sha256sum", "--quiet", "-c", "cf_controller.sha256"], cwd=tmp_path, check=True)
    assert verified_sources(tmp_path).source_bytes == (tmp_path / "cf_controller.c").read_bytes()


@pytest.mark.parametrize("edit, match", [
    (lambda d: (d / "cf_controller.c").write_text((d / "cf_controller.c").read_text().replace("0.0f", "1.0f", 1)),
     "does not match its manifest"),
    (lambda d: (d / "cf_controller.sha256").write_text("not a manifest\n"), "not a manifest of the generator"),
    (lambda d: (d / "cf_controller.sha256").unlink(), "no manifest"),
])
def test_ddpg_c_refuses_sources_that_do_not_match_their_manifest(tmp_path, edit, match):
    shutil.copytree(default_source_dir(), tmp_path / "c")
    edit(tmp_path / "c")
    with pytest.raises(CBuildError, match=match):
        CPolicy(tmp_path / "c")


def test_ddpg_c_refuses_an_envelope_history_larger_than_its_buffer(tmp_path):
    """The numbers ddpg-c lets differ are data, but for the one pair that sizes a write."""
    d = tmp_path / "c"
    shutil.copytree(default_source_dir(), d)
    src = d / "cf_controller.c"
    src.write_text(src.read_text().replace("#define CF_ENV_HISTORY_PERIODS 2 ", "#define CF_ENV_HISTORY_PERIODS 900 "))
    rewrite_manifest(d)
    with pytest.raises(CBuildError, match="CF_ENVELOPE_HISTORY_SLOTS"):
        CPolicy(d)


@needs_cc
def test_ddpg_c_verifies_its_build_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CF_C_CACHE_DIR", str(tmp_path / "cache"))
    lib = build_library()
    good = lib.read_bytes()
    lib.write_bytes(b"\x7fELF tampered")  # replaced after the build: the recorded hash no longer matches
    assert build_library() == lib and lib.read_bytes() == good  # built again, not loaded
    os.chmod(lib.parent, 0o777)  # a cache others can write is refused, not trusted
    with pytest.raises(CBuildError, match="writable by other users"):
        build_library()
    os.chmod(lib.parent, 0o700)
    assert build_library() == lib


# --- outputs that are inputs ------------------------------------------------------------------------
def test_c_out_never_overwrites_an_input_named_like_a_generated_file(scratch, capsys):
    (scratch / "d").mkdir()
    model = scratch / "d" / "cf_controller.c"  # a model file that happens to have the generated name
    shutil.copy(default_model_path(), model)
    before = model.read_bytes()
    assert export_main(["--target", "c", "--from-onnx", str(model), "--out", "d"]) == 2
    one_line_error(capsys, "--out (cf_controller.c)", "same file as --from-onnx")
    metrics = scratch / "d" / "cf_controller.h"
    metrics.write_text(json.dumps({"mean_step_reward": 0.5}))
    assert export_main(["--from-onnx", str(default_model_path()), "--out", "new.onnx", "--metrics-json", str(metrics),
                        "--c-out", "d"]) == 2
    one_line_error(capsys, "--c-out (cf_controller.h)", "same file as --metrics-json")
    assert model.read_bytes() == before and json.loads(metrics.read_text()) == {"mean_step_reward": 0.5}


# --- cf-export's other one-line refusals -------------------------------------------------------------
def test_a_list_valued_weight_in_the_checkpoint_is_one_line(scratch, capsys):
    import torch

    from train.rl.networks import Actor

    state = Actor().state_dict()
    state["body.0.weight"] = [torch.zeros(3)] * 64
    torch.save({"actor": state}, "list.pt")
    assert export_main(["--checkpoint", "list.pt", "--out", "m.onnx", "--no-eval"]) == 2
    one_line_error(capsys, "body.0.weight", "not train.rl.networks.Actor tensors")


def test_events_with_one_event_is_one_line(scratch, capsys):
    from runtime.data.events import write_tidy

    leader = np.full(200, 15.0)
    write_tidy([np.stack([np.full(200, 30.0), leader, np.zeros(200), leader], axis=1)], scratch / "one.csv")
    assert export_main(["--from-onnx", str(default_model_path()), "--out", "m.onnx", "--events", "one.csv"]) == 2
    one_line_error(capsys, "--events", "at least 2 distinct events", "--no-eval")
    assert not (scratch / "m.onnx").exists()


def test_the_shipped_c_is_trusted_as_it_is():
    v = verified_sources()
    assert hashlib.sha256(v.header_bytes).hexdigest() in (default_source_dir() / codegen_c.MANIFEST).read_text()


# --- the C contract: when a command goes below -3 m/s^2 ---------------------------------------------
def braking_readings(n: int, seed: int):
    """Drives that make the envelope brake hard (a close, closing leader), interrupted by lost frames
    and faults, then released: every way a command can end up below -3 m/s^2."""
    from runtime.contracts import SensorReading

    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        gap, v, rel = float(rng.uniform(2, 10)), float(rng.uniform(15, 30)), float(rng.uniform(-10, -3))
        out += [SensorReading(gap, v, rel, lead_valid=True, fresh=True)] * int(rng.integers(1, 3))
        kind = rng.choice(["lost", "fault", "clean"])
        if kind == "lost":
            out += [SensorReading(gap, v, rel, lead_valid=True, fresh=False)] * int(rng.integers(1, 6))
        elif kind == "fault":
            out += [SensorReading(gap, v, rel, lead_valid=True, fresh=False, fault="crc")] * int(rng.integers(1, 4))
        out += [SensorReading(60.0 + i, 10.0, 2.0, lead_valid=True, fresh=True)
                for i in range(int(rng.integers(1, 12)))]
    return out[:n]


@pytest.mark.parametrize("engine", ["python", "c"])
def test_commands_below_minus_3_come_only_from_an_envelope_emergency(engine):
    """The header and the supervisor's docstring: below -3 only in the period the envelope brakes
    (envelope_emergency), its release ramp (envelope_release), and FALLBACK periods holding it."""
    from runtime.contracts import ControllerState
    from runtime.safety.supervisor import Supervisor

    readings = braking_readings(4000, seed=2)
    if engine == "c":
        if CC is None:
            pytest.skip("no C compiler")
        from runtime.controllers.c_policy import CController

        ctl = CController()
        decisions = [ctl.step(r) for r in readings]
    else:
        from runtime.controllers.onnx_policy import OnnxPolicy

        sup, policy = Supervisor(), OnnxPolicy()
        decisions = []
        for r in readings:
            verdict = sup.check_input(r)
            raw = policy.act_one(*verdict.observation) if verdict.observation is not None else None
            decisions.append(sup.decide(raw, verdict))
    kinds, prev = set(), 0.0
    for d in decisions:
        if d.accel_mps2 < -3.0:
            if d.reason in ("envelope_emergency", "envelope_release"):
                kinds.add(d.reason)
            else:
                assert d.state == ControllerState.FALLBACK and d.accel_mps2 == prev, d  # a held brake, nothing else
                kinds.add("fallback_hold")
        prev = d.accel_mps2
    assert kinds == {"envelope_emergency", "envelope_release", "fallback_hold"}
