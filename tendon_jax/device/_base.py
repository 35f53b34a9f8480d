"""The device life cycle, typed readings and device errors (host side, never traced).

In the spirit of ros2_control's hardware interfaces: a device is *configured* by its
constructor, then

    connect() -> enable() -> [read() / write(u)]* -> disable() -> disconnect()

``with device:`` connects and enables on entry and always disables and disconnects on
exit, also after an exception. ``state`` follows ros2_control's names:
``"unconfigured"`` (not connected), ``"inactive"`` (connected, drives off),
``"active"`` (drives on: reading and writing allowed), ``"finalized"``.

Errors a device raises are :class:`DeviceError` subclasses, so that the loop can tell a
bus error from a motor fault from a bad sensor reading and log which it was.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np


class DeviceError(RuntimeError):
    """A device failed; the loop safe-stops. ``kind`` names the fault in logs."""

    kind = "device_error"


class BusError(DeviceError):
    """A communication failure on the bus (no or corrupt status packet, port error)."""

    kind = "bus_error"


class DisableError(BusError):
    """Turning the drives off failed or could not be confirmed. ``drives_disabled``: whether the
    drives' torque is known to be off all the same (another part failed to stop, e.g. the tracker)."""

    def __init__(self, *args, drives_disabled: bool = False):
        super().__init__(*args)
        self.drives_disabled = bool(drives_disabled)


class MotorFault(DeviceError):
    """A drive reports a hardware error (overload, overheating, voltage, encoder, shock)."""

    kind = "motor_fault"


class SensorError(DeviceError):
    """A sensor reading is missing, stale or of bad quality."""

    kind = "sensor_error"


class PositionLimitError(DeviceError):
    """A drive is outside its calibrated position window: refusing to enable."""

    kind = "position_limit"


class Cancelled(DeviceError):
    """A stop (SIGINT/SIGTERM) was asked for during connect or enable; ``t``: when it was seen
    (``time.monotonic``), before the partial connect or enable is undone."""

    kind = "cancelled"

    def __init__(self, *args):
        super().__init__(*args)
        import time

        self.t = time.monotonic()


class LifecycleError(DeviceError):
    """A life-cycle call out of order (e.g. write before enable)."""

    kind = "lifecycle_error"


@dataclasses.dataclass(frozen=True)
class MotorStatus:
    """Status of the cable drives at one reading.

    - ``ok``: no fault;
    - ``hardware_error``: per-drive hardware error status bits (0 = none);
    - ``enabled``: whether torque is on;
    - ``message``: human-readable detail of a fault ('' when ok).
    """

    ok: bool = True
    hardware_error: tuple[int, ...] = (0, 0)
    enabled: bool = True
    message: str = ""


@dataclasses.dataclass(frozen=True)
class Reading:
    """One reading of the robot, what the loop sees each period.

    - ``t``: time the sample was taken [s], on the loop's (monotonic) clock;
    - ``theta``: estimate of the common link angle theta [rad] (NaN when unknown);
    - ``pose``: raw tip pose ``(x [m], y [m], angle [rad])`` in the robot's base frame,
      or ``None``;
    - ``tensions``: measured or calibrated cable tensions ``(u1, u2)`` [N], or ``None``;
    - ``lengths``: cable lengths ``(L1, L2)`` [m] (model cable labels), or ``None``;
    - ``status``: :class:`MotorStatus`;
    - ``valid``: False when the sensor had no usable sample (missing frame, bad quality);
    - ``quality``: tracker quality figure (lower is better; NaN when not reported);
    - ``sample_id``: increases when the sensor delivered a new sample (frame number);
    - ``current_tensions``: cable tensions [N] that the drives' present currents hold
      (torque constant x current / spool radius), or ``None`` (no current sensing);
    - ``extra``: device-specific diagnostics (e.g. the simulated robot's true state).
    """

    t: float
    theta: float
    pose: tuple[float, float, float] | None = None
    tensions: tuple[float, float] | None = None
    lengths: tuple[float, float] | None = None
    status: MotorStatus = MotorStatus()
    valid: bool = True
    quality: float = math.nan
    sample_id: int = 0
    current_tensions: tuple[float, float] | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


