"""Safety supervisor: between the controller and the actuator, whatever either does.

Guarantees: the command it returns is always finite and within [-8, 3] m/s^2, and below
the policy's -3 m/s^2 only from an emergency braking of the safety envelope: the period it
brakes (reason ``envelope_emergency``), the periods its release ramps back up from it
(``envelope_release``), and FALLBACK periods that hold it (the ramp never releases a brake);
with the envelope off, within [ACCEL_MIN_MPS2, ACCEL_MAX_MPS2] = [-3, 3]. With the envelope
on (the default) and its assumptions met, the follower never reaches the leader (below).

Each period the loop calls :meth:`Supervisor.check_input` with the source's reading, runs
the controller only when that says the observation is usable, and passes the controller's
raw command to :meth:`Supervisor.decide`. The rules, in order:

* **Fault** (``SensorReading.fault``: CRC, counter, DLC, decode errors, reported by the
  source) -> FALLBACK at once, reason = the fault name.
* **Bad input**: a non-finite value (``nonfinite``), a negative gap (``negative_gap``) or
  speed (``negative_speed``), a value outside the physical range of
  :class:`SupervisorConfig` (``out_of_range``), no leader in sight (``no_lead``)
  -> FALLBACK at once. With adaptive cruise control (``Supervisor(..., cruise=...)``,
  ``runtime.safety.cruise``) no leader in sight is a mode instead: only the own speed is checked,
  the controller sees a stand-in lead at the radar's range, and the command is the cruise's.
* **Cruise** (with ``cruise`` only): the controller's command (clipped) becomes
  ``runtime.safety.cruise.cruise_step``'s: the lower of it and the cruise command toward the set
  speed, the standstill hold and launch, the ISO 15622 profile; then the rules below.
* **Stale input**: no new valid frame this period (``fresh=False``). For fewer than
  ``stale_periods`` (3) consecutive periods the controller keeps running on the last
  valid observation (a single lost frame at 10 Hz is not a reason to brake); at the 3rd
  period without a valid frame -> FALLBACK, reason ``stale``.
* **Bad command**: a controller call that overran its time budget (the loop measures it and
  says so, ``decide(..., deadline_missed=True)``) -> FALLBACK, reason ``controller_deadline``
  (a late command is not acted on, whatever its value); a non-finite controller output ->
  FALLBACK, reason ``policy_nonfinite``; a finite one outside [-3, 3] is clipped, reason
  ``clamp`` (no fallback).
* **Collision override** (optional, off by default): the stopping-distance rule of
  :meth:`Supervisor.stopping_distance_violated`; while violated the command is
  ACCEL_MIN_MPS2 (full braking), state OVERRIDE, reason ``collision_override``.
* **Safety envelope** (on by default, ``SupervisorConfig.envelope``; the rule lives in
  ``runtime.safety.envelope``, which batch rollouts use too): whenever the controller ran, its
  command becomes the smaller of itself and the braking that keeps the gap at least the
  RSS safe distance (Shalev-Shwartz, Shammah, Shashua 2017, Definition 1) against a leader
  braking at 8 m/s^2, with authority down to -8 m/s^2; state OVERRIDE, reason
  ``envelope_limit`` (lowered within [-3, 3]), ``envelope_emergency`` (lowered below -3)
  or ``envelope_release`` (rising back at most 10 m/s^3 after the envelope let go).

**The envelope's assumptions** (``runtime.safety.envelope.EnvelopeConfig``; its docstring has the
rule step by step and the argument): the leader never brakes harder than 8 m/s^2; the car
brakes at least 8 m/s^2 when commanded -8 and never accelerates more than commanded; the
response time rho = one period (0.1 s) + an actuator delay of at most 0.15 s (openpilot's
default) covers the car's real delay; during rho the follower accelerates at most 3 m/s^2;
the readings are exact and fresh; the drive starts with a gap of at least the RSS distance
plus 1 m. Then no controller, not even one that always asks for +3 m/s^2, makes the
follower collide (``tests/runtime/safety/test_envelope.py`` property-tests it). The envelope acts only on
periods in which the controller ran on a trusted observation; the fallback ramp holds
braking harder than -2 m/s^2 (an emergency stop is not released when the input fails).

**Fallback** is a bounded deceleration ramp: from the last command sent, the command
falls toward ``fallback_accel_mps2`` = -2 m/s^2 by at most ``fallback_jerk_mps3`` * dt
(5 m/s^3 * 0.1 s = 0.5 m/s^2) per period, so a car cruising at 0 m/s^2 reaches -2 m/s^2
in 0.4 s without a jerk spike; a command already braking harder than -2 m/s^2 is held,
not released. **Recovery**: after ``recovery_frames`` (3) consecutive valid fresh frames
the state returns to ACTIVE and the controller's command is used again (the frames in
between still get the ramp: one good frame after an outage is not yet trusted).

Every period in which a rule fires is one *intervention*, counted by reason in
:attr:`Supervisor.interventions` (one reason per period: the envelope's before the clamp);
entries into the fallback, periods spent in it and periods the envelope acted
(:attr:`Supervisor.envelope_steps`) are counted too.

**Arithmetic.** The rules judge the float32 values of the readings and compute in float32
(IEEE binary32, the thresholds as their nearest float32), operation for operation as the
generated C controller does (``train.export.codegen_c``): the range checks, the stopping-
distance rule, the fallback ramp and the envelope (``runtime.safety.envelope``'s steps E1-E7). Python
and C therefore reach the same verdict on the same inputs, bit for bit, even next to a
threshold. The command passes through unchanged where no rule computed it (an IDM's float64
command stays float64).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from runtime import constants as C
from runtime.contracts import (
    ControllerState,
    Decision,
    InputVerdict,
    Observation,
    SensorReading,
)
from runtime.safety.cruise import MODES, Cruise, CruiseConfig, no_lead_observation
from runtime.safety.driver import AccState, DriverStateMachine
from runtime.safety.envelope import F32, REASONS, Envelope, EnvelopeConfig

STALE_PERIODS = 3
"""Consecutive periods without a valid fresh frame after which the input is stale: the one
home of the stale rule (the CAN receiver's counters use it too)."""


_FLOAT32_OVERFLOW = 2.0 ** 128 - 2.0 ** 103
"""The smallest magnitude that rounds to infinity in float32 (halfway above the largest float32)."""


def _float32(x: float):
    """``x`` rounded to float32, as the C's cast does (beyond float32's range: +-inf, no warning)."""
    return F32(x) if not abs(x) >= _FLOAT32_OVERFLOW else F32(math.copysign(math.inf, x))


@dataclass(frozen=True)
class SupervisorConfig:
    """Thresholds of the supervisor; the defaults are the documented behaviour."""

    stale_periods: int = STALE_PERIODS
    """Consecutive periods without a valid fresh frame that make the input stale."""
    recovery_frames: int = 3
    """Consecutive valid fresh frames needed to leave the fallback."""
    fallback_accel_mps2: float = -2.0
    """Target of the fallback ramp: firm but not emergency braking."""
    fallback_jerk_mps3: float = 5.0
    """Largest change of the command per second while ramping into the fallback."""
    max_spacing_m: float = 250.0
    """Beyond any radar's car-following range (NGSIM spacings stay under 120 m)."""
    max_speed_mps: float = 70.0
    """252 km/h: anything faster is a sensor error."""
    max_relative_speed_mps: float = 50.0
    """The DBC's REL_SPEED_MPS range; NGSIM stays within +-15 m/s."""
    collision_override: bool = False
    """Enable the stopping-distance override (``cf-runtime --collision-override``)."""
    override_brake_mps2: float = -C.ACCEL_MIN_MPS2
    """Braking both cars are assumed able to do in the stopping-distance rule (3 m/s^2)."""
    override_reaction_s: float = C.DT_S
    """Reaction time of the rule: one control period."""
    override_min_gap_m: float = 2.0
    """Gap that must remain when both cars have stopped."""
    envelope: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    """The safety envelope (on by default; ``EnvelopeConfig(enabled=False)`` or ``--envelope off`` turns it off)."""


class Supervisor:
    """Stateful checker for one vehicle; :meth:`reset` between events."""

    def __init__(self, config: SupervisorConfig = SupervisorConfig(), dt_s: float = C.DT_S,
                 cruise: CruiseConfig | None = None) -> None:
        """``cruise``: adaptive cruise control above the controller (``runtime.safety.cruise``, ``--set-speed``): then
        no lead is a mode (cruise to the set speed), not the fault ``no_lead``. None (the default): the paper's
        car follower. (Not a ``SupervisorConfig`` field: the generated C carries the cruise layer too, but the
        caller turns it on at run time, ``cf_controller_set_cruise``, as here.)"""
        self.config = config
        self.dt_s = dt_s
        self.interventions: Counter[str] = Counter()
        self.fallback_entries = 0
        self.fallback_steps = 0
        self.override_steps = 0
        self.envelope_steps = 0
        self.cruise_modes: Counter[str] = Counter()
        """Periods per mode of the cruise layer (``runtime.safety.cruise.MODES``), when it is on."""
        self.cruise_mode: str | None = None
        """The cruise layer's mode in the latest period it ran (None: not yet, or off)."""
        self.cruise_mode_changes = 0
        """Periods whose mode differs from the one before (a lead lost or seen again, a stop, a start)."""
        self.no_lead_steps = 0
        self._envelope = Envelope(config.envelope, 1, dt_s) if config.envelope.enabled else None
        self._cruise = Cruise(cruise, 1, dt_s) if cruise is not None else None
        self._lead = np.ones(1, dtype=bool)
        self.driver: DriverStateMachine | None = None
        """The driver's engagement, from the first reading that carries the driver's controls (None: no driver,
        always engaged)."""
        self.on_gap: Callable[[str], None] | None = None
        """Called with the gap setting whenever the driver changes it (the personality switch)."""
        self._period = 0
        # the thresholds as float32, which the rules compute in (as the generated C does)
        self._limits = tuple(F32(x) for x in (config.max_spacing_m, config.max_speed_mps,
                                               config.max_relative_speed_mps))
        self._override = tuple(F32(x) for x in (config.override_brake_mps2, config.override_reaction_s,
                                                 config.override_min_gap_m))
        self._ramp_consts = tuple(F32(x) for x in (config.fallback_accel_mps2, config.fallback_jerk_mps3, dt_s))
        self._obs = np.zeros((1, 3))
        self._cmd = np.zeros(1)
        self.reset()

    def reset(self) -> None:
        """Start a new drive: ACTIVE, nothing known yet (the counters keep adding up)."""
        self.state = ControllerState.ACTIVE
        self.last_command_mps2 = 0.0
        self._last_valid: Observation | None = None
        self._periods_without_valid = 0
        self._valid_streak = 0
        self._last_lead_valid = True
        if self._envelope is not None:
            self._envelope.reset(1)
        if self._cruise is not None:
            self._cruise.reset(1)
        self.cruise_mode = None

    @property
    def cruise(self) -> Cruise | None:
        """The cruise layer's state (its ``set_speed_mps`` a driver may change), None when off."""
        return self._cruise

    def cruise_summary(self) -> dict | None:
        """The cruise layer for a run summary: its settings and the periods per mode (None: off)."""
        if self._cruise is None:
            return None
        return self._cruise.config.as_dict() | {"modes": dict(sorted(self.cruise_modes.items())),
                                                "mode_changes": self.cruise_mode_changes,
                                                "no_lead_steps": self.no_lead_steps,
                                                "driver": None if self.driver is None else self.driver.summary()}

    # -- input ---------------------------------------------------------------------
    def _bad_input(self, r: SensorReading) -> str | None:
        try:
            gap, v, rel = (_float32(float(x)) for x in (r.spacing_m, r.follower_speed_mps, r.relative_speed_mps))
        except (TypeError, ValueError):
            return "nonfinite"
        if self._cruise is not None and not r.lead_valid:  # no lead: a mode; only the own speed is a measurement
            return "nonfinite" if not math.isfinite(v) else "negative_speed" if v < 0.0 else \
                "out_of_range" if v > self._limits[1] else None
        if not (math.isfinite(gap) and math.isfinite(v) and math.isfinite(rel)):
            return "nonfinite"
        if gap < 0.0:
            return "negative_gap"
        if v < 0.0:
            return "negative_speed"
        lim = self._limits
        if gap > lim[0] or v > lim[1] or abs(rel) > lim[2]:
            return "out_of_range"
        if not r.lead_valid:
            return "no_lead"
        return None

    def _drive(self, reading: SensorReading) -> None:
        """The driver's controls of this period, into the engagement state machine (cruise control only)."""
        if reading.driver is None or self._cruise is None:
            return
        if self.driver is None:
            self.driver = DriverStateMachine(set_speed_mps=float(self._cruise.set_speed_mps[0]))
        gap = self.driver.gap
        self.driver.step(self._period, reading.driver, float(reading.follower_speed_mps)
                         if math.isfinite(reading.follower_speed_mps) else 0.0)
        if self.driver.set_speed_mps is not None:
            self._cruise.set_speed_mps[:] = self.driver.set_speed_mps
        if self.driver.gap != gap and self.on_gap is not None:
            self.on_gap(self.driver.gap)

    def check_input(self, reading: SensorReading) -> InputVerdict:
        """The verdict on this period's reading: the observation the controller may use (None:
        do not run it) and the input rule that fired, if any. Pass it to :meth:`decide`."""
        self._drive(reading)
        reason: str | None
        if reading.fault is not None:
            reason = str(reading.fault)
        elif reading.fresh:
            reason = self._bad_input(reading)
        else:
            reason = None
        if reason is None and reading.fresh:
            self._last_lead_valid = bool(reading.lead_valid)
            self._last_valid = reading.observation if reading.lead_valid else \
                tuple(float(x) for x in no_lead_observation(reading.follower_speed_mps)[0])
            self._periods_without_valid = 0
            self._valid_streak += 1
        else:
            self._periods_without_valid += 1
            self._valid_streak = 0
            if reason is None and (self._last_valid is None
                                   or self._periods_without_valid >= self.config.stale_periods):
                reason = "stale"
        if reason is not None:
            return InputVerdict(None, reason)
        if self.state == ControllerState.FALLBACK and self._valid_streak < self.config.recovery_frames:
            return InputVerdict(None, None)  # recovering: valid, but not yet trusted
        return InputVerdict(self._last_valid, None, self._last_lead_valid)

    # -- command ---------------------------------------------------------------------
    def stopping_distance_violated(self, obs: Observation) -> bool:
        """True when the follower could not stop behind the leader if both braked now.

        With both cars braking at b = ``override_brake_mps2`` and the follower reacting after
        tau = ``override_reaction_s``, the follower stops behind the leader's stopping point
        with ``override_min_gap_m`` left iff
        gap + v_l^2 / (2 b) >= v_f tau + v_f^2 / (2 b) + s_min.
        """
        gap_m, v_f, rel = (F32(x) for x in obs)
        b, tau, s_min = self._override
        v_l = v_f + rel
        if v_l < 0.0:
            v_l = F32(0.0)
        two_b = b + b
        need = v_f * tau + v_f * v_f / two_b + s_min
        have = gap_m + v_l * v_l / two_b
        return bool(have < need)

    def _ramp(self) -> float:
        target, jerk, dt = self._ramp_consts
        prev = self.last_command_mps2
        if F32(prev) <= target:
            return prev  # already braking at least as hard: hold, do not release
        return float(max(target, F32(prev) - jerk * dt))

    def decide(self, raw_accel_mps2: float | None, verdict: InputVerdict, deadline_missed: bool = False) -> Decision:
        """The command to send, given this period's verdict and the controller's raw command
        (None: not run); ``deadline_missed``: the controller call overran its budget."""
        reason = verdict.reason
        obs = verdict.observation
        cfg = self.config
        if reason is None and raw_accel_mps2 is not None and deadline_missed:
            reason = "controller_deadline"
        elif reason is None and raw_accel_mps2 is not None and not math.isfinite(raw_accel_mps2):
            reason = "policy_nonfinite"
        if reason is not None or raw_accel_mps2 is None:
            if self.state != ControllerState.FALLBACK:
                self.fallback_entries += 1
            self.state = ControllerState.FALLBACK
            accel = self._ramp()
            self.fallback_steps += 1
        else:
            accel = float(raw_accel_mps2)
            if not C.ACCEL_MIN_MPS2 <= accel <= C.ACCEL_MAX_MPS2:
                reason = "clamp"
                accel = min(max(accel, C.ACCEL_MIN_MPS2), C.ACCEL_MAX_MPS2)
            self.state = ControllerState.ACTIVE
            lead = verdict.lead_valid
            if self._cruise is not None and obs is not None:
                self._obs[0] = obs
                self._cmd[0] = accel
                self._lead[0] = lead
                out, mode = self._cruise.command(self._obs, self._lead, self._cmd)
                accel = float(out[0])
                name = MODES[mode[0]]
                self.cruise_modes[name] += 1
                self.cruise_mode_changes += int(self.cruise_mode is not None and name != self.cruise_mode)
                self.cruise_mode = name
            if not lead:
                self.no_lead_steps += 1
                obs = None  # nothing ahead: the collision rules have nothing to judge
            if cfg.collision_override and obs is not None and self.stopping_distance_violated(obs):
                reason = "collision_override"
                accel = C.ACCEL_MIN_MPS2
                self.state = ControllerState.OVERRIDE
                self.override_steps += 1
            if self._envelope is not None and obs is not None:
                self._obs[0] = obs
                self._cmd[0] = accel
                limited, code = self._envelope.limit(self._obs, self._cmd)
                if code[0]:
                    reason = REASONS[code[0]]
                    accel = float(limited[0])
                    self.state = ControllerState.OVERRIDE
                    self.envelope_steps += 1
        if self.driver is not None and self.driver.state == AccState.DISENGAGED:
            accel, self.state, reason = 0.0, ControllerState.DISENGAGED, None  # the driver drives
        elif self.driver is not None and self.driver.state == AccState.GAS_OVERRIDE and accel < 0.0:
            accel = 0.0  # the driver's foot on the gas overrides any braking, the envelope's too
        self._period += 1
        # belt and braces: whatever happened above, the actuator gets a bounded finite number
        if not math.isfinite(accel):
            accel = cfg.fallback_accel_mps2
        lowest = cfg.envelope.emergency_accel_mps2 if self._envelope is not None else C.ACCEL_MIN_MPS2
        accel = min(max(accel, lowest), C.ACCEL_MAX_MPS2)
        if reason is not None:
            self.interventions[reason] += 1
        self.last_command_mps2 = accel
        self._cmd[0] = accel
        if self._envelope is not None:
            self._envelope.sent(self._cmd)
            if not verdict.lead_valid:
                self._envelope.lost_lead(~self._lead)
        if self._cruise is not None:
            self._cruise.sent(self._cmd)
        return Decision(accel, self.state, reason)
