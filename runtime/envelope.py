"""The safety envelope: the one rule that keeps the follower able to stop behind any leader
that brakes no harder than a car can. Used by the runtime's supervisor (one car, each period)
and by batch rollouts (evaluation, the scenario suite), vectorised over cars.

**Safe distance.** Responsibility-Sensitive Safety (Shalev-Shwartz, Shammah and Shashua
2017, "On a Formal Model of Safe and Scalable Self-driving Cars", Definition 1 and Lemma 2):
a gap is safe for a response time rho if, whatever the leader does while braking at most
``b_l`` (``leader_brake_mps2``), a follower that accelerates at most ``A``
(``follower_accel_mps2``) during rho and then brakes at least ``b_f`` (``follower_brake_mps2``)
until it stops does not reach the leader. That gap is (Lemma 2, with v the follower's and
v_l the leader's speed)

    d_min = [ v rho + A rho^2 / 2 + (v + A rho)^2 / (2 b_f) - v_l^2 / (2 b_l) ]_+

:func:`rss_safe_distance_m`. Here rho = dt + ``actuator_delay_s`` + ``sensor_delay_s``: a
command decided now acts after the actuator delay for one period, and only the next
period's command can brake; a reading is ``sensor_delay_s`` old. The envelope keeps
``min_gap_m`` on top of d_min. The *safe set* is S >= d_min + min_gap (:func:`in_safe_set`).

**The rule** (:func:`envelope_step`; :class:`Envelope` keeps its state). Each period, with
the gap S (the reading less ``gap_error_m``), the follower's speed v, the leader's speed
v_l = max(v + relative speed - ``relative_speed_error_mps``, 0) and
R = the largest command sent during the last k = ceil((rho - dt) / dt) periods (those can
still act during the delay; before any command was sent, R = A, the worst case):

1. The distance the follower may still travel: ``budget = S - min_gap + v_l^2 / (2 b_l)``
   (the leader braking at b_l still travels v_l^2 / (2 b_l)).
2. ``a1`` = the largest acceleration a such that "a during all of rho, then b_f to a stop"
   fits the budget (:func:`_max_accel_then_brake` with duration rho, speed v).
3. If ``a1 >= R`` the command may be a1: c* = a1. Otherwise the commands in the pipeline
   already ask for more than a1: the follower is taken to accelerate at R during the delay
   (rho - dt), reaching speed v1 after x1 metres (:func:`_travel`), and c* = the largest a
   such that "a during one period dt from v1, then b_f" fits ``budget - x1``, at most R.
4. Barrier rate (a discrete-time control barrier function, h(t+1) >= (1 - gamma) h(t)):
   the *slack* of a plan is ``budget`` minus the plan's travel (:func:`plan_travel_m`). Within
   the policy's range the envelope lets the slack shrink by at most ``slack_rate`` (gamma =
   0.3) of the last period's per period, so it starts braking gently before the boundary
   instead of at it: c_rate = c* with ``budget - (1 - gamma) * last slack``, and c* becomes
   ``max(c_rate, min(c*, -3))`` (never braking harder than -3 for the rate; never more than
   c* allows).
5. The command sent is ``min(controller's command, max(c*, emergency_accel_mps2))``: the
   controller's command when it fits, else the braking that keeps the follower's worst case
   behind the leader's, down to the emergency bound (-8 m/s^2); when nothing fits
   (c* below the bound, or minus infinity) it is the emergency bound.
6. Release, after a period in which the envelope lowered the command: (a) hysteresis: the
   bound of step 5 is at most ``max(c*_hold, 0)``, c*_hold being c* with ``release_margin_m``
   more gap, so the follower accelerates again only once that much more gap is there (it is
   never made to brake harder for it; a car stopped behind a stopped leader stays stopped
   instead of creeping and braking in turn); (b) rate limit: the command rises by at most
   ``release_jerk_mps3 * dt`` per period until it meets the controller's again (braking
   longer than needed never breaks the rule; a jump from -8 to the controller's command
   would be a jerk spike).
7. Keep the slack of the plan the command actually sent certifies, for step 4 next period.

:func:`_max_accel_then_brake` (duration T, speed v, budget B, braking b): the travel of
"a during T, then b" is ``(v + w) T / 2 + w^2 / (2 b)`` with w = v + a T >= 0, so with
``q = B - v T / 2``:

* q >= 0: ``w = sqrt((b T / 2)^2 + 2 b q) - b T / 2`` and ``a = (w - v) / T``;
* q < 0 and B > 0: the follower must stop within T: ``a = -v^2 / (2 B)``;
* B <= 0: no acceleration fits: ``a = -inf``.

:func:`_travel` (speed v, acceleration a, duration T): if v + a T >= 0 it travels
``(2 v + a T) T / 2`` and ends at v + a T, else it stops after ``v^2 / (-2 a)``.

Every step is plain float64 arithmetic (+, -, *, /, sqrt, min, max, select) in this order,
written once over an operations namespace: numpy's for a batch (rollouts), Python floats for
one car (the supervisor), with bit-identical results; a port to C gives the same numbers.

**Why this never collides** (the property ``tests/test_envelope.py`` checks). Each period
in which c* >= the emergency bound *certifies* a plan: "at most max(R, command) during the
delay, at most the command during the next period, then b_f to a stop" keeps the gap >= min_gap
against a leader braking at b_l. Every later period either certifies a new plan or sends
the emergency bound, which honours the last plan (the commands sent after it are all -8, and
-8 <= -b_f), so some certified plan always bounds the follower. Along a certified plan the
gap first grows while the leader is faster and then shrinks until the follower stops (this
needs b_f <= b_l and the emergency bound >= -b_l: the follower never brakes harder than
the leader can), so its smallest value is now or at the end: positive. A real leader that
brakes less, and a follower that accelerates less than the plan, only open the gap. Steps
4 and 6 only ever lower the bound below c*, so they keep every plan certified.

Assumptions, all of them needed: the leader never brakes harder than ``leader_brake_mps2``;
the car brakes at least ``follower_brake_mps2`` when commanded the emergency bound, and
applies no more than the command otherwise; the actuator's delay is at most
``actuator_delay_s`` (any smaller one is covered) and the readings are at most
``sensor_delay_s`` old and within ``gap_error_m`` / ``relative_speed_error_mps`` of the truth
(0 by default: exact); the run starts in the safe set (else, e.g. right after a
cut-in, no envelope can promise anything: it brakes at the emergency bound until it can).
Unbounded (Gaussian) sensor noise and first-order actuator lags are outside the guarantee
(the scenario suite measures them).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from runtime import constants as C

EMERGENCY_ACCEL_MPS2: float = -8.0
"""The envelope's emergency braking bound (dry asphalt: about 0.8 g); the actuator takes it."""
OPENPILOT_ACTUATOR_DELAY_S: float = 0.15
"""openpilot's default longitudinal actuator delay (``CarParams.longitudinalActuatorDelay``)."""
REASONS: tuple[str, ...] = ("", "envelope_limit", "envelope_emergency", "envelope_release")
"""Reason of each code :meth:`Envelope.limit` returns: 0 none; 1 the command lowered within the
policy's [-3, 3]; 2 lowered below -3 (the emergency authority); 3 held back by the release ramp."""
REASON_NONE, REASON_LIMIT, REASON_EMERGENCY, REASON_RELEASE = range(4)


