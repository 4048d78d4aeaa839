"""runtime.common.atomic: the one temp-file-then-rename writer."""

from __future__ import annotations

import json
import math
import os
import stat
import sys

import pytest

from runtime.common.atomic import atomic_path, write_bytes_atomic, write_json_atomic, write_text_atomic


def test_writes_and_creates_parent_folders(tmp_path):
    path = tmp_path / "a" / "b" / "out.json"
    assert write_json_atomic(path, {"b": 1, "a": [1.5]}, indent=2, sort_keys=True) == path
    assert path.read_text(encoding="utf-8") == '{\n  "a": [\n    1.5\n  ],\n  "b": 1\n}\n'
    assert write_text_atomic(tmp_path / "t" / "x.txt", "héllo").read_bytes() == "héllo".encode()
    assert write_bytes_atomic(tmp_path / "x.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "t", "x.bin"]


def test_replaces_an_existing_file(tmp_path):
    path = tmp_path / "out.txt"
    path.write_text("old")
    write_text_atomic(path, "new")
    assert path.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_failure_mid_write_keeps_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "out.csv"
    path.write_text("old,complete\n")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(path) as tmp:
            assert tmp.parent == tmp_path and tmp != path
            tmp.write_text("new,half")
            raise RuntimeError("disk full")
    assert path.read_text() == "old,complete\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def test_ctrl_c_mid_write_also_cleans_up(tmp_path):
    path = tmp_path / "out.bin"
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"partial")
            raise KeyboardInterrupt
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_unserialisable_json_leaves_nothing(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("{}\n")
    with pytest.raises(ValueError):
        write_json_atomic(path, {"x": math.nan}, allow_nan=False)
    assert json.loads(path.read_text()) == {}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_concurrent_writers_get_distinct_temp_names(tmp_path):
    path = tmp_path / "out.txt"
    with atomic_path(path) as a, atomic_path(path) as b:
        assert a != b and a.name.startswith(".out.txt.") and a.name.endswith(".tmp")
        a.write_text("a")
        b.write_text("b")
    assert path.read_text() == "a"  # the outer one finished last
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


# Legitimately optional, also in CI: Windows has no POSIX mode bits to compare (CI runs on Linux).
@pytest.mark.skipif(sys.platform == "win32", reason="POSIX permissions")
def test_mode_is_what_open_would_give_not_mkstemps_0600(tmp_path):
    mask = os.umask(0o022)
    os.umask(mask)
    path = write_text_atomic(tmp_path / "out.txt", "x")
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask


def test_a_fifo_or_device_target_is_refused_and_left_as_it_is(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match="not a regular file"):
        write_text_atomic(fifo, "x")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and [p.name for p in tmp_path.iterdir()] == ["pipe"]
    with pytest.raises(IsADirectoryError):
        write_text_atomic(tmp_path, "x")


def test_a_link_at_the_target_is_replaced_never_written_through(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    link = tmp_path / "out.txt"
    link.symlink_to(victim)
    write_text_atomic(link, "new")
    assert victim.read_text() == "keep" and not link.is_symlink() and link.read_text() == "new"


def test_a_failed_write_names_the_target_not_the_temporary_file(tmp_path):
    import errno

    path = tmp_path / "out.png"
    with pytest.raises(OSError) as info:
        with atomic_path(path):
            raise OSError(errno.ENOSPC, "No space left on device")  # as savefig raises it: no file name
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert list(tmp_path.iterdir()) == []
