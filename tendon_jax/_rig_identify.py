"""Identification of the rig plant from every kind of measurement at once, with cross-validation.

Experiments (each simulated with the controller that ran it, never with the model being fitted):

- ``calibration``: load-cell sweeps of both drives; the model predicts both tensions from
  both lengths through the statics, solved along the sweep as it ran
  (:func:`~tendon_jax.static_tensions_along`: the rows in the files' order);
- ``regulation``: the steady states of closed-loop runs; the recorded (commanded) lengths
  are the input, the model predicts theta (:func:`~tendon_jax.static_theta`);
- ``openloop``: transverse tip stiffness vs equal tensions mu at theta = 0, drives fixed;
- ``closedloop``: transverse tip stiffness vs gamma at a set-point, under the controller
  that ran (the paper's model and gains, its tension -> length law), the paper's protocol.

One weighted least-squares problem (Levenberg-Marquardt through the solves, forward mode,
jit-compiled: :func:`tendon_jax._lm.levenberg_marquardt`), Gauss-Newton covariance, leave-one-experiment-out cross-validation and
a comparison of model structures (:func:`compare_structures`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path
from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import Controller, control_law
from ._rig import (
    LengthCommand,
    RigPlant,
    cable_tensions,
    closed_loop_theta,
    commanded_lengths,
    rig_closed_loop,
    rig_closed_loop_stiffness,
    rig_open_loop_stiffness,
    static_tensions,
    static_tensions_along,
    static_theta,
)
from ._robot import PAPER_ALPHA1, PAPER_ALPHA2, PAPER_C1, PAPER_C2, Robot

#: The controller that ran every bundled experiment (Sec. 6.3): the paper's model.
PAPER_CONTROLLER_MODEL = dict(alpha1=PAPER_ALPHA1, alpha2=PAPER_ALPHA2, g0=PAPER_C1, g1_coef=PAPER_C2)

#: measurement scales of the residuals (one sigma): tension [N], theta [rad], log stiffness.
SIGMA_U = 0.15
SIGMA_THETA = math.radians(0.05)
SIGMA_LOG_K = 0.12
#: the paper's identified statics read as closed-loop steady states (see :func:`load_rig_data`)
SIGMA_PAPER_STATICS = math.radians(0.2)
#: the runs' slow samples between the rise and the steady state, read as statics at the commanded
#: lengths (see :func:`transient_samples`): the model error of that reading, measured on the
#: low-gain runs with the session-6 model (rms 0.05 and 0.14 deg over the K_d = 0.1 and 0.01 runs)
SIGMA_TRANSIENT = math.radians(0.2)
#: sd of log(rig tension / law tension) where the law holds the rig (factor 2)
SIGMA_LOG_TENSION_SCALE = math.log(2.0)
#: the paper's identification experiment: 15 equilibria (Sec. 6.3), here 1 .. 15 deg
PAPER_STATICS_DEG = tuple(float(d) for d in range(1, 16))


def paper_controller(theta_ref: float, gamma: float = 1.0, K_d: float = 1.0, tau2: float = 0.0, n: int = 6) -> Controller:
    """The paper's controller (its model alpha1, alpha2, c1, c2) with gains; angles in rad."""
    return Controller(theta_ref=theta_ref, gamma=gamma, K_d=K_d, tau2=tau2, n=n, **PAPER_CONTROLLER_MODEL)


# ---------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------


@dataclasses.dataclass
class RigData:
    """Every experiment, SI units, model cable labels (cable 1 = the one shortened for theta > 0).

    - ``cal_lengths`` ``(m, 2)`` [m], ``cal_tensions`` ``(m, 2)`` [N];
    - ``ss_lengths`` ``(k, 2)`` [m], ``ss_theta`` ``(k,)`` [rad], ``ss_names``;
    - ``ol_mu`` [N], ``ol_K`` [N/m], ``ol_rel_sd`` (relative 1 sd);
    - ``cl_sets``: list of ``(theta_ref [rad], gammas, K_T [N/m], name)``;
    - ``command``: the :class:`~tendon_jax.LengthCommand` of the controller that ran.
    """

    cal_lengths: np.ndarray
    cal_tensions: np.ndarray
    ss_lengths: np.ndarray
    ss_theta: np.ndarray
    ss_names: list
    ol_mu: np.ndarray
    ol_K: np.ndarray
    ol_rel_sd: np.ndarray
    cl_sets: list
    command: LengthCommand
    ss_setpoint: np.ndarray = None
    estimator: object = None
    controller_report: dict = None
    ps_theta: np.ndarray = None
    tr_lengths: np.ndarray = None
    tr_theta: np.ndarray = None
    tr_names: list = None
    tr_setpoint: np.ndarray = None
    #: the command lead the transients are paired at (:func:`transient_samples`)
    command_lead: int = 0

    def __post_init__(self):
        if self.ps_theta is None:
            self.ps_theta = np.zeros(0)
        if self.tr_theta is None:
            self.tr_lengths, self.tr_theta, self.tr_names = np.zeros((0, 2)), np.zeros(0), []
        if self.ss_setpoint is None:
            self.ss_setpoint = np.round(np.degrees(np.asarray(self.ss_theta, float)))
        if self.tr_setpoint is None:  # each transient sample's run's set-point [deg]: NaN, none known
            self.tr_setpoint = np.full(len(self.tr_theta), np.nan)

    def _setpoints(self) -> list[float]:
        # the regulation groups' set-points [deg], in their order
        return sorted(set(float(x) for x in self.ss_setpoint))

    def regulation_groups(self) -> list[str]:
        """One regulation experiment per set-point (``regulation_5deg``, ...)."""
        return [f"regulation_{d:g}deg" for d in self._setpoints()]

    def ss_group_index(self) -> np.ndarray:
        """Per steady state, the index of its regulation group in :meth:`regulation_groups`."""
        keys = self._setpoints()
        return np.asarray([keys.index(float(x)) for x in self.ss_setpoint], int)

    def tr_group_index(self) -> np.ndarray:
        """Per transient sample, the index of its run's regulation group in
        :meth:`regulation_groups` (-1 where its set-point has no steady state here): a
        regulation fold holds out its own runs' transients with their steady states."""
        keys = self._setpoints()
        return np.asarray([keys.index(float(x)) if float(x) in keys else -1 for x in self.tr_setpoint], int)

    def groups(self) -> list[str]:
        """Experiment names for cross-validation (non-empty ones), in residual order."""
        g = []
        if len(self.cal_tensions):
            g.append("calibration")
        if len(self.ps_theta):
            g.append("paper_statics")
        g += self.regulation_groups()
        if len(self.tr_theta):
            g.append("transients")
        if len(self.ol_mu):
            g.append("openloop")
        g += [s[3] for s in self.cl_sets]
        return g

    def domain(self) -> dict:
        """Where the experiments put the model (host side, degrees / N / mm): what an identified
        params file can be trusted on without extrapolating (see :func:`extrapolation_notes`).

        Keys: ``statics_theta_deg`` ([min, max] of the thetas whose statics were fitted: the
        runs' steady states, the paper's statics, the transients' samples), ``runs_theta_deg``
        (the runs' steady states alone), ``stiffness_closed_loop`` (per closed-loop stiffness
        series: its ``theta_ref_deg`` and ``gamma`` range), ``open_loop_mu_N`` ([min, max] or
        ``None``), ``max_tension_N`` (the largest cable tension any experiment measured: the
        calibration's and the open-loop pretensions mu, both with load cells; the closed-loop
        runs measured none) and ``max_tension_source`` (which of the two) and ``drive_offset_mm`` ([min, max] of
        the runs' own taut-cable intercepts about the law's, the drives being zeroed run by run;
        ``None`` without the read-back law).
        """
        deg = lambda x: [float(np.degrees(np.min(x))), float(np.degrees(np.max(x)))]  # noqa: E731
        th = np.concatenate([np.asarray(x, float).ravel() for x in (self.ss_theta, self.ps_theta, self.tr_theta)])
        u = np.concatenate([np.asarray(self.cal_tensions, float).ravel(), np.asarray(self.ol_mu, float).ravel()])
        off = None
        taut = (self.controller_report or {}).get("taut_law") or {}
        if taut.get("run_intercepts_mm"):
            b = np.asarray(taut["run_intercepts_mm"], float) - float(taut["L_taut0_mm"])
            off = [float(b.min()), float(b.max())]
        return {
            "statics_theta_deg": deg(th) if th.size else None,
            "runs_theta_deg": deg(self.ss_theta) if len(self.ss_theta) else None,
            "stiffness_closed_loop": [{"name": name, "theta_ref_deg": float(np.degrees(thr)),
                                       "gamma": [float(np.min(gs)), float(np.max(gs))]}
                                      for thr, gs, _, name in self.cl_sets],
            "open_loop_mu_N": [float(np.min(self.ol_mu)), float(np.max(self.ol_mu))] if len(self.ol_mu) else None,
            "max_tension_N": float(np.max(u)) if u.size else None,
            "max_tension_source": (None if not u.size else "the open-loop pretension"
                                   if len(self.ol_mu) and float(np.max(self.ol_mu)) >= float(np.max(u)) else "the calibration"),
            "drive_offset_mm": off,
        }


def extrapolation_notes(domain: dict | None, theta_ref_deg: float, gamma: float | None = None, tensions=None,
                        drive_offset_mm: float | None = None, held_out: dict | None = None,
                        theta_label: str = "theta_ref") -> list[str]:
    """One sentence per way a rig prediction leaves the identification's :meth:`RigData.domain`.

    ``domain``: a params file's ``meta["domain"]`` (``None``, a file written before it existed:
    no notes); ``theta_ref_deg`` [deg]; ``gamma`` (a stiffness prediction: checked against the
    closed-loop stiffness series); ``tensions`` [N] (the cables' at the set-point, or the most a
    run reached); ``drive_offset_mm`` (the taut-cable offset that holds the set-point, against
    the runs' own drive zeros); ``held_out``: ``meta["scores_held_out"]`` (cross-validation, if it
    ran), whose held-out stiffness errors are quoted where K_T is extrapolated; ``theta_label``:
    what ``theta_ref_deg`` is, in the sentence (e.g. a replay's steady state). Host side.
    """
    if not domain:
        return []
    notes = []
    lo_hi = domain.get("statics_theta_deg")
    if lo_hi and not (lo_hi[0] - 1e-9 <= theta_ref_deg <= lo_hi[1] + 1e-9):
        notes.append(f"{theta_label} = {theta_ref_deg:.4g} deg is outside the thetas whose statics were identified "
                     f"({lo_hi[0]:.3g}-{lo_hi[1]:.3g} deg): the rig's statics there are extrapolated")
    series = domain.get("stiffness_closed_loop") or []
    if gamma is not None and series:
        at = [s for s in series if abs(s["theta_ref_deg"] - theta_ref_deg) < 0.05]
        if not at:
            seen = ", ".join(f"{s['theta_ref_deg']:g}" for s in series)
            errs = [(s["name"], (held_out or {}).get(s["name"], {}).get("mean_rel")) for s in series]
            errs = [f"{100 * e:.0f} % ({n})" for n, e in errs if e is not None]
            notes.append(f"K_T was measured at theta_ref = {seen} deg only: at {theta_ref_deg:g} deg it is the model's "
                         "prediction" + (f"; with that curve held out the model predicted it to a mean relative error of "
                                         f"{', '.join(errs)}" if errs else ""))
        else:
            g_lo, g_hi = min(s["gamma"][0] for s in at), max(s["gamma"][1] for s in at)
            if not (g_lo - 1e-12 <= gamma <= g_hi + 1e-12):
                notes.append(f"gamma = {gamma:g} is outside the measured K_T series at {theta_ref_deg:g} deg "
                             f"(gamma {g_lo:g}-{g_hi:g}): extrapolated in gamma")
    u_max = domain.get("max_tension_N")
    if tensions is not None and u_max is not None:
        u = float(np.max(np.asarray(tensions, float)))
        if u > u_max:
            src = domain.get("max_tension_source")
            notes.append(f"the pulling cable carries {u:.4g} N here, more than any measured tension ({u_max:.4g} N"
                         + (f", {src}" if src else "") + "): the cables' law is extrapolated")
    off = domain.get("drive_offset_mm")
    if drive_offset_mm is not None and off is not None and math.isfinite(drive_offset_mm) \
            and not (off[0] <= drive_offset_mm <= off[1]):
        notes.append(f"holding theta_ref needs a {drive_offset_mm:+.3g} mm drive offset, outside the runs' own drive zeros "
                     f"({off[0]:+.3g} to {off[1]:+.3g} mm about the law's)")
    return notes


