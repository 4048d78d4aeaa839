"""cf-export: a tiny checkpoint made here -> float32 ONNX; check_model, contract, metadata, parity in three
engines, card, re-export from a model file."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from runtime.common.atomic import sha256_file
from runtime.controllers.onnx_policy import OnnxPolicy
from runtime.data import load_events
from runtime.data.events import write_tidy
from runtime.data.split import make_split
from train.export import cli as export
from train.export import graph, parity, provenance
from train.export.weights import ActorWeights
from train.rl.config import dumps, preset
from train.rl.networks import Actor

torch.set_num_threads(1)

GAIN = 1.0
"""Output-layer gain of the random test actors (1: torch's default initialisation)."""


def make_checkpoint(path: Path, seed: int = 0, scaled: bool = True, weight_gain: float = 1.0) -> Actor:
    """A random actor (torch default initialisation), with non-trivial input scaling; every
    weight and bias times ``weight_gain`` (large pre-activations, large float32 rounding)."""
    torch.manual_seed(seed)
    actor = Actor(obs_offset=[15.0, 9.0, 0.0] if scaled else None, obs_scale=[10.0, 5.0, 1.0] if scaled else None)
    with torch.no_grad():
        actor.body[2].weight.mul_(GAIN)
        for layer in (actor.body[0], actor.body[2]):
            layer.weight.mul_(weight_gain)
            layer.bias.mul_(weight_gain)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"actor": actor.state_dict(), "critic": {}, "episode": 3}, path)
    return actor.eval()


