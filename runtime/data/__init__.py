"""Car-following event data: loading, validation, de-duplication and the train/test split.

Used by training, evaluation and the runtime's replay source, so it imports no torch.
"""

from runtime.data.events import (
    COLUMNS,
    Event,
    EventDataError,
    EventSet,
    event_hash,
    load_event_file,
    load_events,
)

__all__ = ["COLUMNS", "Event", "EventDataError", "EventSet", "event_hash", "load_event_file", "load_events"]
