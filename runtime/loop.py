"""The fixed-step control loop: read, control, supervise, send, log.

Each step of a run:

1. step the in-process peers (``peers``, e.g. the vehicle simulator on a virtual bus),
2. ``source.read()`` one observation,
3. ``supervisor.check_input`` it; run the controller on it when it is usable
   (through ``runtime.controller_call``: a worker thread the loop waits for at most the
   call's budget, and abandons after it),
4. ``supervisor.decide`` the command (a call over budget, or abandoned, falls back, reason
   ``controller_deadline``); ``source.send`` it,
5. book-keeping (command hash, TTC, collisions) and the Rerun row, then
6. ``ratekeeper.keep_time()`` waits for the next deadline (real time) or returns at once
   (as fast as possible).

Steps 2-4 are the *compute* time of a step. Inside the loop time is the step count
times dt (dt from the controller's metadata, ``DT_S`` otherwise); the wall clock only
paces the loop and measures it. Nothing the loop computes depends on the wall clock but
the controller's deadline, so the same event with the same controller gives bit-identical
commands in every run and in both pacings as long as no call overruns its budget (a
missed deadline is a fault, counted in ``interventions``); ``command_sha256`` in the
summary is the sha256 of the sent commands as little-endian float32 bytes, in order.

The deadline (``controller_budget_s``) is the longest the controller call may take before
its command is too late to act on. By default it applies in real-time pacing only
(``CONTROLLER_BUDGET_S``); as fast as possible a period is not wall time, and a replay on a
loaded machine must not depend on its load, so there it applies only when given. At the
deadline the loop stops waiting: a call that never returns costs its periods their
commands (each falls back while the worker is held), never the loop its rate, and a stop
signal interrupts the wait in either pacing.

Memory stays flat however long a run is: timing samples go to fixed-size ring buffers
(percentiles over the last ``TIMING_WINDOW`` steps; the maxima and counts are over the
whole run), the command hash is incremental, and the commands themselves are kept only
when ``keep_commands`` is set (tests).
"""

from __future__ import annotations

import hashlib
import math
import struct
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from runtime.contracts import (
    SOURCE_ERROR_FAULT,
    Command,
    Controller,
    ControllerState,
    Peer,
    SensorReading,
    Source,
    StepLogger,
    StepRecord,
)
from runtime.controller_call import ControllerCall
from runtime.kinematics import is_collision
from runtime.ratekeeper import Ratekeeper
from runtime.safety.supervisor import Supervisor

TIMING_WINDOW = 1 << 17
"""Steps kept for timing percentiles: 131072 steps = 3.6 h at 10 Hz."""

CONTROLLER_BUDGET_S = 0.020
"""Default deadline of one controller call in real-time pacing: a fifth of the 100 ms period,
leaving the rest for reading, sending and logging (the shipped model needs ~5 us, the MPC
baseline a few ms)."""

class RingStats:
    """Fixed-memory samples: exact count and max, percentiles over the last ``capacity``."""

    def __init__(self, capacity: int = TIMING_WINDOW) -> None:
        self._buf = np.zeros(capacity)
        self._buf.fill(0.0)  # touch every page now: resident memory must not grow as the ring fills
        self.count = 0
        self.max = float("nan")

    def add(self, x: float) -> None:
        self._buf[self.count % len(self._buf)] = x
        self.count += 1
        if not x <= self.max:  # also replaces the initial NaN
            self.max = x

    def values(self) -> np.ndarray:
        return self._buf[: min(self.count, len(self._buf))]

    def percentile(self, q: float) -> float:
        v = self.values()
        return float(np.percentile(v, q)) if len(v) else float("nan")


def _ms(x: float) -> float | None:
    return None if math.isnan(x) else round(x * 1e3, 4)


