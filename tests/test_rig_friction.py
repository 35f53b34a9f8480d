"""The rig's joint friction in the dynamics (RigPlant.friction_range): an elastoplastic stop operator.

Checked against the rig's own statics, which are independent of the time-domain code: a small
push that stays within the pre-sliding range settles where the stiffness model with the friction
term (rig_joint_stiffness, what the stiffness protocols use) says it does; a move that slips ends
inside the Coulomb band; and with friction_range = 0 the dynamics do not see the friction at all.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax._rig import rig_from_dict, rig_to_dict

jax.config.update("jax_enable_x64", True)

L0 = jnp.array([0.2490, 0.2540])  # both cables taut at rest (model labels)


def make_rig(sigma=0.5, friction_range=0.0):
    robot = tj.Robot.paper(alpha1=-0.3, alpha2=3.4, g0=0.029, g1_coef=-0.008)
    return tj.RigPlant(robot=robot, k_cable=[20000.0, 15000.0], taut_length=[0.2535, 0.2456], u_floor=1.6,
                       sigma=sigma, motor_lag=0.01, knee=2e-4, friction_range=friction_range)


def _replay(rig, cmds, dt=0.02):
    # rig_replay is one compiled program per (shapes, static fields): rigs that differ only in their
    # array fields (sigma) share it
    return tj.rig_replay(rig, jnp.arange(cmds.shape[0]) * dt, cmds).theta


def _rest(rig, L):
    th = tj.static_theta(rig, L)
    return th * jnp.ones(rig.n)


def test_zero_range_leaves_the_dynamics_without_friction():
    """friction_range = 0: sigma is in the stiffness only, so the replay equals the sigma = 0 one."""
    cmds = jnp.concatenate([jnp.tile(L0, (5, 1)), jnp.tile(L0 + jnp.array([-2e-3, 1e-3]), (40, 1))])
    a = np.asarray(_replay(make_rig(sigma=0.5), cmds))
    b = np.asarray(_replay(make_rig(sigma=0.0), cmds))
    np.testing.assert_array_equal(a, b)
    assert np.ptp(a) > 0.005  # it moved (0.011 rad)


def test_a_push_within_the_range_settles_where_the_stiffness_model_says():
    """A small command step whose motion stays within z_c settles at the linearised statics with
    the friction spring sigma (u1 + u2) added per joint (rig_joint_stiffness at fixed drives), not
    at the frictionless ones: the stiffness protocols' friction and the dynamics' are one model."""
    dL = jnp.array([-2e-6, 0.0])  # 2 um on cable 1: a joint moves ~1e-4 rad
    fric = make_rig(sigma=5.0, friction_range=5e-3)
    q0 = _rest(fric, L0)
    cmds = jnp.concatenate([jnp.tile(L0, (3, 1)), jnp.tile(L0 + dL, (300, 1))])  # 6 s to settle
    th = np.asarray(_replay(fric, cmds))
    moved = th[-1] - float(q0[0])
    assert abs(th[-1] - th[-20]) < 1e-3 * abs(moved)  # settled

    def linear(rig):
        K = tj.rig_joint_stiffness(rig, q0, lambda q: L0 + dL)
        dr = jax.jacfwd(lambda L: tj.rig_static_residual(rig, q0, L))(L0) @ dL
        return jnp.linalg.solve(K, dr)

    want = np.asarray(linear(fric))
    assert np.ptp(want) < 0.05 * abs(want.mean())  # near-equal links: theta reads their mean
    assert moved == pytest.approx(float(np.mean(want)), rel=0.02)
    free = float(np.mean(np.asarray(linear(make_rig(sigma=0.0)))))  # what friction_range = 0 settles at
    assert abs(free) > 1.3 * abs(moved)  # the friction spring is what holds it


def test_a_move_that_slips_ends_inside_the_coulomb_band_and_keeps_a_memory():
    """Out and back by 3 mm: each joint ends stuck with |static residual| <= sigma (u1 + u2) z_c
    (the Coulomb level of the stop operator), away from the frictionless rest it started at; with
    friction_range = 0 the same path returns to that rest."""
    z_c = 2e-3
    out = L0 + jnp.array([-3e-3, 3e-3])
    path = jnp.concatenate([jnp.tile(L0, (3, 1)), jnp.tile(out, (100, 1)), jnp.tile(L0, (200, 1))])
    q_rest = _rest(make_rig(), L0)

    def end_state(rig):
        return tj.rig_replay(rig, jnp.arange(path.shape[0]) * 0.02, path)

    fric = make_rig(friction_range=z_c)
    tr = end_state(fric)
    assert float(jnp.max(jnp.abs(tr.theta - q_rest[0]))) > 5 * z_c  # it slipped well beyond the range
    th_end = float(tr.theta[-1])
    q_end = th_end * jnp.ones(fric.n)  # the links end near-equal (checked through the residual below)
    coulomb = float(fric.sigma * jnp.sum(tj.cable_tensions(fric, q_end, L0))) * z_c
    res = np.abs(np.asarray(tj.rig_static_residual(fric, q_end, L0)))
    assert res.max() <= 1.05 * coulomb
    assert abs(th_end - float(q_rest[0])) > 1e-4  # stuck away from the frictionless rest
    free = end_state(make_rig(friction_range=0.0))
    assert float(free.theta[-1]) == pytest.approx(float(q_rest[0]), abs=1e-6)


def test_friction_torque_and_slip_are_the_stop_operator():
    rig = make_rig(sigma=0.5, friction_range=1e-3)
    q = jnp.array([0.0, 2e-4, -5e-3, 3e-3, 0.0, 1e-3])
    a = jnp.zeros(6)
    k_f = 0.5 * float(jnp.sum(tj.cable_tensions(rig, q, L0)))
    want = -k_f * np.clip(np.asarray(q), -1e-3, 1e-3)
    np.testing.assert_allclose(np.asarray(tj.friction_torque(rig, q, L0, a)), want, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(tj.friction_slip(rig, q, a)), [0.0, 0.0, -4e-3, 2e-3, 0.0, 0.0], atol=1e-15)


def test_friction_range_in_params_files_and_its_checks():
    rig = make_rig(friction_range=3e-4)
    d = rig_to_dict(rig)
    assert d["friction_range"] == 3e-4
    assert "friction_range" not in rig_to_dict(make_rig())  # written only when it acts
    assert float(rig_from_dict(rig.robot, d).friction_range) == 3e-4
    assert float(rig_from_dict(rig.robot, rig_to_dict(make_rig())).friction_range) == 0.0
    with pytest.raises(ValueError, match="rig.friction_range"):
        rig_from_dict(rig.robot, {**d, "friction_range": -1e-3})
    with pytest.raises(ValueError, match="friction_range"):
        rig_from_dict(rig.robot, {**d, "friction_range": "x"})
    with pytest.raises(ValueError, match="friction_range: expected a finite number >= 0"):
        make_rig(friction_range=-1e-3)
    with pytest.raises(ValueError, match="friction_range: expected a finite number >= 0"):
        make_rig(friction_range=float("nan"))
    assert make_rig(friction_range=np.float32(3e-4)).friction_range == pytest.approx(3e-4)  # a static Python float


def test_the_closed_loop_carries_the_anchor_as_a_replay_of_its_own_commands_does():
    """rig_closed_loop with friction: its theta equals rig_replay's on the commands it applied (the
    same substeps, the same stop operator carried across periods), and differs from the
    frictionless loop's; the diffrax core refuses such a rig, also under jit."""
    rig = dataclasses.replace(make_rig(sigma=2.0, friction_range=2e-3), substeps=4)
    ctrl = tj.paper_controller(0.05, gamma=1.0, K_d=0.1)
    cmd = tj.LengthCommand.paper()
    tr = tj.rig_closed_loop(rig, ctrl, cmd, 1.5)
    rp = tj.rig_replay(rig, tr.t, tr.command, substeps=4)
    assert np.all(np.isfinite(np.asarray(tr.theta)))
    # the loop applies command k over [t_k, t_k+1]; the replay starts at rest at the first command, as the loop does
    np.testing.assert_allclose(np.asarray(rp.theta), np.asarray(tr.theta), atol=1e-12)
    free = tj.rig_closed_loop(dataclasses.replace(rig, friction_range=0.0), ctrl, cmd, 1.5)
    assert np.max(np.abs(np.asarray(free.theta) - np.asarray(tr.theta))) > 1e-4
    with pytest.raises(ValueError, match="friction_range = 0.002"):
        jax.jit(lambda c: tj.rig_closed_loop(rig, c, cmd, 0.5, solver=tj.rig_solver_options()))(ctrl)


def test_simulate_refuses_the_diffrax_core_for_a_rig_with_friction(tmp_path, capsys):
    import json
    from pathlib import Path

    from tendon_jax.cli import main

    doc = json.loads((Path(__file__).parent / "data" / "stiff_cable_rig.json").read_text())
    doc["rig"]["friction_range"] = 3e-4
    p = tmp_path / "fric.json"
    p.write_text(json.dumps(doc))
    out = tmp_path / "r.csv"
    assert main(["simulate", "--theta-ref", "5", "--duration", "1", "--params", str(p), "--solver", "diffrax",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "rig.friction_range = 0.0003" in err and "--solver fast" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
