"""SUMO's ring road: the Sugiyama (2008) / Stern et al. (2018) experiment, with some of the cars
driven by this project's controller through TraCI.

Sugiyama et al. (New J. Phys. 10, 033001, 2008) put 22 human drivers on a 230 m circle: with no
bottleneck, stop-and-go waves formed. Stern et al. ("Dissipation of stop-and-go waves via control
of autonomous vehicles: field experiments", Transportation Research Part C 89, 2018) drove 21-22
cars on a 260 m ring and showed that one well-controlled car damps the waves: the speed standard
deviation of all cars fell by about half, and the fuel use with it.

Here the human drivers are SUMO's own car-following model, Krauss with its driver imperfection
``sigma`` (the random deceleration that makes waves form at this density); the controlled cars
take, every 0.1 s step, the same observation as every other controller of this project (gap to
the car ahead, own speed, relative speed), the supervisor's clip to [-3, 3] and the safety
envelope (batched as ``runtime.simulation.rollout`` does), and the simulated actuator's delay and
lag (``runtime.plant.Actuator``); the resulting speed is set through TraCI, with SUMO's own speed
checks off for them, so the controller alone keeps them off the car ahead.

Measured over the last ``measure_s`` of the run, against the all-human ring with the same seed:
the standard deviation of every car's speed (pooled over cars and steps), the mean speed, the fuel
of SUMO's emission model (its default class, HBEFA) per car-kilometre, collisions (the pairs of cars
SUMO found touching or overlapping, ``--collision.mingap-factor 0``: by default SUMO counts a gap
below the follower's minGap of 2 m as a collision, and how many of them a controlled car ran into).

Needs the ``sumo`` extra (``pip install -e '.[sumo]'``: eclipse-sumo, traci).
"""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.contracts import Controller
from runtime.plant import Actuator, PlantConfig
from runtime.safety.envelope import Envelope, EnvelopeConfig

RING_LENGTH_M: float = 260.0
"""Stern et al. (2018)'s ring."""
RING_VEHICLES: int = 22
"""Sugiyama et al. (2008) and Stern et al. (2018): 22 cars."""
VEHICLE_LENGTH_M: float = 4.5
"""A mid-size car (Stern et al.'s ring was mostly such cars)."""
MIN_GAP_M: float = 2.0
"""The human drivers' standstill gap (SUMO's default minGap)."""
KRAUSS_SIGMA: float = 1.0
"""The Krauss model's driver imperfection, at its most (SUMO's default is 0.5): at 0.5 the waves of
this ring stay below 1 m/s of speed standard deviation, at 1.0 they reach 1.6 m/s."""
SIGMA_STEP_S: float = 1.0
"""How often a human driver's imperfection is drawn anew (SUMO's sigmaStep): once a second, as at
SUMO's default 1 s step, instead of every 0.1 s step, where the draws would average out."""
HUMAN_ACCEL_MPS2: float = 1.0
HUMAN_DECEL_MPS2: float = 3.0
HUMAN_TAU_S: float = 1.0
"""The human drivers' acceleration, comfortable deceleration and reaction time (Krauss)."""
HUMAN_MAX_SPEED_MPS: float = 15.0
"""Desired speed: far above what the ring's density allows, so the density sets the speed."""
WARMUP_S: float = 120.0
"""All cars human until then: the waves form (Sugiyama et al.'s waves formed within minutes)."""
MEASURE_S: float = 300.0
"""The measurement window after the controllers take over."""
LOOKAHEAD_M: float = 250.0
"""How far a controlled car looks for the car ahead (beyond the ring's length less a car)."""
MG_PER_G = 1000.0


@dataclass(frozen=True)
class RingConfig:
    vehicles: int = RING_VEHICLES
    length_m: float = RING_LENGTH_M
    controlled: int = 0
    """How many cars the controller drives, spread evenly around the ring (0: the all-human ring)."""
    sigma: float = KRAUSS_SIGMA
    warmup_s: float = WARMUP_S
    measure_s: float = MEASURE_S
    seed: int = 0
    dt_s: float = C.DT_S

    def __post_init__(self) -> None:
        if self.vehicles < 2 or not 0 <= self.controlled <= self.vehicles:
            raise ValueError(f"a ring needs >= 2 cars and 0..{self.vehicles} controlled, got {self.vehicles} cars, "
                             f"{self.controlled} controlled")
        if self.length_m < self.vehicles * (VEHICLE_LENGTH_M + MIN_GAP_M):
            raise ValueError(f"{self.vehicles} cars do not fit on {self.length_m:g} m")
        if not (0.0 <= self.sigma <= 1.0 and self.warmup_s >= 0.0 and self.measure_s > 0.0):
            raise ValueError("sigma must be in [0, 1], the warm-up >= 0 s and the measurement > 0 s")

    def controlled_ids(self) -> list[str]:
        """The controlled cars, evenly spaced (car k of the ring is ``car{k}``)."""
        if not self.controlled:
            return []
        return [f"car{int(k * self.vehicles / self.controlled)}" for k in range(self.controlled)]


