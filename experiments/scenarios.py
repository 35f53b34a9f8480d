"""Disturbance and soft-contact scenarios in simulation (the paper's figs. ``robus`` / ``dist1``, hardware there).

    python experiments/scenarios.py            # full
    python experiments/scenarios.py --quick    # shorter runs, fewer variants (CI)

(a) **Tip-force pulse.** Regulation at theta* = 5 deg; a world-frame tip force (0, -F) is on
    for 1.5 s (1 s in --quick), then off. For gamma = 1 and 5: the deflection (theta and the
    tip's y), the static prediction of the deflection (:func:`tendon_jax.closed_loop_equilibrium`
    under the same force) and the recovery time after the force is removed. The paper: a larger
    gamma recovers faster.
(b) **Foam block.** A compliant wall (:class:`tendon_jax.ContactForce`: spring-damper normal to
    the plane y = y_wall, active only while the tip penetrates) placed where the tip is at
    theta = 8 deg, target theta* = 10 deg beyond it. For low and high gamma (0.1 and 5, as the
    paper; 0.5 and 5 in --quick) and tau2* (0 and 5 N; 0 only in --quick): the penetration, the contact force and theta at rest in contact,
    against the static balance (a root find: the closed-loop equilibrium under the contact force).

Both: the plant is the controller's own model (``Robot.paper()``: the ideal case, so that only
the gains differ between the variants), the sampled-data loop at 20 Hz with 0.02 deg noise,
the core diffrax solver (adaptive Kvaerno5: the contact's kink and the pulse's jumps are
handled by step rejection). Writes ``disturbance.png``, ``foam.png``, ``scenarios.csv`` and
``scenarios.md`` into ``--out`` (default experiments/out/scenarios).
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
except ImportError:  # run as a script: python experiments/scenarios.py
    sys.path.insert(0, str(HERE.parent))
    from experiments import _common as C

RATE_HZ = 20.0
NOISE_DEG = 0.02
#: Damping injection [N m s/rad]: small, so that the slow gamma = 0.1 loop settles within the run.
KD = 0.01


def _pulse(t, f, t_on, t_off):
    import jax.numpy as jnp

    return jnp.where((t >= t_on) & (t < t_off), 1.0, 0.0) * f


def static_contact(plant, ctrl, wall):
    """Rest state in contact by a scalar root find on the contact force magnitude (independent of the ODE).

    Finds F >= 0 with F = k * penetration(q_eq(F n)), q_eq the closed-loop equilibrium under the
    constant tip force F n (d = 0 at rest). Returns ``(F [N], penetration [m], theta [rad])``.
    """
    import jax.numpy as jnp
    from scipy.optimize import brentq

    import tendon_jax as tj

    k = float(wall.stiffness)
    n = jnp.asarray(wall.normal)
    state = {"q": ctrl.q_ref}

    def resid(force):
        eq = tj.closed_loop_equilibrium(plant, ctrl, tip_force=force * n, q0=state["q"], throw=False)
        if not bool(eq.ok):
            raise RuntimeError(f"closed_loop_equilibrium did not converge at F = {force:.4g} N")
        state["q"] = eq.q
        return force - k * max(float(wall.penetration(eq.tip[:2])), 0.0), eq

    # march from F = 0 (penetration pen0 > 0) with warm starts to the first sign change; F = k pen0 brackets
    pen0 = float(wall.penetration(tj.tip_pose(plant, ctrl.q_ref)[:2]))
    if pen0 <= 0:
        return 0.0, pen0, float(ctrl.theta_ref)
    grid = np.linspace(0.0, k * pen0, 41)
    lo = 0.0
    for f_hi in grid[1:]:
        r, _ = resid(f_hi)
        if r >= 0:
            break
        lo = f_hi
    state["q"] = tj.closed_loop_equilibrium(plant, ctrl, tip_force=lo * n, q0=state["q"], throw=False).q
    force = brentq(lambda f: resid(f)[0], lo, f_hi, xtol=1e-12)
    _, eq = resid(force)
    return force, float(wall.penetration(eq.tip[:2])), float(jnp.mean(eq.q))


def main(argv: list[str] | None = None) -> int:
    """Run both scenarios; writes PNG, CSV and Markdown into ``--out``; returns 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs, fewer variants (CI)")
    ap.add_argument("--out", default=str(HERE / "out" / "scenarios"), help="output folder")
    args = ap.parse_args(argv)

    import equinox as eqx
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import tendon_jax as tj

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    robot = tj.Robot.paper()
    key = jax.random.PRNGKey(0)
    noise = math.radians(NOISE_DEG)
    quick = args.quick
    rows = []

    # ------------------------------------------------------------ (a) tip-force pulse
    th_ref = math.radians(5.0)
    f_mag = 0.5
    t_on, t_off, t_end = (1.5, 2.5, 4.0) if quick else (2.0, 3.5, 6.0)
    force = jnp.array([0.0, -f_mag])
    pulse = eqx.Partial(_pulse, f=force, t_on=t_on, t_off=t_off)
    ts = jnp.linspace(0.0, t_end, int(round(t_end * 100)) + 1)
    dist = {}
    for gamma in (1.0, 5.0):
        ctrl = tj.Controller.for_robot(robot, theta_ref=th_ref, gamma=gamma, K_d=KD)
        tr = tj.simulate_closed_loop(robot, ctrl, ts, rate=RATE_HZ, tip_force=pulse, noise_std=noise, key=key)
        t = np.asarray(ts)
        th = np.degrees(np.asarray(tr.theta))
        y = 1e3 * np.asarray(tr.tip[:, 1])
        pre = (t >= t_on - 0.5) & (t < t_on)
        th0, y0 = th[pre].mean(), y[pre].mean()
        on = (t >= t_on) & (t < t_off)
        defl = th0 - th[on].min()
        dy = y0 - y[on].min()
        eq_f = tj.closed_loop_equilibrium(robot, ctrl, tip_force=force)
        pred = math.degrees(th_ref) - math.degrees(float(jnp.mean(eq_f.q)))
        pred_dy = 1e3 * (float(tj.tip_pose(robot, ctrl.q_ref)[1]) - float(tj.tip_pose(robot, eq_f.q)[1]))
        after = t >= t_off
        band = max(0.05 * defl, 3 * NOISE_DEG)
        outside = np.flatnonzero(np.abs(th[after] - th0) > band)
        rec = float(t[after][outside[-1] + 1] - t_off) if len(outside) and outside[-1] + 1 < after.sum() else (
            0.0 if not len(outside) else float("nan"))
        dist[gamma] = dict(t=t, th=th, y=y)
        rows.append(dict(scenario="pulse", gamma=gamma, tau2=0.0, K_d=KD, force_N=f_mag,
                         deflection_deg=defl, deflection_static_deg=pred, tip_dy_mm=dy, tip_dy_static_mm=pred_dy,
                         recovery_s=rec, penetration_mm=float("nan"), penetration_static_mm=float("nan"),
                         contact_force_N=float("nan"), contact_force_static_N=float("nan"),
                         theta_end_deg=float(th[-1]), steps=int(tr.num_steps), ok=bool(tr.ok)))

    # ------------------------------------------------------------ (b) foam block
    th_wall, th_tgt = math.radians(8.0), math.radians(10.0)
    y_wall = float(tj.tip_pose(robot, jnp.full((robot.n,), th_wall))[1])
    wall = tj.ContactForce(wall_point=[0.0, y_wall], normal=[0.0, -1.0], stiffness=200.0, damping=2.0)
    t_end_b = 4.0 if quick else 12.0
    ts_b = jnp.linspace(0.0, t_end_b, int(round(t_end_b * 50)) + 1)
    # the paper's gamma = 0.1 settles in ~10 s in the model: --quick uses 0.5 for the low gain
    g_lo = 0.5 if quick else 0.1
    variants = [(g_lo, 0.0), (5.0, 0.0)] if quick else [(g_lo, 0.0), (5.0, 0.0), (g_lo, 5.0), (5.0, 5.0)]
    foam = {}
    for gamma, tau2 in variants:
        ctrl = tj.Controller.for_robot(robot, theta_ref=th_tgt, gamma=gamma, K_d=KD, tau2=tau2)
        tr = tj.simulate_closed_loop(robot, ctrl, ts_b, rate=RATE_HZ, tip_force=wall, noise_std=noise, key=key)
        f = np.asarray(tj.tip_force_history(robot, wall, tr))
        pen = 1e3 * np.asarray(wall.penetration(tr.tip[:, :2]))
        t = np.asarray(ts_b)
        th = np.degrees(np.asarray(tr.theta))
        last = t >= t_end_b - 0.5
        f_s, pen_s, th_s = static_contact(robot, ctrl, wall)
        foam[(gamma, tau2)] = dict(t=t, th=th, pen=pen, f=np.linalg.norm(f, axis=1))
        rows.append(dict(scenario="foam", gamma=gamma, tau2=tau2, K_d=KD, force_N=float("nan"),
                         deflection_deg=float("nan"), deflection_static_deg=float("nan"), tip_dy_mm=float("nan"),
                         tip_dy_static_mm=float("nan"), recovery_s=float("nan"),
                         penetration_mm=float(pen[last].mean()), penetration_static_mm=1e3 * pen_s,
                         contact_force_N=float(np.linalg.norm(f, axis=1)[last].mean()), contact_force_static_N=f_s,
                         theta_end_deg=float(th[last].mean()), steps=int(tr.num_steps), ok=bool(tr.ok)))

    with (out / "scenarios.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in r.items()})
    pngs = _plots(out, dist, foam, (t_on, t_off), y_wall)
    md = _report(args, rows, f_mag, (t_on, t_off), y_wall, wall, pngs, time.time() - t_start)
    (out / "scenarios.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


def _plots(out, dist, foam, window, y_wall):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no PNGs (pip install -e '.[plot]')", file=sys.stderr)
        return []
    fig, axes = plt.subplots(2, 1, figsize=(6, 5.5), sharex=True)
    for g, s in dist.items():
        axes[0].plot(s["t"], s["th"], label=f"gamma = {g:g}")
        axes[1].plot(s["t"], s["y"], label=f"gamma = {g:g}")
    for a in axes:
        a.axvspan(*window, color="0.9")
    axes[0].set_ylabel("theta [deg]")
    axes[1].set_ylabel("tip y [mm]")
    axes[1].set_xlabel("t [s]")
    axes[0].legend(fontsize=8)
    axes[0].set_title("tip-force pulse (shaded: force on)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "disturbance.png", dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(3, 1, figsize=(6, 7.5), sharex=True)
    for (g, tau2), s in foam.items():
        lab = f"gamma = {g:g}, tau2* = {tau2:g} N"
        axes[0].plot(s["t"], s["th"], label=lab)
        axes[1].plot(s["t"], s["pen"], label=lab)
        axes[2].plot(s["t"], s["f"], label=lab)
    axes[0].set_ylabel("theta [deg]")
    axes[1].set_ylabel("penetration [mm]")
    axes[1].axhline(0.0, color="0.6", lw=0.8)
    axes[2].set_ylabel("contact force [N]")
    axes[2].set_xlabel("t [s]")
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"foam wall at y = {1e3 * y_wall:.1f} mm (tip at theta = 8 deg), target 10 deg", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "foam.png", dpi=100)
    plt.close(fig)
    return ["disturbance.png", "foam.png"]


def _report(args, rows, f_mag, window, y_wall, wall, pngs, elapsed):
    pulse = [r for r in rows if r["scenario"] == "pulse"]
    foam = [r for r in rows if r["scenario"] == "foam"]
    md = ["# Scenarios in simulation: tip-force pulse and foam contact", "",
          f"Command: `python experiments/scenarios.py{' --quick' if args.quick else ''}` ({elapsed:.1f} s). "
          f"Plant = controller model = `Robot.paper()`, K_d = {KD:g}, {RATE_HZ:g} Hz sampled-data loop, "
          f"{NOISE_DEG} deg noise, diffrax Kvaerno5.", "",
          f"## (a) Tip-force pulse: (0, -{f_mag:g}) N on for {window[0]:g} <= t < {window[1]:g} s, theta* = 5 deg", "",
          C.md_table(["gamma", "deflection [deg]", "static prediction [deg]", "tip dy [mm]", "static dy [mm]",
                      "recovery [s]", "theta end [deg]", "solver steps"],
                     [[r["gamma"], r["deflection_deg"], r["deflection_static_deg"], r["tip_dy_mm"],
                       r["tip_dy_static_mm"], r["recovery_s"], r["theta_end_deg"], r["steps"]] for r in pulse]), "",
          "Recovery = time after the force is removed until theta stays within max(5 % of the deflection, "
          f"3 x noise) of its pre-pulse value. The static prediction is the closed-loop equilibrium under the "
          "same constant force (the deflection reached if the pulse lasted long enough).", "",
          f"## (b) Foam block: wall y = {1e3 * y_wall:.2f} mm, k = {float(wall.stiffness):g} N/m, "
          f"d = {float(wall.damping):g} N s/m; target 10 deg beyond it", "",
          C.md_table(["gamma", "tau2* [N]", "penetration [mm]", "static [mm]", "contact force [N]", "static [N]",
                      "theta at rest [deg]", "solver steps"],
                     [[r["gamma"], r["tau2"], r["penetration_mm"], r["penetration_static_mm"], r["contact_force_N"],
                       r["contact_force_static_N"], r["theta_end_deg"], r["steps"]] for r in foam]), "",
          "Simulated values are means over the last 0.5 s; 'static' is an independent root find: the force F with "
          "F = k * penetration(q_eq(F n)), q_eq the closed-loop equilibrium under a constant tip force.", "",
          "Reading: a higher gamma gives a stiffer closed loop: a smaller deflection under the same pulse and a "
          "deeper push into the foam with a larger contact force (the robot 'passes' the obstruction, as in the "
          "paper's gamma = 5 run); tau2* changes the tip stiffness only through the open-loop stiffening term, "
          "which the table shows is small next to gamma here. What the simulation cannot show: the hardware's "
          "friction and the foam's own hysteresis; the paper's 'position fluctuations' at gamma = 0.1 are not "
          "reproduced by this noise-only model.", ""]
    md += ["Figures: " + ", ".join(f"`{p}`" for p in pngs) if pngs else "(no figures: matplotlib missing)", ""]
    return md


if __name__ == "__main__":
    sys.exit(main())
