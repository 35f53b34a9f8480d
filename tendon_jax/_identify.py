"""Identification from measured runs: static (paper Sec. 6.3) and trajectory-based, with uncertainty.

**Static identification.** At rest (p = 0) the model's equilibrium is grad U(q) = G(q) u.
With all q_i = theta (the robot's constant-curvature estimate) every row of it reads

    r(theta, u) = alpha1 sin(n theta) + alpha2 theta - c1 (u1 - u2) - c2 sin(theta) (u1 + u2) = 0,

the paper's cost J (Sec. 6.3) with g0 + g1(theta) = c1 + c2 sin(theta). It is LINEAR and
HOMOGENEOUS in w = (alpha1, alpha2, c1, c2): w = 0 minimises any sum of r^2, and every
multiple of a minimiser is one. :func:`fit_static` therefore fixes a scale explicitly
(default: c1 = g0 = 1.2143, the paper's value, so that the other values are comparable
with the paper's; any other parameter and value can be fixed instead) and solves the
remaining linear least-squares problem exactly, free or with the paper's sign
constraints (alpha1 > 0, alpha2 > 0, c2 < 0, by exact active-set enumeration). It reports
standard errors, t-based confidence intervals, the correlation matrix and the condition
number: over 0..15 deg, sin(n theta) and theta are nearly collinear, so alpha2 is poorly
identified, and the fit says so rather than hiding it.

**Trajectory identification.** :func:`simulate_replay` drives the model open loop by the
run's recorded cable lengths, through a first-order actuator lag and an input delay
(the motors track commanded lengths with a position loop), then through the calibration
to tensions. :func:`fit_trajectory_adam` (optax Adam, cosine-decayed learning rate,
gradients by reverse mode through the diffrax solve) and :func:`fit_trajectory_lm`
(Levenberg-Marquardt, :mod:`tendon_jax._lm`, forward mode through the fixed-grid replay
:func:`simulate_replay_fast` or the diffrax core) fit the static and
dynamic parameters to whole trajectories of many runs at once (vmap), with positivity by
reparametrisation (every parameter is sign * exp(z)), several starts, and a Gauss-Newton
(Fisher) covariance from :func:`fisher_covariance`. The same homogeneity holds for
trajectories (scaling U, G, M and D together leaves theta(t) unchanged), so c1 stays fixed.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

# diffrax, optax and optimistix are imported in the functions that trace them: the static fit,
# and a warm command line that loads its compiled programs, never need them (~0.3 s of imports).
from ._robot import PAPER_ALPHA1, PAPER_ALPHA2, PAPER_C1, PAPER_C2, Robot, _as_float_array
from ._dynamics import vector_field

STATIC_NAMES = ("alpha1", "alpha2", "c1", "c2")
#: The paper's sign constraints (Sec. 6.3): +1 means >= 0, -1 means <= 0.
PAPER_SIGNS = {"alpha1": 1, "alpha2": 1, "c1": 1, "c2": -1}
PAPER_STATIC = {"alpha1": PAPER_ALPHA1, "alpha2": PAPER_ALPHA2, "c1": PAPER_C1, "c2": PAPER_C2}


# =================================================================================
# Steady states
# =================================================================================


@dataclasses.dataclass(frozen=True)
class SteadyStates:
    """Steady-state windows of several runs (host side, SI).

    - ``theta``: ``(k,)`` mean theta over the window [rad];
    - ``theta_sd``: ``(k,)`` its sample standard deviation [rad];
    - ``u``: ``(k, 2)`` mean MODEL-labelled tensions over the window [N];
    - ``lengths``: ``(k, 2)`` mean DATA-labelled cable lengths [m];
    - ``n_samples``: ``(k,)``; ``names``: run names; ``window``: ``(t0, t1)`` [s].
    """

    theta: np.ndarray
    theta_sd: np.ndarray
    u: np.ndarray
    lengths: np.ndarray
    n_samples: np.ndarray
    names: tuple[str, ...]
    window: tuple[float, float] = (4.0, 8.0)

    def subset(self, idx) -> "SteadyStates":
        idx = np.asarray(idx)
        return SteadyStates(
            self.theta[idx], self.theta_sd[idx], self.u[idx], self.lengths[idx], self.n_samples[idx],
            tuple(np.asarray(self.names, dtype=object)[idx]), self.window,
        )


def steady_states(runs: Sequence, calibration, window: tuple[float, float] = (4.0, 8.0)) -> SteadyStates:
    """Mean theta and mean tensions of each run over ``window`` (default the paper's [4, 8] s).

    ``runs``: :class:`tendon_jax.io.Run` s; ``calibration``: a
    :class:`tendon_jax.io.CableCalibration` (lengths -> model-labelled tensions).
    """
    if len(runs) == 0:
        raise ValueError("runs: need at least one run")
    th, sd, ll, ns, windows = [], [], [], [], []
    for r in runs:
        mean, std, k = r.steady_state(*window)
        m = r.window(*window)
        th.append(mean)
        sd.append(std)
        windows.append(r.lengths[m])
        ll.append(r.lengths[m].mean(0))
        ns.append(k)
    # one call on all windows at once: one shape, so the calibration's operations compile once, not per run
    u_all = np.asarray(calibration.tensions(jnp.asarray(np.concatenate(windows))))
    uu = [u.mean(0) for u in np.split(u_all, np.cumsum([len(w) for w in windows])[:-1])]
    return SteadyStates(
        np.asarray(th), np.asarray(sd), np.asarray(uu), np.asarray(ll), np.asarray(ns),
        tuple(r.name for r in runs), tuple(window),
    )


# =================================================================================
# Static model
# =================================================================================


def static_features(
    theta: Float[ArrayLike, " k"], u: Float[ArrayLike, "k 2"], n: int
) -> Float[Array, "k 4"]:
    """Design matrix X with r = X @ (alpha1, alpha2, c1, c2) [N m] (Sec. 6.3's J).

    Columns: sin(n theta), theta, -(u1 - u2), -sin(theta)(u1 + u2). ``theta`` [rad], ``u``
    model-labelled tensions [N]. r is row i of grad U(q) - G(q) u at q = theta 1 (the
    ``per_link`` and ``lumped`` input models agree there).
    """
    return _static_features(jnp.asarray(theta), jnp.asarray(u), n, jnp)


def _static_features(theta, u, n, xp):
    # xp = numpy on the host (fit_static: no compiled operation per data shape), jax.numpy otherwise
    return xp.stack(
        [xp.sin(n * theta), theta, -(u[..., 0] - u[..., 1]), -xp.sin(theta) * (u[..., 0] + u[..., 1])],
        axis=-1,
    )


def static_residual(params: Float[ArrayLike, " 4"], theta, u, n: int) -> Float[Array, " k"]:
    """r = grad U - G u at rest [N m], per steady state; ``params`` = (alpha1, alpha2, c1, c2)."""
    return static_features(theta, u, n) @ jnp.asarray(params)


def predict_static_theta(
    params: Float[ArrayLike, " 4"], u: Float[ArrayLike, "k 2"], n: int, theta_max: float = math.radians(45.0)
) -> np.ndarray:
    """Equilibrium theta [rad] reached from theta = 0 under tensions ``u`` (k, 2) [N].

    Solves r(theta) = 0 (host side, vectorised grid then bisection) for the first root
    in the direction the net torque pushes (the branch followed as the tension rises
    from rest). NaN where there is none in [-theta_max, theta_max].
    """
    w = np.asarray(params, float)
    u = np.atleast_2d(np.asarray(u, float))
    tau1 = u[:, 0] - u[:, 1]
    usum = u[:, 0] + u[:, 1]

    def r(th):
        return w[0] * np.sin(n * th) + w[1] * th - w[2] * tau1[:, None] - w[3] * np.sin(th) * usum[:, None]

    direction = np.where(w[2] * tau1 >= 0, 1.0, -1.0)
    grid = np.linspace(0.0, theta_max, 2001)[None, :] * direction[:, None]
    vals = r(grid)
    s0 = np.sign(vals[:, :1])
    change = np.sign(vals) != s0
    change[:, 0] = False
    has = change.any(1) & (s0[:, 0] != 0)
    j = np.argmax(change, 1)
    out = np.full(u.shape[0], np.nan)
    out[s0[:, 0] == 0] = 0.0
    rows = np.flatnonzero(has)
    lo = grid[rows, j[rows] - 1]
    hi = grid[rows, j[rows]]
    flo = vals[rows, j[rows] - 1]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        fm = w[0] * np.sin(n * mid) + w[1] * mid - w[2] * tau1[rows] - w[3] * np.sin(mid) * usum[rows]
        left = np.sign(fm) == np.sign(flo)
        lo = np.where(left, mid, lo)
        flo = np.where(left, fm, flo)
        hi = np.where(left, hi, mid)
    out[rows] = 0.5 * (lo + hi)
    return out


@functools.lru_cache(maxsize=256)
def _t_quantile(level: float, dof: int) -> float:
    """Two-sided Student-t quantile, e.g. 1.96 for level 0.95 and dof -> inf: scipy's inverse of
    the t CDF (scipy comes with jax; a jitted incomplete beta here cost a 1.5 s compilation in
    every cold ``identify``)."""
    if dof <= 0:
        return float("nan")
    from scipy.special import stdtrit

    return float(stdtrit(float(dof), 0.5 + level / 2.0))


@dataclasses.dataclass(frozen=True)
class StaticFit:
    """Result of :func:`fit_static` (host side, SI units).

    - ``values``: ``(4,)`` (alpha1 [N m], alpha2 [N m/rad], c1 [m], c2 [m]);
    - ``free``: ``(4,)`` which were estimated (the others were fixed: the scale);
    - ``at_bound``: ``(4,)`` which constrained parameters ended on their bound (= 0);
    - ``se``: ``(4,)`` standard errors (0 for fixed or bound, NaN without residual dof);
    - ``ci``: ``(4, 2)`` ``level`` confidence intervals (t distribution);
    - ``corr``: ``(4, 4)`` correlation of the estimates (NaN rows for fixed ones);
    - ``residual``: ``(k,)`` torque residuals r [N m]; ``sigma``: their std estimate; ``dof``;
    - ``cond``: condition number of the (column-normalised) free design;
    - ``constrained``, ``fixed`` (name -> value), ``n``, ``level``, ``names`` (the runs).
    """

    values: np.ndarray
    free: np.ndarray
    at_bound: np.ndarray
    se: np.ndarray
    ci: np.ndarray
    corr: np.ndarray
    residual: np.ndarray
    sigma: float
    dof: int
    cond: float
    constrained: bool
    fixed: dict
    n: int
    level: float
    names: tuple = ()

    def param(self, name: str) -> float:
        return float(self.values[STATIC_NAMES.index(name)])

    def robot(self, base: Robot | None = None) -> Robot:
        """``base`` (default ``Robot.paper(n)``) with alpha1, alpha2, g0 = c1, g1_coef = c2 replaced."""
        base = Robot.paper(self.n) if base is None else base
        a1, a2, c1, c2 = (float(v) for v in self.values)
        return eqx.tree_at(
            lambda r: (r.alpha1, r.alpha2, r.g0, r.g1_coef), base,
            tuple(jnp.asarray(v, base.alpha1.dtype) for v in (a1, a2, c1, c2)),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (for a params file's meta)."""
        d: dict[str, Any] = {"parameters": {}, "correlation": {}}
        for i, k in enumerate(STATIC_NAMES):
            d["parameters"][k] = {
                "value": float(self.values[i]),
                "se": float(self.se[i]),
                "ci": [float(self.ci[i, 0]), float(self.ci[i, 1])],
                "status": "fixed (scale)" if not self.free[i] else ("at bound" if self.at_bound[i] else "estimated"),
            }
        for i, a in enumerate(STATIC_NAMES):
            for j, b in enumerate(STATIC_NAMES):
                if j > i and self.free[i] and self.free[j] and not (self.at_bound[i] or self.at_bound[j]):
                    d["correlation"][f"{a},{b}"] = float(self.corr[i, j])
        d.update(
            constrained=self.constrained, fixed={k: float(v) for k, v in self.fixed.items()},
            sigma_Nm=float(self.sigma), dof=int(self.dof), condition_number=float(self.cond),
            confidence_level=self.level, residual_Nm=[float(x) for x in self.residual],
            runs=list(self.names),
        )
        return d


def _check_fix(fix: dict) -> dict:
    if not isinstance(fix, dict) or not fix:
        raise ValueError(
            "fix: the static cost is homogeneous in (alpha1, alpha2, c1, c2) (its minimiser is 0); "
            "fix at least one parameter to a nonzero value, e.g. fix={'c1': 1.2143}"
        )
    for k, v in fix.items():
        if k not in STATIC_NAMES:
            raise ValueError(f"fix: unknown parameter {k!r} (allowed: {', '.join(STATIC_NAMES)})")
        if not np.isfinite(v):
            raise ValueError(f"fix[{k!r}]: must be finite, got {v!r}")
    if all(float(v) == 0.0 for v in fix.values()):
        raise ValueError(
            f"fix: all fixed values are zero ({fix}); the static cost is homogeneous, so fix one "
            "parameter to a NONZERO value to set the scale"
        )
    return {k: float(v) for k, v in fix.items()}


def _lstsq(a, y):
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    res = y - a @ coef
    return coef, float(res @ res)


def fit_static(
    data: SteadyStates,
    *,
    n: int = 6,
    fix: dict | None = None,
    constrained: bool = False,
    signs: dict | None = None,
    level: float = 0.95,
) -> StaticFit:
    """Fit (alpha1, alpha2, c1, c2) to steady states by linear least squares on r (Sec. 6.3).

    **Arguments:**

    - ``data``: :class:`SteadyStates` (theta [rad], model-labelled tensions [N]).
    - ``n``: number of links in the model (the paper: 6).
    - ``fix``: parameters held fixed, name -> value; at least one NONZERO value is
      needed because the cost is homogeneous. Default ``{"c1": 1.2143}`` (the paper's g0).
    - ``constrained``: impose the paper's signs (alpha1 >= 0, alpha2 >= 0, c2 <= 0; or
      ``signs``) on the free parameters, exactly (active-set enumeration).
    - ``level``: confidence level of the intervals.

    Uncertainty: sigma^2 = RSS / dof, cov = sigma^2 (A^T A)^-1 over the estimated (not
    fixed, not at-bound) parameters; intervals are value +- t_{dof} se.
    """
    fix = _check_fix({"c1": PAPER_C1} if fix is None else dict(fix))
    signs = dict(PAPER_SIGNS if signs is None else signs)
    x = _static_features(np.asarray(data.theta, float), np.asarray(data.u, float), n, np)
    k = x.shape[0]
    fixed_idx = [STATIC_NAMES.index(f) for f in fix]
    free_idx = [i for i in range(4) if i not in fixed_idx]
    w = np.zeros(4)
    for f, v in fix.items():
        w[STATIC_NAMES.index(f)] = v
    y = -x[:, fixed_idx] @ w[fixed_idx]
    a = x[:, free_idx]
    at_bound = np.zeros(4, bool)
    if not constrained:
        coef, rss = _lstsq(a, y)
        active = []
    else:
        best = None
        cons = [j for j, i in enumerate(free_idx) if signs.get(STATIC_NAMES[i], 0) != 0]
        for r_ in range(len(cons) + 1):
            for act in itertools.combinations(cons, r_):
                keep = [j for j in range(len(free_idx)) if j not in act]
                c = np.zeros(len(free_idx))
                if keep:
                    c[keep], rss = _lstsq(a[:, keep], y)
                else:
                    rss = float(y @ y)
                ok = all(signs[STATIC_NAMES[free_idx[j]]] * c[j] >= -1e-12 for j in cons)
                if ok and (best is None or rss < best[0] - 1e-15):
                    best = (rss, c, list(act))
        rss, coef, active = best
    w[free_idx] = coef
    for j in active:
        at_bound[free_idx[j]] = True
    est = [i for i in free_idx if not at_bound[i]]
    a_est = x[:, est]
    dof = k - len(est)
    sigma = math.sqrt(rss / dof) if dof > 0 else float("nan")
    se = np.zeros(4)
    corr = np.full((4, 4), np.nan)
    cond = float("nan")
    if est:
        norms = np.linalg.norm(a_est, axis=0)
        norms = np.where(norms > 0, norms, 1.0)
        cond = float(np.linalg.cond(a_est / norms))
        gram = a_est.T @ a_est
        try:
            cov = sigma**2 * np.linalg.solve(gram, np.eye(len(est)))
        except np.linalg.LinAlgError:
            cov = np.full((len(est), len(est)), np.inf)
        sd = np.sqrt(np.abs(np.diag(cov)))
        se[est] = sd
        with np.errstate(invalid="ignore", divide="ignore"):
            cc = cov / np.outer(sd, sd)
        for p_, i in enumerate(est):
            for q_, j in enumerate(est):
                corr[i, j] = cc[p_, q_]
    tq = _t_quantile(level, dof)
    ci = np.stack([w - tq * se, w + tq * se], 1)
    residual = x @ w
    return StaticFit(
        values=w, free=np.isin(np.arange(4), free_idx), at_bound=at_bound, se=se, ci=ci, corr=corr,
        residual=residual, sigma=sigma, dof=dof, cond=cond, constrained=bool(constrained), fixed=fix,
        n=int(n), level=float(level), names=tuple(data.names),
    )


def leave_one_out(data: SteadyStates, **fit_kwargs) -> dict[str, np.ndarray]:
    """Leave-one-run-out check of :func:`fit_static`: fit without run j, predict its theta.

    Returns ``theta_pred`` (k,) [rad] (NaN where the held-out fit has no equilibrium),
    ``error`` (k,) = theta_pred - theta [rad], and ``values`` (k, 4) of the held-out fits.
    """
    k = data.theta.shape[0]
    if k < 2:
        raise ValueError("data: leave-one-out needs at least 2 runs")
    n = fit_kwargs.get("n", 6)
    pred = np.full(k, np.nan)
    vals = np.zeros((k, 4))
    for j in range(k):
        keep = [i for i in range(k) if i != j]
        fit = fit_static(data.subset(keep), **fit_kwargs)
        vals[j] = fit.values
        pred[j] = predict_static_theta(fit.values, data.u[j : j + 1], n)[0]
    return {"theta_pred": pred, "error": pred - data.theta, "values": vals}


# =================================================================================
# Trajectory model: plant + actuator lag + delay, driven by recorded cable lengths
# =================================================================================

TRAJ_NAMES = ("alpha1", "alpha2", "c1", "c2", "inertia_scale", "damping", "lag", "delay")
#: sign of each parameter (value = sign * exp(z)); c2 < 0 as in the paper's model.
TRAJ_SIGNS = (1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0, 1.0)
TRAJ_UNITS = ("N m", "N m/rad", "m", "m", "1", "N m s/rad", "s", "s")
#: Default free parameters (c1 stays fixed: the scale).
DEFAULT_FREE = ("alpha1", "alpha2", "c2", "inertia_scale", "damping", "lag", "delay")


def default_trajectory_init(robot: Robot | None = None) -> dict[str, float]:
    """Starting values: the paper's static values, inertia scale 1, damping 0.3, lag 0.1 s, delay 0.05 s."""
    robot = Robot.paper() if robot is None else robot
    return {
        "alpha1": float(robot.alpha1), "alpha2": max(float(robot.alpha2), 1e-4), "c1": float(robot.g0),
        "c2": min(float(robot.g1_coef), -1e-3), "inertia_scale": 1.0,
        "damping": float(np.mean(np.asarray(robot.damping))), "lag": 0.1, "delay": 0.05,
    }


class RunBatch(eqx.Module):
    """Runs padded to a common length for vmap (SI).

    - ``ts``: ``(B, T)`` time stamps [s] (padding repeats the last time);
    - ``theta``: ``(B, T)`` measured theta [rad];
    - ``lengths``: ``(B, T, 2)`` commanded cable lengths, DATA labels [m];
    - ``mask``: ``(B, T)`` 1.0 for real samples, 0.0 for padding.
    """

    ts: Float[Array, "B T"]
    theta: Float[Array, "B T"]
    lengths: Float[Array, "B T 2"]
    mask: Float[Array, "B T"]

    @property
    def n_samples(self) -> int:
        return int(np.asarray(self.mask).sum())


def batch_runs(runs: Sequence, *, t_max: float | None = None, stride: int = 1) -> RunBatch:
    """Stack runs into a :class:`RunBatch`, optionally cut at ``t_max`` [s] and subsampled by ``stride``."""
    if len(runs) == 0:
        raise ValueError("runs: need at least one run")
    if stride < 1:
        raise ValueError(f"stride: must be >= 1, got {stride}")
    cut = []
    for r in runs:
        m = np.ones_like(r.t, bool) if t_max is None else (r.t <= r.t[0] + t_max)
        idx = np.flatnonzero(m)[::stride]
        if idx.size < 2:
            raise ValueError(f"{r.name}: fewer than 2 samples before t_max = {t_max}")
        cut.append((r.t[idx], r.theta[idx], r.lengths[idx]))
    big = max(c[0].shape[0] for c in cut)
    ts, th, ll, mk = [], [], [], []
    for t, theta, lengths in cut:
        pad = big - t.shape[0]
        ts.append(np.concatenate([t, np.full(pad, t[-1])]))
        th.append(np.concatenate([theta, np.full(pad, theta[-1])]))
        ll.append(np.concatenate([lengths, np.repeat(lengths[-1:], pad, 0)]))
        mk.append(np.concatenate([np.ones(t.shape[0]), np.zeros(pad)]))
    return RunBatch(jnp.asarray(np.stack(ts)), jnp.asarray(np.stack(th)), jnp.asarray(np.stack(ll)), jnp.asarray(np.stack(mk)))


def model_robot(base: Robot, params: Float[ArrayLike, " 8"]) -> Robot:
    """``base`` with the trajectory parameters (TRAJ_NAMES order) put in.

    alpha1, alpha2, g0 = c1, g1_coef = c2; masses and inertias multiplied by
    ``inertia_scale``; uniform joint damping ``damping`` [N m s/rad].
    """
    p = jnp.asarray(params)
    return eqx.tree_at(
        lambda r: (r.alpha1, r.alpha2, r.g0, r.g1_coef, r.masses, r.inertias, r.damping),
        base,
        (p[0], p[1], p[2], p[3], base.masses * p[4], base.inertias * p[4], jnp.full_like(base.damping, p[5])),
    )


def _interp_lengths(t, ts, lengths):
    return jnp.stack([jnp.interp(t, ts, lengths[:, 0]), jnp.interp(t, ts, lengths[:, 1])])


def simulate_replay(
    robot: Robot,
    calibration,
    lag: Float[ArrayLike, ""],
    delay: Float[ArrayLike, ""],
    ts: Float[ArrayLike, " T"],
    lengths: Float[ArrayLike, "T 2"],
    *,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    adjoint=None,
    solver=None,
    max_steps: int = 20_000,
) -> Float[Array, " T"]:
    """Open-loop replay of recorded cable lengths: theta(ts) [rad], shape ``(T,)``.

    The commanded lengths (DATA labels, [m], linearly interpolated, held at the ends)
    are delayed by ``delay`` [s] and filtered by a first-order actuator lag
    dL_f/dt = (L_cmd(t - delay) - L_f) / ``lag`` [s] (the motors' position loop), mapped
    to model tensions by ``calibration`` and applied to ``robot`` (eq. (1)) from rest
    at q = 0. State (q, p, L_f); ``solver`` default Kvaerno5 (the rigid body is stiff).
    ``adjoint``: a diffrax adjoint (``diffrax.ForwardMode()`` for forward-mode
    derivatives; default recursive checkpointing for reverse mode).

    Jitted (every input an argument, ``lag`` and ``delay`` too): a repeated call with the same
    shapes and settings runs the compiled solve again instead of compiling its own.
    """
    return _simulate_replay_jit(robot, calibration, _as_float_array(lag), _as_float_array(delay), jnp.asarray(ts),
                                jnp.asarray(lengths), rtol=rtol, atol=atol, adjoint=adjoint, solver=solver,
                                max_steps=max_steps)


@eqx.filter_jit
def _simulate_replay_jit(robot, calibration, lag, delay, ts, lengths, *, rtol, atol, adjoint, solver, max_steps):
    import diffrax

    dtype = ts.dtype
    n = robot.n

    def rhs(t, y, args):
        q, p, lf = y
        lcmd = _interp_lengths(t - delay, ts, lengths)
        u = calibration.tensions(lf)
        dq, dp = vector_field(robot, q, p, u)
        return dq, dp, (lcmd - lf) / lag

    y0 = (jnp.zeros((n,), dtype), jnp.zeros((n,), dtype), lengths[0])
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs), diffrax.Kvaerno5() if solver is None else solver, ts[0], ts[-1], None, y0,
        saveat=diffrax.SaveAt(ts=ts),
        # step exactly onto the kinks of the interpolated (delayed) input: accurate solutions
        # and gradients with respect to the delay
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, step_ts=jax.lax.stop_gradient(ts + delay)),
        adjoint=diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
        max_steps=max_steps, throw=False,
    )
    q = sol.ys[0]
    theta = jnp.mean(q, axis=-1)
    # a failed solve must not look like a good fit: poison it with NaN
    return jnp.where(sol.result == diffrax.RESULTS.successful, theta, jnp.nan)


