"""The rig plant: length-driven, elastic, unilateral cables (what the real robot commands).

The paper's plant (:class:`~tendon_jax.Robot` with ``u`` as input) takes cable *tensions*.
The rig does not: in closed loop "we removed force sensors on the platform and directly
regulated the cable lengths" (Sec. 6). Its input is a commanded cable length per drive
(a motor position), the motor follows it with a lag, and each cable between spool and
robot is an elastic, one-sided spring whose stretch depends on the configuration:

    s_j(q, L_j) = Lambda_j + dP_j(q) - L_j                       (stretch [m])
    u_j        = u_floor + k_j w softplus(s_j / w)                (tension [N] >= u_floor)

``dP_j(q)`` is the change of the cable's path length with the configuration. Virtual work
ties it to the input matrix: a tension u_j does work -u_j dP_j, so

    d P_j / d q = -G_j(q)                                         (tested)

which integrates in closed form for both input models of :class:`~tendon_jax.Robot`.
``Lambda_j`` is the commanded length at which cable j is just taut at q = 0, ``w`` the
width of the knee (the slack/taut transition is a C-infinity softplus, so the model stays
differentiable), ``u_floor`` the residual tension that the calibration shows in the
lengthened cable (1.5-2.2 N whatever its length: the slack branch).

The calibration's two branches are therefore *outputs* of this model: drive both lengths,
solve the statics, read the tensions (:func:`static_tensions`).

Candidate extra (kept because the held-out error supports it, see ``experiments/rig_model.py``):
``sigma``, a pre-sliding (Dahl-type, small-displacement) joint friction whose stiffness is
proportional to the cable load: each joint resists a small displacement from where it
stuck with sigma (u1 + u2) [N m/rad]. It enters the small-displacement stiffness (the
paper's stiffness protocols push the tip by a small delta_x); it does not move a static
equilibrium and is not in the dynamic solves (see :func:`rig_joint_stiffness`).

Everything here is a pure function of equinox modules: jit, vmap and grad go through.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import check_finite, check_positive
from ._control import ControlOutput, Controller, _g1, control_law
from ._robot import Robot, _as_float_array, tip_jacobian
from ._fast import ros2_step_fast
from ._stiffness import open_loop_static_force, transverse_direction

#: The paper's controller turned its tensions into lengths with its own Hooke fits (Sec. 6.1,
#: fig. lvsf): tau1 = -0.2238 dL + 0.5622 (dL = L1 - L2 in the data's labels) and the taut
#: cable's 0.4364 N/mm. Checked against the runs: the difference law reproduces the recorded
#: L1 - L2 from the law's tensions (computed from the recorded theta, one period late) to
#: 0.03 mm rms (runs with K_d <= 0.1).
PAPER_DIFF_SLOPE = 223.8  # N/m
PAPER_DIFF_OFFSET = 0.5622  # N
PAPER_TAUT_SLOPE = 436.4  # N/m


class LengthCommand(eqx.Module):
    """How a controller turns its tensions into commanded cable lengths (its calibration).

    Model labels (cable 1 bends towards +theta and is the shortened one):

        L1 = L_taut0 - u1 / k_taut
        L2 = L1 + (u1 - u2 + b_diff) / k_diff

    **Fields**: ``k_taut`` [N/m], ``L_taut0`` [m] (the taut cable's length at zero commanded
    tension), ``k_diff`` [N/m], ``b_diff`` [N]. :meth:`paper` gives the paper's law, whose
    ``L_taut0`` is read back from the bundled runs (:func:`tendon_jax.fit_rig_controller`).
    """

    k_taut: Float[Array, ""] = eqx.field(converter=_as_float_array)
    L_taut0: Float[Array, ""] = eqx.field(converter=_as_float_array)
    k_diff: Float[Array, ""] = eqx.field(converter=_as_float_array)
    b_diff: Float[Array, ""] = eqx.field(converter=_as_float_array)

    def __check_init__(self):
        check_positive("k_taut", self.k_taut)
        check_positive("k_diff", self.k_diff)
        check_finite("L_taut0", self.L_taut0)
        check_finite("b_diff", self.b_diff)

    @classmethod
    def paper(cls, L_taut0: float = 0.2492) -> "LengthCommand":
        """The paper's tension -> length law (its two Hooke fits); ``L_taut0`` [m]."""
        return cls(k_taut=PAPER_TAUT_SLOPE, L_taut0=L_taut0, k_diff=PAPER_DIFF_SLOPE, b_diff=PAPER_DIFF_OFFSET)

    def lengths(self, u: Float[ArrayLike, "... 2"], u_taut=None) -> Float[Array, "... 2"]:
        """Commanded lengths (L1, L2) [m] for tensions ``u`` [N] (model labels).

        ``u_taut`` [N]: the tension that sets the taut cable's length L1 (default ``u[..., 0]``);
        the difference L2 - L1 always follows ``u``. The bundled runs' controller fed its taut
        cable the law's tension without the damping term (see :class:`Estimator`).
        """
        u = jnp.asarray(u)
        ut = u[..., 0] if u_taut is None else jnp.asarray(u_taut)
        l1 = self.L_taut0 - ut / self.k_taut
        l2 = l1 + (u[..., 0] - u[..., 1] + self.b_diff) / self.k_diff
        return jnp.stack([l1, l2], axis=-1)


def _static_number(x):
    # a number (Python, numpy or a concrete 0-d array) as a float for a static field; anything else
    # is left as given for __check_init__ to refuse with the field's name
    if isinstance(x, bool):
        return x
    try:
        return float(x) if np.ndim(x) == 0 else x
    except (TypeError, ValueError, jax.errors.ConcretizationTypeError):
        return x


#: the largest :attr:`RigPlant.command_lead` accepted [samples]
MAX_COMMAND_LEAD = 64


def is_lead(k, hi: int | None = MAX_COMMAND_LEAD) -> bool:
    """Whether ``k`` is a command lead [samples]: an integer (Python or numpy, not a bool) in 0 ..
    ``hi`` (``None``: no upper bound); the one test behind every lead argument."""
    return isinstance(k, (int, np.integer)) and not isinstance(k, bool) and 0 <= k and (hi is None or k <= hi)


def _static_int(x):
    # a numpy integer as a Python int for a static field; anything else left for __check_init__
    return int(x) if isinstance(x, np.integer) else x


