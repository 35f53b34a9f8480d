"""The simultaneous position-and-stiffness PBC law (Sec. 4, Prop. 3) and u >= 0.

The law needs only alpha1, alpha2, g0 and g1 (Sec. 5, item 4): a :class:`Controller`
carries its own copy of them, so the plant it drives can differ from its model.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._checks import check_finite, check_positive
from ._robot import Robot, _as_float_array


class Controller(eqx.Module):
    """Gains, set-point and model of the energy-shaping + damping-injection controller.

    **Fields** (SI units):

    - ``theta_ref``: target common link angle theta_star [rad]; q_star = theta_star 1_n.
    - ``gamma``: energy-shaping gain gamma > 0 [N m/rad] (U_d, eq. (Ud)).
    - ``K_d``: damping-injection gain K_d >= 0 [N m s/rad] (tau_da).
    - ``tau2``: the free stiffening input tau2_star = u2 >= 0 [N].
    - ``alpha1``, ``alpha2``, ``g0``, ``g1_coef``: the controller's model of the robot
      (same meaning as in :class:`Robot`).
    - ``u_max``: upper tension limit [N] (``inf`` = none); the lower limit is 0.
    - ``n``: number of links (static).

    Build it with :meth:`Controller.for_robot` to copy a robot's parameters.
    """

    theta_ref: Float[Array, ""] = eqx.field(converter=_as_float_array)
    gamma: Float[Array, ""] = eqx.field(converter=_as_float_array)
    K_d: Float[Array, ""] = eqx.field(converter=_as_float_array)
    tau2: Float[Array, ""] = eqx.field(converter=_as_float_array)
    alpha1: Float[Array, ""] = eqx.field(converter=_as_float_array)
    alpha2: Float[Array, ""] = eqx.field(converter=_as_float_array)
    g0: Float[Array, ""] = eqx.field(converter=_as_float_array)
    g1_coef: Float[Array, ""] = eqx.field(converter=_as_float_array)
    u_max: Float[Array, ""] = eqx.field(converter=_as_float_array, default=jnp.inf)
    n: int = eqx.field(static=True, default=6)

    def __check_init__(self):
        check_finite("theta_ref", self.theta_ref)
        check_positive("gamma", self.gamma)
        check_positive("K_d", self.K_d, allow_zero=True)
        check_positive("tau2", self.tau2, allow_zero=True)
        for f in ("alpha1", "alpha2", "g0", "g1_coef"):
            check_finite(f, getattr(self, f))
        if not (isinstance(self.n, int) and self.n >= 1):
            raise ValueError(f"n: number of links must be an integer >= 1, got {self.n!r}")

    @classmethod
    def for_robot(
        cls,
        robot: Robot,
        *,
        theta_ref: float,
        gamma: float = 1.0,
        K_d: float = 1.0,
        tau2: float = 0.0,
        u_max: float = jnp.inf,
    ) -> "Controller":
        """A controller whose model (alpha1, alpha2, g0, g1) is copied from ``robot``.

        ``theta_ref`` in rad, ``gamma`` in N m/rad, ``K_d`` in N m s/rad, ``tau2`` in N.
        """
        return cls(
            theta_ref=theta_ref,
            gamma=gamma,
            K_d=K_d,
            tau2=tau2,
            alpha1=robot.alpha1,
            alpha2=robot.alpha2,
            g0=robot.g0,
            g1_coef=robot.g1_coef,
            u_max=u_max,
            n=robot.n,
        )

    @property
    def q_ref(self) -> Float[Array, " n"]:
        """The target configuration q_star = theta_star 1_n [rad]."""
        return self.theta_ref * jnp.ones((self.n,), self.theta_ref.dtype)


class ControlOutput(eqx.Module):
    """What the control law returns for one state.

    - ``u``: applied tensions (u1, u2) [N], clipped to [0, u_max];
    - ``u_raw``: the law's tensions before clipping [N] (may be negative);
    - ``tau``: (tau1, tau2) = T_u u_raw [N];
    - ``saturated``: True when clipping changed ``u_raw``.
    """

    u: Float[Array, " 2"]
    u_raw: Float[Array, " 2"]
    tau: Float[Array, " 2"]
    saturated: Bool[Array, ""]


def _g1(ctrl: Controller, q) -> Float[Array, ""]:
    # The robot measures only theta, so the law evaluates g1 at theta_hat = q_sum / n.
    return ctrl.g1_coef * jnp.sin(jnp.mean(q))


def model_potential_gradient(ctrl: Controller, q: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    """grad U of the controller's model, alpha1 sin(q_sum) 1 + alpha2 q [N m]."""
    q = jnp.asarray(q)
    return ctrl.alpha1 * jnp.sin(jnp.sum(q)) * jnp.ones_like(q) + ctrl.alpha2 * q