def simulate_replay_fast(
    robot: Robot,
    calibration,
    lag: Float[ArrayLike, ""],
    delay: Float[ArrayLike, ""],
    ts: Float[ArrayLike, " T"],
    lengths: Float[ArrayLike, "T 2"],
    *,
    substeps: int = 8,
) -> Float[Array, " T"]:
    """:func:`simulate_replay` on the fast fixed-grid path: theta(ts) [rad], shape ``(T,)``.

    Same model (delayed, interpolated commands, first-order actuator lag, calibration, eq. (1)
    from rest at q = 0), integrated with ``substeps`` ROS2 steps per sample interval
    (:func:`tendon_jax._fast.ros2_step_fast`, exact Jacobian, L-stable); over each substep the
    actuator state follows the lag exactly for the command held at the substep's midpoint, and
    the tensions at the substep's end drive the step (first order in the input's coupling). One ``lax.scan``: cheap to compile and to
    differentiate in forward mode (the trajectory fit's Jacobian). Accuracy against the adaptive
    core (rtol 1e-8): max |d theta| 0.007-0.020 deg over the nine bundled runs at 8 substeps
    (measured at the trajectory fit's parameters); first order in the input coupling, tested on
    synthetic runs in ``tests/test_identify.py`` (0.54 % of the motion at 8 substeps).
    """
    # jitted (every value an argument): a repeated call with the same shapes reuses the program
    # (called eagerly, its scan was traced and compiled again on every call)
    return _simulate_replay_fast_jit(robot, calibration, jnp.asarray(lag), jnp.asarray(delay), jnp.asarray(ts),
                                     jnp.asarray(lengths), int(substeps))


