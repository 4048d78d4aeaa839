"""cf-calibrate: reward constants and the human baseline, on the shared data and on synthetic events."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.data.events import EventSet, write_tidy
from runtime.scoring.reward import RewardConfig
from train.calibration.cli import calibrate, fit_headway_lognorm, main, ttc_percentile_s


def synthetic_events(n: int, seed: int, mu: float = 0.3, sigma: float = 0.25) -> list[np.ndarray]:
    """Events whose headways are lognormal(mu, sigma) by construction (constant speed per event)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        steps = 30
        v = rng.uniform(8.0, 25.0)
        headway = np.exp(rng.normal(mu, sigma, steps))
        follower = np.full(steps, v)
        leader = follower + rng.normal(0.0, 1.0, steps)
        leader = np.maximum(leader, 0.0)
        out.append(np.column_stack([headway * v, follower, leader - follower, leader]))
    return out


def test_fit_recovers_a_known_lognormal(tmp_path):
    path = write_tidy(synthetic_events(200, seed=1), tmp_path / "syn.parquet")
    from runtime.data.events import load_events

    events = load_events([path])
    mu, sigma, n = fit_headway_lognorm(events)
    assert n == 200 * 30
    assert mu == pytest.approx(0.3, abs=0.01) and sigma == pytest.approx(0.25, abs=0.01)
    # the MLE with floc = 0 is the mean and (population) std of log headway
    h = np.concatenate([e.spacing_m / e.follower_speed_mps for e in events])
    assert mu == pytest.approx(np.log(h).mean(), rel=1e-6) and sigma == pytest.approx(np.log(h).std(), rel=1e-4)


def test_ttc_percentile_by_hand():
    from runtime.data.events import Event

    # closing at 1 m/s from spacing 1..10 m (TTC 1..10 s), plus opening steps that have no TTC
    s = np.arange(1.0, 11.0)
    closing = np.column_stack([s, np.full(10, 11.0), np.full(10, -1.0), np.full(10, 10.0)])
    opening = np.column_stack([s, np.full(10, 10.0), np.full(10, 1.0), np.full(10, 11.0)])
    p10, n = ttc_percentile_s(EventSet([Event(closing, "x", 0), Event(opening, "x", 1)]))
    assert n == 10 and p10 == pytest.approx(np.percentile(np.arange(1.0, 11.0), 10)) == pytest.approx(1.9)


def test_cli_on_synthetic_events_writes_json_and_config(tmp_path, capsys):
    path = write_tidy(synthetic_events(40, seed=2), tmp_path / "syn.csv")
    out, cfg = tmp_path / "out" / "cal.json", tmp_path / "reward.json"
    assert main(["--events", str(path), "--json", str(out), "--write-config", str(cfg)]) == 0
    printed = capsys.readouterr().out
    assert "TTC 10th percentile" in printed and "0.4226" in printed and "wrote" in printed
    body = json.loads(out.read_text())
    for key in ("ttc_p10_s", "headway_lognorm_mu", "headway_lognorm_sigma", "events", "steps", "human"):
        assert key in body
    for key in ("min_ttc_below_5s_share", "headway_1_2s_share", "jerk_abs_p99_mps3", "collisions"):
        assert key in body["human"]
    assert body["events"] == 40 and body["steps"] == 1200
    reward = RewardConfig.from_json(cfg)
    assert reward.ttc_threshold_s == body["ttc_p10_s"]
    assert (reward.headway_mu, reward.headway_sigma) == (body["headway_lognorm_mu"], body["headway_lognorm_sigma"])
    assert reward.jerk_base_m2ps6 == 3600.0 and reward.w_ttc == 1.0
    assert not list(tmp_path.rglob(".*.tmp"))


def test_cli_errors_name_the_file_and_exit_2(tmp_path, capsys):
    assert main(["--events", str(tmp_path / "missing.npy")]) == 2
    err = capsys.readouterr().err
    assert "missing.npy" in err and err.count("\n") == 1
    bad = tmp_path / "bad.csv"
    bad.write_text("event_id,step\n0,0\n")
    assert main(["--events", str(bad)]) == 2
    assert "bad.csv" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--subset", "everything"])
    assert exc.value.code == 2


@pytest.mark.ngsim
def test_reproduces_sources_md_on_the_shared_data(ngsim_events):
    r = calibrate(ngsim_events)
    assert r["events"] == 557 and r["steps"] == 134072 and r["duplicates_removed"] == 47
    assert r["ttc_p10_s"] == pytest.approx(7.1, abs=0.3)  # paper: 7 s
    assert r["headway_lognorm_mu"] == pytest.approx(0.40, abs=0.03)  # paper: 0.4226
    assert r["headway_lognorm_sigma"] == pytest.approx(0.43, abs=0.03)  # paper: 0.4365
    assert r["human"]["min_ttc_below_5s_share"] == pytest.approx(0.35, abs=0.01)
    assert r["human"]["collisions"] == 0
    json.dumps(r, allow_nan=False)  # everything in it is valid JSON


@pytest.mark.ngsim
def test_cli_on_the_shared_data(ngsim_files, tmp_path, capsys):
    out = tmp_path / "cal.json"
    assert main(["--events", *map(str, ngsim_files), "--json", str(out)]) == 0
    body = json.loads(out.read_text())
    assert body["events"] == 557 and math.isclose(body["ttc_p10_s"], 7.11, abs_tol=0.01)
    assert main(["--events", *map(str, ngsim_files), "--subset", "train", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["events"] == 334  # the shipped 60/15/25 split


def test_write_config_with_negative_spacing_is_one_line_and_writes_nothing(tmp_path, capsys):
    # a follower 2 m/s faster than its leader, the spacing below 0 for the second half (TTC 0 there):
    # the TTC 10th percentile is 0 s, which no reward config accepts
    t = np.arange(200)
    follower, leader = np.full(200, 12.0), np.full(200, 10.0)
    spacing = np.where(t < 100, 5.0, -1.0)
    path = write_tidy([np.column_stack([spacing, follower, leader - follower, leader])], tmp_path / "neg.csv")
    out, cfg = tmp_path / "cal.json", tmp_path / "reward.json"
    assert main(["--events", str(path), "--json", str(out), "--write-config", str(cfg)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "\n" not in err and err.startswith("cf-calibrate: error: --write-config") and "spacing" in err
    assert "nothing written" in err and captured.out == ""  # checked before the table is printed
    assert not out.exists() and not cfg.exists()
