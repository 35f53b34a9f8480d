"""Simulation: convergence to q_star, an independent scipy reference, gradients, batching, dtypes."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.integrate import solve_ivp

import tendon_jax as tj
from tendon_jax._simulate import TRACE_COUNT
import reference_model as ref

TS = jnp.linspace(0.0, 12.0, 61)
DEG = np.pi / 180


@pytest.fixture(scope="module")
def robot():
    return tj.Robot.paper()


def stack(ctrls):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ctrls)


@pytest.fixture(scope="module")
def batch(robot):
    """Several (theta_star, gamma, K_d, tau2_star), simulated once with vmap (continuous law)."""
    cases = [(5, 1.0, 1.0, 0.0), (15, 0.5, 0.1, 2.0), (-8, 5.0, 0.5, 10.0), (10, 2.0, 0.1, 0.0)]
    ctrls = [tj.Controller.for_robot(robot, theta_ref=th * DEG, gamma=g, K_d=kd, tau2=t2) for th, g, kd, t2 in cases]
    run = jax.vmap(lambda c: tj.simulate_closed_loop(robot, c, TS))
    return cases, ctrls, run(stack(ctrls))


def test_closed_loop_converges_to_q_ref(batch):
    """P1 with the corrected sign: model = plant, no disturbance: q(t) -> q_star (homogeneous)."""
    cases, ctrls, trajs = batch
    for i, (th, *_rest) in enumerate(cases):
        q_end = np.asarray(trajs.q[i, -1])
        np.testing.assert_allclose(q_end, th * DEG, atol=0.002 * DEG)  # within 0.002 deg per link
        assert bool(trajs.ok[i])


def test_tensions_never_negative(batch, robot):
    _, _, trajs = batch
    assert float(jnp.min(trajs.u)) >= 0.0
    # A run that asks for negative tension (theta_star < 0 with too little tau2) is clipped and flagged.
    c = tj.Controller.for_robot(robot, theta_ref=-8 * DEG, gamma=1.0, tau2=0.0)
    tr = tj.simulate_closed_loop(robot, c, TS)
    assert float(jnp.min(tr.u)) >= 0.0
    assert int(tr.n_saturated) > 0 and bool(jnp.any(tr.saturated))


def test_vmap_equals_python_loop(batch, robot):
    _, ctrls, trajs = batch
    for i in (0, 2):
        single = tj.simulate_closed_loop(robot, ctrls[i], TS)
        np.testing.assert_allclose(np.asarray(trajs.q[i]), np.asarray(single.q), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(trajs.u[i]), np.asarray(single.u), rtol=1e-9, atol=1e-12)


def test_no_retrace_when_only_values_change(robot):
    c1 = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0)
    tj.simulate_closed_loop(robot, c1, TS)
    before = dict(TRACE_COUNT)
    c2 = tj.Controller.for_robot(robot, theta_ref=7 * DEG, gamma=2.5, K_d=0.3, tau2=1.0)
    plant2 = tj.Robot.paper(link_mass=0.02, alpha1=7.0, damping=0.5)
    tj.simulate_closed_loop(plant2, c2, TS)
    # the tolerances are values too: another rtol / atol runs the same compiled solve
    tj.simulate_closed_loop(plant2, c2, TS, options=tj.SolverOptions(rtol=1e-7, atol=1e-10))
    assert TRACE_COUNT == before


def test_matches_scipy_on_independent_numpy_model():
    """diffrax (Hamiltonian form, JAX) vs scipy Radau (Lagrangian form, numpy), plant != model.

    n = 3 keeps the pure-Python reference fast; the code paths are the same for any n.
    """
    plant = tj.Robot.paper(3, link_mass=0.015, damping=0.2, disk_radius=0.04)
    model = tj.Robot.paper(3)
    ctrl = tj.Controller.for_robot(model, theta_ref=8 * DEG, gamma=0.5, K_d=0.5, tau2=1.0)
    ts = jnp.linspace(0.0, 0.4, 5)
    f = jnp.array([0.0, -0.2])
    opts = tj.SolverOptions(rtol=1e-10, atol=1e-12)
    traj = tj.simulate_closed_loop(plant, ctrl, ts, tip_force=f, options=opts)
    rp = ref.RefRobot(plant.lengths, plant.masses, plant.inertias, plant.damping, plant.alpha1,
                      plant.alpha2, plant.g0, plant.g1_coef)
    rc = ref.RefRobot(model.lengths, model.masses, model.inertias, model.damping, 8.6114, 0.001, 1.2143, -2.9015)

    def u_fn(t, q, qd):
        return np.clip(ref.control(rc, q, qd, 8 * DEG, 0.5, 0.5, 1.0), 0.0, np.inf)

    sol = solve_ivp(ref.rhs, (0.0, 0.4), np.zeros(6), method="Radau", t_eval=np.asarray(ts),
                    rtol=1e-9, atol=1e-12, args=(rp, u_fn, np.asarray(f)))
    assert sol.success
    assert float(jnp.max(jnp.abs(traj.q))) > 0.02  # it moved
    np.testing.assert_allclose(np.asarray(traj.q), sol.y[:3].T, atol=2e-7)
    np.testing.assert_allclose(np.asarray(traj.q_dot), sol.y[3:].T, atol=5e-6)


def test_default_solver_accurate_in_stiff_regime():
    """Point masses and light damping (the stiffest case): default tolerances vs a 1e-10 reference."""
    plant = tj.Robot.paper(disk_radius=0.0, damping=0.01)
    ctrl = tj.Controller.for_robot(plant, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    ts = jnp.linspace(0.0, 0.3, 4)
    fast = tj.simulate_closed_loop(plant, ctrl, ts)
    tight = tj.simulate_closed_loop(plant, ctrl, ts, options=tj.SolverOptions(rtol=1e-9, atol=1e-12))
    err = float(jnp.max(jnp.abs(fast.q - tight.q)))
    assert err < 1e-5, err
    assert int(fast.num_steps) < 5000  # an implicit method: not the ~1e6 steps of explicit RK


def test_check_grads_through_fixed_step_solve():
    """Reverse- and forward-mode derivatives of a trajectory loss vs finite differences."""
    robot = tj.Robot.paper(disk_radius=0.05)
    ts = jnp.linspace(0.0, 0.1, 3)

    def loss(params, adjoint):
        gamma, alpha1 = params
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=gamma, K_d=0.8, tau2=0.5)
        plant = eqx.tree_at(lambda r: r.alpha1, robot, alpha1)
        newton = optx.Newton(rtol=1e-10, atol=1e-12)
        opts = tj.SolverOptions(solver=diffrax.ImplicitEuler(root_finder=newton), fixed_step=5e-3, adjoint=adjoint)
        tr = tj.simulate_closed_loop(plant, c, ts, options=opts)
        return jnp.sum(tr.theta**2) * 1e3

    x = jnp.array([1.0, 8.6114])
    # One compiled program per derivative (jax.test_util.check_grads traces and compiles the
    # jvp, the vjp and its transposition check separately: ~4x the compile time), both against
    # central differences of the jitted loss, at check_grads' tolerances.
    # (the finite differences take the loss's values from the reverse-mode program, value_and_grad:
    # a third program for the loss alone would be one more compilation)
    value_grad = jax.jit(jax.value_and_grad(lambda p: loss(p, diffrax.RecursiveCheckpointAdjoint())))

    def f(p):
        return value_grad(p)[0]

    rev = value_grad(x)[1]
    fwd = jax.jit(jax.jacfwd(lambda p: loss(p, diffrax.ForwardMode())))(x)
    eps = 1e-4
    fd = np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in jnp.eye(2)])
    assert np.all(np.abs(fd) > 1e-3)  # both parameters move the loss
    np.testing.assert_allclose(rev, fd, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(fwd, fd, atol=1e-4, rtol=1e-4)


def test_gradient_from_rest_at_zero_forward_equals_reverse(robot):
    """From rest at q = 0 with the default adaptive solver: finite, and jvp = grad.

    (diffrax's automatic first step has NaN tangents at a rest state; SolverOptions
    therefore defaults to a fixed first step. This test failed before that fix.)
    """
    ts = jnp.linspace(0.0, 0.5, 6)

    def loss(gamma, adjoint):
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=gamma, tau2=1.0)
        return jnp.sum(tj.simulate_closed_loop(robot, c, ts, options=tj.SolverOptions(adjoint=adjoint)).theta)

    g = jax.jit(jax.grad(lambda x: loss(x, diffrax.RecursiveCheckpointAdjoint())))(jnp.array(1.0))
    _, t = jax.jit(lambda x: jax.jvp(lambda y: loss(y, diffrax.ForwardMode()), (x,), (jnp.array(1.0),)))(jnp.array(1.0))
    assert np.isfinite(float(g)) and abs(float(g)) > 1e-4
    np.testing.assert_allclose(float(g), float(t), rtol=1e-6)


def test_float32_runs(robot):
    """The model, the law and a closed-loop simulation run in float32.

    The adaptive implicit default does not finish in float32 on this stiff model (see
    SolverOptions.for_float32); the float32 settings stay close to the float64 solution.
    """
    cast = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32) if eqx.is_array(x) else x, t)
    r32 = cast(robot)
    c64 = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, tau2=1.0)
    c32 = cast(c64)
    q = jnp.array([0.05, 0.1, 0.08, 0.09, 0.07, 0.1])
    p = jnp.full(6, 1e-4)
    for a, b in zip(tj.vector_field(robot, q, p, jnp.array([3.0, 1.0])),
                    tj.vector_field(r32, q.astype(jnp.float32), p.astype(jnp.float32), jnp.array([3.0, 1.0], jnp.float32))):
        assert b.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-3, atol=1e-6)
    ts = jnp.linspace(0.0, 1.0, 11, dtype=jnp.float32)
    tr = tj.simulate_closed_loop(r32, c32, ts, options=tj.SolverOptions.for_float32())
    ref = tj.simulate_closed_loop(robot, c64, ts.astype(jnp.float64))
    assert tr.q.dtype == jnp.float32 and tr.u.dtype == jnp.float32 and bool(tr.ok)
    assert float(jnp.max(jnp.abs(tr.q - ref.q))) < 1e-4
    assert float(jnp.min(tr.u)) >= 0.0


class TestSampledData:
    def test_converges_and_holds_u_nonnegative(self, robot):
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
        ts = jnp.linspace(0.0, 6.0, 601)
        tr = tj.simulate_closed_loop(robot, c, ts, rate=20.0)
        assert abs(float(tr.theta[-1]) / DEG - 5.0) < 0.01
        assert float(jnp.min(tr.u)) >= 0.0
        # the command is held: piecewise constant over each 50 ms period
        u = np.asarray(tr.u[:, 0])
        assert np.all(u[5:10] == u[5]) and u[10] != u[5]

    def test_fast_sampling_approaches_continuous(self, robot):
        """With K_d n^2 below the plant's own damping, a faster loop tracks the continuous law better."""
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=0.02)
        # the first second (the largest gaps are in the first 0.3 s; over 2 s: the same 0.45 and
        # 2.93 deg): the save grid of test_float32_runs' reference and of the 200 Hz run below, so
        # the continuous and the 200 Hz programs are compiled once for the file
        ts = jnp.linspace(0.0, 1.0, 11)
        cont = tj.simulate_closed_loop(robot, c, ts)
        s200 = tj.simulate_closed_loop(robot, c, ts, rate=200.0)
        s20 = tj.simulate_closed_loop(robot, c, ts, rate=20.0)
        e200 = float(jnp.max(jnp.abs(cont.theta - s200.theta)))
        e20 = float(jnp.max(jnp.abs(cont.theta - s20.theta)))
        assert e200 < 0.3 * e20, (e200 / DEG, e20 / DEG)  # ZOH error shrinks with the period

    def test_sampled_damping_injection_instability(self, robot):
        """A finding, kept as a test: sampled velocity feedback with K_d n^2 >> D is unstable at
        200 Hz (the plant's ~6 ms position mode carries the velocity into the next sample),
        and harmless at 20 Hz, where the velocity has died out by the next sample."""
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
        ts = jnp.linspace(0.0, 2.0, 21)
        # 0.5 s at 200 Hz (100 periods) already swings 9-18 deg past theta* at t = 0.2-0.5 s (from
        # rest at 0: 14 deg past it at 0.1 s); each unstable second costs ~4e4 adaptive steps, ~11 s
        # on 2 cores (2 s took ~60 s, 1 s ~25 s with its compile)
        s200 = tj.simulate_closed_loop(robot, c, ts[:6], rate=200.0)
        s20 = tj.simulate_closed_loop(robot, c, ts, rate=20.0)
        assert abs(float(s20.theta[-1]) / DEG - 5.0) < 0.1
        # more than the initial 5 deg error from theta*: an overshoot that no stable approach from rest makes
        assert float(jnp.max(jnp.abs(s200.theta[-4:] / DEG - 5.0))) > 5.0  # t = 0.2 .. 0.5 s
        assert int(s200.n_saturated) > 0

    def test_noise_delay_and_step_carry(self, robot):
        c = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
        ts = jnp.linspace(0.0, 4.0, 41)
        key = jax.random.PRNGKey(0)
        noisy = tj.simulate_closed_loop(robot, c, ts, rate=20.0, noise_std=0.02 * DEG, key=key, delay=True)
        again = tj.simulate_closed_loop(robot, c, ts, rate=20.0, noise_std=0.02 * DEG, key=key, delay=True)
        np.testing.assert_array_equal(np.asarray(noisy.q), np.asarray(again.q))  # reproducible
        assert abs(float(noisy.theta[-1]) / DEG - 5.0) < 0.2
        assert float(jnp.min(noisy.u)) >= 0.0
        # the step size carried across periods (the default) against a restart every period: same
        # trajectory, fewer steps (the same noisy, delayed loop: one program less to compile)
        restart = tj.simulate_closed_loop(robot, c, ts, rate=20.0, noise_std=0.02 * DEG, key=key, delay=True,
                                          options=tj.SolverOptions(carry_step_size=False))
        np.testing.assert_allclose(np.asarray(noisy.theta), np.asarray(restart.theta), atol=1e-6)
        assert int(noisy.num_steps) < int(restart.num_steps)

    def test_noise_needs_key(self, robot):
        c = tj.Controller.for_robot(robot, theta_ref=0.1)
        with pytest.raises(ValueError, match="key"):
            tj.simulate_closed_loop(robot, c, TS, rate=20.0, noise_std=0.01)


