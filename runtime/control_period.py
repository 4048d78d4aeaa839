"""The one rule for a control period (``dt_s``), wherever one enters the runtime.

A period comes from an ONNX model's metadata (``runtime.controllers.onnx_policy``), from the
generated C's header (``CF_DT_S``, read by ``ddpg-c``), from the model the C generator reads
(``train.export.codegen_c``) and, through ``runtime.contracts.RunContext``, into every source.
All of them call :func:`parse_dt_s` (text) or :func:`check_dt_s` (a number), so a period that
one part accepts is accepted by all, with the same message:

* text is a plain ASCII decimal, ``[0-9]+(.[0-9]+)?``: no sign, exponent, spaces, ``nan`` or
  full-width digits (Python's ``float`` takes all of those; a model's metadata is not Python);
* the number is finite and within ``[DT_MIN_S, DT_MAX_S]``.
"""

from __future__ import annotations

import math
import re

DT_MIN_S = 0.001
DT_MAX_S = 1.0
"""Control periods a model may declare: 1 kHz to 1 Hz. Outside, the loop's pacing and the
supervisor's ramps (per-period steps) stop meaning what they say, and the C's per-period
constants (the envelope's history, ``1 / dt``) stop being small finite numbers."""

PLAIN_DECIMAL = re.compile(r"[0-9]+(\.[0-9]+)?")
"""A plain ASCII decimal (``re.fullmatch``): ``0.1``, ``1``, ``0.025``; not ``1e-3``, ``.1``, `` 0.1``."""

RULE_TEXT = f"a plain decimal number of seconds within [{DT_MIN_S}, {DT_MAX_S}]"


class PeriodError(ValueError):
    """A control period outside the rule; the message names where it came from."""


def check_dt_s(value: float, where: str = "dt_s") -> float:
    """``value`` as a float when it is a finite number within [DT_MIN_S, DT_MAX_S]; else PeriodError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PeriodError(f"{where}: control period {value!r} is not a number ({RULE_TEXT})")
    dt = float(value)
    if not (math.isfinite(dt) and DT_MIN_S <= dt <= DT_MAX_S):
        raise PeriodError(f"{where}: control period {dt!r} s is out of range ({RULE_TEXT})")
    return dt


def parse_dt_s(text: str, where: str = "dt_s") -> float:
    """The period written as ``text``; PeriodError unless it is a plain decimal within the range."""
    if not isinstance(text, str) or PLAIN_DECIMAL.fullmatch(text) is None:
        shown = text if isinstance(text, str) and len(text) <= 40 else f"{str(text)[:40]}..."
        raise PeriodError(f"{where}: control period {shown!r} is not {RULE_TEXT}")
    return check_dt_s(float(text), where)


def dt_text(dt_s: float) -> str:
    """A period that passed the rule, as the plain decimal that reads back as the same float32
    (``0.1``): what the generated C writes as ``CF_DT_S`` and ``parse_dt_s`` reads again."""
    import numpy as np

    f = np.float32(check_dt_s(dt_s))
    text = np.format_float_positional(f, unique=True, trim="-")
    if "." not in text:
        text += ".0"
    assert PLAIN_DECIMAL.fullmatch(text) and np.float32(text) == f, (dt_s, text)
    return text


def check_same_period(dt_s: float, own_dt_s: float, where: str) -> None:
    """PeriodError unless ``dt_s`` (the controller's) is ``own_dt_s`` (a source's own period)."""
    check_dt_s(dt_s, where)
    if float(dt_s) != float(own_dt_s):
        raise PeriodError(f"{where}: the controller's period {dt_s!r} s differs from this source's {own_dt_s!r} s")
