"""Atomic file writes: a temporary file beside the target, fsync, then ``os.replace``.

A reader (or a crash, or Ctrl-C) sees either the old file or the complete new one, never a
torn one. The one implementation for the whole project; torch-free, so the runtime can use it.

    with atomic_path(out) as tmp:   # any writer that takes a path: savefig, torch.save, pyarrow
        fig.savefig(tmp, format="png")

The temporary name is ``.<name>.<random>.tmp`` in the target's folder: same file system, so the
rename is atomic; unique (``tempfile``), so concurrent writers never clash; hidden and ending in
``.tmp``, so a leftover is easy to spot. It does not keep the target's suffix: writers that pick a
format from the suffix (matplotlib's savefig) must be given the format explicitly.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def _umask() -> int:
    # os.umask can only be read by setting it; do that once, at import, not per write.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()
"""What open() would give a new file; mkstemp makes 0600, which would hide results from others."""


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    Parent folders are created. On any exception (KeyboardInterrupt included) the temporary
    file is removed, ``path`` is left as it was and the exception propagates.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, _FILE_MODE)
        _fsync(tmp)  # data on disk before the rename makes it visible
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable (POSIX; best effort)
        _fsync(path.parent)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; return ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8, exactly as given) to ``path`` atomically; return ``path``."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, obj: Any, **dumps_kwargs: Any) -> Path:
    """Write ``json.dumps(obj, **dumps_kwargs)`` plus a trailing newline atomically; return ``path``.

    The object is serialised before anything touches the disk, so one that cannot be (NaN with
    ``allow_nan=False``, a non-serialisable value) raises without leaving a trace.
    """
    return write_text_atomic(path, json.dumps(obj, **dumps_kwargs) + "\n")
