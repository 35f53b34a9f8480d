"""Identification of the paper's robot from its measured runs (issue 4).

Writes into experiments/out/identify/: calibration.json, static_fits.json, tables (Markdown),
replay.csv per model, trajectory fits (JSON, loss curves) and plots; prints the tables.

    python experiments/identify_paper.py            # full (~15-30 min on 2 busy cores)
    python experiments/identify_paper.py --quick    # CI: one training run, 1.5 s horizons, 2 LM steps, no Adam

What it measures:
1. the calibration: why the two published Hooke fits disagree, the chosen per-cable law;
2. steady states (4 <= t <= 8 s) per run and static fits side by side: free, with the
   paper's signs, with the paper's assumptions (c1, alpha2 fixed) under both calibrations,
   and the paper's published values; per-run predictions and leave-one-run-out;
3. open-loop replay of every run (recorded lengths -> calibration -> model): RMSE and
   steady-state error per run, for the paper's values, the static fit and the trajectory fit;
4. trajectory identification by Levenberg-Marquardt and by Adam (loss curve), batched over
   runs, with a held-out validation run and the Gauss-Newton covariance.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"


def _md_table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in r) + " |")
    return "\n".join(out)


def calibration_check(runs, ss, cal) -> list[str]:
    """Which calibration explains the TRANSIENTS? Quasi-static theta(t) from each sample's tensions.

    Each calibration gets its own constrained static fit (c1 fixed) on the steady states; theta(t)
    is then the static equilibrium of the tensions one sample earlier (~0.05 s), compared with the
    measured theta over 0.3 <= t <= 3 s. In the K_d = 10 run L1 overshoots by 13 mm while theta does
    not respond: only the per-cable law (the lengthened cable's tension barely depends on L1) fits it.
    """
    import jax.numpy as jnp
    import numpy as np

    import tendon_jax as tj
    from tendon_jax import io as tio
    from tendon_jax._identify import SteadyStates

    ud = np.asarray(tio.paper_difference_tensions(jnp.asarray(ss.lengths)))
    fit_h = tj.fit_static(ss, constrained=True)
    fit_d = tj.fit_static(SteadyStates(ss.theta, ss.theta_sd, ud, ss.lengths, ss.n_samples, ss.names), constrained=True)
    rows = []
    for r in runs:
        m = (r.t >= 0.3) & (r.t <= 3.0)
        th_h = np.degrees(tj.predict_static_theta(fit_h.values, np.asarray(cal.tensions(jnp.asarray(r.lengths))), 6))
        th_d = np.degrees(tj.predict_static_theta(fit_d.values, np.asarray(tio.paper_difference_tensions(jnp.asarray(r.lengths))), 6))
        lagged = [np.concatenate([[0.0], x[:-1]]) for x in (th_h, th_d)]
        rows.append([r.name] + [float(np.sqrt(np.nanmean((x[m] - r.theta_deg[m]) ** 2))) for x in lagged])
    return ["## Which calibration explains the transients (quasi-static, one-sample lag, 0.3..3 s)", "",
            _md_table(["run", "RMSE per-cable calibration [deg]", "RMSE difference calibration [deg]"], rows), ""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short horizons and few optimiser steps")
    ap.add_argument("--out", default=str(HERE / "out" / "identify"))
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import tendon_jax as tj
    from tendon_jax import io as tio
    from tendon_jax._identify import PAPER_STATIC, STATIC_NAMES, TRAJ_NAMES, SteadyStates

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = ["# Identification of OctRobot-I from the paper's runs", ""]
    t_start = time.time()

    # ---------------------------------------------------------------- calibration
    cal, rep = tio.fit_calibration(DATA)
    (out / "calibration.json").write_text(json.dumps(rep, indent=2))
    md += ["## Calibration", "",
           f"- refit of the published lines: u2 slope {rep['refit']['u2_vs_L2']['slope_N_per_mm']:.4f} N/mm "
           f"(paper -0.4364), tau1 slope {rep['refit']['tau1_vs_dL']['slope_N_per_mm']:.4f} N/mm (paper -0.2238)",
           f"- the files are paired: within-configuration corr(dev tau1, dev u2) = "
           f"{rep['pairing']['within_config_corr_tau1_u2']:.3f}, slope {rep['pairing']['within_config_slope_tau1_on_u2']:.3f}",
           f"- lengthened cable u1 = tau1 + u2 stays in [{rep['lengthened_cable']['u1_N_min']:.2f}, "
           f"{rep['lengthened_cable']['u1_N_max']:.2f}] N (slope {rep['lengthened_cable']['slope_N_per_mm']:.4f} N/mm)",
           f"- shortened share of dL = {rep['explanation']['shortened_share_of_dL']:.3f}; predicted difference slope "
           f"{rep['explanation']['predicted_difference_slope_N_per_mm']:.4f} vs observed "
           f"{rep['explanation']['observed_difference_slope_N_per_mm']:.4f} N/mm", ""]

    # ---------------------------------------------------------------- runs and steady states
    files = sorted((DATA / "closed_loop").glob("regulation_*.csv"))
    runs = [tio.read_run(f) for f in files]
    ss = tj.steady_states(runs, cal)
    tio.check_cable_mapping(ss.theta, ss.lengths)
    ud = np.asarray(tio.paper_difference_tensions(jnp.asarray(ss.lengths)))
    ss_diff = SteadyStates(ss.theta, ss.theta_sd, ud, ss.lengths, ss.n_samples, ss.names)
    md += ["## Steady states (4 <= t <= 8 s), model-labelled tensions", "",
           _md_table(["run", "theta [deg]", "sd [deg]", "u1 [N]", "u2 [N]", "tau1 diff-fit [N]"],
                     [[n, float(np.degrees(t)), float(np.degrees(s)), float(u[0]), float(u[1]), float(d[0])]
                      for n, t, s, u, d in zip(ss.names, ss.theta, ss.theta_sd, ss.u, ud)]), ""]

    # ---------------------------------------------------------------- static fits
    fits = {
        "free (c1 fixed)": tj.fit_static(ss),
        "constrained (c1 fixed)": tj.fit_static(ss, constrained=True),
        "paper assumptions: c1, alpha2 fixed": tj.fit_static(ss, fix={"c1": PAPER_STATIC["c1"], "alpha2": PAPER_STATIC["alpha2"]}),
        "paper assumptions + difference calibration": tj.fit_static(ss_diff, fix={"c1": PAPER_STATIC["c1"], "alpha2": PAPER_STATIC["alpha2"]}),
    }
    paper_w = np.array([PAPER_STATIC[k] for k in STATIC_NAMES])
    rows = []
    for name, f in fits.items():
        rows.append([name] + [f"{v:.5g} +- {s:.2g}" if f.free[i] and not f.at_bound[i] else
                              (f"{v:.5g} (fixed)" if not f.free[i] else f"{v:.5g} (bound)")
                              for i, (v, s) in enumerate(zip(f.values, f.se))]
                    + [f"{f.sigma:.3g}", f"{f.cond:.3g}"])
    rows.append(["paper's published values"] + [f"{v:.5g}" for v in paper_w] + ["", ""])
    md += ["## Static fits (scale: c1 = g0 fixed to 1.2143 unless stated)", "",
           _md_table(["fit", "alpha1", "alpha2", "c1", "c2", "sigma [N m]", "cond"], rows), ""]
    corr_lines = []
    for name, f in fits.items():
        est = [i for i in range(4) if f.free[i] and not f.at_bound[i]]
        pairs = [f"corr({STATIC_NAMES[i]},{STATIC_NAMES[j]}) = {f.corr[i, j]:+.5f}" for a, i in enumerate(est) for j in est[a + 1:]]
        corr_lines.append(f"- {name}: " + (", ".join(pairs) if pairs else "(one estimate)"))
    md += ["Correlations:", ""] + corr_lines + [""]

    preds = {name: np.degrees(tj.predict_static_theta(f.values, (ss_diff if "difference" in name else ss).u, 6))
             for name, f in fits.items()}
    preds["paper values, per-cable calibration"] = np.degrees(tj.predict_static_theta(paper_w, ss.u, 6))
    preds["paper values, difference calibration"] = np.degrees(tj.predict_static_theta(paper_w, ud, 6))
    loo = {
        "free": tj.leave_one_out(ss),
        "constrained": tj.leave_one_out(ss, constrained=True),
        "alpha2 fixed": tj.leave_one_out(ss, fix={"c1": PAPER_STATIC["c1"], "alpha2": PAPER_STATIC["alpha2"]}),
    }
    keys = list(preds)
    header = ["run", "measured"] + [k for k in keys] + [f"LOO {k}" for k in loo]
    rows = []
    for j, n in enumerate(ss.names):
        rows.append([n, float(np.degrees(ss.theta[j]))] + [float(preds[k][j]) for k in keys]
                    + [float(np.degrees(loo[k]["theta_pred"][j])) for k in loo])
    md += ["## Static predictions of the steady-state theta [deg] (in-sample, and leave-one-run-out)", "",
           _md_table(header, rows), ""]
    torque = {name: f.residual for name, f in fits.items()}
    torque["paper values"] = np.asarray(tj.static_residual(paper_w, ss.theta, ss.u, 6))
    md += ["Torque residual r = grad U - G u per run [N m] (paper values with the per-cable calibration "
           "vs the torque they would need):", "",
           _md_table(["run"] + list(torque), [[n] + [float(torque[k][j]) for k in torque] for j, n in enumerate(ss.names)]),
           ""]
    gu = ss.u[:, 0] * (paper_w[2] + paper_w[3] * np.sin(ss.theta)) + ss.u[:, 1] * (paper_w[3] * np.sin(ss.theta) - paper_w[2])
    rel = torque["paper values"] / gu
    md += [f"Paper values: |r| / |G u| = {np.min(np.abs(rel)):.1%} .. {np.max(np.abs(rel)):.1%} per run.", ""]
    (out / "static_fits.json").write_text(json.dumps({k: f.to_dict() for k, f in fits.items()}, indent=2))
    md += calibration_check(runs, ss, cal)
    print("\n".join(md))

    # ---------------------------------------------------------------- trajectory fits
    quick = args.quick
    t_max = 1.5 if quick else 8.0
    stride = 3 if quick else 2
    hold = "regulation_5deg_Kd1_gamma1"
    train = [r for r in runs if r.name != hold]
    val = [r for r in runs if r.name == hold]
    if quick:
        train = [r for r in train if "15deg" in r.name]
    con = fits["constrained (c1 fixed)"]
    init = {"alpha1": con.param("alpha1"), "alpha2": max(con.param("alpha2"), 1e-3), "c1": con.param("c1"),
            "c2": con.param("c2")}
    t0 = time.time()
    lm = tj.fit_trajectory_lm(train, cal, init=init, max_steps=2 if quick else 15, validation=val, t_max=t_max,
                              stride=stride, rtol=1e-5, atol=1e-7, n_starts=1 if quick else 2, solver="fast")
    t_lm = time.time() - t0
    (out / "trajectory_lm.json").write_text(json.dumps(lm.to_dict(), indent=2))
    t0 = time.time()
    adam_free = ("alpha1", "c2", "lag", "delay")
    adam = None
    if not quick:  # reverse mode through diffrax: its compilation alone takes minutes on 2 cores
        adam = tj.fit_trajectory_adam(train[:2], cal, init={**init, "lag": 0.1, "delay": 0.05}, free=adam_free,
                                      steps=30, learning_rate=0.02, validation=val, t_max=min(t_max, 4.0),
                                      stride=3, rtol=1e-5, atol=1e-7, uncertainty=False)
        (out / "trajectory_adam.json").write_text(json.dumps(adam.to_dict(), indent=2))
    t_adam = time.time() - t0

    md_t = ["## Trajectory identification", "",
            f"Levenberg-Marquardt (tendon_jax._lm, forward mode through the fixed-grid replay "
            f"`simulate_replay_fast`, as `identify --method trajectory`), {len(train)} runs batched "
            f"(vmap) to {t_max:g} s, stride {stride}, held out: {hold}; {t_lm:.0f} s. "
            f"Training RMSE {math.sqrt(lm.loss):.4f} deg, held-out RMSE {math.sqrt(lm.validation_loss):.4f} deg, "
            f"start losses {', '.join(f'{x:.4g}' for x in lm.starts)} deg^2.", "",
            _md_table(["parameter", "value", "se (Gauss-Newton)", "95% CI", "status"],
                      [[k, float(lm.values[i]), float(lm.se[i]), f"[{lm.ci[i, 0]:.4g}, {lm.ci[i, 1]:.4g}]",
                        "estimated" if k in lm.free else "fixed"] for i, k in enumerate(TRAJ_NAMES)]), "",
            "Largest |correlations| (in log-parameters): " + ", ".join(
                f"{lm.free[i]}/{lm.free[j]} {lm.corr[i, j]:+.3f}"
                for i, j in sorted(((i, j) for i in range(len(lm.free)) for j in range(i + 1, len(lm.free))),
                                   key=lambda ij: -abs(lm.corr[ij]))[:5]), "",
            (f"Adam (optax, cosine-decayed lr 0.02, reverse mode), free {', '.join(adam_free)}, "
             f"{len(train[:2])} runs to {min(t_max, 4.0):g} s; {t_adam:.0f} s. Loss curve [deg^2]: "
             + ", ".join(f"{x:.4g}" for x in adam.loss_curve) + f"; held-out RMSE {math.sqrt(adam.validation_loss):.4f} deg."
             if adam is not None else "Adam: skipped in --quick (its reverse-mode compilation takes minutes)."), ""]
    print("\n".join(md_t))
    md += md_t

    # ---------------------------------------------------------------- replay of every run
    models = {
        "paper values (quasi-static)": (tj.Robot.paper(), 1e-3, 0.0),
        "constrained static fit (quasi-static)": (con.robot(), 1e-3, 0.0),
        "trajectory fit (LM)": (lm.robot(), lm.param("lag"), lm.param("delay")),
    }
    rows = []
    replay = {}
    replay_runs = [r for r in runs if r.name == hold or "15deg" in r.name] if quick else runs
    for mname, (robot, lag, delay) in models.items():
        for r in replay_runs:
            th = np.degrees(tj._identify.replay_theta(robot, cal, r, lag=lag, delay=delay, rtol=1e-6, atol=1e-8))
            replay[(mname, r.name)] = th
            m = r.window(4.0, 8.0)
            rows.append([mname, r.name, float(np.sqrt(np.mean((th - r.theta_deg) ** 2))),
                         float(np.mean(th[m] - r.theta_deg[m])), float(th[m].mean()), float(r.theta_deg[m].mean())])
    md_r = ["## Open-loop replay " + ("of two runs (--quick)" if quick else "of every run")
            + " (recorded lengths -> calibration -> model)", "",
            _md_table(["model", "run", "RMSE [deg]", "ss error [deg]", "ss predicted", "ss measured"], rows), ""]
    print("\n".join(md_r))
    md += md_r
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(3, 3, figsize=(13, 10), sharex=True)
        for ax, r in zip(axes.ravel(), replay_runs):
            ax.plot(r.t, r.theta_deg, "k.", ms=2, label="measured")
            for mname in models:
                ax.plot(r.t, replay[(mname, r.name)], lw=1, label=mname)
            ax.set_title(r.name, fontsize=8)
        axes[0, 0].legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out / "replay.png", dpi=110)
        plt.close(fig)
        if adam is not None:
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.semilogy(adam.loss_curve)
            ax.set_xlabel("Adam step")
            ax.set_ylabel("loss [deg^2]")
            fig.tight_layout()
            fig.savefig(out / "adam_loss.png", dpi=110)
            plt.close(fig)
    except ImportError:
        pass
    md.append(f"Total time {time.time() - t_start:.0f} s ({'quick' if quick else 'full'}).")
    (out / "identify.md").write_text("\n".join(md) + "\n")
    print(f"wrote {out}/identify.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