def read_calibration_pairs(directory: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(lengths, tensions)`` in model labels [m, N] from the two paired calibration CSVs.

    The files are the same samples (see :func:`tendon_jax.io.fit_calibration`): row i gives
    the shortened cable (L2, u2) and the difference (dL, tau1), so the lengthened cable has
    L1 = L2 + dL and u1 = tau1 + u2. Model cable 1 = data cable 2.
    """
    from .io._calibration import TAU1_FILE, U2_FILE, _read_two_columns

    directory = Path(directory)
    a = _read_two_columns(directory / U2_FILE, ("L2_mm", "u2_N"))
    b = _read_two_columns(directory / TAU1_FILE, ("dL_mm", "tau1_N"))
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"{directory}: the calibration files have {a.shape[0]} and {b.shape[0]} rows; they must pair")
    l_taut, u_taut = a[:, 0] * 1e-3, a[:, 1]
    l_slack, u_slack = l_taut + b[:, 0] * 1e-3, b[:, 1] + a[:, 1]
    return np.stack([l_taut, l_slack], 1), np.stack([u_taut, u_slack], 1)


def read_stiffness_open_loop(path: str | Path):
    """``(mu [N], K [N/m], relative sd)`` from an open-loop stiffness CSV (the bundled columns)."""
    d = _read_csv(path, ("mu_N", "stiffness_mean_N_per_mm", "stiffness_minus_1sd_N_per_mm",
                         "stiffness_plus_1sd_N_per_mm"))
    mean = d[:, 1]
    if np.any(mean <= 0):
        raise ValueError(f"{path}: stiffness_mean_N_per_mm must be > 0")
    sd = 0.5 * (d[:, 3] - d[:, 2])
    return d[:, 0], mean * 1e3, np.maximum(sd / mean, 0.1)


def read_stiffness_closed_loop(path: str | Path):
    """``(gamma, K_T [N/m])`` from a closed-loop stiffness CSV (columns gamma, stiffness_N_per_mm)."""
    d = _read_csv(path, ("gamma", "stiffness_N_per_mm"))
    if np.any(d[:, 0] <= 0) or np.any(d[:, 1] <= 0):
        raise ValueError(f"{path}: gamma and stiffness_N_per_mm must be > 0")
    return d[:, 0], d[:, 1] * 1e3


def _read_csv(path, cols):
    from .io._calibration import read_columns

    return read_columns(path, cols, kind="stiffness file")


_GAINS = re.compile(r"(?P<th>[0-9p.]+)deg_Kd(?P<kd>[0-9p.]+)_gamma(?P<g>[0-9p.]+)")


def gains_from_name(name: str):
    """``(theta_ref [deg], K_d, gamma)`` from a run name like ``regulation_5deg_Kd1_gamma0p1``, or ``None``."""
    m = _GAINS.search(name)
    if not m:
        return None
    f = lambda s: float(s.replace("p", "."))  # noqa: E731
    return f(m["th"]), f(m["kd"]), f(m["g"])


def gains_as_run(name: str):
    """``(theta_ref [deg], gamma, K_d)`` that a run named like ``regulation_5deg_Kd1_gamma0p1`` ran
    with, or ``None``: :func:`gains_from_name`, with the one correction the data README records (the
    15-deg run's caption says gamma = 0.1, its statistics are the gamma = 1 row)."""
    gg = gains_from_name(name)
    if gg is None:
        return None
    th_deg, kd, g = gg
    g = 1.0 if (abs(th_deg - 15) < 1e-9 and abs(g - 0.1) < 1e-9) else g
    return th_deg, g, kd


def runs_rate(runs, default: float = 18.0) -> float:
    """The runs' loop rate [Hz]: one over their median sample interval (~19.3 Hz for the bundled
    runs; ``default``, the paper's ~18 Hz, when no run has two samples)."""
    dts = np.concatenate([np.diff(np.asarray(r.t, float)) for r in runs]) if runs else np.zeros(0)
    return float(1.0 / np.median(dts)) if dts.size else float(default)


def runs_start(runs) -> np.ndarray:
    """Where the runs' logs began: the median over ``runs`` of each run's first recorded command
    ``(2,)`` [m], model labels (the bundled runs': 252/252 mm, the robot straight), the rest a
    simulated loop as run starts from (:func:`closed_loop_behaviour`). Runs whose first command is
    not finite (a corrupt record) are left out; NaN when none is finite."""
    first = np.vstack([np.asarray(r.lengths, float)[0, ::-1] for r in runs])
    ok = np.all(np.isfinite(first), axis=1)
    return np.median(first[ok], axis=0) if ok.any() else np.full(2, np.nan)


def transient_samples(run, t_range=(1.0, 4.0), max_rate_deg_s: float = 1.0, every: int = 2,
                      command_lead: int = 0):
    """A run's slow samples between its rise and its steady state: ``(lengths (k, 2) [m], model
    labels, theta (k,) [rad], times (k,) [s])``.

    Each sample's lengths are the command in effect when it was measured: the one stamped
    ``command_lead - 1`` samples after it (:attr:`~tendon_jax.RigPlant.command_lead`; clipped to
    the run), the last command the drives were sent before that theta, as :func:`~tendon_jax.rig_replay`
    applies them (the command stamped with a sample is the one the controller made from it). On
    the bundled runs (lead 2) that is the next sample's; the command two samples on differs from
    a sample's own by up to 3.5 mm (K_d = 10; rms 0.10-0.72 mm over the runs' transient samples).

    Samples with ``t_range[0] <= t < t_range[1]`` whose measured rate (central difference) is
    below ``max_rate_deg_s``, every ``every``-th. At these the robot moves slowly against its own
    millisecond modes, so theta should be the statics at the commanded lengths: that is the
    residual (``transients``, sigma :data:`SIGMA_TRANSIENT`). The high-K_d runs command the
    lengthened cable 6-14 mm past its steady-state length here while theta follows the low-gain
    runs: only these samples tell the fit what that cable does when released.
    """
    from ._rig import MAX_COMMAND_LEAD, is_lead

    if not is_lead(command_lead):
        raise ValueError(f"command_lead: expected an integer in 0 .. {MAX_COMMAND_LEAD} [samples], got {command_lead!r}")
    t, th = np.asarray(run.t, float), np.asarray(run.theta, float)
    L = np.asarray(run.lengths, float)
    rate = np.degrees(np.gradient(th, t))
    keep = np.flatnonzero((t >= t_range[0]) & (t < t_range[1]) & (np.abs(rate) < max_rate_deg_s))[::max(int(every), 1)]
    in_effect = np.clip(keep + int(command_lead) - 1, 0, len(t) - 1)
    return L[in_effect][:, ::-1], th[keep], t[keep]


def load_rig_data(runs: Sequence, *, calibration_dir=None, open_loop=None, closed_loop=(), window=(4.0, 8.0),
                  n: int = 6, paper_statics: bool = True, transients: bool = False,
                  taut_line: str = "per_run", tip_reading: str = "angle", command_lead=None) -> RigData:
    """Gather every experiment into a :class:`RigData` (host side).

    ``runs``: :class:`tendon_jax.io.Run` objects (steady states from ``window`` [s]); runs whose
    names carry the gains (``<deg>deg_Kd<kd>_gamma<g>``) also fix the controller's length law;
    ``calibration_dir``: folder with the two calibration CSVs (rows in the order the sweep ran: the
    rig's statics follow it, :func:`~tendon_jax.static_tensions_along`); ``open_loop``: path of the
    open-loop stiffness CSV; ``closed_loop``: ``[(path, theta_ref_deg), ...]``.

    ``paper_statics`` (default on when the runs fix the law): also use the paper's own
    identification experiment (15 equilibria, 1 .. 15 deg, Sec. 6.3) through its published fit.
    That fit is the controller's model, and the runs show the law's commands (the fit's
    tensions turned into lengths by the law read back here) holding the robot at the measured
    theta (within 0.07-0.24 deg at 5 and 15 deg). So, for each theta in 1 .. 15 deg: the rig
    driven by the law's commands at theta rests at theta (sigma 0.2 deg). This is the residual
    of the statics at given lengths, not of the loop's fixed point (near-neutral, so a tiny
    model error moves that fixed point by degrees). It is the only information between the
    runs' two set-points; without it the bundled data leave the plant between 5 and 15 deg
    undetermined (see the README's rig section for the held-out numbers with and without it).

    ``transients``: also use every run's slow samples between its rise and its steady state as
    statics at the commanded lengths (:func:`transient_samples`; experiment ``transients``), each
    paired with the command in effect at ``command_lead`` [samples] (:func:`transient_samples`;
    the pairing before session 24, each sample with the command stamped with it, is
    ``command_lead=1``). ``None`` (default): the read-back delay of the controller read back here
    (:func:`fit_rig_controller`), the largest lead a causal loop allows and the one
    :func:`fit_rig_loop_dynamics` chooses on the bundled runs (2); when the dynamics choose
    another, pair again at theirs and refit (``identify`` does). The data's ``command_lead`` is
    the lead used.
    ``taut_line``: how the controller's taut-cable law is read back (:func:`fit_rig_controller`).
    ``tip_reading``: how the rig's tracker turned the tip pose into theta
    (:attr:`~tendon_jax.Estimator.tip_reading`; the recorded theta cannot tell, so it is a
    hypothesis: ``experiments/rig_model.py --tip-reading`` compares both by cross-validation).
    """
    from ._rig import MAX_COMMAND_LEAD, is_lead

    if not (command_lead is None or is_lead(command_lead)):
        raise ValueError(f"command_lead: expected None (the read-back delay) or an integer in 0 .. {MAX_COMMAND_LEAD} "
                         f"[samples], got {command_lead!r}")
    ss_l, ss_t, names, gl_runs, gl, setp = [], [], [], [], [], []
    for r in runs:
        th, _, _ = r.steady_state(*window)
        gg = gains_as_run(r.name)
        setp.append(round(math.degrees(th)) if gg is None else gg[0])
        m = (r.t >= window[0]) & (r.t <= window[1])
        L = np.asarray(r.lengths)[m].mean(0)
        ss_l.append([L[1], L[0]])
        ss_t.append(th)
        names.append(r.name)
        if gg is not None:
            gl_runs.append(r)
            gl.append((math.radians(gg[0]), gg[1], gg[2]))
    if gl_runs:
        command, estimator, ctrl_report = fit_rig_controller(gl_runs, gl, n, taut_line=taut_line,
                                                             tip_reading=tip_reading)
    else:
        from ._rig import Estimator

        command, estimator, ctrl_report = LengthCommand.paper(), Estimator(tip_reading=tip_reading), None
    lead = (estimator.delay if command_lead is None else int(command_lead)) if transients else 0
    tr_l, tr_t, tr_n, tr_s = [np.zeros((0, 2))], [np.zeros(0)], [], [np.zeros(0)]
    for r, sp in zip(runs, setp) if transients else ():
        L, th_tr, tt = transient_samples(r, command_lead=lead)
        tr_l.append(L)
        tr_t.append(th_tr)
        tr_n += [f"{r.name}@{x:.2f}s" for x in tt]
        tr_s.append(np.full(len(th_tr), float(sp)))
    if calibration_dir is not None:
        cal_l, cal_u = read_calibration_pairs(calibration_dir)
    else:
        cal_l, cal_u = np.zeros((0, 2)), np.zeros((0, 2))
    if open_loop is not None:
        mu, K, rel = read_stiffness_open_loop(open_loop)
    else:
        mu, K, rel = np.zeros(0), np.zeros(0), np.zeros(0)
    cl = []
    for path, deg in closed_loop:
        g, K_T = read_stiffness_closed_loop(path)
        cl.append((math.radians(deg), g, K_T, f"closedloop_{deg:g}deg"))
    return RigData(np.asarray(cal_l, float), np.asarray(cal_u, float), np.asarray(ss_l, float).reshape(-1, 2),
                   np.asarray(ss_t, float), names, mu, K, rel, cl, command, np.asarray(setp, float), estimator,
                   ctrl_report, np.radians(PAPER_STATICS_DEG) if (paper_statics and gl_runs) else np.zeros(0),
                   np.concatenate(tr_l), np.concatenate(tr_t), tr_n, np.concatenate(tr_s), lead)


# ---------------------------------------------------------------------------------
# Model structures and their parameters
# ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Structure:
    """Which candidate extras a rig model has (each kept only if held-out error says so).

    - ``friction``: the pre-sliding joint friction sigma (u1 + u2);
    - ``geometric``: a free g1_coef (the routing's curvature term); ``False`` pins it to 0;
    - ``potential``: ``"quadratic"`` or ``"nonlinear"`` U_E (its k_spring is fitted);
    - ``two_cables``: a stiffness per cable (else one shared k);
    - ``knee``: fit the width w of the cables' slack/taut transition (a progressive cable
      law: soft at low tension, k once taut), else w = 0.2 mm; ``knee2``: one width per cable
      (needs ``knee``);
    - ``setups``: the calibration and the open-loop stiffness were measured with load cells in
      the cables, the closed-loop runs without (Sec. 6.1): ``"shared"`` = one cable model for
      both, ``"offsets"`` = the load-cell setup has its own taut lengths Lambda (the sensors'
      length), ``"offsets+k"`` = and its own series stiffness; ``"sensor+k"`` = "offsets+k" with
      one offset for both cables (Lambda_cal_j = Lambda_j + delta_cal: the same load cell inserted
      in each cable lengthens both paths alike);
    - ``antagonist_slack``: cable 2 (the released cable in every bundled experiment: all bend
      to +theta) never taut in the closed-loop runs, as the calibration's slack branch (1.5-2.2
      N whatever the length) and the robot's settled K_d = 5, 10 runs suggest: its taut length
      is not fitted but pinned :data:`ANTAGONIST_SLACK_OFFSET` short of cable 1's, so that it
      carries u_floor only (needs its own calibration setup, ``setups`` "offsets" or
      "offsets+k"). A params file fitted so describes the rig for theta >= 0 only;
    - ``progressive``: the closed-loop cables' taut branch stiffens with stretch
      (:attr:`~tendon_jax.RigPlant.k_progressive`, fitted in log): in the kept linear model the
      closed-loop K_T's rise with gamma is proportional to the cable stiffness (the law's tension
      becomes a length through 0.44 N/mm and that length a tension through k), and the measured
      rise is 2x the kept model's at 8 deg and 4.5x at 10 deg, where the pulling cable carries
      16 and 26 N; the load-cell setup keeps a linear branch (its series compliance is the load
      cells': needs ``setups`` "offsets+k").
    - ``drive_offset``: how the offset that holds a stiffness experiment at its set-point moves
      the commands (:attr:`~tendon_jax.RigPlant.offset_share`): ``"cable1"`` (the default) cable
      1's alone, ``"both"`` both together (the mode in which the runs' own zeros vary).
    """

    friction: bool = True
    geometric: bool = True
    potential: str = "quadratic"
    two_cables: bool = False
    knee: bool = False
    setups: str = "offsets+k"
    knee2: bool = False
    antagonist_slack: bool = False
    progressive: bool = False
    drive_offset: str = "cable1"

    def __post_init__(self):
        if self.drive_offset not in ("cable1", "both"):
            raise ValueError(f"Structure: drive_offset={self.drive_offset!r}; allowed: 'cable1' or 'both'")
        if self.knee2 and not self.knee:
            raise ValueError("Structure: knee2 (one knee width per cable) needs knee=True")
        if self.antagonist_slack and self.setups == "shared":
            raise ValueError("Structure: antagonist_slack needs the calibration's own setup (setups 'offsets' or "
                             "'offsets+k'), since the calibration saw cable 2 taut")
        if self.setups not in ("shared", "offsets", "offsets+k", "sensor+k"):
            raise ValueError(f"Structure: setups={self.setups!r}; allowed: 'shared', 'offsets', 'offsets+k', 'sensor+k'")
        if self.antagonist_slack and self.setups == "sensor+k":
            raise ValueError("Structure: antagonist_slack pins Lambda2; use setups 'offsets' or 'offsets+k'")
        if self.progressive and self.setups != "offsets+k":
            raise ValueError("Structure: progressive needs setups 'offsets+k' (the load-cell setup keeps its own "
                             f"linear cable), got setups {self.setups!r}")

    @property
    def label(self) -> str:
        """A short name for tables."""
        bits = ["rig"]
        bits.append("+friction" if self.friction else "")
        bits.append("" if self.geometric else " g1=0")
        bits.append(" +nonlinear U_E" if self.potential == "nonlinear" else "")
        bits.append(" +2k" if self.two_cables else "")
        bits.append(" +2 knees" if self.knee2 else " +knee" if self.knee else "")
        bits.append({"shared": " shared-setup", "offsets": " sensor-offsets", "offsets+k": "", "sensor+k": " one sensor offset"}[self.setups])
        bits.append(" slack antagonist" if self.antagonist_slack else "")
        bits.append(" +progressive" if self.progressive else "")
        bits.append(" +common drive offset" if self.drive_offset == "both" else "")
        return "".join(bits)

    def names(self) -> list[str]:
        """The free parameters, in the order of the unconstrained vector."""
        nm = ["alpha1", "log_alpha2", "log_g0"]
        if self.geometric:
            nm.append("g1_coef")
        nm += ["log_k1"] + (["log_k2"] if self.two_cables else [])
        nm += ["Lambda1"] + ([] if self.antagonist_slack else ["Lambda2"]) + ["log_u_floor"]
        if self.friction:
            nm.append("log_sigma")
        if self.potential == "nonlinear":
            nm.append("k_spring")
        if self.knee:
            nm.append("log_knee")
        if self.knee2:
            nm.append("log_knee2")
        if self.progressive:
            nm.append("log_kp")
        if self.setups in ("offsets", "offsets+k"):
            nm += ["Lambda_cal1", "Lambda_cal2"]
        if self.setups == "sensor+k":
            nm.append("delta_cal")
        if self.setups in ("offsets+k", "sensor+k"):
            nm.append("log_k_cal")
        return nm


#: Weak physical priors (mean, sd) on the unconstrained parameters: they keep a fit with an
#: experiment held out from wandering into unphysical values, and barely move a full fit.
#: Lever ~ the robot's 25 mm radius (factor 2), its change with the bend |g1| <~ 10 cm (the
#: routing's curvature term), cable + spine series stiffness 0.5-50 N/mm,
#: joint stiffness 0.1-10 N m/rad, "gravity" |alpha1| ~ 1 N m, taut lengths near 252 mm.
PRIORS = dict(alpha1=(0.0, 1.0), log_alpha2=(0.0, math.log(10.0)), log_g0=(math.log(0.025), math.log(2.0)),
              g1_coef=(0.0, 0.1), log_k1=(math.log(5000.0), math.log(10.0)), log_k2=(math.log(5000.0), math.log(10.0)),
              Lambda1=(0.252, 0.02), Lambda2=(0.252, 0.02), log_u_floor=(math.log(1.5), math.log(3.0)),
              log_sigma=(math.log(0.1), math.log(10.0)), k_spring=(0.0, 1000.0), log_knee=(math.log(1e-3), math.log(10.0)),
              log_knee2=(math.log(1e-3), math.log(10.0)),
              Lambda_cal1=(0.252, 0.02), Lambda_cal2=(0.252, 0.02), log_k_cal=(math.log(1000.0), math.log(10.0)),
              log_kp=(math.log(1e6), math.log(100.0)), delta_cal=(0.0, 0.02))


def initial_vector(structure: Structure) -> np.ndarray:
    """A physically plausible start: 20 mm lever, 1 N/mm cables, taut 3 mm past 252 mm."""
    init = dict(alpha1=0.05, log_alpha2=math.log(0.5), log_g0=math.log(0.02), g1_coef=-0.008,
                log_k1=math.log(1000.0), log_k2=math.log(1000.0), Lambda1=0.255, Lambda2=0.255,
                log_u_floor=math.log(1.5), log_sigma=math.log(0.01), k_spring=0.0,
                log_knee=math.log(1e-3), log_knee2=math.log(1e-3), Lambda_cal1=0.255, Lambda_cal2=0.255, log_k_cal=math.log(1000.0),
                log_kp=math.log(1e5), delta_cal=0.0)
    return np.array([init[k] for k in structure.names()])


#: Every parameter any structure can have, in the order of the general vector. A structure
#: fixes some and ties others (one shared k, one setup), so that every structure is the same
#: compiled program: z_general = c + E z_free.
GENERAL = ("alpha1", "log_alpha2", "log_g0", "g1_coef", "log_k1", "log_k2", "Lambda1", "Lambda2", "log_u_floor",
           "log_sigma", "k_spring", "log_knee", "Lambda_cal1", "Lambda_cal2", "log_k_cal", "log_knee2", "log_kp", "kp_on",
           "offset_share")
#: ``Structure(antagonist_slack=True)``: cable 2's taut length this far [m] short of cable 1's
#: (its path lengthens by ~g0 n theta, 12-50 mm over the bundled set-points, which the law's
#: length difference more than gives back: the cable stays slack in every closed-loop experiment)
ANTAGONIST_SLACK_OFFSET = 0.05
#: values of the parameters a structure leaves out
_FIXED = dict(g1_coef=0.0, log_sigma=math.log(1e-12), k_spring=0.0, log_knee=math.log(2e-4), log_knee2=math.log(2e-4))
#: a left-out parameter that equals another one (one shared cable stiffness, one setup)
_TIED = dict(log_k2="log_k1", Lambda_cal1="Lambda1", Lambda_cal2="Lambda2", log_k_cal="log_k1", log_knee2="log_knee")


def expansion(structure: Structure) -> tuple[np.ndarray, np.ndarray]:
    """``(E, c)`` with z_general = c + E z_free (padded to ``len(GENERAL)`` free slots); host side."""
    names = structure.names()
    m = len(GENERAL)
    E = np.zeros((m, m))
    c = np.zeros(m)
    for i, g in enumerate(GENERAL):
        if g in names:
            E[i, names.index(g)] = 1.0
        elif g == "Lambda2" and structure.antagonist_slack:  # pinned short of cable 1's
            E[i, names.index("Lambda1")] = 1.0
            c[i] = -ANTAGONIST_SLACK_OFFSET
        elif g == "kp_on":  # 1: the progressive branch in the closed-loop cables, 0: k_progressive = 0 exactly
            c[i] = 1.0 if structure.progressive else 0.0
        elif g == "offset_share":  # how the set-point's drive offset moves cable 2's command (RigPlant.offset_share)
            c[i] = 1.0 if structure.drive_offset == "both" else 0.0
        elif g in ("Lambda_cal1", "Lambda_cal2") and "delta_cal" in names:  # Lambda_j + one sensor offset
            E[i, names.index("Lambda1" if g == "Lambda_cal1" else "Lambda2")] = 1.0
            E[i, names.index("delta_cal")] = 1.0
        elif g in _TIED and _TIED[g] in names:
            E[i, names.index(_TIED[g])] = 1.0
        else:
            c[i] = _FIXED.get(g, 0.0)
    return E, c


def _general(z, structure: Structure):
    E, c = expansion(structure)
    z = jnp.asarray(z)
    zp = jnp.zeros(len(GENERAL), z.dtype).at[: z.shape[0]].set(z)
    return jnp.asarray(c) + jnp.asarray(E) @ zp


def _rig_general(zg, base: Robot, motor_lag: float = 0.05) -> tuple[RigPlant, RigPlant]:
    # (the rig as in the closed-loop runs, the rig as calibrated with load cells) from a general vector
    d = dict(zip(GENERAL, [zg[i] for i in range(len(GENERAL))]))
    robot = eqx.tree_at(lambda r: (r.alpha1, r.alpha2, r.g0, r.g1_coef, r.k_spring), base,
                        (d["alpha1"], jnp.exp(d["log_alpha2"]), jnp.exp(d["log_g0"]), d["g1_coef"], d["k_spring"]))
    if robot.potential != "nonlinear":
        robot = dataclasses.replace(robot, potential="nonlinear")  # k_spring = 0 is the quadratic U_E
    rig = RigPlant(robot=robot, k_cable=jnp.stack([jnp.exp(d["log_k1"]), jnp.exp(d["log_k2"])]),
                   taut_length=jnp.stack([d["Lambda1"], d["Lambda2"]]), u_floor=jnp.exp(d["log_u_floor"]),
                   sigma=jnp.exp(d["log_sigma"]), motor_lag=motor_lag,
                   knee=jnp.exp(jnp.stack([d["log_knee"], d["log_knee2"]])),
                   k_progressive=jnp.exp(d["log_kp"]) * d["kp_on"], offset_share=d["offset_share"])
    k_cal = jnp.exp(d["log_k_cal"])
    cal = eqx.tree_at(lambda x: (x.taut_length, x.k_cable, x.k_progressive), rig,
                      (jnp.stack([d["Lambda_cal1"], d["Lambda_cal2"]]), jnp.stack([k_cal, k_cal * jnp.exp(d["log_k2"] - d["log_k1"])]),
                       jnp.zeros_like(rig.k_progressive)))
    return rig, cal


def sensor_setup(rig: RigPlant, z, structure: Structure) -> RigPlant:
    """The rig as calibrated: with load cells in the cables (own taut lengths and stiffness per ``structure``)."""
    return _rig_general(_general(z, structure), rig.robot, rig.motor_lag)[1] if structure.setups != "shared" else rig


def make_rig(z, structure: Structure, base: Robot, motor_lag: float = 0.05) -> RigPlant:
    """The :class:`RigPlant` (as in the closed-loop runs) of free vector ``z`` (traceable) on ``base``'s mechanics."""
    return _rig_general(_general(z, structure), base, motor_lag)[0]


# ---------------------------------------------------------------------------------
# Residuals, per experiment
# ---------------------------------------------------------------------------------


class _Arrays(eqx.Module):
    # The traced part of RigData (arrays only), so that one compiled fit serves every mask.
    cal_lengths: jax.Array
    cal_tensions: jax.Array
    ps_theta: jax.Array
    ss_lengths: jax.Array
    ss_theta: jax.Array
    ss_group: jax.Array
    tr_lengths: jax.Array
    tr_theta: jax.Array
    tr_group: jax.Array
    ol_mu: jax.Array
    ol_K: jax.Array
    ol_rel_sd: jax.Array
    cl: tuple
    command: LengthCommand
    estimator: object = None
    n_reg: int = eqx.field(static=True, default=0)


def _arrays(data: RigData) -> _Arrays:
    f = lambda x: jnp.asarray(x, dtype=jnp.result_type(float))  # noqa: E731
    return _Arrays(f(data.cal_lengths), f(data.cal_tensions), f(data.ps_theta), f(data.ss_lengths), f(data.ss_theta),
                   jnp.asarray(data.ss_group_index(), dtype=jnp.int32), f(data.tr_lengths), f(data.tr_theta),
                   jnp.asarray(data.tr_group_index(), dtype=jnp.int32), f(data.ol_mu), f(data.ol_K), f(data.ol_rel_sd),
                   tuple((f(th), f(g), f(K)) for th, g, K, _ in data.cl_sets), data.command, data.estimator,
                   len(data.regulation_groups()) if len(data.ss_theta) else 0)


def _predict(rig: RigPlant, a: _Arrays, rig_cal: RigPlant | None = None) -> list:
    # One prediction per experiment (empty ones skipped); ``rig_cal``: the load-cell setup.
    rig_cal = rig if rig_cal is None else rig_cal
    out = []
    if a.cal_tensions.shape[0]:
        # along the sweep as it ran (continuation: the branch the rig followed; see static_tensions_along)
        out.append(static_tensions_along(rig_cal, a.cal_lengths)[1])
    if a.ps_theta.shape[0]:
        # where the law's commands at theta hold the rig (not the loop's fixed point: see
        # load_rig_data), cable 1's tension there and the law's (for the tension-scale prior)
        def ps(th):
            ctrl = paper_controller(th, 1.0, 1.0, n=rig.n)
            ones = jnp.ones((rig.n,), th.dtype)
            L = commanded_lengths(ctrl, a.command, th)
            t = static_theta(rig, L, th)
            return t, cable_tensions(rig, t * ones, L)[0], control_law(ctrl, th * ones, 0.0 * ones).u[0]
        out.append(jax.vmap(ps)(a.ps_theta))
    statics = jax.vmap(lambda L, th: static_theta(rig, L, th))  # theta at given lengths, from the measured one
    if a.ss_theta.shape[0]:
        out.append(statics(a.ss_lengths, a.ss_theta))
    if a.tr_theta.shape[0]:
        out.append(statics(a.tr_lengths, a.tr_theta))
    if a.ol_mu.shape[0]:
        out.append(jax.vmap(lambda m: rig_open_loop_stiffness(rig_cal, m))(a.ol_mu))
    for thr, gammas, _ in a.cl:
        def one(g, thr=thr):
            return rig_closed_loop_stiffness(rig, paper_controller(thr, g, 1.0, n=rig.n), a.command,
                                             estimator=a.estimator)[0]
        out.append(jax.vmap(one)(gammas))
    return out


def _program(name: str, fn, args, static: str = ""):
    # ``fn(args)`` jitted; on the command line (its compilation cache on) through a traced
    # ``jax.export`` artefact too, so a repeated identification skips Python tracing (~9 s of
    # a warm run was tracing these programs). Plainly jitted in a library session (see
    # cached_program: artefacts only once the CLI has turned its cache on).
    from ._cli_cache import cached_program

    return cached_program(name, fn, args, static=static)


def _predict_jit(rig: RigPlant, a: _Arrays, rig_cal: RigPlant | None = None) -> list:
    return _program("rig_predict", lambda x: _predict(*x), (rig, a, rig_cal))


def _wt(x, w):
    # x * w, and exactly 0 where w = 0 (a held-out experiment): NaN * 0 is NaN, and a held-out
    # prediction that fails must not steer the fold's fit by rejecting its steps
    return jnp.where(w > 0, x * w, 0.0)


def _weighted_residuals(rig: RigPlant, a: _Arrays, w, rig_cal=None) -> jax.Array:
    # Residuals of every experiment, each scaled by its group's weight w[group] (0 = held out).
    p = _predict(rig, a, rig_cal)
    r, i, gi = [], 0, 0
    if a.cal_tensions.shape[0]:
        r.append(_wt(((p[i] - a.cal_tensions) / SIGMA_U).ravel(), w[gi])); i += 1; gi += 1
    if a.ps_theta.shape[0]:
        th, u1, u_law = p[i]
        r.append(_wt((th - a.ps_theta) / SIGMA_PAPER_STATICS, w[gi]))
        # tension scale: the law's tensions became lengths through a load-cell calibration, so the
        # rig's cable tension where the law holds it is the law's within a factor ~2 (no load
        # cells in the runs: without this the scale of the closed-loop tensions is free)
        r.append(_wt(jnp.log((u1 + 1.0) / (u_law + 1.0)) / SIGMA_LOG_TENSION_SCALE, w[gi])); i += 1; gi += 1
    reg0 = gi
    if a.ss_theta.shape[0]:
        r.append(_wt((p[i] - a.ss_theta) / SIGMA_THETA, w[gi + a.ss_group])); i += 1
        gi += a.n_reg
    if a.tr_theta.shape[0]:
        # a sample goes with its own run's regulation fold too (held out with the steady states it
        # lies next to), not with the other set-points' folds
        own = w[reg0 + jnp.maximum(a.tr_group, 0)] if a.n_reg else jnp.ones_like(a.tr_theta)
        w_tr = w[gi] * jnp.where(a.tr_group >= 0, own, 1.0)
        r.append(_wt((p[i] - a.tr_theta) / SIGMA_TRANSIENT, w_tr)); i += 1; gi += 1
    if a.ol_mu.shape[0]:
        r.append(_wt(jnp.log(jnp.maximum(p[i], 1e-6) / a.ol_K) / a.ol_rel_sd, w[gi])); i += 1; gi += 1
    for _, _, K in a.cl:
        r.append(_wt(jnp.log(jnp.maximum(p[i], 1e-6) / K) / SIGMA_LOG_K, w[gi])); i += 1; gi += 1
    return jnp.concatenate(r)


def predict(rig: RigPlant, data: RigData, rig_cal: RigPlant | None = None) -> dict:
    """The model's prediction of every experiment in ``data`` (SI): keys ``calibration``,
    ``regulation`` (all steady states, in ``data.ss_names`` order), ``openloop``, ``closedloop_*``."""
    keys = (["calibration"] if len(data.cal_tensions) else []) + (["paper_statics"] if len(data.ps_theta) else []) \
        + (["regulation"] if len(data.ss_theta) else []) + (["transients"] if len(data.tr_theta) else []) \
        + (["openloop"] if len(data.ol_mu) else []) + [c[3] for c in data.cl_sets]
    # one compiled program (eagerly, each vmapped Newton solve compiled and dispatched on its own: ~12 s)
    return dict(zip(keys, _predict_jit(rig, _arrays(data), rig_cal)))


def residuals(rig: RigPlant, data: RigData, weights=None):
    """Weighted residuals of every experiment, concatenated (dimensionless); ``weights`` per group (default 1)."""
    w = jnp.ones(len(data.groups())) if weights is None else jnp.asarray(weights)
    return _weighted_residuals(rig, _arrays(data), w)


def scores(rig: RigPlant, data: RigData, rig_cal: RigPlant | None = None) -> dict:
    """Per experiment, the error a user reads: rms tension [N], max |theta error| [deg], mean relative stiffness error.

    ``rig_cal``: the rig as calibrated (load cells in the cables; default ``rig``)."""
    p = {k: np.asarray(v) for k, v in predict(rig, data, rig_cal).items()}
    s = {}
    if "calibration" in p:
        s["calibration"] = {"rms_N": float(np.sqrt(np.mean((p["calibration"] - data.cal_tensions) ** 2)))}
    if "paper_statics" in p:
        e = np.degrees(p["paper_statics"][0] - data.ps_theta)
        s["paper_statics"] = {"max_abs_deg": float(np.max(np.abs(e))), "errors_deg": [float(x) for x in e]}
    if "regulation" in p:
        e = np.degrees(p["regulation"] - data.ss_theta)
        gi = data.ss_group_index()
        for j, g in enumerate(data.regulation_groups()):
            m = gi == j
            s[g] = {"max_abs_deg": float(np.max(np.abs(e[m]))), "errors_deg": [float(x) for x in e[m]],
                    "runs": [nm for nm, k in zip(data.ss_names, m) if k]}
    if "transients" in p:
        e = np.degrees(p["transients"] - data.tr_theta)
        s["transients"] = {"max_abs_deg": float(np.max(np.abs(e))), "rms_deg": float(np.sqrt(np.mean(e ** 2))),
                           "errors_deg": [float(x) for x in e], "samples": list(data.tr_names)}
    if "openloop" in p:
        s["openloop"] = {"mean_rel": float(np.mean(np.abs(p["openloop"] / data.ol_K - 1)))}
    for _, _, K, name in data.cl_sets:
        s[name] = {"mean_rel": float(np.mean(np.abs(p[name] / K - 1)))}
    return s


# ---------------------------------------------------------------------------------
# The fit
# ---------------------------------------------------------------------------------


@dataclasses.dataclass
class RigFit:
    """A fitted rig model: parameters, covariance, per-experiment scores and the solver's report."""

    structure: Structure
    z: np.ndarray
    covariance: np.ndarray
    rig: RigPlant
    cost: float
    n_residuals: int
    scores: dict
    steps: int

    def params(self) -> dict:
        """Physical parameters with standard errors (delta method on the log-parameters)."""
        out = {}
        se = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        for name, v, s in zip(self.structure.names(), self.z, se):
            if name.startswith("log_"):
                out[name[4:]] = {"value": float(math.exp(v)), "se": float(math.exp(v) * s)}
            else:
                out[name] = {"value": float(v), "se": float(s)}
        return out


def _map_on_cores(fn, items) -> list:
    """``[fn(x) for x in items]`` in threads on every CPU core, in ``items``' order.

    For calls into one already compiled program: each runs sequentially inside XLA, which releases
    the GIL, so two cores run two calls. Compile the program first (one plain call), so that the
    threads share it.
    """
    from concurrent.futures import ThreadPoolExecutor

    items = list(items)
    workers = max(1, min(len(items), os.cpu_count() or 1))
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))