@dataclass(frozen=True)
class EnvelopeConfig:
    """The envelope's assumptions and bounds (the defaults are the documented behaviour)."""

    enabled: bool = True
    """On by default for every controller (``--envelope off`` turns it off)."""
    actuator_delay_s: float = OPENPILOT_ACTUATOR_DELAY_S
    """Largest delay between a command and its action that the envelope covers (part of rho)."""
    sensor_delay_s: float = 0.0
    """Largest age of a reading that the envelope covers (part of rho)."""
    leader_brake_mps2: float = 8.0
    """The leader's maximum braking, RSS's a_max,brake (dry asphalt)."""
    follower_brake_mps2: float = 8.0
    """The follower's guaranteed emergency braking, RSS's a_min,brake; at most the leader's."""
    follower_accel_mps2: float = C.ACCEL_MAX_MPS2
    """The follower's maximum acceleration during rho, RSS's a_max,accel (the policy's bound)."""
    emergency_accel_mps2: float = EMERGENCY_ACCEL_MPS2
    """The lowest command the envelope sends; in [-leader_brake, -follower_brake]."""
    gap_error_m: float = 0.0
    """Largest error of a gap reading the envelope covers: it plans with the gap this much shorter."""
    relative_speed_error_mps: float = 0.0
    """Largest error of a relative-speed reading it covers: it plans with the leader this much slower."""
    min_gap_m: float = 1.0
    """Gap kept on top of the RSS distance (covers the simulator's discrete stopping too)."""
    slack_rate: float = 0.3
    """Discrete-time barrier rate: within the policy's [-3, 3] the envelope lets the plan's slack (the gap it
    has to spare) shrink by at most this share per period, so it brakes gently ahead of the boundary."""
    release_margin_m: float = 0.5
    """Hysteresis: after the envelope lowered a command, it lets the follower accelerate again only once the
    gap has this much more than it needs (so a car stopped behind a stopped leader stays stopped)."""
    release_jerk_mps3: float = C.PAPER_HUMAN_JERK_RANGE_MPS3
    """Largest rise of the command per second while the envelope lets go: 10 m/s^3, the NGSIM drivers'
    own jerk range (the paper's Fig. "jerkres"); -8 to 0 m/s^2 in 0.8 s."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name != "enabled" and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"EnvelopeConfig.{f.name} must be a finite number, got {v!r}")
        for name in ("leader_brake_mps2", "follower_brake_mps2", "follower_accel_mps2", "release_jerk_mps3"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"EnvelopeConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("actuator_delay_s", "sensor_delay_s", "gap_error_m", "relative_speed_error_mps", "min_gap_m",
                     "release_margin_m"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"EnvelopeConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.slack_rate <= 1.0:
            raise ValueError(f"EnvelopeConfig.slack_rate must lie in (0, 1], got {self.slack_rate}")
        if self.follower_brake_mps2 > self.leader_brake_mps2:
            raise ValueError("EnvelopeConfig: follower_brake_mps2 must not exceed leader_brake_mps2 (RSS's stopping-"
                             "point argument needs it)")
        if not -self.leader_brake_mps2 <= self.emergency_accel_mps2 <= -self.follower_brake_mps2:
            raise ValueError("EnvelopeConfig: emergency_accel_mps2 must lie in [-leader_brake_mps2, "
                             f"-follower_brake_mps2], got {self.emergency_accel_mps2}")

    @property
    def delay_s(self) -> float:
        """The part of rho before this period's command acts: actuator delay + sensor delay."""
        return self.actuator_delay_s + self.sensor_delay_s

    def response_time_s(self, dt_s: float) -> float:
        """RSS's rho: one control period plus the delays."""
        return dt_s + self.delay_s

    def history_periods(self, dt_s: float) -> int:
        """k: the previous commands that can still act during the delay."""
        return int(math.ceil(self.delay_s / dt_s - 1e-9))

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


