"""Shared pieces of the experiment scripts: the bundled runs, the identified plant, the simulated runs.

Used by ``table1.py`` (model statistics) and ``regulation.py`` (overlays). Host side only;
every script sets ``jax_enable_x64`` before calling into here.

The model of a measured run (:func:`simulate_runs`):

- plant: the static parameters identified from the bundled runs' steady states
  (:func:`identified_plant`: :func:`tendon_jax.fit_static` with the paper's signs and the
  scale c1 fixed, on the tensions the controller commanded), with the library's assumed
  inertia and damping (:meth:`tendon_jax.Robot.paper`);
- controller: the paper's law with the run's (theta*, gamma, K_d), tau2* = 0 and the
  PAPER's model (alpha1, alpha2, c1, c2), as on the robot: the plant is not the model;
- loop: sampled-data at the robot's ~18 Hz (the runs' median sample interval is 0.05 s,
  jittery), 0.02 deg white noise on theta, the plant's velocity for the damping term (with a
  finite-difference velocity of the noisy theta and the delay, the model's K_d >= 5 runs go
  unstable, which the robot's smooth runs contradict), and a one-period command delay that stands in for the identified actuator lag
  (~0.04 s) + delay (~0.03 s);
- integrator: :func:`tendon_jax.fast_closed_loop` (fixed-grid ROS2, sampled-data mode),
  vmapped over the runs' controllers: one compiled batch for all runs (measured faster than
  nine sequential adaptive diffrax sampled-data solves; see ``regulation.md``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"
RUN_DIR = DATA / "closed_loop"

#: Bundled run -> (theta* [deg], gamma [N m/rad], K_d [N m s/rad]). The 15-deg run is captioned
#: gamma = 0.1 in the paper, but its statistics equal Table 1's gamma = 1 row (data README).
RUNS = {
    "regulation_5deg_Kd10_gamma1.csv": (5, 1.0, 10.0),
    "regulation_5deg_Kd5_gamma1.csv": (5, 1.0, 5.0),
    "regulation_5deg_Kd0p1_gamma1.csv": (5, 1.0, 0.1),
    "regulation_5deg_Kd0p01_gamma1.csv": (5, 1.0, 0.01),
    "regulation_5deg_Kd1_gamma0p01.csv": (5, 0.01, 1.0),
    "regulation_5deg_Kd1_gamma0p1.csv": (5, 0.1, 1.0),
    "regulation_5deg_Kd1_gamma1.csv": (5, 1.0, 1.0),
    "regulation_5deg_Kd1_gamma5.csv": (5, 5.0, 1.0),
    "regulation_15deg_Kd1_gamma0p1.csv": (15, 0.1, 1.0),
}

#: The robot's loop rate [Hz] (median sample interval of the runs ~0.05 s; 18 Hz from the data README).
RATE_HZ = 18.0
#: Measurement noise on theta [deg] (the steady-state sample std of the runs is 0.002-0.02 deg).
NOISE_DEG = 0.02


def transients_lead_warning(data, dyn, what: str) -> str:
    """The warning when ``data``'s transients were paired at another command lead than the runs'
    dynamics chose (``dyn``: :func:`tendon_jax.fit_rig_loop_dynamics`' report), else ``""``;
    ``what``: the script's own name for what it does not redo (``identify`` pairs again and refits)."""
    if not len(data.tr_theta) or dyn["command_lead"] == data.command_lead:
        return ""
    return (f"warning: the transients were paired at lead {data.command_lead}, the dynamics chose {dyn['command_lead']} "
            f"(`tendon-jax identify` pairs them again and refits; {what} not)")


def load_runs():
    """The nine bundled runs as :class:`tendon_jax.io.Run` (SI), in :data:`RUNS` order."""
    from tendon_jax.io import read_run

    return [read_run(RUN_DIR / name) for name in RUNS]


def identified_plant(runs=None, tensions: str = "commanded"):
    """``(fit, plant, calibration)``: the static fit of the runs' steady states and its robot.

    ``tensions`` picks the tensions the fit balances against gravity and elasticity:

    - ``"commanded"`` (default, used for the closed-loop models): the tensions the paper's
      controller commanded, i.e. the recorded lengths read back through the paper's own
      difference fit (slack cable at 0 N, tau2* = 0), which is how its controller turned
      tensions into lengths (data README). The law's output and the plant's input are then
      the same quantity, as on the robot. (It lands within 0.3 % of the paper's values.)
    - ``"per_cable"``: the per-cable two-branch calibration (the physically better tension
      estimate, :func:`tendon_jax.io.fit_calibration`), alpha1 ~ 9.39, c2 ~ -2.37. Fed
      the controller's tensions directly it is NOT a model of the loop (the robot converted
      them with the difference fit), and it regulates 5 deg to ~3.3 deg.

    Both: paper's signs (``constrained=True``), scale c1 fixed. The unconstrained fit puts
    alpha2 at about -695 N m/rad (unidentifiable from two equilibria) and its plant diverges.
    ``fit`` is a :class:`tendon_jax.StaticFit`, ``plant`` its :class:`tendon_jax.Robot`,
    ``calibration`` the per-cable :class:`tendon_jax.io.CableCalibration`.
    """
    import jax.numpy as jnp

    import tendon_jax as tj
    from tendon_jax._identify import SteadyStates
    from tendon_jax.io import fit_calibration, paper_difference_tensions

    if tensions not in ("commanded", "per_cable"):
        raise ValueError(f"tensions: expected 'commanded' or 'per_cable', got {tensions!r}")
    runs = load_runs() if runs is None else runs
    cal, _ = fit_calibration(DATA)
    ss = tj.steady_states(runs, cal)
    if tensions == "commanded":
        ud = np.asarray(paper_difference_tensions(jnp.asarray(ss.lengths)))
        ss = SteadyStates(ss.theta, ss.theta_sd, ud, ss.lengths, ss.n_samples, ss.names)
    fit = tj.fit_static(ss, constrained=True)
    return fit, fit.robot(), cal


def simulate_runs(keys, duration: float, *, plant=None, rate: float = RATE_HZ, noise_deg: float = NOISE_DEG,
                  delay: bool = True, velocity_estimate: str = "true", seed: int = 0):
    """Simulate the closed loop of each ``(theta* [deg], gamma, K_d)`` in ``keys`` for ``duration`` s.

    One vmapped :func:`tendon_jax.fast_closed_loop` batch (sampled-data, ``rate`` Hz, noise
    ``noise_deg`` on theta, one-period command ``delay`` if set: ~0.056 s at 18 Hz, standing in
    for the identified lag 0.04 s + delay 0.034 s; ``velocity_estimate`` as in
    :func:`tendon_jax.simulate_closed_loop`) of the paper's controller on ``plant`` (default:
    :func:`identified_plant`). Returns ``(ts, theta, u)`` as numpy arrays:
    ``ts`` ``(T,)`` [s], ``theta`` ``(B, T)`` [rad], ``u`` ``(B, T, 2)`` model-labelled tensions [N]
    held from ``ts[k]`` on, and ``ok`` ``(B,)`` (all finite).
    """
    import jax
    import jax.numpy as jnp

    import tendon_jax as tj

    if plant is None:
        plant = identified_plant()[1]
    paper = tj.Robot.paper()
    keys = list(keys)
    ctrls = [tj.Controller.for_robot(paper, theta_ref=math.radians(th), gamma=g, K_d=kd) for th, g, kd in keys]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *ctrls)
    subkeys = jax.random.split(jax.random.PRNGKey(seed), len(keys))

    def one(ctrl, key):
        tr = tj.fast_closed_loop(plant, ctrl, float(duration), rate=rate, noise_std=math.radians(noise_deg),
                                 key=key, delay=delay, velocity_estimate=velocity_estimate)
        return tr.ts, tr.theta, tr.u

    ts, theta, u = jax.jit(jax.vmap(one))(batch, subkeys)
    ts, theta, u = np.asarray(ts[0]), np.asarray(theta), np.asarray(u)
    ok = np.all(np.isfinite(theta), axis=1) & np.all(np.isfinite(u), axis=(1, 2))
    return ts, theta, u, ok