def synthetic_events(n: int = 12, steps: int = 120, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    events = []
    for _ in range(n):
        leader = np.clip(10 + np.cumsum(rng.normal(0, 0.05, steps)), 0, None)
        follower = np.clip(leader + rng.normal(0, 0.3), 0, None) * np.ones(steps)
        spacing = 20 + np.concatenate([[0.0], np.cumsum((leader - follower)[:-1] * 0.1)])
        events.append(np.stack([spacing, follower, leader - follower, leader], axis=1))
    return events


@pytest.fixture
def run_dir(tmp_path) -> Path:
    """A run folder as cf-train writes it: config.json (the config's fields), metrics.csv
    (``best`` = 1 where the best model was replaced), timing.csv, best.pt."""
    run = tmp_path / "runs" / "tiny"
    make_checkpoint(run / "best.pt")
    (run / "config.json").write_text(dumps(preset("fast", seed=7)))
    events_file = write_tidy(synthetic_events(), tmp_path / "events.csv")
    (run / "run.json").write_text(json.dumps({"preset": "fast", "event_files": [str(events_file)],
                                              "argv": ["--preset", "fast", "--out", "runs/tiny", "--seed", "7"]}))
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["episode", "eval", "test_mean_step_reward", "test_collisions", "best"])
        w.writeheader()
        w.writerow({"episode": 1, "eval": 1, "test_mean_step_reward": 0.2, "test_collisions": 3, "best": 1})
        w.writerow({"episode": 1, "eval": 2, "test_mean_step_reward": 0.5, "test_collisions": 0, "best": 1})
        w.writerow({"episode": 2, "eval": 1, "test_mean_step_reward": 0.4, "test_collisions": 0, "best": 0})
    with open(run / "timing.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["episode", "eval", "train_wall_s"])
        w.writeheader()
        w.writerow({"episode": 1, "eval": 1, "train_wall_s": 10.0})
        w.writerow({"episode": 2, "eval": 1, "train_wall_s": 21.5})
    return run


def test_export_contract_metadata_and_card(tmp_path, run_dir):
    events_file = tmp_path / "events.csv"
    events = load_events([events_file])
    split = make_split(events.hashes, seed=3)
    split.save(run_dir / "split.json")
    out, card = tmp_path / "m.onnx", tmp_path / "CARD.md"
    rc = export.main(["--checkpoint", str(run_dir / "best.pt"), "--out", str(out), "--model-card", str(card),
                      "--events", str(events_file), "--random-states", "20000"])
    assert rc == 0

    model = onnx.load(str(out))
    onnx.checker.check_model(model, full_check=True)
    assert model.opset_import[0].version >= 17
    (inp,), (outp,) = model.graph.input, model.graph.output
    assert inp.name == "state" and outp.name == "accel_mps2"
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT == outp.type.tensor_type.elem_type
    in_dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    out_dims = [d.dim_param or d.dim_value for d in outp.type.tensor_type.shape.dim]
    assert in_dims == ["N", 3] and out_dims == ["N", 1]
    ops = [n.op_type for n in model.graph.node]
    # scaling and bound in the graph, float32 throughout: no Cast, no double tensor or value anywhere
    assert ops == ["Sub", "Div", "Gemm", "Relu", "Gemm", "Tanh", "Mul", "Clip"]
    assert graph.non_float32_parts(model) == []
    assert {t.data_type for t in model.graph.initializer} == {onnx.TensorProto.FLOAT}

    p = OnnxPolicy(out)
    md = p.metadata
    assert md["training_preset"] == "fast" and md["training_seed"] == "7"
    assert md["train_command"] == "cf-train --preset fast --out runs/tiny --seed 7"  # from run.json's argv
    assert p.metadata_json("trainer_test_metrics") == {"mean_step_reward": 0.5, "collisions": 0}
    assert md["split_sha256"] == split.sha256
    assert json.loads(md["data_sha256"]) == {"events.csv": sha256_file(events_file)}
    assert md["project_version"] == "0.1.0" and md["dt_s"] == "0.1"
    assert json.loads(md["reward"])["ttc_threshold_s"] == 7.0
    assert float(md["train_wall_time_s"]) == 21.5
    assert float(md["parity_max_abs_diff_mps2"]) <= 2e-5 and "float64" in md["parity_reference"]
    assert set(json.loads(md["parity_engines"])) == {"onnxruntime", "reference", "tract"}
    assert md["onnx_precision"] == "float32"
    assert float(md["parity_vs_torch_float32_max_abs_diff_mps2"]) >= 0.0
    tm, hm = json.loads(md["test_metrics"]), json.loads(md["human_test_metrics"])
    assert tm["events"] == len(split.test) == hm["events"]
    assert "closed-loop" in md["test_metrics_source"]

    # dynamic batch: any N, output within the bound, saturating for this large output layer
    for n in (1, 7, 1000):
        a = p.act(np.random.default_rng(n).uniform([0, 0, -40], [200, 40, 40], (n, 3)).astype(np.float32))
        assert a.shape == (n,) and np.abs(a).max() <= 3.0
    text = card.read_text()
    assert "| min_ttc_below_5s_share |" in text and "human drivers" in text and md["split_sha256"] in text
    assert "cf-export --checkpoint" in text


def _exported(tmp_path: Path, seed: int, weight_gain: float = 1.0) -> tuple[Actor, OnnxPolicy]:
    ckpt = tmp_path / f"best-{seed}-{weight_gain}.pt"
    actor = make_checkpoint(ckpt, seed=seed, weight_gain=weight_gain)
    out = tmp_path / f"p-{seed}-{weight_gain}.onnx"
    assert export.main(["--checkpoint", str(ckpt), "--out", str(out), "--no-eval", "--random-states", "1000"]) == 0
    return actor, OnnxPolicy(out)


def test_parity_three_engines_on_shared_events_and_random_states(ngsim_events):
    """The shipped float32 model in onnxruntime, onnx's reference evaluator and tract: each within
    2e-5 m/s^2 of the float64 torch actor (rebuilt from the model's initializers) on every state of
    the shared events + 100,000 random states."""
    from runtime.controllers.onnx_policy import default_model_path

    model = onnx.load(str(default_model_path()))
    assert graph.non_float32_parts(model) == []
    states = parity.parity_states(ngsim_events)
    assert len(states) == ngsim_events.total_steps + 100_000
    random = states[ngsim_events.total_steps:]
    assert (random[:, 0] == 0).any() and (random[:, 1] == 0).any() and random[:, 0].max() > 190
    assert random[:, 2].min() < -35 and random[:, 2].max() > 35
    ref64 = parity.torch_reference(ActorWeights.from_onnx(model).to_actor(), states)
    diffs = parity.engine_parity(default_model_path(), ref64, states)
    assert set(diffs) == set(parity.ENGINES), "tract comes with the test extra"
    for engine, diff in diffs.items():
        assert diff <= parity.PARITY_TOL_MPS2, (engine, diff)
        assert diff > 0  # float32 arithmetic: not bit-equal to the float64 reference (a real comparison)
    # the interior is exercised, not only the saturated +-3
    assert (np.abs(ref64) < 2.5).mean() > 0.1


def test_float32_rounding_beyond_the_bound_is_refused(tmp_path, capsys):
    """Every weight x10: pre-activations in the hundreds, where float32 evaluation drifts more than 2e-5
    from the exact value; the export says so (naming the engines) and writes nothing."""
    ckpt = tmp_path / "big.pt"
    actor = make_checkpoint(ckpt, seed=5, weight_gain=10.0)
    states = parity.random_states(100_000, seed=5)
    with torch.no_grad():
        f32 = actor(torch.from_numpy(states)).numpy().ravel()
    assert parity.max_abs_diff(f32, parity.torch_reference(actor, states)) > parity.PARITY_TOL_MPS2
    out = tmp_path / "m.onnx"
    assert export.main(["--checkpoint", str(ckpt), "--out", str(out), "--no-eval"]) == 2
    err = capsys.readouterr().err
    assert "parity above --parity-tol" in err and "onnxruntime" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_reexport_from_onnx_keeps_weights_and_provenance(tmp_path):
    """--from-onnx: the weights are the old model's initializers (exact, also from a float64-inside graph)
    and its provenance is carried over; the old model's sha256 is recorded."""
    ckpt = tmp_path / "best.pt"
    make_checkpoint(ckpt, seed=4)
    first = tmp_path / "first.onnx"
    assert export.main(["--checkpoint", str(ckpt), "--out", str(first), "--no-eval", "--random-states", "1000",
                        "--train-command", "cf-train --preset fast --seed 4"]) == 0
    widened = onnx.load(str(first))  # the same weights stored as float64, as the old exporter did
    for t in widened.graph.initializer:
        t.CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(t).astype(np.float64), t.name))
    old = tmp_path / "old.onnx"
    onnx.save(widened, str(old))
    again = tmp_path / "again.onnx"
    assert export.main(["--from-onnx", str(old), "--out", str(again), "--no-eval", "--random-states", "1000"]) == 0
    assert again.read_bytes() != first.read_bytes()
    a, b = ActorWeights.from_onnx(onnx.load(str(first))), ActorWeights.from_onnx(onnx.load(str(again)))
    for name, value in a.arrays().items():
        assert np.array_equal(value, b.arrays()[name]), name
    md_first, md = OnnxPolicy(first).metadata, OnnxPolicy(again).metadata
    for key in ("checkpoint_sha256", "train_command", "best_episode"):
        assert md[key] == md_first[key], key
    assert md["reexported_from_sha256"] == sha256_file(old)
    x = parity.random_states(1000)
    assert np.array_equal(OnnxPolicy(first).act(x), OnnxPolicy(again).act(x))


