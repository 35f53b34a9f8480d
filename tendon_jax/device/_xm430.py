"""A simulated Dynamixel XM430-W350 on a Protocol 2.0 bus: control table, servo dynamics, bus.

Written from the ROBOTIS e-manual (emanual.robotis.com/docs/en/dxl/x/xm430-w350/, control
table of firmware 45+), not from :mod:`._dynamixel` (the code under test): every address,
size, access, default and range below is the manual's. Units: Current 2.69 mA,
Velocity 0.229 rpm, Position 4096 pulses per turn, Bus Watchdog 20 ms, Return Delay 2 us.

The servo model (:class:`XM430`) is a motor and gearbox with inertia ``J`` [kg m^2] and
viscous friction ``b`` [N m s/rad] at the output shaft, torque ``kt I`` (``kt`` =
:data:`XM430_W350_KT`), driven in *current-based position* mode (5) by a PD position loop
whose current command is clipped to min(Goal Current, Current Limit): the position follows
the goal with the dynamics of the loop and the load, not at once, and never faster than the
no-load speed (46 rpm at 12 V: the back-EMF leaves no current there). Present Current is that
current, so a steady load torque ``tau_load`` reads as ``tau_load / kt``.

Also modelled: EEPROM (address < 64) is writable only with the torque off (Access Error);
read-only items refuse writes; out-of-range values give a Data Range Error; a Hardware
Error Status bit that the Shutdown item (63) selects turns the torque off and sets the
ALERT bit of every status packet; Indirect Address k makes Indirect Data k an alias; the
Bus Watchdog stops the goal (value 0xFF) when no instruction arrives in time; at power-up
(and Reboot) the multi-turn Present Position restarts within one turn [0, 4095].
"""

from __future__ import annotations

import dataclasses
import math

from . import _protocol2 as p2

#: XM430-W350 torque constant [N m / A] at the output shaft: stall torque 4.1 N m at
#: stall current 2.3 A (12.0 V), e-manual "Specifications" (performance data). The no-load
#: current (0.12 A at 12 V) is friction, not load, so tension from current is an upper bound.
XM430_W350_KT = 4.1 / 2.3
#: Stall current [A] and no-load speed [rad/s] at 12.0 V (e-manual: 2.3 A, 46 rpm): the
#: current the supply can push falls linearly to 0 at the no-load speed.
STALL_CURRENT = 2.3
NO_LOAD_SPEED = 46 * 2 * math.pi / 60
PULSES_PER_REV = 4096
CURRENT_UNIT = 2.69e-3  # A
VELOCITY_UNIT = 0.229 * 2 * math.pi / 60  # rad/s
MODEL_NUMBER = 1020
FIRMWARE = 45


@dataclasses.dataclass(frozen=True)
class Item:
    """One control-table item: address, size [bytes], access ('R'/'RW'), default, range, signed."""

    name: str
    addr: int
    size: int
    access: str
    default: int
    lo: int | None = None
    hi: int | None = None
    signed: bool = False


