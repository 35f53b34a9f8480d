"""Device layer and control loop: convergence, safe stop on every fault, fakes of the SDKs, CLI.

Loops run on a VirtualClock (as fast as possible, deterministic).
"""

import csv
import functools
import math
import time

import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax._export import NumpyController, controller_params, numpy_control_law
from tendon_jax.device import (
    AuroraTracker,
    BusError,
    ControlLoop,
    DriveCalibration,
    DynamixelCableDrive,
    HardwareRig,
    LifecycleError,
    MotorFault,
    SafetyLimits,
    SimFault,
    SimulatedRobot,
    TensionSensor,
    VirtualClock,
    theta_from_pose,
)
from tendon_jax.device import _xm430 as xm430
from tendon_jax.device._dynamixel import TORQUE_OFF_TRIES
from tendon_jax.device._aurora import pose_for_theta
from tendon_jax.device._fakes import (
    ADDR,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    FakeGroupSyncRead,
    FakeGroupSyncWrite,
    FakeNDITracker,
    FakePacketHandler,
    FakePortHandler,
    FakeXM430,
)
from tendon_jax.device._simulated import TRACE_COUNT

RATE = 200.0
T = 1.0 / RATE
PLANT = tj.Robot.paper(input_model="lumped")  # plant = the controller's model
THETA_REF = math.radians(10.0)
LIMITS = SafetyLimits(u_max=20.0, pretension=(0.7, 0.4))


def _numpy_ctrl(theta_ref=THETA_REF, K_d=1.0):
    c = tj.Controller.for_robot(PLANT, theta_ref=theta_ref, gamma=1.0, K_d=K_d)
    return NumpyController(controller_params(c), PLANT.n)


def _rows(path, phase="0"):
    """The log's rows of the run (``phase="0"``), or every row (``phase=None``, the safe stop's hold and ramp too)."""
    with open(path, newline="") as fh:
        return [r for r in csv.DictReader(fh) if phase is None or r.get("stop_phase", "0") == phase]


def _sim_loop(tmp_path, faults=(), ctrl=None, **kw):
    clock = VirtualClock()
    sim = SimulatedRobot(PLANT, clock=clock, faults=faults, precompile_fallback=False)
    loop = ControlLoop(sim, ctrl or _numpy_ctrl(), rate=RATE, limits=LIMITS, clock=clock,
                       log=tmp_path / "log.csv", **kw)
    return sim, loop


# ---------------------------------------------------------------------------------
# the loop on the simulated robot
# ---------------------------------------------------------------------------------


def test_exported_controller_converges_at_200hz_in_10s(tmp_path):
    pytest.importorskip("flatbuffers")
    from tendon_jax._export import export_controller, load_controller

    ctrl = tj.Controller.for_robot(PLANT, theta_ref=THETA_REF, gamma=1.0, K_d=1.0)
    export_controller(ctrl, tmp_path / "c.json")
    sim, loop = _sim_loop(tmp_path, ctrl=load_controller(tmp_path / "c.json"))
    sim.connect()  # compiles the plant's solves (once per process)
    traces = dict(TRACE_COUNT)
    summary = loop.run(10.0)
    assert TRACE_COUNT == traces  # nothing recompiled inside the loop
    assert loop.controller.fn._cache_size() == 1
    assert summary.stop_reason == "completed" and summary.periods == 2000 and summary.overruns == 0
    # theta at the end of the run (the safe stop's hold and ramp follow it)
    assert abs(math.radians(summary.theta_final_deg) - THETA_REF) < math.radians(0.1)
    assert sim.fallbacks == 0
    all_rows = _rows(tmp_path / "log.csv", None)
    rows = [r for r in all_rows if r["stop_phase"] == "0"]
    assert [int(r["period"]) for r in rows] == list(range(2000))
    np.testing.assert_allclose([float(r["time_s"]) for r in rows], np.arange(2000) * T, atol=1e-9)
    assert abs(float(rows[-1]["theta_deg"]) - 10.0) < 0.1
    assert all(r["fault"] == "" for r in all_rows)
    # a completed run also ends at the pretension, held 1 s (200 periods), then ramped down
    # over 0.5 s, with the drives off
    kinds = [c[2] for c in loop.commands]
    assert kinds.count("safe_stop") == 1 and kinds.count("hold") == 200 and kinds.count("ramp") == 100
    hold = [c[1] for c in loop.commands if c[2] == "hold"]
    np.testing.assert_array_equal(hold[-1], LIMITS.pretension)
    np.testing.assert_allclose(loop.commands[-1][1], 0.0, atol=1e-12)
    assert summary.pretension_written and summary.hold_verified and abs(summary.hold_s - 1.0) < 2 * T
    assert len([r for r in all_rows if r["stop_phase"] == "1"]) == 200
    assert sim.state == "finalized"


@functools.lru_cache(maxsize=None)
def _linearised(K_d, rate):
    import jax
    import jax.numpy as jnp
    import scipy.linalg as sl

    n, T_ = PLANT.n, 1.0 / rate
    c = tj.Controller.for_robot(PLANT, theta_ref=THETA_REF, gamma=1.0, K_d=K_d)
    u0 = tj.control_law(c, c.q_ref, jnp.zeros(n)).u

    def f(x, u):
        return jnp.concatenate(tj.vector_field(PLANT, x[:n], x[n:], u))

    x0 = jnp.concatenate([c.q_ref, jnp.zeros(n)])
    A, B = (np.asarray(m) for m in jax.jit(jax.jacfwd(f, (0, 1)))(x0, u0))
    big = np.zeros((2 * n + 2, 2 * n + 2))
    big[: 2 * n, : 2 * n], big[: 2 * n, 2 * n:] = A * T_, B * T_
    E = sl.expm(big)
    law = lambda th, thd: tj.control_law(c, th * jnp.ones(n), thd * jnp.ones(n)).u_raw  # noqa: E731
    k_th, k_thd = (np.asarray(m) for m in jax.jacfwd(law, (0, 1))(c.theta_ref, 0.0))
    return E[: 2 * n, : 2 * n], E[: 2 * n, 2 * n:], k_th, k_thd


