"""`cf-scenarios`: the safety scenario suite, scored with and without the safety envelope.

    cf-scenarios --out runs/scenarios                          # every family, ddpg/acc/idm/mpc, on and off
    cf-scenarios --out runs/quick --families ccrs,ccrm,ccrb --controllers acc,idm --envelope on

The families (``runtime.scenarios.suite``): Euro NCAP car-to-car rear (CCRs, CCRm, CCRb),
the leader braking at 4, 6 and 8 m/s^2 to a standstill from several points of every shared
event, sensor delay and noise, queue end, cut-in; and the adaptive cruise control maneuvers
(``runtime.scenarios.maneuvers``: set speed, lead appearing and leaving, cut-in, stopped car,
lead braking, stop-and-go, steady following, grade), driven with the cruise layer
(``runtime.safety.cruise``) and scored also for speed, standstill, start delay and ISO 15622. Every
controller drives every scenario closed loop (``runtime.simulation.rollout``, the simulated car of ``runtime.plant``: by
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

from runtime.common.atomic import write_json_atomic
from runtime.common.command_main import UsageError, run_command
from runtime.common.output_paths import check_outputs
from runtime.data.events import EventDataError, load_events
from runtime.data.ngsim import DATA_DIR_ENV, default_event_files
from runtime.plant import add_plant_arguments, plant_from_args
from runtime.safety.envelope import add_envelope_arguments, envelope_from_args, envelope_summary
from runtime.scenarios.maneuvers import MANEUVER_SCORE_KEYS
from runtime.scenarios.suite import BUILDERS, FAMILY_NAMES, SCORE_KEYS, build, envelope_for, write_events
from train.scenarios.report import (
    maneuver_lines,
    manifest,
    table_lines,
    unsafe_start_lines,
    write_figure,
    write_markdown,
)
from train.scenarios.run import (
    DEFAULT_CONTROLLERS,
    PERSONALITY_CONTROLLERS,
    PROG,
    SETTINGS,
    SUITE_PLANT,
    family_plant,
    run_suite,
)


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
    add_envelope_arguments(p.add_argument_group("safety envelope (runtime.safety.envelope)"), both=True)
    add_plant_arguments(p.add_argument_group("simulated car (runtime.plant); a family's sensor faults come on top"),
                        SUITE_PLANT)
    return p

def _names(text: str, known: Sequence[str], option: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if not names or unknown or len(set(names)) != len(names):
        raise UsageError(f"{option}: give distinct names out of {', '.join(known)}"
                         + (f" (unknown: {', '.join(unknown)})" if unknown else ""))
    return names


def _shared(args, families: list[str], explicit: bool) -> tuple[list | None, list[str], str | None]:
    """The shared events (or None), the families left, and a note when some were left out."""
    needs = [f for f in families if BUILDERS[f][1]]
    if not needs:
        if args.events:  # a file given for nothing is a mistake, not something to skip in silence
            users = [f for f in BUILDERS if BUILDERS[f][1]]
            raise UsageError(f"--events: none of --families {','.join(families)} starts from shared events; only "
                             f"{', '.join(users)} do")
        return None, families, None
    if args.max_shared is not None and args.max_shared < 1:
        raise UsageError(f"--max-shared: must be >= 1, got {args.max_shared}")
    files = args.events or default_event_files()
    if not args.events and len(files) < 2:
        if explicit:
            raise UsageError(f"--families {','.join(needs)}: built from the shared events; give --events FILE or put "
                             f"the NGSIM files in the data folder (cf-data download)")
        return None, [f for f in families if f not in needs], (
            f"the NGSIM files are not there: left out {', '.join(needs)} (cf-data download, or --events FILE)")
    for f in files:
        if not Path(f).is_file():
            raise UsageError(f"--events: {f}: no such file")
    events = list(load_events(files).events)
    if args.max_shared is not None:
        events = events[: args.max_shared]
    return events, families, None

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
    return run_command(PROG, lambda: _main(args, command), errors=(EventDataError, ValueError))


def _main(args, command: str) -> int:
    from runtime.controllers import available_controllers

    names = _names(args.families, FAMILY_NAMES, "--families")
    controllers = _names(args.controllers, [*available_controllers(), *PERSONALITY_CONTROLLERS], "--controllers")
    if args.model is not None and not args.model.is_file():
        raise UsageError(f"--model: {args.model}: no such file")
    try:
        envelope, plant = envelope_from_args(args), plant_from_args(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    settings = SETTINGS if args.envelope == "both" else (args.envelope,)
    _check_outputs(args, names)
    shared, names, note = _shared(args, names, explicit=args.families != ",".join(FAMILY_NAMES))
    if note:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    if not names:
        raise UsageError("--families: nothing left to run")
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
