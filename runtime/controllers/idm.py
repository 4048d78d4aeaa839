"""The Intelligent Driver Model (IDM): the rule-based baseline and the runtime's fallback.

Treiber, Hennecke and Helbing, "Congested traffic states in empirical observations and
microscopic simulations", Physical Review E 62, 1805 (2000), eqs. (1)-(2):

    a_idm = a_max * [1 - (v / v0)^delta - (s* / s)^2]
    s*    = s0 + max(0, v T + v dv / (2 sqrt(a_max b)))

with gap s, follower speed v and approach rate dv = v - v_leader. This project's
relative speed is leader minus follower, so dv = -relative_speed_mps. The paper of this
project (Zhu et al. 2020) cites IDM as the standard rule-based car-following model; it
is here with the same interface as the ONNX policy (``act`` for a batch, ``act_one`` for
one state) so the runtime can switch to it when the learned policy is unavailable.

The output is clipped to the paper's action bounds [-3, 3] m/s^2 (IDM itself can ask
for much harder braking when s -> 0; a real car cannot follow that either).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from runtime import constants as C
from runtime.common.assets_path import asset_path
from runtime.common.config_checks import check_numbers
from runtime.controllers.params import ParamsController, ParamsMixin

MIN_GAP_M = 0.01
"""The gap is floored here before dividing, so a touching (or overlapping) car gives
the strongest braking instead of a division by zero."""


@dataclass(frozen=True)
class IdmParams(ParamsMixin):
    """IDM parameters. Defaults: Treiber, Hennecke and Helbing (2000), Table I (highway)."""

    KIND = "IDM"

    desired_speed_mps: float = 120.0 / 3.6
    """v0: speed on a free road. 120 km/h = 33.3 m/s (Treiber et al. 2000, Table I)."""
    time_headway_s: float = 1.6
    """T: safe time headway (Treiber et al. 2000, Table I)."""
    min_gap_m: float = 2.0
    """s0: jam distance, the gap kept at standstill (Treiber et al. 2000, Table I)."""
    max_accel_mps2: float = 0.73
    """a: maximum acceleration (Treiber et al. 2000, Table I)."""
    comfortable_decel_mps2: float = 1.67
    """b: comfortable deceleration, positive (Treiber et al. 2000, Table I)."""
    accel_exponent: float = 4.0
    """delta: how fast acceleration falls as v approaches v0 (Treiber et al. 2000, Table I)."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=[f.name for f in fields(self)])


def idm_accel_mps2(spacing_m, follower_speed_mps, relative_speed_mps, params: IdmParams = IdmParams()) -> np.ndarray:
    """IDM acceleration (unclipped), vectorised over numpy arrays."""
    p = params
    gap = np.maximum(np.asarray(spacing_m, dtype=np.float64), MIN_GAP_M)
    v = np.maximum(np.asarray(follower_speed_mps, dtype=np.float64), 0.0)
    approach_mps = -np.asarray(relative_speed_mps, dtype=np.float64)
    desired_gap = p.min_gap_m + np.maximum(
        0.0, v * p.time_headway_s + v * approach_mps / (2.0 * math.sqrt(p.max_accel_mps2 * p.comfortable_decel_mps2)))
    return p.max_accel_mps2 * (1.0 - (v / p.desired_speed_mps) ** p.accel_exponent - (desired_gap / gap) ** 2)


def equilibrium_gap_m(speed_mps, params: IdmParams = IdmParams()) -> np.ndarray:
    """The gap at which IDM holds a constant speed behind a leader at the same speed:
    s_e(v) = (s0 + v T) / sqrt(1 - (v / v0)^delta), for v < v0."""
    v = np.asarray(speed_mps, dtype=np.float64)
    return (params.min_gap_m + v * params.time_headway_s) / np.sqrt(
        1.0 - (v / params.desired_speed_mps) ** params.accel_exponent)


class IdmController(ParamsController):
    """IDM as a runtime controller: stateless, deterministic, output in [-3, 3] m/s^2."""

    name = "idm"

    def __init__(self, params: IdmParams = IdmParams(), name: str | None = None) -> None:
        self.params = params
        if name:
            self.name = name
        p = params
        # constants of act_one, computed once
        self._two_sqrt_ab = 2.0 * math.sqrt(p.max_accel_mps2 * p.comfortable_decel_mps2)


    def act(self, obs: np.ndarray) -> np.ndarray:
        """(N, 3) rows (spacing_m, follower_speed_mps, relative_speed_mps) -> (N,) m/s^2."""
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, 3)
        accel = idm_accel_mps2(obs[:, 0], obs[:, 1], obs[:, 2], self.params)
        # NaN input -> 0 (hold speed), the same as act_one
        return np.clip(np.nan_to_num(accel, nan=0.0), C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2).astype(np.float32)

    def act_one(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float) -> float:
        """One state -> acceleration in m/s^2 (the runtime's per-tick path, pure Python)."""
        p = self.params
        gap = max(float(spacing_m), MIN_GAP_M)
        v = max(float(follower_speed_mps), 0.0)
        desired_gap = p.min_gap_m + max(0.0, v * p.time_headway_s - v * float(relative_speed_mps) / self._two_sqrt_ab)
        accel = p.max_accel_mps2 * (1.0 - (v / p.desired_speed_mps) ** p.accel_exponent - (desired_gap / gap) ** 2)
        if accel != accel:  # NaN input: hold speed rather than command garbage
            return 0.0
        return min(max(accel, C.ACCEL_MIN_MPS2), C.ACCEL_MAX_MPS2)


IDM_CALIBRATED_FILE = asset_path("idm_calibrated.json")
"""IDM parameters calibrated on the training split (train/calibration/baselines.py)."""


def make_idm(model_path: str | None = None, **kwargs) -> IdmController:
    """Registry factory (``cf.controllers``: idm): ``model_path`` is a JSON of parameters,
    ``kwargs`` override single ones (field names of :class:`IdmParams`; ``name`` renames the
    controller)."""
    name = kwargs.pop("name", None)
    params = IdmParams.from_json(model_path) if model_path else IdmParams()
    if kwargs:
        params = IdmParams.from_dict(params.to_dict() | kwargs)
    return IdmController(params, name=name)


def make_idm_calibrated(model_path: str | None = None, **kwargs) -> IdmController:
    """Registry factory (``cf.controllers``: idm-calibrated): IDM with the parameters calibrated
    on the training split (the shipped JSON unless ``model_path`` names another)."""
    return make_idm(model_path=model_path or str(IDM_CALIBRATED_FILE), **{"name": "idm-calibrated", **kwargs})
