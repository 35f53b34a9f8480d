"""Equilibria and stiffness: open-loop stiffening (Prop. 1), closed-loop K_O and tip K_T.

Everything here is static analysis of the *plant*: an equilibrium is a root of the net
static generalised force

    F(q) = grad U(q) - G(q) u(q) - J(q)^T f                          (eq. (nabla_U_f))

with constant tensions u (open loop) or the tensions of the control law at rest,
u(q) = control_law(ctrl, q, 0).u (closed loop, Prop. 3, eq. (phi:q)). Roots are found
with a Newton solve (optimistix) and differentiated implicitly, so K_T and every
derived quantity can be differentiated with respect to the gains and the robot.

The joint stiffness is the Jacobian of that force at the equilibrium, K = dF/dq. With
the plant's per-link input model ("per_link") G(q) u contributes -g1_coef cos(q_i)
(u1 + u2) to K_ii: the tension-dependent stiffening of Prop. 1, present in open *and*
closed loop. Only for the lumped input model with model = plant is K exactly the
paper's K_O = gamma 1 1^T + alpha2 I (eq. (K_O)) plus the model's own alpha1 term,
which the law cancels. K need not be symmetric when u depends on q (G(q) u(q) is not a
gradient in general), so compliances are computed with linear solves, never with a
symmetric assumption.

Tip stiffness: the Cartesian compliance is C = J K^-1 J^T [m/N] (2 x 2); the transverse
stiffness is measured along n_perp = (-sin q_sum, cos q_sum), perpendicular to the tip
tangent: K_T = 1 / (n_perp^T C n_perp) [N/m]. (The paper's Sec. 5 item 1 uses
J = [0, ..., 0, ell], i.e. a force on the last link only; the exact Jacobian is used
here.)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._checks import check_positive
from ._control import Controller, control_law
from ._robot import (
    Robot,
    input_matrix,
    potential_gradient,
    tip_jacobian,
    tip_pose,
)

if TYPE_CHECKING:
    from ._simulate import SolverOptions

__all__ = [
    "Equilibrium",
    "TipStiffness",
    "Assignability",
    "VirtualStiffness",
    "open_loop_static_force",
    "closed_loop_static_force",
    "closed_loop_tensions",
    "open_loop_equilibrium",
    "closed_loop_equilibrium",
    "open_loop_joint_stiffness",
    "closed_loop_joint_stiffness",
    "tip_stiffness",
    "transverse_direction",
    "open_loop_stiffness",
    "closed_loop_tip_stiffness",
    "transverse_stiffness",
    "open_loop_stiffening",
    "kappa_linearisation",
    "fit_kappa",
    "assignability",
    "virtual_stiffness_experiment",
]


def _dtype_of(*xs):
    return jnp.result_type(*[jnp.asarray(x).dtype for x in xs], float)


def _default_tols(dtype):
    # Newton converges quadratically: ask for close to machine precision.
    if jnp.finfo(dtype).bits >= 64:
        return 1e-11, 1e-13
    # float32: the residual is only known to ~eps * alpha1 ~ 1e-6 N m
    return 1e-5, 1e-5


# ---------------------------------------------------------------------------------
# Static force balance
# ---------------------------------------------------------------------------------


def open_loop_static_force(
    robot: Robot,
    q: Float[ArrayLike, " n"],
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
) -> Float[Array, " n"]:
    """Net static generalised force F(q) = grad U(q) - G(q) u - J(q)^T f [N m], shape ``(n,)``.

    ``q`` [rad], ``u`` cable tensions [N], ``tip_force`` world-frame tip force [N].
    Zero exactly at an equilibrium (eq. (nabla_U_f) of Prop. 1's proof).
    """
    q = jnp.asarray(q)
    force = potential_gradient(robot, q) - input_matrix(robot, q) @ jnp.asarray(u)
    if tip_force is not None:
        force = force - tip_jacobian(robot, q).T @ jnp.asarray(tip_force)
    return force


def closed_loop_tensions(ctrl: Controller, q: Float[ArrayLike, " n"]) -> Float[Array, " 2"]:
    """Tensions of the control law at rest, u(q) = control_law(ctrl, q, 0).u [N] (clipped to [0, u_max])."""
    q = jnp.asarray(q)
    return control_law(ctrl, q, jnp.zeros_like(q)).u


def closed_loop_static_force(
    plant: Robot,
    ctrl: Controller,
    q: Float[ArrayLike, " n"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
) -> Float[Array, " n"]:
    """Closed-loop static force grad U_plant - G_plant(q) u(q) - J^T f [N m] (eq. (phi:q) with tau_ext = J^T f).

    ``u(q)`` is the law's (clipped) tension at rest, so the tensions depend on q.
    """
    return open_loop_static_force(plant, q, closed_loop_tensions(ctrl, q), tip_force)


# ---------------------------------------------------------------------------------
# Equilibria (Newton root finds, implicit differentiation)
# ---------------------------------------------------------------------------------


class Equilibrium(eqx.Module):
    """A static equilibrium of the plant.

    - ``q``: ``(n,)`` joint angles [rad] (differentiable: implicit function theorem);
    - ``u``: ``(2,)`` tensions there [N];
    - ``tip``: ``(3,)`` tip pose (x [m], y [m], angle [rad]);
    - ``residual``: max |F(q)| [N m];
    - ``ok``: whether the Newton solve converged;
    - ``num_steps``: Newton iterations.
    """

    q: Float[Array, " n"]
    u: Float[Array, " 2"]
    tip: Float[Array, " 3"]
    residual: Float[Array, ""]
    ok: Bool[Array, ""]
    num_steps: Int[Array, ""]


def _root(fn, q0, args, rtol, atol, max_steps, throw):
    # optimistix (and diffrax below) are imported where traced: a warm command line loads the compiled
    # program and never needs them (~0.3 s of imports)
    import optimistix as optx

    dtype = q0.dtype
    d_rtol, d_atol = _default_tols(dtype)
    solver = optx.Newton(rtol=d_rtol if rtol is None else rtol, atol=d_atol if atol is None else atol)
    sol = optx.root_find(fn, solver, q0, args, max_steps=max_steps, throw=throw)
    return sol


@eqx.filter_jit
def open_loop_equilibrium(
    robot: Robot,
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
    q0: Float[ArrayLike, " n"] | None = None,
    *,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 64,
    throw: bool = True,
) -> Equilibrium:
    """The open-loop equilibrium for constant tensions: solve grad U(q) = G(q) u + J(q)^T f.

    **Arguments:** ``u`` ``(2,)`` tensions [N]; ``tip_force`` ``(2,)`` world-frame tip
    force [N] (default none); ``q0`` initial guess [rad] (default 0); Newton tolerances
    on q; ``throw``: raise if the solve fails (else check ``ok``).

    With u1 = u2 = mu and no force, q = 0 is an equilibrium for every mu (Prop. 1).
    """
    dtype = _dtype_of(u, robot.alpha1)
    q0 = jnp.zeros((robot.n,), dtype) if q0 is None else jnp.broadcast_to(jnp.asarray(q0, dtype), (robot.n,))
    u = jnp.asarray(u, dtype)
    f = jnp.zeros((2,), dtype) if tip_force is None else jnp.asarray(tip_force, dtype)

    def fn(q, args):
        rob, uu, ff = args
        return open_loop_static_force(rob, q, uu, ff)

    sol = _root(fn, q0, (robot, u, f), rtol, atol, max_steps, throw)
    return _equilibrium(sol, fn, (robot, u, f), robot, u)


def closed_loop_equilibrium(
    plant: Robot,
    ctrl: Controller,
    tip_force: Float[ArrayLike, " 2"] | None = None,
    q0: Float[ArrayLike, " n"] | None = None,
    *,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 64,
    throw: bool = True,
) -> Equilibrium:
    """The closed-loop rest state of the plant under the law and a constant tip force.

    Solves grad U_plant(q) = G_plant(q) u(q) + J(q)^T f with u(q) = control_law(ctrl, q, 0).u
    (the paper's phi(q_bar) = tau_ext, Prop. 3 P2). Initial guess ``q0`` defaults to
    q_star = theta_star 1. Without a force and with model = plant the root is q_star.
    Differentiable with respect to ``plant``, ``ctrl`` and ``tip_force``.
    """
    if ctrl.n != plant.n:
        raise ValueError(f"ctrl.n: the controller is for {ctrl.n} links, the plant has {plant.n}")
    dtype = _dtype_of(ctrl.theta_ref, plant.alpha1)
    q0 = ctrl.q_ref.astype(dtype) if q0 is None else jnp.broadcast_to(jnp.asarray(q0, dtype), (plant.n,))
    f = jnp.zeros((2,), dtype) if tip_force is None else jnp.asarray(tip_force, dtype)
    return _closed_loop_equilibrium(plant, ctrl, f, q0, rtol, atol, max_steps, throw)


@eqx.filter_jit
def _closed_loop_equilibrium(plant, ctrl, f, q0, rtol, atol, max_steps, throw):
    def fn(q, args):
        rob, c, ff = args
        return closed_loop_static_force(rob, c, q, ff)

    sol = _root(fn, q0, (plant, ctrl, f), rtol, atol, max_steps, throw)
    return _equilibrium(sol, fn, (plant, ctrl, f), plant, closed_loop_tensions(ctrl, sol.value))


def _equilibrium(sol, fn, args, robot, u) -> Equilibrium:
    """Package a root-find solution of ``fn(q, args) = 0`` as an :class:`Equilibrium`."""
    import optimistix as optx

    q = sol.value
    return Equilibrium(
        q=q,
        u=u,
        tip=tip_pose(robot, q),
        residual=jnp.max(jnp.abs(fn(q, args))),
        ok=sol.result == optx.RESULTS.successful,
        num_steps=jnp.asarray(sol.stats["num_steps"]),
    )


def _newton(F, q0, rtol, atol, max_steps: int):
    # F(q) = 0 by plain Newton steps from q0 in one lax.while_loop, without derivatives (callers
    # stop gradients and differentiate the root by one Newton correction, _settled_equilibrium).
    # ok: the last step was within atol + rtol |q| in every component, inside max_steps, q finite.
    def body(s):
        q, k, _, _ = s
        dq = jnp.linalg.solve(jax.jacfwd(F)(q), F(q))
        q_new = q - dq
        return q_new, k + 1, jnp.all(jnp.abs(dq) <= atol + rtol * jnp.abs(q_new)), jnp.all(jnp.isfinite(q_new))

    def cond(s):
        _, k, done, finite = s
        return (k < max_steps) & ~done & finite

    q, _, done, finite = jax.lax.while_loop(cond, body, (q0, jnp.asarray(0), jnp.asarray(False), jnp.asarray(True)))
    return q, done & finite


def _settled_equilibrium(plant: Robot, ctrl: Controller, f, max_steps: int = 64):
    """The closed-loop rest state near q_star as a small traced program: ``(q, ok)``.

    What :func:`closed_loop_equilibrium` solves, by plain Newton steps in one ``lax.while_loop``
    (:func:`_newton`, at :func:`_default_tols`), then one Newton correction that carries the
    derivatives: from the stopped root q0, q = q0 - J(q0)^-1 F(q0) with J held, so dq = -J^-1 dF,
    the implicit-function derivative (first order; exact at the root). Where the solve fails
    (``ok`` False) the correction starts from q_star, so no NaN reaches the linear solve. For the
    command line's programs (``stiffness``, ``tune``): optimistix's Newton, with its linear solver,
    error and adjoint machinery, traced ~0.5 s longer and is an import of its own (~0.3 s).
    """
    dtype = _dtype_of(ctrl.theta_ref, plant.alpha1)
    rtol, atol = _default_tols(dtype)
    stop = jax.lax.stop_gradient
    p0, c0, f0 = stop(plant), stop(ctrl), stop(f)
    q_root, ok = _newton(lambda q: closed_loop_static_force(p0, c0, q, f0), c0.q_ref.astype(dtype), rtol, atol,
                         max_steps)
    q0 = stop(jnp.where(ok, q_root, c0.q_ref.astype(dtype)))
    F = lambda q: closed_loop_static_force(plant, ctrl, q, f)  # noqa: E731
    return q0 - jnp.linalg.solve(stop(jax.jacfwd(F)(q0)), F(q0)), ok


# ---------------------------------------------------------------------------------
# Stiffness matrices
# ---------------------------------------------------------------------------------


def open_loop_joint_stiffness(
    robot: Robot,
    q: Float[ArrayLike, " n"],
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
) -> Float[Array, "n n"]:
    """Open-loop joint stiffness K = d/dq [grad U - G(q) u - J(q)^T f] at fixed tensions [N m/rad], ``(n, n)``.

    = Hessian of U - mu (grad G1 + grad G2) for u1 = u2 = mu (eq. (K_T) of Prop. 1).
    Per-link model at q = 0: alpha1 1 1^T + (alpha2 - g1_coef (u1 + u2)) I. With a
    constant preload ``tip_force`` f [N] it includes the geometric term -d(J^T f)/dq.
    """
    u = jnp.asarray(u)
    return jax.jacfwd(lambda qq: open_loop_static_force(robot, qq, u, tip_force))(jnp.asarray(q))


def closed_loop_joint_stiffness(
    plant: Robot,
    ctrl: Controller,
    q: Float[ArrayLike, " n"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
) -> Float[Array, "n n"]:
    """Exact closed-loop joint stiffness K = d/dq [grad U_plant - G_plant(q) u(q) - J^T f] [N m/rad], ``(n, n)``.

    Equals K_O = gamma 1 1^T + alpha2 I (eq. (K_O)) only for the lumped input model with
    model = plant; with the per-link plant it adds the tension stiffening
    -g1_coef cos(q_i)(u1 + u2) (I - 1 1^T / n) at a homogeneous equilibrium, and terms
    from u depending on q elsewhere. With a preload ``tip_force`` f [N] it includes the
    geometric term -d(J^T f)/dq. Not symmetric in general (e.g. under a preload).
    """
    return jax.jacfwd(lambda qq: closed_loop_static_force(plant, ctrl, qq, tip_force))(jnp.asarray(q))


def transverse_direction(q: Float[ArrayLike, " n"]) -> Float[Array, " 2"]:
    """Unit world-frame direction perpendicular to the tip tangent, (-sin q_sum, cos q_sum)."""
    a = jnp.sum(jnp.asarray(q))
    return jnp.stack([-jnp.sin(a), jnp.cos(a)])


class TipStiffness(eqx.Module):
    """Stiffness at an equilibrium, as matrices and as the transverse scalar.

    - ``q``: ``(n,)`` equilibrium [rad]; ``u``: ``(2,)`` tensions there [N];
    - ``K``: ``(n, n)`` joint stiffness dF/dq [N m/rad] (possibly non-symmetric);
    - ``J``: ``(2, n)`` tip Jacobian [m/rad];
    - ``compliance``: ``(2, 2)`` Cartesian compliance J K^-1 J^T [m/N];
    - ``cartesian_stiffness``: ``(2, 2)`` its inverse [N/m];
    - ``n_perp``, ``t_tip``: unit transverse and tangent directions at the tip;
    - ``K_T``: transverse tip stiffness 1 / (n_perp^T C n_perp) [N/m];
    - ``K_A``: axial (tangential) tip stiffness 1 / (t^T C t) [N/m];
    - ``joint_eigenvalues``: ``(n,)`` eigenvalues of K (complex dtype if K is not symmetric).
    """

    q: Float[Array, " n"]
    u: Float[Array, " 2"]
    K: Float[Array, "n n"]
    J: Float[Array, "2 n"]
    compliance: Float[Array, "2 2"]
    cartesian_stiffness: Float[Array, "2 2"]
    n_perp: Float[Array, " 2"]
    t_tip: Float[Array, " 2"]
    K_T: Float[Array, ""]
    K_A: Float[Array, ""]

    @property
    def K_T_N_per_mm(self) -> Float[Array, ""]:
        """K_T in N/mm (the paper's unit)."""
        return self.K_T * 1e-3

    @property
    def asymmetry(self) -> Float[Array, ""]:
        """max |K - K^T| / max |K|: how far K is from a Hessian."""
        return jnp.max(jnp.abs(self.K - self.K.T)) / jnp.max(jnp.abs(self.K))

    def joint_eigenvalues(self):
        """Eigenvalues of K (host side; numpy, complex if K is not symmetric)."""
        return np.linalg.eigvals(np.asarray(self.K))


def tip_stiffness(
    robot: Robot,
    q: Float[ArrayLike, " n"],
    K: Float[ArrayLike, "n n"],
    u: Float[ArrayLike, " 2"] | None = None,
) -> TipStiffness:
    """Cartesian compliance J K^-1 J^T and transverse stiffness K_T at q for joint stiffness K.

    ``q`` [rad], ``K`` ``(n, n)`` [N m/rad]. The solve K X = J^T is a general (LU) solve,
    valid for non-symmetric K.
    """
    q = jnp.asarray(q)
    K = jnp.asarray(K)
    J = tip_jacobian(robot, q)
    C = J @ jnp.linalg.solve(K, J.T)
    n_perp = transverse_direction(q)
    t_tip = jnp.stack([n_perp[1], -n_perp[0]])
    u = jnp.zeros((2,), q.dtype) if u is None else jnp.asarray(u)
    return TipStiffness(
        q=q,
        u=u,
        K=K,
        J=J,
        compliance=C,
        cartesian_stiffness=jnp.linalg.solve(C, jnp.eye(2, dtype=C.dtype)),
        n_perp=n_perp,
        t_tip=t_tip,
        K_T=1.0 / (n_perp @ C @ n_perp),
        K_A=1.0 / (t_tip @ C @ t_tip),
    )


@eqx.filter_jit
def open_loop_stiffness(
    robot: Robot,
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
    q0: Float[ArrayLike, " n"] | None = None,
) -> TipStiffness:
    """Tip stiffness at the open-loop equilibrium of constant tensions ``u`` [N] (Prop. 1)."""
    eq = open_loop_equilibrium(robot, u, tip_force, q0)
    K = open_loop_joint_stiffness(robot, eq.q, eq.u, tip_force)
    return tip_stiffness(robot, eq.q, K, eq.u)


def closed_loop_tip_stiffness(
    plant: Robot,
    ctrl: Controller,
    tip_force: Float[ArrayLike, " 2"] | None = None,
) -> TipStiffness:
    """Tip stiffness at the closed-loop equilibrium of ``plant`` under ``ctrl`` (Prop. 3 P2, Sec. 5 item 1).

    ``tip_force`` [N] (default none) is a constant preload: it shifts the equilibrium and
    adds its geometric stiffness -d(J^T f)/dq, so K_T is the incremental stiffness there.
    Differentiable with respect to every gain (implicit differentiation through the
    equilibrium solve).
    """
    if ctrl.n != plant.n:
        raise ValueError(f"ctrl.n: the controller is for {ctrl.n} links, the plant has {plant.n}")
    dtype = _dtype_of(ctrl.theta_ref, plant.alpha1)
    f = jnp.zeros((2,), dtype) if tip_force is None else jnp.asarray(tip_force, dtype)
    return _closed_loop_tip_stiffness(plant, ctrl, f)


@eqx.filter_jit
def _closed_loop_tip_stiffness(plant, ctrl, f):
    eq = closed_loop_equilibrium(plant, ctrl, f)
    K = closed_loop_joint_stiffness(plant, ctrl, eq.q, f)
    return tip_stiffness(plant, eq.q, K, eq.u)


def _settled_tip_stiffness(plant, ctrl, f):
    # closed_loop_tip_stiffness on the small traced solve (_settled_equilibrium; the command line's
    # ``stiffness``): first derivatives alike, NaN where the solve fails (as the CLI's error mode)
    q, ok = _settled_equilibrium(plant, ctrl, f)
    q = jnp.where(ok, q, jnp.nan)
    return tip_stiffness(plant, q, closed_loop_joint_stiffness(plant, ctrl, q, f), closed_loop_tensions(ctrl, q))


def transverse_stiffness(plant: Robot, ctrl: Controller) -> Float[Array, ""]:
    """The closed-loop transverse tip stiffness K_T [N/m] (scalar; differentiable in ``ctrl``)."""
    return closed_loop_tip_stiffness(plant, ctrl).K_T


@eqx.filter_jit
def open_loop_stiffening(robot: Robot, mu: Float[ArrayLike, " m"]) -> TipStiffness:
    """Open-loop tip stiffness for equal tensions u1 = u2 = mu [N], batched over ``mu`` (Prop. 1).

    Returns a :class:`TipStiffness` whose fields carry a leading ``(m,)`` axis; q stays
    at the equilibrium 0 for every mu (check ``.q``). Per-link model, small angles:
    K = alpha1 1 1^T + (alpha2 + 2 |g1_coef| mu) I, so K_T rises with mu.
    """
    mu = jnp.atleast_1d(jnp.asarray(mu, _dtype_of(robot.alpha1)))
    return jax.vmap(lambda m: open_loop_stiffness(robot, jnp.stack([m, m])))(mu)


# ---------------------------------------------------------------------------------
# kappa: K_T ~ kappa1 gamma + kappa2 (eq. (K_T:prop))
# ---------------------------------------------------------------------------------


@eqx.filter_jit
def kappa_linearisation(plant: Robot, ctrl: Controller) -> tuple[Array, Array, Array]:
    """The exact K_T at ``ctrl.gamma`` and its tangent line K_T ~ kappa1 gamma + kappa2.

    Returns ``(K_T [N/m], kappa1 = dK_T/dgamma [N/m per N m/rad], kappa2 = K_T - kappa1 gamma [N/m])``.
    The paper's affine law (eq. (K_T:prop)) is only this local linearisation: K_T
    saturates as gamma grows.
    """

    def kt(g):
        return transverse_stiffness(plant, eqx.tree_at(lambda c: c.gamma, ctrl, g))

    val, slope = jax.value_and_grad(kt)(ctrl.gamma)
    return val, slope, val - slope * ctrl.gamma


def fit_kappa(
    gamma: Float[ArrayLike, " m"],
    K_T: Float[ArrayLike, " m"],
    weights: Float[ArrayLike, " m"] | None = None,
) -> tuple[Array, Array, Array]:
    """Least-squares fit K_T = kappa1 gamma + kappa2 to measured data.

    ``gamma`` ``(m,)`` [N m/rad], ``K_T`` ``(m,)`` (any unit; kappa carries it),
    optional ``weights`` ``(m,)``. Returns ``(kappa1, kappa2, rms residual)``.
    """
    g = jnp.asarray(gamma)
    k = jnp.asarray(K_T)
    if g.ndim != 1 or g.shape != k.shape or g.shape[0] < 2:
        raise ValueError(f"gamma, K_T: expected two 1-d arrays of equal length >= 2, got {g.shape} and {k.shape}")
    w = jnp.ones_like(g) if weights is None else jnp.sqrt(jnp.asarray(weights))
    A = jnp.stack([g, jnp.ones_like(g)], axis=-1)
    coef, *_ = jnp.linalg.lstsq(A * w[:, None], k * w)
    res = k - A @ coef
    return coef[0], coef[1], jnp.sqrt(jnp.mean(res**2))


# ---------------------------------------------------------------------------------
# Assignable equilibria (Prop. 2)
# ---------------------------------------------------------------------------------


class Assignability(eqx.Module):
    """Whether a configuration can be held at rest by tensions 0 <= u <= u_max (Prop. 2).

    - ``assignable``: True if grad U(q) is in the range of G(q) and some feasible u exists;
    - ``residual``: ``|G u - grad U|`` of the least-squares tensions [N m] (0 if in range);
    - ``u``: the feasible tensions with the smallest u2 (nan if none) [N];
    - ``tau2_min``, ``tau2_max``: the range of tau2 = u2 that holds q [N]
      (a single point for non-homogeneous q, an interval for homogeneous q).
    """

    assignable: Bool[Array, ""]
    residual: Float[Array, ""]
    u: Float[Array, " 2"]
    tau2_min: Float[Array, ""]
    tau2_max: Float[Array, ""]


@eqx.filter_jit
def assignability(
    robot: Robot, q: Float[ArrayLike, " n"], u_max: float = math.inf, tol: float = 1e-9
) -> Assignability:
    """Prop. 2 for the plant: which tensions u >= 0 hold ``q`` [rad] at rest without external force.

    Solves G(q) u = grad U(q) by SVD. For a homogeneous q = theta 1 the rows of G are
    equal (rank 1) and the solutions form a line, parametrised by tau2 = u2: then
    u1 = (grad_1 U + (g0 - g1) u2) / (g0 + g1) and any tau2 keeping 0 <= u <= u_max
    works (Prop. 2's homogeneous case). ``tol`` is relative, on singular values and
    the residual.
    """
    q = jnp.asarray(q)
    G = input_matrix(robot, q)
    b = potential_gradient(robot, q)
    U, s, Vt = jnp.linalg.svd(G, full_matrices=False)
    rank2 = s[1] > tol * s[0]
    s_inv = jnp.where(s > tol * s[0], 1.0 / jnp.where(s > 0, s, 1.0), 0.0)
    u_p = Vt.T @ (s_inv * (U.T @ b))
    residual = jnp.linalg.norm(G @ u_p - b)
    in_range = residual <= tol * jnp.maximum(1.0, jnp.linalg.norm(b))
    # Null direction (only when rank 1): u = u_p + s v.
    v = Vt[1]
    big = jnp.asarray(jnp.inf, q.dtype)
    umax = jnp.asarray(u_max, q.dtype)

    def interval(c, a):
        # constraints 0 <= c + s a <= umax for one component -> s interval
        lo = jnp.where(a > 0, -c / jnp.where(a > 0, a, 1.0), jnp.where(a < 0, (umax - c) / jnp.where(a < 0, a, 1.0), -big))
        hi = jnp.where(a > 0, (umax - c) / jnp.where(a > 0, a, 1.0), jnp.where(a < 0, -c / jnp.where(a < 0, a, 1.0), big))
        ok = jnp.where(a == 0, (c >= 0) & (c <= umax), True)
        return lo, hi, ok

    lo0, hi0, ok0 = interval(u_p[0], v[0])
    lo1, hi1, ok1 = interval(u_p[1], v[1])
    s_lo = jnp.maximum(lo0, lo1)
    s_hi = jnp.minimum(hi0, hi1)
    line_ok = ok0 & ok1 & (s_lo <= s_hi)
    point_ok = jnp.all(u_p >= -tol) & jnp.all(u_p <= umax)
    feasible = in_range & jnp.where(rank2, point_ok, line_ok)
    # the end of the segment with the smaller u2
    s_pick = jnp.where(v[1] >= 0, s_lo, s_hi)
    u_line = u_p + s_pick * v
    u_best = jnp.where(rank2, u_p, u_line)
    t2_a = u_p[1] + s_lo * v[1]
    t2_b = u_p[1] + s_hi * v[1]
    t2_min = jnp.where(rank2, u_p[1], jnp.minimum(t2_a, t2_b))
    t2_max = jnp.where(rank2, u_p[1], jnp.maximum(t2_a, t2_b))
    nan = jnp.asarray(jnp.nan, q.dtype)
    return Assignability(
        assignable=feasible,
        residual=residual,
        u=jnp.where(feasible, u_best, nan),
        tau2_min=jnp.where(feasible, t2_min, nan),
        tau2_max=jnp.where(feasible, t2_max, nan),
    )


# ---------------------------------------------------------------------------------
# Virtual stiffness experiment (simulation)
# ---------------------------------------------------------------------------------


class VirtualStiffness(eqx.Module):
    """Result of :func:`virtual_stiffness_experiment`.

    - ``K_T``: measured transverse stiffness |f| / deflection [N/m];
    - ``deflection``: tip displacement along ``direction`` [m];
    - ``force``: ``(2,)`` applied world-frame tip force [N];
    - ``direction``: ``(2,)`` unit transverse direction at the rest state;
    - ``tip_rest``, ``tip_loaded``: ``(3,)`` tip poses at the end of each run;
    - ``speed_rest``, ``speed_loaded``: max |q_dot| at the end of each run [rad/s]
      (how well "at rest" holds);
    - ``ok``: both solves succeeded.
    """

    K_T: Float[Array, ""]
    deflection: Float[Array, ""]
    force: Float[Array, " 2"]
    direction: Float[Array, " 2"]
    tip_rest: Float[Array, " 3"]
    tip_loaded: Float[Array, " 3"]
    speed_rest: Float[Array, ""]
    speed_loaded: Float[Array, ""]
    ok: Bool[Array, ""]


def virtual_stiffness_experiment(
    plant: Robot,
    ctrl: Controller,
    force: float = 0.01,
    *,
    t_rest: float = 3.0,
    t_load: float = 3.0,
    n_save: int = 3,
    options: SolverOptions | None = None,
) -> VirtualStiffness:
    """Measure K_T as the paper's robot does: settle, push the tip sideways, measure.

    Simulates the continuous closed loop from rest at q = 0 for ``t_rest`` s, then, from
    that final state, applies the constant transverse force ``force`` [N] along
    n_perp = (-sin q_sum, cos q_sum) of the rest state for ``t_load`` s, and returns
    |f| / (n_perp . (tip_loaded - tip_rest)). Both runs have the same structure (one
    compilation when ``t_rest == t_load``). Choose gains that settle within the durations (the slow common
    mode decays at about gamma / K_d per second); check ``speed_*``. ``options``, the
    solver: ``None`` (default) runs both on the fixed-grid L-stable ROS2 scheme of
    :func:`tendon_jax._fast.fast_closed_loop` (a step count fixed in advance: it cannot stall;
    within ~1e-5 rad of the core, ``tests/test_fast.py``), a :class:`~tendon_jax.SolverOptions`
    on the adaptive diffrax core (``n_save`` save times per run: only this path uses them). Why not the core by default: at rest the law's second tension
    often sits exactly at its clip u2 = 0, a kink in the vector field at the equilibrium, and
    there Kvaerno5's chord iteration can accept a diverged step (measured with diffrax 0.7.2 on
    a 2-core AMD EPYC, theta* = 5 deg, gamma = 1, K_d = 0.05, 5 mN: the loaded run's theta went
    to inf after 2 s and 99 917 steps; ``ok`` is then False).
    """
    check_positive("force", force)
    check_positive("t_rest", t_rest)
    check_positive("t_load", t_load)
    if int(n_save) < 2:
        raise ValueError(f"n_save: need at least 2 save points, got {n_save}")
    dtype = _dtype_of(ctrl.theta_ref)
    n = plant.n
    y0 = (jnp.zeros((n,), dtype), jnp.zeros((n,), dtype))
    zero_f = jnp.zeros((2,), dtype)
    if options is None:
        from ._fast import _mass, _solve, fast_closed_loop, geometry

        geo = geometry(plant)

        def run(y_start, f_tip, duration):
            tr = fast_closed_loop(plant, ctrl, duration, y_start, tip_force=f_tip)
            q_end, p_end = tr.q[-1], tr.p[-1]
            speed = jnp.max(jnp.abs(_solve(_mass(geo, q_end), p_end)))
            ok = jnp.all(jnp.isfinite(tr.q)) & jnp.all(jnp.isfinite(tr.p))
            return q_end, p_end, tip_pose(plant, q_end), speed, ok

        q1, p1, tip1, speed1, ok1 = run(y0, zero_f, float(t_rest))
        direction = transverse_direction(q1)
        f = force * direction
        _, _, tip2, speed2, ok2 = run((q1, p1), f.astype(dtype), float(t_load))
    else:
        from ._simulate import simulate_closed_loop

        ts1 = jnp.linspace(0.0, t_rest, int(n_save), dtype=dtype)
        tr1 = simulate_closed_loop(plant, ctrl, ts1, y0, rate=0.0, tip_force=zero_f, options=options, throw=False)
        direction = transverse_direction(tr1.q[-1])
        f = force * direction
        ts2 = jnp.linspace(0.0, t_load, int(n_save), dtype=dtype)
        tr2 = simulate_closed_loop(
            plant, ctrl, ts2, (tr1.q[-1], tr1.p[-1]), rate=0.0, tip_force=f.astype(dtype), options=options, throw=False
        )
        tip1, tip2 = tr1.tip[-1], tr2.tip[-1]
        speed1, speed2 = jnp.max(jnp.abs(tr1.q_dot[-1])), jnp.max(jnp.abs(tr2.q_dot[-1]))
        ok1, ok2 = tr1.ok, tr2.ok
    d = direction @ (tip2[:2] - tip1[:2])
    return VirtualStiffness(
        K_T=force / d,
        deflection=d,
        force=f,
        direction=direction,
        tip_rest=tip1,
        tip_loaded=tip2,
        speed_rest=speed1,
        speed_loaded=speed2,
        ok=ok1 & ok2,
    )
