"""Load and validate car-following events.

An event is a float64 matrix of shape (T, 4) at dt = 0.1 s with the columns of
``COLUMNS``: spacing (m), follower speed (m/s), relative speed = leader - follower
(m/s, positive: gap opening) and leader speed (m/s). A row whose spacing and relative speed
are both NaN has no lead in sight (``no_lead_rows``); every other value must be finite.

Readers: the authors' MATLAB ``.mat`` (a cell array; the variable is found, not named),
``.npy`` object arrays, and the project's tidy long table (``.csv``, ``.parquet``) with
the columns ``event_id, step`` + ``COLUMNS``. A file is loaded whole or not at all: any
bad event raises one :class:`EventDataError` naming the file and the event index.

No reader runs code from a file: ``.npy`` object arrays go through the restricted
unpickler of ``runtime.data.npy`` (never ``np.load(allow_pickle=True)``); scipy's MATLAB
reader, numpy's CSV parser and pyarrow's Parquet reader only parse. A published NGSIM
file in the data folder is checked against its sha256 before it is read
(``runtime.data.ngsim.published_file_problem``).

Every reader counts the rows its file declares before it allocates them
(``runtime.data.budget``): the ``.npy`` header or the shapes in its pickle, the dimensions in
the ``.mat`` stream (``runtime.data.mat_scan``), the lines of a CSV, the row count in the
Parquet metadata. Over the limit (``--max-rows``, ``$CF_MAX_ROWS``) the file is refused with
one line.
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.common.atomic import atomic_path
from runtime.data.budget import RowBudget, RowLimitError
from runtime.data.ngsim import published_file_problem

COLUMNS: tuple[str, ...] = ("spacing_m", "follower_speed_mps", "relative_speed_mps", "leader_speed_mps")
TIDY_COLUMNS: tuple[str, ...] = ("event_id", "step", *COLUMNS)
SPACING, FOLLOWER_SPEED, RELATIVE_SPEED, LEADER_SPEED = range(4)

RELATIVE_SPEED_TOL_MPS = 1e-3
"""|relative - (leader - follower)| allowed; the NGSIM files agree exactly."""
SUFFIXES = (".mat", ".npy", ".csv", ".parquet")
PYARROW_SAFE_VERSION = (14, 0, 1)
"""pyarrow 0.14 to 14.0.0 unpickle a PyExtensionType column while reading (CVE-2023-47248)."""


class EventDataError(ValueError):
    """A file or event that cannot be used; the message names the file and event."""


def event_hash(matrix: np.ndarray) -> str:
    """sha256 of the event's float64 values (C order, little-endian): its identity."""
    m = np.ascontiguousarray(matrix, dtype="<f8")
    return hashlib.sha256(m.tobytes() + str(m.shape).encode()).hexdigest()


@dataclass(frozen=True)
class Event:
    """One car-following event and where it came from.

    Equality and hashing go by ``source``, ``index`` and the content ``hash`` (never by
    comparing arrays), and ``matrix`` is read-only, so the hash stays the event's identity.
    """

    matrix: np.ndarray = field(compare=False, repr=False)
    source: str
    index: int
    hash: str = ""

    def __post_init__(self) -> None:
        matrix = np.array(self.matrix, dtype=np.float64)  # own copy: the caller's array may change
        matrix.flags.writeable = False
        object.__setattr__(self, "matrix", matrix)
        if not self.hash:
            object.__setattr__(self, "hash", event_hash(matrix))

    @property
    def steps(self) -> int:
        return int(self.matrix.shape[0])

    @property
    def spacing_m(self) -> np.ndarray:
        return self.matrix[:, SPACING]

    @property
    def follower_speed_mps(self) -> np.ndarray:
        return self.matrix[:, FOLLOWER_SPEED]

    @property
    def relative_speed_mps(self) -> np.ndarray:
        return self.matrix[:, RELATIVE_SPEED]

    @property
    def leader_speed_mps(self) -> np.ndarray:
        return self.matrix[:, LEADER_SPEED]


