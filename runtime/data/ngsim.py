"""The public NGSIM I-80 event files and where the project reads them.

The files are never committed: ``cf-data download`` fetches them from the URLs below
and checks the sha256 (see data/README.md); CI links them from ../shared/ngsim.

A file in the data folder that bears one of these names is checked against its sha256
again whenever it is loaded (``published_file_problem``), not only at download: a file
replaced or edited there after the download is refused, whatever it holds. The check is
cached per file by path, size and modification time (and inode), inside the process only:
a cache kept on disk could be planted beside the file it vouches for, and hashing both
files takes milliseconds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from runtime.common import atomic

DATA_DIR_ENV = "CF_DATA_DIR"
"""Environment variable that overrides where the NGSIM files are read and written."""


@dataclass(frozen=True)
class RemoteFile:
    name: str
    url: str
    sha256: str
    events: int


NGSIM_FILES: tuple[RemoteFile, ...] = (
    RemoteFile(
        "testSet.mat",
        "https://github.com/MeixinZhu/Velocity_control/raw/master/testSet.mat",
        "1a0620c5943e4812edafd28caa6a1a376582e088e42d5003329435d793ca6dd3",
        403,
    ),
    RemoteFile(
        "val_NGSIM.npy",
        "https://github.com/MeixinZhu/TransFollower/raw/main/data/raw_data/val_NGSIM.npy",
        "d2314156f627404d4f23cae4fffc1bf495a7365ddb9dfa07b60b505cc7328f28",
        201,
    ),
)
DISTINCT_EVENTS = 557
"""403 + 201 events, 47 of them in both files."""


def default_data_dir() -> Path:
    """$CF_DATA_DIR, else ./data/ngsim, else data/ngsim of the source checkout."""
    env = os.environ.get(DATA_DIR_ENV)
    if env:
        return Path(env)
    cwd = Path.cwd() / "data" / "ngsim"
    if cwd.is_dir():
        return cwd
    checkout = Path(__file__).resolve().parents[2] / "data" / "ngsim"
    return checkout if checkout.is_dir() else cwd


_VERIFIED: dict[tuple[str, int, int, int], str] = {}
"""(absolute path, size, mtime_ns, inode) -> the sha256 found for that file."""


def published_file(path: str | Path, data_dir: Path | None = None) -> RemoteFile | None:
    """The NGSIM file ``path`` stands for when it lies in the data folder under a published name."""
    path = Path(path)
    remote = next((f for f in NGSIM_FILES if f.name == path.name), None)
    if remote is None:
        return None
    folder = (data_dir or default_data_dir()).resolve()
    # the folder is resolved, the file is not: a link in the data folder is still checked
    return remote if path.absolute().parent.resolve() == folder else None


def published_file_problem(path: str | Path, data_dir: Path | None = None) -> str | None:
    """What is wrong with a published file in the data folder (its sha256), or None.

    None as well for any other file: the user's own event files are not checked.
    """
    remote = published_file(path, data_dir)
    if remote is None:
        return None
    path = Path(path)
    st = path.stat()
    key = (str(path.absolute()), st.st_size, st.st_mtime_ns, st.st_ino)
    digest = _VERIFIED.get(key)
    if digest is None:
        digest = _VERIFIED[key] = atomic.sha256_file(path)
    if digest == remote.sha256:
        return None
    return (f"{path}: sha256 {digest[:12]}... is not the published {remote.name}'s ({remote.sha256[:12]}...): "
            f"the file was changed or replaced after download; run `cf-data download` to fetch the verified "
            f"file again, or keep your own events outside {path.parent} and pass them with --events")


def default_event_files(data_dir: Path | None = None) -> list[Path]:
    """The NGSIM files present in the data folder (empty list when none are there)."""
    d = data_dir or default_data_dir()
    return [d / f.name for f in NGSIM_FILES if (d / f.name).is_file()]


def require_event_files(data_dir: Path | None = None) -> list[Path]:
    """The NGSIM files, or a clear error that says how to get them."""
    d = data_dir or default_data_dir()
    files = default_event_files(d)
    if len(files) < len(NGSIM_FILES):
        missing = [f.name for f in NGSIM_FILES if not (d / f.name).is_file()]
        raise FileNotFoundError(
            f"NGSIM event files missing in {d}: {', '.join(missing)}. "
            f"Run `cf-data download` (or set {DATA_DIR_ENV}), or pass --events FILE."
        )
    return files
