"""What the training run folder (and the checkpoint) say about a model: its provenance.

Read tolerantly from what ``cf-train`` writes (config.json, run.json, split.json,
metrics.csv, timing.csv): whatever is missing is left out, never guessed.
"""

from __future__ import annotations

import csv
import json
import shlex
from pathlib import Path
from typing import Any

from runtime.common.atomic import sha256_file


def read_json(path: Path) -> Any:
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
    """The ``train.rl.config`` preset a saved config came from, and the fields that differ.

    The trainer saves the config's fields, not the preset's name, so it is recovered
    here as the preset with the fewest differing fields (``seed``, ``episodes`` and
    ``n_envs`` are command-line overrides and do not count as differences)."""
    from train.rl.config import PRESETS, to_dict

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
    from train.rl.config import PRESETS, to_dict

    ref = to_dict(PRESETS[preset_name])
    cmd = ["cf-train", "--preset", preset_name, "--out", str(run_dir)]
    for key, flag in (("seed", "--seed"), ("episodes", "--episodes"), ("n_envs", "--n-envs")):
        if key in config and config[key] != ref.get(key):
            cmd += [flag, str(config[key])]
    return shlex.join(cmd)


_PRESENTATION_FLAGS = ("--no-progress",)

RUN_FILES = ("config.json", "run.json", "split.json", "metrics.csv", "timing.csv")
"""The files of a run folder that :func:`run_provenance` reads (inputs an export must not overwrite)."""


def run_provenance(run_dir: Path | None, checkpoint: dict | None = None) -> dict[str, Any]:
    """What the run folder (and the checkpoint) say about the training.

    Reads what ``cf-train`` writes (config.json: the config's fields; run.json: preset,
    event files and argv; split.json;
    metrics.csv: one row per evaluation with ``best`` = 1 where the best model was
    replaced; timing.csv: ``train_wall_s``), tolerantly: whatever is missing is left out."""
    out: dict[str, Any] = {}
    config = None
    if run_dir is not None and run_dir.is_dir():
        config = read_json(run_dir / "config.json")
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
    run = read_json(run_dir / "run.json")  # cf-train: {"preset", "event_files", "argv"}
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
    split = read_json(run_dir / "split.json")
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
