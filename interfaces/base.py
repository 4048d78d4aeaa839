"""The protocol every source implements, in the spirit of python-can's ``BusABC``.

Each period the runtime loop calls ``read()`` once for the newest observation and
``send()`` once with the supervised command. A source is a context manager and closes
cleanly in a ``with`` block. Adding a source means adding one module, not editing the loop.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass


class ControllerState(enum.IntEnum):
    """Controller state sent with every command (also in the DBC)."""

    ACTIVE = 0
    """Policy command passed through."""
    FALLBACK = 1
    """Bad, stale or corrupt input: bounded deceleration ramp (runtime.supervisor)."""
    OVERRIDE = 2
    """Collision-avoidance override (optional, stopping-distance rule)."""


@dataclass(frozen=True)
class SensorReading:
    """One observation, as the source received it (values may be bad: the supervisor checks)."""

    spacing_m: float
    follower_speed_mps: float
    relative_speed_mps: float
    """Leader minus follower speed, m/s; positive: gap opening."""
    lead_valid: bool = True
    """The radar sees a leader."""
    fresh: bool = True
    """A new valid frame arrived this period (False: nothing new, the values are the last ones)."""
    fault: str | None = None
    """Why the frame was rejected this period: 'crc', 'counter', 'dlc', 'decode', ... (None: none)."""
    leader_speed_mps: float | None = None
    """Ground truth for logging where the source knows it (replay, vehicle sim)."""


@dataclass(frozen=True)
class Command:
    accel_mps2: float
    state: ControllerState = ControllerState.ACTIVE


class Source(ABC):
    """A sensor/actuator endpoint: observations in, acceleration commands out."""

    name: str = "source"

    @abstractmethod
    def read(self) -> SensorReading:
        """The observation for this period."""

    @abstractmethod
    def send(self, command: Command) -> None:
        """Deliver this period's command."""

    @property
    def finished(self) -> bool:
        """True when the source has nothing more to give (end of a replay)."""
        return False

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the source's resources; safe to call twice."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
