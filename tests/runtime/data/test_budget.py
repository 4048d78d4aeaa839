"""A memory budget for every reader: the rows a file declares, or would expand to, are counted
before anything is allocated, and over the limit the command says so in one line and exits 2.

Each hostile file is small on disk and built without allocating what it announces: a .npy
whose object array references one array 2,000 times, a .npy header announcing (1, 1e9, 4), a
compressed .mat cell of zeros((20_000_000, 4)) written through a streaming compressor, a
Parquet table and a CSV over ``--max-rows``. The commands run in a subprocess under a 3 GiB
address-space cap (``resource.setrlimit``), where the unbounded readers died with a
MemoryError traceback. Checkpoints: a deflate zip entry is refused before ``torch.load``.
"""

from __future__ import annotations

import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import numpy.lib.format as npy_format
import pytest

from runtime.data.budget import MAX_ROWS_DEFAULT, RowBudget
from runtime.data.events import EventDataError, load_event_file, write_tidy

REPO = Path(__file__).resolve().parents[3]
CAP_BYTES = 3 << 30
"""Address space of the command under test: the imports need well under 1 GiB, the hostile files
need 4-13 GiB unbounded."""


def _cf_data_info(*args: str) -> subprocess.CompletedProcess:
    cap = (f"import resource, sys; resource.setrlimit(resource.RLIMIT_AS, ({CAP_BYTES}, {CAP_BYTES})); "
           "from runtime.data.cli import main; sys.exit(main(sys.argv[1:]))")
    return subprocess.run([sys.executable, "-c", cap, "info", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=600)


def _refused_in_one_line(proc: subprocess.CompletedProcess, *words: str) -> str:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert all(w in lines[0] for w in words), lines[0]
    return lines[0]


def _repeated_reference_npy(path: Path, rows: int, refs: int) -> Path:
    event = np.tile([30.0, 15.0, 0.0, 15.0], (rows, 1))
    arr = np.empty(refs, dtype=object)
    for i in range(refs):
        arr[i] = event  # one array, many references: the pickle stores it once
    np.save(path, arr, allow_pickle=True)
    return path


def _announcing_npy(path: Path, shape: tuple[int, ...]) -> Path:
    with open(path, "wb") as f:
        npy_format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": shape})
        f.write(b"\0" * 64)
    return path


def _mat_cell_of_zeros(path: Path, rows: int) -> Path:
    """A MAT v5 file (what ``scipy.io.savemat(..., do_compression=True)`` writes for a 1x1 cell
    holding ``np.zeros((rows, 4))``), compressed in chunks: never ``rows`` x 4 in memory."""
    def tag(mdtype: int, nbytes: int) -> bytes:
        return struct.pack("<II", mdtype, nbytes)

    def matrix_head(mx_class: int, dims: tuple[int, int], content_bytes: int, name: bytes = b"") -> bytes:
        named = struct.pack("<I", len(name) << 16 | 1) + name.ljust(4, b"\0") if name else tag(1, 0)
        sub = tag(6, 8) + struct.pack("<II", mx_class, 0) + tag(5, 8) + struct.pack("<ii", *dims) + named
        return tag(14, len(sub) + content_bytes) + sub

    data_bytes = rows * 4 * 8
    inner = matrix_head(6, (rows, 4), 8 + data_bytes)  # double
    cell = matrix_head(1, (1, 1), len(inner) + 8 + data_bytes, b"ev")
    z = zlib.compressobj()
    body = [z.compress(cell + inner + tag(9, data_bytes))]  # miDOUBLE
    chunk = bytes(1 << 22)
    left = data_bytes
    while left:
        step = min(left, len(chunk))
        body.append(z.compress(chunk[:step]))
        left -= step
    body.append(z.flush())
    packed = b"".join(body)
    header = b"MATLAB 5.0 MAT-file, written by the memory-budget test".ljust(116, b" ") + b"\0" * 8
    header += struct.pack("<H", 0x0100) + b"IM"
    path.write_bytes(header + tag(15, len(packed)) + packed)
    return path


def test_the_mat_writer_above_writes_what_scipy_reads(tmp_path):
    """The hand-written .mat is a real one: scipy reads its small version, and so do the events reader."""
    import scipy.io

    path = _mat_cell_of_zeros(tmp_path / "small.mat", 10)
    cell = next(v for k, v in scipy.io.loadmat(path).items() if not k.startswith("__"))
    assert cell.dtype == object and cell.shape == (1, 1) and cell[0, 0].shape == (10, 4) and not cell[0, 0].any()
    budget = RowBudget(1000)
    assert [e.steps for e in load_event_file(path, budget)] == [10] and budget.used == 10
    with pytest.raises(EventDataError, match="declares 10 rows, over the limit of 9"):
        load_event_file(path, RowBudget(9))


def test_an_object_npy_counts_every_reference_to_a_repeated_array(tmp_path):
    path = _repeated_reference_npy(tmp_path / "memo.npy", 10_000, 2_000)  # 320 KB, 2e7 rows
    assert path.stat().st_size < 1 << 20
    line = _refused_in_one_line(_cf_data_info("--events", str(path)), str(path), "over the limit", "--max-rows")
    assert f"{20_000_000:,}" in line


def test_a_npy_header_announcing_a_billion_rows_is_refused_before_reading(tmp_path):
    path = _announcing_npy(tmp_path / "huge.npy", (1, 1_000_000_000, 4))
    _refused_in_one_line(_cf_data_info("--events", str(path)), str(path), "header announces", "over the limit")


def test_a_npy_header_larger_than_its_file_is_refused(tmp_path):
    path = _announcing_npy(tmp_path / "short.npy", (2, 100, 4))
    with pytest.raises(EventDataError, match="truncated or forged"):
        load_event_file(path)


def test_a_compressed_mat_of_twenty_million_rows_is_refused_before_unpacking(tmp_path):
    path = _mat_cell_of_zeros(tmp_path / "bomb.mat", 20_000_000)
    assert path.stat().st_size < 4 << 20  # 640 MB of zeros, compressed
    _refused_in_one_line(_cf_data_info("--events", str(path)), str(path), "declares", "over the limit")


def test_parquet_metadata_row_count_is_checked_before_reading(tmp_path, event_from_leader):
    path = tmp_path / "long.parquet"
    write_tidy([event_from_leader([v] * 600, 15.0, 30.0) for v in (15.0, 14.0)], path)
    _refused_in_one_line(_cf_data_info("--events", str(path), "--max-rows", "1000"), "metadata declares",
                         "1,200 rows", "1,000")
    assert _cf_data_info("--events", str(path), "--max-rows", "1200").returncode == 0


def test_csv_lines_are_counted_before_parsing(tmp_path, event_from_leader):
    path = tmp_path / "long.csv"
    write_tidy([event_from_leader([15.0] * 600, 15.0, 30.0)], path)
    with pytest.raises(EventDataError, match="holds 600 rows, over the limit of 599"):
        load_event_file(path, RowBudget(599))
    assert len(load_event_file(path, RowBudget(600))) == 1


def test_the_limit_is_over_all_files_of_a_command(tmp_path, event_from_leader, monkeypatch):
    from runtime.data.events import load_events

    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_tidy([event_from_leader([15.0] * 600, 15.0, 30.0)], a)
    write_tidy([event_from_leader([14.0] * 600, 15.0, 30.0)], b)
    with pytest.raises(EventDataError, match=f"{b}: holds 1,200 rows"):
        load_events([a, b], max_rows=1000)
    monkeypatch.setenv("CF_MAX_ROWS", "1e3")
    with pytest.raises(EventDataError, match="over the limit of 1,000"):
        load_events([a, b])
    monkeypatch.setenv("CF_MAX_ROWS", "many")
    with pytest.raises(EventDataError, match="CF_MAX_ROWS"):
        load_events([a])


def test_the_default_limit_holds_the_published_events(ngsim_files):
    from runtime.data.events import load_events

    budget_rows = load_events(ngsim_files).total_steps
    assert budget_rows * 10 < MAX_ROWS_DEFAULT


def test_a_utf8_bom_csv_is_read(tmp_path, event_from_leader):
    plain = tmp_path / "plain.csv"
    write_tidy([event_from_leader([15.0] * 50, 15.0, 30.0)], plain)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    assert [e.hash for e in load_event_file(bom)] == [e.hash for e in load_event_file(plain)]


def test_a_struct_event_id_parquet_column_is_one_line(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = 20
    table = pa.table({"event_id": pa.array([{"a": 1}] * n), "step": np.arange(n),
                      **{c: np.full(n, 10.0) for c in ("spacing_m", "follower_speed_mps", "leader_speed_mps")},
                      "relative_speed_mps": np.zeros(n)})
    path = tmp_path / "struct.parquet"
    pq.write_table(table, path)
    with pytest.raises(EventDataError, match="column event_id holds struct"):
        load_event_file(path)


def test_a_deflate_checkpoint_is_refused_before_torch_load(tmp_path):
    from train.rl.checkpoint import CheckpointError, load_checkpoint

    path = tmp_path / "bomb.pt"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf, zf.open("bomb/data.pkl", "w") as f:
        chunk = bytes(1 << 22)
        for _ in range(64):  # 256 MiB of zeros in a few hundred KB
            f.write(chunk)
    assert path.stat().st_size < 1 << 20
    with pytest.raises(CheckpointError, match="compressed entry 'bomb/data.pkl'"):
        load_checkpoint(path)
