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
* **The exact Jacobian in closed form** (:func:`force_jacobian`): the kinetic terms (M, the
  velocity term and their q- and v-derivatives) are written out; only the cheap local part
  (potential, damping, input matrix, the law, tip force) goes through ``jax.jacfwd``
  (tested equal to autodiff of the whole field to 1e-10).
* **Two fixed-step schemes** (``FastOptions.scheme``), both exact-Jacobian and
  vmap-friendly, on a *graded* grid that starts at ``h0`` after the set-point step and
  grows geometrically (``growth``) up to ``h_max`` -- the same grid for every member of a
  batch, so a vmapped batch never waits for its stiffest member:

  - ``"ros2"`` (default): the L-stable Rosenbrock scheme ROS2 (Verwer et al. 1999,
    gamma = 1 + 1/sqrt 2, order 2, :func:`ros2_step_fast`), one 6x6 LU per step.
    L-stability damps the fast inertial modes (eigenvalues to about -1e6 1/s) in one
    step; the steps must still resolve the slow response (304 steps over 10 s).
  - ``"exp"``: exponential Rosenbrock-Euler (order 2, :func:`exp_step_fast`),
    y_{n+1} = y_n + h phi_1(h J) f(y_n) with phi_1 from one 13x13 matrix exponential
    (:func:`expm_fixed`). Exact for the linearised dynamics whatever h, so the steps only
    follow the (weak) nonlinearity: 47 steps over 10 s (:data:`EXP_OPTIONS`), and one step
    per control period in the sampled-data loop (:data:`EXP_SAMPLED_OPTIONS`), where the held
    tensions make the plant autonomous. Its coarse grid is its output grid: rise and
    settling times read off it are resolved to its step, which is why sweeps default to
    ROS2 for the continuous loop.
* **Sampled-data (zero-order hold)**: the law is evaluated every ``1/rate`` s on the
  measured state (noise on theta as in the core, same PRNG draws), the tensions are
  held, and every period is integrated on its own sub-grid (the held tensions jump at
  each period start).

Accuracy (``tests/test_fast.py``, ``tests/test_fast_exp.py``, ``benchmarks/bench_simulate.py``;
check :func:`fast_closed_loop` against ``simulate_closed_loop`` at tight tolerance for your
gains). Max |dq| over a 10 s, 5 deg step of the paper's robot against a tight-tolerance core run
(continuous: Kvaerno5 rtol 1e-10, the benchmark; 20 Hz: Kvaerno3 rtol 1e-9) at each scheme's grid times:

=================  ==========  ==========  ===================  ========================
(gamma, K_d)       ros2 (304)  exp (47)    20 Hz: ros2 (16600)  20 Hz: exp 1 / 2 per period
=================  ==========  ==========  ===================  ========================
(1, 1)             6.0e-5      2.1e-5      5.3e-4               2.6e-4 / 3.8e-5
(0.1, 0.1)         3.4e-5      1.5e-5      1.1e-4               1.1e-5 / 4.9e-7
=================  ==========  ==========  ===================  ========================

The fastest corner gamma = 10, K_d = 0.01 (closed-loop mode ~ -170 1/s) is resolved only
coarsely by the ROS2 grid (2e-3 rad in the first 30 ms). Both schemes are second order
(halving h divides the error by ~4: tested). float32: ROS2 stays within 1e-7 rad of float64;
the exponential scheme's ~19 squarings amplify float32 rounding to 2e-4 .. 5e-4 rad, so use it in
float64 (its float64 rounding noise is ~1e-11 relative).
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
from ._robot import (
    Robot,
    inertia_weights,
    input_matrix,
    kinetic_force_from_weights,
    mass_matrix_from_weights,
    ones_congruence,
    potential_gradient,
    prefix_sums,
    small_matvec,
    suffix_sums,
)

#: The integration schemes of :class:`FastOptions`.
SCHEMES = ("ros2", "exp")

#: ROS2's gamma (L-stable for gamma = 1 + 1/sqrt(2)).
ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


