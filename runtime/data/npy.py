"""Read ``.npy`` files without ever running code from them.

numpy stores an object array (the published ``val_NGSIM.npy`` is a 1-D object array of
float64 (T, 4) matrices) as a pickle, and ``np.load(allow_pickle=True)`` runs whatever that
pickle says: a planted file can call any importable function (``open``, ``os.system``...)
the moment any command reads it. This reader never does:

* An array of numbers is read by numpy itself with ``allow_pickle=False`` (no pickle).
* An object array is unpickled by :class:`_NumericArrayUnpickler`, which knows exactly the
  three globals that numpy's own pickle of an array names (``_reconstruct``, ``ndarray``,
  ``dtype``) and hands out stand-ins that can only make an empty array or a dtype of
  numbers; any other global, and every opcode that would call or import something else
  (NEWOBJ, INST, OBJ, EXT*, PERSID), is refused before anything is called.
* Every BUILD (the ``__setstate__`` that fills an array or a dtype) is checked first: a
  dtype may only change its byte order, an array's bytes must match its shape and dtype,
  and an object array may only hold numeric arrays (no nesting, no Python objects).

* Sizes are counted before anything is allocated (``runtime.data.budget``): a numeric
  array's rows from its header (and its bytes against the file's), an object array's from
  the shapes of its elements, each reference to a repeated element counted again.

It subclasses the pure-Python ``pickle._Unpickler`` because only that one lets BUILD be
checked (the C unpickler only exposes ``find_class``); the published file (1.5 MB) still
loads in milliseconds. Anything refused raises :class:`NpyRefused` with one line that
names the file.
"""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import numpy.lib.format as npy_format

from runtime.data.budget import RowBudget, RowLimitError, rows_of_shape

ELEMENT_KINDS = "biuf"
"""dtype kinds an element may have: booleans, integers, floats (real numbers)."""
_RECONSTRUCT = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct")}
"""Where numpy 1.x and 2.x pickles say ``_reconstruct`` lives."""
_BYTE_ORDERS = ("<", ">", "|", "=")


class NpyRefused(ValueError):
    """A .npy file that is not, or not only, an array of numbers."""


class _NdarrayToken:
    """Stands in for ``numpy.ndarray`` in the pickle: only ``_reconstruct`` accepts it, and it
    is not a class, so NEWOBJ / REDUCE on it cannot make anything."""

    def __repr__(self) -> str:
        return "numpy.ndarray"


_NDARRAY = _NdarrayToken()


def _reconstruct(subtype: object, shape: object, code: object) -> np.ndarray:
    """numpy's ``_reconstruct(ndarray, (0,), b'b')``: the empty array BUILD then fills."""
    if subtype is not _NDARRAY or shape != (0,) or code != b"b":
        raise NpyRefused(f"_reconstruct{(subtype, shape, code)!r} is not how numpy pickles an array")
    return np.ndarray((0,), dtype="b")


def _dtype(spec: object, align: object = False, copy: object = True) -> np.dtype:
    """``numpy.dtype(spec, align, copy)`` for the dtypes of numbers and the object dtype only."""
    if not isinstance(spec, str) or align not in (False, True, 0, 1) or copy not in (False, True, 0, 1):
        raise NpyRefused(f"dtype{(spec, align, copy)!r} is not a plain dtype")
    try:
        # always a copy, as numpy's own pickles ask: BUILD then sets the copy's byte order, never
        # the shared built-in dtype's
        dt = np.dtype(spec, bool(align), True)
    except TypeError:
        raise NpyRefused(f"dtype {spec!r} is not a numpy dtype") from None
    if not (dt.kind in ELEMENT_KINDS or dt == np.dtype(object)) or dt.fields is not None or dt.subdtype:
        raise NpyRefused(f"dtype {spec!r} is not one of real numbers (nor the object dtype of the outer array)")
    return dt


def _check_dtype_state(dt: np.dtype, state: object) -> None:
    canonical = dt.__reduce__()[2]
    if not (isinstance(state, tuple) and len(state) == len(canonical) and type(state[0]) is int
            and state[0] == canonical[0] and state[1] in _BYTE_ORDERS
            and all(type(s) is type(c) and s == c for s, c in zip(state[2:], canonical[2:]))):
        raise NpyRefused(f"dtype {dt} state {state!r} would change more than its byte order")


