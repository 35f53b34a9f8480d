"""Kinematics, mass matrix, potential and input matrix against closed forms and the numpy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from reference_model import RefRobot, mass_matrix as ref_mass_matrix, tip as ref_tip
from reference_model import tip_jacobian as ref_tip_jacobian, input_matrix as ref_input_matrix


def ref_of(robot):
    return RefRobot(robot.lengths, robot.masses, robot.inertias, robot.damping, robot.alpha1,
                    robot.alpha2, robot.g0, robot.g1_coef, robot.input_model)


@pytest.fixture(scope="module")
def robot():
    return tj.Robot.paper()


def test_paper_geometry(robot):
    assert robot.n == 6
    np.testing.assert_allclose(float(jnp.sum(robot.lengths)), 0.252, rtol=1e-12)
    ell = 0.252 / 11
    np.testing.assert_allclose(np.asarray(robot.lengths), [ell] + [2 * ell] * 5, rtol=1e-12)


def test_straight_and_homogeneous_bend(robot):
    tip = tj.tip_pose(robot, jnp.zeros(6))
    np.testing.assert_allclose(np.asarray(tip), [0.252, 0.0, 0.0], atol=1e-14)
    theta = 0.1
    q = jnp.full(6, theta)
    tip = np.asarray(tj.tip_pose(robot, q))
    expected = sum(float(l) * np.array([np.cos((k + 1) * theta), np.sin((k + 1) * theta)])
                   for k, l in enumerate(robot.lengths))
    np.testing.assert_allclose(tip[:2], expected, rtol=1e-13)
    assert tip[1] > 0, "positive theta must bend towards +y"
    np.testing.assert_allclose(tip[2], 6 * theta)


def test_kinematics_match_reference(robot):
    rng = np.random.default_rng(0)
    ref = ref_of(robot)
    for _ in range(3):
        q = rng.uniform(-0.4, 0.4, 6)
        np.testing.assert_allclose(np.asarray(tj.tip_pose(robot, q))[:2], ref_tip(ref, q), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(tj.tip_jacobian(robot, q)), ref_tip_jacobian(ref, q), atol=1e-13)
        np.testing.assert_allclose(np.asarray(tj.mass_matrix(robot, q)), ref_mass_matrix(ref, q), rtol=1e-11, atol=1e-16)
        np.testing.assert_allclose(np.asarray(tj.input_matrix(robot, q)), ref_input_matrix(ref, q), rtol=1e-13)


def test_mass_matrix_spd_and_conditioning(robot):
    m = np.asarray(tj.mass_matrix(robot, jnp.zeros(6)))
    np.testing.assert_allclose(m, m.T, atol=0)
    ev = np.linalg.eigvalsh(m)
    assert ev.min() > 0
    # Point masses alone: eigenvalues ~3e-8 .. ~3e-3 kg m^2 (nearly singular); the disks' inertia lifts the bottom.
    point = tj.Robot.paper(disk_radius=0.0)
    ev0 = np.linalg.eigvalsh(np.asarray(tj.mass_matrix(point, jnp.zeros(6))))
    assert 1e-8 < ev0.min() < 1e-7 and 1e-3 < ev0.max() < 1e-2
    assert ev.min() > 10 * ev0.min()


def test_closed_form_mass_matrix_and_velocity_force_equal_their_definitions():
    """M(q) and the velocity term of p_dot are computed in closed form; against their
    definitions, M = sum m_i J_i^T J_i + I_i a_i a_i^T and grad_q of 1/2 p^T M^-1 p at fixed p
    = -1/2 v^T (dM/dq) v: by autodiff of the kinematics (the paper's robot) and by the numpy
    reference's analytic dM/dq (three robots, one link included)."""
    from tendon_jax._dynamics import kinetic_gradient_q

    from reference_model import mass_matrix_dq as ref_mass_matrix_dq

    rng = np.random.default_rng(3)
    paper = tj.Robot.paper()
    a = jnp.tril(jnp.ones((6, 6)))

    def m_def(q):
        jac = tj.mass_jacobians(paper, q)
        return jnp.einsum("i,iak,ial->kl", paper.masses, jac, jac) + jnp.einsum("i,ik,il->kl", paper.inertias, a, a)

    def force_def(q, v):
        return -jax.grad(lambda qq: 0.5 * v @ m_def(qq) @ v)(q)

    m_def_j, force_def_j = jax.jit(m_def), jax.jit(force_def)
    force = jax.jit(kinetic_gradient_q)
    for robot in (paper, tj.Robot.paper(3, link_mass=0.02, disk_radius=0.0), tj.Robot.paper(1)):
        ref = ref_of(robot)
        for _ in range(3):
            q = rng.uniform(-1.0, 1.0, robot.n)
            v = rng.normal(size=robot.n)
            m = ref_mass_matrix(ref, q)
            scale = np.max(np.abs(m)) * (v @ v)  # one link: M is constant, the force 0
            want = np.array([-0.5 * v @ ref_mass_matrix_dq(ref, q, ell) @ v for ell in range(robot.n)])
            got = np.asarray(force(robot, jnp.asarray(q), jnp.asarray(v)))
            np.testing.assert_allclose(np.asarray(tj.mass_matrix(robot, q)), m, rtol=1e-12, atol=1e-14 * np.max(m))
            np.testing.assert_allclose(got, want, atol=1e-12 * scale)
            if robot is paper:
                np.testing.assert_allclose(np.asarray(tj.mass_matrix(robot, q)), np.asarray(m_def_j(jnp.asarray(q))),
                                           rtol=1e-12, atol=1e-14 * np.max(m))
                np.testing.assert_allclose(got, np.asarray(force_def_j(jnp.asarray(q), jnp.asarray(v))), atol=1e-12 * scale)


def test_kinetic_energy_is_half_mv2(robot):
    """T = sum 1/2 m |c_dot|^2 + 1/2 I phi_dot^2 computed from the positions directly."""
    q = jnp.array([0.1, -0.2, 0.3, 0.05, -0.1, 0.2])
    q_dot = jnp.array([0.5, -1.0, 0.3, 2.0, -0.4, 0.1])
    _, c_dot = jax.jvp(lambda qq: tj.mass_positions(robot, qq), (q,), (q_dot,))
    phi_dot = jnp.cumsum(q_dot)
    t_direct = 0.5 * jnp.sum(robot.masses * jnp.sum(c_dot**2, -1)) + 0.5 * jnp.sum(robot.inertias * phi_dot**2)
    p = tj.momentum(robot, q, q_dot)
    np.testing.assert_allclose(float(tj.kinetic_energy(robot, q, p)), float(t_direct), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(tj.velocity(robot, q, p)), np.asarray(q_dot), rtol=1e-9)


def test_potential_closed_form(robot):
    q = jnp.array([0.1, 0.2, -0.1, 0.05, 0.0, 0.3])
    qs = float(jnp.sum(q))
    u = 8.6114 * (1 - np.cos(qs)) + 0.5 * 0.001 * float(jnp.sum(q**2))
    np.testing.assert_allclose(float(tj.potential_energy(robot, q)), u, rtol=1e-13)
    g = 8.6114 * np.sin(qs) + 0.001 * np.asarray(q)
    np.testing.assert_allclose(np.asarray(tj.potential_gradient(robot, q)), g, rtol=1e-12)


def test_nonlinear_elastic_potential_matches_paper_formula():
    """U_E of eq. (UE:real) with k' = alpha2/2 - k (ell^2 + r^2), for an arbitrary r."""
    k = 50.0
    robot = tj.Robot.paper(potential="nonlinear", k_spring=k)
    q = jnp.array([0.2, -0.3, 0.25, 0.1, -0.05, 0.26])
    ell = 0.5 * np.asarray(robot.lengths)
    for r in (0.0, 0.01, 0.02):
        kp = 0.001 / 2 - k * (ell**2 + r**2)
        qq = np.asarray(q)
        ue = np.sum(k * (qq**2 * (ell**2 * np.cos(qq / 2) ** 2 + r**2) - ell**2) + kp * qq**2)
        ue0 = np.sum(k * (-(ell**2)))  # U_0: the value at q = 0
        np.testing.assert_allclose(float(tj.elastic_potential(robot, q)), ue - ue0, rtol=1e-11)
    # Same Hessian as the quadratic model at q = 0.
    h = jax.hessian(lambda qq: tj.elastic_potential(robot, qq))(jnp.zeros(6))
    np.testing.assert_allclose(np.asarray(h), 0.001 * np.eye(6), atol=1e-15)


def test_input_matrix_structure(robot):
    g = np.asarray(tj.input_matrix(robot, jnp.zeros(6)))
    np.testing.assert_allclose(g[:, 0], -g[:, 1])  # Assumption 1(b)
    q = jnp.array([0.1, 0.2, 0.3, -0.1, 0.05, 0.0])
    g = np.asarray(tj.input_matrix(robot, q))
    np.testing.assert_allclose(g[:, 0], 1.2143 - 2.9015 * np.sin(np.asarray(q)))
    np.testing.assert_allclose(g[:, 1], -1.2143 - 2.9015 * np.sin(np.asarray(q)))
    # H1 of Prop. 1: dG_{n,j}/dq_n < 0 and dG_{n,j}/dq_k = 0 for k != n.
    dg = np.asarray(jax.jacfwd(lambda qq: tj.input_matrix(robot, qq))(jnp.zeros(6)))  # (n, 2, n)
    assert np.all(dg[-1, :, -1] < 0)
    np.testing.assert_allclose(dg[-1, :, :-1], 0.0)
    gt = np.asarray(tj.input_matrix_tau(robot, q))
    np.testing.assert_allclose(gt[:, 1], 2 * (-2.9015) * np.sin(np.asarray(q)))
    u = jnp.array([3.0, 1.0])
    np.testing.assert_allclose(np.asarray(tj.tau_to_tensions(tj.tensions_to_tau(u))), [3.0, 1.0])
    np.testing.assert_allclose(gt @ np.asarray(tj.tensions_to_tau(u)), g @ np.asarray(u), rtol=1e-13)


def test_gradients_finite_at_zero(robot):
    z = jnp.zeros(6)
    g = jax.grad(lambda qq: tj.potential_energy(robot, qq) + tj.kinetic_energy(robot, qq, jnp.ones(6) * 1e-3))(z)
    assert np.all(np.isfinite(np.asarray(g)))
    gp = jax.grad(lambda r: tj.hamiltonian(r, z, jnp.ones(6) * 1e-3) + jnp.sum(tj.vector_field(r, z, z, jnp.ones(2))[1]))(robot)
    for leaf in jax.tree_util.tree_leaves(gp):
        assert np.all(np.isfinite(np.asarray(leaf)))
    nl = tj.Robot.paper(potential="nonlinear", k_spring=10.0)
    assert np.all(np.isfinite(np.asarray(jax.hessian(lambda qq: tj.potential_energy(nl, qq))(z))))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(link_mass=-1.0), "link_mass: must be > 0"),
        (dict(damping=float("nan")), "damping: must be finite"),
        (dict(potential="cubic"), "potential: must be one of"),
        (dict(input_model="other"), "input_model: must be one of"),
        (dict(n=0), "n: number of links"),
    ],
)
def test_bad_robot_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tj.Robot.paper(**kwargs)


