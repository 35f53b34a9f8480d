"""Fakes of the hardware SDKs, answering like the real ones (tests, dry runs).

- :class:`FakePortHandler` / :class:`FakePacketHandler`: the dynamixel-sdk objects of
  protocol 2.0 over a simulated bus of :class:`FakeXM430` control tables. They return the
  SDK's tuples (``(comm_result, error)`` for writes, ``(value, comm_result, error)`` for
  reads), refuse EEPROM writes while the torque is on (access error, as the drive does),
  set the ALERT bit (0x80) of every status packet while a hardware error is set, and can
  drop packets (``COMM_RX_TIMEOUT``). Every instruction is logged in ``packets``. Sync
  Write (no status packet) and Sync Read (one status packet per addressed drive, in
  order; a drive that is absent or told to stay silent sends none, and the read fails
  with ``COMM_RX_TIMEOUT``) are answered at the packet handler's level
  (``syncWriteTxOnly``, ``syncReadTx``, ``readRx``), as by the SDK's.
- :class:`FakeGroupSyncWrite` / :class:`FakeGroupSyncRead`: the SDK's ``GroupSyncWrite`` /
  ``GroupSyncRead`` API on any packet handler (for machines without dynamixel-sdk).
- :class:`FakeXM430`: the e-manual's control table (:mod:`._xm430`, not the addresses of
  the code under test), with the position following the goal at once.
- :class:`FakeNDITracker`: the sksurgerynditracker ``NDITracker`` API, returning frames
  of a tip pose (mm), which can be dropped (NaN pose), reported with bad quality, or
  repeated (a tracker slower than the loop).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from . import _protocol2 as p2
from ._xm430 import ITEMS, PULSES_PER_REV, XM430

# The SDK's result codes and status-error bits (dynamixel_sdk/robotis_def.py and
# protocol2_packet_handler.py; tests check them against the SDK where it is installed), and
# the e-manual's control table (through ._xm430): never the constants of the code under test.
COMM_SUCCESS = 0
COMM_TX_FAIL = -1001
COMM_RX_TIMEOUT = -3001
COMM_RX_CORRUPT = -3002
COMM_NOT_AVAILABLE = -9000
ERRBIT_ALERT = p2.ERR_ALERT
ERRNUM_ACCESS = p2.ERR_ACCESS
#: e-manual addresses by item name (``ADDR["Goal Position"]`` = 116)
ADDR = {name: it.addr for name, it in ITEMS.items()}

_COMM_TEXT = {
    COMM_SUCCESS: "[TxRxResult] Communication success!",
    COMM_TX_FAIL: "[TxRxResult] Failed transmit instruction packet!",
    COMM_RX_TIMEOUT: "[TxRxResult] There is no status packet!",
    COMM_RX_CORRUPT: "[TxRxResult] Incorrect status packet!",
}
_ERR_TEXT = {
    1: "[RxPacketError] Failed to process the instruction packet!",
    2: "[RxPacketError] Undefined instruction or incorrect instruction!",
    3: "[RxPacketError] CRC doesn't match!",
    4: "[RxPacketError] The data value is out of range!",
    5: "[RxPacketError] The data length does not match as expected!",
    6: "[RxPacketError] The data value exceeds the limit value!",
    7: "[RxPacketError] Writing or Reading is not available to target address!",
}


class FakePortHandler:
    """``dynamixel_sdk.PortHandler``: ``openPort()``, ``setBaudRate(b)``, ``closePort()``."""

    def __init__(self, port_name: str = "/dev/ttyFAKE0", *, can_open: bool = True):
        self.port_name = port_name
        self.can_open = can_open
        self.is_open = False
        self.baudrate = None

    def openPort(self) -> bool:  # noqa: N802 - the SDK's names
        self.is_open = self.can_open
        return self.is_open

    def setBaudRate(self, baudrate: int) -> bool:  # noqa: N802
        self.baudrate = int(baudrate)
        return self.is_open

    def closePort(self) -> None:  # noqa: N802
        self.is_open = False


class FakeXM430(XM430):
    """One XM430-W350 with the e-manual's control table (:class:`._xm430.XM430`: EEPROM locked
    while the torque is on, read-only items, ranges, Indirect Data aliases, Homing Offset, the
    Shutdown bits), at the SDK-call level and without dynamics: while the torque is on the
    shaft follows its goal position at once (the protocol-level servo of rig-sim has the
    current-based position dynamics).

    ``position`` [pulses]: the shaft at power-up (within one turn: the reported position).
    ``get(name)`` reads an item by its e-manual name; ``get(addr, nbytes)`` raw bytes.
    ``hardware_error = bits`` sets Hardware Error Status (a Shutdown bit turns the torque off).
    """

    def __init__(self, position: int = 2048):
        super().__init__(1, position=position)

    def get(self, name_or_addr, nbytes: int | None = None) -> int:
        """An item by name (signed as the manual says), or ``nbytes`` unsigned bytes at an address."""
        if isinstance(name_or_addr, str):
            return super().get(name_or_addr)
        return int.from_bytes(self.read_bytes(name_or_addr, nbytes), "little")

    def read_bytes(self, addr: int, nbytes: int) -> bytes:
        """``nbytes`` at ``addr`` (Indirect Data resolved)."""
        return self.read(addr, nbytes)[0]

    @property
    def torque(self) -> bool:
        """Torque Enable."""
        return bool(super().get("Torque Enable"))

    @property
    def hardware_error(self) -> int:
        """Hardware Error Status."""
        return super().get("Hardware Error Status")

    @hardware_error.setter
    def hardware_error(self, bits: int) -> None:
        self.set_hardware_error(bits)

    def write(self, addr, nbytes, value=None) -> int:
        """Write ``value`` (``nbytes``, little-endian) at ``addr``; returns the packet error number."""
        if value is None:  # the XM430 signature: write(addr, data)
            return super().write(addr, nbytes)
        err = super().write(addr, (int(value) & ((1 << (8 * nbytes)) - 1)).to_bytes(nbytes, "little"))
        goal = ITEMS["Goal Position"].addr
        if not err and self.torque and any(self._resolve(a) == goal for a in range(addr, addr + nbytes)):
            # the shaft at the goal at once: Present Position = goal (see present_position())
            pulses = super().get("Goal Position") - super().get("Homing Offset") + self.turn_offset
            self.phi = pulses * 2 * math.pi / PULSES_PER_REV
            self.publish()
        return err


class FakePacketHandler:
    """``dynamixel_sdk.PacketHandler(2.0)`` on a bus of :class:`FakeXM430` s.

    - ``motors``: ``{id: FakeXM430}``;
    - ``packets``: ``[(op, id, address, value)]`` of every instruction received;
    - ``fail(n, comm)``: the next ``n`` transactions fail with ``comm``;
    - ``fail_after(k, comm, n)``: transactions number ``k .. k+n-1`` (counted from 0) fail;
    - ``silence(dxl_id, n)``: the drive sends no status packet to the next ``n`` Sync Reads.

    A transaction is one instruction with its status packets (a Sync Read is one). A
    failing Sync Write (no status packet to miss) fails only with ``COMM_TX_FAIL``.
    """

    def __init__(self, motors: dict[int, FakeXM430] | None = None, protocol_version: float = 2.0):
        if protocol_version != 2.0:
            raise ValueError("FakePacketHandler speaks protocol 2.0 only")
        self.motors = motors if motors is not None else {1: FakeXM430(), 2: FakeXM430()}
        self.packets: list[tuple[str, int, int, int]] = []
        self.transactions = 0
        self._fail_window: list[tuple[int, int, int]] = []
        self._silent: dict[int, int] = {}
        self._pending: list[tuple[int, bytes | None, int]] = []

    def getProtocolVersion(self) -> float:  # noqa: N802
        return 2.0

    def silence(self, dxl_id: int, n: int = 1) -> None:
        """Drive ``dxl_id`` answers none of the next ``n`` Sync Reads (a missing status packet)."""
        self._silent[dxl_id] = self._silent.get(dxl_id, 0) + int(n)

    # --- fault injection -----------------------------------------------------------
    def fail(self, n: int = 1, comm: int = COMM_RX_TIMEOUT) -> None:
        self._fail_window.append((self.transactions, self.transactions + n, comm))

    def fail_after(self, k: int, comm: int = COMM_RX_TIMEOUT, n: int = 1) -> None:
        self._fail_window.append((k, k + n, comm))

    def _comm(self) -> int:
        k = self.transactions
        self.transactions += 1
        for a, b, comm in self._fail_window:
            if a <= k < b:
                return comm
        return COMM_SUCCESS

    def _status_error(self, motor: FakeXM430, errnum: int = 0) -> int:
        return (ERRBIT_ALERT if motor.hardware_error else 0) | errnum

    # --- SDK API -------------------------------------------------------------------
    def getTxRxResult(self, result: int) -> str:  # noqa: N802
        return _COMM_TEXT.get(result, f"[TxRxResult] Unknown error code {result}!")

    def getRxPacketError(self, error: int) -> str:  # noqa: N802
        if error & ERRBIT_ALERT:
            return "[RxPacketError] Hardware error occurred. Check the error at Control Table (Hardware Error Status)!"
        return _ERR_TEXT.get(error & 0x7F, "")

    def _write(self, nbytes, port, dxl_id, addr, value):
        self.packets.append((f"write{nbytes}", dxl_id, addr, int(value)))
        comm = self._comm()
        if comm != COMM_SUCCESS or not port.is_open or dxl_id not in self.motors:
            return (comm if comm != COMM_SUCCESS else COMM_RX_TIMEOUT), 0
        m = self.motors[dxl_id]
        errnum = m.write(addr, nbytes, value)
        return COMM_SUCCESS, self._status_error(m, errnum)

    def _read(self, nbytes, port, dxl_id, addr):
        self.packets.append((f"read{nbytes}", dxl_id, addr, 0))
        comm = self._comm()
        if comm != COMM_SUCCESS or not port.is_open or dxl_id not in self.motors:
            return 0, (comm if comm != COMM_SUCCESS else COMM_RX_TIMEOUT), 0
        m = self.motors[dxl_id]
        return m.get(addr, nbytes), COMM_SUCCESS, self._status_error(m)

    def write1ByteTxRx(self, port, dxl_id, address, data):  # noqa: N802
        return self._write(1, port, dxl_id, address, data)

    def write2ByteTxRx(self, port, dxl_id, address, data):  # noqa: N802
        return self._write(2, port, dxl_id, address, data)

    def write4ByteTxRx(self, port, dxl_id, address, data):  # noqa: N802
        return self._write(4, port, dxl_id, address, data)

    def read1ByteTxRx(self, port, dxl_id, address):  # noqa: N802
        return self._read(1, port, dxl_id, address)

    def read2ByteTxRx(self, port, dxl_id, address):  # noqa: N802
        return self._read(2, port, dxl_id, address)

    def read4ByteTxRx(self, port, dxl_id, address):  # noqa: N802
        return self._read(4, port, dxl_id, address)

    # --- sync instructions (what GroupSyncWrite / GroupSyncRead call) ---------------
    def syncWriteTxOnly(self, port, start_address, data_length, param, param_length):  # noqa: N802
        """Sync Write: ``param`` = [id, data bytes..., id, data bytes...]; no status packet."""
        step = 1 + int(data_length)
        items = [(int(param[i]), int.from_bytes(bytes(int(b) & 0xFF for b in param[i + 1:i + step]), "little"))
                 for i in range(0, int(param_length), step)]
        self.packets.append(("sync_write", tuple(i for i, _ in items), int(start_address), tuple(v for _, v in items)))
        comm = self._comm()
        if not port.is_open:
            return COMM_TX_FAIL
        if comm == COMM_TX_FAIL:
            return comm
        for dxl_id, value in items:  # no status packet: an error (e.g. EEPROM with torque on) goes unseen
            if dxl_id in self.motors:
                self.motors[dxl_id].write(int(start_address), int(data_length), value)
        return COMM_SUCCESS

    def syncReadTx(self, port, start_address, data_length, param, param_length, *fast_option):  # noqa: N802
        """Sync Read instruction: ``param`` = [id, id, ...]; queues the drives' status packets."""
        ids = tuple(int(i) for i in list(param)[: int(param_length)])
        self.packets.append(("sync_read", ids, int(start_address), int(data_length)))
        comm = self._comm()
        self._pending = []
        if not port.is_open or comm == COMM_TX_FAIL:
            return COMM_TX_FAIL
        for dxl_id in ids:
            m = self.motors.get(dxl_id)
            if comm != COMM_SUCCESS or m is None or self._silent.get(dxl_id, 0) > 0:
                if self._silent.get(dxl_id, 0) > 0:
                    self._silent[dxl_id] -= 1
                self._pending.append((dxl_id, None, comm if comm != COMM_SUCCESS else COMM_RX_TIMEOUT))
            else:
                self._pending.append((dxl_id, m.read_bytes(int(start_address), int(data_length)), self._status_error(m)))
        return COMM_SUCCESS

    def readRx(self, port, dxl_id, length):  # noqa: N802
        """The next status packet of ``dxl_id`` after a Sync Read: ``(data, comm, error)``."""
        for j, (pid, data, err) in enumerate(self._pending):
            if pid == dxl_id:
                del self._pending[j]
                if data is None:
                    return [], err, 0
                return list(data[: int(length)]), COMM_SUCCESS, err
        return [], COMM_RX_TIMEOUT, 0

    def readTxRx(self, port, dxl_id, address, length):  # noqa: N802
        self.packets.append(("read", dxl_id, address, int(length)))
        comm = self._comm()
        if comm != COMM_SUCCESS or not port.is_open or dxl_id not in self.motors:
            return [], (comm if comm != COMM_SUCCESS else COMM_RX_TIMEOUT), 0
        m = self.motors[dxl_id]
        return list(m.read_bytes(address, length)), COMM_SUCCESS, self._status_error(m)