@dataclasses.dataclass(frozen=True)
class FastOptions:
    """The fixed step grid of :func:`fast_closed_loop` (host-side, static: a change recompiles).

    - ``h0``: first step [s] after t = 0 (and after each sampling instant in sampled-data mode);
    - ``growth``: factor between consecutive steps (>= 1);
    - ``h_max``: largest step [s];
    - ``linear_solve``: ``"lu"`` (the unrolled block LU of :func:`ros2_step_mechanical`);
    - ``scheme``: ``"ros2"`` (the L-stable Rosenbrock scheme, see :func:`ros2_step_fast`) or
      ``"exp"`` (the exponential Rosenbrock-Euler scheme of :func:`exp_step_fast`: exact for the
      linearised dynamics, so its steps need not resolve the plant's fast modes at all; see
      :data:`EXP_OPTIONS`, :data:`EXP_SAMPLED_OPTIONS`);
    - ``max_squarings``: ``"exp"`` only: ``None`` (default) squares its matrix exponential exactly
      as often as the norm needs (a ``while_loop``: values and forward-mode derivatives such as
      ``jax.jacfwd``, but not ``jax.grad``); an integer runs that many masked squarings (a
      ``scan``: reverse-mode differentiable; 40 covers ||h J|| up to 5e11), NaN if too few;
    - ``differentiate_jacobian``: under ``jax.grad``/``jvp``, also differentiate the
      Jacobian inside W: the exact derivative of the discrete map (default). ``False``
      holds W fixed (ROS2 only): the W-method's sensitivity equations, second-order accurate
      (ROS2 is a W-method) and written so that the first stage's tangent reuses the step's
      Jacobian blocks and LU factors: forward mode over 2 gains costs ~2.2x the forward solve
      (exact: 3.8-4.7x), reverse mode 2.8-4.1x (exact: 5.8-8.9x). Both converge to the true
      gradient as h^2: on a 10 s, 5 deg step, against central differences of the adaptive core
      at rtol 1e-10, the default grid (h_max 50 ms) is 4e-4 (exact) / 2.7e-3 (W fixed) off,
      h_max = 5 ms 2.3e-5 / 5.3e-5 (``benchmarks/bench_gradient.py``, ``tests/test_fast.py``).
    """

    h0: float = 1e-6
    growth: float = 1.1
    h_max: float = 0.05
    linear_solve: str = "lu"
    differentiate_jacobian: bool = True
    scheme: str = "ros2"
    max_squarings: int | None = None

    def __post_init__(self):
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme: expected one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        if self.max_squarings is not None and not (isinstance(self.max_squarings, int) and not isinstance(self.max_squarings, bool)
                                                   and 0 <= self.max_squarings <= 64):
            raise ValueError(f"max_squarings: expected None or an integer in [0, 64], got {self.max_squarings!r}")
        for name in ("h0", "h_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a step > 0 [s], got {v!r}")
        if not (isinstance(self.growth, (int, float)) and not isinstance(self.growth, bool)
                and math.isfinite(self.growth) and self.growth >= 1.0):
            raise ValueError(f"growth: expected a factor >= 1, got {self.growth!r}")
        if self.h0 > self.h_max:
            raise ValueError(f"h0: must be <= h_max = {self.h_max}, got {self.h0}")
        if self.linear_solve not in ("lu",):
            raise ValueError(f"linear_solve: expected 'lu', got {self.linear_solve!r}")


#: A grid for sampled-data runs: within each period the held tensions drive the open-loop
#: plant, whose slow mode (about -170 1/s for the paper's robot: alpha1 n^2 / (n D)) must be
#: resolved, so ~80 steps per 50 ms period (max |dq| ~ 4e-4 rad after 6 periods of a 5 deg step).
SAMPLED_OPTIONS = FastOptions(h0=1e-6, growth=1.2, h_max=1e-3)

#: The exponential scheme on a short graded grid for continuous runs: 1e-2 s growing 1.5x to
#: 0.25 s (47 steps over 10 s). Exact for the linearised dynamics, so the steps only follow
#: the nonlinearity; see the module notes for its measured accuracy. Its squarings run in a
#: while loop (values and forward mode); for ``jax.grad`` use
#: ``dataclasses.replace(EXP_OPTIONS, max_squarings=40)``.
EXP_OPTIONS = FastOptions(scheme="exp", h0=1e-2, growth=1.5, h_max=0.25)

#: The exponential scheme for sampled-data runs: one step per control period (for rates >= 1 Hz):
#: inside a period the held tensions make the plant autonomous and nearly linear.
EXP_SAMPLED_OPTIONS = FastOptions(scheme="exp", h0=1.0, growth=1.0, h_max=1.0)