@eqx.filter_jit
def _simulate_replay_fast_jit(robot, calibration, lag, delay, ts, lengths, substeps):
    from ._fast import geometry, ros2_step_fast

    dtype = ts.dtype
    n = robot.n
    geo = geometry(robot)
    hs = jnp.diff(ts, append=ts[-1:]) / substeps

    def interval(carry, x):
        t0, h = x
        out = jnp.mean(carry[1][:n])

        def sub(c, j):
            lf, y = c
            lc = _interp_lengths(t0 + (j + 0.5) * h - delay, ts, lengths)
            lf = lc + (lf - lc) * jnp.exp(-h / lag)
            # the tensions at the substep's end drive it: on this stiff plant the L-stable step
            # lands near the equilibrium of the input it holds (the substep's mean: 3x worse here)
            u = calibration.tensions(lf)
            y, _ = ros2_step_fast(robot, geo, lambda q, v: (u, None), None, y, h)
            return (lf, y), None

        carry = jax.lax.scan(sub, carry, jnp.arange(substeps, dtype=dtype))[0]
        return carry, out

    y0 = jnp.zeros((2 * n,), dtype)
    _, theta = jax.lax.scan(interval, (lengths[0], y0), (ts, hs))
    return theta


class TrajectorySpec(eqx.Module):
    """Which trajectory parameters are free, and the values of the fixed ones.

    ``free``: static tuple of names from :data:`TRAJ_NAMES`; ``values``: ``(8,)``
    natural values (the free ones are overwritten by sign * exp(z)).
    """

    free: tuple[str, ...] = eqx.field(static=True)
    values: Float[Array, " 8"]

    def unpack(self, z: Float[Array, " k"]) -> Float[Array, " 8"]:
        """Natural parameters (TRAJ_NAMES order) from unconstrained z (free ones)."""
        idx = jnp.asarray([TRAJ_NAMES.index(f) for f in self.free])
        signs = jnp.asarray(TRAJ_SIGNS, self.values.dtype)
        return self.values.at[idx].set(signs[idx] * jnp.exp(z))

    def pack(self, natural: Float[ArrayLike, " 8"]) -> Float[Array, " k"]:
        """Unconstrained z of the free parameters."""
        natural = jnp.asarray(natural)
        idx = [TRAJ_NAMES.index(f) for f in self.free]
        signs = jnp.asarray(TRAJ_SIGNS)[jnp.asarray(idx)]
        return jnp.log(natural[jnp.asarray(idx)] * signs)


