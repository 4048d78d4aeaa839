"""`cf-export`: the trained actor as an ONNX model the torch-free runtime can run.

    cf-export --checkpoint runs/NAME/best.pt --out runtime/assets/ddpg_default.onnx \\
              --model-card runtime/assets/MODEL_CARD.md

Only the actor is exported (``train.networks.Actor``, from the checkpoint's ``"actor"``
state_dict, loaded with ``weights_only=True``). The graph is built directly with
``onnx.helper`` from the weights rather than traced with ``torch.onnx.export``: the
actor is eight operators (Sub, Div, Gemm, Relu, Gemm, Tanh, Mul, Clip), building them by
hand names every tensor, keeps the graph free of exporter scaffolding (shape ops, casts,
which differ between the TorchScript and dynamo exporters of torch 2.x), needs no
onnxscript, and gives the same bytes for the same checkpoint (no timestamps), so the
shipped model's sha256 is reproducible.

The eight operators run in float64 between a Cast after the float32 input and a Cast
back to the float32 output, so the output is the network's exact value rounded once to
float32. Parity is measured, not assumed (``parity_diffs``), against the torch actor
evaluated in float64, and the export fails above ``PARITY_TOL_MPS2``; the difference to
the float32 torch actor, which is the float32 rounding of the reference itself (1.8e-5
m/s^2 for the shipped actor on far out-of-range states), is reported beside it.

The model contract (names, shapes, required metadata) is ``runtime.controllers.onnx_policy``'s; this
module writes it, ``runtime.controllers.onnx_policy.OnnxPolicy`` checks it.

Metadata (``metadata_props``, all strings; JSON where structured): the contract keys,
the reward constants and weights, the training preset, seed and config, the split's
sha256, the data files' sha256, the project version, the checkpoint's sha256, the
parity figure, and the test-split metrics, computed here closed loop by
``runtime.metrics.score`` on the ONNX model itself when the events are available (or
taken from ``--metrics-json`` / the run folder otherwise).
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from runtime import __version__
from runtime import constants as C
from runtime.atomic import atomic_path, write_bytes_atomic, write_text_atomic
from runtime.controllers.onnx_policy import (FORMAT_VERSION, INPUT_NAME, OUTPUT_NAME, OUTPUT_UNITS, STATE_COLUMNS,
                                             STATE_UNITS, OnnxPolicy)
from runtime.data.download import sha256_file
from runtime.reward import RewardConfig
from train.checkpoint import CheckpointError, load_actor, load_checkpoint

OPSET = 17
IR_VERSION = 8
"""IR 8 is the version of opset 17, readable by every onnxruntime since 1.11."""
PARITY_TOL_MPS2 = 1e-5
PARITY_RANDOM_STATES = 100_000
PARITY_SEED = 0


class ExportError(Exception):
    """Bad input to the exporter; the message names the file or option."""


# --- torch actor -> ONNX graph -------------------------------------------------------------
def build_model(actor, metadata: dict[str, str], opset: int = OPSET):
    """The actor as an ``onnx.ModelProto``: state [N,3] -> accel_mps2 [N,1] in [-3, 3]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if opset < 17:
        raise ExportError(f"--opset {opset}: must be >= 17")

    def const(name: str, value) -> onnx.TensorProto:
        # float64 constants: the weights are float32 values, so widening them is exact
        return numpy_helper.from_array(np.asarray(value, dtype=np.float64), name)

    sd = {k: v.detach().cpu().numpy() for k, v in actor.state_dict().items()}
    bound = float(actor.accel_bound_mps2)
    initializers = [
        const("obs_offset", sd["obs_offset"].reshape(1, 3)),
        const("obs_scale", sd["obs_scale"].reshape(1, 3)),
        const("hidden_weight", sd["body.0.weight"]),  # (H, 3), torch Linear layout: Gemm transB=1
        const("hidden_bias", sd["body.0.bias"]),
        const("out_weight", sd["body.2.weight"]),  # (1, H)
        const("out_bias", sd["body.2.bias"]),
        const("accel_bound_mps2", bound),
        const("accel_min_mps2", C.ACCEL_MIN_MPS2),
        const("accel_max_mps2", C.ACCEL_MAX_MPS2),
    ]
    nodes = [
        # The network is evaluated in float64 between a Cast in and a Cast out: the output is
        # then the network's exact value rounded once to float32 (within 0.5 ulp, 2.4e-7 m/s^2
        # at 3 m/s^2), whatever the weights and the state. A float32 graph accumulates one
        # rounding per operation, and on far out-of-range states (gap 200 m, 40 m/s closing)
        # with large pre-activations that exceeds the 1e-5 m/s^2 parity bound.
        helper.make_node("Cast", [INPUT_NAME], ["state_f64"], name="to_double", to=TensorProto.DOUBLE),
        # the same operations, in the same order, as Actor.forward
        helper.make_node("Sub", ["state_f64", "obs_offset"], ["state_centred"], name="scale_sub"),
        helper.make_node("Div", ["state_centred", "obs_scale"], ["state_scaled"], name="scale_div"),
        helper.make_node("Gemm", ["state_scaled", "hidden_weight", "hidden_bias"], ["hidden_pre"], name="hidden",
                         transB=1),
        helper.make_node("Relu", ["hidden_pre"], ["hidden_act"], name="hidden_relu"),
        helper.make_node("Gemm", ["hidden_act", "out_weight", "out_bias"], ["out_pre"], name="out", transB=1),
        helper.make_node("Tanh", ["out_pre"], ["out_tanh"], name="out_tanh"),
        helper.make_node("Mul", ["out_tanh", "accel_bound_mps2"], ["accel_raw"], name="out_scale"),
        # tanh * 3 is already in [-3, 3]; the Clip states the bound in the graph itself
        helper.make_node("Clip", ["accel_raw", "accel_min_mps2", "accel_max_mps2"], ["accel_f64"], name="bound"),
        helper.make_node("Cast", ["accel_f64"], [OUTPUT_NAME], name="to_float", to=TensorProto.FLOAT),
    ]
    graph = helper.make_graph(
        nodes, "cf_ddpg_actor",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", 3])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", 1])],
        initializer=initializers,
    )
    graph.input[0].doc_string = "rows (" + ", ".join(STATE_COLUMNS) + ") in " + ", ".join(STATE_UNITS)
    graph.output[0].doc_string = f"acceleration command in {OUTPUT_UNITS}, bounded to [{C.ACCEL_MIN_MPS2}, {C.ACCEL_MAX_MPS2}]"
    model = helper.make_model(graph, producer_name="cf-velocity-control train.export", producer_version=__version__,
                              opset_imports=[helper.make_opsetid("", opset)], ir_version=IR_VERSION,
                              doc_string="DDPG car-following actor (Zhu et al. 2020)")
    helper.set_model_props(model, {k: str(v) for k, v in sorted(metadata.items())})
    onnx.checker.check_model(model, full_check=True)
    return model


