"""The scenario suite's runs: every controller drives every family closed loop, with and without the
safety envelope, and is scored (``run_suite``)."""


from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.plant import PlantConfig
from runtime.safety.envelope import OPENPILOT_ACTUATOR_DELAY_S, EnvelopeConfig
from runtime.scenarios.maneuvers import maneuver_scores
from runtime.scenarios.suite import Family, envelope_for, score_runs
from runtime.scoring.reward import PERSONALITY_TARGET_GAP_S
from runtime.simulation import rollout
from train.evaluation.evaluate import StepProgress, make

PROG = "cf-scenarios"
DEFAULT_CONTROLLERS = ("ddpg", "acc", "idm", "mpc")
SUITE_PLANT = PlantConfig(actuator_delay_s=OPENPILOT_ACTUATOR_DELAY_S)
"""The simulated car of the suite: the actuator delay the envelope's response time covers."""
SETTINGS = ("off", "on")


PERSONALITY_CONTROLLERS = tuple(f"ddpg-{p}" for p in PERSONALITY_TARGET_GAP_S)
"""The shipped personality models as controllers of the suite (``ddpg-relaxed``: ``ddpg_relaxed.onnx``)."""


def make_named(name: str, model: Path | None):
    """A registered controller, or ``ddpg-<personality>``: the shipped model of that personality."""
    if name in PERSONALITY_CONTROLLERS:
        from runtime.controllers.onnx_policy import personality_model_path

        return make("ddpg", personality_model_path(name[len("ddpg-"):]))
    return make(name, model)


def family_plant(family: Family, base: PlantConfig) -> PlantConfig:
    """The command line's car with the family's sensor faults on top."""
    own = {f.name: getattr(family.plant, f.name) for f in dataclasses.fields(PlantConfig)
           if getattr(family.plant, f.name) != getattr(PlantConfig(), f.name)}
    return dataclasses.replace(base, **own)


def run_suite(families: Sequence[Family], controllers: Sequence[str], settings: Sequence[str],
              envelope: EnvelopeConfig, plant: PlantConfig, model: Path | None = None,
              progress: bool = True, told: bool = True) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """scores[family][controller][setting] (``SCORE_KEYS``) for every combination; ``told``: the
    envelope knows each family's sensor (``envelope_for``)."""
    from tqdm import tqdm

    built = {name: make_named(name, model) for name in controllers}  # fail before any work
    total = sum((max(e.steps for e in f.events) - 1) for f in families) * len(controllers) * len(settings)
    out: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    with tqdm(total=total, desc=PROG, unit="step", disable=not progress, leave=False) as bar:
        for fam in families:
            car = family_plant(fam, plant)
            guard = envelope_for(fam, envelope) if told else envelope
            out[fam.name] = {}
            for name in controllers:
                out[fam.name][name] = {}
                for setting in settings:
                    bar.set_description(f"{PROG} {fam.name} {name} {setting}")
                    done = bar.n
                    traj = rollout(StepProgress(built[name], bar), list(fam.events), envelope=guard
                                   if setting == "on" else None, plant=car, cruise=fam.cruise,
                                   set_speeds=fam.set_speeds)
                    scores = score_runs(traj, fam, guard)
                    if fam.cruise is not None:
                        scores |= maneuver_scores(traj)
                    out[fam.name][name][setting] = scores
                    bar.update(done + max(e.steps for e in fam.events) - 1 - bar.n)
    return out
