"""Constant-time-gap linear ACC: the textbook adaptive cruise control law.

    e      = S - (s0 + T v)                  gap error to the desired gap at time gap T
    a_cmd  = k_gap e + k_speed dV            dV = v_leader - v (positive: gap opening)
    a      = clip(a_cmd + b, -3, 3) m/s^2    the paper's action bounds

with b = k_brake min(dV + v_free, 0) an optional closing-speed brake (k_brake 0, off, by default): braking
that starts only when the follower closes in faster than v_free. Off by default; ``cf-bench string-frontier``
measures what it buys a string-stable law (``train.rl.closing_brake`` puts the same brake in a DDPG actor).

This is the ACC model of Milanes and Shladover (2014), "Modeling cooperative and
autonomous adaptive cruise control dynamic responses using experimental data",
Transportation Research Part C 48, fitted to a production ACC: k_gap = 0.23 s^-2 and
k_speed = 0.07 s^-1. Their gap is measured to the leader's rear; a
standstill gap s0 is added here so the law stops short of the leader. The gains, time
gap and s0 shipped in ``assets/acc_tuned.json`` were tuned on the training split for the
paper's reward by ``train/calibration/baselines.py`` (README, "Evaluation").

The controller is stateless: one row of observation in, one acceleration out, for any
batch size, like the ONNX policy.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.common.assets_path import asset_path
from runtime.common.config_checks import check_numbers
from runtime.controllers.params import ParamsController, ParamsMixin

CLOSING_BRAKE_FREE_MPS: float = 1.2
"""The closing speed v_free (m/s) up to which the closing-speed brake is silent by default: above the +-1 m/s of
relative speed that cf-platoon's dip and sines take the cars off their leaders (and the DDPG string term's probes),
so the brake stays outside what the string-stability certificate measures."""
ACC_TUNED_FILE = asset_path("acc_tuned.json")
"""Gains and time gap tuned on the training split (written by train/calibration/baselines.py)."""


@dataclass(frozen=True)
class AccParams(ParamsMixin):
    """Parameters of the linear ACC law; defaults are Milanes and Shladover (2014)."""

    KIND = "ACC"

    time_gap_s: float = 1.1
    """Desired time gap T (s); 1.1 s, a short production-ACC time-gap setting."""
    standstill_gap_m: float = 2.0
    """Desired gap at standstill s0 (m); the IDM textbook value (Treiber et al. 2000)."""
    gap_gain_per_s2: float = 0.23
    """k_gap (1/s^2): acceleration per metre of gap error."""
    speed_gain_per_s: float = 0.07
    """k_speed (1/s): acceleration per m/s of relative speed."""
    closing_brake_gain_per_s: float = 0.0
    """k_brake (1/s): braking per m/s of closing speed beyond ``closing_brake_free_mps``; 0: no brake."""
    closing_brake_free_mps: float = CLOSING_BRAKE_FREE_MPS
    """v_free (m/s): the closing speed up to which the brake is silent."""

    def __post_init__(self) -> None:
        check_numbers(self, non_negative=[f.name for f in fields(self)])


def load_acc_params(path: str | Path = ACC_TUNED_FILE) -> AccParams:
    """The tuned parameters from a JSON file written by ``train/calibration/baselines.py``."""
    return AccParams.from_json(path)


def acc_accel_mps2(obs: np.ndarray, params: AccParams) -> np.ndarray:
    """The ACC law for (N, 3) rows (spacing_m, follower_speed_mps, relative_speed_mps)."""
    obs = np.asarray(obs, dtype=np.float64).reshape(-1, 3)
    spacing_m, speed_mps, rel_mps = obs[:, 0], obs[:, 1], obs[:, 2]
    gap_error_m = spacing_m - (params.standstill_gap_m + params.time_gap_s * speed_mps)
    accel = params.gap_gain_per_s2 * gap_error_m + params.speed_gain_per_s * rel_mps \
        + params.closing_brake_gain_per_s * np.minimum(rel_mps + params.closing_brake_free_mps, 0.0)
    # NaN input -> 0 (hold speed), the same as act_one and the IDM
    return np.clip(np.nan_to_num(accel, nan=0.0), C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)


class AccController(ParamsController):
    """Constant-time-gap linear ACC with the Controller interface (batch or one state)."""

    name = "acc"

    def __init__(self, params: AccParams | None = None) -> None:
        self.params = params or AccParams()

    @classmethod
    def tuned(cls, path: str | Path = ACC_TUNED_FILE) -> AccController:
        """The ACC with the gains and time gap tuned on the training split."""
        return cls(load_acc_params(path))


    def act(self, obs: np.ndarray) -> np.ndarray:
        """(N, 3) or (3,) observation -> (N,) accelerations in m/s^2."""
        return acc_accel_mps2(obs, self.params)

    def act_one(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float) -> float:
        """One state -> acceleration in m/s^2 (the runtime's per-tick path, pure Python)."""
        p = self.params
        accel = (p.gap_gain_per_s2 * (float(spacing_m) - p.standstill_gap_m - p.time_gap_s * float(follower_speed_mps))
                 + p.speed_gain_per_s * float(relative_speed_mps)
                 + p.closing_brake_gain_per_s * min(float(relative_speed_mps) + p.closing_brake_free_mps, 0.0))
        if accel != accel:  # NaN input: hold speed rather than command garbage
            return 0.0
        return min(max(accel, C.ACCEL_MIN_MPS2), C.ACCEL_MAX_MPS2)


def make_acc(model_path: str | Path | None = None, **kwargs) -> AccController:
    """Registry factory (``runtime.controllers``): the tuned ACC, or parameters from a JSON
    file written by train/calibration/baselines.py; ``kwargs`` override single fields of
    :class:`AccParams`. Falls back to the textbook gains when no tuned file ships."""
    path = Path(model_path) if model_path else ACC_TUNED_FILE
    params = load_acc_params(path) if (model_path or path.is_file()) else AccParams()
    if kwargs:
        params = AccParams.from_dict(params.to_dict() | kwargs)
    return AccController(params)
