"""The export pipeline: a trained actor (a checkpoint, or an exported model) as a float32 ONNX model,
its model card and its C99 source, from a typed ``ExportRequest``.

The procedure, on a candidate file beside ``out`` (so a failed export never replaces the previous
model): the weights (``train.export.weights``) -> the graph (``train.export.graph``) -> parity
against the float64 torch actor in every installed engine (``train.export.parity``; refused above
``parity_tol``) -> test-split metrics (``train.export.scoring``) -> metadata from the run folder
(``train.export.provenance``) -> the final model, reloaded through the runtime's checks -> model
card (``train.export.card``) and C source (``train.export.codegen_c``), both written from the model
file itself. ``cf-export`` (``train.export.cli``) is its command line.
"""


from __future__ import annotations

import json
import math
import shlex
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.common.atomic import atomic_path, sha256_file, write_text_atomic
from runtime.common.output_paths import check_outputs
from runtime.controllers.onnx_policy import OnnxPolicy, PolicyLoadError
from runtime.scoring.reward import RewardConfig, personality_reward
from train.export.graph import OPSET, GraphError, build_model, contract_metadata
from train.export.parity import (
    PARITY_RANDOM_STATES,
    PARITY_TOL_MPS2,
    engine_parity,
    max_abs_diff,
    parity_states,
    torch_reference,
)
from train.export.provenance import RUN_FILES, read_json, run_provenance
from train.rl.checkpoint import CheckpointError, load_actor, load_checkpoint

PROVENANCE_KEYS = ("training_preset", "training_seed", "train_wall_time_s", "split_sha256", "best_episode",
                   "training_config", "train_command", "data_sha256", "checkpoint_sha256", "checkpoint_name",
                   "trainer_test_metrics", "reward", "test_metrics", "human_test_metrics", "test_metrics_source",
                   "placeholder", "personality")
"""What a re-export (``--from-onnx``) carries over from the old model's metadata; the test
metrics are replaced when they are computed again."""


class ExportError(Exception):
    """Bad input to the exporter; the message names the file or option."""


@dataclass(frozen=True)
class ExportRequest:
    """What to export and where: the options of ``cf-export`` as a typed value (the command line
    builds one; so may any code, e.g. ``cf-sweep`` exporting its best trials). Exactly one of
    ``checkpoint`` and ``from_onnx`` is the source."""

    out: Path
    """The ONNX file to write (atomically); with ``target`` c (the command line), the C folder."""
    checkpoint: Path | None = None
    from_onnx: Path | None = None
    c_out: Path | None = None
    run_dir: Path | None = None
    events: list[Path] | None = None
    split: Path | None = None
    metrics_json: Path | None = None
    model_card: Path | None = None
    placeholder: str | None = None
    train_command: str | None = None
    opset: int = OPSET
    random_states: int = PARITY_RANDOM_STATES
    parity_tol: float = PARITY_TOL_MPS2
    evaluate: bool = True
    """Score the model closed loop on the test split (``--no-eval``: False)."""
    command: str | None = None
    """The command line recorded on the model card (default: ``command_line()``)."""

    def __post_init__(self) -> None:
        if (self.checkpoint is None) == (self.from_onnx is None):
            raise ExportError("give exactly one of --checkpoint and --from-onnx")

    def command_line(self) -> str:
        """The ``cf-export`` command that makes this request."""
        argv = ["--checkpoint", str(self.checkpoint)] if self.checkpoint is not None else [
            "--from-onnx", str(self.from_onnx)]
        for option, value in (("--run-dir", self.run_dir), ("--out", self.out), ("--c-out", self.c_out),
                              ("--model-card", self.model_card), ("--split", self.split),
                              ("--metrics-json", self.metrics_json), ("--placeholder", self.placeholder)):
            if value is not None:
                argv += [option, str(value)]
        if self.events:
            argv += ["--events", *map(str, self.events)]
        if self.train_command is not None:
            argv += ["--train-command", self.train_command]
        for option, value, default in (("--opset", self.opset, OPSET),
                                       ("--random-states", self.random_states, PARITY_RANDOM_STATES),
                                       ("--parity-tol", self.parity_tol, PARITY_TOL_MPS2)):
            if value != default:
                argv += [option, str(value)]
        if not self.evaluate:
            argv.append("--no-eval")
        return "cf-export " + shlex.join(argv)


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


