"""A population: the agents trained together in lockstep, one ``TrainConfig`` and a name each.

Agents may differ in any field but the ``train.rl.config.STRUCTURAL`` ones. ``grid`` makes the
cartesian product of the values given per field (learning rates vary slowest, so agents
that share an Adam parameter group sit side by side).
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from train.rl.config import STRUCTURAL, TrainConfig, from_dict, to_dict

_SLOWEST = ("actor_lr", "critic_lr")


@dataclass(frozen=True)
class Population:
    configs: tuple[TrainConfig, ...]
    names: tuple[str, ...]
    presets: tuple[str, ...] = ()
    """The preset each agent started from, where known (``grid`` records it)."""

    def __post_init__(self) -> None:
        if not self.configs or len(self.configs) != len(self.names):
            raise ValueError("a population needs one name per config, and at least one agent")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"agent names must differ: {', '.join(self.names)}")
        for name in STRUCTURAL:
            values = {repr(getattr(c, name)) for c in self.configs}
            if len(values) > 1:
                raise ValueError(f"{name} must be the same for every agent of a population (it fixes the shape "
                                 f"or schedule shared by all); got {', '.join(sorted(values))}")

    @property
    def k(self) -> int:
        return len(self.configs)

    @classmethod
    def grid(cls, base: TrainConfig | Mapping[str, TrainConfig], values: Mapping[str, Sequence[Any]] | None = None
             ) -> Population:
        """One agent per combination of ``values`` (field -> values), the rest from ``base``; with
        several named bases (presets), that for each of them (names start with the preset's)."""
        bases = dict(base) if isinstance(base, Mapping) else {"": base}
        values = {k: list(v) for k, v in (values or {}).items()}
        order = sorted(values, key=lambda f: (f not in _SLOWEST, list(values).index(f)))
        varying = [f for f in order if len(values[f]) > 1]
        configs, names, presets = [], [], []
        for preset_name, cfg in bases.items():
            for combo in itertools.product(*(values[f] for f in order)):
                fields = dict(zip(order, combo))
                configs.append(dataclasses.replace(cfg, **fields))
                name = agent_name({f: fields[f] for f in varying}) if varying else f"seed{configs[-1].seed}"
                names.append(f"{preset_name}-{name}" if len(bases) > 1 else name)
                presets.append(preset_name)
        return cls(tuple(configs), tuple(names), tuple(presets) if any(presets) else ())

    def preset_of(self, k: int) -> str | None:
        return self.presets[k] if self.presets else None

    def to_json(self) -> dict:
        return {"agents": [{"name": n, "config": to_dict(c), **({"preset": self.preset_of(k)} if self.presets else {})}
                           for k, (n, c) in enumerate(zip(self.names, self.configs))]}

    @classmethod
    def from_json(cls, body: dict) -> Population:
        agents = body["agents"]
        presets = tuple(str(a["preset"]) for a in agents) if all("preset" in a for a in agents) else ()
        return cls(tuple(from_dict(a["config"]) for a in agents), tuple(a["name"] for a in agents), presets)


def agent_name(fields: Mapping[str, Any]) -> str:
    """A folder-safe name from the fields that vary: ``relaxed-seed3``, ``smooth100-jerk30-seed1``,
    ``actor_lr0.0003-seed2``, ``smooth_free_jerk_mps3=2-seed1``."""
    parts = []
    for f, v in fields.items():
        value = f"{v:g}" if isinstance(v, float) else str(v)
        short = f.removesuffix("_weight")
        parts.append(value if f in ("personality", "action") else f"{short}{'=' if short[-1].isdigit() else ''}{value}")
    return re.sub(r"[^A-Za-z0-9_.=-]", "_", "-".join(parts))
