"""The fixed-step ROS2 integrator of tendon_jax._fast: same physics as the core, measured accuracy."""

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax import _fast as F

DEG = np.pi / 180


@pytest.fixture(scope="module")
def robot():
    return tj.Robot.paper()


def _random_state(n, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.normal(size=n) * 0.4), jnp.asarray(rng.normal(size=n) * 2e-3)


def test_mass_matrix_and_vector_field_match_core():
    n = 4
    robot = tj.Robot.paper(n, potential="nonlinear", k_spring=3.0)
    q, p = _random_state(n)
    u = jnp.array([1.3, 0.4])
    f = jnp.array([0.2, -0.5])
    np.testing.assert_allclose(jax.jit(F.mass_matrix_fast)(robot, q), tj.mass_matrix(robot, q), rtol=1e-12, atol=1e-18)
    got = jax.jit(F.vector_field_fast)(robot, q, p, u, f)
    want = tj.vector_field(robot, q, p, u, f)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(w))))


_field_jit = jax.jit(F.closed_loop_field_fast)


@jax.jit
def _core_jit(robot, ctrl, q, p):
    out = tj.control_law(ctrl, q, tj.velocity(robot, q, p))
    return out, tj.vector_field(robot, q, p, out.u)


@pytest.mark.parametrize("theta_ref", [5.0, -30.0])  # -30 deg clips u1 (tau2 = 0): the clip is tested too
def test_closed_loop_field_is_core_law_on_core_dynamics(robot, theta_ref):
    ctrl = tj.Controller.for_robot(robot, theta_ref=theta_ref * DEG, gamma=2.0, K_d=0.5, tau2=0.3)
    q, p = _random_state(robot.n, 1)
    y = jnp.concatenate([q, p])
    dy, (u, sat) = _field_jit(robot, ctrl, y)
    out, (q_dot, p_dot) = _core_jit(robot, ctrl, q, p)
    np.testing.assert_allclose(u, out.u, rtol=1e-10)
    assert bool(sat) == bool(out.saturated)
    np.testing.assert_allclose(dy, jnp.concatenate([q_dot, p_dot]), rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(p_dot))))
    if theta_ref < 0:
        assert bool(sat) and float(jnp.min(u)) == 0.0


def test_unrolled_lu_solves(robot):
    rng = np.random.default_rng(3)
    a = rng.normal(size=(7, 7)) + 7 * np.eye(7)
    b = rng.normal(size=7)
    np.testing.assert_allclose(jax.jit(lambda a, b: F.lu_solve_nopivot(F.lu_nopivot(a), b))(jnp.asarray(a), jnp.asarray(b)),
                               np.linalg.solve(a, b), rtol=1e-12)


def test_block_step_equals_dense_ros2_step():
    robot = tj.Robot.paper(3)
    h = 1e-2
    # The block-eliminated stage solve is algebraically the dense (I - gamma h J) solve.
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    q, p = _random_state(robot.n, 2)
    y = jnp.concatenate([0.1 * q, p])
    geo = F.geometry(robot)

    def force(qq, vv):
        out = tj.control_law(ctrl, qq, vv)
        return F._drift_qv(robot, geo, qq, vv, None) + tj.input_matrix(robot, qq) @ out.u, None

    dense, _ = jax.jit(lambda z: F.ros2_step(lambda zz: F.closed_loop_field_fast(robot, ctrl, zz), z, h))(y)
    block, _ = jax.jit(lambda z: F.ros2_step_mechanical(lambda qq: F._mass(geo, qq), force, z, h))(y)
    np.testing.assert_allclose(block, dense, rtol=1e-7, atol=1e-9 * float(jnp.max(jnp.abs(dense))))


def test_ros2_order_two_and_l_stable_on_linear_problem():
    lam = jnp.array([-1.0, -1e6])
    f = lambda y: (lam * y, None)  # noqa: E731
    errs = []
    for h in (0.1, 0.05):
        y = jnp.ones(2)
        for _ in range(int(round(1.0 / h))):
            y, _ = F.ros2_step(f, y, h)
        errs.append(abs(float(y[0]) - np.exp(-1.0)))
        assert abs(float(y[1])) < 1e-6  # the stiff mode is damped, not amplified
    assert 3.5 < errs[0] / errs[1] < 4.5


