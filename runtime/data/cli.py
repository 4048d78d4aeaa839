"""`cf-data`: get, inspect, extract, split and convert car-following event data.

    cf-data download [--dest DIR]           fetch the NGSIM event files, verify sha256
    cf-data info [--events FILE ...]        events, steps, durations, duplicates, split sizes
    cf-data extract RAW --out FILE          events from a raw NGSIM trajectory table
    cf-data split [--events ...] --out FILE a seeded 60/15/25 train/validation/test split file
    cf-data convert FILE... --out FILE      events as the tidy CSV/Parquet table

Errors print one line on stderr and exit with status 2; outputs are checked before the work
(``runtime.common.output_paths``), and SIGTERM and SIGHUP stop it like Ctrl-C (``runtime.common.command_main``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from runtime.common.command_main import UsageError, run_command
from runtime.common.output_paths import check_outputs
from runtime.constants import DT_S
from runtime.data.budget import add_max_rows_argument
from runtime.data.events import SUFFIXES, EventDataError, EventSet, load_events, write_tidy
from runtime.data.ngsim import DATA_DIR_ENV, default_data_dir, default_event_files, require_event_files
from runtime.data.split import PARTS, TRAIN_FRACTION, VALIDATION_FRACTION

PROG = "cf-data"
TIDY_SUFFIXES = (".csv", ".parquet")
MAX_TIMEOUT_S = 3600.0
"""Longest --timeout-s: an hour per connect/read already means "wait"; far longer overflows the socket's clock."""
URL_SCHEMES = ("http", "https", "file")
"""Schemes a --base-url mirror may use (file: a local folder holding the files)."""