def _source(req: ExportRequest):
    """(weights, provenance metadata, provenance dict) from --checkpoint or --from-onnx."""
    from train.export.weights import ActorWeights, WeightsError

    if req.checkpoint is not None:
        try:
            ckpt = load_checkpoint(req.checkpoint)
            actor = load_actor(req.checkpoint, ckpt)
        except CheckpointError as exc:
            raise ExportError(str(exc)) from None
        run_dir = req.run_dir or req.checkpoint.parent
        if req.run_dir is not None and not run_dir.is_dir():
            raise ExportError(f"--run-dir {run_dir}: not a folder")
        prov = run_provenance(run_dir, ckpt)
        meta: dict[str, Any] = {"checkpoint_sha256": sha256_file(req.checkpoint),
                                "checkpoint_name": req.checkpoint.name}
        for key in ("training_preset", "training_seed", "train_wall_time_s", "split_sha256", "best_episode"):
            if key in prov:
                meta[key] = str(prov[key])
        if "training_config" in prov:
            meta["training_config"] = json.dumps(prov["training_config"], sort_keys=True)
            meta["personality"] = str(prov["training_config"].get("personality", "paper"))
        return ActorWeights.from_actor(actor), meta, prov
    old = _read_model(req.from_onnx, "--from-onnx")
    try:
        weights = ActorWeights.from_onnx(old, f"--from-onnx {req.from_onnx}")
    except WeightsError as exc:
        raise ExportError(str(exc)) from None
    from train.export.codegen_c import CodegenError, check_c_metadata, model_metadata

    try:  # a re-export never carries what the C generator would refuse
        old_meta = model_metadata(old, f"--from-onnx {req.from_onnx}")
        check_c_metadata(old_meta, f"--from-onnx {req.from_onnx}")
    except CodegenError as exc:
        raise ExportError(str(exc)) from None
    meta = {k: old_meta[k] for k in PROVENANCE_KEYS if k in old_meta}
    meta["reexported_from_sha256"] = sha256_file(req.from_onnx)
    prov = run_provenance(req.run_dir) if req.run_dir is not None else {}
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


def export(req: ExportRequest) -> dict[str, Any]:
    """Export ``req``: the model at ``req.out`` (with its card and C where asked); a summary of what was
    written. Raises ``ExportError`` for bad input, with nothing written."""
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    weights, meta, prov = _source(req)
    events, event_files = _load_events(req.events)
    # the reward the model is scored with: the paper's, or its personality's (the headway mode at its target gap)
    reward = personality_reward(meta["personality"]) if "personality" in meta else RewardConfig()
    meta = {**contract_metadata(req.opset), "reward": json.dumps(reward.to_dict(), sort_keys=True), **meta}
    train_command = req.train_command or prov.get("train_command")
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
    with atomic_path(req.out) as candidate:
        def build_and_load(m: dict[str, Any]) -> OnnxPolicy:
            try:
                model = build_model(weights, {k: str(v) for k, v in m.items()}, req.opset)
            except GraphError as exc:
                raise ExportError(str(exc)) from None
            candidate.write_bytes(model.SerializeToString())
            try:
                return OnnxPolicy(candidate)
            except PolicyLoadError as exc:  # about the model made from the input, not the temporary name
                source = req.checkpoint if req.checkpoint is not None else req.from_onnx
                raise ExportError(str(exc).replace(str(candidate), f"--out {req.out} (exported from {source})")) \
                    from None

        policy = build_and_load(meta)  # the weights do not depend on the metadata: parity on a first write
        parity = _parity(req, weights.to_actor(), candidate, events)
        meta.update(parity["metadata"])
        _test_metrics(req, policy, events, prov, meta)
        policy = build_and_load(meta)  # the final model, with every metadata key
    policy.path = req.out
    export_command = req.command or req.command_line()
    if req.model_card is not None:
        from train.export.card import model_card

        card_meta = dict(policy.metadata, file_name=req.out.name)
        write_text_atomic(req.model_card, model_card(card_meta, export_command, req.placeholder))
    c_files = write_c(req.out, req.c_out) if req.c_out is not None else []
    return {"out": str(req.out), "model_sha256": policy.model_sha256, "parity": parity,
            "test_metrics": json.loads(meta.get("test_metrics", "null")), "c_files": [str(p) for p in c_files],
            "seconds": time.perf_counter() - t0}


def _parity(req: ExportRequest, actor, candidate: Path, events) -> dict[str, Any]:
    """Each installed engine against the float64 torch actor on the events' and random states."""
    states = parity_states(events, req.random_states)
    n_events = len(states) - req.random_states
    ref64 = torch_reference(actor, states)
    engines = engine_parity(candidate, ref64, states)
    worst = max(engines.values())
    if not worst <= req.parity_tol:
        bad = ", ".join(f"{e} {d:.3g}" for e, d in engines.items() if not d <= req.parity_tol)
        raise ExportError(f"{req.checkpoint or req.from_onnx}: parity above --parity-tol {req.parity_tol} m/s^2 "
                          f"against the torch actor in float64 ({bad}); {req.out} not written")
    vs32 = max_abs_diff(torch_reference(actor, states, double=False),
                        OnnxPolicy(candidate).act(states))
    described = f"{len(states)} states ({req.random_states} random" + (
        f"; {n_events} of the events)" if events is not None else ")")
    return {"max_abs_diff_mps2": worst, "engines": engines, "vs_torch_float32_mps2": vs32, "states": len(states),
            "metadata": {"parity_max_abs_diff_mps2": f"{worst:.3g}",
                         "parity_engines": json.dumps({e: float(f"{d:.3g}") for e, d in engines.items()}),
                         "parity_reference": "torch actor evaluated in float64 (the graph computes in float32)",
                         "parity_vs_torch_float32_max_abs_diff_mps2": f"{vs32:.3g}",
                         "parity_states": described}}


