"""The rig model against every measurement: stiffness vs gamma and vs mu, calibration, regulation.

Identifies the rig plant (length-driven elastic cables, :class:`tendon_jax.RigPlant`) from
all bundled experiments at once, compares model structures by leave-one-experiment-out
cross-validation (and the tension-input plant, the paper's affine fit and a constant as
anchors), then shows what the kept model predicts: the closed-loop K_T vs gamma at 8 deg
(measured) and at other set-points (predictions), the open-loop K_T vs mu, both calibration
branches, regulation replays (commanded lengths in) and closed-loop simulations (the
controller as it ran), gamma for 0.3 N/mm at 8 deg. Writes ``rig_model.{md,json,csv}`` and
figures into ``--out``.

    python experiments/rig_model.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one structure, no cross-validation (smoke run)")
    ap.add_argument("--out", default=str(HERE / "out" / "rig_model"), help="output folder")
    ap.add_argument("--two-knees", action="store_true",
                    help="also compare the two structures with one knee width per cable "
                    "(tendon_jax._rig_identify.TWO_KNEE_CANDIDATES; not among the default candidates)")
    ap.add_argument("--progressive", action="store_true",
                    help="also compare the structures whose closed-loop cables stiffen with stretch "
                         "(Structure(progressive=True); not among the default candidates)")
    ap.add_argument("--one-sensor-offset", action="store_true",
                    help="also compare the kept structure with one load-cell offset for both cables' taut lengths "
                    "(Structure(setups='sensor+k'); not among the default candidates)")
    ap.add_argument("--common-offset", action="store_true",
                    help="also compare the structures whose stiffness experiments are held at their set-point by a "
                    "drive offset of both commands (the mode of the runs' own zeros) instead of cable 1's alone "
                    "(tendon_jax._rig_identify.COMMON_OFFSET_CANDIDATES; not among the default candidates)")
    ap.add_argument("--slack-antagonist", action="store_true",
                    help="also compare the structures whose released cable is slack in the closed-loop runs "
                    "(tendon_jax._rig_identify.SLACK_ANTAGONIST_CANDIDATES; not among the default candidates; "
                    "see the README)")
    ap.add_argument("--transients", choices=("on", "off"), default="on",
                    help="also fit the runs' slow samples between rise and steady state as statics at the commanded "
                    "lengths, each paired with the command in effect at the read-back delay "
                    "(tendon_jax._rig_identify.transient_samples; default on since session 24)")
    ap.add_argument("--taut-line", choices=("pooled", "per_run"), default="per_run",
                    help="the controller's taut-cable law read back from the runs: one line through every sample "
                    "(pooled) or one slope within the runs and the mean of their intercepts (per_run)")
    ap.add_argument("--cv-starts", choices=("full", "all", "pooled"), default="all",
                    help="all (the default): each held-out fit starts from the full fit and the seven standard "
                    "starts and keeps the lowest training cost: the held-out experiment never picks the fold's basin; "
                    "the table gives each held-out cost's spread over the near-optimal starts. pooled: then also "
                    "from every other fold's optimum (and the full fit from theirs) until no training cost falls (at most 3 rounds) "
                    "(~1.3x the time of all; it finds deeper basins that predict the held-out experiments worse: "
                    "docs/rig_model/pooled/). full: from the full fit only (8x less cross-validation work, "
                    "optimistic where the cost has several basins). See tendon_jax.cross_validate")
    ap.add_argument("--tip-reading", choices=("angle", "position"), default="position",
                    help="how the rig's tracker turned the tip pose into theta (tendon_jax.Estimator.tip_reading): "
                    "the candidates are fitted with this one, and the default structure also with the other, both "
                    "cross-validated (the runs' theta is the estimate itself: only the held-out cost can tell them "
                    "apart). Default position: the paper (Sec. 6) estimates q from the tip's coordinate")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    import tendon_jax as tj
    from experiments._common import DATA, load_runs, transients_lead_warning
    from tendon_jax._rig_identify import (
        CANDIDATES, COMMON_OFFSET_CANDIDATES, DEFAULT_STRUCTURE, PROGRESSIVE_CANDIDATES, SENSOR_OFFSET_CANDIDATES, SLACK_ANTAGONIST_CANDIDATES, TWO_KNEE_CANDIDATES, Structure, anchor_scores, compare_structures, fit_rig_loop_dynamics, load_rig_data,
        closed_loop_behaviour, gains_as_run, paper_controller, predict, replay_runs, runs_rate, select, sensor_setup, tension_model_scores,
    )
    from tendon_jax._rig_tune import rig_stiffness_vs_gamma, tune_gamma_rig
    from tendon_jax.io import fit_calibration

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    runs = load_runs()

    def data_for(reading):
        # with the transients (the default since session 24) each slow sample is paired with the
        # command in effect, at the read-back delay (load_rig_data's default; the dynamics' lead is
        # checked against it below)
        d = load_rig_data(runs, calibration_dir=DATA, open_loop=DATA / "openloop_stiffness_vs_mu.csv",
                          closed_loop=[(DATA / "closedloop_stiffness_vs_gamma_8deg.csv", 8.0)],
                          transients=args.transients == "on", taut_line=args.taut_line, tip_reading=reading)
        if args.transients == "on":
            print(f"transients ({reading}): paired with the commands in effect at lead {d.command_lead}", flush=True)
        return d

    data = data_for(args.tip_reading)
    structures = (DEFAULT_STRUCTURE,) if args.quick else CANDIDATES + (TWO_KNEE_CANDIDATES if args.two_knees else ()) + (
        SLACK_ANTAGONIST_CANDIDATES if args.slack_antagonist else ()) + (PROGRESSIVE_CANDIDATES if args.progressive else ()) + (
        SENSOR_OFFSET_CANDIDATES if args.one_sensor_offset else ()) + (COMMON_OFFSET_CANDIDATES if args.common_offset else ())
    if args.quick:
        fit = tj.fit_rig(data, structures[0])
        rows = [{"label": structures[0].label, "fit": fit.scores, "cv": {}, "held_out_cost": math.nan, "_fit": fit}]
    else:
        rows = compare_structures(data, structures, progress=print, cv_starts=args.cv_starts)
        # the other tip reading, the default structure: a hypothesis about the controller that only
        # the held-out cost can test (the runs record the estimate, not the pose)
        other = {"angle": "position", "position": "angle"}[args.tip_reading]
        data_other = data_for(other)
        extra = compare_structures(data_other, (DEFAULT_STRUCTURE,), progress=print, cv_starts=args.cv_starts)
        for r in extra:
            # relabelled, so select()'s preference for the structure in use (on a tie within 5 %)
            # goes to the --tip-reading given: the other reading must win by more than that
            r["label"] += f", theta from the tip {other}"
            r["_data"] = data_other
        rows += extra
    for r in rows:
        r.setdefault("_data", data)
        r["tip_reading"] = r["_data"].estimator.tip_reading
    best = select(rows) if not args.quick else rows[0]
    data = best["_data"]
    if not args.quick:  # every structure against the paper's text (reported; not used to select)
        for r in rows:
            d_r = r["_data"]
            ev = external_validation(r["_fit"].rig, d_r.command, gam_meas=d_r.cl_sets[0][1], estimator=d_r.estimator)
            r["external"] = {"table1_10deg_max_abs_err_deg": ev["table1"]["10deg"]["max_abs_err_deg"],
                             "caption_10deg_mean_rel": ev["stiffness_caption"]["10deg"]["mean_rel"]}
    fit = best["_fit"]
    # the dynamics and the recorded commands' time alignment (which sets the loop's own delay)
    rig, loop_est, dyn = fit_rig_loop_dynamics(fit.rig, runs, data.estimator)
    warn = transients_lead_warning(data, dyn, "this comparison does")
    if warn:
        print(warn)
    # every structure's closed loops as the runs ran them, with its own dynamics from the runs'
    # trajectories (reported beside the comparison; not used to select)
    kept_traces = None
    for r in rows:
        rig_r, est_r = (rig, loop_est) if r is best else fit_rig_loop_dynamics(r["_fit"].rig, runs, r["_data"].estimator)[:2]
        b = closed_loop_behaviour(rig_r, runs, r["_data"].command, est_r, traces=r is best)
        if r is best:  # the kept structure's loops, reused for the regulation table and plots below
            kept_traces = b["traces"]
        r["closed_loop"] = {k: v for k, v in b.items() if k not in ("runs", "traces")}
        r["closed_loop"]["unsettled"] = [x["run"].replace("regulation_", "") for x in b["runs"] if not x["settled"]]
    lag, lag_rmse = dyn["motor_lag_s"], dyn["replay_rmse_deg"]
    rig_cal = sensor_setup(rig, fit.z, fit.structure)
    cal, _ = fit_calibration(DATA)
    baseline = tension_model_scores(runs, data, cal)
    anchors = anchor_scores(data)
    pred = {k: np.asarray(v) for k, v in predict(rig, data, rig_cal).items()}

    # --- closed-loop stiffness vs gamma: 8 deg (measured) and other set-points (predicted)
    gam = np.geomspace(0.05, 20.0, 9 if args.quick else 41)
    curves = {}
    for deg in ((8.0,) if args.quick else (5.0, 8.0, 10.0, 12.0, 15.0)):
        K, th = rig_stiffness_vs_gamma(rig, paper_controller(math.radians(deg)), data.command, gam, data.estimator)
        curves[deg] = (np.asarray(K) * 1e-3, np.degrees(np.asarray(th)))
    tension_plant = tj.fit_static(tj.steady_states(runs, cal), constrained=True).robot(tj.Robot.paper(6))
    kt_tension = []
    for g in data.cl_sets[0][1]:
        try:
            kt_tension.append(float(tj.closed_loop_tip_stiffness(tension_plant, paper_controller(math.radians(8), float(g))).K_T) * 1e-3)
        except Exception:  # noqa: BLE001
            kt_tension.append(math.nan)
    # --- tuning: gamma for 0.3 N/mm at 8 deg on the rig, against the measured series
    tuned = tune_gamma_rig(rig, paper_controller(math.radians(8)), data.command, 300.0, gamma_range=(1e-3, 1e2),
                           estimator=data.estimator)
    g_meas, k_meas = data.cl_sets[0][1], data.cl_sets[0][2] * 1e-3
    near = np.abs(g_meas - tuned.gamma) <= 1.0 if tuned.feasible else np.zeros_like(g_meas, bool)
    affine = np.polyfit(g_meas, k_meas, 1)
    resid_sd = float(np.std(k_meas - np.polyval(affine, g_meas), ddof=2))
    at_tuned = float(np.polyval(affine, tuned.gamma)) if tuned.feasible else math.nan
    # --- external validation: measurements the paper reports only in its text (never fitted)
    external = external_validation(rig, data.command, gam_meas=data.cl_sets[0][1], estimator=data.estimator)
    # --- closed-loop steady states at the runs' set-points and beyond (static, controller as run)
    # with their spread from the drives' zero: each run's taut-cable law has its own intercept
    # (fit_rig_controller), which the loop turns into theta with the sensitivity d theta_ss / d L_taut0
    # (implicit derivative through the Newton solve). Two spreads: within the runs of one set-point
    # (pooled, the eight 5-deg runs: one series of experiments) and over all the runs (the 15-deg
    # run's intercept sits 1.6 mm below: a shift between series, which one run cannot measure)
    ss_pred, ss_band = {}, {}
    taut = (data.controller_report or {}).get("taut_law") or {}
    sd_l0 = taut.get("run_intercept_sd_mm")
    icepts = taut.get("run_intercepts_mm") or []
    setpts = [g[0] for g in (gains_as_run(r.name) for r in runs) if g is not None]
    sd_within = None
    if len(icepts) == len(setpts) and icepts:
        dev = [x - np.mean([y for y, t in zip(icepts, setpts) if t == s_]) for x, s_ in zip(icepts, setpts)]
        dof = len(icepts) - len(set(setpts))
        sd_within = float(np.sqrt(np.sum(np.square(dev)) / dof)) if dof > 0 else None
    for deg in (5.0, 10.0, 15.0) if not args.quick else (5.0,):
        ctrl_d = paper_controller(math.radians(deg))

        def ss_of(l0, ctrl_d=ctrl_d):
            cmd = eqx.tree_at(lambda c: c.L_taut0, data.command, l0)
            return tj.closed_loop_theta(rig, ctrl_d, cmd, estimator=data.estimator)

        th, dth = jax.jvp(ss_of, (data.command.L_taut0,), (jnp.ones_like(data.command.L_taut0),))
        ss_pred[deg] = math.degrees(float(th))
        sens = math.degrees(float(dth)) * 1e-3  # deg per mm of the taut law's intercept
        ss_band[deg] = {"sensitivity_deg_per_mm": sens,
                        "sd_deg": abs(sens) * sd_l0 if sd_l0 is not None else math.nan,
                        "sd_within_deg": abs(sens) * sd_within if sd_within is not None else math.nan}
    table1_ss = _table1_steady_states()
    # --- regulation: replay (commanded lengths in) and closed loop (controller as run)
    gains = [gains_as_run(r.name) for r in runs]  # (theta*, gamma, K_d) as each run ran
    # the loop's rate as the runs ran it (their median sample interval: ~19.3 Hz; the paper says ~18)
    rate = runs_rate(runs)

    # from rest at the rig's home, where the runs' logs began (fit_rig_loop_dynamics sets it to their
    # first recorded command: 252/252 mm on the bundled runs, the robot straight), as
    # closed_loop_behaviour starts them
    def loop(dynamic):
        return jax.jit(lambda c: tj.rig_closed_loop(rig, c, data.command, 11.0, rate, noise_std=math.radians(0.02),
                                                    estimator=loop_est, dynamic=dynamic))

    sim = loop(True)
    # the same loop with the robot following its statics at every instant (RigPlant mechanics
    # dropped): which closed-loop dynamics the data support (reported beside; not used to fit)
    sim_qs = loop(False)
    rise = lambda tt, x, ss: float(tt[np.argmax(x >= 0.9 * ss)]) if np.any(x >= 0.9 * ss) else math.nan  # noqa: E731

    def closed(th_deg, g_, kd_):
        # the kept rig's closed loop as run: closed_loop_behaviour's trajectory where it simulated
        # these gains (the same settings), else simulated here
        for case, x in zip(kept_traces["cases"], kept_traces["theta_deg"]):
            if case == (th_deg, g_, kd_):
                return np.asarray(kept_traces["t_s"]), np.asarray(x)
        return as_deg(sim(paper_controller(math.radians(th_deg), g_, kd_)))

    def as_deg(cl):  # a RigTrajectory -> (t [s], theta [deg])
        return np.asarray(cl.t), np.degrees(np.asarray(cl.theta))

    def loop_stats(traj):
        # traj = (t [s], theta [deg]) -> (t, theta, steady state and spread over 4..8 s, rise to 90 %
        # of it); nan if it diverged
        t, deg = traj
        if not np.all(np.isfinite(deg)):
            return t, deg, math.nan, math.nan, math.nan
        win = (t >= 4) & (t <= 8)
        ss = float(np.mean(deg[win]))
        return t, deg, ss, float(np.std(deg[win])), rise(t, deg, ss)

    reg_rows = []
    traces = []
    reg_runs = runs if not args.quick else runs[:2]
    replays = replay_runs(rig, reg_runs, data.estimator.tip_reading)  # one program for every run
    for r, (th_, g_, kd_), rep_th in zip(reg_runs, gains, replays):
        rep_deg = np.degrees(rep_th)
        cl_t, cl_deg, cl_ss, cl_std, cl_rise = loop_stats(closed(th_, g_, kd_))
        w = (r.t >= 4) & (r.t <= 8)
        meas_ss = float(r.theta_deg[w].mean())
        reg_rows.append({
            "run": r.name, "theta_ref_deg": th_, "gamma": g_, "K_d": kd_, "measured_ss_deg": meas_ss,
            "replay_rmse_deg": float(np.sqrt(np.mean((rep_deg - r.theta_deg) ** 2))),
            "replay_ss_err_deg": float(rep_deg[w].mean() - meas_ss),
            "closed_loop_ss_deg": cl_ss, "closed_loop_std_deg": cl_std,
            "rise_measured_s": rise(r.t, r.theta_deg, meas_ss), "rise_closed_loop_s": cl_rise,
        })
        if not args.quick:
            _, _, qs_ss, qs_std, qs_rise = loop_stats(as_deg(sim_qs(paper_controller(math.radians(th_), g_, kd_))))
            reg_rows[-1].update({"quasi_static_ss_deg": qs_ss, "quasi_static_std_deg": qs_std,
                                 "rise_quasi_static_s": qs_rise})
        traces.append((r, rep_deg, cl_t, cl_deg))
    # gamma at 5 deg, K_d = 1: settles or oscillates?
    osc = {}
    for g_ in (1.0, 5.0, 10.0) if not args.quick else (10.0,):
        x = closed(5.0, g_, 1.0)[1][-int(round(3 * rate)):]
        osc[g_] = {"std_last_3s_deg": float(np.std(x)), "ptp_last_3s_deg": float(np.ptp(x))}
        if not args.quick:
            xq = np.degrees(np.asarray(sim_qs(paper_controller(math.radians(5), g_, 1.0)).theta))[-int(round(3 * rate)):]
            osc[g_]["quasi_static_std_last_3s_deg"] = float(np.std(xq))

    report = {
        "kept": best["label"], "cv_starts": None if args.quick else args.cv_starts, "parameters": fit.params(), "motor_lag_s": lag, "replay_rmse_deg": lag_rmse,
        "dynamics": dyn,
        "comparison": [{**{k: v for k, v in r.items() if k not in ("_fit", "_data")}, "cost": float(r["_fit"].cost),
                        "parameters": r["_fit"].params()} for r in rows],
        "tension_input": baseline, "anchors": anchors,
        "controller": data.controller_report, "estimator": {"velocity_filter_s": float(data.estimator.velocity_filter),
                                                          "damping_scale": float(data.estimator.damping_scale),
                                                          "delay": loop_est.delay,
                                                          "read_back_delay": data.estimator.delay,
                                                          "position_gain": float(data.estimator.position_gain),
                                                          "taut_damping": bool(data.estimator.taut_damping),
                                                          "tip_reading": data.estimator.tip_reading},
        "closedloop_8deg": {"gamma": g_meas.tolist(), "measured_N_per_mm": k_meas.tolist(),
                            "rig_N_per_mm": (pred["closedloop_8deg"] * 1e-3).tolist(), "tension_N_per_mm": kt_tension},
        "openloop": {"mu_N": data.ol_mu.tolist(), "measured_N_per_mm": (data.ol_K * 1e-3).tolist(),
                     "rig_N_per_mm": (pred["openloop"] * 1e-3).tolist()},
        "predicted_K_T_vs_gamma": {f"{d:g}deg": {"gamma": gam.tolist(), "K_T_N_per_mm": c[0].tolist(),
                                                 "theta_ss_deg": c[1].tolist()} for d, c in curves.items()},
        "tune_0p3_at_8deg": {"gamma": tuned.gamma, "K_T_N_per_mm": tuned.K_T_N_per_mm, "feasible": tuned.feasible,
                             "reachable_N_per_mm": [x * 1e-3 for x in tuned.reachable],
                             "measured_affine_at_gamma": at_tuned, "measured_scatter_sd": resid_sd,
                             "measured_near": [[float(a), float(b)] for a, b in zip(g_meas[near], k_meas[near])]},
        "external_validation": external, "closed_loop_steady_state_deg": ss_pred,
        "closed_loop_steady_state_band": {"taut_intercept_sd_mm": sd_l0, "taut_intercept_sd_within_mm": sd_within,
                                          **{f"{d:g}deg": v for d, v in ss_band.items()}},
        "table1_steady_states_deg": table1_ss, "regulation": reg_rows, "oscillation_5deg_Kd1": osc,
        "time_s": time.perf_counter() - t0,
    }
    (out / "rig_model.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    with open(out / "rig_model.csv", "w") as f:
        f.write("gamma,measured_N_per_mm,rig_N_per_mm,tension_input_N_per_mm\n")
        for g_, km, kr, kt in zip(g_meas, k_meas, pred["closedloop_8deg"] * 1e-3, kt_tension):
            f.write(f"{g_:.6g},{km:.6g},{kr:.6g},{kt:.6g}\n")
    _write_md(out / "rig_model.md", report, rows, data)
    _plots(out, report, curves, traces, data, pred, rig, rig_cal)
    print(f"kept {best['label']}; K_T at 8 deg: mean relative error "
          f"{100 * fit.scores['closedloop_8deg']['mean_rel']:.1f} % (tension-input "
          f"{100 * baseline['closedloop_8deg']['mean_rel']:.1f} %); wrote {out / 'rig_model.md'} "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


@functools.lru_cache(maxsize=None)
def _batched_static_theta():
    """``static_theta`` over rows of lengths and starts, jitted once for the process: every row and
    every structure's rig share one compiled program (a row at a time compiled a Newton scan per
    row, ~0.3 s each, 36 rows per structure)."""
    import equinox as eqx
    import jax

    from tendon_jax._rig import static_theta

    return eqx.filter_jit(lambda rig, L, th0: jax.vmap(lambda l, t: static_theta(rig, l, t))(L, th0))


def _table1_steady_states() -> dict:
    """Table 1's steady states per set-point (the paper's text, never fitted): ``{"5": (lowest,
    highest, mean)}`` of the 12 runs' RMS of theta [deg] (the RMS of theta itself: about its mean)."""
    import numpy as np

    from experiments._common import DATA

    tab = np.genfromtxt(DATA / "paper_text" / "table1_steady_states.csv", delimiter=",", names=True)
    out = {}
    for d in np.unique(tab["theta_ref_deg"]):
        x = tab["rms_deg"][tab["theta_ref_deg"] == d]
        out[f"{d:g}"] = (float(x.min()), float(x.max()), float(x.mean()))
    return out