OFF = EnvelopeConfig(enabled=False)


def rss_safe_distance_m(follower_speed_mps, leader_speed_mps, config: EnvelopeConfig = EnvelopeConfig(),
                        dt_s: float = C.DT_S) -> np.ndarray:
    """RSS Lemma 2: the safe longitudinal distance d_min (m), vectorised."""
    v = np.maximum(np.asarray(follower_speed_mps, dtype=np.float64), 0.0)
    v_l = np.maximum(np.asarray(leader_speed_mps, dtype=np.float64), 0.0)
    rho, a = config.response_time_s(dt_s), config.follower_accel_mps2
    w = v + a * rho
    d = v * rho + 0.5 * a * rho * rho + w * w / (2.0 * config.follower_brake_mps2) \
        - v_l * v_l / (2.0 * config.leader_brake_mps2)
    return np.maximum(d, 0.0)


def in_safe_set(spacing_m, follower_speed_mps, leader_speed_mps, config: EnvelopeConfig = EnvelopeConfig(),
                dt_s: float = C.DT_S) -> np.ndarray:
    """True where the gap is at least the RSS distance plus ``min_gap_m`` (with the readings' error
    bounds against it: the gap ``gap_error_m`` shorter, the leader ``relative_speed_error_mps`` slower)."""
    v_l = np.asarray(leader_speed_mps, dtype=np.float64) - config.relative_speed_error_mps
    return np.asarray(spacing_m) - config.gap_error_m >= rss_safe_distance_m(follower_speed_mps, v_l, config, dt_s) \
        + config.min_gap_m