#: As :data:`EXP_SAMPLED_OPTIONS` with steps of at most 25 ms (two per period at 20 Hz), ~7x more accurate.
EXP_SAMPLED_FINE = FastOptions(scheme="exp", h0=0.025, growth=1.0, h_max=0.025)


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
    """S = :func:`~tendon_jax._robot.inertia_weights` and the link inertias."""
    return Geometry(S=inertia_weights(robot), inertias=robot.inertias)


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
    return mass_matrix_from_weights(geo.S, geo.inertias, q)


def _kinetic_force(geo, q, v):
    # The velocity term of p_dot: -grad_q H at fixed p = grad_q T at fixed v (T = 1/2 v^T M v).
    return kinetic_force_from_weights(geo.S, q, v)


def _passive_local_force(robot, q, v, tip_force):
    # -grad U - D v + J_tip^T f: the O(n) part of p_dot that does not depend on u.
    g = -potential_gradient(robot, q) - robot.damping * v
    if tip_force is not None:
        f = jnp.asarray(tip_force)
        phi = prefix_sums(q)
        # J_tip^T f: d tip / d phi_k = l_k (-sin phi_k, cos phi_k), then A^T.
        g = g + suffix_sums(robot.lengths * (-jnp.sin(phi) * f[0] + jnp.cos(phi) * f[1]), 0)
    return g


def _drift_qv(robot, geo, q, v, tip_force):
    # The part of p_dot (eq. (1)) that does not depend on u, as a function of (q, v):
    # no linear solve, so its Jacobian is cheap.
    return _kinetic_force(geo, q, v) + _passive_local_force(robot, q, v, tip_force)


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
    return _ros2_blocks(mass, lambda qq, vv: force(qq, vv)[0], q, p, v, g, m_w, g_q, g_v, nn, h), aux


def _ros2_blocks(mass, force_at, q, p, v, g, m_w, g_q, g_v, nn, h):
    # The two ROS2 stages, each one n x n solve with M + c (N - G_v) - c^2 G_q (c = gamma h),
    # from the Jacobian blocks at (q, v); force_at(q, v) -> p_dot at the second stage point.
    c = ROS2_GAMMA * h
    lu = lu_nopivot(m_w + c * (nn - g_v) - (c * c) * g_q)

    def stage(a, b):
        s = lu_solve_nopivot(lu, b + small_matvec(c * g_q - nn, a))
        x = a + c * s
        return x, small_matvec(m_w, s) + small_matvec(nn, x)

    k1q, k1p = stage(v, g)
    q2, p2 = q + h * k1q, p + h * k1p
    v2 = _solve(mass(q2), p2)
    k2q, k2p = stage(v2 - 2.0 * k1q, force_at(q2, v2) - 2.0 * k1p)
    return jnp.concatenate([q + h * (1.5 * k1q + 0.5 * k2q), p + h * (1.5 * k1p + 0.5 * k2p)])


# ---------------------------------------------------------------------------------
# The analytic Jacobian and the two production steps
# ---------------------------------------------------------------------------------


def _kinetic(geo, q, v):
    # M(q), the velocity term A^T dT/dphi of p_dot and its exact derivatives (closed form).
    # With phi = A q, omega = A v, Sc_kl = S_kl cos(phi_k - phi_l), Sn_kl = S_kl sin(phi_k - phi_l):
    #   dT/dphi_k = -omega_k (Sn omega)_k,
    #   d(dT/dphi)/dphi = -diag(omega o Sc omega) + diag(omega) Sc diag(omega),
    #   d(dT/dphi)/domega = -diag(Sn omega) - diag(omega) Sn,
    #   N_phi = d(M_phi omega)/dphi = -diag(Sn omega) + Sn diag(omega),
    # and every q- or v-derivative is A^T (.) A (A the lower-triangular ones).
    # (A^T X A: ones_congruence, suffix sums over both axes written out, see prefix_sums)
    phi, om = prefix_sums(q), prefix_sums(v)
    c, s = jnp.cos(phi), jnp.sin(phi)
    sc = geo.S * (c[:, None] * c[None, :] + s[:, None] * s[None, :])
    sn = geo.S * (s[:, None] * c[None, :] - c[:, None] * s[None, :])
    m = ones_congruence(sc + jnp.diag(geo.inertias))
    snw, scw = small_matvec(sn, om), small_matvec(sc, om)
    kin = suffix_sums(-om * snw, 0)
    kin_q = ones_congruence(om[:, None] * sc * om[None, :] - jnp.diag(om * scw))
    kin_v = ones_congruence(-jnp.diag(snw) - om[:, None] * sn)
    nn = ones_congruence(sn * om[None, :] - jnp.diag(snw))
    return 0.5 * (m + m.T), kin, kin_q, kin_v, nn