def _sampled_spectral_radius(cutoff_hz, K_d=1.0, rate=RATE):
    """Spectral radius of the loop linearised at q_star: ZOH plant, theta = mean(q), theta_dot
    the first-order-filtered finite difference of theta (the loop's estimator)."""
    n, T_ = PLANT.n, 1.0 / rate
    phi, gam, k_th, k_thd = _linearised(K_d, rate)
    a = 0.0 if math.isinf(cutoff_hz) else math.exp(-2 * math.pi * cutoff_hz * T_)
    N = 2 * n + 2  # state: (q, p, theta_prev, theta_dot_prev)
    th = np.zeros(N)
    th[:n] = 1.0 / n
    vf = (1 - a) * th / T_
    vf[2 * n], vf[2 * n + 1] = -(1 - a) / T_, a
    acl = np.zeros((N, N))
    acl[: 2 * n] = np.hstack([phi, np.zeros((2 * n, 2))]) + gam @ (np.outer(k_th, th) + np.outer(k_thd, vf))
    acl[2 * n], acl[2 * n + 1] = th, vf
    return float(np.max(np.abs(np.linalg.eigvals(acl))))


def test_the_velocity_filter_is_what_makes_kd_1_stable_at_200hz():
    # K_d = 1 at 200 Hz: the raw finite difference (and a too-wide filter) give an unstable
    # sampled loop, the loop's default 5 Hz filter a stable one (the 10 s run converges).
    assert _sampled_spectral_radius(math.inf) > 2.0
    assert _sampled_spectral_radius(50.0) > 1.0
    assert _sampled_spectral_radius(5.0) < 1.0
    assert _sampled_spectral_radius(math.inf, K_d=0.1) < 1.0  # small K_d needs no filter


@pytest.mark.parametrize(
    "fault, expected, extra",
    [
        (SimFault("drop", 20), "invalid_reading", 0),
        (SimFault("nan", 20), "nan_reading", 0),
        (SimFault("bus_error", 20), "bus_error", 0),
        (SimFault("motor_fault", 20), "motor_fault", 0),
        (SimFault("exception", 20), "exception", 0),
        (SimFault("keyboard_interrupt", 20), "keyboard_interrupt", 0),
        (SimFault("sigterm", 20, 21), "sigterm", 1),  # seen at the next wake-up: within one period
        (SimFault("freeze", 20), "stale_reading", 3),  # stale after 3 periods
        (SimFault("slow", 20, value=1.5 * T), "overrun_streak", 4),  # 5 overruns in a row
    ],
)
def test_every_fault_safe_stops_within_one_period(tmp_path, fault, expected, extra):
    sim, loop = _sim_loop(tmp_path, faults=[fault])
    summary = loop.run(1.0)
    assert summary.stop_reason == expected
    k_stop = summary.faults[0][0]
    all_rows = _rows(tmp_path / "log.csv", None)
    rows = [r for r in all_rows if r["stop_phase"] == "0"]
    if fault.kind == "slow":
        # every slow period overruns (and skips the missed deadline): the 5th in a row stops
        assert [r["overrun"] for r in rows[-5:]] == ["1"] * 5 and rows[-6]["overrun"] == "0"
        assert int(rows[-5]["period"]) == 20
    else:
        assert k_stop == 20 + extra
        assert [int(r["period"]) for r in rows] == list(range(len(rows)))
    # the pretension went out in the faulting period, was held (or the hold ended on the
    # device's own failure), ramped down, then the drives were disabled
    kinds = [c[2] for c in loop.commands]
    i = kinds.index("safe_stop")
    assert kinds.count("safe_stop") == 1 and "law" not in kinds[i:]
    np.testing.assert_array_equal(loop.commands[i][1], LIMITS.pretension)
    assert summary.pretension_written
    if fault.kind in ("bus_error", "exception", "keyboard_interrupt"):  # the device keeps failing: no hold
        # (a KeyboardInterrupt ends it at once; other errors after 3 failed periods in a row)
        assert kinds[i + 1:] == [] and "the hold ended" in summary.faults[0][2]
    else:
        assert kinds[i + 1:] == ["hold"] * 200 + ["ramp"] * 100
    assert 0 <= summary.safe_stop_latency_ms < 1e3 * T or fault.kind == "slow"
    assert sim.state == "finalized" and np.all(sim._u_applied == 0) and summary.disabled
    # every period up to the fault is in the log, the last one with the fault and the pretension
    last = rows[-1]
    assert int(last["period"]) == k_stop and last["fault"] == expected and last["safe_stop"] == "1"
    assert (float(last["u1_N"]), float(last["u2_N"])) == LIMITS.pretension
    assert all(r["fault"] == "" for r in all_rows if r is not last)


def test_write_error_still_disables(tmp_path):
    sim, loop = _sim_loop(tmp_path, faults=[SimFault("write_error", 10, 11)])
    summary = loop.run(1.0)
    assert summary.stop_reason == "bus_error" and summary.faults[0][0] == 10
    assert "writing the pretension failed" in summary.faults[0][2]  # the bus was still down
    assert not summary.pretension_written and "NOT written" in str(summary)
    last = _rows(tmp_path / "log.csv")[-1]  # the log does not claim the pretension went out
    assert last["fault"] == "bus_error" and math.isnan(float(last["u1_N"])) and math.isnan(float(last["u2_N"]))
    assert sim.state == "finalized"
    assert len(_rows(tmp_path / "log.csv")) == 11


