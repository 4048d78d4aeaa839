"""`cf-runtime`: the deterministic 10 Hz controller over a pluggable source.

    cf-runtime --source replay                          # all NGSIM events, as fast as possible
    cf-runtime --source replay --event 3 --realtime     # one event at 10 Hz
    cf-runtime --source vcan0                           # SocketCAN; the vehicle is cf-vehicle-sim
    cf-runtime --source vcan0 --can-interface virtual --with-vehicle-sim   # one process

Sources and controllers are plugins found by name (entry points ``cf.sources`` and
``cf.controllers``); each source adds its own options below. Every run writes a Rerun
recording (default runs/<timestamp>.rrd; open it with `rerun FILE.rrd`) and prints a
summary; --json writes the summary as JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from runtime import plugins
from runtime.common.atomic import write_json_atomic
from runtime.common.command_main import UsageError, fail, run_command
from runtime.common.os_signals import exit_status, finishing, signal_name
from runtime.common.output_paths import OutputPathError, check_outputs, describe_error
from runtime.contracts import Run, RunContext, SourceOpenError, SourcePlugin
from runtime.loop import CONTROLLER_BUDGET_S
from runtime.scoring.reward import PERSONALITY_TARGET_GAP_S, personality_gaps_text

PROG = "cf-runtime"


def _gap_switch(args: argparse.Namespace) -> bool:
    """Whether the driver's gap button switches the personality models (``--gap-button``; by itself
    with a scripted driver and the ddpg controller's default model)."""
    shipped_ddpg = args.controller == "ddpg" and not args.model and not args.personality
    if args.gap_button:
        if not shipped_ddpg:
            raise UsageError("--gap-button switches the shipped personality models: use it with --controller ddpg, "
                             "without --model or --personality")
        if args.set_speed is None:
            raise UsageError("--gap-button: needs --set-speed (the gap setting comes with the cruise control)")
        return True
    return shipped_ddpg and bool(getattr(args, "driver_script", None))


@cache
def source_plugins() -> dict[str, SourcePlugin]:
    """Every registered source plugin, by name (loads their modules)."""
    return {name: plugins.load(plugins.SOURCES_GROUP, name, "source") for name in plugins.names(plugins.SOURCES_GROUP)}


