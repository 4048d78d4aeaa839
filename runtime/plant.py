"""What the simulated car does with a command, and what its sensors report: the plant model.

The paper's plant is ideal: the commanded acceleration acts over the next period at once,
and the controller sees the true gap, speed and relative speed. ``PlantConfig`` adds what a
real car has, each off by default (so the default plant is the paper's):

* **Command bounds** ``[accel_min_mps2, accel_max_mps2]`` = [-8, 3] m/s^2: the actuator
  takes the safety envelope's emergency braking (``runtime.safety.envelope``), below the policy's
  own [-3, 3]. Every controller clips its own output to [-3, 3]; only the envelope goes lower.
* **Actuator delay** ``actuator_delay_s`` = d: the command sent at step k acts over
  [k dt + d, (k+1) dt + d]. With d = (m + f) dt (m whole periods, 0 <= f < 1) the
  acceleration over period t is therefore ``f * c[t-m-1] + (1-f) * c[t-m]``: the exact
  velocity change of the delayed zero-order hold, applied as one constant acceleration
  (the kinematic update takes one per period). Before the first command the pipeline
  holds the event's initial acceleration (the simulator's ``accel_prev_mps2``).
* **First-order lag** ``actuator_lag_s`` = tau (after the delay): the applied
  acceleration moves toward the delayed command by ``alpha = 1 - exp(-dt / tau)`` of the
  difference each period (the exact step response of a first-order lag sampled at dt).
* **Sensor delay** ``sensor_delay_s`` (a whole number of periods): the reading at step t
  is the true state of step t - n.
* **Radar range** ``radar_range_m`` = 250 m: beyond it the sensor reports no lead
  (``lead_valid`` false), as the CAN radar does (the DBC's GAP_M range); so does an event row
  marked without a lead (``runtime.data.events.no_lead_rows``).
* **Road grade** ``grade`` (rise over run; +0.05: 5 % uphill): the car's acceleration is the
  actuator's less ``G_MPS2 * sin(atan(grade))`` (0.49 m/s^2 at 5 %), a disturbance the
  controller does not see (off by default).
* **Sensor noise**: white Gaussian noise of standard deviation ``gap_noise_m`` on the gap
  and ``relative_speed_noise_mps`` on the relative speed (the speed is the car's own and
  stays exact). The noise of an event depends only on ``noise_seed`` and the event's
  content, so the replay source and a batch rollout see the same noise for the same event.

``add_plant_arguments`` / ``plant_from_args`` are the one definition of the command-line
options (``cf-runtime --source replay``, ``cf-eval``, ``cf-scenarios``).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.common.config_checks import check_numbers
from runtime.contracts import RADAR_RANGE_M
from runtime.safety.envelope import EMERGENCY_ACCEL_MPS2

G_MPS2 = 9.80665
"""Standard gravity (ISO 80000-3), for the road grade's disturbance."""
MAX_GRADE = 0.3
"""Steepest grade the option takes: 30 %, beyond the steepest public roads."""


@dataclass(frozen=True)
class PlantConfig:
    """The simulated car's actuator and sensors; the defaults are the paper's ideal plant
    (with the actuator taking commands down to the emergency bound)."""

    accel_min_mps2: float = EMERGENCY_ACCEL_MPS2
    """Lowest acceleration the actuator applies (the envelope's emergency bound)."""
    accel_max_mps2: float = C.ACCEL_MAX_MPS2
    """Highest acceleration the actuator applies (the policy's bound)."""
    actuator_delay_s: float = 0.0
    """Pure delay between a command and its action (any non-negative value; fractions of dt interpolate)."""
    actuator_lag_s: float = 0.0
    """Time constant of a first-order lag after the delay (0: none)."""
    sensor_delay_s: float = 0.0
    """Age of every reading, a whole number of control periods."""
    gap_noise_m: float = 0.0
    """Standard deviation of white noise on the gap reading."""
    relative_speed_noise_mps: float = 0.0
    """Standard deviation of white noise on the relative-speed reading."""
    noise_seed: int = 0
    """Seed of the sensor noise (with each event's content)."""
    radar_range_m: float = RADAR_RANGE_M
    """Beyond this gap the sensor reports no lead."""
    grade: float = 0.0
    """Road grade, rise over run (positive: uphill); its g sin(theta) acts on the car, unseen by the controller."""

    @property
    def grade_accel_mps2(self) -> float:
        """The acceleration the grade adds to the car's (negative uphill)."""
        return -G_MPS2 * math.sin(math.atan(self.grade))

    def __post_init__(self) -> None:
        check_numbers(self, non_negative=("actuator_delay_s", "actuator_lag_s", "sensor_delay_s", "gap_noise_m",
                                          "relative_speed_noise_mps"), positive=("radar_range_m",))
        if not self.accel_min_mps2 < 0.0 < self.accel_max_mps2:
            raise ValueError(f"PlantConfig: need accel_min_mps2 < 0 < accel_max_mps2, got "
                             f"[{self.accel_min_mps2}, {self.accel_max_mps2}]")

    def sensor_delay_periods(self, dt_s: float) -> int:
        """The sensor delay in periods; ValueError unless it is a whole number of them."""
        n = round(self.sensor_delay_s / dt_s)
        if abs(n * dt_s - self.sensor_delay_s) > 1e-9:
            raise ValueError(f"sensor delay {self.sensor_delay_s} s is not a whole number of {dt_s} s periods")
        return int(n)

    @property
    def noisy(self) -> bool:
        return self.gap_noise_m > 0.0 or self.relative_speed_noise_mps > 0.0

    @property
    def ideal_actuator(self) -> bool:
        return self.actuator_delay_s == 0.0 and self.actuator_lag_s == 0.0


