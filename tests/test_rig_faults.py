"""The fault-injection matrix on the whole rig in software, through the real dynamixel-sdk.

Each row runs the loop (200 Hz, real time) on :class:`RigSimProcess` (two simulated XM430 on a
Protocol 2.0 pty bus and an Aurora on a pty, driven by the simulated robot, in their own process), injects one
fault at the wire or in the law (the drives through dynamixel-sdk, the tracker through
scikit-surgerynditracker where it is installed), and checks: a safe stop in the period the fault is seen
(no law command after it), the pretension held (short hold here) then ramped down, both
drives' torque off at the end, and a log with every period up to the fault, the last one
naming it. Signals are sent at each stage (connect, enable, run, stop). NaN, an exception
and an overrun streak in the law run on the virtual clock too (deterministic).
"""

import math
import os
import re
import signal
import threading
import time

import numpy as np
import pytest

pytest.importorskip("dynamixel_sdk")
pytest.importorskip("serial")

import tendon_jax as tj  # noqa: E402
from tendon_jax._export import NumpyController, controller_params, numpy_control_law  # noqa: E402
from tendon_jax.device import (  # noqa: E402
    AuroraTracker,
    ControlLoop,
    DriveCalibration,
    DisableError,
    DynamixelCableDrive,
    HardwareRig,
    MonotonicClock,
    SafetyLimits,
    SignalGuard,
    read_log,
)
from tendon_jax.device._loop import CAP_FRACTION  # noqa: E402
from tendon_jax.device._rigsim import RIG_CABLES, RigSimProcess  # noqa: E402

T = 1 / 200.0
HOLD, RAMP = 0.3, 0.05
PRETENSION = (2.0, 2.0)
PLANT = tj.Robot.paper(input_model="lumped")


@pytest.fixture(scope="module")
def rig():
    # in its own process, as the rig's devices are: a reply never waits on this process's
    # interpreter lock (in-process, a 2-core machine starved the simulated bus past the SDK's
    # timeout now and then)
    r = RigSimProcess(rt_priority=60)
    yield r
    r.close()


class _Law:
    """The paper's law, with a hook before each call (to inject a fault at period k)."""

    n = PLANT.n

    def __init__(self, hook=None):
        c = tj.Controller.for_robot(PLANT, theta_ref=math.radians(5.0), gamma=1.0, K_d=1.0)
        self.params = controller_params(c)
        self.hook = hook
        self.calls = 0

    def warmup(self):
        pass

    def __call__(self, q, q_dot):
        self.calls += 1
        act = self.hook(self.calls) if self.hook is not None else None
        out = numpy_control_law(self.params, q, q_dot)
        if act == "nan":  # the law's tensions NaN (a hook's own way to say so)
            return type(out)(*(np.full_like(out[0], np.nan),) + tuple(out[1:]))
        return out


def _loop(rig, tmp_path, law=None, **kw):
    clock = MonotonicClock()
    cal = [DriveCalibration(zero_position=rig.zero_position, **c) for c in RIG_CABLES]
    drive = DynamixelCableDrive(rig.dynamixel_path, calibration=cal, latency_timer=8, return_delay_time=0, clock=clock)
    tracker = AuroraTracker(PLANT.lengths, port=rig.tracker_path, client="auto", clock=clock)
    hw = HardwareRig(drive, tracker, clock=clock)
    kw.setdefault("overrun_streak", 0)  # a loaded CI machine: no spurious overrun stops (but the row that tests it)
    # a pretension the drives' current can show: 1 unit of Present Current is ~0.48 N on a 10 mm
    # spool, and the gear friction ~0.4 N more
    loop = ControlLoop(hw, law or _Law(), rate=200.0, limits=SafetyLimits(pretension=PRETENSION), clock=clock,
                       hold_time=HOLD, ramp_time=RAMP, tension_tolerance=1.5, log=tmp_path / "log.csv", **kw)
    return loop, drive, tracker


def _reset(rig):
    rig.reset_faults()


def _torque_off(rig):
    return all(rig.register(i, "Torque Enable") == 0 for i in rig.ids)