def test_controller_exception_safe_stops(tmp_path):
    class Broken:
        n = PLANT.n
        calls = 0

        def warmup(self):
            pass

        def __call__(self, q, q_dot):
            Broken.calls += 1
            if Broken.calls > 5:
                raise ZeroDivisionError("bug")
            return numpy_control_law(_numpy_ctrl().params, q, q_dot)

    sim, loop = _sim_loop(tmp_path, ctrl=Broken())
    summary = loop.run(1.0)
    assert summary.stop_reason == "exception" and "ZeroDivisionError" in summary.faults[0][2]
    assert len(_rows(tmp_path / "log.csv")) == 6 and sim.state == "finalized"


def test_safety_limits_clip_and_slew(tmp_path):
    limits = SafetyLimits(u_min=0.2, u_max=2.0, slew_rate=40.0, pretension=(0.5, 0.5))
    clock = VirtualClock()
    sim = SimulatedRobot(PLANT, clock=clock, precompile_fallback=False)
    loop = ControlLoop(sim, _numpy_ctrl(), rate=RATE, limits=limits, clock=clock, log=tmp_path / "l.csv")
    loop.run(periods=40)
    u = np.array([c[1] for c in loop.commands if c[2] == "law"])
    assert np.all(u >= 0.2 - 1e-15) and np.all(u <= 2.0 + 1e-15)
    steps = np.abs(np.diff(np.vstack([[0.5, 0.5], u]), axis=0))
    assert np.all(steps <= 40.0 * T + 1e-12)
    assert np.any(u[:, 0] == 2.0) or np.any(steps > 40.0 * T - 1e-9)  # a limit was active
    rows = _rows(tmp_path / "l.csv")
    assert any(r["limited"] == "1" for r in rows)


def test_bad_loop_arguments():
    with pytest.raises(ValueError, match="u_min"):
        SafetyLimits(u_min=-1.0)
    with pytest.raises(ValueError, match="pretension"):
        SafetyLimits(u_max=1.0, pretension=(2.0, 0.5))
    clock = VirtualClock()
    sim = SimulatedRobot(PLANT, clock=clock)
    with pytest.raises(ValueError, match="rate"):
        ControlLoop(sim, _numpy_ctrl(), rate=0.0, clock=clock)
    with pytest.raises(ValueError, match="clock"):
        ControlLoop(sim, _numpy_ctrl(), clock=VirtualClock())
    with pytest.raises(ValueError, match="kind"):
        SimFault("gremlin", 1)
    with pytest.raises(LifecycleError):
        sim.write([0.0, 0.0])


# ---------------------------------------------------------------------------------
# fake Dynamixel bus
# ---------------------------------------------------------------------------------


def _drive(clock=None, **kw):
    # each drive sits at its calibrated zero (inside its position window: enable checks)
    ph = FakePacketHandler({1: FakeXM430(), 2: FakeXM430(position=1000)})
    port = FakePortHandler()
    cal = (DriveCalibration(), DriveCalibration(zero_position=1000, direction=-1))
    drive = DynamixelCableDrive("/dev/ttyFAKE0", calibration=cal, port_handler=port, packet_handler=ph,
                                group_sync_write=FakeGroupSyncWrite, group_sync_read=FakeGroupSyncRead,
                                clock=clock or VirtualClock(), **kw)
    return drive, ph, port


def _goal_positions(ph):
    """The last Goal Position sent to each id, from per-id writes and Sync Writes alike."""
    goals = {}
    for op, dxl, a, v in ph.packets:
        if a != ADDR["Goal Position"]:
            continue
        if op == "write4":
            goals[dxl] = v
        elif op == "sync_write":
            goals.update(zip(dxl, v))
    return goals


def test_drive_configures_the_bus_in_the_right_order():
    drive, ph, port = _drive(watchdog=0.1)
    # the current cap is the tension limit: 1.5 u_max r / k_t = 0.168 A (not 1 A = ~178 N)
    units = drive.current_units
    assert units == (round(1.5 * 20.0 * 0.010 / xm430.XM430_W350_KT / xm430.CURRENT_UNIT),) * 2 == (63, 63)
    with drive:
        assert port.is_open and port.baudrate == 1_000_000
        for i in (1, 2):
            m = ph.motors[i]
            assert m.get("Operating Mode") == 5  # e-manual: current-based position
            assert m.get("Current Limit") == units[i - 1]
            assert m.get("Goal Current") == units[i - 1]
            assert m.torque and m.get("Bus Watchdog") == 5  # 100 ms in 20 ms units
            # Indirect Address 1..8 map Hardware Error, Present Current, Present Position, Bus Watchdog
            assert [m.get(f"Indirect Address {k + 1}") for k in range(8)] == [70, 126, 127, 132, 133, 134, 135, 98]
            ops = [(op, a, v) for op, dxl, a, v in ph.packets if dxl == i and op.startswith("write")]
            assert ops[0] == ("write1", ADDR["Torque Enable"], 0)
            assert ops[1][:2] == ("write1", ADDR["Operating Mode"]) and ops[2][:2] == ("write2", ADDR["Current Limit"])
            on = ops.index(("write1", ADDR["Torque Enable"], 1))
            assert ops[on + 1] == ("write1", ADDR["Bus Watchdog"], 5)
        # enable: one Sync Read to check the position limits, one Sync Write of both goal
        # currents, one Sync Read of the present state, one Sync Write of the present
        # positions as goals (no jump), then torque on per drive
        syncs = [(op, ids, a, v) for op, ids, a, v in ph.packets if op.startswith("sync")]
        assert syncs == [("sync_read", (1, 2), ADDR["Indirect Data 1"], 8),
                         ("sync_write", (1, 2), ADDR["Goal Current"], units),
                         ("sync_read", (1, 2), ADDR["Indirect Data 1"], 8),
                         ("sync_write", (1, 2), ADDR["Goal Position"], (2048, 1000))]
        first_on = next(k for k, pk in enumerate(ph.packets) if pk[0] == "write1" and pk[2:] == (ADDR["Torque Enable"], 1))
        assert ph.packets.index(("sync_write", (1, 2), ADDR["Goal Position"], (2048, 1000))) < first_on
        # one period = one Sync Write and one Sync Read, nothing else on the bus
        n0, t0, tx0 = len(ph.packets), drive.transactions, ph.transactions
        drive.write([3.0, 1.0])
        _, _, lengths, tensions, status = drive.read_state()
        assert drive.transactions - t0 == 2 and ph.transactions - tx0 == 2
        pos = [drive.calibration[i].position_of_tension(u) for i, u in enumerate((3.0, 1.0))]
        assert ph.packets[n0:] == [("sync_write", (1, 2), ADDR["Goal Position"], tuple(pos)),
                                   ("sync_read", (1, 2), ADDR["Indirect Data 1"], 8)]
        assert status.ok
        # tension -> length -> position -> length -> tension, to one encoder pulse (~7 mN)
        np.testing.assert_allclose(tensions, [3.0, 1.0], atol=436.4 * drive.calibration[0].metres_per_pulse)
        np.testing.assert_allclose(lengths, [(111 - 3.0) / 436.4, (111 - 1.0) / 436.4], atol=2e-5)
    assert not ph.motors[1].torque and not ph.motors[2].torque and not port.is_open
    # the last drive's torque off, then read back (a lost reply is not taken for done)
    assert ph.packets[-2] == ("write1", 2, ADDR["Torque Enable"], 0) and ph.packets[-1][:3] == ("read1", 2, ADDR["Torque Enable"])


