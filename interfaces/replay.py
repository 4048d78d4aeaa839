"""Closed-loop replay of car-following events: the ``replay`` source.

The leader's speed comes from the event; the follower is moved from the commanded
acceleration by the project's one simulator (``runtime.simulation.BatchSimulator`` with
one slot), so a replay through the runtime drives exactly like ``rollout`` in training
and evaluation. Readings carry the simulator's float32 observation (what the policy was
trained on) and the true leader speed for logging.

One ``read()`` then one ``send()`` per period: ``send`` steps the simulator. The reading has no
lead (``lead_valid`` false) beyond the radar's 250 m (``runtime.contracts.RADAR_RANGE_M``), as the
vehicle simulator's radar, and in the event rows marked without one
(``runtime.data.events.no_lead_rows``). The source
is ``finished`` after the event's last data row or a collision (``collided``).

``PLUGIN`` registers it as ``cf-runtime --source replay`` (entry point ``cf.sources``): one
run per event chosen by ``--events`` / ``--event``. Its options are the simulated car's
(``runtime.plant``): ``--actuator-delay-s``, ``--actuator-lag-s``, ``--sensor-delay-s``,
``--gap-noise-m``, ``--relative-speed-noise-mps``, ``--noise-seed``; all off by default.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.contracts import (
    Command,
    Run,
    RunContext,
    SensorReading,
    Source,
    SourceOpenError,
    SourcePlugin,
)
from runtime.control_period import check_same_period
from runtime.data.events import Event
from runtime.plant import PlantConfig, add_plant_arguments, plant_from_args
from runtime.safety.driver import DriverScript
from runtime.simulation import BatchSimulator


class ReplaySource(Source):
    """One NGSIM (or scenario) event, replayed closed loop."""

    name = "replay"
    collisions_from = "vehicle"

    def __init__(self, event: Event | np.ndarray, label: str | None = None, plant: PlantConfig = PlantConfig(),
                 dt_s: float | None = None, driver: DriverScript | None = None) -> None:
        matrix = event.matrix if isinstance(event, Event) else np.asarray(event, dtype=np.float64)
        self._label = label or (f"{event.source}#{event.index}" if isinstance(event, Event) else "event")
        self._sim = BatchSimulator([matrix], n_slots=1, plant=plant, **({} if dt_s is None else {"dt_s": dt_s}))
        self._sim.load([0], [0])
        self.steps_total = int(len(matrix) - 1)
        """Commands the event takes (one per data row but the last)."""
        self._collided = False
        self._closed = False
        self._driver = driver
        if driver is not None:
            driver.reset()

    @property
    def label(self) -> str:
        return self._label

    @property
    def finished(self) -> bool:
        return self._closed or not bool(self._sim.active[0])

    @property
    def collided(self) -> bool:
        return self._collided

    @property
    def step_index(self) -> int:
        return int(self._sim.t[0])

    def read(self) -> SensorReading:
        obs = self._sim.observation()[0]
        return SensorReading(
            spacing_m=float(obs[0]),
            follower_speed_mps=float(obs[1]),
            relative_speed_mps=float(obs[2]),
            lead_valid=bool(self._sim.lead_valid()[0]),
            leader_speed_mps=float(self._sim.leader_speed_mps()[0]),
            driver=None if self._driver is None else self._driver.input(self.step_index),
        )

    def send(self, command: Command) -> None:
        if self.finished:
            return
        accel = command.accel_mps2 if self._driver is None else self._driver.pedal_accel_mps2(command.accel_mps2)
        res = self._sim.step(np.array([accel], dtype=np.float64))
        self._collided = self._collided or bool(res.terminated[0])

    def close(self) -> None:
        self._closed = True


def driver_script_from_args(args: Any, dt_s: float) -> DriverScript | None:
    """``--driver-script`` (None without it); SourceOpenError in one line when it cannot drive: no
    ``--set-speed`` (the driver's controls drive the cruise), or a file that is not a script."""
    if not getattr(args, "driver_script", None):
        return None
    if getattr(args, "set_speed", None) is None:
        raise SourceOpenError("--driver-script: needs --set-speed (the driver's controls drive the cruise)")
    try:
        return DriverScript.load(args.driver_script, dt_s)
    except ValueError as exc:
        raise SourceOpenError(f"--driver-script: {exc}") from None


class ReplayPlugin(SourcePlugin):
    """``--source replay``: every chosen event in turn, closed loop, in this process."""

    name = "replay"
    summary = ("drive the events closed loop in-process (--events files, else the NGSIM files, else the bundled "
               "scenarios); as fast as possible unless --realtime")

    def add_arguments(self, parser: Any) -> None:
        add_plant_arguments(parser)
        parser.add_argument("--driver-script", metavar="FILE.json",
                            help="a scripted driver (runtime.safety.driver.DriverScript): timed engage, cancel, resume, set "
                                 "speed, gap setting, brake and gas; needs --set-speed (the speed a first resume "
                                 "returns to); the car starts disengaged. With a CAN source and --with-vehicle-sim, "
                                 "the vehicle simulator's driver, sent as CF_DRIVER frames")

    def uses_events(self, args: Any) -> bool:
        return True

    def runs(self, name: str, args: Any, context: RunContext) -> Iterator[Run]:
        try:
            # an event is one data row per C.DT_S: a controller of another period would be stepped
            # against the leader's rows at the wrong times (refused, not resampled: docs/embedded.md)
            check_same_period(context.dt_s, C.DT_S, "--source replay")
            plant = plant_from_args(args, context.dt_s)
        except ValueError as exc:
            raise SourceOpenError(str(exc)) from None
        driver = driver_script_from_args(args, context.dt_s)
        for event in context.events():
            yield Run(ReplaySource(event, plant=plant, driver=driver), steps=event.steps - 1)


PLUGIN = ReplayPlugin()
