"""The public NGSIM I-80 event files and where the project reads them.

The files are never committed: ``cf-data download`` fetches them from the URLs below
and checks the sha256 (see data/README.md); CI links them from ../shared/ngsim.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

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