def test_each_drive_caps_the_tension_of_its_own_spool():
    """A 5 mm spool beside a 10 mm one: each drive's current cap is 1.5 u_max r_i / k_t (one cap
    from the larger spool let the smaller one pull ~60 N at u_max = 20 N)."""
    ph = FakePacketHandler({1: FakeXM430(), 2: FakeXM430(position=1000)})
    cal = (DriveCalibration(), DriveCalibration(zero_position=1000, direction=-1, spool_radius=0.005))
    kw = dict(port_handler=FakePortHandler(), packet_handler=ph, group_sync_write=FakeGroupSyncWrite,
              group_sync_read=FakeGroupSyncRead, clock=VirtualClock(), zeroing="none")  # the 5 mm spool's window spans > 1 turn
    drive = DynamixelCableDrive("/dev/ttyFAKE0", calibration=cal, **kw)
    assert drive.current_units == (63, 31)
    for i, r in ((0, 0.010), (1, 0.005)):  # the tension each cap allows, at most 1.5 u_max
        assert drive.current_limit[i] * xm430.XM430_W350_KT / r <= 1.5 * 20.0 * (1 + 1e-2)
    with drive:
        assert [ph.motors[i].get("Current Limit") for i in (1, 2)] == [63, 31]
        assert [ph.motors[i].get("Goal Current") for i in (1, 2)] == [63, 31]
    # one current for both: refused above the smaller spool's cap, naming that cable
    with pytest.raises(ValueError, match=r"cable 2 \(spool radius 5 mm\) pull 60 N"):
        DynamixelCableDrive("/dev/ttyFAKE0", calibration=cal, current_limit=0.168, **kw)
    assert DynamixelCableDrive("/dev/ttyFAKE0", calibration=cal, current_limit=0.08, **kw).current_units == (30, 30)


def test_drive_without_sync_configures_and_talks_per_drive():
    drive, ph, port = _drive(watchdog=0.1, sync=False)
    units = drive.current_units
    with drive:
        assert port.is_open and port.baudrate == 1_000_000
        for i in (1, 2):
            m = ph.motors[i]
            assert m.get("Operating Mode") == 5  # e-manual: current-based position
            assert m.get("Current Limit") == units[i - 1]
            assert m.get("Goal Current") == units[i - 1]
            assert m.torque and m.get("Bus Watchdog") == 5  # 100 ms in 20 ms units
            ops = [(op, a, v) for op, dxl, a, v in ph.packets if dxl == i and op.startswith("write")]
            # torque off, then EEPROM (mode, current limit), ..., torque on, then the watchdog
            assert ops[0] == ("write1", ADDR["Torque Enable"], 0)
            assert ops[1][:2] == ("write1", ADDR["Operating Mode"]) and ops[2][:2] == ("write2", ADDR["Current Limit"])
            on = ops.index(("write1", ADDR["Torque Enable"], 1))
            assert ops[on + 1] == ("write1", ADDR["Bus Watchdog"], 5)
            # the goal position before torque on is the present one: no jump
            assert ops[on - 1] == ("write4", ADDR["Goal Position"], 2048 if i == 1 else 1000)
        drive.write([3.0, 1.0])
        _, _, lengths, tensions, status = drive.read_state()
        assert status.ok
        # tension -> length -> position -> length -> tension, to one encoder pulse (~7 mN)
        np.testing.assert_allclose(tensions, [3.0, 1.0], atol=436.4 * drive.calibration[0].metres_per_pulse)
        np.testing.assert_allclose(lengths, [(111 - 3.0) / 436.4, (111 - 1.0) / 436.4], atol=2e-5)
    assert not ph.motors[1].torque and not ph.motors[2].torque and not port.is_open
    # the last drive's torque off, then read back (a lost reply is not taken for done)
    assert ph.packets[-2] == ("write1", 2, ADDR["Torque Enable"], 0) and ph.packets[-1][:3] == ("read1", 2, ADDR["Torque Enable"])