def test_from_onnx_of_a_file_that_is_no_actor_exits_2(tmp_path, capsys):
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"junk")
    assert export.main(["--from-onnx", str(bad), "--out", str(tmp_path / "m.onnx"), "--no-eval"]) == 2
    err = capsys.readouterr().err
    assert "--from-onnx" in err and "x.onnx" in err and len(err.strip().splitlines()) == 1


def test_unscaled_actor_and_reproducible_bytes(tmp_path):
    ckpt = tmp_path / "best.pt"
    make_checkpoint(ckpt, seed=2, scaled=False)
    a, b = tmp_path / "a.onnx", tmp_path / "b.onnx"
    for out in (a, b):
        assert export.main(["--checkpoint", str(ckpt), "--out", str(out), "--no-eval", "--random-states", "1000"]) == 0
    assert a.read_bytes() == b.read_bytes()  # no timestamps: the same checkpoint gives the same model


def test_bare_state_dict_checkpoint(tmp_path):
    torch.manual_seed(0)
    actor = Actor(hidden=8).eval()  # the hidden width is read from the weights
    torch.save(actor.state_dict(), tmp_path / "bare.pt")
    assert export.main(["--checkpoint", str(tmp_path / "bare.pt"), "--out", str(tmp_path / "m.onnx"), "--no-eval",
                        "--random-states", "1000"]) == 0
    with torch.no_grad():
        ref = float(actor(torch.tensor([[10.0, 5.0, 0.0]])))
    assert OnnxPolicy(tmp_path / "m.onnx").act_one(10.0, 5.0, 0.0) == pytest.approx(ref, abs=1e-6)


@pytest.mark.parametrize("content, match", [
    (b"not a checkpoint", "not a torch checkpoint"),
    (None, "checkpoint not found"),
])
def test_bad_checkpoint_exits_2(tmp_path, capsys, content, match):
    ckpt = tmp_path / "bad.pt"
    if content is not None:
        ckpt.write_bytes(content)
    assert export.main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "m.onnx"), "--no-eval"]) == 2
    err = capsys.readouterr().err
    assert match in err and "bad.pt" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m.onnx").exists()


