"""Closed-loop car-following simulation over many events at once (numpy only).

The leader's speed is replayed from the data; the follower is moved by the paper's
kinematic update (``runtime.kinematics``) from the commanded acceleration, and each step
is scored with the paper's reward (``runtime.scoring.reward``). This one simulator is used by
the Gymnasium env and the vectorised training env (``train``), by evaluation and by the
runtime's replay source, so all of them give the same numbers.

Slots: the simulator holds ``n_slots`` followers, each driving one event at its own step
index, so finished events can be replaced by new ones (training) or left idle
(evaluation). Conventions, documented in the README:

* The reward of a step is computed at the state the action leads to, with the jerk of
  the realised acceleration against the previous one.
* The "previous acceleration" at the first step of an event is the human driver's
  first acceleration (v[1] - v[0]) / dt, so the first command is not charged a jerk for
  leaving an acceleration of 0 that the car never had.
* An event ends (truncated) at its last data row, or (terminated) on collision
  (``runtime.kinematics.is_collision``).
* The plant (``runtime.plant.PlantConfig``): commands are clipped to [-8, 3] m/s^2 (the
  safety envelope's emergency braking reaches below the policy's -3; every controller clips
  its own output to [-3, 3]); an optional actuator delay and lag act on the command, and an
  optional sensor delay and noise on what ``observation()`` reports. The defaults are the
  paper's ideal plant. ``rollout`` can put the safety envelope (``runtime.safety.envelope``)
  between the controller and the simulator, as the runtime's supervisor does.

Memory grows with the data, not with events x longest event. The
events' rows are stored one after the other (``_EventRows``: a (sum T, 4) array and where
each event starts), never padded to the longest event, so one 1e5-step event beside the
557 shared events costs its own 1e5 rows, not 558 x 1e5. ``rollout`` records into and
returns ``Trajectories`` stored the same way; their padded (N, T_max) arrays exist only
when a caller asks for them. Only the storage changed: the simulator steps every slot
exactly as before (one batch, the controller sees the same (n_slots, 3) observations), so
every number is what it was.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from runtime import constants as C
from runtime.contracts import Controller
from runtime.data.events import (
    FOLLOWER_SPEED,
    LEADER_SPEED,
    RELATIVE_SPEED,
    SPACING,
    Event,
    no_lead_rows,
)
from runtime.kinematics import is_collision, kinematic_step
from runtime.plant import Actuator, PlantConfig, Sensor
from runtime.safety.cruise import Cruise, CruiseConfig, no_lead_observation
from runtime.safety.envelope import Envelope, EnvelopeConfig
from runtime.scoring.reward import RewardConfig, RewardTerms, reward_terms


@dataclass
class StepResult:
    """What one step of every slot produced; inactive slots hold zeros / False."""

    observation: np.ndarray
    """(n_slots, 3) float32 next observation (spacing_m, follower_speed_mps, relative_speed_mps), as the
    sensors report it (the true state unless the plant has sensor faults)."""
    terms: RewardTerms
    terminated: np.ndarray
    truncated: np.ndarray
    stepped: np.ndarray
    """Slots that were active and so actually moved this step."""
    accel_realised_mps2: np.ndarray

    @property
    def reward(self) -> np.ndarray:
        return self.terms.reward


@dataclass(frozen=True)
class _EventRows:
    """Every event's rows one after the other: event i is ``rows[starts[i] : starts[i] + lengths[i]]``."""

    rows: np.ndarray
    """(sum of lengths, 4) float64 in the columns of ``runtime.data.events.COLUMNS``."""
    starts: np.ndarray
    lengths: np.ndarray

    @classmethod
    def of(cls, events: Sequence[Event | np.ndarray]) -> _EventRows:
        mats = [e.matrix if isinstance(e, Event) else np.asarray(e, dtype=np.float64) for e in events]
        if not mats:
            raise ValueError("no events to simulate")
        if any(len(m) == 0 for m in mats):
            raise ValueError("an event has no rows")
        lengths = np.array([len(m) for m in mats], dtype=np.int64)
        return cls(np.concatenate(mats).astype(np.float64, copy=False), _starts(lengths), lengths)

    @property
    def lead_rows(self) -> np.ndarray:
        """Per row: a lead is there (False: the row marks no lead, ``runtime.data.events.no_lead_rows``)."""
        return ~no_lead_rows(self.rows)


