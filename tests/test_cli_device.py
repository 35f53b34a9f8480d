"""Issue 6 extras: the ROS2 plant, drive calibration from the identification, HDF5 logs,
`tendon-jax export` / `run --controller`, and `run --device dynamixel` on the fakes."""

import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax._export import NumpyController, controller_params
from tendon_jax.device import (
    ControlLoop,
    DriveCalibration,
    SafetyLimits,
    SimFault,
    SimulatedRobot,
    VirtualClock,
    read_log,
)
from tendon_jax.device._aurora import pose_for_theta
from tendon_jax.device._fakes import (
    ADDR,
    FakeGroupSyncRead,
    FakeGroupSyncWrite,
    FakeNDITracker,
    FakePacketHandler,
    FakePortHandler,
    FakeXM430,
)
from tendon_jax.device._simulated import TRACE_COUNT

from conftest import DATA

PLANT = tj.Robot.paper(input_model="lumped")  # the plant of tests/test_device.py: shares its compiles
LIMITS = SafetyLimits(u_max=20.0, pretension=(0.7, 0.4))


def _ctrl(theta_deg=10.0):
    c = tj.Controller.for_robot(PLANT, theta_ref=math.radians(theta_deg), gamma=1.0, K_d=1.0)
    return NumpyController(controller_params(c), PLANT.n)


def _run_sim(periods, log=None, faults=(), **kw):
    clock = VirtualClock()
    sim = SimulatedRobot(PLANT, clock=clock, faults=faults, precompile_fallback=False, **kw)
    qs = []
    read = sim._read

    def rec():
        r = read()
        qs.append(np.asarray(r.extra["q"]))
        return r

    sim._read = rec
    loop = ControlLoop(sim, _ctrl(), rate=200.0, limits=LIMITS, clock=clock, log=log, handle_signals=False,
                       hold_time=0.0, ramp_time=0.0)  # the periods of the run only
    return loop.run(periods=periods), np.asarray(qs), sim, loop


# ---------------------------------------------------------------------------------
# the ROS2 plant
# ---------------------------------------------------------------------------------


def test_ros2_plant_agrees_with_the_diffrax_plant():
    # 0.25 s of the 10 deg step in the 200 Hz loop; each is ~1e-4 rad from Kvaerno5 at
    # rtol 1e-10 (benchmarks/bench_controller.py --accuracy), so they agree to a few 1e-4
    _, q_ros2, sim, _ = _run_sim(50)
    _, q_dfx, sim_d, _ = _run_sim(50, integrator="diffrax")
    assert sim.integrator == "ros2" and sim.fallbacks == 0
    assert sim.solver_steps == 50 * 10  # one chunk of 10 steps per period
    assert np.abs(q_ros2 - q_dfx).max() < 5e-4
    assert np.abs(q_ros2[-1] - q_dfx[-1]).max() < 1e-4
    assert np.ptp(q_ros2[:, 0]) > 0.02  # the run moved (~2 deg): the comparison is not trivial


def test_ros2_long_gaps_are_chunked_and_never_retrace():
    clock = VirtualClock()
    sim = SimulatedRobot(PLANT, clock=clock, precompile_fallback=False)
    sim.connect()
    sim.enable()
    traces = dict(TRACE_COUNT)
    sim.write([3.0, 0.0])
    clock.advance(0.0123)  # 3 chunks of 4.1 ms
    sim.read()
    assert sim.solver_steps == 3 * 10
    clock.advance(0.0007)  # a short gap: the same grid, scaled
    r = sim.read()
    assert TRACE_COUNT == traces and np.all(np.isfinite(r.extra["q"]))
    sim.disconnect()


def test_integrator_choice_is_checked():
    with pytest.raises(ValueError, match="integrator: must be one of ros2, diffrax"):
        SimulatedRobot(PLANT, integrator="euler")
    with pytest.raises(ValueError, match="ros2_chunk"):
        SimulatedRobot(PLANT, ros2_chunk=0.0)


# ---------------------------------------------------------------------------------
# drive calibration from the identification's cable calibration
# ---------------------------------------------------------------------------------