class FakeGroupSyncWrite:
    """``dynamixel_sdk.GroupSyncWrite(port, ph, start_address, data_length)``: ``addParam``,
    ``changeParam``, ``removeParam``, ``clearParam``, ``txPacket`` (one Sync Write)."""

    def __init__(self, port, ph, start_address, data_length):
        self.port, self.ph = port, ph
        self.start_address, self.data_length = int(start_address), int(data_length)
        self.data_dict: dict[int, list[int]] = {}

    def addParam(self, dxl_id, data) -> bool:  # noqa: N802
        if dxl_id in self.data_dict or len(data) > self.data_length:
            return False
        self.data_dict[dxl_id] = list(data)
        return True

    def changeParam(self, dxl_id, data) -> bool:  # noqa: N802
        if dxl_id not in self.data_dict or len(data) > self.data_length:
            return False
        self.data_dict[dxl_id] = list(data)
        return True

    def removeParam(self, dxl_id) -> None:  # noqa: N802
        self.data_dict.pop(dxl_id, None)

    def clearParam(self) -> None:  # noqa: N802
        self.data_dict.clear()

    def txPacket(self) -> int:  # noqa: N802
        if not self.data_dict:
            return COMM_NOT_AVAILABLE
        param = []
        for dxl_id, data in self.data_dict.items():
            param += [dxl_id] + data
        return self.ph.syncWriteTxOnly(self.port, self.start_address, self.data_length, param, len(param))


