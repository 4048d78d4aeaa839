"""`cf-scenarios`: the safety scenario suite, scored with and without the safety envelope.

    cf-scenarios --out runs/scenarios                          # every family, ddpg/acc/idm/mpc, on and off
    cf-scenarios --out runs/quick --families ccrs,ccrm,ccrb --controllers acc,idm --envelope on

The families (``runtime.scenarios.suite``): Euro NCAP car-to-car rear (CCRs, CCRm, CCRb),
the leader braking at 4, 6 and 8 m/s^2 to a standstill from several points of every shared
event, sensor delay and noise, queue end, cut-in; and the adaptive cruise control maneuvers
(``runtime.scenarios.maneuvers``: set speed, lead appearing and leaving, cut-in, stopped car,
lead braking, stop-and-go, steady following, grade), driven with the cruise layer
(``runtime.cruise``) and scored also for speed, standstill, start delay and ISO 15622. Every controller drives every scenario
closed loop (``runtime.simulation.rollout``, the simulated car of ``runtime.plant``: by
default with openpilot's 0.15 s actuator delay, the delay the envelope covers), once with
the envelope and once without. Scores per family, controller and setting: collisions
(split by runs that start inside and outside the safe set), the smallest gap and TTC, the
hardest braking commanded, the peak |jerk| (from the speed trace) and the envelope's
interventions.

Writes into ``--out``: ``events/<family>.npy`` (the scenarios as event files, which
``cf-eval --events FILE --split all`` and ``cf-runtime --source replay --events FILE``
drive; ``scenarios.json`` lists each family's plant options and both command lines),
``table.json``, ``table.md`` and ``scenarios.png``. Bad input prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime.atomic import write_json_atomic, write_text_atomic
from runtime.command_main import run_command
from runtime.data.events import EventDataError, load_events
from runtime.data.ngsim import DATA_DIR_ENV, default_event_files
from runtime.envelope import (
    OPENPILOT_ACTUATOR_DELAY_S,
    EnvelopeConfig,
    add_envelope_arguments,
    envelope_from_args,
    envelope_options,
    envelope_summary,
)
from runtime.output_paths import check_outputs
from runtime.plant import PlantConfig, add_plant_arguments, plant_from_args, plant_options
from runtime.scenarios.maneuvers import MANEUVER_SCORE_KEYS, maneuver_scores
from runtime.scenarios.suite import (
    BUILDERS,
    FAMILY_NAMES,
    NOISE_BOUND_SIGMAS,
    SCORE_KEYS,
    Family,
    build,
    envelope_for,
    score_runs,
    write_events,
)
from runtime.reward import PERSONALITY_TARGET_GAP_S
from runtime.simulation import rollout
from train.evaluation.evaluate import CliError, StepProgress, make

PROG = "cf-scenarios"
DEFAULT_CONTROLLERS = ("ddpg", "acc", "idm", "mpc")
SUITE_PLANT = PlantConfig(actuator_delay_s=OPENPILOT_ACTUATOR_DELAY_S)
"""The simulated car of the suite: the actuator delay the envelope's response time covers."""
SETTINGS = ("off", "on")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="write events/, scenarios.json, table.json, "
                   "table.md and scenarios.png here")
    p.add_argument("--families", default=",".join(FAMILY_NAMES), metavar="LIST",
                   help=f"comma-separated families, in table order (default: all: {','.join(FAMILY_NAMES)})")
    p.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS), metavar="LIST",
                   help=f"comma-separated registered controllers, or {', '.join(PERSONALITY_CONTROLLERS)} (the "
                        f"shipped personality models) (default {','.join(DEFAULT_CONTROLLERS)})")
    p.add_argument("--model", type=Path, metavar="FILE.onnx", help="the ONNX model run as 'ddpg' (default: the shipped one)")
    p.add_argument("--events", nargs="+", type=Path, metavar="FILE",
                   help=f"the shared events the brake and sensor families start from (default: the NGSIM files in "
                        f"${DATA_DIR_ENV} or ./data/ngsim; without them those families are left out, with a note)")
    p.add_argument("--max-shared", type=int, metavar="N", help="use only the first N shared events (quick runs)")
    p.add_argument("--sensor-untold", action="store_true",
                   help="do not tell the envelope the sensor-fault families' latency and noise (by default it is "
                        "told them, as an integration with a known sensor is: the latency, and 3 standard deviations "
                        "of the noise as error bounds); untold, it assumes fresh, exact readings")
    p.add_argument("--no-figure", action="store_true", help="do not draw scenarios.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_envelope_arguments(p.add_argument_group("safety envelope (runtime.envelope)"), both=True)
    add_plant_arguments(p.add_argument_group("simulated car (runtime.plant); a family's sensor faults come on top"),
                        SUITE_PLANT)
    return p


def _names(text: str, known: Sequence[str], option: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if not names or unknown or len(set(names)) != len(names):
        raise CliError(f"{option}: give distinct names out of {', '.join(known)}"
                       + (f" (unknown: {', '.join(unknown)})" if unknown else ""))
    return names


def _shared(args, families: list[str], explicit: bool) -> tuple[list | None, list[str], str | None]:
    """The shared events (or None), the families left, and a note when some were left out."""
    needs = [f for f in families if BUILDERS[f][1]]
    if not needs:
        if args.events:  # a file given for nothing is a mistake, not something to skip in silence
            users = [f for f in BUILDERS if BUILDERS[f][1]]
            raise CliError(f"--events: none of --families {','.join(families)} starts from shared events; only "
                           f"{', '.join(users)} do")
        return None, families, None
    if args.max_shared is not None and args.max_shared < 1:
        raise CliError(f"--max-shared: must be >= 1, got {args.max_shared}")
    files = args.events or default_event_files()
    if not args.events and len(files) < 2:
        if explicit:
            raise CliError(f"--families {','.join(needs)}: built from the shared events; give --events FILE or put "
                           f"the NGSIM files in the data folder (cf-data download)")
        return None, [f for f in families if f not in needs], (
            f"the NGSIM files are not there: left out {', '.join(needs)} (cf-data download, or --events FILE)")
    for f in files:
        if not Path(f).is_file():
            raise CliError(f"--events: {f}: no such file")
    events = list(load_events(files).events)
    if args.max_shared is not None:
        events = events[: args.max_shared]
    return events, families, None


PERSONALITY_CONTROLLERS = tuple(f"ddpg-{p}" for p in PERSONALITY_TARGET_GAP_S)
"""The shipped personality models as controllers of the suite (``ddpg-relaxed``: ``ddpg_relaxed.onnx``)."""


def make_named(name: str, model: Path | None):
    """A registered controller, or ``ddpg-<personality>``: the shipped model of that personality."""
    if name in PERSONALITY_CONTROLLERS:
        from runtime.controllers.onnx_policy import personality_model_path

        return make("ddpg", personality_model_path(name[len("ddpg-"):]))
    return make(name, model)


def family_plant(family: Family, base: PlantConfig) -> PlantConfig:
    """The command line's car with the family's sensor faults on top."""
    own = {f.name: getattr(family.plant, f.name) for f in dataclasses.fields(PlantConfig)
           if getattr(family.plant, f.name) != getattr(PlantConfig(), f.name)}
    return dataclasses.replace(base, **own)


def run_suite(families: Sequence[Family], controllers: Sequence[str], settings: Sequence[str],
              envelope: EnvelopeConfig, plant: PlantConfig, model: Path | None = None,
              progress: bool = True, told: bool = True) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """scores[family][controller][setting] (``SCORE_KEYS``) for every combination; ``told``: the
    envelope knows each family's sensor (``envelope_for``)."""
    from tqdm import tqdm

    built = {name: make_named(name, model) for name in controllers}  # fail before any work
    total = sum((max(e.steps for e in f.events) - 1) for f in families) * len(controllers) * len(settings)
    out: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    with tqdm(total=total, desc=PROG, unit="step", disable=not progress, leave=False) as bar:
        for fam in families:
            car = family_plant(fam, plant)
            guard = envelope_for(fam, envelope) if told else envelope
            out[fam.name] = {}
            for name in controllers:
                out[fam.name][name] = {}
                for setting in settings:
                    bar.set_description(f"{PROG} {fam.name} {name} {setting}")
                    done = bar.n
                    traj = rollout(StepProgress(built[name], bar), list(fam.events), envelope=guard
                                   if setting == "on" else None, plant=car, cruise=fam.cruise,
                                   set_speeds=fam.set_speeds)
                    scores = score_runs(traj, fam, guard)
                    if fam.cruise is not None:
                        scores |= maneuver_scores(traj)
                    out[fam.name][name][setting] = scores
                    bar.update(done + max(e.steps for e in fam.events) - 1 - bar.n)
    return out


# -- report -------------------------------------------------------------------------------------------------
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
             f"Envelope (runtime.envelope): response time {envelope.response_time_s(0.1):g} s, leader braking "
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
                  "Driven with the cruise layer (`runtime.cruise`: set speed, no lead as a mode, standstill and go, "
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


def _check_outputs(args, names: Sequence[str]) -> None:
    """Every file ``--out`` will hold: writable, and none of them an input."""
    out = args.out
    files = {f"--out ({name})": out / name for name in ("scenarios.json", "table.json", "table.md")}
    files.update({f"--out (events/{n}.npy)": out / "events" / f"{n}.npy" for n in names})
    if not args.no_figure:
        files["--out (scenarios.png)"] = out / "scenarios.png"
    check_outputs(files, folders={"--out": out}, inputs={"--events": args.events, "--model": args.model})


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    command = f"{PROG} " + " ".join(argv if argv is not None else sys.argv[1:])
    return run_command(PROG, lambda: _main(args, command), errors=(CliError, EventDataError, ValueError))


def _main(args, command: str) -> int:
    from runtime.controllers import available_controllers

    names = _names(args.families, FAMILY_NAMES, "--families")
    controllers = _names(args.controllers, [*available_controllers(), *PERSONALITY_CONTROLLERS], "--controllers")
    if args.model is not None and not args.model.is_file():
        raise CliError(f"--model: {args.model}: no such file")
    try:
        envelope, plant = envelope_from_args(args), plant_from_args(args)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    settings = SETTINGS if args.envelope == "both" else (args.envelope,)
    _check_outputs(args, names)
    shared, names, note = _shared(args, names, explicit=args.families != ",".join(FAMILY_NAMES))
    if note:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    if not names:
        raise CliError("--families: nothing left to run")
    families = build(names, shared)
    told = not args.sensor_untold
    results = run_suite(families, controllers, settings, envelope, plant, args.model, not args.no_progress, told)
    out = args.out
    files = {f.name: write_events(f, out / "events" / f"{f.name}.npy") for f in families}
    unsafe = {f.name: next(iter(next(iter(results[f.name].values())).values()))["started_unsafe"] for f in families}
    write_json_atomic(out / "scenarios.json", manifest(families, files, plant, unsafe, envelope, told), indent=1)
    body = {"command": command, "envelope": envelope_summary(envelope), "plant": dataclasses.asdict(plant),
            "score_keys": list(SCORE_KEYS), "maneuver_score_keys": list(MANEUVER_SCORE_KEYS),
            "families": {f.name: {"runs": len(f.events), "description": f.description,
                                  "plant": dataclasses.asdict(family_plant(f, plant)),
                                  "envelope": envelope_summary(envelope_for(f, envelope) if told else envelope),
                                  "controllers": results[f.name]} for f in families}}
    write_json_atomic(out / "table.json", body, indent=1, allow_nan=False)
    figure = None if args.no_figure else write_figure(out / "scenarios.png", results, families)
    write_markdown(out / "table.md", results, families, command, envelope, plant, figure, told)
    for line in table_lines(results, families) + maneuver_lines(results, families):
        print(line)
    for line in unsafe_start_lines(results, families):
        print(line)
    print(f"wrote {out / 'table.md'}, {out / 'table.json'}, {out / 'scenarios.json'}, {len(files)} event files"
          + (f", {figure}" if figure else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