class Actuator:
    """The delay line and lag of ``PlantConfig``, for ``n`` slots at once."""

    def __init__(self, config: PlantConfig, n: int, dt_s: float) -> None:
        self.config = config
        steps = config.actuator_delay_s / dt_s
        self._whole = int(math.floor(steps + 1e-9))
        self._frac = max(steps - self._whole, 0.0) if steps - self._whole > 1e-9 else 0.0
        self._alpha = 1.0 - math.exp(-dt_s / config.actuator_lag_s) if config.actuator_lag_s > 0.0 else 1.0
        self.pending = np.zeros((n, self._whole + 1))
        """Commands sent but not yet fully acting, oldest first: c[t-m-1] .. c[t-1]."""
        self.applied_mps2 = np.zeros(n)
        """The lag's output of the last period."""

    def load(self, slots: np.ndarray, accel_mps2: np.ndarray) -> None:
        """Start ``slots`` with ``accel_mps2`` in the whole pipeline (the car's acceleration so far)."""
        a = np.clip(accel_mps2, self.config.accel_min_mps2, self.config.accel_max_mps2)
        self.pending[slots] = a[:, None]
        self.applied_mps2[slots] = a

    def apply(self, command_mps2: np.ndarray, active: np.ndarray) -> np.ndarray:
        """The acceleration that acts this period, given this period's (bounded) command."""
        if self.config.ideal_actuator:
            return command_mps2
        line = np.concatenate([self.pending, command_mps2[:, None]], axis=1)  # c[t-m-1] .. c[t]
        delayed = self._frac * line[:, 0] + (1.0 - self._frac) * line[:, 1]
        applied = self.applied_mps2 + self._alpha * (delayed - self.applied_mps2)
        self.pending = np.where(active[:, None], line[:, 1:], self.pending)
        self.applied_mps2 = np.where(active, applied, self.applied_mps2)
        return applied


