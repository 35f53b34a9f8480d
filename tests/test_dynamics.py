"""The port-Hamiltonian vector field: energy conservation, passivity, tip-force mapping."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj


def test_energy_conserved_without_damping_and_input():
    """D = 0, u = 0: H is a first integral; relative drift < 1e-8 over 10 s at tight tolerance."""
    # Heavier disks lower the fastest mode (fewer steps at 1e-12); conservation is structural.
    robot = tj.Robot.paper(damping=0.0, disk_radius=0.1)
    y0 = tj.initial_state(robot, jnp.array([0.1, -0.05, 0.08, 0.02, -0.03, 0.05]), 0.0)
    ts = jnp.linspace(0.0, 10.0, 11)
    opts = tj.SolverOptions(solver=diffrax.Dopri8(), rtol=1e-12, atol=1e-14, max_steps=400_000)
    traj = tj.simulate_open_loop(robot, jnp.zeros(2), ts, y0, options=opts)
    h = jax.vmap(lambda q, p: tj.hamiltonian(robot, q, p))(traj.q, traj.p)
    drift = np.max(np.abs(np.asarray(h) - float(h[0]))) / abs(float(h[0]))
    assert drift < 1e-8, drift
    # and the motion is not trivial
    assert float(jnp.max(jnp.abs(traj.q[-1] - traj.q[0]))) > 1e-3


def test_power_balance_and_passivity():
    """dH/dt = -v^T D v + y^T u + v^T J^T f <= y^T u (+ tip power), at random states."""
    rng = np.random.default_rng(4)
    for damping in (0.0, 0.3):
        robot = tj.Robot.paper(damping=damping)
        for _ in range(5):
            q = jnp.asarray(rng.uniform(-0.3, 0.3, 6))
            p = jnp.asarray(rng.uniform(-1e-3, 1e-3, 6))
            u = jnp.asarray(rng.uniform(0, 5, 2))
            f = jnp.asarray(rng.uniform(-1, 1, 2))
            v = tj.velocity(robot, q, p)
            y = tj.passive_output(robot, q, p)
            dh = float(tj.power(robot, q, p, u, tip_force=f))
            expected = float(-jnp.sum(robot.damping * v**2) + y @ u + v @ (tj.tip_jacobian(robot, q).T @ f))
            np.testing.assert_allclose(dh, expected, rtol=1e-9, atol=1e-12)
            yu = float(y @ u)
            assert float(tj.power(robot, q, p, u)) <= yu + 1e-9 * abs(yu)


def test_joint_torque_and_tip_force_enter_as_generalised_forces():
    robot = tj.Robot.paper()
    q = jnp.full(6, 0.05)
    z = jnp.zeros(6)
    f = jnp.array([0.0, 0.5])
    _, pd0 = tj.vector_field(robot, q, z, jnp.zeros(2))
    _, pd1 = tj.vector_field(robot, q, z, jnp.zeros(2), tip_force=f)
    np.testing.assert_allclose(np.asarray(pd1 - pd0), np.asarray(tj.tip_jacobian(robot, q).T @ f), rtol=1e-12)
    tau = jnp.arange(6.0)
    _, pd2 = tj.vector_field(robot, q, z, jnp.zeros(2), joint_torque=tau)
    np.testing.assert_allclose(np.asarray(pd2 - pd0), np.asarray(tau), rtol=1e-12)
    # virtual work: J^T f is the gradient of f . tip(q)
    g = jax.grad(lambda qq: f @ tj.tip_pose(robot, qq)[:2])(q)
    np.testing.assert_allclose(np.asarray(g), np.asarray(tj.tip_jacobian(robot, q).T @ f), rtol=1e-12)


def test_cable_one_bends_towards_positive_theta():
    """Asserted, not assumed: pulling cable 1 alone gives theta > 0 and the tip moves to +y."""
    robot = tj.Robot.paper()
    ts = jnp.linspace(0.0, 3.0, 4)
    up = tj.simulate_open_loop(robot, jnp.array([2.0, 0.0]), ts)
    down = tj.simulate_open_loop(robot, jnp.array([0.0, 2.0]), ts)
    assert float(up.theta[-1]) > 0.01 and float(up.tip[-1, 1]) > 0.001
    assert float(down.theta[-1]) < -0.01 and float(down.tip[-1, 1]) < -0.001
    # Prop. 1: equal tensions keep q = 0.
    same = tj.simulate_open_loop(robot, jnp.array([5.0, 5.0]), ts)
    np.testing.assert_allclose(np.asarray(same.q), 0.0, atol=1e-12)