#: The XM430-W350 control table (e-manual), EEPROM area then RAM area.
CONTROL_TABLE = (
    Item("Model Number", 0, 2, "R", MODEL_NUMBER),
    Item("Model Information", 2, 4, "R", 0),
    Item("Firmware Version", 6, 1, "R", FIRMWARE),
    Item("ID", 7, 1, "RW", 1, 0, 252),
    Item("Baud Rate", 8, 1, "RW", 1, 0, 7),
    Item("Return Delay Time", 9, 1, "RW", 250, 0, 254),
    Item("Drive Mode", 10, 1, "RW", 0, 0, 13),
    Item("Operating Mode", 11, 1, "RW", 3, 0, 16),
    Item("Secondary ID", 12, 1, "RW", 255, 0, 255),
    Item("Protocol Type", 13, 1, "RW", 2, 1, 2),
    Item("Homing Offset", 20, 4, "RW", 0, -1044479, 1044479, True),
    Item("Moving Threshold", 24, 4, "RW", 10, 0, 1023),
    Item("Temperature Limit", 31, 1, "RW", 80, 0, 100),
    Item("Max Voltage Limit", 32, 2, "RW", 160, 60, 160),
    Item("Min Voltage Limit", 34, 2, "RW", 95, 60, 160),
    Item("PWM Limit", 36, 2, "RW", 885, 0, 885),
    Item("Current Limit", 38, 2, "RW", 1193, 0, 1193),
    Item("Velocity Limit", 44, 4, "RW", 200, 0, 1023),
    Item("Max Position Limit", 48, 4, "RW", 4095, 0, 4095),
    Item("Min Position Limit", 52, 4, "RW", 0, 0, 4095),
    Item("Startup Configuration", 60, 1, "RW", 0, 0, 3),
    Item("Shutdown", 63, 1, "RW", 52, 0, 255),
    Item("Torque Enable", 64, 1, "RW", 0, 0, 1),
    Item("LED", 65, 1, "RW", 0, 0, 1),
    Item("Status Return Level", 68, 1, "RW", 2, 0, 2),
    Item("Registered Instruction", 69, 1, "R", 0),
    Item("Hardware Error Status", 70, 1, "R", 0),
    Item("Velocity I Gain", 76, 2, "RW", 1920, 0, 16383),
    Item("Velocity P Gain", 78, 2, "RW", 100, 0, 16383),
    Item("Position D Gain", 80, 2, "RW", 0, 0, 16383),
    Item("Position I Gain", 82, 2, "RW", 0, 0, 16383),
    Item("Position P Gain", 84, 2, "RW", 800, 0, 16383),
    Item("Feedforward 2nd Gain", 88, 2, "RW", 0, 0, 16383),
    Item("Feedforward 1st Gain", 90, 2, "RW", 0, 0, 16383),
    Item("Bus Watchdog", 98, 1, "RW", 0, 0, 127),
    Item("Goal PWM", 100, 2, "RW", 0, -885, 885, True),
    Item("Goal Current", 102, 2, "RW", 0, -1193, 1193, True),
    Item("Goal Velocity", 104, 4, "RW", 0, -200, 200, True),
    Item("Profile Acceleration", 108, 4, "RW", 0, 0, 32767),
    Item("Profile Velocity", 112, 4, "RW", 0, 0, 32767),
    Item("Goal Position", 116, 4, "RW", 0, -1048575, 1048575, True),
    Item("Realtime Tick", 120, 2, "R", 0),
    Item("Moving", 122, 1, "R", 0),
    Item("Moving Status", 123, 1, "R", 0),
    Item("Present PWM", 124, 2, "R", 0, signed=True),
    Item("Present Current", 126, 2, "R", 0, signed=True),
    Item("Present Velocity", 128, 4, "R", 0, signed=True),
    Item("Present Position", 132, 4, "R", 0, signed=True),
    Item("Velocity Trajectory", 136, 4, "R", 0, signed=True),
    Item("Position Trajectory", 140, 4, "R", 0, signed=True),
    Item("Present Input Voltage", 144, 2, "R", 120),
    Item("Present Temperature", 146, 1, "R", 30),
    Item("Backup Ready", 147, 1, "R", 0),
    *(Item(f"Indirect Address {k + 1}", 168 + 2 * k, 2, "RW", 224 + k, 64, 661) for k in range(28)),
    *(Item(f"Indirect Data {k + 1}", 224 + k, 1, "RW", 0, 0, 255) for k in range(28)),
)
ITEMS = {it.name: it for it in CONTROL_TABLE}

#: Baud Rate (8) values and their line rates [baud] (e-manual, XM430-W350 *Baud Rate*; factory 1:
#: 57600). A drive understands nothing sent at another rate.
BAUD_RATES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000, 7: 4_500_000}
_BY_ADDR = {it.addr: it for it in CONTROL_TABLE}
EEPROM_END = 64
TABLE_SIZE = 252
INDIRECT_ADDRESS_1, INDIRECT_DATA_1, N_INDIRECT = 168, 224, 28
SHUTDOWN_BITS_DEFAULT = 52  # overheating | electrical shock | overload