def _check_safe_stop(rig, loop, summary, tmp_path, kind, *, held=True):
    assert summary.stop_reason == kind, str(summary)
    # the simulated drives execute the torque-off write whether or not their reply is lost; the
    # loop counts them off only where a read-back confirmed it (a silent bus cannot)
    assert _torque_off(rig) and summary.disabled is held, str(summary)
    kinds = [c[2] for c in loop.commands]
    rows = read_log(tmp_path / "log.csv")
    run = rows["stop_phase"] == 0
    k_fault = summary.faults[0][0]
    # every period up to the fault is logged (missed deadlines aside), the last naming the fault
    assert rows["period"][run][-1] == k_fault and rows["fault"][run][-1] == kind
    assert all(f == "" for f in rows["fault"][run][:-1])
    # the pretension went out in the fault's own period: no law command after it
    i = kinds.index("safe_stop")
    assert "law" not in kinds[i:] and kinds.count("law") <= k_fault
    assert summary.pretension_written
    np.testing.assert_array_equal(loop.commands[i][1], PRETENSION)
    if held:
        # every hold/ramp period writes, but one whose read or write failed (the loop holds on
        # through up to HOLD_FAILURES - 1 in a row and says how many in stop_note: a loaded machine
        # now and then delays a reply past the SDK's timeout)
        m = re.match(r"(\d+) failed read/write", summary.stop_note)
        lost = int(m.group(1)) if m else 0
        assert lost <= 2, str(summary)
        after = kinds[i + 1:]
        n_hold, n_ramp = round(HOLD / T), round(RAMP / T)
        assert after == ["hold"] * after.count("hold") + ["ramp"] * after.count("ramp")
        assert after.count("hold") + after.count("ramp") == n_hold + n_ramp - lost
        assert after.count("hold") >= n_hold - lost and after.count("ramp") >= n_ramp - lost
        assert abs(summary.hold_s - HOLD) < 3 * T
    return rows


def _at_period(k, action):
    return lambda calls: action() if calls == k else None


def test_rig_runs_cleanly_through_the_real_sdk(rig, tmp_path):
    _reset(rig)
    loop, drive, tracker = _loop(rig, tmp_path)
    summary = loop.run(periods=120)
    assert summary.stop_reason == "completed", str(summary)
    assert summary.pretension_written and summary.hold_verified, str(summary)
    assert drive.homing_offsets == [3 * 4096, 3 * 4096]
    assert _torque_off(rig)
    # the tracker through the vendor's SDK (scikit-surgerynditracker, ndicapi) when it is installed
    # (the test extra): the simulator's own process leaves ndicapi's GIL-holding reads no one to block
    try:
        import sksurgerynditracker  # noqa: F401
    except ImportError:
        pass
    else:
        assert type(tracker._tracker).__module__ == "sksurgerynditracker.nditracker"
    # the control pipe names a bad request and keeps serving
    with pytest.raises(RuntimeError, match="unknown fault 'tracker_exploded'"):
        rig.inject(tracker_exploded=True)
    assert abs(rig.theta) < math.radians(30.0)


@pytest.mark.parametrize("row", [
    "bus_timeout", "dropped_reply", "hardware_error", "tracker_dropout", "missing_tool", "stale_frame",
    "law_exception", "nan_command", "outside_load",
])
def test_fault_matrix(rig, tmp_path, row):
    _reset(rig)

    def inject():
        if row == "bus_timeout":
            rig.inject(drop={1: 10 ** 6, 2: 10 ** 6})  # the bus goes silent
        elif row == "dropped_reply":
            rig.inject(drop={2: 1})  # one status packet lost
        elif row == "hardware_error":
            rig.inject(hardware_error={2: 0x20})  # overload
        elif row == "tracker_dropout":
            rig.inject(tracker_silent=True)
        elif row == "missing_tool":
            rig.inject(tracker_missing=-1)
        elif row == "stale_frame":
            rig.inject(tracker_freeze=True)
        elif row == "outside_load":
            # 45 N pulling cable 1 out at its spool, past its drive's 30 N current cap (no load
            # cells here: only the drive's Present Current can show it)
            rig.inject(outside_load={1: 45.0})

    def law_hook(calls):
        if calls == 40:
            if row == "law_exception":
                raise ZeroDivisionError("injected bug in the law")
            if row == "nan_command":
                return "nan"
            inject()

    loop, drive, tracker = _loop(rig, tmp_path, law=_Law(law_hook))
    try:
        _fault_matrix_row(rig, loop, tmp_path, row)
    finally:
        _reset(rig)
        if row == "outside_load" and _torque_off(rig):
            rig.wind_back()  # the load paid out cable 1: wound back for the tests after this one


