"""The platoon experiments of ``cf-platoon``: the dip, the sine sweep and NGSIM leaders, each run
as one batch and reduced to the measures of ``runtime.platoon.measures`` (JSON-ready dicts).
No figures here (``train.platoon.cli`` draws them from the runs kept in :class:`Experiment`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.contracts import Controller
from runtime.plant import PlantConfig
from runtime.platoon import disturbances as D
from runtime.platoon import measures as M
from runtime.platoon.simulator import PlatoonRun, equilibrium_gap_m, simulate_platoon
from runtime.safety.envelope import EnvelopeConfig

WAVE_BAND_RADPS: float = 1.0
"""The frequencies of traffic waves lie below this (periods above 6 s; stop-and-go waves have periods of
tens of seconds to minutes): ``max_vehicle_gain_wave_band`` is the peak gain there."""
GAIN_MIN_AMPLITUDE_MPS: float = 0.01
"""A car-to-car gain counts only where the predecessor's speed oscillates by at least this much:
deep in a damping platoon the amplitude falls to the simulator's rounding, where a ratio says nothing."""


@dataclass
class Experiment:
    """One experiment's measures (``summary``) and the runs they came from (for figures)."""

    summary: dict[str, Any]
    run: PlatoonRun | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _gap0(controller: Controller, speeds_mps: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """Each speed's equilibrium gap, and the speeds with none (left out of the experiment)."""
    gaps = equilibrium_gap_m(controller, speeds_mps)
    return gaps, [float(v) for v, g in zip(speeds_mps, gaps) if not np.isfinite(g)]


def _round(x: Any, digits: int = 4) -> Any:
    """JSON-ready: numpy numbers and arrays as rounded floats and lists (NaN: None)."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim:
        return [_round(v, digits) for v in arr]
    return None if not np.isfinite(arr) else round(float(arr), digits)


def dip(controller: Controller, n_vehicles: int, plant: PlantConfig, envelope: EnvelopeConfig | None,
        speed_mps: float = D.GUNTER_SPEED_MPS, dip_mps: float = D.GUNTER_DIP_MPS,
        accel_mps2: float = D.DIP_ACCEL_MPS2, hold_s: float = D.DIP_HOLD_S, dt_s: float = C.DT_S) -> Experiment:
    """The leader's speed dip (Gunter et al. 2020): dips, their tail/head ratio and car-to-car growth, and
    the same for the L2 norm of the speed error."""
    leader = D.dip_profile(speed_mps, dip_mps, accel_mps2, hold_s, dt_s=dt_s)
    gap0, missing = _gap0(controller, np.array([speed_mps]))
    if missing:
        raise ValueError(f"{controller.name} has no equilibrium gap at {speed_mps:g} m/s (it cannot hold that "
                         "speed behind a leader): choose another --dip-speed")
    run = simulate_platoon(controller, leader, n_vehicles, gap0, plant, envelope, dt_s)
    start = D.steps_of(D.WARMUP_S, dt_s) - 1  # the last step at the cruise speed
    speeds = run.speed_mps[0]
    dips = M.dips_mps(speeds, start)
    l2 = M.l2_norms(speeds, start, dt_s)
    dip_ratio, dip_growth = M.ratios(dips)
    l2_ratio, l2_growth = M.ratios(l2)
    settled = np.abs(speeds[:, start] - speed_mps).max()
    return Experiment({
        "leader_speed_mps": speed_mps, "leader_dip_mps": round(dip_mps, 4), "leader_accel_mps2": accel_mps2,
        "leader_hold_s": hold_s,
        "equilibrium_gap_m": _round(gap0[0], 3), "settled_within_mps": _round(settled),
        "collisions": int(run.collided.sum()), "envelope_steps": int(run.envelope_steps.sum()),
        "dips_mps": _round(dips), "dip_ratio_tail_over_head": _round(dip_ratio),
        "dip_max_growth": _round(dip_growth), "l2_norms": _round(l2),
        "l2_ratio_head_to_tail": _round(l2_ratio), "l2_max_growth": _round(l2_growth),
        "min_gap_m": _round(run.gap_m.min(), 3),
    }, run)


LINEARISE_STEPS: tuple[float, float, float] = (0.5, 0.2, 0.2)
"""Central-difference half steps in (m, m/s, m/s) of ``linearised``: the slopes a small oscillation sees."""
LINEARISED_FREQUENCIES_RADPS: np.ndarray = np.linspace(0.01, 3.2, 320)


def linearised(controller: Controller, equilibria_mps: tuple[float, ...], gaps_m: np.ndarray,
               plant: PlantConfig, dt_s: float = C.DT_S) -> dict[str, Any]:
    """The linear prediction of the sweep: at each equilibrium the controller's slopes (k_p, k_v, k_d) in
    (gap, speed, relative speed) by central differences, and the peak over 0.01-3.2 rad/s of the sampled
    |Gamma| of the constant-time-gap law with those gains (k_p h = -k_v) behind the plant's delay and lag
    (``measures.ctg_gain_sampled``; what ``train.rl.string_penalty`` charges in training). None where the
    gap gain is not positive, or where the delay is not whole periods."""
    base = np.stack([np.asarray(gaps_m, dtype=np.float64), np.asarray(equilibria_mps, dtype=np.float64),
                     np.zeros(len(gaps_m))], 1)
    steps = np.diag(LINEARISE_STEPS)
    obs = (base[:, None, :] + np.concatenate([steps, -steps])[None]).reshape(-1, 3).astype(np.float32)
    controller.reset(len(obs))
    accel = np.asarray(controller.act(obs), dtype=np.float64).reshape(len(base), 6)
    slopes = (accel[:, :3] - accel[:, 3:]) / (2.0 * np.asarray(LINEARISE_STEPS))
    delay_s, lag_s = plant.actuator_delay_s, plant.actuator_lag_s
    try:
        peaks = [float(M.ctg_gain_sampled(LINEARISED_FREQUENCIES_RADPS, kp, kd, -kv / kp, delay_s, lag_s, dt_s).max())
                 if kp > 0 else None for kp, kv, kd in slopes]
    except ValueError:  # a delay of no whole number of periods: no sampled gain
        peaks = [None] * len(slopes)
    known = [p for p in peaks if p is not None]
    return {"peak_gain": _round(max(known)) if known else None,
            "peak_gain_per_equilibrium": _round([np.nan if p is None else p for p in peaks]),
            "slopes": {f"{v:g}": _round(row) for v, row in zip(equilibria_mps, slopes)}}


def sweep(controller: Controller, n_vehicles: int, plant: PlantConfig, envelope: EnvelopeConfig | None,
          equilibria_mps: tuple[float, ...] = D.SWEEP_EQUILIBRIA_MPS,
          frequencies_radps: tuple[float, ...] = D.SWEEP_FREQUENCIES_RADPS, dt_s: float = C.DT_S) -> Experiment:
    """Stepped sines at every (equilibrium, frequency), one platoon each, all in one batch:
    ``|Gamma_i(j w)|`` per vehicle and its peak over vehicles, frequencies and equilibria."""
    gap0, missing = _gap0(controller, np.asarray(equilibria_mps, dtype=np.float64))
    kept = [k for k, g in enumerate(gap0) if np.isfinite(g)]
    if not kept:
        raise ValueError(f"{controller.name} has no equilibrium gap at any of {list(equilibria_mps)} m/s")
    eqs = tuple(equilibria_mps[k] for k in kept)
    leaders = D.sine_profiles(eqs, frequencies_radps, dt_s=dt_s)
    n_eq, n_f, steps = leaders.shape
    run = simulate_platoon(controller, leaders.reshape(n_eq * n_f, steps), n_vehicles,
                           np.repeat(gap0[kept], n_f), plant, envelope, dt_s)
    start = D.steps_of(D.WARMUP_S + D.SWEEP_SETTLE_S, dt_s)
    speeds = run.speed_mps.reshape(n_eq, n_f, n_vehicles + 1, steps)
    gains = np.empty((n_eq, n_f, n_vehicles))
    for j, w in enumerate(frequencies_radps):
        amp = M.fourier_amplitudes(speeds[:, j], w, start, dt_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = amp[..., 1:] / amp[..., :-1]
        gains[:, j] = np.where(amp[..., :-1] >= GAIN_MIN_AMPLITUDE_MPS, g, np.nan)
    peak = np.nanmax(gains) if np.isfinite(gains).any() else float("nan")
    at = np.unravel_index(np.nanargmax(gains), gains.shape) if np.isfinite(peak) else None
    per_eq = np.nanmax(gains, axis=(1, 2))
    return Experiment({
        "equilibria_mps": list(eqs), "no_equilibrium_at_mps": missing,
        "frequencies_radps": _round(frequencies_radps), "amplitudes_mps": _round([D.sine_amplitude_mps(w) for w in
                                                                                 frequencies_radps]),
        "equilibrium_gaps_m": _round(gap0[kept], 3),
        "collisions": int(run.collided.sum()), "envelope_steps": int(run.envelope_steps.sum()),
        "max_vehicle_gain": _round(peak),
        "max_vehicle_gain_at": None if at is None else {"equilibrium_mps": eqs[at[0]],
                                                        "omega_radps": _round(frequencies_radps[at[1]]),
                                                        "vehicle": int(at[2]) + 1},
        "max_vehicle_gain_wave_band": _round(np.nanmax(gains[:, np.asarray(frequencies_radps) <= WAVE_BAND_RADPS])
                                             if (np.asarray(frequencies_radps) <= WAVE_BAND_RADPS).any() else None),
        "peak_gain_per_equilibrium": _round(per_eq),
        "linearised": linearised(controller, eqs, gap0[kept], plant, dt_s),
        "gain_per_frequency": {f"{v:g}": _round(np.nanmax(gains[k], axis=1)) for k, v in enumerate(eqs)},
    }, None, {"gains": gains, "equilibria_mps": eqs, "frequencies_radps": frequencies_radps})


def replay(controller: Controller, n_vehicles: int, plant: PlantConfig, envelope: EnvelopeConfig | None,
           leader_speeds_mps: list[np.ndarray], dt_s: float = C.DT_S) -> Experiment:
    """Recorded leaders (NGSIM) at the head, one platoon each: the L2 norm of each vehicle's speed
    deviation from its own mean over the event, its tail/head ratio and car-to-car growth."""
    lengths = np.array([len(v) for v in leader_speeds_mps])
    steps = int(lengths.max())
    warm = D.steps_of(D.WARMUP_S, dt_s)
    leaders = np.stack([np.concatenate([np.full(warm, v[0]), v, np.full(steps - len(v), v[-1])])
                        for v in leader_speeds_mps])
    gap0, missing = _gap0(controller, leaders[:, 0])
    ok = np.isfinite(gap0)
    if not ok.any():
        raise ValueError(f"{controller.name} has no equilibrium gap at any recorded leader's first speed")
    run = simulate_platoon(controller, leaders[ok], n_vehicles, gap0[ok], plant, envelope, dt_s)
    l2 = np.empty((int(ok.sum()), n_vehicles + 1))
    for k, n in enumerate(lengths[ok]):
        v = run.speed_mps[k, :, warm: warm + n]
        l2[k] = M.l2_norms(v, 0, dt_s, reference_mps=v.mean(axis=-1))
    ratio, growth = M.ratios(l2)
    return Experiment({
        "events": int(ok.sum()), "left_out_no_equilibrium": len(missing),
        "collisions": int(run.collided.sum()), "envelope_steps": int(run.envelope_steps.sum()),
        "l2_ratio_head_to_tail_median": _round(np.median(ratio)), "l2_ratio_head_to_tail_max": _round(ratio.max()),
        "l2_max_growth_max": _round(growth.max()), "min_gap_m": _round(run.gap_m.min(), 3),
    }, run)