class RigPlant(eqx.Module):
    """The robot as the rig drives it: mechanics plus length-driven elastic unilateral cables.

    **Fields** (SI):

    - ``robot``: the mechanics and the routing (:class:`~tendon_jax.Robot`: M(q), U(q), D,
      and G(q), whose ``g0``/``g1_coef`` are now physical lever arms in metres, since the
      cables' stretch fixes the scale);
    - ``k_cable``: ``(2,)`` series stiffness of each cable (cable + spine compression) [N/m];
    - ``taut_length``: ``(2,)`` Lambda_j, commanded length at which cable j is just taut at q = 0 [m];
    - ``u_floor``: residual tension of a slack cable [N];
    - ``sigma``: pre-sliding joint-friction stiffness per newton of total cable load [N m/rad/N];
    - ``motor_lag``: first-order time constant of the drives' position loop [s];
    - ``knee``: width w of the slack/taut transition [m] (a softplus knee: 0.2 mm is a sharp
      one-sided spring; a wider knee is a progressive cable, soft at low tension); one value for
      both cables, or ``(2,)``, one per cable;
    - ``k_progressive``: the taut branch's stiffening with stretch [N/m^2]: the tension is
      u_floor + k e + k_progressive e^2 / 2 on the effective stretch e = w softplus(s / w), so the
      stiffness grows from k by k_progressive per metre of stretch (a braided or sheathed cable
      that stiffens as it loads); 0 (the default) is a linear taut branch;
    - ``friction_range``: the joints' pre-sliding range z_c [rad] in the dynamics: each joint is
      held by an elastoplastic spring -sigma (u1 + u2) clip(q_i - a_i, -z_c, z_c) whose anchor a_i
      slips once |q_i - a_i| reaches z_c (a stop operator: the Coulomb level sigma (u1 + u2) z_c grows
      with the load as the stiffness does). 0 (the default): the friction acts in the
      small-displacement stiffness only (the push protocols), not in :func:`rig_replay` and
      :func:`rig_closed_loop`. Static (a Python float: a rig without it compiles no friction
      terms; each value compiles its own program). The quasi-static loops (``dynamic=False``)
      and the diffrax core do not carry it (the latter refuses a rig with z_c > 0);
    - ``offset_share``: how a drive offset that holds an experiment at its set-point (the
      stiffness protocols, :func:`taut_offset_at`) moves the two commands: cable 1's by b and
      cable 2's by ``offset_share`` b (:func:`drive_offset`). 0 (the default): cable 1's alone;
      1: both together, the mode in which the bundled runs' own zeros vary;
    - ``substeps`` (static): ROS2 steps per sample interval or control period that
      :func:`rig_replay` and :func:`rig_closed_loop` take by default (8: within 0.015 deg of 32 on
      the bundled runs' fitted rig). A near-rigid cable needs more (its step otherwise diverges or
      errs by tenths of a degree): :func:`~tendon_jax.fit_rig_dynamics` raises it where the
      replays show that, and the params file keeps it;
    - ``command_lead`` (static): samples by which each recorded command took effect before its
      time stamp (a log that stamps each command late); :func:`rig_replay` applies it to the
      commands it is given (:func:`lead_commands`), the closed loops (which make their own
      commands) do not. 0 (the default): as stamped. :func:`~tendon_jax.fit_rig_dynamics` chooses
      it among ``leads``; on the bundled runs 2: the read-back delay of 2 periods
      (:func:`~tendon_jax.fit_rig_controller`) is then a command applied from its measurement's
      own sample on (:attr:`Estimator.delay` 0, :func:`~tendon_jax.fit_rig_loop_dynamics`).
    - ``home``: ``(2,)`` the drives' lengths at rest before a closed loop starts [m] (model labels),
      or ``None`` (the default): the controller's command for zero tension.
      :func:`rig_closed_loop` (and with it ``simulate``, ``tune``'s K_d and the simulated rig
      device) starts there unless given ``lengths0``. ``identify`` sets it to where the runs' logs
      began (:func:`~tendon_jax.runs_start`: 252/252 mm on the bundled runs, the robot straight and
      both cables slack; the zero-tension command is 248.6 mm, 0.6 deg bent on the kept rig).
    """

    robot: Robot
    k_cable: Float[Array, " 2"] = eqx.field(converter=_as_float_array)
    taut_length: Float[Array, " 2"] = eqx.field(converter=_as_float_array)
    u_floor: Float[Array, ""] = eqx.field(converter=_as_float_array)
    sigma: Float[Array, ""] = eqx.field(converter=_as_float_array, default=0.0)
    motor_lag: Float[Array, ""] = eqx.field(converter=_as_float_array, default=0.05)
    knee: Float[Array, ""] = eqx.field(converter=lambda x: _as_float_array(2e-4 if x is None else x), default=2e-4)
    k_progressive: Float[Array, ""] = eqx.field(converter=_as_float_array, default=0.0)
    offset_share: Float[Array, ""] = eqx.field(converter=_as_float_array, default=0.0)
    friction_range: float = eqx.field(static=True, converter=_static_number, default=0.0)
    substeps: int = eqx.field(static=True, default=8)
    command_lead: int = eqx.field(static=True, converter=_static_int, default=0)
    home: Float[Array, " 2"] | None = eqx.field(converter=lambda x: None if x is None else _as_float_array(x), default=None)

    def __check_init__(self):
        if self.home is not None:
            if jnp.shape(self.home) != (2,):
                raise ValueError(f"home: expected shape (2,) (one length per cable) [m], got {jnp.shape(self.home)}")
            check_positive("home", self.home)
        lead = self.command_lead
        if not is_lead(lead):
            raise ValueError(f"command_lead: expected an integer in 0 .. {MAX_COMMAND_LEAD} (samples by which a recorded "
                             f"command took effect before its time stamp), got {lead!r}")
        if not (isinstance(self.substeps, int) and not isinstance(self.substeps, bool) and 1 <= self.substeps <= 1024):
            raise ValueError(f"substeps: expected an integer in 1 .. 1024 (ROS2 steps per sample interval), got {self.substeps!r}")
        if jnp.shape(self.k_cable) != (2,) or jnp.shape(self.taut_length) != (2,):
            raise ValueError(
                f"k_cable, taut_length: expected shape (2,) (one per cable), got "
                f"{jnp.shape(self.k_cable)} and {jnp.shape(self.taut_length)}"
            )
        check_positive("k_cable", self.k_cable)
        check_finite("taut_length", self.taut_length)
        check_positive("u_floor", self.u_floor, allow_zero=True)
        check_positive("sigma", self.sigma, allow_zero=True)
        z = self.friction_range
        if not (isinstance(z, float) and math.isfinite(z) and z >= 0.0):
            raise ValueError(f"friction_range: expected a finite number >= 0 [rad] (the joints' pre-sliding range), got {z!r}")
        check_positive("motor_lag", self.motor_lag)
        check_positive("knee", self.knee)
        check_positive("k_progressive", self.k_progressive, allow_zero=True)
        check_finite("offset_share", self.offset_share)
        if jnp.ndim(self.knee) not in (0, 1) or jnp.size(self.knee) not in (1, 2):
            raise ValueError(f"knee: expected one width or one per cable (shape () or (2,)), got shape {jnp.shape(self.knee)}")

    @property
    def n(self) -> int:
        """Number of links (static)."""
        return self.robot.n


# ---------------------------------------------------------------------------------
# Routing and cables
# ---------------------------------------------------------------------------------


def cable_path_change(robot: Robot, q: Float[ArrayLike, " n"]) -> Float[Array, " 2"]:
    """dP_j(q) = P_j(q) - P_j(0), the change of each cable's path length [m], shape ``(2,)``.

    The integral of -G_j(q) (virtual work; ``jax.jacfwd`` of this equals ``-G(q).T``):

    - ``per_link``: dP_1 = -sum_i [g0 q_i + g1 (1 - cos q_i)], dP_2 = sum_i [g0 q_i - g1 (1 - cos q_i)];
    - ``lumped``: the same with n (1 - cos(q_sum / n)) for sum_i (1 - cos q_i).

    (g1 = ``g1_coef``.) Cable 1 shortens when the robot bends towards +theta.
    """
    q = jnp.asarray(q)
    if robot.input_model == "per_link":
        bend = jnp.sum(1.0 - jnp.cos(q))
    else:
        bend = robot.n * (1.0 - jnp.cos(jnp.sum(q) / robot.n))
    s = jnp.sum(q)
    return jnp.stack([-(robot.g0 * s + robot.g1_coef * bend), robot.g0 * s - robot.g1_coef * bend])


def cable_stretch(rig: RigPlant, q: Float[ArrayLike, " n"], lengths: Float[ArrayLike, " 2"]) -> Float[Array, " 2"]:
    """s_j = Lambda_j + dP_j(q) - L_j [m] (positive: taut)."""
    return rig.taut_length + cable_path_change(rig.robot, q) - jnp.asarray(lengths)


def tension_of_stretch(rig: RigPlant, s: Float[ArrayLike, " 2"]) -> Float[Array, " 2"]:
    """u_j = u_floor + k_j e_j + k_progressive e_j^2 / 2 with e_j = w softplus(s_j / w) [N]: a
    one-sided spring with a smooth knee (linear once taut when ``k_progressive`` is 0)."""
    w = rig.knee
    sp = jax.nn.softplus(jnp.asarray(s) / w)
    # (k w) sp as before k_progressive existed, so that a linear rig's numbers do not move by an ulp
    return rig.u_floor + rig.k_cable * w * sp + 0.5 * rig.k_progressive * (w * sp) ** 2


