"""Diffrax simulation: open loop, closed loop (continuous), and sampled-data (ZOH).

The equations are stiff: with the paper's geometry, lumped masses and light joint
damping the linearised closed loop has eigenvalues from about -1e6 to -1 and M(q) has
eigenvalues spanning four orders of magnitude. Explicit Runge-Kutta needs ~1e6 steps
for a 10 s run; the default here is the L-stable implicit ESDIRK ``Kvaerno5`` with a
PID step-size controller (~100 steps per run). Any diffrax solver can be passed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._checks import check_choice, check_positive
from ._control import Controller, control_law
from ._dynamics import AbstractTipForce, tip_force_at, vector_field
from ._robot import Robot, mass_matrix, momentum, tip_pose, velocity
from ._trajectory import Trajectory as Trajectory

#: How many times each jitted simulation core was traced (a diagnostic for retracing).
TRACE_COUNT = {"continuous": 0, "sampled": 0, "open_loop": 0}

Forcing = Float[ArrayLike, " k"] | Callable[[Any], Float[Array, " k"]] | None
#: A tip force: constant ``(2,)``, ``t -> (2,)``, or state-dependent (:class:`AbstractTipForce`).
TipForce = Forcing | AbstractTipForce


class _CarryDt(diffrax.AbstractAdaptiveStepSizeController):
    """A PID controller that also reports the step size it would take next.

    The sampled-data loop passes that step size and the PID state to the next
    period's solve, instead of restarting the step size search every period.
    """

    inner: diffrax.PIDController
    rtol: Any
    atol: Any
    norm: Callable = eqx.field(static=True)

    def wrap(self, direction):
        return _CarryDt(self.inner.wrap(direction), self.rtol, self.atol, self.norm)

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        tnext, state = self.inner.init(terms, t0, t1, y0, dt0, args, func, error_order)
        state = jtu.tree_map(jnp.asarray, state)
        return tnext, (state, jnp.asarray(tnext - t0))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, state):
        inner_state, proposed = state
        keep, nt0, nt1, made_jump, inner_state, result = self.inner.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, inner_state
        )
        inner_state = jtu.tree_map(jnp.asarray, inner_state)
        new = nt1 - nt0
        # A step truncated to hit the end of the interval proposes a step from its
        # truncated length; keep the longer, untruncated proposal in that case.
        truncated = keep & (t1 - t0 < proposed * (1 - 1e-6))
        new = jnp.where(truncated, jnp.maximum(new, proposed), new)
        return keep, nt0, nt1, made_jump, (inner_state, new), result


class SolverOptions(eqx.Module):
    """How to integrate: solver, tolerances, step size control.

    - ``solver``: any diffrax solver (default ``Kvaerno5()``);
    - ``rtol``, ``atol``: tolerances of the PID step-size controller (and of the
      implicit solver's Newton iteration); stored as (weakly typed) arrays, so another value
      runs the same compiled solve. Like any module with array fields, ``SolverOptions`` is
      then not hashable: pass it to ``jax.jit`` as an ordinary argument (or through
      ``eqx.filter_jit``), not as a static one;
    - ``dt0``: first step [s] (default 1e-4; the PID grows it by up to 10x per step).
      ``None`` lets diffrax choose, but its automatic choice has NaN derivatives when
      started from rest (q = p = 0), which breaks ``jax.grad``/``jvp`` through the solve;
    - ``fixed_step``: if set, a constant step [s] instead of adaptive steps;
    - ``max_steps``: the solve fails beyond this many steps (per control period in
      sampled-data mode);
    - ``adjoint``: the diffrax adjoint (default ``RecursiveCheckpointAdjoint``; use
      ``diffrax.ForwardMode()`` for forward-mode derivatives).
    - ``carry_step_size``: sampled-data only: start each control period with the step
      size and PID state the previous one ended with (default). ``False`` restarts the
      step size search every period (for comparison; much slower on stiff plants).
    """

    solver: Any = eqx.field(default_factory=diffrax.Kvaerno5)
    # arrays (weakly typed, so a float32 solve stays float32): another tolerance is another value
    # of the same compiled program, not a program of its own
    rtol: float = eqx.field(default=1e-6, converter=jnp.asarray)
    atol: float = eqx.field(default=1e-9, converter=jnp.asarray)
    dt0: float | None = 1e-4
    fixed_step: float | None = None
    max_steps: int = eqx.field(static=True, default=100_000)
    adjoint: Any = eqx.field(default_factory=diffrax.RecursiveCheckpointAdjoint)
    carry_step_size: bool = eqx.field(static=True, default=True)

    @classmethod
    def for_float32(cls, step: float = 1e-3) -> "SolverOptions":
        """Settings that work in float32: L-stable implicit Euler with full Newton, fixed step.

        The adaptive ESDIRK default does not finish in float32 on this stiff model (the
        float32 rounding of M^-1 p, ~1e-4 relative, keeps its error estimate above any
        useful tolerance and the step size collapses). Implicit Euler at 1 ms with a
        Newton tolerance of 1e-3 stays within ~2e-5 rad of the float64 solution over 3 s
        (measured for the paper's robot at theta* = 5 deg).
        """
        newton = optx.Newton(rtol=1e-3, atol=1e-4)
        return cls(solver=diffrax.ImplicitEuler(root_finder=newton), fixed_step=step)

    def controller(self):
        if self.fixed_step is not None:
            return diffrax.ConstantStepSize()
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)

    def first_step(self):
        return self.fixed_step if self.fixed_step is not None else self.dt0


def _eval_forcing(f: Forcing, t):
    if f is None:
        return None
    if callable(f):
        return jnp.asarray(f(t))
    return jnp.asarray(f)


def _initial_state(robot: Robot, y0, dtype):
    n = robot.n
    if y0 is None:
        return jnp.zeros((n,), dtype), jnp.zeros((n,), dtype)
    q0, p0 = y0
    q0 = jnp.broadcast_to(jnp.asarray(q0, dtype), (n,))
    p0 = jnp.broadcast_to(jnp.asarray(p0, dtype), (n,))
    return q0, p0


def _check_ts(ts):
    ts = jnp.asarray(ts)
    if ts.ndim != 1 or ts.shape[0] < 1:
        raise ValueError(f"ts: expected a 1-d array of save times, got shape {ts.shape}")
    if not isinstance(ts, jax.core.Tracer):
        import numpy as np

        t = np.asarray(ts)
        if not np.all(np.isfinite(t)):
            raise ValueError("ts: save times must be finite")
        if np.any(np.diff(t) < 0):
            raise ValueError("ts: save times must be non-decreasing")
    return ts


def _finish(robot, ts, ys, u, saturated, n_saturated, num_steps, result):
    q, p = ys
    q_dot = jax.vmap(velocity, in_axes=(None, 0, 0))(robot, q, p)
    tip = jax.vmap(tip_pose, in_axes=(None, 0))(robot, q)
    return Trajectory(
        ts=ts,
        q=q,
        p=p,
        q_dot=q_dot,
        u=u,
        tip=tip,
        saturated=saturated,
        n_saturated=jnp.asarray(n_saturated, jnp.int32),
        num_steps=jnp.asarray(num_steps, jnp.int32),
        result=jnp.asarray(result, jnp.int32),
    )


def momentum_scale(robot: Robot) -> Float[Array, ""]:
    """Typical inertia [kg m^2]: the mean diagonal of M(0).

    The solvers integrate (q, p / momentum_scale) so that both halves of the state have
    comparable magnitudes (p itself is ~1e-4 of q here): one scalar atol then means
    the same for both, which float32 needs and which steadies the step control.
    """
    return jnp.mean(jnp.diagonal(mass_matrix(robot, jnp.zeros((robot.n,), robot.masses.dtype))))


def _scaled_field(plant, scale, tip_force, joint_torque):
    """The vector field in the scaled state (q, p / scale), for tensions u = u_of(t, q, p).

    A state-dependent ``tip_force`` (:class:`AbstractTipForce`) is evaluated here, at
    every solver stage, from the current tip position and velocity.
    """

    def field(t, y, u_of):
        q, pt = y
        p = scale * pt
        if isinstance(tip_force, AbstractTipForce):
            f_tip = tip_force_at(plant, tip_force, t, q, velocity(plant, q, p))
        else:
            f_tip = _eval_forcing(tip_force, t)
        q_dot, p_dot = vector_field(plant, q, p, u_of(t, q, p), f_tip, _eval_forcing(joint_torque, t))
        return q_dot, p_dot / scale

    return field


def _solve(plant, u_of, tip_force, joint_torque, ts, y0, options: SolverOptions, throw):
    """Solve with the scaled state; returns (sol, (q, p)) with p unscaled."""
    scale = momentum_scale(plant)
    field = _scaled_field(plant, scale, tip_force, joint_torque)

    def rhs(t, y, args):
        return field(t, y, u_of)

    y0 = (y0[0], y0[1] / scale)

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        options.solver,
        ts[0],
        ts[-1],
        options.first_step(),
        y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=options.controller(),
        adjoint=options.adjoint,
        max_steps=options.max_steps,
        throw=throw,
    )
    q, pt = sol.ys
    return sol, (q, scale * pt)


@eqx.filter_jit
def simulate_open_loop(
    plant: Robot,
    u: Forcing,
    ts: Float[ArrayLike, " T"],
    y0: tuple[ArrayLike, ArrayLike] | None = None,
    *,
    tip_force: TipForce = None,
    joint_torque: Forcing = None,
    options: SolverOptions = SolverOptions(),
    throw: bool = True,
) -> Trajectory:
    """Simulate the robot under given cable tensions (open loop).

    **Arguments:**

    - ``plant``: the robot.
    - ``u``: tensions [N]: a constant ``(2,)`` array, or a function ``t -> (2,)``
      (see :func:`interpolate_tensions` for recorded tensions).
    - ``ts``: ``(T,)`` save times [s]; the run starts at ``ts[0]``.
    - ``y0``: initial ``(q, p)``; default rest at q = 0.
    - ``tip_force``: world-frame tip force [N]: ``(2,)``, ``t -> (2,)``, or a
      state-dependent :class:`~tendon_jax.AbstractTipForce` ``f(t, x, x_dot)`` (e.g.
      :class:`~tendon_jax.ContactForce`), evaluated at every solver stage from the tip
      position x and velocity x_dot = J(q) q_dot; :func:`tip_force_history` recovers it
      along the result.
    - ``joint_torque``: external joint torque [N m], ``(n,)`` or ``t -> (n,)``.
    - ``options``: :class:`SolverOptions`.

    Returns a :class:`Trajectory`; ``saturated`` is all False.
    """
    TRACE_COUNT["open_loop"] += 1
    ts = _check_ts(ts)
    dtype = jnp.result_type(ts.dtype, float)
    y0 = _initial_state(plant, y0, dtype)

    def u_of(t, q, p):
        return _eval_forcing(u, t) * jnp.ones((2,), dtype)

    sol, ys = _solve(plant, u_of, tip_force, joint_torque, ts, y0, options, throw)
    us = jax.vmap(lambda t: u_of(t, None, None))(ts)
    sat = jnp.zeros(ts.shape, bool)
    return _finish(plant, ts, ys, us, sat, 0, sol.stats["num_accepted_steps"], sol.result._value)


def interpolate_tensions(
    times: Float[ArrayLike, " K"], tensions: Float[ArrayLike, "K 2"]
) -> Callable[[Any], Float[Array, " 2"]]:
    """A function t -> u(t) interpolating recorded tensions linearly (held at the ends).

    ``times`` [s] increasing, ``tensions`` ``(K, 2)`` [N].
    """
    times = jnp.asarray(times)
    tensions = jnp.asarray(tensions)
    if tensions.ndim != 2 or tensions.shape[1] != 2 or tensions.shape[0] != times.shape[0]:
        raise ValueError(
            f"tensions: expected shape ({times.shape[0]}, 2) to match times, got {tensions.shape}"
        )

    return eqx.Partial(_interp_tensions, times=times, tensions=tensions)


def _interp_tensions(t, times, tensions):
    return jnp.stack([jnp.interp(t, times, tensions[:, i]) for i in range(2)])


Velocity = Literal["true", "finite_difference"]


def simulate_closed_loop(
    plant: Robot,
    controller: Controller,
    ts: Float[ArrayLike, " T"],
    y0: tuple[ArrayLike, ArrayLike] | None = None,
    *,
    rate: float = 0.0,
    tip_force: TipForce = None,
    joint_torque: Forcing = None,
    noise_std: float = 0.0,
    key: PRNGKeyArray | None = None,
    delay: bool = False,
    velocity_estimate: Velocity = "true",
    options: SolverOptions = SolverOptions(),
    throw: bool = True,
) -> Trajectory:
    """Simulate the robot under the PBC law, continuously or as a sampled-data loop.

    **Arguments:**

    - ``plant``: the robot being driven (its parameters may differ from the
      controller's model: the robot is never the model).
    - ``controller``: the :class:`Controller` (gains, set-point, model).
    - ``ts``: ``(T,)`` save times [s]; the run starts at ``ts[0]``.
    - ``y0``: initial ``(q, p)``; default rest at q = 0.
    - ``rate``: control rate [Hz]. ``0`` evaluates the law continuously inside the
      solver; ``> 0`` runs it every ``1/rate`` s with a zero-order hold (the paper's
      robot: ~20 Hz), carrying the solver's step size and PID state across periods.
    - ``tip_force``, ``joint_torque``: disturbances as in :func:`simulate_open_loop`;
      a state-dependent tip force (contact) acts on the plant continuously, also inside
      the sampled-data periods (the law sees only the measured theta, as on the robot).
    - ``noise_std``: std of white measurement noise on theta [rad] (sampled-data only;
      the law sees q + eps 1, as on the robot where q = theta 1 is estimated).
    - ``key``: PRNG key for the noise (required when ``noise_std > 0``).
    - ``delay``: apply each command one period late (sampled-data only).
    - ``velocity_estimate``: ``"true"`` (the plant's q_dot) or ``"finite_difference"``
      of the measured theta, as on the robot (sampled-data only).
    - ``options``: :class:`SolverOptions` (with ``rate > 0``, ``max_steps`` is per period).

    Returns a :class:`Trajectory`. Tensions are clipped to [0, u_max] and every clip is
    flagged in ``saturated`` / counted in ``n_saturated``: never a silent negative tension.
    """
    # the save times as given (a host array stays concrete even when this runs under jit,
    # where jnp.asarray of it is traced): the number of control periods is read from it
    ts_host = None if isinstance(ts, jax.core.Tracer) else ts
    ts = _check_ts(ts)
    check_positive("rate", rate, allow_zero=True)
    check_positive("noise_std", noise_std, allow_zero=True)
    check_choice("velocity_estimate", velocity_estimate, ("true", "finite_difference"))
    if controller.n != plant.n:
        raise ValueError(f"controller.n: the controller is for {controller.n} links, the plant has {plant.n}")
    dtype = jnp.result_type(ts.dtype, float)
    y0 = _initial_state(plant, y0, dtype)
    if rate == 0:
        return _continuous(plant, controller, ts, y0, tip_force, joint_torque, options, throw)
    if noise_std > 0 and key is None:
        raise ValueError("key: a PRNG key is required when noise_std > 0")
    if ts_host is None:
        raise ValueError(
            "ts: sampled-data simulation needs concrete save times (the number of control "
            "periods is structural); close over ts instead of passing it as a traced argument"
        )
    import numpy as np

    t_host = np.asarray(ts_host, dtype=float)
    n_periods = max(1, int(math.ceil(float(t_host[-1] - t_host[0]) * rate - 1e-9)))
    return _sampled(
        plant, controller, ts, y0, tip_force, joint_torque, noise_std, key, options,
        rate=float(rate), n_periods=n_periods, delay=bool(delay),
        velocity_estimate=velocity_estimate, throw=throw,
    )


@eqx.filter_jit
def _continuous(plant, controller, ts, y0, tip_force, joint_torque, options, throw):
    TRACE_COUNT["continuous"] += 1
    def u_of(t, q, p):
        return control_law(controller, q, velocity(plant, q, p)).u

    sol, ys = _solve(plant, u_of, tip_force, joint_torque, ts, y0, options, throw)
    q, p = ys
    outs = jax.vmap(lambda qq, pp: control_law(controller, qq, velocity(plant, qq, pp)))(q, p)
    return _finish(
        plant, ts, ys, outs.u, outs.saturated, jnp.sum(outs.saturated),
        sol.stats["num_accepted_steps"], sol.result._value,
    )


@eqx.filter_jit
def _sampled(plant, controller, ts, y0, tip_force, joint_torque, noise_std, key, options, *,
             rate, n_periods, delay, velocity_estimate, throw):
    TRACE_COUNT["sampled"] += 1
    period = 1.0 / rate
    t0 = ts[0]
    dtype = ts.dtype
    n = plant.n
    if key is None:
        key = jax.random.PRNGKey(0)
    noise = noise_std * jax.random.normal(key, (n_periods,), dtype)

    adaptive = options.fixed_step is None
    if adaptive:
        step_ctrl = _CarryDt(
            diffrax.PIDController(rtol=options.rtol, atol=options.atol),
            options.rtol, options.atol, optx.rms_norm,
        )
    else:
        step_ctrl = diffrax.ConstantStepSize()

    scale = momentum_scale(plant)

    field = _scaled_field(plant, scale, tip_force, joint_torque)

    def rhs(t, y, u):  # u: the tension held over this period
        return field(t, y, lambda t_, q_, p_: u)

    y0 = (y0[0], y0[1] / scale)
    term = diffrax.ODETerm(rhs)
    dt_init = options.first_step() if options.first_step() is not None else min(1e-4, period)

    def solve_period(tk, tk1, y, u, dt0, cstate):
        saveat = diffrax.SaveAt(ts=jnp.clip(ts, tk, tk1), t1=True, controller_state=adaptive)
        sol = diffrax.diffeqsolve(
            term, options.solver, tk, tk1, dt0, y, args=u, saveat=saveat,
            stepsize_controller=step_ctrl, adjoint=options.adjoint,
            max_steps=options.max_steps, throw=throw, controller_state=cstate,
        )
        return sol

    # Initial controller state from a first (traced, cheap) init call.
    if adaptive:
        _, cstate0 = step_ctrl.wrap(1).init(
            term, t0, t0 + period, y0, dt_init, jnp.zeros(2, dtype), options.solver.func, 5
        )
        cstate0 = (cstate0[0], jnp.asarray(dt_init, dtype))
    else:
        cstate0 = None

    theta0 = jnp.mean(y0[0])
    zeros_t = jnp.zeros(ts.shape, dtype)
    carry0 = dict(
        y=y0,
        u_prev=jnp.zeros((2,), dtype),
        sat_prev=jnp.asarray(False),
        theta_prev=theta0,
        dt=jnp.asarray(dt_init, dtype),
        cstate=cstate0,
        q_buf=jnp.zeros(ts.shape + (n,), dtype),
        p_buf=jnp.zeros(ts.shape + (n,), dtype),
        u_buf=jnp.zeros(ts.shape + (2,), dtype),
        sat_buf=zeros_t.astype(bool),
        n_sat=jnp.asarray(0, jnp.int32),
        n_steps=jnp.asarray(0, jnp.int32),
        result=jnp.asarray(0, jnp.int32),
    )

    def body(carry, k):
        tk = t0 + k * period
        tk1 = jnp.minimum(t0 + (k + 1) * period, ts[-1])
        q, pt = carry["y"]
        p = scale * pt
        eps = noise[k]
        q_meas = q + eps
        theta_meas = jnp.mean(q_meas)
        if velocity_estimate == "true":
            q_dot_meas = velocity(plant, q, p)
        else:
            q_dot_meas = jnp.where(k == 0, 0.0, (theta_meas - carry["theta_prev"]) / period) * jnp.ones(n, dtype)
        out = control_law(controller, q_meas, q_dot_meas)
        if delay:
            u_apply = jnp.where(k == 0, out.u, carry["u_prev"])
            sat_apply = jnp.where(k == 0, out.saturated, carry["sat_prev"])
        else:
            u_apply, sat_apply = out.u, out.saturated
        dt0 = carry["dt"] if adaptive else options.fixed_step
        sol = solve_period(tk, tk1, carry["y"], u_apply, dt0, carry["cstate"])
        qs, ps = sol.ys
        last = k == n_periods - 1
        mask = (ts >= tk) & ((ts < tk1) | last)
        new = dict(carry)
        new["q_buf"] = jnp.where(mask[:, None], qs[:-1], carry["q_buf"])
        new["p_buf"] = jnp.where(mask[:, None], scale * ps[:-1], carry["p_buf"])
        new["u_buf"] = jnp.where(mask[:, None], u_apply, carry["u_buf"])
        new["sat_buf"] = jnp.where(mask, sat_apply, carry["sat_buf"])
        new["y"] = (qs[-1], ps[-1])
        new["u_prev"] = out.u
        new["sat_prev"] = out.saturated
        new["theta_prev"] = theta_meas
        new["n_sat"] = carry["n_sat"] + sat_apply.astype(jnp.int32)
        new["n_steps"] = carry["n_steps"] + sol.stats["num_accepted_steps"].astype(jnp.int32)
        new["result"] = jnp.maximum(carry["result"], sol.result._value.astype(jnp.int32))
        if adaptive and options.carry_step_size:
            new["cstate"] = sol.controller_state
            new["dt"] = jnp.minimum(sol.controller_state[1], period)
        return new, None

    final, _ = jax.lax.scan(body, carry0, jnp.arange(n_periods))
    return _finish(
        plant, ts, (final["q_buf"], final["p_buf"]), final["u_buf"], final["sat_buf"],
        final["n_sat"], final["n_steps"], final["result"],
    )


def tip_force_history(
    robot: Robot, tip_force: TipForce, trajectory: Trajectory
) -> Float[Array, "T 2"]:
    """The world-frame tip force [N] ``(T, 2)`` that acted along a simulated ``trajectory``.

    ``tip_force`` as passed to the simulation (``None`` gives zeros); ``robot`` is the
    plant. For a :class:`~tendon_jax.ContactForce` this is the contact force at each save
    time, from the saved q and q_dot.
    """
    ts, q, q_dot = trajectory.ts, trajectory.q, trajectory.q_dot
    if tip_force is None:
        return jnp.zeros(ts.shape + (2,), q.dtype)
    f = jax.vmap(lambda t, qq, vv: tip_force_at(robot, tip_force, t, qq, vv))(ts, q, q_dot)
    return jnp.broadcast_to(f, ts.shape + (2,))


def initial_state(
    robot: Robot, q: Float[ArrayLike, " n"] | float = 0.0, q_dot: Float[ArrayLike, " n"] | float = 0.0
) -> tuple[Float[Array, " n"], Float[Array, " n"]]:
    """The state ``(q, p)`` for joint angles ``q`` [rad] and velocities ``q_dot`` [rad/s].

    Scalars broadcast to all links.
    """
    q = jnp.broadcast_to(jnp.asarray(q, float), (robot.n,))
    q_dot = jnp.broadcast_to(jnp.asarray(q_dot, float), (robot.n,))
    return q, momentum(robot, q, q_dot)
