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

Only the first stop signal raises. The ones after it (a service manager that repeats
SIGTERM, Ctrl-C pressed again, five SIGTERMs 10 ms apart) are counted and otherwise
ignored until the block ends: an interrupt raised inside the code that writes the summary
and finishes the recording would lose both and leave the temporary files behind. A process
that must die at once still can: SIGKILL. :func:`finishing` makes the first one wait too,
once a command has its results and only writes them.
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


_FINISHING = -1
"""``_StopOnce.first`` of a block whose command is writing its results: no signal raises."""


class _StopOnce:
    """The handler: raises :class:`Interrupted` for the first stop signal, counts the rest."""

    def __init__(self) -> None:
        self.first: int | None = None
        self.repeated = 0

    def __call__(self, signum: int, frame: object) -> None:
        if self.first is None:
            self.first = signum
            raise Interrupted(signum)
        self.repeated += 1  # already stopping: let the first one's clean-up finish


_active: list[_StopOnce] = []
"""The handlers of the :func:`stop_on_signals` blocks now open, innermost last."""


def finishing() -> None:
    """From here to the end of the :func:`stop_on_signals` block, stop signals are counted and
    ignored: the command has its results and is writing them (a summary, a recording), which a
    signal must not cut short. Outside a block it does nothing."""
    if _active and _active[-1].first is None:
        _active[-1].first = _FINISHING


@contextlib.contextmanager
def stop_on_signals(signals: Sequence[signal.Signals] = STOP_SIGNALS) -> Iterator[None]:
    """Within the block, the first of ``signals`` to arrive raises :class:`Interrupted` in the
    main thread (later ones are ignored); the previous handlers are restored after it. Outside the main thread (where Python
    cannot install handlers) it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    handler = _StopOnce()
    for sig in signals:
        if signal.getsignal(sig) is signal.SIG_IGN:
            continue  # nohup and friends: ignored on purpose
        previous[sig] = signal.signal(sig, handler)
    _active.append(handler)
    try:
        yield
    finally:
        _active.remove(handler)
        for sig, old in previous.items():
            signal.signal(sig, old)


def signal_name(exc: BaseException) -> str:
    """The name of the signal behind an interrupt (a plain KeyboardInterrupt is SIGINT)."""
    return exc.signal_name if isinstance(exc, Interrupted) else "SIGINT"


def exit_status(what: BaseException | str) -> int:
    """The shell's status for a process ended by a signal (an interrupt, or a signal's name):
    128 + its number (SIGINT: 130, SIGTERM: 143, SIGHUP: 129)."""
    name = what if isinstance(what, str) else signal_name(what)
    return 128 + int(signal.Signals[name])