def make_spec(init: dict[str, float] | None = None, free: Sequence[str] = DEFAULT_FREE) -> TrajectorySpec:
    """A :class:`TrajectorySpec` from a dict of starting values and the free names (checked)."""
    init = {**default_trajectory_init(), **(init or {})}
    free = tuple(free)
    unknown = [f for f in list(free) + list(init) if f not in TRAJ_NAMES]
    if unknown:
        raise ValueError(f"unknown trajectory parameter(s) {', '.join(unknown)} (allowed: {', '.join(TRAJ_NAMES)})")
    if all(s in free for s in STATIC_NAMES) and "inertia_scale" in free and "damping" in free:
        raise ValueError(
            "free: the trajectory cost is homogeneous in (alpha1, alpha2, c1, c2, inertia, damping); "
            "keep one of them fixed (default: c1) to set the scale"
        )
    for name in free:
        i = TRAJ_NAMES.index(name)
        if TRAJ_SIGNS[i] * init[name] <= 0:
            raise ValueError(
                f"{name}: starting value {init[name]!r} has the wrong sign for the log reparametrisation "
                f"(needs {'> 0' if TRAJ_SIGNS[i] > 0 else '< 0'}); fix it or choose another start"
            )
    values = jnp.asarray([float(init[k]) for k in TRAJ_NAMES])
    return TrajectorySpec(free=free, values=values)


