"""A fast fixed-step closed-loop integrator for batched gain sweeps.

The core's :func:`~tendon_jax.simulate_closed_loop` (diffrax ``Kvaerno5`` + PID) is
accurate and general, but a vmapped batch of it steps in lock-step with its slowest
member and pays for an adaptive implicit solver with Newton iterations. For sweeps
this module offers the same physics and the same control law on a *fixed* step grid:

* **Vector field written for speed.** M(q) in closed form, M = A^T (S o C(phi) + diag(I)) A
  with phi = A q the absolute link angles, A the lower-triangular ones, C_kl =
  cos(phi_k - phi_l) and S_kl = l_k l_l sum_i m_i w_ik w_il (w_ik = 1 for k < i, 1/2 for
  k = i: mass i sits at mid-link i). The velocity term -1/2 v^T (dM/dq) v of eq. (1) is
  then -A^T dT/dphi with dT/dphi_k = -omega_k sum_l S_kl sin(phi_k - phi_l) omega_l,
  omega = A v. Both are O(n^2) elementwise work instead of a ``jacfwd`` of the mass
  positions. The potential, input matrix and control law are the core's own functions
  (:func:`~tendon_jax.potential_gradient`, :func:`~tendon_jax.input_matrix`,
  :func:`~tendon_jax.control_law`), so the physics cannot drift; tests check M, the
  vector field and the closed-loop field against :func:`~tendon_jax.mass_matrix` and
  :func:`~tendon_jax.vector_field`.
* **A fixed-step L-stable Rosenbrock scheme** (ROS2, Verwer et al. 1999, gamma = 1 + 1/sqrt 2,
  order 2) with the exact Jacobian (``jax.jacfwd`` of the closed-loop vector field) and one
  small LU per step. L-stability damps the fast inertial modes (eigenvalues down to about
  -1e6 for the paper's robot) in one step, so the step only has to resolve the slow
  closed-loop response. The step grid is *graded*: it starts at ``h0`` right after the
  set-point step and grows geometrically (``growth``) up to ``h_max``, as an adaptive
  solver would do for a step response, but the same grid for every member of a batch,
  so a vmapped batch never waits for its stiffest member.
* **Sampled-data (zero-order hold)**: the law is evaluated every ``1/rate`` s on the
  measured state (noise on theta as in the core, same PRNG draws), the tensions are
  held, and every period is integrated on its own graded sub-grid (the held tensions
  jump at each period start).

Accuracy (documented check, ``tests/test_fast.py`` and ``benchmarks/bench_simulate.py``;
use :func:`fast_closed_loop` against ``simulate_closed_loop`` at tight tolerance for your
gains). Max |dq| over a 10 s, 5 deg step of the paper's robot against Kvaerno5 at
rtol 1e-9 .. 1e-10, default grid (``h0 = 1e-6``, ``growth = 1.1``, ``h_max = 0.05``, 305 steps):
6e-5 rad for gamma = 1, K_d = 1; 3e-5 for (0.1, 0.1); 3e-4 for (3, 0.3); 2e-3 rad (in the
first 30 ms) for the fastest corner gamma = 10, K_d = 0.01, whose closed-loop mode
(~ -170 1/s) the graded steps resolve only coarsely; far inside a 2 % band of the step
except in that corner. Second order: halving every step divides the error by ~4.
float32 gives the same error on the default case (1.9e-5 rad on a 0.5 s run). The
sampled-data loop needs the finer :data:`SAMPLED_OPTIONS` (see there), which makes it
~50x dearer per run than the continuous loop: inside each period the held tensions
drive the open-loop plant, whose ~ -170 1/s mode must be resolved by every period.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

from ._control import Controller, control_law
from ._robot import Robot, input_matrix, potential_gradient

#: ROS2's gamma (L-stable for gamma = 1 + 1/sqrt(2)).
ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


@dataclasses.dataclass(frozen=True)
class FastOptions:
    """The fixed step grid of :func:`fast_closed_loop` (host-side, static: a change recompiles).

    - ``h0``: first step [s] after t = 0 (and after each sampling instant in sampled-data mode);
    - ``growth``: factor between consecutive steps (>= 1);
    - ``h_max``: largest step [s];
    - ``linear_solve``: ``"lu"`` (the unrolled block LU of :func:`ros2_step_mechanical`);
    - ``differentiate_jacobian``: under ``jax.grad``/``jvp``, also differentiate the
      Jacobian inside W: the exact derivative of the discrete map (default). ``False``
      holds W fixed: a second-order accurate sensitivity (ROS2 is a W-method), ~1.35x
      cheaper in reverse mode, 0.3 % off the exact gradient on a 10 s run.
    """

    h0: float = 1e-6
    growth: float = 1.1
    h_max: float = 0.05
    linear_solve: str = "lu"
    differentiate_jacobian: bool = True

    def __post_init__(self):
        for name in ("h0", "h_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a step > 0 [s], got {v!r}")
        if not (math.isfinite(self.growth) and self.growth >= 1.0):
            raise ValueError(f"growth: expected a factor >= 1, got {self.growth!r}")
        if self.h0 > self.h_max:
            raise ValueError(f"h0: must be <= h_max = {self.h_max}, got {self.h0}")
        if self.linear_solve not in ("lu",):
            raise ValueError(f"linear_solve: expected 'lu', got {self.linear_solve!r}")


#: A grid for sampled-data runs: within each period the held tensions drive the open-loop
#: plant, whose slow mode (about -170 1/s for the paper's robot: alpha1 n^2 / (n D)) must be
#: resolved, so ~80 steps per 50 ms period (max |dq| ~ 4e-4 rad after 6 periods of a 5 deg step).
SAMPLED_OPTIONS = FastOptions(h0=1e-6, growth=1.2, h_max=1e-3)


def graded_steps(length: float, options: FastOptions = FastOptions()) -> np.ndarray:
    """The step sizes [s] of a graded grid over [0, length]: h0, h0 g, ..., capped at h_max.

    The last step is shortened so that the steps sum to ``length`` exactly (up to
    rounding); a final sliver shorter than h0 / 2 is merged into the step before.
    Host side (numpy): the number of steps is structural.
    """
    if not (math.isfinite(length) and length > 0):
        raise ValueError(f"length: expected a duration > 0 [s], got {length!r}")
    steps = []
    t, h = 0.0, options.h0
    while t < length * (1 - 1e-12):
        h_k = min(h, options.h_max, length - t)
        steps.append(h_k)
        t += h_k
        h = min(h * options.growth, options.h_max)
    if len(steps) > 1 and steps[-1] < 0.5 * options.h0:
        steps[-2] += steps.pop()
    return np.asarray(steps)


# ---------------------------------------------------------------------------------
# The vector field, written for speed
# ---------------------------------------------------------------------------------


class Geometry(eqx.Module):
    """Per-robot constants of the closed-form M(q): ``S`` ``(n, n)`` [kg m^2], ``inertias`` ``(n,)``."""

    S: Float[Array, "n n"]
    inertias: Float[Array, " n"]


def geometry(robot: Robot) -> Geometry:
    """S_kl = l_k l_l sum_i m_i w_ik w_il (w_ik = 1 if k < i, 1/2 if k = i, else 0)."""
    n = robot.n
    dtype = robot.lengths.dtype
    i = jnp.arange(n)[:, None]
    k = jnp.arange(n)[None, :]
    w = jnp.where(k < i, 1.0, jnp.where(k == i, 0.5, 0.0)).astype(dtype)
    s = jnp.einsum("i,ik,il->kl", robot.masses, w, w)
    return Geometry(S=robot.lengths[:, None] * robot.lengths[None, :] * s, inertias=robot.inertias)


def _rcumsum(x, axis):
    # (A^T x) along ``axis``: suffix sums, A the lower-triangular ones.
    return jnp.flip(jnp.cumsum(jnp.flip(x, axis), axis), axis)


def mass_matrix_fast(robot: Robot, q: Float[ArrayLike, " n"], geo: Geometry | None = None) -> Float[Array, "n n"]:
    """M(q) [kg m^2] in closed form, equal to :func:`~tendon_jax.mass_matrix` (eq. (2))."""
    geo = geometry(robot) if geo is None else geo
    return _mass(geo, jnp.asarray(q))


def lu_nopivot(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """LU factors (unit lower L below the diagonal, U on and above) without pivoting.

    Unrolled over the (static, small) size, so that a vmapped batch becomes a few
    elementwise vector operations per column instead of one LAPACK call per matrix.
    Only for matrices that need no pivoting: here M(q) (SPD) and the ROS2 stage matrix
    M + c (N - G_v) - c^2 G_q, which is M plus c times damping plus c^2 times stiffness.
    """
    n = a.shape[-1]
    for k in range(n - 1):
        col = a[k + 1:, k] / a[k, k]
        a = a.at[k + 1:, k + 1:].add(-col[:, None] * a[k, k + 1:][None, :])
        a = a.at[k + 1:, k].set(col)
    return a


def lu_solve_nopivot(lu: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """Solve with the factors of :func:`lu_nopivot` (forward then back substitution, unrolled)."""
    n = lu.shape[-1]
    x = [None] * n
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - lu[i, k] * x[k]
        x[i] = acc
    for i in reversed(range(n)):
        acc = x[i]
        for k in range(i + 1, n):
            acc = acc - lu[i, k] * x[k]
        x[i] = acc / lu[i, i]
    return jnp.stack(x)


def _solve(m, b):
    return lu_solve_nopivot(lu_nopivot(m), b)


def _mass(geo, q):
    phi = jnp.cumsum(q)
    c, s = jnp.cos(phi), jnp.sin(phi)
    m_phi = geo.S * (c[:, None] * c[None, :] + s[:, None] * s[None, :]) + jnp.diag(geo.inertias)
    m = _rcumsum(_rcumsum(m_phi, 0), 1)
    return 0.5 * (m + m.T)


def _drift_qv(robot, geo, q, v, tip_force):
    # The part of p_dot (eq. (1)) that does not depend on u, as a function of (q, v):
    # no linear solve, so its Jacobian is cheap.
    phi = jnp.cumsum(q)
    c, s = jnp.cos(phi), jnp.sin(phi)
    omega = jnp.cumsum(v)
    # dT/dphi_k = -omega_k sum_l S_kl sin(phi_k - phi_l) omega_l, T = 1/2 v^T M(q) v
    dt_dphi = -omega * (s * (geo.S @ (c * omega)) - c * (geo.S @ (s * omega)))
    # grad_q H at fixed p = -grad_q T at fixed v (as _dynamics.kinetic_gradient_q),
    # and grad_q T = A^T dT/dphi.
    grad_q_h = -_rcumsum(dt_dphi, 0) + potential_gradient(robot, q)
    drift = -grad_q_h - robot.damping * v
    if tip_force is not None:
        f = jnp.asarray(tip_force)
        # J_tip^T f: d tip / d phi_k = l_k (-sin phi_k, cos phi_k), then A^T.
        drift = drift + _rcumsum(robot.lengths * (-s * f[0] + c * f[1]), 0)
    return drift


def _velocity_and_drift(robot, geo, q, p, tip_force):
    v = _solve(_mass(geo, q), p)
    return v, _drift_qv(robot, geo, q, v, tip_force)


def vector_field_fast(
    robot: Robot,
    q: Float[ArrayLike, " n"],
    p: Float[ArrayLike, " n"],
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
    geo: Geometry | None = None,
) -> tuple[Float[Array, " n"], Float[Array, " n"]]:
    """The port-Hamiltonian dynamics of eq. (1), equal to :func:`~tendon_jax.vector_field`.

    ``q`` [rad], ``p`` [kg m^2/s], ``u`` tensions [N], ``tip_force`` world-frame [N]
    (constant). Returns ``(q_dot, p_dot)`` [rad/s, N m].
    """
    geo = geometry(robot) if geo is None else geo
    q = jnp.asarray(q)
    v, drift = _velocity_and_drift(robot, geo, q, jnp.asarray(p), tip_force)
    return v, drift + input_matrix(robot, q) @ jnp.asarray(u)


def closed_loop_field_fast(
    plant: Robot,
    ctrl: Controller,
    y: Float[ArrayLike, " 2n"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
    geo: Geometry | None = None,
) -> tuple[Float[Array, " 2n"], tuple[Float[Array, " 2"], Bool[Array, ""]]]:
    """The continuous closed loop y_dot for y = (q, p) under :func:`~tendon_jax.control_law`.

    The law sees the plant's true q and q_dot = M^-1 p. Returns ``(y_dot, (u, saturated))``.
    """
    geo = geometry(plant) if geo is None else geo
    n = plant.n
    y = jnp.asarray(y)
    q, p = y[:n], y[n:]
    v, drift = _velocity_and_drift(plant, geo, q, p, tip_force)
    out = control_law(ctrl, q, v)
    return jnp.concatenate([v, drift + input_matrix(plant, q) @ out.u]), (out.u, out.saturated)


# ---------------------------------------------------------------------------------
# ROS2 and the two loops
# ---------------------------------------------------------------------------------


def ros2_step(f, y, h):
    """One ROS2 step of y' = f(y) with the exact Jacobian and a dense LU; ``f(y) -> (y_dot, aux)``.

    (I - gamma h J) k1 = f(y_n), (I - gamma h J) k2 = f(y_n + h k1) - 2 k1,
    y_{n+1} = y_n + h (3/2 k1 + 1/2 k2), gamma = 1 + 1/sqrt(2): order 2, L-stable
    (the stability function vanishes at infinity). Returns ``(y_{n+1}, aux(y_n))``.
    The generic reference for :func:`ros2_step_mechanical`.
    """

    def with_value(z):
        dz, aux = f(z)
        return dz, (dz, aux)

    jac, (fy, aux) = jax.jacfwd(with_value, has_aux=True)(y)
    w = jnp.eye(y.shape[0], dtype=y.dtype) - (ROS2_GAMMA * h) * jac
    lu = jax.scipy.linalg.lu_factor(w)
    k1 = jax.scipy.linalg.lu_solve(lu, fy)
    f2, _ = f(y + h * k1)
    k2 = jax.scipy.linalg.lu_solve(lu, f2 - 2.0 * k1)
    return y + h * (1.5 * k1 + 0.5 * k2), aux


def ros2_step_mechanical(mass, force, y, h, differentiate_jacobian: bool = True):
    """The ROS2 step of :func:`ros2_step` for q_dot = v = M(q)^-1 p, p_dot = g(q, v), solved by blocks.

    ``mass(q) -> (n, n)``, ``force(q, v) -> (g, aux)`` (p_dot, written without a solve).
    The exact Jacobian of the (q, p) field follows from one ``jacfwd`` of the solve-free
    map (q, v) -> (g(q, v), M(q) v), whose blocks are G_q, G_v, N = d(M v)/dq and M:
    J = [[-M^-1 N, M^-1], [G_q - G_v M^-1 N, G_v M^-1]]. With c = gamma h, the stage
    system (I - c J)(x, y) = (a, b) reduces exactly to one n x n system
    (M + c (N - G_v) - c^2 G_q) s = b + (c G_q - N) a, x = a + c s, y = M s + N x:
    mass plus c times damping plus c^2 times stiffness, well conditioned and solved
    without pivoting. Algebraically the same step as :func:`ros2_step` (tested).
    ``differentiate_jacobian=False`` holds W fixed under ``jax.grad``/``jvp``.
    """
    n = y.shape[0] // 2
    q, p = y[:n], y[n:]

    def with_mv(qv):
        qq, vv = qv[:n], qv[n:]
        g, aux = force(qq, vv)
        return jnp.concatenate([g, mass(qq) @ vv]), (g, aux)

    m = mass(q)
    v = _solve(m, p)
    jac, (g, aux) = jax.jacfwd(with_mv, has_aux=True)(jnp.concatenate([q, v]))
    if not differentiate_jacobian:
        # ROS2 is second order for any W (a W-method): the derivative of the step with the
        # Jacobian held fixed is a second-order sensitivity scheme, and much cheaper (no
        # second derivatives of the vector field). The forward values are unchanged.
        jac = jax.lax.stop_gradient(jac)
        m_w = jax.lax.stop_gradient(m)
    else:
        m_w = m
    g_q, g_v, nn = jac[:n, :n], jac[:n, n:], jac[n:, :n]
    c = ROS2_GAMMA * h
    lu = lu_nopivot(m_w + c * (nn - g_v) - (c * c) * g_q)

    def stage(a, b):
        s = lu_solve_nopivot(lu, b + (c * g_q - nn) @ a)
        x = a + c * s
        return x, m_w @ s + nn @ x

    k1q, k1p = stage(v, g)
    q2, p2 = q + h * k1q, p + h * k1p
    v2 = _solve(mass(q2), p2)
    g2, _ = force(q2, v2)
    k2q, k2p = stage(v2 - 2.0 * k1q, g2 - 2.0 * k1p)
    return jnp.concatenate([q + h * (1.5 * k1q + 0.5 * k2q), p + h * (1.5 * k1p + 0.5 * k2p)]), aux


class FastTrajectory(eqx.Module):
    """A run on the fixed grid: ``ts`` ``(T,)`` [s], ``q``, ``p`` ``(T, n)``, ``u`` ``(T, 2)``
    tensions applied from ``ts[k]`` on [N], ``saturated`` ``(T,)``."""

    ts: Float[Array, " T"]
    q: Float[Array, "T n"]
    p: Float[Array, "T n"]
    u: Float[Array, "T 2"]
    saturated: Bool[Array, " T"]

    @property
    def theta(self) -> Float[Array, " T"]:
        """theta = q_sum / n [rad]."""
        return jnp.mean(self.q, axis=-1)


def step_times(duration: float, rate: float = 0.0, options: FastOptions = FastOptions()) -> np.ndarray:
    """The grid times [s] (``(T,)``, from 0 to ``duration``) that :func:`fast_closed_loop` returns."""
    dts = _grid(duration, rate, options)[0]
    return np.concatenate([[0.0], np.cumsum(dts.reshape(-1))])


def _grid(duration, rate, options):
    # continuous: (N,) steps; sampled: (P, m) steps, each row one control period.
    if rate == 0:
        return graded_steps(duration, options), 0
    period = 1.0 / rate
    n_periods = max(1, int(math.ceil(duration * rate - 1e-9)))
    base = graded_steps(period, options)
    lengths = np.minimum(period, duration - period * np.arange(n_periods))
    return base[None, :] * (lengths / period)[:, None], n_periods


def _check_args(plant, ctrl, duration, rate, noise_std):
    if ctrl.n != plant.n:
        raise ValueError(f"ctrl.n: the controller is for {ctrl.n} links, the plant has {plant.n}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration: expected a run length > 0 [s], got {duration!r}")
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate >= 0):
        raise ValueError(f"rate: expected a control rate >= 0 [Hz] (0 = continuous), got {rate!r}")
    if not (isinstance(noise_std, (int, float)) and math.isfinite(noise_std) and noise_std >= 0):
        raise ValueError(f"noise_std: expected a std >= 0 [rad], got {noise_std!r}")
    if noise_std > 0 and rate == 0:
        raise ValueError("noise_std: measurement noise needs a sampled-data loop (rate > 0)")


def integrate(
    plant: Robot,
    ctrl: Controller,
    y0: Float[Array, " 2n"],
    duration: float,
    *,
    rate: float = 0.0,
    tip_force: Float[ArrayLike, " 2"] | None = None,
    noise_std: float = 0.0,
    key: PRNGKeyArray | None = None,
    delay: bool = False,
    velocity_estimate: str = "true",
    options: FastOptions = FastOptions(),
    record=None,
):
    """The traced core of :func:`fast_closed_loop`: no jit, vmap-able over every array leaf.

    ``record(y, u, saturated) -> pytree`` picks what is kept at each grid time (default
    everything). Returns ``(records stacked over the T grid times, final y)``. Host
    arguments (``duration``, ``rate``, ``options``...) are structural.
    """
    n = plant.n
    dtype = y0.dtype
    geo = geometry(plant)
    mass = lambda q: _mass(geo, q)  # noqa: E731
    dts, n_periods = _grid(duration, rate, options)
    dts = jnp.asarray(dts, dtype)
    if record is None:
        record = lambda y, u, sat: (y, u, sat)  # noqa: E731

    if rate == 0:
        def force(q, v):
            out = control_law(ctrl, q, v)
            g = _drift_qv(plant, geo, q, v, tip_force) + input_matrix(plant, q) @ out.u
            return g, (out.u, out.saturated)

        def body(y, h):
            y_new, (u, sat) = ros2_step_mechanical(mass, force, y, h, options.differentiate_jacobian)
            return y_new, record(y, u, sat)

        y_end, recs = jax.lax.scan(body, y0, dts)
        v_end = _solve(mass(y_end[:n]), y_end[n:])
        _, (u_end, sat_end) = force(y_end[:n], v_end)
    else:
        period = 1.0 / rate
        if key is None:
            key = jax.random.PRNGKey(0)
        noise = noise_std * jax.random.normal(key, (n_periods,), dtype)

        def period_body(carry, xs):
            y, u_prev, sat_prev, theta_prev = carry
            k, eps, hs = xs
            q, p = y[:n], y[n:]
            q_meas = q + eps
            theta_meas = jnp.mean(q_meas)
            if velocity_estimate == "true":
                q_dot_meas = _velocity_and_drift(plant, geo, q, p, None)[0]
            else:
                q_dot_meas = jnp.where(k == 0, 0.0, (theta_meas - theta_prev) / period) * jnp.ones(n, dtype)
            out = control_law(ctrl, q_meas, q_dot_meas)
            if delay:
                u_apply = jnp.where(k == 0, out.u, u_prev)
                sat_apply = jnp.where(k == 0, out.saturated, sat_prev)
            else:
                u_apply, sat_apply = out.u, out.saturated

            def force(qq, vv):
                return _drift_qv(plant, geo, qq, vv, tip_force) + input_matrix(plant, qq) @ u_apply, None

            def sub_body(z, h):
                z_new, _ = ros2_step_mechanical(mass, force, z, h, options.differentiate_jacobian)
                return z_new, record(z, u_apply, sat_apply)

            y_new, recs = jax.lax.scan(sub_body, y, hs)
            return (y_new, out.u, out.saturated, theta_meas), (recs, u_apply, sat_apply)

        carry0 = (y0, jnp.zeros((2,), dtype), jnp.asarray(False), jnp.mean(y0[:n]))
        (y_end, _, _, _), (recs, u_held, sat_held) = jax.lax.scan(
            period_body, carry0, (jnp.arange(n_periods), noise, dts)
        )
        recs = jax.tree.map(lambda r: r.reshape((-1,) + r.shape[2:]), recs)
        # At the end time the last period's tensions are still held.
        u_end, sat_end = u_held[-1], sat_held[-1]
    last = record(y_end, u_end, sat_end)
    recs = jax.tree.map(lambda r, l: jnp.concatenate([r, l[None]], axis=0), recs, last)
    return recs, y_end


@eqx.filter_jit
def _fast_jit(plant, ctrl, y0, tip_force, key, duration, rate, noise_std, delay, velocity_estimate, options):
    (y, u, sat), _ = integrate(
        plant, ctrl, y0, duration, rate=rate, tip_force=tip_force, noise_std=noise_std,
        key=key, delay=delay, velocity_estimate=velocity_estimate, options=options,
    )
    ts = jnp.asarray(step_times(duration, rate, options), y0.dtype)
    n = plant.n
    return FastTrajectory(ts=ts, q=y[:, :n], p=y[:, n:], u=u, saturated=sat)


def fast_closed_loop(
    plant: Robot,
    ctrl: Controller,
    duration: float,
    y0: tuple[ArrayLike, ArrayLike] | None = None,
    *,
    rate: float = 0.0,
    tip_force: Float[ArrayLike, " 2"] | None = None,
    noise_std: float = 0.0,
    key: PRNGKeyArray | None = None,
    delay: bool = False,
    velocity_estimate: str = "true",
    options: FastOptions | None = None,
) -> FastTrajectory:
    """Simulate the closed loop of :func:`~tendon_jax.simulate_closed_loop` on a fixed graded grid (ROS2).

    Same physics (eq. (1)) and law (eqs. (u:control)-(tau:3), clipped to [0, u_max]) as the
    core; ``rate``, ``noise_std`` [rad], ``key``, ``delay``, ``velocity_estimate`` mean what they
    mean there (the noise draws are the same for the same key). ``duration`` [s] and the
    ``options`` grid are structural (a new value recompiles); every array leaf of ``plant``
    and ``ctrl`` may change without a retrace, and the call is vmap-able over them.
    ``options`` default: ``FastOptions()`` (continuous) or :data:`SAMPLED_OPTIONS` (``rate > 0``).
    Returns a :class:`FastTrajectory` on the grid :func:`step_times` (``(T,)``).
    """
    if options is None:
        options = FastOptions() if rate == 0 else SAMPLED_OPTIONS
    _check_args(plant, ctrl, duration, rate, noise_std)
    if velocity_estimate not in ("true", "finite_difference"):
        raise ValueError(f"velocity_estimate: expected 'true' or 'finite_difference', got {velocity_estimate!r}")
    if noise_std > 0 and key is None:
        raise ValueError("key: a PRNG key is required when noise_std > 0")
    dtype = jnp.result_type(plant.lengths.dtype, ctrl.theta_ref.dtype)
    n = plant.n
    if y0 is None:
        y = jnp.zeros((2 * n,), dtype)
    else:
        y = jnp.concatenate([jnp.broadcast_to(jnp.asarray(y0[0], dtype), (n,)),
                             jnp.broadcast_to(jnp.asarray(y0[1], dtype), (n,))])
    tf = None if tip_force is None else jnp.asarray(tip_force, dtype)
    return _fast_jit(plant, ctrl, y, tf, key, float(duration), float(rate), float(noise_std),
                     bool(delay), velocity_estimate, options)