def _lm(y0, weights, E, c, mask, prior_mu, prior_sd, arrays: _Arrays, base: Robot, max_steps: int):
    # One compiled program for every structure (E, c, mask are data): y holds the free values.
    return _program("rig_lm", lambda a: _lm_traced(*a, max_steps), (y0, weights, E, c, mask, prior_mu, prior_sd, arrays, base),
                    static=f"max_steps={int(max_steps)}")


def _lm_traced(y0, weights, E, c, mask, prior_mu, prior_sd, arrays: _Arrays, base: Robot, max_steps: int):
    def fn(y, w):
        rig, cal = _rig_general(c + E @ y, base)
        return jnp.concatenate([_weighted_residuals(rig, arrays, w, cal), mask * (y - prior_mu) / prior_sd])

    from ._lm import levenberg_marquardt

    return levenberg_marquardt(fn, y0, weights, max_steps, free=mask, max_step=jnp.inf, jacobian_at_trials=True)


#: One more start: the optimum the full comparison reaches on the bundled data
#: (``experiments/rig_model.py``, the kept structure; a warm start found by fitting one
#: structure after another). Only a start: the fit converges on whatever data it is given.
BUNDLED_OPTIMUM = dict(alpha1=-1.748, log_alpha2=math.log(9.826), log_g0=math.log(0.021652), g1_coef=-0.03512,
                       log_k1=math.log(4107.0), log_k2=math.log(4107.0), Lambda1=0.249767, Lambda2=0.249606,
                       log_u_floor=math.log(1.6722), log_sigma=math.log(1.767), log_knee=math.log(2.326e-4),
                       Lambda_cal1=0.263287, Lambda_cal2=0.240305, log_k_cal=math.log(573.7))