def _residuals(z, spec, base, calibration, batch, sigma_deg, adjoint, rtol, atol, solver=None):
    # ``solver``: "fast" (fixed-grid ROS2, :func:`simulate_replay_fast`), or a diffrax solver
    # (None: Kvaerno5) for the adaptive core
    p = spec.unpack(z)
    robot = model_robot(base, p)
    if isinstance(solver, str):
        if solver != "fast":
            raise ValueError(f"solver: 'fast' or a diffrax solver, got {solver!r}")
        one = lambda ts, ll: simulate_replay_fast(robot, calibration, p[6], p[7], ts, ll)  # noqa: E731
    else:
        one = lambda ts, ll: simulate_replay(robot, calibration, p[6], p[7], ts, ll, adjoint=adjoint,  # noqa: E731
                                             rtol=rtol, atol=atol, solver=solver)
    sim = jax.vmap(one)(batch.ts, batch.lengths)
    return jnp.degrees(sim - batch.theta) * batch.mask / sigma_deg


def trajectory_residuals(
    z, spec: TrajectorySpec, base: Robot, calibration, batch: RunBatch, *, sigma_deg: float = 1.0,
    adjoint=None, rtol: float = 1e-6, atol: float = 1e-8, solver=None,
) -> Float[Array, "B T"]:
    """Residuals (theta_model - theta_measured) [deg] / ``sigma_deg``, zero on padding, shape ``(B, T)``."""
    return _residuals(z, spec, base, calibration, batch, sigma_deg, adjoint, rtol, atol, solver)