def external_validation(rig, command, gam_meas, estimator=None) -> dict:
    """The rig model against what the paper reports only in its text (``data/paper_text/``): never fitted.

    - Table 1's steady states (theta* 5, 10, 15 deg x gamma x K_d): where the rig rests under the
      law's commands at the measured theta (the runs' commands at their steady states are those:
      checked on the bundled runs), minus the measured theta;
    - the captions' affine K_T(gamma) at 8 and 10 deg, at the 8-deg file's gammas: mean relative error.
    """
    import numpy as np

    from tendon_jax._rig import commanded_lengths
    from tendon_jax._rig_identify import paper_controller
    from tendon_jax._rig_tune import rig_stiffness_vs_gamma

    from experiments._common import DATA

    tab = np.genfromtxt(DATA / "paper_text" / "table1_steady_states.csv", delimiter=",", names=True)
    out = {"table1": {}, "stiffness_caption": {}}
    statics = _batched_static_theta()
    for deg in sorted(set(tab["theta_ref_deg"])):
        rows = tab[tab["theta_ref_deg"] == deg]
        th0 = np.radians(np.asarray(rows["rms_deg"], float))
        L = np.stack([np.asarray(commanded_lengths(paper_controller(math.radians(deg), r["gamma"], r["K_d"]), command,
                                                   th, estimator=estimator)) for r, th in zip(rows, th0)])
        err = list(np.degrees(np.asarray(statics(rig, L, th0))) - np.asarray(rows["rms_deg"], float))
        out["table1"][f"{deg:g}deg"] = {"mean_err_deg": float(np.mean(err)), "max_abs_err_deg": float(np.max(np.abs(err))),
                                       "errors_deg": [float(e) for e in err]}
    cap = np.genfromtxt(DATA / "paper_text" / "stiffness_10deg_caption.csv", delimiter=",", names=True)
    g = np.asarray(gam_meas, float)
    for r in np.atleast_1d(cap):
        deg = float(r["theta_ref_deg"])
        K, _ = rig_stiffness_vs_gamma(rig, paper_controller(math.radians(deg)), command, g, estimator)
        K = np.asarray(K) * 1e-3
        ref = r["kappa1_N_per_mm"] * g + r["kappa2_N_per_mm"]
        out["stiffness_caption"][f"{deg:g}deg"] = {
            "gamma": g.tolist(), "caption_N_per_mm": ref.tolist(), "rig_N_per_mm": K.tolist(),
            "mean_rel": float(np.mean(np.abs(K / ref - 1))), "rig_affine": np.polyfit(g, K, 1).tolist()}
    return out


