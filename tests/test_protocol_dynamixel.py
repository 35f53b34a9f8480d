"""The real dynamixel-sdk against a simulated XM430-W350 speaking Protocol 2.0 on a pseudo-terminal.

The simulated servo (``tendon_jax.device._xm430``) takes its control table and its packet
format from the ROBOTIS e-manual, not from ``_dynamixel.py`` (the code under test); the
SDK's own PortHandler/PacketHandler/GroupSyncRead/GroupSyncWrite talk to it over the pty.
"""

import math
import random
import time

import numpy as np
import pytest

sdk = pytest.importorskip("dynamixel_sdk")

from tendon_jax.device import (  # noqa: E402
    BusError,
    DriveCalibration,
    DynamixelCableDrive,
    MotorFault,
    PositionLimitError,
    XM430_W350_TORQUE_CONSTANT,
)
from tendon_jax.device import _protocol2 as p2  # noqa: E402
from tendon_jax.device._rigsim import RIG_CABLES, RigSim  # noqa: E402
from tendon_jax.device._xm430 import CONTROL_TABLE, ITEMS, XM430, Bus  # noqa: E402


@pytest.fixture(scope="module")
def rig():
    r = RigSim()
    yield r
    r.close()


def _port(rig, latency=8):
    from tendon_jax.device._dynamixel import _port_with_latency

    port = _port_with_latency(sdk, rig.dynamixel_path, latency)
    assert port.openPort() and port.setBaudRate(1_000_000)
    return port, sdk.PacketHandler(2.0)


def _cal(rig):
    return [DriveCalibration(zero_position=rig.zero_position, **c) for c in RIG_CABLES]


def test_crc_and_stuffing_agree_with_the_sdk():
    ph = sdk.PacketHandler(2.0)
    rng = random.Random(0)
    for _ in range(200):
        data = bytes(rng.choice((0xFF, 0xFD, 0x00, rng.randrange(256))) for _ in range(rng.randrange(1, 40)))
        assert p2.crc16(data) == ph.updateCRC(0, list(data), len(data))
    # the e-manual's example: a Read of 4 bytes at 132 from id 1 ends in CRC 0x1D15
    pkt = p2.packet(1, p2.INST_READ, bytes((132, 0, 4, 0)))
    assert pkt.hex() == "fffffd0001070002840004001d15"
    # stuffing: FF FF FD in the body gets an FD; the reader undoes it
    body = bytes((0x10, 0xFF, 0xFF, 0xFD, 0x20))
    assert p2.stuff(body) == bytes((0x10, 0xFF, 0xFF, 0xFD, 0xFD, 0x20)) and p2.unstuff(p2.stuff(body)) == body
    pkts = p2.PacketReader().feed(b"\x00\x13" + p2.status_packet(2, 0, body) + p2.packet(1, p2.INST_PING))
    assert pkts == [(2, p2.INST_STATUS, bytes((0,)) + body, True), (1, p2.INST_PING, b"", True)]


def test_bus_answers_only_at_the_drives_baud_rate(rig):
    # the drives' Baud Rate register holds the rig's 1 Mbps (code 3 in the e-manual's table); a
    # host at the factory 57600 gets no status packet at all (the servo reads framing garbage), and
    # DynamixelCableDrive's connect says so instead of running
    assert {rig.register(i, "Baud Rate") for i in rig.ids} == {3}
    from tendon_jax.device._dynamixel import _port_with_latency

    port = _port_with_latency(sdk, rig.dynamixel_path, 8)
    assert port.openPort() and port.setBaudRate(57600)
    ph = sdk.PacketHandler(2.0)
    before = rig.baud_mismatches
    try:
        _, comm, _ = ph.ping(port, 1)
    finally:
        port.closePort()
    assert comm == sdk.COMM_RX_TIMEOUT and rig.baud_mismatches > before
    drive = DynamixelCableDrive(rig.dynamixel_path, baudrate=57600, calibration=_cal(rig), latency_timer=8)
    with pytest.raises(BusError):
        drive.connect()
    drive.disconnect()
    port, ph = _port(rig)  # at 1 Mbps it answers
    try:
        assert ph.ping(port, 1)[1] == sdk.COMM_SUCCESS
    finally:
        port.closePort()


