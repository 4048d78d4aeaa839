"""`cf-data download` against a real HTTP server on 127.0.0.1 (no internet needed).

The server serves copies of the shared NGSIM files from a temporary folder; a second
folder serves a corrupted copy, which must be rejected and leave nothing on disk.
"""

from __future__ import annotations

import functools
import http.server
import shutil
import socket
import threading
from pathlib import Path

import pytest

from runtime.data.cli import main
from runtime.data.download import DownloadError, download_files, sha256_file
from runtime.data.ngsim import NGSIM_FILES, require_event_files


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # keep the test output clean
        pass


@pytest.fixture
def serve():
    """serve(folder) -> base URL of a real HTTP server on 127.0.0.1 serving that folder."""
    servers = []

    def start(folder: Path) -> str:
        handler = functools.partial(_QuietHandler, directory=str(folder))
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return f"http://127.0.0.1:{server.server_address[1]}/"

    yield start
    for server in servers:
        server.shutdown()
        server.server_close()


@pytest.fixture
def mirror(tmp_path, ngsim_files) -> Path:
    folder = tmp_path / "mirror"
    folder.mkdir()
    for f in ngsim_files:
        shutil.copyfile(f, folder / f.name)
    return folder


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again when the block ends: connecting is refused


def test_download_verifies_then_skips(tmp_path, mirror, serve, capsys):
    base = serve(mirror)
    dest = tmp_path / "data"
    assert main(["download", "--dest", str(dest), "--base-url", base]) == 0
    assert sorted(p.name for p in dest.iterdir()) == sorted(f.name for f in NGSIM_FILES)  # no temp files
    for f in NGSIM_FILES:
        assert sha256_file(dest / f.name) == f.sha256
    assert require_event_files(dest) == [dest / f.name for f in NGSIM_FILES]
    assert "2 downloaded" in capsys.readouterr().out

    # Second run: nothing fetched, even with the server gone.
    results = download_files(dest, base_url=f"http://127.0.0.1:{_closed_port()}/", progress=False, log=lambda _: None)
    assert [r.status for r in results] == ["already verified"] * len(NGSIM_FILES)
    assert main(["download", "--dest", str(dest), "--base-url", base]) == 0
    out = capsys.readouterr().out
    assert out.count("already verified") == len(NGSIM_FILES) and "0 downloaded" in out


def test_wrong_local_file_is_downloaded_again(tmp_path, mirror, serve):
    dest = tmp_path / "data"
    dest.mkdir()
    first = NGSIM_FILES[0]
    (dest / first.name).write_bytes(b"not the file")
    results = download_files(dest, base_url=serve(mirror), progress=False, log=lambda _: None)
    assert [r.status for r in results] == ["downloaded"] * len(NGSIM_FILES)
    assert sha256_file(dest / first.name) == first.sha256


def test_corrupted_copy_is_rejected_and_not_left_on_disk(tmp_path, mirror, serve, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in NGSIM_FILES:
        data = bytearray((mirror / f.name).read_bytes())
        data[len(data) // 2] ^= 0xFF  # one flipped byte
        (bad / f.name).write_bytes(bytes(data))
    dest = tmp_path / "data"
    with pytest.raises(DownloadError, match="sha256 .* does not match the expected"):
        download_files(dest, base_url=serve(bad), progress=False, log=lambda _: None)
    assert list(dest.iterdir()) == []  # neither the file nor a temporary file

    assert main(["download", "--dest", str(dest), "--base-url", serve(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cf-data download: error: ") and "does not match" in err and "\n" not in err
    assert list(dest.iterdir()) == []


def test_missing_file_on_server_is_an_http_error(tmp_path, serve, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    dest = tmp_path / "data"
    assert main(["download", "--dest", str(dest), "--base-url", serve(empty)]) == 2
    err = capsys.readouterr().err
    assert "HTTP 404" in err and "are you offline?" in err
    assert list(dest.iterdir()) == []


def test_unreachable_server_gives_the_offline_message(tmp_path, capsys):
    dest = tmp_path / "data"
    url = f"http://127.0.0.1:{_closed_port()}/"
    assert main(["download", "--dest", str(dest), "--base-url", url, "--timeout-s", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert f"could not reach {url}{NGSIM_FILES[0].name}" in err
    assert "are you offline? You can also copy the files into" in err and str(dest) in err
    assert "CF_DATA_DIR" in err
    assert list(dest.iterdir()) == []


@pytest.mark.parametrize(
    "bad, option",
    [
        (["--timeout-s", "-1"], "--timeout-s"),
        (["--timeout-s", "0"], "--timeout-s"),
        (["--timeout-s", "nan"], "--timeout-s"),
        (["--timeout-s", "inf"], "--timeout-s"),
        (["--timeout-s", "1e300"], "--timeout-s"),
        (["--base-url", "notaurl"], "--base-url"),
        (["--base-url", ""], "--base-url"),
        (["--base-url", "http://[::1"], "--base-url"),
        (["--base-url", "http://127.0.0.1:99999/"], "--base-url"),
        (["--base-url", "ftp://127.0.0.1/"], "--base-url"),
        (["--dest", "FILE"], "--dest"),
        (["--dest", "FILE/sub"], "--dest"),
    ],
)
def test_bad_download_options_are_one_line_before_any_fetch(tmp_path, mirror, serve, capsys, bad, option):
    """Every option is checked before anything is fetched: one line naming it, exit 2, nothing written."""
    a_file = tmp_path / "FILE"
    a_file.write_text("a file, not a folder")
    bad = [str(tmp_path / b) if b.startswith("FILE") else b for b in bad]
    dest = tmp_path / "data"
    args = {"--dest": str(dest), "--base-url": serve(mirror), "--timeout-s": "5"}
    args.update(dict(zip(bad[::2], bad[1::2])))
    assert main(["download", *[x for kv in args.items() for x in kv]]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"cf-data download: error: {option}"), err
    assert not dest.exists()
    assert a_file.read_text() == "a file, not a folder"
