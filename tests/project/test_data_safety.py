"""No data file runs code, and a published file changed in the data folder is refused.

The payload is a .npy whose pickle calls ``open(marker, "w")``: ``np.load(allow_pickle=True)``
creates the marker file. Every command that reads events is run on it through its installed
console-script entry point (its real ``main``), with ``--events`` and as a file planted in
the default data folder; the marker must never appear, and each refuses with one line.
"""

from __future__ import annotations

import importlib.metadata
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from runtime.data import ngsim
from runtime.data.events import EventDataError, load_event_file
from runtime.data.npy import NpyRefused, load_npy
from runtime.data.split import load_split


def _event(steps: int = 40) -> np.ndarray:
    m = np.zeros((steps, 4))
    m[:, 0], m[:, 1], m[:, 3] = 20.0, 10.0, 10.0
    return m


class _OpenMarker:
    """Pickles as a call of open(marker, "w"): unpickling it creates the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def write_payload(path: Path, marker: Path) -> Path:
    """A .npy object array: one valid event, then the payload."""
    arr = np.empty(2, dtype=object)
    arr[0], arr[1] = _event(), _OpenMarker(marker)
    np.save(path, arr, allow_pickle=True)
    return path


def run_command(name: str, argv: list[str]) -> int:
    """The installed console script ``name``, run in-process through its entry point."""
    (entry,) = [e for e in importlib.metadata.entry_points(group="console_scripts") if e.name == name]
    try:
        return int(entry.load()(argv) or 0)
    except SystemExit as exc:
        return int(exc.code or 0)


def commands(events: list[str], out: Path) -> dict[str, tuple[str, list[str]]]:
    """Every command that reads events; ``events`` is ["--events", FILE] or [] for the data folder."""
    files = events[1:] if events else []
    return {
        "cf-eval": ("cf-eval", [*events, "--controllers", "idm", "--json", str(out / "e.json"), "--no-progress"]),
        "cf-calibrate": ("cf-calibrate", [*events]),
        "cf-runtime": ("cf-runtime", [*events, "--controller", "idm", "--no-rerun", "--no-progress"]),
        "cf-data info": ("cf-data", ["info", *events]),
        "cf-data split": ("cf-data", ["split", *events, "--out", str(out / "split.json")]),
        "cf-data convert": ("cf-data", ["convert", *(files or [str(p) for p in ngsim.default_event_files()]),
                                        "--out", str(out / "c.csv")]),
        "cf-vehicle-sim": ("cf-vehicle-sim", [*events, "--can-interface", "virtual", "--seconds", "0.1", "--quiet"]),
        "cf-train": ("cf-train", [*events, "--out", str(out / "run"), "--episodes", "1"]),
    }


COMMANDS = list(commands([], Path()))


def _one_line_refusal(capsys, *needles: str) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    for needle in needles:
        assert needle in err[0], err[0]
    return err[0]


@pytest.mark.parametrize("command", COMMANDS)
def test_payload_passed_with_events_never_runs(tmp_path, capsys, command):
    marker = tmp_path / "PWNED"
    payload = write_payload(tmp_path / "events.npy", marker)
    name, argv = commands(["--events", str(payload)], tmp_path)[command]
    assert run_command(name, argv) == 2
    assert not marker.exists(), f"{command} ran code from {payload}"
    _one_line_refusal(capsys, "events.npy", "refused")


@pytest.mark.parametrize("command", COMMANDS)
def test_payload_planted_in_the_data_folder_never_runs(tmp_path, capsys, monkeypatch, ngsim_files, command):
    data = tmp_path / "data"
    data.mkdir()
    shutil.copyfile(next(f for f in ngsim_files if f.name == "testSet.mat"), data / "testSet.mat")
    marker = tmp_path / "PWNED"
    write_payload(data / "val_NGSIM.npy", marker)
    monkeypatch.setenv(ngsim.DATA_DIR_ENV, str(data))
    name, argv = commands([], tmp_path)[command]
    assert run_command(name, argv) == 2
    assert not marker.exists(), f"{command} ran code from the planted val_NGSIM.npy"
    _one_line_refusal(capsys, "val_NGSIM.npy", "cf-data download")


# --- the reader ---------------------------------------------------------------------------

def test_the_published_npy_still_loads_exactly(ngsim_files):
    path = next(f for f in ngsim_files if f.suffix == ".npy")
    arr = load_npy(path)
    # the trusted reference: this is the published file (its sha256 is checked on load)
    ref = np.load(path, allow_pickle=True)
    assert arr.dtype == object and arr.shape == ref.shape == (201,)
    for a, b in zip(arr, ref):
        assert a.dtype == b.dtype == np.float64 and a.shape == b.shape and np.array_equal(a, b)


@pytest.mark.parametrize("dtype", ["<f8", ">f8", "f4", "i4", "u2"])
def test_object_arrays_of_numbers_written_by_numpy_load(tmp_path, dtype):
    mats = [_event(30 + i).astype(dtype) for i in range(3)]
    arr = np.empty(3, dtype=object)
    arr[:] = mats
    path = tmp_path / "ok.npy"
    np.save(path, arr, allow_pickle=True)
    got, ref = load_npy(path), np.load(path, allow_pickle=True)  # numpy itself: the test wrote this file
    assert all(g.dtype == r.dtype and np.array_equal(g, m) for g, r, m in zip(got, ref, mats))
    assert [e.steps for e in load_event_file(path)] == [30, 31, 32]


def test_numeric_npy_is_read_without_pickle(tmp_path):
    path = tmp_path / "stack.npy"
    np.save(path, np.stack([_event(), _event()]))
    assert load_npy(path).shape == (2, 40, 4)


def _npy_with_pickle(path: Path, obj: object, shape: tuple[int, ...] = (1,), descr: str = "|O") -> Path:
    """A .npy header for an object array followed by the pickle of ``obj`` (protocol 3, as np.save)."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": descr, "fortran_order": False, "shape": shape})
        f.write(pickle.dumps(obj, protocol=3))
    return path


