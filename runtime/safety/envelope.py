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

**Arithmetic: float32, one definition for Python and the C.** The rule computes in IEEE
binary32 (float32) on the float32 values of its inputs (the reading, the controller's command,
the commands sent), with the constants of :class:`EnvelopeParams` (each the float32 nearest to
its value, derived once from the config and the period: :func:`envelope_params`). Each +, -, *,
/ and sqrt is rounded to nearest, in exactly this order (p.X: a field of the params; R, the
last slack, the last command sent and ``engaged`` are the state):

* E1 ``gap = S - p.gap_error_m``; ``v = max(v_raw, 0)``; ``v_l = max((v_raw + rel) - p.relative_speed_error_mps, 0)``
* E2 ``keep = p.keep_share * max(slack, 0)`` if ``slack < inf``, else ``0``
* E3 ``c* = M(0)``, ``c_rate = M(keep)``, ``c_hold = M(p.release_margin_m)``, where M(extra) is:
  ``B = (gap - (p.min_gap_m + extra)) + (v_l * v_l) / p.two_leader_brake_mps2``;
  ``a1 = F(v, B, rho)``; without a delay (``p.has_delay`` false) M = a1; else
  ``(x1, v1) = T(v, R, delay)``, ``a2 = min(F(v1, B - x1, dt), R)``, M = a1 if ``a1 >= R`` else a2
* E4 ``c* = max(c_rate, min(c*, p.policy_min_accel_mps2))``; if engaged: ``c* = min(c*, max(c_hold, 0))``
* E5 ``bound = max(c*, p.emergency_accel_mps2)``; ``out = min(u, bound)``; code = none unless
  ``out < u``, then emergency if ``bound < p.policy_min_accel_mps2`` else limit
* E6 ``cap = last_sent + p.release_step_mps2``; if engaged and ``out > cap``: ``out = cap``,
  code = release; ``engaged = out < u``
* E7 after the command a is sent: ``slack = B0 - P(v, a, R)`` (B0: the B of M(0)), +inf where
  not finite or where the rule did not run this period; R, last_sent take a.

with F (T = rho or dt; ``half_T``, ``h = b_f T / 2`` and ``h2 = h^2`` from the params),
T and P:

* ``F(v, B, T)``: ``q = B - v * half_T``; if ``q >= 0``: ``((sqrt(h2 + p.two_follower_brake_mps2 * q) - h) - v) / T``;
  elif ``B > 0``: ``-(v * v) / (B + B)``; else ``-inf``
* ``T(v, a, t)``: ``w = v + a * t``; if ``w >= 0``: ``((v + w) * half_t, w)``, else ``((v * v) / -(a + a), 0)``
* ``P(v, a, R)``: ``(x1, v1) = T(v, max(R, a), delay)``, ``(x2, v2) = T(v1, a, dt)``,
  ``(x1 + x2) + (v2 * v2) / p.two_follower_brake_mps2`` (without a delay: x1 = 0 and v1 = v, so x2 alone)

and ``max(a, b) = b if b > a else a``, ``min(a, b) = b if b < a else a`` (Python's builtins;
:data:`NUMPY_OPS` selects the same way, signed zeros included). The rule is written once over
an operations namespace: numpy's for a batch of cars (rollouts), numpy float32 scalars for one
car (the supervisor), with bit-identical results. The generated C (``train.export.codegen_c``:
the params as #defines, ``cf_envelope_*`` in the template, a correctly rounded ``cf_sqrtf``,
built with ``-ffp-contract=off`` so no fused multiply-add) performs the same operations in the
same order, so it gives the same bits on the same inputs: the envelope's discrete state
(engaged, the hysteresis, the reason) never parts ways between Python and C on a rounding
difference (``tests/runtime/controllers/test_c_policy.py`` checks it bit for bit). Against exact (float64)
arithmetic the float32 rule's c* is off by at most a few 1e-5 m/s^2 and its distances by a few
1e-5 m (``tests/runtime/safety/test_envelope.py`` measures it), far inside ``min_gap_m``.