class _Ops:
    """The four non-arithmetic operations the rule uses. The rule is written once over them:
    numpy's for a batch of cars (rollouts), plain floats for one car (the supervisor's period,
    where numpy's per-call overhead would be most of the cost). Same IEEE float64 results."""

    def __init__(self, where, maximum, minimum, sqrt) -> None:
        self.where, self.maximum, self.minimum, self.sqrt = where, maximum, minimum, sqrt


NUMPY_OPS = _Ops(np.where, np.maximum, np.minimum, np.sqrt)
FLOAT_OPS = _Ops(lambda c, a, b: a if c else b, max, min, math.sqrt)


def _travel(v, a, duration_s: float, ops: _Ops = NUMPY_OPS):
    """(distance, end speed) of a car at speed v accelerating at a for ``duration_s`` (stopping at 0)."""
    w = v + a * duration_s
    moving = w >= 0.0
    stop_m = v * v / ops.where(moving, 1.0, -2.0 * a)
    return ops.where(moving, (v + w) * duration_s * 0.5, stop_m), ops.where(moving, w, 0.0)


def _max_accel_then_brake(v, budget_m, duration_s: float, brake_mps2: float, ops: _Ops = NUMPY_OPS):
    """The largest a such that "a during ``duration_s``, then ``brake_mps2`` to a stop" travels at most
    ``budget_m`` (-inf where none does)."""
    half_bt = 0.5 * brake_mps2 * duration_s
    q = budget_m - 0.5 * v * duration_s
    w = ops.sqrt(half_bt * half_bt + 2.0 * brake_mps2 * ops.maximum(q, 0.0)) - half_bt
    keeps_moving = (w - v) / duration_s
    stops_within = -v * v / (2.0 * ops.where(budget_m > 0.0, budget_m, 1.0))
    return ops.where(q >= 0.0, keeps_moving, ops.where(budget_m > 0.0, stops_within, -math.inf))


def _budget_m(gap_m, leader_speed_mps, config: EnvelopeConfig, extra_gap_m=0.0):
    """Step 1: how far the follower may still travel (gap less what it keeps, plus the leader's stop)."""
    return gap_m - (config.min_gap_m + extra_gap_m) + leader_speed_mps * leader_speed_mps / (
        2.0 * config.leader_brake_mps2)


def _max_safe_accel(gap_m, v, v_l, recent_max, config: EnvelopeConfig, dt_s: float, extra_gap_m, ops: _Ops):
    """Steps 1-3 on clean inputs (v, v_l >= 0)."""
    budget = _budget_m(gap_m, v_l, config, extra_gap_m)
    a1 = _max_accel_then_brake(v, budget, config.response_time_s(dt_s), config.follower_brake_mps2, ops)
    if config.delay_s <= 0.0:
        return a1
    x1, v1 = _travel(v, recent_max, config.delay_s, ops)
    a2 = ops.minimum(_max_accel_then_brake(v1, budget - x1, dt_s, config.follower_brake_mps2, ops), recent_max)
    return ops.where(a1 >= recent_max, a1, a2)


def _plan_travel(v, accel, recent_max, config: EnvelopeConfig, dt_s: float, ops: _Ops):
    """The follower's travel along the plan ``accel`` certifies: max(R, a) during the delay, a for one
    period, then ``follower_brake_mps2`` to a stop."""
    if config.delay_s > 0.0:
        x1, v1 = _travel(v, ops.maximum(recent_max, accel), config.delay_s, ops)
    else:
        x1, v1 = 0.0, v
    x2, v2 = _travel(v1, accel, dt_s, ops)
    return x1 + x2 + v2 * v2 / (2.0 * config.follower_brake_mps2)