class Sensor:
    """The reading's delay and noise of ``PlantConfig``, for ``n`` slots at once. The noise is
    drawn once per event row (memory follows the data: ``rows`` is every event's rows one after
    the other, event i from ``starts[i]``), seeded by ``noise_seed`` and the event's content."""

    def __init__(self, config: PlantConfig, n: int, dt_s: float, rows: np.ndarray, starts: np.ndarray,
                 lengths: np.ndarray) -> None:
        self.config = config
        self._delay = config.sensor_delay_periods(dt_s)
        self._history = np.zeros((n, self._delay + 1, 3))
        """True observations of the last ``delay + 1`` steps, oldest first."""
        self._starts, self._lengths = starts, lengths
        self._noise = None
        if config.noisy:
            self._noise = np.empty((len(rows), 2))
            scale = np.array([config.gap_noise_m, config.relative_speed_noise_mps])
            for a, k in zip(starts, lengths):
                content = zlib.crc32(np.ascontiguousarray(rows[a: a + k], dtype="<f8").tobytes())
                self._noise[a: a + k] = np.random.default_rng([config.noise_seed, content]).standard_normal((k, 2)) \
                    * scale
        self.enabled = self._delay > 0 or config.noisy
        """False for the ideal sensor: then the simulator reads its true state and skips this."""

    def load(self, slots: np.ndarray, first_obs: np.ndarray) -> None:
        """Start ``slots``: the state before the event is taken to be its first row."""
        self._history[slots] = first_obs[:, None, :]

    def push(self, true_obs: np.ndarray, active: np.ndarray) -> None:
        """Record this step's true state for the active slots."""
        if not self.enabled:
            return
        if self._delay:
            shifted = np.concatenate([self._history[:, 1:], true_obs[:, None, :]], axis=1)
            self._history = np.where(active[:, None, None], shifted, self._history)
        else:
            self._history[:, 0] = np.where(active[:, None], true_obs, self._history[:, 0])

    def read(self, event_of_slot: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(n, 3) readings of each slot's event at its step index ``t``: delayed, with noise."""
        obs = self._history[:, 0].copy()
        if self._noise is not None:
            ev = np.maximum(event_of_slot, 0)
            noise = self._noise[self._starts[ev] + np.minimum(t, self._lengths[ev] - 1)]
            obs[:, 0] += noise[:, 0]
            obs[:, 2] += noise[:, 1]
        return obs


# -- command line ------------------------------------------------------------------------------------
_OPTIONS: tuple[tuple[str, str, str], ...] = (
    ("--actuator-delay-s", "actuator_delay_s",
     "the simulated car's actuator delay in seconds: a command acts this long after it is sent (default {default}; "
     "openpilot's default is 0.15)"),
    ("--actuator-lag-s", "actuator_lag_s",
     "time constant in seconds of a first-order lag of the simulated actuator, after the delay, 0 for none "
     "(default {default})"),
    ("--sensor-delay-s", "sensor_delay_s",
     "age of every simulated reading in seconds, a whole number of periods (default {default})"),
    ("--gap-noise-m", "gap_noise_m",
     "standard deviation of white noise on the simulated gap reading (default {default})"),
    ("--relative-speed-noise-mps", "relative_speed_noise_mps",
     "standard deviation of white noise on the simulated relative-speed reading (default {default})"),
)


def add_plant_arguments(parser: Any, defaults: PlantConfig = PlantConfig()) -> None:
    """The simulated plant's options (argparse ``add_argument``); their defaults are ``defaults``'s
    (the paper's ideal plant unless given)."""
    for flag, dest, help_text in _OPTIONS:
        value = getattr(defaults, dest)
        parser.add_argument(flag, dest=dest, type=float, default=value, metavar="X",
                            help=help_text.format(default=f"{value:g}"))
    parser.add_argument("--noise-seed", dest="noise_seed", type=int, default=0, metavar="N",
                        help="seed of the simulated sensor noise (default 0)")
    parser.add_argument("--road-grade", dest="grade", type=float, default=defaults.grade, metavar="X",
                        help="road grade of the simulated drive, rise over run (0.05: 5 %% uphill, -0.05 downhill): "
                             "g sin(theta) acts on the car, unseen by the controller (default 0)")


def plant_from_args(args: Any, dt_s: float = C.DT_S) -> PlantConfig:
    """The ``PlantConfig`` of parsed options (options not there: their defaults); ValueError naming the
    option when one is wrong."""
    values = {dest: float(getattr(args, dest, 0.0)) for _, dest, _ in _OPTIONS}
    for flag, dest, _ in _OPTIONS:
        if not (math.isfinite(values[dest]) and values[dest] >= 0.0):
            raise ValueError(f"{flag}: must be a number >= 0, got {values[dest]}")
    grade = float(getattr(args, "grade", 0.0))
    if not (math.isfinite(grade) and abs(grade) <= MAX_GRADE):
        raise ValueError(f"--road-grade: must be a number in [-{MAX_GRADE:g}, {MAX_GRADE:g}], got {grade}")
    plant = PlantConfig(**values, noise_seed=int(getattr(args, "noise_seed", 0)), grade=grade)
    try:
        plant.sensor_delay_periods(dt_s)
    except ValueError as exc:
        raise ValueError(f"--sensor-delay-s: {exc}") from None
    return plant


def plant_options(plant: PlantConfig) -> list[str]:
    """The command-line options that give ``plant`` (the defaults left out)."""
    out: list[str] = []
    for flag, dest, _ in _OPTIONS:
        if getattr(plant, dest):
            out += [flag, repr(float(getattr(plant, dest)))]
    if plant.noisy and plant.noise_seed:
        out += ["--noise-seed", str(plant.noise_seed)]
    if plant.grade:
        out += ["--road-grade", repr(float(plant.grade))]
    return out