**Why this never collides** (the property ``tests/runtime/safety/test_envelope.py`` checks). Each period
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
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.common.config_checks import check_numbers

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
        check_numbers(self, not_numbers=("enabled",),
                      positive=("leader_brake_mps2", "follower_brake_mps2", "follower_accel_mps2", "release_jerk_mps3"),
                      non_negative=("actuator_delay_s", "sensor_delay_s", "gap_error_m", "relative_speed_error_mps",
                                    "min_gap_m", "release_margin_m"))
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


F32 = np.float32
"""The rule's number type (IEEE binary32): what the generated C computes in."""


@dataclass(frozen=True)
class EnvelopeParams:
    """The numbers the rule computes with: each the float32 nearest to its value (worked out in
    float64 from an :class:`EnvelopeConfig` and the control period), and the two integers that
    shape the rule. The one home of the envelope's constants: the rule reads nothing else, and the C
    generator writes each field as ``#define CF_ENV_<FIELD>`` (``train.export.codegen_c``), so both
    compute with the same bits. Built by :func:`envelope_params`."""

    history_periods: int
    """k: the commands sent before this period that can still act during the delay."""
    has_delay: bool
    """Whether rho has a part before this period's command acts (steps 3 and 7 use the pipeline)."""
    dt_s: Any
    half_dt_s: Any
    delay_s: Any
    """rho - dt: actuator delay + sensor delay."""
    half_delay_s: Any
    response_time_s: Any
    """rho."""
    half_response_time_s: Any
    brake_half_dt: Any
    """b_f dt / 2 (h of F over one period)."""
    brake_half_dt_sq: Any
    brake_half_rho: Any
    """b_f rho / 2 (h of F over rho)."""
    brake_half_rho_sq: Any
    two_follower_brake_mps2: Any
    two_leader_brake_mps2: Any
    follower_accel_mps2: Any
    """A: what the pipeline is taken to hold before any command was sent."""
    emergency_accel_mps2: Any
    policy_min_accel_mps2: Any
    """The policy's lower bound (-3): below it the envelope's braking is an emergency."""
    gap_error_m: Any
    relative_speed_error_mps: Any
    min_gap_m: Any
    release_margin_m: Any
    keep_share: Any
    """1 - slack_rate: the share of the last slack the barrier keeps."""
    release_step_mps2: Any
    """release_jerk * dt: the largest rise of the command per period while the envelope lets go."""


def envelope_params(config: EnvelopeConfig, dt_s: float = C.DT_S, dtype: Any = F32) -> EnvelopeParams:
    """The rule's constants for ``config`` at the period ``dt_s``, as ``dtype`` scalars (float32: the
    rule; float64 only to measure the float32 rule against exact arithmetic)."""
    d, rho, b = config.delay_s, config.response_time_s(dt_s), config.follower_brake_mps2
    return EnvelopeParams(
        history_periods=config.history_periods(dt_s), has_delay=d > 0.0,
        dt_s=dtype(dt_s), half_dt_s=dtype(dt_s / 2), delay_s=dtype(d), half_delay_s=dtype(d / 2),
        response_time_s=dtype(rho), half_response_time_s=dtype(rho / 2),
        brake_half_dt=dtype(b * dt_s / 2), brake_half_dt_sq=dtype((b * dt_s / 2) ** 2),
        brake_half_rho=dtype(b * rho / 2), brake_half_rho_sq=dtype((b * rho / 2) ** 2),
        two_follower_brake_mps2=dtype(2 * b), two_leader_brake_mps2=dtype(2 * config.leader_brake_mps2),
        follower_accel_mps2=dtype(config.follower_accel_mps2), emergency_accel_mps2=dtype(config.emergency_accel_mps2),
        policy_min_accel_mps2=dtype(C.ACCEL_MIN_MPS2), gap_error_m=dtype(config.gap_error_m),
        relative_speed_error_mps=dtype(config.relative_speed_error_mps), min_gap_m=dtype(config.min_gap_m),
        release_margin_m=dtype(config.release_margin_m), keep_share=dtype(1.0 - config.slack_rate),
        release_step_mps2=dtype(config.release_jerk_mps3 * dt_s))