def write_model(model, out: str | Path) -> Path:
    """Serialise atomically (temporary file, then rename)."""
    return write_bytes_atomic(out, model.SerializeToString())


# --- parity ----------------------------------------------------------------------------------
def random_states(n: int = PARITY_RANDOM_STATES, seed: int = PARITY_SEED) -> np.ndarray:
    """States across and beyond the operating range: gap 0-200 m, speed 0-40 m/s, relative
    speed -40..40 m/s, with exact zeros (zero gap, zero speed, zero relative speed) mixed in."""
    rng = np.random.default_rng(seed)
    s = rng.uniform([0.0, 0.0, -40.0], [200.0, 40.0, 40.0], size=(n, 3))
    k = n // 10
    s[:k, 1] = 0.0  # standing follower
    s[k:2 * k, 0] = 0.0  # zero gap
    s[2 * k:3 * k, 2] = 0.0  # equal speeds
    s[3 * k:4 * k] *= rng.uniform(0.0, 0.05, size=(k, 1))  # near the origin
    return s.astype(np.float32)


def event_states(events) -> np.ndarray:
    """Every recorded state (spacing, follower speed, relative speed) of the events."""
    return np.concatenate([e.matrix[:, :3] for e in events]).astype(np.float32)


def parity_diffs(actor, policy: OnnxPolicy, states: np.ndarray, chunk: int = 65536) -> tuple[float, float]:
    """(max |onnxruntime - torch float64|, max |onnxruntime - torch float32|) over ``states``, m/s^2.

    The first is the parity figure: the graph computes in float64, so against the actor
    evaluated in float64 (``copy.deepcopy(actor).double()``, the same weights) only the
    final rounding to float32 remains (<= 0.5 ulp, 2.4e-7 m/s^2 near 3 m/s^2). The second
    is the float32 rounding of the torch reference itself, reported beside it: far outside
    the operating range the float32 actor is off its own exact value by more than 1e-5."""
    import copy

    import torch

    exact = copy.deepcopy(actor).double().eval()
    worst64 = worst32 = 0.0
    with torch.no_grad():
        for i in range(0, len(states), chunk):
            x = states[i:i + chunk]
            got = policy.act(x).astype(np.float64)
            ref64 = exact(torch.from_numpy(x).double()).numpy().reshape(-1)
            ref32 = actor(torch.from_numpy(x)).numpy().astype(np.float64).reshape(-1)
            worst64 = max(worst64, float(np.max(np.abs(got - ref64))))
            worst32 = max(worst32, float(np.max(np.abs(got - ref32))))
    return worst64, worst32


