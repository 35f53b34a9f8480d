"""The fixed-rate control loop: read, estimate, control, limit, write, log; and SAFE STOP.

Each period k has the deadline t_k = t_start + k T on a monotonic clock. The loop sleeps
until t_k, reads the device, estimates theta and theta_dot, calls the (exported)
controller with q = theta 1_n and q_dot = theta_dot 1_n, applies the safety limits and
writes the command. A period *overruns* when its work ends after t_{k+1}; deadlines
already missed are skipped (counted in ``missed``), never run back to back.

**Safe stop** (:data:`FAULTS`): on a stale, missing or invalid reading, a bus error, a
motor fault, NaN, a workspace violation, an overrun streak, any exception, Ctrl-C or
SIGTERM, the loop writes the safe pretension in the same period (Ctrl-C/SIGTERM: at the
next wake-up, within one period), logs the period, then disables the drives. The same
pretension-then-disable ends a completed run.

Velocity: theta_dot is the finite difference of theta between *new* samples (a tracker
slower than the loop repeats frames), low-pass filtered at ``velocity_cutoff`` Hz. The
raw difference is not usable with K_d ~ 1 at 200 Hz: the linearised sampled-data loop of
the paper's robot is unstable (spectral radius ~7) with the raw or even the true
velocity, and stable (0.995) with a 5 Hz first-order filter (see the tests).

Log: one row per executed period, flushed as it goes (a crash loses no sample),
columns :data:`LOG_COLUMNS`; skipped (missed) deadlines show as gaps in ``period``. The
format follows the file name: CSV, or HDF5 for ``.h5``/``.hdf5`` (needs ``h5py``, the
``[hdf5]`` extra): one float table ``"log"`` with the same fields (attribute ``columns``;
``fault`` as a code into attribute ``fault_codes``), grown and flushed every period.
:func:`read_log` reads either back as columns.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np

from ._base import Device, DeviceError, Reading
from ._clock import MonotonicClock

#: What ends a run early; ``fault`` column values.
FAULTS = (
    "stale_reading",
    "invalid_reading",
    "nan_reading",
    "nan_command",
    "bus_error",
    "motor_fault",
    "sensor_error",
    "device_error",
    "workspace",
    "overrun_streak",
    "exception",
    "keyboard_interrupt",
    "sigterm",
)

LOG_COLUMNS = (
    "period", "time_s", "theta_deg", "theta_dot_deg_s", "u1_N", "u2_N", "u1_law_N", "u2_law_N",
    "meas_u1_N", "meas_u2_N", "saturated", "limited", "jitter_ms", "latency_ms", "overrun",
    "fault", "safe_stop",
)
_INT_COLUMNS = ("period", "saturated", "limited", "overrun", "safe_stop")
HDF5_SUFFIXES = (".h5", ".hdf5")


class _CsvLog:
    def __init__(self, path: Path):
        self.fh = path.open("w", newline="")
        self.writer = csv.writer(self.fh)
        self.writer.writerow(LOG_COLUMNS)
        self.fh.flush()

    def write(self, row: dict) -> None:
        self.writer.writerow([_fmt(row[c]) for c in LOG_COLUMNS])
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


class _Hdf5Log:
    """Dataset ``log`` ``(P, len(LOG_COLUMNS))`` float64, one row added and flushed per period.

    Attribute ``columns`` names the columns (:data:`LOG_COLUMNS`); the ``fault`` column
    holds a code into attribute ``fault_codes`` (0 = ""). A plain float table: a compound
    dataset costs ~4x more per row in h5py (~0.2 ms against ~0.05 ms), too much at 200 Hz.
    """

    def __init__(self, path: Path, attrs: dict):
        try:
            import h5py
        except ImportError:
            raise ImportError(
                f"log: {path.name} is an HDF5 log, which needs h5py: pip install 'tendon_jax[hdf5]' "
                "(or log to a .csv file)"
            ) from None
        from h5py import h5s

        self._h5s = h5s
        self.f = h5py.File(path, "w")
        m = len(LOG_COLUMNS)
        self.ds = self.f.create_dataset("log", shape=(0, m), maxshape=(None, m), dtype="f8", chunks=(256, m))
        self.ds.attrs["columns"] = list(LOG_COLUMNS)
        self.codes = ["", *FAULTS]
        self.ds.attrs["fault_codes"] = self.codes
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.flush()
        self.n = 0
        self.buf = np.empty((1, m))
        self.mem = h5s.create_simple((1, m))
        self.i_fault = LOG_COLUMNS.index("fault")

    def write(self, row: dict) -> None:
        buf = self.buf[0]
        for j, c in enumerate(LOG_COLUMNS):
            if j == self.i_fault:
                kind = row[c]
                if kind not in self.codes:
                    self.codes.append(kind)
                    self.ds.attrs["fault_codes"] = self.codes
                buf[j] = self.codes.index(kind)
            else:
                buf[j] = row[c]
        self.ds.resize((self.n + 1, buf.shape[0]))
        space = self.ds.id.get_space()
        space.select_hyperslab((self.n, 0), (1, buf.shape[0]))
        self.ds.id.write(self.mem, space, self.buf)
        self.n += 1
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _open_log(path: Path, attrs: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() in HDF5_SUFFIXES:
        return _Hdf5Log(path, attrs)
    return _CsvLog(path)


def read_log(path) -> dict[str, np.ndarray]:
    """A loop log (CSV, or HDF5 for ``.h5``/``.hdf5``) as ``{column: (P,) array}``.

    Numeric columns are float (``period`` and the flags int), ``fault`` is str. Raises
    ``ValueError`` for a missing file, ``ImportError`` (naming the extra) for HDF5 without h5py.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such log file")
    if path.suffix.lower() in HDF5_SUFFIXES:
        try:
            import h5py
        except ImportError:
            raise ImportError(f"{path.name}: reading an HDF5 log needs h5py: pip install 'tendon_jax[hdf5]'") from None
        with h5py.File(path, "r") as f:
            if "log" not in f or "columns" not in f["log"].attrs:
                raise ValueError(f"{path}: no 'log' dataset with its columns (not a tendon_jax loop log)")
            ds = f["log"]
            data = ds[:]
            columns = [str(c) for c in ds.attrs["columns"]]
            codes = [str(c) for c in ds.attrs.get("fault_codes", [""])]
        out = {}
        for j, c in enumerate(columns):
            col = data[:, j]
            if c == "fault":
                out[c] = np.array([codes[int(k)] for k in col], dtype=object)
            elif c in _INT_COLUMNS:
                out[c] = col.astype(int)
            else:
                out[c] = col
        return out
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    out = {}
    for c in rows[0]:
        if c == "fault":
            out[c] = np.array([r[c] for r in rows], dtype=object)
        else:
            try:
                out[c] = np.array([float(r[c]) for r in rows])
            except ValueError:
                out[c] = np.array([r[c] for r in rows], dtype=object)
            if c in _INT_COLUMNS and out[c].dtype.kind == "f":
                out[c] = out[c].astype(int)
    return out


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    """Limits the loop enforces on every command and reading (SI units).

    - ``u_min`` >= 0, ``u_max`` > u_min: tension range [N]; commands are clipped into it.
    - ``slew_rate``: largest tension change [N/s] per cable (``inf`` = none).
    - ``theta_min``, ``theta_max``: workspace [rad]; a reading outside it safe-stops.
    - ``pretension``: ``(u1, u2)`` [N] commanded by a safe stop, within [u_min, u_max].
    """

    u_min: float = 0.0
    u_max: float = 20.0
    slew_rate: float = math.inf
    theta_min: float = math.radians(-30.0)
    theta_max: float = math.radians(30.0)
    pretension: tuple[float, float] = (0.5, 0.5)

    def __post_init__(self):
        if not (math.isfinite(self.u_min) and self.u_min >= 0):
            raise ValueError(f"u_min: must be finite and >= 0 N (cables only pull), got {self.u_min}")
        if not self.u_max > self.u_min:
            raise ValueError(f"u_max: must be > u_min = {self.u_min} N, got {self.u_max}")
        if not self.slew_rate > 0:
            raise ValueError(f"slew_rate: must be > 0 N/s (inf = none), got {self.slew_rate}")
        if not self.theta_max > self.theta_min:
            raise ValueError(f"theta_max: must be > theta_min = {self.theta_min} rad, got {self.theta_max}")
        pt = tuple(float(x) for x in self.pretension)
        if len(pt) != 2 or not all(self.u_min <= x <= self.u_max for x in pt):
            raise ValueError(
                f"pretension: must be 2 tensions in [u_min, u_max] = [{self.u_min}, {self.u_max}] N, got {self.pretension}"
            )
        object.__setattr__(self, "pretension", pt)


