"""Two Dynamixel XM430-W350 cable drives on dynamixel-sdk, protocol 2.0.

The paper's robot winds each cable on a spool; the drives track a commanded *cable
length* and the tension follows from the length calibration (Sec. 6.1). So a tension
command u_i goes tension -> length -> motor position (:class:`DriveCalibration`), and the
drives run in *current-based position mode* (operating mode 5), where Goal Current caps
the motor current: a mechanical tension limit independent of the software.

``dynamixel_sdk`` is imported lazily in :meth:`DynamixelCableDrive.connect` (the
``[hardware]`` extra); tests pass fakes with the same API (``port_handler=``,
``packet_handler=``, ``group_sync_write=``, ``group_sync_read=``, see ``_fakes.py``).

**One bus transaction each way per period** (protocol 2.0, ``sync=True``, the default):
``write`` sends one Sync Write instruction with both Goal Positions (``GroupSyncWrite``,
no status packet), ``read`` one Sync Read (``GroupSyncRead``: one instruction, one status
packet per drive) of an 8-byte Indirect Data block that :meth:`DynamixelCableDrive.connect`
maps onto Hardware Error Status (70), Present Current (126-127), Present Position
(132-135) and Bus Watchdog (98: 0xFF once it expired) through Indirect Addresses 1-8. The SDK's ``GroupSyncRead`` drops the
status packets' error byte, so the hardware error is read as data, in the same packet.
A missing status packet fails the whole read (a :class:`BusError`). ``sync=False``
falls back to one read and one write per drive.

Control table (XM430-W350, protocol 2.0; EEPROM written with torque off):
Operating Mode 11 (1 B), Current Limit 38 (2 B, 2.69 mA), Max/Min Position Limit 48/52
(4 B, pulses; used in position mode 3 only, not in mode 5, so the position limits here are
enforced in software on every command), Torque Enable 64 (1 B), Hardware Error Status 70 (1 B), Bus Watchdog 98
(1 B, 20 ms units, RAM, active with torque on), Goal Current 102 (2 B), Goal Position 116
(4 B), Present Current 126 (2 B, signed), Present Velocity 128 (4 B), Present Position
132 (4 B, signed). A status packet's error byte has bit 7 (ALERT) set while the Hardware
Error Status is non-zero. Indirect Address k (168 + 2 (k - 1), 2 B, RAM, range 64-251)
makes Indirect Data k (224 + k - 1) an alias of the address it holds.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence


from ._base import (BusError, Cancelled, Device, DeviceError, DisableError, MotorFault, MotorStatus, PositionLimitError,
                    Reading, SensorError, TensionSensor)
from ._clock import MonotonicClock

#: Writes of Torque Enable = 0 (each read back) before a drive counts as not turned off.
TORQUE_OFF_TRIES = 3

ADDR_OPERATING_MODE = 11
ADDR_CURRENT_LIMIT = 38
ADDR_MAX_POSITION_LIMIT = 48
ADDR_MIN_POSITION_LIMIT = 52
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR_STATUS = 70
ADDR_BUS_WATCHDOG = 98
ADDR_GOAL_CURRENT = 102
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_POSITION = 132
#: Present Current (2 B) + Present Velocity (4 B) + Present Position (4 B), read in one packet.
PRESENT_BLOCK = (ADDR_PRESENT_CURRENT, 10)
ADDR_INDIRECT_ADDRESS_1 = 168
ADDR_INDIRECT_DATA_1 = 224
#: The addresses mapped into Indirect Data 1.. (the sync-read block), in order:
#: Hardware Error Status (1 B), Present Current (2 B), Present Position (4 B), Bus Watchdog
#: (1 B: 0xFF once it expired, when the drive holds and ignores goals, unseen by a Sync Write).
INDIRECT_SOURCES = (ADDR_HARDWARE_ERROR_STATUS, ADDR_PRESENT_CURRENT, ADDR_PRESENT_CURRENT + 1,
                    ADDR_PRESENT_POSITION, ADDR_PRESENT_POSITION + 1, ADDR_PRESENT_POSITION + 2,
                    ADDR_PRESENT_POSITION + 3, ADDR_BUS_WATCHDOG)
#: The sync-read block: (start address, length) of the Indirect Data it reads.
SYNC_READ_BLOCK = (ADDR_INDIRECT_DATA_1, len(INDIRECT_SOURCES))

MODE_CURRENT_BASED_POSITION = 5
COMM_SUCCESS = 0
ERRBIT_ALERT = 0x80
PULSES_PER_REV = 4096
CURRENT_UNIT_A = 2.69e-3
WATCHDOG_UNIT_S = 0.020
CURRENT_LIMIT_MAX = 1193  # XM430-W350, units of 2.69 mA (3.21 A)
ADDR_HOMING_OFFSET = 20
ADDR_RETURN_DELAY_TIME = 9
#: XM430-W350 torque constant at the output shaft [N m/A]: stall torque 4.1 N m at stall
#: current 2.3 A, 12.0 V (ROBOTIS e-manual, XM430-W350 "Specifications", performance data).
XM430_W350_TORQUE_CONSTANT = 4.1 / 2.3
#: Goal Current = this margin x the current that holds u_max on the spool (the position loop
#: needs headroom above the static load to move; friction takes ~0.1 A of it).
CURRENT_MARGIN = 1.5


def watchdog_for_rate(rate: float) -> float:
    """The bus watchdog [s] for a loop at ``rate`` [Hz] that writes every period: five periods, at
    least 200 ms, in the drive's 20 ms units, at most its longest (2.54 s). 20 Hz: 0.26 s (a
    period may start up to 210 ms late before the drives stop); 200 Hz: 0.2 s; under 0.79 Hz,
    where even 2.54 s is under two periods, 0 (off).

    Why that long: an expired watchdog makes the drives hold where they are and ignore goals, the
    same hold as a host that stopped writing, so a short one buys little safety, and a spurious
    expiry stops the experiment. Measured on the rig in software at 20 Hz without real-time
    priority, on 2 loaded cores (``tests/test_rig_faults.py``, session 27): the loop woke up to
    112-150 ms late, and three periods (0.16 s) expired mid-run."""
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate: expected a loop rate > 0 Hz, got {rate!r}")
    ticks = math.ceil(max(0.2, 5.0 / rate) / WATCHDOG_UNIT_S - 1e-9)
    if ticks > 127:
        ticks = 127 if 127 * WATCHDOG_UNIT_S >= 2.0 / rate - 1e-12 else 0
    return ticks * WATCHDOG_UNIT_S


def check_watchdog(watchdog: float, rate: float) -> str:
    """'' if a bus watchdog of ``watchdog`` [s] suits a loop at ``rate`` [Hz], else why not: under
    two periods a period that is a little late stops the drives (0 = off is allowed: a warning is
    the caller's)."""
    if watchdog != 0 and watchdog < 2.0 / rate - 1e-12:
        return (f"watchdog: {watchdog:g} s is under two periods of the {rate:g} Hz loop ({2.0 / rate:g} s): "
                f"a period a little late would stop the drives; allowed 0 (off) or >= {2.0 / rate:g} s "
                f"(default for this rate: {watchdog_for_rate(rate):g} s)")
    return ""


def goal_current_for_tension(u_max: float, spool_radius: float, margin: float = CURRENT_MARGIN,
                             torque_constant: float = XM430_W350_TORQUE_CONSTANT) -> float:
    """The Goal Current [A] that caps the cable tension near ``u_max`` [N].

    I = margin u_max r / k_t: the motor torque k_t I balances the cable's u r on a spool of
    radius ``spool_radius`` r [m]; ``torque_constant`` k_t [N m/A] (default
    :data:`XM430_W350_TORQUE_CONSTANT`). With the paper's u_max = 20 N on a 10 mm spool:
    0.168 A (63 units of 2.69 mA), against the ~150-180 N that 1 A would allow.
    """
    return margin * u_max * spool_radius / torque_constant

#: Hardware Error Status bits (address 70).
HARDWARE_ERROR_BITS = {
    0: "input voltage error",
    1: "motor hall sensor error",
    2: "overheating error",
    3: "motor encoder error",
    4: "electrical shock error",
    5: "overload error",
}


def decode_hardware_error(bits: int) -> str:
    """Human-readable names of the set Hardware Error Status bits."""
    names = [name for b, name in HARDWARE_ERROR_BITS.items() if bits & (1 << b)]
    return ", ".join(names) if names else ("none" if bits == 0 else f"unknown bits 0x{bits:02x}")


def _signed(value: int, nbytes: int) -> int:
    value &= (1 << (8 * nbytes)) - 1
    return value - (1 << (8 * nbytes)) if value >= 1 << (8 * nbytes - 1) else value


@dataclasses.dataclass(frozen=True)
class DriveCalibration:
    """Tension <-> cable length <-> motor position for one cable (model cable label).

    The tension law is the identification's per-cable two-branch law
    (:class:`tendon_jax.io.CableCalibration`, paper Sec. 6.1, fig. lvsf):

        u(L) = max(a - k L, b + m L)  [N], L [m],

    - ``taut_intercept`` a [N], ``taut_slope`` k [N/m] > 0: the taut branch (the paper's
      u2 = -0.4364 L2[mm] + 111.0, i.e. k = 436.4 N/m, a = 111 N);
    - ``slack_intercept`` b [N], ``slack_slope`` m [N/m]: the residual tension of a
      lengthened cable (default 0, 0: u = max(a - k L, 0), a cable cannot push);
    - ``spool_radius`` r [m], ``zero_position`` [pulses] where the length is
      ``zero_length`` [m], ``direction`` +1 if increasing position winds the cable in.

    The two branches meet at L_c = (a - b) / (k + m), u_c = a - k L_c. A command
    u >= u_c is met on the taut branch, L = (a - u) / k; a command below u_c on the slack
    branch if it falls with length (m < 0), else (m >= 0: the cable keeps u_c at least)
    by L_c: the least tension the calibration says the cable holds.
    Build one from the identification with :meth:`from_cable_calibration`.
    """

    taut_intercept: float = 111.0
    taut_slope: float = 436.4
    spool_radius: float = 0.010
    zero_position: int = 2048
    zero_length: float = 0.250
    direction: int = 1
    slack_intercept: float = 0.0
    slack_slope: float = 0.0

    def __post_init__(self):
        for name in ("taut_intercept", "slack_intercept", "slack_slope", "zero_length"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}: must be a finite number, got {v!r}")
        if not (math.isfinite(self.taut_slope) and self.taut_slope > 0):
            raise ValueError(f"taut_slope: must be > 0 N/m, got {self.taut_slope}")
        if not self.taut_slope + self.slack_slope > 0:
            raise ValueError(
                f"slack_slope: the branches must cross (taut_slope + slack_slope > 0 N/m), got "
                f"{self.slack_slope} with taut_slope {self.taut_slope}"
            )
        if not (math.isfinite(self.spool_radius) and self.spool_radius > 0):
            raise ValueError(f"spool_radius: must be > 0 m, got {self.spool_radius}")
        if self.direction not in (1, -1):
            raise ValueError(f"direction: must be +1 or -1, got {self.direction!r}")
        if isinstance(self.zero_position, bool) or int(self.zero_position) != self.zero_position:
            raise ValueError(f"zero_position: must be an integer [pulses], got {self.zero_position!r}")

    @classmethod
    def from_cable_calibration(cls, cal, **motor) -> "DriveCalibration":
        """The drive calibration of one cable with the tension law of the identification.

        ``cal``: a :class:`tendon_jax.io.CableCalibration` (e.g. from
        :func:`tendon_jax.io.fit_calibration`) or its :meth:`~tendon_jax.io.CableCalibration.to_dict`
        form (a params file's ``meta["calibration"]``). Its law is per cable and the same
        for both cables (model labels are the drive's ``ids`` order). ``motor``: the spool
        geometry, ``spool_radius`` [m], ``zero_position`` [pulses], ``zero_length`` [m],
        ``direction`` (defaults as the class). Returns a :class:`DriveCalibration`.
        """
        if isinstance(cal, dict):
            from ..io import CableCalibration

            cal = CableCalibration.from_dict(cal)
        law = ("taut_intercept", "taut_slope", "slack_intercept", "slack_slope")
        clash = [k for k in motor if k in law]
        if clash:
            raise ValueError(f"{clash[0]}: the tension law comes from the cable calibration; give only the motor geometry")
        unknown = [k for k in motor if k not in ("spool_radius", "zero_position", "zero_length", "direction")]
        if unknown:
            raise ValueError(
                f"{unknown[0]}: not a motor geometry field (allowed: spool_radius, zero_position, zero_length, direction)"
            )
        return cls(**{k: float(getattr(cal, k)) for k in law}, **motor)

    @property
    def metres_per_pulse(self) -> float:
        """Cable length wound per encoder pulse [m]: 2 pi r / 4096."""
        return self.spool_radius * 2.0 * math.pi / PULSES_PER_REV

    @property
    def crossing(self) -> tuple[float, float]:
        """(L_c [m], u_c [N]) where the taut and slack branches meet."""
        lc = (self.taut_intercept - self.slack_intercept) / (self.taut_slope + self.slack_slope)
        return lc, self.taut_intercept - self.taut_slope * lc

    def length_of_tension(self, u: float) -> float:
        """The cable length [m] that gives tension ``u`` [N] (see the class docstring)."""
        lc, uc = self.crossing
        if u >= uc:
            return (self.taut_intercept - u) / self.taut_slope
        if self.slack_slope < 0:
            return (u - self.slack_intercept) / self.slack_slope
        return lc

    def tension_of_length(self, length: float) -> float:
        """u(L) = max(a - k L, b + m L), and never below 0 [N]."""
        return max(self.taut_intercept - self.taut_slope * length, self.slack_intercept + self.slack_slope * length, 0.0)

    def position_of_length(self, length: float) -> int:
        """Goal position [pulses] for a cable length [m] (linear spool model)."""
        return int(round(self.zero_position + self.direction * (self.zero_length - length) / self.metres_per_pulse))

    def length_of_position(self, position: int) -> float:
        """Cable length [m] at a motor position [pulses]."""
        return self.zero_length - self.direction * (position - self.zero_position) * self.metres_per_pulse

    def position_of_tension(self, u: float) -> int:
        """Goal position [pulses] for a tension [N], through the calibration law."""
        return self.position_of_length(self.length_of_tension(u))

    def tension_of_position(self, position: int) -> float:
        """Tension [N] the calibration law gives at a motor position [pulses]."""
        return self.tension_of_length(self.length_of_position(position))


#: Bytes of the longest instruction this drive sends (a Sync Write of two goals: 24; a Sync Read: 16):
#: its time on the wire precedes the reply the SDK waits for.
INSTRUCTION_BYTES = 32


def _port_with_latency(dynamixel_sdk, port: str, latency_ms: float, reply_delay_ms: float = 0.0):
    """The SDK's PortHandler with its packet timeout from this adapter's latency timer [ms].

    The SDK times a status packet out after ``tx time + 2 LATENCY_TIMER + 2`` ms with a
    module-wide LATENCY_TIMER of 16 ms (the FTDI default: a dropped reply costs ~34 ms, 7
    periods at 200 Hz), its tx time over the reply's bytes alone. Here the instruction's own
    bytes (:data:`INSTRUCTION_BYTES`) and ``reply_delay_ms`` (the drives' Return Delay Times
    before their status packets) are added: at 57600 baud with the factory 500 us and a 1 ms
    timer the SDK's 10.6 ms for the two-drive Sync Read ended before its second reply
    (~10.4 ms on the wire alone). Reads wait in the kernel (``select``) instead of the SDK's busy
    poll. Set the adapter's timer to 1 ms
    (``echo 1 > /sys/bus/usb-serial/devices/ttyUSB0/latency_timer``) and pass the same here.
    """

    import select

    class _Port(dynamixel_sdk.PortHandler):
        def setPacketTimeout(self, packet_length):  # noqa: N802 - the SDK's name
            self.packet_start_time = self.getCurrentTime()
            self.packet_timeout = (self.tx_time_per_byte * (packet_length + INSTRUCTION_BYTES) + 2.0 * latency_ms
                                   + 2.0 + reply_delay_ms)

        def readPort(self, length):  # noqa: N802
            # The SDK polls with a zero timeout: a busy spin for the whole wait (at SCHED_FIFO it
            # starves the core's other work, the USB-serial driver's included). Wait in the
            # kernel instead, at most 0.2 ms a call, so the SDK's own timeout still applies.
            if not self.ser.in_waiting:
                select.select([self.ser.fileno()], [], [], 2e-4)
            return self.ser.read(length)

    return _Port(port)


class DynamixelCableDrive(Device):
    """Two XM430-W350 winding cables 1 and 2 (model labels), on one protocol-2.0 bus.

    **Arguments:**

    - ``port``, ``baudrate``: the serial port and its rate (XM430 default 57600;
      1 Mbps or more for a 200 Hz loop).
    - ``ids``: Dynamixel ids of (cable 1, cable 2); cable 1 bends towards +theta.
    - ``calibration``: one :class:`DriveCalibration` per cable.
    - ``u_max``: the tension the position limits allow [N]; ``slack_margin`` [m] of
      extra length beyond zero tension. Every goal position is clipped to these limits.
    - ``current_limit``: motor current cap [A] (Current Limit and Goal Current), both drives;
      default (``None``) each drive's :func:`goal_current_for_tension` of ``u_max`` and its own
      spool radius, the hardware's own tension limit (``current_units`` / ``current_limit``
      hold the pair); a value above the smaller spool's cap is refused.
    - ``latency_timer``: the USB-serial adapter's latency timer [ms], which sets the SDK's
      status-packet timeout (see :func:`_port_with_latency`; FTDI default 16).
    - ``return_delay_time``: write Return Delay Time [us] (EEPROM, even, 0..508) at
      connect; ``None`` leaves the drive's (factory 500 us: 1 ms per Sync Read of two).
    - ``zeroing``: ``"unwrap"`` (default): at connect, put each drive's power-up position
      into its calibrated window through Homing Offset (:meth:`_home`), refusing to start
      if no turn fits; ``"none"``: the drives were zeroed by hand (README).
    - ``watchdog``: bus watchdog [s] (multiple of 20 ms, <= 2.54 s): if no instruction
      reaches a drive for this long it stops; 0 disables. Default 0.2 s, :func:`watchdog_for_rate`
      at 200 Hz (``run`` sizes it from its rate: 0.26 s at 20 Hz; a loop refuses one under two
      of its periods).
    - ``sync``: one Sync Write / Sync Read per period for both drives (default, protocol
      2.0); ``False``: one write and one read per drive.
    - ``port_handler``, ``packet_handler``, ``group_sync_write``, ``group_sync_read``:
      inject objects / classes with the dynamixel-sdk API (tests); default
      ``dynamixel_sdk.PortHandler(port)``, ``PacketHandler(2.0)``, ``GroupSyncWrite``,
      ``GroupSyncRead``.
    - ``clock``: time stamps of readings.

    ``transactions`` counts the bus transactions of :meth:`read_state` and ``write``
    (one each with ``sync``).
    """

    def __init__(
        self,
        port: str = "/dev/ttyUSB0",
        *,
        baudrate: int = 1_000_000,
        ids: Sequence[int] = (1, 2),
        calibration: Sequence[DriveCalibration] = (DriveCalibration(), DriveCalibration()),
        u_max: float = 20.0,
        slack_margin: float = 0.005,
        current_limit: float | None = None,
        watchdog: float = 0.2,
        sync: bool = True,
        latency_timer: float = 16.0,
        return_delay_time: int | None = None,
        zeroing: str = "unwrap",
        port_handler=None,
        packet_handler=None,
        group_sync_write=None,
        group_sync_read=None,
        clock=None,
    ):
        super().__init__()
        if len(ids) != 2 or len(set(ids)) != 2 or not all(0 <= int(i) <= 252 for i in ids):
            raise ValueError(f"ids: need two different Dynamixel ids in 0..252, got {tuple(ids)}")
        if len(calibration) != 2:
            raise ValueError(f"calibration: need one DriveCalibration per cable, got {len(calibration)}")
        if not (math.isfinite(u_max) and u_max > 0):
            raise ValueError(f"u_max: must be a finite tension > 0 N, got {u_max}")
        # Each drive's cap from its own spool: one cap from the largest radius let the smaller
        # spool pull k_t I / r_min (60 N on a 5 mm spool beside a 10 mm one, u_max 20 N).
        caps = [goal_current_for_tension(float(u_max), c.spool_radius) for c in calibration]
        if current_limit is None:
            limits = caps
        else:
            k = min(range(2), key=caps.__getitem__)
            r_min = calibration[k].spool_radius
            if not (math.isfinite(current_limit) and current_limit <= caps[k] * (1 + 1e-9)):
                raise ValueError(
                    f"current_limit: {current_limit} A would let the drive of cable {k + 1} (spool radius "
                    f"{r_min * 1e3:g} mm) pull {current_limit * XM430_W350_TORQUE_CONSTANT / r_min:.0f} N, more than "
                    f"{CURRENT_MARGIN} x u_max = {CURRENT_MARGIN * u_max:g} N; allowed <= {caps[k]:.4f} A "
                    f"(u_max x r / k_t x {CURRENT_MARGIN}, the smaller spool's)"
                )
            limits = [float(current_limit)] * 2
        units = tuple(int(round(lim / CURRENT_UNIT_A)) for lim in limits)
        for i, (lim, un) in enumerate(zip(limits, units)):
            if not 1 <= un <= CURRENT_LIMIT_MAX:
                raise ValueError(f"current_limit: must be in [{CURRENT_UNIT_A}, {CURRENT_LIMIT_MAX * CURRENT_UNIT_A:.2f}] A, "
                                 f"got {lim} for cable {i + 1}")
        if not (math.isfinite(latency_timer) and 0 < latency_timer <= 255):
            raise ValueError(f"latency_timer: must be the USB adapter's latency timer in (0, 255] ms, got {latency_timer}")
        if return_delay_time is not None and not (isinstance(return_delay_time, int) and 0 <= return_delay_time <= 508
                                                  and return_delay_time % 2 == 0):
            raise ValueError(f"return_delay_time: must be an even number of us in 0..508 (or None = leave), "
                             f"got {return_delay_time!r}")
        if zeroing not in ("unwrap", "none"):
            raise ValueError(f"zeroing: must be 'unwrap' or 'none', got {zeroing!r}")
        ticks = int(round(watchdog / WATCHDOG_UNIT_S))
        if not (0 <= ticks <= 127):
            raise ValueError(f"watchdog: must be in [0, 2.54] s (20 ms units), got {watchdog}")
        self.port = port
        self.baudrate = int(baudrate)
        self.ids = tuple(int(i) for i in ids)
        self.calibration = tuple(calibration)
        self.u_max = float(u_max)
        self.current_units = units  # (cable 1, cable 2): Current Limit and Goal Current [2.69 mA]
        self.current_limit = tuple(un * CURRENT_UNIT_A for un in units)  # [A]
        self.latency_timer = float(latency_timer)
        self.return_delay_time = return_delay_time
        self.zeroing = zeroing
        self.homing_offsets = [0, 0]
        self.cancel = None  # set by the loop: a callable, True = a stop was asked for
        self.watchdog_ticks = ticks
        self.clock = clock if clock is not None else MonotonicClock()
        self.sync = bool(sync)
        self._port = port_handler
        self._packet = packet_handler
        self._group_classes = (group_sync_write, group_sync_read)
        self._gsw_position = self._gsw_current = self._gsr = None
        self.transactions = 0
        # Position limits: from the length at u_max (shortest) to zero tension + margin.
        self.position_limits = []
        for cal in self.calibration:
            p_tight = cal.position_of_length(cal.length_of_tension(self.u_max))
            p_slack = cal.position_of_length(cal.length_of_tension(0.0) + slack_margin)
            self.position_limits.append((min(p_tight, p_slack), max(p_tight, p_slack)))

    # --- bus primitives ---------------------------------------------------------------
    def _check(self, dxl_id, what, comm, error, *, allow_alert=False):
        if comm != COMM_SUCCESS:
            raise BusError(f"id {dxl_id}: {what}: {self._packet.getTxRxResult(comm)}")
        if error & ERRBIT_ALERT and not allow_alert:
            bits = self._hardware_error(dxl_id)
            raise MotorFault(f"id {dxl_id}: hardware error 0x{bits:02x} ({decode_hardware_error(bits)}) during {what}")
        if error & 0x7F:
            raise BusError(f"id {dxl_id}: {what}: {self._packet.getRxPacketError(error & 0x7F)}")

    def _hardware_error(self, dxl_id) -> int:
        value, comm, error = self._packet.read1ByteTxRx(self._port, dxl_id, ADDR_HARDWARE_ERROR_STATUS)
        if comm != COMM_SUCCESS:
            raise BusError(f"id {dxl_id}: reading Hardware Error Status: {self._packet.getTxRxResult(comm)}")
        return int(value)

    def _goal_positions(self, u) -> list[int]:
        out = []
        for i in range(2):
            ui = min(max(float(u[i]), 0.0), self.u_max)
            lo, hi = self.position_limits[i]
            out.append(min(max(self.calibration[i].position_of_tension(ui), lo), hi))
        return out

    def _sync_write(self, group, values, nbytes, what):
        for dxl_id, v in zip(self.ids, values):
            data = list((int(v) & ((1 << (8 * nbytes)) - 1)).to_bytes(nbytes, "little"))
            if not (group.changeParam(dxl_id, data) or group.addParam(dxl_id, data)):
                raise BusError(f"id {dxl_id}: {what}: the sync write refused the parameter")
        comm = group.txPacket()
        if comm != COMM_SUCCESS:
            raise BusError(f"ids {self.ids}: {what} (sync write): {self._packet.getTxRxResult(comm)}")

    def _write(self, u):  # noqa: D401 - Device hook
        goals = self._goal_positions(u)
        if any(getattr(self, "watchdog_expired", ())):
            # an expired watchdog locks the goals: clear it (0) and arm it again, so that the
            # safe stop's pretension goes out
            for dxl_id, w in zip(self.ids, self.watchdog_expired):
                if w:
                    self._w(1, dxl_id, ADDR_BUS_WATCHDOG, 0, "clearing the expired Bus Watchdog", allow_alert=True)
                    self._w(1, dxl_id, ADDR_BUS_WATCHDOG, self.watchdog_ticks, "writing Bus Watchdog", allow_alert=True)
            self.watchdog_expired = (False, False)
        self.transactions += 1 if self.sync else 2
        if self.sync:
            # One instruction, no status packet: a drive in alert still executes it, read()
            # reports the fault, and the safe stop's pretension must still go out.
            self._sync_write(self._gsw_position, goals, 4, "writing Goal Position")
            return
        for dxl_id, pos in zip(self.ids, goals):
            comm, error = self._packet.write4ByteTxRx(self._port, dxl_id, ADDR_GOAL_POSITION, pos & 0xFFFFFFFF)
            self._check(dxl_id, "writing Goal Position", comm, error, allow_alert=True)

    def _w(self, nbytes, dxl_id, addr, value, what, *, allow_alert=False):
        fn = {1: self._packet.write1ByteTxRx, 2: self._packet.write2ByteTxRx, 4: self._packet.write4ByteTxRx}[nbytes]
        comm, error = fn(self._port, dxl_id, addr, int(value) & ((1 << (8 * nbytes)) - 1))
        self._check(dxl_id, what, comm, error, allow_alert=allow_alert)

    # --- life cycle -------------------------------------------------------------------
    def _connect(self):
        if self._port is None or self._packet is None:
            try:
                import dynamixel_sdk
            except ImportError:
                raise ImportError(
                    "DynamixelCableDrive needs dynamixel-sdk: pip install 'tendon_jax[hardware]'"
                ) from None
            if self._port is None:
                rdt_us = 500 if self.return_delay_time is None else self.return_delay_time
                self._port = _port_with_latency(dynamixel_sdk, self.port, self.latency_timer,
                                                1e-3 * rdt_us * len(self.ids))
            if self._packet is None:
                self._packet = dynamixel_sdk.PacketHandler(2.0)
        gsw, gsr = self._group_classes
        if self.sync and (gsw is None or gsr is None):
            try:
                import dynamixel_sdk
            except ImportError:
                raise ImportError(
                    "DynamixelCableDrive(sync=True) needs dynamixel-sdk's GroupSyncWrite/GroupSyncRead: "
                    "pip install 'tendon_jax[hardware]' (or pass group_sync_write=, group_sync_read=)"
                ) from None
            gsw = gsw or dynamixel_sdk.GroupSyncWrite
            gsr = gsr or dynamixel_sdk.GroupSyncRead
        if self.sync:
            version = getattr(self._packet, "getProtocolVersion", lambda: 2.0)()
            if version != 2.0:
                raise ValueError(f"sync: Sync Read needs protocol 2.0, the packet handler speaks {version}; use sync=False")
            self._gsw_position = gsw(self._port, self._packet, ADDR_GOAL_POSITION, 4)
            self._gsw_current = gsw(self._port, self._packet, ADDR_GOAL_CURRENT, 2)
            self._gsr = gsr(self._port, self._packet, *SYNC_READ_BLOCK)
            for dxl_id in self.ids:
                if not self._gsr.addParam(dxl_id):
                    raise ValueError(f"ids: id {dxl_id} refused by GroupSyncRead (duplicate or protocol 1.0)")
        if not self._port.openPort():
            raise BusError(f"cannot open {self.port}")
        if not self._port.setBaudRate(self.baudrate):
            self._port.closePort()
            raise BusError(f"cannot set {self.port} to {self.baudrate} baud")
        try:
            for i, dxl_id in enumerate(self.ids):
                bits = self._hardware_error(dxl_id)
                if bits:
                    raise MotorFault(
                        f"id {dxl_id}: hardware error 0x{bits:02x} ({decode_hardware_error(bits)}): "
                        "power-cycle or reboot the drive"
                    )
                # EEPROM (torque must be off): mode, current limit, position limits.
                self._w(1, dxl_id, ADDR_TORQUE_ENABLE, 0, "torque off")
                self._w(1, dxl_id, ADDR_OPERATING_MODE, MODE_CURRENT_BASED_POSITION, "writing Operating Mode")
                self._w(2, dxl_id, ADDR_CURRENT_LIMIT, self.current_units[i], "writing Current Limit")
                # Min/Max Position Limit (48/52) act in position mode (3) only; in mode 5
                # (multi-turn) the drive ignores them, so _write clips in software.
                if self.return_delay_time is not None:
                    self._w(1, dxl_id, ADDR_RETURN_DELAY_TIME, self.return_delay_time // 2, "writing Return Delay Time")
                self._w(1, dxl_id, ADDR_BUS_WATCHDOG, 0, "clearing Bus Watchdog")
                if self.zeroing == "unwrap":
                    self._home(i, dxl_id)
                self._check_cancel("connect")
                if self.sync:
                    # Indirect Data 1-7 <- Hardware Error Status, Present Current, Present Position.
                    for k, src in enumerate(INDIRECT_SOURCES):
                        self._w(2, dxl_id, ADDR_INDIRECT_ADDRESS_1 + 2 * k, src, f"writing Indirect Address {k + 1}")
        except BaseException:
            self._port.closePort()
            raise

    def _check_cancel(self, stage):
        if self.cancel is not None and self.cancel():
            raise Cancelled(f"stop asked for during {stage}")

    def _home(self, i, dxl_id):
        """Zeroing: put the power-up Present Position into the calibrated window.

        At power-up an XM430 restarts its multi-turn position within one turn [0, 4095].
        The working window (position limits, from u_max to slack + margin) spans less
        than one turn, so exactly one position p + 4096 m lies in it (or none: the cable
        is outside its range, refuse). Homing Offset (20) = 4096 m makes Present and Goal
        Position read in the calibration's counts. A window of a turn or more cannot be
        unwrapped: zero the drive by hand (see the README) and use ``zeroing="none"``.
        """
        self._w(4, dxl_id, ADDR_HOMING_OFFSET, 0, "clearing Homing Offset")
        value, comm, error = self._packet.read4ByteTxRx(self._port, dxl_id, ADDR_PRESENT_POSITION)
        self._check(dxl_id, "reading Present Position", comm, error)
        p = _signed(value, 4)
        lo, hi = self.position_limits[i]
        if hi - lo >= PULSES_PER_REV:
            raise ValueError(f"zeroing: the position window of id {dxl_id} ({hi - lo} pulses) is a turn or more; "
                             "it cannot be unwrapped: zero by hand and use zeroing = 'none'")
        m = math.ceil((lo - p) / PULSES_PER_REV)
        if not lo <= p + PULSES_PER_REV * m <= hi:
            raise PositionLimitError(
                f"id {dxl_id}: position {p} (mod {PULSES_PER_REV}) is outside the calibrated window [{lo}, {hi}] "
                "in every turn: the cable is slack beyond the margin or over-tensioned; refusing to start")
        self.homing_offsets[i] = PULSES_PER_REV * m
        if m:
            self._w(4, dxl_id, ADDR_HOMING_OFFSET, PULSES_PER_REV * m, "writing Homing Offset")

    def _enable(self):
        self._check_cancel("enable")
        positions = self.read_state()[0]
        for dxl_id, p, (lo, hi) in zip(self.ids, positions, self.position_limits):
            if not lo <= p <= hi:
                raise PositionLimitError(f"id {dxl_id}: present position {p} outside the limits [{lo}, {hi}]: "
                                         "refusing to enable")
        on = []
        try:
            self._enable_drives(on)
        except BaseException:
            # undo a partial enable: every drive that may have torque on goes off
            for dxl_id in self.ids:
                try:
                    self._w(1, dxl_id, ADDR_TORQUE_ENABLE, 0, "torque off (undoing enable)", allow_alert=True)
                except Exception:  # noqa: BLE001 - try every drive
                    pass
            raise

    def _enable_drives(self, on):
        if self.sync:
            self._sync_write(self._gsw_current, list(self.current_units), 2, "writing Goal Current")
            # Hold where the motors are: no jump when the torque comes on.
            positions = self.read_state()[0]
            self._sync_write(self._gsw_position, positions, 4, "writing Goal Position")
        else:
            for dxl_id, units in zip(self.ids, self.current_units):
                self._w(2, dxl_id, ADDR_GOAL_CURRENT, units, "writing Goal Current")
                value, comm, error = self._packet.read4ByteTxRx(self._port, dxl_id, ADDR_PRESENT_POSITION)
                self._check(dxl_id, "reading Present Position", comm, error)
                self._w(4, dxl_id, ADDR_GOAL_POSITION, _signed(value, 4), "writing Goal Position")
        for dxl_id in self.ids:
            self._check_cancel("enable")
            self._w(1, dxl_id, ADDR_TORQUE_ENABLE, 1, "torque on")
            on.append(dxl_id)
            if self.watchdog_ticks:
                self._w(1, dxl_id, ADDR_BUS_WATCHDOG, self.watchdog_ticks, "writing Bus Watchdog")

    def _read_sync(self):
        self.transactions += 1
        start, length = SYNC_READ_BLOCK
        comm = self._gsr.txRxPacket()
        if comm != COMM_SUCCESS:
            raise BusError(f"ids {self.ids}: sync read of Hardware Error/Present Current/Position: "
                           f"{self._packet.getTxRxResult(comm)}")
        positions, currents, hw, wd = [], [], [], []
        for dxl_id in self.ids:
            if not self._gsr.isAvailable(dxl_id, start, length):
                raise BusError(f"id {dxl_id}: sync read: no data in the status packet")
            hw.append(int(self._gsr.getData(dxl_id, start, 1)))
            currents.append(_signed(int(self._gsr.getData(dxl_id, start + 1, 2)), 2) * CURRENT_UNIT_A)
            positions.append(_signed(int(self._gsr.getData(dxl_id, start + 3, 4)), 4))
            wd.append(int(self._gsr.getData(dxl_id, start + 7, 1)) == 0xFF)
        self.watchdog_expired = tuple(wd)
        return positions, currents, hw

    def _read_each(self):
        positions, currents, hw, wd = [], [], [], []
        for dxl_id in self.ids:
            self.transactions += 1
            data, comm, error = self._packet.readTxRx(self._port, dxl_id, *PRESENT_BLOCK)
            self._check(dxl_id, "reading Present Current/Velocity/Position", comm, error, allow_alert=True)
            b = bytes(int(x) & 0xFF for x in data)
            currents.append(_signed(int.from_bytes(b[0:2], "little"), 2) * CURRENT_UNIT_A)
            positions.append(_signed(int.from_bytes(b[6:10], "little"), 4))
            hw.append(self._hardware_error(dxl_id) if error & ERRBIT_ALERT else 0)
            if self.watchdog_ticks:
                # Bus Watchdog (98) reads 0xFF once it expired (then the drive ignores goal writes
                # until cleared, see _write): the sync-read block carries it, per drive it is a read
                # of its own (one transaction more per drive and period)
                self.transactions += 1
                value, comm, error = self._packet.read1ByteTxRx(self._port, dxl_id, ADDR_BUS_WATCHDOG)
                self._check(dxl_id, "reading Bus Watchdog", comm, error, allow_alert=True)
                wd.append(int(value) == 0xFF)
            else:
                wd.append(False)
        self.watchdog_expired = tuple(wd)
        return positions, currents, hw

    def read_state(self):
        """Present positions [pulses], currents [A], lengths [m], tensions [N] and status.

        With ``sync`` one Sync Read (one instruction, a status packet from each drive).
        """
        positions, currents, hw = self._read_sync() if self.sync else self._read_each()
        lengths = [c.length_of_position(p) for c, p in zip(self.calibration, positions)]
        tensions = [c.tension_of_length(L) for c, L in zip(self.calibration, lengths)]
        wd = getattr(self, "watchdog_expired", (False, False))
        ok = not any(hw) and not any(wd)
        msg = "; ".join(
            [f"id {i}: hardware error 0x{b:02x} ({decode_hardware_error(b)})" for i, b in zip(self.ids, hw) if b]
            + [f"id {i}: bus watchdog expired (no instruction for {WATCHDOG_UNIT_S * self.watchdog_ticks * 1e3:.0f} ms): "
               "the drive holds and ignores goal writes" for i, w in zip(self.ids, wd) if w]
        )
        status = MotorStatus(ok=ok, hardware_error=tuple(hw), enabled=self.state == "active", message=msg)
        self.last_currents = tuple(currents)
        return positions, currents, lengths, tensions, status

    def period_bus_time(self) -> float:
        """An estimate [s] of one period's bus time: the goals' write and the status read on the wire
        (10 bits a byte at ``baudrate``; Protocol 2.0 packet sizes: a Sync Write of 14 + 5 n bytes,
        a Sync Read of 14 + n, each status packet 11 + 8; with ``sync=False`` each drive's own
        packets and their replies), the Return Delay Time before each status packet (500 us when
        left at the factory value) and the USB adapter's latency timer, which holds a reply that
        short until it expires, once per reply awaited.
        At 1 Mbps, Return Delay 0 and a 1 ms timer: ~1.8 ms for two drives; at the factory 57600
        baud and 500 us: 14.5 ms + the timer, over a 200 Hz period."""
        n = len(self.ids)
        if self.sync:  # a Sync Write (no reply), a Sync Read and each drive's status packet
            wire, replies, reads = (14 + 5 * n) + (14 + n) + n * (11 + SYNC_READ_BLOCK[1]), n, 1
        else:  # per drive: a Write of the 4-byte goal (16 bytes, its 11-byte status), a Read of
            # PRESENT_BLOCK (14, its status 11 + 10) and, with a watchdog, of Bus Watchdog (14, 12)
            per = (16 + 11) + (14 + 11 + PRESENT_BLOCK[1]) + ((14 + 12) if self.watchdog_ticks else 0)
            replies = n * (3 if self.watchdog_ticks else 2)
            wire, reads = n * per, replies
        rdt = (500 if self.return_delay_time is None else self.return_delay_time) * 1e-6
        return 10.0 * wire / self.baudrate + replies * rdt + reads * 1e-3 * self.latency_timer

    def current_tensions(self, currents) -> tuple[float, float]:
        """Cable tensions [N] that the present currents [A] hold: direction k_t I / r (0 if pushing)."""
        return tuple(max(c.direction * XM430_W350_TORQUE_CONSTANT * i / c.spool_radius, 0.0)
                     for c, i in zip(self.calibration, currents))

    def _read(self):
        _, currents, lengths, tensions, status = self.read_state()
        return Reading(t=self.clock.now(), theta=math.nan, tensions=tuple(tensions), lengths=tuple(lengths),
                       status=status, valid=False, current_tensions=self.current_tensions(currents))

    def _disable(self):
        errors = [e for e in (self._torque_off(dxl_id) for dxl_id in self.ids) if e]  # every drive, even if one fails
        if errors:
            raise DisableError("disabling the drives: " + "; ".join(errors))

    def _torque_off(self, dxl_id) -> str:
        """Torque off on one drive, confirmed: up to :data:`TORQUE_OFF_TRIES` writes of Torque Enable
        (64) = 0, each read back; '' once it reads 0, else what failed. One lost status packet is
        no failure (the write is repeated), and a write whose reply was lost is not taken for done."""
        last = ""
        for _ in range(TORQUE_OFF_TRIES):
            try:
                # a drive in alert still turns its torque off: that is no failure here
                self._w(1, dxl_id, ADDR_TORQUE_ENABLE, 0, "torque off", allow_alert=True)
                value, comm, error = self._packet.read1ByteTxRx(self._port, dxl_id, ADDR_TORQUE_ENABLE)
                self._check(dxl_id, "reading Torque Enable back", comm, error, allow_alert=True)
                if int(value) == 0:
                    return ""
                last = f"id {dxl_id}: Torque Enable reads {int(value)} after torque off"
            except DeviceError as e:
                last = str(e)
        return f"{last} ({TORQUE_OFF_TRIES} tries; torque NOT confirmed off)"

    def _disconnect(self):
        self._port.closePort()


class HardwareRig(Device):
    """The robot as one device: cable drives + tip tracker (+ optional load cells).

    ``read()`` merges the tracker's theta and pose with the drives' lengths, status and
    tensions (from the load cells if given, else from the length calibration).
    """

    def __init__(self, drive: DynamixelCableDrive, tracker, tension_sensor: TensionSensor | None = None, *, clock=None):
        super().__init__()
        self.drive = drive
        self.tracker = tracker
        self.tension_sensor = tension_sensor
        self.n = getattr(tracker, "n", None)
        self.clock = clock if clock is not None else getattr(tracker, "clock", None) or MonotonicClock()
        for part in (drive, tracker):
            if getattr(part, "clock", self.clock) is not self.clock:
                part.clock = self.clock

    def _connect(self):
        self.drive.cancel = self.cancel
        self.drive.connect()
        try:
            self.tracker.connect()
            if self.tension_sensor is not None:
                self.tension_sensor.connect()
        except BaseException:
            self.drive.disconnect()
            raise

    @property
    def cap_tensions(self) -> tuple[float, float]:
        """The cable tension [N] each drive's current cap holds, k_t Current Limit / r (1.5 u_max by
        default; :attr:`SafetyLimits.cap_time` safe-stops a drive held there)."""
        return tuple(XM430_W350_TORQUE_CONSTANT * i / c.spool_radius
                     for c, i in zip(self.drive.calibration, self.drive.current_limit))

    @property
    def sample_rate(self):
        """The tracker's frame rate [Hz] (the drives answer every period)."""
        return getattr(self.tracker, "sample_rate", None)

    def _enable(self):
        self.drive.cancel = self.cancel
        self.tracker.enable()
        try:
            self.drive.enable()
        except BaseException:
            self.tracker.disable()
            raise

    def _read(self):
        r = self.tracker.read()
        _, currents, lengths, tensions, status = self.drive.read_state()
        if self.tension_sensor is not None:
            tensions = tuple(float(x) for x in self.tension_sensor.read())
            fs = getattr(self.tension_sensor, "full_scale", None)
            if fs is not None and any(abs(x) >= fs for x in tensions):
                # the loop safe-stops on it (a sensor error) after the drives' own status, and logs
                # the reading
                r = dataclasses.replace(r, extra={**(r.extra or {}), "load_cell_full_scale": float(fs)})
        return dataclasses.replace(r, tensions=tuple(tensions), lengths=tuple(lengths), status=status,
                                   current_tensions=self.drive.current_tensions(currents))

    def read_drives(self) -> Reading:
        """The drives only (the safe stop's hold: the tracker may be the fault)."""
        _, currents, lengths, tensions, status = self.drive.read_state()
        return Reading(t=self.clock.now(), theta=math.nan, tensions=tuple(tensions), lengths=tuple(lengths),
                       status=status, valid=False, current_tensions=self.drive.current_tensions(currents))

    def _write(self, u):
        self.drive.write(u)

    def _disable(self):
        # both parts, each whatever the other did; a tracker that fails to stop does not hide the
        # drives' own failure, nor make drives that did turn off count as on
        errors, drives_off = [], True
        for part, name in ((self.drive, "drives"), (self.tracker, "tracker")):
            try:
                part.disable()
            except Exception as e:  # noqa: BLE001 - stop every part, report every failure
                errors.append(f"{name}: {type(e).__name__}: {e}")
                drives_off = drives_off and part is not self.drive
        if errors:
            raise DisableError("; ".join(errors), drives_disabled=drives_off)

    def _disconnect(self):
        try:
            self.drive.disconnect()
        finally:
            try:
                self.tracker.disconnect()
            finally:
                if self.tension_sensor is not None:
                    self.tension_sensor.disconnect()