def max_safe_accel_mps2(spacing_m, follower_speed_mps, leader_speed_mps, recent_max_mps2,
                        config: EnvelopeConfig = EnvelopeConfig(), dt_s: float = C.DT_S,
                        extra_gap_m: float | np.ndarray = 0.0) -> np.ndarray:
    """c*: the largest command this period that keeps the follower's worst case behind the
    leader's, ``min_gap_m + extra_gap_m`` short of it (steps 1-3 of the module docstring); -inf
    where none does. ``recent_max_mps2`` is R. Vectorised."""
    v = np.maximum(np.asarray(follower_speed_mps, dtype=np.float64), 0.0)
    v_l = np.maximum(np.asarray(leader_speed_mps, dtype=np.float64), 0.0)
    return _max_safe_accel(np.asarray(spacing_m, dtype=np.float64), v, v_l, np.asarray(recent_max_mps2, np.float64),
                           config, dt_s, extra_gap_m, NUMPY_OPS)


def plan_travel_m(follower_speed_mps, accel_mps2, recent_max_mps2, config: EnvelopeConfig = EnvelopeConfig(),
                  dt_s: float = C.DT_S) -> np.ndarray:
    """The follower's travel along the plan ``accel_mps2`` certifies (vectorised)."""
    v = np.maximum(np.asarray(follower_speed_mps, dtype=np.float64), 0.0)
    return _plan_travel(v, np.asarray(accel_mps2, np.float64), np.asarray(recent_max_mps2, np.float64), config,
                        dt_s, NUMPY_OPS)


def envelope_step(config: EnvelopeConfig, dt_s: float, gap_m, follower_speed_mps, relative_speed_mps, accel_mps2,
                  recent_max_mps2, last_sent_mps2, engaged, slack_m, ops: _Ops = NUMPY_OPS):
    """Steps 1-6 for one period: (command, reason code, engaged now, budget) from the reading, the
    controller's command, R, the last command sent, whether the envelope lowered it, and the last
    plan's slack (inf: unknown). The one definition of the rule; :class:`Envelope` keeps its state."""
    cfg = config
    # the readings' error bounds against the follower: a shorter gap, a slower leader
    gap = gap_m - cfg.gap_error_m
    v = ops.maximum(follower_speed_mps, 0.0)
    v_l = ops.maximum(follower_speed_mps + relative_speed_mps - cfg.relative_speed_error_mps, 0.0)
    # steps 1-3 for the gap to keep: min_gap (c*), + (1 - gamma) * the last slack (step 4; 0 where
    # none is known), + release_margin (step 6a)
    keep = ops.where(slack_m < math.inf, (1.0 - cfg.slack_rate) * ops.maximum(slack_m, 0.0), 0.0)
    c_star = _max_safe_accel(gap, v, v_l, recent_max_mps2, cfg, dt_s, 0.0, ops)
    c_rate = _max_safe_accel(gap, v, v_l, recent_max_mps2, cfg, dt_s, keep, ops)
    c_hold = _max_safe_accel(gap, v, v_l, recent_max_mps2, cfg, dt_s, cfg.release_margin_m, ops)
    c_star = ops.maximum(c_rate, ops.minimum(c_star, C.ACCEL_MIN_MPS2))  # step 4: barrier rate within [-3, 3]
    c_star = ops.where(engaged, ops.minimum(c_star, ops.maximum(c_hold, 0.0)), c_star)  # step 6a: hysteresis
    bound = ops.maximum(c_star, cfg.emergency_accel_mps2)  # step 5
    out = ops.minimum(accel_mps2, bound)
    code = ops.where(out < accel_mps2, ops.where(bound < C.ACCEL_MIN_MPS2, REASON_EMERGENCY, REASON_LIMIT),
                     REASON_NONE)
    cap = last_sent_mps2 + cfg.release_jerk_mps3 * dt_s  # step 6b: rate-limited release
    ramped = engaged & (out > cap)
    out = ops.where(ramped, cap, out)
    code = ops.where(ramped, REASON_RELEASE, code)
    return out, code, out < accel_mps2, _budget_m(gap, v_l, cfg)