def test_drive_position_limits_clip_commands():
    drive, ph, _ = _drive(u_max=5.0)
    with drive:
        drive.write([50.0, 0.0])
        lo, hi = drive.position_limits[0]
        assert ph.motors[1].get("Goal Position") in (lo, hi)
        assert drive.read_state()[3][0] == pytest.approx(5.0, abs=0.01)


def test_drive_reports_comm_failure_and_hardware_error():
    drive, ph, _ = _drive()
    with drive:
        ph.fail(1, COMM_RX_TIMEOUT)
        with pytest.raises(BusError, match="no status packet"):
            drive.read_state()
        ph.motors[2].hardware_error = 0x20 | 0x04
        status = drive.read_state()[4]
        assert not status.ok and status.hardware_error == (0, 0x24)
        assert "overload" in status.message and "overheating" in status.message
    # a drive already in error refuses to be configured
    drive2, ph2, port2 = _drive()
    ph2.motors[1].hardware_error = 0x01
    with pytest.raises(MotorFault, match="input voltage"):
        drive2.connect()
    assert not port2.is_open


def test_sync_read_missing_status_packet_is_a_bus_error():
    drive, ph, _ = _drive()
    with drive:
        ph.silence(2, 1)  # drive 2 does not answer the next Sync Read
        with pytest.raises(BusError, match=r"sync read.*no status packet"):
            drive.read_state()
        assert drive.read_state()[4].ok  # the next one is answered again
        # an id that is not on the bus never answers
        m2 = ph.motors.pop(2)
        with pytest.raises(BusError, match="no status packet"):
            drive.read_state()
        ph.motors[2] = m2


def test_sync_read_sees_the_hardware_error_in_the_data():
    # the SDK's GroupSyncRead drops the ALERT bit: the error must come from the mapped byte
    drive, ph, _ = _drive()
    with drive:
        ph.motors[1].hardware_error = 0x08
        n0 = len(ph.packets)
        status = drive.read_state()[4]
        assert not status.ok and status.hardware_error == (0x08, 0) and "encoder" in status.message
        assert [pk[0] for pk in ph.packets[n0:]] == ["sync_read"]  # no extra read of address 70


def test_sync_needs_protocol_2():
    class V1(FakePacketHandler):
        def getProtocolVersion(self):  # noqa: N802
            return 1.0

    drive = DynamixelCableDrive(port_handler=FakePortHandler(), packet_handler=V1(),
                                group_sync_write=FakeGroupSyncWrite, group_sync_read=FakeGroupSyncRead)
    with pytest.raises(ValueError, match="protocol 2.0"):
        drive.connect()


def test_fake_constants_are_the_sdks_and_its_table_the_manuals():
    from tendon_jax.device import _fakes

    m = FakeXM430()
    # the e-manual's ranges and access: Current Limit <= 1193, Present Position read-only
    assert m.write(ADDR["Current Limit"], 2, 2000) == 4 and m.write(ADDR["Present Position"], 4, 0) == 7
    assert m.write(ADDR["Current Limit"], 2, 63) == 0 and m.get("Current Limit") == 63
    sdk = pytest.importorskip("dynamixel_sdk")
    from dynamixel_sdk import protocol2_packet_handler as p2h

    assert [getattr(_fakes, k) for k in ("COMM_SUCCESS", "COMM_TX_FAIL", "COMM_RX_TIMEOUT", "COMM_RX_CORRUPT",
                                         "COMM_NOT_AVAILABLE")] == [
        sdk.COMM_SUCCESS, sdk.COMM_TX_FAIL, sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT, sdk.COMM_NOT_AVAILABLE]
    assert (_fakes.ERRBIT_ALERT, _fakes.ERRNUM_ACCESS) == (p2h.ERRBIT_ALERT, p2h.ERRNUM_ACCESS)


def test_fake_refuses_eeprom_writes_with_torque_on():
    drive, ph, _ = _drive()
    with drive:
        comm, err = ph.write1ByteTxRx(drive._port, 1, ADDR["Operating Mode"], 3)
        assert comm == COMM_SUCCESS and err == 7
        with pytest.raises(BusError, match="not available"):
            drive._w(1, 1, ADDR["Operating Mode"], 3, "mode")


def test_missing_sdk_gives_a_clear_error():
    import importlib.util

    if importlib.util.find_spec("dynamixel_sdk") is not None:
        pytest.skip("dynamixel_sdk is installed")
    with pytest.raises(ImportError, match=r"tendon_jax\[hardware\]"):
        DynamixelCableDrive().connect()


# ---------------------------------------------------------------------------------
# fake NDI tracker and the pose -> theta estimate
# ---------------------------------------------------------------------------------


def _base():
    c, s = math.cos(0.3), math.sin(0.3)
    b = np.eye(4)
    b[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]  # a rotated, shifted base (mm)
    b[:3, 3] = [12.0, -40.0, 250.0]
    return b


@pytest.mark.parametrize("theta_deg", [-12.0, 0.0, 3.0, 15.0])
def test_theta_from_pose_inverts_the_bend(theta_deg):
    th = math.radians(theta_deg)
    est = theta_from_pose(pose_for_theta(PLANT.lengths, th, _base()), _base(), PLANT.lengths)
    assert est["theta_angle"] == pytest.approx(th, abs=1e-12)
    assert est["theta_position"] == pytest.approx(th, abs=1e-10) and est["residual"] < 1e-12
    # the tip matches the model's kinematics of q = theta 1
    tip = np.asarray(tj.tip_pose(PLANT, np.full(PLANT.n, th)))
    np.testing.assert_allclose([est["x"], est["y"], est["angle"]], tip, atol=1e-12)