def _fault_matrix_row(rig, loop, tmp_path, row):
    summary = loop.run(periods=400)
    kind = {"bus_timeout": "bus_error", "dropped_reply": "bus_error", "hardware_error": "motor_fault",
            "tracker_dropout": "sensor_error", "missing_tool": "invalid_reading", "stale_frame": "stale_reading",
            "law_exception": "exception", "nan_command": "nan_command", "outside_load": "overtension"}[row]
    # a silent bus cannot hold the pretension (its reads fail): the hold ends, truthfully
    held = row not in ("bus_timeout",)
    rows = _check_safe_stop(rig, loop, summary, tmp_path, kind, held=held)
    print(f"\nfault matrix: {row:15s} -> {summary.stop_reason} at period {summary.faults[0][0]}, pretension "
          f"{summary.safe_stop_latency_ms:.2f} ms after the deadline, held {summary.hold_s:.2f} s"
          f"{' (verified)' if summary.hold_verified else ''}, drives off; {summary.faults[0][2][:90]}")
    if row == "outside_load":
        # the stop comes SafetyLimits.cap_time (0.5 s) after drive 1's current reached 95 % of
        # its cap and stayed there (its Present Current in the log's cur_u1_N), within a period
        assert "cable 1's drive has held its current cap" in summary.faults[0][2]
        run = rows["stop_phase"] == 0
        # when each period woke (its deadline plus its jitter): the loop times the cap from there
        wake = rows["time_s"][run] + 1e-3 * rows["jitter_ms"][run]
        capped = rows["cur_u1_N"][run] >= CAP_FRACTION * loop.device.cap_tensions[0]
        assert capped[-1] and not capped.all()
        onset = len(capped) - int(np.argmin(capped[::-1]))  # the last run of capped rows (the start's
        assert rows["period"][run][onset] >= 40  # transient can touch the cap too)
        # the stop in the first period that woke cap_time or more after the onset's
        cap = loop.limits.cap_time
        assert wake[-1] - wake[onset] >= cap - 1e-6 and wake[-2] - wake[onset] < cap + 1e-6, (wake[onset], wake[-2:])
    if row == "bus_timeout":
        assert "the hold ended" in summary.faults[0][2] and "disabling the device failed" in summary.faults[0][2]
        assert "torque NOT confirmed off" in summary.faults[0][2] and "NOT confirmed off: check them" in str(summary)


