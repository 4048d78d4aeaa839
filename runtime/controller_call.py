"""A controller call that the loop can abandon at its deadline.

The loop never runs the controller itself: :class:`ControllerCall` hands the three numbers
to one worker thread and waits for the answer at most the call's budget. A call that has
not answered by then is *abandoned*: the loop goes on at its rate (that period falls back,
``controller_deadline``), and as long as the worker is still inside the abandoned call
every later period falls back too, without calling. When the abandoned call ends at last,
its answer is dropped and the next period calls again. So a controller that computes for
ever (an ONNX ``Loop`` taken only at some gaps, which no load-time probe sees) costs the
run its commands, never its period, and never its stop signals: the main thread waits on
a lock, which a signal interrupts (``runtime.common.os_signals``).

A controller with an ``interrupt()`` method (``OnnxPolicy``: onnxruntime's
``RunOptions.terminate``) is told to stop an abandoned call, so the worker is free again
within a period; one without it is left behind until it returns. At the end of a run
(normally or by an exception, Ctrl-C and SIGTERM included) :meth:`ControllerCall.settle`
interrupts a call still running and waits for it briefly: a process must not exit while
the worker is inside onnxruntime (it aborts).

The hand-over is two bare locks (``_thread.allocate_lock``), the cheapest wake-up Python
has: a controller that answers in time gives the same number it would give called
directly, so commands stay bit-identical; the per-step cost is in ``cf-bench runtime``.
"""

from __future__ import annotations

import _thread
import math
import threading
import time
from collections.abc import Callable

SETTLE_S = 0.5
"""Longest wait at the end of a run for an interrupted call to leave the controller: half of
the second within which a stop signal must have ended the run."""
SETTLE_SLICE_S = 0.01

_ERROR = math.nan
"""The answer of a call that raised (the supervisor falls back on a non-finite command)."""


class ControllerCall:
    """``call(spacing_m, follower_speed_mps, relative_speed_mps, timeout_s)`` through a worker thread.

    ``act_one`` is the controller's one-state method, ``interrupt`` its optional way of
    stopping a call in progress (from another thread). A call returns the raw command (NaN
    when the controller raised), or None when no answer came within ``timeout_s`` (None or
    inf: no limit) or the worker is still inside an abandoned call.
    """

    def __init__(self, act_one: Callable[[float, float, float], float],
                 interrupt: Callable[[], None] | None = None, name: str = "controller") -> None:
        self._act = act_one
        self._interrupt = interrupt
        self._name = name
        self._go = _thread.allocate_lock()
        self._go.acquire()
        self._done = _thread.allocate_lock()
        self._done.acquire()
        self._args: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        self._answer = _ERROR
        self._raised = False
        self._gen = 0
        """Calls handed over."""
        self._served = 0
        """Calls the worker has finished (set after it released ``_done``)."""
        self._busy = False
        """A call was handed over and its answer not yet taken (in flight or abandoned)."""
        self._closing = False
        self._worker: threading.Thread | None = None
        self.errors = 0
        """Calls that raised (and were not abandoned)."""
        self.abandoned = 0
        """Calls given up at their deadline."""
        self.skipped = 0
        """Periods not called because an abandoned call still held the worker."""

    def _serve(self) -> None:
        go, done, act = self._go, self._done, self._act
        while True:
            go.acquire()
            if self._closing:
                return
            gen = self._gen
            try:
                self._answer, self._raised = float(act(*self._args)), False
            except Exception:
                self._answer, self._raised = _ERROR, True
            done.release()
            self._served = gen

    @property
    def in_flight(self) -> bool:
        """A call was handed over and the worker has not finished it (readable from any thread)."""
        return self._served != self._gen

    @property
    def busy(self) -> bool:
        """An abandoned call still holds the worker."""
        if self._busy and self._done.acquire(False):
            self._busy = False  # it ended: its late answer is dropped
        return self._busy

    def __call__(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float,
                 timeout_s: float | None = None) -> float | None:
        if self.busy:
            self.skipped += 1
            return None
        if self._worker is None:
            self._worker = threading.Thread(target=self._serve, name=f"cf-{self._name}", daemon=True)
            self._worker.start()
        self._args = (spacing_m, follower_speed_mps, relative_speed_mps)
        self._gen += 1
        self._busy = True  # before the hand-over: a signal from here on leaves the call marked in flight
        self._go.release()
        if self._done.acquire(True, -1 if timeout_s is None or math.isinf(timeout_s) else timeout_s):
            self._busy = False
            if self._raised:
                self.errors += 1
            return self._answer
        self.abandoned += 1
        if self._interrupt is not None:
            self._interrupt()
        return None

    def settle(self, timeout_s: float = SETTLE_S) -> bool:
        """End a call still in flight (interrupt it, wait up to ``timeout_s``); True when the
        worker is free. Polls in short slices: a take of the answer that a signal cut short
        leaves no lock to wait on, only ``_served``."""
        deadline = time.monotonic() + timeout_s
        asked = False
        while self._busy:
            if self._served == self._gen:
                self._done.acquire(False)  # taken now, or already by the take a signal cut short
                self._busy = False
                break
            if not asked and self._interrupt is not None:
                self._interrupt()
                asked = True
            if self._done.acquire(True, SETTLE_SLICE_S):
                self._busy = False
                break
            if time.monotonic() > deadline:
                return False
        return True

    def close(self) -> None:
        """Settle, then let the worker thread end (a daemon: one left behind in a call that
        never returns does not keep the process alive)."""
        if self.settle() and self._worker is not None:
            self._closing = True
            self._go.release()
            self._worker.join(SETTLE_S)
            self._worker = None
            self._closing = False