def _pct(x):
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def _spread(r) -> str:
    """A row's held-out cost spread (``--cv-starts all`` or ``pooled``): near-optimal folds' range, folds from the full fit."""
    if "held_out_cost_range" not in r:
        return ""
    lo, hi = r["held_out_cost_range"]
    return f" ({lo:.3g}-{hi:.3g}; from the full fit {r['held_out_cost_from_full']:.3g})"


def _loop_cell(b):
    # "settle 5/9 (not: Kd10_gamma1, ...); gamma 10: settles (std 0.0014 deg)"
    if not b:
        return ""
    miss = f" (not: {', '.join(b['unsettled'])})" if b["unsettled"] else ""
    g10 = "oscillates" if b["gamma10_oscillates"] else "settles"
    return (f"{b['settled']}/{b['of']} settle{miss}; gamma 10 {g10} (std {b['gamma10_std_last_3s_deg']:.2g} deg): "
            f"{b['reproduced']}/{b['of_total']}")


def _write_md(path, rep, rows, data):
    groups = data.groups()

    from tendon_jax._rig_identify import score_cell as cell

    lines = ["# The rig model against every measurement", "",
             f"Kept: **{rep['kept']}** (among the admissible structures, in-sample closed-loop K_T within 20 %: the fewest parameters within 5 % of the lowest held-out cost). From the runs' trajectories: drives' lag {rep['motor_lag_s'] * 1e3:.1f} ms"
             f"{' (at its search bound)' if 'motor_lag' in rep['dynamics']['at_bound'] else ''}, link damping "
             f"{rep['dynamics']['damping']:.3g} N m s/rad (replay RMSE {rep['replay_rmse_deg']:.3f} deg), each recorded "
             f"command applied {rep['dynamics']['command_lead']} sample(s) before its time stamp (replay RMSE by lead: "
             + ", ".join(f"{k}: {v:.3f} deg" for k, v in rep['dynamics']['lead_replay_rmse_deg'].items())
             + "; `tendon_jax.fit_rig_loop_dynamics`). The experiments' "
             f"controller, read back from its recorded commands: damping term {rep['estimator']['damping_scale']:+.3g} K_d on "
             f"a {rep['estimator']['velocity_filter_s']:.3g} s filtered velocity, position gain "
             f"{rep['estimator']['position_gain']:.3g} N m/rad, {rep['estimator']['delay']} period(s) of delay "
             f"between measurement and drive ({rep['estimator']['read_back_delay']} as "
             "read back from the stamps), theta "
             f"from the tip {rep['estimator'].get('tip_reading', 'angle')} (the kept row's reading); the taut "
             f"cable's command L = {rep['controller']['taut_law']['L_taut0_mm']:.3f} mm - u / "
             f"{rep['controller']['taut_law']['k_taut_N_per_mm']:.4f} N/mm (one slope within the runs; the paper's "
             f"calibration of that cable: 0.4364 N/mm) from the law's tension "
             f"{'with' if rep['estimator']['taut_damping'] else 'without'} the damping term (rms "
             f"{rep['controller']['taut_law']['rms_mm_without_damping']:.2f} mm without, "
             f"{rep['controller']['taut_law']['rms_mm_with_damping']:.2f} mm with); the length difference carries it."
             + (f" Data: every bundled experiment, with the runs' {len(data.tr_theta)} slow transient samples as statics, each "
              f"paired with the command in effect (lead {data.command_lead}; `--transients on`, the default since session "
              "24)." if len(data.tr_theta) else " Data: every bundled experiment, without the runs' transients "
              "(`--transients off`)."), "",
             "## Model comparison (in-sample / held out: leave one experiment out)", "",
             "| model | " + " | ".join(groups) + " | held-out cost | 10 deg: Table 1 ss / caption K_T (not used to select) "
             "| closed loop as run: runs that settle like the robot, gamma = 10 oscillates (not used to select) |",
             "|---" * (len(groups) + 4) + "|"]
    for r in rows:
        ex = r.get("external")
        ex_s = f"{ex['table1_10deg_max_abs_err_deg']:.3f} deg / {_pct(ex['caption_10deg_mean_rel'])}" if ex else ""
        lines.append(f"| {r['label']} | " + " | ".join(f"{cell(r['fit'], g)} / {cell(r['cv'], g)}" for g in groups)
                     + f" | {r['held_out_cost']:.3g}{_spread(r)} | {ex_s} | {_loop_cell(r.get('closed_loop'))} |")
    lines.append("| tension-input plant (static fit; the paper's law, no position gain) | " + " | ".join(cell(rep["tension_input"], g) for g in groups) + " | | | |")
    for name, a in rep["anchors"].items():
        if a["paper_affine"] is not None:
            pa = a["paper_affine"]
            lines.append(f"| paper's affine fit {pa[0]:g} gamma + {pa[1]:g} (in-sample) | " +
                         " | ".join(_pct(a["paper_affine_mean_rel"]) if g == name else "" for g in groups) + " | | | |")
        lines.append("| constant (in-sample mean) | " +
                     " | ".join(_pct(a["constant_mean_rel"]) if g == name else "" for g in groups) + " | | | |")
    lines += ["", "Cells: calibration = rms tension error; regulation = max |steady-state theta error|; stiffness = "
              "mean relative error. Held-out cost = geometric mean over experiments of the held-out error in measurement "
              "sigmas (0.15 N, 0.05 deg, 12 %)." + (
                  {"pooled": " Folds: each held-out fit keeps the lowest training cost of its candidates: the full fit, "
                             "the seven standard starts, then every other fold's optimum (rounds until no training cost "
                             "falls, at most 3 rounds; the full fit also starts from the folds' optima and keeps the lower cost: the "
                             "row's in-sample cells are that fit's, the folds \"from the full fit\" start from the one before)",
                   "all": " Folds: each held-out fit keeps the lowest training cost of eight starts (the full fit and "
                          "the seven standard ones)"}.get(rep.get("cv_starts"), "")
                  + "; in brackets, the held-out cost's range over the candidates within 1 of each fold's lowest "
                  "training cost, and the held-out cost of the folds started from the full fit only."
                  if any("held_out_cost_range" in r for r in rows) else
                  " Folds: each held-out fit starts from the full fit (`--cv-starts all`: from eight starts).")
              + " Closed loop as run: each structure with its own drives' lag and link damping from the runs' "
              "trajectories, every bundled run simulated with the controller as it ran (its gains, the read-back "
              "estimator and length law, the runs' rate, 0.02 deg tracker noise) and the paper's gamma = 10 at 5 deg; a "
              "run settles like the robot when its std over 4-8 s is <= 0.1 deg and its mean within 0.5 deg of the "
              "measured steady state (every bundled run settled), gamma = 10 oscillates when its std over the last 3 s "
              "exceeds 0.1 deg (the paper, Sec. 6: gamma = 10 oscillates, gamma <= 5 settles); "
              "`tendon_jax.closed_loop_behaviour`.",
              "", "## Parameters", "", "| parameter | value | se |", "|---|---|---|"]
    for k, v in rep["parameters"].items():
        lines.append(f"| {k} | {v['value']:.5g} | {v['se']:.3g} |")
    t = rep["tune_0p3_at_8deg"]
    lines += ["", "## Tuning on the rig", "",
              f"gamma for 0.3 N/mm at 8 deg: {t['gamma']:.4g} (rig K_T {t['K_T_N_per_mm']:.4g} N/mm; reachable "
              f"[{t['reachable_N_per_mm'][0]:.4g}, {t['reachable_N_per_mm'][1]:.4g}] N/mm). The measured series' "
              f"affine fit gives {t['measured_affine_at_gamma']:.4g} N/mm there (scatter sd {t['measured_scatter_sd']:.3g}); "
              f"measured points within 1 of that gamma: {t['measured_near']}.", "",
              "## External validation (the paper's text; never fitted)", "",
              "| check | rig model | criterion |", "|---|---|---|"]
    ev = rep["external_validation"]
    for d, v in ev["table1"].items():
        lines.append(f"| Table 1 steady states at {d} (12 runs): statics at the law's commands minus measured | "
                     f"mean {v['mean_err_deg']:+.3f} deg, max abs {v['max_abs_err_deg']:.3f} deg | within 0.1 deg |")
    for d, v in ev["stiffness_caption"].items():
        a = v["rig_affine"]
        lines.append(f"| K_T(gamma) at {d} vs the caption's affine fit | mean relative error {100 * v['mean_rel']:.1f} % "
                     f"(rig's own affine fit {a[0]:.4f} gamma + {a[1]:.4f}) | "
                     f"{'<= 20 % (the bundled points)' if d == '8deg' else '<= 35 % (never seen)'} |")
    lines += ["", "## Closed-loop steady states (controller as run, static)", ""]
    band = rep["closed_loop_steady_state_band"]
    have_band = band["taut_intercept_sd_mm"] is not None
    if have_band:
        w = band.get("taut_intercept_sd_within_mm")
        lines += [f"Each +- is one sd of the runs' own taut-cable intercepts (the drives' zero) through the loop's "
                  f"sensitivity to that intercept: first within the runs of one set-point ({w if w is not None else math.nan:.2f} mm, "
                  f"pooled: one series of experiments), then over all the runs ({band['taut_intercept_sd_mm']:.2f} mm: the "
                  "15-deg run's intercept sits 1.6 mm below the others, a shift between series that one run cannot "
                  "measure). How far a closed-loop steady state at a set-point no run has seen can be trusted.", ""]
    for d, th in rep["closed_loop_steady_state_deg"].items():
        b_d = band.get(f"{d:g}deg", {})
        meas = rep["table1_steady_states_deg"].get(f"{d:g}")
        pm = (f" +- {b_d.get('sd_within_deg', math.nan):.2f} / +- {b_d.get('sd_deg', math.nan):.2f} deg" if have_band
              else " deg (no band: the taut law has no per-run intercepts)")
        lines.append(f"- theta* = {d:g} deg: the rig settles at {th:.4f}{pm} "
                     f"({b_d.get('sensitivity_deg_per_mm', math.nan):+.3f} deg per mm of the intercept)"
                     + (f"; Table 1's 12 runs there: {meas[0]:.2f}-{meas[1]:.2f} deg, mean {meas[2]:.3f}"
                        + (" (never fitted)" if f"{d:g}" == "10" else " (some of its cells are bundled runs)")
                        if meas else ""))
    lines += ["", "## Regulation runs", "", "| run | measured ss | replay RMSE | replay ss err | closed-loop ss | "
              "closed-loop std | rise measured | rise closed loop |", "|---|---|---|---|---|---|---|---|"]
    for r in rep["regulation"]:
        lines.append(f"| {r['run']} | {r['measured_ss_deg']:.3f} | {r['replay_rmse_deg']:.3f} | {r['replay_ss_err_deg']:+.3f} | "
                     f"{r['closed_loop_ss_deg']:.3f} | {r['closed_loop_std_deg']:.3g} | {r['rise_measured_s']:.2f} | "
                     f"{r['rise_closed_loop_s']:.2f} |")
    if rep["regulation"] and "quasi_static_ss_deg" in rep["regulation"][0]:
        lines += ["", "The same closed loops with the robot at its statics at every instant (`rig_closed_loop(dynamic=False)`: "
                  "the link mechanics dropped; not used to fit, a check of which closed-loop dynamics the runs support):", "",
                  "| run | gamma | K_d | measured ss | quasi-static ss | quasi-static std | rise measured | rise quasi-static | "
                  "rise with mechanics |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rep["regulation"]:
            lines.append(f"| {r['run']} | {r['gamma']:g} | {r['K_d']:g} | {r['measured_ss_deg']:.3f} | {r['quasi_static_ss_deg']:.3f} | "
                         f"{r['quasi_static_std_deg']:.3g} | {r['rise_measured_s']:.2f} | {r['rise_quasi_static_s']:.2f} | "
                         f"{r['rise_closed_loop_s']:.2f} |")
    lines += ["", "theta* = 5 deg, K_d = 1, last 3 s of the simulated closed loop: " +
              ", ".join(f"gamma {g:g}: std {v['std_last_3s_deg']:.3g} deg"
                        + (f" (quasi-static {v['quasi_static_std_last_3s_deg']:.3g})" if "quasi_static_std_last_3s_deg" in v else "")
                        for g, v in rep["oscillation_5deg_Kd1"].items()),
              "", f"({rep['time_s']:.1f} s)"]
    path.write_text("\n".join(lines) + "\n")


def _plots(out, rep, curves, traces, data, pred, rig, rig_cal):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    import numpy as np

    c = rep["closedloop_8deg"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(c["gamma"], c["measured_N_per_mm"], "ko", label="measured (8 deg)")
    for d, (K, _) in curves.items():
        g = rep["predicted_K_T_vs_gamma"][f"{d:g}deg"]["gamma"]
        ax[0].plot(g, K, "-" if d == 8.0 else "--", label=f"rig model {d:g} deg" + ("" if d == 8.0 else " (prediction)"))
    ax[0].plot(c["gamma"], c["tension_N_per_mm"], "x:", color="0.5", label="tension-input model")
    gg = np.asarray(c["gamma"])
    ax[0].plot(gg, 0.0288 * gg + 0.2332, color="0.7", label="paper's affine fit (8 deg)")
    cap10 = rep["external_validation"]["stiffness_caption"].get("10deg")
    if cap10:
        ax[0].plot(cap10["gamma"], cap10["caption_N_per_mm"], color="0.7", ls="--", label="paper's caption fit (10 deg, not fitted)")
    ax[0].set_xscale("log")
    ax[0].set_xlabel("gamma [N m/rad]")
    ax[0].set_ylabel("K_T [N/mm]")
    ax[0].legend(fontsize=7)
    o = rep["openloop"]
    sd = data.ol_rel_sd * data.ol_K * 1e-3
    ax[1].errorbar(o["mu_N"], o["measured_N_per_mm"], yerr=sd, fmt="ko", label="measured +- 1 sd")
    mu = np.linspace(0, 46, 60)
    import jax

    import equinox as eqx

    from tendon_jax import rig_open_loop_stiffness

    # one compiled program (vmapped eagerly, every primitive was compiled on its own: ~10 s)
    curve = eqx.filter_jit(lambda r, m: jax.vmap(lambda x: rig_open_loop_stiffness(r, x))(m))
    ax[1].plot(mu, np.asarray(curve(rig_cal, jax.numpy.asarray(mu))) * 1e-3, label="rig model")
    ax[1].set_xlabel("mu [N]")
    ax[1].set_ylabel("K_T [N/mm]")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "stiffness.png", dpi=110)
    plt.close(fig)
    fig, axs = plt.subplots(3, 3, figsize=(12, 8), sharex=True)
    for a, (r, rep_deg, cl_t, cl_deg) in zip(axs.ravel(), traces):
        a.plot(r.t, r.theta_deg, "k.", ms=2, label="measured")
        a.plot(r.t, rep_deg, "C1-", label="replay (commanded lengths)")
        a.plot(cl_t, cl_deg, "C0-", lw=0.8, label="closed loop (controller as run)")
        a.set_title(r.name.replace("regulation_", ""), fontsize=8)
        lo, hi = np.nanmin(r.theta_deg), np.nanmax(r.theta_deg)
        a.set_ylim(lo - 0.5 - 0.2 * (hi - lo), hi + 0.5 + 0.2 * (hi - lo))
    axs[0, 0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "regulation.png", dpi=100)
    plt.close(fig)
    fig, a = plt.subplots(figsize=(6, 4))
    L, u = data.cal_lengths * 1e3, data.cal_tensions
    pu = pred["calibration"]
    a.plot(L[:, 0], u[:, 0], "ko", ms=3, label="shortened cable (measured)")
    a.plot(L[:, 1], u[:, 1], "ks", ms=3, mfc="none", label="lengthened cable (measured)")
    a.plot(L[:, 0], pu[:, 0], "C0.", label="rig model")
    a.plot(L[:, 1], pu[:, 1], "C1.", label="rig model")
    a.set_xlabel("drive length [mm]")
    a.set_ylabel("tension [N]")
    a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "calibration.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