def test_each_packet_takes_its_time_on_the_wire():
    # at 57600 baud (a drive left at the factory rate, the host set to match) a Read of the 4-byte
    # Present Position is 14 bytes out and 15 back: 29 bytes x 10 bits = 5.03 ms on the wire before
    # the SDK has its reply (a lower bound: no absolute upper bound on a shared machine); the rig's
    # two-drive Sync Read of the 8-byte status blocks is 16 + 2 x 19 bytes, 9.4 ms: over a 200 Hz period
    from tendon_jax.device._dynamixel import _port_with_latency
    from tendon_jax.device._rigsim import wire_time

    slow = RigSim(baudrate=57600)
    try:
        assert {slow.register(i, "Baud Rate") for i in slow.ids} == {1}
        port = _port_with_latency(sdk, slow.dynamixel_path, 8)
        assert port.openPort() and port.setBaudRate(57600)
        ph = sdk.PacketHandler(2.0)
        try:
            times = []
            for _ in range(5):
                t0 = time.perf_counter()
                _, comm, err = ph.read4ByteTxRx(port, 1, ITEMS["Present Position"].addr)
                times.append(time.perf_counter() - t0)
                assert comm == sdk.COMM_SUCCESS and err == 0
        finally:
            port.closePort()
        rdt = slow.servos[1].get("Return Delay Time") * 2e-6  # the factory 500 us
        assert min(times) >= wire_time(14 + 15, 57600) + rdt - 2e-4, times
    finally:
        slow.close()
    with pytest.raises(ValueError, match="baudrate: must be one of the XM430's rates"):
        RigSim(baudrate=12345)


@pytest.fixture
def own_rig():
    # a rig of its own: a connected drive leaves the servos configured (operating mode, limits),
    # which the factory-state tests on ``rig`` must not see; closed after each test, so that no
    # second physics thread runs beside ``rig``'s in the later (timing-sensitive) tests
    r = RigSim()
    yield r
    r.close()


@pytest.mark.parametrize("sync, rdt", [(True, 0), (False, 0), (True, 100)])
def test_period_bus_time_counts_the_sdks_own_bytes(own_rig, sync, rdt):
    # DynamixelCableDrive.period_bus_time (the CLI warns when it exceeds 80 % of a period) against
    # what the real SDK put on the simulated bus for one period's write and read: its bytes, and
    # the status packets (each one Return Delay Time and one latency-timer wait)
    rig = own_rig
    drive = DynamixelCableDrive(rig.dynamixel_path, calibration=_cal(rig), latency_timer=8, return_delay_time=rdt,
                                sync=sync)
    with drive:
        drive.enable()
        u = (2.0, 2.0)
        drive.write(u)
        drive.read_state()
        n0, k0 = sum(rig.bus_bytes), rig.bus_replies
        drive.write(u)
        drive.read_state()
        n, k = sum(rig.bus_bytes) - n0, rig.bus_replies - k0
        drive.disable()
    # status packets awaited: sync, one Sync Read's two (one latency wait for the two); per drive,
    # the goal's write, the block's read and the watchdog's, each its own wait
    assert k == (2 if sync else 6)
    waits = 1 if sync else k
    est = drive.period_bus_time()
    assert est == pytest.approx(10.0 * n / 1_000_000 + k * rdt * 1e-6 + waits * 8e-3, rel=1e-12), (n, k, est)
    slow = DynamixelCableDrive(rig.dynamixel_path, baudrate=57600, calibration=_cal(rig), latency_timer=1)
    assert slow.period_bus_time() > 1 / 200.0 > DynamixelCableDrive(
        rig.dynamixel_path, calibration=_cal(rig), latency_timer=1, return_delay_time=0).period_bus_time()


def test_control_table_is_the_manuals():
    # spot checks against the XM430-W350 e-manual (address, size)
    for name, addr, size in (("Operating Mode", 11, 1), ("Homing Offset", 20, 4), ("Current Limit", 38, 2),
                             ("Torque Enable", 64, 1), ("Hardware Error Status", 70, 1), ("Bus Watchdog", 98, 1),
                             ("Goal Current", 102, 2), ("Goal Position", 116, 4), ("Present Current", 126, 2),
                             ("Present Position", 132, 4), ("Indirect Address 1", 168, 2), ("Indirect Data 1", 224, 1)):
        assert (ITEMS[name].addr, ITEMS[name].size) == (addr, size)
    # items do not overlap
    spans = sorted((it.addr, it.addr + it.size) for it in CONTROL_TABLE)
    assert all(a1 >= b0 for (_, b0), (a1, _) in zip(spans, spans[1:]))