def stretch_of_tension(rig: RigPlant, u: Float[ArrayLike, " 2"]) -> Float[Array, " 2"]:
    """The inverse of :func:`tension_of_stretch` for u > u_floor [m]; -inf-safe below (10 w slack)."""
    w = rig.knee
    du = jnp.asarray(u) - rig.u_floor
    kp = rig.k_progressive
    # e from k e + kp e^2 / 2 = du (the root >= 0, in the form without cancellation); the linear
    # branch's own expression where kp = 0, so that a linear rig's numbers do not move
    e_quad = 2.0 * du / (rig.k_cable + jnp.sqrt(rig.k_cable**2 + 2.0 * kp * jnp.maximum(du, 0.0)))
    x = jnp.where(kp > 0, e_quad / w, du / (rig.k_cable * w))
    xs = jnp.maximum(x, 1e-12)
    # log(expm1(x)) = x + log(-expm1(-x)), stable for large x.
    s = w * (xs + jnp.log(-jnp.expm1(-xs)))
    return jnp.where(x > 1e-6, s, -10.0 * w)


def cable_tensions(rig: RigPlant, q: Float[ArrayLike, " n"], lengths: Float[ArrayLike, " 2"]) -> Float[Array, " 2"]:
    """Tensions (u1, u2) [N] of the cables at configuration ``q`` [rad] for drive lengths ``lengths`` [m]."""
    return tension_of_stretch(rig, cable_stretch(rig, q, lengths))


def static_residual(
    rig: RigPlant,
    q: Float[ArrayLike, " n"],
    lengths: Float[ArrayLike, " 2"],
    tip_force: Float[ArrayLike, " 2"] | None = None,
) -> Float[Array, " n"]:
    """-grad U(q) + G(q) u(q, L) + J_tip^T f [N m]: zero at a static equilibrium of the rig.

    The tension-input plant's static force (:func:`tendon_jax.open_loop_static_force`, negated)
    at the cables' tensions u(q, L).
    """
    q = jnp.asarray(q)
    return -open_loop_static_force(rig.robot, q, cable_tensions(rig, q, lengths), tip_force)


def _newton_theta(residual, theta0, iters: int = 20, max_step: float = 0.1):
    # Scalar Newton with a step limit; residual(theta) -> scalar. Its derivative with respect to
    # whatever ``residual`` closes over is the implicit function theorem's at the last iterate,
    # d theta = -(dr/dtheta)^-1 dr (``lax.custom_root``), not the iterates' own: one linearisation
    # at the root instead of forward-over-reverse through every iteration.
    def solve(f, th0):
        def body(th, _):
            r, dr = jax.value_and_grad(f)(th)
            step = jnp.clip(-r / jnp.where(jnp.abs(dr) > 1e-12, dr, -1e-12), -max_step, max_step)
            return th + step, None

        th, _ = jax.lax.scan(body, th0, None, length=iters)
        return th

    def tangent_solve(g, y):  # g: the linear map dr/dtheta (a scalar), guarded as the solve's step
        d = g(jnp.ones_like(y))
        return y / jnp.where(jnp.abs(d) > 1e-12, d, -1e-12)

    th0 = jnp.asarray(theta0, dtype=jnp.result_type(float))
    return jax.lax.custom_root(residual, th0, solve, tangent_solve)


def static_theta(rig: RigPlant, lengths: Float[ArrayLike, " 2"], theta0: float = 0.05) -> Float[Array, ""]:
    """The uniform static equilibrium theta [rad] (q = theta 1) for drive lengths ``lengths`` [m].

    With no tip load every row of the statics is the same at a uniform q (both input
    models), so this 1-d root is an equilibrium of the n-link rig.
    """
    return _static_theta_jit(rig, jnp.asarray(lengths), jnp.asarray(theta0, dtype=jnp.result_type(float)))


# The public solves and simulations below are thin wrappers over ``eqx.filter_jit`` programs:
# called eagerly, a ``lax.scan`` or ``custom_root`` is traced and compiled again on every call
# (its body is a new closure each time), 0.1-3 s per call; jitted, a repeated call with the same
# shapes and static options reuses the compiled program. Inside a user's trace they are nested
# jitted calls (the same numbers).
@eqx.filter_jit
def _static_theta_jit(rig, lengths, theta0):
    return _newton_theta(_uniform_residual(rig, lengths), theta0)


def _uniform_residual(rig: RigPlant, lengths):
    # theta -> the first row of the statics at q = theta 1 (every row is the same there)
    return lambda th: static_residual(rig, th * jnp.ones((rig.n,), lengths.dtype), lengths)[0]


def _tensions_at(rig: RigPlant, th, lengths):
    # the cable tensions [N] at the uniform equilibrium q = th 1 under drive lengths [m]
    return cable_tensions(rig, th * jnp.ones((rig.n,), th.dtype), lengths)


def static_tensions(rig: RigPlant, lengths: Float[ArrayLike, " 2"], theta0: float = 0.05):
    """``(theta, u)``: the static equilibrium [rad] and the cable tensions there [N] for lengths [m].

    This is the model's calibration curve: a load-cell sweep of the drives reads ``u``.
    """
    th = static_theta(rig, lengths, theta0)
    return th, _tensions_at(rig, th, lengths)


#: Where a continued Newton fails, the starts it retries from [rad] (one batched solve).
_RETRY_STARTS = tuple(float(x) for x in np.linspace(-0.8, 0.8, 9))


def _theta_nearest_root(rig: RigPlant, L, residual, th_prev, th_failed, tol):
    # Newton from every retry start at once (vmapped: one copy of the solve in the program), then,
    # of the solutions that converged (|residual| <= tol), the one nearest th_prev; if none did, the
    # smallest residual. th_failed unless that is better than it (NaN counts as worse).
    starts = jnp.asarray(_RETRY_STARTS, dtype=jnp.result_type(float))
    ths = jax.vmap(lambda t0: static_theta(rig, L, t0))(starts)
    r = jnp.abs(jax.vmap(residual)(ths))
    r = jnp.where(jnp.isnan(r), jnp.inf, r)
    conv = r <= tol
    j = jnp.where(jnp.any(conv), jnp.argmin(jnp.where(conv, jnp.abs(ths - th_prev), jnp.inf)), jnp.argmin(r))
    r_failed = jnp.abs(residual(th_failed))
    return jnp.where(~(r[j] >= r_failed), ths[j], th_failed)


def static_tensions_along(rig: RigPlant, lengths: Float[ArrayLike, "m 2"], theta0: float = 0.05,
                          tol: float | None = None):
    """``(theta, u)`` along a sweep of drive lengths [m] (rows in the order the sweep ran).

    Continuation: each equilibrium is solved from the previous one (Newton, as
    :func:`static_theta`), so the solution follows the branch that the rig itself followed as its
    drives moved (where the statics have several equilibria, a fixed start can jump between them
    from one parameter value to the next). Where the continued Newton leaves a residual above
    ``tol`` [N m] (default 1e-9 in float64, 1e-5 in float32: past a fold, where the branch ends and
    the rig snaps through, or a stalled Newton) the point takes, of Newton's solutions from nine
    starts over [-0.8, 0.8] rad, the converged one nearest the previous point. The first point
    starts from ``theta0``. The order of the rows matters: give them as the sweep ran.

    That retry runs inside a ``lax.cond``, only where it is needed, also under ``jax.jacfwd``
    (whose vmap batches tangents, not the predicate); vmapped over sweeps it becomes a select,
    and runs at every point (right, about ten times the work).
    """
    dt = jnp.result_type(float)
    if tol is None:
        tol = 1e-9 if dt == jnp.float64 else 1e-5
    return _static_tensions_along_jit(rig, jnp.asarray(lengths), jnp.asarray(theta0, dtype=dt),
                                      jnp.asarray(tol, dtype=dt))


@eqx.filter_jit
def _static_tensions_along_jit(rig, lengths, theta0, tol):
    def body(th_prev, L):
        res = _uniform_residual(rig, L)
        th_c = static_theta(rig, L, th_prev)

        def fallback(th_c):
            return _theta_nearest_root(rig, L, res, th_prev, th_c, tol)

        th = jax.lax.cond(jnp.abs(res(th_c)) <= tol, lambda t: t, fallback, th_c)
        return th, (th, _tensions_at(rig, th, L))

    _, (th, u) = jax.lax.scan(body, theta0, lengths)
    return th, u


# ---------------------------------------------------------------------------------
# The controller as the rig ran it, statically
# ---------------------------------------------------------------------------------


