"""The checks that a frozen config dataclass of numbers makes in ``__post_init__``: every
number finite, some of them > 0 or >= 0, each failure a ``ValueError`` naming the field
(``PlantConfig.actuator_delay_s must be >= 0, got -1.0``)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import fields
from typing import Any


def check_numbers(config: Any, positive: Iterable[str] = (), non_negative: Iterable[str] = (),
                  not_numbers: Iterable[str] = ()) -> None:
    """Every field of ``config`` but ``not_numbers`` is a finite int or float; the fields in
    ``positive`` are > 0 and those in ``non_negative`` >= 0."""
    cls, skip = type(config).__name__, set(not_numbers)
    for f in fields(config):
        v = getattr(config, f.name)
        if f.name not in skip and not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise ValueError(f"{cls}.{f.name} must be a finite number, got {v!r}")
    for name in positive:
        if getattr(config, name) <= 0.0:
            raise ValueError(f"{cls}.{name} must be > 0, got {getattr(config, name)}")
    for name in non_negative:
        if getattr(config, name) < 0.0:
            raise ValueError(f"{cls}.{name} must be >= 0, got {getattr(config, name)}")