class Device:
    """Base class of a robot device: the life cycle, as a context manager.

    Subclasses implement ``_connect``, ``_enable``, ``_read``, ``_write``, ``_disable``,
    ``_disconnect``; the public methods check the life-cycle state, and undo a partial
    ``connect`` (``_disconnect``) or ``enable`` (``_disable``) before re-raising its error.
    ``sample_rate`` [Hz]: how often the sensor has a new sample (``None``: every read);
    ``cancel``: set by the loop, a callable that is True once a stop was asked for (a
    device polls it between the steps of a long connect or enable and raises
    :class:`Cancelled`). ``n`` is the number
    of links of the robot the device reports theta for (``None`` if unknown).
    """

    n: int | None = None
    #: Rate [Hz] at which the sensor delivers new samples (``None``: every read is new).
    sample_rate: float | None = None

    def __init__(self):
        self.state = "unconfigured"
        self.cancel = None

    # --- life cycle -------------------------------------------------------------
    def connect(self) -> None:
        """Open the ports and configure the hardware (drives stay off)."""
        if self.state == "unconfigured":
            try:
                self._connect()
            except BaseException:
                try:  # undo a partial connect: close what was opened
                    self._disconnect()
                except Exception:  # noqa: BLE001 - the first error is the one to report
                    pass
                raise
            self.state = "inactive"

    def enable(self) -> None:
        """Turn the drives on (after :meth:`connect`)."""
        if self.state == "unconfigured":
            raise LifecycleError("enable: connect() first")
        if self.state == "inactive":
            try:
                self._enable()
            except BaseException:
                try:  # undo a partial enable: whatever came on goes off
                    self._disable()
                except Exception:  # noqa: BLE001 - the first error is the one to report
                    pass
                raise
            self.state = "active"

    def read(self) -> Reading:
        """One :class:`Reading` (drives must be enabled)."""
        if self.state != "active":
            raise LifecycleError(f"read: device is {self.state}, enable() first")
        return self._read()

    def write(self, u) -> None:
        """Command the cable tensions ``u = (u1, u2)`` [N] (drives must be enabled)."""
        if self.state != "active":
            raise LifecycleError(f"write: device is {self.state}, enable() first")
        u = np.asarray(u, dtype=float).reshape(2)
        self._write(u)

    def disable(self) -> None:
        """Turn the drives off. Safe to call in any state and more than once."""
        if self.state == "active":
            try:
                self._disable()
            finally:
                self.state = "inactive"

    def disconnect(self) -> None:
        """Close the ports. Safe to call in any state and more than once."""
        if self.state == "active":
            self.disable()
        if self.state == "inactive":
            try:
                self._disconnect()
            finally:
                self.state = "finalized"

    def __enter__(self):
        self.connect()
        try:
            self.enable()
        except BaseException:
            self.disconnect()
            raise
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            self.disable()
        finally:
            self.disconnect()
        return False

    # --- to implement -------------------------------------------------------------
    def _connect(self) -> None:  # pragma: no cover - interface
        pass

    def _enable(self) -> None:  # pragma: no cover - interface
        pass

    def _read(self) -> Reading:  # pragma: no cover - interface
        raise NotImplementedError

    def _write(self, u: np.ndarray) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _disable(self) -> None:  # pragma: no cover - interface
        pass

    def _disconnect(self) -> None:  # pragma: no cover - interface
        pass


class TensionSensor:
    """Optional load cells: ``read() -> (u1, u2)`` [N] (model cable labels).

    The interface for the robot's tension sensors; subclass it for a real amplifier.
    ``full_scale`` [N] (``None``: not known): a reading at or beyond it is a saturated cell, whose
    true tension may be anything above: :class:`~tendon_jax.device.HardwareRig` raises a
    :class:`SensorError` (the loop safe-stops).
    """

    full_scale: float | None = None

    def connect(self) -> None:
        pass

    def read(self) -> tuple[float, float]:  # pragma: no cover - interface
        raise NotImplementedError

    def disconnect(self) -> None:
        pass