def test_tracker_quality_checks():
    th = math.radians(5.0)
    fake = FakeNDITracker(pose=pose_for_theta(PLANT.lengths, th, _base()), drop={2}, bad_quality={3}, repeat=1)
    clock = VirtualClock()
    tr = AuroraTracker(PLANT.lengths, base_transform=_base(), tracker=fake, clock=clock)
    with tr:
        r = []
        for _ in range(4):  # one query per tracker frame (40 Hz)
            r.append(tr.read())
            assert tr.read() is r[-1]  # between frames: the same reading, no query
            clock.advance(1 / 40)
        assert fake.calls == 4
    assert r[0].valid and r[0].theta == pytest.approx(th, abs=1e-12)
    assert not r[2].valid and math.isnan(r[2].theta)  # dropped frame (NaN pose)
    assert not r[3].valid and "quality" in r[3].extra["why"]
    assert fake.closed and not fake.tracking
    # a pose off the bending plane is rejected
    off = pose_for_theta(PLANT.lengths, th, _base())
    off[:3, 3] += 10.0 * _base()[:3, 2]  # 10 mm along the base z axis
    tr2 = AuroraTracker(PLANT.lengths, base_transform=_base(), tracker=FakeNDITracker(pose=off), clock=VirtualClock())
    with tr2:
        assert not tr2.read().valid


def _rig(tmp_path, *, drop=(), repeat=None, fail_after=None, error_at=None, tension_sensor=None, on_frame=None):
    clock = VirtualClock()
    drive, ph, port = _drive(clock)
    th = math.radians(4.0)

    def pose(frame):
        if error_at is not None and frame == error_at:
            ph.motors[1].hardware_error = 0x20
        if on_frame is not None:
            on_frame(frame, ph)
        return pose_for_theta(PLANT.lengths, th + 1e-3 * math.sin(frame))

    # the fake tracker delivers frames at the Aurora's 40 Hz on the loop's clock (``repeat``:
    # that many reads per frame instead)
    fake = FakeNDITracker(pose=pose, drop=drop, repeat=repeat, clock=clock)
    tracker = AuroraTracker(PLANT.lengths, tracker=fake, clock=clock)
    rig = HardwareRig(drive, tracker, clock=clock, tension_sensor=tension_sensor)
    if fail_after is not None:
        ph.fail_after(fail_after, COMM_RX_TIMEOUT, n=1000)
    loop = ControlLoop(rig, _numpy_ctrl(), rate=RATE, limits=LIMITS, clock=clock, log=tmp_path / "rig.csv",
                       hold_time=0.05, ramp_time=0.05)
    return loop, ph, port, fake, drive


def _assert_rig_safe_stop(ph, drive, *, bus_ok=True):
    if bus_ok:
        # the pretension was held 10 periods, then ramped down to u_min = 0 (the last goal
        # positions written), then torque off on both
        goals = _goal_positions(ph)
        for i, dxl in enumerate(drive.ids):
            lo, hi = drive.position_limits[i]
            assert goals[dxl] == min(max(drive.calibration[i].position_of_tension(0.0), lo), hi) & 0xFFFFFFFF
    offs = [dxl for op, dxl, a, v in ph.packets if op == "write1" and a == ADDR["Torque Enable"] and v == 0]
    if bus_ok:
        assert set(offs[-2:]) == set(drive.ids)
    else:  # every drive tried, each TORQUE_OFF_TRIES times: no read-back confirmed it
        assert offs[-2 * TORQUE_OFF_TRIES:] == [i for i in drive.ids for _ in range(TORQUE_OFF_TRIES)]
    assert drive.state == "finalized"


def test_rig_runs_and_stops_cleanly(tmp_path):
    loop, ph, port, fake, drive = _rig(tmp_path)
    summary = loop.run(periods=50)
    assert summary.stop_reason == "completed" and summary.periods == 50
    rows = _rows(tmp_path / "rig.csv")
    assert len(rows) == 50 and abs(float(rows[-1]["theta_deg"]) - 4.0) < 0.1
    assert all(math.isfinite(float(r["meas_u1_N"])) for r in rows)  # tensions from the calibration
    _assert_rig_safe_stop(ph, drive)
    assert fake.closed and not port.is_open


def test_rig_dropped_frame_safe_stops(tmp_path):
    loop, ph, _, _, drive = _rig(tmp_path, drop={15})
    summary = loop.run(periods=100)
    # the tracker is queried once per 40 Hz frame (every 5th period): its 16th frame is period 75
    assert summary.stop_reason == "invalid_reading" and summary.faults[0][0] == 75
    assert len(_rows(tmp_path / "rig.csv")) == 76
    _assert_rig_safe_stop(ph, drive)


def test_rig_stale_frames_safe_stop(tmp_path):
    # the Aurora declares 40 Hz: a sample older than 3 frames (75 ms) is stale. A 10 Hz
    # tracker (each frame for 20 periods) goes stale at its 16th repeat (80 ms).
    loop, ph, _, _, drive = _rig(tmp_path, repeat=20)
    assert loop.stale_after == pytest.approx(3 / 40.0)
    summary = loop.run(periods=100)
    assert summary.stop_reason == "stale_reading" and summary.faults[0][0] == 16
    _assert_rig_safe_stop(ph, drive)


def test_rig_at_the_aurora_rate_is_not_stale(tmp_path):
    # the bug of the old default (stale after 3 periods = 15 ms): a 40 Hz tracker stopped the rig
    loop, ph, _, fake, drive = _rig(tmp_path)
    summary = loop.run(periods=400)
    assert summary.stop_reason == "completed" and summary.periods == 400
    rows = _rows(tmp_path / "rig.csv")
    # the estimate is held between frames: theta changes only every 5th period (40 Hz)
    th = np.array([float(r["theta_deg"]) for r in rows])
    assert np.count_nonzero(np.diff(th)) <= 400 // 5 + 1
    _assert_rig_safe_stop(ph, drive)