def _starts(structure: Structure) -> list[np.ndarray]:
    # The cost has several basins (the bundled runs sit at two set-points only): a near-constant
    # lever or one that changes with the bend (g1 of either sign, a few cm), soft or stiff
    # cables. Every fit starts from each and keeps the lowest cost: which basin wins is decided
    # by the data, not by the start.
    z = initial_vector(structure)
    nm = structure.names()
    out = [np.array([BUNDLED_OPTIMUM.get(k, v) for k, v in zip(nm, z)])]
    for g0, g1 in ((None, None), (0.016, 0.09), (0.02, -0.05)):
        if g1 is not None and not structure.geometric:
            continue
        for k in (None, 3000.0):
            z2 = z.copy()
            if g0 is not None:
                z2[nm.index("log_g0")] = math.log(g0)
                z2[nm.index("g1_coef")] = g1
            if k is not None:
                for name in ("log_k1", "log_k2"):
                    if name in nm:
                        z2[nm.index(name)] = math.log(k)
            out.append(z2)
    return out


def fit_rig(data: RigData, structure: Structure | None = None, base: Robot | None = None,
            z0=None, max_steps: int = 300, weights=None, progress=None) -> RigFit:
    """Fit the rig's static parameters to every experiment in ``data`` (Levenberg-Marquardt).

    Gradient-based through the equilibrium and stiffness solves. One compiled program serves
    every structure and every ``weights`` (per experiment, 0 = held out) for data of one shape.
    ``z0``: start (free parameters in ``structure.names()`` order); default: the lowest cost of
    seven starts, across the basins (lever constant or varying with the bend; soft or stiff
    cables; the bundled data's optimum, :data:`BUNDLED_OPTIMUM`).
    Returns a :class:`RigFit` with the Gauss-Newton covariance s^2 (J^T J)^-1 (s^2 = cost / dof)
    of the free parameters. ``progress(msg)``, if given, is called after the first start (which
    compiles the program) and after the others.
    """
    base = Robot.paper() if base is None else base
    structure = DEFAULT_STRUCTURE if structure is None else structure
    names = structure.names()
    m, k = len(GENERAL), len(names)
    dt = jnp.result_type(float)
    # (numpy, then one transfer each: an eager jnp op is a compilation of its own, and on a cold
    # start one waits seconds behind the other thread's compilations, see prewarm_programs)
    def padded(values, fill):
        out = np.full(m, fill, float)
        out[:k] = values
        return jnp.asarray(out, dt)

    mask = padded(1.0, 0.0)
    mu = padded([PRIORS[n][0] for n in names], 0.0)
    sd = padded([PRIORS[n][1] for n in names], 1.0)
    E, c = (jnp.asarray(x, dt) for x in expansion(structure))
    groups = data.groups()
    w = jnp.asarray(np.ones(len(groups)) if weights is None else np.asarray(weights, float), dt)
    arrays = _arrays(data)
    def run(z_start):
        y0 = padded(np.asarray(z_start, float), 0.0)
        y, r, J, steps = _lm(y0, w, E, c, mask, mu, sd, arrays, base, max_steps)
        r_np = np.asarray(r)
        # (summed on the host: where two starts reach one optimum, the tie can break otherwise than
        # in XLA's own sum, by an ulp of the cost)
        return float(r_np @ r_np), y, r, J, steps

    starts = [np.asarray(z0, float)] if z0 is not None else _starts(structure)
    # the first start compiles the program (once per data shape), the others share it on every core
    results = [run(starts[0])]
    if progress is not None and len(starts) > 1:
        progress(f"static fit of {structure.label}: start 1 of {len(starts)} (cost {results[0][0]:.4g}); "
                 f"the other {len(starts) - 1} on every core")
    results += _map_on_cores(run, starts[1:])
    best = None
    for res in results:  # in the starts' order: the same choice as one after another
        if best is None or (np.isfinite(res[0]) and not res[0] >= best[0]):
            best = res
    cost, y, r, J, steps = best
    z = np.asarray(y)[:k]
    Jf = np.asarray(J)[:, :k]
    used = int(np.sum(np.asarray(r) != 0)) - k
    dof = max(used - k, 1)
    # sigma^2 (J^T J)^-1 through the SVD of the column-scaled J (a pseudo-inverse would report an
    # unidentifiable direction as perfectly known); dof as counted here
    from ._identify import normal_matrix_inverse

    if np.isfinite(cost) and np.all(np.isfinite(Jf)):
        cov = normal_matrix_inverse(Jf) * cost / dof
    else:  # no start gave a finite cost (one where the model has no steady state to fit), or no finite
        # Jacobian at the best: no covariance (the cost stays what it is, NaN or not)
        cov = np.full((k, k), np.nan)
    rig = make_rig(z, structure, base)
    if progress is not None:
        progress(f"static fit of {structure.label}: cost {cost:.4g} (best of {len(starts)} start(s), {int(steps)} steps)")
    return RigFit(structure, z, cov, rig, cost, used, scores(rig, data, sensor_setup(rig, z, structure)), int(steps))


#: Training costs within this of a fold's lowest count as equally good fits of the fold's data
#: (a change of 1 in the weighted sum of squares: one standard deviation along one direction).
NEAR_OPTIMAL_COST = 1.0


def _score_metrics(s: dict) -> dict:
    """The numeric summary keys of one experiment's score (those :func:`held_out_cost` reads)."""
    return {k: v for k, v in s.items() if k in ("rms_N", "max_abs_deg", "rms_deg", "mean_rel")}


class CrossValidation(dict):
    """:func:`cross_validate`'s result: ``{experiment: held-out score}``, and ``full``: the full fit,
    improved when (``starts="pooled"``) a fold's solution started it at a lower cost; ``rounds``:
    the pooled rounds run (0 for the other modes); ``converged``: False when the pooled rounds
    stopped at ``max_rounds`` with a cost still falling (True otherwise)."""

    full = None
    rounds = 0
    converged = True


#: ``starts="pooled"``: at most this many rounds of starting every problem from the others' optima.
POOLED_MAX_ROUNDS = 3


def cross_validate(data: RigData, structure: Structure | None = None, base: Robot | None = None,
                   full: RigFit | None = None, starts: str = "full", max_rounds: int = POOLED_MAX_ROUNDS,
                   progress=None) -> CrossValidation:
    """Leave-one-experiment-out: for each experiment, fit on the others and score it.

    ``starts``:

    - ``"full"``: each fold starts from the full fit only (fast). The fold then stays in the basin
      that the full data chose, held-out experiment included: an optimistic score where the cost
      has several basins.
    - ``"all"``: each fold also runs from every standard start (:func:`fit_rig`'s seven) and keeps
      the lowest *training* cost, so that the held-out experiment does not choose the basin its
      prediction comes from (it still shaped two of the candidates: the full fit and, on the
      bundled data, :data:`BUNDLED_OPTIMUM`). Each score then also holds ``"starts"``: the training cost per start (the full fit's
      first), the chosen start, the score reached from the full fit (``"from_full"``) and, over the
      starts within :data:`NEAR_OPTIMAL_COST` of the lowest training cost (fits the training data
      cannot tell apart), each metric's ``[min, max]`` (``"range"``). Eight times the work.
    - ``"pooled"``: ``"all"``, then rounds in which every fold also starts from every other fold's
      optimum and from the full fit, and the full fit from every fold's optimum (each problem keeps
      its lowest training cost), until no problem's cost falls (at most ``max_rounds``). The folds'
      data overlap in all experiments but two, so one fold's basin is a good start for another: a
      fold's result then no longer depends on which basins its own eight starts happened to reach
      (a richer pool can only lower a fold's training cost, and selection stays by training cost
      alone). ``"starts"`` also names each candidate's ``"origin"``. ``"from_full"`` stays the
      fold started from the full fit as given (not the improved one in ``.full``).

    A regulation fold also leaves out its own runs' samples of the ``transients`` experiment (when
    the data has one: a run's slow samples next to its held-out steady state would leak into the
    training set); the other set-points' transients stay (before session 24 every run's went).
    ``progress(msg)``, if given, is called once per pooled round.
    Returns a :class:`CrossValidation` (``{experiment: held-out score}``, the keys of :func:`scores`).
    """
    if starts not in ("full", "all", "pooled"):
        raise ValueError(f"cross_validate: starts={starts!r}; allowed: 'full', 'all' or 'pooled'")
    if int(max_rounds) < 0:
        raise ValueError(f"cross_validate: max_rounds={max_rounds!r}; allowed: an integer >= 0")
    groups = data.groups()
    structure = DEFAULT_STRUCTURE if structure is None else structure
    full = fit_rig(data, structure, base) if full is None else full
    z_starts = [np.asarray(full.z, float)] + (_starts(structure) if starts != "full" else [])
    origins = ["full fit"] + [f"start {k}" for k in range(1, len(z_starts))]
    n_folds = len(groups)

    def fold_fit(i, z0):
        w = np.ones(n_folds)
        if i is not None:
            # a regulation fold holds out its own runs' transients too (the residuals weigh each
            # transient sample by its run's regulation group as well): their last slow samples lie
            # next to the steady states held out, which would leak into the training set
            w[i] = 0.0
        return fit_rig(data, structure, base, z0=z0, weights=w)

    def held_out(pair):
        i, j = pair
        f = fold_fit(i, z_starts[j])
        return f.cost, f.scores[groups[i]], np.asarray(f.z, float)

    # the folds on every core: the full fit compiled their program
    pairs = [(i, j) for i in range(n_folds) for j in range(len(z_starts))]
    res = dict(zip(pairs, _map_on_cores(held_out, pairs)))
    # per fold: the candidates tried, as (origin, training cost, held-out score, z)
    trials = [[(origins[j], *res[(i, j)]) for j in range(len(z_starts))] for i in range(n_folds)]

    def best_of(tr):
        c = np.array([t[1] for t in tr])
        ok = np.isfinite(c)
        return int(np.argmin(np.where(ok, c, np.inf))) if ok.any() else 0

    rounds = 0
    if starts == "pooled":
        def falls(c_new, c_old):
            return np.isfinite(c_new) and not (np.isfinite(c_old) and c_new >= c_old - 1e-9 * (1 + abs(c_old)))

        # the new candidates of a round: each fold's optimum (round 1) or the optima that moved, and
        # the full fit once it has moved; each problem starts from the others' (not its own)
        optima = [trials[i][best_of(trials[i])] for i in range(n_folds)]
        new = {i: t[3] for i, t in enumerate(optima) if np.isfinite(t[1])}  # a failed fold offers no start
        full_moved = False
        converged = False
        for rnd in range(1, int(max_rounds) + 1):
            jobs = [(i, src) for i in range(n_folds) for src in new if src != i]
            jobs += [(None, src) for src in new if src is not None]  # the full fit from the folds' optima
            if full_moved:
                jobs += [(i, None) for i in range(n_folds)]
            if not jobs:
                converged = True
                break
            rounds = rnd
            zs = dict(new)
            if full_moved:
                zs[None] = np.asarray(full.z, float)
            fits = _map_on_cores(lambda job: fold_fit(job[0], zs[job[1]]), jobs)
            old_best = [trials[i][best_of(trials[i])][1] for i in range(n_folds)]
            full_moved = False
            for (i, src), f in zip(jobs, fits):
                if i is None:
                    if falls(f.cost, full.cost):
                        full, full_moved = f, True
                    continue
                origin = f"full fit (round {rnd})" if src is None else f"fold {groups[src]} (round {rnd})"
                trials[i].append((origin, f.cost, f.scores[groups[i]], np.asarray(f.z, float)))
            new = {}
            for i in range(n_folds):
                j = best_of(trials[i])
                if falls(trials[i][j][1], old_best[i]):
                    new[i] = trials[i][j][3]
            if progress is not None:
                progress(f"    pooled round {rnd}: {len(jobs)} fits; {len(new)} fold optima"
                         f"{' and the full fit' if full_moved else ''} fell"
                         + (f" (stopping at max_rounds={int(max_rounds)})" if rnd == int(max_rounds) and (new or full_moved) else ""))
            if not new and not full_moved:
                converged = True
                break
        else:
            converged = not new and not full_moved
    out = CrossValidation()
    for i, g in enumerate(groups):
        if starts == "full":
            out[g] = trials[i][0][2]
            continue
        tr = trials[i]
        costs = np.array([t[1] for t in tr])
        ok = np.isfinite(costs)
        j_best = best_of(tr)
        s = dict(tr[j_best][2])
        near = [j for j in range(len(tr)) if ok[j] and costs[j] <= costs[j_best] + NEAR_OPTIMAL_COST] or [j_best]
        rng = {}
        for k in _score_metrics(s):
            v = [tr[j][2][k] for j in near]
            rng[k] = [float(np.nanmin(v)), float(np.nanmax(v))] if np.any(np.isfinite(v)) else [math.nan, math.nan]
        s["starts"] = {"train_costs": [float(c) for c in costs], "chosen": j_best, "n_near": len(near),
                       "from_full": _score_metrics(tr[0][2]), "range": rng}
        if starts == "pooled":
            s["starts"]["origin"] = [t[0] for t in tr]
        out[g] = s
    out.full, out.rounds = full, rounds
    out.converged = converged if starts == "pooled" else True
    return out


