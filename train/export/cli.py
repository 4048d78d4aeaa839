"""`cf-export`: a trained actor as a float32 ONNX model, and that model as C99 source.

    cf-export --checkpoint runs/NAME/best.pt --out runtime/assets/ddpg_default.onnx \\
              --model-card runtime/assets/MODEL_CARD.md --c-out runtime/assets/c
    cf-export --from-onnx old.onnx --out new.onnx       # re-export a model whose checkpoint is gone
    cf-export --target c --from-onnx model.onnx --out DIR   # only the C (cf_controller.h / .c / .sha256)

The procedure, on a candidate file beside ``--out`` (so a failed export never replaces
the previous model): the weights (``train.export.weights``) -> the graph
(``train.export.graph``) -> parity against the float64 torch actor in every installed
engine (``train.export.parity``; refused above ``--parity-tol``) -> test-split metrics
(``train.export.scoring``) -> metadata from the run folder (``train.export.provenance``)
-> the final model, reloaded through the runtime's checks -> model card
(``train.export.card``) and C source (``train.export.codegen_c``), both written from the
model file itself.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from runtime.atomic import atomic_path, write_text_atomic
from runtime.command_main import run_command
from runtime.output_paths import check_outputs
from runtime.atomic import sha256_file
from runtime.controllers.onnx_policy import OnnxPolicy, PolicyLoadError
from runtime.reward import RewardConfig, personality_reward
from train.rl.checkpoint import CheckpointError, load_actor, load_checkpoint
from train.export.graph import OPSET, GraphError, build_model, contract_metadata
from train.export.parity import (ENGINES, PARITY_RANDOM_STATES, PARITY_TOL_MPS2, engine_parity, max_abs_diff,
                                 parity_states, torch_reference)
from train.export.provenance import RUN_FILES, read_json, run_provenance

PROVENANCE_KEYS = ("training_preset", "training_seed", "train_wall_time_s", "split_sha256", "best_episode",
                   "training_config", "train_command", "data_sha256", "checkpoint_sha256", "checkpoint_name",
                   "trainer_test_metrics", "reward", "test_metrics", "human_test_metrics", "test_metrics_source",
                   "placeholder", "personality")
"""What a re-export (``--from-onnx``) carries over from the old model's metadata; the test
metrics are replaced when they are computed again."""


class ExportError(Exception):
    """Bad input to the exporter; the message names the file or option."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cf-export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, default=None,
                     help="torch checkpoint holding {'actor': state_dict, ...} (e.g. runs/NAME/best.pt)")
    src.add_argument("--from-onnx", type=Path, default=None, metavar="MODEL.onnx",
                     help="an exported model: its initializers are the weights and its provenance metadata is kept "
                          "(re-export without the checkpoint); with --target c, the model to generate C from")
    p.add_argument("--target", choices=("onnx", "c"), default="onnx",
                   help="onnx (default): write the ONNX model to --out; c: write cf_controller.h, cf_controller.c and "
                        "their manifest cf_controller.sha256 (which ddpg-c requires) generated from --from-onnx into the "
                        "folder --out; a model whose metadata breaks the generator's grammars, or whose weights are in "
                        "an external file, is refused")
    p.add_argument("--out", required=True, type=Path, help="ONNX file to write (atomically), or the C folder")
    p.add_argument("--c-out", type=Path, default=None, metavar="DIR",
                   help="also write the C controller generated from the exported model into DIR (cf_controller.h, "
                        "cf_controller.c, cf_controller.sha256; none of them may be an input)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="training run folder with config.json, split.json, metrics CSV (default: the checkpoint's "
                        "folder)")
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
                   help="largest allowed max |engine - torch actor in float64| in m/s^2, in each installed engine of "
                        f"{', '.join(ENGINES)}; above it nothing is written (default {PARITY_TOL_MPS2}, the issue's "
                        "bound)")
    p.add_argument("--no-eval", action="store_true", help="skip the closed-loop test-split evaluation")
    return p


def _load_events(files: list[Path] | None):
    """(events or None, their files): --events, else the NGSIM files when all are present."""
    from runtime.data import EventDataError, load_events
    from runtime.data.ngsim import NGSIM_FILES, default_event_files

    if not files:
        found = default_event_files()
        files = found if len(found) == len(NGSIM_FILES) else []
    if not files:
        return None, []
    try:
        return load_events(files), list(files)
    except (EventDataError, OSError) as exc:
        raise ExportError(f"--events: {exc}") from None