class _Ops:
    """What the rule uses besides + - * /: select, max, min (Python's and the C's semantics:
    ``max(a, b) = b if b > a else a``), sqrt, and typed 0, 1, inf. The rule is written once
    over them: numpy's for a batch of cars (rollouts), numpy scalars for one car (the
    supervisor's period, where numpy's per-call overhead would be most of the cost)."""

    def __init__(self, where, maximum, minimum, sqrt, dtype) -> None:
        self.where, self.maximum, self.minimum, self.sqrt = where, maximum, minimum, sqrt
        self.zero, self.one, self.inf = dtype(0.0), dtype(1.0), dtype(math.inf)


def _array_ops(dtype) -> _Ops:
    return _Ops(np.where, lambda a, b: np.where(b > a, b, a), lambda a, b: np.where(b < a, b, a), np.sqrt, dtype)


NUMPY_OPS = _array_ops(F32)
"""A batch of cars, float32 arrays."""
SCALAR_OPS = _Ops(lambda c, a, b: a if c else b, max, min, np.sqrt, F32)
"""One car, numpy float32 scalars (bit-identical to NUMPY_OPS and to the C)."""


def _travel(v, a, duration_s, half_duration_s, ops: _Ops):
    """T: (distance, end speed) of a car at speed v accelerating at a for ``duration_s`` (stopping at 0)."""
    w = v + a * duration_s
    moving = w >= ops.zero
    stop_m = v * v / ops.where(moving, ops.one, -(a + a))
    return ops.where(moving, (v + w) * half_duration_s, stop_m), ops.where(moving, w, ops.zero)


def _max_accel_then_brake(v, budget_m, duration_s, half_duration_s, half_bt, half_bt_sq, p: EnvelopeParams,
                          ops: _Ops):
    """F: the largest a such that "a during ``duration_s``, then b_f to a stop" travels at most
    ``budget_m`` (-inf where none does)."""
    q = budget_m - v * half_duration_s
    w = ops.sqrt(half_bt_sq + p.two_follower_brake_mps2 * ops.maximum(q, ops.zero)) - half_bt
    keeps_moving = (w - v) / duration_s
    room = ops.where(budget_m > ops.zero, budget_m, ops.one)
    stops_within = -(v * v) / (room + room)
    return ops.where(q >= ops.zero, keeps_moving, ops.where(budget_m > ops.zero, stops_within, -ops.inf))


def _budget_m(gap_m, leader_speed_mps, extra_gap_m, p: EnvelopeParams):
    """Step 1: how far the follower may still travel (gap less what it keeps, plus the leader's stop)."""
    return (gap_m - (p.min_gap_m + extra_gap_m)) + leader_speed_mps * leader_speed_mps / p.two_leader_brake_mps2


def _max_safe_accel(gap_m, v, v_l, recent_max, extra_gap_m, p: EnvelopeParams, ops: _Ops):
    """M: steps 1-3 on clean inputs (v, v_l >= 0)."""
    budget = _budget_m(gap_m, v_l, extra_gap_m, p)
    a1 = _max_accel_then_brake(v, budget, p.response_time_s, p.half_response_time_s, p.brake_half_rho,
                               p.brake_half_rho_sq, p, ops)
    if not p.has_delay:
        return a1
    x1, v1 = _travel(v, recent_max, p.delay_s, p.half_delay_s, ops)
    a2 = ops.minimum(_max_accel_then_brake(v1, budget - x1, p.dt_s, p.half_dt_s, p.brake_half_dt,
                                           p.brake_half_dt_sq, p, ops), recent_max)
    return ops.where(a1 >= recent_max, a1, a2)


def _plan_travel(v, accel, recent_max, p: EnvelopeParams, ops: _Ops):
    """P: the follower's travel along the plan ``accel`` certifies: max(R, a) during the delay, a for
    one period, then b_f to a stop."""
    if p.has_delay:
        x1, v1 = _travel(v, ops.maximum(recent_max, accel), p.delay_s, p.half_delay_s, ops)
        x2, v2 = _travel(v1, accel, p.dt_s, p.half_dt_s, ops)
        x = x1 + x2
    else:
        x, v2 = _travel(v, accel, p.dt_s, p.half_dt_s, ops)
    return x + v2 * v2 / p.two_follower_brake_mps2


def _vector_inputs(dtype, *values):
    return [np.asarray(x, dtype=dtype) for x in values]