@dataclasses.dataclass
class LoopSummary:
    """What a run did. Times in seconds unless the name says ms."""

    periods: int
    overruns: int
    missed: int
    jitter_p50_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float
    latency_p50_ms: float
    latency_p99_ms: float
    faults: list[tuple[int, str, str]]
    stop_reason: str
    safe_stop_latency_ms: float
    theta_final_deg: float
    rate: float
    log: str | None
    #: SCHED_FIFO priority obtained for the run's threads (``None``: normal scheduling).
    realtime_priority: int | None = None

    @property
    def overrun_fraction(self) -> float:
        return self.overruns / max(self.periods, 1)

    def __str__(self) -> str:
        lines = [
            f"periods {self.periods} at {self.rate:g} Hz, overruns {self.overruns} "
            f"({100 * self.overrun_fraction:.2f} %), missed deadlines {self.missed}",
            f"jitter p50 {self.jitter_p50_ms:.3f} ms, p99 {self.jitter_p99_ms:.3f} ms, max "
            f"{self.jitter_max_ms:.3f} ms; period work p50 {self.latency_p50_ms:.3f} ms, p99 {self.latency_p99_ms:.3f} ms",
            f"stop: {self.stop_reason}"
            + (f" (safe pretension written {self.safe_stop_latency_ms:.3f} ms after the period's deadline)"
               if self.faults else ""),
            f"theta(end) = {self.theta_final_deg:.4f} deg",
            "scheduling: " + (f"SCHED_FIFO priority {self.realtime_priority}" if self.realtime_priority
                              else "normal (no real-time priority)"),
        ]
        for k, kind, msg in self.faults:
            lines.append(f"fault at period {k}: {kind}: {msg}")
        if self.log:
            lines.append(f"log: {self.log}")
        return "\n".join(lines)


