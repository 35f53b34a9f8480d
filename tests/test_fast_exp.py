"""The analytic Jacobian and the exponential Rosenbrock-Euler scheme of tendon_jax._fast."""

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import tendon_jax as tj
from tendon_jax import _fast as F
from tendon_jax._control import control_law
from tendon_jax._robot import input_matrix

DEG = np.pi / 180


@pytest.fixture(scope="module")
def robot():
    return tj.Robot.paper()


@pytest.mark.parametrize("potential", ["quadratic", "nonlinear"])
def test_analytic_jacobian_equals_autodiff(potential):
    n = 5
    robot = tj.Robot.paper(n, potential=potential, k_spring=3.0)
    ctrl = tj.Controller.for_robot(robot, theta_ref=0.2, gamma=2.0, K_d=0.7, tau2=0.4)
    geo = F.geometry(robot)
    rng = np.random.default_rng(4)
    q, v = jnp.asarray(rng.normal(size=n) * 0.4), jnp.asarray(rng.normal(size=n))
    tf = jnp.array([0.3, -0.2])

    def law(qq, vv):
        return control_law(ctrl, qq, vv).u, None

    m, g, g_q, g_v, nn, _ = jax.jit(lambda q, v: F.force_jacobian(robot, geo, q, v, law, tf))(q, v)

    def ref(z):  # the solve-free map (q, v) -> (p_dot, M v) through the autodiff'ed core pieces
        qq, vv = z[:n], z[n:]
        pd = F._drift_qv(robot, geo, qq, vv, tf) + input_matrix(robot, qq) @ law(qq, vv)[0]
        return jnp.concatenate([pd, tj.mass_matrix(robot, qq) @ vv])

    z = jnp.concatenate([q, v])
    jac, val = jax.jacfwd(ref)(z), ref(z)
    for got, want in ((m, tj.mass_matrix(robot, q)), (g, val[:n]), (g_q, jac[:n, :n]), (g_v, jac[:n, n:]),
                      (nn, jac[n:, :n])):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(want))))


def test_analytic_ros2_step_equals_autodiff_step(robot):
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    geo = F.geometry(robot)
    rng = np.random.default_rng(5)
    y = jnp.asarray(np.concatenate([rng.normal(size=6) * 0.01, rng.normal(size=6) * 1e-5]))

    def force(qq, vv):
        out = control_law(ctrl, qq, vv)
        return F._drift_qv(robot, geo, qq, vv, None) + input_matrix(robot, qq) @ out.u, None

    for h in (1e-5, 1e-3, 0.05):
        old, _ = F.ros2_step_mechanical(lambda qq: F._mass(geo, qq), force, y, h)
        new, _ = F.ros2_step_fast(robot, geo, lambda qq, vv: (control_law(ctrl, qq, vv).u, None), None, y, h)
        np.testing.assert_allclose(new, old, rtol=1e-9, atol=1e-14)


def test_expm_fixed_against_scipy():
    rng = np.random.default_rng(6)
    for scale in (0.05, 3.0, 1e5):
        a = rng.normal(size=(9, 9))
        a = scale * (a - 3.0 * np.eye(9)) / np.linalg.norm(a, 1)  # stable, like h J
        got = np.asarray(jax.jit(F.expm_fixed)(jnp.asarray(a)))
        want = scipy.linalg.expm(a)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    # too few squarings for the norm: NaN, never a silently wrong exponential
    assert np.isnan(np.asarray(F.expm_fixed(jnp.asarray(-1e5 * np.eye(3)), 4))).all()  # e^-1e5 = 0: only the mask gives NaN


def test_exp_step_is_second_order_and_exact_in_the_linear_limit(robot):
    # Steps from rest under held tensions against the tight-tolerance core: at a tiny
    # amplitude the dynamics are linear and one 0.2 s step (23x the time constant of the
    # slowest oscillation, 46x that of the inertial modes' 1e6 1/s) is exact to rounding;
    # at a 3.5 deg bend the error falls 4x per halving of h (order 2; measured 3.9x, 4.0x).
    geo = F.geometry(robot)
    opts = tj.SolverOptions(solver=diffrax.Kvaerno5(), rtol=1e-11, atol=1e-16, max_steps=400_000)

    def errors(u, horizon, hs):
        # u as a held (2,) array, not a closure: both calls share one compiled reference solve
        ref = tj.simulate_open_loop(robot, u, jnp.array([0.0, horizon]), options=opts)
        step = jax.jit(lambda y, h: F.exp_step_fast(robot, geo, lambda q, v: (u, None), None, y, h)[0])
        out = []
        for m in hs:
            y = jnp.zeros(12)
            for _ in range(m):
                y = step(y, horizon / m)
            out.append(float(jnp.max(jnp.abs(y[:6] - ref.q[-1]))) / float(jnp.max(jnp.abs(ref.q[-1]))))
        return out

    (lin,) = errors(jnp.array([1e-6, 0.0]), 0.2, [1])
    assert lin < 1e-6, lin
    big = errors(jnp.array([3.0, 0.0]), 0.01, [2, 4, 8])
    assert big[0] < 0.01 and 3.5 < big[0] / big[1] < 4.5 and 3.5 < big[1] / big[2] < 4.5, big