def _check_array_state(state: object, budget: RowBudget | None = None, where: str = "") -> None:
    if not (isinstance(state, tuple) and len(state) == 5):
        raise NpyRefused("an array state is not numpy's (version, shape, dtype, fortran, data)")
    version, shape, dt, fortran, data = state
    if version != 1 or not isinstance(dt, np.dtype) or not isinstance(fortran, bool):
        raise NpyRefused("an array state is not numpy's (version, shape, dtype, fortran, data)")
    if not (isinstance(shape, tuple) and len(shape) <= 32 and all(type(n) is int and n >= 0 for n in shape)):
        raise NpyRefused(f"array shape {shape!r} is not a tuple of sizes")
    size = math.prod(shape)
    if dt == np.dtype(object):
        if not isinstance(data, list) or len(data) != size:
            raise NpyRefused(f"object array of shape {shape} does not hold {size} elements")
        for x in data:
            if not (isinstance(x, np.ndarray) and type(x) is np.ndarray and x.dtype.kind in ELEMENT_KINDS):
                raise NpyRefused(f"an element is {type(x).__name__}, not an array of numbers")
        if budget is not None:  # each reference counts: every element becomes an event of its own
            budget.take(sum(rows_of_shape(x.shape) for x in data), where, "its elements expand to")
    elif not isinstance(data, bytes) or len(data) != size * dt.itemsize:
        raise NpyRefused(f"array data does not fit shape {shape} and dtype {dt}")


class _NumericArrayUnpickler(pickle._Unpickler):  # type: ignore[name-defined]
    """Builds numpy arrays of numbers (and object arrays of them), nothing else."""

    dispatch = dict(pickle._Unpickler.dispatch)  # type: ignore[attr-defined]

    def __init__(self, file, budget: RowBudget | None = None, where: str = "") -> None:
        super().__init__(file)
        self.budget, self.where = budget, where

    def find_class(self, module: str, name: str) -> object:
        if (module, name) in _RECONSTRUCT:
            return _reconstruct
        if (module, name) == ("numpy", "ndarray"):
            return _NDARRAY
        if (module, name) == ("numpy", "dtype"):
            return _dtype
        raise NpyRefused(f"its pickle asks for {module}.{name}")

    def persistent_load(self, pid: object) -> object:
        raise NpyRefused("the pickle refers to a persistent object")

    def load_build(self) -> None:
        state = self.stack.pop()
        inst = self.stack[-1]
        if type(inst) is np.ndarray:
            _check_array_state(state, self.budget, self.where)
        elif isinstance(inst, np.dtype):
            _check_dtype_state(inst, state)
        else:
            raise NpyRefused(f"the pickle sets the state of a {type(inst).__name__}")
        inst.__setstate__(state)

    dispatch[pickle.BUILD[0]] = load_build

    def _refuse(self) -> None:
        raise NpyRefused("the pickle makes objects the way arrays of numbers never do")

    for _op in (pickle.NEWOBJ, pickle.NEWOBJ_EX, pickle.INST, pickle.OBJ, pickle.EXT1, pickle.EXT2, pickle.EXT4,
                pickle.PERSID, pickle.BINPERSID):
        dispatch[_op[0]] = _refuse
    del _op


def load_npy(path: str | Path, budget: RowBudget | None = None) -> np.ndarray:
    """The array in a .npy file: numbers, or an object array whose elements are arrays of numbers.

    Raises :class:`NpyRefused` (one line naming the file) for anything else, before any of it
    could run, and ``RowLimitError`` for more rows than ``budget`` has left, before they are
    allocated; OSError for a file that cannot be read.
    """
    path = Path(path)
    with open(path, "rb") as f:
        try:
            version = npy_format.read_magic(f)
            read_header = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
            shape, _fortran, dtype = read_header(f)
        except (ValueError, SyntaxError, EOFError) as exc:  # numpy parses the header with ast.literal_eval
            raise NpyRefused(f"{path}: not a readable .npy file ({exc})") from None
        if not dtype.hasobject:
            if budget is not None:
                budget.take(rows_of_shape(shape), str(path), "its header announces")
            declared = math.prod(shape) * dtype.itemsize
            held = path.stat().st_size - f.tell()
            if declared > held:
                raise NpyRefused(f"{path}: its header announces shape {shape} of {dtype} ({declared:,} bytes), "
                                 f"the file holds {held:,}: truncated or forged")
            f.seek(0)
            try:
                return np.load(f, allow_pickle=False)
            except (ValueError, EOFError) as exc:
                raise NpyRefused(f"{path}: not a readable .npy file ({exc})") from None
        if dtype != np.dtype(object):
            raise NpyRefused(f"{path}: dtype {dtype} mixes numbers and Python objects; expected an array of numbers")
        try:
            arr = _NumericArrayUnpickler(f, budget, str(path)).load()
        except RowLimitError:
            raise
        except NpyRefused as exc:
            raise NpyRefused(f"{path}: refused, nothing in it was run: {exc}; a .npy event file may hold only "
                             f"arrays of numbers") from None
        except Exception as exc:  # a damaged pickle: truncated, bad opcode, wrong types
            raise NpyRefused(f"{path}: not a readable .npy object array ({type(exc).__name__}: {exc})") from None
    if type(arr) is not np.ndarray or arr.dtype != np.dtype(object) or arr.shape != shape:
        raise NpyRefused(f"{path}: the pickle is not the object array of shape {shape} its header announces")
    return arr