def test_rig_at_the_papers_rate_with_the_watchdog_sized_for_it(rig, tmp_path):
    """The rig at the rate the paper's ran (~20 Hz, here 20), its bus watchdog the one the CLI sizes
    for that rate (5 periods: 0.26 s, 13 units in the drives' register), the loop at SCHED_FIFO 50
    as `run` puts it where it may: the run completes (no period outlives the watchdog, the 40 Hz
    Aurora is never stale), and the pretension is held, verified. (Three periods, 0.16 s, expired
    here mid-run without real-time priority on a loaded machine: the loop woke 112 ms late.)"""
    from tendon_jax.device._dynamixel import watchdog_for_rate

    _reset(rig)
    rate, wd = 20.0, watchdog_for_rate(20.0)
    assert wd == pytest.approx(0.26)
    clock = MonotonicClock()
    cal = [DriveCalibration(zero_position=rig.zero_position, **c) for c in RIG_CABLES]
    drive = DynamixelCableDrive(rig.dynamixel_path, calibration=cal, latency_timer=8, return_delay_time=0,
                                watchdog=wd, clock=clock)
    tracker = AuroraTracker(PLANT.lengths, port=rig.tracker_path, client="auto", clock=clock)
    seen = []
    law = _Law(lambda calls: seen.append([rig.register(i, "Bus Watchdog") for i in rig.ids]) if calls == 20 else None)
    loop = ControlLoop(HardwareRig(drive, tracker, clock=clock), law, rate=rate,
                       limits=SafetyLimits(pretension=PRETENSION), clock=clock, hold_time=0.5, ramp_time=0.1,
                       tension_tolerance=1.5, log=tmp_path / "log.csv", overrun_streak=0, realtime_priority=50)
    assert loop.stale_after == pytest.approx(3 / 20.0)  # 3 periods: the tracker is read once a period
    summary = loop.run(periods=50)  # 2.5 s
    # a loaded machine may skip a deadline (counted, not run): every period is run or counted missed
    assert summary.stop_reason == "completed" and summary.periods + summary.missed == 50, str(summary)
    assert seen == [[13, 13]]  # armed while the loop ran: 13 x 20 ms
    assert summary.pretension_written and summary.hold_verified and summary.disabled, str(summary)
    assert _torque_off(rig)
    rows = read_log(tmp_path / "log.csv")
    run = rows["stop_phase"] == 0
    assert np.all(rows["fault"][run] == "") and np.all(np.isfinite(rows["theta_deg"][run]))
    # the law ran: the tip moved toward the 5 deg set-point from where it rested
    assert abs(rows["theta_deg"][run][-1] - 5.0) < abs(rows["theta_deg"][run][0] - 5.0)
    _reset(rig)


def test_torque_off_is_retried_confirmed_and_its_failure_reported(rig, tmp_path):
    """Turning the drives off, through the real SDK: one lost status packet is no failure (the write
    is repeated and read back), a bus that stays silent is "torque NOT confirmed off" (before, the
    summary said "drives disabled" whatever happened), and a tracker that fails to stop neither hides
    the drives' state nor makes drives that did turn off count as on."""
    _reset(rig)
    cal = [DriveCalibration(zero_position=rig.zero_position, **c) for c in RIG_CABLES]
    def new_drive():  # a drive object is finalized by its disconnect
        return DynamixelCableDrive(rig.dynamixel_path, calibration=cal, latency_timer=8, return_delay_time=0)

    with new_drive() as drive:
        assert not _torque_off(rig)
        rig.inject(drop={2: 1})  # the torque-off reply of drive 2 is lost
        drive.disable()
        assert _torque_off(rig)
    with new_drive() as drive:
        rig.inject(drop={1: 10 ** 6, 2: 10 ** 6})  # the bus goes silent
        with pytest.raises(DisableError, match=r"id 1: .*torque NOT confirmed off.*id 2: ") as e:
            drive.disable()
        assert not e.value.drives_disabled
        _reset(rig)
    # the whole rig: the tracker fails to stop, the drives turn off
    loop, drive, tracker = _loop(rig, tmp_path)

    def tracker_fails():
        raise RuntimeError("Aurora stop_tracking failed")

    tracker._disable = tracker_fails
    summary = loop.run(periods=40)
    assert _torque_off(rig) and summary.disabled, str(summary)
    assert summary.stop_reason == "device_error" and "tracker: RuntimeError: Aurora stop_tracking failed" in str(summary)
    _reset(rig)


def _signal_after(delay, sig):
    t = threading.Timer(delay, os.kill, (os.getpid(), sig))
    t.start()
    return t


#: A gross bound on the signal-to-stop latency (an ignored or deferred signal takes seconds): the
#: one-period requirement is checked by counting periods and commands, not by the wall clock,
#: which a loaded CI machine stretches past 5 ms now and then (house rule: no absolute-time asserts).
SANITY_MS = 100.0


@pytest.mark.parametrize("stage, sig", [("connect", signal.SIGINT), ("enable", signal.SIGTERM),
                                        ("run", signal.SIGINT), ("stop", signal.SIGTERM)])
