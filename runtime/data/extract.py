"""Car-following events from the public raw NGSIM trajectory table.

Input: the NGSIM vehicle-trajectory table, one row per vehicle per 0.1 s frame, with the
columns of ``RAW_COLUMNS`` (feet, ft/s). Both published layouts are read: the comma-
separated file with a header row (data.transportation.gov; extra columns such as
``Location`` are allowed) and the whitespace-separated ``trajectories-*.txt`` files
without a header, whose columns are ``RAW_COLUMNS`` in that order.

The filter is the paper's (section DATA PREPARATION, after Wang et al. 2018): a
car-following event is a run of rows of one follower in which

- the follower has a preceding vehicle (``Preceding`` != 0) and it is the same vehicle
  throughout: a leader change ends the event;
- leader and follower are in the same lane throughout (the leader's own row at the same
  frame says so): a lane change of either ends the event;
- the frames are consecutive: a gap in the follower's frames, or a frame where the
  leader has no row, ends the event (it would break the 0.1 s step of the kinematics);
- optionally (``min_speed_mps``, default 0: off) the follower drives at least that
  fast; a slower frame ends the event. The paper does not list this criterion, but the
  published events look cut at 5 m/s: no follower speed in them is below 5.0 m/s and
  130 of the 557 events touch it. ``min_speed_mps=5`` reproduces that.
- it lasts more than ``min_duration_s`` = 15 s, counting each frame as 0.1 s
  (151 frames = 15.1 s is kept, 150 frames = 15.0 s is not). The shortest published
  event has 151 steps, which this definition keeps.

Event columns (SI, see ``runtime.data.events.COLUMNS``):

- spacing_m: the bumper-to-bumper gap, ``Space_Headway - v_Length`` of the leader, in
  metres (``spacing="gap"``, the default). NGSIM's ``Space_Headway`` runs front-centre
  to front-centre, so it includes the leader's length; ``spacing="headway"`` keeps it
  as it is. Both change by the relative speed integrated over time (the leader's length
  is constant), so both satisfy the paper's kinematic update S(t+1) = S(t) + mean(dV) dt;
  the gap is chosen because (1) the paper calls S "the following gap" in its TTC, (2) the
  project's simulator counts a collision at S <= 0, which only the gap makes right, and
  (3) the published events cannot be front-to-front: 1.6 % of their steps (in 12.9 % of
  the events) have a spacing below 4.5 m, shorter than a car, at speeds >= 5 m/s.
- follower_speed_mps: the follower's ``v_Vel``.
- leader_speed_mps: ``v_Vel`` of the leader's own row at the same frame (not a value
  derived from the follower's row).
- relative_speed_mps: leader minus follower speed (positive: the gap opens).

Vehicle and frame numbers restart in every 15-minute period, and the combined file holds
several periods and locations. Rows are therefore grouped by period, recognised from
``Global_Time - 100 ms * Frame_ID`` (constant within a period), so vehicle 12 of 16:00
is never matched with vehicle 12 of 17:00. A (period, vehicle, frame) row that appears
twice is kept once (the combined file has such duplicates).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.constants import DT_S
from runtime.data.events import EventDataError

FT_TO_M = 0.3048
"""International foot, exactly."""
MIN_DURATION_S = 15.0
"""Paper, DATA PREPARATION: "Duration of the event > 15s"."""
FRAME_MS = 100
"""NGSIM frames are 0.1 s apart; Global_Time is in milliseconds."""
PERIOD_BIN_MS = 60_000
"""Global_Time - FRAME_MS * Frame_ID is binned to the minute: jitter of a few frames
stays in one period, and NGSIM periods start at least 15 minutes apart."""

RAW_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
)
"""The NGSIM trajectory columns, in the order of the header-less ``trajectories-*.txt``."""
NEEDED: tuple[str, ...] = (
    "Vehicle_ID",
    "Frame_ID",
    "Lane_ID",
    "Preceding",
    "v_Vel",
    "v_Length",
    "Space_Headway",
)
SPACING_MODES = ("headway", "gap")
CHUNK_ROWS = 100_000


@dataclass(frozen=True)
class RawEvent:
    """One extracted event and where in the raw table it came from."""

    follower_id: int
    leader_id: int
    lane_id: int
    first_frame: int
    period: int
    """Index of the 15-minute period in the file (0 when the file holds one)."""
    matrix: np.ndarray
    """(T, 4) float64 in the columns of ``runtime.data.events.COLUMNS``."""

    @property
    def steps(self) -> int:
        return int(self.matrix.shape[0])

    @property
    def duration_s(self) -> float:
        return self.steps * DT_S


@dataclass
class ExtractResult:
    events: list[RawEvent]
    rows: int
    """Rows read (after the location filter)."""
    duplicate_rows: int
    periods: int
    candidates: int
    """Runs of same-pair, same-lane, consecutive frames, before the duration filter."""


def _norm(name: str) -> str:
    return name.strip().strip('"').lower()


def read_raw_table(
    path: str | Path,
    location: str | None = None,
    progress: bool = False,
) -> dict[str, np.ndarray]:
    """The columns of ``NEEDED`` plus ``Global_Time`` (float64 arrays, NGSIM units).

    Streams the file line by line (the combined NGSIM file is about 1.5 GB), keeping
    only the columns the filter needs. ``location`` keeps only rows whose ``Location``
    column equals it (case-insensitive), e.g. ``i-80``.
    """
    from tqdm import tqdm

    path = Path(path)
    if not path.is_file():
        raise EventDataError(f"{path}: no such file")
    size = path.stat().st_size
    with open(path, encoding="utf-8", errors="replace", newline="") as f, tqdm(
        total=size, unit="B", unit_scale=True, desc=f"reading {path.name}", disable=not progress, leave=False
    ) as bar:
        first = f.readline()
        bar.update(len(first))
        if not first.strip():
            raise EventDataError(f"{path}: empty file")
        sep = "," if "," in first else None  # None: any run of whitespace (the .txt files)
        head = [_norm(x) for x in first.split(sep)]
        has_header = any(h and not _is_number(h) for h in head)
        if has_header:
            names = head
        else:
            if len(head) < len(RAW_COLUMNS):
                raise EventDataError(
                    f"{path}: {len(head)} columns and no header row; a header-less NGSIM file has "
                    f"{len(RAW_COLUMNS)}: {', '.join(RAW_COLUMNS)}"
                )
            names = [_norm(c) for c in RAW_COLUMNS]
        missing = [c for c in (*NEEDED, "Global_Time") if _norm(c) not in names]
        if missing:
            raise EventDataError(f"{path}: missing column(s) {', '.join(missing)}")
        wanted = (*NEEDED, "Global_Time")
        idx = [names.index(_norm(c)) for c in wanted]
        loc_idx = None
        if location is not None:
            if "location" not in names:
                raise EventDataError(f"{path}: --location given but the file has no Location column")
            loc_idx = names.index("location")
            location = location.strip().lower()
        width = max(idx + ([loc_idx] if loc_idx is not None else [])) + 1
        # Rows go into float64 chunks: a list of Python floats costs ~8x the memory, too
        # much for the 11.8-million-row combined file.
        chunks: list[np.ndarray] = []
        values: list[list[float]] = []
        lines = [] if has_header else [first]
        line_no = 1 if has_header else 0

        def rows():
            yield from lines
            for line in f:
                bar.update(len(line))
                yield line

        for line in rows():
            line_no += 1
            fields = line.split(sep)
            if not fields or (len(fields) == 1 and not fields[0].strip()):
                continue  # blank line
            if len(fields) < width:
                raise EventDataError(f"{path}: line {line_no}: {len(fields)} fields, expected at least {width}")
            if loc_idx is not None and fields[loc_idx].strip().strip('"').lower() != location:
                continue
            try:
                values.append([float(fields[i]) for i in idx])
            except ValueError:
                raise EventDataError(f"{path}: line {line_no}: a non-numeric value in {', '.join(wanted)}") from None
            if len(values) == CHUNK_ROWS:
                chunks.append(np.array(values, dtype=np.float64))
                values = []
    chunks.append(np.array(values, dtype=np.float64).reshape(-1, len(wanted)))
    arr = np.concatenate(chunks)
    return {c: arr[:, j] for j, c in enumerate(wanted)}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def extract_events(
    table: dict[str, np.ndarray],
    min_duration_s: float = MIN_DURATION_S,
    spacing: str = "gap",
    min_speed_mps: float = 0.0,
) -> ExtractResult:
    """Apply the car-following filter to a raw table (see the module docstring)."""
    if spacing not in SPACING_MODES:
        raise ValueError(f"spacing must be one of {SPACING_MODES}, got {spacing!r}")
    vid = table["Vehicle_ID"].astype(np.int64)
    frame = table["Frame_ID"].astype(np.int64)
    n_rows = len(vid)
    if n_rows == 0:
        return ExtractResult([], 0, 0, 0, 0)
    t0 = table["Global_Time"] - FRAME_MS * table["Frame_ID"]
    _, period = np.unique(np.round(t0 / PERIOD_BIN_MS).astype(np.int64), return_inverse=True)
    period = period.astype(np.int64).ravel()
    n_periods = int(period.max()) + 1

    # One int64 key per (period, vehicle, frame): sorting and searchsorted on it replace
    # a join, so the leader's row at the same frame is found in O(n log n).
    limit = 1 << 24
    if vid.min() < 0 or frame.min() < 0 or vid.max() >= limit or frame.max() >= limit:
        raise EventDataError(f"Vehicle_ID and Frame_ID must be in 0 .. {limit - 1}")
    key = (period << 48) | (vid << 24) | frame
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    first_of_key = np.ones(n_rows, dtype=bool)
    first_of_key[1:] = key_sorted[1:] != key_sorted[:-1]
    duplicates = int(n_rows - first_of_key.sum())
    order, key_sorted = order[first_of_key], key_sorted[first_of_key]

    vid, frame, period = vid[order], frame[order], period[order]
    lane = table["Lane_ID"][order].astype(np.int64)
    lead = table["Preceding"][order].astype(np.int64)
    speed_mps = table["v_Vel"][order] * FT_TO_M
    length_m = table["v_Length"][order] * FT_TO_M
    spacing_m = table["Space_Headway"][order] * FT_TO_M

    # The leader's own row at the same frame, if it has one.
    has_lead = (lead > 0) & (lead < limit)
    lead_key = (period << 48) | (np.where(has_lead, lead, 0) << 24) | frame
    pos = np.minimum(np.searchsorted(key_sorted, lead_key), len(key_sorted) - 1)
    found = has_lead & (key_sorted[pos] == lead_key)
    leader_speed_mps = speed_mps[pos]
    if spacing == "gap":
        spacing_m = spacing_m - length_m[pos]
    # Negative speeds (never in NGSIM, possible in a user's table) would fail event validation.
    valid = found & (lane[pos] == lane) & (spacing_m > 0) & (speed_mps >= max(min_speed_mps, 0.0))
    valid &= leader_speed_mps >= 0

    # A row continues the previous row's run when it is valid and only the frame moved on by one.
    cont = np.zeros(n_rows - duplicates, dtype=bool)
    cont[1:] = (
        valid[1:]
        & valid[:-1]
        & (period[1:] == period[:-1])
        & (vid[1:] == vid[:-1])
        & (frame[1:] == frame[:-1] + 1)
        & (lead[1:] == lead[:-1])
        & (lane[1:] == lane[:-1])
    )
    bounds = np.append(np.flatnonzero(~cont), len(cont))
    starts, ends = bounds[:-1], bounds[1:]
    runs = valid[starts]
    starts, ends = starts[runs], ends[runs]
    events: list[RawEvent] = []
    for s, e in zip(starts.tolist(), ends.tolist()):
        # Each frame stands for DT_S; the tolerance keeps 150 frames (15.0 s) out despite rounding.
        if (e - s) * DT_S <= min_duration_s + 1e-9:
            continue
        follower = speed_mps[s:e]
        leader = leader_speed_mps[s:e]
        matrix = np.column_stack([spacing_m[s:e], follower, leader - follower, leader])
        events.append(RawEvent(int(vid[s]), int(lead[s]), int(lane[s]), int(frame[s]), int(period[s]), matrix))
    return ExtractResult(events, n_rows, duplicates, n_periods, len(starts))


def extract_file(
    path: str | Path,
    min_duration_s: float = MIN_DURATION_S,
    spacing: str = "gap",
    min_speed_mps: float = 0.0,
    location: str | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> ExtractResult:
    """Read a raw NGSIM table and extract its car-following events."""
    table = read_raw_table(path, location=location, progress=progress)
    if not len(table["Vehicle_ID"]):
        where = f" with Location {location}" if location else ""
        raise EventDataError(f"{path}: no trajectory rows{where}")
    result = extract_events(table, min_duration_s=min_duration_s, spacing=spacing, min_speed_mps=min_speed_mps)
    if log:
        log(
            f"{path}: {result.rows} rows ({result.duplicate_rows} duplicates dropped), "
            f"{result.periods} period(s), {result.candidates} same-pair same-lane runs, "
            f"{len(result.events)} longer than {min_duration_s:g} s"
        )
    return result
