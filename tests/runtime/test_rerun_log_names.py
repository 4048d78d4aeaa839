"""Recording names cannot collide: two runs that start in the same second without --rrd both
get their runs/<timestamp>.rrd, by exclusive creation (the second is <timestamp>-2.rrd), and
each summary names its own file. A name given with --rrd is replaced, as asked."""

from __future__ import annotations

from runtime.contracts import StepRecord
from runtime.rerun_log import RerunLog, RerunOptions, read_series


def _record(path, unique: bool, speed: float):
    log = RerunLog(RerunOptions(rrd_path=path, unique_name=unique))
    log.log_step(StepRecord(0, speed, speed, 0.0, 30.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0))
    return log


def _speed(path) -> float:
    return float(read_series(path, "speed/follower_mps")[1][0])


def test_two_recordings_of_the_same_default_name_are_both_kept(tmp_path):
    name = tmp_path / "runs" / "20261218T050000Z.rrd"
    first, second = _record(name, True, 11.0), _record(name, True, 22.0)  # both started, as two processes would
    saved = [second.close(), first.close()]
    assert saved == [name, tmp_path / "runs" / "20261218T050000Z-2.rrd"]
    assert _speed(saved[0]) == 22.0 and _speed(saved[1]) == 11.0
    assert sorted(p.name for p in name.parent.iterdir()) == ["20261218T050000Z-2.rrd", "20261218T050000Z.rrd"]


def test_a_given_name_is_replaced(tmp_path):
    name = tmp_path / "mine.rrd"
    _record(name, False, 11.0).close()
    assert _record(name, False, 22.0).close() == name and _speed(name) == 22.0
    assert [p.name for p in tmp_path.iterdir()] == ["mine.rrd"]