def trajectory_loss(
    z, spec, base, calibration, batch, *, rtol: float = 1e-6, atol: float = 1e-8, solver=None
) -> Float[Array, ""]:
    """Mean squared theta error over all real samples [deg^2] (the training loss)."""
    r = _residuals(z, spec, base, calibration, batch, 1.0, None, rtol, atol, solver)
    return jnp.sum(r**2) / jnp.sum(batch.mask)


@dataclasses.dataclass(frozen=True)
class TrajectoryFit:
    """Result of a trajectory fit (host side).

    - ``values``: ``(8,)`` natural parameters in :data:`TRAJ_NAMES` order;
    - ``free``: names estimated; ``z``: their unconstrained values;
    - ``loss``: final training loss [deg^2] (mean squared theta error);
    - ``loss_curve``: loss per iteration (Adam) or per start (LM);
    - ``validation_loss``: on the held-out batch [deg^2] (NaN if none);
    - ``se``, ``ci``, ``corr``: Gauss-Newton/Fisher uncertainty (see :func:`fisher_covariance`);
    - ``method``, ``starts``: how it was obtained, and the best loss of every start.
    """

    values: np.ndarray
    free: tuple
    z: np.ndarray
    loss: float
    loss_curve: np.ndarray
    validation_loss: float
    se: np.ndarray
    ci: np.ndarray
    corr: np.ndarray
    method: str
    starts: np.ndarray
    sigma_deg: float = float("nan")

    def param(self, name: str) -> float:
        return float(self.values[TRAJ_NAMES.index(name)])

    def robot(self, base: Robot | None = None) -> Robot:
        base = Robot.paper() if base is None else base
        return model_robot(base, jnp.asarray(self.values))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"parameters": {}, "correlation": {}}
        for i, k in enumerate(TRAJ_NAMES):
            d["parameters"][k] = {
                "value": float(self.values[i]), "unit": TRAJ_UNITS[i],
                "se": float(self.se[i]), "ci": [float(self.ci[i, 0]), float(self.ci[i, 1])],
                "status": "estimated" if k in self.free else "fixed",
            }
        for i, a in enumerate(self.free):
            for j, b in enumerate(self.free):
                if j > i:
                    d["correlation"][f"{a},{b}"] = float(self.corr[i, j])
        d.update(method=self.method, loss_deg2=float(self.loss), validation_loss_deg2=float(self.validation_loss),
                 loss_curve_deg2=[float(x) for x in self.loss_curve], start_losses_deg2=[float(x) for x in self.starts],
                 sigma_deg=float(self.sigma_deg))
        return d