def _local_force(plant, q, v, u_of, tip_force, joint_torque=None):
    # The cheap (O(n)) part of p_dot: -grad U - D v + G(q) u(q, v) + J_tip^T f (+ a joint torque).
    u, aux = u_of(q, v)
    g = _passive_local_force(plant, q, v, tip_force) + small_matvec(input_matrix(plant, q), u)
    return (g if joint_torque is None else g + joint_torque(q, v)), aux


def force_jacobian(plant: Robot, geo: Geometry, q, v, u_of, tip_force=None, joint_torque=None):
    """p_dot = g(q, v) of eq. (1) (u = ``u_of(q, v)``, written without a linear solve) and its exact Jacobian.

    ``u_of(q, v) -> (u (2,), aux)`` gives the tensions [N] (a law, or a held constant);
    ``joint_torque(q, v) -> (n,)`` [N m], optional, a torque added at the joints (the rig's friction).
    The kinetic terms (M(q), the velocity term and their derivatives) are in closed form
    (see :func:`_kinetic`); only the cheap local part (potential, damping, input matrix,
    the law, tip force) goes through ``jax.jacfwd``. Returns
    ``(M, g, G_q, G_v, N, aux)`` with G_q = dg/dq, G_v = dg/dv, N = d(M v)/dq, all ``(n, n)``.
    """
    n = q.shape[0]
    m, kin, kin_q, kin_v, nn = _kinetic(geo, q, v)

    def local(z):
        g, aux = _local_force(plant, z[:n], z[n:], u_of, tip_force, joint_torque)
        return g, (g, aux)

    jac, (g, aux) = jax.jacfwd(local, has_aux=True)(jnp.concatenate([q, v]))
    return m, g + kin, jac[:, :n] + kin_q, jac[:, n:] + kin_v, nn, aux


def ros2_step_fast(plant: Robot, geo: Geometry, u_of, tip_force, y, h, differentiate_jacobian: bool = True,
                   joint_torque=None):
    """One ROS2 step (as :func:`ros2_step_mechanical`) with the analytic Jacobian of :func:`force_jacobian`.

    ``y = (q, p)`` ``(2n,)``, ``h`` [s]; ``u_of(q, v) -> (u, aux)``; ``joint_torque(q, v) -> (n,)``
    [N m], optional, added at the joints. Returns ``(y_next, aux(y))``.
    """
    n = y.shape[0] // 2
    q, p = y[:n], y[n:]
    if differentiate_jacobian:
        m = _mass(geo, q)
        v = _solve(m, p)
        m_w, g, g_q, g_v, nn, aux = force_jacobian(plant, geo, q, v, u_of, tip_force, joint_torque)
    else:
        # The sensitivity equations of the W-method (W held fixed): the first stage's tangent
        # needs no derivative of its own, it is linear in the Jacobian blocks the step has
        # already computed, dv = M^-1 (dp - N dq) and dg = G_q dq + G_v dv + (dg/dparams) dparams.
        # Written so that autodiff sees exactly that (the Jacobian is evaluated at values with
        # no (q, p) tangent, the tangent re-enters through the blocks): the same derivative as
        # differentiating the step with W frozen, at about half the cost of a forward-mode
        # tangent (the second stage's tangent is the one jvp left). Forward values unchanged.
        sg = jax.lax.stop_gradient
        q0, p0 = sg(q), sg(p)
        m_lu = lu_nopivot(_mass(geo, q0))
        v0 = lu_solve_nopivot(m_lu, p0)
        m_w, g, g_q, g_v, nn, _ = force_jacobian(plant, geo, q0, v0, u_of, tip_force, joint_torque)
        m_w, g_q, g_v, nn = (sg(x) for x in (m_w, g_q, g_v, nn))
        dq, dp = q - q0, p - p0
        dv = lu_solve_nopivot(sg(m_lu), dp - nn @ dq)
        v = v0 + dv
        g = g + g_q @ dq + g_v @ dv  # g keeps its parameter tangent (the law's gains)
        aux = u_of(q, v)[1]  # what the step records, with its full tangent

    def g_only(qq, vv):
        return _kinetic_force(geo, qq, vv) + _local_force(plant, qq, vv, u_of, tip_force, joint_torque)[0]

    return _ros2_blocks(lambda qq: _mass(geo, qq), g_only, q, p, v, g, m_w, g_q, g_v, nn, h), aux


