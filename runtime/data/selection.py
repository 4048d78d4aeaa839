"""Which events a command drives: the one home of "the files given, else the NGSIM files,
else the bundled scenarios", and of ``--event INDEX|all``.

``cf-runtime``, ``cf-vehicle-sim`` and the runtime benchmark all choose their events here,
so they fall back the same way and say so the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from runtime.data.events import Event, load_events
from runtime.data.ngsim import NGSIM_FILES, default_data_dir, default_event_files


@dataclass(frozen=True)
class EventChoice:
    """The events chosen, what they are, and the note to print when it is a fallback."""

    events: list[Event]
    description: str
    note: str | None = None
    """Set when the NGSIM files were missing and the bundled scenarios are driven instead."""


def choose_events(files: Sequence[str | Path] | None = None, max_rows: int | None = None) -> EventChoice:
    """``files`` when given (``EventDataError`` / ``FileNotFoundError`` if unreadable), else the
    NGSIM files of the data folder, else the bundled scenarios (with a note saying so).
    ``max_rows``: the rows the files may declare (``runtime.data.budget``; None: its default)."""
    if files:
        return EventChoice(list(load_events(files, max_rows).events), ", ".join(str(f) for f in files))
    found = default_event_files()
    if len(found) == len(NGSIM_FILES):
        return EventChoice(list(load_events(found, max_rows).events), f"NGSIM ({default_data_dir()})")
    from runtime.scenarios import SCENARIOS, scenario_events

    note = (f"NGSIM event files not found in {default_data_dir()} (run `cf-data download`); running the "
            f"{len(SCENARIOS)} bundled scenarios instead: {', '.join(SCENARIOS)}")
    return EventChoice(scenario_events(), "bundled scenarios", note)


def select_events(events: Sequence[Event], which: str | int | None) -> list[int]:
    """Indices of ``--event``: 'all' (or None) for every event in order, else one index
    (negative counts from the end). ValueError names the allowed range."""
    if which is None or which == "all":
        return list(range(len(events)))
    try:
        i = int(which)
    except ValueError:
        raise ValueError(f"expected an index or 'all', got {which!r}") from None
    if not -len(events) <= i < len(events):
        raise ValueError(f"index {i} out of range; {len(events)} events loaded (0..{len(events) - 1})")
    return [i % len(events)]