@pytest.fixture(scope="module")
def exp_case(robot):
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    fast = F.fast_closed_loop(robot, ctrl, 2.0, options=F.EXP_OPTIONS)
    ref = tj.simulate_closed_loop(robot, ctrl, fast.ts, options=tj.SolverOptions(solver=diffrax.Kvaerno3(), rtol=1e-9, atol=1e-11))
    return ctrl, fast, ref


def test_exp_continuous_matches_core(exp_case):
    ctrl, fast, ref = exp_case
    assert fast.ts.size - 1 < 30  # a handful of steps over 2 s ...
    err = float(jnp.max(jnp.abs(fast.q - ref.q)))
    assert err < 5e-5, err  # ... at the ROS2 default's accuracy (documented ~2e-5 rad)
    assert float(fast.theta[-1]) > 0.5 * 5 * DEG


def test_exp_sampled_data_with_noise_matches_core(robot):
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    key = jax.random.PRNGKey(7)
    fast = F.fast_closed_loop(robot, ctrl, 1.0, rate=20.0, noise_std=0.1 * DEG, key=key)  # default: EXP_SAMPLED_OPTIONS
    assert fast.ts.size - 1 == 20  # one step per period
    ref = tj.simulate_closed_loop(robot, ctrl, fast.ts, rate=20.0, noise_std=0.1 * DEG, key=key,
                                  options=tj.SolverOptions(solver=diffrax.Kvaerno5(), rtol=1e-9, atol=1e-11))
    err = float(jnp.max(jnp.abs(fast.q - ref.q)))
    assert err < 4e-4, err  # documented: ~2.6e-4 rad worst over a 10 s, 5 deg step (2 steps/period: 4e-5)
    fine = F.fast_closed_loop(robot, ctrl, 1.0, rate=20.0, noise_std=0.1 * DEG, key=key, options=F.EXP_SAMPLED_FINE)
    assert float(jnp.max(jnp.abs(fine.q[::2] - ref.q))) < 0.3 * err


def test_exp_gradient_matches_finite_differences(robot):
    ctrl0 = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)

    def loss(x, options):
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=x[0], K_d=x[1])
        recs, _ = F.integrate(robot, c, jnp.zeros(12), 1.0, options=options, record=lambda y, u, s: jnp.mean(y[:6]))
        return jnp.mean((recs - ctrl0.theta_ref) ** 2)

    x = jnp.array([1.0, 1.0])
    fixed = dataclasses.replace(F.EXP_OPTIONS, max_squarings=40)  # reverse mode needs the fixed-length loop
    # two compiled programs, each returning the loss beside its derivative (the loss's own
    # program would be a third compilation): the fixed loop in reverse mode, the adaptive while
    # loop in forward mode; the finite differences take the adaptive loss's values from the second
    value_grad = jax.jit(jax.value_and_grad(lambda x: loss(x, fixed)))
    value_fwd = jax.jit(jax.jacfwd(lambda x: (lambda v: (v, v))(loss(x, F.EXP_OPTIONS)), has_aux=True))

    def f(x):
        return value_fwd(x)[1]

    v_fixed, grad = value_grad(x)
    fwd, v = value_fwd(x)
    np.testing.assert_allclose(v, v_fixed, rtol=1e-12)
    # eps = 1e-4: the squarings amplify rounding to ~1e-11 relative noise in the loss, which
    # smaller eps would turn into finite-difference error (measured: 2.5e-7 at 1e-4, 1e-5 at 1e-6)
    eps = 1e-4
    fd = np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in jnp.eye(2)])
    np.testing.assert_allclose(grad, fd, rtol=3e-6)
    np.testing.assert_allclose(fwd, grad, rtol=1e-9)


def test_exp_high_gain_needs_and_gets_more_squarings(robot):
    # K_d = 10 raises ||h J|| so that a step needs more than 20 squarings: the adaptive default squares as often as needed, a
    # fixed budget that is too small says so with NaN instead of a wrong answer.
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=10.0, K_d=10.0)
    run = F.fast_closed_loop(robot, ctrl, 2.0, options=F.EXP_OPTIONS)
    ref = F.fast_closed_loop(robot, ctrl, 2.0)  # ROS2
    assert np.isfinite(np.asarray(run.q)).all()
    assert abs(float(run.theta[-1]) - float(ref.theta[-1])) < 1e-4
    small = dataclasses.replace(F.EXP_OPTIONS, max_squarings=20)
    assert np.isnan(np.asarray(F.fast_closed_loop(robot, ctrl, 2.0, options=small).q[-1])).all()