def test_signal_at_each_stage_stops_within_one_period(rig, tmp_path, stage, sig):
    _reset(rig)
    guard = SignalGuard()
    loop, drive, tracker = _loop(rig, tmp_path, signals=guard)
    kind = "keyboard_interrupt" if sig == signal.SIGINT else "sigterm"
    if stage == "connect":  # during the drive's connect sequence (after its first transactions)
        real = drive._home
        drive._home = lambda i, dxl: (os.kill(os.getpid(), sig), real(i, dxl))[1]
    elif stage == "enable":  # between the drives' torque-on writes
        real_w = drive._w
        drive._w = lambda n, dxl, addr, v, what, **kw: (
            os.kill(os.getpid(), sig) if (addr, v, dxl) == (64, 1, 1) else None, real_w(n, dxl, addr, v, what, **kw))[1]
    with guard:
        if stage == "run":
            loop.controller.hook = _at_period(50, lambda: os.kill(os.getpid(), sig))
            summary = loop.run(periods=400)
        elif stage == "stop":
            # the run completes, then a signal during the hold: it is cut short and the drives go off
            # (the timer starts with the hold: started at the last law call instead, a slow machine
            # spent the 0.2 s before the hold began, and the signal ended the run, not the hold)
            loop.hold_time = 1.0
            real_hold = loop._hold
            loop._hold = lambda k, est, out: (_signal_after(0.2, sig), real_hold(k, est, out))[1]
            summary = loop.run(periods=60)
        else:
            summary = loop.run(periods=400)
    assert _torque_off(rig) and summary.disabled
    print(f"\nsignal matrix: {stage:8s} {kind:18s} -> stop {summary.stop_reason}, exit {summary.exit_code}, "
          f"signal-to-stop {summary.signal_latency_ms:.3f} ms, drives off")
    if stage in ("connect", "enable"):
        assert summary.stage == stage and summary.stop_reason == kind and summary.exit_code == 128 + sig
        assert summary.periods == 0 and not loop.commands  # no command ever went out
        assert summary.signal_latency_ms < SANITY_MS, str(summary)
    elif stage == "run":
        rows = _check_safe_stop(rig, loop, summary, tmp_path, kind)
        assert summary.exit_code == 128 + sig
        assert summary.signal_latency_ms < SANITY_MS, str(summary)  # signal -> pretension
        # within one period, counted rather than timed: the signal came in the 50th law call, that
        # period's command went out, and the next period stopped (the wall-clock latency, 0.3-4.3 ms
        # on a quiet machine, is printed above and reported in the README)
        assert [c[2] for c in loop.commands].count("law") == 50
    else:
        # the run completed; the signal in the hold disabled the drives at once
        assert summary.stop_reason == kind and summary.stage == "stop" and summary.exit_code == 128 + sig
        assert 0.15 < summary.hold_s < 0.3 and "cut the hold short" in str(summary)
        assert summary.signal_latency_ms < SANITY_MS, str(summary)  # signal -> the hold's end, then disable


def test_overrun_streak_nan_and_exception_on_the_virtual_clock(tmp_path):
    from tendon_jax.device import SimulatedRobot, VirtualClock

    class Slow(_Law):
        def __call__(self, q, q_dot):
            out = super().__call__(q, q_dot)
            if self.calls >= 30:
                self.clock.advance(1.5 * T)  # the law takes 7.5 ms: every period overruns
            if self.calls == 20 and self.nan:
                return type(out)(*(np.full_like(out[0], np.nan),) + tuple(out[1:]))
            return out

    for nan, kind in ((False, "overrun_streak"), (True, "nan_command")):
        clock = VirtualClock()
        sim = SimulatedRobot(PLANT, clock=clock, precompile_fallback=False, sample_rate=40.0)
        law = Slow()
        law.clock, law.nan = clock, nan
        loop = ControlLoop(sim, law, rate=200.0, clock=clock, hold_time=HOLD, ramp_time=RAMP,
                           log=tmp_path / f"{kind}.csv", handle_signals=False)
        summary = loop.run(periods=200)
        assert summary.stop_reason == kind
        kinds = [c[2] for c in loop.commands]
        assert kinds[kinds.index("safe_stop") + 1:] == ["hold"] * round(HOLD / T) + ["ramp"] * round(RAMP / T)
        assert summary.hold_verified and sim.state == "finalized" and np.all(sim._u_applied == 0)
        assert 0 <= summary.safe_stop_latency_ms < 1e3 * T * (2.5 if nan is False else 1)