def max_safe_accel_mps2(spacing_m, follower_speed_mps, leader_speed_mps, recent_max_mps2,
                        config: EnvelopeConfig = EnvelopeConfig(), dt_s: float = C.DT_S,
                        extra_gap_m: float | np.ndarray = 0.0, dtype: Any = F32) -> np.ndarray:
    """c*: the largest command this period that keeps the follower's worst case behind the
    leader's, ``min_gap_m + extra_gap_m`` short of it (steps 1-3 of the module docstring); -inf
    where none does. ``recent_max_mps2`` is R. Vectorised; float32 (the rule), or ``dtype``
    (float64: the same formulas in exact-enough arithmetic, to measure the rule's rounding)."""
    p, ops = envelope_params(config, dt_s, dtype), _array_ops(dtype)
    gap, v, v_l, r, extra = _vector_inputs(dtype, spacing_m, follower_speed_mps, leader_speed_mps, recent_max_mps2,
                                           extra_gap_m)
    with np.errstate(over="ignore"):
        return _max_safe_accel(gap, ops.maximum(v, ops.zero), ops.maximum(v_l, ops.zero), r, extra, p, ops)


def plan_travel_m(follower_speed_mps, accel_mps2, recent_max_mps2, config: EnvelopeConfig = EnvelopeConfig(),
                  dt_s: float = C.DT_S, dtype: Any = F32) -> np.ndarray:
    """The follower's travel along the plan ``accel_mps2`` certifies (vectorised; float32 or ``dtype``)."""
    p, ops = envelope_params(config, dt_s, dtype), _array_ops(dtype)
    v, a, r = _vector_inputs(dtype, follower_speed_mps, accel_mps2, recent_max_mps2)
    with np.errstate(over="ignore"):
        return _plan_travel(ops.maximum(v, ops.zero), a, r, p, ops)


def envelope_step(p: EnvelopeParams, gap_m, follower_speed_mps, relative_speed_mps, accel_mps2, recent_max_mps2,
                  last_sent_mps2, engaged, slack_m, ops: _Ops = NUMPY_OPS):
    """Steps E1-E6 for one period, on float32 values: (command, reason code, engaged now, budget
    B0) from the reading, the controller's command, R, the last command sent, whether the envelope
    lowered it, and the last plan's slack (inf: unknown). The one definition of the rule;
    :class:`Envelope` keeps its state."""
    zero = ops.zero
    gap = gap_m - p.gap_error_m  # E1: the readings' error bounds against the follower
    v = ops.maximum(follower_speed_mps, zero)
    v_l = ops.maximum((follower_speed_mps + relative_speed_mps) - p.relative_speed_error_mps, zero)
    keep = ops.where(slack_m < ops.inf, p.keep_share * ops.maximum(slack_m, zero), zero)  # E2
    c_star = _max_safe_accel(gap, v, v_l, recent_max_mps2, zero, p, ops)  # E3
    c_rate = _max_safe_accel(gap, v, v_l, recent_max_mps2, keep, p, ops)
    c_hold = _max_safe_accel(gap, v, v_l, recent_max_mps2, p.release_margin_m, p, ops)
    c_star = ops.maximum(c_rate, ops.minimum(c_star, p.policy_min_accel_mps2))  # E4: barrier rate within [-3, 3]
    c_star = ops.where(engaged, ops.minimum(c_star, ops.maximum(c_hold, zero)), c_star)  # E4: hysteresis
    bound = ops.maximum(c_star, p.emergency_accel_mps2)  # E5
    out = ops.minimum(accel_mps2, bound)
    code = ops.where(out < accel_mps2, ops.where(bound < p.policy_min_accel_mps2, REASON_EMERGENCY, REASON_LIMIT),
                     REASON_NONE)
    cap = last_sent_mps2 + p.release_step_mps2  # E6: rate-limited release
    ramped = engaged & (out > cap)
    out = ops.where(ramped, cap, out)
    code = ops.where(ramped, REASON_RELEASE, code)
    return out, code, out < accel_mps2, _budget_m(gap, v_l, zero, p)


