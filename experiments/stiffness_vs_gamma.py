"""Closed-loop transverse tip stiffness vs gamma at theta_ref = 8 deg: model against the measured data.

Paper fig. ``stiffness_8deg`` (caption: kappa1 = 0.0288, kappa2 = 0.2332). Writes
``experiments/out/stiffness_vs_gamma.{png,csv,md}``.

    python experiments/stiffness_vs_gamma.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = HERE / "data" / "closedloop_stiffness_vs_gamma_8deg.csv"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer points (smoke run)")
    ap.add_argument("--out", default=str(HERE / "out"), help="output folder")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import tendon_jax as tj

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = np.loadtxt(DATA, delimiter=",", skiprows=1)
    g_data, k_data = data[:, 0], data[:, 1]
    th = math.radians(8.0)
    robot = tj.Robot.paper()
    ctrl = tj.Controller.for_robot(robot, theta_ref=th, gamma=1.0)
    n_pts = 9 if args.quick else 41
    gammas = np.logspace(-2, 2, n_pts)
    tau2s = (0.0, 5.0) if args.quick else (0.0, 5.0, 20.0)
    t0 = time.perf_counter()
    curves = {}
    for t2 in tau2s:
        c = tj.Controller.for_robot(robot, theta_ref=th, gamma=1.0, tau2=t2)
        kt, dk, ok = tj.stiffness_vs_gamma(robot, c, gammas)
        curves[t2] = (kt * 1e-3, dk * 1e-3, ok)
    model_at_data, _, _ = tj.stiffness_vs_gamma(robot, ctrl, g_data)
    model_at_data = model_at_data * 1e-3
    # fits: the data's affine law, and the model's tangent lines at gamma = 1 and 5
    k1_d, k2_d, rms_d = (float(v) for v in tj.fit_kappa(g_data, k_data))
    k1_m, k2_m, _ = (float(v) for v in tj.fit_kappa(g_data, model_at_data))
    tangents = {}
    for g in (1.0, 5.0):
        kt, k1, k2 = tj.kappa_linearisation(robot, tj.Controller.for_robot(robot, theta_ref=th, gamma=g))
        tangents[g] = (float(kt) * 1e-3, float(k1) * 1e-3, float(k2) * 1e-3)
    # how stiff can the model get at all (gamma -> inf), and the best single alpha2 (model = plant)
    kt_inf = float(tj.transverse_stiffness(robot, tj.Controller.for_robot(robot, theta_ref=th, gamma=1e6))) * 1e-3
    a2_grid = np.logspace(-3, 2, 11 if args.quick else 41)
    sse = []
    for a2 in a2_grid:
        r2 = tj.Robot.paper(alpha2=float(a2))
        kt, _, ok = tj.stiffness_vs_gamma(r2, tj.Controller.for_robot(r2, theta_ref=th, gamma=1.0), g_data)
        sse.append(float(np.sum((kt * 1e-3 - k_data) ** 2)) if ok.all() else np.inf)
    i_best = int(np.argmin(sse))
    a2_best = float(a2_grid[i_best])
    r_best = tj.Robot.paper(alpha2=a2_best)
    kt_best, _, _ = tj.stiffness_vs_gamma(r_best, tj.Controller.for_robot(r_best, theta_ref=th, gamma=1.0), gammas)
    kt_best_data, _, _ = tj.stiffness_vs_gamma(r_best, tj.Controller.for_robot(r_best, theta_ref=th, gamma=1.0), g_data)
    elapsed = time.perf_counter() - t0

    rows = []
    for i, g in enumerate(gammas):
        rows.append([g] + [curves[t2][0][i] for t2 in tau2s] + [kt_best[i] * 1e-3])
    header = ["gamma"] + [f"model_K_T_tau2_{t2:g}N_N_per_mm" for t2 in tau2s] + [f"model_alpha2_{a2_best:.3g}_N_per_mm"]
    with (out / "stiffness_vs_gamma.csv").open("w") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join(f"{v:.8g}" for v in r) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(g_data, k_data, "kx", ms=8, label="measured (paper fig. stiffness_8deg)")
    gl = np.linspace(0, 10, 50)
    ax.plot(gl, k1_d * gl + k2_d, "k--", lw=0.8, label=f"fit to data: {k1_d:.4f} gamma + {k2_d:.4f}")
    for t2 in tau2s:
        ax.plot(gammas, curves[t2][0], label=f"model (paper params), tau2 = {t2:g} N")
    ax.plot(gammas, kt_best * 1e-3, ":", label=f"model with alpha2 = {a2_best:.3g} (best single alpha2)")
    for g, (kt, k1, k2) in tangents.items():
        ax.plot(gl, k1 * gl + k2, lw=0.6, alpha=0.6, label=f"model tangent at gamma={g:g}: {k1:.4f} gamma + {k2:.4f}")
    ax.set_xlim(0, 12)
    ax.set_ylim(0, max(0.9, float(k_data.max()) * 1.3))
    ax.set_xlabel("gamma [N m/rad]")
    ax.set_ylabel("transverse tip stiffness K_T [N/mm]")
    ax.set_title("Closed loop, theta* = 8 deg")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "stiffness_vs_gamma.png", dpi=120)
    plt.close(fig)

    rel = np.abs(model_at_data - k_data) / k_data
    md = f"""# Closed-loop tip stiffness vs gamma at 8 deg: model vs measurement