UNSEEN_GAP_M = 1.0e4
"""The gap the simulator carries where an event starts without a lead: far beyond any radar, so no
lead is seen and no collision counted until the file's next lead appears at its own gap."""


def _starts(lengths: np.ndarray) -> np.ndarray:
    """Where each of consecutive segments of these lengths starts."""
    lengths = np.asarray(lengths, dtype=np.int64)
    return np.cumsum(lengths) - lengths


class BatchSimulator:
    """Many followers, each replaying one event's leader, stepped together."""

    def __init__(
        self,
        events: Sequence[Event | np.ndarray],
        n_slots: int | None = None,
        reward: RewardConfig = RewardConfig(),
        dt_s: float = C.DT_S,
        plant: PlantConfig = PlantConfig(),
        accel_range_mps2: tuple[float, float] | None = None,
    ) -> None:
        """``plant``: the simulated car (``runtime.plant``; commands clipped to [-8, 3] m/s^2, the
        safety envelope's emergency braking included). ``accel_range_mps2`` replaces the plant's
        command bounds (the CAN vehicle simulator takes the DBC's command range)."""
        if accel_range_mps2 is not None:
            plant = dataclasses.replace(plant, accel_min_mps2=float(accel_range_mps2[0]),
                                        accel_max_mps2=float(accel_range_mps2[1]))
        self.accel_range_mps2 = (plant.accel_min_mps2, plant.accel_max_mps2)
        self._events = _EventRows.of(events)
        self.lengths = self._events.lengths
        self.n_events = len(self.lengths)
        self.n_slots = n_slots or self.n_events
        self.reward_config = reward
        self.dt_s = dt_s
        self.plant = plant
        n = self.n_slots
        self.actuator = Actuator(plant, n, dt_s)
        self.sensor = Sensor(plant, n, dt_s, self._events.rows, self._events.starts, self.lengths)
        self.event_of_slot = np.full(n, -1, dtype=np.int64)
        self.t = np.zeros(n, dtype=np.int64)
        self.spacing_m = np.zeros(n)
        self.follower_speed_mps = np.zeros(n)
        self.relative_speed_mps = np.zeros(n)
        self.accel_prev_mps2 = np.zeros(n)
        self.active = np.zeros(n, dtype=bool)
        lead_rows = self._events.lead_rows
        self._any_no_lead = not bool(lead_rows.all())
        self._lead_rows = lead_rows if self._any_no_lead else None  # (memory: only for events that need it)
        self._grade_accel_mps2 = plant.grade_accel_mps2

    def load(self, slots: np.ndarray | Sequence[int], event_ids: np.ndarray | Sequence[int]) -> None:
        """Start ``event_ids`` at their first data row in ``slots``."""
        slots = np.asarray(slots, dtype=np.int64)
        ev = np.asarray(event_ids, dtype=np.int64)
        first = self._row(ev, 0)
        self.event_of_slot[slots] = ev
        self.t[slots] = 0
        self.spacing_m[slots] = first[:, SPACING]
        self.follower_speed_mps[slots] = first[:, FOLLOWER_SPEED]
        self.relative_speed_mps[slots] = first[:, RELATIVE_SPEED]
        if self._any_no_lead:  # an event that starts without a lead: the car ahead is far out of sight
            unseen = ~self._lead_rows[self._events.starts[ev]]
            self.spacing_m[slots] = np.where(unseen, UNSEEN_GAP_M, self.spacing_m[slots])
            self.relative_speed_mps[slots] = first[:, LEADER_SPEED] - first[:, FOLLOWER_SPEED]
            first = first.copy()
            first[:, SPACING], first[:, RELATIVE_SPEED] = self.spacing_m[slots], self.relative_speed_mps[slots]
        second_mps = self._row(ev, np.minimum(1, self.lengths[ev] - 1), FOLLOWER_SPEED)  # one row: that row
        self.accel_prev_mps2[slots] = (second_mps - first[:, FOLLOWER_SPEED]) / self.dt_s
        self.active[slots] = True
        self.actuator.load(slots, self.accel_prev_mps2[slots])
        self.sensor.load(slots, first[:, :3])

    def _row(self, event_ids: np.ndarray, t: np.ndarray | int, column: int | slice = slice(None)) -> np.ndarray:
        """Row ``t`` (< the event's length) of each event: (n, 4), or (n,) for one column."""
        return self._events.rows[self._events.starts[event_ids] + t, column]

    def load_all(self) -> None:
        """One slot per event, in order (needs n_slots == n_events)."""
        if self.n_slots != self.n_events:
            raise ValueError("load_all needs one slot per event")
        self.load(np.arange(self.n_events), np.arange(self.n_events))

    def true_observation(self) -> np.ndarray:
        """(n_slots, 3) float64 true state: spacing_m, follower_speed_mps, relative_speed_mps."""
        return np.stack([self.spacing_m, self.follower_speed_mps, self.relative_speed_mps], axis=1)

    def observation(self) -> np.ndarray:
        """(n_slots, 3) float32 reading: spacing_m, follower_speed_mps, relative_speed_mps (the true
        state, unless the plant's sensor is delayed or noisy)."""
        if not self.sensor.enabled:
            return self.true_observation().astype(np.float32)
        return self.sensor.read(self.event_of_slot, self.t).astype(np.float32)

    def lead_valid(self) -> np.ndarray:
        """(n_slots,) bool: the radar sees a lead now (the event's row has one, within the plant's range)."""
        in_range = self.spacing_m <= self.plant.radar_range_m
        if self._lead_rows is None:
            return in_range
        ev = np.maximum(self.event_of_slot, 0)
        return self._lead_rows[self._events.starts[ev] + self.t] & in_range

    def leader_speed_mps(self) -> np.ndarray:
        """The leader's speed now, from the data, per slot."""
        ev = np.maximum(self.event_of_slot, 0)
        return self._row(ev, self.t, LEADER_SPEED)

    def step(self, accel_mps2: np.ndarray) -> StepResult:
        """Apply one command per slot (clipped to the plant's bounds, through its actuator); idle slots ignore it."""
        accel = self.bounded(accel_mps2)
        act = self.active
        accel = self.actuator.apply(accel, act)
        if self._grade_accel_mps2:
            accel = accel + self._grade_accel_mps2
        ev = np.maximum(self.event_of_slot, 0)
        t_next = np.minimum(self.t + 1, self.lengths[ev] - 1)
        leader_next = self._row(ev, t_next, LEADER_SPEED)
        nxt = kinematic_step(self.spacing_m, self.follower_speed_mps, self.relative_speed_mps, leader_next, accel,
                             self.dt_s)
        lead_next = np.ones(self.n_slots, dtype=bool)
        if self._any_no_lead:  # a lead that appears is first seen at the file's gap (a cut-in, a cut-out)
            lead_now = self._lead_rows[self._events.starts[ev] + self.t]
            lead_next = self._lead_rows[self._events.starts[ev] + t_next]
            appears = lead_next & ~lead_now
            spacing = np.where(appears, self._row(ev, t_next, SPACING), nxt.spacing_m)
            nxt = nxt._replace(spacing_m=np.where(lead_now & ~lead_next, UNSEEN_GAP_M, spacing))  # the lead left
        jerk = (nxt.accel_realised_mps2 - self.accel_prev_mps2) / self.dt_s
        terms = reward_terms(nxt.spacing_m, nxt.follower_speed_mps, nxt.relative_speed_mps, jerk, self.reward_config)
        zero = np.zeros(self.n_slots)
        terms = RewardTerms(*(np.where(act, np.broadcast_to(x, (self.n_slots,)), zero) for x in
                              (terms.reward, terms.f_ttc, terms.f_headway, terms.f_jerk)))
        self.spacing_m = np.where(act, nxt.spacing_m, self.spacing_m)
        self.follower_speed_mps = np.where(act, nxt.follower_speed_mps, self.follower_speed_mps)
        self.relative_speed_mps = np.where(act, nxt.relative_speed_mps, self.relative_speed_mps)
        self.accel_prev_mps2 = np.where(act, nxt.accel_realised_mps2, self.accel_prev_mps2)
        self.t = np.where(act, t_next, self.t)
        self.sensor.push(self.true_observation(), act)
        terminated = act & is_collision(self.spacing_m) & lead_next
        truncated = act & ~terminated & (self.t >= self.lengths[ev] - 1)
        self.active = act & ~(terminated | truncated)
        return StepResult(self.observation(), terms, terminated, truncated, act.copy(),
                          np.where(act, nxt.accel_realised_mps2, 0.0))

    def bounded(self, accel_mps2: np.ndarray) -> np.ndarray:
        """The commands as the actuator takes them: NaN -> 0, clipped to the plant's bounds."""
        return np.clip(np.nan_to_num(np.asarray(accel_mps2, dtype=np.float64).reshape(self.n_slots), nan=0.0),
                       self.plant.accel_min_mps2, self.plant.accel_max_mps2)