class _LoadCells(TensionSensor):
    """Load cells whose reading goes bad at the ``at``-th read: ``value`` (a pair) from there on."""

    def __init__(self, at, value, full_scale=None):
        self.at, self.value, self.full_scale, self.reads = at, value, full_scale, 0

    def read(self):
        self.reads += 1
        return self.value if self.reads >= self.at else (3.0, 2.0)


@pytest.mark.parametrize("value, full_scale, kind, text", [
    ((3.0, 31.0), None, "overtension", "cable 2 reads 31 N, above 1.5 x u_max = 30 N"),
    ((float("nan"), 2.0), None, "sensor_error", "not a number"),
    ((49.0, 2.0), 49.0, "sensor_error", "load cell saturated"),  # under 1.5 u_max, but at the cell's end
])
def test_rig_load_cell_fault_safe_stops(tmp_path, value, full_scale, kind, text):
    # a cable pulled by an outside load, a failed amplifier, a saturated cell: each safe-stops on
    # the read that shows it, and the drives are still brought down and turned off
    cells = _LoadCells(30, value, full_scale)
    loop, ph, _, _, drive = _rig(tmp_path, tension_sensor=cells)
    summary = loop.run(periods=100)
    assert summary.stop_reason == kind and text in summary.faults[0][2]
    assert summary.faults[0][0] == 29  # the 30th read (period 0 is the first)
    fault_row = _rows(tmp_path / "rig.csv")[29]
    assert fault_row["fault"] == kind
    assert float(fault_row["meas_u2_N"]) == value[1]  # the row logs what was read
    _assert_rig_safe_stop(ph, drive)
    assert summary.disabled


def test_rig_load_cells_in_range_run_and_are_logged(tmp_path):
    cells = _LoadCells(10**9, None, full_scale=50.0)
    loop, ph, _, _, drive = _rig(tmp_path, tension_sensor=cells)
    summary = loop.run(periods=40)
    assert summary.stop_reason == "completed"
    rows = _rows(tmp_path / "rig.csv")
    assert {(float(r["meas_u1_N"]), float(r["meas_u2_N"])) for r in rows} == {(3.0, 2.0)}
    _assert_rig_safe_stop(ph, drive)


@pytest.mark.parametrize("brief", [False, True])
def test_rig_drive_held_at_its_current_cap_safe_stops(tmp_path, brief):
    # no load cells: a cable pulled by an outside load shows as its drive's current at the cap
    # (Present Current 63 units = 0.169 A, 30 N on the 10 mm spool); held 0.5 s (cap_time) it
    # safe-stops as overtension, a shorter peak (a fast move) does not
    def load(frame, ph):
        # from frame 10 of the 40 Hz tracker (t = 0.25 s) drive 1's current at its cap; brief:
        # for 0.3 s only (12 frames)
        m = ph.motors[1]
        on = frame >= 10 and (not brief or frame < 22)
        m.current = (m.get("Current Limit") if on else 0) * xm430.CURRENT_UNIT
        m.publish()

    loop, ph, _, _, drive = _rig(tmp_path, on_frame=load)
    cap_units = drive.current_units[0]
    # k_t I / r, from the e-manual's current unit: ~30 N, 1.5 u_max
    assert loop.device.cap_tensions[0] == pytest.approx(xm430.XM430_W350_KT * cap_units * xm430.CURRENT_UNIT / 0.010)
    assert loop.device.cap_tensions[0] == pytest.approx(1.5 * 20.0, rel=0.02)
    summary = loop.run(periods=300)  # 1.5 s at 200 Hz
    if brief:
        assert summary.stop_reason == "completed", str(summary)
        return
    assert summary.stop_reason == "overtension", str(summary)
    k, _, msg = summary.faults[0]
    assert "cable 1's drive has held its current cap" in msg and "an outside load or a jam" in msg
    # the cap from the first read of frame 10 (period 50: the tracker read every 5th period) on,
    # 0.5 s = 100 periods later
    assert k == 150, summary.faults
    _assert_rig_safe_stop(ph, drive)


def test_overtension_factor_is_validated():
    for bad in (0.9, 1.0, float("inf")):
        with pytest.raises(ValueError, match=f"overtension: must be a finite factor > 1 of u_max, got {bad}"):
            SafetyLimits(overtension=bad)


def test_rig_hardware_error_safe_stops(tmp_path):
    loop, ph, _, _, drive = _rig(tmp_path, error_at=12)
    summary = loop.run(periods=100)
    # frame 12 of the 40 Hz tracker comes at t = 0.3 s (period 59, the loop starts one period
    # in); the tracker is queried every 5th period, so the query of period 60 sees it
    assert summary.stop_reason == "motor_fault" and summary.faults[0][0] == 60
    assert "overload" in summary.faults[0][2]
    _assert_rig_safe_stop(ph, drive)


def test_third_signal_interrupts_a_law_that_hangs(tmp_path):
    """A law stuck in Python code polls no signal: the third SIGINT raises KeyboardInterrupt in it,
    and the loop's safe stop runs from there (before, the signals were only counted, and the run
    hung with the drives on until the law returned)."""
    import os
    import signal
    import threading

    from tendon_jax.device import SignalGuard

    released = threading.Event()
    inner = _numpy_ctrl()

    class HangingLaw:
        n = inner.n

        def __init__(self):
            self.calls = 0

        def warmup(self):
            pass

        def __call__(self, q, q_dot):
            self.calls += 1
            if self.calls == 20:  # hang, and send three SIGINTs meanwhile
                for t in timers:
                    t.start()
                while not released.is_set():
                    time.sleep(0.002)
            return inner(q, q_dot)

    timers = [threading.Timer(d, os.kill, (os.getpid(), signal.SIGINT)) for d in (0.1, 0.2, 0.3)]
    timers.append(threading.Timer(10.0, released.set))  # never hang the suite: the test fails instead
    guard = SignalGuard()
    sim, loop = _sim_loop(tmp_path, ctrl=HangingLaw(), signals=guard)
    with guard:
        try:
            summary = loop.run(periods=400)
        finally:
            for t in timers:
                t.cancel()
    assert not released.is_set(), "the law was not interrupted"
    assert guard.count == 3 and summary.stop_reason == "keyboard_interrupt" and summary.faults[0][0] == 19
    assert summary.pretension_written and summary.disabled and sim.state == "finalized"
    assert "interrupted where the program was" in summary.faults[0][2]