def as_run_law(ctrl: Controller, theta_hat, theta_dot_hat=0.0, estimator=None) -> ControlOutput:
    """The law's output for an estimated theta [rad] and theta_dot [rad/s], as the rig ran it.

    The law sees q_hat = theta_hat 1 (what the tracker gives, :func:`tracker_theta`). With an
    ``estimator`` (:class:`Estimator`) the damping term is scaled by its ``damping_scale`` and
    tau1 gets its proportional term -position_gain (theta_hat - theta_star) / g(theta_hat);
    ``None`` is the paper's law as written.
    """
    n = ctrl.n
    th = jnp.asarray(theta_hat)
    q_hat = th * jnp.ones((n,), th.dtype)
    qd = jnp.asarray(theta_dot_hat) * jnp.ones((n,), th.dtype)
    if estimator is None:
        return control_law(ctrl, q_hat, qd)
    # tree_at bypasses Controller's K_d >= 0 check on purpose: a reversed damping term
    # (damping_scale < 0) is what the bundled runs ran
    c = eqx.tree_at(lambda x: x.K_d, ctrl, ctrl.K_d * estimator.damping_scale)
    out = control_law(c, q_hat, qd)
    g = ctrl.g0 + _g1(ctrl, q_hat)  # the law's own g(theta_hat)
    extra = -estimator.position_gain * (th - ctrl.theta_ref) / g
    u_raw = out.u_raw + jnp.stack([extra, jnp.zeros_like(extra)])
    u = jnp.clip(u_raw, 0.0, ctrl.u_max)
    tau = out.tau + jnp.stack([extra, jnp.zeros_like(extra)])
    return ControlOutput(u=u, u_raw=u_raw, tau=tau, saturated=jnp.any(u != u_raw))


def commanded_lengths(ctrl: Controller, command: LengthCommand, theta_hat, theta_dot_hat=0.0,
                      estimator=None) -> Float[Array, " 2"]:
    """Lengths [m] the controller commands for an estimated theta [rad] and theta_dot [rad/s].

    The law sees q_hat = theta_hat 1 (what the tracker gives, :func:`tracker_theta`); ``estimator``:
    the rig's implementation of it (see :func:`as_run_law`; ``None``: the paper's law).
    """
    return command.lengths(as_run_law(ctrl, theta_hat, theta_dot_hat, estimator).u)


def closed_loop_theta(rig: RigPlant, ctrl: Controller, command: LengthCommand, theta0=None,
                      estimator=None) -> Float[Array, ""]:
    """The rig's closed-loop steady state theta [rad] under ``ctrl`` (lengths from ``command``;
    ``estimator``: the implementation, see :func:`as_run_law`).

    theta solves the statics with L = L_cmd(theta): where the real robot settles, which is
    not theta_star when the controller's model is not the rig.
    """
    return _closed_loop_theta_jit(rig, ctrl, command, None if theta0 is None else jnp.asarray(theta0), estimator)


@eqx.filter_jit
def _closed_loop_theta_jit(rig, ctrl, command, theta0, estimator):
    n = rig.n

    def res(th):
        q = th * jnp.ones((n,), jnp.result_type(th))
        return static_residual(rig, q, commanded_lengths(ctrl, command, th, estimator=estimator))[0]

    return _newton_theta(res, ctrl.theta_ref if theta0 is None else theta0)


def rig_joint_stiffness(rig: RigPlant, q, lengths_of_q) -> Float[Array, "n n"]:
    """Joint stiffness K = -d/dq [static_residual(q, L(q))] + sigma (u1 + u2) I [N m/rad].

    ``lengths_of_q(q) -> (2,)``: fixed drives (open loop) or the controller's command from
    the tracker's theta (closed loop). The sigma term is the pre-sliding joint friction (small
    displacements only).
    """
    q = jnp.asarray(q)
    K = -jax.jacfwd(lambda qq: static_residual(rig, qq, lengths_of_q(qq)))(q)
    u = cable_tensions(rig, q, lengths_of_q(q))
    return K + rig.sigma * jnp.sum(u) * jnp.eye(rig.n, dtype=q.dtype)


def _transverse(robot, q, K):
    J = tip_jacobian(robot, q)
    d = J.T @ transverse_direction(q)
    return 1.0 / (d @ jnp.linalg.solve(K, d))


#: |static residual| [N m] below which :func:`taut_offset_at`'s offset counts as found (else NaN),
#: by dtype (as :func:`static_tensions_along`'s default: Newton's converged residuals are 1e-16 to
#: 1e-14 N m in float64, 1e-7 to 1e-6 in float32; a failed solve leaves 1e-2 to 40 N m)
OFFSET_RESIDUAL_TOL = {"float64": 1e-9, "float32": 1e-5}


def offset_mode(share) -> str:
    """Which commands a drive offset moves, in words (for messages): ``share`` =
    :attr:`RigPlant.offset_share`."""
    share = float(share)
    if share == 0.0:
        return "cable 1's command alone"
    if share == 1.0:
        return "both cables' commands together"
    return f"cable 1's command, and cable 2's by {share:g} of it"


def no_offset_reason(rig: RigPlant, theta_ref_deg: float) -> str:
    """Why a rig gives no K_T at ``theta_ref_deg`` when :func:`taut_offset_at` is NaN (for messages)."""
    return (f"no drive offset ({offset_mode(rig.offset_share)}) holds this rig at theta_ref = {theta_ref_deg:.4g} deg, "
            "where the K_T protocol pushes the robot: the cables, moved so, cannot balance the robot there")


def drive_offset(b, share=0.0) -> Float[Array, " 2"]:
    """The commanded lengths' change [m] for a drive offset ``b`` [m]: cable 1's by b, cable 2's by
    ``share`` b (:attr:`RigPlant.offset_share`: 0, the default, cable 1 alone; 1, both together).

    The bundled runs' recorded commands vary from run to run in the common mode: each run's
    taut-cable law has its own intercept (sd 0.18 mm over the eight 5-deg runs, 0.61 mm with the
    15-deg run), which the antagonist's command inherits (``L2 = L1 + ...``, :class:`LengthCommand`),
    while the length difference's per-run offset has an sd of 0.02 mm, at most 0.06 mm (the
    seven 5-deg runs with K_d <= 5, whose taut intercepts have an sd of 0.19 mm;
    ``fit_rig_controller``'s ``run_difference_offsets_mm``). The offset that holds a stiffness
    experiment at its set-point is mostly the model's own error there (on the kept model at 8 deg
    -0.46 mm on cable 1, +0.82 mm shared: 2.4-4.3 times the runs' spread within a series), and
    which mode absorbs that better is for the held-out error to say: measured in session 22 it
    ties (README, "The drive offset").
    """
    b = jnp.asarray(b)
    return jnp.stack([b, jnp.asarray(share, b.dtype) * b])


def taut_offset_at(rig: RigPlant, ctrl: Controller, command: LengthCommand, theta, estimator=None) -> Float[Array, ""]:
    """The drive offset b [m] (:func:`drive_offset`: cable 1's command by b, cable 2's by the rig's
    ``offset_share`` b) that makes q = theta 1 a steady state of the rig.

    A small bias of the drives' zero or of the calibration, which is how the real loop sits at
    its set-point (the runs settle within 0.07-0.24 deg of theta*; their own zeros spread over
    2 mm): solved by Newton in b; NaN when no offset holds theta (not the last iterate: a shared
    offset acts on the net torque only through the two cables' difference, so a rig may have none).
    """
    return _taut_offset_at_jit(rig, ctrl, command, jnp.asarray(theta), estimator)


@eqx.filter_jit
def _taut_offset_at_jit(rig, ctrl, command, th, estimator):
    n = rig.n
    q = th * jnp.ones((n,), th.dtype)
    L = commanded_lengths(ctrl, command, th, estimator=estimator)

    def res(b):
        return static_residual(rig, q, L + drive_offset(b, rig.offset_share))[0]

    b = _newton_theta(res, jnp.zeros_like(th), iters=30, max_step=5e-3)
    # a shared offset moves the net torque only through the cables' difference (both taut: their
    # stiffnesses' difference; one slack: the other alone), so a rig may have no such offset at
    # all: NaN then, not the last iterate
    tol = OFFSET_RESIDUAL_TOL.get(jnp.dtype(b.dtype).name, 1e-5)
    return jnp.where(jnp.abs(res(b)) <= tol, b, jnp.nan)