def test_sdk_reads_writes_and_sees_access_and_range_errors(rig):
    port, ph = _port(rig)
    try:
        model, comm, err = ph.ping(port, 1)
        assert (model, comm, err) == (1020, sdk.COMM_SUCCESS, 0)
        assert ph.read1ByteTxRx(port, 2, 11) == (3, sdk.COMM_SUCCESS, 0)  # factory: position mode
        assert ph.write1ByteTxRx(port, 2, 64, 1) == (sdk.COMM_SUCCESS, 0)
        # EEPROM with the torque on: Access Error (7), as the drive answers
        assert ph.write1ByteTxRx(port, 2, 11, 5) == (sdk.COMM_SUCCESS, p2.ERR_ACCESS)
        assert ph.write1ByteTxRx(port, 2, 64, 0) == (sdk.COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 2, 11, 99) == (sdk.COMM_SUCCESS, p2.ERR_DATA_RANGE)
        # a read-only item refuses writes
        assert ph.write2ByteTxRx(port, 2, 126, 5) == (sdk.COMM_SUCCESS, p2.ERR_ACCESS)
        # a missing id: no status packet
        assert ph.read1ByteTxRx(port, 7, 11)[1] == sdk.COMM_RX_TIMEOUT
        # Sync Read of both drives through the SDK's GroupSyncRead
        g = sdk.GroupSyncRead(port, ph, 132, 4)
        assert g.addParam(1) and g.addParam(2)
        assert g.txRxPacket() == sdk.COMM_SUCCESS
        assert all(0 <= g.getData(i, 132, 4) < 4096 for i in (1, 2))  # power-up: within one turn
        # a dropped and a corrupted status packet
        rig.bus.drop[2] = 1
        assert g.txRxPacket() == sdk.COMM_RX_TIMEOUT
        rig.bus.corrupt[1] = 1
        assert g.txRxPacket() == sdk.COMM_RX_CORRUPT
        assert g.txRxPacket() == sdk.COMM_SUCCESS
    finally:
        port.closePort()


def test_servo_moves_with_current_based_dynamics_not_at_once():
    s = XM430(1, position=2048)
    assert s.write(11, bytes((5,))) == 0 and s.write(102, (63).to_bytes(2, "little")) == 0
    assert s.write(64, bytes((1,))) == 0 and s.write(116, (2248).to_bytes(4, "little")) == 0
    traj = []
    for _ in range(2000):  # 0.5 s in 0.25 ms steps, a 1.9 N cable on a 10 mm spool
        u = max(1.9 + 436.4 * 0.01 * (s.phi - 2048 * 2 * math.pi / 4096), 0.0)
        s.step(2.5e-4, -u * 0.01)
        traj.append((s.present_position(), s.current))
    pos = np.array([p for p, _ in traj])
    assert pos[20] < 2060  # 5 ms after the goal: still near the start
    assert abs(pos[-1] - 2248) < 2  # there after 0.5 s
    # the current is capped by Goal Current and holds the cable load at rest
    i_cap = 63 * 2.69e-3
    assert max(abs(i) for _, i in traj) <= i_cap + 1e-12
    u_end = 1.9 + 436.4 * 0.01 * 200 * 2 * math.pi / 4096
    assert abs(traj[-1][1] * XM430_W350_TORQUE_CONSTANT / 0.01 - u_end) < 0.5  # tension from current


