"""Linear MPC ACC: a short-horizon QP solved by OSQP at every step, warm-started.

The formulation follows the authors' public MPC baseline (MeixinZhu/Velocity_control,
``MPC_acc.ipynb``): point-mass prediction with the leader held at its current speed,
a quadratic cost on the gap error to a constant-time-gap spacing, on the relative speed
and on jerk, the acceleration bounded to [-3, 3] m/s^2. Differences, all documented in
the README ("Evaluation"): the prediction uses the paper's trapezoidal spacing update
(``runtime.kinematics``) instead of the notebook's Euler one; jerk is also bounded
(``jerk_max_mps3``) and charged against the acceleration actually realised at the last
step, not only between the planned ones; the standstill gap is not 0; and the notebook's
state bounds (gap >= 0, v <= 41 m/s) are left out, so the QP is always feasible (below).
The gap policy (time gap, standstill gap) shipped in ``assets/mpc_tuned.json`` was chosen
on the training split for the paper's reward by ``train/calibration/baselines.py``.

Condensed QP. With u = (a_0 .. a_{H-1}) the only variables, every predicted quantity is
affine in u, so for each follower

    minimise   1/2 u' P u + q' u
    subject to a_min <= u_k <= a_max,   |u_k - u_{k-1}| <= j_max dt   (u_{-1} = a_prev)

where P depends on the parameters only and q, the bounds depend on the state. Hence one
OSQP problem per batch: the block-diagonal stack of the N followers' QPs (they do not
interact, and OSQP's residuals are infinity norms, so its stopping test bounds every
block), set up once; at each step only q, l and u are updated in place, and the previous
plan, shifted by one step, warm-starts the solver. A batch of one follower is the runtime's case.

The problem is always feasible (u = a_prev satisfies every constraint), so a collision
ahead can make the plan brake hard but never makes the QP fail; that matters because one
infeasible block would fail the whole batch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from runtime import constants as C
from runtime.common.assets_path import asset_path
from runtime.common.config_checks import check_numbers
from runtime.controllers.params import ParamsController, ParamsMixin

MPC_TUNED_FILE = asset_path("mpc_tuned.json")
"""The time gap and standstill gap tuned on the training split (train/calibration/baselines.py)."""


MAX_HORIZON_STEPS = 1000
"""Longest prediction horizon: 100 s at dt = 0.1 s, far past any car-following look-ahead. The
condensed QP holds about ten (H x H) float64 matrices: 80 MB at 1000, 32 GB at 20000."""


@dataclass(frozen=True)
class MpcParams(ParamsMixin):
    """Horizon, cost scales and bounds. Cost terms are (x / scale)^2, as in the notebook."""

    KIND = "MPC"

    horizon_steps: int = 10
    """Prediction horizon H in steps of dt (10 = 1 s, the notebook's N)."""
    time_gap_s: float = 1.2
    """Desired time gap of the gap-error term (the notebook's hdw = 1.2 s)."""
    standstill_gap_m: float = 2.0
    """Desired gap at standstill (the notebook has 0 m, which targets contact at a stop)."""
    gap_error_scale_m: float = 10.0
    """Gap error that costs 1 (the notebook's xr_max)."""
    relative_speed_scale_mps: float = 8.0
    """Relative speed that costs 1 (the notebook's vr_max)."""
    jerk_scale_mps3: float = 60.0
    """Jerk that costs 1 (the notebook's jerk_max; 60 m/s^3 = (3 - (-3)) / 0.1, the paper's largest jerk)."""
    accel_scale_mps2: float = 0.0
    """Acceleration that costs 1; 0 means no acceleration cost (the notebook has none)."""
    jerk_max_mps3: float = 10.0
    """Hard jerk bound; the paper reports human jerk within +-10 m/s^3."""
    accel_min_mps2: float = C.ACCEL_MIN_MPS2
    accel_max_mps2: float = C.ACCEL_MAX_MPS2

    def __post_init__(self) -> None:
        if int(self.horizon_steps) != self.horizon_steps or not 1 <= self.horizon_steps <= MAX_HORIZON_STEPS:
            raise ValueError(f"MpcParams.horizon_steps must be an integer within 1..{MAX_HORIZON_STEPS}, got "
                             f"{self.horizon_steps!r}")
        check_numbers(self,
                      positive=("gap_error_scale_m", "relative_speed_scale_mps", "jerk_scale_mps3", "jerk_max_mps3"),
                      non_negative=("accel_scale_mps2", "time_gap_s", "standstill_gap_m"))
        if not self.accel_min_mps2 < self.accel_max_mps2:
            raise ValueError("MpcParams: accel_min_mps2 must be below accel_max_mps2")


def load_mpc_params(path: str | Path = MPC_TUNED_FILE) -> MpcParams:
    """Parameters from a JSON file ``{"params": {...}}``; missing fields keep their defaults."""
    return MpcParams.from_json(path)


@dataclass(frozen=True)
class CondensedQp:
    """One follower's QP data that do not depend on the state (all (H, H))."""

    hessian: np.ndarray
    """P of 1/2 u'Pu + q'u."""
    gap_map: np.ndarray
    """E: predicted gap errors e = e_free - E u."""
    rel_map: np.ndarray
    """R: predicted relative speeds r = r_free - R u."""
    diff: np.ndarray
    """D: u_k - u_{k-1} (row 0 is u_0 alone; a_prev enters the bounds and q)."""
    w_gap: float
    w_rel: float
    w_jerk: float


def condensed_qp(params: MpcParams, dt_s: float = C.DT_S) -> CondensedQp:
    """Build the constant part of the condensed QP for ``params``.

    Prediction over k = 1 .. H with the leader at constant speed v_l:
        v_k = v_0 + dt sum_{j<k} u_j                                   (= v_0 + dt L u)
        S_k = S_{k-1} + dt (v_l - (v_{k-1} + v_k) / 2)                 (paper, eq. update)
        e_k = S_k - s0 - T v_k,   r_k = v_l - v_k,   jerk_k = (u_k - u_{k-1}) / dt
    """
    h = int(params.horizon_steps)
    lower = np.tril(np.ones((h, h)))  # row k-1: u_0 .. u_{k-1}, i.e. v_k - v_0 = dt * lower @ u
    lower_prev = np.vstack([np.zeros((1, h)), lower[:-1]])  # v_{k-1} - v_0
    # S_k - S_0 - k dt (v_l - v_0) = -dt^2 * sum_{i<=k} (lower_prev_i + lower_i) / 2 @ u
    spacing_map = dt_s**2 * np.cumsum(0.5 * (lower_prev + lower), axis=0)
    gap_map = spacing_map + params.time_gap_s * dt_s * lower
    rel_map = dt_s * lower
    diff = np.eye(h) - np.eye(h, k=-1)
    w_gap = 1.0 / params.gap_error_scale_m**2
    w_rel = 1.0 / params.relative_speed_scale_mps**2
    w_jerk = 1.0 / (params.jerk_scale_mps3 * dt_s) ** 2
    w_acc = 1.0 / params.accel_scale_mps2**2 if params.accel_scale_mps2 > 0 else 0.0
    hessian = 2.0 * (w_gap * gap_map.T @ gap_map + w_rel * rel_map.T @ rel_map + w_jerk * diff.T @ diff
                     + w_acc * np.eye(h))
    return CondensedQp(hessian, gap_map, rel_map, diff, w_gap, w_rel, w_jerk)


def qp_linear_term(qp: CondensedQp, params: MpcParams, obs: np.ndarray, accel_prev_mps2: np.ndarray,
                   dt_s: float = C.DT_S) -> np.ndarray:
    """q (N, H) for observations (N, 3) and the last realised accelerations (N,)."""
    obs = np.asarray(obs, dtype=np.float64).reshape(-1, 3)
    spacing_m, speed_mps, rel_mps = obs[:, 0], obs[:, 1], obs[:, 2]
    h = int(params.horizon_steps)
    k = np.arange(1, h + 1)
    gap_free = (spacing_m[:, None] + k[None, :] * dt_s * rel_mps[:, None]
                - params.standstill_gap_m - params.time_gap_s * speed_mps[:, None])
    rel_free = np.repeat(rel_mps[:, None], h, axis=1)
    q = -2.0 * (qp.w_gap * gap_free @ qp.gap_map + qp.w_rel * rel_free @ qp.rel_map)
    q[:, 0] -= 2.0 * qp.w_jerk * np.asarray(accel_prev_mps2, dtype=np.float64)
    return q


def unconstrained_plan(params: MpcParams, obs: np.ndarray, accel_prev_mps2: np.ndarray,
                       dt_s: float = C.DT_S) -> np.ndarray:
    """u* = -P^-1 q: the plan without bounds, (N, H). For tests and as a reference."""
    qp = condensed_qp(params, dt_s)
    q = qp_linear_term(qp, params, obs, accel_prev_mps2, dt_s)
    return -np.linalg.solve(qp.hessian, q.T).T


class MpcController(ParamsController):
    """Linear MPC ACC over a batch of followers, one warm-started OSQP problem per batch.

    ``solve_times_s`` collects the wall time of every step's QP update and solve (for the
    whole batch), ``not_solved`` counts steps whose status was not "solved" (their plan
    is still used, clipped to the bounds: OSQP's iterate after max_iter is close).
    """

    name = "mpc"

    def __init__(self, params: MpcParams | None = None, dt_s: float = C.DT_S, eps: float = 1e-4,
                 max_iter: int = 4000) -> None:
        self.params = params or MpcParams()
        self.dt_s = dt_s
        self.eps = eps
        self.max_iter = max_iter
        self.qp = condensed_qp(self.params, dt_s)
        self.solve_times_s: list[float] = []
        self.iterations: list[int] = []
        self.not_solved = 0
        self._n = 0
        self._solver = None

    @classmethod
    def tuned(cls, path: str | Path = MPC_TUNED_FILE) -> MpcController:
        """The MPC with tuned parameters when the asset exists, else the defaults."""
        return cls(load_mpc_params(path)) if Path(path).is_file() else cls()

    def reset(self, n: int) -> None:
        import osqp  # the runtime's only QP solver; imported here so importing this module stays cheap

        h = int(self.params.horizon_steps)
        eye_n = sp.identity(n, format="csc")
        p_block = sp.kron(eye_n, sp.csc_matrix(np.triu(self.qp.hessian)), format="csc")
        a_one = sp.csc_matrix(np.vstack([np.eye(h), self.qp.diff]))
        a_block = sp.kron(eye_n, a_one, format="csc")
        self._h, self._n = h, n
        self._x = np.zeros(n * h)
        self._accel_prev = np.zeros(n)
        self._speed_prev = np.zeros(n)
        self._first = True
        l, u = self._bounds(self._accel_prev, first=True)
        self._solver = osqp.OSQP()
        self._solver.setup(p_block, np.zeros(n * h), a_block, l, u, verbose=False, eps_abs=self.eps,
                           eps_rel=self.eps, max_iter=self.max_iter, polishing=False, warm_starting=True)


    def act_one(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float) -> float:
        """One state -> acceleration in m/s^2 (a batch of one; the plan carries over between calls)."""
        return float(self.act(np.array([[spacing_m, follower_speed_mps, relative_speed_mps]]))[0])

    def _bounds(self, accel_prev: np.ndarray, first: bool) -> tuple[np.ndarray, np.ndarray]:
        p, h, n = self.params, self._h, self._n
        step = p.jerk_max_mps3 * self.dt_s
        lo = np.empty((n, 2 * h))
        hi = np.empty((n, 2 * h))
        lo[:, :h], hi[:, :h] = p.accel_min_mps2, p.accel_max_mps2
        lo[:, h:], hi[:, h:] = -step, step
        if first:  # no realised acceleration known yet: the first command is not jerk-bounded
            lo[:, h], hi[:, h] = -np.inf, np.inf
        else:
            lo[:, h], hi[:, h] = accel_prev - step, accel_prev + step
        return lo.ravel(), hi.ravel()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """(N, 3) or (3,) observation -> (N,) accelerations in m/s^2."""
        obs = np.array(obs, dtype=np.float64).reshape(-1, 3)
        bad = ~np.isfinite(obs).all(axis=1)
        obs[bad] = (100.0, 0.0, 0.0)  # planned like a far leader; their command is 0 (hold speed)
        n = len(obs)
        if self._solver is None or n != self._n:
            self.reset(n)
        speed = obs[:, 1]
        if not self._first:
            # the acceleration the plant realised: the command, except where the speed hit 0
            self._accel_prev = np.maximum(self._accel_prev, -self._speed_prev / self.dt_s)
        start = time.perf_counter()
        q = qp_linear_term(self.qp, self.params, obs, np.where(self._first, 0.0, self._accel_prev), self.dt_s)
        l, u = self._bounds(self._accel_prev, self._first)
        self._solver.update(q=q.ravel(), l=l, u=u)
        shifted = np.concatenate([self._x.reshape(n, -1)[:, 1:], self._x.reshape(n, -1)[:, -1:]], axis=1)
        self._solver.warm_start(x=shifted.ravel())
        res = self._solver.solve(raise_error=False)
        self.solve_times_s.append(time.perf_counter() - start)
        self.iterations.append(int(res.info.iter))
        if res.info.status != "solved":
            self.not_solved += 1
        x = np.asarray(res.x, dtype=np.float64)
        if not np.isfinite(x).all():
            x = shifted.ravel()
        self._x = x
        accel = np.clip(x.reshape(n, -1)[:, 0], self.params.accel_min_mps2, self.params.accel_max_mps2)
        if not self._first:
            step = self.params.jerk_max_mps3 * self.dt_s
            accel = np.clip(accel, self._accel_prev - step, self._accel_prev + step)
        accel[bad] = 0.0
        self._accel_prev = accel.copy()
        self._speed_prev = speed.copy()
        self._first = False
        return accel


def make_mpc(model_path: str | Path | None = None, **kwargs) -> MpcController:
    """Registry factory (``runtime.controllers``): the MPC with parameters from a JSON file
    (``{"params": {...}}``, default the shipped ``assets/mpc_tuned.json`` when present,
    else :class:`MpcParams` defaults); ``kwargs`` override single fields."""
    path = Path(model_path) if model_path else MPC_TUNED_FILE
    params = load_mpc_params(path) if (model_path or path.is_file()) else MpcParams()
    if kwargs:
        params = MpcParams.from_dict(params.to_dict() | kwargs)
    return MpcController(params)