class FakeGroupSyncRead:
    """``dynamixel_sdk.GroupSyncRead(port, ph, start_address, data_length)``: ``addParam``,
    ``txRxPacket`` (one Sync Read; fails on the first missing status packet),
    ``isAvailable``, ``getData``. Like the SDK's, it drops the status packets' error byte."""

    def __init__(self, port, ph, start_address, data_length):
        self.port, self.ph = port, ph
        self.start_address, self.data_length = int(start_address), int(data_length)
        self.data_dict: dict[int, list[int]] = {}
        self.last_result = False

    def addParam(self, dxl_id) -> bool:  # noqa: N802
        if self.ph.getProtocolVersion() == 1.0 or dxl_id in self.data_dict:
            return False
        self.data_dict[dxl_id] = []
        return True

    def removeParam(self, dxl_id) -> None:  # noqa: N802
        self.data_dict.pop(dxl_id, None)

    def clearParam(self) -> None:  # noqa: N802
        self.data_dict.clear()

    def txRxPacket(self) -> int:  # noqa: N802
        self.last_result = False
        if not self.data_dict:
            return COMM_NOT_AVAILABLE
        ids = list(self.data_dict)
        comm = self.ph.syncReadTx(self.port, self.start_address, self.data_length, ids, len(ids), False)
        if comm != COMM_SUCCESS:
            return comm
        for dxl_id in ids:
            data, comm, _ = self.ph.readRx(self.port, dxl_id, self.data_length)
            self.data_dict[dxl_id] = data
            if comm != COMM_SUCCESS:
                return comm
        self.last_result = True
        return COMM_SUCCESS

    def isAvailable(self, dxl_id, address, data_length) -> bool:  # noqa: N802
        return (self.last_result and dxl_id in self.data_dict and self.start_address <= address
                and address + data_length <= self.start_address + self.data_length)

    def getData(self, dxl_id, address, data_length) -> int:  # noqa: N802
        if not self.isAvailable(dxl_id, address, data_length):
            return 0
        i = address - self.start_address
        return int.from_bytes(bytes(self.data_dict[dxl_id][i:i + data_length]), "little")