def test_checkpoint_without_actor_exits_2(tmp_path, capsys):
    torch.save({"critic": {"w": torch.zeros(1)}}, tmp_path / "c.pt")
    assert export.main(["--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "m.onnx"), "--no-eval"]) == 2
    assert "no actor state_dict" in capsys.readouterr().err


def test_metrics_json_is_recorded(tmp_path):
    ckpt = tmp_path / "best.pt"
    make_checkpoint(ckpt)
    mj = tmp_path / "metrics.json"
    mj.write_text(json.dumps({"model": {"collisions": 0, "mean_step_reward": 0.61}, "human": {"collisions": 0}}))
    assert export.main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "m.onnx"), "--metrics-json", str(mj),
                        "--random-states", "1000"]) == 0
    p = OnnxPolicy(tmp_path / "m.onnx")
    assert p.metadata_json("test_metrics") == {"collisions": 0, "mean_step_reward": 0.61}
    assert p.metadata_json("human_test_metrics") == {"collisions": 0}


def test_infer_preset_from_saved_config():
    from train.rl.config import to_dict

    assert provenance.infer_preset(json.loads(dumps(preset("paper", seed=3, episodes=5)))) == ("paper", {})
    assert provenance.infer_preset(to_dict(preset("fast"))) == ("fast", {})
    name, diff = provenance.infer_preset(json.loads(dumps(preset("fast", actor_lr=0.5))))
    assert name == "fast" and diff == {"actor_lr": 0.5}


def test_run_folder_without_run_json(tmp_path, run_dir):
    """Older run folders: the preset is inferred from config.json and the command rebuilt."""
    (run_dir / "run.json").unlink()
    prov = provenance.run_provenance(run_dir, {"episode": 2, "eval": 1})
    assert prov["training_preset"] == "fast" and prov["training_seed"] == 7
    assert prov["train_command"] == f"cf-train --preset fast --out {run_dir} --seed 7"
    assert prov["train_wall_time_s"] == 21.5 and "data_sha256" not in prov
    assert provenance.run_provenance(tmp_path / "nowhere") == {}


def test_failed_parity_keeps_the_previous_model(tmp_path, capsys):
    ckpt = tmp_path / "best.pt"
    make_checkpoint(ckpt)
    out = tmp_path / "m.onnx"
    assert export.main(["--checkpoint", str(ckpt), "--out", str(out), "--no-eval", "--random-states", "1000"]) == 0
    before = out.read_bytes()
    make_checkpoint(ckpt, seed=5)  # a different model that must not replace it
    assert export.main(["--checkpoint", str(ckpt), "--out", str(out), "--no-eval", "--random-states", "1000",
                        "--parity-tol", "1e-12"]) == 2
    assert "parity" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.pt", "m.onnx"]  # no candidate left behind


def test_real_training_run_exports_with_matching_metrics(tmp_path):
    """cf-train (1 episode on synthetic events) -> cf-export: the run folder is read as the
    trainer writes it, and the exported model's closed-loop test metrics equal the trainer's."""
    from train.rl import cli

    events = write_tidy(synthetic_events(), tmp_path / "events.csv")
    run = tmp_path / "run"
    assert cli.main(["--preset", "fast", "--out", str(run), "--events", str(events), "--episodes", "1",
                     "--no-progress"]) == 0
    out = tmp_path / "m.onnx"
    assert export.main(["--checkpoint", str(run / "best.pt"), "--out", str(out), "--events", str(events),
                        "--random-states", "10000"]) == 0
    p = OnnxPolicy(out)
    md = p.metadata
    assert md["training_preset"] == "fast" and md["training_seed"] == "1"
    assert md["train_command"].startswith("cf-train --preset fast --out ")
    assert json.loads(md["data_sha256"]) == {"events.csv": sha256_file(events)}
    assert md["split_sha256"] == json.loads((run / "split.json").read_text())["split_sha256"]
    ours, trainer = p.metadata_json("test_metrics"), p.metadata_json("trainer_test_metrics")
    for key in ("collisions", "min_ttc_below_5s_share", "mean_step_reward", "headway_1_2s_share"):
        assert ours[key] == pytest.approx(trainer[key], abs=1e-4), key


def test_a_model_refused_on_load_is_named_by_its_output_and_checkpoint(tmp_path, capsys, monkeypatch):
    """The checks run on a temporary candidate beside --out; an error names --out and the checkpoint."""
    import runtime.control_period as control_period

    ckpt = tmp_path / "best.pt"
    make_checkpoint(ckpt, seed=4)
    monkeypatch.setattr(control_period, "DT_MAX_S", 0.01)  # the exported dt_s (0.1 s) is now out of range
    out = tmp_path / "m.onnx"
    assert export.main(["--checkpoint", str(ckpt), "--out", str(out), "--no-eval", "--random-states", "1000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--out {out} (exported from {ckpt})" in err[0] and ".tmp" not in err[0]
    assert not out.exists()
