"""Regulation runs, simulated vs measured: theta(t) and the cable commands for the 9 bundled runs.

    python experiments/regulation.py            # 11 s runs (the length of the measured runs)
    python experiments/regulation.py --quick    # 8 s (CI)

The paper's figures ``ctrl_agl1_Kd`` (5 deg, gamma = 1, K_d series), ``ctrl_agl1_gamma`` (5 deg,
K_d = 1, gamma series) and ``ctrl_10_11_deg`` (only the 15-deg run is bundled). Each run is
simulated with the model of ``experiments/_common.py``: the static parameters identified from
the runs' steady states, the paper's controller (its own model, the run's gains, tau2* = 0) at
the robot's 18 Hz with 0.02 deg noise on theta, the plant's velocity and a one-period
command delay (for the identified actuator lag + delay), all nine runs in one vmapped
fixed-grid batch (:func:`tendon_jax.fast_closed_loop`).

Cable commands: the runs hold the COMMANDED lengths (L1, L2); the model outputs tensions. They
are compared (a) as the length difference dL = L1 - L2, the model's tension difference
tau1 = u1 - u2 mapped to dL by the paper's difference fit (how the paper's controller turned
tensions into lengths), and (b) as tensions: the measured lengths read through the per-cable
calibration (:func:`tendon_jax.io.fit_calibration`) next to the model's u.

Writes into ``--out`` (default experiments/out/regulation): ``regulation_5deg_Kd.png``,
``regulation_5deg_gamma.png``, ``regulation_15deg.png``, ``regulation.csv`` (per-run metrics:
RMSE model vs measured of theta and dL, steady-state error and 10-90 % rise time of both) and
``regulation.md``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
try:
    from experiments import _common as C
except ImportError:  # run as a script: python experiments/regulation.py
    sys.path.insert(0, str(HERE.parent))
    from experiments import _common as C

#: The paper's figure groups -> runs (the K_d = 1, gamma = 1 run belongs to both 5-deg series).
GROUPS = {
    "regulation_5deg_Kd": ("5 deg, gamma = 1: K_d series (fig. ctrl_agl1_Kd)",
                           ["regulation_5deg_Kd10_gamma1.csv", "regulation_5deg_Kd5_gamma1.csv",
                            "regulation_5deg_Kd1_gamma1.csv", "regulation_5deg_Kd0p1_gamma1.csv",
                            "regulation_5deg_Kd0p01_gamma1.csv"]),
    "regulation_5deg_gamma": ("5 deg, K_d = 1: gamma series (fig. ctrl_agl1_gamma)",
                              ["regulation_5deg_Kd1_gamma0p01.csv", "regulation_5deg_Kd1_gamma0p1.csv",
                               "regulation_5deg_Kd1_gamma1.csv", "regulation_5deg_Kd1_gamma5.csv"]),
    "regulation_15deg": ("15 deg, K_d = 1 (fig. ctrl_10_11_deg; the 10-deg run is not bundled)",
                         ["regulation_15deg_Kd1_gamma0p1.csv"]),
}


def tau1_to_dl_mm(tau1):
    """Model tension difference tau1 = u1 - u2 [N] -> data length difference L1 - L2 [mm] (paper's fit).

    The paper's fit is tau1_data = -0.2238 dL + 0.5622 in the data's labels, tau1_data = -tau1
    (data cable 2 = model cable 1), so dL = (tau1 + 0.5622) / 0.2238.
    """
    from tendon_jax.io import _calibration as cal

    return (np.asarray(tau1) + cal.PAPER_TAU1_INTERCEPT_N) / -cal.PAPER_TAU1_SLOPE_N_PER_MM


def run_metrics(t, theta_meas, theta_model, dl_meas, dl_model, theta_ref):
    """Per-run comparison numbers (degrees, mm, s); model arrays already on the measured times ``t``."""
    w = (t >= 4.0) & (t <= 8.0)
    return dict(
        rmse_theta_deg=float(np.sqrt(np.mean((theta_model - theta_meas) ** 2))),
        rmse_dL_mm=float(np.sqrt(np.mean((dl_model - dl_meas) ** 2))),
        ss_error_measured_deg=float(np.mean(theta_meas[w]) - theta_ref),
        ss_error_model_deg=float(np.mean(theta_model[w]) - theta_ref),
        rise_measured_s=C.rise_time(t, theta_meas),
        rise_model_s=C.rise_time(t, theta_model),
        rise_dL_measured_s=C.rise_time(t, dl_meas - dl_meas[0]),
        rise_dL_model_s=C.rise_time(t, dl_model - dl_model[0]),
        ss_dL_measured_mm=float(np.mean(dl_meas[w])),
        ss_dL_model_mm=float(np.mean(dl_model[w])),
    )


def main(argv: list[str] | None = None) -> int:
    """Simulate the nine runs, write the overlays, the metrics CSV and the report; returns 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 s runs instead of 11 s (CI)")
    ap.add_argument("--out", default=str(HERE / "out" / "regulation"), help="output folder")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from tendon_jax.io import paper_difference_tensions

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    runs = C.load_runs()
    fit, plant, cal = C.identified_plant(runs)
    duration = 8.0 if args.quick else 11.0
    # the nine runs, plus the 15-deg run with the gamma = 1 its statistics point to
    keys = list(C.RUNS.values()) + [(15, 1.0, 1.0)]
    t0 = time.time()
    ts, theta, u, ok = C.simulate_runs(keys, duration, plant=plant)
    t_sim = time.time() - t0

    rows, series = [], {}
    names = list(C.RUNS) + ["regulation_15deg_Kd1_gamma0p1.csv"]
    for i, (name, run) in enumerate(zip(names, runs + [runs[-1]])):
        th_ref, gamma, kd = keys[i]
        m = run.t <= duration
        t = run.t[m]
        th_meas = run.theta_deg[m]
        dl_meas = 1e3 * (run.lengths[m, 0] - run.lengths[m, 1])
        th_model = np.degrees(C.sample_at(ts, theta[i], t))
        u_model = np.stack([C.sample_at(ts, u[i, :, j], t, hold=True) for j in range(2)], -1)
        dl_model = tau1_to_dl_mm(u_model[:, 0] - u_model[:, 1])
        u_meas = np.asarray(cal.tensions(jnp.asarray(run.lengths[m])))
        u_cmd = np.asarray(paper_difference_tensions(jnp.asarray(run.lengths[m])))
        met = run_metrics(t, th_meas, th_model, dl_meas, dl_model, th_ref)
        label = name[:-4] if i < len(C.RUNS) else name[:-4] + " simulated as gamma = 1"
        rows.append(dict(run=label, theta_ref_deg=th_ref, gamma=gamma, K_d=kd, ok=bool(ok[i]), **met))
        if i >= len(C.RUNS):
            continue
        series[name] = dict(t=t, th_meas=th_meas, th_model=th_model, dl_meas=dl_meas, dl_model=dl_model,
                            u_meas=u_meas, u_cmd=u_cmd, u_model=u_model, theta_ref=th_ref, gamma=gamma, kd=kd)

    with (out / "regulation.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in r.items()})

    pngs = _plots(out, series)
    md = _report(args, rows, fit, t_sim, duration, time.time() - t_start, pngs)
    (out / "regulation.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


def _plots(out: Path, series) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no PNGs (pip install -e '.[plot]')", file=sys.stderr)
        return []
    written = []
    for stem, (title, names) in GROUPS.items():
        k = len(names)
        fig, axes = plt.subplots(3, k, figsize=(3.3 * k + 0.6, 8.0), sharex=True, squeeze=False)
        for j, name in enumerate(names):
            s = series[name]
            a = axes[0, j]
            a.plot(s["t"], s["th_meas"], "k.", ms=2, label="measured")
            a.plot(s["t"], s["th_model"], "C0-", lw=1.2, label="model")
            a.axhline(s["theta_ref"], color="0.6", ls=":", lw=1)
            a.set_title(f"gamma = {s['gamma']:g}, K_d = {s['kd']:g}", fontsize=9)
            a = axes[1, j]
            a.plot(s["t"], s["dl_meas"], "k.", ms=2, label="commanded (run file)")
            a.plot(s["t"], s["dl_model"], "C1-", lw=1.2, label="model tau1 via paper's dL fit")
            a = axes[2, j]
            a.plot(s["t"], s["u_meas"][:, 0], "k.", ms=2, label="u1 per-cable cal.")
            a.plot(s["t"], s["u_meas"][:, 1], ".", color="0.55", ms=2, label="u2 per-cable cal.")
            a.plot(s["t"], s["u_model"][:, 0], "C2-", lw=1.2, label="model u1")
            a.plot(s["t"], s["u_model"][:, 1], "C3-", lw=1.2, label="model u2")
            a.set_xlabel("t [s]")
        axes[0, 0].set_ylabel("theta [deg]")
        axes[1, 0].set_ylabel("L1 - L2 [mm]")
        axes[2, 0].set_ylabel("tension [N]")
        for r in range(3):
            axes[r, 0].legend(fontsize=6, loc="lower right")
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(out / f"{stem}.png", dpi=100)
        plt.close(fig)
        written.append(f"{stem}.png")
    return written


def _report(args, rows, fit, t_sim, duration, elapsed, pngs) -> list[str]:
    a1, a2, c1, c2 = (float(v) for v in fit.values)
    hdr = ["run", "gamma", "K_d", "RMSE theta [deg]", "RMSE dL [mm]", "ss err meas [deg]", "ss err model [deg]",
           "rise meas [s]", "rise model [s]", "dL rise meas [s]", "dL rise model [s]"]
    table = [[r["run"], r["gamma"], r["K_d"], r["rmse_theta_deg"], r["rmse_dL_mm"], r["ss_error_measured_deg"],
              r["ss_error_model_deg"], r["rise_measured_s"], r["rise_model_s"], r["rise_dL_measured_s"],
              r["rise_dL_model_s"]] for r in rows]
    by = {r["run"]: r for r in rows}
    g_small = by["regulation_5deg_Kd1_gamma0p01"]
    g_one = by["regulation_5deg_Kd1_gamma1"]
    r15 = by["regulation_15deg_Kd1_gamma0p1"]
    r15g1 = by["regulation_15deg_Kd1_gamma0p1 simulated as gamma = 1"]
    kd_rows = [by[n[:-4]] for n in GROUPS["regulation_5deg_Kd"][1]]
    kd_rise = [r["rise_model_s"] for r in kd_rows]
    kd_rise_m = [r["rise_measured_s"] for r in kd_rows]
    rises = [r["rise_measured_s"] for r in rows]
    rises_dl = [r["rise_dL_measured_s"] for r in rows]
    md = ["# Regulation: simulated vs measured", "",
          f"Command: `python experiments/regulation.py{' --quick' if args.quick else ''}` "
          f"({elapsed:.1f} s; the nine simulations {t_sim:.1f} s incl. compilation).", "",
          "Model: plant = static fit of the runs' steady states on the tensions the paper's controller "
          f"commanded (paper's signs, c1 fixed): alpha1 = {a1:.4g}, alpha2 = {a2:.3g}, c1 = {c1:.4g}, c2 = {c2:.4g}; "
          "assumed 10 g links and D = 0.3 N m s/rad. Controller: the paper's law and model, the run's gains, "
          f"tau2* = 0. Loop: {C.RATE_HZ:g} Hz zero-order hold, {C.NOISE_DEG} deg noise on theta, the plant's "
          f"velocity in the damping term, one-period command delay. {duration:g} s per run, one vmapped `fast_closed_loop` batch.", "",
          "Metrics over the measured samples up to the simulated length: RMSE of theta and of the commanded "
          "length difference dL = L1 - L2 (model: tau1 mapped by the paper's difference fit), steady-state "
          "error = mean over 4-8 s minus theta*, 10-90 % rise time of theta and of dL.", "",
          C.md_table(hdr, table), ""]
    md += ["Figures: " + ", ".join(f"`{p}`" for p in pngs) if pngs else "(no figures: matplotlib missing)", ""]
    md += ["## Where model and robot disagree, and why", "",
           f"- **The robot's response does not depend on the gains; the model's does.** The measured 10-90 % "
           f"rise times are {min(rises):.2f}-{max(rises):.2f} s for every run (gamma 0.01-5, K_d 0.01-10), and "
           f"the commanded dL itself rises in {np.nanmin(rises_dl):.2f}-{np.nanmax(rises_dl):.2f} s: the rise is "
           "already in the commanded lengths (trajectory identification finds only ~0.04 s lag + ~0.03 s delay "
           "between command and angle). In the model the law's output follows the feedback: at gamma = 1 it "
           f"rises in {g_one['rise_model_s']:.2f} s (dL {g_one['rise_dL_model_s']:.2f} s), and at gamma = 0.01 the "
           f"shaped stiffness is so small that after {duration:g} s the model sits at "
           f"{5 + g_small['ss_error_model_deg']:.2f} deg (measured {5 + g_small['ss_error_measured_deg']:.2f} deg). "
            f"Across the K_d series (0.01-10) the model's rise time spans {min(kd_rise):.2f}-{max(kd_rise):.2f} s "
           f"(measured {min(kd_rise_m):.2f}-{max(kd_rise_m):.2f} s): at 18 Hz the velocity feedback acts only "
           "weakly (the plant's fast mode has died out within a period), so K_d matters far less than gamma.",
           f"- **K_d = 10 with the command delay.** The model's 18 Hz loop with the one-period delay is marginal at "
           f"K_d = 10: its steady-state error is {by['regulation_5deg_Kd10_gamma1']['ss_error_model_deg']:+.2f} deg "
           "(in the 11 s run it breaks into a sampled-data oscillation after ~5 s), while the robot's run is smooth: "
           "the robot's velocity term is weaker than the model's (a filtered or differently scaled velocity).",
           f"- **Steady state.** The model's closed loop has no friction, hysteresis or calibration drift: where "
           f"it converges its error is the model mismatch between the controller's paper parameters and the fitted "
           f"plant (at gamma = 1: {g_one['ss_error_model_deg']:+.3f} deg model vs {g_one['ss_error_measured_deg']:+.3f} "
           f"deg measured). The robot holds 5 deg to within 0.05-0.09 deg for every gamma, which a loop whose "
           "only restoring term is gamma cannot do at gamma = 0.01: friction/hysteresis in the cable drive, or a "
           "feed-forward in the robot's implementation that the paper does not describe, holds it there.",
           f"- **15 deg.** The run is captioned gamma = 0.1, but its statistics are the gamma = 1 row (Table 1): "
           f"simulated with gamma = 0.1 the model reaches {15 + r15['ss_error_model_deg']:.2f} deg (measured "
           f"{15 + r15['ss_error_measured_deg']:.2f}); simulated with gamma = 1 it reaches "
           f"{15 + r15g1['ss_error_model_deg']:.2f} deg (RMSE {r15g1['rmse_theta_deg']:.2f} deg against "
           f"{r15['rmse_theta_deg']:.2f} for gamma = 0.1), which supports the gamma = 1 reading; its lengths (L2 ~ 205.6 mm) are outside the calibrated range.",
           "- **Cable tensions.** The per-cable calibration reads the lengthened cable at ~2 N throughout "
           "(it never goes slack), while the model's u2 = tau2* = 0: the robot's antagonistic preload is "
           "not in the paper's law. The commanded dL is compared through the paper's own difference fit, so "
           "it is the same quantity on both sides.",
           "- **Not modelled:** the per-sample jitter of the robot's loop (dt 0.04-0.06 s), the motors' "
           "position loop beyond the one-period delay, tracker bias.", ""]
    return md


if __name__ == "__main__":
    sys.exit(main())