class Envelope:
    """The envelope's state for ``n`` cars: the commands sent in the last k periods, the last one,
    the slack of the plan the last command certified, and whether the envelope lowered the last
    command (then the release is held back and ramped). One car runs the rule on plain floats,
    several on numpy arrays: the same arithmetic (``tests/test_envelope.py`` checks both agree)."""

    def __init__(self, config: EnvelopeConfig = EnvelopeConfig(), n: int = 1, dt_s: float = C.DT_S) -> None:
        self.config = config
        self.dt_s = dt_s
        self.k = config.history_periods(dt_s)
        self.reset(n)

    def reset(self, n: int) -> None:
        """Before any command: the pipeline is assumed to hold the most the follower can do."""
        self.n = n
        self.history_mps2 = np.full((n, self.k), self.config.follower_accel_mps2)
        self.last_sent_mps2 = np.zeros(n)
        self.engaged = np.zeros(n, dtype=bool)
        self.slack_m = np.full(n, np.inf)
        """Slack of the plan the last sent command certified (inf: none known, no rate limit)."""
        self._pending: tuple | None = None

    def _recent(self) -> np.ndarray:
        return self.history_mps2.max(axis=1) if self.k else np.full(self.n, -np.inf)

    def limit(self, observation: np.ndarray, accel_mps2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(command to send, reason code per car) for the controller's commands ``accel_mps2``
        (already within the policy's bounds) at ``observation`` (n, 3): spacing_m,
        follower_speed_mps, relative_speed_mps. Call :meth:`sent` with what was finally sent."""
        obs = np.asarray(observation, dtype=np.float64).reshape(self.n, 3)
        u = np.asarray(accel_mps2, dtype=np.float64).reshape(self.n)
        recent = self._recent()
        if self.n == 1:
            o = obs[0]
            out, code, engaged, budget = envelope_step(
                self.config, self.dt_s, float(o[0]), float(o[1]), float(o[2]), float(u[0]), float(recent[0]),
                float(self.last_sent_mps2[0]), bool(self.engaged[0]), float(self.slack_m[0]), FLOAT_OPS)
            self.engaged[0] = engaged
            self._pending = (budget, max(float(o[1]), 0.0), float(recent[0]))
            return np.array([out]), np.array([code], dtype=np.int8)
        out, code, self.engaged, budget = envelope_step(self.config, self.dt_s, obs[:, 0], obs[:, 1], obs[:, 2], u,
                                                        recent, self.last_sent_mps2, self.engaged, self.slack_m)
        self._pending = (budget, np.maximum(obs[:, 1], 0.0), recent)
        return out, code.astype(np.int8)

    def sent(self, accel_mps2: np.ndarray) -> None:
        """Record the commands finally sent this period (the supervisor's fallback included), and the
        slack of the plan they certify (step 7; unknown in a period :meth:`limit` did not judge)."""
        a = np.asarray(accel_mps2, dtype=np.float64).reshape(self.n)
        if self._pending is None:
            self.slack_m = np.full(self.n, np.inf)
        elif self.n == 1:
            budget, v, recent = self._pending
            slack = budget - _plan_travel(v, float(a[0]), recent, self.config, self.dt_s, FLOAT_OPS)
            self.slack_m[0] = slack if math.isfinite(slack) else math.inf
        else:
            budget, v, recent = self._pending
            slack = budget - _plan_travel(v, a, recent, self.config, self.dt_s, NUMPY_OPS)
            self.slack_m = np.where(np.isfinite(slack), slack, np.inf)
        self._pending = None
        if self.k:
            self.history_mps2 = np.concatenate([self.history_mps2[:, 1:], a[:, None]], axis=1)
        self.last_sent_mps2 = a.copy()


# -- command line ------------------------------------------------------------------------------------
_PARAMS: tuple[tuple[str, str, str], ...] = (
    ("--envelope-delay-s", "actuator_delay_s", "largest actuator delay the envelope covers, s"),
    ("--envelope-sensor-delay-s", "sensor_delay_s", "largest age of a reading the envelope covers, s"),
    ("--envelope-gap-error-m", "gap_error_m", "largest error of a gap reading the envelope covers, m"),
    ("--envelope-relative-speed-error-mps", "relative_speed_error_mps",
     "largest error of a relative-speed reading the envelope covers, m/s"),
    ("--envelope-leader-brake", "leader_brake_mps2", "the leader's maximum braking the envelope assumes, m/s^2"),
    ("--envelope-brake", "follower_brake_mps2", "the follower's guaranteed emergency braking, m/s^2"),
    ("--envelope-min-gap-m", "min_gap_m", "gap kept on top of the RSS safe distance, m"),
)


def add_envelope_arguments(parser: Any, both: bool = False) -> None:
    """``--envelope on|off`` (``on|off|both`` with ``both``, the default then) and the envelope's
    main assumptions (argparse ``add_argument``)."""
    d = EnvelopeConfig()
    parser.add_argument("--envelope", choices=("on", "off", "both") if both else ("on", "off"),
                        default="both" if both else "on",
                        help="the safety envelope under every controller: RSS safe distance (Shalev-Shwartz et al. "
                             "2017), braking down to -8 m/s^2 when the gap would not be safe, released at 10 m/s^3 "
                             + ("('both': score each controller with and without it; default: both)" if both
                                else "(default: on)"))
    for flag, dest, text in _PARAMS:
        parser.add_argument(flag, dest=f"envelope_{dest}", type=float, default=getattr(d, dest), metavar="X",
                            help=f"{text} (default {getattr(d, dest)})")


def envelope_from_args(args: Any) -> EnvelopeConfig:
    """The ``EnvelopeConfig`` of parsed options; ValueError naming the option when one is wrong.
    The emergency bound stays -8 m/s^2 unless the leader is assumed to brake less (then -leader)."""
    values = {dest: getattr(args, f"envelope_{dest}") for _, dest, _ in _PARAMS}
    flag = {dest: f for f, dest, _ in _PARAMS}
    for dest, v in values.items():
        positive = dest.endswith("brake_mps2")
        if not (math.isfinite(v) and (v > 0.0 if positive else v >= 0.0)):
            raise ValueError(f"{flag[dest]}: must be a number {'> 0' if positive else '>= 0'}, got {v}")
    if values["follower_brake_mps2"] > values["leader_brake_mps2"]:
        raise ValueError(f"--envelope-brake: {values['follower_brake_mps2']:g} m/s^2 is more than "
                         f"--envelope-leader-brake {values['leader_brake_mps2']:g} (the envelope's argument needs the "
                         "follower to brake no harder than the leader can)")
    emergency = max(EMERGENCY_ACCEL_MPS2, -values["leader_brake_mps2"])
    if emergency > -values["follower_brake_mps2"]:
        raise ValueError(f"--envelope-brake: {values['follower_brake_mps2']:g} m/s^2 is more than the emergency "
                         f"bound {-EMERGENCY_ACCEL_MPS2:g} m/s^2 the actuator is sent")
    return EnvelopeConfig(enabled=args.envelope != "off", emergency_accel_mps2=emergency, **values)


def envelope_options(config: EnvelopeConfig) -> list[str]:
    """The command-line options that give ``config``'s assumptions (the defaults left out)."""
    d = EnvelopeConfig()
    out = [] if config.enabled else ["--envelope", "off"]
    for flag, dest, _ in _PARAMS:
        if getattr(config, dest) != getattr(d, dest):
            out += [flag, f"{getattr(config, dest):g}"]
    return out


def envelope_summary(config: EnvelopeConfig, dt_s: float = C.DT_S) -> dict[str, Any]:
    """The envelope's settings for a run summary (JSON-ready)."""
    return {**config.as_dict(), "response_time_s": round(config.response_time_s(dt_s), 9)}

