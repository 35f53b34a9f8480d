"""Levenberg-Marquardt with a forward-mode Jacobian, traced once (one call site per function).

The identification's residuals run through fixed-grid solves or fixed-iteration Newton solves;
their reverse-mode transposes cost far more to compile than to run, so the Jacobian is taken
in forward mode (``jax.jacfwd``). XLA compiles every call site of a function separately, so the
loop below calls the residual function once (the trial step) and the value-and-Jacobian once
(after an accepted step): the program is about half the size of a loop that also evaluates
both before it starts, and a third of optimistix's Levenberg-Marquardt on the same residuals
(which linearises and transposes them).

``jacobian_at_trials=True`` goes one call site further: every trial point gets its residual
and its Jacobian from one forward-mode sweep, so the program holds the residual function once.
It takes the same steps wherever the forward sweep's primal output equals ``fn`` bitwise (XLA
may compile the two differently): tested on analytic residuals, and measured bitwise equal on
the rig's bundled data (seven starts). Where a Jacobian costs about what a residual does (the
rig's static fit, its forward sweeps batched over the parameters: 5.6 against 5.2 ms) it is the
better program: on the bundled data its XLA compilation 13.8 -> 11.1 s and its seven starts
9.1 -> 6.8 s (session 29, 2 cores); where a Jacobian costs several residuals, every rejected
trial pays for one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def levenberg_marquardt(fn, z0, args, max_steps: int = 300, lam0: float = 1e-2, tol: float = 1e-12, free=None,
                        max_step: float = 2.0, jacobian_at_trials: bool = False):
    """Levenberg-Marquardt on ``fn(z, args) -> residuals`` (traceable; jit it around the call).

    Each step solves (J^T J + lam D) dz = -J^T r (D: diag(J^T J), floored); an accepted step (lower cost)
    shrinks lam by 3, a rejected one grows it by 4. It stops after ``max_steps`` trial steps,
    when an accepted step lowers the cost by at most ``tol`` (relative), or when lam exceeds
    1e12. ``free`` (0/1 per entry, default all 1) freezes the entries marked 0. The damping's
    diagonal is floored at 1e-8 of its largest entry and every entry of a step is clipped to
    ``max_step`` (with a nearly singular J^T J, e.g. a parameter the data do not fix, the
    undamped step jumped to 1e-183 of it and stalled there). ``jacobian_at_trials``: the Jacobian
    evaluated with every trial's residual (one call site, see the module notes).
    Returns ``(z, residuals at z, J at z, accepted steps)``.
    """
    return _loop(fn, z0, args, max_steps, lam0, tol, free, max_step, jacobian_at_trials)[:4]


def _loop(fn, z0, args, max_steps, lam0, tol, free, max_step, jacobian_at_trials):
    # levenberg_marquardt's loop; it also returns the trial steps taken and the final lam (tests)
    z0 = jnp.asarray(z0)
    free = jnp.ones_like(z0) if free is None else jnp.asarray(free, z0.dtype)
    # in float32 an accepted step lowers the cost by at least one ulp, so a tolerance below a few
    # ulps could never stop the loop; and lam / 3 must not underflow to 0 (0 * 4 stays 0)
    eps = float(jnp.finfo(z0.dtype).eps)
    tol = max(float(tol), 10.0 * eps)
    lam_min = 1e-15 if z0.dtype == jnp.float64 else 1e-10

    def value_and_jac(z):
        # one trace gives both: the primal output of the forward-mode sweep is the residual
        J, r = jax.jacfwd(lambda zz: (fn(zz, args),) * 2, has_aux=True)(z)
        return r, J

    r_shape = jax.eval_shape(lambda z: fn(z, args), z0)
    r_init = jnp.zeros(r_shape.shape, r_shape.dtype)
    J_init = jnp.zeros(r_shape.shape + z0.shape, r_shape.dtype)

    def cond(c):
        # go on while there are steps to try, and in any case until J is at the final z
        z, r, J, fresh, lam, k, acc, done = c
        return ((k < max_steps) & ~done) | ~fresh

    def refresh(c):
        z, r, J, fresh, lam, k, acc, done = c
        r, J = value_and_jac(z)
        return (z, r, J, jnp.asarray(True), lam, k, acc, done | ~jnp.all(jnp.isfinite(r)))  # no step from a NaN

    def step(z, r, J, lam):
        # the damped Gauss-Newton step from z (clipped), the free entries only
        Jm = J * free[None, :]
        A = Jm.T @ Jm
        g = Jm.T @ r
        d = jnp.diag(A)
        # Marquardt's scaling, its diagonal floored at 1e-8 of the largest: a direction the data
        # hardly see (a column 1e-7 of the others) is damped, not left undamped
        d_floor = jnp.maximum(d, 1e-8 * jnp.max(d) + 1e-300)
        dz = -jnp.linalg.solve(A + lam * jnp.diag(d_floor) + jnp.diag(1.0 - free), g) * free
        return z + jnp.clip(dz, -max_step, max_step)

    def judge(z, r, z_new, r_new, lam):
        # accept (lower cost), and stop (a small accepted decrease, or lam past its bound)
        c_old, c_new = jnp.sum(r**2), jnp.sum(r_new**2)
        ok = jnp.isfinite(c_new) & (c_new < c_old) & jnp.all(jnp.isfinite(z_new))
        small = ok & ((c_old - c_new) <= tol * c_old)
        return ok, small | (lam > 1e12), jnp.where(ok, jnp.maximum(lam / 3.0, lam_min), lam * 4.0)

    def trial(c):
        z, r, J, fresh, lam, k, acc, done = c
        z_new = step(z, r, J, lam)
        r_new = fn(z_new, args)
        ok, stop, lam = judge(z, r, z_new, r_new, lam)
        return (jnp.where(ok, z_new, z), jnp.where(ok, r_new, r), J, ~ok, lam,
                k + jnp.int32(1), acc + ok.astype(jnp.int32), stop)

    def body(c):
        return jax.lax.cond(c[3], trial, refresh, c)

    def body_at_trials(c):
        # ``fresh`` False only before the first evaluation: then the point evaluated is z0 itself
        z, r, J, fresh, lam, k, acc, done = c
        z_new = jnp.where(fresh, step(z, r, J, lam), z)
        r_new, J_new = value_and_jac(z_new)
        ok, stop, lam_new = judge(z, r, z_new, r_new, lam)
        ok = ok | ~fresh
        return (jnp.where(ok, z_new, z), jnp.where(ok, r_new, r), jnp.where(ok, J_new, J), jnp.asarray(True),
                jnp.where(fresh, lam_new, lam), k + fresh.astype(jnp.int32), acc + (ok & fresh).astype(jnp.int32),
                jnp.where(fresh, stop, ~jnp.all(jnp.isfinite(r_new))))  # no step from a NaN

    init = (z0, r_init, J_init, jnp.asarray(False), jnp.asarray(lam0, z0.dtype), jnp.asarray(0, jnp.int32),
            jnp.asarray(0, jnp.int32),
            jnp.asarray(False))
    z, r, J, _, lam, k, acc, _ = jax.lax.while_loop(cond, body_at_trials if jacobian_at_trials else body, init)
    return z, r, J, acc, k, lam
