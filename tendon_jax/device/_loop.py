"""The fixed-rate control loop: read, estimate, control, limit, write, log; and SAFE STOP.

Each period k has the deadline t_k = t_start + k T on a monotonic clock. The loop sleeps
until t_k, reads the device, estimates theta and theta_dot, calls the (exported)
controller with q = theta 1_n and q_dot = theta_dot 1_n, applies the safety limits and
writes the command. A period *overruns* when its work ends after t_{k+1}; deadlines
already missed are skipped (counted in ``missed``), never run back to back.

**Safe stop** (:data:`FAULTS`): on a stale, missing or invalid reading, a bus error, a
motor fault (a hardware error bit, an expired bus watchdog), NaN, a workspace violation, an
overrun streak, any exception, Ctrl-C or SIGTERM, the loop writes the safe pretension in
the same period (a signal is seen at the next wake-up: within one period), logs the
period, holds the pretension ``hold_time`` (writing it every period, reading the drives:
the tension their current shows verifies the hold), ramps it down over ``ramp_time``, then
disables. A completed run ends the same way. A fault at connect or enable (a signal
included) is undone where it happens; :meth:`ControlLoop.run` always returns a
:class:`LoopSummary` and leaves the device disabled and disconnected.

Freshness: a sample older than ``stale_frames`` of the device's declared sample
intervals (``Device.sample_rate``; Aurora 40 Hz: 75 ms) safe-stops; between samples the
loop holds the last good estimate.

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

import collections
import csv
import dataclasses
import math
import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np

from ._base import Cancelled, Device, DeviceError, Reading
from ._clock import MonotonicClock
from ._signals import EXIT_CODES, SignalGuard

#: What ends a run early; ``fault`` column values.
#: :attr:`SafetyLimits.cap_time`: a current at or above this fraction of the drive's cap counts as at the cap.
CAP_FRACTION = 0.95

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
    "overtension",
    "overrun_streak",
    "exception",
    "keyboard_interrupt",
    "sigterm",
    "position_limit",
    "cancelled",
)

LOG_COLUMNS = (
    "period", "time_s", "theta_deg", "theta_dot_deg_s", "u1_N", "u2_N", "u1_law_N", "u2_law_N",
    "meas_u1_N", "meas_u2_N", "saturated", "limited", "jitter_ms", "latency_ms", "overrun",
    "fault", "safe_stop", "cur_u1_N", "cur_u2_N", "stop_phase",
)
_INT_COLUMNS = ("period", "saturated", "limited", "overrun", "safe_stop", "stop_phase")
#: ``stop_phase`` column: 0 the run, 1 the safe stop's hold at the pretension, 2 its ramp down.
STOP_PHASES = ("run", "hold", "ramp")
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


#: Default tension slew-rate limit [N/s]: the full 20 N range in 0.2 s, so that the first
#: command after enable (and any law output jump) reaches the cables as a ramp.
DEFAULT_SLEW_RATE = 100.0


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    """Limits the loop enforces on every command and reading (SI units).

    - ``u_min`` >= 0, ``u_max`` > u_min: tension range [N]; commands are clipped into it.
    - ``slew_rate``: largest tension change [N/s] per cable (default
      :data:`DEFAULT_SLEW_RATE`; ``inf`` = none).
    - ``theta_min``, ``theta_max``: workspace [rad]; a reading outside it safe-stops.
      :func:`tendon_jax.device.workspace_limit` gives the model's own bound.
    - ``pretension``: ``(u1, u2)`` [N] commanded by a safe stop, within [u_min, u_max].
    - ``overtension``: a measured cable tension (the reading's ``tensions``) above
      ``overtension`` x u_max (a factor > 1; default 1.5, the drives' current cap) safe-stops: an
      outside load or a failed sensor; a tension that is not a number safe-stops as a sensor error.
      It needs load cells (:class:`~tendon_jax.device.TensionSensor`): without them the tensions
      are the drives' length calibration of goals clipped to u_max, which an outside load only
      lowers (the drive yields at its current cap and the cable pays out).
    - ``cap_time`` [s]: a drive whose current holds at least :data:`CAP_FRACTION` of its cap (the
      device's ``cap_tensions``, e.g. :class:`~tendon_jax.device.HardwareRig`'s: 1.5 u_max) for
      this long, without a break, safe-stops as ``overtension``: with or without load cells, a
      cable pulled by an outside load or a jammed drive (a move's current peak lasts far
      shorter). Default 0.5 s; 0 = off.
    """

    u_min: float = 0.0
    u_max: float = 20.0
    slew_rate: float = DEFAULT_SLEW_RATE
    theta_min: float = math.radians(-22.0)
    theta_max: float = math.radians(22.0)
    pretension: tuple[float, float] = (0.5, 0.5)
    overtension: float = 1.5
    cap_time: float = 0.5

    def __post_init__(self):
        if not (math.isfinite(self.u_min) and self.u_min >= 0):
            raise ValueError(f"u_min: must be finite and >= 0 N (cables only pull), got {self.u_min}")
        if not self.u_max > self.u_min:
            raise ValueError(f"u_max: must be > u_min = {self.u_min} N, got {self.u_max}")
        if not self.slew_rate > 0:
            raise ValueError(f"slew_rate: must be > 0 N/s (inf = none), got {self.slew_rate}")
        if not (math.isfinite(self.cap_time) and self.cap_time >= 0):
            raise ValueError(f"cap_time: must be a finite time >= 0 s (0 = off), got {self.cap_time}")
        if not (math.isfinite(self.overtension) and self.overtension > 1.0):
            raise ValueError(f"overtension: must be a finite factor > 1 of u_max, got {self.overtension}")
        if not self.theta_max > self.theta_min:
            raise ValueError(f"theta_max: must be > theta_min = {self.theta_min} rad, got {self.theta_max}")
        pt = tuple(float(x) for x in self.pretension)
        if len(pt) != 2 or not all(self.u_min <= x <= self.u_max for x in pt):
            raise ValueError(
                f"pretension: must be 2 tensions in [u_min, u_max] = [{self.u_min}, {self.u_max}] N, got {self.pretension}"
            )
        object.__setattr__(self, "pretension", pt)


def workspace_limit(robot, margin: float = math.radians(2.0)) -> float:
    """The largest |theta| [rad] the law may be asked to hold: the model's singularity less ``margin``.

    The law divides by g0 + g1(theta) = g0 + g1_coef sin(theta) (the input matrix's
    lumped column, Assumption 4): where it crosses zero the cables lose authority over
    theta and the tensions blow up. For the paper's robot (g0 = 1.2143, g1_coef = -2.9015)
    that is theta = asin(g0 / |g1_coef|) = 24.74 deg. ``inf`` when it never crosses.
    """
    g0 = float(robot.g0)
    g1 = float(robot.g1_coef)
    if abs(g1) <= abs(g0):
        return math.inf
    return math.asin(abs(g0 / g1)) - float(margin)


#: The safe stop's hold ends (and the drives are disabled) after this many failed periods in a row.
HOLD_FAILURES = 3

#: How far inside the loop's |theta| limits the target theta* must lie [rad].
TARGET_MARGIN = math.radians(1.0)


def _check_target(controller, limits: SafetyLimits) -> None:
    """Refuse a theta* the loop cannot hold: beyond its own limits or near g0 + g1 = 0.

    Uses the controller's parameters (``controller.params``: theta_ref, ..., g0, g1_coef,
    u_max, the exported law's order) when it has them.
    """
    p = getattr(controller, "params", None)
    if p is None:
        return
    try:
        p = [float(x) for x in np.asarray(p, float).reshape(-1)]
        theta_ref, g0, g1 = p[0], p[6], p[7]
    except (TypeError, ValueError, IndexError):
        return
    lo, hi = limits.theta_min + TARGET_MARGIN, limits.theta_max - TARGET_MARGIN
    if not lo <= theta_ref <= hi:
        raise ValueError(f"theta_ref: {math.degrees(theta_ref):g} deg is outside the loop's limits less "
                         f"{math.degrees(TARGET_MARGIN):g} deg, [{math.degrees(lo):.2f}, {math.degrees(hi):.2f}] deg")
    bound = workspace_limit(type("_M", (), {"g0": g0, "g1_coef": g1})())
    if abs(theta_ref) > bound:
        raise ValueError(f"theta_ref: {math.degrees(theta_ref):g} deg is too near the model's singularity "
                         f"g0 + g1(theta) = 0 at {math.degrees(bound + math.radians(2.0)):.2f} deg; allowed |theta_ref| <= "
                         f"{math.degrees(bound):.2f} deg")


@dataclasses.dataclass
class LoopSummary:
    """What a run did. Times in seconds unless the name says ms.

    ``stage``: where the run ended (``connect``, ``enable``, ``run``, ``stop``);
    ``pretension_written``: whether the safe stop's first pretension write succeeded;
    ``hold_s``: how long the pretension was held; ``hold_tension``: the median tensions [N]
    the drives' currents showed over the hold's second half (NaN: not measured; the median,
    so that a drive still settling early in that half does not count as a failed hold);
    ``hold_verified``: those within ``tension_tolerance`` of the pretension (``None``: not
    measured); ``disabled``: the drives ended with their torque off, confirmed (False where
    turning them off failed or went unanswered: check them); ``signal_latency_ms``: from the
    signal to the safe stop's pretension write (or to the abort of connect/enable).
    """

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
    #: SCHED_FIFO priority obtained for the loop's thread (``None``: normal scheduling).
    realtime_priority: int | None = None
    stage: str = "run"
    pretension_written: bool = False
    hold_s: float = 0.0
    hold_tension: tuple[float, float] = (math.nan, math.nan)
    hold_verified: bool | None = None
    disabled: bool = True
    signal_latency_ms: float = math.nan
    #: Why the hold ended early, or '' (also for a completed run).
    stop_note: str = ""
    #: ``"loop"`` (the loop's thread) or ``"process"`` (every thread) got ``realtime_priority``.
    realtime_scope: str = "loop"

    @property
    def overrun_fraction(self) -> float:
        return self.overruns / max(self.periods, 1)

    @property
    def exit_code(self) -> int:
        """0 completed, 130 SIGINT, 143 SIGTERM, 1 any other fault."""
        if not self.faults:
            return 0
        return EXIT_CODES.get(self.stop_reason, 1)

    def __str__(self) -> str:
        if self.pretension_written:
            stop = (f"safe pretension written {self.safe_stop_latency_ms:.3f} ms after the period's deadline, held "
                    f"{self.hold_s:.2f} s" + ("" if self.hold_verified is None else
                                               f" (drive currents show {self.hold_tension[0]:.2f}, {self.hold_tension[1]:.2f} N: "
                                               + ("verified" if self.hold_verified else "NOT at the pretension") + ")"))
        else:
            stop = "safe pretension NOT written" if self.stage in ("run", "stop") else "drives never enabled"
        lines = [
            f"periods {self.periods} at {self.rate:g} Hz, overruns {self.overruns} "
            f"({100 * self.overrun_fraction:.2f} %), missed deadlines {self.missed}",
            f"jitter p50 {self.jitter_p50_ms:.3f} ms, p99 {self.jitter_p99_ms:.3f} ms, max "
            f"{self.jitter_max_ms:.3f} ms; period work p50 {self.latency_p50_ms:.3f} ms, p99 {self.latency_p99_ms:.3f} ms",
            f"stop: {self.stop_reason} (stage {self.stage}); {stop}; drives "
            + ("disabled" if self.disabled else "NOT confirmed off: check them"),
            f"theta(end) = {self.theta_final_deg:.4f} deg",
            "scheduling: " + (f"SCHED_FIFO priority {self.realtime_priority} ({self.realtime_scope})"
                              if self.realtime_priority else "normal (no real-time priority)"),
        ]
        if self.stop_note:
            lines.append(f"safe stop: {self.stop_note}")
        if math.isfinite(self.signal_latency_ms):
            lines.append(f"signal to stop: {self.signal_latency_ms:.3f} ms")
        for k, kind, msg in self.faults:
            lines.append(f"fault at period {k}: {kind}: {msg}")
        if self.log:
            lines.append(f"log: {self.log}")
        return "\n".join(lines)


class _Fault(Exception):
    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclasses.dataclass
class _Stats:
    """Running statistics of a run: bounded (percentiles from a fixed-size reservoir)."""

    size: int = 4096
    jitters: collections.deque = None
    latencies: collections.deque = None
    overruns: int = 0
    missed: int = 0
    streak: int = 0
    rows: int = 0
    jitter_max: float = 0.0

    def __post_init__(self):
        self.jitters = collections.deque(maxlen=self.size)
        self.latencies = collections.deque(maxlen=self.size)

    def add(self, jitter, latency, overrun):
        self.jitters.append(jitter)
        self.latencies.append(latency)
        self.jitter_max = max(self.jitter_max, jitter)
        self.overruns += int(overrun)
        self.rows += 1


class ControlLoop:
    """A fixed-rate loop of ``controller`` on ``device``, with a safe stop that holds.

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
    - ``stale_after``: a sample older than this [s] safe-stops. Default: ``stale_frames``
      sample intervals of the device's declared ``sample_rate`` (Aurora 40 Hz: 75 ms),
      and at least 3 periods. Between samples the loop holds the last good estimate.
    - ``overrun_streak``: this many overruns in a row safe-stop (0 = never).
    - ``hold_time`` [s]: the safe stop holds the pretension this long (reading the drives'
      currents to verify the tension), then ``ramp_time`` [s] ramps it down to ``u_min``,
      then disables. A signal during the hold (a second one, after a signal) disables at once.
    - ``tension_tolerance`` [N]: the hold is *verified* when the drives' current shows
      each pretension within this, and at least half of it, as the median over the hold's
      second half (XM430 current resolution: 2.69 mA, ~0.48 N of tension on a 10 mm spool).
    - ``log``: log path (``None`` = no file): CSV, or HDF5 if it ends in ``.h5``/``.hdf5``.
    - ``handle_signals``: catch SIGINT/SIGTERM (main thread only) to safe-stop;
      ``signals``: a :class:`SignalGuard` already installed by the caller (the CLI, so
      that a signal during its set-up is seen here too).
    - ``realtime_priority``: try SCHED_FIFO with this priority (1-99); falls back to normal
      scheduling without the privilege. ``realtime_scope``: ``"loop"`` (default) the loop's
      thread only: on the rig, FIFO threads of XLA's pool could starve the USB-serial link;
      ``"process"``: every thread of the process, for the simulated robot, whose jitted
      plant runs partly on XLA's threads (at normal priority they make the FIFO loop wait on
      a loaded machine: a priority inversion; no serial link to starve there).
    - ``history``: how many written commands :attr:`commands` keeps (the log has all).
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
        stale_frames: float = 3.0,
        overrun_streak: int = 5,
        hold_time: float = 1.0,
        ramp_time: float = 0.5,
        tension_tolerance: float = 0.5,
        log: str | Path | None = None,
        handle_signals: bool = True,
        signals: SignalGuard | None = None,
        realtime_priority: int | None = None,
        realtime_scope: str = "loop",
        history: int = 1000,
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
        for name, v in (("hold_time", hold_time), ("ramp_time", ramp_time), ("tension_tolerance", tension_tolerance)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a finite value >= 0, got {v}")
        if not (math.isfinite(stale_frames) and stale_frames > 0):
            raise ValueError(f"stale_frames: must be > 0 sample intervals, got {stale_frames}")
        if not (isinstance(history, int) and history >= 0):
            raise ValueError(f"history: must be an integer >= 0, got {history!r}")
        n_dev = getattr(device, "n", None)
        if n_dev is not None and n_dev != controller.n:
            raise ValueError(f"controller.n: the controller is for {controller.n} links, the device has {n_dev}")
        _check_target(controller, limits)
        self.device = device
        self.controller = controller
        self.n = int(controller.n)
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.limits = limits
        self.clock = clock if clock is not None else getattr(device, "clock", None) or MonotonicClock()
        if getattr(device, "clock", self.clock) is not self.clock:
            raise ValueError("clock: the loop and the device must share one clock")
        # drives with a bus watchdog (a DynamixelCableDrive, alone or in a HardwareRig): one that
        # expires within two periods stops the drives whenever a period runs a little late
        ticks = getattr(getattr(device, "drive", device), "watchdog_ticks", None)
        if isinstance(ticks, int) and ticks > 0:
            from ._dynamixel import WATCHDOG_UNIT_S, check_watchdog

            why = check_watchdog(ticks * WATCHDOG_UNIT_S, self.rate)
            if why:
                raise ValueError(why)
        self.velocity_cutoff = float(velocity_cutoff)
        sample_rate = getattr(device, "sample_rate", None)
        if stale_after is None:
            stale_after = 3.0 * self.period
            if sample_rate:
                stale_after = max(stale_after, float(stale_frames) / float(sample_rate))
        self.stale_after = float(stale_after)
        if not self.stale_after > 0:
            raise ValueError(f"stale_after: must be > 0 s, got {stale_after}")
        self.overrun_streak = overrun_streak
        self.hold_time, self.ramp_time = float(hold_time), float(ramp_time)
        self.tension_tolerance = float(tension_tolerance)
        self.log_path = None if log is None else Path(log)
        if self.log_path is not None and self.log_path.suffix.lower() in HDF5_SUFFIXES:
            import importlib.util

            if importlib.util.find_spec("h5py") is None:
                raise ImportError(
                    f"log: {self.log_path.name} is an HDF5 log, which needs h5py: pip install 'tendon_jax[hdf5]' "
                    "(or log to a .csv file)"
                )
        self.handle_signals = handle_signals
        self.signals = signals
        self.realtime_priority = realtime_priority
        if realtime_scope not in ("loop", "process"):
            raise ValueError(f"realtime_scope: must be 'loop' or 'process', got {realtime_scope!r}")
        self.realtime_scope = realtime_scope
        #: The last ``history`` commands written, ``(clock time, u, kind)``; kind "law",
        #: "safe_stop", "hold" or "ramp" (bounded: the log holds every period).
        self.commands: collections.deque = collections.deque(maxlen=history)

    # --- helpers ----------------------------------------------------------------------
    def _set_priority(self):
        """SCHED_FIFO for the loop's thread (scope "loop") or every thread ("process"); returns
        the old policies to restore, or None."""
        if not self.realtime_priority or not hasattr(os, "sched_setscheduler"):
            return None
        tids = [threading.get_native_id()]
        if self.realtime_scope == "process":
            try:
                tids = sorted(set(tids) | {int(t) for t in os.listdir("/proc/self/task")})
            except OSError:
                pass
        # SCHED_RESET_ON_FORK: threads and processes started from here run at normal priority
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        old = []
        for tid in tids:
            try:
                prev = (os.sched_getscheduler(tid), os.sched_getparam(tid))
                os.sched_setscheduler(tid, policy, os.sched_param(int(self.realtime_priority)))
                old.append((tid, prev))
            except (PermissionError, OSError, ProcessLookupError):
                continue
        return old or None

    @staticmethod
    def _restore_priority(old):
        for tid, (policy, param) in old:
            try:
                os.sched_setscheduler(tid, policy, param)
            except (PermissionError, OSError, ProcessLookupError):
                pass

    def _write(self, u, kind):
        self.device.write(u)
        self.commands.append((self.clock.now(), np.array(u, dtype=float), kind))

    # --- one period, in parts -------------------------------------------------------------
    def _sense(self, wake: float, row: dict) -> Reading:
        """Read the device and check the reading; raises :class:`_Fault`. The reading's tensions go
        into ``row`` first, so a period that faults on them logs what was read."""
        r: Reading = self.device.read()
        row["meas"], row["cur"] = r.tensions, r.current_tensions
        if not r.status.ok:
            raise _Fault("motor_fault", r.status.message or f"hardware error {r.status.hardware_error}")
        lim = self.limits
        fs = (r.extra or {}).get("load_cell_full_scale")
        if fs is not None:
            u = [float(x) for x in r.tensions]
            raise _Fault("sensor_error", f"load cell saturated: tensions ({u[0]:.3g}, {u[1]:.3g}) N at its full scale "
                                         f"of {fs:g} N (the true tension may be higher)")
        caps = getattr(self.device, "cap_tensions", None)
        if caps is not None and lim.cap_time > 0 and r.current_tensions is not None:
            for k, (c, cap) in enumerate(zip(r.current_tensions, caps)):
                if c >= CAP_FRACTION * cap:
                    if self._cap_since[k] is None:
                        self._cap_since[k] = wake
                    since = self._cap_since[k]
                    if wake - since >= lim.cap_time - 1e-9:
                        raise _Fault("overtension", f"cable {k + 1}'s drive has held its current cap ({c:.3g} of "
                                                    f"{cap:.3g} N) for {wake - since:.2f} s: an outside load or a jam")
                else:
                    self._cap_since[k] = None
        if r.tensions is not None:
            u = [float(x) for x in r.tensions]
            if not all(math.isfinite(x) for x in u):
                raise _Fault("sensor_error", f"cable tensions read ({u[0]}, {u[1]}) N: not a number (a failed load "
                                             "cell or calibration)")
            cap = lim.overtension * lim.u_max
            if max(u) > cap:
                k = int(np.argmax(u))
                raise _Fault("overtension", f"cable {k + 1} reads {u[k]:.3g} N, above {lim.overtension:g} x u_max = "
                                            f"{cap:.3g} N (an external load or a failed sensor)")
        if not r.valid:
            why = (r.extra or {}).get("why") or "lost frame or bad quality"
            raise _Fault("invalid_reading", f"the sensor has no valid sample ({why})")
        if not math.isfinite(r.theta):
            raise _Fault("nan_reading", f"theta = {r.theta}")
        age = wake - r.t
        if age > self.stale_after:
            raise _Fault("stale_reading", f"sample is {1e3 * age:.1f} ms old (limit {1e3 * self.stale_after:.1f} ms)")
        if not (lim.theta_min <= r.theta <= lim.theta_max):
            raise _Fault("workspace", f"theta = {math.degrees(r.theta):.3f} deg outside [{math.degrees(lim.theta_min):.3f}, "
                                      f"{math.degrees(lim.theta_max):.3f}] deg")
        return r

    def _estimate(self, r: Reading, est: dict) -> None:
        """theta from the reading; theta_dot filtered over *new* samples (held in between)."""
        est["theta"] = float(r.theta)
        if est["t"] is None or r.sample_id != est["id"] or r.t != est["t"]:
            if est["t"] is not None and r.t > est["t"]:
                raw = (est["theta"] - est["theta_s"]) / (r.t - est["t"])
                est["theta_dot"] = est["a"] * est["theta_dot"] + (1.0 - est["a"]) * raw
            est["t"], est["theta_s"], est["id"] = r.t, est["theta"], r.sample_id

    def _command(self, est: dict, u_prev: np.ndarray):
        """The law's output and the limited command; raises :class:`_Fault` on NaN."""
        law = self.controller(np.full(self.n, est["theta"]), np.full(self.n, est["theta_dot"]))
        if not np.all(np.isfinite(law.u)):
            raise _Fault("nan_command", f"the controller returned u = {law.u}")
        lim = self.limits
        u_cmd = np.clip(law.u, lim.u_min, lim.u_max)
        if math.isfinite(lim.slew_rate):
            step = lim.slew_rate * self.period
            u_cmd = np.clip(u_cmd, u_prev - step, u_prev + step)
        return law, u_cmd

    def _period(self, wake: float, est: dict, u_prev: np.ndarray, row: dict):
        """One period's work; returns ``(law, u_cmd, fault)``; any error becomes a fault."""
        law, u_cmd = None, u_prev
        try:
            if self._guard.pending():
                raise _Fault(self._guard.kind, "signal received")
            r = self._sense(wake, row)
            self._estimate(r, est)
            law, u_cmd = self._command(est, u_prev)
            self._write(u_cmd, "law")
            return law, u_cmd, None
        except _Fault as e:
            return law, u_cmd, (e.kind, str(e))
        except DeviceError as e:
            return law, u_cmd, (e.kind, str(e))
        except KeyboardInterrupt as e:
            return law, u_cmd, ("keyboard_interrupt", f"KeyboardInterrupt: {e}" if str(e) else "KeyboardInterrupt")
        except Exception as e:  # noqa: BLE001 - any bug safe-stops
            return law, u_cmd, ("exception", f"{type(e).__name__}: {e}")

    def _row(self, row, est, law, u_cmd, jitter, latency, overrun, fault, phase=0):
        theta = est["theta"]
        cur = row.pop("cur", None) or (math.nan, math.nan)
        meas = row.pop("meas", None) or (math.nan, math.nan)
        row.update(
            theta_deg=math.degrees(theta) if math.isfinite(theta) else math.nan,
            theta_dot_deg_s=math.degrees(est["theta_dot"]),
            u1_N=u_cmd[0], u2_N=u_cmd[1],
            u1_law_N=law.u[0] if law is not None else math.nan,
            u2_law_N=law.u[1] if law is not None else math.nan,
            saturated=int(bool(law.saturated)) if law is not None else 0,
            limited=int(law is not None and bool(np.any(u_cmd != law.u))),
            jitter_ms=1e3 * jitter, latency_ms=1e3 * latency, overrun=int(overrun),
            fault="" if fault is None else fault[0], safe_stop=int(fault is not None or phase > 0),
            meas_u1_N=meas[0], meas_u2_N=meas[1], cur_u1_N=cur[0], cur_u2_N=cur[1], stop_phase=phase,
        )
        if self._log is not None:
            self._log.write(row)

    # --- the safe stop ----------------------------------------------------------------------
    def _pretension(self, t_fault: float, out: dict) -> bool:
        """The safe stop's first act: write the pretension now; returns whether it went out."""
        pt = np.asarray(self.limits.pretension, float)
        try:
            self._write(pt, "safe_stop")
            out["pretension_written"] = True
        except BaseException as e:  # noqa: BLE001 - the bus may be gone: still disable
            out["write_error"] = f"writing the pretension failed ({type(e).__name__}: {e})"
        finally:
            out["safe_latency"] = self.clock.now() - t_fault
            if self._guard.pending() and math.isnan(out.get("signal_latency", math.nan)):
                out["signal_latency"] = self._signal_latency()
        return out["pretension_written"]

    def _hold(self, k: int, est: dict, out: dict) -> None:
        """Hold the pretension ``hold_time`` (verifying it from the drives' currents), then ramp; (disable follows)."""
        lim = self.limits
        pt = np.asarray(lim.pretension, float)
        T = self.period
        n_hold = int(round(self.hold_time / T))
        n_ramp = int(round(self.ramp_time / T))
        count0 = self._guard.count
        samples = []
        failures = errors = 0
        t0 = self.clock.now()
        read = getattr(self.device, "read_drives", None) or self.device.read
        for j in range(1, n_hold + n_ramp + 1):
            deadline = t0 + j * T
            self.clock.sleep_until(deadline)
            if self._guard.count > count0:  # a (further) signal: disable at once
                out["hold_note"] = f"a signal ({self._guard.kind}) cut the hold short: disabled at once"
                out["signal_in_stop"] = True
                if math.isnan(out.get("signal_latency", math.nan)):
                    out["signal_latency"] = self._signal_latency()
                break
            phase = 1 if j <= n_hold else 2
            u = pt if phase == 1 else lim.u_min + (pt - lim.u_min) * max(0.0, 1.0 - (j - n_hold) / max(n_ramp, 1))
            row = {"period": k + j, "time_s": deadline - self._t_start}
            wake = self.clock.now()
            try:
                r = read()
                row["meas"], row["cur"] = r.tensions, r.current_tensions
                self._write(u, "hold" if phase == 1 else "ramp")
                failures = 0
            except BaseException as e:  # noqa: BLE001 - a lost packet: hold on; a dead device: disable
                failures += 1
                errors += 1
                if isinstance(e, KeyboardInterrupt) or failures >= HOLD_FAILURES:
                    out["hold_note"] = f"the hold ended: {type(e).__name__}: {e}"
                    break
                out["hold_note"] = f"{errors} failed read/write(s) during the hold (last: {type(e).__name__}: {e})"
                continue
            if phase == 1:
                out["hold_s"] = self.clock.now() - t0
                if r.current_tensions is not None and j > n_hold // 2:
                    samples.append(r.current_tensions)
            end = self.clock.now()
            self._row(row, est, None, u, wake - deadline, end - wake, end > deadline + T, None, phase)
        if samples:
            # the median of the hold's second half: a drive still settling onto the pretension
            # early in that half (on rig-sim at 200 Hz its current sits at the cap for up to
            # ~0.2 s while the spool moves, then rests) is no failed hold; a hold that never
            # reaches it is
            m = np.median(np.asarray(samples, float), axis=0)
            out["hold_tension"] = (float(m[0]), float(m[1]))
            # within the tolerance, and taut: at least half the pretension (a drive without
            # current, or a slack cable, is no hold)
            out["hold_verified"] = bool(np.all(np.abs(m - pt) <= self.tension_tolerance) and np.all(m >= 0.5 * pt))

    def _signal_latency(self) -> float:
        g = self._guard
        if g.time is None or not getattr(self.clock, "realtime", False):
            return math.nan
        import time as _time

        return 1e3 * (_time.monotonic() - g.time)

    # --- the run ----------------------------------------------------------------------
    def _start(self, out: dict) -> bool:
        """Connect and enable, polling the signals between steps; returns whether the run may start."""
        dev = self.device
        dev.cancel = self._guard.pending
        for stage, step in (("connect", dev.connect), ("enable", dev.enable)):
            out["stage"] = stage
            if self._guard.pending():
                out["fault"] = (0, self._guard.kind, f"signal received before {stage}")
                out["signal_latency"] = self._signal_latency()
                return False
            try:
                step()
            except Cancelled as e:
                out["fault"] = (0, self._guard.kind or "cancelled", f"{stage}: {e}; undone (drives off)")
                g = self._guard
                if g.time is not None and getattr(self.clock, "realtime", False):
                    out["signal_latency"] = 1e3 * (e.t - g.time)  # signal -> seen, then undone
                return False
            except DeviceError as e:
                out["fault"] = (0, e.kind, f"{stage}: {e}")
                return False
        if self._guard.pending():
            out["fault"] = (0, self._guard.kind, "signal received during enable")
            out["signal_latency"] = self._signal_latency()
            return False
        out["stage"] = "run"
        return True

    def _periods(self, periods: int, est: dict, stats: _Stats, out: dict) -> None:
        """The fixed-rate periods until the end or a fault (then the safe stop)."""
        T = self.period
        u_prev = np.asarray(self.limits.pretension, float)
        self._t_start = t_start = self.clock.now() + T
        k = 0
        while k < periods:
            deadline = t_start + k * T
            try:
                self.clock.sleep_until(deadline)
            except KeyboardInterrupt:  # signals not handled (not the main thread, or off)
                self._guard.kind = self._guard.kind or "keyboard_interrupt"
            wake = self.clock.now()
            row: dict[str, Any] = {"period": k, "time_s": deadline - t_start}
            law, u_cmd, fault = self._period(wake, est, u_prev, row)
            end = self.clock.now()
            overrun = end > deadline + T
            if fault is None and overrun:
                stats.streak += 1
                if self.overrun_streak and stats.streak >= self.overrun_streak:
                    fault = ("overrun_streak", f"{stats.streak} overruns in a row")
            elif not overrun:
                stats.streak = 0
            if fault is not None:
                out["fault"] = (k, *fault)
                out["stage"] = "stop"
                written = self._pretension(deadline, out)
                # the log says what went out: the pretension, or NaN when its write failed too
                u_row = np.asarray(self.limits.pretension, float) if written else np.full(2, math.nan)
                self._row(row, est, law, u_row, wake - deadline, end - wake, overrun, fault)
                stats.add(wake - deadline, end - wake, overrun)
                if written:
                    self._hold(k, est, out)
                return
            self._row(row, est, law, u_cmd, wake - deadline, end - wake, overrun, None)
            stats.add(wake - deadline, end - wake, overrun)
            u_prev = u_cmd
            behind = int(math.floor((self.clock.now() - t_start) / T))  # skip missed deadlines
            if behind > k + 1:
                stats.missed += behind - (k + 1)
                k = behind
            else:
                k += 1
        out["stage"] = "stop"
        if self._pretension(self.clock.now(), out):  # a completed run ends at the pretension too
            self._hold(k, est, out)

    def run(self, duration: float | None = None, *, periods: int | None = None) -> LoopSummary:
        """Run for ``duration`` [s] (or ``periods`` periods), then stop safely; returns a summary.

        Always returns (a signal or a device error at any stage ends in the summary, see
        :attr:`LoopSummary.exit_code`): connects and enables the device, runs the
        periods, holds the pretension and ramps it down, and always disables and
        disconnects. The controller is compiled before the device is touched.
        """
        if periods is None:
            if duration is None or not (math.isfinite(duration) and duration > 0):
                raise ValueError(f"duration: must be a finite time > 0 s, got {duration}")
            periods = int(round(duration * self.rate))
        if not (isinstance(periods, int) and periods >= 1):
            raise ValueError(f"periods: must be an integer >= 1, got {periods!r}")
        self._guard = self.signals if self.signals is not None else SignalGuard()
        installed = self.handle_signals and self.signals is None and self._guard.install()
        a = 0.0 if math.isinf(self.velocity_cutoff) else math.exp(-2 * math.pi * self.velocity_cutoff * self.period)
        est = {"theta": math.nan, "theta_dot": 0.0, "t": None, "theta_s": math.nan, "id": None, "a": a}
        stats = _Stats()
        out: dict[str, Any] = {"stage": "connect", "pretension_written": False, "signal_latency": math.nan,
                               "safe_latency": math.nan}
        self._log = None
        old_prio = None
        self._t_start = self.clock.now()
        self._cap_since = [None, None]  # since when each drive's current holds its cap
        try:
            self.controller.warmup()
            if self.log_path is not None:
                self._log = _open_log(self.log_path, {"rate_hz": self.rate, "columns": ",".join(LOG_COLUMNS),
                                                      "format": "tendon_jax.loop_log/2"})
            old_prio = self._set_priority()
            import gc

            gc.collect()
            gc.freeze()  # what exists now (jax, the model) is never scanned again: short GC pauses
            if self._start(out):
                self._periods(periods, est, stats, out)
        except BaseException as e:  # noqa: BLE001 - the log disk, a bug outside a period: report, never leave powered
            if "fault" not in out:
                kind = "keyboard_interrupt" if isinstance(e, KeyboardInterrupt) else "exception"
                out["fault"] = (stats.rows, kind, f"{type(e).__name__}: {e}")
            if self.device.state == "active" and not out["pretension_written"]:
                try:
                    self._write(np.asarray(self.limits.pretension, float), "safe_stop")
                    out["pretension_written"] = True
                except BaseException:  # noqa: BLE001 - disable regardless
                    pass
        finally:
            out["disable_error"], out["drives_off"] = self._shutdown()
            if self._log is not None:
                self._log.close()
            if installed:
                self._guard.restore()
            if old_prio is not None:
                self._restore_priority(old_prio)
        return self._summary(out, est, stats, old_prio)

    def _shutdown(self) -> tuple[str, bool]:
        """Disable and disconnect, whatever happened; returns what failed ('' = nothing) and whether
        the drives are known to be off (a failed or unconfirmed torque-off is not)."""
        err, drives_off = "", True
        dev = self.device
        try:
            dev.disable()
        except Exception as e:  # noqa: BLE001 - the bus is gone: report it, never raise from here
            err = f"disabling the device failed ({type(e).__name__}: {e})"
            drives_off = bool(getattr(e, "drives_disabled", False))
        finally:
            try:
                dev.disconnect()
            except Exception as e:  # noqa: BLE001
                err = (err + "; " if err else "") + f"disconnect failed ({type(e).__name__}: {e})"
        return err, drives_off

    def _summary(self, out, est, stats, old_prio) -> LoopSummary:
        faults = []
        stop_reason = "completed"
        if "fault" in out:
            k, kind, msg = out["fault"]
            for note in ("write_error", "hold_note"):
                if out.get(note):
                    msg = f"{msg}; {out[note]}"
            faults.append((k, kind, msg))
            stop_reason = kind
        elif out.get("write_error"):
            faults.append((stats.rows, "device_error", out["write_error"]))
            stop_reason = "device_error"
        elif out.get("signal_in_stop"):  # the run completed, then a signal during its safe stop
            faults.append((stats.rows, self._guard.kind, out["hold_note"]))
            stop_reason = self._guard.kind
        if out["disable_error"]:
            if faults:
                k, kind, msg = faults[-1]
                faults[-1] = (k, kind, f"{msg}; {out['disable_error']}")
            else:
                faults.append((max(stats.rows - 1, 0), "device_error", out["disable_error"]))
                stop_reason = "device_error"
        j = np.asarray(stats.jitters) * 1e3 if stats.jitters else np.zeros(1)
        lat = np.asarray(stats.latencies) * 1e3 if stats.latencies else np.zeros(1)
        theta = est["theta"]
        return LoopSummary(
            periods=stats.rows, overruns=stats.overruns, missed=stats.missed,
            jitter_p50_ms=float(np.percentile(j, 50)), jitter_p99_ms=float(np.percentile(j, 99)),
            jitter_max_ms=1e3 * stats.jitter_max, latency_p50_ms=float(np.percentile(lat, 50)),
            latency_p99_ms=float(np.percentile(lat, 99)), faults=faults, stop_reason=stop_reason,
            safe_stop_latency_ms=1e3 * out["safe_latency"],
            theta_final_deg=math.degrees(theta) if math.isfinite(theta) else math.nan,
            rate=self.rate, log=None if self.log_path is None else str(self.log_path),
            realtime_priority=int(self.realtime_priority) if old_prio else None,
            stage=out["stage"], pretension_written=out["pretension_written"], hold_s=out.get("hold_s", 0.0),
            hold_tension=out.get("hold_tension", (math.nan, math.nan)), hold_verified=out.get("hold_verified"),
            disabled=out["drives_off"], signal_latency_ms=out["signal_latency"],
            stop_note=out.get("hold_note", ""), realtime_scope=self.realtime_scope,
        )


def _fmt(v):
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return v