@dataclass
class EventSet:
    """Distinct events, in load order, with what loading them found."""

    events: list[Event]
    per_file: dict[str, int] = field(default_factory=dict)
    """Events read from each file, before duplicates were removed."""
    duplicates_removed: int = 0

    def __len__(self) -> int:
        return len(self.events)

    def __getitem__(self, i: int) -> Event:
        return self.events[i]

    def __iter__(self):
        return iter(self.events)

    @property
    def hashes(self) -> list[str]:
        return [e.hash for e in self.events]

    @property
    def total_steps(self) -> int:
        return sum(e.steps for e in self.events)

    def select(self, hashes: Iterable[str]) -> EventSet:
        """The events with these hashes, in this set's order; unknown hashes are ignored."""
        wanted = set(hashes)
        return EventSet([e for e in self.events if e.hash in wanted], dict(self.per_file), self.duplicates_removed)


def no_lead_rows(matrix: np.ndarray) -> np.ndarray:
    """Rows that mark "no lead in sight" (a lane change, a leader out of range): spacing and relative
    speed both NaN (one NaN alone is a broken row). The leader speed column of such a row is the
    speed of the car that will be seen next; a closed-loop replay starts a new lead at the spacing of
    the first row with one again (``runtime.simulation``)."""
    m = np.asarray(matrix)
    return np.isnan(m[:, SPACING]) & np.isnan(m[:, RELATIVE_SPEED])


def validate_event(matrix: object, source: str, index: int) -> np.ndarray:
    """Return the event as a float64 (T, 4) array, or raise naming file and event."""
    where = f"{source}: event {index}"
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise EventDataError(f"{where}: not a numeric matrix ({exc})") from None
    if m.ndim != 2 or m.shape[1] != 4:
        raise EventDataError(f"{where}: shape {m.shape}, expected (T, 4) with columns {', '.join(COLUMNS)}")
    if m.shape[0] < 2:
        raise EventDataError(f"{where}: {m.shape[0]} step(s), need at least 2")
    no_lead = no_lead_rows(m)
    bad = ~np.isfinite(m)
    bad[no_lead, SPACING] = bad[no_lead, RELATIVE_SPEED] = False  # the NaN pair that marks no lead
    if bad.any():
        row = int(np.argwhere(bad)[0, 0])
        raise EventDataError(f"{where}: non-finite value at step {row}")
    for col in (FOLLOWER_SPEED, LEADER_SPEED):
        if (m[:, col] < 0).any():
            row = int(np.argmax(m[:, col] < 0))
            raise EventDataError(f"{where}: negative {COLUMNS[col]} {m[row, col]:.3f} at step {row}")
    err = np.abs(m[:, RELATIVE_SPEED] - (m[:, LEADER_SPEED] - m[:, FOLLOWER_SPEED]))
    err[no_lead] = 0.0
    if (err > RELATIVE_SPEED_TOL_MPS).any():
        row = int(np.argmax(err))
        raise EventDataError(
            f"{where}: relative speed is not leader minus follower speed at step {row} "
            f"(off by {err[row]:.4f} m/s; expected sign: positive when the gap opens)"
        )
    return m


def _read_mat(path: Path, budget: RowBudget) -> list[object]:
    import scipy.io

    from runtime.data.mat_scan import MatScanError, scan_mat_rows

    try:
        scan_mat_rows(path, budget)
    except MatScanError as exc:
        raise EventDataError(f"{path}: not a readable MATLAB .mat file ({exc})") from None
    try:
        content = scipy.io.loadmat(str(path))
    except Exception as exc:  # scipy raises several types for a bad file
        raise EventDataError(f"{path}: not a readable MATLAB .mat file ({exc})") from None
    # The authors' file holds one cell array (named validationData there); other files may
    # name it differently or carry other variables, so take the cell array(s) whose cells
    # look like events: numeric matrices with 4 columns.
    cells = [
        (name, value)
        for name, value in content.items()
        if not name.startswith("__") and isinstance(value, np.ndarray) and value.dtype == object
    ]
    if len(cells) > 1:
        cells = [(n, v) for n, v in cells if v.size and all(_looks_like_event(c) for c in v.ravel())] or cells
    if len(cells) != 1:
        names = ", ".join(n for n, _ in cells) or "none"
        raise EventDataError(f"{path}: expected exactly one cell array of events, found {len(cells)} ({names})")
    return list(cells[0][1].ravel())


def _looks_like_event(cell: object) -> bool:
    return isinstance(cell, np.ndarray) and cell.ndim == 2 and cell.shape[1] == 4 and cell.dtype.kind in "fiu"