def desired_potential(ctrl: Controller, q: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    """U_d(q) = -gamma cos(q_sum - q_sum_star) + alpha2/2 |q - q_star|^2 [J] (eq. (Ud)).

    (Shifted by +gamma so that U_d(q_star) = 0.)
    """
    q = jnp.asarray(q)
    dq = q - ctrl.q_ref
    return ctrl.gamma * (1.0 - jnp.cos(jnp.sum(dq))) + 0.5 * ctrl.alpha2 * jnp.sum(dq**2)


def desired_potential_gradient(ctrl: Controller, q: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    """grad U_d = gamma sin(q_sum - q_sum_star) 1 + alpha2 (q - q_star) [N m]."""
    q = jnp.asarray(q)
    dq = q - ctrl.q_ref
    return ctrl.gamma * jnp.sin(jnp.sum(dq)) * jnp.ones_like(q) + ctrl.alpha2 * dq


def closed_loop_stiffness(ctrl: Controller) -> Float[Array, "n n"]:
    """K_O = gamma 1 1^T + alpha2 I [N m/rad], the Hessian of U_d at q_star (P2, eq. (K_O))."""
    n = ctrl.n
    dtype = ctrl.gamma.dtype
    return ctrl.gamma * jnp.ones((n, n), dtype) + ctrl.alpha2 * jnp.eye(n, dtype=dtype)


def is_globally_convex(ctrl: Controller) -> Bool[Array, ""]:
    """Whether U_d is convex on all of R^n, i.e. n gamma < alpha2.

    Erratum: the paper states gamma < alpha2 (P1, Sec. 5 item 3). The Hessian
    gamma cos(.) 1 1^T + alpha2 I has eigenvalues alpha2 (n-1 times) and
    alpha2 + n gamma cos(.), whose minimum over the cosine is alpha2 - n gamma.
    """
    return ctrl.n * ctrl.gamma < ctrl.alpha2


def control_law(
    ctrl: Controller, q: Float[ArrayLike, " n"], q_dot: Float[ArrayLike, " n"]
) -> ControlOutput:
    """Tensions of the PBC law for the state (q [rad], q_dot [rad/s]) (eqs. (u:control)-(tau:3)).

    tau = tau_es + tau_da + tau_st with, for g = g0 + g1(theta_hat),

    - tau_es = (1/g) G_N^+ (grad U - grad U_d), G_N = 1_n, G_N^+ = 1^T / n,
    - tau_da = -(1/g) K_d 1^T q_dot,
    - tau_st = (-2 g1 / g, 1) tau2_star,

    and u = T_u^-1 tau = (tau1 + tau2, tau2), clipped to [0, u_max] with a flag.

    Erratum: the paper prints tau_es with (grad U_d - grad U); the closed loop
    p_dot = -grad U_d - ... of its proof needs (grad U - grad U_d).

    ``q_dot`` = M^-1 p; on the robot it is a measured or estimated velocity, so the law
    needs no inertia model.
    """
    q = jnp.asarray(q)
    q_dot = jnp.asarray(q_dot)
    g1 = _g1(ctrl, q)
    g = ctrl.g0 + g1
    g = eqx.error_if(g, g == 0, "g0 + g1(theta) = 0: the input matrix is singular (Assumption 4(c))")
    tau_es = jnp.mean(model_potential_gradient(ctrl, q) - desired_potential_gradient(ctrl, q)) / g
    tau_da = -ctrl.K_d * jnp.sum(q_dot) / g
    tau_st = -2.0 * g1 * ctrl.tau2 / g
    tau1 = tau_es + tau_da + tau_st
    tau = jnp.stack([tau1, ctrl.tau2 * jnp.ones_like(tau1)])
    u_raw = jnp.stack([tau[0] + tau[1], tau[1]])
    u = jnp.clip(u_raw, 0.0, ctrl.u_max)
    return ControlOutput(u=u, u_raw=u_raw, tau=tau, saturated=jnp.any(u != u_raw))


def intended_force(
    ctrl: Controller, q: Float[ArrayLike, " n"], q_dot: Float[ArrayLike, " n"]
) -> Float[Array, " n"]:
    """The generalised force the law intends on its own model, G_N (tau_N) [N m].

    G_N tau_N = 1 1^T (grad U - grad U_d)/n - K_d 1 1^T q_dot: with the model's input
    matrix (``input_model="lumped"``) and no clipping, G(q) u equals this exactly.
    """
    q = jnp.asarray(q)
    ones = jnp.ones_like(q)
    shaped = jnp.mean(model_potential_gradient(ctrl, q) - desired_potential_gradient(ctrl, q))
    return (shaped - ctrl.K_d * jnp.sum(jnp.asarray(q_dot))) * ones


@eqx.filter_jit  # one small program, not a dozen op-by-op compilations
def equilibrium_tensions(ctrl: Controller) -> Float[Array, " 2"]:
    """Tensions (u1, u2) [N] that hold q_star at rest (before clipping).

    At q_star: grad U = (alpha1 sin(n theta) + alpha2 theta) 1 = (g0 + g1) tau1 + 2 g1 tau2.
    """
    out = control_law(ctrl, ctrl.q_ref, jnp.zeros((ctrl.n,), ctrl.theta_ref.dtype))
    return out.u_raw


@eqx.filter_jit  # one small program, not a dozen op-by-op compilations
def min_feasible_tau2(ctrl: Controller) -> Float[Array, ""]:
    """The smallest tau2_star [N] for which the equilibrium tensions are >= 0.

    The paper's constraint tau1 >= -tau2 (Remark after eq. (10)) at q_star reads
    u1 = (grad_i U + (g0 - g1) tau2) / (g0 + g1) >= 0; for theta_star > 0 it holds for
    every tau2 >= 0, for theta_star < 0 cable 2 must pull at least this much.
    """
    # u1 at rest is affine in tau2: evaluate the law itself at tau2 = 0 and 1.
    u1_0 = equilibrium_tensions(eqx.tree_at(lambda c: c.tau2, ctrl, jnp.zeros_like(ctrl.tau2)))[0]
    u1_1 = equilibrium_tensions(eqx.tree_at(lambda c: c.tau2, ctrl, jnp.ones_like(ctrl.tau2)))[0]
    slope = u1_1 - u1_0  # (g0 - g1)/(g0 + g1), > 0 while |g1(theta_star)| < g0
    need = jnp.where(slope > 0, -u1_0 / jnp.where(slope > 0, slope, 1.0), jnp.inf)
    return jnp.where(u1_0 >= 0, 0.0, need)


@eqx.filter_jit  # one small program, not a dozen op-by-op compilations
def is_feasible(ctrl: Controller) -> Bool[Array, ""]:
    """Whether q_star is held with 0 <= u <= u_max by this tau2_star (Prop. 2 with u >= 0)."""
    u = equilibrium_tensions(ctrl)
    return jnp.all(u >= 0.0) & jnp.all(u <= ctrl.u_max)
