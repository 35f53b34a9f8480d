"""Single runs on the fast exact-Jacobian schemes, returned on the core's save grid as a :class:`Trajectory`.

What a user waits for at the command line is one run, not a sweep: this wraps
:func:`~tendon_jax._fast.fast_closed_loop`'s exponential Rosenbrock-Euler scheme (exact for
the linearised dynamics, so a step needs to follow only the nonlinearity, never the plant's
fast modes) on a uniform grid whose steps divide the save interval and, in sampled-data mode,
the control period. The number of steps is fixed before the run, so a run can never stall.

Accuracy against the diffrax core (Kvaerno5, rtol 1e-8; ``tests/test_fast_run.py``): max
|delta theta| below :data:`FAST_THETA_TOL` (1e-4 rad = 0.006 deg) for the paper's robot over a
10 s, 5 deg step, continuous and at 20 Hz, gains (gamma, K_d) in {(1, 1), (0.1, 0.1), (10, 0.01)},
the default save interval 0.01 s.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._control import Controller
from ._fast import FastOptions, _fast_jit, step_times
from ._robot import Robot, tip_pose, velocity
from ._trajectory import Trajectory

__all__ = ["FAST_THETA_TOL", "single_run_options", "simulate_fast"]

#: The stated accuracy of :func:`simulate_fast` against the diffrax core [rad] (see the module notes).
FAST_THETA_TOL = 1e-4

#: Largest step of a single run [s]: the exponential scheme's error is set by the nonlinearity.
H_MAX = 0.0025

#: Most grid steps a single run may take (a budget: 10 s at 1e5 Hz).
MAX_STEPS = 1_000_000


def single_run_options(duration: float, rate: float, dt_save: float) -> FastOptions:
    """The exponential scheme on a uniform grid: steps <= 2.5 ms that divide ``dt_save`` (and the period).

    ``duration`` [s], ``rate`` [Hz] (0 = continuous law), ``dt_save`` [s]. Raises ``ValueError``
    beyond :data:`MAX_STEPS` steps.
    """
    if rate > 0:
        period = 1.0 / rate
        m = max(1, math.ceil(period / min(dt_save, H_MAX) - 1e-9))
        h = period / m
        n_steps = m * max(1, math.ceil(duration * rate - 1e-9))
    else:
        h = dt_save / max(1, math.ceil(dt_save / H_MAX - 1e-9))
        n_steps = math.ceil(duration / h - 1e-9)
    if n_steps > MAX_STEPS:
        raise ValueError(f"duration: {duration:g} s on steps of {h:.3g} s is {n_steps} steps, more than the budget "
                         f"{MAX_STEPS}; shorten the run or raise dt_save")
    return FastOptions(scheme="exp", h0=h, growth=1.0, h_max=h)


@eqx.filter_jit
def _resample(plant, ctrl, grid, q, p, u, sat, ts):
    # q, p: linear between grid points (exact at grid times); u, saturated: held from each grid time.
    q_s = jax.vmap(lambda c: jnp.interp(ts, grid, c), in_axes=1, out_axes=1)(q)
    p_s = jax.vmap(lambda c: jnp.interp(ts, grid, c), in_axes=1, out_axes=1)(p)
    idx = jnp.clip(jnp.searchsorted(grid, ts + 1e-9 * (1 + jnp.abs(ts)), side="right") - 1, 0, grid.shape[0] - 1)
    u_s, sat_s = u[idx], sat[idx]
    q_dot = jax.vmap(velocity, in_axes=(None, 0, 0))(plant, q_s, p_s)
    tip = jax.vmap(tip_pose, in_axes=(None, 0))(plant, q_s)
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(p)) & jnp.all(jnp.isfinite(u))
    return Trajectory(ts=ts, q=q_s, p=p_s, q_dot=q_dot, u=u_s, tip=tip, saturated=sat_s,
                      n_saturated=jnp.sum(sat_s).astype(jnp.int32), num_steps=jnp.asarray(grid.shape[0] - 1, jnp.int32),
                      result=jnp.where(finite, 0, 1).astype(jnp.int32))


def _direct(name, fn, args, static=""):
    return fn(args)


_FIELDS = ("ts", "q", "p", "q_dot", "u", "tip", "saturated", "n_saturated", "num_steps", "result")


def simulate_fast(
    plant: Robot,
    ctrl: Controller,
    ts: Float[ArrayLike, " T"],
    *,
    rate: float = 0.0,
    tip_force: Float[ArrayLike, " 2"] | None = None,
    noise_std: float = 0.0,
    key: PRNGKeyArray | None = None,
    delay: bool = False,
    velocity_estimate: str = "true",
    runner=None,
) -> Trajectory:
    """:func:`~tendon_jax.simulate_closed_loop` from rest at q = 0 on the fast exponential scheme.

    Same arguments (``ts`` ``(T,)`` uniform save times from 0 [s]; ``rate`` [Hz]; constant
    ``tip_force`` ``(2,)`` [N]; ``noise_std`` [rad] with the same noise draws for the same
    ``key``; ``delay``; ``velocity_estimate``) and the same :class:`Trajectory`, with
    ``num_steps`` the grid steps and ``result`` 0 when every value is finite (1 otherwise).
    Accurate to :data:`FAST_THETA_TOL` against the core (module notes). ``runner(name, fn, args,
    static=...)``: how to run the traced program ``fn(args)`` (default: directly; the CLI passes
    :func:`tendon_jax._cli_cache.cached_program`, which keeps the traced program on disk).
    """
    t = np.asarray(ts, float)
    if t.ndim != 1 or t.shape[0] < 2 or t[0] != 0.0 or not np.all(np.diff(t) > 0):
        raise ValueError("ts: expected increasing save times from 0 (at least two)")
    duration = float(t[-1])
    dt_save = float(np.min(np.diff(t)))
    options = single_run_options(duration, float(rate), dt_save)
    dtype = jnp.result_type(plant.lengths.dtype, ctrl.theta_ref.dtype)
    y0 = jnp.zeros((2 * plant.n,), dtype)
    tf = None if tip_force is None else jnp.asarray(tip_force, dtype)
    if noise_std > 0 and key is None:
        raise ValueError("key: a PRNG key is required when noise_std > 0")
    statics = (duration, float(rate), float(noise_std), bool(delay), velocity_estimate, options)

    def program(args):
        pl, c, y, f, k, grid, save = args
        tr = _fast_jit(pl, c, y, f, k, *statics)
        out = _resample(pl, c, grid, tr.q, tr.p, tr.u, tr.saturated, save)
        return {name: getattr(out, name) for name in _FIELDS}

    grid = jnp.asarray(step_times(duration, float(rate), options), dtype)
    args = (plant, ctrl, y0, tf, key, grid, jnp.asarray(t, dtype))
    out = (runner or _direct)("simulate_fast", program, args, static=repr(statics))
    return Trajectory(**out)