class Trajectories:
    """Closed-loop (or human) trajectories of N events, each valid for ``lengths[i]`` steps.

    Stored without padding: the steps of all events one after the other (``*_steps``, flat
    arrays of ``lengths.sum()`` values; event i is ``[starts[i], starts[i] + lengths[i])``,
    its commands ``[command_starts[i], ... + lengths[i] - 1)``), so the memory is that of
    the steps. ``runtime.scoring.metrics`` scores these flat arrays.

    The padded arrays of the first version, ``spacing_m``, ``follower_speed_mps``,
    ``leader_speed_mps`` ((N, width), padded with each event's last value) and
    ``accel_command_mps2`` and ``envelope_reason`` ((N, width - 1), padded with 0), are built anew on every access,
    for figures and hand checks; writing into one changes nothing here. ``width`` is the
    longest event of the data (a rollout cut short by a collision keeps its event's width),
    or the width of the arrays given. The constructor takes that padded form (values beyond
    ``lengths`` are ignored); :meth:`from_steps` takes the flat one.
    """

    def __init__(self, spacing_m: np.ndarray, follower_speed_mps: np.ndarray, leader_speed_mps: np.ndarray,
                 lengths: np.ndarray, collided: np.ndarray, accel_command_mps2: np.ndarray | None = None,
                 envelope_reason: np.ndarray | None = None) -> None:
        spacing = np.asarray(spacing_m, dtype=np.float64)
        width = spacing.shape[1]
        lengths = np.minimum(np.asarray(lengths, dtype=np.int64), width)  # no more steps than columns
        valid = np.arange(width)[None, :] < lengths[:, None]
        commands = reasons = None
        if accel_command_mps2 is not None:
            cmd = np.asarray(accel_command_mps2, dtype=np.float64)
            commands = cmd[np.arange(cmd.shape[1])[None, :] < lengths[:, None] - 1]
        if envelope_reason is not None:
            why = np.asarray(envelope_reason, dtype=np.int8)
            reasons = why[np.arange(why.shape[1])[None, :] < lengths[:, None] - 1]
        self._init_steps(spacing[valid], np.asarray(follower_speed_mps, dtype=np.float64)[valid],
                         np.asarray(leader_speed_mps, dtype=np.float64)[valid], lengths, collided, commands, width,
                         reasons)

    def _init_steps(self, spacing: np.ndarray, speed: np.ndarray, leader: np.ndarray, lengths: np.ndarray,
                    collided: np.ndarray, commands: np.ndarray | None, width: int | None,
                    reasons: np.ndarray | None = None) -> None:
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.starts = _starts(self.lengths)
        self.width = int(self.lengths.max(initial=0)) if width is None else int(width)
        steps = int(self.lengths.sum())
        if not (len(spacing) == len(speed) == len(leader) == steps) or self.lengths.max(initial=0) > self.width:
            raise ValueError(f"trajectories of {steps} steps (width {self.width}) need {steps} values per quantity")
        self.spacing_steps = np.asarray(spacing, dtype=np.float64)
        self.follower_speed_steps = np.asarray(speed, dtype=np.float64)
        self.leader_speed_steps = np.asarray(leader, dtype=np.float64)
        self.collided = np.asarray(collided, dtype=bool)
        self.command_steps = None if commands is None else np.asarray(commands, dtype=np.float64)
        """(sum of max(lengths - 1, 0),) the controller's commands, where known (not for humans), as sent
        (after the safety envelope)."""
        self.reason_steps = None if reasons is None else np.asarray(reasons, dtype=np.int8)
        """Aligned with ``command_steps``: what the safety envelope did each step (``runtime.safety.envelope.REASONS``;
        0: nothing); None when the rollout ran without it."""

    @classmethod
    def from_steps(cls, spacing_steps: np.ndarray, follower_speed_steps: np.ndarray, leader_speed_steps: np.ndarray,
                   lengths: np.ndarray, collided: np.ndarray, command_steps: np.ndarray | None = None,
                   width: int | None = None, reason_steps: np.ndarray | None = None) -> Trajectories:
        """From the flat form: every event's steps one after the other, event by event;
        ``width`` (default: the longest event) is that of the padded arrays."""
        traj = cls.__new__(cls)
        traj._init_steps(spacing_steps, follower_speed_steps, leader_speed_steps, lengths, collided, command_steps,
                         width, reason_steps)
        return traj

    @classmethod
    def human(cls, events: Sequence[Event | np.ndarray]) -> Trajectories:
        """The recorded human trajectories of the events."""
        ev = _EventRows.of(events)
        spacing = np.ascontiguousarray(ev.rows[:, SPACING])
        collided = is_collision(segment_min(spacing, ev.lengths))  # its closest approach
        return cls.from_steps(spacing, np.ascontiguousarray(ev.rows[:, FOLLOWER_SPEED]),
                              np.ascontiguousarray(ev.rows[:, LEADER_SPEED]), ev.lengths, collided)

    @property
    def command_starts(self) -> np.ndarray:
        return _starts(np.maximum(self.lengths - 1, 0))

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored arrays (for checks that memory follows the steps)."""
        arrays = (self.spacing_steps, self.follower_speed_steps, self.leader_speed_steps, self.lengths,
                  self.starts, self.collided, self.command_steps, self.reason_steps)
        return sum(a.nbytes for a in arrays if a is not None)

    @staticmethod
    def _padded(steps: np.ndarray, lengths: np.ndarray, width: int, fill_last: bool) -> np.ndarray:
        valid = np.arange(width)[None, :] < lengths[:, None]
        out = np.zeros((len(lengths), width))
        out[valid] = steps
        if fill_last and steps.size:
            last = np.where(lengths > 0, steps[np.maximum(np.cumsum(lengths) - 1, 0)], 0.0)
            out = np.where(valid, out, last[:, None])
        return out

    @property
    def spacing_m(self) -> np.ndarray:
        """(N, width) spacing in m, padded with each event's last value (built on access)."""
        return self._padded(self.spacing_steps, self.lengths, self.width, fill_last=True)

    @property
    def follower_speed_mps(self) -> np.ndarray:
        """(N, width) follower speed in m/s, padded with each event's last value (built on access)."""
        return self._padded(self.follower_speed_steps, self.lengths, self.width, fill_last=True)

    @property
    def leader_speed_mps(self) -> np.ndarray:
        """(N, width) leader speed in m/s, padded with each event's last value (built on access)."""
        return self._padded(self.leader_speed_steps, self.lengths, self.width, fill_last=True)

    @property
    def relative_speed_mps(self) -> np.ndarray:
        return self.leader_speed_mps - self.follower_speed_mps

    @property
    def accel_command_mps2(self) -> np.ndarray | None:
        """(N, width - 1) commands in m/s^2, 0 beyond each event (built on access), or None for humans."""
        if self.command_steps is None:
            return None
        return self._padded(self.command_steps, np.maximum(self.lengths - 1, 0), max(self.width - 1, 0),
                            fill_last=False)

    @property
    def envelope_reason(self) -> np.ndarray | None:
        """(N, width - 1) int8 reason codes of the safety envelope, 0 beyond each event (built on access), or
        None when the rollout ran without it."""
        if self.reason_steps is None:
            return None
        return self._padded(self.reason_steps, np.maximum(self.lengths - 1, 0), max(self.width - 1, 0),
                            fill_last=False).astype(np.int8)