Command: `python experiments/stiffness_vs_gamma.py{' --quick' if args.quick else ''}` ({elapsed:.1f} s).
Model: `tj.Robot.paper()` (alpha2 = 0.001, per-link input model), exact K_T at the closed-loop
equilibrium (Newton + Jacobian of the static force), tau2 = 0 unless stated.

| quantity | value |
|---|---|
| fit to the measured data (least squares) | kappa1 = {k1_d:.4f} N/mm per N m/rad, kappa2 = {k2_d:.4f} N/mm (rms {rms_d:.3f}) |
| paper's caption | kappa1 = 0.0288, kappa2 = 0.2332 |
| affine fit to the model at the data's gammas | kappa1 = {k1_m:.4f}, kappa2 = {k2_m:.4f} |
| model tangent at gamma = 1 | K_T = {tangents[1.0][0]:.4f}, kappa1 = {tangents[1.0][1]:.4f}, kappa2 = {tangents[1.0][2]:.4f} |
| model tangent at gamma = 5 | K_T = {tangents[5.0][0]:.4f}, kappa1 = {tangents[5.0][1]:.4f}, kappa2 = {tangents[5.0][2]:.4f} |
| model K_T at gamma = 0.1 / 10 | {model_at_data[0]:.4f} / {model_at_data[-1]:.4f} N/mm (measured {k_data[0]:.3f} / {k_data[-1]:.3f}) |
| model limit gamma -> inf (tau2 = 0) | {kt_inf:.4f} N/mm |
| median relative error model vs data | {100 * np.median(rel):.0f} % |
| best single alpha2 (model = plant, 1-D grid) | {a2_best:.3g} N m/rad, rms error {math.sqrt(sse[i_best] / len(k_data)):.3f} N/mm |

**Honest reading.** The model's K_T(gamma) is not affine: it is
1/K_T = a/(n gamma + alpha2) + b/(alpha2 + s) (s = tension stiffening), so it rises
steeply for small gamma and saturates at {kt_inf:.2f} N/mm. With the paper's alpha2 = 0.001 the
model gives almost no stiffness at small gamma ({model_at_data[0]:.4f} N/mm at gamma = 0.1, measured
{k_data[0]:.3f}): the robot has a large passive stiffness (backbone, sheath) that alpha2 = 0.001
does not carry, and no tau2 can add it at small gamma (the common-mode term a/(n gamma + alpha2)
dominates). The measured slope (~0.03 N/mm per unit gamma) is of the same order as the model's
tangent slope at gamma ~ 1-5, but the measured intercept (0.23 N/mm) is not reproduced. A
larger alpha2 ({a2_best:.3g} N m/rad per joint, model = plant) fits these points about as well as the
affine fit (rms above), but that is one curve fitted with one parameter: such an alpha2 also changes the
tensions that hold theta_ref (alpha2 theta_ref is then comparable to alpha1 sin(n theta_ref)) and must be
checked against the regulation runs (identification, issue 4); alpha2 is poorly identifiable from
static data (see paper-data README), and the data are noisy (K_T is not monotone in the measured
gamma). The affine law K_T = kappa1 gamma + kappa2 is a local description only.
"""
    (out / "stiffness_vs_gamma.md").write_text(md)
    print(md)
    print(f"wrote {out / 'stiffness_vs_gamma.png'}, .csv, .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
