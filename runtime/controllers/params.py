"""Dict and JSON round trips for the baselines' parameter dataclasses (ACC, IDM, MPC).

Each parameter class is a frozen dataclass of numbers that keeps its own validation in
``__post_init__``; this mixin only maps it to and from a dict of plain numbers and a JSON
file, the same way for all of them, so the tuned files written by
``train/calibration/baselines.py`` (``{"params": {...}, ...provenance}``) load everywhere alike.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import Field, fields
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from runtime.contracts import ControllerBase

P = TypeVar("P", bound="ParamsMixin")


def _number(f: Field, value: Any) -> int | float:
    # Fields annotated int (MPC's horizon) stay int; everything else is a float.
    return int(value) if f.type in ("int", int) else float(value)


class ParamsMixin:
    """``to_dict`` / ``from_dict`` / ``from_json`` for a dataclass of numeric fields."""

    KIND: ClassVar[str]
    """Short name of the controller ("ACC", "IDM", "MPC"), used in error messages."""

    def to_dict(self) -> dict[str, float]:
        return {f.name: _number(f, getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls: type[P], body: Mapping[str, Any]) -> P:
        """From field names (a ``"params"`` sub-dict is used if present); missing fields keep
        their defaults, unknown ones are refused."""
        if isinstance(body.get("params"), Mapping):
            body = body["params"]
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(body) - set(known))
        if unknown:
            raise ValueError(f"unknown {cls.KIND} parameter(s): {', '.join(unknown)}; "
                             f"expected some of {', '.join(sorted(known))}")
        return cls(**{k: _number(known[k], v) for k, v in body.items()})

    @classmethod
    def from_json(cls: type[P], path: str | Path) -> P:
        """From a JSON object holding the parameters, flat or under ``"params"``; every
        failure is a ValueError naming the file."""
        path = Path(path)
        try:
            body = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(body, dict):
                raise ValueError("a JSON object is expected")
            return cls.from_dict(body)
        except (OSError, ValueError, TypeError, RecursionError) as exc:  # JSONDecodeError is a ValueError; RecursionError: nested [[[...]]]
            raise ValueError(f"{path}: not an {cls.KIND} parameter file ({exc})") from None


class ParamsController(ControllerBase):
    """A controller defined by a parameter dataclass (``self.params``); a run summary
    records the parameters."""

    params: ParamsMixin

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), **self.params.to_dict()}
