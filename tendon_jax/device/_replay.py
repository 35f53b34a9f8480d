"""The replay device: a recorded run fed back through the same loop and controller.

Reads a log of this library (``tendon-jax run --log``: ``time_s, theta_deg, ...``) or a
run of the paper's format (``time_s, theta_deg, L1_mm, L2_mm``) and returns, at each
read, theta linearly interpolated at the clock's time since :meth:`enable` (held at
the ends); the commands written are recorded in ``writes`` for comparison with the log.
Use it with a :class:`VirtualClock` to re-run and debug a session offline.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ._base import Device, Reading
from ._clock import VirtualClock


class ReplayDevice(Device):
    """Replays ``theta(t)`` from a CSV run file.

    - ``path``: the CSV (needs ``time_s`` and ``theta_deg`` columns);
    - ``n``: number of links of the robot (for the loop's check);
    - ``clock``: the loop's clock (default a new :class:`VirtualClock`);
    - ``offset``: time [s] of the first loop period in the file's time axis
      (default: the file's first time stamp).

    ``logged_u`` holds the file's ``(u1_N, u2_N)`` columns when present (else ``None``).
    """

    def __init__(self, path, *, n: int = 6, clock=None, offset: float | None = None):
        super().__init__()
        path = Path(path)
        try:
            with path.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
        except FileNotFoundError:
            raise ValueError(f"{path}: no such run file") from None
        if not rows or "time_s" not in rows[0] or "theta_deg" not in rows[0]:
            raise ValueError(f"{path}: a run file needs time_s and theta_deg columns")
        t = np.array([float(r["time_s"]) for r in rows])
        th = np.radians([float(r["theta_deg"]) for r in rows])
        ok = np.isfinite(t) & np.isfinite(th)
        if ok.sum() < 1 or np.any(np.diff(t[ok]) < 0):
            raise ValueError(f"{path}: time_s must be finite and non-decreasing")
        self.times, self.theta = t[ok], th[ok]
        self.logged_u = (
            np.array([[float(r["u1_N"]), float(r["u2_N"])] for r in rows])[ok] if "u1_N" in rows[0] else None
        )
        self.n = int(n)
        self.clock = clock if clock is not None else VirtualClock()
        self.offset = float(self.times[0] if offset is None else offset)
        self.writes: list[np.ndarray] = []
        self._k = 0

    def _enable(self):
        self._t0 = None
        self._k = 0

    def _read(self) -> Reading:
        now = self.clock.now()
        if self._t0 is None:
            self._t0 = now  # the first read is the file's first sample
        tf = self.offset + (now - self._t0)
        theta = float(np.interp(tf, self.times, self.theta))
        self._k += 1
        return Reading(t=now, theta=theta, valid=math.isfinite(theta), sample_id=self._k, extra={"file_time": tf})

    def _write(self, u):
        self.writes.append(np.array(u, dtype=float))
