"""`cf-bench c` reports its figures (the C step against onnxruntime, the Cortex-M4F build's sizes)."""

from __future__ import annotations

from tests.conftest import IN_CI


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
