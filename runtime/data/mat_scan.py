"""The sizes a MATLAB v5 ``.mat`` file declares, read before scipy loads it.

scipy's ``loadmat`` unpacks a compressed variable whole: a 622 KB file holding one
compressed cell of ``zeros((20_000_000, 4))`` becomes 640 MB, and several copies of it on
the way (3.7 GiB). :func:`scan_mat_rows` walks the file's data elements instead, the way
the format describes them (MathWorks, "MAT-File Format", R2024a, chapter 1: an 8-byte tag
(type, byte count) or a small element packed into the tag; ``miMATRIX`` = array flags,
dimensions, name, then the data or the nested cells), through a streaming zlib decoder that
keeps at most ``CHUNK_BYTES`` unpacked. It hands each numeric array's dimensions to a
:class:`runtime.data.budget.RowBudget` *before* reading the array's data, so a file over
the limit is refused after unpacking a few headers.

Files that are not v5 (v4, v7.3 / HDF5) are left to scipy.
"""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path
from typing import BinaryIO

from runtime.data.budget import RowBudget, rows_of_shape

CHUNK_BYTES = 1 << 16
"""Most bytes read or unpacked at a time while skipping data."""
HEADER_BYTES = 128
MI_INT8, MI_INT32, MI_UINT32, MI_MATRIX, MI_COMPRESSED = 1, 5, 6, 14, 15
MX_CELL, MX_STRUCT, MX_OBJECT, MX_SPARSE = 1, 2, 3, 5
MX_NUMERIC = frozenset(range(6, 16))
"""double, single, int8 ... uint64: the classes whose data is an array of numbers."""
MX_CHAR = 4
MAX_DIMS = 32
MAX_DEPTH = 16
"""Nesting of cells and structs followed; deeper is refused (no event file nests)."""


class MatScanError(ValueError):
    """The file's structure is not the MAT v5 format's."""


class _Stream:
    """Bytes read in order, with a position, from a file or from a zlib stream inside it."""

    def __init__(self, f: BinaryIO, compressed_bytes: int | None = None) -> None:
        self._f = f
        self.pos = 0
        self._left = compressed_bytes
        self._z = zlib.decompressobj() if compressed_bytes is not None else None
        self._buf = b""

    def _more(self, want: int) -> bytes:
        if self._z is None:
            return self._f.read(want)
        out = b""
        while not out:
            if self._z.unconsumed_tail:
                data = self._z.unconsumed_tail
            elif self._left:
                data = self._f.read(min(CHUNK_BYTES, self._left))
                if not data:
                    return b""
                self._left -= len(data)
            else:
                return b""
            out = self._z.decompress(data, max(want, 1))
            if self._z.eof:
                self._left = 0
        return out

    def read(self, n: int) -> bytes:
        while len(self._buf) < n:
            more = self._more(min(CHUNK_BYTES, n - len(self._buf)))
            if not more:
                raise MatScanError("ends inside a data element")
            self._buf += more
        out, self._buf = self._buf[:n], self._buf[n:]
        self.pos += n
        return out

    def at_end(self) -> bool:
        if self._buf:
            return False
        self._buf = self._more(8)
        return not self._buf

    def skip(self, n: int) -> None:
        while n > 0:
            step = min(n, CHUNK_BYTES)
            self.read(step)
            n -= step


def _tag(s: _Stream, order: str) -> tuple[int, int, bytes | None]:
    """(type, byte count, the data of a small element or None)."""
    raw = s.read(8)
    mdtype, nbytes = struct.unpack(order + "II", raw)
    if mdtype >> 16:  # small data element: type and count in the first word, data in the second
        return mdtype & 0xFFFF, mdtype >> 16, raw[4:4 + (mdtype >> 16)]
    return mdtype, nbytes, None


def _element(s: _Stream, order: str) -> tuple[int, bytes]:
    """A whole small sub-element (flags, dimensions, names), padded to 8 bytes."""
    mdtype, nbytes, small = _tag(s, order)
    if small is not None:
        return mdtype, small
    if nbytes > CHUNK_BYTES:
        raise MatScanError(f"a header element of {nbytes} bytes")
    data = s.read(nbytes)
    s.skip(-nbytes % 8)
    return mdtype, data