def gauss_newton_covariance(jac, r) -> tuple[np.ndarray, float, int]:
    """``(cov, sigma^2, dof)``: sigma^2 (J^T J)^-1 with sigma^2 = |r|^2 / (N - k), for a Jacobian
    ``jac`` ``(N, k)`` and residuals ``r`` ``(N,)``.

    Computed from the SVD of the column-scaled J, not from an eigendecomposition of J^T J:
    that squares the condition number, and a near-null direction (a parameter at a bound with
    a 1e-6 column) then comes out negative or with round-off in every component, which a floor
    turns into variances of 1e288 for *every* parameter. Nothing is truncated: an unidentifiable
    direction keeps its huge variance (exactly-zero singular values are floored at 1e-150).
    """
    jac = np.asarray(jac, float)
    r = np.asarray(r, float)
    n_obs, k = jac.shape
    dof = max(n_obs - k, 1)
    s2 = float(r @ r) / dof
    return s2 * normal_matrix_inverse(jac), s2, dof


def normal_matrix_inverse(jac) -> np.ndarray:
    """(J^T J)^-1 from the SVD of the column-scaled J (see :func:`gauss_newton_covariance`)."""
    jac = np.asarray(jac, float)
    scale = np.linalg.norm(jac, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    _, sv, vt = np.linalg.svd(jac / scale, full_matrices=False)
    w = vt.T / np.maximum(sv, 1e-150)
    return (w @ w.T) / np.outer(scale, scale)


def fisher_covariance(
    z, spec: TrajectorySpec, base: Robot, calibration, batch: RunBatch, *, rtol: float = 1e-6, atol: float = 1e-8,
    level: float = 0.95, solver=None, residuals_and_jacobian=None,
) -> dict[str, np.ndarray]:
    """Gauss-Newton (Fisher) covariance of the free parameters at ``z``.

    J = d residual / d z by forward mode through the solve (``diffrax.ForwardMode``),
    sigma^2 = RSS / (N - k), cov_z = sigma^2 (J^T J)^-1 (through the SVD of the column-scaled J;
    a near-null direction shows as a huge variance of the parameters it involves, never
    truncated away), and by
    the delta method se(value) = |value| se(z) (value = sign exp z). Returns ``se`` (8,),
    ``ci`` (8, 2) (log-normal: exp(z +- 1.96 se_z), so always of the right sign), ``corr``
    (k, k) in z, ``sigma_deg``, ``eigvals`` of J^T J and ``jac`` (N, k).
    ``residuals_and_jacobian``: ``(r (B, T), J (B, T, k))`` at ``z`` already computed (the
    Levenberg-Marquardt fit returns them), instead of a second forward-mode pass.
    """
    z = jnp.asarray(z)
    if residuals_and_jacobian is None:
        import diffrax

        f = lambda zz: _residuals(zz, spec, base, calibration, batch, 1.0, diffrax.ForwardMode(), rtol, atol,  # noqa: E731
                                  solver).ravel()
        r, jac = eqx.filter_jit(lambda zz: (f(zz), jax.jacfwd(f)(zz)))(z)
    else:
        r, jac = residuals_and_jacobian
    r = np.asarray(r).reshape(-1)
    jac = np.asarray(jac).reshape(r.shape[0], -1)
    keep = np.asarray(batch.mask).ravel() > 0
    r, jac = r[keep], jac[keep]
    cov, s2, dof = gauss_newton_covariance(jac, r)
    jtj = jac.T @ jac
    se_z = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se_z, se_z)
    values = np.asarray(spec.unpack(z))
    se = np.zeros(8)
    ci = np.stack([values, values], 1)
    tq = _t_quantile(level, dof)
    zz = np.asarray(z)
    for j, name in enumerate(spec.free):
        i = TRAJ_NAMES.index(name)
        se[i] = abs(values[i]) * se_z[j]
        with np.errstate(over="ignore"):
            ends = TRAJ_SIGNS[i] * np.exp(np.array([zz[j] - tq * se_z[j], zz[j] + tq * se_z[j]]))
        ci[i] = np.sort(ends)
    return {"se": se, "ci": ci, "corr": corr, "sigma_deg": math.sqrt(s2), "eigvals": np.linalg.eigvalsh(jtj), "jac": jac}


def _starts(spec: TrajectorySpec, n_starts: int, key_seed: int, spread: float):
    z0 = spec.pack(spec.values)
    out = [z0]
    rng = np.random.default_rng(key_seed)
    for _ in range(n_starts - 1):
        out.append(z0 + jnp.asarray(rng.normal(0.0, spread, z0.shape)))
    return out


def fit_trajectory_adam(
    runs: Sequence,
    calibration,
    *,
    base: Robot | None = None,
    init: dict[str, float] | None = None,
    free: Sequence[str] = DEFAULT_FREE,
    steps: int = 200,
    learning_rate: float = 0.05,
    n_starts: int = 1,
    spread: float = 0.3,
    seed: int = 0,
    validation: Sequence = (),
    t_max: float | None = None,
    stride: int = 1,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    uncertainty: bool = True,
    solver=None,
) -> TrajectoryFit:
    """Fit trajectory parameters by Adam through the diffrax solve (reverse mode).

    ``solver``: the diffrax solver of the replay (default Kvaerno5).

    Minimises the mean squared theta error [deg^2] of the open-loop replay
    (:func:`simulate_replay`) over all ``runs`` at once (vmap), in z = log(sign * value);
    the learning rate follows a cosine decay from ``learning_rate`` over ``steps``.
    ``n_starts`` starts (the first at ``init``, the others perturbed by N(0, spread) in z);
    the best start by training loss is kept. ``validation`` runs are scored, not fitted.
    Returns a :class:`TrajectoryFit` with the loss curve of the best start.
    """
    import optax

    base = Robot.paper() if base is None else base
    spec = make_spec(init, free)
    batch = batch_runs(runs, t_max=t_max, stride=stride)
    sched = optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.05)
    opt = optax.adam(sched)

    @eqx.filter_jit
    def step(z, state):
        loss, g = jax.value_and_grad(trajectory_loss)(z, spec, base, calibration, batch, rtol=rtol, atol=atol,
                                                       solver=solver)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, state = opt.update(g, state, z)
        return optax.apply_updates(z, upd), state, loss

    loss_fn = eqx.filter_jit(lambda z: trajectory_loss(z, spec, base, calibration, batch, rtol=rtol, atol=atol,
                                                       solver=solver))
    best = None
    start_losses = []
    for z in _starts(spec, n_starts, seed, spread):
        state = opt.init(z)
        curve = []
        best_z, best_loss = z, np.inf
        for _ in range(steps):
            z_new, state, loss = step(z, state)
            loss = float(loss)
            curve.append(loss)
            if np.isfinite(loss) and loss < best_loss:
                best_loss, best_z = loss, z
            z = z_new
        final = float(loss_fn(z))
        curve.append(final)
        if np.isfinite(final) and final < best_loss:
            best_loss, best_z = final, z
        start_losses.append(best_loss)
        if best is None or best_loss < best[0]:
            best = (best_loss, best_z, np.asarray(curve))
    return _finish(best, spec, base, calibration, batch, validation, t_max, stride, rtol, atol, uncertainty,
                   "adam", np.asarray(start_losses), solver)


