"""``tendon-jax identify`` and ``tendon-jax replay``: identification from run files, and open-loop replay.

Thin: parses, calls :mod:`tendon_jax._identify` and :mod:`tendon_jax.io`, prints.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from .cli import CliError, finite_float, positive_float, require_matplotlib, save_figure, setup_jax, write_csv

_CAL_FILES = ("calibration_u2_vs_L2.csv", "calibration_tau1_vs_dL.csv")
#: replay's actuator lag when the params file has none (static fit): quasi-static replay.
DEFAULT_LAG_S = 1e-3


def _find_calibration_dir(runs: list[str], given: str | None) -> Path:
    if given is not None:
        d = Path(given)
        if not all((d / f).is_file() for f in _CAL_FILES):
            raise CliError(f"--calibration-dir {given}: expected {' and '.join(_CAL_FILES)} there")
        return d
    for r in runs:
        for d in (Path(r).resolve().parent, Path(r).resolve().parent.parent):
            if all((d / f).is_file() for f in _CAL_FILES):
                return d
    raise CliError(
        "no calibration files next to the runs (or one folder up): pass --calibration-dir DIR "
        f"holding {' and '.join(_CAL_FILES)}"
    )


def _scale(text: str) -> tuple[str, float]:
    import argparse

    from ._identify import STATIC_NAMES

    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (NAME in {', '.join(STATIC_NAMES)}), got {text!r}")
    name, value = text.split("=", 1)
    name = name.strip()
    if name not in STATIC_NAMES:
        raise argparse.ArgumentTypeError(f"unknown parameter {name!r} (allowed: {', '.join(STATIC_NAMES)})")
    v = finite_float(value)
    if v == 0:
        raise argparse.ArgumentTypeError("the scale must be nonzero (the static cost is homogeneous)")
    return name, v


def _stiffness_arg(text: str) -> tuple[str, float]:
    import argparse

    if ":" not in text:
        raise argparse.ArgumentTypeError(f"expected FILE.csv:THETA_DEG, got {text!r} (the flag takes every value "
                                         "after it: give the run files before it, or end its list with --)")
    path, deg = text.rsplit(":", 1)
    try:
        d = finite_float(deg)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected FILE.csv:THETA_DEG with a number of degrees, got {text!r}") from None
    if not path:
        raise argparse.ArgumentTypeError(f"expected FILE.csv:THETA_DEG, got {text!r}")
    return path, d


def register(sub) -> None:
    """Add the ``identify`` and ``replay`` subcommands."""
    p = sub.add_parser(
        "identify",
        help="identify the robot's parameters from measured runs (static and/or trajectory)",
        description=(
            "Fit alpha1, alpha2, c1 = g0, c2 = g1_coef from the steady states (4 <= t <= 8 s) of "
            "regulation runs (paper Sec. 6.3; the scale is fixed by --scale, default c1 = 1.2143), "
            "and optionally the dynamics (inertia scale, damping, actuator lag and delay) from whole "
            "trajectories. Prints parameters with standard errors and per-run fit quality, and "
            "writes a params file."
        ),
    )
    p.add_argument("runs", nargs="+", metavar="RUN.csv", help="run files (time_s, theta_deg, L1_mm, L2_mm)")
    p.add_argument("--method", choices=("static", "trajectory", "both"), default="static")
    p.add_argument("--calibration-dir", metavar="DIR", default=None,
                   help="folder with the calibration CSVs (default: next to the runs, or one folder up); rig: "
                   "their rows in the order the sweep ran (the model's statics follow the sweep)")
    p.add_argument("--out", required=True, metavar="PARAMS.json", help="params file to write")
    p.add_argument("--n", type=int, default=6, help="number of links of the model (default 6)")
    p.add_argument("--scale", type=_scale, default=None, metavar="NAME=VALUE",
                   help="the parameter fixed to set the scale (default c1=1.2143, the paper's g0)")
    p.add_argument("--fix-alpha2", type=finite_float, default=None, metavar="VALUE",
                   help="also fix alpha2 (e.g. the paper's 0.001), which static data barely identify")
    p.add_argument("--model", choices=("constrained", "free"), default="constrained",
                   help="which static fit goes into the params file: with the paper's signs "
                   "(alpha1, alpha2 >= 0, c2 <= 0; default) or unconstrained; both are printed")
    p.add_argument("--window", type=finite_float, nargs=2, default=(4.0, 8.0), metavar=("T0", "T1"),
                   help="steady-state window [s] (default 4 8)")
    p.add_argument("--validate", nargs="*", default=(), metavar="RUN.csv",
                   help="held-out runs scored by the trajectory fit, not fitted")
    p.add_argument("--optimizer", choices=("lm", "adam"), default="lm",
                   help="trajectory optimiser: Levenberg-Marquardt (default) or Adam")
    p.add_argument("--steps", type=int, default=15, help="trajectory optimiser steps (default 15)")
    p.add_argument("--starts", type=int, default=1, help="trajectory fit starts (default 1)")
    p.add_argument("--t-max", type=positive_float, default=8.0, metavar="S",
                   help="fit each trajectory up to this time [s] (default 8)")
    p.add_argument("--stride", type=int, default=2, help="use every k-th sample in the trajectory fit (default 2)")
    p.add_argument("--solver", choices=("fast", "diffrax"), default="fast",
                   help="trajectory fit's replay: fast = 8 ROS2 steps per sample interval (fixed grid, exact "
                   "Jacobian; within 0.02 deg of the adaptive core on the bundled runs, a seventh of their "
                   "0.134 deg residual), diffrax = the adaptive Kvaerno5 core (rtol 1e-5; compiles for minutes)")
    p.add_argument("--plant", choices=("auto", "tension", "rig"), default="auto",
                   help="which plant to identify: the paper's tension-input model, or the rig (length-driven "
                   "elastic cables, identified from every experiment at once); auto = rig when stiffness "
                   "files are given, else tension")
    p.add_argument("--stiffness-closed-loop", action="extend", nargs="+", default=[], type=_stiffness_arg,
                   metavar="FILE.csv:THETA_DEG",
                   help="closed-loop K_T vs gamma at set-point THETA_DEG (columns gamma, stiffness_N_per_mm), "
                   "measured under the paper's controller; several files after one flag, or the flag repeated")
    p.add_argument("--stiffness-open-loop", metavar="FILE.csv", default=None,
                   help="open-loop K_T vs equal tensions mu at theta = 0 (columns mu_N, stiffness_mean_N_per_mm, "
                   "stiffness_minus_1sd_N_per_mm, stiffness_plus_1sd_N_per_mm)")
    p.add_argument("--closed-loop-check", choices=("on", "off"), default="on",
                   help="rig: simulate the kept model's closed loop as each run ran and compare it with the run "
                   "(settling, overshoot, settling time; printed and kept in the params file's "
                   "meta.closed_loop_as_run, which `tune --overshoot/--settling` on the rig quotes); ~5 s the first time")
    p.add_argument("--compare", choices=("standard", "all", "none"), default="standard",
                   help="rig: fit and cross-validate (leave one experiment out) the candidate structures and keep "
                   "the admissible one with the lowest held-out error: standard (4 structures, default), all (8), "
                   "or none (the default structure, no cross-validation)")
    p.add_argument("--cv-starts", choices=("full", "all", "pooled"), default=None,
                   help="rig, with --compare standard or all: each held-out fit starts from the full fit (full, default; fast, "
                   "optimistic where the cost has several basins), or also from the seven standard starts, keeping "
                   "the lowest training cost (all: the held-out experiment never picks the fold's basin; 8x the "
                   "cross-validation's work; experiments/rig_model.py's default), or all and then every fold from "
                   "every other fold's optimum until no training cost falls, at most 3 rounds (pooled: ~1.3x the "
                   "time of all on the bundled data). See tendon_jax.cross_validate")
    p.add_argument("--tip-reading", choices=("angle", "position"), default=None,
                   help="rig: how the tracker turned the tip pose into theta in the experiments (the closed-loop "
                   "stiffness's push bends the links unequally, and the two readings then differ): position (default: "
                   "the paper, Sec. 6, estimates q from the tip's coordinate; the lower held-out cost on the bundled "
                   "data, experiments/rig_model.py) or angle (the tip tangent's angle / n). Saved in the params file's "
                   "estimator; the hardware loop's [aurora] method should match it. Rig only")
    p.add_argument("--command-lead", type=_lead_arg, default=None, metavar="auto|K",
                   help="rig: how many samples before its time stamp each recorded command took effect (a log that "
                   "stamps commands late): auto (default) chooses it by the replays' RMSE among 0 .. the read-back "
                   "delay (the bundled runs: 2, which leave-one-run-out also chooses in every fold); K fixes it. "
                   "The params file's estimator delay is the read-back delay minus it (the loop's own delay; 0: a "
                   "command applied from its measurement's sample on)")
    p.add_argument("--paper-statics", choices=("on", "off"), default="on",
                   help="rig: also fit the paper's own identification experiment (15 equilibria, 1-15 deg) as 'the "
                   "law's commands at theta hold the rig at theta' (default on; it describes the paper's "
                   "OctRobot-I under the paper's controller model: turn it off for another robot)")
    p.add_argument("--transients", choices=("on", "off"), default="on",
                   help="rig: also fit every run's slow samples between its rise and its steady state (t 1-4 s, "
                   "|dtheta/dt| < 1 deg/s) as statics at the commanded lengths, each sample paired with the command in "
                   "effect when it was measured (at the --command-lead given; with auto at the read-back delay, and "
                   "again at the dynamics' lead with the kept structure refitted if that differs) (default on since "
                   "session 24: it holds the other experiments out better; see the README's rig section)")
    p.set_defaults(func=cmd_identify)

    r = sub.add_parser(
        "replay",
        help="replay a run's recorded cable lengths through the model, open loop",
        description=(
            "Feed the run's recorded cable lengths (through the calibration and the params file's "
            "actuator lag) to the model open loop from the run's start; write the predicted "
            "time_s, theta_deg at the run's time stamps; print RMSE and the steady-state error "
            "over 4 <= t <= 8 s against the measured theta."
        ),
    )
    r.add_argument("run", metavar="RUN.csv")
    r.add_argument("--params", required=True, metavar="PARAMS.json")
    r.add_argument("--out", required=True, metavar="PRED.csv")
    r.add_argument("--plot", metavar="FILE.png")
    r.add_argument("--calibration-dir", metavar="DIR", default=None,
                   help="refit the calibration from DIR instead of the params file's")
    r.add_argument("--lag", type=positive_float, default=None, metavar="S",
                   help="actuator lag [s] (default: the params file's, else 0.001 = quasi-static)")
    r.add_argument("--delay", type=finite_float, default=None, metavar="S",
                   help="input delay [s] (default: the params file's, else 0)")
    r.add_argument("--solver", choices=("fast", "diffrax"), default="fast",
                   help=f"tension-input plant: 'fast' (default) = {REPLAY_SUBSTEPS} ROS2 steps per sample interval on a fixed grid "
                        "(what the trajectory fit runs; within 0.007-0.020 deg of the adaptive core at rtol 1e-8 on the "
                        "nine bundled runs), 'diffrax' = the adaptive Kvaerno5 core (rtol 1e-6, 20 000-step budget). "
                        "A rig params file always replays on its own fixed grid (RigPlant.substeps ROS2 steps per sample)")
    r.set_defaults(func=cmd_replay)


def _fmt(v, se):
    if not math.isfinite(se):
        return f"{v:11.5g} +- (no dof)"
    return f"{v:11.5g} +- {se:.3g}"


def _print_static(fit, title):
    from ._identify import STATIC_NAMES

    print(f"{title}  (sigma = {fit.sigma:.3g} N m, dof = {fit.dof}, condition number = {fit.cond:.3g})")
    for i, k in enumerate(STATIC_NAMES):
        status = "fixed" if not fit.free[i] else ("at bound" if fit.at_bound[i] else
                                                   f"95% CI [{fit.ci[i, 0]:.5g}, {fit.ci[i, 1]:.5g}]")
        print(f"  {k:7s} {_fmt(fit.values[i], fit.se[i])}   {status}")
    est = [i for i in range(4) if fit.free[i] and not fit.at_bound[i]]
    for a in range(len(est)):
        for b in range(a + 1, len(est)):
            i, j = est[a], est[b]
            print(f"  corr({STATIC_NAMES[i]}, {STATIC_NAMES[j]}) = {fit.corr[i, j]:+.6f}")


def cmd_identify(args) -> int:
    """Run ``tendon-jax identify``."""
    setup_jax()
    import numpy as np

    from . import Robot
    from ._identify import (
        STATIC_NAMES, TRAJ_NAMES, fit_static, fit_trajectory_adam, fit_trajectory_lm, leave_one_out,
        predict_static_theta, steady_states,
    )
    from .io import save_params
    from .io._calibration import check_cable_mapping, fit_calibration
    from .io._runs import read_run

    if args.n < 1:
        raise CliError(f"--n: must be >= 1, got {args.n}")
    if args.steps < 1 or args.starts < 1 or args.stride < 1:
        raise CliError("--steps, --starts and --stride must be >= 1")
    if not args.window[0] < args.window[1]:
        raise CliError(f"--window: need T0 < T1, got {args.window[0]} {args.window[1]}")
    rig_data_given = bool(args.stiffness_closed_loop or args.stiffness_open_loop)
    if args.cv_starts is not None and (args.plant == "tension" or (args.plant == "auto" and not rig_data_given)):
        raise CliError("--cv-starts: chooses the rig plant's cross-validation starts (--plant rig, or stiffness files "
                       "given); this identification is of the tension-input plant")
    if args.tip_reading is not None and (args.plant == "tension" or (args.plant == "auto" and not rig_data_given)):
        raise CliError(f"--tip-reading {args.tip_reading}: how the rig's tracker read theta (--plant rig, or stiffness "
                       "files given); this identification is of the tension-input plant")
    if args.command_lead is not None and (args.plant == "tension" or (args.plant == "auto" and not rig_data_given)):
        raise CliError(f"--command-lead {args.command_lead}: the rig's recorded commands' time alignment (--plant rig, or "
                       "stiffness files given); this identification is of the tension-input plant")
    if args.cv_starts is not None and args.compare == "none":
        raise CliError(f"--cv-starts {args.cv_starts}: with --compare none nothing is cross-validated; use --compare "
                       "standard or all")
    args.cv_starts = args.cv_starts or "full"
    runs = [read_run(f) for f in args.runs]
    cal_dir = _find_calibration_dir(args.runs, args.calibration_dir)
    cal, cal_report = fit_calibration(cal_dir)
    plant = args.plant
    if plant == "auto":
        plant = "rig" if rig_data_given else "tension"
    if plant == "rig":
        return _identify_rig(args, runs, cal, cal_dir)
    print(f"calibration from {cal_dir}: u(L) = max({cal_report['refit']['u2_vs_L2']['intercept_N']:.4g} "
          f"{cal_report['refit']['u2_vs_L2']['slope_N_per_mm']:+.4g} L[mm], "
          f"{cal_report['lengthened_cable']['intercept_N']:.4g} {cal_report['lengthened_cable']['slope_N_per_mm']:+.4g} L[mm]) N "
          "per cable; model cable 1 = data cable 2")
    ss = steady_states(runs, cal, tuple(args.window))
    check_cable_mapping(ss.theta, ss.lengths)
    fix = dict([args.scale]) if args.scale is not None else {"c1": 1.2143}
    if args.fix_alpha2 is not None:
        fix["alpha2"] = args.fix_alpha2
    scale_name = next(iter(fix))
    fits = {}
    for name, cons in (("constrained", True), ("free", False)):
        fits[name] = fit_static(ss, n=args.n, fix=fix, constrained=cons)
    print(f"static identification from {len(runs)} runs, window {args.window[0]:g}..{args.window[1]:g} s, "
          f"scale fixed: {', '.join(f'{k} = {v:g}' for k, v in fix.items())}")
    _print_static(fits["constrained"], "constrained (paper's signs alpha1, alpha2 >= 0, c2 <= 0)")
    _print_static(fits["free"], "free (no sign constraints)")
    loo = {}
    if len(runs) >= 2:
        for name, cons in (("constrained", True), ("free", False)):
            loo[name] = leave_one_out(ss, n=args.n, fix=fix, constrained=cons)
    print(f"{'run':36s} {'theta_ss':>9s} {'fit_con':>8s} {'fit_free':>8s} {'loo_con':>8s} {'loo_free':>8s}  [deg]")
    preds = {k: np.degrees(predict_static_theta(f.values, ss.u, args.n)) for k, f in fits.items()}
    per_run = []
    for j, nm in enumerate(ss.names):
        row = {"run": nm, "theta_ss_deg": float(np.degrees(ss.theta[j])),
               "static_constrained_deg": float(preds["constrained"][j]), "static_free_deg": float(preds["free"][j])}
        lc = np.degrees(loo["constrained"]["theta_pred"][j]) if loo else float("nan")
        lf = np.degrees(loo["free"]["theta_pred"][j]) if loo else float("nan")
        row.update(loo_constrained_deg=float(lc), loo_free_deg=float(lf))
        per_run.append(row)
        print(f"{nm:36s} {row['theta_ss_deg']:9.4f} {row['static_constrained_deg']:8.4f} {row['static_free_deg']:8.4f} "
              f"{lc:8.4f} {lf:8.4f}")
    chosen = fits[args.model]
    robot = chosen.robot(Robot.paper(args.n))
    meta = {
        "units": {"alpha1": "N m", "alpha2": "N m/rad", "g0 (c1)": "m", "g1_coef (c2)": "m",
                  "lag_s": "s", "delay_s": "s", "theta": "rad inside, deg in run files",
                  "lengths": "m inside, mm in run files", "tensions": "N"},
        "data_files": [str(Path(f)) for f in args.runs],
        "method": args.method,
        "scale": f"{scale_name} fixed to {fix[scale_name]:g}: the identification cost is homogeneous",
        "steady_state_window_s": list(args.window),
        "calibration": cal.to_dict(),
        "calibration_dir": str(cal_dir),
        "static_model": args.model,
        "static": {k: f.to_dict() for k, f in fits.items()},
        "per_run": per_run,
        "actuator": {"lag_s": None, "delay_s": 0.0, "note": "not identified by the static method"},
    }
    if args.method in ("trajectory", "both"):
        init = {"alpha1": chosen.param("alpha1"), "c1": chosen.param("c1"),
                "alpha2": max(chosen.param("alpha2"), 1e-4), "c2": min(chosen.param("c2"), -1e-3)}
        if scale_name != "c1":
            print(f"note: the trajectory fit keeps c1 fixed at the static fit's value {init['c1']:.5g}")
        validation = [read_run(f) for f in args.validate]
        kw = dict(base=Robot.paper(args.n), init=init, n_starts=args.starts, validation=validation,
                  t_max=args.t_max, stride=args.stride, rtol=1e-5, atol=1e-7,
                  solver="fast" if args.solver == "fast" else None)
        if args.optimizer == "lm":
            tfit = fit_trajectory_lm(runs, cal, max_steps=args.steps, **kw)
        else:
            tfit = fit_trajectory_adam(runs, cal, steps=args.steps, **kw)
        print(f"trajectory identification ({tfit.method}, {len(runs)} runs to {args.t_max:g} s, stride {args.stride}): "
              f"RMSE {math.sqrt(tfit.loss):.4g} deg (sigma {tfit.sigma_deg:.3g} deg)"
              + (f", held-out RMSE {math.sqrt(tfit.validation_loss):.4g} deg" if validation else ""))
        for i, k in enumerate(TRAJ_NAMES):
            st = "estimated" if k in tfit.free else "fixed"
            ci = f"95% CI [{tfit.ci[i, 0]:.4g}, {tfit.ci[i, 1]:.4g}]" if k in tfit.free else ""
            print(f"  {k:13s} {_fmt(tfit.values[i], tfit.se[i])}   {st} {ci}")
        robot = tfit.robot(Robot.paper(args.n))
        meta["trajectory"] = tfit.to_dict()
        meta["actuator"] = {"lag_s": tfit.param("lag"), "delay_s": tfit.param("delay"),
                            "note": "first-order lag and delay on the commanded cable lengths"}
        if args.method == "trajectory":
            meta["static_model"] = "trajectory fit (static fits kept for reference)"
    meta["uncertainty"] = {
        "static": {k: {"se": float(fits[args.model].se[i]), "ci95": [float(x) for x in fits[args.model].ci[i]]}
                   for i, k in enumerate(STATIC_NAMES)},
    }
    if "trajectory" in meta:
        meta["uncertainty"]["trajectory"] = {k: v for k, v in meta["trajectory"]["parameters"].items()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from .io import robot_to_dict

    bad = [k for k, v in robot_to_dict(robot).items()
           if isinstance(v, (int, float, list)) and not np.all(np.isfinite(np.asarray(v, float)))]
    if bad:  # a failed solve must not become a params file
        raise CliError(f"the fit produced non-finite {', '.join(bad)} (a solve failed or hit its budget): "
                       "no params file written; try --method static, fewer --steps or a shorter --t-max")
    save_params(out, robot, meta)
    print(f"wrote {out}")
    return 0


def _lead_arg(s: str):
    """``--command-lead``: ``auto`` or an integer >= 0 [samples]."""
    import argparse

    if s == "auto":
        return s
    try:
        k = int(s)
    except ValueError:
        k = -1
    if k < 0:
        raise argparse.ArgumentTypeError(f"expected auto or an integer >= 0 [samples], got {s!r}")
    return k


def _identify_rig(args, runs, cal, cal_dir) -> int:
    """``identify --plant rig``: every experiment at once, model comparison, params file."""
    import dataclasses
    import time

    import numpy as np

    from ._rig_identify import (
        CANDIDATES, DEFAULT_STRUCTURE, PAPER_CONTROLLER_MODEL, SELECT_TOLERANCE, STANDARD, Structure, select, anchor_scores, command_leads, compare_structures,
        fit_rig, fit_rig_loop_dynamics, load_rig_data, prewarm_programs, tension_model_scores,
    )
    from .io import save_params

    t0 = time.perf_counter()
    for path, _ in args.stiffness_closed_loop:
        if not Path(path).is_file():
            raise CliError(f"--stiffness-closed-loop {path}: no such file")
    if args.stiffness_open_loop is not None and not Path(args.stiffness_open_loop).is_file():
        raise CliError(f"--stiffness-open-loop {args.stiffness_open_loop}: no such file")
    lead = "auto" if args.command_lead is None else args.command_lead
    transients = args.transients == "on"

    def load(command_lead):
        # with the transients each slow sample is paired with the command in effect when it was
        # measured: at the lead given, else first at the read-back delay (the causal bound, where
        # the bundled runs' lead lies), then again at the dynamics' lead if that differs (below)
        try:
            return load_rig_data(runs, calibration_dir=cal_dir, open_loop=args.stiffness_open_loop,
                                 closed_loop=args.stiffness_closed_loop, window=tuple(args.window), n=args.n,
                                 paper_statics=args.paper_statics == "on", transients=transients,
                                 tip_reading=args.tip_reading or "position", command_lead=command_lead)
        except ValueError as e:
            raise CliError(str(e)) from None

    data = load(None if lead == "auto" or not transients else int(lead))
    print(f"rig identification from {len(runs)} run(s), calibration {cal_dir}, "
          f"{len(data.cl_sets)} closed-loop and {1 if len(data.ol_mu) else 0} open-loop stiffness file(s)")
    est, rep = data.estimator, data.controller_report or {}
    print(f"controller as run (read back from the runs' recorded commands): the paper's model and gains, "
          f"taut cable L = {float(data.command.L_taut0) * 1e3:.3f} mm - u / {float(data.command.k_taut) * 1e-3:.4f} N/mm "
          f"(u {'with' if est.taut_damping else 'without'} the damping term"
          + (f": {rep['taut_law']['rms_mm']:.2g} mm rms" if rep else "") + "), "
          f"the paper's difference law; velocity filter {float(est.velocity_filter):.2g} s, damping applied as "
          f"{float(est.damping_scale):+.3g} K_d, a position gain of {float(est.position_gain):.3g} N m/rad, "
          f"{est.delay} period(s) of delay as read back from the stamps, theta from the tip {est.tip_reading} (--tip-reading)"
          + (f" (recorded L1 - L2 to {rep['chosen']['geomean_run_rms_mm']:.3g} mm rms, geometric mean over the runs; with one period of delay and the raw "
             f"velocity "
             f"{rep['nominal_estimator_rms_mm']:.3g} mm)" if rep else ""))
    read_back = data.estimator.delay  # periods between a recorded theta and the recorded command it made
    try:  # refused before any fit
        command_leads(read_back, lead)
    except ValueError as e:
        raise CliError(f"--command-lead {lead}: {str(e).removeprefix('lead: ')}") from None
    if transients:
        print(f"transients: each slow sample paired with the command in effect (lead {data.command_lead} sample(s), "
              + ("as given" if lead != "auto" else "the read-back delay; paired again if the dynamics choose another")
              + ")")
    # the tension-input baseline and the anchors do not depend on the fit: computed meanwhile, on the
    # other core (a thread; XLA releases the GIL while it compiles and runs)
    from concurrent.futures import ThreadPoolExecutor

    def progress(msg):  # the long parts as they end, on stderr (stdout keeps the report)
        print(f"identify: [{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    import threading

    side = ThreadPoolExecutor(1)
    # first, on that core, the programs that come after the static fit (while it compiles its own:
    # the scores' prediction is wanted right after it, the dynamics' replay next), then the
    # baseline and the anchors (wanted only for the report at the end)
    prewarm_stop = threading.Event()
    side.submit(prewarm_programs, data, runs, lead=lead if args.closed_loop_check == "on" else None, stop=prewarm_stop)
    baseline_f = side.submit(tension_model_scores, runs, data, cal)
    anchors_f = side.submit(anchor_scores, data)
    try:
        if args.compare in ("standard", "all"):
            print("model comparison (leave one experiment out; held-out cost = geometric mean of the held-out errors "
                  "in measurement sigmas):")
            rows = compare_structures(data, CANDIDATES if args.compare == "all" else STANDARD, progress=print,
                                      cv_starts=args.cv_starts)
        else:
            st = DEFAULT_STRUCTURE
            progress(f"static fit of {st.label} (Levenberg-Marquardt through the solves; the first start compiles "
                     "it unless cached)")
            f = fit_rig(data, st, progress=progress)
            rows = [{"label": st.label, "structure": dataclasses.asdict(st), "fit": f.scores, "cv": None,
                     "held_out_cost": float("nan"), "n_params": len(st.names()), "_fit": f}]
        best = select(rows)
        fit = best["_fit"]
        progress(f"dynamics of {best['label']}: drives' lag and link damping from the {len(runs)} runs' replays, "
                 f"command lead {'0 .. ' + str(read_back) if lead == 'auto' else lead}")
        rig, estimator, dyn = fit_rig_loop_dynamics(fit.rig, runs, data.estimator, lead, progress=progress)
        repaired = None
        if transients and dyn["command_lead"] != data.command_lead:
            # the transients were paired at another lead than the runs' dynamics choose: pair them at
            # theirs, refit the kept structure and its dynamics (the comparison above stays at the
            # first pairing)
            repaired = data.command_lead
            print(f"transients: the dynamics chose lead {dyn['command_lead']}, not {repaired}: paired again and "
                  f"{best['label']} refitted")
            data = load(dyn["command_lead"])
            fit = fit_rig(data, Structure(**best["structure"]), progress=progress)
            best = best | {"_fit": fit, "fit": fit.scores}
            rig, estimator, dyn = fit_rig_loop_dynamics(fit.rig, runs, data.estimator, lead, progress=progress)
            if dyn["command_lead"] != data.command_lead:  # no second round: said, and left to the user
                print(f"warning: refitted, the dynamics now choose lead {dyn['command_lead']} where the transients are "
                      f"paired at {data.command_lead}: give --command-lead to fix one")
        lag, lag_rmse = dyn["motor_lag_s"], dyn["replay_rmse_deg"]
        if not (baseline_f.done() and anchors_f.done()):
            progress("waiting for the tension-input baseline and the anchors (computed alongside)")
        baseline, anchors = baseline_f.result(), anchors_f.result()
    finally:  # a failed fit does not wait for them (nor for more than the prewarm's program in progress)
        prewarm_stop.set()
        side.shutdown(wait=False, cancel_futures=True)
    _print_comparison(rows, baseline, anchors, data.groups(), best["label"])
    print(f"kept: {best['label']}" + (f" (within {100 * SELECT_TOLERANCE:g} % of the lowest held-out cost, the fewest parameters; the structure in use on a tie)"
                                      if best["cv"] is not None else " (--compare none)")
          + f"; from the runs' trajectories: drives' lag {lag * 1e3:.1f} ms, link damping {dyn['damping']:.3g} N m s/rad "
          f"(replay RMSE {lag_rmse:.3f} deg" + (f"; at the search bound: {', '.join(dyn['at_bound'])}" if dyn["at_bound"] else "")
          + ")" + _lead_summary(dyn))
    if dyn["non_finite_runs"]:
        print(f"warning: {', '.join(dyn['non_finite_runs'])}: non-finite samples; left out of the dynamics fit")
    diverged = [r for r in dyn["excluded_runs"] if r not in dyn["non_finite_runs"]]
    if dyn["substeps_tried"][-1] != dyn["substeps_tried"][0]:
        print(f"the replays diverged at {dyn['substeps_tried'][0]} ROS2 steps per sample: the dynamics were fitted at "
              f"{dyn['substeps']}, which the params file keeps (replay and simulate on it take ~{dyn['substeps'] // dyn['substeps_tried'][0]}x longer)")
    if diverged:
        print(f"warning: the replay of {', '.join(diverged)} diverges at every drives' lag and damping tried "
              "(the fitted statics make the replay's step unstable there, e.g. a near-rigid cable: k_cable "
              f"{', '.join(f'{float(k) * 1e-3:.4g}' for k in np.atleast_1d(np.asarray(fit.rig.k_cable)))} N/mm): left out of the "
              "dynamics fit; `replay`/`simulate` of such runs may fail on this params file")
    if dyn["diverged_grid_points"]:
        print(f"warning: at {dyn['diverged_grid_points']} of {dyn['grid_points']} (drives' lag, damping) grid points a run's "
              "replay diverged (the replay's fixed step is unstable there for these statics); the dynamics fit kept to "
              "the others, so the lag and damping above may be where the step is stable rather than what the runs say")

    for name, v in fit.params().items():
        print(f"  {name:12s} {v['value']:12.5g} +- {v['se']:.3g}")
    behaviour = _closed_loop_check(rig, runs, data, estimator) if args.closed_loop_check == "on" else None
    meta = {
        "plant": "rig: length-driven elastic unilateral cables (tendon_jax.RigPlant)",
        "data_files": [str(Path(f)) for f in args.runs],
        "calibration_dir": str(cal_dir),
        "stiffness_closed_loop": [[str(p), d] for p, d in args.stiffness_closed_loop],
        "stiffness_open_loop": None if args.stiffness_open_loop is None else str(args.stiffness_open_loop),
        "structure": best["structure"],
        "parameters": fit.params(),
        "scores_in_sample": fit.scores,
        "scores_held_out": best["cv"],
        "domain": data.domain(),
        "cross_validation_starts": None if args.compare == "none" else args.cv_starts,
        "model_comparison": [{k: v for k, v in r.items() if k != "_fit"} for r in rows]
        + [{"label": "tension-input (static fit, paper's signs, c1 fixed; the paper's law, no position gain)", "fit": baseline},
           {"label": "anchors", "fit": anchors}],
        "motor_lag": {"value_s": lag, "replay_rmse_deg": lag_rmse},
        "command_lead": _json_finite({"samples": dyn["command_lead"], "candidates": dyn["lead_candidates"],
                                      "replay_rmse_deg": dyn["lead_replay_rmse_deg"], "read_back_delay": read_back,
                                      "loop_delay": estimator.delay,
                                      "transients_paired_at": data.command_lead if transients else None,
                                      "transients_paired_first_at": repaired}),
        "dynamics": _json_finite(dyn),
        "controller_of_the_experiments": "the paper's: alpha1 8.6114, alpha2 0.001, c1 1.2143, c2 -2.9015, ~18 Hz",
        "time_s": time.perf_counter() - t0,
        "calibration": cal.to_dict(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta["controller_identification"] = data.controller_report
    meta["closed_loop_as_run"] = _json_finite(behaviour)  # null: a loop that never settles (inf) or diverged
    save_params(out, rig.robot, meta, rig=rig, length_command=data.command, controller_model=PAPER_CONTROLLER_MODEL,
                estimator=estimator)
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")
    if data.estimator.tip_reading != "angle":
        print(f"the model reads theta by tip {data.estimator.tip_reading} (--tip-reading): on the hardware set "
              f"[aurora] method = \"{data.estimator.tip_reading}\" in run's --config (the tracker's default is the tip angle)")
    return 0


def _json_finite(x):
    """``x`` with every non-finite float replaced by ``None`` (strict JSON: null)."""
    if isinstance(x, dict):
        return {k: _json_finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _lead_summary(dyn) -> str:
    """``identify``'s words on the commands' time alignment (:attr:`~tendon_jax.RigPlant.command_lead`)."""
    k, by = dyn["command_lead"], dyn["lead_replay_rmse_deg"]
    others = ", ".join(f"{v:.3f} deg at {j}" for j, v in by.items() if int(j) != k)
    return (f"; each recorded command applied {k} sample(s) before its stamp" + (f" (replay RMSE {others})" if others else "")
            + f": the loop's delay {dyn['loop_delay']} period(s), {dyn['read_back_delay']} as read back (--command-lead)")


def _closed_loop_check(rig, runs, data, estimator):
    """The kept rig's closed loops simulated as the runs ran, against the runs (printed; for the
    params file's ``meta.closed_loop_as_run``): how far its dynamics can be trusted. ``None`` when
    no run's name carries its gains. ``estimator``: the loop's (:func:`~tendon_jax.fit_rig_loop_dynamics`;
    ``data.estimator`` is the read-back's)."""
    from ._rig_identify import SETTLE_ERR_DEG, SETTLE_STD_DEG, closed_loop_behaviour, gains_as_run, step_metrics_summary

    if not any(gains_as_run(r.name) is not None for r in runs):
        print("closed loop as run: not checked (no run's name carries its gains, <deg>deg_Kd<kd>_gamma<g>, so the "
              "controller that ran each one is unknown)")
        return None
    b = closed_loop_behaviour(rig, runs, data.command, estimator)
    bad = [r["run"] for r in b["runs"] if not r["settled"]]
    print(f"closed loop as run (the kept rig from rest, the controller as read back with {estimator.delay} period(s) of "
          f"delay, {b['rate_hz']:.3g} Hz): "
          f"{b['settled']} of {b['of']} runs settle like the robot (std <= {SETTLE_STD_DEG:g} deg over 4-8 s, "
          f"within {SETTLE_ERR_DEG:g} deg of the measured steady state)" + (f"; not: {', '.join(bad)}" if bad else "")
          + f"; {step_metrics_summary(b)}; the paper's gamma = 10 at "
          f"5 deg {'oscillates' if b['gamma10_oscillates'] else 'settles'} (the robot's oscillated)")
    return b


def eqx_replace_lag(rig, lag: float):
    """``rig`` with another drives' lag [s]."""
    import equinox as eqx
    import jax.numpy as jnp

    return eqx.tree_at(lambda r: r.motor_lag, rig, jnp.asarray(lag, dtype=rig.motor_lag.dtype))


def _cell(s: dict | None, group: str) -> str:
    from ._rig_identify import score_cell

    return score_cell(s, group, 7)


def _print_comparison(rows, baseline, anchors, groups, best_label):
    head = "  " + f"{'model':36s}" + "".join(f"{g[:14]:>22s}" for g in groups) + "   held-out cost"
    print(head)
    print("  " + " " * 36 + "".join(f"{'fit / held-out':>22s}" for _ in groups))
    for r in rows:
        mark = "*" if r["label"] == best_label else " "
        cells = "".join(f"{_cell(r['fit'], g)}/{_cell(r['cv'], g).strip():>11s}" for g in groups)
        print(f" {mark}{r['label']:36s}{cells}   " + ("not run" if r["cv"] is None else f"{r['held_out_cost']:.4g}"))
    cells = "".join(f"{_cell(baseline, g)}/{'':>11s}" for g in groups)
    print(f"  {'tension-input (law as written)':36s}{cells}")
    for name, a in anchors.items():
        pa = a["paper_affine"]
        paper = ("no paper fit at this set-point" if pa is None else
                 f"paper's affine fit {pa[0]:g} gamma + {pa[1]:g} {100 * a['paper_affine_mean_rel']:.1f} %")
        ow = a["own_affine"]
        print(f"  anchors on {name} (in-sample): {paper}, the series' own affine fit {ow[0]:.4g} gamma + {ow[1]:.4g} "
              f"{100 * a['own_affine_mean_rel']:.1f} %, constant {100 * a['constant_mean_rel']:.1f} %")
    print("  (calibration: rms tension error; regulation: max |theta| error over the runs' steady states; "
          "stiffness: mean relative error)")


def _replay_rig(args, run, spec) -> int:
    import jax.numpy as jnp
    import numpy as np

    from ._rig import rig_replay

    # model labels: cable 1 = data cable 2 (the one shortened for theta > 0)
    cmds = np.asarray(run.lengths)[:, ::-1]
    from ._cli_cache import cached_program

    rig = spec.rig if args.lag is None else eqx_replace_lag(spec.rig, args.lag)

    # theta as the rig's tracker reads it (the params file's estimator; a run records that estimate)
    reading = spec.tip_reading

    def replay(a):  # one program (its traced artefact cached: a repeated replay skips tracing)
        tr = rig_replay(*a, tip_reading=reading)
        return {"theta": tr.theta, "u": tr.u}

    tr = cached_program("rig_replay", replay, (rig, jnp.asarray(run.t), jnp.asarray(cmds)), static=reading)
    pred = np.degrees(np.asarray(tr["theta"]))
    if not np.all(np.isfinite(pred)):
        raise CliError("the rig replay failed on this run (non-finite prediction)")
    meas = run.theta_deg
    write_csv(args.out, ["time_s", "theta_deg", "u1_N", "u2_N"],
              zip(run.t.tolist(), pred.tolist(), np.asarray(tr["u"])[:, 0].tolist(), np.asarray(tr["u"])[:, 1].tolist()))
    rmse = float(np.sqrt(np.mean((pred - meas) ** 2)))
    m = run.window(4.0, 8.0)
    print(f"{run.name}: rig replay (commanded lengths -> drives' lag {float(rig.motor_lag) * 1e3:.1f} ms -> "
          f"elastic cables -> mechanics): RMSE {rmse:.4f} deg over {run.t.shape[0]} samples")
    if m.sum() >= 1:
        print(f"steady state (4..8 s): predicted {pred[m].mean():.4f} deg, measured {meas[m].mean():.4f} deg, "
              f"error {pred[m].mean() - meas[m].mean():+.4f} deg")
    from ._cli_analysis import _domain_notes

    k = np.argmax(np.abs(pred))  # the sample farthest from rest
    _domain_notes(spec, float(pred[k]), tensions=float(np.max(np.asarray(tr["u"]))), theta_label="the replay's largest theta")
    if args.plot:
        plt = require_matplotlib()
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(run.t, meas, "k.", ms=3, label="measured")
        ax.plot(run.t, pred, "C1-", label="rig replay (commanded lengths)")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("theta [deg]")
        ax.set_title(f"{run.name}: RMSE {rmse:.3f} deg")
        ax.legend()
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
        plt.close(fig)
    print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    return 0


#: ``replay --solver fast``: ROS2 steps per sample interval (the trajectory fit's default, see
#: :func:`tendon_jax._identify.simulate_replay_fast`)
REPLAY_SUBSTEPS = 8


def cmd_replay(args) -> int:
    """Run ``tendon-jax replay``."""
    setup_jax()
    import numpy as np

    from .io._calibration import CableCalibration, fit_calibration
    from .io._runs import read_run

    run = read_run(args.run)
    from .io import load_plant

    spec = load_plant(args.params)
    if spec.rig is not None:
        if args.solver != "fast":
            raise CliError("--solver diffrax: a rig params file replays on its own fixed grid only (the rig's substeps "
                           "ROS2 steps per sample); the adaptive core is for the tension-input plant (simulate --solver "
                           "diffrax runs the rig's closed loop on it)")
        return _replay_rig(args, run, spec)
    robot, meta = spec.robot, spec.meta  # the file read once
    if args.calibration_dir is not None:
        cal, _ = fit_calibration(_find_calibration_dir([args.run], args.calibration_dir))
    elif "calibration" in meta:
        cal = CableCalibration.from_dict(meta["calibration"])
    else:
        cal, _ = fit_calibration(_find_calibration_dir([args.run], None))
    act = meta.get("actuator", {}) if isinstance(meta.get("actuator", {}), dict) else {}
    lag = args.lag if args.lag is not None else (act.get("lag_s") or DEFAULT_LAG_S)
    delay = args.delay if args.delay is not None else float(act.get("delay_s") or 0.0)
    if delay < 0:
        raise CliError(f"--delay: must be >= 0, got {delay}")
    import jax.numpy as jnp

    from ._cli_cache import cached_program
    from ._identify import simulate_replay, simulate_replay_fast

    # the solve kept as a traced program in the CLI's cache (a warm replay skips tracing): by default
    # the fixed-grid ROS2 replay the trajectory fit runs, else replay_theta's adaptive core
    def solve(*a):
        return simulate_replay_fast(*a, substeps=REPLAY_SUBSTEPS) if args.solver == "fast" else simulate_replay(*a)

    theta = np.asarray(cached_program(f"replay_{args.solver}", lambda a: solve(*a), (
        robot, cal, jnp.asarray(float(lag)), jnp.asarray(float(delay)), jnp.asarray(run.t), jnp.asarray(run.lengths))))
    if not np.all(np.isfinite(theta)):
        raise CliError("the solver failed on this run (non-finite prediction)")
    pred = np.degrees(theta)
    meas = run.theta_deg
    write_csv(args.out, ["time_s", "theta_deg"], zip(run.t.tolist(), pred.tolist()))
    rmse = float(np.sqrt(np.mean((pred - meas) ** 2)))
    m = run.window(4.0, 8.0)
    if m.sum() >= 1:
        ss_err = float(np.mean(pred[m] - meas[m]))
        ss_txt = (f"steady state (4..8 s): predicted {pred[m].mean():.4f} deg, measured {meas[m].mean():.4f} deg, "
                  f"error {ss_err:+.4f} deg")
    else:
        ss_txt = "steady state (4..8 s): the run does not cover the window"
    how = f"{REPLAY_SUBSTEPS} ROS2 steps per sample" if args.solver == "fast" else "adaptive Kvaerno5"
    print(f"{run.name}: RMSE {rmse:.4f} deg over {run.t.shape[0]} samples (lag {float(lag):.3g} s, delay {float(delay):.3g} s; "
          f"{how})")
    print(ss_txt)
    if args.plot:
        plt = require_matplotlib()
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(run.t, meas, "k.", ms=3, label="measured")
        ax.plot(run.t, pred, "C0-", label="model replay (open loop)")
        ax.axvspan(4, 8, color="0.9", zorder=-1)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("theta [deg]")
        ax.set_title(f"{run.name}: RMSE {rmse:.3f} deg")
        ax.legend()
        fig.tight_layout()
        save_figure(fig, args.plot)
        plt.close(fig)
    print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    return 0