def test_loop_refuses_a_bus_watchdog_under_two_periods():
    # 100 ms at 10 Hz: one period a little late and the drives stop (ValueError naming the rate);
    # at 20 Hz it is two periods (allowed; the CLI's default there is 0.26 s)
    drive, _, _ = _drive(watchdog=0.1)
    with pytest.raises(ValueError, match=r"watchdog: 0.1 s is under two periods of the 10 Hz loop \(0.2 s\)"):
        ControlLoop(drive, _numpy_ctrl(), rate=10.0, limits=LIMITS, clock=drive.clock)
    ControlLoop(drive, _numpy_ctrl(), rate=20.0, limits=LIMITS, clock=drive.clock)
    off = _drive(watchdog=0.0)[0]
    ControlLoop(off, _numpy_ctrl(), rate=1.0, limits=LIMITS, clock=off.clock)


def test_rig_bus_failure_safe_stops(tmp_path):
    # count the bus transactions of set-up, of one period and of the stop on fault-free runs
    counts = []
    for periods in (1, 2):
        probe, ph0, _, _, _ = _rig(tmp_path)
        probe.run(periods=periods)
        counts.append(ph0.transactions)
    per_period = counts[1] - counts[0]
    # the stop: 1 Sync Write of the pretension, 20 periods of hold/ramp (a read and a write
    # each) and 2 torque off, each read back
    setup = counts[0] - per_period - 45
    loop, ph, _, _, drive = _rig(tmp_path, fail_after=setup + 10 * per_period)
    summary = loop.run(periods=100)
    assert summary.stop_reason == "bus_error" and summary.faults[0][0] == 10
    assert "no status packet" in summary.faults[0][2] and "disabling the device failed" in summary.faults[0][2]
    assert not summary.disabled and "NOT confirmed off" in str(summary)  # before: "drives disabled"
    assert len(_rows(tmp_path / "rig.csv")) == 11
    _assert_rig_safe_stop(ph, drive, bus_ok=False)


# ---------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------


def test_cli_run_fast_writes_a_complete_log(tmp_path, capsys):
    from tendon_jax.cli import main

    from tendon_jax.io import save_params

    log = tmp_path / "run.csv"
    save_params(tmp_path / "lumped.json", PLANT)  # the same plant as above: no new compile
    rc = main(["run", "--fast", "--params", str(tmp_path / "lumped.json"), "--theta-ref", "5",
               "--duration", "0.25", "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 0 and "periods 50 at 200 Hz" in out and "stop: completed" in out
    rows = _rows(log)
    assert len(rows) == 50
    for col in ("time_s", "theta_deg", "u1_N", "u2_N", "overrun", "fault"):
        assert col in rows[0]


def test_cli_hardware_without_the_extra_is_one_line(capsys):
    import importlib.util

    from tendon_jax.cli import main

    if importlib.util.find_spec("dynamixel_sdk") and importlib.util.find_spec("sksurgerynditracker"):
        pytest.skip("the hardware extra is installed")
    rc = main(["run", "--device", "hardware", "--theta-ref", "5", "--duration", "1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "pip install 'tendon_jax[hardware]'" in err


def test_replay_reproduces_a_logged_run(tmp_path):
    from tendon_jax.device import ReplayDevice

    sim, loop = _sim_loop(tmp_path)
    loop.run(periods=80)
    rows = _rows(tmp_path / "log.csv")
    clock = VirtualClock(123.0)
    replay = ReplayDevice(tmp_path / "log.csv", n=PLANT.n, clock=clock)
    loop2 = ControlLoop(replay, _numpy_ctrl(), rate=RATE, limits=LIMITS, clock=clock, log=tmp_path / "replay.csv")
    loop2.run(periods=80)
    u_log = np.array([[float(r["u1_N"]), float(r["u2_N"])] for r in rows])
    u_rep = np.array([c[1] for c in loop2.commands if c[2] == "law"])
    np.testing.assert_allclose(u_rep, u_log, rtol=0, atol=1e-9)  # same loop, same law, same theta
    assert replay.state == "finalized"
    with pytest.raises(ValueError, match="theta_deg"):
        bad = tmp_path / "bad.csv"
        bad.write_text("a,b\n1,2\n")
        ReplayDevice(bad)


def test_cli_config_file_sets_options(tmp_path, capsys):
    from tendon_jax.cli import main
    from tendon_jax.io import save_params

    save_params(tmp_path / "lumped.json", PLANT)
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'rate = 100.0\nduration = 0.2\ntheta_ref = 3.0\nlaw = "numpy"\nparams = "{tmp_path / "lumped.json"}"\n')
    rc = main(["run", "--fast", "--config", str(cfg), "--duration", "0.1"])  # the command line wins
    out = capsys.readouterr().out
    assert rc == 0 and "periods 10 at 100 Hz" in out and "controller: numpy" in out
    cfg.write_text("bogus = 1\n")
    assert main(["run", "--fast", "--config", str(cfg)]) == 2
    assert "unknown key 'bogus'" in capsys.readouterr().err
