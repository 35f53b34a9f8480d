"""SIGINT / SIGTERM as a request to stop, honoured at every stage of a run.

:class:`SignalGuard` replaces the handlers of SIGINT and SIGTERM (main thread only) by one
that only records the first signal (its kind and time) and counts them: no exception is
raised inside library code (a ``KeyboardInterrupt`` raised in a JAX callback or a C call
can be swallowed, or leave the drives on). Every stage polls :meth:`SignalGuard.pending`:
the command line between its set-up steps, the drive between its bus transactions
(connect, enable), the loop at every period, the safe stop at every period of its hold.

Where nothing polls (a law or a device call stuck in Python code), the signals pile up: the
:data:`ESCALATE_AFTER`-th raises ``KeyboardInterrupt`` where the program is, and the loop's own
safe stop (pretension, torque off) runs from there. A call stuck in C holding the interpreter
lock sees no Python handler at all: the drives' bus watchdog is the stop then.
"""

from __future__ import annotations

import signal
import threading
import time

#: The signal (SIGINT or SIGTERM, counted together) that interrupts where the program is.
ESCALATE_AFTER = 3

#: Exit status of a run stopped by a signal: 128 + signal number (shells' convention).
EXIT_CODES = {"keyboard_interrupt": 128 + signal.SIGINT, "sigterm": 128 + signal.SIGTERM}


class SignalGuard:
    """Records SIGINT/SIGTERM while installed (a context manager; nests by sharing)."""

    def __init__(self):
        self.kind: str | None = None
        self.time: float | None = None
        self.count = 0
        self._old = None

    def _handler(self, signum, frame):
        self.count += 1
        if self.kind is None:
            self.kind = "sigterm" if signum == signal.SIGTERM else "keyboard_interrupt"
            self.time = time.monotonic()
        if self.count == ESCALATE_AFTER:  # nothing polled the first ones: the program is stuck
            raise KeyboardInterrupt(f"{self.count} signals without a stop: interrupted where the program was")

    def install(self) -> bool:
        """Install the handlers (main thread only); returns whether they were installed."""
        if self._old is not None or threading.current_thread() is not threading.main_thread():
            return False
        self._old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in self._old:
            signal.signal(s, self._handler)
        return True

    def restore(self) -> None:
        """Put the previous handlers back."""
        if self._old is not None:
            for s, h in self._old.items():
                signal.signal(s, h)
            self._old = None

    def pending(self) -> bool:
        """Whether a stop was asked for."""
        return self.kind is not None

    @property
    def exit_code(self) -> int | None:
        """130 (SIGINT) or 143 (SIGTERM), ``None`` without a signal."""
        return EXIT_CODES.get(self.kind) if self.kind else None

    def __enter__(self):
        self._installed_here = self.install()
        return self

    def __exit__(self, *exc):
        if self._installed_here:
            self.restore()
        return False
