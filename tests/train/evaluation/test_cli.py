"""cf-eval end to end on a few shared events: the JSON's exact keys, figures, report, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.data.events import write_tidy
from runtime.scoring.metrics import score
from runtime.simulation import Trajectories
from train.evaluation import cli as eval_cli
from train.evaluation.evaluate import evaluate
from train.evaluation.report import comparison_lines

EXPECTED_KEYS = {"events", "steps", "collisions", "min_ttc_below_5s_share", "headway_1_2s_share", "headway_p1_s",
                 "headway_median_s",
                 "headway_p99_s", "jerk_abs_p99_mps3", "mean_step_reward", "mean_speed_ratio", "spacing_rmse_m",
                 "envelope_intervention_share"}
ALL = "ddpg,idm,idm-calibrated,acc,mpc,human"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def few_events_file(ngsim_events, tmp_path_factory):
    path = tmp_path_factory.mktemp("events") / "few.csv"
    write_tidy([ngsim_events[i] for i in (0, 7, 50, 300, 450, 556)], path)
    return path


def test_end_to_end_writes_json_figures_and_report(few_events_file, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    rows = ["episode,eval,train_mean_step_reward,test_mean_step_reward,explore_mean_step_reward"]
    rows += [f"{e},1,{0.3 + 0.05 * e},{0.28 + 0.05 * e},{0.2 + 0.04 * e}" for e in range(1, 7)]
    (run_dir / "metrics.csv").write_text("\n".join(rows) + "\n")
    out, figs, report = tmp_path / "eval.json", tmp_path / "figs", tmp_path / "report" / "report.md"
    rc = eval_cli.main(["--events", str(few_events_file), "--controllers", ALL, "--json", str(out), "--figures",
                       str(figs), "--report", str(report), "--run-dir", str(run_dir), "--no-progress"])
    assert rc == 0
    body = json.loads(out.read_text())
    assert set(body) == {"events", "envelope", "plant", "controllers"} and body["events"] == 6
    assert body["envelope"]["enabled"] is True and body["envelope"]["response_time_s"] == 0.25
    assert list(body["controllers"]) == ALL.split(",")
    for name, m in body["controllers"].items():
        assert set(m) == EXPECTED_KEYS, name
        assert m["events"] == 6
    human = body["controllers"]["human"]
    assert human["spacing_rmse_m"] == 0.0 and human["collisions"] == 0
    assert human["envelope_intervention_share"] is None and 0.0 <= body["controllers"]["ddpg"][
        "envelope_intervention_share"] <= 0.005
    assert body["controllers"]["mpc"]["spacing_rmse_m"] > 0
    for name in ("min_ttc_cdf", "headway_hist", "jerk_hist", "example_events", "reward_curve"):
        assert (figs / f"{name}.png").read_bytes()[:8] == PNG_MAGIC, name
    text = report.read_text()
    assert "| mpc | 6 |" in text and "| human | 6 |" in text
    assert "8 %" in text and "35 %" in text and "0.64" in text  # the paper beside ours
    assert "beats (or ties) every classical controller on:" in text and "It does not on:" in text
    assert "MPC solve time" in text
    assert "../figs/min_ttc_cdf.png" in text  # figures linked relative to the report
    assert "wrote" in capsys.readouterr().out


def test_metrics_are_the_metric_module_s_on_the_same_rollout(few_events_file, tmp_path):
    from runtime.data import load_events

    events = load_events([few_events_file])
    ev = evaluate(events, ["acc", "human"], progress=False)
    human = Trajectories.human(list(events))
    assert ev.metrics["human"] == score(human, human) | {"envelope_intervention_share": None}
    np.testing.assert_array_equal(ev.trajectories["human"].spacing_m, human.spacing_m)
    assert ev.metrics["acc"]["steps"] > 0


def test_default_events_use_the_test_split(ngsim_files, tmp_path):
    out = tmp_path / "t.json"
    assert eval_cli.main(["--controllers", "acc,human", "--json", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["events"] == 139  # the shipped 60/15/25 split
    assert eval_cli.main(["--controllers", "human", "--split", "all", "--json", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["events"] == 557


def test_envelope_on_and_off(few_events_file, tmp_path):
    # on by default; off scores the controllers alone; on ordinary driving it barely acts
    on, off = tmp_path / "on.json", tmp_path / "off.json"
    base = ["--events", str(few_events_file), "--controllers", "ddpg,acc", "--no-progress"]
    assert eval_cli.main([*base, "--json", str(on)]) == 0
    assert eval_cli.main([*base, "--json", str(off), "--envelope", "off"]) == 0
    a, b = json.loads(on.read_text()), json.loads(off.read_text())
    assert a["envelope"]["enabled"] and not b["envelope"]["enabled"]
    for name in ("ddpg", "acc"):
        assert b["controllers"][name]["envelope_intervention_share"] is None
        assert a["controllers"][name]["envelope_intervention_share"] <= 0.005
        for key in ("min_ttc_below_5s_share", "headway_1_2s_share", "mean_step_reward"):
            assert abs(a["controllers"][name][key] - b["controllers"][name][key]) <= 0.005
        assert abs(a["controllers"][name]["jerk_abs_p99_mps3"] - b["controllers"][name]["jerk_abs_p99_mps3"]) <= 0.1


@pytest.mark.parametrize("case", ["missing_events", "bad_events", "bad_model", "unknown_controller",
                                  "model_without_ddpg", "bad_envelope", "bad_plant"])
def test_bad_input_is_one_line_and_exit_2(case, few_events_file, tmp_path, capsys):
    out = tmp_path / "x.json"
    args = ["--events", str(few_events_file), "--controllers", "acc,human", "--json", str(out), "--no-progress"]
    if case == "missing_events":
        args[1] = str(tmp_path / "nope.csv")
    elif case == "bad_events":
        bad = tmp_path / "bad.csv"
        bad.write_text("event_id,step,spacing_m\n0,0,1.0\n")
        args[1] = str(bad)
    elif case == "bad_model":
        model = tmp_path / "m.onnx"
        model.write_bytes(b"not an onnx model")
        args += ["--model", str(model)]
        args[3] = "ddpg,human"
    elif case == "unknown_controller":
        args[3] = "acc,pid"
    elif case == "model_without_ddpg":
        args += ["--model", str(few_events_file)]
    elif case == "bad_envelope":
        args += ["--envelope-brake", "9"]  # more than the leader's 8 m/s^2: RSS's argument fails
    elif case == "bad_plant":
        args += ["--sensor-delay-s", "0.15"]  # not a whole number of 0.1 s periods
    assert eval_cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cf-eval: error:") and "\n" not in err
    assert not out.exists()
    needle = {"missing_events": "nope.csv", "bad_events": "bad.csv", "bad_model": "m.onnx",
              "unknown_controller": "pid", "model_without_ddpg": "ddpg", "bad_envelope": "--envelope-brake",
              "bad_plant": "--sensor-delay-s"}[case]
    assert needle in err


def _m(**kw):
    base = {"collisions": 0, "min_ttc_below_5s_share": 0.1, "headway_1_2s_share": 0.9, "jerk_abs_p99_mps3": 3.0,
            "mean_step_reward": 0.6}
    return base | kw


def test_verdict_says_where_ddpg_wins_and_loses():
    lines = "\n".join(comparison_lines({"ddpg": _m(), "acc": _m(mean_step_reward=0.7, jerk_abs_p99_mps3=4.0),
                                                 "idm": _m(min_ttc_below_5s_share=0.3)}))
    assert "beats (or ties) every classical controller on: collisions, events with min TTC < 5 s, " \
           "steps with headway in 1-2 s, abs jerk p99 (m/s^3)." in lines
    assert "It does not on: mean step reward." in lines
    assert "No classical controller is at least as good as DDPG on every one" in lines
    assert "| acc | same (0 vs 0) |" in lines and "worse (0.600 vs 0.700)" in lines
    dominated = "\n".join(comparison_lines({"ddpg": _m(), "mpc": _m(mean_step_reward=0.65)}))
    assert "mpc is at least as good as DDPG on every one of these metrics" in dominated
    assert "not evaluated" in comparison_lines({"acc": _m()})[0]


def test_evaluation_is_deterministic(few_events_file):
    from runtime.data import load_events

    events = load_events([few_events_file])
    first = evaluate(events, ["mpc", "ddpg"], progress=False).as_json()
    assert evaluate(events, ["mpc", "ddpg"], progress=False).as_json() == first


def test_a_model_that_does_not_fit_is_refused(few_events_file, tmp_path, capsys):
    import onnx
    from onnx import TensorProto, helper

    # a valid ONNX file, but it takes 4 state columns instead of the runtime's 3
    graph = helper.make_graph([helper.make_node("ReduceSum", ["state"], ["accel_mps2"], keepdims=1, axes=[1])],
                              "wrong", [helper.make_tensor_value_info("state", TensorProto.FLOAT, ["N", 4])],
                              [helper.make_tensor_value_info("accel_mps2", TensorProto.FLOAT, ["N", 1])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 11)])
    path = tmp_path / "wrong.onnx"
    onnx.save(model, str(path))
    out = tmp_path / "x.json"
    rc = eval_cli.main(["--events", str(few_events_file), "--model", str(path), "--controllers", "ddpg,human",
                       "--json", str(out), "--no-progress"])
    assert rc == 2 and not out.exists()
    err = capsys.readouterr().err.strip()
    assert err.startswith("cf-eval: error: ddpg:") and "wrong.onnx" in err and "\n" not in err
