"""Atomic file writes: a temporary file beside the target, fsync, then ``os.replace``.

A reader (or a crash, or Ctrl-C) sees either the old file or the complete new one, never a
torn one. The one implementation for the whole project; torch-free, so the runtime can use it.

    with atomic_path(out) as tmp:   # any writer that takes a path: savefig, torch.save, pyarrow
        fig.savefig(tmp, format="png")

The temporary name is ``.<name>.<random>.tmp`` in the target's folder: same file system, so the
rename is atomic; unique (``tempfile``), so concurrent writers never clash; hidden and ending in
``.tmp``, so a leftover is easy to spot. It does not keep the target's suffix: writers that pick a
format from the suffix (matplotlib's savefig) must be given the format explicitly.

Nothing is written through a symbolic link: the rename replaces a link at ``path`` itself, never
the file it points to. A target that exists and is not a regular file (a folder, ``/dev/null``, a
FIFO) is refused before anything is written, so a write can never replace a device node.
Commands check their outputs up front with ``runtime.common.output_paths.check_outputs`` (which also refuses
links); these rules hold for every write regardless. :class:`AtomicFile` is the same mechanism
for a writer that outlives a ``with`` block (the Rerun recording).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import stat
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


def _refuse_non_regular(path: Path) -> None:
    """OSError when ``path`` exists as anything a rename must not replace (a link is fine: the
    rename replaces the link, not its target)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))
    if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
        raise OSError(errno.EINVAL, "exists and is not a regular file (a device, FIFO or socket)", str(path))


def _link_new(tmp: Path, path: Path) -> None:
    """Give ``tmp``'s file the name ``path`` only if that name is free (FileExistsError), and
    drop the name ``tmp``. A file system without hard links gets the name reserved by an
    exclusive creation and then replaced."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError:  # EPERM / ENOTSUP: no hard links here
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.replace(tmp, path)
        return
    os.unlink(tmp)


class AtomicFile:
    """A temporary file beside ``path`` that :meth:`commit` moves onto ``path``.

    Parent folders are created. :meth:`discard` (or a failed commit) removes the temporary
    file and leaves ``path`` as it was.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        _refuse_non_regular(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        os.close(fd)
        self.tmp = Path(name)
        """Where the writer writes (created empty, mode 0600 until the commit)."""

    def commit(self, exclusive: bool = False) -> Path:
        """fsync the temporary file and rename it onto ``path``; return ``path``.

        ``exclusive``: never replace a file already at ``path`` (a hard link, which fails when
        the name exists, then the temporary name removed): ``FileExistsError``, and the
        temporary file is kept, so the caller may set another ``path`` and commit again."""
        try:
            _refuse_non_regular(self.path)  # appeared while the writer worked
            os.chmod(self.tmp, _FILE_MODE)
            _fsync(self.tmp)  # data on disk before the rename makes it visible
            if exclusive:
                _link_new(self.tmp, self.path)
            else:
                os.replace(self.tmp, self.path)
        except FileExistsError:
            if not exclusive:
                self.discard()
            raise
        except BaseException:
            self.discard()
            raise
        with contextlib.suppress(OSError):  # make the rename itself durable (POSIX; best effort)
            _fsync(self.path.parent)
        return self.path

    def discard(self) -> None:
        """Remove the temporary file (safe to call twice, and after a commit)."""
        self.tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    Parent folders are created. On any exception (KeyboardInterrupt included) the temporary
    file is removed, ``path`` is left as it was and the exception propagates.
    """
    target = AtomicFile(path)
    try:
        yield target.tmp
    except OSError as exc:
        target.discard()
        _raise_about(exc, target)
    except BaseException:
        target.discard()
        raise
    try:
        target.commit()
    except OSError as exc:
        _raise_about(exc, target)


def _raise_about(exc: OSError, target: AtomicFile) -> None:
    """Re-raise the error of a write to the temporary file as one about the file the caller
    named (``No space left on device: runs/x.json``, not ``.x.json.k2j3.tmp``; a writer's error
    that names no file, such as savefig's, is about the temporary file too)."""
    if exc.filename in (None, str(target.tmp), target.tmp) and exc.errno is not None:
        raise OSError(exc.errno, exc.strerror, str(target.path)) from exc
    raise exc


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


HASH_CHUNK_BYTES = 1 << 16
"""Read size when hashing a file: a file of any size is hashed in constant memory."""


def sha256_file(path: str | Path) -> str:
    """The file's sha256, hex: what a written or downloaded file is checked by."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(HASH_CHUNK_BYTES), b""):
            h.update(chunk)
    return h.hexdigest()
