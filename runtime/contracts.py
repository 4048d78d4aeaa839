"""The contracts between the parts of one control step, in one module of the lowest layer.

One period of the runtime loop (``runtime.loop.Loop``) moves these values, in this order::

    Source.read() -> SensorReading
        -> Supervisor.check_input(reading) -> InputVerdict
        -> Controller.act_one(*verdict.observation)            (only when the verdict allows)
        -> Supervisor.decide(raw_accel_mps2, verdict) -> Decision
        -> Source.send(Command)
        -> StepRecord -> StepLogger.log_step(record)

Everything here is plain data or an interface; nothing imports a concrete source,
controller or logger, so ``runtime/`` depends on no other folder (``tests/project/test_layering.py``).
Like python-can's ``BusABC``, the base classes declare the whole surface the loop uses and
give every optional part a default, so a new source or controller implements only what it has.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from runtime import constants as C


class ControllerState(enum.IntEnum):
    """Controller state sent with every command (also in the DBC's CONTROLLER_STATE)."""

    ACTIVE = 0
    """The controller's command passed through."""
    FALLBACK = 1
    """Bad, stale or corrupt input: bounded deceleration ramp (runtime.safety.supervisor)."""
    OVERRIDE = 2
    """Collision avoidance: the safety envelope (runtime.safety.envelope), or the optional stopping-distance rule."""
    DISENGAGED = 3
    """The driver disengaged the cruise control (runtime.safety.driver): no command of its own (0 m/s^2); the
    driver drives. Only with the driver's controls."""


RADAR_RANGE_M = 250.0
"""The radar's range: beyond it a source reports no lead (``lead_valid`` false), as the DBC's
LEAD_VALID does; the DBC's GAP_M range and the supervisor's ``max_spacing_m``."""


@dataclass(frozen=True)
class SensorReading:
    """One observation, as the source received it (values may be bad: the supervisor checks)."""

    spacing_m: float
    follower_speed_mps: float
    relative_speed_mps: float
    """Leader minus follower speed, m/s; positive: gap opening."""
    lead_valid: bool = True
    """The radar sees a leader (none beyond ``RADAR_RANGE_M``)."""
    fresh: bool = True
    """A new valid frame arrived this period (False: nothing new, the values are the last ones)."""
    fault: str | None = None
    """Why the frame was rejected this period: 'crc', 'counter', 'dlc', 'stale_age', ... (None: none); the
    names the sources give are listed in train.export.codegen_c.FAULT_NAMES."""
    leader_speed_mps: float | None = None
    """Ground truth for logging where the source knows it (replay, vehicle sim)."""
    driver: Any = None
    """The driver's controls this period (``runtime.safety.driver.DriverInput``), where the source has a driver."""

    @property
    def observation(self) -> Observation:
        """(spacing_m, follower_speed_mps, relative_speed_mps), the controller's input order."""
        return (float(self.spacing_m), float(self.follower_speed_mps), float(self.relative_speed_mps))


Observation = tuple[float, float, float]
"""(spacing_m, follower_speed_mps, relative_speed_mps): the one input order of every controller."""

SOURCE_ERROR_FAULT = "source_error"
"""The ``SensorReading.fault`` of a period whose ``Source.read`` raised (the loop's, and the C loop's)."""


@dataclass(frozen=True)
class Command:
    """What the runtime sends to the actuator each period."""

    accel_mps2: float
    state: ControllerState = ControllerState.ACTIVE


@dataclass(frozen=True)
class InputVerdict:
    """The supervisor's judgement of one reading (``Supervisor.check_input``), handed to
    ``Supervisor.decide`` the same period: nothing passes between the two calls but this."""

    observation: Observation | None
    """What the controller may act on this period (None: do not run it)."""
    reason: str | None
    """The input rule that fired (None: the input is usable or merely recovering)."""
    lead_valid: bool = True
    """The observation has a lead (False, with cruise control only: the radar sees none, and the
    observation's gap is a stand-in at the radar's range)."""


@dataclass(frozen=True)
class Decision:
    """What the supervisor sends this period, and why."""

    accel_mps2: float
    state: ControllerState
    reason: str | None
    """The rule that fired this period (None: the controller's command passed through)."""


# --- sources -----------------------------------------------------------------------------------
class Source(ABC):
    """A sensor/actuator endpoint: observations in, acceleration commands out.

    Each period the loop calls :meth:`read` once for the newest observation and :meth:`send`
    once with the supervised command. A source is a context manager and :meth:`close` is
    idempotent. ``finished`` ends a run (a replay at its last row); ``collided`` says whether
    the source saw a collision that the loop's readings cannot show; ``summary`` adds the
    source's own counters to the run summary.
    """

    name: str = "source"
    """Short name of the kind of source ('replay', 'can:vcan0')."""
    collisions_from: str = "sensors"
    """Where the run's collision count comes from: ``"sensors"`` (the readings the loop sees,
    which a forged or faulty sensor frame can hide) or ``"vehicle"`` (the source moves the
    vehicle itself and knows its true gap, as a replay does)."""

    @abstractmethod
    def read(self) -> SensorReading:
        """The observation for this period."""

    @abstractmethod
    def send(self, command: Command) -> None:
        """Deliver this period's command."""

    @property
    def label(self) -> str:
        """What this run drives, for logs (an event name, a channel)."""
        return self.name

    @property
    def finished(self) -> bool:
        """True when the source has nothing more to give (end of a replay)."""
        return False

    @property
    def collided(self) -> bool:
        """True when the source knows the follower reached the leader in this run."""
        return False

    def summary(self) -> dict[str, Any] | None:
        """The source's counters for the run summary (None: nothing to add)."""
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the source's resources; safe to call twice."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Peer(Protocol):
    """Something stepped once per period inside the loop's process (the vehicle simulator)."""

    @property
    def finished(self) -> bool: ...

    def step(self) -> object: ...

    def summary(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


class SourceOpenError(Exception):
    """A source cannot be opened or its options are wrong: one line naming the option (the
    command line prints it and exits with status 2)."""


@dataclass
class Run:
    """One run of a source plugin: the loop drives ``source`` until it is finished (or
    ``stop()`` says so), stepping ``peers`` (name -> peer, e.g. the in-process vehicle
    simulator) once per period. ``steps`` is the expected length, for progress bars."""

    source: Source
    peers: dict[str, Peer] = field(default_factory=dict)
    steps: int | None = None
    stop: Callable[[], bool] | None = None


@dataclass(frozen=True)
class RunContext:
    """What a source plugin gets from the command line beside its own options."""

    dt_s: float
    """The control period (the controller's), by the one rule (``runtime.control_period``)."""
    events: Callable[[], Sequence[Any]]
    """The events chosen by ``--events`` / ``--event`` (``runtime.data.selection``), loaded on
    first call; only sources that replay or simulate events call it."""

    def __post_init__(self) -> None:
        from runtime.control_period import check_dt_s

        check_dt_s(self.dt_s, "the control period")


class SourcePlugin(ABC):
    """A kind of source, as registered in the ``cf.sources`` entry-point group.

    The plugin declares its own command-line options and builds its runs from them, so
    ``cf-runtime`` knows no source: it asks the registry (``runtime.plugins``) for the one
    named by ``--source``. ``accepts_name`` lets a plugin take names it was not registered
    under (the CAN plugin takes channel names such as vcan0).
    """

    name: str
    """The registered name (``--source NAME``)."""
    summary: str
    """One line for ``cf-runtime --help``."""
    realtime_by_default: bool = False
    """Pace at the control rate unless --fast is given (a real bus); else as fast as possible."""
    borrowed_options: tuple[str, ...] = ()
    """Options another source declares that this one reads too (the CAN source's vehicle simulator
    drives the replay source's ``--driver-script``); the others of other sources are refused."""

    def add_arguments(self, parser: Any) -> None:  # noqa: B027 - optional hook
        """Add this source's options: ``parser.add_argument`` is argparse's (an argument group
        of ``cf-runtime``'s parser; options of a source that is not chosen are refused)."""

    def accepts_name(self, name: str, args: Any) -> bool:
        """True when ``--source name`` (not a registered name) means this kind of source."""
        return False

    def uses_events(self, args: Any) -> bool:
        """True when the runs will call ``RunContext.events`` (so ``--events/--event`` apply)."""
        return False

    @abstractmethod
    def runs(self, name: str, args: Any, context: RunContext) -> Iterator[Run]:
        """The runs to drive, one after the other; raise SourceOpenError for bad options."""


# --- controllers ---------------------------------------------------------------------------------
@runtime_checkable
class Controller(Protocol):
    """Everything the loop, the simulator and evaluation use of a controller.

    ``act(obs)`` takes (N, 3) float32 rows (spacing_m, follower_speed_mps,
    relative_speed_mps) and returns (N,) accelerations in m/s^2; ``act_one`` is the same for
    one state, the runtime's per-period path. ``reset(n)`` is called before a rollout of
    ``n`` followers (for controllers that keep state). ``dt_s`` is the period the controller
    was made for. ``describe()`` is what a run summary records about it.
    """

    name: str
    dt_s: float

    def reset(self, n: int) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...

    def act_one(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float) -> float: ...

    def describe(self) -> dict[str, Any]: ...


class ControllerBase:
    """Defaults for the :class:`Controller` surface: a subclass implements ``act`` (and
    overrides ``act_one`` where a one-state path is faster)."""

    name: str = "controller"
    dt_s: float = C.DT_S

    def reset(self, n: int) -> None:  # noqa: B027 - optional hook
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def act_one(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float) -> float:
        obs = np.array([[spacing_m, follower_speed_mps, relative_speed_mps]], dtype=np.float32)
        return float(np.asarray(self.act(obs)).reshape(-1)[0])

    def describe(self) -> dict[str, Any]:
        return {"controller": self.name, "dt_s": self.dt_s}


# --- logging -------------------------------------------------------------------------------------
class StepRecord(NamedTuple):
    """One period as the loop saw it, handed to a :class:`StepLogger` (named fields, SI units;
    NaN where a value is unknown, e.g. the raw command of a period the controller did not run)."""

    step: int
    """The loop's step count, over all runs of one ``Loop``."""
    follower_speed_mps: float
    leader_speed_mps: float
    relative_speed_mps: float
    spacing_m: float
    accel_raw_mps2: float
    """The controller's own command (NaN: not run this period)."""
    accel_command_mps2: float
    """The supervised command sent."""
    jerk_mps3: float
    """Of the sent command, against the previous period's."""
    state: int
    """``ControllerState`` of the command."""
    compute_ms: float
    """Read + check + control + decide + send, wall clock."""
    controller_ms: float
    """The controller call alone."""
    period_ms: float
    """Wake-up to wake-up (NaN on a run's first step)."""


class StepLogger(Protocol):
    """Where the loop sends each :class:`StepRecord` (Rerun: ``runtime.rerun_log.RerunLog``)."""

    flush_s_total: float
    """Wall time spent handing rows to the sinks."""

    def log_step(self, record: StepRecord) -> None: ...

    def text(self, step: int, entity: str, message: str, level: str = "INFO") -> None: ...

    def close(self) -> None: ...

