"""The memory budget of the event readers: rows counted before anything is allocated.

A small file can announce a huge array: a ``.npy`` header of shape (1, 1e9, 4), a
compressed ``.mat`` cell of 20 million zero rows (622 KB on disk, 640 MB unpacked), a
Parquet file of 100 million constant rows (2.7 MB), an object ``.npy`` that references one
array two thousand times. Every reader therefore counts the rows its input declares, or
would expand to, from what it can read without allocating them (a header, a directory, the
Parquet metadata, the shapes in a pickle or a MATLAB stream) and refuses the file, with one
line, once the count passes the limit. A repeated reference counts every time: each becomes
an event of its own.

A *row* is one time step: 4 numbers of an event matrix (spacing, follower speed, relative
speed, leader speed), or one line of the tidy table. The limit is per command (all its
files together): ``MAX_ROWS_DEFAULT``, else ``$CF_MAX_ROWS``, else the command's
``--max-rows``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

MAX_ROWS_DEFAULT = 10_000_000
"""Ten million steps: 11.6 days of driving at 10 Hz, about 75 times the published NGSIM events
(134,072 distinct steps), and 320 MB as float64 matrices (a few times that while loading)."""
MAX_ROWS_ENV = "CF_MAX_ROWS"
"""The environment variable that sets the default limit of every command."""
VALUES_PER_ROW = 4
"""The numbers of one step of an event matrix (``runtime.data.events.COLUMNS``)."""


class RowLimitError(ValueError):
    """An input declares more rows than the limit allows: one line naming the file."""


def parse_max_rows(text: str) -> int:
    """A row limit written as a positive integer (``10000000`` or ``1e7``); ValueError otherwise."""
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"expected a positive whole number of rows, got {text!r}") from None
    if not (math.isfinite(value) and value >= 1 and value == int(value)):
        raise ValueError(f"expected a positive whole number of rows, got {text!r}")
    return int(value)


def add_max_rows_argument(parser) -> None:
    """The ``--max-rows N`` option of a command that reads event files (``args.max_rows``;
    None: ``default_max_rows()``)."""
    parser.add_argument("--max-rows", type=_max_rows_arg, metavar="N",
                        help=f"refuse event files that declare more than N rows (time steps) in all, before "
                             f"loading them; repeated references in a file count every time (default: "
                             f"${MAX_ROWS_ENV}, else {MAX_ROWS_DEFAULT:,})")


def _max_rows_arg(text: str) -> int:
    import argparse

    try:
        return parse_max_rows(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def default_max_rows() -> int:
    """``$CF_MAX_ROWS`` when set (ValueError if it is not a row count), else ``MAX_ROWS_DEFAULT``."""
    text = os.environ.get(MAX_ROWS_ENV)
    if text is None or not text.strip():
        return MAX_ROWS_DEFAULT
    try:
        return parse_max_rows(text)
    except ValueError as exc:
        raise ValueError(f"${MAX_ROWS_ENV}: {exc}") from None


def rows_of_shape(shape: Sequence[int]) -> int:
    """The rows of an array of this shape: its numbers over ``VALUES_PER_ROW``, rounded up
    (an event (T, 4) is T rows, a stack (N, T, 4) N * T, whatever the layout)."""
    return -(-math.prod(int(n) for n in shape) // VALUES_PER_ROW)


@dataclass
class RowBudget:
    """The rows a command may still load; :meth:`take` before each allocation."""

    limit: int
    used: int = 0

    @classmethod
    def of(cls, max_rows: int | None) -> RowBudget:
        return cls(default_max_rows() if max_rows is None else int(max_rows))

    def take(self, rows: int, where: str, what: str = "rows") -> None:
        """Count ``rows`` more; RowLimitError naming ``where`` once the total passes the limit."""
        self.used += int(rows)
        if self.used > self.limit:
            raise RowLimitError(f"{where}: {what} {self.used:,} rows, over the limit of {self.limit:,} "
                                f"(--max-rows, or ${MAX_ROWS_ENV}); refused before loading")