def _matrix(s: _Stream, order: str, nbytes: int, budget: RowBudget, where: str, depth: int) -> None:
    """One miMATRIX of ``nbytes`` (its tag read): count its numbers, recurse into cells."""
    if nbytes == 0:
        return  # an empty cell
    if depth > MAX_DEPTH:
        raise MatScanError(f"cells or structs nested deeper than {MAX_DEPTH}")
    end = s.pos + nbytes
    kind, flags = _element(s, order)
    if kind != MI_UINT32 or len(flags) < 4:
        raise MatScanError("an array without its array flags")
    mx_class = struct.unpack(order + "I", flags[:4])[0] & 0xFF
    kind, dims_raw = _element(s, order)
    if kind != MI_INT32 or len(dims_raw) % 4 or not 0 < len(dims_raw) // 4 <= MAX_DIMS:
        raise MatScanError("an array without its dimensions")
    dims = struct.unpack(order + f"{len(dims_raw) // 4}i", dims_raw)
    if any(d < 0 for d in dims):
        raise MatScanError(f"negative dimensions {dims}")
    _element(s, order)  # the name
    if mx_class in MX_NUMERIC or mx_class == MX_CHAR:
        budget.take(rows_of_shape(dims), where, "declares")
    elif mx_class == MX_CELL:
        for _ in range(math.prod(dims)):
            mdtype, sub, small = _tag(s, order)
            if mdtype != MI_MATRIX or small is not None:
                raise MatScanError("a cell that is not an array")
            _matrix(s, order, sub, budget, where, depth + 1)
    elif mx_class in (MX_STRUCT, MX_OBJECT):
        if mx_class == MX_OBJECT:
            _element(s, order)  # the class name
        _, length = _element(s, order)
        _, names = _element(s, order)
        width = struct.unpack(order + "i", length[:4])[0] if len(length) >= 4 else 0
        fields = len(names) // width if width > 0 else 0
        for _ in range(math.prod(dims) * fields):
            mdtype, sub, small = _tag(s, order)
            if mdtype != MI_MATRIX or small is not None:
                raise MatScanError("a struct field that is not an array")
            _matrix(s, order, sub, budget, where, depth + 1)
    if s.pos > end:
        raise MatScanError("an array longer than its element")
    s.skip(end - s.pos)  # the data (numbers, sparse indices, anything else) unread


def scan_mat_rows(path: str | Path, budget: RowBudget) -> None:
    """Count the rows every numeric array of a v5 ``.mat`` file declares into ``budget``
    (``RowLimitError`` over the limit, ``MatScanError`` for a file that breaks the format),
    without keeping any array's data. A file of another version is not scanned."""
    path = Path(path)
    with open(path, "rb") as f:
        header = f.read(HEADER_BYTES)
        if len(header) < HEADER_BYTES or header[126:128] not in (b"IM", b"MI") or header[:4] == b"\x89HDF":
            return  # not v5: v4 (no header) or v7.3 (HDF5); scipy reads or refuses those
        order = "<" if header[126:128] == b"IM" else ">"
        if struct.unpack(order + "H", header[124:126])[0] != 0x0100:
            return  # v7.3 writes 0x0200 here: an HDF5 file, which scipy does not read
        top = _Stream(f)
        while not top.at_end():
            mdtype, nbytes, small = _tag(top, order)
            if small is not None:
                continue
            start = f.tell() - len(top._buf)
            if mdtype == MI_COMPRESSED:
                inner = _Stream(f, nbytes)
                kind, sub, small = _tag(inner, order)
                if kind == MI_MATRIX and small is None:
                    _matrix(inner, order, sub, budget, str(path), 0)
                top = _Stream(f)
                f.seek(start + nbytes)
            elif mdtype == MI_MATRIX:
                _matrix(top, order, nbytes, budget, str(path), 0)
                top.skip(-nbytes % 8)
            else:
                top.skip(nbytes + (-nbytes % 8))