def _read_npy(path: Path, budget: RowBudget) -> list[object]:
    # The published .npy is an object array, which numpy can only store as a pickle; it is
    # read by runtime.data.npy, which builds arrays of numbers and refuses anything else
    # (never np.load(allow_pickle=True), which would run whatever the file's pickle says).
    from runtime.data.npy import NpyRefused, load_npy

    try:
        arr = load_npy(path, budget)
    except NpyRefused as exc:
        raise EventDataError(str(exc)) from None
    if arr.dtype == object:
        return list(arr.ravel())
    if arr.ndim == 3:
        return list(arr)
    raise EventDataError(f"{path}: expected an object array of (T, 4) events or an (N, T, 4) array, got {arr.shape}")


TIDY_TYPES = {"event_id": "an integer or a string", "step": "a number"}
"""What each column of a Parquet tidy table may hold (the value columns: numbers)."""


def _check_parquet_types(path: Path, schema) -> None:
    """Refuse a Parquet column that is not flat numbers (an event id may be a string) before
    it is read: a struct, list or dictionary column would reach numpy as Python objects."""
    import pyarrow.types as pt

    for name in TIDY_COLUMNS:
        if name not in schema.names:
            continue
        t = schema.field(name).type
        ok = pt.is_integer(t) or pt.is_floating(t) or (name == "event_id" and (pt.is_string(t) or
                                                                                pt.is_large_string(t)))
        if not ok:
            raise EventDataError(f"{path}: column {name} holds {t}, expected {TIDY_TYPES.get(name, 'numbers')}")


def _count_lines(path: Path) -> int:
    """Lines of a text file (the last one may lack its newline), in fixed-size reads."""
    lines, last = 0, b"\n"
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            lines += chunk.count(b"\n")
            last = chunk[-1:]
    return lines + (last != b"\n")


def _read_tidy_columns(path: Path, budget: RowBudget) -> dict[str, np.ndarray]:
    if path.suffix == ".parquet":
        try:
            import pyarrow
            import pyarrow.parquet as pq
        except ImportError:
            raise EventDataError(f"{path}: reading Parquet needs pyarrow (pip install pyarrow)") from None
        if _version_tuple(pyarrow.__version__) < PYARROW_SAFE_VERSION:
            raise EventDataError(f"{path}: pyarrow {pyarrow.__version__} can run code from a Parquet file "
                                 f"(CVE-2023-47248); pip install 'pyarrow>=14.0.1', or use the .csv table")
        try:
            meta = pq.ParquetFile(path)
            rows, schema = meta.metadata.num_rows, meta.schema_arrow
        except Exception as exc:
            raise EventDataError(f"{path}: not a readable Parquet file ({exc})") from None
        budget.take(rows, str(path), "its metadata declares")
        _check_parquet_types(path, schema)
        try:
            table = pq.read_table(path, columns=[c for c in TIDY_COLUMNS if c in schema.names])
        except Exception as exc:
            raise EventDataError(f"{path}: not a readable Parquet file ({exc})") from None
        cols = {name: table.column(name).to_numpy() for name in table.column_names}
    else:
        budget.take(max(_count_lines(path) - 1, 0), str(path), "holds")  # the header is no row
        try:
            # utf-8-sig: a byte-order mark (Excel writes one) is not part of the first column's name
            data = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8-sig")
        except Exception as exc:
            raise EventDataError(f"{path}: not a readable CSV file ({exc})") from None
        if data.dtype.names is None:
            raise EventDataError(f"{path}: no header row")
        cols = {name: np.atleast_1d(data[name]) for name in data.dtype.names}
    missing = [c for c in TIDY_COLUMNS if c not in cols]
    if missing:
        raise EventDataError(f"{path}: missing column(s) {', '.join(missing)}; expected {', '.join(TIDY_COLUMNS)}")
    return cols


def _version_tuple(version: str) -> tuple[int, ...]:
    """(14, 0, 1) for "14.0.1", (14, 0, 0) for "14.0.0.dev7"."""
    parts = []
    for piece in version.split(".")[:3]:
        digits = "".join(itertools.takewhile(str.isdigit, piece))
        parts.append(int(digits or 0))
    return tuple(parts)


