"""The markdown model card, written from the model's own metadata (so card and model agree)."""

from __future__ import annotations

import json
from typing import Any

from runtime.controllers.onnx_policy import INPUT_NAME, OUTPUT_NAME
from train.export.graph import IR_VERSION

CARD_KEYS = ("collisions", "min_ttc_below_5s_share", "headway_1_2s_share", "headway_p1_s", "headway_median_s",
             "headway_p99_s", "jerk_abs_p99_mps3", "mean_step_reward", "mean_speed_ratio", "spacing_rmse_m",
             "target_gap_s", "headway_within_0_5s_of_target_share")


def _bar_cells(personality: str) -> dict[str, str]:
    """The model's quality bar (runtime/scoring/quality.py: its one home), by the metric it bounds."""
    from runtime.scoring.quality import bar_for

    cells = {b.metric: b.text() for b in bar_for(personality).bounds}
    if "headway_median_offset_s" in cells:  # |median - target| <= 0.1 s, shown on the median's row
        cells["headway_median_s"] = f"target {cells.pop('headway_median_offset_s').replace('<= ', '+-')} s"
    return cells
_PAPER = {"min_ttc_below_5s_share": "0.08", "collisions": "0"}


def fmt(x: Any) -> str:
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
                                                            "training_config", "reward", "trainer_test_metrics",
                                                            "parity_engines") and v}
    lines = ["# Model card: the shipped DDPG car-following actor", ""]
    if placeholder:
        lines += [f"> **PLACEHOLDER MODEL.** {placeholder}", ""]
    lines += [
        "Actor of DDPG (Zhu et al. 2020), one hidden layer of 30 ReLU units, tanh output times 3 m/s^2, exported "
        "to ONNX by `cf-export` (graph built with onnx.helper, float32 throughout; input scaling and the [-3, 3] "
        "m/s^2 bound inside the graph).", "",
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
    for engine, diff in (j.get("parity_engines") or {}).items():
        lines.append(f"| parity, max abs({engine} - torch float64) | {diff:.3g} m/s^2 over {meta.get('parity_states')} |")
    lines += [f"| max abs(onnxruntime - torch float32) | {meta.get('parity_vs_torch_float32_max_abs_diff_mps2')} "
              "m/s^2 on the same states (the two float32 evaluations round differently) |"]
    if meta.get("reexported_from_sha256"):
        lines.append(f"| re-exported from | model sha256 `{meta['reexported_from_sha256']}` (its initializers) |")
    lines.append("")
    lines += ["## Reproduce", "", "```sh"]
    if meta.get("train_command"):
        lines.append(meta["train_command"])
    else:
        lines.append("# training command not recorded in the run folder")
    lines += [export_command, "```", ""]
    tm, hm = j.get("test_metrics"), j.get("human_test_metrics")
    if tm:
        n = tm.get("events", "")
        personality = str((j.get("training_config") or {}).get("personality", "paper"))
        bar = _bar_cells(personality)
        lines += [f"## Test split ({n} events), closed loop, `runtime.scoring.metrics.score`"
                  + ("" if personality == "paper" else f", scored for the {personality} personality"), "",
                  "| metric | this model | human drivers | quality bar | paper |", "|---|---|---|---|---|"]
        for k in (k for k in CARD_KEYS if k in tm):
            human = "n/a" if k == "spacing_rmse_m" else fmt((hm or {}).get(k))  # RMSE against the humans themselves
            lines.append(f"| {k} | {fmt(tm.get(k))} | {human} | {bar.get(k, '')} | "
                         f"{_PAPER.get(k, '')} |")
        lines += ["", f"Source of these figures: {meta.get('test_metrics_source', 'unknown')}."]
        trainer = j.get("trainer_test_metrics")
        if trainer and "closed-loop" in meta.get("test_metrics_source", ""):
            lines.append(f"Cross-check: the trainer's own evaluation of this checkpoint (metrics.csv) gave mean step "
                         f"reward {fmt(trainer.get('mean_step_reward'))}, collisions {fmt(trainer.get('collisions'))}, "
                         f"min-TTC<5s share {fmt(trainer.get('min_ttc_below_5s_share'))}.")
        lines.append("")
    else:
        lines += ["## Test split", "", "No test-split metrics were available at export time "
                  "(no events found and no --metrics-json).", ""]
    lines += ["## Metadata keys", "", ", ".join(f"`{k}`" for k in sorted(meta) if k != "file_name"), ""]
    return "\n".join(lines)
