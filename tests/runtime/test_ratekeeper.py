"""Ratekeeper: drift-free deadlines, lag and overruns, tested with a fake clock (no timed asserts)."""

from __future__ import annotations

import pytest

from runtime.ratekeeper import Ratekeeper


class FakeClock:
    """A clock that only moves when the test (work) or the ratekeeper (sleep) moves it."""

    def __init__(self, t0: float = 1000.0) -> None:
        self.t = t0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0
        self.sleeps.append(s)
        self.t += s

    def work(self, s: float) -> None:
        self.t += s


def test_deadlines_advance_by_exactly_one_period_no_drift():
    clk = FakeClock()
    rk = Ratekeeper(10.0, clock=clk, sleep=clk.sleep, spin_s=0.0)
    t0 = rk.start_s
    # uneven work each frame: the wake-up times must still sit on the grid t0 + k * 0.1
    works = [0.013, 0.071, 0.002, 0.099, 0.05] * 200
    for k, w in enumerate(works, start=1):
        clk.work(w)
        assert rk.keep_time() is False
        assert clk.t == pytest.approx(t0 + k * 0.1, abs=1e-9)
    assert rk.frame == len(works)
    assert rk.overruns == 0
    # the grid after 1000 frames is still exact: no accumulated drift
    assert rk.next_deadline_s == pytest.approx(t0 + (len(works) + 1) * 0.1, abs=1e-9)


def test_overrun_is_reported_and_the_grid_is_kept():
    clk = FakeClock()
    rk = Ratekeeper(10.0, clock=clk, sleep=clk.sleep, spin_s=0.0)
    t0 = rk.start_s
    clk.work(0.25)  # frame 1 takes 2.5 periods
    assert rk.keep_time() is True
    assert rk.remaining_s == pytest.approx(-0.15)
    assert rk.lag_s == pytest.approx(0.15)
    assert not clk.sleeps  # no sleep when late
    clk.work(0.01)  # frame 2: deadline t0 + 0.2 already passed too -> catch up without sleeping
    assert rk.keep_time() is True
    clk.work(0.01)  # frame 3: deadline t0 + 0.3, now at t0 + 0.27 -> on time again
    assert rk.keep_time() is False
    assert clk.t == pytest.approx(t0 + 0.3)
    assert rk.overruns == 2


def test_as_fast_as_possible_never_sleeps_and_counts_frames():
    clk = FakeClock()
    rk = Ratekeeper(None, clock=clk, sleep=clk.sleep)
    for _ in range(100):
        clk.work(0.5)
        assert rk.keep_time() is False
    assert rk.frame == 100 and rk.overruns == 0 and not clk.sleeps and not rk.realtime


def test_spin_sleeps_coarsely_then_reaches_the_deadline():
    clk = FakeClock()
    # the fake clock advances on each read while spinning, like real time does
    reads = {"n": 0}

    def clock() -> float:
        reads["n"] += 1
        clk.t += 1e-5
        return clk.t

    rk = Ratekeeper(10.0, clock=clock, sleep=clk.sleep, spin_s=0.002)
    deadline = rk.next_deadline_s
    rk.keep_time()
    assert clk.sleeps and clk.sleeps[0] < 0.1 - 0.002 + 1e-6  # stopped sleeping 2 ms early
    assert clk.t >= deadline  # and spun up to the deadline
    assert clk.t - deadline < 1e-4


def test_real_clock_smoke():
    rk = Ratekeeper(200.0)  # 5 ms period, a handful of frames: checks only that it runs
    for _ in range(3):
        rk.keep_time()
    assert rk.frame == 3


@pytest.mark.parametrize("rate", [0.0, -1.0])
def test_bad_rate_rejected(rate):
    with pytest.raises(ValueError):
        Ratekeeper(rate)


@pytest.mark.parametrize("priority", [0, 100])
def test_realtime_priority_range_checked(priority):
    from runtime.ratekeeper import set_realtime_priority

    with pytest.raises(ValueError):
        set_realtime_priority(priority)