@pytest.mark.parametrize("sync", [True, False], ids=["sync", "per_drive"])
def test_drive_unwraps_the_power_up_position_and_caps_the_current(rig, sync):
    # per drive (sync=False) as well: the expired watchdog is read from its own address there
    # (before, only the sync-read block carried it, and a per-drive loop never saw it expire)
    drive = DynamixelCableDrive(rig.dynamixel_path, calibration=_cal(rig), latency_timer=8, return_delay_time=0,
                                watchdog=0.1, sync=sync)
    with drive:
        # the shafts are 3 turns past their single-turn reading: Homing Offset = 3 x 4096
        assert drive.homing_offsets == [3 * 4096, 3 * 4096]
        positions, currents, lengths, tensions, status = drive.read_state()
        for (lo, hi), p in zip(drive.position_limits, positions):
            assert lo <= p <= hi
        np.testing.assert_allclose(lengths, 0.25, atol=0.004)
        for i in drive.ids:
            s = rig.servos[i]
            assert s.get("Operating Mode") == 5 and s.get("Torque Enable") == 1
            # Goal Current = 1.5 u_max r / k_t: ~30 N of cable tension at most, not ~180 N
            assert s.get("Goal Current") == s.get("Current Limit") == drive.current_units[i - 1] == 63
            assert s.get("Return Delay Time") == 0 and s.get("Bus Watchdog") == 5
        drive.write([5.0, 3.0])
        for _ in range(8):  # 0.4 s, an instruction every 50 ms: the 100 ms watchdog stays quiet
            time.sleep(0.05)
            drive.read_state()
        _, currents, _, tensions, status = drive.read_state()
        assert status.ok, status.message
        np.testing.assert_allclose(tensions, [5.0, 3.0], atol=0.05)  # position -> calibration -> tension
        # the tension the currents hold agrees to the current resolution and the gear friction
        np.testing.assert_allclose(drive.current_tensions(currents), [5.0, 3.0], atol=1.0)
        # 200 ms without an instruction: the watchdog expires, the drives hold and ignore goals
        time.sleep(0.2)
        _, _, _, _, status = drive.read_state()
        assert not status.ok and "bus watchdog expired" in status.message
        assert rig.servos[1].get("Bus Watchdog") == 0xFF
        # the next write clears and re-arms it, so that the goal goes out
        drive.write([2.0, 2.0])
        for _ in range(8):
            time.sleep(0.05)
            _, _, _, tensions, status = drive.read_state()
        assert status.ok and rig.servos[1].get("Bus Watchdog") == 5
        np.testing.assert_allclose(tensions, [2.0, 2.0], atol=0.05)
    assert all(rig.servos[i].get("Torque Enable") == 0 for i in drive.ids)


def test_hardware_error_alert_bit_and_refusals(rig):
    port, ph = _port(rig)
    try:
        rig.set_hardware_error(1, 0x20)  # overload: a Shutdown bit, the torque goes off
        value, comm, err = ph.read1ByteTxRx(port, 1, 70)
        assert (value, comm) == (0x20, sdk.COMM_SUCCESS) and err & p2.ERR_ALERT
    finally:
        port.closePort()
    drive = DynamixelCableDrive(rig.dynamixel_path, calibration=_cal(rig), latency_timer=8)
    with pytest.raises(MotorFault, match="overload"):
        drive.connect()
    assert drive.state == "unconfigured"
    with rig.lock:
        rig.servos[1].set_hardware_error(0)
    # a drive outside its calibrated window in every turn: refuse to start
    bad = _cal(rig)
    # (the window spans zero - 612 .. zero + 2699 pulses: shifted by 1000, the reading falls in the gap)
    bad[0] = DriveCalibration(zero_position=rig.zero_position + 1000, **RIG_CABLES[0])
    drive = DynamixelCableDrive(rig.dynamixel_path, calibration=bad, latency_timer=8)
    with pytest.raises(PositionLimitError, match="outside the calibrated window"):
        drive.connect()
    assert all(rig.servos[i].get("Torque Enable") == 0 for i in (1, 2))


def test_a_failed_enable_leaves_no_drive_powered(rig):
    drive = DynamixelCableDrive(rig.dynamixel_path, calibration=_cal(rig), latency_timer=8, sync=False)
    drive.connect()
    real = drive._w

    def w(nbytes, dxl_id, addr, value, what, **kw):
        if dxl_id == 2 and addr == 64 and value == 1:
            rig.bus.drop[2] = 1  # drive 2's torque-on reply is lost: drive 1 is already on
        return real(nbytes, dxl_id, addr, value, what, **kw)

    drive._w = w
    with pytest.raises(BusError, match="torque on"):
        drive.enable()
    assert drive.state == "inactive"
    assert rig.servos[1].get("Torque Enable") == 0 and rig.servos[2].get("Torque Enable") == 0
    drive.disconnect()


def test_bus_sees_every_instruction_kind():
    bus = Bus({1: XM430(1), 2: XM430(2)})
    # broadcast ping: both answer; an unknown instruction: Instruction Error
    assert len(bus.handle(p2.BROADCAST_ID, p2.INST_PING, b"", True)) == 2
    (r,) = bus.handle(1, 0x77, b"", True)
    assert r[8] == p2.ERR_INSTRUCTION
    (r,) = bus.handle(1, p2.INST_READ, bytes((132, 0, 4, 0)), False)  # bad CRC
    assert r[8] == p2.ERR_CRC
