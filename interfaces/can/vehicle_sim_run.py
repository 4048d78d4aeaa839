"""The vehicle simulator in real time: step a :class:`interfaces.can.vehicle_sim.VehicleSim`
at 1 / period on a monotonic deadline grid (``runtime.ratekeeper.Ratekeeper``) until its
events end, a time limit passes, or Ctrl-C, with a progress bar."""

from __future__ import annotations

from interfaces.can.vehicle_sim import VehicleSim


def run_realtime(sim: VehicleSim, seconds: float | None = None, progress: bool = True) -> dict[str, object]:
    """Step ``sim`` in real time; returns its summary plus ``interrupted`` (Ctrl-C) and ``overruns``."""
    from tqdm import tqdm

    from runtime.ratekeeper import Ratekeeper

    max_steps = None if seconds is None else max(1, int(round(seconds / sim.period_s)))
    total = max_steps if max_steps is not None else sum(e.steps for e in sim.events)
    rk = Ratekeeper(1.0 / sim.period_s)
    interrupted = False
    bar = tqdm(total=total, unit="step", disable=not progress, desc=f"vehicle sim {sim.channel}")
    try:
        while not sim.finished and (max_steps is None or sim.steps < max_steps):
            state = sim.step()
            bar.update(1)
            if state.command_state is None and sim.steps % 10 == 1:
                bar.set_postfix_str("waiting for the first command")
            elif state.moved:
                bar.set_postfix(gap_m=f"{state.spacing_m:.1f}", v_mps=f"{state.follower_speed_mps:.1f}")
            rk.keep_time()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    out = sim.summary()
    out.update(interrupted=interrupted, overruns=rk.overruns)
    return out
