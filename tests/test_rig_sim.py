"""The rig plant in closed loop: the fast scheme against the diffrax core, the run metrics, and
``simulate``/``sweep`` on a rig params file from the command line."""

import csv
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax._rig import RigTrajectory, rig_closed_loop, rig_run_metrics, rig_solver_options
from tendon_jax.cli import main
from tendon_jax._rig_identify import PAPER_CONTROLLER_MODEL
from tendon_jax.io import save_params
from test_rig import make_rig

COMMAND = tj.LengthCommand.paper(L_taut0=0.2495)
EST = tj.Estimator(velocity_filter=0.5, damping_scale=-0.67, delay=2)


def test_fast_scheme_matches_the_diffrax_core():
    # The same rig, controller, estimator and held commands: only the integrator differs (8 ROS2
    # steps per period vs adaptive Kvaerno5 with Newton, lag in closed form inside the solve).
    rig = make_rig(lag=0.06)
    ctrl = tj.paper_controller(math.radians(5), gamma=1.0, K_d=1.0)
    fast = jax.jit(lambda c: rig_closed_loop(rig, c, COMMAND, 1.5, 18.0, estimator=EST))(ctrl)
    ref = jax.jit(lambda c: rig_closed_loop(rig, c, COMMAND, 1.5, 18.0, estimator=EST,
                                            solver=rig_solver_options()))(ctrl)
    d = np.degrees(np.abs(np.asarray(fast.theta) - np.asarray(ref.theta)))
    assert np.all(np.isfinite(d))
    assert np.degrees(np.ptp(np.asarray(ref.theta))) > 1.0  # it moved: the comparison means something
    assert d.max() < 0.02  # deg
    assert np.allclose(np.asarray(fast.command), np.asarray(ref.command), atol=1e-4)


def test_run_metrics_of_a_known_response():
    t = jnp.arange(0, 5.0, 0.05)
    th = jnp.radians(5.0) * (1 - jnp.exp(-t / 0.2))  # first order: no overshoot, settled in the last 2 s
    tr = RigTrajectory(t=t, theta=th, lengths=jnp.zeros((t.size, 2)), command=jnp.zeros((t.size, 2)),
                       u=jnp.ones((t.size, 2)) * jnp.array([3.0, 1.0]))
    m = {k: float(v) for k, v in rig_run_metrics(tr, math.radians(5.0)).items()}
    assert m["final_theta_deg"] == pytest.approx(5.0, abs=1e-3)
    assert m["rise_time_s"] == pytest.approx(0.2 * math.log(10), abs=0.05)  # 90 % of a first-order step
    assert m["overshoot_pct"] == pytest.approx(0.0, abs=1e-4)
    assert m["max_tension_N"] == 3.0 and m["ok"] == 1.0
    bad = RigTrajectory(t=t, theta=th.at[10].set(jnp.nan), lengths=tr.lengths, command=tr.command, u=tr.u)
    assert float(rig_run_metrics(bad, 0.0)["ok"]) == 0.0


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("rigsim")
    p = d / "rig.json"
    rig = make_rig(lag=0.06)
    save_params(p, rig.robot, rig=rig, length_command=COMMAND, controller_model=PAPER_CONTROLLER_MODEL, estimator=EST)
    return p