def window_stats(t: np.ndarray, theta_deg: np.ndarray, theta_ref: float) -> tuple[float, float, float, float]:
    """(min, max, RMS of theta, MAE = mean |theta - theta*|) over 4 <= t <= 8 s [deg] (Table 1)."""
    w = (t >= 4.0) & (t <= 8.0)
    x = theta_deg[w]
    return float(x.min()), float(x.max()), float(np.sqrt(np.mean(x**2))), float(np.mean(np.abs(x - theta_ref)))


def sample_at(ts_model: np.ndarray, x_model: np.ndarray, t: np.ndarray, hold: bool = False) -> np.ndarray:
    """``x_model`` (on ``ts_model``, last axis time) at times ``t``: linear, or zero-order ``hold``."""
    if hold:
        idx = np.clip(np.searchsorted(ts_model, t, side="right") - 1, 0, len(ts_model) - 1)
        return x_model[..., idx]
    return np.interp(t, ts_model, x_model)


def rise_time(t: np.ndarray, theta: np.ndarray, lo: float = 0.1, hi: float = 0.9) -> float:
    """10-90 % rise time [s] of a step from theta(0) to its 4-8 s mean (first crossings); NaN if none."""
    w = (t >= 4.0) & (t <= 8.0)
    final = float(np.mean(theta[w]))
    step = final - float(theta[0])
    if step == 0:
        return float("nan")
    e = (theta - theta[0]) / step
    i_lo = np.flatnonzero(e >= lo)
    i_hi = np.flatnonzero(e >= hi)
    if not len(i_lo) or not len(i_hi):
        return float("nan")

    def cross(i, level):
        if i == 0:
            return float(t[0])
        return float(np.interp(level, [e[i - 1], e[i]], [t[i - 1], t[i]]))

    return cross(i_hi[0], hi) - cross(i_lo[0], lo)


def md_table(header, rows) -> str:
    """A Markdown table; floats with 4 significant digits."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in r) + " |")
    return "\n".join(out)