class Loop:
    """Runs sources (one event or one bus each) and accumulates one summary over all runs."""

    def __init__(
        self,
        controller: Controller,
        supervisor: Supervisor | None = None,
        *,
        realtime: bool = False,
        dt_s: float | None = None,
        log: StepLogger | None = None,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        keep_commands: bool = False,
        controller_budget_s: float | None = None,
    ) -> None:
        self.controller = controller
        self.dt_s = float(dt_s or controller.dt_s)
        self.supervisor = supervisor or Supervisor(dt_s=self.dt_s)
        self.realtime = realtime
        if controller_budget_s is None:
            controller_budget_s = CONTROLLER_BUDGET_S if realtime else math.inf
        if not controller_budget_s > 0:
            raise ValueError(f"controller budget must be a positive number of seconds, got {controller_budget_s}")
        self.controller_budget_s = float(controller_budget_s)
        self.ratekeeper = Ratekeeper(1.0 / self.dt_s if realtime else None, clock=clock, sleep=sleep)
        self.log = log
        self._clock = clock
        self.keep_commands = keep_commands
        self.commands: list[float] = []
        self.states: list[int] = []
        self.fresh: list[bool] = []
        self._sha = hashlib.sha256()
        self.steps = 0
        self.runs = 0
        self.collisions = 0
        self.collision_basis: set[str] = set()
        """``Source.collisions_from`` of every run: what the collision count rests on."""
        self.min_ttc_s = math.inf
        self.source_errors: Counter[str] = Counter()
        self._call = ControllerCall(controller.act_one, getattr(controller, "interrupt", None))
        self.not_fresh = 0
        self.speed_min_mps = math.inf
        self.speed_max_mps = -math.inf
        """The follower's lowest and highest speed read over the run (valid fresh readings)."""
        self.compute = RingStats()
        self.controller_time = RingStats()
        self.period = RingStats()
        self.jitter = RingStats()
        self.wake_lag = RingStats()
        self.overruns = 0
        self.wall_s = 0.0
        self._driver_logged = 0
        self._settings_logged = 0
        self.transitions: list[tuple[int, str, str | None]] = []
        """(step, new state name, reason) of every state change (rare; bounded by faults)."""

    @property
    def controller_errors(self) -> int:
        """Controller calls that raised."""
        return self._call.errors

    # -- one run ---------------------------------------------------------------------
    def run(self, source: Source, max_steps: int | None = None, peers: Sequence[Peer] = (),
            on_step: Callable[[int], None] | None = None, stop: Callable[[], bool] | None = None) -> int:
        """Drive ``source`` until it is finished, ``stop()`` is true or ``max_steps`` steps; returns the steps run.

        However the run ends (Ctrl-C and SIGTERM included), a controller call still in flight
        is interrupted and given ``controller_call.SETTLE_S`` to return."""
        try:
            return self._run(source, max_steps, peers, on_step, stop)
        finally:
            self._call.settle()

    def close(self) -> None:
        """End the controller's worker thread (a later run starts another)."""
        self._call.close()

    def _run(self, source: Source, max_steps: int | None, peers: Sequence[Peer],
             on_step: Callable[[int], None] | None, stop: Callable[[], bool] | None) -> int:
        sup = self.supervisor
        sup.reset()
        if self._call.settle():  # a controller left behind in a call is not reset under its feet
            self.controller.reset(1)
        rk = self.ratekeeper
        rk.reset()
        clock = self._clock
        call = self._call
        budget_s = self.controller_budget_s
        dt = self.dt_s
        log = self.log
        pack = struct.Struct("<f").pack
        prev_cmd = math.nan
        prev_state = ControllerState.ACTIVE
        prev_mode: str | None = None
        prev_wake = math.nan
        collided = False
        n = 0
        t_run0 = clock()
        self.runs += 1
        if log is not None:
            log.text(self.steps, "run/events", f"run {self.runs}: {source.label}")
        while (max_steps is None or n < max_steps) and not source.finished and not (stop is not None and stop()):
            wake = clock()
            for peer in peers:
                peer.step()
            # ---- timed work: read, control, supervise, send --------------------------
            t0 = clock()
            try:
                reading = source.read()
            except Exception as exc:  # a dead bus must not stop the supervisor from acting
                self.source_errors[f"read:{type(exc).__name__}"] += 1
                reading = SensorReading(math.nan, math.nan, math.nan, fresh=False, fault=SOURCE_ERROR_FAULT)
            verdict = sup.check_input(reading)
            tc0 = clock()
            raw: float | None = None
            late = called = False
            if verdict.observation is not None:
                skipped = call.skipped
                raw = call(*verdict.observation, budget_s)
                called = call.skipped == skipped
                if raw is None:  # no answer by the deadline, or the worker is still in an abandoned call
                    raw, late = math.nan, True
            tc1 = clock()
            decision = sup.decide(raw, verdict, deadline_missed=late or tc1 - tc0 > budget_s)
            try:
                source.send(Command(decision.accel_mps2, decision.state))
            except Exception as exc:
                self.source_errors[f"send:{type(exc).__name__}"] += 1
            t1 = clock()
            # ---- book-keeping, outside the timed work -------------------------------
            cmd32 = pack(decision.accel_mps2)
            self._sha.update(cmd32)
            cmd = struct.unpack("<f", cmd32)[0]
            if self.keep_commands:
                self.commands.append(cmd)
                self.states.append(int(decision.state))
                self.fresh.append(bool(reading.fresh))
            if not reading.fresh:
                self.not_fresh += 1
            elif reading.fault is None and math.isfinite(reading.follower_speed_mps):
                self.speed_min_mps = min(self.speed_min_mps, reading.follower_speed_mps)
                self.speed_max_mps = max(self.speed_max_mps, reading.follower_speed_mps)
            gap, rel = reading.spacing_m, reading.relative_speed_mps
            if reading.fault is None and reading.fresh and math.isfinite(gap) and math.isfinite(rel):
                if is_collision(gap):
                    collided = True
                    self.min_ttc_s = 0.0
                elif rel < 0.0:
                    self.min_ttc_s = min(self.min_ttc_s, gap / -rel)
            compute_s, ctrl_s = t1 - t0, tc1 - tc0
            self.compute.add(compute_s)
            if called:  # the time the loop waited for the controller (a period it skipped waited for nothing)
                self.controller_time.add(ctrl_s)
            if not math.isnan(prev_wake):
                period_s = wake - prev_wake
                self.period.add(period_s)
                if self.realtime:
                    self.jitter.add(abs(period_s - dt))
            else:
                period_s = math.nan
            if decision.state != prev_state:
                self.transitions.append((self.steps, decision.state.name, decision.reason))
                if log is not None:
                    log.text(self.steps, "supervisor/events",
                             f"{prev_state.name} -> {decision.state.name} ({decision.reason or 'recovered'})",
                             level="WARN" if decision.state != ControllerState.ACTIVE else "INFO")
            driver = getattr(sup, "driver", None)
            if log is not None and driver is not None:
                for _, old, new, why in driver.transitions[self._driver_logged:]:
                    log.text(self.steps, "driver/events", f"{old} -> {new} ({why})")
                self._driver_logged = len(driver.transitions)
                for _, what, value in driver.settings[self._settings_logged:]:
                    log.text(self.steps, "driver/settings",
                             f"gap {value}" if what == "gap" else f"set speed {value:g} m/s")
                self._settings_logged = len(driver.settings)
            mode = getattr(sup, "cruise_mode", None)
            if log is not None and mode != prev_mode and mode is not None and prev_mode is not None:
                log.text(self.steps, "cruise/events", f"{prev_mode} -> {mode}")
            prev_mode = mode
            if log is not None:
                leader = reading.leader_speed_mps
                if leader is None:
                    leader = reading.follower_speed_mps + reading.relative_speed_mps
                jerk = (cmd - prev_cmd) / dt if not math.isnan(prev_cmd) else 0.0
                log.log_step(StepRecord(
                    self.steps, reading.follower_speed_mps, leader, reading.relative_speed_mps, reading.spacing_m,
                    math.nan if raw is None else raw, cmd, jerk, int(decision.state),
                    compute_s * 1e3, ctrl_s * 1e3, period_s * 1e3,
                ))
            prev_cmd, prev_state, prev_wake = cmd, decision.state, wake
            self.steps += 1
            n += 1
            if on_step is not None:
                on_step(n)
            if not self.realtime and clock() - wake > dt:
                self.overruns += 1  # as fast as possible: this step's work would not fit a period
            rk.keep_time()
            if self.realtime:
                self.wake_lag.add(rk.lag_s)
        if self.realtime:
            self.overruns += rk.overruns
        collided = collided or source.collided
        self.collisions += int(collided)
        self.collision_basis.add(source.collisions_from)
        self.wall_s += clock() - t_run0
        return n

    # -- results ---------------------------------------------------------------------
    @property
    def command_sha256(self) -> str:
        return self._sha.hexdigest()

    def summary(self, **extra: Any) -> dict[str, Any]:
        """The run's figures (JSON-ready); ``extra`` entries are added as they are."""
        sup = self.supervisor
        out: dict[str, Any] = {
            "steps": self.steps,
            "runs": self.runs,
            "collisions": self.collisions,
            "collisions_from": " and ".join(sorted(self.collision_basis)) or None,
            "min_ttc_s": None if math.isinf(self.min_ttc_s) else round(self.min_ttc_s, 6),
            "command_sha256": self.command_sha256,
            "pacing": "realtime" if self.realtime else "fast",
            "dt_s": self.dt_s,
            "sim_time_s": round(self.steps * self.dt_s, 6),
            "wall_s": round(self.wall_s, 4),
            "steps_per_s": round(self.steps / self.wall_s, 1) if self.wall_s > 0 else None,
            "period_jitter_p50_ms": _ms(self.jitter.percentile(50)) if self.realtime else None,
            "period_jitter_p99_ms": _ms(self.jitter.percentile(99)) if self.realtime else None,
            "period_jitter_max_ms": _ms(self.jitter.max) if self.realtime else None,
            "wake_lag_p99_ms": _ms(self.wake_lag.percentile(99)) if self.realtime else None,
            "wake_lag_max_ms": _ms(self.wake_lag.max) if self.realtime else None,
            "period_mean_ms": _ms(float(np.mean(self.period.values()))) if self.period.count else None,
            "compute_p50_ms": _ms(self.compute.percentile(50)),
            "compute_p99_ms": _ms(self.compute.percentile(99)),
            "compute_max_ms": _ms(self.compute.max),
            "controller_p50_ms": _ms(self.controller_time.percentile(50)),
            "controller_p99_ms": _ms(self.controller_time.percentile(99)),
            "controller_max_ms": _ms(self.controller_time.max),
            "controller_budget_ms": None if math.isinf(self.controller_budget_s) else _ms(self.controller_budget_s),
            "overruns": self.overruns,
            "interventions": dict(sorted(sup.interventions.items())),
            "fallback_entries": sup.fallback_entries,
            "fallback_steps": sup.fallback_steps,
            "override_steps": sup.override_steps,
            "not_fresh_steps": self.not_fresh,
            "speed_min_mps": None if math.isinf(self.speed_min_mps) else round(self.speed_min_mps, 6),
            "speed_max_mps": None if math.isinf(self.speed_max_mps) else round(self.speed_max_mps, 6),
            "source_errors": dict(sorted(self.source_errors.items())),
            "controller_errors": self.controller_errors,
            "controller_abandoned": self._call.abandoned,
            "controller_skipped_steps": self._call.skipped,
            "controller": self.controller.name,
        }
        if self.log is not None:
            out["log_flush_s"] = round(self.log.flush_s_total, 4)
        out.update(extra)
        return out
