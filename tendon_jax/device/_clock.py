"""Clocks for the control loop: the real monotonic clock and a virtual one for tests."""

from __future__ import annotations

import time


class MonotonicClock:
    """``time.monotonic`` with a deadline sleep: ``sleep`` to just before, then spin.

    ``spin`` [s]: how long before the deadline to stop sleeping and busy-wait (the OS
    sleep overshoots by ~50-100 us on Linux); 0 = sleep only.
    """

    realtime = True

    def __init__(self, spin: float = 2e-4):
        if not spin >= 0:
            raise ValueError(f"spin: must be >= 0 s, got {spin}")
        self.spin = float(spin)

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        while True:
            dt = deadline - time.monotonic()
            if dt <= 0:
                return
            if dt > self.spin:
                time.sleep(dt - self.spin)


class VirtualClock:
    """A clock that moves only when told: ``sleep_until`` jumps to the deadline.

    Runs the loop as fast as possible and deterministically (tests, offline runs).
    ``advance(dt)`` lets a device model time spent (a slow bus, a long computation).
    """

    realtime = False

    def __init__(self, t0: float = 0.0):
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, float(deadline))

    def advance(self, dt: float) -> None:
        if not dt >= 0:
            raise ValueError(f"dt: must be >= 0 s, got {dt}")
        self.t += float(dt)
