"""Port-Hamiltonian vector field (eq. (1)), the Hamiltonian, the passive output, and tip forces.

Tip forces enter eq. (1) as J(q)^T f (the paper's tau_ext = J^T f_ext, eq. (J)). Besides a
constant or time-dependent force, a STATE-dependent one (contact with the environment) is an
:class:`AbstractTipForce`: ``f(t, tip_position, tip_velocity) -> (2,)``, e.g.
:class:`ContactForce` (a compliant wall: a foam block) or :class:`StateTipForce` (any function).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._robot import (
    Robot,
    inertia_weights,
    input_matrix,
    kinetic_force_from_weights,
    potential_energy,
    potential_gradient,
    tip_jacobian,
    tip_pose,
    velocity,
)


def hamiltonian(
    robot: Robot, q: Float[ArrayLike, " n"], p: Float[ArrayLike, " n"]
) -> Float[Array, ""]:
    """Total energy H(q, p) = 1/2 p^T M(q)^-1 p + U(q) [J] (eq. (2))."""
    v = velocity(robot, q, p)
    return 0.5 * jnp.dot(jnp.asarray(p), v) + potential_energy(robot, q)


def kinetic_gradient_q(
    robot: Robot, q: Float[ArrayLike, " n"], v: Float[ArrayLike, " n"]
) -> Float[Array, " n"]:
    """grad_q of 1/2 p^T M(q)^-1 p at fixed p, written with v = M^-1 p: -1/2 v^T (dM/dq) v.

    In closed form (:func:`~tendon_jax._robot.kinetic_force_from_weights`; a test checks it
    against autodiff of 1/2 v^T M(q) v): no solve to differentiate, and a small program.
    """
    return -kinetic_force_from_weights(inertia_weights(robot), q, v)


def generalised_force(
    robot: Robot,
    q: Float[ArrayLike, " n"],
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
    joint_torque: Float[ArrayLike, " n"] | None = None,
) -> Float[Array, " n"]:
    """External generalised force G(q) u + J(q)^T f_tip + tau_ext [N m], shape ``(n,)``.

    ``u`` are the cable tensions [N], ``tip_force`` a world-frame force at the tip [N],
    ``joint_torque`` an optional external torque on the joints [N m].
    """
    force = input_matrix(robot, q) @ jnp.asarray(u)
    if tip_force is not None:
        force = force + tip_jacobian(robot, q).T @ jnp.asarray(tip_force)
    if joint_torque is not None:
        force = force + jnp.asarray(joint_torque)
    return force


def vector_field(
    robot: Robot,
    q: Float[ArrayLike, " n"],
    p: Float[ArrayLike, " n"],
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
    joint_torque: Float[ArrayLike, " n"] | None = None,
) -> tuple[Float[Array, " n"], Float[Array, " n"]]:
    """Port-Hamiltonian dynamics (eq. (1)).

    q_dot = grad_p H, p_dot = -grad_q H - D grad_p H + G(q) u + J(q)^T f_tip + tau_ext.

    Returns ``(q_dot, p_dot)``, each ``(n,)``, in rad/s and N m.
    """
    q = jnp.asarray(q)
    v = velocity(robot, q, p)
    grad_q_h = kinetic_gradient_q(robot, q, v) + potential_gradient(robot, q)
    p_dot = (
        -grad_q_h
        - robot.damping * v
        + generalised_force(robot, q, u, tip_force, joint_torque)
    )
    return v, p_dot


def passive_output(
    robot: Robot, q: Float[ArrayLike, " n"], p: Float[ArrayLike, " n"]
) -> Float[Array, " 2"]:
    """Passive output y = G(q)^T grad_p H [m/s]: dH/dt = -v^T D v + y^T u <= y^T u."""
    return input_matrix(robot, q).T @ velocity(robot, q, p)


def power(
    robot: Robot,
    q: Float[ArrayLike, " n"],
    p: Float[ArrayLike, " n"],
    u: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
    joint_torque: Float[ArrayLike, " n"] | None = None,
) -> Float[Array, ""]:
    """dH/dt along the flow [W], computed from the vector field (for passivity checks)."""
    q_dot, p_dot = vector_field(robot, q, p, u, tip_force, joint_torque)
    gq, gp = jax.grad(hamiltonian, argnums=(1, 2))(robot, q, p)
    return gq @ q_dot + gp @ p_dot


# ---------------------------------------------------------------------------------
# State-dependent tip forces (contact)
# ---------------------------------------------------------------------------------


def _vec2(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _scalar(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


class AbstractTipForce(eqx.Module):
    """A state-dependent world-frame tip force f(t, x, x_dot) [N], shape ``(2,)``.

    Subclasses implement ``__call__(t, tip_position, tip_velocity)``: time ``t`` [s], the
    tip position ``x`` ``(2,)`` [m] and velocity ``x_dot = J(q) q_dot`` ``(2,)`` [m/s].
    Pass an instance as ``tip_force`` to :func:`~tendon_jax.simulate_open_loop` or
    :func:`~tendon_jax.simulate_closed_loop` (continuous and sampled-data): the solver
    evaluates it at every stage from the current state, and it enters eq. (1) as
    J(q)^T f. A plain callable is taken as time-only ``t -> (2,)``: wrap a state-dependent
    function in :class:`StateTipForce`.
    """

    @abc.abstractmethod
    def __call__(
        self, t: Float[ArrayLike, ""], tip_position: Float[Array, " 2"], tip_velocity: Float[Array, " 2"]
    ) -> Float[Array, " 2"]:
        raise NotImplementedError

    def energy(self, tip_position: Float[ArrayLike, " 2"]) -> Float[Array, ""]:
        """Stored potential energy [J] of the conservative part at ``tip_position`` (default 0)."""
        return jnp.zeros((), jnp.result_type(float))


class StateTipForce(AbstractTipForce):
    """Any function ``fn(t, tip_position, tip_velocity) -> (2,)`` [N] as a tip force.

    ``fn`` should be a pure jax function (an ``equinox.Partial`` to carry arrays that may
    change without a retrace).
    """

    fn: Callable[..., Any]

    def __call__(self, t, tip_position, tip_velocity):
        return jnp.asarray(self.fn(t, tip_position, tip_velocity))


class ContactForce(AbstractTipForce):
    """A compliant wall (a foam block): a spring-damper normal to a plane, active only in contact.

    The wall's surface passes through ``wall_point`` ``(2,)`` [m] with outward unit
    ``normal`` ``(2,)`` (pointing into free space: normalised on construction). For a tip
    at x with velocity x_dot, the penetration is delta = (wall_point - x) . normal [m]
    and its rate delta_dot = -x_dot . normal [m/s]; the force on the tip is

        f = max(k delta + d delta_dot, 0) normal    if delta > 0,    0 otherwise,

    with ``stiffness`` k [N/m] and ``damping`` d [N s/m] (a Kelvin-Voigt contact). The
    ``max(., 0)``: a foam can push but not pull, so on a fast release the damper does not
    glue the tip to the wall. No tangential (friction) force. The force is continuous in
    x for d = 0 and has a kink at delta = 0 (adaptive implicit solvers such as the
    default Kvaerno5 reject and shorten the steps across it; a fixed-step solver
    integrates across it to first order).

    With d = 0 it is conservative, with potential :meth:`energy` = k max(delta, 0)^2 / 2;
    with d > 0 it dissipates (d delta_dot^2 >= 0 while in contact).
    """

    wall_point: Float[Array, " 2"]
    normal: Float[Array, " 2"]
    stiffness: Float[Array, ""]
    damping: Float[Array, ""]

    def __init__(self, wall_point, normal, stiffness, damping=0.0):
        """``wall_point`` (2,) [m], ``normal`` (2,) (any length > 0), ``stiffness`` k [N/m], ``damping`` d [N s/m]."""
        normal = _vec2(normal)
        if not isinstance(normal, jax.core.Tracer):
            import numpy as np

            nrm = np.asarray(normal)
            if nrm.shape != (2,) or not np.all(np.isfinite(nrm)) or np.linalg.norm(nrm) == 0:
                raise ValueError(f"normal: expected a finite non-zero (2,) vector, got {nrm!r}")
        self.wall_point = _vec2(wall_point)
        self.normal = normal / jnp.linalg.norm(normal)
        self.stiffness = _scalar(stiffness)
        self.damping = _scalar(damping)

    def __check_init__(self):
        from ._checks import check_positive

        if self.wall_point.shape != (2,):
            raise ValueError(f"wall_point: expected shape (2,) [m], got {self.wall_point.shape}")
        check_positive("stiffness", self.stiffness, allow_zero=True)
        check_positive("damping", self.damping, allow_zero=True)

    def penetration(self, tip_position: Float[ArrayLike, "... 2"]) -> Float[Array, "..."]:
        """Signed penetration delta = (wall_point - x) . normal [m]: > 0 inside the wall."""
        return (self.wall_point - jnp.asarray(tip_position)) @ self.normal

    def __call__(self, t, tip_position, tip_velocity):
        delta = self.penetration(tip_position)
        rate = -jnp.asarray(tip_velocity) @ self.normal
        push = jnp.maximum(self.stiffness * delta + self.damping * rate, 0.0)
        return jnp.where(delta > 0, push, 0.0) * self.normal

    def energy(self, tip_position):
        """k max(delta, 0)^2 / 2 [J]: the potential of the spring part."""
        delta = jnp.maximum(self.penetration(tip_position), 0.0)
        return 0.5 * self.stiffness * delta**2


def tip_force_at(
    robot: Robot,
    tip_force: "Float[ArrayLike, ' 2'] | Callable | AbstractTipForce | None",
    t: Float[ArrayLike, ""],
    q: Float[ArrayLike, " n"],
    q_dot: Float[ArrayLike, " n"],
) -> Float[Array, " 2"] | None:
    """The world-frame tip force [N] ``(2,)`` at time ``t`` [s] and state (q [rad], q_dot [rad/s]).

    ``tip_force`` is ``None`` (returns ``None``), a constant ``(2,)``, a time function
    ``t -> (2,)``, or an :class:`AbstractTipForce` evaluated at the tip position
    (:func:`~tendon_jax.tip_pose`) and velocity J(q) q_dot (:func:`~tendon_jax.tip_jacobian`).
    """
    if tip_force is None:
        return None
    if isinstance(tip_force, AbstractTipForce):
        q = jnp.asarray(q)
        x = tip_pose(robot, q)[:2]
        x_dot = tip_jacobian(robot, q) @ jnp.asarray(q_dot)
        return jnp.asarray(tip_force(t, x, x_dot))
    if callable(tip_force):
        return jnp.asarray(tip_force(t))
    return jnp.asarray(tip_force)