def _read_tidy(path: Path, budget: RowBudget) -> list[object]:
    cols = _read_tidy_columns(path, budget)
    ids = np.asarray(cols["event_id"])
    if ids.size == 0:
        return []
    _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))  # events in order of first appearance
    group = rank[inverse]
    try:
        steps_all = np.asarray(cols["step"], dtype=np.float64)
    except (TypeError, ValueError):
        raise EventDataError(f"{path}: column step is not numeric") from None
    rows_sorted = np.lexsort((steps_all, group))  # by event, then by step
    bounds = np.searchsorted(group[rows_sorted], np.arange(len(first) + 1))
    events: list[object] = []
    for k in range(len(first)):
        rows = rows_sorted[bounds[k] : bounds[k + 1]]
        if not np.array_equal(steps_all[rows], np.arange(len(rows))):
            raise EventDataError(f"{path}: event {k} (event_id {ids[rows[0]]}): steps are not 0..T-1")
        try:
            events.append(np.column_stack([np.asarray(cols[c][rows], dtype=np.float64) for c in COLUMNS]))
        except (TypeError, ValueError):
            raise EventDataError(f"{path}: event {k} (event_id {ids[rows[0]]}): non-numeric values") from None
    return events


_READERS = {".mat": _read_mat, ".npy": _read_npy, ".csv": _read_tidy, ".parquet": _read_tidy}


def _budget(max_rows: int | None) -> RowBudget:
    try:
        return RowBudget.of(max_rows)
    except ValueError as exc:  # a $CF_MAX_ROWS that is no row count
        raise EventDataError(str(exc)) from None


def load_event_file(path: str | Path, budget: RowBudget | None = None) -> list[Event]:
    """Every event of one file, validated; raises :class:`EventDataError` on any bad one, and on
    a file that declares more rows than ``budget`` (default: a new ``RowBudget.of(None)``) has left."""
    path = Path(path)
    budget = _budget(None) if budget is None else budget
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise EventDataError(f"{path}: unknown event file type; use one of {', '.join(SUFFIXES)}")
    if not path.is_file():
        raise EventDataError(f"{path}: no such file")
    problem = published_file_problem(path)
    if problem:
        raise EventDataError(problem)
    try:
        raw = reader(path, budget)
    except RowLimitError as exc:
        raise EventDataError(str(exc)) from None
    if not raw:
        raise EventDataError(f"{path}: holds no events")
    return [Event(validate_event(m, str(path), i), path.name, i) for i, m in enumerate(raw)]


def load_events(paths: Iterable[str | Path], max_rows: int | None = None) -> EventSet:
    """Distinct events of several files: an event found in an earlier file is dropped later.
    ``max_rows``: the rows all files together may declare (None: ``runtime.data.budget``'s default)."""
    budget = _budget(max_rows)
    seen: set[str] = set()
    kept: list[Event] = []
    per_file: dict[str, int] = {}
    duplicates = 0
    for path in paths:
        events = load_event_file(path, budget)
        per_file[str(path)] = len(events)
        for e in events:
            if e.hash in seen:
                duplicates += 1
                continue
            seen.add(e.hash)
            kept.append(e)
    return EventSet(kept, per_file, duplicates)


def write_tidy(events: Iterable[Event | np.ndarray], path: str | Path) -> Path:
    """Write events as the tidy long table (CSV or Parquet by suffix), atomically."""
    path = Path(path)
    if path.suffix not in (".csv", ".parquet"):
        raise EventDataError(f"{path}: the tidy table is written as .csv or .parquet")
    # Validate first: a file the loader would refuse is never written.
    mats = [validate_event(e.matrix if isinstance(e, Event) else e, f"{path} (writing)", i) for i, e in enumerate(events)]
    ids = np.concatenate([np.full(len(m), i, dtype=np.int64) for i, m in enumerate(mats)]) if mats else np.empty(0)
    steps = np.concatenate([np.arange(len(m), dtype=np.int64) for m in mats]) if mats else np.empty(0)
    values = np.concatenate(mats) if mats else np.empty((0, 4))
    if path.suffix == ".parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise EventDataError(f"{path}: writing Parquet needs pyarrow (pip install pyarrow)") from None

        table = pa.table({"event_id": ids, "step": steps, **{c: values[:, j] for j, c in enumerate(COLUMNS)}})
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
    else:
        with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
            f.write(",".join(TIDY_COLUMNS) + "\n")
            for i, s, row in zip(ids, steps, values):
                # repr of a float round-trips exactly, so hashes survive CSV
                f.write(f"{i},{s}," + ",".join(repr(float(x)) for x in row) + "\n")
    return path