class _Recorder:
    """Hands a plugin an argument group and records the options it adds (its ``add_argument``
    returns argparse's Action), so options of a source that was not chosen can be refused."""

    def __init__(self, group: argparse._ArgumentGroup) -> None:
        self._group = group
        self.actions: list[argparse.Action] = []

    def add_argument(self, *names: str, **kwargs: Any) -> argparse.Action:
        action = self._group.add_argument(*names, **kwargs)
        self.actions.append(action)
        return action


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, list[argparse.Action]]]:
    """The parser, and the options each source plugin added (by source name)."""
    from runtime.controllers import available_controllers

    sources = source_plugins()
    p = argparse.ArgumentParser(
        prog="cf-runtime", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("source")
    listing = "; ".join(f"'{n}': {pl.summary}" for n, pl in sources.items())
    src.add_argument("--source", default="replay", metavar="NAME",
                     help=f"a registered source ({listing}), else a CAN channel name (default: replay)")
    src.add_argument("--events", nargs="+", metavar="FILE",
                     help="event files (.mat, .npy, .csv, .parquet) for the sources that drive events (replay, the "
                          "in-process vehicle sim); default: the NGSIM files in data/ngsim or $CF_DATA_DIR, without "
                          "them the bundled scenarios")
    src.add_argument("--event", default="all", metavar="INDEX|all",
                     help="which event to drive: an index into the loaded events, or 'all' one after the other "
                          "(default: all)")
    from runtime.data.budget import add_max_rows_argument

    add_max_rows_argument(src)
    own: dict[str, list[argparse.Action]] = {}
    for name, plugin in sources.items():
        recorder = _Recorder(p.add_argument_group(f"source '{name}'"))
        plugin.add_arguments(recorder)
        own[name] = recorder.actions
    ctl = p.add_argument_group("controller")
    ctl.add_argument("--controller", default="ddpg", choices=available_controllers(),
                     help="a registered controller: ddpg is the exported ONNX policy; idm, idm-calibrated, acc and mpc "
                          "are the classical baselines (default: ddpg)")
    ctl.add_argument("--model", metavar="FILE",
                     help="the controller's model or parameter file: an ONNX model for ddpg (default: the shipped "
                          "runtime/assets/ddpg_default.onnx), a JSON of parameters for idm, acc, mpc")
    ctl.add_argument("--personality", choices=PERSONALITY_TARGET_GAP_S,
                     help=f"drive the shipped model of a driving personality (target time gaps: "
                          f"{personality_gaps_text()}; runtime/assets/ddpg_<personality>.onnx) instead of the "
                          "default model (the paper's reward); with --controller ddpg")
    ctl.add_argument("--gap-button", action="store_true",
                     help="load the three personality models and let the driver's gap setting switch between them "
                          "while driving (bumpless, through the ISO profile's jerk limit): on by itself with "
                          "--driver-script; give it on CAN when the vehicle (cf-vehicle-sim --driver-script, or a car) "
                          "sends the driver's CF_DRIVER frames. With --controller ddpg and --set-speed, without "
                          "--model or --personality")
    ctl.add_argument("--controller-budget-ms", type=float, metavar="MS",
                     help="deadline of one controller call: a call that takes longer makes that period fall back "
                          "(counted as 'controller_deadline' in interventions); 'inf': none (default: "
                          f"{CONTROLLER_BUDGET_S * 1e3:g} ms in real-time pacing, none as fast as possible, where a "
                          "period is not wall time)")
    ctl.add_argument("--collision-override", action="store_true",
                     help="enable the supervisor's stopping-distance collision override (full braking while the "
                          "follower could not stop behind the leader); off by default")
    from runtime.safety.envelope import add_envelope_arguments

    add_envelope_arguments(ctl)
    from runtime.safety.cruise import add_cruise_arguments

    add_cruise_arguments(p.add_argument_group("adaptive cruise control (runtime.safety.cruise)"))
    run = p.add_argument_group("pacing")
    pace = run.add_mutually_exclusive_group()
    pace.add_argument("--realtime", dest="realtime", action="store_true", default=None,
                      help="pace the loop at the controller's rate (10 Hz) on a monotonic clock "
                           "(default for CAN sources)")
    pace.add_argument("--fast", dest="realtime", action="store_false",
                      help="run as fast as possible (default for replay); commands are identical either way")
    run.add_argument("--rt-priority", type=int, metavar="P",
                     help="real time only: run under SCHED_FIFO at priority P (1-99) for sub-millisecond wake-ups "
                          "on a loaded machine; needs CAP_SYS_NICE (default: normal scheduling)")
    run.add_argument("--seconds", type=float, metavar="N",
                     help="stop after N seconds of simulated time (N / dt steps) in total (default: until the "
                          "events end; for CAN without the vehicle sim, until Ctrl-C)")
    out = p.add_argument_group("output")
    out.add_argument("--json", metavar="FILE", help="write the run summary as JSON here (atomically)")
    out.add_argument("--rrd", metavar="FILE",
                     help="save the Rerun recording here, replacing a file of that name (default: "
                          "runs/<timestamp>.rrd, or runs/<timestamp>-2.rrd and so on when that name is taken: a "
                          "recording never replaces another's)")
    out.add_argument("--spawn", action="store_true", help="also start a Rerun viewer and stream the run to it")
    out.add_argument("--connect", metavar="URL",
                     help="also stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    out.add_argument("--no-rerun", action="store_true", help="do not log to Rerun at all (no recording file)")
    out.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p, own


# -- helpers ------------------------------------------------------------------------------
def resolve_source(name: str, args: argparse.Namespace) -> SourcePlugin:
    """The plugin of ``--source name``: a registered name, else the plugin that accepts it
    (a CAN channel), else a UsageError listing the registered sources."""
    sources = source_plugins()
    if not name:
        raise UsageError("--source: empty name")
    if name in sources:
        return sources[name]
    for plugin in sources.values():
        if plugin.accepts_name(name, args):
            return plugin
    raise UsageError(f"--source {name}: not a registered source ({', '.join(sources) or 'none installed'}) and not a "
                     f"CAN channel name (can0, vcan0, slcan0, a URL, or any name with --can-interface)")


def make_controller(args: argparse.Namespace):
    from runtime.controllers import make_controller as make

    if args.model and not Path(args.model).is_file():
        raise UsageError(f"--model: {args.model}: no such file")
    model = args.model
    if args.personality:
        if args.controller != "ddpg" or args.model:
            raise UsageError("--personality chooses the ddpg controller's model: use it with --controller ddpg and "
                             "without --model")
        from runtime.controllers.onnx_policy import personality_model_path

        model = str(personality_model_path(args.personality))
    try:
        return make(args.controller, model_path=model)
    except (ValueError, OSError) as exc:  # PolicyLoadError is a ValueError
        raise UsageError(f"--model: {exc}") from None


@dataclass
class _Events:
    """--events / --event, loaded on first use (a CAN run without the vehicle sim needs none)."""

    files: list[str] | None
    which: str
    max_rows: int | None = None
    chosen: Any = None

    def __call__(self) -> list:
        if self.chosen is None:
            from runtime.data.events import EventDataError
            from runtime.data.selection import choose_events, select_events

            try:
                choice = choose_events(self.files, self.max_rows)
            except (EventDataError, FileNotFoundError) as exc:  # the message names the file
                raise UsageError(f"--events: {exc}" if self.files else str(exc)) from None
            try:
                indices = select_events(choice.events, self.which)
            except ValueError as exc:
                raise UsageError(f"--event: {exc}") from None
            if choice.note:
                print(f"cf-runtime: {choice.note}", file=sys.stderr)
            self.chosen = ([choice.events[i] for i in indices], choice.description)
        return self.chosen[0]

    @property
    def description(self) -> str | None:
        return self.chosen[1] if self.chosen is not None else None


def print_summary(s: dict[str, Any]) -> None:
    def f(x: Any, unit: str = "") -> str:
        return "n/a" if x is None else f"{x}{unit}"

    print(f"steps {s['steps']} ({s['sim_time_s']:.1f} s simulated, {s['runs']} run(s), pacing {s['pacing']}, "
          f"wall {s['wall_s']:.2f} s, {f(s['steps_per_s'])} steps/s)")
    truth = f"; the vehicle's own: {s['vehicle_sim']['collisions']}" if "vehicle_sim" in s else ""
    print(f"collisions {s['collisions']} (from the {s['collisions_from'] or 'sensors'}{truth}), "
          f"min TTC {f(s['min_ttc_s'], ' s')}, "
          f"interventions {s['interventions'] or 'none'}, fallback steps {s['fallback_steps']}")
    if "envelope" in s:
        e = s["envelope"]
        print(f"safety envelope {'on' if e['enabled'] else 'off'}" + (f": acted in {e['steps']} of {s['steps']} steps"
                                                                      if e["enabled"] else ""))
    print(f"compute p50/p99/max {f(s['compute_p50_ms'])}/{f(s['compute_p99_ms'])}/{f(s['compute_max_ms'])} ms, "
          f"controller p99 {f(s['controller_p99_ms'])} ms, overruns {s['overruns']}")
    if s["pacing"] == "realtime":
        print(f"period jitter p50/p99/max {f(s['period_jitter_p50_ms'])}/{f(s['period_jitter_p99_ms'])}/"
              f"{f(s['period_jitter_max_ms'])} ms")
    if (can := s.get("can")) and can.get("bus_error"):
        print(f"CAN bus error: {can['bus_error']} ({can['bus_down_periods']} periods without the bus, "
              f"{can['bus_reconnects']} reconnects)")
    print(f"command_sha256 {s['command_sha256']}")


def _check_options(args: argparse.Namespace, plugin: SourcePlugin, own: dict[str, list[argparse.Action]]) -> None:
    """Errors that need no work: options of another source, bad numbers, conflicting outputs."""
    for name, actions in own.items():
        if name == plugin.name:
            continue
        for action in actions:
            if getattr(args, action.dest) != action.default and action.option_strings[0] not in plugin.borrowed_options:
                raise UsageError(f"{action.option_strings[0]}: an option of the '{name}' source, not of "
                                 f"'{plugin.name}' (--source {args.source})")
    if (args.events or args.event != "all") and not plugin.uses_events(args):
        raise UsageError(f"--events/--event: the '{plugin.name}' source drives no events here")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UsageError(f"--seconds: must be a positive number, got {args.seconds}")
    if args.controller_budget_ms is not None and not args.controller_budget_ms > 0:
        raise UsageError(f"--controller-budget-ms: must be a positive number of milliseconds (or inf), "
                         f"got {args.controller_budget_ms}")
    if args.no_rerun and (args.rrd or args.spawn or args.connect):
        raise UsageError("--no-rerun: cannot be combined with --rrd, --spawn or --connect")


def _rrd_path(args: argparse.Namespace) -> Path | None:
    if args.no_rerun:
        return None
    from runtime.rerun_log import default_rrd_path

    return Path(args.rrd) if args.rrd else default_rrd_path()


def _check_output_paths(args: argparse.Namespace, plugin: SourcePlugin, rrd_path: Path | None) -> None:
    """--json and --rrd writable, and neither the model nor an event file (given or default)."""
    from runtime.controllers.onnx_policy import default_model_path
    from runtime.data.ngsim import default_event_files

    model = args.model or (default_model_path() if args.controller == "ddpg" else None)
    events = (args.events or default_event_files()) if plugin.uses_events(args) else None
    try:
        check_outputs({"--json": args.json, "--rrd": rrd_path}, inputs={"--model": model, "--events": events})
    except OutputPathError as exc:
        raise UsageError(str(exc)) from None


# -- the run ---------------------------------------------------------------------------------
def run(args: argparse.Namespace, own: dict[str, list[argparse.Action]]) -> dict[str, Any]:
    """One cf-runtime run; its summary. A recording that could not be saved whole is no result:
    the summary's ``rrd`` is then None and ``rrd_error`` says why."""
    from runtime.loop import Loop
    from runtime.safety.cruise import cruise_from_args
    from runtime.safety.envelope import envelope_from_args, envelope_summary
    from runtime.safety.supervisor import Supervisor, SupervisorConfig

    plugin = resolve_source(args.source, args)
    _check_options(args, plugin, own)
    try:
        envelope = envelope_from_args(args)
        cruise = cruise_from_args(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    rrd_path = _rrd_path(args)
    _check_output_paths(args, plugin, rrd_path)
    realtime = args.realtime if args.realtime is not None else plugin.realtime_by_default
    if args.rt_priority is not None:
        from runtime.ratekeeper import set_realtime_priority

        if not realtime:
            raise UsageError("--rt-priority: only with real-time pacing (--realtime, or a CAN source)")
        try:
            set_realtime_priority(args.rt_priority)
        except (ValueError, OSError) as exc:
            raise UsageError(f"--rt-priority: {exc}") from None
    controller = make_controller(args)
    gap_switch = _gap_switch(args)
    if gap_switch:  # the driver's gap button switches between the three personality models
        from runtime.controllers.gap_switch import GapSwitch

        controller = GapSwitch()
    dt_s = controller.dt_s
    events = _Events(args.events, args.event, args.max_rows)
    try:
        context = RunContext(dt_s=dt_s, events=events)
    except ValueError as exc:  # a controller plugin whose period breaks runtime.control_period's rule
        raise UsageError(f"--controller {args.controller}: {exc}") from None
    if plugin.uses_events(args):
        events()  # errors in --events / --event before any recording starts
    max_steps = int(round(args.seconds / dt_s)) if args.seconds is not None else None
    log = None
    if rrd_path is not None:
        from runtime.rerun_log import RerunLog, RerunOptions

        try:
            log = RerunLog(RerunOptions(rrd_path=rrd_path, unique_name=args.rrd is None, spawn=args.spawn,
                                        connect_url=args.connect), dt_s=dt_s)
        except Exception as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise UsageError(f"--rrd/--spawn/--connect: cannot start the Rerun recording: {first}") from None
    supervisor = Supervisor(SupervisorConfig(collision_override=args.collision_override, envelope=envelope),
                            dt_s=dt_s, cruise=cruise)
    if gap_switch:
        supervisor.on_gap = controller.select
    budget_s = args.controller_budget_ms / 1e3 if args.controller_budget_ms is not None else None
    loop = Loop(controller, supervisor, realtime=realtime, dt_s=dt_s, log=log, controller_budget_s=budget_s)
    interrupted: str | None = None
    extra: dict[str, Any] = {}
    try:
        extra = _drive(plugin, args, context, loop, max_steps, progress=not args.no_progress)
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP (runtime.common.os_signals): end like a finished run
        interrupted = signal_name(exc)
    except (UsageError, SourceOpenError):
        if log is not None:  # the run did not happen: leave no recording (an older file stays as it was)
            log.discard()
        raise
    except BaseException:
        if log is not None:  # keep what was recorded up to the failure, finished
            with contextlib.suppress(Exception):
                log.close()
        raise
    finally:
        finishing()  # from here a stop signal (the first, or one of a burst) waits for the results
        loop.close()  # a controller call still in flight was interrupted by the loop; its worker ends
    saved: Path | None = None
    rrd_error: str | None = None
    if log is not None:
        from runtime.rerun_log import RecordingError

        try:
            saved = log.close()
        except RecordingError as exc:
            rrd_error = describe_error(exc)
    summary = loop.summary(
        source=args.source,
        events=events.description,
        event=args.event if plugin.uses_events(args) else None,
        collision_override=args.collision_override,
        envelope=envelope_summary(envelope, dt_s) | {"steps": supervisor.envelope_steps},
        cruise=supervisor.cruise_summary(),
        rrd=str(saved) if saved else None,
        interrupted=interrupted is not None,
        model=controller.describe(),
        **extra,
    )
    if interrupted is not None:
        summary["interrupted_by"] = interrupted
    if rrd_error is not None:
        summary["rrd_error"] = rrd_error
    return summary


def _drive(plugin: SourcePlugin, args: argparse.Namespace, context: RunContext, loop, max_steps: int | None,
           progress: bool) -> dict[str, Any]:
    """Every run of the plugin through the loop; returns the sources' and peers' counters."""
    extra: dict[str, Any] = {}
    bar = None
    if progress and plugin.uses_events(args) and len(context.events()) > 1:
        from tqdm import tqdm

        total = sum(e.steps - 1 for e in context.events())
        bar = tqdm(total=total if max_steps is None else min(total, max_steps), unit="step", desc=plugin.name,
                   file=sys.stderr, mininterval=0.5)
    try:
        for r in plugin.runs(args.source, args, context):
            left = None if max_steps is None else max_steps - loop.steps
            if left is not None and left <= 0:
                _close(r)
                break
            try:
                with r.source:
                    done = loop.run(r.source, max_steps=left, peers=list(r.peers.values()), stop=r.stop)
            finally:
                _close(r, extra, plugin.name)
            if bar is not None:
                bar.update(done)
    except SourceOpenError as exc:
        raise UsageError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    return extra


def _close(r: Run, extra: dict[str, Any] | None = None, name: str = "") -> None:
    """Close the run's source and peers; keep their counters (the last run's) for the summary."""
    if extra is not None:
        if (s := r.source.summary()) is not None:
            extra[name] = s
        for key, peer in r.peers.items():
            extra[key] = peer.summary()
    r.source.close()
    for peer in r.peers.values():
        peer.close()


def main(argv: list[str] | None = None) -> int:
    parser, own = build_parser()
    args = parser.parse_args(argv)
    # SIGTERM and SIGHUP end the run like Ctrl-C (inside run(): summary and recording finished)
    return run_command(PROG, lambda: _main(args, own), errors=(SourceOpenError,))


def _main(args: argparse.Namespace, own: dict[str, list[argparse.Action]]) -> int:
    summary = run(args, own)
    print_summary(summary)
    errors = []
    if summary.get("rrd"):
        print(f"Rerun recording: {summary['rrd']} (open with `rerun {summary['rrd']}`)")
    elif summary.get("rrd_error"):
        errors.append(f"--rrd: {summary['rrd_error']}")
    if args.json:
        try:  # also after a failed recording: the run's figures hold, its "rrd" is null
            write_json_atomic(Path(args.json), summary, indent=2, sort_keys=True)
        except OSError as exc:
            errors.append(f"--json: {describe_error(exc)}")
    if errors:  # one line, whatever failed (a full disk fails both)
        return fail(PROG, "; ".join(errors))
    if args.json:
        print(f"cf-runtime: summary -> {args.json}", file=sys.stderr)
    return exit_status(summary["interrupted_by"]) if summary.get("interrupted") else 0


if __name__ == "__main__":
    sys.exit(main())
