"""Fixed-rate pacing of the control loop, after openpilot's ``common/realtime.py`` Ratekeeper.

The next deadline is advanced by exactly one period each frame, so the loop keeps to the
grid ``t0 + k * period`` and never drifts however long a frame's work takes. When a
frame's work outlasts its period the deadline has already passed: ``keep_time`` returns
at once and reports the frame as lagged (an overrun); the following frames run without
sleeping until the loop is back on the grid. The lag is measured and reported, never
hidden by re-basing the grid.

``rate_hz=None`` gives the as-fast-as-possible pacing (no sleeping at all) with the same
frame bookkeeping, so the loop code does not branch on the pacing.

The clock and the sleep are injectable, so the deadline arithmetic is tested with a fake
clock instead of timed assertions.
"""

from __future__ import annotations

import time
from collections.abc import Callable

DEFAULT_SPIN_S = 0.0005
"""Sleep until this long before the deadline, then spin: ``time.sleep`` on a busy Linux
machine often wakes 0.1-1 ms late; spinning the last 0.5 ms costs 0.5 % of one core at 10 Hz."""


class Ratekeeper:
    """Keep a loop at ``rate_hz`` on a monotonic clock (``None``: as fast as possible)."""

    def __init__(
        self,
        rate_hz: float | None,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        spin_s: float | None = None,
    ) -> None:
        """``spin_s=None``: ``DEFAULT_SPIN_S`` on the real clock, 0 on an injected one (a fake
        clock that only sleep() advances would spin forever)."""
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive or None, got {rate_hz}")
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz if rate_hz else 0.0
        self._clock = clock
        self._sleep = sleep
        if spin_s is None:
            spin_s = DEFAULT_SPIN_S if clock is time.perf_counter else 0.0
        self._spin_s = spin_s if rate_hz else 0.0
        self.frame = 0
        """Frames completed (calls of ``keep_time``)."""
        self.start_s = clock()
        self._next_deadline_s = self.start_s + self.period_s
        self.remaining_s = 0.0
        """Time left before the deadline when the last frame's work ended (< 0: overrun)."""
        self.lag_s = 0.0
        """How late the last frame woke up after its deadline (>= 0)."""
        self.overruns = 0

    @property
    def realtime(self) -> bool:
        return self.rate_hz is not None

    @property
    def next_deadline_s(self) -> float:
        return self._next_deadline_s

    def reset(self) -> None:
        """Start a new grid at the current time (between runs, not inside one)."""
        self.start_s = self._clock()
        self._next_deadline_s = self.start_s + self.period_s
        self.frame = 0
        self.overruns = 0

    def monitor_time(self) -> bool:
        """Book the end of a frame's work; True when the work outlasted its deadline."""
        deadline = self._next_deadline_s
        self.remaining_s = deadline - self._clock()
        self._next_deadline_s = deadline + self.period_s
        self.frame += 1
        lagged = self.realtime and self.remaining_s < 0.0
        if lagged:
            self.overruns += 1
        return lagged

    def keep_time(self) -> bool:
        """Wait for the deadline of this frame; True when the frame overran (no wait)."""
        deadline = self._next_deadline_s
        lagged = self.monitor_time()
        if self.realtime and not lagged:
            coarse = self.remaining_s - self._spin_s
            if coarse > 0:
                self._sleep(coarse)
            while self._clock() < deadline:  # the last spin_s, for sub-millisecond wake-up
                pass
        self.lag_s = max(0.0, self._clock() - deadline) if self.realtime else 0.0
        return lagged


def set_realtime_priority(priority: int) -> None:
    """Run this process under SCHED_FIFO at ``priority`` (1-99), like openpilot's
    ``config_realtime_process``: a sleeping 10 Hz loop then preempts ordinary processes on
    wake-up instead of queueing behind them. Needs CAP_SYS_NICE (root, or
    ``sudo setcap cap_sys_nice+ep`` on the interpreter); raises PermissionError otherwise."""
    import os

    if not 1 <= priority <= 99:
        raise ValueError(f"realtime priority must be in 1..99, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        raise OSError("SCHED_FIFO is not available on this platform")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise PermissionError(f"SCHED_FIFO priority {priority} needs CAP_SYS_NICE (run as root or grant it with "
                              "setcap cap_sys_nice+ep on the python binary)") from None
