"""The CAN benchmarks still run (their figures are in docs/can.md; they are not timed here)."""

from __future__ import annotations

import json

from train.bench import can_attacks as bench_can_attacks
from train.bench import soak as bench_soak


def test_soak_benchmark_reports_missed_steps_and_memory(tmp_path, capsys):
    out = tmp_path / "soak.json"
    rc = bench_soak.main(["--steps", "1500", "--warmup", "500", "--sample-every", "500", "--controller", "idm",
                          "--no-progress", "--json", str(out)])
    r = json.loads(out.read_text())
    assert rc == 0 and r["steps"] == 1500 and r["not_fresh_steps"] == 0 and r["commands_not_accepted"] == 0
    assert [n for n, _ in r["rss_samples"]] == [500, 1000, 1500] and r["rss_growth_after_warmup_bytes"] is not None
    assert "missed steps: 0" in capsys.readouterr().out
    assert bench_soak.main(["--steps", "10", "--warmup", "20"]) == 2


def test_attack_benchmark_finds_every_attack_handled(capsys):
    assert bench_can_attacks.main(["--only", "queued_frame", "replay", "impossible_loss"]) == 0
    out = capsys.readouterr().out
    assert out.count("safe") == 3 and "UNSAFE" not in out


def test_the_piggyback_attack_is_a_fault_at_once_and_gets_nothing_past_authentication(tmp_path, capsys):
    """Forged copies (counter one ahead, 200 m gap) of every sensor frame, the real sender still
    transmitting: without a key the first attacked period is already a fault; with one no
    forged frame is accepted and the real ones keep coming."""
    out = tmp_path / "attacks.json"
    rc = bench_can_attacks.main(["--only", "piggyback", "piggyback_authenticated", "future_stamp",
                                 "--json", str(out)])
    r = json.loads(out.read_text())
    assert rc == 0 and "UNSAFE" not in capsys.readouterr().out
    plain, secured = r["piggyback"], r["piggyback_authenticated"]
    assert plain["forged_frames"] > 0 and plain["forged_accepted"] == 0 and plain["first_fault_period"] == 0
    assert "two_senders" in plain["faults"]
    assert secured["forged_frames"] > 0 and secured["forged_accepted"] == 0
    assert secured["real_fresh_periods"] >= secured["periods"] - 10  # a loaded machine may age a few
    assert r["future_stamp"]["reading"] == [False, "future_stamp"]