def _taylor8(a):
    # exp(a) ~ sum_{k<=8} a^k / k!, four matrix products (Paterson-Stockmeyer).
    eye = jnp.eye(a.shape[-1], dtype=a.dtype)
    a2 = a @ a
    a3 = a2 @ a
    a4 = a2 @ a2
    low = eye + a + a2 / 2.0 + a3 / 6.0
    high = eye / 24.0 + a / 120.0 + a2 / 720.0 + a3 / 5040.0 + a4 / 40320.0
    return low + a4 @ high


def _scaling(a, theta):
    norm = jnp.max(jnp.sum(jnp.abs(a), axis=0))
    return jnp.maximum(0.0, jnp.ceil(jnp.log2(jax.lax.stop_gradient(norm) / theta)))


def _theta(dtype):
    # Scaled 1-norm bound of the degree-8 Taylor polynomial: truncation (backward) error
    # theta^9 / 9! = 5e-9 (float64; well below the schemes' ~1e-5 step error), 2.8e-6 (float32).
    return 0.5 if dtype == jnp.float64 else 1.0


def _square_loop(step, init, s, max_squarings):
    # ``step`` applied s times: a while loop (exactly s squarings; under vmap the batch's
    # largest s) when max_squarings is None, else a fixed-length masked scan (reverse-mode
    # differentiable) and NaN when s exceeds it.
    if max_squarings is None:
        _, out = jax.lax.while_loop(lambda c: c[0] < s, lambda c: (c[0] + 1.0, step(c[1])),
                                    (jnp.zeros((), s.dtype), init))
        return out

    def masked(x, i):
        return jax.tree.map(lambda new, old: jnp.where(i < s, new, old), step(x), x), None

    out, _ = jax.lax.scan(masked, init, jnp.arange(max_squarings, dtype=s.dtype))
    return jax.tree.map(lambda x: jnp.where(s > max_squarings, jnp.nan, x), out)


def expm_fixed(a: Float[Array, "k k"], max_squarings: int | None = None) -> Float[Array, "k k"]:
    """exp(a) by scaling and squaring with a degree-8 Taylor polynomial, vmap-friendly.

    The matrix is scaled by 2^-s to a 1-norm <= theta (0.5 in float64: truncation
    error theta^9 / 9! = 5e-9; 1 in float32), the polynomial costs four matrix products
    and no linear solve, then it is squared s times. Unlike ``jax.scipy.linalg.expm`` it
    evaluates one branch (not all five Pade degrees under ``vmap``). ``max_squarings``:
    ``None`` = exactly s squarings in a ``while_loop`` (values and forward-mode
    derivatives; ``jax.grad`` is not supported through it); an integer = a fixed-length
    masked ``scan`` (reverse-mode differentiable), NaN when s would exceed it.
    """
    s = _scaling(a, _theta(a.dtype))
    r = _taylor8(a / (2.0 ** s).astype(a.dtype))
    return _square_loop(lambda x: x @ x, r, s, max_squarings)


def phi1_times(a: Float[Array, "k k"], b: Float[Array, " k"], max_squarings: int | None = None) -> Float[Array, " k"]:
    """phi_1(a) b = a^-1 (e^a - I) b without inverting a: the last column of exp([[a, b], [0, 0]]).

    As :func:`expm_fixed` on the augmented matrix, but the squarings act on its blocks,
    [[E, w], [0, 1]]^2 = [[E E, E w + w], [0, 1]], i.e. k x k products instead of
    (k + 1) x (k + 1). ``max_squarings`` as in :func:`expm_fixed`.
    """
    k = a.shape[-1]
    aug = jnp.zeros((k + 1, k + 1), a.dtype).at[:k, :k].set(a).at[:k, k].set(b)
    s = _scaling(aug, _theta(a.dtype))
    r = _taylor8(aug / (2.0 ** s).astype(a.dtype))
    _, w = _square_loop(lambda ew: (ew[0] @ ew[0], ew[0] @ ew[1] + ew[1]), (r[:k, :k], r[:k, k]), s, max_squarings)
    return w


