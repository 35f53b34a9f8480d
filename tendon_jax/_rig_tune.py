"""Tuning gamma for a tip-stiffness spec on the rig plant (length-driven elastic cables).

The rig's K_T(gamma) is not the tension-input model's affine kappa1 gamma + kappa2: the
cables' stretch and the joints' load-dependent friction stiffen the robot whatever gamma
is, so the reachable range does not start near zero. :func:`tune_gamma_rig` brackets the
target on a log grid (one vmapped, compiled evaluation), then narrows the bracket in log gamma,
:data:`GAMMA_BATCH` points per call of the same program.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import Controller, equilibrium_tensions, is_feasible, min_feasible_tau2
from ._rig import LengthCommand, RigPlant, final_window, rig_closed_loop


@dataclasses.dataclass
class RigGammaTuning:
    """Result of :func:`tune_gamma_rig`.

    ``gamma`` [N m/rad] (nan when infeasible), ``K_T`` [N/m] reached, ``target`` [N/m],
    ``feasible``, ``reachable`` ``(lo, hi)`` [N/m] over the searched gamma range,
    ``theta_pushed`` [rad] where the rig is pushed (theta_ref: the drive offset holds it there, as
    the robot was; ``theta_ss`` is an older name of it), ``message``, ``monotone`` (K_T increasing
    in gamma on the grid's usable points), ``grid`` ``(gammas, K_T)``; at the tuned gamma (nan when infeasible):
    ``drive_offset`` [m] (the taut-cable offset that holds theta_ref, :func:`~tendon_jax.taut_offset_at`)
    and ``tensions`` ``(u1, u2)`` [N] there.
    """

    gamma: float
    K_T: float
    target: float
    feasible: bool
    reachable: tuple
    theta_pushed: float
    message: str
    monotone: bool
    grid: tuple
    drive_offset: float = math.nan
    tensions: tuple = (math.nan, math.nan)

    @property
    def K_T_N_per_mm(self) -> float:
        """K_T in N/mm."""
        return self.K_T * 1e-3

    @property
    def theta_ss(self) -> float:
        """:attr:`theta_pushed` (its name before session 26: where the rig is pushed, not where its
        own loop settles; :func:`~tendon_jax.closed_loop_theta` gives that)."""
        return self.theta_pushed


def _with_gamma(template: Controller, gamma):
    return eqx.tree_at(lambda c: c.gamma, template, jnp.asarray(gamma, dtype=template.gamma.dtype))


def rig_stiffness_vs_gamma(rig: RigPlant, template: Controller, command: LengthCommand, gammas, estimator=None):
    """``(K_T [N/m], theta_ss [rad])`` of the rig under ``template`` with each gamma in ``gammas`` (vmapped);
    ``estimator``: the controller's implementation (:func:`tendon_jax.as_run_law`; ``None``: the paper's law).

    Host side (not traceable: ``gammas`` and the results pass through numpy); a scalar gamma
    is one point, shape ``(1,)``. ``gammas`` is padded (its last value repeated) to a power of two of at least
    :data:`GAMMA_BATCH`, so that every call up to that many gammas (a tuning's grid, its section
    steps and its final point) is one compiled program (on the command line, with its cache on, also kept as
    a traced artefact: a repeated ``tune`` skips tracing it)."""
    p = _gamma_points(rig, template, command, gammas, estimator)
    return jnp.asarray(p["K_T"]), jnp.asarray(p["theta"])


def _gamma_points(rig: RigPlant, template: Controller, command: LengthCommand, gammas, estimator=None) -> dict:
    # rig_stiffness_vs_gamma's program, every output as numpy: K_T, theta (where the loop is
    # pushed), the drive offset that holds theta_ref and the tensions there (one program: the
    # tune command's notes need them at the tuned gamma, a second program cost ~3 s cold)
    from ._cli_cache import cached_program

    g = np.atleast_1d(np.asarray(jnp.asarray(gammas)))  # host side: no eager op to compile per shape
    if g.ndim != 1 or g.shape[0] == 0:
        raise ValueError(f"gammas: expected a non-empty 1-d array, got shape {tuple(g.shape)}")
    m = g.shape[0]
    size = max(GAMMA_BATCH, 1 << (m - 1).bit_length())
    g = np.concatenate([g, np.full(size - m, g[-1], g.dtype)])
    out = cached_program("rig_k_vs_gamma", lambda a: _stiffness_vs_gamma(*a),
                         (rig, template, command, jnp.asarray(g), estimator))
    return {k: np.asarray(v)[:m] for k, v in out.items()}


def _usable(p: dict) -> np.ndarray:
    # where a point of _gamma_points has a K_T to tune on: finite and > 0, at a statically stable
    # equilibrium (every eigenvalue of the loop's joint stiffness with a real part > 0)
    K, e = np.asarray(p["K_T"]), np.asarray(p["eig_min"])
    return np.isfinite(K) & (K > 0) & np.isfinite(e) & (e > 0)


#: :func:`tune_gamma_rig` returns a gamma only where the rig's K_T there is the target to this
#: relative tolerance (the bracket ends 1e-9 wide in log gamma: far tighter where K_T is smooth)
TARGET_RTOL = 1e-6

#: :func:`rig_stiffness_vs_gamma` evaluates at least this many gammas per call (one compiled
#: program for a tuning's grid, its section steps and its point; ~3 ms a call once compiled)
GAMMA_BATCH = 64


def _stiffness_vs_gamma(rig, template, command, gammas, estimator):
    from ._rig import rig_pushed_point

    def one(g):
        p = rig_pushed_point(rig, _with_gamma(template, g), command, estimator=estimator, stability=True)
        return {k: p[k] for k in ("K_T", "theta", "drive_offset", "tensions", "eig_min")}

    return jax.vmap(one)(gammas)


def tune_gamma_rig(rig: RigPlant, template: Controller, command: LengthCommand, target: float,
                   gamma_range=(1e-3, 1e3), grid: int = 33, iters: int = 40, estimator=None) -> RigGammaTuning:
    """gamma such that the rig's closed-loop K_T equals ``target`` [N/m] at ``template.theta_ref``.

    ``template`` gives the controller's model, set-point, tau2 (its gamma is replaced);
    ``estimator`` the controller's implementation (the params file's; ``None``: the paper's law).
    Infeasible targets (outside the K_T reached over ``gamma_range``) return
    ``feasible=False`` with the reachable range in ``message``; so does a set-point whose law
    asks for a negative cable tension with the template's tau2 (the message names the tau2 that
    would hold it; the rig is not simulated then).

    Method: ``grid`` log-spaced gammas bracket the target (the first interval from the smallest
    gamma that crosses it, K_T rising or falling there), then at most ``iters`` section steps of
    :data:`GAMMA_BATCH` points each narrow the bracket to 1e-9 in log gamma (5 calls on a grid of 33
    over 1e-3 .. 1e3; unusable points stay inside the bracket), and one more call gives K_T, theta,
    the drive offset and the tensions at its middle. A point is usable where its K_T is finite and
    > 0 and the loop's joint stiffness K there is stable (every eigenvalue with a real part > 0: a
    positive K_T does not imply it). That gamma is returned only when it is usable and its K_T is
    the target within :data:`TARGET_RTOL` (else ``feasible=False``: K_T(gamma) jumps over the
    target, has no value or an unstable K, inside the bracket).
    """
    if not (isinstance(target, (int, float)) and math.isfinite(target) and target > 0):
        raise ValueError(f"target: expected a stiffness > 0 [N/m], got {target!r}")
    lo, hi = gamma_range
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"gamma_range: expected 0 < lo < hi, got {gamma_range!r}")
    if not bool(is_feasible(template)):
        # the law's tensions at the set-point do not depend on gamma (grad U_d(q_star) = 0)
        u = np.asarray(equilibrium_tensions(template))
        um = float(template.u_max)
        msg = (f"target infeasible: holding theta_ref = {math.degrees(float(template.theta_ref)):.4g} deg needs tensions "
               f"u = ({u[0]:.4g}, {u[1]:.4g}) N outside [0, u_max = {um:g}] with tau2 = {float(template.tau2):g} N")
        if np.any(u < 0):
            need = float(min_feasible_tau2(template))
            msg += f"; tau2 >= {need:.4g} N is needed" if math.isfinite(need) else "; no tau2 holds it"
        else:
            msg += "; above u_max: a lower tau2 or a higher u_max"
        return RigGammaTuning(math.nan, math.nan, target, False, (math.nan, math.nan), math.nan, msg, False,
                              (np.empty(0), np.empty(0)))
    gs = np.geomspace(lo, hi, grid)
    pts = _gamma_points(rig, template, command, gs, estimator)
    K = pts["K_T"]
    ok = _usable(pts)
    if not ok.any():
        from ._rig import no_offset_reason, taut_offset_at

        msg = "the rig has no stable closed-loop equilibrium at this set-point for any gamma searched"
        # the drive offset that holds theta_ref does not depend on gamma: say so when it is what failed
        if not math.isfinite(float(taut_offset_at(rig, template, command, template.theta_ref, estimator))):
            msg = (f"{no_offset_reason(rig, math.degrees(float(template.theta_ref)))}, so the model gives no K_T at "
                   "this set-point")
        elif np.any(np.isfinite(K) & (K > 0)):
            msg += (f" (K_T > 0 at some, but the loop's joint stiffness has an eigenvalue <= 0 there: least "
                    f"{float(np.nanmax(pts['eig_min'])):.3g} N m/rad)")
        return RigGammaTuning(math.nan, math.nan, target, False, (math.nan, math.nan), math.nan, msg, False, (gs, K))
    reach = (float(K[ok].min()), float(K[ok].max()))
    monotone = bool(np.all(np.diff(K[ok]) > 0))
    if not (reach[0] <= target <= reach[1]):
        msg = (f"target K_T = {target * 1e-3:.4g} N/mm is not reachable on this rig at theta_ref = "
               f"{math.degrees(float(template.theta_ref)):.4g} deg: gamma in [{lo:g}, {hi:g}] gives "
               f"K_T in [{reach[0] * 1e-3:.4g}, {reach[1] * 1e-3:.4g}] N/mm")
        return RigGammaTuning(math.nan, math.nan, target, False, reach, math.nan, msg, monotone, (gs, K))
    # bracket: the first grid interval (from the smallest gamma) that crosses the target, rising or
    # falling; sgn orients it so that sgn (K - target) goes from <= 0 at a to >= 0 at b
    f = K - target
    idx = np.flatnonzero(ok[:-1] & ok[1:] & (f[:-1] * f[1:] <= 0))
    if idx.size == 0:
        j = int(np.argmin(np.abs(np.where(ok, K, np.inf) - target)))
        a = b = math.log(gs[j])
        sgn = 1.0
    else:
        a, b = math.log(gs[idx[0]]), math.log(gs[idx[0] + 1])
        sgn = 1.0 if K[idx[0] + 1] >= K[idx[0]] else -1.0
    # a section search in log gamma: each call evaluates GAMMA_BATCH points inside the bracket (the
    # same compiled program as the grid), which shrinks it GAMMA_BATCH + 1 times (a bisection of
    # single points, padded to that batch, shrank it twice per call: 5 calls instead of ~28)
    for _ in range(iters if a != b else 0):
        if b - a < 1e-9:
            break
        xs = np.linspace(a, b, GAMMA_BATCH + 2)[1:-1]
        pm = _gamma_points(rig, template, command, np.exp(xs), estimator)
        fm = sgn * (pm["K_T"] - target)
        # the invariant sgn (K(a) - target) <= 0 <= sgn (K(b) - target), both points usable (a
        # finite K_T > 0, a stable K): the first such point at or past the target closes the
        # bracket, the last one short of it before that opens it; unusable points stay inside
        good = _usable(pm)
        past = np.flatnonzero(good & (fm >= 0))
        j = int(past[0]) if past.size else xs.size
        short = np.flatnonzero(good[:j] & (fm[:j] < 0))
        a2, b2 = (xs[short[-1]] if short.size else a), (xs[j] if j < xs.size else b)
        if (a2, b2) == (a, b):  # every point inside is unusable: nothing narrows it
            break
        a, b = a2, b2
    g = math.exp(0.5 * (a + b))
    pt = _gamma_points(rig, template, command, np.array([g]), estimator)
    Kg, thg = float(pt["K_T"][0]), float(pt["theta"][0])
    if not (bool(_usable(pt)[0]) and abs(Kg - target) <= TARGET_RTOL * target):
        unstable = math.isfinite(Kg) and Kg > 0 and not float(pt["eig_min"][0]) > 0
        msg = (f"target K_T = {target * 1e-3:.4g} N/mm is not reached on this rig at theta_ref = "
               f"{math.degrees(float(template.theta_ref)):.4g} deg although it lies inside the range searched "
               f"([{reach[0] * 1e-3:.4g}, {reach[1] * 1e-3:.4g}] N/mm): K_T(gamma) jumps over it or has no value between "
               f"gamma = {math.exp(a):.6g} and {math.exp(b):.6g} (K_T there {Kg * 1e-3:.4g} N/mm; "
               + (f"the loop's joint stiffness has an eigenvalue of {float(pt['eig_min'][0]):.3g} N m/rad there: "
                  "an unstable equilibrium)" if unstable else "a loop without a stable equilibrium there)"))
        return RigGammaTuning(math.nan, math.nan, target, False, reach, math.nan, msg, monotone, (gs, K))
    msg = f"gamma = {g:.6g} gives K_T = {Kg * 1e-3:.6g} N/mm on the rig at {math.degrees(thg):.4g} deg"
    return RigGammaTuning(g, Kg, target, True, reach, thg, msg, monotone, (gs, K), float(pt["drive_offset"][0]),
                          tuple(float(x) for x in pt["tensions"][0]))


# ---------------------------------------------------------------------------------
# K_d for a transient spec, on the rig as it ran
# ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RigKdTuning:
    """Result of :func:`tune_kd_rig` (host side, SI units).

    - ``K_d``: the gain found [N m s/rad] (nan when no candidate meets the spec);
    - ``feasible``; ``overshoot_pct``, ``settling_time`` [s], ``final_theta`` [rad] (where the
      loop settles), ``std_last`` [rad] (its spread over the final window) at ``K_d`` or, when
      infeasible, at ``best_K_d`` (the candidate with the smallest worst spec ratio);
    - ``spec``: (max overshoot [%], max settling time [s]);
    - ``candidates``: ``(K_d, overshoot_pct, settling_time)`` for every run (the grid, then the
      refinement between the best grid point's neighbours); ``message``: why infeasible (else empty);
    - ``rate`` [Hz], ``horizon`` [s]: the loop simulated.
    """

    K_d: float
    feasible: bool
    overshoot_pct: float
    settling_time: float
    final_theta: float
    std_last: float
    best_K_d: float
    spec: tuple
    candidates: tuple
    message: str
    rate: float = 18.0
    horizon: float = 8.0


def rig_step_metrics(t, theta, window: float = 1.5, band: float = 0.02) -> dict:
    """Overshoot [%] and ``band`` settling time [s] of a rig step response (traceable, vmap-able).

    Relative to where the run settles (the mean over the last ``window`` s), not to theta*: the
    rig settles a little off its set-point (the drives' zero, the model's statics), and a band
    of 2 % of a 5 deg step is 0.1 deg. ``settling_time`` is the first time after which theta stays
    within ``band`` of the step about that final value, ``inf`` when it leaves the band inside
    the final window (an oscillation, or a drift) or the run is not finite. Keys also
    ``final_theta`` [rad] and ``std_last`` [rad]. numpy in, numpy out (a measured run, host side:
    no compilation per run length); jax arrays or tracers in, jax out.
    """
    xp = np if isinstance(t, np.ndarray) and isinstance(theta, np.ndarray) else jnp
    t, th = xp.asarray(t), xp.asarray(theta)
    last, fin, std = final_window(t, th, window, xp)  # as rig_run_metrics
    from ._tune import _overshoot_last_outside  # the tension plant's step metrics, about the final value

    over, last_out = _overshoot_last_outside(th, fin, band, xp)
    settle = xp.where(last_out < 0, 0.0, t[xp.clip(last_out + 1, 0, th.shape[0] - 1)] - t[0])
    settled = (last_out < 0) | ~last[xp.clip(last_out, 0, th.shape[0] - 1)]
    ok = xp.all(xp.isfinite(th))
    return {"overshoot_pct": xp.where(ok, over, xp.inf), "settling_time": xp.where(ok & settled, settle, xp.inf),
            "final_theta": fin, "std_last": std}


def _kd_batch(rig, ctrl, command, kds, duration, rate, noise_std, key, estimator, band):
    def one(kd):
        c = eqx.tree_at(lambda c: c.K_d, ctrl, kd)
        tr = rig_closed_loop(rig, c, command, duration, rate, noise_std=noise_std, key=key, estimator=estimator)
        return rig_step_metrics(tr.t, tr.theta, band=band)

    return jax.vmap(one)(kds)


def _kd_program(a):
    rig, ctrl, command, kds, noise, key, est, (horizon, rate, band) = a
    return _kd_batch(rig, ctrl, command, kds, horizon, rate, noise, key, est, band)


_kd_program_jit = eqx.filter_jit(_kd_program)


def tune_kd_rig(rig: RigPlant, ctrl: Controller, command: LengthCommand, *, overshoot_pct: float = 5.0,
                settling_time: float = 2.0, kd_range=(0.01, 10.0), n_batch: int = 32, rate: float = 18.0,
                noise_std: float = math.radians(0.02), key=None, horizon: float | None = None, band: float = 0.02,
                estimator=None, runner=None) -> RigKdTuning:
    """K_d [N m s/rad] for which the rig's step from rest meets overshoot <= ``overshoot_pct`` % and
    2 % settling <= ``settling_time`` s, simulated as it ran (:func:`~tendon_jax.rig_closed_loop`:
    from rest at the rig's :attr:`~tendon_jax.RigPlant.home`, where an identified rig's runs began,
    else at the zero-tension command).

    ``ctrl``: the controller (its gamma, tau2, theta* and model; its K_d is replaced); ``estimator``
    the controller's implementation (the params file's: its damping term's scale and sign
    included, :attr:`~tendon_jax.Estimator.damping_scale`); ``rate`` [Hz] (the rig's ~18 Hz),
    tracker noise ``noise_std`` [rad] with a fixed ``key`` (deterministic); ``horizon`` [s]
    (default max(8, settling_time + 4): one program for every spec up to 4 s). Metrics: :func:`rig_step_metrics` (about the final
    value). Method: ``n_batch`` log-spaced K_d in ``kd_range`` as one vmapped program, then
    ``n_batch`` more between the best one's neighbours (the same program): the candidate with the
    smallest worst ratio to the spec is returned, ``feasible`` False (with the best candidate in
    ``message``) when none meets it. ``inf`` leaves a spec term out (an overshoot-only spec does not ask
    the loop to settle; a diverged run fails every spec). The ratios are :func:`tendon_jax._tune.tune_kd`'s
    (an overshoot spec of 0 is read as 1e-3 %). ``runner(name, fn, args)``: how the batch runs
    (the command line's cached program; default ``equinox.filter_jit``).
    """
    if not (overshoot_pct >= 0 and settling_time > 0):
        raise ValueError(f"spec: need overshoot_pct >= 0 and settling_time > 0, got {overshoot_pct}, {settling_time}")
    lo, hi = (float(x) for x in kd_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"kd_range: need 0 < K_d_min < K_d_max < inf, got {kd_range}")
    if not (isinstance(n_batch, int) and n_batch >= 3):
        raise ValueError(f"n_batch: expected an integer >= 3, got {n_batch!r}")
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate: expected a control rate > 0 [Hz], got {rate!r}")
    if horizon is None:
        horizon = max(8.0, float(settling_time) + 4.0) if math.isfinite(settling_time) else 8.0
    if not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon: expected a duration > 0 [s], got {horizon!r}")
    from ._rig import Estimator

    estimator = Estimator() if estimator is None else estimator
    key = jax.random.PRNGKey(0) if key is None else key
    spec = (float(overshoot_pct), float(settling_time))
    dt = ctrl.gamma.dtype
    settings = (float(horizon), float(rate), float(band))  # host values: static, in the program's key

    def run(kds):
        args = (rig, ctrl, command, jnp.asarray(kds, dt), jnp.asarray(noise_std, dt), key, estimator, settings)
        out = runner("rig_tune_kd", _kd_program, args) if runner is not None else _kd_program_jit(args)
        return {k: np.asarray(v) for k, v in out.items()}

    from ._tune import _ratios  # the tension plant's spec ratios (an overshoot spec of 0 counts as 1e-3 %)

    def ratio(o, s):
        # the worse of the two, inf where either is not a number (max(nan, x) depends on the order)
        r = float(np.max(_ratios(o, s, spec[0], spec[1], np)))
        return math.inf if math.isnan(r) else r

    kd1 = np.geomspace(lo, hi, n_batch)
    m1 = run(kd1)
    r1 = [ratio(o, s) for o, s in zip(m1["overshoot_pct"], m1["settling_time"])]
    i = int(np.argmin(r1))
    kd2 = np.geomspace(kd1[max(i - 1, 0)], kd1[min(i + 1, n_batch - 1)], n_batch + 2)[1:-1]
    m2 = run(kd2)
    kds = np.concatenate([kd1, kd2])
    m = {k: np.concatenate([m1[k], m2[k]]) for k in m1}
    r = np.asarray([ratio(o, s) for o, s in zip(m["overshoot_pct"], m["settling_time"])])
    j = int(np.argmin(r))  # ties: the first, i.e. the grid's smallest K_d
    feasible = bool(r[j] <= 1.0)
    cands = tuple((float(k), float(o), float(s)) for k, o, s in zip(kds, m["overshoot_pct"], m["settling_time"]))
    msg = "" if feasible else (
        f"no K_d in [{lo:g}, {hi:g}] meets overshoot <= {spec[0]:g} % and {100 * band:g} % settling <= {spec[1]:g} s on the rig "
        f"({rate:.3g} Hz, noise {math.degrees(noise_std):.3g} deg): best K_d = "
        f"{kds[j]:.4g} gives overshoot {m['overshoot_pct'][j]:.3g} %, settling {m['settling_time'][j]:.3g} s")
    return RigKdTuning(K_d=float(kds[j]) if feasible else math.nan, feasible=feasible,
                       overshoot_pct=float(m["overshoot_pct"][j]), settling_time=float(m["settling_time"][j]),
                       final_theta=float(m["final_theta"][j]), std_last=float(m["std_last"][j]), best_K_d=float(kds[j]),
                       spec=spec, candidates=cands, message=msg, rate=float(rate), horizon=float(horizon))