_RECONSTRUCT = np.zeros(1).__reduce__()[0]
"""numpy's own ``_reconstruct`` (numpy.core or numpy._core, by version)."""


class _Reduce:
    """Pickles as ``func(*args)``, with BUILD ``state`` when given."""

    def __init__(self, func, args, state=None):
        self.r = (func, args) if state is None else (func, args, state)

    def __reduce__(self):
        return self.r


def _object_array_state(elements: list) -> _Reduce:
    """What numpy's pickle of an object array does: _reconstruct, then BUILD with the elements."""
    return _Reduce(_RECONSTRUCT, (np.ndarray, (0,), b"b"), (1, (len(elements),), np.dtype(object), False, elements))


def _refused(path: Path, *needles: str) -> None:
    with pytest.raises(NpyRefused) as info:
        load_npy(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    for needle in needles:
        assert needle in msg, msg


def test_refuses_any_other_global(tmp_path):
    marker = tmp_path / "PWNED"
    _refused(_npy_with_pickle(tmp_path / "a.npy", _OpenMarker(marker)), "open")
    import os

    _refused(_npy_with_pickle(tmp_path / "b.npy", _Reduce(os.system, ("true",))), "system")
    _refused(_npy_with_pickle(tmp_path / "c.npy", _Reduce(getattr, ("x", "upper"))), "getattr")
    assert not marker.exists()


def test_refuses_elements_that_are_not_arrays_of_numbers(tmp_path):
    cases = {
        "list": [[1.0, 2.0]],
        "complex": [np.zeros((3, 4), dtype=complex)],
        "nested": [_object_array_state([_event()])],
        "string": ["text"],
    }
    for name, elements in cases.items():
        _refused(_npy_with_pickle(tmp_path / f"{name}.npy", _object_array_state(elements)))


def test_refuses_a_dtype_state_that_adds_fields(tmp_path):
    # a float64 dtype whose BUILD state would give it an object field: bytes read as pointers
    state = (3, "|", None, ("a",), {"a": (np.dtype(object), 0)}, 8, 8, 0x3F)
    evil = _Reduce(np.dtype, ("f8", False, True), state)
    _refused(_npy_with_pickle(tmp_path / "d.npy", evil), "byte order")


def test_refuses_sizes_that_do_not_match_the_data(tmp_path):
    huge = _Reduce(_RECONSTRUCT, (np.ndarray, (0,), b"b"), (1, (10**12, 4), np.dtype("f8"), False, b"\0" * 32))
    _refused(_npy_with_pickle(tmp_path / "h.npy", _object_array_state([huge])), "does not fit")
    big_alloc = _Reduce(_RECONSTRUCT, (np.ndarray, (10**12,), b"b"))
    _refused(_npy_with_pickle(tmp_path / "r.npy", big_alloc), "_reconstruct")


def test_refuses_newobj_and_damaged_files(tmp_path):
    # protocol 2 by hand: numpy.ndarray, the tuple (1048576,), NEWOBJ (cls.__new__(cls, *args)), STOP
    newobj = b"\x80\x02cnumpy\nndarray\nJ\x00\x00\x10\x00\x85\x81."
    path = tmp_path / "n.npy"
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": (1,)})
        f.write(newobj)
    _refused(path, "never do")
    good = _npy_with_pickle(tmp_path / "t.npy", _object_array_state([_event()]))
    assert load_npy(good)[0].shape == (40, 4)
    (tmp_path / "cut.npy").write_bytes(good.read_bytes()[:-20])
    _refused(tmp_path / "cut.npy", "not a readable")
    (tmp_path / "raw.npy").write_bytes(pickle.dumps(_OpenMarker(tmp_path / "PWNED")))  # a bare pickle
    _refused(tmp_path / "raw.npy", "not a readable")
    _refused(_npy_with_pickle(tmp_path / "s.npy", [], descr=[("a", "|O"), ("b", "<f8")]), "mixes")
    assert not (tmp_path / "PWNED").exists()


class _PersistentRef:
    """Pickles as a persistent id (PERSID), which no array of numbers carries."""


def _persistent_pickle(obj: object) -> bytes:
    import io

    class P(pickle.Pickler):
        def persistent_id(self, o):
            return "ref" if isinstance(o, _PersistentRef) else None

    buf = io.BytesIO()
    P(buf, protocol=3).dump(obj)
    return buf.getvalue()


def test_refuses_each_way_a_pickle_strays_from_numpy_own(tmp_path):
    """Every refusal of the loader's checks, each with the reason it names."""
    arr = _RECONSTRUCT

    def state(shape, dt, data):
        return _Reduce(arr, (np.ndarray, (0,), b"b"), (1, shape, dt, False, data))

    cases = {
        "dtype_spec": (_Reduce(np.dtype, (8, False, True)), "not a plain dtype"),
        "dtype_name": (_Reduce(np.dtype, ("no-such-type", False, True)), "is not a numpy dtype"),
        "dtype_kind": (_Reduce(np.dtype, ("U4", False, True)), "not one of real numbers"),
        "state_tuple": (_Reduce(arr, (np.ndarray, (0,), b"b"), [1, 2]), "is not numpy's"),
        "state_version": (_Reduce(arr, (np.ndarray, (0,), b"b"), (2, (1,), np.dtype("f8"), False, bytes(8))),
                          "is not numpy's"),
        "state_shape": (state((-1,), np.dtype("f8"), b""), "not a tuple of sizes"),
        "object_count": (state((2,), np.dtype(object), [_event()]), "does not hold 2 elements"),
        "dtype_state": (_Reduce(np.dtype, ("f8", False, True), (3, "<", None, None, None, -1, -1, 0, 1)),
                        "would change more than its byte order"),
    }
    for name, (obj, needle) in cases.items():
        _refused(_npy_with_pickle(tmp_path / f"{name}.npy", obj), needle)
    for name, body, needle in (
            ("persistent", _persistent_pickle([_PersistentRef()]), "never do"),  # PERSID is refused as an opcode
            # GLOBAL numpy.ndarray, EMPTY_DICT, BUILD: a state set on the ndarray token itself
            ("build_token", b"\x80\x02cnumpy\nndarray\n}b.", "sets the state of a _NdarrayToken")):
        path = tmp_path / f"{name}.npy"
        with open(path, "wb") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": (1,)})
            f.write(body)
        _refused(path, needle)


def test_refuses_a_pickle_that_is_not_the_array_its_header_announces(tmp_path):
    two = _object_array_state([_event(), _event()])
    _refused(_npy_with_pickle(tmp_path / "shape.npy", two, shape=(3,)), "not the object array of shape (3,)")
    _refused(_npy_with_pickle(tmp_path / "dtype.npy", np.dtype("f8")), "not the object array")
    numeric = tmp_path / "numeric.npy"
    np.save(numeric, np.zeros((4, 4)))
    numeric.write_bytes(numeric.read_bytes()[:-16])  # the header promises 128 bytes of data
    _refused(numeric, "the file holds 112: truncated or forged")  # the row budget reads the header first


def test_refusal_is_an_event_data_error(tmp_path):
    path = write_payload(tmp_path / "p.npy", tmp_path / "PWNED")
    with pytest.raises(EventDataError, match=r"p\.npy: refused"):
        load_event_file(path)
    assert not (tmp_path / "PWNED").exists()


# --- published files checked when loaded --------------------------------------------------

def test_a_changed_published_file_in_the_data_folder_is_refused(tmp_path, monkeypatch, ngsim_files):
    src = next(f for f in ngsim_files if f.suffix == ".npy")
    arr = load_npy(src)
    arr[0] = arr[0] + 0.0
    arr[0][0, 0] += 1.0  # one spacing 1 m off: still a valid event
    data = tmp_path / "data"
    data.mkdir()
    np.save(data / src.name, arr, allow_pickle=True)
    monkeypatch.setenv(ngsim.DATA_DIR_ENV, str(data))
    with pytest.raises(EventDataError) as info:
        load_event_file(data / src.name)
    msg = str(info.value)
    assert "\n" not in msg and str(data / src.name) in msg and "cf-data download" in msg
    # the same bytes elsewhere are the user's own events: loaded
    own = tmp_path / "mine" / src.name
    own.parent.mkdir()
    shutil.copyfile(data / src.name, own)
    assert len(load_event_file(own)) == 201
    # the verified file, copied into the data folder, loads
    shutil.copyfile(src, data / src.name)
    assert len(load_event_file(data / src.name)) == 201


def test_the_check_is_cached_by_size_and_mtime(tmp_path, monkeypatch, ngsim_files):
    import os

    import runtime.common.atomic as atomic

    data = tmp_path / "data"
    data.mkdir()
    for f in ngsim_files:
        shutil.copyfile(f, data / f.name)
    monkeypatch.setenv(ngsim.DATA_DIR_ENV, str(data))
    calls = []
    real = atomic.sha256_file
    monkeypatch.setattr(atomic, "sha256_file", lambda p: calls.append(Path(p).name) or real(p))
    target = data / "val_NGSIM.npy"
    assert ngsim.published_file_problem(target) is None
    assert ngsim.published_file_problem(target) is None
    assert calls == ["val_NGSIM.npy"]  # hashed once
    st = target.stat()
    os.utime(target, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert ngsim.published_file_problem(target) is None
    assert calls == ["val_NGSIM.npy"] * 2  # a new mtime: hashed again
    assert ngsim.published_file_problem(tmp_path / "val_NGSIM.npy") is None  # not in the data folder
    assert calls == ["val_NGSIM.npy"] * 2


def test_a_split_file_nested_too_deep_is_one_line(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(EventDataError, match="not a split file"):
        load_split(path)


def test_parquet_is_refused_with_a_pyarrow_that_unpickles(tmp_path, monkeypatch):
    import pyarrow

    from runtime.data.events import write_tidy

    path = write_tidy([_event()], tmp_path / "e.parquet")
    assert len(load_event_file(path)) == 1
    monkeypatch.setattr(pyarrow, "__version__", "14.0.0")  # the last version with CVE-2023-47248
    with pytest.raises(EventDataError, match=r"e\.parquet: pyarrow 14\.0\.0 can run code.*14\.0\.1"):
        load_event_file(path)