def rig_closed_loop_stiffness(rig: RigPlant, ctrl: Controller, command: LengthCommand, theta0=None,
                              at: str = "set_point", estimator=None):
    """``(K_T [N/m], theta [rad])``: transverse tip stiffness of the rig under ``ctrl``.

    The paper's protocol (Sec. 6.3): a linear actuator displaces the tip by a small delta_x
    perpendicular to the tangent while the controller runs; K_T = f_ext / delta_x. For a
    small delta_x the controller settles (theta from the tracker, :func:`tracker_theta` with the
    estimator's ``tip_reading``; theta_dot = 0), so this
    is the static linearisation of the rig's closed loop, its lengths L_cmd(theta_hat(q)).

    ``at``: where the loop sits when it is pushed: ``"set_point"`` (default: at theta*, with the
    small drive offset :func:`taut_offset_at` that puts it there, as the robot was) or
    ``"steady_state"`` (where the model's closed loop settles, :func:`closed_loop_theta`; between
    the runs' set-points the model's loop gain is near 1 and that prediction is fragile).
    ``estimator``: the controller's implementation (:func:`as_run_law`; its position gain
    stiffens the loop; ``None``: the paper's law).
    """
    if at not in ("set_point", "steady_state"):
        raise ValueError(f"at: expected 'set_point' or 'steady_state', got {at!r}")
    return _rig_closed_loop_stiffness_jit(rig, ctrl, command, None if theta0 is None else jnp.asarray(theta0),
                                          at, estimator)


@eqx.filter_jit
def _rig_closed_loop_stiffness_jit(rig, ctrl, command, theta0, at, estimator):
    p = rig_pushed_point(rig, ctrl, command, theta0, at, estimator)
    return p["K_T"], p["theta"]


def rig_pushed_point(rig: RigPlant, ctrl: Controller, command: LengthCommand, theta0=None, at: str = "set_point",
                     estimator=None, stability: bool = False) -> dict:
    """Where :func:`rig_closed_loop_stiffness` pushes the rig, and what holds it there (traceable).

    ``{"K_T": [N/m], "theta": [rad], "drive_offset": b [m] (:func:`taut_offset_at` at theta*, 0 at
    ``at="steady_state"``), "lengths": the commanded lengths plus that offset [m], "tensions": the
    cables' (u1, u2) [N] there}``: one trace for the stiffness command's report and the tuner's
    points (the offset's Newton solve once). ``stability=True`` adds ``"eig_min"``: the least real
    part of the eigenvalues of the loop's joint stiffness K there [N m/rad]; at or below 0 the
    pushed equilibrium is statically unstable, whatever K_T = 1 / (d^T K^-1 d) says (a positive K_T
    does not imply a stable K). Off by default: the identification differentiates this point.
    """
    if at == "steady_state":
        th = closed_loop_theta(rig, ctrl, command, theta0, estimator)
        b = jnp.zeros_like(th)
    elif at == "set_point":
        th = jnp.asarray(ctrl.theta_ref)
        b = taut_offset_at(rig, ctrl, command, th, estimator)
    else:
        raise ValueError(f"at: expected 'set_point' or 'steady_state', got {at!r}")
    q = th * jnp.ones((rig.n,), th.dtype)
    off = drive_offset(b, rig.offset_share)
    reading = "angle" if estimator is None else estimator.tip_reading
    K = rig_joint_stiffness(rig, q, lambda qq: commanded_lengths(ctrl, command, tracker_theta(rig.robot, qq, reading),
                                                                 estimator=estimator) + off)
    L = commanded_lengths(ctrl, command, th, estimator=estimator) + off
    out = {"K_T": _transverse(rig.robot, q, K), "theta": th, "drive_offset": b, "lengths": L,
           "tensions": cable_tensions(rig, q, L)}
    if stability:
        out["eig_min"] = jnp.min(jnp.real(jnp.linalg.eigvals(K)))
    return out


def rig_open_loop_stiffness(rig: RigPlant, mu) -> Float[Array, ""]:
    """Transverse tip stiffness K_T [N/m] at q = 0 with both cables held at tension ``mu`` [N], drives fixed.

    The paper's open-loop stiffening experiment (Sec. 6.2, fig. OpenStiff). A tension at or
    below ``u_floor`` is a slack cable (no stretch stiffness).
    """
    n = rig.n
    mu = jnp.asarray(mu, dtype=jnp.result_type(float))
    q = jnp.zeros((n,), mu.dtype)
    s = stretch_of_tension(rig, jnp.stack([mu, mu]))
    lengths = rig.taut_length - s
    K = rig_joint_stiffness(rig, q, lambda qq: lengths)
    return _transverse(rig.robot, q, K)


def rig_to_dict(rig: RigPlant) -> dict:
    """The rig's own fields (not the robot's) as JSON-able values (SI)."""
    return {
        "k_cable": [float(x) for x in np.asarray(rig.k_cable)],
        "taut_length": [float(x) for x in np.asarray(rig.taut_length)],
        "u_floor": float(rig.u_floor),
        "sigma": float(rig.sigma),
        "motor_lag": float(rig.motor_lag),
        "knee": _knee_value(rig.knee),
    } | ({"k_progressive": float(rig.k_progressive)} if float(rig.k_progressive) != 0.0 else {}) \
      | ({"offset_share": float(rig.offset_share)} if float(rig.offset_share) != 0.0 else {}) \
      | ({"friction_range": float(rig.friction_range)} if float(rig.friction_range) != 0.0 else {}) \
      | ({"substeps": int(rig.substeps)} if rig.substeps != 8 else {}) \
      | ({"command_lead": int(rig.command_lead)} if rig.command_lead else {}) \
      | ({"home": [float(x) for x in np.asarray(rig.home)]} if rig.home is not None else {})


def _knee_value(knee):
    # one number when both cables share it (every file before per-cable knees), else a list of 2
    k = np.atleast_1d(np.asarray(knee, float))
    return float(k[0]) if np.all(k == k[0]) else [float(x) for x in k]


RIG_FIELDS = ("k_cable", "taut_length", "u_floor", "sigma", "motor_lag", "knee")
#: optional on reading (absent: 0, a linear taut branch; 0, a set-point's drive offset on cable 1's
#: command alone; 0, no friction in the dynamics; 8 substeps; the commands as stamped; the drives'
#: home at the zero-tension command; written only when not those)
RIG_OPTIONAL_FIELDS = ("k_progressive", "offset_share", "friction_range", "substeps", "command_lead", "home")
RIG_UNITS = {"k_cable": "N/m", "taut_length": "m", "u_floor": "N", "sigma": "N m/rad/N",
             "motor_lag": "s", "knee": "m", "k_progressive": "N/m^2", "offset_share": "1", "friction_range": "rad",
             "command_lead": "samples", "home": "m"}


def rig_from_dict(robot: Robot, d: dict, *, where: str = "rig") -> RigPlant:
    """Build a :class:`RigPlant` from ``robot`` and a dict with exactly :data:`RIG_FIELDS` (and
    optionally :data:`RIG_OPTIONAL_FIELDS`)."""
    from .io._params import exact_fields, finite_number

    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected an object with the rig's fields, got {type(d).__name__}")
    exact_fields({k: v for k, v in d.items() if k not in RIG_OPTIONAL_FIELDS}, RIG_FIELDS, where)

    def two_numbers(v):
        return isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)

    for f in ("k_cable", "taut_length") + (("home",) if "home" in d else ()):
        if not two_numbers(d[f]):
            raise ValueError(f"{where}.{f}: expected a list of 2 numbers, got {d[f]!r}")
    home = np.asarray([finite_number(x, f"{where}.home") for x in d["home"]], float) if "home" in d else None
    scalars = {f: finite_number(d[f], f"{where}.{f}") for f in ("u_floor", "sigma", "motor_lag", "k_progressive", "offset_share", "friction_range")
               if f in d}
    for f in ("substeps", "command_lead"):  # checked by RigPlant itself (integers), named with ``where`` below
        if f in d:
            scalars[f] = d[f]
    kv = d["knee"]
    if isinstance(kv, list):
        if not two_numbers(kv):
            raise ValueError(f"{where}.knee: expected a number or a list of 2 numbers, got {kv!r}")
        scalars["knee"] = np.asarray([finite_number(x, f"{where}.knee") for x in kv], float)
    else:
        scalars["knee"] = finite_number(kv, f"{where}.knee")
    try:
        return RigPlant(robot=robot, k_cable=np.asarray(d["k_cable"], float),
                        taut_length=np.asarray(d["taut_length"], float),
                        home=home, **scalars)
    except ValueError as e:
        raise ValueError(f"{where}.{e}") from None


