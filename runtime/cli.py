"""`cf-runtime`: the deterministic 10 Hz controller over NGSIM replay or a CAN bus.

    cf-runtime --source replay                          # all NGSIM events, as fast as possible
    cf-runtime --source replay --event 3 --realtime     # one event at 10 Hz
    cf-runtime --source vcan0                           # SocketCAN; the vehicle is cf-vehicle-sim
    cf-runtime --source vcan0 --can-interface virtual --with-vehicle-sim   # one process

Every run writes a Rerun recording (default runs/<timestamp>.rrd; open it with
`rerun FILE.rrd`) and prints a summary; --json writes the summary as JSON.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from runtime.atomic import write_json_atomic

EXIT_USAGE = 2


class CliError(Exception):
    """A user error: one line naming the option or file, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    from runtime.controllers import available_controllers

    p = argparse.ArgumentParser(
        prog="cf-runtime", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("source")
    src.add_argument("--source", default="replay", metavar="replay|CHANNEL",
                     help="'replay' drives NGSIM events (or the bundled scenarios) closed loop in-process; any other "
                          "name is a CAN channel (e.g. vcan0) opened with python-can (default: replay)")
    src.add_argument("--can-interface", default="socketcan", metavar="NAME",
                     help="python-can interface for a CAN source: socketcan (Linux, default) or virtual "
                          "(a bus inside this process, for tests and the one-process demo)")
    src.add_argument("--with-vehicle-sim", action="store_true",
                     help="CAN only: run the vehicle simulator (the other end of the bus) inside this process, "
                          "stepped once per period by the loop; use with --can-interface virtual")
    src.add_argument("--events", nargs="+", metavar="FILE",
                     help="event files (.mat, .npy, .csv, .parquet) for replay and the vehicle sim "
                          "(default: the NGSIM files in data/ngsim or $CF_DATA_DIR; without them, the bundled "
                          "scenarios)")
    src.add_argument("--event", default="all", metavar="INDEX|all",
                     help="which event to drive: an index into the loaded events, or 'all' one after the other "
                          "(default: all)")
    ctl = p.add_argument_group("controller")
    ctl.add_argument("--controller", default="ddpg", choices=available_controllers(),
                     help="ddpg: the exported ONNX policy; idm: the Intelligent Driver Model (default: ddpg)")
    ctl.add_argument("--model", metavar="FILE",
                     help="ONNX model for ddpg (default: the shipped runtime/assets/ddpg_default.onnx), or a JSON "
                          "of IDM parameters for idm")
    ctl.add_argument("--collision-override", action="store_true",
                     help="enable the supervisor's stopping-distance collision override (full braking while the "
                          "follower could not stop behind the leader); off by default")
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
    out.add_argument("--rrd", metavar="FILE", help="save the Rerun recording here (default: runs/<timestamp>.rrd)")
    out.add_argument("--spawn", action="store_true", help="also start a Rerun viewer and stream the run to it")
    out.add_argument("--connect", metavar="URL",
                     help="also stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    out.add_argument("--no-rerun", action="store_true", help="do not log to Rerun at all (no recording file)")
    out.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


# -- helpers ------------------------------------------------------------------------------
def load_events(files: list[str] | None) -> tuple[list, str]:
    """(events, what they are); the bundled scenarios when no file is given and NGSIM is absent."""
    from runtime.data.events import EventDataError, load_events as load
    from runtime.data.ngsim import NGSIM_FILES, default_data_dir, default_event_files

    if files:
        try:
            return list(load(files).events), ", ".join(files)
        except EventDataError as exc:
            raise CliError(f"--events: {exc}") from None
    found = default_event_files()
    if len(found) == len(NGSIM_FILES):
        return list(load(found).events), f"NGSIM ({default_data_dir()})"
    from interfaces.scenarios import SCENARIOS, scenario_events

    print(f"cf-runtime: NGSIM event files not found in {default_data_dir()} (run `cf-data download`); "
          f"running the {len(SCENARIOS)} bundled scenarios instead: {', '.join(SCENARIOS)}", file=sys.stderr)
    return scenario_events(), "bundled scenarios"


def select_events(events: list, which: str) -> list[int]:
    if which == "all":
        return list(range(len(events)))
    try:
        i = int(which)
    except ValueError:
        raise CliError(f"--event: expected an index or 'all', got {which!r}") from None
    if not 0 <= i < len(events):
        raise CliError(f"--event: index {i} out of range; {len(events)} events loaded (0..{len(events) - 1})")
    return [i]


def make_controller(args: argparse.Namespace):
    from runtime.controllers import make_controller as make

    if args.model and not Path(args.model).is_file():
        raise CliError(f"--model: {args.model}: no such file")
    try:
        return make(args.controller, model_path=args.model)
    except (ValueError, OSError) as exc:  # PolicyLoadError is a ValueError
        raise CliError(f"--model: {exc}") from None


def print_summary(s: dict[str, Any]) -> None:
    def f(x: Any, unit: str = "") -> str:
        return "n/a" if x is None else f"{x}{unit}"

    print(f"steps {s['steps']} ({s['sim_time_s']:.1f} s simulated, {s['runs']} run(s), pacing {s['pacing']}, "
          f"wall {s['wall_s']:.2f} s, {f(s['steps_per_s'])} steps/s)")
    print(f"collisions {s['collisions']}, min TTC {f(s['min_ttc_s'], ' s')}, "
          f"interventions {s['interventions'] or 'none'}, fallback steps {s['fallback_steps']}")
    print(f"compute p50/p99/max {f(s['compute_p50_ms'])}/{f(s['compute_p99_ms'])}/{f(s['compute_max_ms'])} ms, "
          f"controller p99 {f(s['controller_p99_ms'])} ms, overruns {s['overruns']}")
    if s["pacing"] == "realtime":
        print(f"period jitter p50/p99/max {f(s['period_jitter_p50_ms'])}/{f(s['period_jitter_p99_ms'])}/"
              f"{f(s['period_jitter_max_ms'])} ms")
    print(f"command_sha256 {s['command_sha256']}")


# -- the run ---------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> dict[str, Any]:
    from interfaces.registry import is_can_channel, open_source
    from runtime.loop import Loop
    from runtime.supervisor import Supervisor, SupervisorConfig

    is_can = is_can_channel(args.source)
    if args.with_vehicle_sim and not is_can:
        raise CliError("--with-vehicle-sim: only for a CAN source (the replay source simulates the vehicle itself)")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise CliError(f"--seconds: must be a positive number, got {args.seconds}")
    if args.no_rerun and (args.rrd or args.spawn or args.connect):
        raise CliError("--no-rerun: cannot be combined with --rrd, --spawn or --connect")
    realtime = args.realtime if args.realtime is not None else is_can
    if args.rt_priority is not None:
        from runtime.ratekeeper import set_realtime_priority

        if not realtime:
            raise CliError("--rt-priority: only with real-time pacing (--realtime, or a CAN source)")
        try:
            set_realtime_priority(args.rt_priority)
        except (ValueError, OSError) as exc:
            raise CliError(f"--rt-priority: {exc}") from None
    controller = make_controller(args)
    need_events = not is_can or args.with_vehicle_sim
    events, events_what = load_events(args.events) if need_events else ([], "none (external vehicle)")
    indices = select_events(events, args.event) if need_events else []

    from runtime.loop import controller_dt_s

    dt_s = controller_dt_s(controller)
    max_steps = int(round(args.seconds / dt_s)) if args.seconds is not None else None
    log = None
    rrd_path: Path | None = None
    if not args.no_rerun:
        from runtime.rerun_log import RerunLog, RerunOptions, default_rrd_path

        rrd_path = Path(args.rrd) if args.rrd else default_rrd_path()
        try:
            log = RerunLog(RerunOptions(rrd_path=rrd_path, spawn=args.spawn, connect_url=args.connect), dt_s=dt_s)
        except Exception as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise CliError(f"--rrd/--spawn/--connect: cannot start the Rerun recording: {first}") from None
    supervisor = Supervisor(SupervisorConfig(collision_override=args.collision_override), dt_s=dt_s)
    loop = Loop(controller, supervisor, realtime=realtime, dt_s=dt_s, log=log)
    interrupted = False
    progress = None
    extra: dict[str, Any] = {}
    try:
        if not is_can:
            total = sum(events[i].steps - 1 for i in indices)
            if max_steps is not None:
                total = min(total, max_steps)
            if not args.no_progress and len(indices) > 1:
                from tqdm import tqdm

                progress = tqdm(total=total, unit="step", desc="replay", file=sys.stderr, mininterval=0.5)
            for i in indices:
                left = None if max_steps is None else max_steps - loop.steps
                if left is not None and left <= 0:
                    break
                with open_source("replay", event=events[i]) as source:
                    done = loop.run(source, max_steps=left)
                if progress is not None:
                    progress.update(done)
        else:
            extra = run_can(args, loop, events, indices, max_steps, open_source)
    except KeyboardInterrupt:
        interrupted = True
    except CliError:
        if log is not None:  # nothing ran: leave no empty recording behind
            log.close()
            log = None
            if rrd_path is not None:
                rrd_path.unlink(missing_ok=True)
        raise
    finally:
        if progress is not None:
            progress.close()
        if log is not None:
            log.close()
    describe = getattr(controller, "describe", None)
    return loop.summary(
        source=args.source,
        can_interface=args.can_interface if is_can else None,
        events=events_what,
        event=args.event if need_events else None,
        collision_override=args.collision_override,
        rrd=str(rrd_path) if rrd_path else None,
        interrupted=interrupted,
        model=describe() if callable(describe) else None,
        **extra,
    )


def run_can(args: argparse.Namespace, loop, events: list, indices: list[int], max_steps: int | None,
            open_source) -> dict[str, Any]:
    """One run over a CAN channel, with the vehicle simulator in-process if asked; returns
    the receiver's (and the vehicle sim's) counters for the summary."""
    try:
        source = open_source(args.source, interface=args.can_interface, period_s=loop.dt_s)
    except Exception as exc:  # python-can raises OSError / CanError subclasses per backend
        raise CliError(f"--source {args.source}: {exc}") from None
    peers = []
    extra: dict[str, Any] = {}
    try:
        if args.with_vehicle_sim:
            from interfaces.vehicle_sim import VehicleSim

            event_index = indices[0] if len(indices) == 1 else None
            try:
                peers.append(VehicleSim(args.source, args.can_interface, events, event_index, period_s=loop.dt_s))
            except Exception as exc:
                raise CliError(f"--with-vehicle-sim: cannot start the vehicle simulator on {args.source}: "
                               f"{exc}") from None
        with source:
            stop = (lambda: all(p.finished for p in peers)) if peers else None
            try:
                loop.run(source, max_steps=max_steps, peers=peers, stop=stop)
            finally:
                summary = getattr(source, "summary", None)
                if callable(summary):
                    extra["can"] = summary()
                if peers:
                    extra["vehicle_sim"] = peers[0].summary()
    finally:
        for p in peers:
            p.close()
    return extra


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        summary = run(args)
    except CliError as exc:
        print(f"cf-runtime: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print_summary(summary)
    if summary.get("rrd"):
        print(f"Rerun recording: {summary['rrd']} (open with `rerun {summary['rrd']}`)")
    if args.json:
        write_json_atomic(Path(args.json), summary, indent=2, sort_keys=True)
        print(f"cf-runtime: summary -> {args.json}", file=sys.stderr)
    return 130 if summary.get("interrupted") else 0


if __name__ == "__main__":
    sys.exit(main())