def held_out_cost_range(cv: dict) -> tuple[float, float]:
    """For a cross-validation with ``starts="all"`` or ``"pooled"``: :func:`held_out_cost` with every experiment at
    the best and at the worst of its near-optimal folds' scores (the spread that the folds' start
    choice leaves; equal bounds when each fold's optimum is unique)."""
    lo, hi = {}, {}
    for g, s in cv.items():
        r = (s.get("starts") or {}).get("range")
        if not r:
            return math.nan, math.nan
        lo[g] = {k: v[0] for k, v in r.items()}
        hi[g] = {k: v[1] for k, v in r.items()}
    return held_out_cost(lo), held_out_cost(hi)


def held_out_cost_from_full(cv: dict) -> float:
    """For a cross-validation with ``starts="all"`` or ``"pooled"``: :func:`held_out_cost` of the
    folds started from the full fit as given only (what ``starts="full"`` gives)."""
    if not all("starts" in s for s in cv.values()):
        return math.nan
    return held_out_cost({g: s["starts"]["from_full"] for g, s in cv.items()})


# ---------------------------------------------------------------------------------
# Model comparison
# ---------------------------------------------------------------------------------

#: The candidate structures compared by default (each extra kept only if held-out error says so).
CANDIDATES = (
    Structure(friction=False),
    Structure(friction=True, setups="shared"),
    Structure(friction=True, setups="offsets"),
    Structure(friction=True),
    Structure(friction=True, knee=True),
    Structure(friction=True, potential="nonlinear"),
    Structure(friction=True, two_cables=True),
    Structure(friction=True, two_cables=True, knee=True),
)

#: One knee width per cable, compared after :data:`CANDIDATES` by ``experiments/rig_model.py
#: --two-knees`` (docs/rig_model/two_knees/). Not among the candidates (a choice made in session 7,
#: not revised after seeing later results): "+2 knees" holds out better (cost 2.43 against 4.23 in
#: session 9) with the kept model's stiffness, but replays the runs 2.7x worse (0.515 against
#: 0.189 deg) and misses Table 1 at 10 deg (0.154 deg); see the README. Session 18 (theta read by
#: tip position, folds from eight starts): it holds out at 7.08 against the kept 4.93.
TWO_KNEE_CANDIDATES = (
    Structure(friction=True, knee=True, knee2=True),
    Structure(friction=True, two_cables=True, knee=True, knee2=True),
)

#: The released cable slack in the closed-loop runs (``Structure.antagonist_slack``), compared
#: after :data:`CANDIDATES` by ``experiments/rig_model.py --slack-antagonist``: the hypothesis
#: the kept model's unstable K_d = 5, 10 loops point to (session 10). Not among the default
#: candidates: added after seeing the kept model's closed loops. Since the calibration statics
#: follow the sweep (session 12) its folds cross-validate: held-out cost 6.78 / 7.21 against the
#: kept structure's 5.87 (start-independent folds; see the README's rig section). Session 18 (by
#: tip position): 9.29 / 8.39 against 4.93.
SLACK_ANTAGONIST_CANDIDATES = (
    Structure(friction=True, antagonist_slack=True),
    Structure(friction=True, knee=True, antagonist_slack=True),
)


#: Closed-loop cables whose taut branch stiffens with stretch (``Structure.progressive``),
#: compared after :data:`CANDIDATES` by ``experiments/rig_model.py --progressive``: the hypothesis
#: that the closed-loop K_T's rise with gamma (proportional to the cable stiffness, 2x the kept
#: model's at 8 deg, 4.5x at 10 deg) comes from a cable that stiffens as the pulling tension grows
#: with the bend. Not among the default candidates (added after seeing the kept model's slope);
#: on the bundled data the fit drives k_progressive to ~0 (session 11: see the README). Session 18
#: (by tip position): k_p 1.1e4 +- 5.7e4 N/m^2, held out at 3.81 against the kept 4.93 through two
#: folds; not made a default candidate (the README's tracker's-reading paragraph).
PROGRESSIVE_CANDIDATES = (
    Structure(friction=True, knee=True, progressive=True),
)

#: The set-point's drive offset on both commands (``Structure.drive_offset="both"``), compared
#: after :data:`CANDIDATES` by ``experiments/rig_model.py --common-offset``
#: (docs/rig_model/common_offset/): the mode in which the bundled runs' own zeros vary
#: (``fit_rig_controller``'s ``run_difference_offsets_mm``). Not among the default candidates
#: (added in session 22 after seeing the kept model's 10-deg caption): it ties the kept structure
#: by held-out cost and gains the 10-deg stiffness at the cost of the 10-deg statics (the README).
COMMON_OFFSET_CANDIDATES = (
    Structure(friction=True, drive_offset="both"),
    Structure(friction=True, knee=True, drive_offset="both"),
)

#: The kept structure with one load-cell offset for both cables (``setups="sensor+k"``): not
#: among the default candidates (``experiments/rig_model.py --one-sensor-offset``).
SENSOR_OFFSET_CANDIDATES = (Structure(friction=True, knee=True, setups="sensor+k"),)


#: The structure the full comparison keeps on the bundled data (admissible, :func:`select`:
#: ``experiments/rig_model.py``): pre-sliding friction, one cable stiffness, a fitted slack knee
#: (read by tip position since session 18: held-out cost 4.93, +2k 6.42; before, by tip angle:
#: 5.87 with start-independent folds, session 12; +2k 5.81, a tie within 5 %, so the
#: structure in use stays; with the folds from the full fit only, 4.23 against +2k's 6.56). Until the
#: controller's taut-cable law was read back without the damping term and with one slope within
#: the runs (session 9), "+2k" was kept (3.18); see the README's rig section. ``fit_rig`` and
#: ``identify --compare none`` use it.
DEFAULT_STRUCTURE = Structure(friction=True, knee=True)


def score_cell(s: dict | None, group: str, width: int = 0) -> str:
    """One experiment's score as text: rms tension (N), max |theta error| (deg) or mean relative error (%)."""
    if not s or group not in s or s[group] is None:
        return f"{'n/a':>{width}s}"
    v = s[group]
    if group == "calibration":
        return f"{v['rms_N']:{width}.3f} N"
    if group.startswith("regulation") or group in ("paper_statics", "transients"):
        return f"{v['max_abs_deg']:{width}.3f} deg"
    return f"{100 * v['mean_rel']:{width}.1f} %"


#: The structures ``identify`` compares by default: without friction, and the three lowest held-out
#: costs of the full comparison on the bundled data (``experiments/rig_model.py``).
STANDARD = (Structure(friction=False), Structure(friction=True, knee=True), Structure(friction=True, setups="offsets"),
            Structure(friction=True, two_cables=True))


def held_out_cost(cv: dict) -> float:
    """One number per structure for model selection: the geometric mean over experiments of the
    held-out error in units of its measurement scale (tension / 0.15 N, theta / 0.05 deg, relative
    stiffness / 0.12). Lower is better. (Geometric: an experiment that no other experiment informs,
    e.g. the closed-loop stiffness, fails by orders of magnitude when held out and must not decide
    alone, but a model that is poor everywhere must not win either.)"""
    vals = []
    for g, s in cv.items():
        if g == "calibration":
            vals.append(s["rms_N"] / SIGMA_U)
        elif g == "paper_statics":
            vals.append(s["max_abs_deg"] / math.degrees(SIGMA_PAPER_STATICS))
        elif g == "transients":
            vals.append(s["rms_deg"] / math.degrees(SIGMA_TRANSIENT))
        elif g.startswith("regulation"):
            vals.append(s["max_abs_deg"] / math.degrees(SIGMA_THETA))
        else:
            vals.append(s["mean_rel"] / SIGMA_LOG_K)
    vals = np.maximum(np.asarray(vals, float), 1e-3)
    return float(np.exp(np.mean(np.log(vals)))) if vals.size else math.nan


def tension_model_scores(runs, data: RigData, calibration) -> dict:
    """The tension-input plant (static fit of the runs' steady states, paper's signs, c1 fixed,
    the per-cable calibration) scored on the same experiments, driven by the paper's controller
    as written: its stiffness API has no estimator, so the experiments' position gain (which the
    rig's closed-loop K_T includes) is not in this baseline; linearised it would add about
    k_p / n to gamma. The calibration experiment has no counterpart (no lengths in this model).
    """
    from ._identify import fit_static, steady_states
    from ._stiffness import closed_loop_tip_stiffness, open_loop_stiffening

    ss = steady_states(runs, calibration)
    plant = fit_static(ss, constrained=True).robot(Robot.paper(6))
    out = {"calibration": None}
    from ._identify import predict_static_theta

    p = np.asarray([float(plant.alpha1), float(plant.alpha2), float(plant.g0), float(plant.g1_coef)])
    th = predict_static_theta(p, ss.u, plant.n)
    e = np.degrees(th - data.ss_theta) if len(data.ss_theta) == len(th) else np.full(len(data.ss_theta), np.nan)
    gi = data.ss_group_index()
    for j, g in enumerate(data.regulation_groups()):
        m = gi == j
        out[g] = {"max_abs_deg": float(np.nanmax(np.abs(e[m]))), "errors_deg": [float(x) for x in e[m]]}
    if len(data.ol_mu):
        try:
            K = np.asarray(open_loop_stiffening(plant, jnp.asarray(data.ol_mu)).K_T)
        except Exception:  # noqa: BLE001 - the tension-input model's solve fails: a miss
            K = np.full(len(data.ol_mu), np.nan)
        bad = ~np.isfinite(K) | (K <= 0)
        out["openloop"] = {"mean_rel": float(np.mean(np.where(bad, 1.0, np.abs(K / data.ol_K - 1)))),
                           "failed_points": int(bad.sum())}
    for thr, gammas, Kmeas, name in data.cl_sets:
        Ks = []
        for g in gammas:
            try:
                Ks.append(float(closed_loop_tip_stiffness(plant, paper_controller(thr, float(g), 1.0, n=plant.n)).K_T))
            except Exception:  # noqa: BLE001 - a failed equilibrium counts as a miss
                Ks.append(math.nan)
        Ks = np.asarray(Ks)
        bad = ~np.isfinite(Ks) | (Ks <= 0)
        rel = np.where(bad, 1.0, np.abs(Ks / Kmeas - 1))
        out[name] = {"mean_rel": float(np.mean(rel)), "failed_points": int(bad.sum())}
    return out


#: The paper's own affine fits K_T = kappa1 gamma + kappa2 [N/mm] of its closed-loop stiffness, by
#: set-point [deg] (Sec. 6; 8 deg: the bundled series, 10 deg: the caption's second fit).
PAPER_AFFINE_FITS = {8.0: (0.0288, 0.2332), 10.0: (0.0805, 0.4305)}


def anchor_scores(data: RigData) -> dict:
    """Anchors for each closed-loop stiffness series, all in-sample: the paper's affine fit at its
    set-point (:data:`PAPER_AFFINE_FITS`; ``None`` at a set-point the paper gives none for), the
    series' own least-squares affine fit in gamma, and a constant (the series' mean).

    Per series: ``theta_ref_deg``, ``paper_affine`` ``(kappa1, kappa2)`` [N/mm] or ``None``,
    ``paper_affine_mean_rel`` (``None`` without one), ``own_affine``, ``own_affine_mean_rel``,
    ``constant_mean_rel``.
    """
    out = {}
    for thr, gammas, K, name in data.cl_sets:
        th = round(math.degrees(float(thr)), 6)
        g, k = np.asarray(gammas, float), np.asarray(K, float)
        paper = PAPER_AFFINE_FITS.get(th)
        own = np.polyfit(g, k * 1e-3, 1) if g.size >= 2 and np.ptp(g) > 0 else np.array([0.0, np.mean(k) * 1e-3])
        rel = lambda pred: float(np.mean(np.abs(pred / k - 1)))  # noqa: E731
        out[name] = {"theta_ref_deg": th, "paper_affine": paper,
                     "paper_affine_mean_rel": None if paper is None else rel((paper[0] * g + paper[1]) * 1e3),
                     "own_affine": (float(own[0]), float(own[1])), "own_affine_mean_rel": rel((own[0] * g + own[1]) * 1e3),
                     "constant_mean_rel": rel(np.full_like(k, np.mean(k)))}
    return out


#: In-sample mean relative error of the closed-loop K_T that a kept structure must reach: the
#: issue's bar (<= 20 %; the measured curve's own scatter about its affine fit is 10-17 %).
ADMISSIBLE_STIFFNESS_REL = 0.20


def admissible(row: dict, bar: float = ADMISSIBLE_STIFFNESS_REL) -> bool:
    """Whether a structure reproduces, in sample, what it is for: every closed-loop K_T curve
    within ``bar`` mean relative error (a model that cannot fit its tuning target is under-fitted,
    whatever its held-out score)."""
    cl = [v for k, v in (row.get("fit") or {}).items() if k.startswith("closedloop")]
    return all(v["mean_rel"] <= bar for v in cl)


#: :func:`select`'s default tolerance: structures within this (relative) of the lowest held-out cost are equals.
SELECT_TOLERANCE = 0.05


def select(rows: list[dict], tolerance: float = SELECT_TOLERANCE, prefer: str | None = None) -> dict:
    """The row to keep: among the admissible structures (:func:`admissible`; all, if none is), the
    fewest parameters among those within ``tolerance`` of the lowest held-out cost; among those,
    the structure labelled ``prefer`` (default: :data:`DEFAULT_STRUCTURE`, the one in use) if it is
    there, else the lowest held-out cost. A change of model needs the held-out cost to say so by
    more than ``tolerance`` (on the bundled data the kept structure's own folds spread by ~16 %
    over their near-optimal starts: :func:`cross_validate`, ``starts="all"``)."""
    prefer = DEFAULT_STRUCTURE.label if prefer is None else prefer
    finite = [r for r in rows if r.get("cv") is not None and np.isfinite(r["held_out_cost"])]
    if not finite:
        return rows[0]
    finite = [r for r in finite if admissible(r)] or finite
    best = min(r["held_out_cost"] for r in finite)
    near = [r for r in finite if r["held_out_cost"] <= best * (1 + tolerance)]
    fewest = min(r["n_params"] for r in near)
    near = [r for r in near if r["n_params"] == fewest]
    for r in near:
        if r["label"] == prefer:
            return r
    return min(near, key=lambda r: r["held_out_cost"])


