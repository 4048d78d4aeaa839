"""The sweep file of ``cf-sweep``: what it may hold, checked whole before Ray starts.

    name: tiny                         # experiment name (folder DIR/tune/NAME)
    preset: fast                       # train.rl.config preset of every trial (or sweep it in space)
    events: [a.csv, b.mat]             # event files, relative to this file; default: the NGSIM files
    max_events: 24                     # use only the first N distinct events (tiny sweeps)
    search:
      algorithm: grid                  # grid | random | optuna (optuna must be installed)
      num_samples: 1                   # grid: repeats of the grid; random/optuna: trials
      seed: 0                          # seed of the search algorithm
      scheduler: fifo                  # fifo | asha (stops weak trials early, on validation)
      grace_period: 1                  # asha: evaluations before a trial may be stopped
      reduction_factor: 2              # asha: keep 1 of this many at each rung
    space:                             # what varies between trials
      seed: [1, 2]                     # a list: every value (grid) or one drawn per trial (random, optuna)
      actor_lr: {loguniform: [1.0e-5, 1.0e-3]}
      batch_size: {choice: [32, 64]}   # also: uniform [lo, hi], randint [lo, hi) and grid [values]
      personality: [paper]
    fixed:                             # training-config fields held by every trial
      episodes: 2
    resources: {cpus_per_trial: 1, gpus_per_trial: 0}
    max_concurrent: 2

Sweepable keys are ``seed``, ``preset``, ``personality`` and the training config's fields, as
the trainer adapter (``train.sweep.trial``) lists them; nothing here knows the trainer. Every
mistake is one ``SweepConfigError`` naming the key (``space.actor_lr``) and what is wrong.
"""

from __future__ import annotations

import importlib.util
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from train.sweep import trial as sweep_trial

ALGORITHMS = ("grid", "random", "optuna")
SCHEDULERS = ("fifo", "asha")
RANGES = ("uniform", "loguniform", "randint")
"""Sampled ranges: ``[low, high]`` (``randint``: high excluded)."""
LISTS = ("choice", "grid")
"""Explicit list forms: ``choice`` draws one value per trial, ``grid`` runs every value."""
TOP_KEYS = ("name", "preset", "events", "max_events", "search", "space", "fixed", "resources", "max_concurrent")
SEARCH_KEYS = ("algorithm", "num_samples", "seed", "scheduler", "grace_period", "reduction_factor")
RESOURCE_KEYS = ("cpus_per_trial", "gpus_per_trial")
IDENTITY_KEYS = ("seed", "preset", "personality")
"""Columns every results row has, swept or not (then the swept hyperparameters)."""


class SweepConfigError(ValueError):
    """A bad sweep file; ``key`` is the dotted key at fault (or the file itself)."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


@dataclass(frozen=True)
class Param:
    """One swept key: ``kind`` is "list" (a plain list), one of ``LISTS`` or one of ``RANGES``."""

    name: str
    kind: str
    values: tuple[Any, ...]
    """The values of a list kind; ``(low, high)`` of a range."""


@dataclass(frozen=True)
class SweepConfig:
    name: str
    space: tuple[Param, ...]
    fixed: dict[str, Any]
    """Every trial's values of the keys not swept: preset, personality, seed and config fields."""
    events: tuple[Path, ...] | None
    max_events: int | None
    algorithm: str = "grid"
    num_samples: int = 1
    search_seed: int = 0
    scheduler: str = "fifo"
    grace_period: int = 1
    reduction_factor: int = 2
    cpus_per_trial: float = 1.0
    gpus_per_trial: float = 0.0
    max_concurrent: int | None = None
    canonical: dict[str, Any] = field(default_factory=dict, compare=False)
    """What decides the trials' results (everything but resources and concurrency): a resumed
    sweep must have the same."""

    @property
    def swept_hyperparameters(self) -> tuple[str, ...]:
        """Swept keys other than seed, preset and personality, in the file's order."""
        return tuple(p.name for p in self.space if p.name not in IDENTITY_KEYS)

    @property
    def columns(self) -> tuple[str, ...]:
        """The parameter columns of the results table."""
        return (*IDENTITY_KEYS, *self.swept_hyperparameters)


def _err(key: str, message: str) -> SweepConfigError:
    return SweepConfigError(key, message)


def _mapping(body: Any, key: str, allowed: tuple[str, ...] | None = None) -> dict[str, Any]:
    if body is None:
        return {}
    if not isinstance(body, dict):
        raise _err(key, f"must be a mapping, got {type(body).__name__}")
    for k in body:
        if not isinstance(k, str):
            raise _err(key, f"key {k!r} is not a name")
        if allowed is not None and k not in allowed:
            raise _err(f"{key}.{k}" if key else k, f"unknown key; choose from {', '.join(allowed)}")
    return body


