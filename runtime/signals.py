"""SIGTERM and SIGHUP end a command the way Ctrl-C does.

A service manager stops a process with SIGTERM, a closed terminal or ssh session sends
SIGHUP; by default either kills Python on the spot, so a run ends without its summary and
with its recording unfinished. Inside :func:`stop_on_signals` each of them raises
:class:`Interrupted`, a ``KeyboardInterrupt``, in the main thread, so the one code path
that already handles Ctrl-C (write the summary with ``interrupted: true``, finish the
recording, remove temporary files) handles them too.

    with stop_on_signals():
        try:
            work()
        except KeyboardInterrupt as exc:
            status = exit_status(exc)   # 130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP

A signal that is ignored when the block starts (``nohup`` ignores SIGHUP) stays ignored.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator, Sequence

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Interrupted(KeyboardInterrupt):
    """A stop signal arrived; ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def stop_on_signals(signals: Sequence[signal.Signals] = STOP_SIGNALS) -> Iterator[None]:
    """Within the block, each of ``signals`` raises :class:`Interrupted` in the main thread;
    the previous handlers are restored after it. Outside the main thread (where Python
    cannot install handlers) it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    for sig in signals:
        if signal.getsignal(sig) is signal.SIG_IGN:
            continue  # nohup and friends: ignored on purpose
        previous[sig] = signal.signal(sig, _raise_interrupted)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def signal_name(exc: BaseException) -> str:
    """The name of the signal behind an interrupt (a plain KeyboardInterrupt is SIGINT)."""
    return exc.signal_name if isinstance(exc, Interrupted) else "SIGINT"


def exit_status(what: BaseException | str) -> int:
    """The shell's status for a process ended by a signal (an interrupt, or a signal's name):
    128 + its number (SIGINT: 130, SIGTERM: 143, SIGHUP: 129)."""
    name = what if isinstance(what, str) else signal_name(what)
    return 128 + int(signal.Signals[name])
