"""Up-front checks that name why a run or a solve cannot work, before any time is spent on it.

- :func:`workspace_limit`: the largest |theta_star| the law can assign, from the model's
  input map: the law divides by g = g0 + g1_coef sin(theta) (tau_es, tau_da) and needs
  g0 - g1_coef sin(theta) > 0 for cable 2 to hold a negative bend, so the assignable set is
  |g1_coef sin theta| < g0 (about 24.74 deg for the paper's robot);
- :func:`physical_problems`: parameters that make the robot non-physical or open-loop
  unstable in a way the controller cannot fix (it shapes only the common mode: the other
  n - 1 joint modes keep the stiffness alpha2);
- :func:`loop_stability`: the spectral radius of the sampled-data loop (zero-order hold at
  ``rate``) linearised at q_star, or the largest real part of the continuous loop's
  eigenvalues: "gains too high for the rate" is a number, not a guess.

All host side (numpy results); :func:`loop_stability` compiles one small Jacobian.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import Controller, control_law
from ._robot import Robot, input_matrix, velocity
from ._fast import vector_field_fast

__all__ = ["workspace_limit", "check_workspace", "physical_problems", "LoopStability", "loop_stability"]


def workspace_limit(ctrl_or_robot) -> float:
    """The largest |theta_star| [rad] the law can assign: |g1_coef sin theta| < g0 (inf if always).

    Takes a :class:`Controller` or a :class:`Robot` (their ``g0``, ``g1_coef``); nan when
    g0 <= 0 (no bend is assignable: the input map is not physical).
    """
    g0, g1 = float(ctrl_or_robot.g0), float(ctrl_or_robot.g1_coef)
    if not g0 > 0:
        return float("nan")
    if abs(g1) <= g0:
        return math.pi / 2 if abs(g1) == g0 else float("inf")
    return math.asin(g0 / abs(g1))


def check_workspace(ctrl: Controller, theta_ref: float | None = None, *, unit: str = "deg") -> None:
    """Raise ``ValueError`` if ``theta_ref`` [rad] (default ``ctrl.theta_ref``) is outside :func:`workspace_limit`.

    The message gives the limit in ``unit`` (``"deg"`` or ``"rad"``) and the reason.
    """
    th = float(ctrl.theta_ref if theta_ref is None else theta_ref)
    lim = workspace_limit(ctrl)
    conv = math.degrees if unit == "deg" else (lambda x: x)
    if math.isnan(lim):
        raise ValueError(f"g0 = {float(ctrl.g0):g} <= 0: the input map g0 + g1(theta) cannot hold any bend "
                         "(non-physical robot: g0 must be > 0)")
    if not abs(th) < lim:
        raise ValueError(
            f"theta_ref = {conv(th):.4g} {unit} is outside the assignable workspace |theta_ref| < {conv(lim):.4g} {unit}: "
            f"g0 {'-' if th * float(ctrl.g1_coef) > 0 else '+'} g1_coef sin(theta) (g0 = {float(ctrl.g0):.5g}, g1_coef = "
            f"{float(ctrl.g1_coef):.5g}) reaches 0 there, so no tension can hold it")


def physical_problems(robot: Robot) -> list[str]:
    """One line per parameter of ``robot`` that makes it non-physical or uncontrollably unstable (empty if none)."""
    out = []
    a1, a2, g0 = float(robot.alpha1), float(robot.alpha2), float(robot.g0)
    if a2 < 0:
        out.append(f"alpha2 = {a2:g} < 0: the n - 1 differential joint modes have negative stiffness, which the "
                   "controller (it shapes only the common mode, K_O = gamma 1 1^T + alpha2 I) cannot stabilise; "
                   "alpha2 must be >= 0")
    if a1 < 0:
        out.append(f"alpha1 = {a1:g} < 0: negative bending stiffness (non-physical); alpha1 must be >= 0")
    if not g0 > 0:
        out.append(f"g0 = {g0:g} <= 0: the cables cannot bend the robot (non-physical); g0 must be > 0")
    if float(robot.k_spring) < 0:
        out.append(f"k_spring = {float(robot.k_spring):g} < 0: non-physical; k_spring must be >= 0")
    return out


class LoopStability(eqx.Module):
    """The closed loop linearised at q_star (host side, floats).

    - ``rate``: control rate [Hz] (0 = continuous law);
    - ``radius``: sampled-data: spectral radius of the one-period map (stable < 1);
      continuous: max real part of the eigenvalues [1/s] (stable < 0);
    - ``stable``: whether it is asymptotically stable (with a 1e-9 margin);
    - ``fastest``: the largest |eigenvalue| of the continuous closed loop [1/s] (the stiffness a
      solver must resolve or damp).
    """

    rate: float = eqx.field(static=True)
    radius: float = eqx.field(static=True)
    stable: bool = eqx.field(static=True)
    fastest: float = eqx.field(static=True)


@eqx.filter_jit
def _linearisation(plant, ctrl):
    n = plant.n
    q_star = ctrl.q_ref.astype(plant.lengths.dtype)
    u_star = control_law(ctrl, q_star, jnp.zeros_like(q_star)).u_raw

    def plant_field(y, u):
        q, p = y[:n], y[n:]
        qd, pd = vector_field_fast(plant, q, p, u)
        return jnp.concatenate([qd, pd])

    def law(y):  # the unclipped law on the true state (the linearisation of the clipped one inside [0, u_max])
        q, p = y[:n], y[n:]
        return control_law(ctrl, q, velocity(plant, q, p)).u_raw

    y_star = jnp.concatenate([q_star, jnp.zeros_like(q_star)])
    A = jax.jacfwd(plant_field, 0)(y_star, u_star)
    B = jax.jacfwd(plant_field, 1)(y_star, u_star)
    K = jax.jacfwd(law)(y_star)
    return A, B, K, input_matrix(plant, q_star)


def loop_stability(plant: Robot, ctrl: Controller, rate: float = 0.0, *, delay: bool = False,
                   runner=None) -> LoopStability:
    """Stability of the closed loop linearised at q_star: continuous (``rate`` = 0) or ZOH at ``rate`` [Hz].

    The sampled loop is x_{k+1} = (Phi + Gamma K) x_k (with ``delay``: the command applied one
    period late, an augmented state), Phi = exp(A h), Gamma = int_0^h exp(A s) ds B, h = 1/rate,
    A, B the plant's Jacobians at (q_star, 0) under the equilibrium tensions and K the law's
    Jacobian in (q, p) (true velocity). Not valid far from q_star or under saturation.
    ``runner(name, fn, args)`` runs the traced Jacobians (default directly; the CLI caches them).
    """
    import scipy.linalg

    lin = _linearisation(plant, ctrl) if runner is None else runner("linearisation", lambda a: _linearisation(*a),
                                                                     (plant, ctrl))
    A, B, K, _ = (np.asarray(x, float) for x in lin)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B)) and np.all(np.isfinite(K))):
        return LoopStability(rate=float(rate), radius=float("inf"), stable=False, fastest=float("inf"))
    ev_c = np.linalg.eigvals(A + B @ K)
    fastest = float(np.max(np.abs(ev_c)))
    if rate == 0:
        r = float(np.max(ev_c.real))
        # rounding of eigenvalues ~ eps |A|: a real part below 1e-10 of the largest |eigenvalue| is zero
        return LoopStability(rate=0.0, radius=r, stable=bool(r < 1e-10 * fastest), fastest=fastest)
    h = 1.0 / float(rate)
    m, k = A.shape[0], B.shape[1]
    aug = np.zeros((m + k, m + k))
    aug[:m, :m], aug[:m, m:] = A * h, B * h
    with np.errstate(all="ignore"):
        E = scipy.linalg.expm(aug)
    Phi, Gam = E[:m, :m], E[:m, m:]
    if delay:  # state (x_k, u_{k-1}): x_{k+1} = Phi x + Gamma u_{k-1}, u_k = K x_k
        M = np.block([[Phi, Gam], [K, np.zeros((k, k))]])
    else:
        M = Phi + Gam @ K
    if not np.all(np.isfinite(M)):
        return LoopStability(rate=float(rate), radius=float("inf"), stable=False, fastest=fastest)
    r = float(np.max(np.abs(np.linalg.eigvals(M))))
    return LoopStability(rate=float(rate), radius=r, stable=bool(r < 1 - 1e-9), fastest=fastest)