def test_plant_model_mismatch_moves_the_equilibrium():
    """The robot is never the model: a 10 % alpha1 error leaves a steady-state error."""
    model = tj.Robot.paper()
    plant = tj.Robot.paper(alpha1=0.9 * 8.6114)
    c = tj.Controller.for_robot(model, theta_ref=5 * DEG, gamma=1.0)
    tr = tj.simulate_closed_loop(plant, c, TS)
    assert abs(float(tr.theta[-1]) - 5 * DEG) > 0.05 * DEG


def test_open_loop_recorded_tensions(robot):
    times = jnp.array([0.0, 1.0, 2.0])
    f = tj.interpolate_tensions(times, jnp.array([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0]]))
    np.testing.assert_allclose(np.asarray(f(0.5)), [1.5, 0.0])
    tr = tj.simulate_open_loop(robot, f, jnp.linspace(0.0, 2.0, 5))
    assert float(tr.theta[-1]) > 0
    with pytest.raises(ValueError, match="tensions"):
        tj.interpolate_tensions(times, jnp.zeros((3, 3)))


def test_bad_inputs(robot):
    c = tj.Controller.for_robot(robot, theta_ref=0.1)
    with pytest.raises(ValueError, match="ts"):
        tj.simulate_closed_loop(robot, c, jnp.array([1.0, 0.5]))
    with pytest.raises(ValueError, match="rate"):
        tj.simulate_closed_loop(robot, c, TS, rate=-1.0)
    with pytest.raises(ValueError, match="controller.n"):
        tj.simulate_closed_loop(tj.Robot.paper(4), c, TS)