@pytest.fixture(scope="module")
def accuracy_case(robot):
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    fast = F.fast_closed_loop(robot, ctrl, 2.0)
    ref = tj.simulate_closed_loop(robot, ctrl, fast.ts, options=tj.SolverOptions(solver=diffrax.Kvaerno3(), rtol=1e-9, atol=1e-11))
    return ctrl, fast, ref


def test_fast_matches_core_at_tight_tolerance(robot, accuracy_case):
    ctrl, fast, ref = accuracy_case
    assert bool(ref.ok)
    err = float(jnp.max(jnp.abs(fast.q - ref.q)))
    assert err < 1e-4, err  # documented: ~1e-5 .. 6e-5 rad for the default grid
    # u depends on q_dot, which has a ~1e-5 s inertial transient right after the step
    late = fast.ts > 0.05
    np.testing.assert_allclose(fast.u[late], ref.u[late], atol=2e-3 * float(jnp.max(ref.u)))
    # and it really moved: this is not two copies of the initial state
    assert float(fast.theta[-1]) > 0.5 * 5 * DEG


def test_float32_runs_close_to_float64(robot, accuracy_case):
    _, fast64, _ = accuracy_case
    r32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), robot)
    c32 = tj.Controller.for_robot(r32, theta_ref=jnp.float32(5 * DEG), gamma=jnp.float32(1.0), K_d=jnp.float32(1.0))
    c32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), c32)
    fast32 = F.fast_closed_loop(r32, c32, 2.0)
    assert fast32.q.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(fast32.q - fast64.q))) < 1e-3


def test_sampled_data_with_noise_matches_core(robot):
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    key = jax.random.PRNGKey(7)
    # Within a period the held tensions drive the open-loop plant, whose ~ -170 1/s mode
    # must be resolved: the sampled-data grid needs small steps (F.SAMPLED_OPTIONS).
    fast = F.fast_closed_loop(robot, ctrl, 0.2, rate=20.0, noise_std=0.1 * DEG, key=key, options=F.SAMPLED_OPTIONS)
    ref = tj.simulate_closed_loop(robot, ctrl, fast.ts, rate=20.0, noise_std=0.1 * DEG, key=key,
                                  options=tj.SolverOptions(solver=diffrax.Kvaerno5(), rtol=1e-8, atol=1e-10))
    # measured ~3e-4 rad (1 % of the ~1.5 deg moved): ROS2 is second order, see the module notes
    assert float(jnp.max(jnp.abs(fast.q - ref.q))) < 6e-4
    # the held tensions are the same law evaluations (same noise draws)
    # (samples within rounding of a sampling instant may be given to either period)
    phase = np.asarray(fast.ts) * 20.0
    inside = np.abs(phase - np.round(phase)) > 1e-6
    np.testing.assert_allclose(fast.u[inside], ref.u[inside], rtol=2e-2)  # 1 % from the state error


def test_bad_inputs(robot):
    ctrl = tj.Controller.for_robot(robot, theta_ref=0.1)
    with pytest.raises(ValueError, match="h0"):
        F.FastOptions(h0=-1.0)
    with pytest.raises(ValueError, match="growth"):
        F.FastOptions(growth=0.5)
    with pytest.raises(ValueError, match="noise_std"):
        F.fast_closed_loop(robot, ctrl, 1.0, noise_std=0.01)
    with pytest.raises(ValueError, match="duration"):
        F.fast_closed_loop(robot, ctrl, -1.0)
    steps = F.graded_steps(1.0)
    assert abs(steps.sum() - 1.0) < 1e-12 and steps[0] == F.FastOptions().h0 and steps.max() <= F.FastOptions().h_max