def _events_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--events",
        nargs="+",
        type=Path,
        metavar="FILE",
        help=f"event files ({', '.join(SUFFIXES)}); events found in an earlier file are dropped from later "
        f"ones. Default: the NGSIM files in the data folder (${DATA_DIR_ENV}, else ./data/ngsim)",
    )
    add_max_rows_argument(p)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Get, inspect, extract, split and convert car-following event data "
        "(NGSIM I-80, Zhu et al. 2020).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "download",
        help="fetch testSet.mat and val_NGSIM.npy, verify sha256",
        description="Download the public NGSIM event files, verify their sha256 and write them atomically "
        "(temporary file, then rename). Files already present with the right sha256 are skipped; a present "
        "file with a wrong sha256 is fetched again. Offline? Copy the files into the data folder instead.",
    )
    p.add_argument(
        "--dest",
        type=Path,
        metavar="DIR",
        help=f"folder to write into (default: ${DATA_DIR_ENV}, else ./data/ngsim)",
    )
    p.add_argument(
        "--base-url",
        metavar="URL",
        help="fetch every file as URL/<name> from a mirror instead of its public URL (http, https or file; "
        "the sha256 is still checked)",
    )
    p.add_argument("--timeout-s", type=float, default=30.0, metavar="S",
                   help=f"network timeout per connect/read in s, > 0 and at most {MAX_TIMEOUT_S:g} (default 30)")

    p = sub.add_parser(
        "info",
        help="events, steps, durations, per-file counts, duplicates, split sizes",
        description="Load event files and print what they hold: distinct events, steps, duration range, "
        "events per file, duplicates removed across files and the train/test split sizes.",
    )
    _events_arg(p)
    p.add_argument(
        "--split",
        type=Path,
        metavar="FILE",
        help="split file to report (default: the shipped NGSIM split if it covers the events, else a new "
        "seeded split over them)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the split made when none covers the events (default 0)")

    p = sub.add_parser(
        "extract",
        help="car-following events from a raw NGSIM trajectory table",
        description="Extract car-following events from a raw NGSIM trajectory table (CSV with a header row, or "
        "the header-less whitespace trajectories-*.txt; feet and ft/s are converted to SI) with the paper's "
        "filter: the same leader-follower pair in the same lane throughout, consecutive frames, duration > "
        "--min-duration-s. Writes the tidy table. Do not commit events extracted from NGSIM.",
    )
    p.add_argument("raw", type=Path, metavar="RAW", help="raw NGSIM trajectory table (.csv or .txt)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="output table (.csv or .parquet)")
    p.add_argument(
        "--min-duration-s",
        type=float,
        default=15.0,
        metavar="S",
        help="keep events longer than this, counting 0.1 s per frame (default 15, the paper's filter)",
    )
    p.add_argument(
        "--spacing",
        choices=("headway", "gap"),
        default="gap",
        help="gap (default): bumper to bumper, NGSIM Space_Headway minus the leader's v_Length; "
        "headway: Space_Headway as it is, front to front",
    )
    p.add_argument(
        "--min-speed-mps",
        type=float,
        default=0.0,
        metavar="MPS",
        help="end an event where the follower is slower than this (default 0: off; 5 reproduces the "
        "published events, whose follower speeds never go below 5 m/s)",
    )
    p.add_argument(
        "--location",
        metavar="NAME",
        help="keep only rows whose Location column is NAME (the combined NGSIM file; e.g. i-80)",
    )

    p = sub.add_parser(
        "split",
        help="write a seeded 60/15/25 train/validation/test split file",
        description="Make the deterministic, seeded train/validation/test split over the distinct events and save it as "
        "a JSON file of event content hashes (pass it to other commands with --split).",
    )
    _events_arg(p)
    p.add_argument("--seed", type=int, default=0, help="shuffle seed (default 0)")
    p.add_argument("--train-fraction", type=float, default=TRAIN_FRACTION, metavar="F",
                   help=f"share of events for training (default {TRAIN_FRACTION})")
    p.add_argument("--validation-fraction", type=float, default=VALIDATION_FRACTION, metavar="F",
                   help=f"share of events for model selection (default {VALIDATION_FRACTION}); the rest is test")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="split file to write (.json)")

    p = sub.add_parser(
        "convert",
        help="write events as the tidy CSV/Parquet table",
        description="Load event files (.mat, .npy, .csv, .parquet), drop duplicates, and write the tidy long "
        "table (event_id, step, spacing_m, follower_speed_mps, relative_speed_mps, leader_speed_mps). "
        "Converted copies of the NGSIM files must not be committed: the project downloads them instead.",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILE", help="event files to convert")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="output table (.csv or .parquet)")
    add_max_rows_argument(p)
    return parser


def _load(paths: Sequence[Path] | None, max_rows: int | None = None) -> EventSet:
    return load_events(list(paths) if paths else require_event_files(), max_rows)


def _check_tidy_out(path: Path, inputs) -> None:
    check_outputs({"--out": path}, inputs=inputs)
    if path.suffix.lower() not in TIDY_SUFFIXES:
        raise UsageError(f"--out {path}: the tidy table is written as .csv or .parquet")
    if path.suffix.lower() == ".parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise UsageError(f"--out {path}: writing Parquet needs pyarrow (pip install pyarrow), or use .csv") \
                from None


def _check_download_args(args: argparse.Namespace, dest: Path) -> None:
    """Every download option checked before anything is fetched: one line naming the option."""
    import math
    import urllib.parse

    if not (math.isfinite(args.timeout_s) and 0 < args.timeout_s <= MAX_TIMEOUT_S):
        raise UsageError(f"--timeout-s {args.timeout_s}: must be a number of seconds > 0 and <= {MAX_TIMEOUT_S:g}")
    if args.base_url is not None:
        try:
            parts = urllib.parse.urlsplit(args.base_url)
            parts.port  # noqa: B018 - parsing the port raises on a bad one
        except ValueError as exc:  # e.g. an unclosed IPv6 bracket
            raise UsageError(f"--base-url {args.base_url!r}: not a URL ({exc})") from None
        if parts.scheme not in URL_SCHEMES or (parts.scheme != "file" and not parts.hostname):
            raise UsageError(f"--base-url {args.base_url!r}: expected {', '.join(s + '://' for s in URL_SCHEMES)} "
                             f"followed by a host (file:// by a folder), e.g. http://127.0.0.1:8000/")
    check_outputs(folders={"--dest": dest})


def cmd_download(args: argparse.Namespace) -> int:
    from runtime.data.download import download_files

    dest = args.dest if args.dest is not None else default_data_dir()
    _check_download_args(args, dest)
    results = download_files(dest, base_url=args.base_url, timeout_s=args.timeout_s, progress=sys.stderr.isatty())
    fetched = sum(r.status == "downloaded" for r in results)
    print(f"{len(results)} file(s) verified in {dest} ({fetched} downloaded, {len(results) - fetched} already there)")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from runtime.data.split import split_for

    events = _load(args.events, args.max_rows)
    lengths = [e.steps for e in events]
    print("files:")
    for path, n in events.per_file.items():
        print(f"  {path}: {n} events")
    print(f"duplicates removed: {events.duplicates_removed}")
    print(f"events: {len(events)} distinct")
    print(f"steps: {events.total_steps} (dt {DT_S:g} s)")
    print(
        f"duration: {min(lengths) * DT_S:.1f} .. {max(lengths) * DT_S:.1f} s "
        f"({min(lengths)} .. {max(lengths)} steps; mean {sum(lengths) / len(lengths) * DT_S:.1f} s)"
    )
    split = split_for(events, args.split, seed=args.seed)
    sizes = " / ".join(f"{len(split.part(events, name))} {name}" for name in PARTS)
    print(f"split: {sizes} (seed {split.seed}, sha256 {split.sha256[:12]})")
    return 0


def cmd_extract(args: argparse.Namespace) -> int:
    from runtime.data.extract import extract_file

    _check_tidy_out(args.out, {"RAW": args.raw})
    if args.min_duration_s < 0:
        raise UsageError(f"--min-duration-s {args.min_duration_s}: must be >= 0")
    result = extract_file(
        args.raw,
        min_duration_s=args.min_duration_s,
        spacing=args.spacing,
        min_speed_mps=args.min_speed_mps,
        location=args.location,
        progress=sys.stderr.isatty(),
        log=print,
    )
    if not result.events:
        raise UsageError(f"{args.raw}: no car-following events longer than {args.min_duration_s:g} s; nothing written")
    write_tidy([e.matrix for e in result.events], args.out)
    steps = sum(e.steps for e in result.events)
    print(f"wrote {len(result.events)} events ({steps} steps, spacing={args.spacing}) to {args.out}")
    return 0


def cmd_split(args: argparse.Namespace) -> int:
    from runtime.data.split import make_split

    if not 0 < args.train_fraction < 1:
        raise UsageError(f"--train-fraction {args.train_fraction}: must be between 0 and 1")
    if not 0 <= args.validation_fraction < 1 - args.train_fraction:
        raise UsageError(f"--validation-fraction {args.validation_fraction}: must be >= 0 and leave test events "
                         f"beside --train-fraction {args.train_fraction}")
    check_outputs({"--out": args.out}, inputs={"--events": args.events or default_event_files()})
    events = _load(args.events, args.max_rows)
    split = make_split(events.hashes, seed=args.seed, train_fraction=args.train_fraction,
                       validation_fraction=args.validation_fraction)
    split.save(args.out)
    sizes = " / ".join(f"{len(getattr(split, name))} {name}" for name in PARTS)
    print(f"wrote {args.out}: {sizes} (seed {split.seed}, sha256 {split.sha256[:12]})")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    _check_tidy_out(args.out, {"FILE": args.files})
    events = load_events(args.files, args.max_rows)
    write_tidy(list(events), args.out)
    print(
        f"wrote {len(events)} events ({events.total_steps} steps, {events.duplicates_removed} duplicates removed) "
        f"to {args.out}"
    )
    return 0


COMMANDS = {
    "download": cmd_download,
    "info": cmd_info,
    "extract": cmd_extract,
    "split": cmd_split,
    "convert": cmd_convert,
}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2): returned, so tests can call main()
        return int(exc.code or 0)
    from runtime.data.download import DownloadError

    # OSError (missing data, a full disk) and OutputPathError: one line too
    return run_command(f"{PROG} {args.command}", lambda: COMMANDS[args.command](args),
                       errors=(EventDataError, DownloadError))


if __name__ == "__main__":
    sys.exit(main())
