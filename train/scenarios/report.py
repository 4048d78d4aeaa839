"""The scenario suite's report: the tables printed and written (``table.md``), the figure and the
manifest of the event files (``scenarios.json``)."""


from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime.common.atomic import write_text_atomic
from runtime.plant import PlantConfig, plant_options
from runtime.safety.envelope import EnvelopeConfig, envelope_options
from runtime.scenarios.suite import NOISE_BOUND_SIGMAS, Family, envelope_for
from train.scenarios.run import SETTINGS, family_plant


def _f(x: Any, digits: int = 2) -> str:
    return "-" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))


def _pair(scores: dict[str, dict[str, Any]], key: str, digits: int = 2) -> str:
    return " / ".join(_f(scores[s][key], digits) for s in SETTINGS if s in scores)


def table_lines(results: dict, families: Sequence[Family]) -> list[str]:
    """The markdown table: one row per family and controller, 'off / on' in each cell."""
    settings = [s for s in SETTINGS if s in next(iter(next(iter(results.values())).values()))]
    head = " / ".join(settings)
    lines = [f"| family | controller | runs | collisions ({head}) | of them safe starts ({head}) | "
             f"min gap m ({head}) | min TTC s ({head}) | hardest braking m/s^2 ({head}) | peak jerk m/s^3 ({head}) | "
             f"envelope acted: share of steps (runs; runs braking below -3) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for fam in families:
        for name, scores in results[fam.name].items():
            on = scores.get("on")
            acted = "-" if on is None else (f"{100 * on['intervention_share']:.2f} % ({on['runs_with_intervention']}; "
                                            f"{on['runs_with_emergency']})")
            first = next(iter(scores.values()))
            lines.append(f"| {fam.name} | {name} | {first['runs']} | {_pair(scores, 'collisions')} | "
                         f"{_pair(scores, 'collisions_of_safe_starts')} | {_pair(scores, 'min_gap_m')} | "
                         f"{_pair(scores, 'min_ttc_s')} | {_pair(scores, 'hardest_brake_mps2')} | "
                         f"{_pair(scores, 'peak_jerk_mps3', 1)} | {acted} |")
    return lines


def maneuver_lines(results: dict, families: Sequence[Family]) -> list[str]:
    """The ACC maneuvers' table: speeds, standstill, start delay, ISO 15622, and the envelope's
    emergency braking apart (as a car's AEB), with the envelope on ('on' when run, else 'off')."""
    acc = [f for f in families if f.cruise is not None]
    if not acc:
        return []
    lines = ["| maneuver | controller | runs | collisions | speed min-max m/s | standing: top speed m/s | "
             "start delay s | ISO 15622 held (runs judged; failed: accel/decel/jerk) | envelope acted in runs "
             "(of them braking below -3: AEB) |", "|---|---|---|---|---|---|---|---|---|"]
    for fam in acc:
        for name, scores in results[fam.name].items():
            sc = scores.get("on") or scores["off"]
            failed = sc["iso15622_failed"]
            env = "-" if sc["runs_needing_envelope"] is None else f"{sc['runs_needing_envelope']} " \
                f"({sc['runs_with_emergency']})"
            lines.append(f"| {fam.name} | {name} | {sc['runs']} | {sc['collisions']} | {sc['speed_min_mps']:.2f}-"
                         f"{sc['speed_max_mps']:.2f} | {_f(sc['standstill_speed_max_mps'], 3)} | "
                         f"{_f(sc['start_delay_s'], 1)} | {'yes' if sc['iso15622_ok'] else 'NO'} "
                         f"({sc['iso15622_runs_judged']}; {failed['accel']}/{failed['decel']}/{failed['jerk']}) | "
                         f"{env} |")
    return lines


def unsafe_start_lines(results: dict, families: Sequence[Family]) -> list[str]:
    """The runs that start inside the unsafe set, apart: how many, and how many of them collided."""
    lines = []
    for fam in families:
        per = results[fam.name]
        first = next(iter(next(iter(per.values())).values()))
        if not first["started_unsafe"]:
            continue
        parts = "; ".join(f"{name} " + ", ".join(f"{s} {sc['collisions_of_unsafe_starts']}" for s, sc in scores.items())
                          for name, scores in per.items())
        lines.append(f"- **{fam.name}**{' (reported apart)' if fam.apart else ''}: {first['started_unsafe']} of "
                     f"{first['runs']} runs start inside the unsafe set; of them collided: {parts}.")
    return lines


def write_markdown(path: Path, results: dict, families: Sequence[Family], command: str, envelope: EnvelopeConfig,
                   plant: PlantConfig, figure: Path | None, told: bool = True) -> Path:
    lines = [f"# Safety scenario suite: {sum(len(f.events) for f in families)} runs in {len(families)} families", "",
             f"Command: `{command}`", "",
             f"Simulated car: {' '.join(plant_options(plant)) or 'the ideal plant'} (a family's sensor faults on top). "
             f"Envelope (runtime.safety.envelope): response time {envelope.response_time_s(0.1):g} s, leader braking "
             f"{envelope.leader_brake_mps2:g} m/s^2, follower braking {envelope.follower_brake_mps2:g} m/s^2, "
             f"emergency bound {envelope.emergency_accel_mps2:g} m/s^2, min gap {envelope.min_gap_m:g} m.", "",
             ("The envelope is told each sensor-fault family's latency and its noise bounded at "
              f"{NOISE_BOUND_SIGMAS:g} standard deviations (`runtime.scenarios.suite.envelope_for`)."
              if told else "The envelope is not told the sensor faults (`--sensor-untold`): it assumes fresh, exact "
              "readings."), "",
             "A collision is a gap <= 0 m. 'Safe starts' are the runs whose first state lies in the safe set (gap at "
             "least the RSS distance plus the envelope's min gap): the envelope promises those no collision.", ""]
    lines += table_lines(results, families)
    acc = maneuver_lines(results, families)
    if acc:
        lines += ["", "## Adaptive cruise control maneuvers", "",
                  "Driven with the cruise layer (`runtime.safety.cruise`: set speed, no lead as a mode, standstill and go, "
                  "the ISO 15622 profile) over each controller. ISO 15622 is judged on the commands of every run in "
                  "which the envelope did not act (accel <= 2.0 m/s^2, 2 s average decel <= 3.5 m/s^2, jerk <= "
                  "2.5-5 m/s^3 while moving); the envelope's runs are counted apart, those braking below -3 m/s^2 "
                  "as AEB. 'Standing: top speed' is the follower's top speed from its stop behind a standing "
                  "leader until the leader moves; 'start delay' the longest time from the leader moving off "
                  "(> 0.05 m/s) to the follower moving off.", ""] + acc
    apart = unsafe_start_lines(results, families)
    if apart:
        lines += ["", "## Runs that start inside the unsafe set", "",
                  "No envelope can promise anything to a run that starts closer than the RSS distance (a cut-in, a "
                  "queue end revealed late, a shared event that starts that close); the envelope brakes at its "
                  "emergency bound until it can.", ""] + apart
    lines += ["", "## Families", ""] + [f"- **{f.name}** ({len(f.events)} runs): {f.description}" for f in families]
    if figure is not None:
        lines += ["", f"![scenarios]({figure.name})"]
    return write_text_atomic(path, "\n".join(lines) + "\n")


def write_figure(path: Path, results: dict, families: Sequence[Family]) -> Path:
    """Collision share and smallest gap per family and controller, without (light) and with (dark) the envelope."""
    import matplotlib.pyplot as plt

    from train.plotting import COLORS, save_figure

    names = list(next(iter(results.values())))
    fig, axes = plt.subplots(2, 1, figsize=(max(8.0, 1.1 * len(families) * len(names) / 2), 7.0), sharex=True)
    width = 0.8 / (2 * len(names))
    x = np.arange(len(families))
    for j, name in enumerate(names):
        for k, setting in enumerate(SETTINGS):
            if setting not in results[families[0].name][name]:
                continue
            sc = [results[f.name][name][setting] for f in families]
            pos = x - 0.4 + width * (2 * j + k + 0.5)
            style = {"color": COLORS.get(name, f"C{j + 5}"), "alpha": 0.35 if setting == "off" else 1.0,
                     "label": f"{name} {setting}"}
            axes[0].bar(pos, [s["collisions"] / s["runs"] for s in sc], width, **style)
            axes[1].bar(pos, [max(s["min_gap_m"], -5.0) for s in sc], width, **style)
    axes[0].set_ylabel("runs that collided (share)")
    axes[1].set_ylabel("smallest gap (m, floor -5)")
    axes[1].axhline(0.0, color="black", lw=0.8)
    axes[1].set_xticks(x, [f.name for f in families], rotation=30, ha="right")
    axes[0].legend(ncol=len(names), fontsize=7)
    axes[0].set_title("Safety scenario suite: without (light) and with (dark) the safety envelope")
    fig.tight_layout()
    return save_figure(fig, path)


def manifest(families: Sequence[Family], files: dict[str, Path], plant: PlantConfig, unsafe: dict[str, int],
             envelope: EnvelopeConfig, told: bool) -> dict:
    out = {}
    for f in families:
        opts = " ".join(plant_options(family_plant(f, plant)) + (envelope_options(envelope_for(f, envelope))
                                                                 if told else []))
        # a maneuver drives with the cruise layer: cf-runtime at its highest set speed (a set-speed change
        # is the suite's own), and cf-eval, the paper's follower alone, does not apply
        acc = f" --set-speed {f.cruise.set_speed_mps:g}" if f.cruise is not None else ""
        out[f.name] = {"file": str(files[f.name]), "runs": len(f.events), "description": f.description,
                       "plant_options": opts, "started_unsafe": unsafe[f.name],
                       "replay": f"cf-runtime --source replay --events {files[f.name]} {opts}{acc}".rstrip(),
                       "eval": None if f.cruise is not None else
                       f"cf-eval --events {files[f.name]} --split all --controllers ddpg,acc,idm,mpc "
                       f"--json {f.name}.json {opts}".rstrip()}
    return out