def exp_step_fast(plant: Robot, geo: Geometry, u_of, tip_force, y, h, differentiate_jacobian: bool = True,
                  max_squarings: int | None = None):
    """One exponential Rosenbrock-Euler step y_{n+1} = y_n + h phi_1(h J) f(y_n) (order 2).

    J is the exact Jacobian of the (q, p) field (from :func:`force_jacobian`:
    J = [[-M^-1 N, M^-1], [G_q - G_v M^-1 N, G_v M^-1]]), phi_1(z) = (e^z - 1)/z, evaluated
    as the last column of exp([[h J, h f], [0, 0]]) (:func:`phi1_times`) on the state
    balanced by the momentum scale (p / mean diag M). The step is exact for linear
    dynamics whatever h, so the fast inertial modes (eigenvalues to about -1e6 1/s) and the
    plant's lightly damped -83 +- 114i 1/s mode need no resolution; the error comes only
    from the nonlinearity (the bend angles, the law's saturation). Returns ``(y_next, aux(y))``.
    ``differentiate_jacobian=False`` holds J fixed under differentiation.
    """
    n = y.shape[0] // 2
    q, p = y[:n], y[n:]
    m0 = _mass(geo, q)
    lu_m = lu_nopivot(m0)
    v = lu_solve_nopivot(lu_m, p)
    m, g, g_q, g_v, nn, aux = force_jacobian(plant, geo, q, v, u_of, tip_force)
    if not differentiate_jacobian:
        lu_j, g_q, g_v, nn = (jax.lax.stop_gradient(x) for x in (lu_m, g_q, g_v, nn))
    else:
        lu_j = lu_m
    eye = jnp.eye(n, dtype=y.dtype)
    minv = jax.vmap(lambda col: lu_solve_nopivot(lu_j, col), in_axes=1, out_axes=1)(eye)
    mn = minv @ nn
    sigma = jax.lax.stop_gradient(jnp.mean(jnp.diag(m0)))
    # Balanced state (q, p / sigma): J_qp * sigma, J_pq / sigma.
    jac = jnp.block([[-mn, sigma * minv], [(g_q - g_v @ mn) / sigma, g_v @ minv]])
    f = jnp.concatenate([v, g / sigma])
    w = phi1_times(h * jac, h * f, max_squarings)
    return y + jnp.concatenate([w[:n], sigma * w[n:]]), aux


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

    def step(u_of, y, h):
        if options.scheme == "exp":
            return exp_step_fast(plant, geo, u_of, tip_force, y, h, options.differentiate_jacobian,
                                 options.max_squarings)
        return ros2_step_fast(plant, geo, u_of, tip_force, y, h, options.differentiate_jacobian)

    if rate == 0:
        def law(q, v):
            out = control_law(ctrl, q, v)
            return out.u, (out.u, out.saturated)

        def body(y, h):
            y_new, (u, sat) = step(law, y, h)
            return y_new, record(y, u, sat)

        y_end, recs = jax.lax.scan(body, y0, dts)
        v_end = _solve(mass(y_end[:n]), y_end[n:])
        _, (u_end, sat_end) = law(y_end[:n], v_end)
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

            def held(qq, vv):
                return u_apply, None

            def sub_body(z, h):
                z_new, _ = step(held, z, h)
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
    """Simulate the closed loop of :func:`~tendon_jax.simulate_closed_loop` on a fixed graded grid.

    Same physics (eq. (1)) and law (eqs. (u:control)-(tau:3), clipped to [0, u_max]) as the
    core; ``rate``, ``noise_std`` [rad], ``key``, ``delay``, ``velocity_estimate`` mean what they
    mean there (the noise draws are the same for the same key). ``duration`` [s] and the
    ``options`` grid are structural (a new value recompiles); every array leaf of ``plant``
    and ``ctrl`` may change without a retrace, and the call is vmap-able over them.
    ``options`` default: ``FastOptions()`` (ROS2) for the continuous loop, :data:`EXP_SAMPLED_OPTIONS`
    (one exponential step per period) when ``rate > 0``; :data:`EXP_OPTIONS` for the fewest steps.
    Returns a :class:`FastTrajectory` on the grid :func:`step_times` (``(T,)``).
    """
    if options is None:
        options = FastOptions() if rate == 0 else EXP_SAMPLED_OPTIONS
    _check_args(plant, ctrl, duration, rate, noise_std)
    if tip_force is not None and not hasattr(tip_force, "shape") and not isinstance(tip_force, (list, tuple)):
        raise ValueError(f"tip_force: fast_closed_loop (and sweep) take only a constant (2,) force [N], got "
                         f"{type(tip_force).__name__}; simulate a ContactForce or t -> f with tj.simulate_closed_loop")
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