class XM430:
    """One simulated XM430-W350: control table + current-based position servo (see module doc).

    ``position`` [pulses] is the shaft's true multi-turn position at power-up; the
    reported Present Position starts within one turn of it (``position mod 4096``).
    ``J``, ``b``: output inertia [kg m^2] and viscous friction [N m s/rad]; ``kp`` [A/rad],
    ``kd`` [A s/rad]: the PD position loop (defaults: ~25 Hz, damping ~0.7 with ``J``);
    ``tau_c`` [N m]: Coulomb friction of the gearbox (0.4 N of cable tension on a 10 mm spool).
    """

    def __init__(self, dxl_id: int = 1, *, position: float = 2048.0, J: float = 0.002, b: float = 0.02,
                 kp: float = 28.0, kd: float = 0.25, kt: float = XM430_W350_KT, tau_c: float = 0.004):
        self.mem = bytearray(TABLE_SIZE)
        self.J, self.b, self.kp, self.kd, self.kt = float(J), float(b), float(kp), float(kd), float(kt)
        self.tau_c = float(tau_c)
        self.phi = float(position) * 2 * math.pi / PULSES_PER_REV  # true shaft angle [rad], multi-turn
        self.omega = 0.0
        self.current = 0.0
        self.watchdog_idle = 0.0
        self.power_up(dxl_id)

    # --- memory -----------------------------------------------------------------------
    def power_up(self, dxl_id: int | None = None) -> None:
        """Power-on (or Reboot): defaults, torque off; the multi-turn count restarts within one turn."""
        keep_id = self.get("ID") if dxl_id is None else dxl_id
        eeprom = bytes(self.mem[:EEPROM_END]) if dxl_id is None else None
        for it in CONTROL_TABLE:
            self._store(it.addr, it.size, it.default)
        if eeprom is not None:  # EEPROM survives a reboot
            self.mem[:EEPROM_END] = eeprom
        self._store(ITEMS["ID"].addr, 1, keep_id)
        raw = self.phi * PULSES_PER_REV / (2 * math.pi)
        self.turn_offset = math.floor(raw / PULSES_PER_REV) * PULSES_PER_REV
        self.omega = self.current = 0.0
        self._store(ITEMS["Goal Position"].addr, 4, int(round(self.present_position())))
        self.publish()

    def _store(self, addr, size, value):
        self.mem[addr:addr + size] = (int(value) & ((1 << (8 * size)) - 1)).to_bytes(size, "little")

    def get(self, name: str) -> int:
        """The value of a control-table item (signed where the manual says so)."""
        it = ITEMS[name]
        v = int.from_bytes(self.mem[it.addr:it.addr + it.size], "little")
        if it.signed and v >= 1 << (8 * it.size - 1):
            v -= 1 << (8 * it.size)
        return v

    def _resolve(self, addr: int) -> int:
        k = addr - INDIRECT_DATA_1
        if 0 <= k < N_INDIRECT:
            a = INDIRECT_ADDRESS_1 + 2 * k
            return int.from_bytes(self.mem[a:a + 2], "little")
        return addr

    def read(self, addr: int, length: int) -> tuple[bytes, int]:
        """Bytes at ``addr`` (Indirect Data resolved); returns (data, error number)."""
        if addr < 0 or addr + length > TABLE_SIZE or length < 1:
            return b"", p2.ERR_ACCESS
        return bytes(self.mem[self._resolve(a)] if self._resolve(a) < TABLE_SIZE else 0
                     for a in range(addr, addr + length)), 0

    def write(self, addr: int, data: bytes) -> int:
        """Write ``data`` at ``addr`` as the drive does; returns the error number (0 = done)."""
        if addr < 0 or addr + len(data) > TABLE_SIZE or not data:
            return p2.ERR_ACCESS
        # resolve aliases first, item by item
        targets = [self._resolve(a) for a in range(addr, addr + len(data))]
        i = 0
        plan = []
        while i < len(data):
            it = _BY_ADDR.get(targets[i])
            if it is None:
                return p2.ERR_ACCESS
            chunk = bytes(data[i:i + it.size])
            if len(chunk) != it.size or targets[i:i + it.size] != list(range(it.addr, it.addr + it.size)):
                return p2.ERR_DATA_LENGTH
            if it.access != "RW":
                return p2.ERR_ACCESS
            if it.addr < EEPROM_END and self.get("Torque Enable"):
                return p2.ERR_ACCESS
            v = int.from_bytes(chunk, "little")
            if it.signed and v >= 1 << (8 * it.size - 1):
                v -= 1 << (8 * it.size)
            if it.lo is not None and not it.lo <= v <= it.hi:
                return p2.ERR_DATA_RANGE
            if it.name.startswith("Goal") and self.get("Bus Watchdog") == -1 & 0xFF:
                return p2.ERR_ACCESS  # the watchdog fired: goals are locked until it is cleared
            plan.append((it, v))
            i += it.size
        for it, v in plan:
            self._apply(it, v)
        return 0

    def _apply(self, it: Item, v: int) -> None:
        if it.name == "Torque Enable" and v and self.get("Hardware Error Status"):
            return  # stays off while in error (Reboot clears it)
        if it.name == "Torque Enable" and v:
            self._store(ITEMS["Goal Position"].addr, 4, int(round(self.present_position())))
            self.watchdog_idle = 0.0
        self._store(it.addr, it.size, v)
        if it.name == "Homing Offset":
            self.publish()

    def set_hardware_error(self, bits: int) -> None:
        """Set Hardware Error Status bits (fault injection); the Shutdown bits turn the torque off."""
        self._store(ITEMS["Hardware Error Status"].addr, 1, bits & 0xFF)
        if bits & self.get("Shutdown"):
            self._store(ITEMS["Torque Enable"].addr, 1, 0)

    @property
    def error_byte(self) -> int:
        """The ALERT bit of status packets."""
        return p2.ERR_ALERT if self.get("Hardware Error Status") else 0

    # --- dynamics ---------------------------------------------------------------------
    def present_position(self) -> float:
        """Present Position [pulses, float]: multi-turn since power-up, plus Homing Offset."""
        return self.phi * PULSES_PER_REV / (2 * math.pi) - self.turn_offset + self.get("Homing Offset")

    def instruction_received(self) -> None:
        """Any instruction resets the Bus Watchdog's timer."""
        self.watchdog_idle = 0.0

    def step(self, dt: float, load_torque: float, publish: bool = True) -> None:
        """Advance ``dt`` [s] with ``load_torque`` [N m] on the shaft (positive = towards +position).

        ``publish=False`` leaves the Present Position/Current/Velocity registers as they were
        (a caller that takes several substeps under one lock, so that no packet can read
        between them, writes them once after the last: :meth:`publish`)."""
        wd = self.get("Bus Watchdog")
        torque_on = bool(self.get("Torque Enable"))
        if torque_on and 0 < wd <= 127:
            self.watchdog_idle += dt
            if self.watchdog_idle > wd * 0.020:
                self._store(ITEMS["Bus Watchdog"].addr, 1, 0xFF)
                self._store(ITEMS["Goal Position"].addr, 4, int(round(self.present_position())))
        if torque_on:
            i_max = min(abs(self.get("Goal Current")), self.get("Current Limit")) * CURRENT_UNIT
            goal = self.get("Goal Position")
            err = (goal - self.present_position()) * 2 * math.pi / PULSES_PER_REV
            i = min(max(self.kp * err - self.kd * self.omega, -i_max), i_max)
            if i * self.omega > 0:  # the 12 V supply: the back-EMF caps the current at speed
                i = math.copysign(min(abs(i), STALL_CURRENT * max(0.0, 1.0 - abs(self.omega) / NO_LOAD_SPEED)), i)
            self.current = i
        else:
            self.current = 0.0
        # semi-implicit Euler on the shaft, with Coulomb friction tau_c (sticks at rest)
        tau = self.kt * self.current + load_torque - self.b * self.omega
        if not (self.omega == 0.0 and abs(tau) <= self.tau_c):
            w = self.omega + dt * (tau - math.copysign(self.tau_c, self.omega if self.omega else tau)) / self.J
            self.omega = 0.0 if self.omega and w * self.omega < 0 else w
            self.phi += dt * self.omega
        if publish:
            self.publish()

    def publish(self) -> None:
        """Write the present state into the Present Position/Current/Velocity registers."""
        self._store(ITEMS["Present Position"].addr, 4, int(round(self.present_position())))
        self._store(ITEMS["Present Current"].addr, 2, int(round(self.current / CURRENT_UNIT)))
        self._store(ITEMS["Present Velocity"].addr, 4, int(round(self.omega / VELOCITY_UNIT)))


