"""For the commands other than cf-runtime: outputs checked before the work with the one helper
(``runtime.common.output_paths.check_outputs``), errors as one line with status 2, SIGTERM like Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from runtime.common.output_paths import OutputPathError, check_outputs
from runtime.data.events import write_tidy
from runtime.scenarios import hard_braking, pulling_away
from tests.conftest import env_unmeasured

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def events_csv(tmp_path):
    return write_tidy([hard_braking(), pulling_away()], tmp_path / "events.csv")


def one_error_line(capsys, prog: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{prog}: error:"), err
    return err[0]


# -- the helper ---------------------------------------------------------------------------------
def test_check_outputs_sees_through_links_and_hard_links(tmp_path):
    data = tmp_path / "data.bin"
    data.write_bytes(b"x")
    hard = tmp_path / "hard.bin"
    os.link(data, hard)
    via_dir = tmp_path / "alias"
    via_dir.symlink_to(tmp_path)
    for out in (hard, via_dir / "data.bin", tmp_path / "." / "data.bin"):
        with pytest.raises(OutputPathError, match="same file as --in"):
            check_outputs({"--out": out}, inputs={"--in": [data]})
    check_outputs({"--out": tmp_path / "new" / "deeper" / "x.json"}, folders={"--dir": tmp_path / "figs"},
                  inputs={"--in": data})  # missing folders are fine: created when written
    assert not (tmp_path / "new").exists() and not (tmp_path / "figs").exists()  # nothing created
    with pytest.raises(OutputPathError, match="--dir: .*is not a folder"):
        check_outputs(folders={"--dir": data})


# -- cf-export ----------------------------------------------------------------------------------
@pytest.fixture()
def checkpoint(tmp_path):
    import torch

    from train.rl.networks import Actor

    torch.manual_seed(0)
    path = tmp_path / "run" / "best.pt"
    path.parent.mkdir()
    torch.save({"actor": Actor().state_dict(), "critic": {}, "episode": 1}, path)
    return path


@pytest.mark.parametrize("option", ["--out", "--model-card"])
def test_cf_export_never_writes_over_its_checkpoint(checkpoint, capsys, option):
    from train.export.cli import main

    before = checkpoint.read_bytes()
    argv = ["--checkpoint", str(checkpoint), "--no-eval", "--out", str(checkpoint.with_name("m.onnx"))]
    argv += [option, str(checkpoint)]
    assert main(argv) == 2
    assert "same file as --checkpoint" in one_error_line(capsys, "cf-export")
    assert checkpoint.read_bytes() == before
    assert sorted(p.name for p in checkpoint.parent.iterdir()) == ["best.pt"]


@pytest.mark.parametrize("argv, needle", [
    (["--random-states", "-1"], "--random-states -1: must be >= 0"),
    (["--parity-tol", "nan"], "--parity-tol nan: must be a positive number"),
    (["--opset", "99"], "--opset 99: must be within 17.."),
    (["--split", "/nonexistent/split.json"], "--split /nonexistent/split.json: no such file"),
    (["--c-out", "CKPT"], "--c-out (cf_controller.h): "),
])
def test_cf_export_bad_options_before_the_work(checkpoint, capsys, argv, needle):
    from train.export.cli import main

    argv = [str(checkpoint) if a == "CKPT" else a for a in argv]
    assert main(["--checkpoint", str(checkpoint), "--no-eval", "--out", str(checkpoint.with_name("m.onnx")),
                 *argv]) == 2
    assert needle in one_error_line(capsys, "cf-export")
    assert not checkpoint.with_name("m.onnx").exists()


# -- cf-eval, cf-calibrate, cf-data, cf-bench -------------------------------------------------------
def test_cf_eval_never_writes_over_its_events(events_csv, tmp_path, capsys):
    from train.evaluation.cli import main

    before = events_csv.read_bytes()
    for argv in (["--json", str(events_csv)], ["--json", str(tmp_path / "e.json"), "--report", str(events_csv)],
                 ["--json", str(tmp_path / "e.json"), "--figures", str(events_csv)]):
        assert main(["--events", str(events_csv), "--controllers", "idm", "--no-progress", *argv]) == 2
        line = one_error_line(capsys, "cf-eval")
        assert "--events" in line or "not a folder" in line
    assert events_csv.read_bytes() == before and not (tmp_path / "e.json").exists()


def test_cf_calibrate_never_writes_over_its_events(events_csv, capsys):
    from train.calibration.cli import main

    before = events_csv.read_bytes()
    assert main(["--events", str(events_csv), "--write-config", str(events_csv)]) == 2
    assert "same file as --events" in one_error_line(capsys, "cf-calibrate")
    assert events_csv.read_bytes() == before


def test_cf_data_outputs_checked_with_the_shared_helper(events_csv, tmp_path, capsys):
    from runtime.data.cli import main

    link = tmp_path / "link.csv"
    link.symlink_to(tmp_path / "elsewhere.csv")
    assert main(["convert", str(events_csv), "--out", str(link)]) == 2
    assert "symbolic link" in one_error_line(capsys, "cf-data convert")
    assert not (tmp_path / "elsewhere.csv").exists()
    assert main(["split", "--events", str(events_csv), "--out", str(events_csv)]) == 2
    assert "same file as --events" in one_error_line(capsys, "cf-data split")


def test_cf_bench_checks_its_json_before_benchmarking(tmp_path, capsys):
    from runtime.controllers.onnx_policy import default_model_path
    from train.bench.cli import main

    model = tmp_path / "m.onnx"
    model.write_bytes(default_model_path().read_bytes())
    assert main(["inference", "--model", str(model), "--json", str(model), "--calls", "100"]) == 2
    assert "same file as --model" in one_error_line(capsys, "cf-bench inference")
    assert model.read_bytes() == default_model_path().read_bytes()


# -- a full disk and a stop signal, in a real process -------------------------------------------------
LIMITED = textwrap.dedent("""
    import importlib, resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # past the limit a write fails (EFBIG), as on a full disk
    limit = int(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    module, func = sys.argv[2].split(":")
    sys.exit(getattr(importlib.import_module(module), func)(sys.argv[3:]))
""")


def test_cf_eval_figures_that_do_not_fit_are_one_line(events_csv, tmp_path):
    figs = tmp_path / "figs"
    proc = subprocess.run([sys.executable, "-c", LIMITED, str(8 * 1024), "train.evaluation.cli:main", "--events",
                           str(events_csv), "--controllers", "idm", "--no-progress", "--json", str(tmp_path / "e.json"),
                           "--figures", str(figs)], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env=env_unmeasured())
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1, proc.stderr
    assert err[0].startswith("cf-eval: error:") and "File too large" in err[0] and str(figs) in err[0]
    assert not [p for p in figs.iterdir() if p.name.endswith(".tmp")]  # no half-written figure left


def test_sigterm_ends_cf_eval_like_ctrl_c(events_csv, tmp_path, wait_for_stop_handlers):
    out = tmp_path / "e.json"
    many = write_tidy([hard_braking(), pulling_away()] * 40, tmp_path / "many.csv")
    proc = subprocess.Popen([sys.executable, "-m", "train.evaluation.cli", "--events", str(many), "--controllers", "mpc",
                             "--no-progress", "--json", str(out)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for_stop_handlers(proc.pid)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted (SIGTERM)" in lines[0] and not out.exists()
    assert "Traceback" not in err
