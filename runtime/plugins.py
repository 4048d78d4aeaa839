"""Plugins by name, the way python-can finds its interfaces: entry-point groups.

    [project.entry-points."cf.sources"]        name = "module:PLUGIN"     (a SourcePlugin)
    [project.entry-points."cf.controllers"]    name = "module:factory"    (-> a Controller)

This project declares its own sources and controllers in its ``pyproject.toml``; a third-
party package adds one by declaring an entry point in the same group, without editing this
project. Names are listed without importing anything (``registered``); a plugin's module is
imported only when it is loaded. An unknown name is an error that lists the known ones,
never a guess.
"""

from __future__ import annotations

from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points

SOURCES_GROUP = "cf.sources"
CONTROLLERS_GROUP = "cf.controllers"


class UnknownPluginError(ValueError):
    """No plugin of that name in the group; the message lists the registered names."""


@lru_cache(maxsize=None)
def registered(group: str) -> dict[str, EntryPoint]:
    """name -> entry point of every plugin installed in ``group`` (first one wins on a clash)."""
    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=group):
        found.setdefault(ep.name, ep)
    return found


def names(group: str) -> list[str]:
    """The registered names of ``group``, sorted."""
    return sorted(registered(group))


def load(group: str, name: str, what: str = "plugin") -> object:
    """The object the entry point ``name`` of ``group`` names (imports its module)."""
    eps = registered(group)
    if name not in eps:
        known = ", ".join(names(group)) or "none (is the cf-velocity-control package installed? pip install -e .)"
        raise UnknownPluginError(f"unknown {what} {name!r}; registered: {known}")
    return eps[name].load()