def _source(args: argparse.Namespace):
    """(weights, provenance metadata, provenance dict) from --checkpoint or --from-onnx."""
    from train.export.weights import ActorWeights, WeightsError

    if args.checkpoint is not None:
        try:
            ckpt = load_checkpoint(args.checkpoint)
            actor = load_actor(args.checkpoint, ckpt)
        except CheckpointError as exc:
            raise ExportError(str(exc)) from None
        run_dir = args.run_dir or args.checkpoint.parent
        if args.run_dir is not None and not run_dir.is_dir():
            raise ExportError(f"--run-dir {run_dir}: not a folder")
        prov = run_provenance(run_dir, ckpt)
        meta: dict[str, Any] = {"checkpoint_sha256": sha256_file(args.checkpoint),
                                "checkpoint_name": args.checkpoint.name}
        for key in ("training_preset", "training_seed", "train_wall_time_s", "split_sha256", "best_episode"):
            if key in prov:
                meta[key] = str(prov[key])
        if "training_config" in prov:
            meta["training_config"] = json.dumps(prov["training_config"], sort_keys=True)
            meta["personality"] = str(prov["training_config"].get("personality", "paper"))
        return ActorWeights.from_actor(actor), meta, prov
    old = _read_model(args.from_onnx, "--from-onnx")
    try:
        weights = ActorWeights.from_onnx(old, f"--from-onnx {args.from_onnx}")
    except WeightsError as exc:
        raise ExportError(str(exc)) from None
    from train.export.codegen_c import CodegenError, check_c_metadata, model_metadata

    try:  # a re-export never carries what the C generator would refuse
        old_meta = model_metadata(old, f"--from-onnx {args.from_onnx}")
        check_c_metadata(old_meta, f"--from-onnx {args.from_onnx}")
    except CodegenError as exc:
        raise ExportError(str(exc)) from None
    meta = {k: old_meta[k] for k in PROVENANCE_KEYS if k in old_meta}
    meta["reexported_from_sha256"] = sha256_file(args.from_onnx)
    prov = run_provenance(args.run_dir) if args.run_dir is not None else {}
    if "split_sha256" in old_meta:
        prov.setdefault("split_sha256", old_meta["split_sha256"])
    return weights, meta, prov


def _read_model(path: Path, option: str):
    import onnx

    if not path.is_file():
        raise ExportError(f"{option} {path}: model file not found")
    try:  # external data is never followed: the weights must be inside the file (ActorWeights.from_onnx)
        return onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError and others for a file that is not a model
        raise ExportError(f"{option} {path}: not an ONNX model: {exc}") from None