class FakeNDITracker:
    """``sksurgerynditracker.nditracker.NDITracker`` returning frames of a tip pose.

    - ``pose``: ``k -> 4x4`` (mm) for frame k, or a fixed 4x4;
    - ``drop``: frame indices (calls to get_frame, from 0) whose pose is NaN (sensor lost);
    - ``bad_quality``: frame indices reported with quality ``bad_quality_value``;
    - ``clock``, ``frame_rate``: frames at ``frame_rate`` [Hz] (default 40, the Aurora's) on
      ``clock``: a read between two frames repeats the frame;
    - ``repeat``: instead, each frame is returned this many times (frame number unchanged);
    - ``port_handle``: the tool's port handle.
    """

    def __init__(
        self,
        settings: dict | None = None,
        *,
        pose: Callable[[int], np.ndarray] | np.ndarray | None = None,
        drop=(),
        bad_quality=(),
        bad_quality_value: float = 5.0,
        quality: float = 0.1,
        repeat: int | None = None,
        port_handle: int = 10,
        clock=None,
        frame_rate: float = 40.0,
    ):
        self.settings = settings or {"tracker type": "aurora"}
        self.pose = pose if pose is not None else np.eye(4)
        self.drop = set(drop)
        self.bad_quality = set(bad_quality)
        self.bad_quality_value = bad_quality_value
        self.quality = quality
        self.repeat = None if repeat is None else max(int(repeat), 1)
        self.clock = clock
        self.frame_rate = float(frame_rate)
        self.port_handle = port_handle
        self.calls = 0
        self.tracking = False
        self.closed = False

    def start_tracking(self):
        self.tracking = True

    def stop_tracking(self):
        self.tracking = False

    def close(self):
        self.closed = True

    def get_frame(self):
        if not self.tracking:
            raise ValueError("get_frame: start_tracking() first")
        k = self.calls
        self.calls += 1
        if self.repeat is None and self.clock is not None:
            frame = int(self.clock.now() * self.frame_rate + 1e-9)  # the tracker's own rate
        else:
            frame = k // (self.repeat or 1)
        pose = self.pose(frame) if callable(self.pose) else np.asarray(self.pose, float)
        if k in self.drop:
            pose = np.full((4, 4), np.nan)
        q = self.bad_quality_value if k in self.bad_quality else self.quality
        return [self.port_handle], [float(k)], [frame], [np.array(pose, float)], [q]
