"""The run folder of a population: what ``cf-train`` writes, and reads back to resume.

    RUN/population.json   the agents: name and full TrainConfig each
    RUN/run.json          preset, event files, command line, agent names
    RUN/split.json        the hashes of exactly the events trained, validated and tested on
    RUN/metrics.csv       one row per agent per evaluation (validation metrics; the test
                          metrics of each agent's selected row, scored once at the end)
    RUN/timing.csv        wall times per evaluation (kept apart: metrics.csv is reproducible)
    RUN/state.pt          everything needed to resume at the last finished episode
    RUN/summary.json      per agent: the selected row, its test metrics, its bar's verdict
    RUN/reward_curve.png  validation reward per evaluation, a line per agent
    AGENT/config.json, split.json, run.json, metrics.csv, timing.csv, best.pt, last.pt

AGENT is RUN itself for a single agent (the layout of a one-agent run is the same as
before populations), else RUN/agents/NAME: a complete run folder per agent, which
``cf-export --checkpoint AGENT/best.pt`` reads. Every file is written atomically.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.common.atomic import write_text_atomic
from runtime.data.budget import RowBudget
from runtime.data.split import Split
from runtime.scoring.metrics import METRIC_KEYS, TARGET_GAP_KEYS
from train.rl.checkpoint import CheckpointError, load_checkpoint, save_atomic
from train.rl.config import dumps
from train.rl.population import Population

POPULATION_FILE, RUN_FILE, SPLIT_FILE, CONFIG_FILE = "population.json", "run.json", "split.json", "config.json"
METRICS_FILE, TIMING_FILE, STATE_FILE, SUMMARY_FILE = "metrics.csv", "timing.csv", "state.pt", "summary.json"
BEST_FILE, LAST_FILE, INTERRUPTED_FILE, CURVE_FILE = "best.pt", "last.pt", "interrupted.pt", "reward_curve.png"

SCORED = (*METRIC_KEYS, *TARGET_GAP_KEYS)
METRIC_ROW_KEYS: tuple[str, ...] = (
    "agent", "episode", "eval", "env_steps", "updates",
    "explore_mean_step_reward", "explore_mean_f_ttc", "explore_mean_f_headway", "explore_mean_f_jerk",
    "explore_collisions",
    *(f"val_{k}" for k in SCORED), *(f"test_{k}" for k in SCORED),
    "string_peak_gain", "passes_bar", "selection_score", "best",
)
TIMING_KEYS: tuple[str, ...] = ("episode", "eval", "env_steps", "loop_wall_s", "eval_wall_s", "train_wall_s",
                                "env_steps_per_s")
"""``env_steps`` per agent; ``env_steps_per_s``: all agents' steps over ``loop_wall_s`` (the
learning loop, evaluations and file writes excluded)."""


def rows_to_csv(rows: Sequence[dict], keys: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(keys), lineterminator="\n", extrasaction="ignore", restval="")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


class RunFolder:
    def __init__(self, run_dir: str | Path, population: Population) -> None:
        self.dir, self.population = Path(run_dir), population

    def agent_dir(self, k: int) -> Path:
        return self.dir if self.population.k == 1 else self.dir / "agents" / self.population.names[k]

    def agent_dirs(self) -> list[Path]:
        return [self.agent_dir(k) for k in range(self.population.k)]

    @staticmethod
    def read_population(run_dir: str | Path) -> Population:
        """The population of a run folder to resume; CheckpointError (one line) for a file that is
        not one, or that asks for replay memories over the row budget (``runtime.data.budget``:
        all agents' rows together) before anything is allocated."""
        path = Path(run_dir) / POPULATION_FILE
        try:
            population = Population.from_json(json.loads(path.read_text(encoding="utf-8")))
        except (ValueError, TypeError, KeyError, AttributeError) as exc:  # JSONDecodeError is a ValueError
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise CheckpointError(f"{path}: not a population of this trainer: {first}") from None
        try:
            budget = RowBudget.of(None)
            budget.take(sum(c.replay_size for c in population.configs), str(path), "its replay memories need")
        except ValueError as exc:
            raise CheckpointError(str(exc)) from None
        return population

    def write_start(self, split: Split, run_info: dict[str, Any]) -> None:
        """population.json, config.json, split.json, run.json of the run and of every agent."""
        pop = self.population
        self.dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.dir / POPULATION_FILE, json.dumps(pop.to_json(), indent=1) + "\n")
        info = {**run_info, "agents": list(pop.names)}
        for k, d in enumerate(self.agent_dirs()):
            d.mkdir(parents=True, exist_ok=True)
            write_text_atomic(d / CONFIG_FILE, dumps(pop.configs[k]))
            split.save(d / SPLIT_FILE)
            own = {"preset": pop.preset_of(k)} if pop.preset_of(k) else {}
            write_text_atomic(d / RUN_FILE, json.dumps({**info, **own, "agent": pop.names[k]}, indent=1) + "\n")
        if pop.k > 1:
            split.save(self.dir / SPLIT_FILE)
            write_text_atomic(self.dir / RUN_FILE, json.dumps(info, indent=1) + "\n")

    def write_tables(self, rows: Sequence[dict], timings: Sequence[dict], agents: bool = True) -> None:
        """metrics.csv and timing.csv of the run, and (``agents``) each agent's own rows."""
        write_text_atomic(self.dir / METRICS_FILE, rows_to_csv(rows, METRIC_ROW_KEYS))
        write_text_atomic(self.dir / TIMING_FILE, rows_to_csv(timings, TIMING_KEYS))
        if agents and self.population.k > 1:
            for name, d in zip(self.population.names, self.agent_dirs()):
                write_text_atomic(d / METRICS_FILE, rows_to_csv([r for r in rows if r["agent"] == name],
                                                                METRIC_ROW_KEYS))
                write_text_atomic(d / TIMING_FILE, rows_to_csv(timings, TIMING_KEYS))

    def save_model(self, k: int, checkpoint: dict, which: str) -> Path:
        return save_atomic(checkpoint, self.agent_dir(k) / which)

    def save_state(self, state: dict) -> None:
        save_atomic(state, self.dir / STATE_FILE)

    def load_state(self) -> dict:
        return load_checkpoint(self.dir / STATE_FILE)

    def write_summary(self, summary: dict) -> None:
        write_text_atomic(self.dir / SUMMARY_FILE, json.dumps(summary, indent=1) + "\n")

    def plot(self, rows: Sequence[dict]) -> None:
        from train.rl.reward_curve import plot_reward_curve_rows  # matplotlib only when a run is written

        plot_reward_curve_rows(rows, self.dir / CURVE_FILE)
