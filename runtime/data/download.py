"""Fetch the public NGSIM event files, verify their sha256 and write them atomically.

Standard library only (urllib), so the runtime's base install can download its data.
Every file is streamed into a temporary file beside its destination and renamed into
place only once its sha256 matches ``runtime.data.ngsim.NGSIM_FILES``: an interrupted
or corrupted download never leaves a file that a later command could mistake for data.
"""

from __future__ import annotations

import hashlib
import http.client
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from runtime.common.atomic import atomic_path, sha256_file
from runtime.data.ngsim import DATA_DIR_ENV, NGSIM_FILES, RemoteFile, default_data_dir

CHUNK_BYTES = 1 << 16
DEFAULT_TIMEOUT_S = 30.0
"""Socket timeout per connect/read: long enough for a slow link, short enough to fail offline."""


class DownloadError(RuntimeError):
    """A file that could not be fetched or verified; the message says what to do."""


@dataclass(frozen=True)
class DownloadResult:
    name: str
    path: Path
    status: str
    """"already verified" (nothing fetched) or "downloaded"."""
    bytes_fetched: int = 0


def url_for(remote: RemoteFile, base_url: str | None = None) -> str:
    """The file's public URL, or ``base_url/<name>`` for a mirror (tests use a local server)."""
    if base_url is None:
        return remote.url
    return base_url.rstrip("/") + "/" + remote.name


def _offline_message(url: str, reason: object, dest: Path) -> str:
    return (
        f"could not reach {url} ({reason}): are you offline? "
        f"You can also copy the files into {dest} or set {DATA_DIR_ENV}"
    )


def _fetch(url: str, dest: Path, tmp_path: Path, timeout_s: float, progress: bool) -> tuple[str, int]:
    """Stream ``url`` into ``tmp_path``; return (sha256, bytes)."""
    from tqdm import tqdm

    h = hashlib.sha256()
    n = 0
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp, open(tmp_path, "wb") as out:
            total = resp.headers.get("Content-Length")
            with tqdm(
                total=int(total) if total and total.isdigit() else None,
                unit="B",
                unit_scale=True,
                desc=Path(url).name,
                disable=not progress,
                leave=False,
            ) as bar:
                for chunk in iter(lambda: resp.read(CHUNK_BYTES), b""):
                    out.write(chunk)
                    h.update(chunk)
                    n += len(chunk)
                    bar.update(len(chunk))
    except urllib.error.HTTPError as exc:
        raise DownloadError(_offline_message(url, f"HTTP {exc.code} {exc.reason}", dest)) from None
    except urllib.error.URLError as exc:
        raise DownloadError(_offline_message(url, exc.reason, dest)) from None
    except (TimeoutError, ConnectionError, http.client.HTTPException) as exc:  # stalled or cut mid-read
        raise DownloadError(_offline_message(url, exc, dest)) from None
    except (ValueError, OverflowError) as exc:  # a URL urllib cannot parse, a timeout the socket refuses
        raise DownloadError(f"{url}: cannot fetch ({exc})") from None
    return h.hexdigest(), n


def download_file(
    remote: RemoteFile,
    dest: Path,
    base_url: str | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> DownloadResult:
    """Make ``dest/remote.name`` hold the verified file, fetching it only if needed."""
    target = dest / remote.name
    if target.is_file():
        if sha256_file(target) == remote.sha256:
            log(f"{remote.name}: already verified in {dest}")
            return DownloadResult(remote.name, target, "already verified")
        # Kept until a verified copy replaces it: never destroy a file we cannot restore.
        log(f"{remote.name}: present but its sha256 is wrong; downloading it again")
    url = url_for(remote, base_url)
    # Streamed into a temp file beside the target; a wrong hash raises inside, so it is discarded.
    with atomic_path(target) as tmp:
        digest, n = _fetch(url, dest, tmp, timeout_s, progress)
        if digest != remote.sha256:
            raise DownloadError(
                f"{url}: sha256 {digest} does not match the expected {remote.sha256}; "
                f"the download was discarded (nothing written to {target})"
            )
    log(f"{remote.name}: downloaded {n} bytes from {url}, sha256 verified -> {target}")
    return DownloadResult(remote.name, target, "downloaded", n)


def download_files(
    dest: str | Path | None = None,
    files: Sequence[RemoteFile] = NGSIM_FILES,
    base_url: str | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> list[DownloadResult]:
    """Download and verify every file into ``dest`` (default: the project's data folder).

    Raises :class:`DownloadError` on the first file that cannot be fetched or verified;
    files verified before it stay in place.
    """
    dest_dir = Path(dest) if dest is not None else default_data_dir()
    return [download_file(f, dest_dir, base_url, timeout_s, progress, log) for f in files]