@dataclass
class RingResult:
    speed_mps: np.ndarray
    """(steps, cars) every car's speed over the whole run."""
    position_m: np.ndarray
    """(steps, cars) distance each car has driven (SUMO's odometer)."""
    controlled: list[int]
    summary: dict[str, Any] = field(default_factory=dict)


def sumo_binary(name: str = "sumo") -> str:
    """The path of a SUMO program from the eclipse-sumo wheel (ImportError without the extra)."""
    import sumo  # the eclipse-sumo wheel

    return os.path.join(sumo.SUMO_HOME, "bin", name)


def write_network(folder: Path, length_m: float) -> Path:
    """The ring as a SUMO network: two half-circle edges of one lane, no junction lanes (so the
    ring is exactly ``length_m`` long)."""
    r = length_m / (2 * math.pi)
    arc = [(r * math.cos(a), r * math.sin(a)) for a in np.linspace(0, math.pi, 33)]
    back = [(x, -y) for x, y in arc]
    shape = lambda pts: " ".join(f"{x:.3f},{y:.3f}" for x, y in pts)  # noqa: E731
    (folder / "ring.nod.xml").write_text(f'<nodes><node id="a" x="{r:.3f}" y="0"/><node id="b" x="{-r:.3f}" y="0"/>'
                                         "</nodes>\n")
    (folder / "ring.edg.xml").write_text(
        f'<edges><edge id="top" from="a" to="b" numLanes="1" speed="30" length="{length_m / 2:.4f}" '
        f'shape="{shape(arc)}"/><edge id="bottom" from="b" to="a" numLanes="1" speed="30" '
        f'length="{length_m / 2:.4f}" shape="{shape(back[::-1])}"/></edges>\n')
    net = folder / "ring.net.xml"
    subprocess.run([sumo_binary("netconvert"), "-n", str(folder / "ring.nod.xml"), "-e", str(folder / "ring.edg.xml"),
                    "--no-internal-links", "--no-turnarounds", "-o", str(net), "--no-warnings"],
                   check=True, capture_output=True)
    return net


def write_routes(folder: Path, cfg: RingConfig) -> Path:
    """The cars, evenly spaced and standing at the start; each route goes round many times."""
    half = cfg.length_m / 2
    laps = int((cfg.warmup_s + cfg.measure_s) * HUMAN_MAX_SPEED_MPS / cfg.length_m) + 2
    lines = ['<routes>',
             f'<vType id="human" carFollowModel="Krauss" sigma="{cfg.sigma}" sigmaStep="{SIGMA_STEP_S}" accel="{HUMAN_ACCEL_MPS2}" '
             f'decel="{HUMAN_DECEL_MPS2}" tau="{HUMAN_TAU_S}" minGap="{MIN_GAP_M}" length="{VEHICLE_LENGTH_M}" '
             f'maxSpeed="{HUMAN_MAX_SPEED_MPS}"/>',
             f'<route id="from_top" edges="{" ".join(["top", "bottom"] * laps)}"/>',
             f'<route id="from_bottom" edges="{" ".join(["bottom", "top"] * laps)}"/>']
    spacing = cfg.length_m / cfg.vehicles
    for k in range(cfg.vehicles):  # car k starts k spacings ahead of car 0 (behind car k + 1)
        pos = k * spacing + VEHICLE_LENGTH_M
        route, pos = ("from_top", pos) if pos < half else ("from_bottom", pos - half)
        lines.append(f'<vehicle id="car{k}" type="human" route="{route}" depart="0" departPos="{pos:.3f}" '
                     f'departSpeed="0"/>')
    path = folder / "ring.rou.xml"
    path.write_text("\n".join(lines + ["</routes>"]) + "\n")
    return path