def test_drive_calibration_from_the_fitted_cable_calibration():
    from tendon_jax.io import fit_calibration

    cal, _ = fit_calibration(DATA)
    d = DriveCalibration.from_cable_calibration(cal, zero_position=1000, direction=-1)
    assert (d.zero_position, d.direction) == (1000, -1)
    lengths = np.linspace(0.22, 0.28, 25)  # both branches
    np.testing.assert_allclose([d.tension_of_length(L) for L in lengths], np.asarray(cal.tension(lengths)), atol=1e-9)
    lc, uc = d.crossing
    assert 0.245 < lc < 0.26 and 1.0 < uc < 2.0  # the residual tension of a lengthened cable
    # commands on the taut branch round-trip through the motor position (one pulse ~ 6.7 mN)
    for u in (uc + 0.1, 3.0, 12.0):
        assert d.tension_of_position(d.position_of_tension(u)) == pytest.approx(u, abs=436.4 * d.metres_per_pulse)
    # below u_c the slack branch rises with length (m > 0): the least tension is u_c at L_c
    assert d.length_of_tension(0.0) == pytest.approx(lc)
    assert d.tension_of_position(d.position_of_tension(0.0)) == pytest.approx(uc, abs=436.4 * d.metres_per_pulse)
    # the same from the params-file form, and from a falling slack branch
    assert DriveCalibration.from_cable_calibration(cal.to_dict()) == DriveCalibration.from_cable_calibration(cal)
    falling = DriveCalibration(slack_intercept=30.0, slack_slope=-100.0)
    assert falling.tension_of_length(falling.length_of_tension(0.5)) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="taut_slope: the tension law comes from the cable calibration"):
        DriveCalibration.from_cable_calibration(cal, taut_slope=1.0)
    with pytest.raises(ValueError, match="spool: not a motor geometry field"):
        DriveCalibration.from_cable_calibration(cal, spool=1.0)
    with pytest.raises(ValueError, match="slack_slope"):
        DriveCalibration(slack_slope=-500.0)


def _hardware_toml(tmp_path, extra="", name="rig.toml"):
    cfg = tmp_path / name
    cfg.write_text(textwrap.dedent(f"""\
        rate = 200.0
        {extra}
        [dynamixel]
        watchdog = 0.1
        [[cable]]
        spool_radius = 0.010
        zero_position = 2048
        zero_length = 0.250
        direction = 1
        [[cable]]
        spool_radius = 0.010
        zero_position = 1000
        zero_length = 0.250
        direction = -1
        """))
    return cfg


@pytest.fixture
def fake_rig(monkeypatch):
    import tendon_jax._cli_device as cd

    ph = FakePacketHandler({1: FakeXM430(), 2: FakeXM430(1000)})
    th = math.radians(3.0)
    tracker = FakeNDITracker(pose=lambda k: pose_for_theta(PLANT.lengths, th))
    backends = {"port_handler": FakePortHandler(), "packet_handler": ph, "group_sync_write": FakeGroupSyncWrite,
                "group_sync_read": FakeGroupSyncRead, "tracker": tracker}
    monkeypatch.setattr(cd, "_hardware_backends", lambda: backends)
    return ph, tracker