def compare_structures(data: RigData, structures=CANDIDATES, base: Robot | None = None, progress=None,
                       cv_starts: str = "full") -> list[dict]:
    """Fit and cross-validate (leave one experiment out) each structure; rows sorted as given.

    Each row: ``label``, ``structure`` (dict), ``fit`` (in-sample scores), ``cv`` (held-out
    scores), ``held_out_cost`` (:func:`held_out_cost`), ``n_params``, ``fit`` object under ``_fit``.
    ``cv_starts``: the folds' starts (:func:`cross_validate`); with ``"all"`` or ``"pooled"`` a row
    also holds ``held_out_cost_from_full``, ``held_out_cost_range`` (:func:`held_out_cost_range`) and
    ``cv_rounds`` and ``cv_converged`` (the pooled rounds run, and whether they ended with no cost
    falling rather than at the cap). With ``"pooled"`` the row's full fit (``_fit``, ``fit``, its
    cost) is the improved one, while ``held_out_cost_from_full`` scores the folds started from the
    fit before the rounds. ``progress(msg)`` is called per structure and per pooled round.
    """
    rows = []
    best = None
    for st in structures:
        z0 = initial_vector(st)
        if best is not None:  # warm start from the best fit so far, by parameter name
            prev = dict(zip(best["_fit"].structure.names(), best["_fit"].z))
            z0 = np.array([prev.get(k, v) for k, v in zip(st.names(), z0)])
            if "Lambda_cal1" in st.names() and "Lambda_cal1" not in prev:
                z0[st.names().index("Lambda_cal1")] = prev["Lambda1"]
                z0[st.names().index("Lambda_cal2")] = prev["Lambda2"]
        f = fit_rig(data, st, base)  # from the structure's own starts (fit_rig's seven)
        if best is not None:  # and from the best fit so far: keep the better optimum
            f2 = fit_rig(data, st, base, z0=z0)
            f = f2 if np.isfinite(f2.cost) and not f2.cost >= f.cost else f
        cv = cross_validate(data, st, base, full=f, starts=cv_starts, progress=progress)
        f = cv.full  # pooled: the full fit improved from a fold's optimum, where one started it lower
        rows.append({"label": st.label, "structure": dataclasses.asdict(st), "fit": f.scores, "cv": cv,
                     "held_out_cost": held_out_cost(cv), "n_params": len(st.names()), "_fit": f})
        extra = ""
        if cv_starts in ("all", "pooled"):
            rows[-1]["cv_rounds"] = cv.rounds
            rows[-1]["cv_converged"] = bool(cv.converged)
            rows[-1]["held_out_cost_from_full"] = held_out_cost_from_full(cv)
            rows[-1]["held_out_cost_range"] = list(held_out_cost_range(cv))
            lo, hi = rows[-1]["held_out_cost_range"]
            extra = f" (near-optimal folds {lo:.4g}-{hi:.4g}; folds from the full fit {rows[-1]['held_out_cost_from_full']:.4g})"
        if best is None or f.cost < best["_fit"].cost:
            best = rows[-1]
        if progress is not None:
            progress(f"  {st.label:34s} in-sample cost {f.cost:10.4g}  held-out cost {rows[-1]['held_out_cost']:.4g}" + extra)
    return rows


def _replay_residuals(rig: RigPlant, lag, damping, t, cmds, theta, mask, rest, tip_reading: str = "angle"):
    return _program("rig_replay_res", lambda a: _replay_residuals_traced(*a, tip_reading=tip_reading),
                    (rig, lag, damping, t, cmds, theta, mask, rest), static=tip_reading)


def _replay_residuals_traced(rig: RigPlant, lag, damping, t, cmds, theta, mask, rest, tip_reading: str = "angle"):
    # The masked theta residuals of every padded run (vmapped) for one (lag, D) pair; ``cmds`` as
    # applied (any lead applied), ``rest`` each run's first command as stamped.
    from ._rig import rig_replay

    r = eqx.tree_at(lambda x: (x.motor_lag, x.robot.damping), rig, (lag, damping * jnp.ones_like(rig.robot.damping)))
    pred = jax.vmap(lambda tt, cc, rr: rig_replay(r, tt, cc, tip_reading=tip_reading, rest_command=rr).theta)(t, cmds, rest)
    return (mask * (pred - theta)).ravel()


def _bounded_lm(res, jac, x0, lo, hi, max_evals: int, xtol: float = 1e-3, ftol: float = 1e-7, r0=None):
    # Levenberg-Marquardt on the host for a few parameters inside a box: a coordinate at a bound
    # whose descent direction leaves the box is frozen (active set), the step is clipped into the
    # box. ``res(x) -> r``, ``jac(x, r) -> J`` (taken only at the start and at accepted points);
    # ``r0``: the residuals at x0 if known. Returns (x, cost = r.r, residual evaluations, Jacobians).
    x = np.clip(np.asarray(x0, float), lo, hi)
    r = np.asarray(res(x) if r0 is None or not np.array_equal(x, x0) else r0)
    J = np.asarray(jac(x, r))
    c, lam, evals, jacs = float(r @ r), 1e-3, int(r0 is None or not np.array_equal(x, x0)), 1
    while evals < max_evals and np.isfinite(c) and np.all(np.isfinite(J)):
        g = J.T @ r
        free = ~(((x <= lo + 1e-12) & (g > 0)) | ((x >= hi - 1e-12) & (g < 0)))
        if not free.any():
            break
        A = J.T @ J
        d = np.maximum(np.diag(A), 1e-12 * max(float(np.max(np.diag(A))), 1e-300))
        Af = A[np.ix_(free, free)] + lam * np.diag(d[free])
        dx = np.zeros_like(x)
        dx[free] = np.clip(np.linalg.solve(Af, -g[free]), -1.0, 1.0)
        x_new = np.clip(x + dx, lo, hi)
        if np.max(np.abs(x_new - x)) < xtol * 1e-2:
            break
        r2 = np.asarray(res(x_new))
        c2 = float(r2 @ r2)
        evals += 1
        J2 = None
        if np.isfinite(c2) and c2 < c:
            J2 = np.asarray(jac(x_new, r2))
            jacs += 1
        if J2 is not None and np.all(np.isfinite(J2)):
            small = (c - c2) <= ftol * c or np.max(np.abs(x_new - x)) < xtol
            x, r, J, c, lam = x_new, r2, J2, c2, max(lam / 3.0, 1e-12)
            if small:
                break
        else:
            lam *= 4.0
            if lam > 1e10:
                break
    return x, c, evals, jacs


#: :func:`closed_loop_behaviour`: a simulated run settles like the robot when over 4..8 s its
#: theta's standard deviation is at most ``SETTLE_STD_DEG`` and its mean within ``SETTLE_ERR_DEG``
#: of the run's measured steady state (every bundled run settled: 4.92-4.96 deg at 5 deg, 14.76 deg
#: at 15 deg, Table 1's ranges within ~0.1 deg); gamma = 10 oscillates (the paper, Sec. 6) when the
#: standard deviation over its last 3 s exceeds ``SETTLE_STD_DEG``.
SETTLE_STD_DEG = 0.1
SETTLE_ERR_DEG = 0.5


def closed_loop_behaviour(rig: RigPlant, runs, command: LengthCommand, estimator, rate: float | None = None,
                          noise_std_deg: float = 0.02, duration: float = 11.0, window=(4.0, 8.0),
                          traces: bool = False, start: str = "run") -> dict:
    """What the rig does in closed loop, the controller as it ran, against what the robot did.

    Each run whose name carries its gains (:func:`gains_as_run`) is simulated with
    :func:`~tendon_jax.rig_closed_loop` (the paper's controller with the run's gains, ``command``
    and ``estimator`` as read back from the runs, tracker noise ``noise_std_deg``, from rest), and
    so is the paper's gamma = 10 at 5 deg (K_d = 1), which oscillated on the robot (Sec. 6:
    gamma <= 5 settles). ``start``: where the drives stand at rest before the loop: ``"run"``
    (default) each run's first recorded command, where its log began (the bundled runs': 252/252
    mm, the robot straight; the gamma = 10 loop: the runs' median), or ``"law"`` the law's
    zero-tension command (:func:`~tendon_jax.rig_closed_loop`'s default for a rig without a
    :attr:`~tendon_jax.RigPlant.home`; before session 23, a rest
    at ~0.6 deg on the bundled runs' kept rig where the robot started at 0). One compiled program for all of them (the controllers batched).
    ``rate`` [Hz]: the loop's rate (default: the runs' median sample rate, ~19.3 Hz for the
    bundled ones; 18 Hz, the paper's, when no run has two samples). ``rig`` should carry the
    dynamics (:func:`fit_rig_dynamics`): the loop's stability depends on the drives' lag and the
    links' damping.

    Returns ``runs`` (per run: name, gains, measured and simulated steady state [deg], simulated
    std [deg], ``settled``, a diverged simulation does not settle; the step response's overshoot
    and 2 % settling time, :func:`~tendon_jax._rig_tune.rig_step_metrics` over 0 .. ``window[1]``,
    simulated (``overshoot_pct``, ``settling_time_s``) and measured (``measured_...``)), ``settled`` / ``of`` (how many
    settle like the robot, :data:`SETTLE_STD_DEG`, :data:`SETTLE_ERR_DEG`),
    ``gamma10_std_last_3s_deg`` (inf where the gamma = 10 loop diverged), ``gamma10_oscillates``
    (a diverged loop counts: the paper calls gamma = 10 "unstable performance"), ``reproduced`` /
    ``of_total`` (the runs that settle plus the gamma = 10 oscillation, out of all of them) and
    ``rate_hz``. ``traces=True`` adds ``traces``: ``t_s`` (the loop's sample times [s], ``(T,)``)
    and ``theta_deg``, ``(cases, T)`` numpy, one row per simulated case in the order of ``cases``,
    a list of ``(theta_star_deg, gamma, K_d)`` (the runs', then the gamma = 10 loop), and
    ``lengths0`` ``(cases, 2)`` [m], each loop's rest command: the same trajectories a caller would
    get from :func:`~tendon_jax.rig_closed_loop` with these settings.
    """
    from ._rig_tune import rig_step_metrics

    if start not in ("run", "law"):
        raise ValueError(f"start: expected 'run' or 'law', got {start!r}")
    cases, measured, as_run = [], [], []
    for r in runs:
        gg = gains_as_run(r.name)
        if gg is None:
            continue
        as_run.append(r)
        ss, _, _ = r.steady_state(*window)
        cases.append((r.name, *gg, math.degrees(float(ss))))
        span = np.asarray(r.t) <= window[1]  # both step responses over 0 .. window[1]
        measured.append({k: float(v) for k, v in rig_step_metrics(np.asarray(r.t)[span], np.radians(
            np.asarray(r.theta_deg)[span])).items() if k in ("overshoot_pct", "settling_time")})
    rate = runs_rate(runs) if rate is None else rate
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate: expected a loop rate > 0 [Hz], got {rate!r}")
    ctrls = [paper_controller(math.radians(c[1]), c[2], c[3], n=rig.n) for c in cases]
    gamma10 = (5.0, 10.0, 1.0)  # (theta* [deg], gamma, K_d) of the paper's oscillating loop
    ctrls.append(paper_controller(math.radians(gamma10[0]), gamma10[1], gamma10[2], n=rig.n))
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ctrls)
    noise = math.radians(noise_std_deg)
    dt = rig.motor_lag.dtype
    if start == "run" and as_run:  # each run's own first command, the gamma = 10 loop at their median
        L0 = jnp.asarray(np.vstack([runs_start([r]) for r in as_run] + [runs_start(as_run)]), dt)
    else:  # the law's zero-tension command, every case
        L0 = jnp.broadcast_to(jnp.asarray(command.lengths(jnp.zeros(2, dt)), dt), (len(ctrls), 2))

    def sims(a):
        rg, cmd, est, cs, l0 = a
        return jax.vmap(lambda c, l: rig_closed_loop(rg, c, cmd, duration, rate, noise_std=noise, estimator=est,
                                                     lengths0=l).theta)(cs, l0)

    th = np.degrees(np.asarray(_program("rig_cl_behaviour", sims, (rig, command, estimator, batch, L0),
                                        static=f"{duration!r},{rate!r},{noise!r}")))
    t = np.arange(th.shape[1]) / rate
    win = (t >= window[0]) & (t <= window[1])
    out_runs = []
    span = t <= window[1]
    for (name, th_deg, g, kd, meas), x, mm in zip(cases, th[:-1], measured):
        finite = bool(np.all(np.isfinite(x)))
        ss = float(np.mean(x[win])) if finite else math.nan
        sd = float(np.std(x[win])) if finite else math.nan
        settled = finite and sd <= SETTLE_STD_DEG and abs(ss - meas) <= SETTLE_ERR_DEG
        sm = rig_step_metrics(t[span], np.radians(x[span]))
        out_runs.append({"run": name, "theta_ref_deg": th_deg, "gamma": g, "K_d": kd, "measured_ss_deg": meas,
                         "ss_deg": ss, "std_deg": sd, "settled": bool(settled),
                         "overshoot_pct": float(sm["overshoot_pct"]), "settling_time_s": float(sm["settling_time"]),
                         "measured_overshoot_pct": mm["overshoot_pct"], "measured_settling_time_s": mm["settling_time"]})
    last = th[-1][t >= t[-1] - 3.0]
    sd10 = float(np.std(last)) if np.all(np.isfinite(last)) else math.inf
    osc = bool(sd10 > SETTLE_STD_DEG)
    k = sum(r["settled"] for r in out_runs)
    out = {"runs": out_runs, "settled": int(k), "of": len(out_runs), "gamma10_std_last_3s_deg": sd10,
           "gamma10_oscillates": osc, "reproduced": int(k + osc), "of_total": len(out_runs) + 1, "rate_hz": rate}
    if traces:
        out["traces"] = {"t_s": t, "theta_deg": th, "cases": [(c[1], c[2], c[3]) for c in cases] + [gamma10],
                         "lengths0": np.asarray(L0)}
    return out


def step_metrics_summary(behaviour: dict) -> str:
    """The step metrics of :func:`closed_loop_behaviour` (or a params file's ``meta.closed_loop_as_run``,
    where a loop that never settles is ``None``) over the runs, model against robot, as text."""
    rows = behaviour["runs"]

    def span(key):
        v = [math.inf if r.get(key) is None else float(r[key]) for r in rows]
        return f"{min(v):.3g}-{max(v):.3g}" if len(set(v)) > 1 else f"{v[0]:.3g}"

    return (f"step overshoot {span('overshoot_pct')} % (the robot's {span('measured_overshoot_pct')} %), 2 % settling "
            f"{span('settling_time_s')} s (the robot's {span('measured_settling_time_s')} s)")


def replay_runs(rig: RigPlant, runs, tip_reading: str = "angle") -> list[np.ndarray]:
    """Each run's recorded commanded lengths replayed through ``rig`` (:func:`~tendon_jax.rig_replay`):
    the predicted theta [rad] per run, at the run's own samples, as the tracker reads it
    (``tip_reading``, :attr:`~tendon_jax.Estimator.tip_reading`).

    The runs padded to one length and vmapped: one compiled program for every run (a replay per
    run compiled one program per run length, ~1 s each)."""
    if not runs:
        return []
    t, cmds, _, _ = _replay_arrays(runs, rig.motor_lag.dtype)
    th = np.asarray(_program("rig_replay_all", lambda a: _replay_all_traced(*a, tip_reading=tip_reading), (rig, t, cmds),
                             static=tip_reading))
    return [th[i, : len(r.t)] for i, r in enumerate(runs)]


