"""Output paths checked before the work: every command's one check of where it will write.

A command calls :func:`check_outputs` once, after parsing its options and before any work
(loading data, training, a run), with every file and folder it will write and every file it
reads. A refusal is an :class:`OutputPathError`: one line naming the option and the path,
which the command prints and exits with status 2. The rules:

* a file output is not a folder, not a device or FIFO (an atomic rename would replace the
  node), and not a symbolic link (written neither through nor over: name the file itself);
* its folder exists and is writable, or the nearest folder that exists is (the missing ones
  are created when the file is written, as ``runtime.common.atomic`` does);
* it is not the same file as an input (``cf-export --out X --checkpoint X`` would replace
  the checkpoint by the model), through links and hard links alike, and no two outputs are
  the same file;
* a folder output (``--figures DIR``) is a folder, or can be created, and is writable.

:func:`describe_error` turns an ``OSError`` of a write that failed anyway (a full disk) into
the same kind of one line.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Union

PathLike = Union[str, os.PathLike]
Inputs = Mapping[str, Union[PathLike, Iterable[PathLike], None]]


class OutputPathError(ValueError):
    """An output path that must not or cannot be written: one line naming the option."""


def _nearest_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if os.path.lexists(candidate):
            return candidate
    return Path(".")


def _check_folder(option: str, shown: PathLike, folder: Path) -> None:
    """``folder`` (which will hold the output) exists or can be created, and is writable."""
    existing = _nearest_existing(folder)
    if not existing.is_dir():
        raise OutputPathError(f"{option}: {shown}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputPathError(f"{option}: {shown}: folder {existing} is not writable")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # hard links and links to it included
    except OSError:  # one of them does not exist (yet)
        return os.path.realpath(a) == os.path.realpath(b)


def _check_file(option: str, path: Path) -> None:
    if not str(path):
        raise OutputPathError(f"{option}: empty path")
    if path.is_symlink():
        raise OutputPathError(f"{option}: {path}: is a symbolic link (to {os.readlink(path)}); refusing to write "
                              f"through or over it: give the file's own path")
    if path.is_dir():
        raise OutputPathError(f"{option}: {path}: is a folder, not a file")
    if path.exists() and not path.is_file():
        raise OutputPathError(f"{option}: {path}: exists and is not a regular file (a device, FIFO or socket)")
    _check_folder(option, path, path.parent)


def _input_paths(inputs: Inputs) -> list[tuple[str, Path]]:
    out: list[tuple[str, Path]] = []
    for option, value in inputs.items():
        if value is None:
            continue
        values = [value] if isinstance(value, (str, os.PathLike)) else list(value)
        out.extend((option, Path(v)) for v in values if v is not None)
    return out


def check_outputs(files: Mapping[str, PathLike | None] | None = None, *,
                  folders: Mapping[str, PathLike | None] | None = None, inputs: Inputs | None = None) -> None:
    """Raise :class:`OutputPathError` unless every output can be written without harm.

    ``files`` and ``folders`` map an option (``"--json"``) to the path it names (None: not
    given); ``inputs`` maps an option to the file(s) it reads. Nothing is created.
    """
    given = [(option, Path(p)) for option, p in (files or {}).items() if p is not None]
    for option, path in given:
        _check_file(option, path)
    for option, folder in (folders or {}).items():
        if folder is None:
            continue
        folder = Path(folder)
        if os.path.lexists(folder) and not folder.is_dir():
            raise OutputPathError(f"{option}: {folder}: is not a folder")
        _check_folder(option, folder, folder)
    read = _input_paths(inputs or {})
    for option, path in given:
        for in_option, in_path in read:
            if _same_file(path, in_path):
                raise OutputPathError(f"{option}: {path}: is the same file as {in_option} {in_path}; writing it "
                                      f"would destroy the input")
    for i, (option, path) in enumerate(given):
        for other, other_path in given[i + 1:]:
            if _same_file(path, other_path):
                raise OutputPathError(f"{option} and {other}: both name {path}; give each output its own file")


def describe_error(exc: BaseException) -> str:
    """One line for a failed write or read: ``PATH: reason`` for an OSError, else its first line."""
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror}" if where else exc.strerror
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