def run_ring(cfg: RingConfig, controller: Controller | None = None, plant: PlantConfig = PlantConfig(),
             envelope: EnvelopeConfig | None = EnvelopeConfig()) -> RingResult:
    """Run the ring in SUMO (through TraCI), the ``cfg.controlled`` cars driven by ``controller`` after
    the warm-up, and measure it."""
    import traci

    ids = [f"car{k}" for k in range(cfg.vehicles)]
    ours = cfg.controlled_ids() if controller is not None else []
    rows = [ids.index(v) for v in ours]
    steps = int(round((cfg.warmup_s + cfg.measure_s) / cfg.dt_s))
    warm = int(round(cfg.warmup_s / cfg.dt_s))
    speed = np.zeros((steps, cfg.vehicles))
    odo = np.zeros((steps, cfg.vehicles))
    fuel_mg = np.zeros(cfg.vehicles)
    crashes: set[tuple[str, str]] = set()
    n = len(ours)
    actuator = Actuator(plant, max(n, 1), cfg.dt_s)
    guard = Envelope(envelope, max(n, 1), cfg.dt_s) if (envelope is not None and envelope.enabled and n) else None
    with tempfile.TemporaryDirectory(prefix="cf-ring-") as tmp:
        folder = Path(tmp)
        net, routes = write_network(folder, cfg.length_m), write_routes(folder, cfg)
        traci.start([sumo_binary("sumo"), "-n", str(net), "-r", str(routes), "--step-length", f"{cfg.dt_s}",
                     "--seed", str(cfg.seed), "--no-step-log", "--no-warnings", "--collision.action", "warn",
                     "--collision.mingap-factor", "0",
                     "--device.emissions.probability", "1"], label=f"cf-ring-{os.getpid()}-{id(cfg)}")
        try:
            for t in range(steps):
                if t == warm and n:
                    controller.reset(n)
                    actuator.load(np.arange(n), np.zeros(n))
                    for vid in ours:
                        traci.vehicle.setSpeedMode(vid, 0)
                if t >= warm and n:
                    obs = np.empty((n, 3), dtype=np.float32)
                    for j, vid in enumerate(ours):
                        lead, gap = traci.vehicle.getLeader(vid, LOOKAHEAD_M) or ("", LOOKAHEAD_M)
                        v = traci.vehicle.getSpeed(vid)
                        obs[j] = (gap + MIN_GAP_M, v, traci.vehicle.getSpeed(lead) - v if lead else 0.0)
                    accel = np.clip(np.nan_to_num(np.asarray(controller.act(obs), dtype=np.float64).reshape(n)),
                                    C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)
                    if guard is not None:
                        accel, _ = guard.limit(obs, accel)
                        guard.sent(accel)
                    applied = actuator.apply(np.clip(accel, plant.accel_min_mps2, plant.accel_max_mps2),
                                             np.ones(n, dtype=bool))
                    for j, vid in enumerate(ours):
                        traci.vehicle.setSpeed(vid, max(float(obs[j, 1]) + float(applied[j]) * cfg.dt_s, 0.0))
                traci.simulationStep()
                for k, vid in enumerate(ids):
                    speed[t, k] = traci.vehicle.getSpeed(vid)
                    odo[t, k] = traci.vehicle.getDistance(vid)
                    if t >= warm:
                        fuel_mg[k] += traci.vehicle.getFuelConsumption(vid) * cfg.dt_s
                crashes.update((c.collider, c.victim) for c in traci.simulation.getCollisions())
        finally:
            traci.close()
    result = RingResult(speed, odo, rows)
    result.summary = measure(result, warm, fuel_mg, crashes, set(ours), cfg)
    return result


def measure(result: RingResult, warm: int, fuel_mg: np.ndarray, crashes: set[tuple[str, str]], ours: set[str],
            cfg: RingConfig) -> dict[str, Any]:
    """The ring's measures over the steps from ``warm`` on; ``crashes``: the (follower, car hit) pairs SUMO
    reported colliding (a pair that stays overlapped counts once)."""
    v = result.speed_mps[warm:]
    km = (result.position_m[-1] - result.position_m[warm - 1 if warm else 0]) / 1000.0
    humans = [k for k in range(cfg.vehicles) if k not in result.controlled]
    return {
        "vehicles": cfg.vehicles, "controlled": len(result.controlled), "length_m": cfg.length_m,
        "sigma": cfg.sigma, "seed": cfg.seed, "warmup_s": cfg.warmup_s, "measure_s": cfg.measure_s,
        "speed_std_mps": round(float(v.std()), 4),
        "speed_std_humans_mps": round(float(v[:, humans].std()), 4) if humans else None,
        "mean_speed_mps": round(float(v.mean()), 4),
        "fuel_g_per_km": round(float(fuel_mg.sum() / MG_PER_G / km.sum()), 3) if km.sum() > 0 else None,
        "collisions": len(crashes),
        "collisions_by_controlled": sum(1 for collider, _ in crashes if collider in ours),
    }
