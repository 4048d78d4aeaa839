"""Sources by name, like ``can.Bus(interface=...)``: the loop never names a source class.

    open_source("replay", event=matrix)                   # closed-loop event replay
    open_source("vcan0", interface="socketcan")           # anything else: a CAN channel
    open_source("vcan0", interface="virtual")             # python-can's in-process bus

Adding a source is one module with a ``Source`` subclass and one line in ``SOURCES``
("module:Class", imported only when that source is opened, so listing names is cheap).
"""

from __future__ import annotations

import importlib
from typing import Any

from interfaces.base import Source

SOURCES: dict[str, str] = {
    "replay": "interfaces.replay:ReplaySource",
}
"""name -> "module:Class" of a Source; names not listed here are CAN channels."""
CAN_SOURCE = "interfaces.can_source:CanSource"
"""The source for every other name: ``CanSource(channel=name, **options)``."""


def _load(entry: str) -> type[Source]:
    module, _, attr = entry.partition(":")
    return getattr(importlib.import_module(module), attr)


def is_can_channel(name: str) -> bool:
    """True when ``name`` is not a registered source, so it is opened as a CAN channel."""
    return name not in SOURCES


def open_source(name: str, **options: Any) -> Source:
    """The source called ``name``, built with ``options``; unknown names open a CAN channel."""
    if not name:
        raise ValueError("empty source name; use 'replay' or a CAN channel such as vcan0")
    if name in SOURCES:
        return _load(SOURCES[name])(**options)
    return _load(CAN_SOURCE)(name, **options)