def parity_max_abs_diff(actor, policy: OnnxPolicy, states: np.ndarray, chunk: int = 65536) -> float:
    """max |onnxruntime - torch float64 actor| over ``states``, in m/s^2 (the parity figure)."""
    return parity_diffs(actor, policy, states, chunk)[0]


# --- provenance from the run folder --------------------------------------------------------------
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _read_metrics_csv(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            return list(csv.DictReader(f))
    except (OSError, csv.Error):
        return []


def infer_preset(config: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """The ``train.config`` preset a saved config came from, and the fields that differ.

    The trainer saves the config's fields, not the preset's name, so it is recovered
    here as the preset with the fewest differing fields (``seed``, ``episodes`` and
    ``n_envs`` are command-line overrides and do not count as differences)."""
    from train.config import PRESETS, to_dict

    overridable = {"seed", "episodes", "n_envs"}
    best: tuple[int, str, dict[str, Any]] | None = None
    for name, cfg in PRESETS.items():
        ref = to_dict(cfg)
        diff = {k: v for k, v in config.items() if k in ref and k not in overridable
                and (list(ref[k]) if isinstance(ref[k], tuple) else ref[k]) != (list(v) if isinstance(v, tuple) else v)}
        if best is None or len(diff) < best[0]:
            best = (len(diff), name, diff)
    assert best is not None
    return best[1], best[2]


def _train_command(preset_name: str, config: dict[str, Any], run_dir: Path) -> str:
    from train.config import PRESETS, to_dict

    ref = to_dict(PRESETS[preset_name])
    cmd = ["cf-train", "--preset", preset_name, "--out", str(run_dir)]
    for key, flag in (("seed", "--seed"), ("episodes", "--episodes"), ("n_envs", "--n-envs")):
        if key in config and config[key] != ref.get(key):
            cmd += [flag, str(config[key])]
    return shlex.join(cmd)


_PRESENTATION_FLAGS = ("--no-progress",)


def run_provenance(run_dir: Path | None, checkpoint: dict | None = None) -> dict[str, Any]:
    """What the run folder (and the checkpoint) say about the training.

    Reads what ``cf-train`` writes (config.json: the config's fields; run.json: preset,
    event files and argv; split.json;
    metrics.csv: one row per evaluation with ``best`` = 1 where the best model was
    replaced; timing.csv: ``train_wall_s``), tolerantly: whatever is missing is left out."""
    out: dict[str, Any] = {}
    config = None
    if run_dir is not None and run_dir.is_dir():
        config = _read_json(run_dir / "config.json")
    if not isinstance(config, dict) and isinstance(checkpoint, dict) and isinstance(checkpoint.get("config"), dict):
        config = checkpoint["config"]
    if isinstance(config, dict):
        out["training_config"] = config
        if "preset" in config:  # a config that names its preset
            out["training_preset"] = str(config["preset"])
        else:
            try:
                name, diff = infer_preset(config)
                out["training_preset"] = name if not diff else f"{name} (modified: {', '.join(sorted(diff))})"
                if not diff and run_dir is not None:
                    out["train_command"] = _train_command(name, config, run_dir)
            except Exception:  # an unknown config layout: keep it, name no preset
                pass
        if "seed" in config:
            out["training_seed"] = config["seed"]
    if isinstance(checkpoint, dict):
        if "episode" in checkpoint:
            out["best_episode"] = checkpoint["episode"] if not checkpoint.get("eval") else \
                f"{checkpoint['episode']} (evaluation {checkpoint['eval']} of the episode)"
    if run_dir is None or not run_dir.is_dir():
        return out
    run = _read_json(run_dir / "run.json")  # cf-train: {"preset", "event_files", "argv"}
    if isinstance(run, dict):
        if isinstance(run.get("preset"), str):
            out["training_preset"] = run["preset"]
        if isinstance(run.get("argv"), list):
            # presentation-only flags do not change the run: left out of the reproduce command
            argv = [str(a) for a in run["argv"] if str(a) not in _PRESENTATION_FLAGS]
            out["train_command"] = "cf-train " + shlex.join(argv)
        files = [Path(f) for f in run.get("event_files") or [] if isinstance(f, str)]
        if files and all(f.is_file() for f in files):
            out["data_sha256"] = {f.name: sha256_file(f) for f in files}
    split = _read_json(run_dir / "split.json")
    if isinstance(split, dict) and "split_sha256" in split:
        out["split_sha256"] = split["split_sha256"]
        out["split_file"] = str(run_dir / "split.json")
    rows = _read_metrics_csv(run_dir / "metrics.csv")
    if rows:
        out["training_evaluations"] = len(rows)
        chosen = [r for r in rows if r.get("best") in ("1", "True", "true")]
        best = chosen[-1] if chosen else None
        if best is not None:
            out["trainer_test_metrics"] = {k[len("test_"):]: _number(v) for k, v in best.items() if k.startswith("test_")}
    timing = _read_metrics_csv(run_dir / "timing.csv")
    walls = [_number(r.get("train_wall_s")) for r in timing]
    walls = [w for w in walls if isinstance(w, float)]
    if walls:
        out["train_wall_time_s"] = max(walls)
    return out


def _number(text: Any) -> Any:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return text
    return int(value) if value.is_integer() and "." not in str(text) and "e" not in str(text).lower() else value


# --- closed-loop test-split metrics of the exported model ---------------------------------------
def score_test_split(policy: OnnxPolicy, events, split_file: Path | None) -> dict[str, Any]:
    """Model and human metrics on the test split (all events when the split does not cover them)."""
    from runtime.data.split import split_for
    from runtime.metrics import score
    from runtime.simulation import Trajectories, rollout

    split = split_for(events, split_file)
    _, test = split.apply(events)
    human = Trajectories.human(list(test))
    return {"split_sha256": split.sha256, "events": len(test),
            "model": score(rollout(policy, list(test)), human), "human": score(human)}


# --- model card ----------------------------------------------------------------------------------
_CARD_KEYS = ("collisions", "min_ttc_below_5s_share", "headway_1_2s_share", "headway_p1_s", "headway_p99_s",
              "jerk_abs_p99_mps3", "mean_step_reward", "mean_speed_ratio", "spacing_rmse_m")
# the quality bar of the training issue, shown beside the figures
_BAR = {"collisions": "0", "min_ttc_below_5s_share": "<= 0.10", "headway_1_2s_share": ">= 0.90",
        "jerk_abs_p99_mps3": "<= 5", "mean_step_reward": ">= 0.60"}
_PAPER = {"min_ttc_below_5s_share": "0.08", "collisions": "0"}


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return "nan" if x != x else f"{x:.4g}"
    return "" if x is None else str(x)


def _wall(seconds: Any) -> str:
    try:
        return f"{float(seconds):.0f} s ({float(seconds) / 60:.1f} min)"
    except (TypeError, ValueError):
        return "not recorded"


def model_card(meta: dict[str, str], export_command: str, placeholder: str | None) -> str:
    """The markdown model card, from the model's own metadata (so card and model agree)."""
    j = {k: json.loads(v) for k, v in meta.items() if k in ("test_metrics", "human_test_metrics", "data_sha256",
                                                            "training_config", "reward", "trainer_test_metrics") and v}
    lines = ["# Model card: the shipped DDPG car-following actor", ""]
    if placeholder:
        lines += [f"> **PLACEHOLDER MODEL.** {placeholder}", ""]
    lines += [
        "Actor of DDPG (Zhu et al. 2020), one hidden layer of 30 ReLU units, tanh output times 3 m/s^2, exported "
        "to ONNX by `cf-export` (graph built with onnx.helper; input scaling and the [-3, 3] m/s^2 bound inside "
        "the graph, computed in float64 between a Cast from the float32 input and a Cast to the float32 "
        "output).", "",
        "| | |", "|---|---|",
        f"| file | `{meta.get('file_name', 'ddpg_default.onnx')}` |",
        f"| input | `{INPUT_NAME}` float32 [N, 3]: {meta['input_columns']} ({meta['input_units']}) |",
        f"| output | `{OUTPUT_NAME}` float32 [N, 1], {meta['output_units']}, in [{meta['accel_min_mps2']}, "
        f"{meta['accel_max_mps2']}] |",
        f"| control period | {meta['dt_s']} s |",
        f"| opset / IR | {meta.get('onnx_opset')} / {IR_VERSION} |",
        f"| project version | {meta['project_version']} |",
        f"| training preset / seed | {meta.get('training_preset', 'unknown')} / {meta.get('training_seed', 'unknown')} |",
        f"| training wall time | {_wall(meta.get('train_wall_time_s'))} (the whole run) |",
        f"| best model | episode {meta.get('best_episode', 'unknown')}, selected on the "
        f"{(j.get('training_config') or {}).get('select_on', 'unknown')} split |",
        f"| checkpoint sha256 | `{meta.get('checkpoint_sha256', '')}` |",
        f"| split sha256 | `{meta.get('split_sha256', 'unknown')}` |",
    ]
    for name, sha in (j.get("data_sha256") or {}).items():
        lines.append(f"| data `{name}` sha256 | `{sha}` |")
    lines += [f"| parity, max abs(onnxruntime - torch float64) | {meta.get('parity_max_abs_diff_mps2')} m/s^2 over "
              f"{meta.get('parity_states')} |",
              f"| max abs(onnxruntime - torch float32) | {meta.get('parity_vs_torch_float32_max_abs_diff_mps2')} "
              "m/s^2 on the same states: the float32 rounding of the torch reference (the graph computes in "
              "float64 and rounds once to float32) |", ""]
    lines += ["## Reproduce", "", "```sh"]
    if meta.get("train_command"):
        lines.append(meta["train_command"])
    else:
        lines.append("# training command not recorded in the run folder")
    lines += [export_command, "```", ""]
    tm, hm = j.get("test_metrics"), j.get("human_test_metrics")
    if tm:
        n = tm.get("events", "")
        lines += [f"## Test split ({n} events), closed loop, `runtime.metrics.score`", "",
                  "| metric | this model | human drivers | quality bar | paper |", "|---|---|---|---|---|"]
        for k in _CARD_KEYS:
            human = "n/a" if k == "spacing_rmse_m" else _fmt((hm or {}).get(k))  # RMSE against the humans themselves
            lines.append(f"| {k} | {_fmt(tm.get(k))} | {human} | {_BAR.get(k, '')} | "
                         f"{_PAPER.get(k, '')} |")
        lines += ["", f"Source of these figures: {meta.get('test_metrics_source', 'unknown')}."]
        trainer = j.get("trainer_test_metrics")
        if trainer and "closed-loop" in meta.get("test_metrics_source", ""):
            lines.append(f"Cross-check: the trainer's own evaluation of this checkpoint (metrics.csv) gave mean step "
                         f"reward {_fmt(trainer.get('mean_step_reward'))}, collisions {_fmt(trainer.get('collisions'))}, "
                         f"min-TTC<5s share {_fmt(trainer.get('min_ttc_below_5s_share'))}.")
        lines.append("")
    else:
        lines += ["## Test split", "", "No test-split metrics were available at export time "
                  "(no events found and no --metrics-json).", ""]
    lines += ["## Metadata keys", "", ", ".join(f"`{k}`" for k in sorted(meta) if k != "file_name"), ""]
    return "\n".join(lines)


# --- the command -------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cf-export", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Export a trained DDPG actor to ONNX (input `state` float32 [N,3]: spacing_m, "
                    "follower_speed_mps, relative_speed_mps; output `accel_mps2` float32 [N,1] in [-3,3]), check it, "
                    "measure parity with torch, score it on the test split and record provenance in its metadata.",
        epilog="Example: cf-export --checkpoint runs/fast/best.pt --out runtime/assets/ddpg_default.onnx "
               "--model-card runtime/assets/MODEL_CARD.md")
    p.add_argument("--checkpoint", required=True, type=Path,
                   help="torch checkpoint holding {'actor': state_dict, ...} (e.g. runs/NAME/best.pt)")
    p.add_argument("--out", required=True, type=Path, help="ONNX file to write (atomically)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="training run folder with config.json, split.json, metrics CSV (default: the checkpoint's folder)")
    p.add_argument("--events", type=Path, nargs="+", default=None,
                   help="event files for the parity check and the test-split metrics (default: the NGSIM files in "
                        "$CF_DATA_DIR or ./data/ngsim, if present)")
    p.add_argument("--split", type=Path, default=None,
                   help="split JSON for the test metrics (default: the run's split.json, else the shipped split)")
    p.add_argument("--metrics-json", type=Path, default=None,
                   help="test-split metrics to record instead of computing them (a JSON object of metric keys)")
    p.add_argument("--model-card", type=Path, default=None, help="also write a markdown model card here")
    p.add_argument("--placeholder", default=None,
                   help="mark the model card as a placeholder with this explanation (e.g. an untrained actor)")
    p.add_argument("--train-command", default=None, help="the cf-train command that produced the checkpoint, "
                   "for the card (default: from the run folder if recorded)")
    p.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset, >= 17 (default {OPSET})")
    p.add_argument("--random-states", type=int, default=PARITY_RANDOM_STATES,
                   help=f"random states in the parity check (default {PARITY_RANDOM_STATES})")
    p.add_argument("--parity-tol", type=float, default=PARITY_TOL_MPS2,
                   help=f"largest allowed max |onnxruntime - torch actor in float64| in m/s^2; above it nothing is written "
                        f"(default {PARITY_TOL_MPS2}, the issue's bound)")
    p.add_argument("--no-eval", action="store_true", help="skip the closed-loop test-split evaluation")
    return p


def export(args: argparse.Namespace, argv: list[str]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        actor = load_actor(args.checkpoint)
        ckpt = load_checkpoint(args.checkpoint)
    except CheckpointError as exc:
        raise ExportError(str(exc)) from None
    run_dir = args.run_dir or args.checkpoint.parent
    if args.run_dir is not None and not run_dir.is_dir():
        raise ExportError(f"--run-dir {run_dir}: not a folder")
    prov = run_provenance(run_dir, ckpt)

    events = None
    event_files: list[Path] = []
    if args.events:
        event_files = list(args.events)
    else:
        from runtime.data.ngsim import NGSIM_FILES, default_event_files
        found = default_event_files()
        event_files = found if len(found) == len(NGSIM_FILES) else []
    if event_files:
        from runtime.data import EventDataError, load_events
        try:
            events = load_events(event_files)
        except (EventDataError, OSError) as exc:
            raise ExportError(f"--events: {exc}") from None

    meta: dict[str, Any] = {
        "cf_format_version": FORMAT_VERSION,
        "input_name": INPUT_NAME,
        "input_columns": ",".join(STATE_COLUMNS),
        "input_units": ",".join(STATE_UNITS),
        "output_name": OUTPUT_NAME,
        "output_units": OUTPUT_UNITS,
        "dt_s": repr(C.DT_S),
        "accel_min_mps2": repr(C.ACCEL_MIN_MPS2),
        "accel_max_mps2": repr(C.ACCEL_MAX_MPS2),
        "project_version": __version__,
        "onnx_opset": str(args.opset),
        "exporter": "train.export (onnx.helper graph from the actor weights)",
        "checkpoint_sha256": sha256_file(args.checkpoint),
        "checkpoint_name": args.checkpoint.name,
        "reward": json.dumps(RewardConfig().to_dict(), sort_keys=True),
    }
    for key in ("training_preset", "training_seed", "train_wall_time_s", "split_sha256", "best_episode"):
        if key in prov:
            meta[key] = str(prov[key])
    if "training_config" in prov:
        meta["training_config"] = json.dumps(prov["training_config"], sort_keys=True)
    train_command = args.train_command or prov.get("train_command")
    if train_command:
        meta["train_command"] = str(train_command)
    data_sha = prov.get("data_sha256")
    if not isinstance(data_sha, dict) and event_files:
        data_sha = {p.name: sha256_file(p) for p in event_files}
    if isinstance(data_sha, dict):
        meta["data_sha256"] = json.dumps(data_sha, sort_keys=True)

    # Everything is checked on a candidate file beside --out (atomic_path's temporary); --out is
    # replaced (atomically) only by a model that passed, and a failed check removes the
    # candidate, so a failed export never destroys the previous model nor leaves a file behind.
    with atomic_path(args.out) as candidate:
        def build_and_load(m: dict[str, Any]) -> OnnxPolicy:
            model = build_model(actor, {k: str(v) for k, v in m.items()}, args.opset)
            candidate.write_bytes(model.SerializeToString())
            return OnnxPolicy(candidate)

        policy, parity, vs_float32, n_states = _export_checked(args, actor, meta, events, prov, build_and_load,
                                                               candidate)
    policy.path = args.out
    export_command = "cf-export " + shlex.join(argv)
    if args.model_card is not None:
        card_meta = dict(policy.metadata, file_name=args.out.name)
        write_text_atomic(args.model_card, model_card(card_meta, export_command, args.placeholder))
    return {"out": str(args.out), "model_sha256": policy.model_sha256, "parity_max_abs_diff_mps2": parity,
            "vs_torch_float32_mps2": vs_float32,
            "parity_states": n_states, "test_metrics": json.loads(meta.get("test_metrics", "null")),
            "seconds": time.perf_counter() - t0}


def _export_checked(args, actor, meta, events, prov, build_and_load,
                    candidate: Path) -> tuple[OnnxPolicy, float, float, int]:
    """Parity, test metrics and the final model on ``candidate``: (policy, parity, vs float32, states)."""
    import onnx

    # 1. parity: the graph's weights do not depend on the metadata, so measure it on a first write
    policy = build_and_load(meta)
    rand = random_states(args.random_states)
    parity_random, f32_random = parity_diffs(actor, policy, rand)
    parity_events, f32_events = parity_diffs(actor, policy, event_states(events)) if events is not None else (None, None)
    parity = max(parity_random, parity_events or 0.0)
    vs_float32 = max(f32_random, f32_events or 0.0)
    n_states = len(rand) + (events.total_steps if events is not None else 0)
    if not parity <= args.parity_tol:
        raise ExportError(f"{args.checkpoint}: parity {parity:.3g} m/s^2 above --parity-tol {args.parity_tol} "
                          f"(onnxruntime vs the torch actor in float64); {args.out} not written")
    meta["parity_max_abs_diff_mps2"] = f"{parity:.3g}"
    meta["parity_reference"] = "torch actor evaluated in float64 (graph computes in float64, output cast to float32)"
    meta["parity_random_max_abs_diff_mps2"] = f"{parity_random:.3g}"
    if parity_events is not None:
        meta["parity_events_max_abs_diff_mps2"] = f"{parity_events:.3g}"
    meta["parity_vs_torch_float32_max_abs_diff_mps2"] = f"{vs_float32:.3g}"
    meta["parity_states"] = (f"{n_states} states ({len(rand)} random, max {parity_random:.3g}"
                             + (f"; {events.total_steps} of the events, max {parity_events:.3g})"
                                if events is not None else ")"))

    # 2. test-split metrics: computed closed loop on the ONNX model, else given, else from the run
    metrics_source = None
    if args.metrics_json is not None:
        given = _read_json(args.metrics_json)
        if not isinstance(given, dict):
            raise ExportError(f"--metrics-json {args.metrics_json}: not a readable JSON object")
        test = given.get("model", given.get("test", given))
        meta["test_metrics"] = json.dumps(test, sort_keys=True)
        if isinstance(given.get("human"), dict):
            meta["human_test_metrics"] = json.dumps(given["human"], sort_keys=True)
        metrics_source = f"--metrics-json {args.metrics_json.name}"
    elif events is not None and not args.no_eval:
        split_file = args.split or (Path(prov["split_file"]) if "split_file" in prov else None)
        result = score_test_split(policy, events, split_file)
        meta["test_metrics"] = json.dumps(result["model"], sort_keys=True)
        meta["human_test_metrics"] = json.dumps(result["human"], sort_keys=True)
        meta["split_sha256"] = result["split_sha256"]
        metrics_source = (f"closed-loop rollout of this ONNX model on the {result['events']} test events, "
                          "runtime.simulation.rollout + runtime.metrics.score, at export time")
    elif "trainer_test_metrics" in prov:
        meta["test_metrics"] = json.dumps(prov["trainer_test_metrics"], sort_keys=True)
        metrics_source = "the trainer's evaluation of the best model (run folder metrics.csv)"
    if "trainer_test_metrics" in prov:
        meta["trainer_test_metrics"] = json.dumps(prov["trainer_test_metrics"], sort_keys=True)
    if metrics_source:
        meta["test_metrics_source"] = metrics_source
    if args.placeholder:
        meta["placeholder"] = args.placeholder

    # 3. the final model, with every metadata key, reloaded through the runtime's checks
    policy = build_and_load(meta)
    onnx.checker.check_model(onnx.load(str(candidate)), full_check=True)
    return policy, parity, vs_float32, n_states


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    try:
        summary = export(args, argv)
    except ExportError as exc:
        print(f"cf-export: error: {exc}", file=sys.stderr)
        return 2
    tm = summary["test_metrics"] or {}
    print(f"wrote {summary['out']} (sha256 {summary['model_sha256'][:16]}...)")
    print(f"parity max |onnxruntime - torch float64| = {summary['parity_max_abs_diff_mps2']:.3g} m/s^2 over "
          f"{summary['parity_states']} states (tolerance {args.parity_tol})")
    print(f"max |onnxruntime - torch float32| = {summary['vs_torch_float32_mps2']:.3g} m/s^2 "
          f"(the float32 rounding of the torch reference)")
    if tm:
        print("test split: " + ", ".join(f"{k}={_fmt(tm.get(k))}" for k in _CARD_KEYS if k in tm))
    print(f"done in {summary['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