def segment_min(values: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Minimum of each of consecutive segments of ``values`` with these lengths (+inf when empty)."""
    out = np.full(len(lengths), np.inf)
    full = lengths > 0
    if full.any():
        out[full] = np.minimum.reduceat(values, _starts(lengths)[full])
    return out


def rollout(controller: Controller, events: Sequence[Event | np.ndarray], reward: RewardConfig = RewardConfig(),
            envelope: EnvelopeConfig | None = None, plant: PlantConfig = PlantConfig(),
            cruise: CruiseConfig | None = None, set_speeds: Sequence[np.ndarray] | None = None) -> Trajectories:
    """Drive every event closed loop with ``controller``, all events at once (one batch).

    The controller's commands are clipped to the policy's [-3, 3] m/s^2 (as the supervisor
    does); ``cruise`` (when given: adaptive cruise control, ``runtime.safety.cruise``) then takes the
    lower of them and the cruise command, cruises where no lead is seen, stops and holds behind a
    stopped leader and keeps the ISO 15622 profile (``set_speeds``: each event's set speed per row,
    a driver's changes; else the config's); ``envelope`` (when given and enabled) then
    limits them as the runtime's supervisor does, where a lead is seen; ``plant`` is the simulated
    car's actuator and sensors. Each event's steps are
    recorded into its own stretch of flat arrays as long as its data, so the recording costs
    the data's size, whatever the longest event.
    """
    sim = BatchSimulator(events, reward=reward, plant=plant)
    sim.load_all()
    n, data_lengths = sim.n_events, sim.lengths
    starts = _starts(data_lengths)
    command_starts = starts - np.arange(n)  # event i has data_lengths[i] - 1 commands
    total = int(data_lengths.sum())
    spacing, speed, commands = np.empty(total), np.empty(total), np.zeros(total - n)
    spacing[starts], speed[starts] = sim.spacing_m, sim.follower_speed_mps
    lengths = np.ones(n, dtype=np.int64)
    collided = np.zeros(n, dtype=bool)
    controller.reset(n)
    guard = Envelope(envelope, n, sim.dt_s) if envelope is not None and envelope.enabled else None
    reasons = np.zeros(total - n, dtype=np.int8) if guard is not None else None
    rows = np.arange(n)
    acc = Cruise(cruise, n, sim.dt_s) if cruise is not None else None
    schedule = np.concatenate([np.asarray(v, dtype=np.float64) for v in set_speeds]) if set_speeds else None
    while sim.active.any():
        obs = sim.observation()
        if acc is not None and schedule is not None:
            acc.set_speed_mps = schedule[starts + sim.t].astype(np.float32)
        lead = sim.lead_valid() if acc is not None else None
        if lead is not None:  # no lead: the follower sees one far ahead at its own speed (its command unused)
            obs = np.where(lead[:, None], obs, no_lead_observation(obs[:, 1]))
        accel = np.clip(np.nan_to_num(np.asarray(controller.act(obs), dtype=np.float64).reshape(n), nan=0.0),
                        C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)
        if acc is not None:
            accel, _ = acc.command(obs, lead, accel)
        code = None
        if guard is not None:
            limited, code = guard.limit(obs, accel)
            if lead is not None:
                limited, code = np.where(lead, limited, accel), np.where(lead, code, 0).astype(np.int8)
            accel = limited
            guard.sent(accel)
            if lead is not None:
                guard.lost_lead(~lead)
        if acc is not None:
            acc.sent(accel)
        t = sim.t.copy()
        res = sim.step(accel)
        idx = rows[res.stepped]
        commands[command_starts[idx] + t[idx]] = sim.bounded(accel)[idx]  # as step() applied it
        if reasons is not None and code is not None:
            reasons[command_starts[idx] + t[idx]] = code[idx]
        spacing[starts[idx] + t[idx] + 1] = sim.spacing_m[idx]
        speed[starts[idx] + t[idx] + 1] = sim.follower_speed_mps[idx]
        lengths[idx] = t[idx] + 2
        collided |= res.terminated
    # an event that ended early (collision) leaves the end of its stretch unused: keep the steps driven
    keep = _positions(data_lengths) < np.repeat(lengths, data_lengths)
    keep_cmd = _positions(data_lengths - 1) < np.repeat(lengths - 1, data_lengths - 1)
    return Trajectories.from_steps(spacing[keep], speed[keep], sim._events.rows[keep, LEADER_SPEED], lengths,
                                   collided, commands[keep_cmd], width=int(data_lengths.max()),
                                   reason_steps=None if reasons is None else reasons[keep_cmd])


def _positions(lengths: np.ndarray) -> np.ndarray:
    """For consecutive segments of these lengths: each element's index within its segment."""
    return np.arange(int(lengths.sum())) - np.repeat(_starts(lengths), lengths)
