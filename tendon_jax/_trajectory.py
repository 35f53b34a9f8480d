"""The :class:`Trajectory` of a simulated run: the result type of every single-run simulator.

Its own module (no diffrax) so that the fast schemes (:mod:`tendon_jax._fast_run`) return it
without importing the diffrax core.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int


class Trajectory(eqx.Module):
    """A simulated run, sampled at the requested times.

    - ``ts``: ``(T,)`` times [s];
    - ``q``, ``p``: ``(T, n)`` joint angles [rad] and momenta [kg m^2/s];
    - ``q_dot``: ``(T, n)`` joint velocities [rad/s];
    - ``u``: ``(T, 2)`` applied cable tensions [N] (u >= 0 in closed loop);
    - ``tip``: ``(T, 3)`` tip pose (x [m], y [m], angle [rad]);
    - ``saturated``: ``(T,)`` True where the law's tension was clipped;
    - ``n_saturated``: number of control evaluations that clipped (sampled-data: of
      periods; continuous: of saved samples);
    - ``num_steps``: accepted solver steps in total;
    - ``result``: diffrax result code (0 = success).
    """

    ts: Float[Array, " T"]
    q: Float[Array, "T n"]
    p: Float[Array, "T n"]
    q_dot: Float[Array, "T n"]
    u: Float[Array, "T 2"]
    tip: Float[Array, "T 3"]
    saturated: Bool[Array, " T"]
    n_saturated: Int[Array, ""]
    num_steps: Int[Array, ""]
    result: Int[Array, ""]

    @property
    def theta(self) -> Float[Array, " T"]:
        """Common link angle theta = q_sum / n [rad], what the robot's tracker estimates."""
        return jnp.mean(self.q, axis=-1)

    @property
    def ok(self) -> Bool[Array, ""]:
        """Whether the solve succeeded."""
        return self.result == 0