class Envelope:
    """The envelope's state for ``n`` cars: the commands sent in the last k periods, the last one,
    the slack of the plan the last command certified, and whether the envelope lowered the last
    command (then the release is held back and ramped); all float32, as the rule computes. One car
    runs the rule on numpy scalars, several on arrays: the same bits (``tests/runtime/safety/test_envelope.py``)."""

    def __init__(self, config: EnvelopeConfig = EnvelopeConfig(), n: int = 1, dt_s: float = C.DT_S) -> None:
        self.config = config
        self.dt_s = dt_s
        self.params = envelope_params(config, dt_s)
        self.k = self.params.history_periods
        self.reset(n)

    def reset(self, n: int) -> None:
        """Before any command: the pipeline is assumed to hold the most the follower can do."""
        self.n = n
        self.history_mps2 = np.full((n, self.k), self.params.follower_accel_mps2, dtype=F32)
        self.last_sent_mps2 = np.zeros(n, dtype=F32)
        self.engaged = np.zeros(n, dtype=bool)
        self.slack_m = np.full(n, np.inf, dtype=F32)
        """Slack of the plan the last sent command certified (inf: none known, no rate limit)."""
        self._pending: tuple | None = None

    def _recent(self) -> np.ndarray:
        return self.history_mps2.max(axis=1) if self.k else np.full(self.n, -np.inf, dtype=F32)

    def limit(self, observation: np.ndarray, accel_mps2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(command to send, reason code per car) for the controller's commands ``accel_mps2``
        (already within the policy's bounds) at ``observation`` (n, 3): spacing_m,
        follower_speed_mps, relative_speed_mps. The rule sees their float32 values; where it
        leaves a command alone (code 0) the command is returned as given. Call :meth:`sent` with
        what was finally sent."""
        with np.errstate(over="ignore"):
            obs = np.asarray(observation, dtype=F32).reshape(self.n, 3)
        given = np.asarray(accel_mps2, dtype=np.float64).reshape(self.n)
        u = given.astype(F32)
        recent = self._recent()
        with np.errstate(over="ignore"):
            if self.n == 1:
                o = obs[0]
                out, code, engaged, budget = envelope_step(
                    self.params, o[0], o[1], o[2], u[0], recent[0], self.last_sent_mps2[0], bool(self.engaged[0]),
                    self.slack_m[0], SCALAR_OPS)
                self.engaged[0] = engaged
                self._pending = (budget, max(o[1], SCALAR_OPS.zero), recent[0])
                return np.array([float(out) if code else given[0]]), np.array([code], dtype=np.int8)
            out, code, self.engaged, budget = envelope_step(self.params, obs[:, 0], obs[:, 1], obs[:, 2], u, recent,
                                                            self.last_sent_mps2, self.engaged, self.slack_m)
        self._pending = (budget, NUMPY_OPS.maximum(obs[:, 1], NUMPY_OPS.zero), recent)
        return np.where(code != REASON_NONE, out.astype(np.float64), given), code.astype(np.int8)

    def lost_lead(self, cars: np.ndarray) -> None:
        """The radar sees no lead for ``cars`` (bool mask) this period: nothing ahead to hold back for, so the
        release hysteresis ends and no plan's slack is known (a lead seen again is judged afresh, not rate-
        limited against a plan for a car that was not there). Call it after :meth:`sent`."""
        cars = np.asarray(cars, dtype=bool).reshape(self.n)
        self.engaged = np.where(cars, False, self.engaged)
        self.slack_m = np.where(cars, F32(np.inf), self.slack_m).astype(F32)

    def sent(self, accel_mps2: np.ndarray) -> None:
        """Record the commands finally sent this period (the supervisor's fallback included), and the
        slack of the plan they certify (step E7; unknown in a period :meth:`limit` did not judge)."""
        a = np.asarray(accel_mps2, dtype=F32).reshape(self.n)
        if self._pending is None:
            self.slack_m = np.full(self.n, np.inf, dtype=F32)
        elif self.n == 1:
            budget, v, recent = self._pending
            with np.errstate(over="ignore"):
                slack = budget - _plan_travel(v, a[0], recent, self.params, SCALAR_OPS)
            self.slack_m[0] = slack if math.isfinite(slack) else math.inf
        else:
            budget, v, recent = self._pending
            with np.errstate(over="ignore"):
                slack = budget - _plan_travel(v, a, recent, self.params, NUMPY_OPS)
            self.slack_m = np.where(np.isfinite(slack), slack, F32(np.inf))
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