def test_simulate_on_a_rig_params_file(rig_file, tmp_path, capsys):
    out = tmp_path / "r.csv"
    assert main(["simulate", "--params", str(rig_file), "--theta-ref", "5", "--duration", "4", "--rate", "18",
                 "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == int(round(4 * 18)) + 1
    assert set(rows[0]) == {"time_s", "theta_deg", "L1_mm", "L2_mm", "L1_cmd_mm", "L2_cmd_mm", "u1_N", "u2_N"}
    th = np.array([float(r["theta_deg"]) for r in rows])
    assert abs(th[-1] - 5.0) < 1.0  # the controller brings the rig near its set-point
    assert "rig plant" in capsys.readouterr().out
    assert main(["simulate", "--params", str(rig_file), "--theta-ref", "5", "--rate", "0",
                 "--out", str(tmp_path / "x.csv")]) != 0
    assert "--rate" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_sweep_on_a_rig_params_file(rig_file, tmp_path):
    out = tmp_path / "s.csv"
    assert main(["sweep", "--params", str(rig_file), "--gamma", "0.5,5", "--kd", "0.1,1", "--rate", "18",
                 "--duration", "3", "--chunk", "3", "--no-progress", "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 4
    assert {"final_theta_deg", "ss_error_deg", "std_last_deg", "rise_time_s", "ok"} <= set(rows[0])
    # each row is its own run: a larger gamma brings the rig closer to theta*
    err = {(float(r["gamma"]), float(r["K_d"])): abs(float(r["ss_error_deg"])) for r in rows}
    assert err[(5.0, 1.0)] < err[(0.5, 1.0)]
    # the chunk's program is cached with its settings (duration, rate, noise) in its key: another
    # duration in the same process is another program, and its rows are that run's (a stale 3 s
    # program would give the 3 s metrics)
    out2 = tmp_path / "s2.csv"
    assert main(["sweep", "--params", str(rig_file), "--gamma", "5", "--kd", "1", "--rate", "18",
                 "--duration", "2", "--no-progress", "--out", str(out2)]) == 0
    (row,) = list(csv.DictReader(out2.open()))
    ctrl = tj.paper_controller(math.radians(5), gamma=5.0, K_d=1.0)
    spec = tj.io.load_plant(rig_file)
    ref = rig_run_metrics(rig_closed_loop(spec.rig, ctrl, spec.length_command, 2.0, 18.0, estimator=spec.estimator),
                          math.radians(5))
    for k in ("final_theta_deg", "std_last_deg", "max_tension_N"):
        assert float(row[k]) == pytest.approx(float(ref[k]), rel=1e-9, abs=1e-12), k
    (same_gains_3s,) = [r for r in rows if (float(r["gamma"]), float(r["K_d"])) == (5.0, 1.0)]
    assert float(row["final_theta_deg"]) != pytest.approx(float(same_gains_3s["final_theta_deg"]), abs=1e-9)


def test_simulated_rig_device_settles_at_the_statics_of_its_commanded_lengths():
    # A held tension command becomes drive lengths through the calibration; after the lag and the
    # transient the device rests where the rig's statics put it for those lengths, and its
    # current-sensed tensions are the cables' (not the commanded ones).
    from tendon_jax.device import VirtualClock
    from tendon_jax.device._simulated_rig import SimulatedRig

    rig = make_rig(lag=0.05)
    clock = VirtualClock()
    dev = SimulatedRig(rig, COMMAND, clock=clock)
    u = np.array([9.0, 1.0])
    with dev:
        for _ in range(600):  # 3 s at 200 Hz
            clock.advance(0.005)
            r = dev.read()
            dev.write(u)
    L = COMMAND.lengths(jnp.asarray(u))
    th, cables = tj.static_tensions(rig, L)
    assert r.theta == pytest.approx(float(th), abs=1e-4)
    assert np.allclose(r.current_tensions, np.asarray(cables), rtol=1e-3)
    assert r.tensions == (9.0, 1.0)
    assert dev.state == "finalized"
    # read by tip position (Estimator.tip_reading): mid-transient the links bend unequally and the
    # device reports the hardware's estimate of the pose (numpy), which the simulations' reading
    # (jax) must match
    clock = VirtualClock()
    dev = SimulatedRig(rig, COMMAND, clock=clock, tip_reading="position")
    with dev:
        seen = []
        for _ in range(30):
            clock.advance(0.005)
            r = dev.read()
            dev.write(u)
            q = np.asarray(r.extra["q"])
            seen.append((r.theta, float(tj.tracker_theta(rig.robot, jnp.asarray(q), "position")), q))
    for th, ref, q in seen:
        assert th == pytest.approx(ref, abs=1e-12)
    assert max(np.ptp(q) for _, _, q in seen) > 1e-5  # the links did bend unequally
    with pytest.raises(ValueError, match="tip_reading"):
        SimulatedRig(rig, COMMAND, tip_reading="chord")
    # a rig with a home (RigPlant.home, where an identified rig's runs began) connects with its drives
    # there, the robot at rest at their statics, as rig_closed_loop starts
    import dataclasses

    home = np.array([0.2520, 0.2520])
    dev = SimulatedRig(dataclasses.replace(rig, home=home), COMMAND, clock=VirtualClock())
    with dev:
        r = dev.read()
    assert r.theta == pytest.approx(float(tj.static_theta(rig, jnp.asarray(home), 0.0)), abs=1e-9)
    assert abs(r.theta - float(tj.static_theta(rig, COMMAND.lengths(jnp.zeros(2)), 0.0))) > 1e-4


def test_run_on_the_simulated_rig(rig_file, tmp_path, capsys):
    log = tmp_path / "run.csv"
    assert main(["run", "--device", "sim", "--plant-params", str(rig_file), "--theta-ref", "5", "--duration", "2",
                 "--fast", "--log", str(log)]) == 0
    out = capsys.readouterr().out
    th_end = float(out.split("theta(end) = ")[1].split()[0])
    assert abs(th_end - 5.0) < 1.5
    assert len(list(csv.DictReader(log.open()))) >= 400
    assert main(["run", "--device", "sim", "--plant-params", str(rig_file), "--theta-ref", "5", "--duration", "1",
                 "--fast", "--integrator", "diffrax"]) == 2


def test_params_file_keeps_the_estimator_position_gain_and_taut_damping(tmp_path):
    # The position gain read back from the runs travels with the params file; a file written
    # before it existed (no position_gain) loads as the paper's law (0); a bad value is refused.
    import json

    from tendon_jax.io import load_plant

    rig = make_rig()
    est = tj.Estimator(velocity_filter=0.5, damping_scale=-0.85, delay=2, position_gain=5.1)
    p = tmp_path / "rig.json"
    save_params(p, rig.robot, rig=rig, length_command=COMMAND, controller_model=PAPER_CONTROLLER_MODEL, estimator=est)
    spec = load_plant(p)
    assert float(spec.estimator.position_gain) == pytest.approx(5.1)
    doc = json.loads(p.read_text())
    del doc["estimator"]["position_gain"]
    p.write_text(json.dumps(doc))
    assert float(load_plant(p).estimator.position_gain) == 0.0
    doc["estimator"]["position_gain"] = "fast"
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="position_gain"):
        load_plant(p)
    # taut_damping travels too; a file without it is the paper's law (True); a non-bool is refused
    est = tj.Estimator(velocity_filter=0.5, damping_scale=-0.85, delay=2, position_gain=5.1, taut_damping=False)
    save_params(p, rig.robot, rig=rig, length_command=COMMAND, controller_model=PAPER_CONTROLLER_MODEL, estimator=est)
    assert load_plant(p).estimator.taut_damping is False
    doc = json.loads(p.read_text())
    del doc["estimator"]["taut_damping"]
    p.write_text(json.dumps(doc))
    assert load_plant(p).estimator.taut_damping is True
    doc["estimator"]["taut_damping"] = 0
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="taut_damping"):
        load_plant(p)
    # the tracker's reading travels too (written only when not the tip angle); absent: the angle
    est = tj.Estimator(velocity_filter=0.5, delay=2, tip_reading="position")
    save_params(p, rig.robot, rig=rig, length_command=COMMAND, controller_model=PAPER_CONTROLLER_MODEL, estimator=est)
    assert json.loads(p.read_text())["estimator"]["tip_reading"] == "position"
    assert load_plant(p).estimator.tip_reading == "position"
    doc = json.loads(p.read_text())
    del doc["estimator"]["tip_reading"]
    p.write_text(json.dumps(doc))
    assert load_plant(p).estimator.tip_reading == "angle"
    doc["estimator"]["tip_reading"] = "pose"
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="tip_reading"):
        load_plant(p)