def export(args: argparse.Namespace, argv: list[str]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    weights, meta, prov = _source(args)
    events, event_files = _load_events(args.events)
    # the reward the model is scored with: the paper's, or its personality's (the headway mode at its target gap)
    reward = personality_reward(meta["personality"]) if "personality" in meta else RewardConfig()
    meta = {**contract_metadata(args.opset), "reward": json.dumps(reward.to_dict(), sort_keys=True), **meta}
    train_command = args.train_command or prov.get("train_command")
    if train_command:
        meta["train_command"] = str(train_command)
    data_sha = prov.get("data_sha256")
    if not isinstance(data_sha, dict) and event_files and "data_sha256" not in meta:
        data_sha = {p.name: sha256_file(p) for p in event_files}
    if isinstance(data_sha, dict):
        meta["data_sha256"] = json.dumps(data_sha, sort_keys=True)

    # Everything is checked on a candidate file beside --out (atomic_path's temporary); --out is
    # replaced (atomically) only by a model that passed, and a failed check removes the
    # candidate, so a failed export never destroys the previous model nor leaves a file behind.
    with atomic_path(args.out) as candidate:
        def build_and_load(m: dict[str, Any]) -> OnnxPolicy:
            try:
                model = build_model(weights, {k: str(v) for k, v in m.items()}, args.opset)
            except GraphError as exc:
                raise ExportError(str(exc)) from None
            candidate.write_bytes(model.SerializeToString())
            try:
                return OnnxPolicy(candidate)
            except PolicyLoadError as exc:  # about the model made from the input, not the temporary name
                source = args.checkpoint if args.checkpoint is not None else args.from_onnx
                raise ExportError(str(exc).replace(str(candidate), f"--out {args.out} (exported from {source})")) \
                    from None

        policy = build_and_load(meta)  # the weights do not depend on the metadata: parity on a first write
        parity = _parity(args, weights.to_actor(), candidate, events)
        meta.update(parity["metadata"])
        _test_metrics(args, policy, events, prov, meta)
        policy = build_and_load(meta)  # the final model, with every metadata key
    policy.path = args.out
    export_command = "cf-export " + shlex.join(argv)
    if args.model_card is not None:
        from train.export.card import model_card

        card_meta = dict(policy.metadata, file_name=args.out.name)
        write_text_atomic(args.model_card, model_card(card_meta, export_command, args.placeholder))
    c_files = write_c(args.out, args.c_out) if args.c_out is not None else []
    return {"out": str(args.out), "model_sha256": policy.model_sha256, "parity": parity,
            "test_metrics": json.loads(meta.get("test_metrics", "null")), "c_files": [str(p) for p in c_files],
            "seconds": time.perf_counter() - t0}


def _parity(args: argparse.Namespace, actor, candidate: Path, events) -> dict[str, Any]:
    """Each installed engine against the float64 torch actor on the events' and random states."""
    states = parity_states(events, args.random_states)
    n_events = len(states) - args.random_states
    ref64 = torch_reference(actor, states)
    engines = engine_parity(candidate, ref64, states)
    worst = max(engines.values())
    if not worst <= args.parity_tol:
        bad = ", ".join(f"{e} {d:.3g}" for e, d in engines.items() if not d <= args.parity_tol)
        raise ExportError(f"{args.checkpoint or args.from_onnx}: parity above --parity-tol {args.parity_tol} m/s^2 "
                          f"against the torch actor in float64 ({bad}); {args.out} not written")
    vs32 = max_abs_diff(torch_reference(actor, states, double=False),
                        OnnxPolicy(candidate).act(states))
    described = f"{len(states)} states ({args.random_states} random" + (
        f"; {n_events} of the events)" if events is not None else ")")
    return {"max_abs_diff_mps2": worst, "engines": engines, "vs_torch_float32_mps2": vs32, "states": len(states),
            "metadata": {"parity_max_abs_diff_mps2": f"{worst:.3g}",
                         "parity_engines": json.dumps({e: float(f"{d:.3g}") for e, d in engines.items()}),
                         "parity_reference": "torch actor evaluated in float64 (the graph computes in float32)",
                         "parity_vs_torch_float32_max_abs_diff_mps2": f"{vs32:.3g}",
                         "parity_states": described}}


def _test_metrics(args: argparse.Namespace, policy: OnnxPolicy, events, prov: dict[str, Any],
                  meta: dict[str, Any]) -> None:
    """Test-split metrics into ``meta``: computed closed loop on the ONNX model, else given, else from the run."""
    source = None
    if args.metrics_json is not None:
        given = read_json(args.metrics_json)
        if not isinstance(given, dict):
            raise ExportError(f"--metrics-json {args.metrics_json}: not a readable JSON object")
        meta["test_metrics"] = json.dumps(given.get("model", given.get("test", given)), sort_keys=True)
        if isinstance(given.get("human"), dict):
            meta["human_test_metrics"] = json.dumps(given["human"], sort_keys=True)
        source = f"--metrics-json {args.metrics_json.name}"
    elif events is not None and not args.no_eval:
        from runtime.data import EventDataError
        from train.export.scoring import score_test_split

        split_file = args.split or (Path(prov["split_file"]) if "split_file" in prov else None)
        personality = str((prov.get("training_config") or {}).get("personality", "paper"))
        try:
            result = score_test_split(policy, events, split_file, personality)
        except EventDataError as exc:  # e.g. one event: no split into train and test
            raise ExportError(f"--events: {exc} (give --no-eval to export without test-split metrics)") from None
        meta["test_metrics"] = json.dumps(result["model"], sort_keys=True)
        meta["human_test_metrics"] = json.dumps(result["human"], sort_keys=True)
        meta["split_sha256"] = result["split_sha256"]
        source = (f"closed-loop rollout of this ONNX model on the {result['events']} test events, "
                  "runtime.simulation.rollout + runtime.metrics.score, at export time")
    elif "trainer_test_metrics" in prov:
        meta["test_metrics"] = json.dumps(prov["trainer_test_metrics"], sort_keys=True)
        source = "the trainer's evaluation of the best model (run folder metrics.csv)"
    if "trainer_test_metrics" in prov:
        meta["trainer_test_metrics"] = json.dumps(prov["trainer_test_metrics"], sort_keys=True)
    if source:
        meta["test_metrics_source"] = source
    if args.placeholder:
        meta["placeholder"] = args.placeholder


def write_c(model_path: Path, out_dir: Path) -> list[Path]:
    """cf_controller.h and cf_controller.c generated from the model file, into ``out_dir``."""
    from train.export.codegen_c import CodegenError, write_sources

    try:
        return write_sources(model_path, out_dir)
    except CodegenError as exc:
        raise ExportError(str(exc)) from None


def check_before_work(args: argparse.Namespace) -> None:
    """Every option and path that needs no work, before the checkpoint is read: bad numbers, a
    missing input, an output that cannot be written or that is an input (``--out X
    --checkpoint X`` would replace the checkpoint by the model)."""
    import onnx

    newest = onnx.defs.onnx_opset_version()
    if not OPSET <= args.opset <= newest:
        raise ExportError(f"--opset {args.opset}: must be within {OPSET}..{newest} (the installed onnx's newest)")
    if args.random_states < 0:
        raise ExportError(f"--random-states {args.random_states}: must be >= 0")
    if not (math.isfinite(args.parity_tol) and args.parity_tol > 0):
        raise ExportError(f"--parity-tol {args.parity_tol}: must be a positive number of m/s^2")
    for option, path in (("--split", args.split), ("--metrics-json", args.metrics_json)):
        if path is not None and not path.is_file():
            raise ExportError(f"{option} {path}: no such file")
    if args.run_dir is not None and not args.run_dir.is_dir():
        raise ExportError(f"--run-dir {args.run_dir}: not a folder")
    run_dir = args.run_dir or (args.checkpoint.parent if args.checkpoint is not None else None)
    from train.export.codegen_c import HEADER, MANIFEST, SOURCE

    onnx_out = args.target == "onnx"
    c_dirs = {"--c-out": args.c_out, "--out": None if onnx_out else args.out}
    c_files = {f"{option} ({name})": folder / name for option, folder in c_dirs.items() if folder is not None
               for name in (HEADER, SOURCE, MANIFEST)}  # the files written there, each checked as an output
    check_outputs({"--out": args.out if onnx_out else None, "--model-card": args.model_card, **c_files},
                  folders=c_dirs,
                  inputs={"--checkpoint": args.checkpoint, "--from-onnx": args.from_onnx, "--events": args.events,
                          "--split": args.split, "--metrics-json": args.metrics_json,
                          "--run-dir": [run_dir / name for name in RUN_FILES] if run_dir is not None else None})


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    return run_command("cf-export", lambda: _main(args, argv), errors=(ExportError,))


def _main(args: argparse.Namespace, argv: list[str]) -> int:
    check_before_work(args)
    if args.target == "c":
        if args.from_onnx is None:
            raise ExportError("--target c: give the model to generate from with --from-onnx MODEL.onnx")
        for path in write_c(args.from_onnx, args.out):
            print(f"wrote {path}")
        return 0
    summary = export(args, argv)
    from train.export.card import CARD_KEYS, fmt

    par, tm = summary["parity"], summary["test_metrics"] or {}
    print(f"wrote {summary['out']} (sha256 {summary['model_sha256'][:16]}...)")
    for engine, diff in par["engines"].items():
        print(f"parity max |{engine} - torch float64| = {diff:.3g} m/s^2 over {par['states']} states "
              f"(tolerance {args.parity_tol})")
    print(f"max |onnxruntime - torch float32| = {par['vs_torch_float32_mps2']:.3g} m/s^2")
    if tm:
        print("test split: " + ", ".join(f"{k}={fmt(tm.get(k))}" for k in CARD_KEYS if k in tm))
    for path in summary["c_files"]:
        print(f"wrote {path}")
    print(f"done in {summary['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
