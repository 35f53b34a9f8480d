"""Tuning gamma for a tip-stiffness spec on the rig plant (length-driven elastic cables).

The rig's K_T(gamma) is not the tension-input model's affine kappa1 gamma + kappa2: the
cables' stretch and the joints' load-dependent friction stiffen the robot whatever gamma
is, so the reachable range does not start near zero. :func:`tune_gamma_rig` brackets the
target on a log grid (one vmapped, compiled evaluation), then bisects in log gamma.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import Controller, equilibrium_tensions, is_feasible, min_feasible_tau2
from ._rig import LengthCommand, RigPlant, rig_closed_loop_stiffness


@dataclasses.dataclass
class RigGammaTuning:
    """Result of :func:`tune_gamma_rig`.

    ``gamma`` [N m/rad] (nan when infeasible), ``K_T`` [N/m] reached, ``target`` [N/m],
    ``feasible``, ``reachable`` ``(lo, hi)`` [N/m] over the searched gamma range,
    ``theta_ss`` [rad] where the rig settles, ``message``, ``monotone`` (K_T increasing in gamma
    on the grid), ``grid`` ``(gammas, K_T)``.
    """

    gamma: float
    K_T: float
    target: float
    feasible: bool
    reachable: tuple
    theta_ss: float
    message: str
    monotone: bool
    grid: tuple

    @property
    def K_T_N_per_mm(self) -> float:
        """K_T in N/mm."""
        return self.K_T * 1e-3


def _with_gamma(template: Controller, gamma):
    return eqx.tree_at(lambda c: c.gamma, template, jnp.asarray(gamma, dtype=template.gamma.dtype))


def rig_stiffness_vs_gamma(rig: RigPlant, template: Controller, command: LengthCommand, gammas, estimator=None):
    """``(K_T [N/m], theta_ss [rad])`` of the rig under ``template`` with each gamma in ``gammas`` (vmapped);
    ``estimator``: the controller's implementation (:func:`tendon_jax.as_run_law`; ``None``: the paper's law).

    Host side (not traceable: ``gammas`` and the results pass through numpy); a scalar gamma
    is one point, shape ``(1,)``. ``gammas`` is padded (its last value repeated) to a power of two of at least
    :data:`GAMMA_BATCH`, so that every call up to that many gammas (a grid, then a bisection's
    single points) is one compiled program (on the command line, with its cache on, also kept as
    a traced artefact: a repeated ``tune`` skips tracing it)."""
    from ._cli_cache import cached_program

    g = np.atleast_1d(np.asarray(jnp.asarray(gammas)))  # host side: no eager op to compile per shape
    if g.ndim != 1 or g.shape[0] == 0:
        raise ValueError(f"gammas: expected a non-empty 1-d array, got shape {tuple(g.shape)}")
    m = g.shape[0]
    size = max(GAMMA_BATCH, 1 << (m - 1).bit_length())
    g = np.concatenate([g, np.full(size - m, g[-1], g.dtype)])
    K, th = cached_program("rig_k_vs_gamma", lambda a: _stiffness_vs_gamma(*a),
                           (rig, template, command, jnp.asarray(g), estimator))
    return jnp.asarray(np.asarray(K)[:m]), jnp.asarray(np.asarray(th)[:m])


#: :func:`rig_stiffness_vs_gamma` evaluates at least this many gammas per call (one compiled
#: program for a tuning's grid and its bisection; ~3 ms a call once compiled)
GAMMA_BATCH = 64


def _stiffness_vs_gamma(rig, template, command, gammas, estimator):
    return jax.vmap(lambda g: rig_closed_loop_stiffness(rig, _with_gamma(template, g), command,
                                                        estimator=estimator))(gammas)


def tune_gamma_rig(rig: RigPlant, template: Controller, command: LengthCommand, target: float,
                   gamma_range=(1e-3, 1e3), grid: int = 33, iters: int = 40, estimator=None) -> RigGammaTuning:
    """gamma such that the rig's closed-loop K_T equals ``target`` [N/m] at ``template.theta_ref``.

    ``template`` gives the controller's model, set-point, tau2 (its gamma is replaced);
    ``estimator`` the controller's implementation (the params file's; ``None``: the paper's law).
    Infeasible targets (outside the K_T reached over ``gamma_range``) return
    ``feasible=False`` with the reachable range in ``message``; so does a set-point whose law
    asks for a negative cable tension with the template's tau2 (the message names the tau2 that
    would hold it; the rig is not simulated then).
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
    K, th = (np.asarray(x) for x in rig_stiffness_vs_gamma(rig, template, command, gs, estimator))
    ok = np.isfinite(K) & (K > 0)
    if not ok.any():
        return RigGammaTuning(math.nan, math.nan, target, False, (math.nan, math.nan), math.nan,
                              "the rig has no stable closed-loop equilibrium at this set-point for any gamma searched",
                              False, (gs, K))
    reach = (float(K[ok].min()), float(K[ok].max()))
    monotone = bool(np.all(np.diff(K[ok]) > 0))
    if not (reach[0] <= target <= reach[1]):
        msg = (f"target K_T = {target * 1e-3:.4g} N/mm is not reachable on this rig at theta_ref = "
               f"{math.degrees(float(template.theta_ref)):.4g} deg: gamma in [{lo:g}, {hi:g}] gives "
               f"K_T in [{reach[0] * 1e-3:.4g}, {reach[1] * 1e-3:.4g}] N/mm")
        return RigGammaTuning(math.nan, math.nan, target, False, reach, math.nan, msg, monotone, (gs, K))
    # bracket: the first grid interval that crosses the target (K_T increasing there)
    idx = np.flatnonzero(ok[:-1] & ok[1:] & (K[:-1] <= target) & (K[1:] >= target))
    if idx.size == 0:
        j = int(np.argmin(np.abs(np.where(ok, K, np.inf) - target)))
        a = b = math.log(gs[j])
    else:
        a, b = math.log(gs[idx[0]]), math.log(gs[idx[0] + 1])
    for _ in range(iters if a != b else 0):
        m = 0.5 * (a + b)
        km = float(np.asarray(rig_stiffness_vs_gamma(rig, template, command, np.array([math.exp(m)]), estimator)[0])[0])
        if km < target:
            a = m
        else:
            b = m
        if b - a < 1e-9:
            break
    g = math.exp(0.5 * (a + b))
    Kg, thg = (float(np.asarray(x)[0]) for x in rig_stiffness_vs_gamma(rig, template, command, np.array([g]), estimator))
    msg = f"gamma = {g:.6g} gives K_T = {Kg * 1e-3:.6g} N/mm on the rig at {math.degrees(thg):.4g} deg"
    return RigGammaTuning(g, Kg, target, True, reach, thg, msg, monotone, (gs, K))