def _test_metrics(req: ExportRequest, policy: OnnxPolicy, events, prov: dict[str, Any],
                  meta: dict[str, Any]) -> None:
    """Test-split metrics into ``meta``: computed closed loop on the ONNX model, else given, else from the run."""
    source = None
    if req.metrics_json is not None:
        given = read_json(req.metrics_json)
        if not isinstance(given, dict):
            raise ExportError(f"--metrics-json {req.metrics_json}: not a readable JSON object")
        meta["test_metrics"] = json.dumps(given.get("model", given.get("test", given)), sort_keys=True)
        if isinstance(given.get("human"), dict):
            meta["human_test_metrics"] = json.dumps(given["human"], sort_keys=True)
        source = f"--metrics-json {req.metrics_json.name}"
    elif events is not None and not not req.evaluate:
        from runtime.data import EventDataError
        from train.export.scoring import score_test_split

        split_file = req.split or (Path(prov["split_file"]) if "split_file" in prov else None)
        personality = str((prov.get("training_config") or {}).get("personality", "paper"))
        try:
            result = score_test_split(policy, events, split_file, personality)
        except EventDataError as exc:  # e.g. one event: no split into train and test
            raise ExportError(f"--events: {exc} (give --no-eval to export without test-split metrics)") from None
        meta["test_metrics"] = json.dumps(result["model"], sort_keys=True)
        meta["human_test_metrics"] = json.dumps(result["human"], sort_keys=True)
        meta["split_sha256"] = result["split_sha256"]
        source = (f"closed-loop rollout of this ONNX model on the {result['events']} test events, "
                  "runtime.simulation.rollout + runtime.scoring.metrics.score, at export time")
    elif "trainer_test_metrics" in prov:
        meta["test_metrics"] = json.dumps(prov["trainer_test_metrics"], sort_keys=True)
        source = "the trainer's evaluation of the best model (run folder metrics.csv)"
    if "trainer_test_metrics" in prov:
        meta["trainer_test_metrics"] = json.dumps(prov["trainer_test_metrics"], sort_keys=True)
    if source:
        meta["test_metrics_source"] = source
    if req.placeholder:
        meta["placeholder"] = req.placeholder


def write_c(model_path: Path, out_dir: Path) -> list[Path]:
    """cf_controller.h and cf_controller.c generated from the model file, into ``out_dir``."""
    from train.export.codegen_c import CodegenError, write_sources

    try:
        return write_sources(model_path, out_dir)
    except CodegenError as exc:
        raise ExportError(str(exc)) from None


def check_before_work(req: ExportRequest, target: str = "onnx") -> None:
    """Every option and path that needs no work, before the checkpoint is read: bad numbers, a
    missing input, an output that cannot be written or that is an input (``--out X
    --checkpoint X`` would replace the checkpoint by the model)."""
    import onnx

    newest = onnx.defs.onnx_opset_version()
    if not OPSET <= req.opset <= newest:
        raise ExportError(f"--opset {req.opset}: must be within {OPSET}..{newest} (the installed onnx's newest)")
    if req.random_states < 0:
        raise ExportError(f"--random-states {req.random_states}: must be >= 0")
    if not (math.isfinite(req.parity_tol) and req.parity_tol > 0):
        raise ExportError(f"--parity-tol {req.parity_tol}: must be a positive number of m/s^2")
    for option, path in (("--split", req.split), ("--metrics-json", req.metrics_json)):
        if path is not None and not path.is_file():
            raise ExportError(f"{option} {path}: no such file")
    if req.run_dir is not None and not req.run_dir.is_dir():
        raise ExportError(f"--run-dir {req.run_dir}: not a folder")
    run_dir = req.run_dir or (req.checkpoint.parent if req.checkpoint is not None else None)
    from train.export.codegen_c import HEADER, MANIFEST, SOURCE

    onnx_out = target == "onnx"
    c_dirs = {"--c-out": req.c_out, "--out": None if onnx_out else req.out}
    c_files = {f"{option} ({name})": folder / name for option, folder in c_dirs.items() if folder is not None
               for name in (HEADER, SOURCE, MANIFEST)}  # the files written there, each checked as an output
    check_outputs({"--out": req.out if onnx_out else None, "--model-card": req.model_card, **c_files},
                  folders=c_dirs,
                  inputs={"--checkpoint": req.checkpoint, "--from-onnx": req.from_onnx, "--events": req.events,
                          "--split": req.split, "--metrics-json": req.metrics_json,
                          "--run-dir": [run_dir / name for name in RUN_FILES] if run_dir is not None else None})