class Bus:
    """Protocol 2.0 instructions in, status packets out, for a set of :class:`XM430` s.

    :meth:`handle` takes one received packet and returns the status packets to send, in
    order. Fault injection: ``drop[id] = n`` (the next n status packets of ``id`` are not
    sent), ``corrupt[id] = n`` (sent with a wrong CRC).
    """

    def __init__(self, servos: dict[int, XM430]):
        self.servos = servos
        self.drop: dict[int, int] = {}
        self.corrupt: dict[int, int] = {}
        self.instructions = 0

    def _reply(self, dxl_id: int, error: int, data: bytes = b"") -> list[bytes]:
        s = self.servos[dxl_id]
        if self.drop.get(dxl_id, 0) > 0:
            self.drop[dxl_id] -= 1
            return []
        pkt = p2.status_packet(dxl_id, error | s.error_byte, data)
        if self.corrupt.get(dxl_id, 0) > 0:
            self.corrupt[dxl_id] -= 1
            pkt = pkt[:-1] + bytes(((pkt[-1] + 1) & 0xFF,))
        return [pkt]

    def handle(self, dxl_id: int, inst: int, params: bytes, crc_ok: bool) -> list[bytes]:
        """The status packets answering one instruction packet."""
        self.instructions += 1
        targets = list(self.servos) if dxl_id == p2.BROADCAST_ID else ([dxl_id] if dxl_id in self.servos else [])
        for t in targets:
            self.servos[t].instruction_received()
        if not crc_ok:
            return [r for t in targets if dxl_id != p2.BROADCAST_ID for r in self._reply(t, p2.ERR_CRC)]
        if inst == p2.INST_PING:
            return [r for t in targets for r in self._reply(t, 0, MODEL_NUMBER.to_bytes(2, "little") + bytes((FIRMWARE,)))]
        if inst == p2.INST_READ and dxl_id in self.servos:
            if len(params) != 4:
                return self._reply(dxl_id, p2.ERR_DATA_LENGTH)
            addr, n = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
            data, err = self.servos[dxl_id].read(addr, n)
            return self._reply(dxl_id, err, data if not err else b"")
        if inst == p2.INST_WRITE:
            if len(params) < 3:
                return [] if dxl_id == p2.BROADCAST_ID else self._reply(dxl_id, p2.ERR_DATA_LENGTH)
            addr = int.from_bytes(params[:2], "little")
            out = []
            for t in targets:
                err = self.servos[t].write(addr, params[2:])
                if dxl_id != p2.BROADCAST_ID:
                    out += self._reply(t, err)
            return out
        if inst == p2.INST_SYNC_WRITE and dxl_id == p2.BROADCAST_ID:
            addr, n = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
            rest = params[4:]
            for j in range(0, len(rest) - n, n + 1):
                sid = rest[j]
                if sid in self.servos:
                    self.servos[sid].instruction_received()
                    self.servos[sid].write(addr, rest[j + 1:j + 1 + n])  # no status packet
            return []
        if inst == p2.INST_SYNC_READ and dxl_id == p2.BROADCAST_ID:
            addr, n = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
            out = []
            for sid in params[4:]:
                if sid in self.servos:
                    self.servos[sid].instruction_received()
                    data, err = self.servos[sid].read(addr, n)
                    out += self._reply(sid, err, data if not err else b"")
            return out
        if inst == p2.INST_REBOOT:
            out = []
            for t in targets:
                out += self._reply(t, 0)
                self.servos[t].power_up()
            return out
        return [r for t in targets if dxl_id != p2.BROADCAST_ID for r in self._reply(t, p2.ERR_INSTRUCTION)]
