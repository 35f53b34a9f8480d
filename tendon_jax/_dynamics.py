"""Port-Hamiltonian vector field (eq. (1)), the Hamiltonian and the passive output."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._robot import (
    Robot,
    input_matrix,
    mass_matrix,
    potential_energy,
    potential_gradient,
    tip_jacobian,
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

    Cheaper and better conditioned than differentiating through the solve.
    """
    v = jnp.asarray(v)
    return -jax.grad(lambda qq: 0.5 * v @ mass_matrix(robot, qq) @ v)(jnp.asarray(q))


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
