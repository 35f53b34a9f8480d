"""Gain tuning: gamma for a target tip stiffness, K_d for a transient spec, and both jointly.

- :func:`tune_gamma`: gamma such that the exact model K_T(gamma) (see
  :mod:`tendon_jax._stiffness`) equals a target, by a safeguarded Newton iteration in
  log gamma on the differentiable K_T (implicit differentiation through the
  equilibrium solve), bracketed from a grid. K_T is *not* affine in gamma: it
  saturates as gamma grows (the common mode becomes rigid, the other n-1 joint modes
  keep their own stiffness), so targets outside [K_T(gamma_min), K_T(gamma_max)] are
  reported as infeasible with that reachable range, never answered with a wrong gamma.
- :func:`step_metrics` / :func:`smooth_step_metrics`: overshoot and 2 % settling time
  of a step response, exact and as a smooth surrogate.
- :func:`tune_kd`: K_d for overshoot <= x % and settling <= t_s on the sampled-data
  loop (20 Hz, measurement noise): true metrics on a log grid, then forward-mode
  gradient steps through diffrax on the smooth surrogate, then a check on the true
  metric.
- :func:`tune_joint`: (gamma, K_d, tau2) for a multi-term spec with optax, one set of
  gains per theta_ref target, vmapped over targets.

Tuning runs host-side loops over *iterations* (never over time steps); each
evaluation is one compiled, batched call.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_choice, check_positive
from ._control import Controller, control_law, equilibrium_tensions, is_feasible, min_feasible_tau2
from ._robot import Robot
from ._trajectory import Trajectory

if TYPE_CHECKING:
    from ._simulate import SolverOptions
from ._stiffness import _settled_equilibrium, closed_loop_joint_stiffness, tip_stiffness, transverse_stiffness

__all__ = [
    "GammaTuning",
    "InfeasibleTargetError",
    "tune_gamma",
    "stiffness_vs_gamma",
    "StepMetrics",
    "step_metrics",
    "smooth_step_metrics",
    "KdTuning",
    "tune_kd",
    "JointSpec",
    "JointTuning",
    "tune_joint",
]


class InfeasibleTargetError(ValueError):
    """A tuning target the controller cannot reach; the message gives the reachable range."""


# ---------------------------------------------------------------------------------
# gamma for a target K_T
# ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GammaTuning:
    """Result of :func:`tune_gamma` (host side, plain floats, SI units).

    - ``gamma``: the gain found [N m/rad] (nan when infeasible);
    - ``K_T``: the model K_T at ``gamma`` [N/m] (nan when infeasible);
    - ``target``: the target K_T [N/m];
    - ``feasible``: whether the target is reachable;
    - ``reachable``: ``(K_T(gamma_min), K_T(gamma_max))`` [N/m] over ``gamma_range``
      (min and max over the grid if K_T is not monotone);
    - ``gamma_range``: the gammas searched;
    - ``globally_convex``: n gamma < alpha2 (the corrected convexity condition; with the
      paper's alpha2 = 0.001 it fails for every useful gamma, so stability is local);
    - ``warnings``: tuple of strings (non-fatal: e.g. local stability only);
    - ``message``: one line, why infeasible (empty when feasible);
    - ``iterations``: Newton/bisection iterations after the grid;
    - ``equilibrium_tensions``: (u1, u2) at the equilibrium [N].
    """

    gamma: float
    K_T: float
    target: float
    feasible: bool
    reachable: tuple[float, float]
    gamma_range: tuple[float, float]
    globally_convex: bool
    warnings: tuple[str, ...]
    message: str
    iterations: int
    equilibrium_tensions: tuple[float, float]

    @property
    def K_T_N_per_mm(self) -> float:
        return self.K_T * 1e-3

    def raise_if_infeasible(self) -> "GammaTuning":
        """Raise :class:`InfeasibleTargetError` with the reachable range if infeasible."""
        if not self.feasible:
            raise InfeasibleTargetError(self.message)
        return self


def _with(ctrl, **kw):
    names = tuple(kw)
    return eqx.tree_at(lambda c: tuple(getattr(c, k) for k in names), ctrl,
                       tuple(jnp.asarray(kw[k], ctrl.gamma.dtype) for k in names))


@eqx.filter_jit
def _kt_report(plant, ctrl, log_gamma):
    """K_T, dK_T/dlog(gamma), solver ok, saturation, min Re eig(K), tensions at one gamma."""

    def kt(lg):
        c = _with(ctrl, gamma=jnp.exp(lg))
        # The root find runs without derivatives; a failed solve (NaN or a diverged Newton) is
        # reported as not ok and corrected from q_star, so that no NaN reaches a linear solve. The
        # one differentiable Newton correction from the stopped root gives the implicit-function
        # derivative dq/dlog(gamma) = -J^-1 dF/dlog(gamma) exactly.
        q, ok = _settled_equilibrium(plant, c, jnp.zeros((2,), c.theta_ref.dtype))
        K = closed_loop_joint_stiffness(plant, c, q)
        out = control_law(c, q, jnp.zeros_like(q))
        st = tip_stiffness(plant, q, K, out.u)
        return st.K_T, (ok, out.saturated, jnp.min(jnp.real(jnp.linalg.eigvals(K))), out.u_raw)

    (val, aux), grad = jax.value_and_grad(kt, has_aux=True)(log_gamma)
    return val, grad, aux


_kt_batch = eqx.filter_jit(eqx.filter_vmap(_kt_report, in_axes=(None, None, 0)))


def _why_not(ok, sat, eigmin, val) -> str:
    """The reason one K_T evaluation is not usable ('' if it is)."""
    if not ok:
        return "the closed-loop equilibrium solve failed (no rest state near theta_ref)"
    if sat:
        return "the equilibrium tensions leave [0, u_max]"
    if not eigmin > 0:
        return f"the joint stiffness K is not positive (min eigenvalue {eigmin:.3g} N m/rad): unstable equilibrium"
    if not np.isfinite(val):
        return "K_T is not finite"
    if not val > 0:
        return f"K_T = {val:.4g} N/m <= 0: the tip yields to a transverse push (the plant differs too much from the model)"
    return ""


def stiffness_vs_gamma(plant: Robot, ctrl: Controller, gammas: Float[Array, " m"], *, reasons: bool = False):
    """Exact model K_T [N/m] and dK_T/dgamma for each gamma in ``gammas`` (other gains from ``ctrl``).

    Returns numpy arrays ``(K_T, dK_T_dgamma, ok)`` of shape ``(m,)`` (and, with ``reasons``, a
    tuple of ``m`` strings: why each point is not ok, '' where it is). ``ok`` is False where the
    equilibrium solve failed (never an exception), tensions saturate, K is not positive
    (unstable) or K_T <= 0.
    """
    g = jnp.asarray(gammas, ctrl.gamma.dtype)
    val, dlog, (ok, sat, eigmin, _) = _kt_batch(plant, ctrl, jnp.log(g))
    val, dlog = np.asarray(val), np.asarray(dlog)
    why = tuple(_why_not(bool(o), bool(s), float(e), float(v))
                for o, s, e, v in zip(np.atleast_1d(ok), np.atleast_1d(sat), np.atleast_1d(eigmin), np.atleast_1d(val)))
    good = np.array([w == "" for w in why], bool).reshape(np.shape(val))
    out = (val, dlog / np.asarray(g), good)
    return out + (why,) if reasons else out


def tune_gamma(
    plant: Robot,
    target_K_T: float,
    theta_ref: float,
    *,
    tau2: float = 0.0,
    controller: Controller | None = None,
    gamma_range: tuple[float, float] = (1e-3, 1e3),
    n_grid: int = 25,
    rtol: float = 1e-6,
    max_iter: int = 50,
    runner=None,
) -> GammaTuning:
    """gamma [N m/rad] such that the closed-loop transverse tip stiffness equals ``target_K_T`` [N/m].

    **Arguments:** ``plant`` the robot; ``target_K_T`` [N/m]; ``theta_ref`` [rad];
    ``tau2`` the stiffening input tau2_star [N] (raises K_T through the per-link
    tension stiffening); ``controller``: template whose model, K_d and u_max are kept
    (default ``Controller.for_robot(plant)``); ``gamma_range`` searched (log grid of
    ``n_grid`` points, then safeguarded Newton in log gamma to relative ``rtol`` on
    K_T).

    Infeasible when the target lies outside the reachable range, when the equilibrium
    tensions would leave [0, u_max] (tau2 below :func:`min_feasible_tau2`), or when
    the solver fails; then ``feasible`` is False, ``gamma`` is nan and ``message`` says
    why with the reachable range. Returns :class:`GammaTuning`. ``runner(name, fn, args, static=...)``
    runs the one traced evaluation ``fn(args)`` (default: directly; the CLI keeps it on disk with
    :func:`tendon_jax._cli_cache.cached_program`).
    """
    check_positive("target_K_T", target_K_T)
    check_positive("tau2", tau2, allow_zero=True)
    g_lo, g_hi = (float(x) for x in gamma_range)
    if not (0 < g_lo < g_hi and math.isfinite(g_hi)):
        raise ValueError(f"gamma_range: need 0 < gamma_min < gamma_max < inf, got {gamma_range}")
    if controller is None:
        ctrl = Controller.for_robot(plant, theta_ref=theta_ref, gamma=1.0, tau2=tau2)
    else:
        ctrl = _with(controller, theta_ref=theta_ref, tau2=tau2)
    n = ctrl.n
    alpha2 = float(ctrl.alpha2)
    if runner is None:
        kt_report = _kt_report
    else:
        def kt_report(pl, c, lg):
            return runner("kt_report", lambda a: _kt_report(*a), (pl, c, lg))
    # K_T cannot be resolved below a few hundred ulps of its own precision
    rtol = max(float(rtol), 100 * float(jnp.finfo(ctrl.gamma.dtype).eps))

    def finish(gamma, kt, feasible, reach, msg, iters, u):
        warnings = []
        convex = bool(np.isfinite(gamma) and n * gamma < alpha2)
        if feasible and not convex:
            warnings.append(
                f"n*gamma = {n * gamma:.4g} >= alpha2 = {alpha2:.4g}: U_d is not globally convex, "
                "stability is local (erratum: the paper's condition gamma < alpha2 should read n*gamma < alpha2)"
            )
        return GammaTuning(
            gamma=float(gamma), K_T=float(kt), target=float(target_K_T), feasible=bool(feasible),
            reachable=(float(reach[0]), float(reach[1])), gamma_range=(g_lo, g_hi),
            globally_convex=convex, warnings=tuple(warnings), message=msg, iterations=int(iters),
            equilibrium_tensions=(float(u[0]), float(u[1])),
        )

    # Tensions that hold q_star do not depend on gamma (grad U_d(q_star) = 0): check them first.
    u_star = np.asarray(equilibrium_tensions(ctrl))
    if not bool(is_feasible(ctrl)):
        need = float(min_feasible_tau2(ctrl))
        hint = f"; tau2 >= {need:.4g} N is needed" if math.isfinite(need) and need > float(tau2) else ""
        return finish(float("nan"), float("nan"), False, (float("nan"), float("nan")),
                      f"target infeasible: holding theta_ref = {math.degrees(float(theta_ref)):.4g} deg needs tensions "
                      f"u = ({u_star[0]:.4g}, {u_star[1]:.4g}) N outside [0, u_max] with tau2 = {float(tau2):g} N{hint}",
                      0, u_star)
    xs = np.linspace(math.log(g_lo), math.log(g_hi), int(n_grid))
    # The grid reuses the one compiled scalar evaluation that the Newton steps need
    # (a loop over a few dozen gains, ~1 ms each, instead of a second, vmapped compile).
    reps = [kt_report(plant, ctrl, jnp.asarray(x, ctrl.gamma.dtype)) for x in xs]
    val, dlog, (ok, sat, eigmin, u_raw) = jax.tree.map(lambda *a: np.stack([np.asarray(v) for v in a]), *reps)
    val = np.asarray(val)
    good = np.asarray(ok) & ~np.asarray(sat) & (np.asarray(eigmin) > 0) & np.isfinite(val)
    u_raw = np.asarray(u_raw)
    nan = float("nan")
    unit = 1e-3  # messages in N/mm
    if not good.any():
        why = "tensions leave [0, u_max] at the equilibrium" if np.asarray(sat).all() else "no stable equilibrium"
        if np.asarray(sat).all() and float(theta_ref) < 0:
            why += " (for theta_ref < 0 cable 2 must pull: raise tau2)"
        return finish(nan, nan, False, (nan, nan), f"target infeasible: {why} for every gamma in "
                      f"[{g_lo:g}, {g_hi:g}]", 0, u_raw[0])
    reach = (float(val[good].min()), float(val[good].max()))
    if good[0] and good[-1]:
        reach_ends = (float(val[0]), float(val[-1]))
        if np.all(np.diff(val) >= 0):
            reach = reach_ends
    t = float(target_K_T)
    # first bracket [x_i, x_i+1] (both good) with the target inside
    idx = [i for i in range(len(xs) - 1)
           if good[i] and good[i + 1] and (val[i] - t) * (val[i + 1] - t) <= 0]
    if not idx:
        msg = (f"target K_T = {t * unit:.4g} N/mm is outside the reachable range "
               f"[{reach[0] * unit:.4g}, {reach[1] * unit:.4g}] N/mm for gamma in [{g_lo:g}, {g_hi:g}] "
               f"at theta_ref = {math.degrees(float(theta_ref)):.4g} deg, tau2 = {float(tau2):g} N")
        return finish(nan, nan, False, reach, msg, 0, u_raw[good][0])
    i = idx[0]
    a, b = xs[i], xs[i + 1]
    fa = val[i] - t
    x = a if abs(fa) < abs(val[i + 1] - t) else b
    iters = 0
    fx, gx = val[i] - t if x == a else val[i + 1] - t, dlog[i] if x == a else dlog[i + 1]
    fx, gx = float(fx), float(gx)
    u_now = u_raw[i]
    while abs(fx) > rtol * t and iters < max_iter:
        # Newton step, bisection if it leaves the bracket or the slope is useless
        step_ok = gx != 0 and np.isfinite(gx)
        x_new = x - fx / gx if step_ok else 0.5 * (a + b)
        if not (min(a, b) < x_new < max(a, b)):
            x_new = 0.5 * (a + b)
        v, d, (okx, satx, eigx, ux) = kt_report(plant, ctrl, jnp.asarray(x_new, ctrl.gamma.dtype))
        iters += 1
        if not (bool(okx) and not bool(satx) and float(eigx) > 0 and np.isfinite(float(v))):
            return finish(nan, nan, False, reach, "the equilibrium solve failed inside the bracket "
                          f"gamma in [{math.exp(a):.4g}, {math.exp(b):.4g}]", iters, u_raw[i])
        x, fx, gx, u_now = x_new, float(v) - t, float(d), np.asarray(ux)
        if (fx < 0) == (fa < 0):
            a, fa = x, fx
        else:
            b = x
    if abs(fx) > rtol * t:
        return finish(nan, nan, False, reach, f"no convergence to rtol {rtol:g} in {max_iter} iterations",
                      iters, u_now)
    return finish(math.exp(x), fx + t, True, reach, "", iters, u_now)


# ---------------------------------------------------------------------------------
# transient metrics
# ---------------------------------------------------------------------------------


class StepMetrics(eqx.Module):
    """Step-response metrics of theta(t) towards theta_ref.

    - ``overshoot_pct``: 100 max(theta - theta_ref)/(theta_ref - theta0), >= 0 [%];
    - ``settling_time``: last time |theta - theta_ref| > band |theta_ref - theta0|, [s]
      (``inf`` if still outside at the end: the run was too short or never settles);
    - ``peak_tension``: max applied tension [N];
    - ``final_error``: |theta(end) - theta_ref| [rad].
    """

    overshoot_pct: Float[Array, ""]
    settling_time: Float[Array, ""]
    peak_tension: Float[Array, ""]
    final_error: Float[Array, ""]


def _overshoot_last_outside(th, ref, band, xp=jnp):
    """``(overshoot [%], index of the last sample outside the band)`` of a step from ``th[0]`` to
    ``ref`` (-1: never outside); the band is a fraction of the step. ``xp``: numpy or jax.numpy."""
    step = ref - th[0]
    e = (th - ref) * xp.sign(step) / xp.abs(step)  # > 0: beyond the target
    over = 100.0 * xp.maximum(xp.max(e), 0.0)
    return over, xp.max(xp.where(xp.abs(e) > band, xp.arange(th.shape[0]), -1))


def step_metrics(traj: Trajectory, theta_ref, band: float = 0.02) -> StepMetrics:
    """Exact overshoot [%] and settling time [s] (``band`` = 0.02 for 2 %) of ``traj``."""
    th = traj.theta
    over, last_out = _overshoot_last_outside(th, theta_ref, band)
    ts = traj.ts
    settle = jnp.where(last_out < 0, ts[0],
                       jnp.where(last_out >= th.shape[0] - 1, jnp.inf,
                                 ts[jnp.minimum(last_out + 1, th.shape[0] - 1)] - ts[0]))
    return StepMetrics(overshoot_pct=over, settling_time=settle, peak_tension=jnp.max(traj.u),
                       final_error=jnp.abs(th[-1] - theta_ref))


def smooth_step_metrics(traj: Trajectory, theta_ref, band: float = 0.02, sharpness: float = 1000.0) -> StepMetrics:
    """Differentiable surrogates of :func:`step_metrics`.

    Overshoot: a log-sum-exp soft maximum of the normalised error (``sharpness`` per
    unit error) through a softplus; settling time: the soft maximum over samples of
    t w(t), with w = sigmoid((|e| - band) / (band / 10)) the soft indicator of "outside
    the band" (temperature T / 200 in time); peak tension: a soft maximum too. They
    over-estimate the exact values by at most about log(N) / sharpness (overshoot) and
    T log(N) / 200 (settling) for N samples.
    """
    th = traj.theta
    ts = traj.ts - traj.ts[0]
    step = theta_ref - th[0]
    e = (th - theta_ref) * jnp.sign(step) / jnp.abs(step)
    k = sharpness
    softmax_e = jax.nn.logsumexp(k * e) / k
    over = 100.0 * jax.nn.softplus(k * softmax_e) / k
    w = jax.nn.sigmoid((jnp.abs(e) - band) / (band / 10.0))
    T = ts[-1]
    kt = 200.0 / jnp.maximum(T, 1e-9)
    settle = jnp.clip(jax.nn.logsumexp(kt * ts * w) / kt, 0.0, T)
    peak = jax.nn.logsumexp(5.0 * traj.u) / 5.0
    return StepMetrics(overshoot_pct=over, settling_time=settle, peak_tension=peak,
                       final_error=jnp.abs(th[-1] - theta_ref))


# ---------------------------------------------------------------------------------
# K_d for a transient spec (sampled-data loop, noise)
# ---------------------------------------------------------------------------------

def transient_options() -> SolverOptions:
    """Default integrator for transient tuning (also ``TRANSIENT_OPTIONS``): Kvaerno5 at looser
    tolerances (rtol 1e-5) than the simulation default, with forward-mode derivatives (one scalar
    gain: one tangent); far more accurate than the 2 % band needs. It compiles in the time
    Kvaerno3 does and takes ~6x fewer steps on the sampled loop (measured, 1.5 s step at 20 Hz:
    898 steps, 0.28 s, against Kvaerno3's 5083 steps, 1.0 s; the true metrics agree to 1e-6).

    A function, not a module constant: building it imports diffrax, which the fast paths and
    a warm command line never need (~0.3 s of imports).
    """
    import diffrax

    from ._simulate import SolverOptions

    return SolverOptions(solver=diffrax.Kvaerno5(), rtol=1e-5, atol=1e-8, adjoint=diffrax.ForwardMode())


def __getattr__(name: str):  # TRANSIENT_OPTIONS, built on first use (PEP 562)
    if name == "TRANSIENT_OPTIONS":
        globals()[name] = value = transient_options()
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _ratios(over, settle, spec_over, spec_settle, xp):
    r_o = xp.where(xp.isinf(spec_over), 0.0, over / xp.maximum(spec_over, 1e-3))
    r_s = xp.where(xp.isinf(spec_settle), 0.0, settle / spec_settle)
    return r_o, r_s


@dataclasses.dataclass(frozen=True)
class KdTuning:
    """Result of :func:`tune_kd` (host side, SI units).

    - ``K_d``: the gain found [N m s/rad] (nan when no candidate meets the spec);
    - ``feasible``: whether the true metrics at ``K_d`` meet the spec;
    - ``overshoot_pct``, ``settling_time``: true metrics [%, s] at ``K_d`` (or at the
      best candidate when infeasible);
    - ``best_K_d``: the candidate with the smallest worst-case spec ratio (= ``K_d`` when feasible);
    - ``spec``: (max overshoot [%], max settling time [s]);
    - ``candidates``: ``(K_d, overshoot_pct, settling_time, surrogate cost, d cost / d log K_d)``
      for each evaluation (grid first, then the gradient iterates);
    - ``iterations``: gradient steps taken; ``message``: why infeasible (else empty).
    """

    K_d: float
    feasible: bool
    overshoot_pct: float
    settling_time: float
    best_K_d: float
    spec: tuple[float, float]
    candidates: tuple[tuple[float, float, float, float, float], ...]
    iterations: int
    message: str


@eqx.filter_jit
def _transient_eval(plant, ctrl, log_kd, n_save, horizon, rate, noise_std, key, options, band, spec, sharpness):
    """Surrogate cost, its derivative in log K_d (forward mode through diffrax) and the true metrics.

    One compiled program per setting (the save grid ``linspace(0, horizon, n_save)``, rate and
    noise are static), reused for every K_d of the grid and of the gradient steps.
    """
    from ._simulate import simulate_closed_loop

    ts = np.linspace(0.0, horizon, n_save)  # concrete: the number of control periods is structural
    spec_over, spec_settle = spec

    def f(lkd):
        c = _with(ctrl, K_d=jnp.exp(lkd))
        tr = simulate_closed_loop(plant, c, ts, rate=rate, noise_std=noise_std, key=key, options=options, throw=False)
        sm = smooth_step_metrics(tr, c.theta_ref, band, sharpness)
        true = step_metrics(tr, c.theta_ref, band)
        r_o, r_s = _ratios(sm.overshoot_pct, sm.settling_time, spec_over, spec_settle, jnp)
        cost = jax.nn.logsumexp(20.0 * jnp.stack([r_o, r_s])) / 20.0  # soft worst ratio
        return cost, (true, tr.ok)

    cost, dcost, (true, ok) = jax.jvp(lambda x: f(x), (log_kd,), (jnp.ones_like(log_kd),), has_aux=True)
    return cost, dcost, true, ok


class _GridRun(eqx.Module):
    # what step_metrics reads of a Trajectory: times, theta, tensions
    ts: Float[Array, " T"]
    theta: Float[Array, " T"]
    u: Float[Array, "T 2"]


@eqx.filter_jit
def _kd_batch(plant, ctrl, log_kds, duration, rate, noise_std, key, options, band):
    """True step metrics for a batch of K_d on the fast exponential scheme: one compiled, vmapped program."""
    from ._fast import integrate, step_times

    n = plant.n
    ts = jnp.asarray(step_times(duration, rate, options), ctrl.gamma.dtype)
    y0 = jnp.zeros((2 * n,), ctrl.gamma.dtype)

    def one(lkd):
        c = _with(ctrl, K_d=jnp.exp(lkd))
        (theta, u), _ = integrate(plant, c, y0, duration, rate=rate, noise_std=noise_std, key=key, options=options,
                                  record=lambda y, uu, sat: (jnp.mean(y[:n]), uu))
        m = step_metrics(_GridRun(ts=ts, theta=theta, u=u), c.theta_ref, band)
        ok = jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(u))
        return m, ok

    return jax.vmap(one)(log_kds)


def _tune_kd_fast(plant, ctrl, spec, lo, hi, rate, noise_std, key, horizon, dt_save, band, n_batch, runner=None):
    """Grid search in log K_d on the fast scheme: a batch of ``n_batch``, then a second batch around the best."""
    from ._fast import FastOptions

    period = 1.0 / rate
    m = max(1, math.ceil(period / dt_save - 1e-9))
    h = period / m
    options = FastOptions(scheme="exp", h0=h, growth=1.0, h_max=h)
    dtype = ctrl.gamma.dtype

    statics = (float(horizon), float(rate), float(noise_std))

    def program(args):
        pl, c, lkd, k = args
        met, ok = _kd_batch(pl, c, lkd, *statics, k, options, band)
        return {"over": met.overshoot_pct, "settle": met.settling_time, "ok": ok}

    def evaluate(xs):
        args = (plant, ctrl, jnp.asarray(xs, dtype), key)
        out = program(args) if runner is None else runner("kd_batch", program, args,
                                                          static=repr((statics, options, band)))
        over_arr, settle_arr, ok = out["over"], out["settle"], out["ok"]
        over = np.where(np.asarray(ok), np.asarray(over_arr), np.inf)
        settle = np.where(np.asarray(ok), np.asarray(settle_arr), np.inf)
        r_o, r_s = _ratios(over, settle, spec[0], spec[1], np)
        return over, settle, np.maximum(r_o, r_s)

    xs1 = np.linspace(math.log(lo), math.log(hi), n_batch)
    o1, s1, r1 = evaluate(xs1)
    i = int(np.argmin(r1))
    dx = xs1[1] - xs1[0]
    xs2 = np.linspace(max(math.log(lo), xs1[i] - dx), min(math.log(hi), xs1[i] + dx), n_batch)  # same shape: no recompile
    o2, s2, r2 = evaluate(xs2)
    xs, o, s, r = (np.concatenate(a) for a in ((xs1, xs2), (o1, o2), (s1, s2), (r1, r2)))
    nan = float("nan")
    return [(math.exp(x), float(oo), float(ss), float(rr), nan, float(rr)) for x, oo, ss, rr in zip(xs, o, s, r)], h


def tune_kd(
    plant: Robot,
    ctrl: Controller,
    *,
    overshoot_pct: float = 5.0,
    settling_time: float = 2.0,
    kd_range: tuple[float, float] = (0.01, 10.0),
    n_grid: int = 5,
    n_iter: int = 6,
    learning_rate: float = 0.3,
    rate: float = 20.0,
    noise_std: float = math.radians(0.02),
    key=None,
    horizon: float = 3.0,
    dt_save: float = 0.02,
    band: float = 0.02,
    sharpness: float = 1000.0,
    options: SolverOptions | None = None,
    solver: str = "diffrax",
    n_batch: int = 32,
    runner=None,
) -> KdTuning:
    """K_d [N m s/rad] meeting overshoot <= ``overshoot_pct`` % and 2 % settling <= ``settling_time`` s.

    Measured on a step from rest at q = 0 to ``ctrl.theta_ref`` of the sampled-data loop
    (``rate`` Hz, zero-order hold) with white noise of std ``noise_std`` [rad] on the
    measured theta (fixed ``key``: the metric is deterministic), over ``horizon`` s.
    The other gains come from ``ctrl``.

    Method: the true metrics on a log grid of ``n_grid`` K_d in ``kd_range``; from the
    best grid point, ``n_iter`` Adam steps (optax) in log K_d on a smooth surrogate
    (soft worst ratio of :func:`smooth_step_metrics` to the spec), differentiated in
    forward mode through diffrax; every iterate is checked on the true metric and the
    best candidate is returned. ``feasible`` is False, with a message giving the best
    candidate, when none meets the spec. Use ``inf`` to leave a spec term out.

    ``solver="fast"``: instead, the true metrics of ``n_batch`` log-spaced K_d as one vmapped
    batch on the exponential scheme of :mod:`tendon_jax._fast` (uniform steps that divide the
    period, at most ``dt_save``; the same noise draws), then a second batch of ``n_batch``
    between the best point's neighbours: one compiled program, evaluated twice, so the cost is
    computing, not compiling (``n_grid``, ``n_iter``, ``learning_rate``, ``sharpness`` and
    ``options`` are unused; the candidates' surrogate cost is the true worst ratio and its
    derivative nan). Settling times are resolved to the grid step (<= ``dt_save``). ``runner`` as
    in :func:`tune_gamma` (fast path only). ``options``: the diffrax path's solver (default
    :func:`transient_options`).
    """
    check_positive("horizon", horizon)
    check_positive("dt_save", dt_save)
    check_positive("rate", rate)
    if not (overshoot_pct >= 0 and settling_time > 0):
        raise ValueError(f"spec: need overshoot_pct >= 0 and settling_time > 0, got {overshoot_pct}, {settling_time}")
    lo, hi = (float(x) for x in kd_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"kd_range: need 0 < K_d_min < K_d_max < inf, got {kd_range}")
    if key is None:
        key = jax.random.PRNGKey(0)
    check_choice("solver", solver, ("diffrax", "fast"))
    spec = (float(overshoot_pct), float(settling_time))
    if solver == "fast":
        if not (isinstance(n_batch, int) and n_batch >= 3):
            raise ValueError(f"n_batch: expected an integer >= 3, got {n_batch!r}")
        cands, _ = _tune_kd_fast(plant, ctrl, spec, lo, hi, float(rate), float(noise_std), key, float(horizon),
                                 float(dt_save), band, n_batch, runner)
        return _kd_result(cands, spec, lo, hi, rate, noise_std, 0)
    import optax

    options = transient_options() if options is None else options
    ts = np.linspace(0.0, horizon, int(round(horizon / dt_save)) + 1)
    dtype = ctrl.gamma.dtype
    spec_arr = (jnp.asarray(spec[0], dtype), jnp.asarray(spec[1], dtype))

    def evaluate(lkd):
        cost, dcost, true, ok = _transient_eval(
            plant, ctrl, jnp.asarray(lkd, dtype), int(ts.shape[0]), float(ts[-1]), float(rate), float(noise_std), key,
            options, band, spec_arr, sharpness,
        )
        over, settle = float(true.overshoot_pct), float(true.settling_time)
        if not bool(ok):
            over, settle = float("inf"), float("inf")
        r_o, r_s = _ratios(over, settle, spec[0], spec[1], np)
        return float(cost), float(dcost), over, settle, float(max(r_o, r_s))

    cands = []  # (K_d, overshoot, settling, surrogate cost, d cost / d log K_d, worst true ratio)
    for x in np.linspace(math.log(lo), math.log(hi), int(n_grid)):
        c, d, o, s, r = evaluate(x)
        cands.append((math.exp(x), o, s, c, d, r))
    best = min(range(len(cands)), key=lambda i: cands[i][5])
    x = jnp.asarray(math.log(cands[best][0]), dtype)
    opt = optax.adam(learning_rate)
    state = opt.init(x)
    d = cands[best][4]
    for _ in range(int(n_iter)):
        upd, state = opt.update(jnp.asarray(d, dtype), state)
        x = jnp.clip(optax.apply_updates(x, upd), math.log(lo), math.log(hi))
        c, d, o, s, r = evaluate(float(x))
        cands.append((math.exp(float(x)), o, s, c, d, r))
    return _kd_result(cands, spec, lo, hi, rate, noise_std, n_iter)


def _kd_result(cands, spec, lo, hi, rate, noise_std, n_iter) -> KdTuning:
    best = min(cands, key=lambda t: t[5])
    feasible = best[5] <= 1.0
    msg = "" if feasible else (
        f"no K_d in [{lo:g}, {hi:g}] meets overshoot <= {spec[0]:g} % and 2 % settling <= {spec[1]:g} s "
        f"(sampled {rate:g} Hz, noise {math.degrees(noise_std):g} deg): best K_d = {best[0]:.4g} gives "
        f"overshoot {best[1]:.3g} %, settling {best[2]:.3g} s"
    )
    return KdTuning(
        K_d=best[0] if feasible else float("nan"), feasible=feasible, overshoot_pct=best[1],
        settling_time=best[2], best_K_d=best[0], spec=spec,
        candidates=tuple(c[:5] for c in cands), iterations=int(n_iter), message=msg,
    )


# ---------------------------------------------------------------------------------
# joint tuning of (gamma, K_d, tau2), batched over theta_ref targets
# ---------------------------------------------------------------------------------


class JointSpec(eqx.Module):
    """A multi-term spec for :func:`tune_joint` (SI units; ``inf`` leaves a term out).

    - ``K_T``: target transverse tip stiffness [N/m];
    - ``overshoot_pct``: max overshoot [%]; ``settling_time``: max 2 % settling time [s];
    - ``u_max``: max tension over the step response [N];
    - ``weights``: ``(4,)`` weights of the stiffness, overshoot, settling and tension terms.
    """

    K_T: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    overshoot_pct: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=5.0)
    settling_time: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=2.0)
    u_max: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=jnp.inf)
    weights: Float[Array, " 4"] = eqx.field(converter=jnp.asarray, default=(100.0, 1.0, 1.0, 1.0))


@dataclasses.dataclass(frozen=True)
class JointTuning:
    """Result of :func:`tune_joint`: one row per theta_ref target (numpy arrays, SI units).

    ``gamma``, ``K_d``, ``tau2`` ``(B,)`` gains; ``K_T`` [N/m], ``overshoot_pct``,
    ``settling_time`` [s], ``peak_tension`` [N]: the *true* metrics at those gains on the
    sampled-data loop; ``meets_spec`` ``(B,)``; ``loss_history`` ``(iterations + 1, B)``
    (the loss of every iterate; the gains returned are each target's best iterate);
    ``loss`` ``(B,)`` at the returned gains.
    """

    theta_ref: np.ndarray
    gamma: np.ndarray
    K_d: np.ndarray
    tau2: np.ndarray
    K_T: np.ndarray
    overshoot_pct: np.ndarray
    settling_time: np.ndarray
    peak_tension: np.ndarray
    meets_spec: np.ndarray
    loss_history: np.ndarray
    loss: np.ndarray


def _hinge(x):
    return jax.nn.softplus(20.0 * x) / 20.0


def _joint_loss(z, plant, template, theta_ref, spec, ts, rate, noise_std, key, options, band, sharpness):
    gamma, K_d, tau2 = jnp.exp(z[0]), jnp.exp(z[1]), jax.nn.softplus(z[2])
    from ._simulate import simulate_closed_loop

    c = _with(template, theta_ref=theta_ref, gamma=gamma, K_d=K_d, tau2=tau2)
    kt = transverse_stiffness(plant, c)
    tr = simulate_closed_loop(plant, c, ts, rate=rate, noise_std=noise_std, key=key, options=options, throw=False)
    sm = smooth_step_metrics(tr, theta_ref, band, sharpness)
    true = step_metrics(tr, theta_ref, band)
    w = spec.weights
    fin = lambda x: jnp.where(jnp.isinf(x), 1.0, x)  # noqa: E731
    terms = jnp.stack([
        (kt / spec.K_T - 1.0) ** 2,
        jnp.where(jnp.isinf(spec.overshoot_pct), 0.0, _hinge(sm.overshoot_pct / jnp.maximum(fin(spec.overshoot_pct), 1e-3) - 1.0) ** 2),
        jnp.where(jnp.isinf(spec.settling_time), 0.0, _hinge(sm.settling_time / fin(spec.settling_time) - 1.0) ** 2),
        jnp.where(jnp.isinf(spec.u_max), 0.0, _hinge(sm.peak_tension / fin(spec.u_max) - 1.0) ** 2),
    ])
    return jnp.sum(w * terms), (kt, true, tr.ok)


def tune_joint(
    plant: Robot,
    theta_refs: Float[Array, " B"],
    spec: JointSpec,
    *,
    init: tuple[float, float, float] = (1.0, 1.0, 1.0),
    controller: Controller | None = None,
    iterations: int = 20,
    learning_rate: float = 0.1,
    rate: float = 20.0,
    noise_std: float = math.radians(0.02),
    key=None,
    horizon: float = 3.0,
    dt_save: float = 0.02,
    band: float = 0.02,
    sharpness: float = 1000.0,
    options: SolverOptions | None = None,
) -> JointTuning:
    """Tune (gamma, K_d, tau2) for each theta_ref target with optax Adam (one gain set per target).

    The loss per target is sum_k w_k term_k with (K_T/K_T* - 1)^2 and squared soft hinges
    of the smooth overshoot, settling and peak-tension ratios to the spec, on the
    sampled-data loop (``rate`` Hz, noise ``noise_std`` rad, fixed ``key``). Parameters are
    log gamma, log K_d and softplus^-1 tau2; gradients go through diffrax and the implicit
    equilibrium solve, in forward mode (three tangents) when ``options.adjoint`` is
    ``diffrax.ForwardMode()`` (the default), else in reverse mode; vmapped over the ``(B,)``
    targets ``theta_refs`` [rad], one compiled program for every iteration.
    ``init`` = (gamma, K_d, tau2) start for all targets. The result carries the *true*
    metrics at the final gains and whether they meet the spec. ``options``: the diffrax solver
    (default :func:`transient_options`: Kvaerno5, rtol 1e-5, forward mode; forward mode compiles
    in about 60 % of the time of reverse mode here and runs faster).
    """
    import diffrax
    import optax

    if options is None:
        options = transient_options()
    if key is None:
        key = jax.random.PRNGKey(0)
    theta_refs = jnp.atleast_1d(jnp.asarray(theta_refs, float))
    B = theta_refs.shape[0]
    template = Controller.for_robot(plant, theta_ref=0.0) if controller is None else controller
    ts = np.linspace(0.0, horizon, int(round(horizon / dt_save)) + 1)
    g0_, kd0, t20 = (float(x) for x in init)
    check_positive("init gamma", g0_)
    check_positive("init K_d", kd0)
    check_positive("init tau2", t20)
    z0 = jnp.tile(jnp.array([math.log(g0_), math.log(kd0), math.log(math.expm1(t20))]), (B, 1))
    opt = optax.adam(learning_rate)

    def loss(z, th):
        return _joint_loss(z, plant, template, th, spec, ts, float(rate), float(noise_std), key, options, band, sharpness)

    if isinstance(options.adjoint, diffrax.ForwardMode):
        # three parameters: three tangents through the solve, with the primal computed once
        def value_and_grad(z, th):
            g, (lv, aux) = jax.jacfwd(lambda zz: (lambda o: (o[0], o))(loss(zz, th)), has_aux=True)(z)
            return (lv, aux), g
    else:
        value_and_grad = jax.value_and_grad(loss, has_aux=True)
    # One compiled program for the B gradients of every iteration, reused for the final check
    # (called eagerly, each iteration would re-dispatch the whole traced loss op by op; a
    # separate loss-only program would cost a second compilation, ~10 s, for two calls).
    vg = jax.jit(jax.vmap(value_and_grad))

    def vloss(z, th):
        return vg(z, th)[0]
    state = opt.init(z0)
    z = z0
    hist = []
    best_z, best_l = z0, jnp.full((B,), jnp.inf)
    for _ in range(int(iterations)):
        (lv, _), g = vg(z, theta_refs)
        hist.append(np.asarray(lv))
        # Adam's first steps have the full learning rate whatever the gradient: keep the
        # best iterate of each target, not the last one.
        better = jnp.isfinite(lv) & (lv < best_l)
        best_z = jnp.where(better[:, None], z, best_z)
        best_l = jnp.where(better, lv, best_l)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, state = opt.update(g, state)
        z = optax.apply_updates(z, upd)
    lv, (kt, true, ok) = vloss(z, theta_refs)
    hist.append(np.asarray(lv))
    better = jnp.isfinite(lv) & (lv < best_l)
    z = jnp.where(better[:, None], z, best_z)
    lv, (kt, true, ok) = vloss(z, theta_refs)
    gamma, K_d, tau2 = np.exp(np.asarray(z[:, 0])), np.exp(np.asarray(z[:, 1])), np.asarray(jax.nn.softplus(z[:, 2]))
    over, settle, peak = np.asarray(true.overshoot_pct), np.asarray(true.settling_time), np.asarray(true.peak_tension)
    kt = np.asarray(kt)
    meets = (np.asarray(ok) & (np.abs(kt / float(spec.K_T) - 1) <= 1e-2) & (over <= float(spec.overshoot_pct))
             & (settle <= float(spec.settling_time)) & (peak <= float(spec.u_max)))
    return JointTuning(
        theta_ref=np.asarray(theta_refs), gamma=gamma, K_d=K_d, tau2=tau2, K_T=kt, overshoot_pct=over,
        settling_time=settle, peak_tension=peak, meets_spec=meets, loss_history=np.stack(hist), loss=np.asarray(lv),
    )
