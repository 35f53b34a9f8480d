"""The PBC law: the corrected sign, the closed-loop energy and stiffness, u >= 0 bookkeeping."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from reference_model import RefRobot, control as ref_control


@pytest.fixture(scope="module")
def robot():
    return tj.Robot.paper()


def test_law_matches_independent_reference(robot):
    ref = RefRobot(robot.lengths, robot.masses, robot.inertias, robot.damping, robot.alpha1,
                   robot.alpha2, robot.g0, robot.g1_coef)
    rng = np.random.default_rng(1)
    for _ in range(5):
        th, gamma, kd, tau2 = rng.uniform(-0.2, 0.2), rng.uniform(0.01, 5), rng.uniform(0, 10), rng.uniform(0, 5)
        c = tj.Controller.for_robot(robot, theta_ref=th, gamma=gamma, K_d=kd, tau2=tau2)
        q, qd = rng.uniform(-0.3, 0.3, 6), rng.uniform(-1, 1, 6)
        out = tj.control_law(c, q, qd)
        np.testing.assert_allclose(np.asarray(out.u_raw), ref_control(ref, q, qd, th, gamma, kd, tau2), rtol=1e-12)


def test_equilibrium_is_exactly_q_ref(robot):
    """Prop. 2/3: at (q_star, 0) the law's tensions balance grad U on the plant: p_dot = 0."""
    for model in ("per_link", "lumped"):
        plant = tj.Robot.paper(input_model=model)
        for th, gamma, tau2 in [(np.deg2rad(5), 1.0, 0.0), (np.deg2rad(15), 0.1, 2.0), (np.deg2rad(-8), 5.0, 10.0)]:
            c = tj.Controller.for_robot(plant, theta_ref=th, gamma=gamma, tau2=tau2)
            q = c.q_ref
            out = tj.control_law(c, q, jnp.zeros(6))
            assert not bool(out.saturated)
            _, p_dot = tj.vector_field(plant, q, jnp.zeros(6), out.u)
            np.testing.assert_allclose(np.asarray(p_dot), 0.0, atol=1e-12)


def test_paper_sign_of_tau_es_is_wrong(robot):
    """With the paper's printed sign (grad U_d - grad U), q_star is not an equilibrium."""
    c = tj.Controller.for_robot(robot, theta_ref=np.deg2rad(5), gamma=1.0)
    q = c.q_ref
    shaped_paper = jnp.mean(tj.desired_potential_gradient(c, q) - tj.model_potential_gradient(c, q))
    g1 = c.g1_coef * jnp.sin(jnp.mean(q))
    tau1 = shaped_paper / (c.g0 + g1)
    u = tj.tau_to_tensions(jnp.stack([tau1, 0.0]))
    _, p_dot = tj.vector_field(tj.Robot.paper(input_model="lumped"), q, jnp.zeros(6), u)
    assert float(jnp.max(jnp.abs(p_dot))) > 1.0  # N m: far from balance


def test_intended_force_equals_G_u_on_the_model():
    plant = tj.Robot.paper(input_model="lumped")
    rng = np.random.default_rng(2)
    for _ in range(5):
        c = tj.Controller.for_robot(plant, theta_ref=0.1, gamma=rng.uniform(0.1, 3), K_d=rng.uniform(0, 2), tau2=rng.uniform(1, 5))
        q, qd = rng.uniform(-0.05, 0.25, 6), rng.uniform(-0.1, 0.1, 6)
        out = tj.control_law(c, q, qd)
        assert not bool(out.saturated)
        g_u = tj.input_matrix(plant, q) @ out.u
        np.testing.assert_allclose(np.asarray(g_u), np.asarray(tj.intended_force(c, q, qd)), rtol=1e-11, atol=1e-12)
        # and the closed loop is p_dot = -grad U_d - (D + K_d 1 1^T) q_dot (eq. (cl_dyn:ext)) with M^-1 p = qd
        p = tj.momentum(plant, q, qd)
        _, p_dot = tj.vector_field(plant, q, p, out.u)
        gq_kin = tj._dynamics.kinetic_gradient_q(plant, q, qd)
        expected = -gq_kin - tj.desired_potential_gradient(c, q) - plant.damping * qd - c.K_d * jnp.sum(qd)
        np.testing.assert_allclose(np.asarray(p_dot), np.asarray(expected), rtol=1e-9, atol=1e-10)