# ---------------------------------------------------------------------------------
# One control period, and the quasi-static sampled-data rig
# ---------------------------------------------------------------------------------


#: how the tracker's tip pose becomes theta (:attr:`Estimator.tip_reading`)
TIP_READINGS = ("angle", "position")


def tracker_theta(robot: Robot, q, tip_reading: str = "angle", iters: int = 8) -> Float[Array, ""]:
    """theta [rad] as the tip tracker estimates it from the robot's configuration ``q`` ``(n,)``.

    ``"angle"``: the tip tangent's angle / n = mean(q). ``"position"``: the equal-angle bend
    whose tip is nearest the tip point, both in-plane coordinates (Gauss-Newton from the chord's
    direction, ``iters`` steps: exact on an equal-angle bend, and within 1e-13 rad of the
    converged estimate of :func:`tendon_jax.device.theta_from_position`, which the hardware loop
    runs, for links spread by 10 deg about 8 deg). Differentiable (a fixed-length loop). One configuration
    at a time (vmap for a batch).
    """
    q = jnp.asarray(q)
    if q.ndim != 1:
        raise ValueError(f"q: expected one configuration of shape (n,), got shape {q.shape} (vmap for a batch)")
    if tip_reading == "angle":
        return jnp.mean(q)
    if tip_reading != "position":
        raise ValueError(f"tip_reading: expected one of {', '.join(TIP_READINGS)}, got {tip_reading!r}")
    n = q.shape[-1]
    phi = jnp.cumsum(q)
    l = robot.lengths.astype(q.dtype)
    xy = jnp.stack([jnp.sum(l * jnp.cos(phi)), jnp.sum(l * jnp.sin(phi))])
    k = jnp.arange(1, n + 1, dtype=q.dtype)
    th = 2.0 * jnp.arctan2(xy[1], xy[0]) / (n + 1)  # exact for equal links on an equal-angle bend

    def gauss_newton(_, th):
        c, s = jnp.cos(k * th), jnp.sin(k * th)
        r = jnp.stack([jnp.sum(l * c), jnp.sum(l * s)]) - xy
        j = jnp.stack([-jnp.sum(l * k * s), jnp.sum(l * k * c)])
        return th - (j @ r) / (j @ j)

    # a loop, not unrolled: the same iterates (bitwise, on the bundled runs), and in the programs
    # that differentiate it twice (the rig's K_T inside the identification's Jacobian) ~0.6 s less
    # XLA compilation each (session 29)
    return jax.lax.fori_loop(0, iters, gauss_newton, th)


class Estimator(eqx.Module):
    """How the rig's controller estimates the velocity and delays its command.

    - ``velocity_filter``: time constant of a first-order filter on the finite-difference
      velocity [s] (0 = the raw difference);
    - ``damping_scale``: the damping term is applied as ``damping_scale * K_d`` (1 = the paper's
      law; the bundled runs' recorded commands show -1, see ``experiments/rig_model.py``);
    - ``delay``: periods between the measurement and the command reaching the drives (static, >= 0;
      0: the command computed from a measurement is applied from that measurement's sample on, a
      loop whose computation and write take a small part of its period);
    - ``position_gain``: k_p [N m/rad] of a proportional term -k_p (theta_hat - theta_star) / g(theta_hat)
      added to tau1 (0 = the paper's law). The bundled runs' recorded commands carry one (read
      back by :func:`tendon_jax.fit_rig_controller`), and Table 1 needs one: at gamma = 0.01 the
      paper's law knows theta_star only through gamma sin(n (theta - theta_star)) (0.005 mm of
      command per degree of error), yet the robot settled within 0.15 deg of 5, 10 and 15 deg.
    - ``taut_damping``: whether the damping term reaches the taut cable's command (``True``: the
      paper's law, u1 = tau1 + tau2 with the damping in tau1, sets L1). ``False``: the taut
      cable's length follows the law's tension at zero velocity and only the length difference
      (the slack cable) carries the damping term. The bundled runs show ``False``: regressed on
      the damping term, their taut cable's command has a coefficient of -0.34 to 0.17 (per unit of
      K_d n v / g; K_d >= 1) against 2.0 to 6.5 for the length difference
      (:func:`tendon_jax.fit_rig_controller` decides it from the residuals). Static.
    - ``tip_reading``: how the tracker's tip pose becomes theta (:func:`tracker_theta`): ``"angle"``
      (the tip tangent's angle / n, the default) or ``"position"`` (the equal-angle bend whose tip
      is nearest the measured tip point: the paper, Sec. 6, estimates q "together with the
      coordinate z_e and some basic geometric relations"). The two agree on an equal-angle bend;
      under the stiffness protocol's push (the q_i no longer equal) the position reading sees
      more of the deflection. The runs cannot tell them apart (their theta is the estimate
      itself); ``experiments/rig_model.py --tip-reading`` compares them by cross-validation.
      Static; the device layer's :class:`~tendon_jax.device.AuroraTracker` ``method`` is the same
      choice on the hardware.
    """

    velocity_filter: Float[Array, ""] = eqx.field(converter=_as_float_array, default=0.0)
    damping_scale: Float[Array, ""] = eqx.field(converter=_as_float_array, default=1.0)
    delay: int = eqx.field(static=True, default=1)
    position_gain: Float[Array, ""] = eqx.field(converter=_as_float_array, default=0.0)
    taut_damping: bool = eqx.field(static=True, default=True)
    tip_reading: str = eqx.field(static=True, default="angle")

    def __check_init__(self):
        if self.tip_reading not in TIP_READINGS:
            raise ValueError(f"tip_reading: expected one of {', '.join(TIP_READINGS)}, got {self.tip_reading!r}")
        if not isinstance(self.taut_damping, bool):
            raise ValueError(f"taut_damping: expected True or False, got {self.taut_damping!r}")
        check_positive("velocity_filter", self.velocity_filter, allow_zero=True)
        check_finite("damping_scale", self.damping_scale)
        check_finite("position_gain", self.position_gain)
        if not (isinstance(self.delay, int) and not isinstance(self.delay, bool) and self.delay >= 0):
            raise ValueError(f"delay: periods of command delay, an integer >= 0, got {self.delay!r}")


class PeriodState(eqx.Module):
    """What the rig's controller carries from one period to the next.

    - ``theta_prev``: the previous tracker theta [rad] (for the finite-difference velocity);
    - ``v_filt``: the filtered velocity estimate [rad/s];
    - ``pending``: ``(delay, 2)`` commands computed but not yet applied [m], oldest first.
    """

    theta_prev: Float[Array, ""]
    v_filt: Float[Array, ""]
    pending: Float[Array, "d 2"]


def initial_period_state(theta0, lengths0, estimator: Estimator = Estimator()) -> PeriodState:
    """The state before the first period: at rest at ``theta0`` [rad], drives at ``lengths0`` [m]."""
    th = jnp.asarray(theta0, dtype=jnp.result_type(float))
    L = jnp.asarray(lengths0, dtype=th.dtype)
    return PeriodState(th, jnp.zeros_like(th), jnp.broadcast_to(L, (estimator.delay, 2)))