def _int(value: Any, key: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _err(key, f"must be an integer >= {minimum}, got {value!r}")
    return value


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _err(key, f"must be a finite number, got {value!r}")
    return float(value)


def check_value(name: str, value: Any, key: str) -> Any:
    """``value`` as a valid value of sweepable key ``name`` (a ``SweepConfigError`` otherwise)."""
    if name == "preset":
        if value not in sweep_trial.presets():
            raise _err(key, f"unknown preset {value!r}; choose from {', '.join(sweep_trial.presets())}")
        return value
    if name == "personality":
        available = sweep_trial.personalities()
        if value not in available:
            raise _err(key, f"personality {value!r} is not available; choose from {', '.join(available)}")
        return value
    kind = sweep_trial.field_kinds()[name]
    choices = sweep_trial.FIELD_CHOICES.get(name)
    if kind == "bool":
        if not isinstance(value, bool):
            raise _err(key, f"must be true or false, got {value!r}")
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise _err(key, f"must be an integer, got {value!r}")
    elif kind == "float":
        value = _number(value, key)
    elif kind == "str":
        if not isinstance(value, str):
            raise _err(key, f"must be a string, got {value!r}")
    elif kind.startswith("vector"):
        n = int(kind[len("vector"):])
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise _err(key, f"must be a list of {n} numbers, got {value!r}")
        value = [_number(v, key) for v in value]
    if choices is not None and value not in choices:
        raise _err(key, f"must be one of {', '.join(map(str, choices))}, got {value!r}")
    return value


def _check_name(name: str, key: str) -> None:
    if name in sweep_trial.NOT_SWEEPABLE:
        raise _err(key, f"cannot be set in a sweep: {sweep_trial.NOT_SWEEPABLE[name]}")
    known = (*IDENTITY_KEYS, *sweep_trial.field_kinds())
    if name not in known:
        raise _err(key, f"unknown key; choose from {', '.join(known)}")


def _param(name: str, spec: Any, algorithm: str) -> Param:
    key = f"space.{name}"
    _check_name(name, key)
    if isinstance(spec, list):
        kind, values = "list", spec
    elif isinstance(spec, dict) and len(spec) == 1:
        kind, values = next(iter(spec.items()))
        if kind not in LISTS + RANGES:
            raise _err(key, f"unknown form {kind!r}; use a list, or one of {', '.join(LISTS + RANGES)}")
        if not isinstance(values, list):
            raise _err(key, f"{kind} needs a list, got {values!r}")
    else:
        raise _err(key, "must be a list of values or a mapping with one of "
                        f"{', '.join(LISTS + RANGES)}, got {spec!r}")
    if kind in RANGES:
        field_kind = sweep_trial.field_kinds().get(name)
        want = "int" if kind == "randint" else "float"
        if field_kind != want:
            raise _err(key, f"{kind} needs a{'n integer' if want == 'int' else ' real-valued'} field"
                            f"{'; use randint' if field_kind == 'int' else ''}")
        if len(values) != 2:
            raise _err(key, f"{kind} needs [low, high], got {values!r}")
        low, high = (check_value(name, v, key) for v in values)
        if not low < high:
            raise _err(key, f"{kind} needs low < high, got [{low}, {high}]")
        if kind == "loguniform" and low <= 0:
            raise _err(key, f"loguniform needs low > 0, got {low}")
        if algorithm == "grid":
            raise _err(key, f"a {kind} range cannot be gridded; give a list, or use search.algorithm random or optuna")
        return Param(name, kind, (low, high))
    if not values:
        raise _err(key, "needs at least one value")
    if kind == "grid" and algorithm == "optuna":
        raise _err(key, "optuna does not grid; give a list or a choice")
    if kind == "choice" and algorithm == "grid":
        raise _err(key, "the grid algorithm runs every value; give a list, or use search.algorithm random or optuna")
    if algorithm == "optuna" and name in sweep_trial.field_kinds() and \
            sweep_trial.field_kinds()[name].startswith("vector"):
        raise _err(key, "optuna chooses among single values only; sweep this field with grid or random")
    checked = tuple(check_value(name, v, f"{key}[{i}]") for i, v in enumerate(values))
    if len({json.dumps(v) for v in checked}) != len(checked):
        raise _err(key, f"lists a value twice: {list(checked)}")
    return Param(name, kind, checked)


def parse(body: Any, base_dir: Path) -> SweepConfig:
    """A checked ``SweepConfig`` from the sweep file's parsed YAML; ``base_dir`` resolves ``events``."""
    top = _mapping(body, "", TOP_KEYS)
    search = _mapping(top.get("search"), "search", SEARCH_KEYS)
    algorithm = search.get("algorithm", "grid")
    if algorithm not in ALGORITHMS:
        raise _err("search.algorithm", f"unknown algorithm {algorithm!r}; choose from {', '.join(ALGORITHMS)}")
    if algorithm == "optuna" and importlib.util.find_spec("optuna") is None:
        raise _err("search.algorithm", "optuna is not installed (pip install optuna)")
    scheduler = search.get("scheduler", "fifo")
    if scheduler not in SCHEDULERS:
        raise _err("search.scheduler", f"unknown scheduler {scheduler!r}; choose from {', '.join(SCHEDULERS)}")
    space_body = _mapping(top.get("space"), "space")
    if not space_body:
        raise _err("space", "is empty: a sweep needs at least one swept key")
    space = tuple(_param(name, spec, algorithm) for name, spec in space_body.items())

    fixed_body = _mapping(top.get("fixed"), "fixed")
    fixed: dict[str, Any] = {}
    for name, value in fixed_body.items():
        _check_name(name, f"fixed.{name}")
        if name in IDENTITY_KEYS:
            raise _err(f"fixed.{name}", f"give {name} at the top level or in space, not in fixed")
        if name in space_body:
            raise _err(f"fixed.{name}", "is also swept in space")
        fixed[name] = check_value(name, value, f"fixed.{name}")
    for name in ("preset", "seed"):
        if name in top and name in space_body:
            raise _err(name, f"is also swept in space.{name}")
    if "preset" not in space_body:
        fixed["preset"] = check_value("preset", top.get("preset", sweep_trial.DEFAULT_PRESET), "preset")
    if "personality" not in space_body:
        fixed["personality"] = sweep_trial.DEFAULT_PERSONALITY
    if "seed" not in space_body and "seed" in top:
        fixed["seed"] = check_value("seed", top["seed"], "seed")

    events = top.get("events")
    if events is not None:
        if isinstance(events, str):
            events = [events]
        if not isinstance(events, list) or not events or not all(isinstance(e, str) for e in events):
            raise _err("events", f"must be a file name or a list of them, got {events!r}")
        paths = tuple((base_dir / e).resolve() for e in events)
        for p in paths:
            if not p.is_file():
                raise _err("events", f"{p}: no such event file")
        events = paths
    max_events = top.get("max_events")
    if max_events is not None:
        max_events = _int(max_events, "max_events", sweep_trial.MIN_EVENTS)
    resources = _mapping(top.get("resources"), "resources", RESOURCE_KEYS)
    cpus = _number(resources.get("cpus_per_trial", 1), "resources.cpus_per_trial")
    gpus = _number(resources.get("gpus_per_trial", 0), "resources.gpus_per_trial")
    check_resources(cpus, gpus, "resources.cpus_per_trial", "resources.gpus_per_trial")
    max_concurrent = top.get("max_concurrent")
    if max_concurrent is not None:
        max_concurrent = _int(max_concurrent, "max_concurrent", 1)
    name = top.get("name", "sweep")
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_." for c in name):
        raise _err("name", f"must be a folder-safe name (letters, digits, - _ .), got {name!r}")

    cfg = SweepConfig(
        name=name, space=space, fixed=fixed, events=events, max_events=max_events, algorithm=algorithm,
        num_samples=_int(search.get("num_samples", 1), "search.num_samples", 1),
        search_seed=_int(search.get("seed", 0), "search.seed", 0), scheduler=scheduler,
        grace_period=_int(search.get("grace_period", 1), "search.grace_period", 1),
        reduction_factor=_int(search.get("reduction_factor", 2), "search.reduction_factor", 2),
        cpus_per_trial=cpus, gpus_per_trial=gpus, max_concurrent=max_concurrent,
    )
    canonical = {
        "name": cfg.name, "space": [[p.name, p.kind, list(p.values)] for p in space], "fixed": fixed,
        "events": [str(p) for p in events] if events else None, "max_events": max_events,
        "search": {"algorithm": algorithm, "num_samples": cfg.num_samples, "seed": cfg.search_seed,
                   "scheduler": scheduler, "grace_period": cfg.grace_period,
                   "reduction_factor": cfg.reduction_factor},
    }
    return SweepConfig(**{**cfg.__dict__, "canonical": canonical})


def check_resources(cpus: float, gpus: float, cpu_key: str, gpu_key: str) -> None:
    if not cpus > 0:
        raise _err(cpu_key, f"must be > 0, got {cpus:g}")
    if gpus < 0 or (gpus > 1 and not float(gpus).is_integer()):
        raise _err(gpu_key, f"must be a fraction in [0, 1] or a whole number of GPUs, got {gpus:g}")


def load(path: str | Path) -> SweepConfig:
    """Read and check a sweep file (YAML); every problem is a ``SweepConfigError``."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SweepConfigError(str(path), f"cannot read the sweep file ({exc.strerror or exc})") from None
    try:
        body = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise SweepConfigError(str(path), f"not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(body, dict):
        raise SweepConfigError(str(path), "must hold a mapping (name, space, fixed, ...)")
    return parse(body, path.resolve().parent)
