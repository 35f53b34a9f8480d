"""The replay device: a recorded run fed back through the same loop and controller.

Reads a log of this library (``tendon-jax run --log``: ``time_s, theta_deg, ...``, CSV or
HDF5) or a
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
from ._loop import HDF5_SUFFIXES, read_log


class ReplayDevice(Device):
    """Replays ``theta(t)`` from a run file.

    - ``path``: the CSV (needs ``time_s`` and ``theta_deg`` columns) or an HDF5 loop log
      (``.h5``/``.hdf5``, :func:`tendon_jax.device.read_log`);
    - ``n``: number of links of the robot (for the loop's check);
    - ``clock``: the loop's clock (default a new :class:`VirtualClock`);
    - ``offset``: time [s] of the first loop period in the file's time axis
      (default: the file's first time stamp).

    ``logged_u`` holds the file's ``(u1_N, u2_N)`` columns when present (else ``None``).
    """

    def __init__(self, path, *, n: int = 6, clock=None, offset: float | None = None):
        super().__init__()
        path = Path(path)
        if path.suffix.lower() in HDF5_SUFFIXES:
            cols = read_log(path)
        else:
            try:
                with path.open(newline="") as fh:
                    rows = list(csv.DictReader(fh))
            except FileNotFoundError:
                raise ValueError(f"{path}: no such run file") from None
            cols = {c: [r[c] for r in rows] for c in (rows[0] if rows else {})}
        if not cols or "time_s" not in cols or "theta_deg" not in cols or len(cols["time_s"]) == 0:
            raise ValueError(f"{path}: a run file needs time_s and theta_deg columns")
        t = np.asarray(cols["time_s"], dtype=float)
        th = np.radians(np.asarray(cols["theta_deg"], dtype=float))
        ok = np.isfinite(t) & np.isfinite(th)
        if ok.sum() < 1 or np.any(np.diff(t[ok]) < 0):
            raise ValueError(f"{path}: time_s must be finite and non-decreasing")
        self.times, self.theta = t[ok], th[ok]
        self.logged_u = (
            np.stack([np.asarray(cols["u1_N"], float), np.asarray(cols["u2_N"], float)], axis=1)[ok]
            if "u1_N" in cols else None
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