class _Fault(Exception):
    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class ControlLoop:
    """A fixed-rate loop of ``controller`` on ``device``.

    **Arguments:**

    - ``device``: a :class:`tendon_jax.device.Device` (simulated robot or hardware rig).
    - ``controller``: ``controller(q, q_dot) -> ControllerStep`` with ``.n`` and
      ``.warmup()`` (:func:`tendon_jax.load_controller`, :class:`NumpyController`, ...).
    - ``rate``: control rate [Hz].
    - ``limits``: :class:`SafetyLimits`.
    - ``clock``: :class:`MonotonicClock` (real time, default) or :class:`VirtualClock`;
      the simulated robot must share it.
    - ``velocity_cutoff``: cut-off of the first-order filter on theta_dot [Hz]
      (``inf`` = raw finite difference).
    - ``stale_after``: a reading older than this [s] safe-stops (default 3 periods).
    - ``overrun_streak``: this many overruns in a row safe-stop (0 = never).
    - ``log``: log path (``None`` = no file): CSV, or HDF5 if it ends in ``.h5``/``.hdf5``
      (needs h5py; checked here, before the run).
    - ``handle_signals``: catch SIGINT/SIGTERM (main thread only) to safe-stop.
    - ``realtime_priority``: try SCHED_FIFO with this priority (1-99) during the run, for
      every thread of the process (the XLA runtime's worker threads run the jitted plant
      and controller: on a loaded machine they wait behind other processes otherwise);
      falls back to normal scheduling without the privilege (``LoopSummary.realtime_priority``).
    """

    def __init__(
        self,
        device: Device,
        controller,
        *,
        rate: float = 200.0,
        limits: SafetyLimits = SafetyLimits(),
        clock=None,
        velocity_cutoff: float = 5.0,
        stale_after: float | None = None,
        overrun_streak: int = 5,
        log: str | Path | None = None,
        handle_signals: bool = True,
        realtime_priority: int | None = None,
    ):
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate: must be a finite rate > 0 Hz, got {rate}")
        if not velocity_cutoff > 0:
            raise ValueError(f"velocity_cutoff: must be > 0 Hz (inf = raw), got {velocity_cutoff}")
        if realtime_priority is not None and not (isinstance(realtime_priority, int) and not isinstance(realtime_priority, bool)
                                                  and 0 <= realtime_priority <= 99):
            raise ValueError(f"realtime_priority: must be an integer in 0..99 (0 or None = off), got {realtime_priority!r}")
        if not (isinstance(overrun_streak, int) and overrun_streak >= 0):
            raise ValueError(f"overrun_streak: must be an integer >= 0, got {overrun_streak!r}")
        n_dev = getattr(device, "n", None)
        if n_dev is not None and n_dev != controller.n:
            raise ValueError(f"controller.n: the controller is for {controller.n} links, the device has {n_dev}")
        self.device = device
        self.controller = controller
        self.n = int(controller.n)
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.limits = limits
        self.clock = clock if clock is not None else getattr(device, "clock", None) or MonotonicClock()
        if getattr(device, "clock", self.clock) is not self.clock:
            raise ValueError("clock: the loop and the device must share one clock")
        self.velocity_cutoff = float(velocity_cutoff)
        self.stale_after = 3.0 * self.period if stale_after is None else float(stale_after)
        if not self.stale_after > 0:
            raise ValueError(f"stale_after: must be > 0 s, got {stale_after}")
        self.overrun_streak = overrun_streak
        self.log_path = None if log is None else Path(log)
        if self.log_path is not None and self.log_path.suffix.lower() in HDF5_SUFFIXES:
            import importlib.util

            if importlib.util.find_spec("h5py") is None:
                raise ImportError(
                    f"log: {self.log_path.name} is an HDF5 log, which needs h5py: pip install 'tendon_jax[hdf5]' "
                    "(or log to a .csv file)"
                )
        self.handle_signals = handle_signals
        self.realtime_priority = realtime_priority
        self._signal = None
        #: The commands written, ``(clock time, u, kind)``; kind "law" or "safe_stop".
        self.commands: list[tuple[float, np.ndarray, str]] = []

    # --- helpers ----------------------------------------------------------------------
    def _on_signal(self, signum, frame):
        self._signal = "sigterm" if signum == signal.SIGTERM else "keyboard_interrupt"

    def _install_signals(self):
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            return None
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, self._on_signal)
        return old

    def _set_priority(self):
        """SCHED_FIFO for every thread of the process (the XLA runtime's worker threads
        run the jitted plant and controller); returns the old policies to restore, or None."""
        if not self.realtime_priority or not hasattr(os, "sched_setscheduler"):
            return None
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            tids = [0]
        old = []
        param = os.sched_param(int(self.realtime_priority))
        # SCHED_RESET_ON_FORK: processes forked meanwhile start at normal priority
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        for tid in tids:
            try:
                prev = (os.sched_getscheduler(tid), os.sched_getparam(tid))
                os.sched_setscheduler(tid, policy, param)
                old.append((tid, prev))
            except (PermissionError, OSError, ProcessLookupError):
                continue
        return old or None

    @staticmethod
    def _restore_priority(old):
        """Put every thread back: the ones seen at the start to their old policy, threads
        created during the run (which inherited SCHED_FIFO) to normal scheduling."""
        known = dict(old)
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            tids = list(known)
        for tid in sorted(set(tids) | set(known)):
            policy, param = known.get(tid, (os.SCHED_OTHER, os.sched_param(0)))
            try:
                if tid not in known and os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_OTHER:
                    continue
                os.sched_setscheduler(tid, policy, param)
            except (PermissionError, OSError, ProcessLookupError):
                pass

    def _write(self, u, kind):
        self.device.write(u)
        self.commands.append((self.clock.now(), np.array(u, dtype=float), kind))

    # --- the run ----------------------------------------------------------------------
    def run(self, duration: float | None = None, *, periods: int | None = None) -> LoopSummary:
        """Run for ``duration`` [s] (or ``periods`` periods), then stop safely; returns a summary.

        The device is connected and enabled here if it is not yet, and always disabled
        and disconnected at the end. The controller is compiled before the first period.
        """
        if periods is None:
            if duration is None or not (math.isfinite(duration) and duration > 0):
                raise ValueError(f"duration: must be a finite time > 0 s, got {duration}")
            periods = int(round(duration * self.rate))
        if not (isinstance(periods, int) and periods >= 1):
            raise ValueError(f"periods: must be an integer >= 1, got {periods!r}")
        self.controller.warmup()
        lim = self.limits
        T = self.period
        a_filter = 0.0 if math.isinf(self.velocity_cutoff) else math.exp(-2 * math.pi * self.velocity_cutoff * T)

        jitters, latencies, faults = [], [], []
        overruns = missed = streak = 0
        stop_reason = "completed"
        safe_latency = math.nan
        theta = theta_dot = math.nan
        n_rows = 0
        log = None
        if self.log_path is not None:
            log = _open_log(self.log_path, {"rate_hz": self.rate, "columns": ",".join(LOG_COLUMNS),
                                            "format": "tendon_jax.loop_log/1"})
        old_signals = self._install_signals()
        old_prio = self._set_priority()
        self._signal = None
        dev = self.device
        safe_written = False
        disable_error = ""
        try:
            dev.connect()
            dev.enable()
            u_prev = np.asarray(lim.pretension, float)
            last_t = last_theta = None
            last_id = None
            theta_dot = 0.0
            t_start = self.clock.now() + T
            k = 0
            while k < periods:
                deadline = t_start + k * T
                try:
                    self.clock.sleep_until(deadline)
                except KeyboardInterrupt:  # signals not handled (not the main thread, or off)
                    self._signal = "keyboard_interrupt"
                wake = self.clock.now()
                row: dict[str, Any] = {"period": k, "time_s": deadline - t_start}
                fault = None
                law = None
                u_cmd = u_prev
                try:
                    if self._signal is not None:
                        raise _Fault(self._signal, "signal received")
                    r: Reading = dev.read()
                    row["meas"] = r.tensions
                    if not r.status.ok:
                        raise _Fault("motor_fault", r.status.message or f"hardware error {r.status.hardware_error}")
                    if not r.valid:
                        raise _Fault("invalid_reading", "the sensor has no valid sample (lost frame or bad quality)")
                    if not math.isfinite(r.theta):
                        raise _Fault("nan_reading", f"theta = {r.theta}")
                    age = wake - r.t
                    if age > self.stale_after:
                        raise _Fault("stale_reading", f"reading is {1e3 * age:.1f} ms old (limit {1e3 * self.stale_after:.1f} ms)")
                    theta = float(r.theta)
                    new = last_t is None or r.sample_id != last_id or r.t != last_t
                    if new:
                        if last_t is not None and r.t > last_t:
                            raw = (theta - last_theta) / (r.t - last_t)
                            theta_dot = a_filter * theta_dot + (1.0 - a_filter) * raw
                        last_t, last_theta, last_id = r.t, theta, r.sample_id
                    if not (lim.theta_min <= theta <= lim.theta_max):
                        raise _Fault(
                            "workspace",
                            f"theta = {math.degrees(theta):.3f} deg outside [{math.degrees(lim.theta_min):.3f}, "
                            f"{math.degrees(lim.theta_max):.3f}] deg",
                        )
                    law = self.controller(np.full(self.n, theta), np.full(self.n, theta_dot))
                    if not np.all(np.isfinite(law.u)):
                        raise _Fault("nan_command", f"the controller returned u = {law.u}")
                    u_cmd = np.clip(law.u, lim.u_min, lim.u_max)
                    if math.isfinite(lim.slew_rate):
                        step = lim.slew_rate * T
                        u_cmd = np.clip(u_cmd, u_prev - step, u_prev + step)
                    self._write(u_cmd, "law")
                except _Fault as e:
                    fault = (e.kind, str(e))
                except DeviceError as e:
                    fault = (e.kind, str(e))
                except KeyboardInterrupt:
                    fault = ("keyboard_interrupt", "KeyboardInterrupt")
                except Exception as e:  # noqa: BLE001 - any bug safe-stops, then re-raises nothing
                    fault = ("exception", f"{type(e).__name__}: {e}")
                end = self.clock.now()
                overrun = end > deadline + T
                if fault is None and overrun:
                    streak += 1
                    if self.overrun_streak and streak >= self.overrun_streak:
                        fault = ("overrun_streak", f"{streak} overruns in a row")
                elif not overrun:
                    streak = 0
                if fault is not None:
                    u_cmd = np.asarray(lim.pretension, float)
                    try:
                        self._write(u_cmd, "safe_stop")
                        safe_written = True
                    except BaseException as e:  # noqa: BLE001 - the bus may be gone: still disable
                        fault = (fault[0], f"{fault[1]}; writing the pretension failed too ({type(e).__name__}: {e})")
                    safe_latency = self.clock.now() - deadline
                    faults.append((k, fault[0], fault[1]))
                    stop_reason = fault[0]
                jitter = wake - deadline
                jitters.append(jitter)
                latencies.append(end - wake)
                overruns += int(overrun)
                row.update(
                    theta_deg=math.degrees(theta) if math.isfinite(theta) else math.nan,
                    theta_dot_deg_s=math.degrees(theta_dot),
                    u1_N=u_cmd[0], u2_N=u_cmd[1],
                    u1_law_N=law.u[0] if law is not None else math.nan,
                    u2_law_N=law.u[1] if law is not None else math.nan,
                    saturated=int(bool(law.saturated)) if law is not None else 0,
                    limited=int(law is not None and bool(np.any(u_cmd != law.u))),
                    jitter_ms=1e3 * jitter, latency_ms=1e3 * (end - wake), overrun=int(overrun),
                    fault="" if fault is None else fault[0], safe_stop=int(fault is not None),
                )
                if log is not None:
                    meas = row.pop("meas", None) or (math.nan, math.nan)
                    row["meas_u1_N"], row["meas_u2_N"] = meas
                    log.write(row)
                n_rows += 1
                u_prev = u_cmd
                if fault is not None:
                    break
                # Skip deadlines already missed (never run periods back to back).
                behind = int(math.floor((self.clock.now() - t_start) / T))
                if behind > k + 1:
                    missed += behind - (k + 1)
                    k = behind
                else:
                    k += 1
            if not faults:
                # A completed run ends at the pretension too.
                self._write(np.asarray(lim.pretension, float), "safe_stop")
                safe_written = True
        finally:
            if not safe_written and dev.state == "active":
                # Something outside a period's work failed (the log disk, ...).
                try:
                    self._write(np.asarray(lim.pretension, float), "safe_stop")
                except BaseException:  # noqa: BLE001 - disable regardless
                    pass
            try:
                dev.disable()
            except DeviceError as e:  # the bus is gone: report it, the state is off anyway
                disable_error = f"disabling the device failed ({type(e).__name__}: {e})"
            finally:
                try:
                    dev.disconnect()
                except DeviceError as e:
                    disable_error = (disable_error + "; " if disable_error else "") + f"disconnect failed ({e})"
                if log is not None:
                    log.close()
                if old_signals:
                    for s, h in old_signals.items():
                        signal.signal(s, h)
                if old_prio is not None:
                    self._restore_priority(old_prio)
        if disable_error:
            if faults:
                k, kind, msg = faults[-1]
                faults[-1] = (k, kind, f"{msg}; {disable_error}")
            else:
                faults.append((max(n_rows - 1, 0), "device_error", disable_error))
                stop_reason = "device_error"
        j = np.asarray(jitters) * 1e3 if jitters else np.zeros(1)
        lat = np.asarray(latencies) * 1e3 if latencies else np.zeros(1)
        return LoopSummary(
            periods=n_rows, overruns=overruns, missed=missed,
            jitter_p50_ms=float(np.percentile(j, 50)), jitter_p99_ms=float(np.percentile(j, 99)),
            jitter_max_ms=float(j.max()), latency_p50_ms=float(np.percentile(lat, 50)),
            latency_p99_ms=float(np.percentile(lat, 99)), faults=faults, stop_reason=stop_reason,
            safe_stop_latency_ms=1e3 * safe_latency,
            theta_final_deg=math.degrees(theta) if math.isfinite(theta) else math.nan,
            rate=self.rate, log=None if self.log_path is None else str(self.log_path),
            realtime_priority=int(self.realtime_priority) if old_prio else None,
        )


def _fmt(v):
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return v