def _replay_all_traced(rig: RigPlant, t, cmds, tip_reading: str = "angle"):
    from ._rig import rig_replay

    return jax.vmap(lambda tt, cc: rig_replay(rig, tt, cc, tip_reading=tip_reading).theta)(t, cmds)


def _replay_arrays(runs, dt):
    # the runs padded to one length (last sample repeated), with a mask; lengths in model labels
    from ._identify import batch_runs

    # (the reversal in numpy: an eager jnp op is a compilation, see fit_rig)
    b = batch_runs(runs)
    t, theta, mask = (jnp.asarray(np.asarray(x), dt) for x in (b.ts, b.theta, b.mask))
    return t, jnp.asarray(np.asarray(b.lengths)[..., ::-1], dt), theta, mask


def fit_rig_dynamics(rig: RigPlant, runs, lag_bounds=(0.005, 0.5), damping_bounds=(0.003, 3.0), grid=(4, 8),
                     refine: int = 20, max_substeps: int = 32, tip_reading: str = "angle",
                     leads=None, progress=None) -> tuple[RigPlant, dict]:
    """The rig's dynamic parameters from the runs' trajectories: the drives' lag [s] and the links'
    viscous damping D [N m s/rad] (one value for every link) that best replay the recorded
    commanded lengths (:func:`~tendon_jax.rig_replay`; the static experiments see neither).

    A log-spaced ``grid`` (lag x D) of the summed squared theta error over all runs (the runs
    padded to one length and vmapped; the grid points spread over the CPU cores), then from the
    best grid point at most ``refine`` evaluations of a Levenberg-Marquardt in (log lag, log D)
    inside the bounds, its Jacobian by forward differences (two replays on the CPU cores, at the
    start and at each accepted step; lag and damping trade off along a curved valley, a slower drive or a more
    damped robot, which a Gauss-Newton step follows and a coordinate search does not). It
    replaced a Nelder-Mead of ~58 sequential replays; forward-mode Jacobians cost 5.3 replays
    (2.2 with the ROS2 steps' W frozen, but that derivative put the bundled runs' optimum 1 %
    off). Returns ``(rig with both set,
    report)``; report keys ``motor_lag_s``, ``damping``, ``replay_rmse_deg`` (over the runs
    used), ``at_bound`` (parameters that ended at a search bound: the data do not fix them there),
    ``replays`` (how many replays of all the runs it took at the substeps it ended with), ``excluded_runs`` (the names of the runs
    left out, the fit being over the others: those with non-finite samples and those whose replay
    diverged at every grid point at the last substeps tried; ``ValueError`` if that is every run), ``diverged_grid_points`` / ``grid_points`` (grid points
    where a kept run's replay diverged: excluded from the search, so the optimum may sit where the
    replay's fixed step is stable rather than where the data put it), ``substeps`` (the ROS2 steps
    per sample the fit used and the returned rig carries, :attr:`~tendon_jax.RigPlant.substeps`):
    where a replay diverged (a run left out, or grid points lost) the fit is run again with 4x
    the rig's substeps (at most ``max_substeps``; by default 8, then 32: a near-rigid fitted cable needs 32, at 8 its
    replays diverge or err by 0.1-0.5 deg, and at 32 its transients still move by up to ~0.4 deg
    at 64 while its steady states agree to 1e-5 deg; the bundled runs' kept rig: within 0.015 deg of 32
    at 8, so no refit), and ``substeps_tried``; ``non_finite_runs``: runs with a non-finite
    sample (a corrupt record), left out up front (also in ``excluded_runs``). ``tip_reading``: how
    the runs' tracker read theta (:attr:`~tendon_jax.Estimator.tip_reading`; the replays are
    compared as that reading).

    ``leads``: the candidate :attr:`~tendon_jax.RigPlant.command_lead` values [samples] (default:
    the rig's own alone). Each candidate gets the grid and the search on the commands applied that
    many samples early (the first candidate's optimum one more start: from it alone the search can
    stall on the lag's bound), and the lowest replay RMSE is kept (ties to the earlier candidate);
    each candidate costs about one more fit. ``grid_points``/``diverged_grid_points`` are the kept
    candidate's. (Session 25 tried a grid at the largest lead only, the others started
    from its optimum shifted by the lead: on the bundled runs the same optimum, but on synthetic
    runs the search from those starts stalled at the lag's bound, 0.0016 deg where the truth
    replays to 1e-8, ``tests/test_rig_identify.py``: every lead keeps its grid.) On the bundled runs
    ``leads=(0, 1, 2)`` keeps 2: 0.140 against 0.149 and 0.187 deg, and leaving one run out every
    fold chooses 2 (held-out replay RMSE 0.146 against 0.188 deg at 0,
    ``experiments/rig_dynamics_probes.py --parts D``).
    Report keys ``command_lead`` (the one kept) and ``lead_replay_rmse_deg`` (``{lead: RMSE}``).
    ``progress(msg)``, if given, is called after each candidate lead's search (and before a refit
    at finer substeps).
    """
    from ._rig import MAX_COMMAND_LEAD, is_lead

    leads = (rig.command_lead,) if leads is None else tuple(leads)
    if not leads or not all(is_lead(k) for k in leads):
        raise ValueError(f"leads: expected one or more integers in 0 .. {MAX_COMMAND_LEAD} [samples], got {leads!r}")
    leads = tuple(dict.fromkeys(int(k) for k in leads))
    shortest = min((len(np.asarray(r.t)) for r in runs), default=None)
    if shortest is not None and max(leads) >= shortest:
        raise ValueError(f"leads: {max(leads)} samples is not shorter than the shortest run ({shortest} samples)")
    # a run with non-finite samples (a corrupt record) is left out up front: no step size mends it
    finite = [_finite_run(r) for r in runs]
    if not all(finite):
        corrupt = [r.name for r, f in zip(runs, finite) if not f]
        if not any(finite):
            raise ValueError(f"fit_rig_dynamics: every run has non-finite samples ({', '.join(corrupt)})")
        out, rep = fit_rig_dynamics(rig, [r for r, f in zip(runs, finite) if f], lag_bounds, damping_bounds, grid,
                                    refine, max_substeps, tip_reading, leads, progress)
        return out, rep | {"excluded_runs": corrupt + rep["excluded_runs"], "non_finite_runs": corrupt}
    tried = []
    while True:
        tried.append(rig.substeps)
        finer = rig.substeps < max_substeps
        try:
            out, rep = _fit_rig_dynamics_at(rig, runs, lag_bounds, damping_bounds, grid, refine, tip_reading, leads,
                                            progress)
        except _EveryReplayDiverges:
            if not finer:
                raise
        else:
            if not (rep["excluded_runs"] or rep["diverged_grid_points"]) or not finer:
                return out, rep | {"substeps": rig.substeps, "substeps_tried": tried, "non_finite_runs": []}
        if progress is not None:
            progress(f"dynamics: replays diverged at {rig.substeps} ROS2 steps per sample; again at "
                     f"{min(4 * rig.substeps, max_substeps)}")
        rig = dataclasses.replace(rig, substeps=min(4 * rig.substeps, max_substeps))


def command_leads(read_back: int, lead="auto") -> tuple:
    """The candidate :attr:`~tendon_jax.RigPlant.command_lead` values for a loop read back at
    ``read_back`` periods of delay: all of 0 .. ``read_back`` (``lead="auto"``) or ``(lead,)``;
    ``ValueError`` for a lead that would make the loop's delay (read-back minus lead) negative."""
    from ._rig import is_lead

    if isinstance(lead, str) and lead == "auto":
        return tuple(range(read_back + 1))
    if is_lead(lead, read_back):
        return (int(lead),)
    raise ValueError(f"lead: expected 'auto' or an integer in 0 .. {read_back} (at most the read-back delay of "
                     f"{read_back} period(s): the loop's delay, read-back minus lead, is not negative), got {lead!r}")


def fit_rig_loop_dynamics(rig: RigPlant, runs, estimator, lead="auto", **kwargs):
    """The rig's dynamics and its loop's own delay from the runs: :func:`fit_rig_dynamics` with the
    recorded commands' time alignment (:attr:`~tendon_jax.RigPlant.command_lead`) chosen among
    0 .. ``estimator.delay`` (``lead="auto"``) or fixed (an integer), and ``estimator`` (the
    controller as read back from the recorded commands, :func:`fit_rig_controller`) with its delay
    the read-back delay minus the lead: a command stamped k periods late was read back k periods too
    slow; a loop delay of 0 is a command applied from its measurement's own sample on (computed
    and written within the period, as :class:`~tendon_jax.device.ControlLoop` does). On the bundled
    runs the lead is 2 (replay RMSE 0.140 deg; 0.149 at 1, 0.187 at 0; leaving one run out, every
    fold chooses 2, ``experiments/rig_dynamics_probes.py --parts D``): read back at 2 periods, the
    loop's delay is 0, and the drives' lag leaves its 5 ms bound for 34 ms. The returned rig's
    :attr:`~tendon_jax.RigPlant.home` is where the runs began (:func:`runs_start`), so that its
    simulated loops (``simulate``, ``tune``'s K_d) start as the runs did. Returns ``(rig,
    loop estimator, report)``, report = :func:`fit_rig_dynamics`'s plus ``read_back_delay``,
    ``loop_delay``, ``lead_candidates`` and ``home_m``. ``kwargs`` go to :func:`fit_rig_dynamics`
    (``tip_reading`` defaults to the estimator's)."""
    read_back = estimator.delay
    leads = command_leads(read_back, lead)
    kwargs.setdefault("tip_reading", estimator.tip_reading)
    out, rep = fit_rig_dynamics(rig, runs, leads=leads, **kwargs)
    out, loop = _looped(out, runs, estimator, rep["command_lead"])  # home: where a simulated loop starts
    home = out.home
    return out, loop, rep | {"read_back_delay": read_back, "loop_delay": loop.delay, "lead_candidates": list(leads),
                             "home_m": None if home is None else [float(x) for x in home]}


def prewarm_programs(data: RigData, runs, structure: Structure | None = None, base: Robot | None = None,
                     tip_reading: str | None = None, lead=None, stop=None) -> list[str]:
    """Compile the programs an identification runs after its static fit, so that a second thread
    can do it while the fit compiles its own: the scores' prediction (``rig_predict``), the
    dynamics' replay of every run (``rig_replay_res``) and, with ``lead``, the closed-loop check
    (``rig_cl_behaviour``), each called once at the fit's first start (a program is made by the
    shapes and static settings of its inputs, not by their values, so the fitted rig later finds
    it compiled; on the command line its cache keeps it for the next process too). Returns the
    names of the programs it compiled; one that fails is skipped (this is only a head start: the
    identification compiles whatever is missing itself). On 2 cores cold ``identify`` (bundled
    data, ``--compare none``) took 104-108 s against 115.6 s without it (CHANGELOG, session 28, a
    slower day of this machine: session 29 measured that code at 81 s):
    the fit's own first start is slower beside it. ``tip_reading``:
    the replays' (default: ``data.estimator``'s, as :func:`fit_rig_loop_dynamics` takes it; "angle"
    without one). ``lead``: with the runs' estimator (``data.estimator``) given, the closed-loop
    check's program too (``rig_cl_behaviour``, :func:`closed_loop_behaviour` of the runs as they
    ran), for the rig at that command lead (``"auto"``: the read-back delay, the lead the bundled
    runs choose; another lead, chosen by the dynamics, is another program). ``None``: not that one
    (nor when no run's name carries its gains: the check does not run then). ``stop``: a
    ``threading.Event``; once set, no further program is started (a failed identification does
    not wait for them).
    """
    base = Robot.paper() if base is None else base
    structure = DEFAULT_STRUCTURE if structure is None else structure
    if tip_reading is None:
        tip_reading = data.estimator.tip_reading if data.estimator is not None else "angle"
    z0 = _starts(structure)[0]
    rig = make_rig(z0, structure, base)
    done = []

    def stopped():
        return stop is not None and stop.is_set()

    try:
        scores(rig, data, sensor_setup(rig, z0, structure))
        done.append("rig_predict")
    except Exception:  # noqa: BLE001 -- a head start only
        pass
    finite = [r for r in runs if _finite_run(r)]
    if finite and not stopped():
        try:
            plain, t, cmds, theta, mask, rest = _replay_inputs(rig, finite)  # as _fit_rig_dynamics_at
            dt = plain.motor_lag.dtype
            # (numpy for the start values: an eager jnp op is one more compilation)
            _replay_residuals(plain, jnp.asarray(np.asarray(plain.motor_lag), dt),
                              jnp.asarray(np.mean(np.asarray(plain.robot.damping)), dt), t, cmds, theta, mask,
                              rest, tip_reading)
            done.append("rig_replay_res")
        except Exception:  # noqa: BLE001
            pass
    if (lead is not None and data.estimator is not None and data.command is not None and finite and not stopped()
            and any(gains_as_run(r.name) is not None for r in runs)):
        try:
            k = data.estimator.delay if lead == "auto" else int(lead)
            looped, est = _looped(rig, runs, data.estimator, k)  # as fit_rig_loop_dynamics returns them
            closed_loop_behaviour(looped, runs, data.command, est)
            done.append("rig_cl_behaviour")
        except Exception:  # noqa: BLE001
            pass
    return done


def _finite_run(run) -> bool:
    # no non-finite sample in the run's times, lengths or theta (a corrupt record)
    return all(np.all(np.isfinite(np.asarray(x))) for x in (run.t, run.lengths, run.theta))


def _replay_inputs(rig: RigPlant, runs):
    # What the dynamics' replays (_replay_residuals) take, for _fit_rig_dynamics_at and
    # prewarm_programs alike: the rig without its lead (the replays take the commands as given:
    # a lead is applied to the data, so one compiled program serves every candidate), the runs
    # padded (t, commands, theta, mask) and each run's first command as stamped (its rest).
    base = dataclasses.replace(rig, command_lead=0) if rig.command_lead else rig
    t, cmds, theta, mask = _replay_arrays(runs, base.motor_lag.dtype)
    return base, t, cmds, theta, mask, jnp.asarray(np.asarray(cmds)[:, 0])


def _looped(rig: RigPlant, runs, estimator, lead: int):
    # The rig and the loop's estimator as fit_rig_loop_dynamics returns them for a command lead:
    # the lead on the rig, the rest of the read-back delay in the estimator, the rig's home where
    # the runs' loops began (None without a finite one)
    home = runs_start(runs) if runs else None
    home = home if home is not None and np.all(np.isfinite(home)) else None
    return (dataclasses.replace(rig, command_lead=lead, home=home),
            dataclasses.replace(estimator, delay=estimator.delay - lead))


class _EveryReplayDiverges(ValueError):
    pass


