"""The forward-mode Levenberg-Marquardt of the identification (tendon_jax._lm)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tendon_jax._lm import levenberg_marquardt


def rosenbrock(z, a=None):
    return jnp.stack([10.0 * (z[1] - z[0] ** 2), 1.0 - z[0]])


def _run(fn, z0, **kw):
    return jax.jit(lambda z: levenberg_marquardt(fn, z, None, **kw))(jnp.asarray(z0))


def test_converges_and_returns_the_jacobian_at_the_returned_point():
    z, r, J, acc = _run(rosenbrock, [-1.2, 1.0], max_steps=300)
    np.testing.assert_allclose(np.asarray(z), [1.0, 1.0], atol=1e-8)
    assert int(acc) > 5
    for steps in (0, 1, 2, 5, 300):
        z, r, J, _ = _run(rosenbrock, [-1.2, 1.0], max_steps=steps)
        np.testing.assert_allclose(np.asarray(r), np.asarray(rosenbrock(z)), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(np.asarray(J), np.asarray(jax.jacfwd(rosenbrock)(z)), rtol=1e-14, atol=1e-14)
    z0, _, _, acc0 = _run(rosenbrock, [-1.2, 1.0], max_steps=0)
    assert int(acc0) == 0 and np.allclose(np.asarray(z0), [-1.2, 1.0])


def test_free_mask_freezes_entries_and_a_nan_start_takes_no_step():
    z, _, _, _ = jax.jit(lambda z0: levenberg_marquardt(rosenbrock, z0, None, max_steps=100,
                                                         free=jnp.array([1.0, 0.0])))(jnp.array([0.5, 1.0]))
    assert float(z[1]) == 1.0 and abs(float(z[0]) - 1.0) < 1e-6  # z1 held at 1: z0 = 1 is the optimum
    bad = lambda z, a: jnp.stack([jnp.sqrt(z[0] - 5.0), z[1]])  # noqa: E731  (NaN at the start)
    z, r, _, acc = _run(bad, [0.0, 2.0], max_steps=50)
    assert int(acc) == 0 and np.allclose(np.asarray(z), [0.0, 2.0])


def test_a_direction_the_data_hardly_see_does_not_run_away():
    # z1's column is 1e-9 of z0's and the cost is not quadratic in it: an undamped
    # Gauss-Newton step along it is huge (the trajectory fit once jumped to 1e-183 of a
    # parameter and stalled there). Damped (floored diagonal) and clipped, it stays put.
    fn = lambda z, a: jnp.stack([10.0 * (z[0] - 1.0), 1e-9 * jnp.sin(3.0 * z[1]) + 1e-3])  # noqa: E731
    z, r, J, acc = _run(fn, [0.0, 0.2], max_steps=50)
    assert abs(float(z[0]) - 1.0) < 1e-8
    assert np.all(np.isfinite(np.asarray(z))) and abs(float(z[1]) - 0.2) < 2.0 + 1e-12


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_stops_before_the_step_budget_in_either_precision(dtype):
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("x64 off")
    z, r, J, acc = _run(rosenbrock, jnp.array([-1.2, 1.0], dtype), max_steps=10_000, tol=1e-14)
    assert int(acc) < 500  # the tolerance floor (a few ulps) or lam's growth ends it, not the budget
    np.testing.assert_allclose(np.asarray(z), [1.0, 1.0], atol=1e-3 if dtype == jnp.float32 else 1e-8)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_jacobian_at_trials_takes_the_very_same_steps(dtype):
    # one call site (residual and Jacobian at every trial) against two (the residual at trials, the
    # Jacobian after accepted ones): the same iterates, residuals, Jacobian and step count, through
    # rejected steps, the step budget, a frozen entry, a NaN start and an unseen direction
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("x64 off")
    from tendon_jax._lm import _loop

    bad = lambda z, a: jnp.stack([jnp.sqrt(z[0] - 5.0), z[1]])  # noqa: E731  (NaN residual at the start)
    kink = lambda z, a: jnp.stack([jnp.sqrt(jnp.abs(z[0])), z[1] - 1.0])  # noqa: E731  (finite, NaN Jacobian at 0)
    faint = lambda z, a: jnp.stack([10.0 * (z[0] - 1.0), 1e-9 * jnp.sin(3.0 * z[1]) + 1e-3])  # noqa: E731
    cases = [(rosenbrock, [-1.2, 1.0], {"max_steps": s}) for s in (0, 1, 2, 7, 300)]
    cases += [(rosenbrock, [0.5, 1.0], {"max_steps": 100, "free": jnp.array([1.0, 0.0], dtype)}),
              (bad, [0.0, 2.0], {"max_steps": 50}), (kink, [0.0, 3.0], {"max_steps": 40}),
              (faint, [0.0, 0.2], {"max_steps": 50})]
    defaults = {"lam0": 1e-2, "tol": 1e-12, "free": None, "max_step": 2.0}
    for fn, z0, kw in cases:
        kw = defaults | kw
        # z, r, J, accepted steps, trial steps taken, final lam
        a = jax.jit(lambda z: _loop(fn, z, None, jacobian_at_trials=False, **kw))(jnp.asarray(z0, dtype))
        b = jax.jit(lambda z: _loop(fn, z, None, jacobian_at_trials=True, **kw))(jnp.asarray(z0, dtype))
        for x, y in zip(a, b):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        if fn is bad:  # a NaN start takes no step at all, in either loop
            assert int(a[4]) == 0


# --- the host-side bounded LM of the rig's dynamics fit (tendon_jax._rig_identify._bounded_lm) ---


def _rj_rosenbrock(x):
    # Rosenbrock as residuals: r = (10 (x1 - x0^2), 1 - x0), J exact
    r = np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    J = np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])
    return r, J


def test_bounded_lm_follows_a_curved_valley_inside_the_box():
    from tendon_jax._rig_identify import _bounded_lm

    x, c, evals, _ = _bounded_lm(lambda x: _rj_rosenbrock(x)[0], lambda x, r: _rj_rosenbrock(x)[1],
                                 np.array([-1.2, 1.0]), np.array([-2.0, -2.0]), np.array([2.0, 2.0]), max_evals=200)
    np.testing.assert_allclose(x, [1.0, 1.0], atol=1e-4)
    assert c < 1e-8 and evals < 200


def test_bounded_lm_stops_on_an_active_bound_and_keeps_the_free_coordinate_optimal():
    # minimum of (x0 - 3)^2 + (x1 - 0.5)^2 outside the box x0 <= 1: x0 sits on its bound, x1 at 0.5
    from tendon_jax._rig_identify import _bounded_lm

    def res(x):
        return np.array([x[0] - 3.0, x[1] - 0.5])

    def jac(x, r):
        return np.eye(2)

    x0 = np.array([0.0, -1.0])
    x, c, evals, _ = _bounded_lm(res, jac, x0, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), max_evals=50)
    assert x[0] == 1.0 and x[1] == pytest.approx(0.5, abs=1e-6)
    assert c == pytest.approx(4.0, abs=1e-9) and evals < 50
    # never worse than the start, and a start outside the box is clipped into it
    x2, c2, _, _ = _bounded_lm(res, jac, np.array([5.0, 0.5]), np.array([-1.0, -1.0]), np.array([1.0, 1.0]), max_evals=5)
    assert x2[0] == 1.0 and c2 <= 4.0 + 1e-12
