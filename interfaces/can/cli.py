"""``cf-vehicle-sim``: the vehicle and its radar on a CAN bus, paced at 10 Hz.

    cf-vehicle-sim --channel vcan0 --event 3                                   # kernel vcan (Linux)
    cf-vehicle-sim --can-interface remote --channel ws://127.0.0.1:PORT/ --event 3   # no vcan: bus server

The events come from ``runtime.data.selection`` (``--events`` files, else the NGSIM files,
else the bundled scenarios, with a note), like every other command's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from interfaces.can.endpoint import BusUnavailableError
from interfaces.can.secoc import KeyFileError, secoc_from_key_file
from interfaces.can.vehicle_sim import COMMAND_TIMEOUT_S, TIMEOUT_DECEL_MPS2, VehicleSim
from interfaces.can.vehicle_sim_run import run_realtime
from runtime import constants as C
from runtime.common.atomic import write_json_atomic
from runtime.common.command_main import run_command
from runtime.common.output_paths import check_outputs
from runtime.data.events import EventDataError
from runtime.data.selection import choose_events, select_events
from runtime.safety.cruise import check_set_speed
from runtime.safety.driver import DriverScript

PROG = "cf-vehicle-sim"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Play the vehicle and its radar on a CAN bus at 10 Hz: replay an event's leader, move the "
                    "follower by the CF_ACCEL_CMD frames received, send a CF_SENSOR frame every period "
                    "(frames in interfaces/can/car_following.dbc). Run cf-runtime --source <channel> against it.",
    )
    p.add_argument("--channel", default="vcan0",
                   help="CAN channel to use (default vcan0; with --can-interface remote the server's URL, "
                        "ws://127.0.0.1:PORT/)")
    p.add_argument("--can-interface", default="socketcan", metavar="NAME",
                   help="python-can interface (default socketcan; 'remote' for the bus of cf-bus-server, two "
                        "processes without a kernel vcan; 'virtual' only reaches buses in this process)")
    p.add_argument("--events", nargs="+", metavar="FILE", default=None,
                   help="event files (.mat/.npy/.csv/.parquet); default: the downloaded NGSIM data, else the "
                        "bundled scenarios")
    p.add_argument("--event", default="0", metavar="N|all",
                   help="index of the event in the data (default 0), or 'all' to drive every event in turn")
    p.add_argument("--seconds", type=float, default=None,
                   help="stop after this many seconds of running (default: until the event ends or Ctrl-C)")
    p.add_argument("--command-timeout", type=float, default=COMMAND_TIMEOUT_S, metavar="S",
                   help=f"brake at {TIMEOUT_DECEL_MPS2} m/s^2 after S seconds without a valid command "
                        f"(default {COMMAND_TIMEOUT_S})")
    p.add_argument("--no-wait", action="store_true",
                   help="start the event at once instead of waiting for the first command (0 m/s^2 until then)")
    p.add_argument("--can-key", type=Path, default=None, metavar="FILE",
                   help="authenticate the CAN frames (AUTOSAR SecOC, CAN FD) with the key in FILE (32 hex digits, "
                        "readable by its owner only; python -m interfaces.can.secoc FILE makes one); cf-runtime needs "
                        "the same key (--can-key FILE). Unauthenticated commands are then ignored")
    p.add_argument("--driver-script", type=Path, default=None, metavar="FILE.json",
                   help="a scripted driver (runtime.safety.driver.DriverScript, the format of cf-runtime --driver-script): "
                        "its controls go out as CF_DRIVER frames every period and its pedals act on the car; its "
                        "times are seconds of the drive (from the event's first row, as in replay; while the "
                        "vehicle waits for the first command nothing is pressed); cf-runtime consumes them with "
                        "--set-speed, and --gap-button lets the gap setting switch models (plain frames: not sent "
                        "with --can-key)")
    p.add_argument("--wheel-set-speed", type=float, default=30.0, metavar="MPS",
                   help="with --driver-script: the set speed on the driver's wheel until the script chooses "
                        "another (default 30 m/s; every CF_DRIVER frame carries it)")
    p.add_argument("--json", type=Path, default=None, help="write the run summary to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


class _UsageError(Exception):
    """One line for stderr, exit status 2."""


def _open(args: argparse.Namespace) -> VehicleSim:
    if args.seconds is not None and not args.seconds > 0:
        raise _UsageError("--seconds must be positive")
    if not args.command_timeout > 0:
        raise _UsageError("--command-timeout must be positive")
    try:
        choice = choose_events(args.events)
    except (FileNotFoundError, EventDataError) as exc:
        raise _UsageError(f"--events: {exc}") from None
    try:
        picked = None if args.event == "all" else select_events(choice.events, args.event)[0]
    except ValueError as exc:
        raise _UsageError(f"--event: {exc}") from None
    try:
        secoc = secoc_from_key_file(args.can_key)
    except KeyFileError as exc:
        raise _UsageError(f"--can-key: {exc}") from None
    driver = None
    if args.driver_script is not None:
        if secoc is not None:
            raise _UsageError("--driver-script: CF_DRIVER frames are plain; they are not sent beside --can-key")
        try:
            driver = DriverScript.load(args.driver_script, C.DT_S)
        except ValueError as exc:
            raise _UsageError(f"--driver-script: {exc}") from None
        try:
            check_set_speed(args.wheel_set_speed, "--wheel-set-speed")
        except ValueError as exc:
            raise _UsageError(str(exc)) from None
    if choice.note:
        print(f"{PROG}: {choice.note}", file=sys.stderr)
    try:
        return VehicleSim(args.channel, args.can_interface, choice.events, picked,
                          wait_for_command=not args.no_wait, command_timeout_s=args.command_timeout, secoc=secoc,
                          driver=driver, wheel_set_speed_mps=args.wheel_set_speed)
    except BusUnavailableError as exc:
        raise _UsageError(str(exc)) from None


def print_summary(summary: dict) -> None:
    c = summary["commands"]
    min_gap = summary["min_gap_m"]
    print(f"steps {summary['steps']}, events {summary['events_started']}/{summary['events']}, rows driven "
          f"{summary['rows_driven']}, collisions {summary['collisions']}, min gap "
          f"{'-' if min_gap is None else f'{min_gap:.2f} m'}, "
          f"commands accepted {c['accepted']} (crc {c['crc']}, counter {c['repeated'] + c['late']}, "
          f"aged {c['aged']}, replayed {c['replayed']}, two senders {c['two_senders']}, auth {c['auth']}, lost "
          f"{c['frames_lost']}), timeout periods "
          f"{summary['command_timeout_periods']}, overruns {summary['overruns']}")


def main(argv: list[str] | None = None) -> int:
    """Errors (bad input, a bus that cannot be opened, a --json that cannot be written) are one
    line and status 2; SIGTERM and SIGHUP end the run like Ctrl-C, with its summary written
    (``runtime.common.command_main``)."""
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: _main(args), errors=(_UsageError,))


def _main(args: argparse.Namespace) -> int:
    check_outputs({"--json": args.json}, inputs={"--events": args.events or [], "--can-key": args.can_key,
                                                       "--driver-script": args.driver_script})
    sim = _open(args)
    with sim:
        what = (f"event {sim.event.source}#{sim.event.index} ({sim.event.steps} rows)" if len(sim.events) == 1
                else f"{len(sim.events)} events ({sum(e.steps for e in sim.events)} rows)")
        print(f"{PROG}: {what} on {args.can_interface}:{args.channel}", file=sys.stderr)
        summary = run_realtime(sim, args.seconds, progress=not args.quiet)
    summary.update(channel=args.channel, interface=args.can_interface)
    print_summary(summary)
    if args.json is not None:
        write_json_atomic(args.json, summary, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
