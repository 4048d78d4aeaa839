"""What every command's ``main`` shares: stop signals and one-line errors.

    def main(argv=None) -> int:
        args = build_parser().parse_args(argv)
        return run_command("cf-eval", lambda: _main(args), errors=(EventDataError,))

Inside :func:`run_command` SIGTERM and SIGHUP end the work like Ctrl-C
(``runtime.common.os_signals``); an interrupt the body does not handle itself prints one line and
exits with 128 + the signal's number. A :class:`UsageError` (what a command raises for bad input
it finds itself), the error classes given, an
``runtime.common.output_paths.OutputPathError`` and any ``OSError`` (a full disk, a file that vanished)
print one line, ``PROG: error: ...``, and exit with status 2: never a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from runtime.common.os_signals import exit_status, signal_name, stop_on_signals
from runtime.common.output_paths import OutputPathError, describe_error

EXIT_USAGE = 2
"""The status of every user-facing error (bad input, an output that cannot be written)."""


class UsageError(Exception):
    """Bad input a command found itself (an option, a file): one line naming it, exit status 2."""


def fail(prog: str, exc: BaseException | str) -> int:
    """Print ``PROG: error: <one line>`` on stderr; return :data:`EXIT_USAGE`."""
    print(f"{prog}: error: {exc if isinstance(exc, str) else describe_error(exc)}", file=sys.stderr)
    return EXIT_USAGE


def run_command(prog: str, body: Callable[[], int], errors: tuple[type[BaseException], ...] = (),
                interrupted_note: str = "stopped before its results were written") -> int:
    """``body()``'s exit status, with stop signals and errors handled as the module says."""
    with stop_on_signals():
        try:
            return int(body() or 0)
        except KeyboardInterrupt as exc:
            print(f"{prog}: interrupted ({signal_name(exc)}); {interrupted_note}", file=sys.stderr)
            return exit_status(exc)
        except (UsageError, OutputPathError, OSError, *errors) as exc:
            return fail(prog, exc)