def test_tau_st_is_in_the_null_space():
    """tau_N(tau_st) = 0: tau2_star does not move the lumped closed loop (eq. (tntst=0))."""
    plant = tj.Robot.paper(input_model="lumped")
    q, qd = jnp.full(6, 0.07), jnp.full(6, 0.02)
    f = [tj.input_matrix(plant, q) @ tj.control_law(tj.Controller.for_robot(plant, theta_ref=0.08, tau2=t), q, qd).u
         for t in (0.0, 3.0, 10.0)]
    np.testing.assert_allclose(np.asarray(f[1]), np.asarray(f[0]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(f[2]), np.asarray(f[0]), rtol=1e-12)


def test_closed_loop_stiffness_is_hessian_of_U_d(robot):
    for gamma, th in [(0.5, 0.05), (3.0, -0.1)]:
        c = tj.Controller.for_robot(robot, theta_ref=th, gamma=gamma)
        h = jax.hessian(lambda q: tj.desired_potential(c, q))(c.q_ref)
        np.testing.assert_allclose(np.asarray(h), np.asarray(tj.closed_loop_stiffness(c)), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(tj.closed_loop_stiffness(c)), gamma * np.ones((6, 6)) + 0.001 * np.eye(6))
        np.testing.assert_allclose(float(tj.desired_potential(c, c.q_ref)), 0.0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(tj.desired_potential_gradient(c, c.q_ref)), 0.0, atol=1e-15)


def test_convexity_condition_erratum():
    """U_d is globally convex iff n gamma < alpha2; the paper's gamma < alpha2 is not enough."""
    robot = tj.Robot.paper(alpha2=1.0)
    gamma = 0.5  # gamma < alpha2 (paper's condition holds) but n gamma = 3 > alpha2
    c = tj.Controller.for_robot(robot, theta_ref=0.0, gamma=gamma)
    assert not bool(tj.is_globally_convex(c))
    q = jnp.full(6, np.pi / 6)  # q_sum - q_sum_star = pi: cos = -1
    ev = np.linalg.eigvalsh(np.asarray(jax.hessian(lambda qq: tj.desired_potential(c, qq))(q)))
    np.testing.assert_allclose(ev.min(), 1.0 - 6 * gamma, rtol=1e-10)
    assert ev.min() < 0
    ok = tj.Controller.for_robot(robot, theta_ref=0.0, gamma=0.16)
    assert bool(tj.is_globally_convex(ok))
    qs = np.random.default_rng(3).uniform(-2, 2, (20, 6))
    for q in qs:
        assert np.linalg.eigvalsh(np.asarray(jax.hessian(lambda qq: tj.desired_potential(ok, qq))(jnp.asarray(q)))).min() > 0


def test_feasibility_of_tau2(robot):
    pos = tj.Controller.for_robot(robot, theta_ref=np.deg2rad(5), tau2=0.0)
    assert float(tj.min_feasible_tau2(pos)) == 0.0 and bool(tj.is_feasible(pos))
    neg = tj.Controller.for_robot(robot, theta_ref=np.deg2rad(-5), tau2=0.0)
    need = float(tj.min_feasible_tau2(neg))
    assert need > 0 and not bool(tj.is_feasible(neg))
    u_edge = tj.equilibrium_tensions(tj.Controller.for_robot(robot, theta_ref=np.deg2rad(-5), tau2=need))
    np.testing.assert_allclose(float(u_edge[0]), 0.0, atol=1e-12)
    assert bool(tj.is_feasible(tj.Controller.for_robot(robot, theta_ref=np.deg2rad(-5), tau2=need * 1.01)))
    # The law clips instead of commanding a negative tension, and says so.
    out = tj.control_law(neg, neg.q_ref, jnp.zeros(6))
    assert float(out.u_raw[0]) < 0 and float(out.u[0]) == 0.0 and bool(out.saturated)


def test_u_max_clips_and_flags(robot):
    c = tj.Controller.for_robot(robot, theta_ref=np.deg2rad(10), u_max=2.0)
    out = tj.control_law(c, c.q_ref, jnp.zeros(6))
    assert float(out.u[0]) == 2.0 and bool(out.saturated)
    assert not bool(tj.is_feasible(c))


@pytest.mark.parametrize("field, value, match", [
    ("gamma", 0.0, "gamma: must be > 0"), ("gamma", -1.0, "gamma: must be > 0"),
    ("K_d", -0.1, "K_d: must be >= 0"), ("tau2", -1.0, "tau2: must be >= 0"),
    ("theta_ref", float("nan"), "theta_ref: must be finite"),
])
def test_bad_gains(robot, field, value, match):
    kw = dict(theta_ref=0.1, gamma=1.0, K_d=1.0, tau2=0.0)
    kw[field] = value
    with pytest.raises(ValueError, match=match):
        tj.Controller.for_robot(robot, **kw)


def test_law_is_jittable_vmappable_and_finite_gradients_at_zero(robot):
    c = tj.Controller.for_robot(robot, theta_ref=0.05, gamma=1.0, tau2=1.0)
    f = jax.jit(lambda cc, q, qd: tj.control_law(cc, q, qd).u)
    z = jnp.zeros(6)
    np.testing.assert_allclose(np.asarray(f(c, z, z)), np.asarray(tj.control_law(c, z, z).u))
    g = jax.grad(lambda cc: jnp.sum(tj.control_law(cc, z, z).u))(c)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))
    gammas = jnp.array([0.1, 1.0, 3.0])
    batched = jax.vmap(lambda gm: f(tj.Controller.for_robot(robot, theta_ref=0.05, gamma=gm, tau2=1.0), z, z))(gammas)
    loop = np.stack([np.asarray(f(tj.Controller.for_robot(robot, theta_ref=0.05, gamma=float(gm), tau2=1.0), z, z)) for gm in gammas])
    np.testing.assert_allclose(np.asarray(batched), loop, rtol=1e-13)