def test_frozen_jacobian_step_tangent_is_the_generic_w_method_sensitivity():
    # differentiate_jacobian=False writes the first stage's tangent through the Jacobian blocks the
    # step has already computed; it must be the derivative of the generic block step with W
    # frozen (ros2_step_mechanical, which differentiates everything but W), in the state and in a gain.
    robot = tj.Robot.paper(3)
    geo = F.geometry(robot)
    q, p = _random_state(robot.n, 4)
    y = jnp.concatenate([0.1 * q, p])
    h = 2e-3

    def fast(z, gamma):
        ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=gamma, K_d=1.0)
        law = lambda qq, vv: (tj.control_law(ctrl, qq, vv).u, None)  # noqa: E731
        return F.ros2_step_fast(robot, geo, law, None, z, h, differentiate_jacobian=False)[0]

    def generic(z, gamma):
        ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=gamma, K_d=1.0)

        def force(qq, vv):
            return F._drift_qv(robot, geo, qq, vv, None) + tj.input_matrix(robot, qq) @ tj.control_law(ctrl, qq, vv).u, None

        return F.ros2_step_mechanical(lambda qq: F._mass(geo, qq), force, z, h, differentiate_jacobian=False)[0]

    rng = np.random.default_rng(5)
    dy = jnp.asarray(rng.normal(size=y.shape)) * jnp.concatenate([jnp.full(3, 0.1), jnp.full(3, 1e-3)])
    jvp_fast = jax.jit(lambda z, g, dz, dgg: jax.jvp(fast, (z, g), (dz, dgg)))
    jvp_generic = jax.jit(lambda z, g, dz, dgg: jax.jvp(generic, (z, g), (dz, dgg)))
    for dg in (0.0, 1.0):
        a, b = jvp_fast(y, 1.0, dy, dg), jvp_generic(y, 1.0, dy, dg)
        np.testing.assert_allclose(a[0], b[0], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-7, atol=1e-10 * float(jnp.max(jnp.abs(b[1]))))
    # and it differs from the exact derivative of the step (W differentiated too): not the same code path
    exact = jax.jit(lambda z: jax.jvp(lambda zz: F.ros2_step_fast(
        robot, geo, lambda qq, vv: (tj.control_law(tj.Controller.for_robot(robot, theta_ref=5 * DEG), qq, vv).u, None),
        None, zz, h)[0], (z,), (dy,))[1])(y)
    assert float(jnp.max(jnp.abs(exact - a[1]))) > 0


def test_trajectory_gradient_against_converged_reference(robot):
    # The gradient of a trajectory loss in (gamma, K_d), issue 13: within 1e-4 of central differences of
    # the adaptive core at rtol 1e-10, for the exact derivative of the scheme and for the W-method
    # sensitivities (differentiate_jacobian=False), on a grid fine enough for that (h_max = 5 ms).
    duration = 1.0
    ctrl0 = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    grid = F.FastOptions(h_max=5e-3)
    ts = jnp.asarray(F.step_times(duration, 0.0, grid))

    def loss(x, options):
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=x[0], K_d=x[1])
        recs, _ = F.integrate(robot, c, jnp.zeros(12), duration, options=options, record=lambda y, u, s: jnp.mean(y[:6]))
        return jnp.mean((recs - ctrl0.theta_ref) ** 2)

    def ref_loss(x):
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=x[0], K_d=x[1])
        run = tj.simulate_closed_loop(robot, c, ts, options=tj.SolverOptions(rtol=1e-10, atol=1e-12, max_steps=200_000))
        return jnp.mean((jnp.mean(run.q, axis=-1) - ctrl0.theta_ref) ** 2)

    x = jnp.array([1.0, 1.0])
    eps = 1e-4
    ref = jax.jit(ref_loss)
    fd = np.array([(ref(x + eps * e) - ref(x - eps * e)) / (2 * eps) for e in jnp.eye(2)])
    exact = np.asarray(jax.jit(jax.jacfwd(lambda x: loss(x, grid)))(x))
    frozen = np.asarray(jax.jit(jax.jacfwd(lambda x: loss(x, dataclasses.replace(grid, differentiate_jacobian=False))))(x))
    np.testing.assert_allclose(exact, fd, rtol=1e-4)
    np.testing.assert_allclose(frozen, fd, rtol=1e-4)
    assert np.all(np.abs(fd) > 1e-6)  # a real gradient, not two zeros