def test_shape_mismatch_is_reported():
    r = tj.Robot.paper()
    with pytest.raises(ValueError, match="masses: expected shape"):
        tj.Robot(lengths=r.lengths, masses=r.masses[:3], inertias=r.inertias, damping=r.damping,
                 alpha1=1.0, alpha2=1.0, g0=1.0, g1_coef=-1.0)


def test_unrolled_running_sums_and_small_matvec_equal_cumsum_and_dot():
    """prefix_sums / suffix_sums (written out up to UNROLLED_SUMS_MAX terms, XLA's cumsum beyond)
    and small_matvec against jnp.cumsum and the dot, along every axis, values and derivatives."""
    from tendon_jax._robot import UNROLLED_SUMS_MAX, prefix_sums, small_matvec, suffix_sums

    rng = np.random.default_rng(3)
    for shape in ((6,), (6, 5), (3, UNROLLED_SUMS_MAX + 8)):
        x = jnp.asarray(rng.normal(size=shape))
        for axis in range(-x.ndim, x.ndim):
            np.testing.assert_allclose(prefix_sums(x, axis), jnp.cumsum(x, axis), rtol=1e-13, atol=1e-13)
            rev = jnp.flip(jnp.cumsum(jnp.flip(x, axis), axis), axis)
            np.testing.assert_allclose(suffix_sums(x, axis), rev, rtol=1e-13, atol=1e-13)
    x = jnp.asarray(rng.normal(size=6))
    w = jnp.asarray(rng.normal(size=6))
    g_unrolled = jax.grad(lambda z: w @ suffix_sums(prefix_sums(z)))(x)
    g_cumsum = jax.grad(lambda z: w @ jnp.flip(jnp.cumsum(jnp.flip(jnp.cumsum(z)))))(x)
    np.testing.assert_allclose(g_unrolled, g_cumsum, rtol=1e-13)
    m = jnp.asarray(rng.normal(size=(4, 6)))
    np.testing.assert_allclose(small_matvec(m, x), m @ x, rtol=1e-13, atol=1e-13)