def fit_trajectory_lm(
    runs: Sequence,
    calibration,
    *,
    base: Robot | None = None,
    init: dict[str, float] | None = None,
    free: Sequence[str] = DEFAULT_FREE,
    max_steps: int = 50,
    n_starts: int = 1,
    spread: float = 0.3,
    seed: int = 0,
    validation: Sequence = (),
    t_max: float | None = None,
    stride: int = 1,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    uncertainty: bool = True,
    solver=None,
) -> TrajectoryFit:
    """Fit trajectory parameters by Levenberg-Marquardt, forward mode through the solve.

    Same model, cost, reparametrisation, starts and validation as :func:`fit_trajectory_adam`;
    ``loss_curve`` holds the final loss of each start. ``max_steps``: trial steps per start
    (accepted or not; :func:`tendon_jax._lm.levenberg_marquardt`, one compiled program for all
    starts). ``solver``: ``"fast"`` (the fixed-grid replay, :func:`simulate_replay_fast`) or a
    diffrax solver (``None``: Kvaerno5, derivatives by ``diffrax.ForwardMode``).
    """
    from ._lm import levenberg_marquardt

    base = Robot.paper() if base is None else base
    spec = make_spec(init, free)
    batch = batch_runs(runs, t_max=t_max, stride=stride)
    adjoint = None
    if not isinstance(solver, str):
        import diffrax

        adjoint = diffrax.ForwardMode()

    def fn(z, args):
        return _residuals(z, spec, base, calibration, batch, 1.0, adjoint, rtol, atol, solver).ravel()

    @eqx.filter_jit
    def solve(z0):
        # one compiled program for every start; it returns the residuals and the Jacobian at
        # its solution, so the covariance needs no second forward-mode pass
        z, r, J, _ = levenberg_marquardt(fn, z0, None, max_steps=max_steps, lam0=1e-3, tol=1e-10)
        return z, r, J, jnp.sum(r**2) / jnp.sum(batch.mask)

    best = None
    losses = []
    for z0 in _starts(spec, n_starts, seed, spread):
        z, r, J, loss = solve(z0)
        loss = float(loss)
        losses.append(loss if np.isfinite(loss) else np.inf)
        if np.isfinite(loss) and (best is None or loss < best[0]):
            best = (loss, z, (r, J))
    if best is None:
        raise ValueError("fit_trajectory_lm: every start failed (non-finite loss); try other starting values")
    rj = best[2]
    best = (best[0], best[1], np.asarray(losses))
    return _finish(best, spec, base, calibration, batch, validation, t_max, stride, rtol, atol, uncertainty,
                   "levenberg-marquardt", np.asarray(losses), solver, rj)


def _finish(best, spec, base, calibration, batch, validation, t_max, stride, rtol, atol, uncertainty, method, starts,
            solver=None, residuals_and_jacobian=None):
    loss, z, curve = best
    if not np.isfinite(loss):
        raise ValueError(f"{method}: no start reached a finite loss; try other starting values")
    values = np.asarray(spec.unpack(z))
    if uncertainty:
        unc = fisher_covariance(z, spec, base, calibration, batch, rtol=rtol, atol=atol, solver=solver,
                                residuals_and_jacobian=residuals_and_jacobian)
        se, ci, corr, sig = unc["se"], unc["ci"], unc["corr"], unc["sigma_deg"]
    else:
        se, ci = np.zeros(8), np.stack([values, values], 1)
        corr, sig = np.full((len(spec.free),) * 2, np.nan), float("nan")
    vloss = float("nan")
    if len(validation):
        vb = batch_runs(validation, t_max=t_max, stride=stride)
        vloss = float(trajectory_loss(z, spec, base, calibration, vb, rtol=rtol, atol=atol, solver=solver))
    return TrajectoryFit(values=values, free=spec.free, z=np.asarray(z), loss=float(loss), loss_curve=np.asarray(curve),
                         validation_loss=vloss, se=se, ci=ci, corr=corr, method=method, starts=starts, sigma_deg=sig)


def replay_theta(
    robot: Robot, calibration, run, *, lag: float = 1e-3, delay: float = 0.0, rtol: float = 1e-6, atol: float = 1e-8
) -> np.ndarray:
    """Convenience: :func:`simulate_replay` of one :class:`tendon_jax.io.Run` at its time stamps [rad]."""
    # simulate_replay is one jitted program already (wrapping it in a new jit per call compiled it
    # every call); the parameters strongly typed, so that Robot.paper()'s (weakly typed) and a fitted
    # robot's share that program instead of tracing and compiling one each
    def strong(x):
        return x.astype(x.dtype) if eqx.is_array(x) and getattr(x, "weak_type", False) else x

    robot, calibration = jax.tree_util.tree_map(strong, (robot, calibration))
    out = simulate_replay(robot, calibration, jnp.asarray(lag, dtype=jnp.result_type(float)),
                          jnp.asarray(delay, dtype=jnp.result_type(float)), run.t, run.lengths, rtol=rtol, atol=atol)
    return np.asarray(out)