def control_period(ctrl: Controller, command: LengthCommand, state: PeriodState, theta_meas, period,
                   estimator: Estimator = Estimator()):
    """One period of the rig's controller: measure -> estimate -> law -> command.

    ``theta_meas`` [rad] is the tracker's theta (:func:`tracker_theta`), ``period`` [s]. The velocity is the
    finite difference of two tracker readings (optionally filtered, see :class:`Estimator`); the
    law's tensions become lengths through ``command``; the command reaches the drives
    ``estimator.delay`` periods later. Returns ``(lengths to apply now [m], new state, law
    tensions [N])``. Pure: the same function runs in every simulation of the rig (and is what a
    hardware loop must run).
    """
    theta_meas = jnp.asarray(theta_meas)
    v_raw = (theta_meas - state.theta_prev) / period
    a = jnp.where(estimator.velocity_filter > 0, jnp.exp(-period / jnp.maximum(estimator.velocity_filter, 1e-12)), 0.0)
    v = a * state.v_filt + (1.0 - a) * v_raw
    out = as_run_law(ctrl, theta_meas, v, estimator)
    if estimator.taut_damping:
        new = command.lengths(out.u)
    else:  # the taut cable from the law at zero velocity, the difference from the whole law
        new = command.lengths(out.u, u_taut=as_run_law(ctrl, theta_meas, 0.0, estimator).u[..., 0])
    if estimator.delay == 0:  # applied at once: nothing pending
        return new, PeriodState(theta_meas, v, state.pending), out.u
    apply = state.pending[0]
    pending = jnp.concatenate([state.pending[1:], new[None, :]], axis=0)
    return apply, PeriodState(theta_meas, v, pending), out.u


def _motor(lengths_act, lengths_cmd, h, lag):
    # exact first-order lag over h for a held command
    a = jnp.exp(-h / lag)
    return lengths_cmd + (lengths_act - lengths_cmd) * a


class RigTrajectory(eqx.Module):
    """A sampled rig run: ``t`` ``(T,)`` [s], ``theta`` [rad], drive lengths ``lengths`` ``(T, 2)``
    [m] (model labels, the motors' actual positions), ``command`` ``(T, 2)`` [m] (applied
    command), ``u`` ``(T, 2)`` cable tensions [N]."""

    t: Float[Array, " T"]
    theta: Float[Array, " T"]
    lengths: Float[Array, "T 2"]
    command: Float[Array, "T 2"]
    u: Float[Array, "T 2"]


def friction_torque(rig: RigPlant, q, lengths, anchor) -> Float[Array, " n"]:
    """The joints' elastoplastic friction torque [N m], ``(n,)``: -sigma (u1 + u2) clip(q - a, -z_c, z_c).

    ``anchor`` ``a`` ``(n,)``: where each joint stuck; ``z_c`` = :attr:`RigPlant.friction_range`
    (0: no friction torque). See :func:`friction_slip` for the anchor's update.
    """
    k_f = rig.sigma * jnp.sum(cable_tensions(rig, q, lengths))
    x = q - anchor
    z_c = rig.friction_range
    # clip(x, -z_c, z_c), with the stuck/slipping decision made with a margin: its derivative (the
    # ROS2 step's Jacobian) is 1 strictly inside and 0 on the edge where the anchor has just
    # slipped, so rounding cannot flip it between runs (jnp.clip's is 0.5 at a tie); the value
    # differs from the clip by at most 1e-9 z_c
    stuck = jnp.abs(x) < z_c * (1.0 - 1e-9)
    return -k_f * jnp.where(stuck, x, jnp.sign(x) * z_c)


def friction_slip(rig: RigPlant, q, anchor) -> Float[Array, " n"]:
    """The friction anchor after the joints moved to ``q``: it follows q where |q - a| exceeds z_c
    (the stop operator, exact for a path sampled at the integrator's steps)."""
    return q - jnp.clip(q - anchor, -rig.friction_range, rig.friction_range)


def _rig_substeps(rig: RigPlant, geo, state, L_app, h, substeps: int, dynamic: bool):
    # The rig over one held command: the drives' lag (exact), then the mechanics. ``state`` =
    # (drive lengths, (q, p), friction anchor). ``dynamic``: one ROS2 step of the full
    # port-Hamiltonian mechanics per substep (L-stable, exact Jacobian; the cables' stiffness
    # is in it through u(q, L), the joints' friction through its torque at the step's anchor,
    # which slips after the step); otherwise quasi-static (the robot at its static equilibrium
    # for the drives' lengths, without the friction).
    n = rig.n

    def sub(c, _):
        L_act, y, a = c
        L_act = _motor(L_act, L_app, h, rig.motor_lag)
        if dynamic:
            u_of = lambda q, v: (cable_tensions(rig, q, L_act), None)  # noqa: E731
            # no friction terms at all for z_c = 0 (static): the step is the frictionless one
            jt = None if rig.friction_range == 0.0 else (lambda q, v: friction_torque(rig, q, L_act, a))  # noqa: E731
            y, _ = ros2_step_fast(rig.robot, geo, u_of, None, y, h, joint_torque=jt)
        else:
            th = static_theta(rig, L_act, jnp.mean(y[:n]))
            y = jnp.concatenate([th * jnp.ones((n,), y.dtype), jnp.zeros((n,), y.dtype)])
        # z_c = 0: the anchor is q itself (what the stop operator gives), without computing it
        return (L_act, y, y[:n] if rig.friction_range == 0.0 else friction_slip(rig, y[:n], a)), None

    return jax.lax.scan(sub, state, None, length=substeps)[0]


def _rest_state(rig: RigPlant, lengths, theta0=0.0):
    th = static_theta(rig, lengths, theta0)
    n = rig.n
    return jnp.concatenate([th * jnp.ones((n,), th.dtype), jnp.zeros((n,), th.dtype)])


def rig_replay(rig: RigPlant, t: Float[ArrayLike, " T"], commands: Float[ArrayLike, "T 2"],
               substeps: int | None = None, dynamic: bool = True, tip_reading: str = "angle",
               rest_command: Float[ArrayLike, " 2"] | None = None) -> RigTrajectory:
    """Drive the rig open loop with recorded commanded lengths (model labels, each held until the next sample).

    The drives follow the command with :attr:`RigPlant.motor_lag`; the robot's mechanics
    (M, D, U, the cables as springs) are integrated by ROS2 (``dynamic=True``, ``substeps``
    steps per sample interval, default :attr:`RigPlant.substeps`) or taken quasi-static. Starts
    at rest at the static equilibrium of the first command. ``theta`` is what the tracker reads
    (:func:`tracker_theta` with ``tip_reading``: the recorded theta of a run is that estimate; the
    readings differ by up to 0.014 deg in the bundled runs' transients, where the links bend
    unequally). Each command is applied :attr:`RigPlant.command_lead` samples before its time
    stamp (:func:`lead_commands`); the returned ``command`` is as applied. The drives and the robot
    start at rest at ``rest_command`` (default: the first command as stamped, before any lead:
    where the drives stood before the log began; the bundled runs' first command, 252/252 mm, is
    that placeholder and their second the controller's first).
    """
    substeps = rig.substeps if substeps is None else int(substeps)
    commands = jnp.asarray(commands)
    rest = commands[0] if rest_command is None else jnp.asarray(rest_command, commands.dtype)
    cmds = lead_commands(commands, rig.command_lead)
    return _rig_replay_jit(rig, jnp.asarray(t), cmds, rest, substeps, bool(dynamic), tip_reading)


def lead_commands(commands: Float[ArrayLike, "... T 2"], lead: int) -> Float[ArrayLike, "... T 2"]:
    """Recorded commands ``(..., T, 2)`` as applied when each took effect ``lead`` samples before
    its time stamp: sample k gets command k + lead, the last command held over the final ``lead``
    samples (a run padded by repeating its last sample stays so). A numpy array in gives a numpy
    array out, a copy (no compilation: the identification shifts its runs' commands so on the host)."""
    xp = np if isinstance(commands, np.ndarray) else jnp
    c = np.array(commands) if xp is np else jnp.asarray(commands)
    if not is_lead(lead, None):
        raise ValueError(f"lead: expected an integer >= 0 [samples], got {lead!r}")
    lead = int(lead)
    if lead == 0:
        return c
    T = c.shape[-2]
    if lead >= T:
        raise ValueError(f"lead: {lead} samples is not shorter than the {T} commands given")
    return xp.concatenate([c[..., lead:, :], xp.repeat(c[..., -1:, :], lead, axis=-2)], axis=-2)