def _fit_rig_dynamics_at(rig: RigPlant, runs, lag_bounds, damping_bounds, grid, refine,
                         tip_reading: str = "angle", leads=(0,), progress=None) -> tuple[RigPlant, dict]:
    # fit_rig_dynamics at the rig's own substeps
    from ._rig import lead_commands

    lag0, D0 = float(rig.motor_lag), float(np.mean(np.asarray(rig.robot.damping)))
    if not runs:
        return rig, {"motor_lag_s": lag0, "damping": D0, "replay_rmse_deg": math.nan, "at_bound": [], "replays": 0,
                     "excluded_runs": [], "diverged_grid_points": 0, "grid_points": 0,
                     "command_lead": leads[0], "lead_replay_rmse_deg": {}}
    base, t, cmds0, theta, mask, rest = _replay_inputs(rig, runs)
    dt = base.motor_lag.dtype
    m_np = np.asarray(mask)
    keep = np.ones(len(runs), bool)  # the runs the fit uses (see the grid below)

    def raw(x, cm):
        # the residuals at x = (log lag, log D) on the commands cm, (runs, samples): one compiled
        # program for every call (a batch of 32 pairs cost as much per pair as 32 calls, plus a
        # compilation of its own)
        return np.asarray(_replay_residuals(base, jnp.asarray(math.exp(x[0]), dt), jnp.asarray(math.exp(x[1]), dt),
                                            t, cm, theta, mask, rest, tip_reading)).reshape(m_np.shape)

    L = np.geomspace(*lag_bounds, grid[0])
    D = np.geomspace(*damping_bounds, grid[1])
    LL, DD = np.meshgrid(L, D, indexing="ij")
    xs = np.log(np.stack([LL.ravel(), DD.ravel()], axis=1))
    lead_cmds = {k: jnp.asarray(lead_commands(np.asarray(cmds0), k)) for k in leads}  # (numpy: see fit_rig)
    r_first = raw(xs[0], lead_cmds[leads[0]])  # compile once, before the threads share the program
    # the grid's replays on every core (one sequential scan each)
    raws = [r_first] + _map_on_cores(lambda x: raw(x, lead_cmds[leads[0]]), xs[1:])
    # A run whose replay diverges at every grid point (the rig's statics make its step unstable,
    # e.g. a near-rigid cable at that run's tensions) would make every cost non-finite: it is left
    # out and named in the report; a grid point where a kept run diverges costs inf.
    keep[:] = [any(np.all(np.isfinite(rr[j])) for rr in raws) for j in range(len(runs))]
    if not keep.any():
        raise _EveryReplayDiverges(
            f"fit_rig_dynamics: every run's replay diverges at every (lag, damping) of the grid at {rig.substeps} "
            "substeps per sample; the rig's statics make the replay's step unstable (check k_cable and knee)")
    scale = 1.0 / math.sqrt(float(m_np[keep].sum()))

    def kept(rr):  # the kept runs' residuals, scaled, flat
        return np.where(keep[:, None], rr, 0.0).ravel() * scale

    def cost(r):
        return float(r @ r) if np.all(np.isfinite(r)) else math.inf

    lo = np.log([lag_bounds[0], damping_bounds[0]])
    hi = np.log([lag_bounds[1], damping_bounds[1]])
    # forward differences in log space (the Jacobian's two columns, on both cores); a step well
    # above the rounding of the replays in float32 too (1e-5 would be ~80 ulps there)
    fd = max(1e-5, 4.0 * float(np.sqrt(np.finfo(np.dtype(dt)).eps)))
    def search(k, starts, rs=None):
        # the best start, then the bounded LM, on the commands at lead k: (x, mse, costs of the starts, replays)
        def res(x, cm=lead_cmds[k]):  # the kept runs' scaled residuals at x
            return kept(raw(x, cm))

        def jac(x, r):  # the two columns' replays on both cores
            cols = _map_on_cores(res, [x + [fd, 0.0], x + [0.0, fd]])
            return np.stack([(cols[0] - r) / fd, (cols[1] - r) / fd], axis=1)

        if rs is None:
            rs = _map_on_cores(res, starts)
        c = np.asarray([cost(r) for r in rs])
        i = int(np.argmin(c))
        # starts from the grid's own residuals; a trial's Jacobian only where the trial is accepted
        x, mse, evals, jacs = _bounded_lm(res, jac, starts[i], lo, hi, max_evals=max(int(refine), 1), r0=rs[i])
        if not mse <= c[i]:  # never worse than the best start
            x, mse = starts[i], float(c[i])
        return x, mse, c, int(c.size + evals + 2 * jacs)

    def said(k, x, mse, n):
        if progress is not None:
            progress(f"dynamics, command lead {k} ({leads.index(k) + 1} of {len(leads)}): lag {1e3 * math.exp(x[0]):.1f} ms, "
                     f"damping {math.exp(x[1]):.3g} N m s/rad, replay RMSE "
                     f"{math.degrees(math.sqrt(mse)) if math.isfinite(mse) else math.inf:.3f} deg ({n} replays of the "
                     f"{int(keep.sum())} runs)")

    x_first, mse, c, replays = search(leads[0], list(xs), [kept(rr) for rr in raws])
    said(leads[0], x_first, mse, replays)
    found = {leads[0]: (x_first, mse, int(np.sum(~np.isfinite(c))))}
    # each other lead its own grid (a lead moves the valley, and its optimum can trade lag against
    # damping elsewhere: from the first lead's optimum, or from it shifted by the lead, the search
    # can stall on a bound), and the first lead's optimum beside it
    for k in leads[1:]:
        x, mse, c, n = search(k, list(xs) + [x_first])
        said(k, x, mse, n)
        found[k] = (x, mse, int(np.sum(~np.isfinite(c[:len(xs)]))))
        replays += n
    by_lead = {k: found[k][1] for k in leads}
    lead = min(leads, key=lambda k: (by_lead[k], leads.index(k)))  # the lowest RMSE; ties: the earlier in ``leads``
    x, mse, diverged = found[lead]
    lag, Dv = float(math.exp(x[0])), float(math.exp(x[1]))
    at_bound = [name for name, v, (lo, hi) in (("motor_lag", lag, lag_bounds), ("damping", Dv, damping_bounds))
                if v < lo * 1.05 or v > hi / 1.05]
    # full_like keeps each field's dtype and weak type, so that every compiled program taking the
    # rig (scores, stiffness curves) serves it without tracing and compiling again
    out = eqx.tree_at(lambda x: (x.motor_lag, x.robot.damping), rig,
                      (jnp.full_like(rig.motor_lag, lag), jnp.full_like(rig.robot.damping, Dv)))
    if out.command_lead != lead:
        out = dataclasses.replace(out, command_lead=lead)
    return out, {"motor_lag_s": lag, "damping": Dv, "replay_rmse_deg": math.degrees(math.sqrt(mse)),
                 "command_lead": lead,
                 "lead_replay_rmse_deg": {str(k): math.degrees(math.sqrt(v)) if math.isfinite(v) else math.inf
                                          for k, v in by_lead.items()},
                 "at_bound": at_bound, "replays": replays,
                 "excluded_runs": [r.name for r, k in zip(runs, keep) if not k],
                 "diverged_grid_points": diverged, "grid_points": len(xs)}


def fit_rig_controller(runs, gains, n: int = 6, delays=(1, 2), filters=(0.0, 0.1, 0.2, 0.5, 1.0),
                       position_gain: bool = True, taut_line: str = "per_run", tip_reading: str = "angle"):
    """Identify the controller that ran from its own recorded commands: the tension -> length law,
    the command delay, the velocity filter, the damping term's effective scale and the
    proportional term the implementation added (:class:`~tendon_jax.Estimator`).

    For each (delay, filter) on the grid, the law's tensions are recomputed from the recorded
    theta (the paper's model and the run's gains, damping on the filtered finite-difference
    velocity) and the difference law's prediction of L1 - L2 is compared with the recording;
    the damping term's scale and the position gain (``position_gain=False``: held at 0) are the
    pooled least-squares factors, each run weighted by its own residual variance (iterated), and
    the (delay, filter) with the lowest geometric mean of the runs' rms residuals is
    kept. Then (L_taut0, k_taut), the taut cable's law, is fitted twice: on the law's tension with
    the damping term and without it; the lower rms residual decides
    :attr:`~tendon_jax.Estimator.taut_damping` (bundled runs: 0.24 mm without, 0.77 mm with).
    ``taut_line="per_run"`` (default) fits one slope within the runs, each run its own intercept,
    and takes the intercepts' mean as L_taut0: on the bundled runs the slope is 0.4391 N/mm, the
    paper's own calibration of that cable (0.4364 N/mm; the 15-deg run alone gives 0.4376), the
    eight 5-deg runs' intercepts lie within 0.5 mm and the 15-deg run's 1.6 mm below them (sd
    0.61 mm), while one line through every sample (``"pooled"``) gives a biased 0.4151 N/mm
    (that one run spans most of the tension range and sits lower). Returns
    ``(command, estimator, report)``; ``report`` has the rms residuals [mm] per candidate and
    the taut law (both residuals, the runs' intercepts) and ``run_difference_offsets_mm``, each
    run's mean residual of the length difference under the chosen estimator (the bundled 5-deg
    runs with K_d <= 5: sd 0.02 mm, at most 0.06, where their taut intercepts' sd is 0.19 mm: the runs'
    zeros move both cables together, :func:`~tendon_jax._rig.drive_offset`). ``tip_reading`` is carried into the
    estimator as given (:attr:`~tendon_jax.Estimator.tip_reading`: the recorded theta, the
    estimate itself, cannot tell the tracker's reading apart).
    """
    from ._rig import Estimator

    if taut_line not in ("pooled", "per_run"):
        raise ValueError(f"taut_line: expected 'pooled' or 'per_run', got {taut_line!r}")
    base = LengthCommand.paper()
    kd_ = float(base.k_diff)
    per_run = []
    for run, (thr, g, kd) in zip(runs, gains):
        t, th = np.asarray(run.t, float), np.asarray(run.theta, float)
        dl = (np.asarray(run.lengths)[:, 0] - np.asarray(run.lengths)[:, 1])  # data L1 - L2 [m]
        per_run.append((t, th, dl, np.asarray(run.lengths)[:, 1], thr, g, kd))

    def static_tau(th, thr, g):
        # tau1 of the paper's law with theta_dot = 0 at q = theta 1
        qs = n * th
        m = PAPER_CONTROLLER_MODEL
        grad = m["alpha1"] * np.sin(qs) + m["alpha2"] * th - (g * np.sin(qs - n * thr) + m["alpha2"] * (th - thr))
        return grad / (m["g0"] + m["g1_coef"] * np.sin(th)), m["g0"] + m["g1_coef"] * np.sin(th)

    def filt(v, t, tau):
        if tau <= 0:
            return v
        out = np.zeros_like(v)
        for i in range(1, len(v)):
            a = math.exp(-(t[i] - t[i - 1]) / tau)
            out[i] = a * out[i - 1] + (1 - a) * v[i]
        return out

    table, run_means = [], {}
    for delay in delays:
        for tau in filters:
            xs, rs, who = [], [], []
            for i, (t, th, dl, _, thr, g, kd) in enumerate(per_run):
                v = filt(np.r_[0.0, np.diff(th) / np.diff(t)], t, tau)
                N = len(th) - delay
                s, gg = static_tau(th[:N], thr, g)
                r = dl[delay:] - (s + float(base.b_diff)) / kd_
                x = np.stack([-kd * n * v[:N] / gg / kd_, -(th[:N] - thr) / gg / kd_], 1)
                keep = t[delay:] > 0.2
                xs.append(x[keep])
                rs.append(r[keep])
                who.append(np.full(int(keep.sum()), i))
            x, r, who = np.concatenate(xs), np.concatenate(rs), np.concatenate(who)
            cols = slice(None) if position_gain else slice(0, 1)
            # pooled least squares, each run weighted by its own residual variance (iterated):
            # one run the law fits badly (K_d = 10: 1.5 mm rms) must not set the gains for all
            w = np.ones_like(r)
            for _ in range(5):
                coef = np.zeros(2)
                sw = np.sqrt(w)
                coef[cols], *_ = np.linalg.lstsq(x[:, cols] * sw[:, None], r * sw, rcond=None)
                e = r - x @ coef
                run_ms = np.array([np.mean(e[who == i] ** 2) for i in range(len(per_run))])
                w = 1.0 / np.maximum(run_ms[who], 1e-16)
            rms = float(np.sqrt(np.mean(e ** 2)))
            geo = float(np.exp(np.mean(0.5 * np.log(np.maximum(run_ms, 1e-16)))))
            # each run's mean residual of the length difference: a per-run offset of L1 - L2
            run_means[(delay, tau)] = [float(np.mean(e[who == i])) for i in range(len(per_run))]
            table.append({"delay": delay, "velocity_filter_s": tau, "damping_scale": float(coef[0]),
                          "position_gain": float(coef[1]), "rms_mm": rms * 1e3, "geomean_run_rms_mm": geo * 1e3})
    best = min(table, key=lambda row: row["geomean_run_rms_mm"])
    est = Estimator(velocity_filter=best["velocity_filter_s"], damping_scale=best["damping_scale"], delay=best["delay"],
                    position_gain=best["position_gain"])
    # the taut cable's law with that estimator, its tension with and without the damping term:
    # the implementation decides whether the damping reaches the taut cable (Estimator.taut_damping)
    uu, ud, ll = [], [], []
    for t, th, dl, l2, thr, g, kd in per_run:
        v = filt(np.r_[0.0, np.diff(th) / np.diff(t)], t, est.velocity_filter.item())
        N = len(th) - est.delay
        s, gg = static_tau(th[:N], thr, g)
        u_static = s - float(est.position_gain) * (th[:N] - thr) / gg
        u_damped = u_static - float(est.damping_scale) * kd * n * v[:N] / gg
        keep = t[est.delay:] > 0.5
        uu.append(np.maximum(u_static, 0.0)[keep])
        ud.append(np.maximum(u_damped, 0.0)[keep])
        ll.append(l2[est.delay:][keep])
    l1 = np.concatenate(ll)
    taut = {}
    for damped, us in ((False, uu), (True, ud)):
        u1 = np.concatenate(us)
        if taut_line == "pooled":  # one least-squares line through every sample
            A = np.stack([np.ones_like(u1), -u1], 1)
            (l0, inv_k), *_ = np.linalg.lstsq(A, l1, rcond=None)
            pred = A @ np.array([l0, inv_k])
            offsets = []
        else:  # one slope within the runs, each run its own intercept; the law's is their mean
            du = np.concatenate([u - u.mean() for u in us])
            dl_ = np.concatenate([l - l.mean() for l in ll])
            inv_k = -float(du @ dl_ / (du @ du))
            offsets = [float(l.mean() + inv_k * u.mean()) for u, l in zip(us, ll)]
            l0 = float(np.mean(offsets))
            pred = np.concatenate([o - inv_k * u for o, u in zip(offsets, us)])  # the runs' own lines
        taut[damped] = (float(l0), float(inv_k), float(np.sqrt(np.mean((l1 - pred) ** 2))), offsets)
    taut_damping = bool(taut[True][2] < taut[False][2])
    l0, inv_k, taut_rms, offsets = taut[taut_damping]
    est = Estimator(velocity_filter=est.velocity_filter, damping_scale=est.damping_scale, delay=est.delay,
                    position_gain=est.position_gain, taut_damping=taut_damping, tip_reading=tip_reading)
    cmd = LengthCommand(k_taut=1.0 / inv_k, L_taut0=l0, k_diff=base.k_diff, b_diff=base.b_diff)
    nominal = next((r for r in table if r["delay"] == 1 and r["velocity_filter_s"] == 0.0), None)
    # the nominal candidate (delay 1, raw velocity: the paper's description of its loop), with its
    # own fitted damping scale and position gain
    report = {"candidates": table, "chosen": best, "nominal_estimator_rms_mm": None if nominal is None else nominal["geomean_run_rms_mm"],
              "taut_law": {"L_taut0_mm": l0 * 1e3, "k_taut_N_per_mm": 1e-3 / inv_k, "rms_mm": taut_rms * 1e3,
                           "damping_term": taut_damping, "rms_mm_with_damping": taut[True][2] * 1e3,
                           "rms_mm_without_damping": taut[False][2] * 1e3, "line": taut_line,
                           "run_intercepts_mm": [o * 1e3 for o in offsets],
                           "run_intercept_sd_mm": float(np.std(offsets, ddof=1) * 1e3) if len(offsets) > 1 else None},
              "run_difference_offsets_mm": [x * 1e3 for x in run_means[(best["delay"], best["velocity_filter_s"])]]}
    return cmd, est, report