def test_cli_dynamixel_takes_the_identifications_calibration(tmp_path, capsys, fake_rig):
    from tendon_jax.cli import main
    from tendon_jax.io import fit_calibration, save_params

    ph, tracker = fake_rig
    save_params(tmp_path / "lumped.json", PLANT)
    cfg = _hardware_toml(tmp_path)
    log = tmp_path / "hw.csv"
    rc = main(["run", "--device", "dynamixel", "--params", str(tmp_path / "lumped.json"), "--theta-ref", "3",
               "--law", "numpy", "--duration", "0.1", "--overrun-streak", "0", "--config", str(cfg),
               "--calibration", str(DATA), "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 0 and "stop: completed" in out and tracker.closed
    cal = [DriveCalibration.from_cable_calibration(fit_calibration(DATA)[0], zero_position=z, direction=s)
           for z, s in ((2048, 1), (1000, -1))]
    # every period: one Sync Write of both goals from the identified law, one Sync Read
    writes = [pk for pk in ph.packets if pk[0] == "sync_write" and pk[2] == ADDR["Goal Position"]]
    rows = read_log(log)
    n_stop = int(np.sum(rows["stop_phase"] > 0))  # the safe stop's hold and ramp, one write each
    assert n_stop == 300  # 1 s hold + 0.5 s ramp at 200 Hz
    # + the hold at enable and the pretension at the end of the run
    assert len(writes) == len(rows["period"]) + 2
    rows = {c: v[rows["stop_phase"] == 0] for c, v in rows.items()}
    u = np.stack([rows["u1_N"], rows["u2_N"]], 1)
    for (_, ids, _, goals), uk in zip(writes[1:], u):
        assert ids == (1, 2)
        assert goals[0] == cal[0].position_of_tension(uk[0]) & 0xFFFFFFFF
        assert goals[1] == cal[1].position_of_tension(uk[1]) & 0xFFFFFFFF
    # the measured tensions come back through the same calibration (to one pulse)
    meas = np.stack([rows["meas_u1_N"], rows["meas_u2_N"]], 1)
    expect = np.vstack([[cal[i].tension_of_position(cal[i].position_of_tension(x)) for i, x in enumerate(uk)] for uk in u])
    np.testing.assert_allclose(meas[1:], expect[:-1], atol=1e-9)  # read k sees the command of period k - 1
    assert not ph.motors[1].torque and not ph.motors[2].torque


def test_cli_dynamixel_calibration_from_params_meta_and_errors(tmp_path, capsys, fake_rig):
    from tendon_jax.cli import main
    from tendon_jax.io import fit_calibration, save_params

    cal, _ = fit_calibration(DATA)
    save_params(tmp_path / "identified.json", PLANT, meta={"calibration": cal.to_dict()})
    cfg = _hardware_toml(tmp_path)
    base = ["run", "--device", "dynamixel", "--theta-ref", "3", "--law", "numpy", "--duration", "0.02",
            "--overrun-streak", "0"]
    assert main(base + ["--params", str(tmp_path / "identified.json"), "--config", str(cfg)]) == 0
    # the law's source as a TOML key
    cfg2 = _hardware_toml(tmp_path, extra=f'calibration = "{DATA}"', name="rig2.toml")
    assert main(base + ["--config", str(cfg2)]) == 0
    capsys.readouterr()
    # geometry without a law, a law without geometry, a bad file: one line each, exit 2
    save_params(tmp_path / "plain.json", PLANT)
    for extra, msg in (
        (["--params", str(tmp_path / "plain.json"), "--config", str(cfg)], "needs the cable calibration"),
        (["--calibration", str(DATA)], "motor geometry is robot-specific"),
        (["--calibration", str(tmp_path / "plain.json"), "--config", str(cfg)], "without meta.calibration"),
        (["--calibration", str(tmp_path / "nope"), "--config", str(cfg)], "no such file"),
    ):
        assert main(base + extra) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err


def test_cli_dynamixel_watchdog_sized_to_the_rate(tmp_path, capsys, fake_rig):
    """The drives' bus watchdog: by default five periods (at least 200 ms; 20 Hz: 0.26 s, where a
    fixed 100 ms was two periods, one late period from a stop); a setting under two periods is
    refused in one line before any bus traffic, 0 (off) runs with a warning."""
    from tendon_jax.cli import main
    from tendon_jax.device._dynamixel import watchdog_for_rate

    assert watchdog_for_rate(20.0) == pytest.approx(0.26) and watchdog_for_rate(200.0) == pytest.approx(0.2)
    assert watchdog_for_rate(10.0) == pytest.approx(0.5)
    assert watchdog_for_rate(1.0) == pytest.approx(2.54)  # the drive's longest, still over two periods
    assert watchdog_for_rate(0.5) == 0.0  # 2.54 s would be under two periods: off (the CLI warns)
    ph, _ = fake_rig
    base = ["run", "--device", "dynamixel", "--theta-ref", "3", "--law", "numpy", "--overrun-streak", "0",
            "--calibration", str(DATA)]
    cfg = _hardware_toml(tmp_path).read_text()
    (tmp_path / "slow.toml").write_text(cfg.replace("watchdog = 0.1", "watchdog = 0.06"))
    assert main(base + ["--rate", "20", "--duration", "0.1", "--config", str(tmp_path / "slow.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "watchdog: 0.06 s is under two periods of the 20 Hz loop" in err, err
    assert not ph.packets  # refused before the bus was opened
    (tmp_path / "default.toml").write_text(cfg.replace("watchdog = 0.1\n", ""))
    assert main(base + ["--rate", "20", "--duration", "0.1", "--config", str(tmp_path / "default.toml")]) == 0
    assert {m.get("Bus Watchdog") for m in ph.motors.values()} == {13}  # 0.26 s in 20 ms units
    capsys.readouterr()
    (tmp_path / "off.toml").write_text(cfg.replace("watchdog = 0.1", "watchdog = 0"))
    assert main(base + ["--rate", "20", "--duration", "0.1", "--config", str(tmp_path / "off.toml")]) == 0
    assert "watchdog = 0: no bus watchdog" in capsys.readouterr().err


def test_cli_warns_when_the_bus_cannot_keep_the_rate(tmp_path, capsys, fake_rig):
    """At 200 Hz the FTDI adapter's default 16 ms latency timer (the drive's default too) leaves no
    period to the law: run warns, naming the bus time and the fixes; at 1 ms and Return Delay 0 the
    bus takes ~1.8 ms and nothing is said."""
    from tendon_jax.cli import main

    base = ["run", "--device", "dynamixel", "--theta-ref", "3", "--law", "numpy", "--overrun-streak", "0",
            "--calibration", str(DATA), "--rate", "200", "--duration", "0.05"]
    cfg = _hardware_toml(tmp_path).read_text()
    (tmp_path / "slow.toml").write_text(cfg)
    assert main(base + ["--config", str(tmp_path / "slow.toml")]) == 0
    err = capsys.readouterr().err
    assert "one period's bus traffic takes ~17.8 ms at 1000000 baud (latency timer 16 ms" in err, err
    assert "expect overruns" in err
    (tmp_path / "fast.toml").write_text(cfg.replace("watchdog = 0.1", "watchdog = 0.1\nlatency_timer = 1\nreturn_delay_time = 0"))
    assert main(base + ["--config", str(tmp_path / "fast.toml")]) == 0
    assert "bus traffic" not in capsys.readouterr().err


# ---------------------------------------------------------------------------------
# HDF5 logs
# ---------------------------------------------------------------------------------


def test_hdf5_log_holds_every_period_of_a_fault_stopped_run(tmp_path):
    pytest.importorskip("h5py")
    log = tmp_path / "run.h5"
    summary, _, _, loop = _run_sim(200, log=log, faults=[SimFault("bus_error", 30)])
    assert summary.stop_reason == "bus_error"
    rows = read_log(log)
    assert list(rows["period"]) == list(range(31))
    assert list(rows["fault"][:30]) == [""] * 30 and rows["fault"][30] == "bus_error"
    assert rows["safe_stop"][30] == 1 and (rows["u1_N"][30], rows["u2_N"][30]) == LIMITS.pretension
    np.testing.assert_allclose(rows["time_s"], np.arange(31) / 200.0, atol=1e-12)
    # the same fields as the CSV log
    _run_sim(200, log=tmp_path / "run.csv", faults=[SimFault("bus_error", 30)])
    csv_rows = read_log(tmp_path / "run.csv")
    assert set(csv_rows) == set(rows)
    for c in ("theta_deg", "u1_N", "u2_N", "theta_dot_deg_s"):
        np.testing.assert_allclose(rows[c], csv_rows[c], rtol=0, atol=1e-12)
    # and it replays like the CSV
    from tendon_jax.device import ReplayDevice

    assert ReplayDevice(log, n=PLANT.n).times.shape == (31,)


def test_hdf5_log_survives_a_hard_crash(tmp_path):
    pytest.importorskip("h5py")
    log = tmp_path / "crash.h5"
    script = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        from tendon_jax._export import NumpyController
        from tendon_jax.device import ControlLoop, Device, Reading, VirtualClock

        class Dev(Device):
            n = 6
            def __init__(self, clock):
                super().__init__(); self.clock = clock; self.k = 0
            def _read(self):
                self.k += 1
                if self.k == 26:
                    os.kill(os.getpid(), signal.SIGKILL)  # no clean-up of any kind
                return Reading(t=self.clock.now(), theta=0.01 * self.k, sample_id=self.k)
            def _write(self, u):
                pass

        clock = VirtualClock()
        params = [0.1, 1.0, 1.0, 0.0, 8.6114, 0.001, 1.2143, -2.9015, 20.0]
        ControlLoop(Dev(clock), NumpyController(params, 6), clock=clock, log={str(log)!r}).run(periods=100)
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    rows = read_log(log)
    assert list(rows["period"]) == list(range(25))  # every period before the crash
    np.testing.assert_allclose(rows["theta_deg"], np.degrees(0.01 * np.arange(1, 26)), atol=1e-12)


def test_hdf5_log_without_h5py_is_a_clear_error(tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "h5py" else real(name, *a))
    sim = SimulatedRobot(PLANT, clock=VirtualClock())
    with pytest.raises(ImportError, match=r"pip install 'tendon_jax\[hdf5\]'"):
        ControlLoop(sim, _ctrl(), clock=sim.clock, log=tmp_path / "x.hdf5")
    from tendon_jax.cli import main

    assert main(["run", "--fast", "--theta-ref", "3", "--log", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tendon_jax[hdf5]" in err


# ---------------------------------------------------------------------------------
# tendon-jax export, run --controller
# ---------------------------------------------------------------------------------


def test_cli_export_then_run_the_artefact(tmp_path, capsys):
    pytest.importorskip("flatbuffers")
    from tendon_jax._export import load_controller
    from tendon_jax.cli import main
    from tendon_jax.io import save_params

    save_params(tmp_path / "lumped.json", PLANT)
    art = tmp_path / "ctrl.json"
    rc = main(["export", "--params", str(tmp_path / "lumped.json"), "--theta-ref", "8", "--gamma", "2",
               "--kd", "0.5", "--tau2", "0.3", "--u-max", "15", "--out", str(art)])
    assert rc == 0 and f"wrote {art}" in capsys.readouterr().out
    loaded = load_controller(art)
    ref = tj.Controller.for_robot(PLANT, theta_ref=math.radians(8), gamma=2.0, K_d=0.5, tau2=0.3, u_max=15.0)
    np.testing.assert_allclose(loaded.params, controller_params(ref), rtol=0, atol=0)
    q, qd = np.full(PLANT.n, 0.05), np.full(PLANT.n, -0.1)
    np.testing.assert_allclose(loaded(q, qd).u, np.asarray(tj.control_law(ref, q, qd).u), atol=1e-12)
    log = tmp_path / "run.csv"
    rc = main(["run", "--fast", "--params", str(tmp_path / "lumped.json"), "--controller", str(art),
               "--duration", "0.1", "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 0 and "periods 20 at 200 Hz" in out and "target 8 deg" in out
    # gains come from one place only
    assert main(["run", "--fast", "--controller", str(art), "--theta-ref", "3"]) == 2
    assert "--theta-ref" in capsys.readouterr().err
    assert main(["export", "--theta-ref", "5"]) == 2  # --out is required
    capsys.readouterr()


def test_realtime_priority_is_restored_after_the_run(monkeypatch):
    import os

    if not hasattr(os, "sched_getscheduler"):
        pytest.skip("no POSIX scheduling on this platform")
    before = os.sched_getscheduler(0)
    summary, _, _, _ = _run_sim(3)
    assert summary.realtime_priority is None and "scheduling: normal" in str(summary)
    clock = VirtualClock()
    sim = SimulatedRobot(PLANT, clock=clock, precompile_fallback=False)
    loop = ControlLoop(sim, _ctrl(), clock=clock, realtime_priority=10, handle_signals=False)
    summary = loop.run(periods=3)
    assert summary.realtime_priority in (None, 10)  # None where the privilege is missing
    assert os.sched_getscheduler(0) == before
    with pytest.raises(ValueError, match="realtime_priority"):
        ControlLoop(sim, _ctrl(), clock=clock, realtime_priority=120)
    with pytest.raises(ValueError, match="realtime_priority"):
        ControlLoop(sim, _ctrl(), clock=clock, realtime_priority=True)

    # With a fake scheduler (no privilege needed): only the loop's own thread is raised (a
    # FIFO XLA pool or serial thread could starve the USB-serial link on a small machine),
    # and it gets its old policy back afterwards; the other threads are never touched.
    import threading

    reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
    me = threading.get_native_id()
    sched = {me: (os.SCHED_OTHER, 0), 102: (os.SCHED_BATCH, 0)}
    monkeypatch.setattr(os, "sched_getscheduler", lambda tid: sched[tid][0])
    monkeypatch.setattr(os, "sched_getparam", lambda tid: os.sched_param(sched[tid][1]))
    monkeypatch.setattr(os, "sched_setscheduler", lambda tid, pol, par: sched.__setitem__(tid, (pol, par.sched_priority)))
    old = loop._set_priority()
    assert sched == {me: (os.SCHED_FIFO | reset, 10), 102: (os.SCHED_BATCH, 0)}
    loop._restore_priority(old)
    assert sched == {me: (os.SCHED_OTHER, 0), 102: (os.SCHED_BATCH, 0)}


# ---------------------------------------------------------------------------------
# issue 12: checked config, precedence, workspace, exit codes, rig-sim
# ---------------------------------------------------------------------------------


@pytest.mark.parametrize("toml, msg", [
    ('rate = "fast"', "key 'rate' = 'fast' (str): allowed a number"),
    ("rate = -5.0", "key 'rate' = -5.0: must be > 0"),
    ("pretension = 1.0", "key 'pretension' = 1.0: allowed a list of 2 values"),
    ("fast = 1", "key 'fast' = 1 (int): allowed true or false"),
    ("law = \"magic\"", "allowed exported, numpy, jit"),
    ("ratee = 200", "unknown key 'ratee'"),
    ("[dynamixel]\nwatchdog = \"x\"", "[dynamixel]: key 'watchdog' = 'x' (str): allowed a time in [0, 2.54] s"),
    ("[dynamixel]\nbaud = 1", "[dynamixel]: unknown key 'baud'"),
    ("[aurora]\nclient = \"usb\"", "key 'client' = 'usb': allowed 'auto', 'sksurgerynditracker' or 'serial'"),
    ("[[cable]]\nspool_radius = 0.01\n[[cable]]\nspool_radius = 0.01", "missing key 'zero_position'"),
    ("rate = 200\nrate = 100", "--config"),  # TOML itself: a duplicate key
])
def test_config_keys_are_checked_in_one_line(tmp_path, capsys, toml, msg):
    from tendon_jax.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text(toml + "\n")
    assert main(["run", "--theta-ref", "5", "--fast", "--duration", "0.01", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err and "Traceback" not in err, err


def test_command_line_wins_over_config_even_at_the_default(tmp_path, monkeypatch):
    import tendon_jax._cli_device as cd

    cfg = tmp_path / "c.toml"
    cfg.write_text("rate = 100.0\nduration = 0.05\nhold = 0.0\n")
    seen = {}
    monkeypatch.setattr(cd, "_build_run", lambda args, tables, guard: (_ for _ in ()).throw(
        cd.CliError(str(seen.update(rate=args.rate, duration=args.duration, hold=args.hold, ramp=args.ramp)))))
    from tendon_jax.cli import main

    main(["run", "--theta-ref", "5", "--fast", "--rate", "200", "--config", str(cfg)])  # 200 = the default
    assert seen == {"rate": 200.0, "duration": 0.05, "hold": 0.0, "ramp": 0.5}  # cli > config > default


@pytest.mark.parametrize("argv, msg", [
    (["--theta-ref", "40"], "outside the loop's limits"),
    (["--theta-ref", "90"], "outside the loop's limits"),
    (["--theta-ref", "23", "--theta-limit", "22.74"], "outside the loop's limits"),
    (["--theta-ref", "10", "--theta-limit", "30"], "beyond the model's own limit 22.74 deg"),
])
def test_run_refuses_targets_beyond_the_workspace(capsys, argv, msg):
    from tendon_jax.cli import main

    assert main(["run", "--fast", "--duration", "0.01", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err, err


def test_workspace_limit_is_the_models_singularity():
    from tendon_jax.device import workspace_limit

    # g0 + g1_coef sin(theta) = 0 at asin(1.2143 / 2.9015) = 24.74 deg for the paper's robot
    assert math.degrees(workspace_limit(tj.Robot.paper(), margin=0.0)) == pytest.approx(24.7404, abs=1e-4)
    ctrl = tj.Controller.for_robot(PLANT, theta_ref=math.radians(24.0), gamma=1.0, K_d=1.0)
    lim = SafetyLimits(theta_min=-math.radians(30), theta_max=math.radians(30))
    with pytest.raises(ValueError, match="too near the model's singularity"):
        ControlLoop(SimulatedRobot(PLANT, clock=VirtualClock()), NumpyController(controller_params(ctrl), PLANT.n),
                    limits=lim, clock=None)


def test_sigterm_during_start_up_exits_143_before_the_device_is_touched(capsys, monkeypatch):
    import os
    import signal

    import tendon_jax._cli_device as cd
    from tendon_jax.cli import main

    real = cd.setup_jax
    monkeypatch.setattr(cd, "setup_jax", lambda: (real(), os.kill(os.getpid(), signal.SIGTERM)))
    assert main(["run", "--theta-ref", "5", "--fast", "--duration", "0.05"]) == 143
    assert "stopped before the device was touched" in capsys.readouterr().err


def test_sigint_during_the_run_exits_130_after_a_safe_stop(tmp_path, capsys, monkeypatch):
    import os
    import signal

    from tendon_jax.cli import main

    real = ControlLoop._period

    def period(self, wake, est, u_prev, row):
        if row["period"] == 100:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of the run
        return real(self, wake, est, u_prev, row)

    monkeypatch.setattr(ControlLoop, "_period", period)
    rc = main(["run", "--theta-ref", "5", "--fast", "--duration", "30", "--law", "numpy", "--hold", "0.2",
               "--ramp", "0.1", "--log", str(tmp_path / "l.csv")])
    out = capsys.readouterr()
    assert rc == 130 and "stop: keyboard_interrupt" in out.out and "drives disabled" in out.out
    rows = read_log(tmp_path / "l.csv")
    run = rows["stop_phase"] == 0
    # seen at period 100 itself: the signal handler runs before that period's work
    assert rows["period"][run][-1] == 100 and rows["fault"][run][-1] == "keyboard_interrupt"
    assert np.sum(rows["stop_phase"] == 1) == 40 and np.sum(rows["stop_phase"] == 2) == 20


def test_rig_sim_first_line_and_config(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    cfg = tmp_path / "rig.toml"
    p = subprocess.Popen([sys.executable, "-m", "tendon_jax.cli", "rig-sim", "--config-out", str(cfg), "--duration", "60"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"))
    try:
        line = p.stdout.readline().strip()
        fields = dict(kv.split("=", 1) for kv in line.split())
        assert list(fields) == ["dynamixel", "tracker", "config"] and fields["config"] == str(cfg)
        assert os.path.exists(fields["dynamixel"]) and os.path.exists(fields["tracker"])
        import tomllib

        doc = tomllib.loads(cfg.read_text())
        assert doc["ids"] == [1, 2] and doc["aurora"]["client"] == "auto" and len(doc["calibration"]) == 2
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) == 0