@eqx.filter_jit
def _rig_replay_jit(rig, t, cmds, rest, substeps, dynamic, tip_reading):
    from ._fast import geometry

    n = rig.n
    geo = geometry(rig.robot)
    h = jnp.diff(t, append=t[-1:])

    def step(carry, x):
        hk, cmd = x
        L_act, y, _ = carry
        out = (tracker_theta(rig.robot, y[:n], tip_reading), L_act, cable_tensions(rig, y[:n], L_act))
        carry = _rig_substeps(rig, geo, carry, cmd, hk / substeps, substeps, dynamic)
        return carry, out

    y0 = _rest_state(rig, rest)
    _, (th, L, u) = jax.lax.scan(step, (rest, y0, y0[:n]), (h, cmds))
    return RigTrajectory(t=t, theta=th, lengths=L, command=cmds, u=u)


def _rig_period_diffrax(rig: RigPlant, state, L_app, t0, period, options):
    # The rig over one held command with the diffrax core: the drives' lag in closed form,
    # L(t) = L_app + (L_start - L_app) exp(-(t - t0) / lag), inside the adaptive solve of the
    # port-Hamiltonian mechanics (cable tensions u(q, L(t)) as the input).
    import diffrax

    from ._simulate import _solve

    n = rig.n
    L_start, y = state

    def L_of(t):
        return L_app + (L_start - L_app) * jnp.exp(-(t - t0) / rig.motor_lag)

    def u_of(t, q, p):
        return cable_tensions(rig, q, L_of(t))

    # y = (q, p), as in the fast path's ROS2 steps
    ts = jnp.stack([t0, t0 + period])
    sol, (q, p) = _solve(rig.robot, u_of, None, None, ts, (y[:n], y[n:]), options, False)
    y1 = jnp.concatenate([q[-1], p[-1]])
    ok = sol.result == diffrax.RESULTS.successful
    return (L_of(t0 + period), y1), ok


def rig_solver_options(max_steps: int = 4000, rtol: float = 1e-6, atol: float = 1e-9):
    """The diffrax core's settings for the rig: Kvaerno5 with a full Newton root finder.

    diffrax's default chord iteration (Jacobian frozen per step) diverges at the cables'
    slack/taut knee (their stiffness jumps from 0 to k over 0.2 mm) and exhausts any step
    budget there; a Newton iteration with a fresh Jacobian per iterate does not.
    ``max_steps`` is per control period.
    """
    import diffrax
    import optimistix as optx

    from ._simulate import SolverOptions

    return SolverOptions(solver=diffrax.Kvaerno5(root_finder=optx.Newton(rtol=1e-8, atol=1e-10)), rtol=rtol,
                         atol=atol, max_steps=max_steps)


def rig_closed_loop(rig: RigPlant, ctrl: Controller, command: LengthCommand, duration: float, rate: float = 18.0,
                    substeps: int | None = None, noise_std: float = 0.0, key=None, lengths0=None,
                    dynamic: bool = True, estimator: Estimator = Estimator(), solver=None) -> RigTrajectory:
    """The rig under ``ctrl`` as it ran: the tracker's theta, finite-difference velocity, ``estimator.delay``
    periods of delay (0: applied from the measurement's own sample on), tensions -> lengths through ``command``,
    the drives' lag, the robot's mechanics.

    Each period runs :func:`control_period` (with ``estimator``) on the tracker's theta (:func:`tracker_theta` with
    ``estimator.tip_reading``, plus white noise of ``noise_std`` [rad]), then the plant under the held command: ``substeps`` ROS2
    steps (default :attr:`RigPlant.substeps`; the fast fixed-grid scheme, default), or, with ``solver`` a
    :class:`~tendon_jax.SolverOptions` (use :func:`rig_solver_options`: the default chord
    iteration stalls at the slack knee), the adaptive diffrax core over the period (the drives'
    lag in closed form inside the solve; a failed solve gives NaN from there on; not for a rig
    whose joints' friction acts in the dynamics, :attr:`RigPlant.friction_range` > 0: refused). ``duration``
    [s], ``rate`` [Hz]. Starts at rest with the drives at ``lengths0`` [m] (default: the rig's
    :attr:`RigPlant.home`, else the command for zero tension). Sampled once per period (``t = k / rate``).
    """
    substeps = rig.substeps if substeps is None else int(substeps)
    if solver is not None and rig.friction_range > 0:  # static: known here even under jit
        raise ValueError(
            f"solver: the diffrax core does not carry the joints' friction state; this rig has "
            f"friction_range = {rig.friction_range} rad (use the fast scheme, solver=None, or a rig with "
            "friction_range = 0)")
    steps = int(round(duration * rate)) + 1
    key = jax.random.PRNGKey(0) if key is None else key
    lengths0 = rig.home if lengths0 is None else lengths0
    return _rig_closed_loop_jit(rig, ctrl, command, steps, 1.0 / rate, substeps, jnp.asarray(noise_std), key,
                                None if lengths0 is None else jnp.asarray(lengths0), bool(dynamic), estimator, solver)


@eqx.filter_jit
def _rig_closed_loop_jit(rig, ctrl, command, steps, period, substeps, noise_std, key, lengths0, dynamic, estimator,
                         solver):
    from ._fast import geometry

    n = rig.n
    geo = geometry(rig.robot)
    L0 = command.lengths(jnp.zeros(2)) if lengths0 is None else lengths0
    y0 = _rest_state(rig, L0)
    noise = noise_std * jax.random.normal(key, (steps,))
    ks = jnp.arange(steps)

    def step(carry, x):
        e, k = x
        L_act, y, a, st = carry
        th = tracker_theta(rig.robot, y[:n], estimator.tip_reading)
        L_app, st, _ = control_period(ctrl, command, st, th + e, period, estimator)
        out = (th, L_act, L_app, cable_tensions(rig, y[:n], L_act))
        if solver is None:
            L_act, y, a = _rig_substeps(rig, geo, (L_act, y, a), L_app, period / substeps, substeps, dynamic)
        else:
            (L_act, y), ok = _rig_period_diffrax(rig, (L_act, y), L_app, k * period, period, solver)
            y = jnp.where(ok, y, jnp.nan)
        return (L_act, y, a, st), out

    st0 = initial_period_state(jnp.mean(y0[:n]), L0, estimator)
    _, (th, L, Lc, u) = jax.lax.scan(step, (L0, y0, y0[:n], st0), (noise, ks))
    return RigTrajectory(t=jnp.arange(steps) * period, theta=th, lengths=L, command=Lc, u=u)


def final_window(t, theta, window: float, xp=jnp):
    """``(mask of the last window [s], mean, std)`` of ``theta`` over it: where a run ends up and its
    spread there (chatter, oscillation). ``xp``: numpy or jax.numpy."""
    last = t >= t[-1] - window
    w = last.astype(theta.dtype)
    fin = xp.sum(theta * w) / xp.sum(w)
    return last, fin, xp.sqrt(xp.sum(((theta - fin) ** 2) * w) / xp.sum(w))


def rig_run_metrics(traj: RigTrajectory, theta_ref, window: float = 2.0) -> dict:
    """Step-response metrics of a rig run (traceable, so vmap-able over a sweep).

    Keys: ``final_theta_deg`` (mean over the last ``window`` s), ``ss_error_deg`` (that minus
    theta_ref), ``std_last_deg`` (its spread: chatter or oscillation), ``overshoot_pct``
    (over the final value), ``rise_time_s`` (first time at 90 % of the final value),
    ``max_tension_N``, ``ok`` (finite).
    """
    t, th = traj.t, traj.theta
    _, fin, std = final_window(t, th, window)
    sgn = jnp.sign(fin)
    over = jnp.maximum(jnp.max(sgn * th) - jnp.abs(fin), 0.0) / jnp.maximum(jnp.abs(fin), 1e-12)
    hit = sgn * th >= 0.9 * jnp.abs(fin)
    rise = jnp.where(jnp.any(hit), t[jnp.argmax(hit)], jnp.nan)
    deg = 180.0 / jnp.pi
    return {"final_theta_deg": fin * deg, "ss_error_deg": (fin - theta_ref) * deg, "std_last_deg": std * deg,
            "overshoot_pct": 100.0 * over, "rise_time_s": rise, "max_tension_N": jnp.max(traj.u),
            "ok": jnp.all(jnp.isfinite(th))}
