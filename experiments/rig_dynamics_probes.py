"""Probes of the kept rig model's dynamics against the runs (issue 11, sessions 19 and 22).

The kept structure's closed loops, simulated as the runs ran them, leave K_d = 5, 10 (a slow
mode) and gamma <= 0.1 (a 6 Hz cycle) unsettled where the robot settled. This script fits the
kept structure as ``experiments/rig_model.py`` does (every bundled experiment, theta from the tip
position, the drives' lag and the links' damping from the runs' trajectories) and measures:

A. **The approach, and the released cable's authority near rest.** Each run's recorded
   commands replayed through the model (``replay_runs``), against the recorded theta, by time
   window. Then, for the K_d >= 5 runs, whose released cable (the antagonist) was paid out
   during the rise and reeled back in over 2-4 s while the pulling cable stood still: the
   measured change of theta over that reel-in against the model's, and the authority it implies
   (deg per mm of the antagonist's length, the pulling cable's small change removed with the
   model's own sensitivity) beside the model's local sensitivity at rest. With the read-back
   law's reversed damping term (a positive velocity feedback through the antagonist's command)
   the quasi-static loop is unstable when b = S_antagonist * dL_antagonist/dv exceeds the
   velocity filter's time constant: b is printed per K_d for both sensitivities.
B. **The joints' friction in the dynamics** (:attr:`tendon_jax.RigPlant.friction_range`, the
   elastoplastic stop operator whose small-displacement stiffness is the kept model's
   sigma (u1 + u2)): for a few pre-sliding ranges z_c, the drives' lag and the links' damping
   refitted from the replays, the replays' rms error and steady-state errors, the closed
   loops as run, and Table 1's 36 cells (the paper's text, never fitted) simulated as run.
C. **z_c chosen without the run it predicts**: leave one bundled run out, choose z_c by the other
   runs' closed loops as run, and ask whether the held-out run settles with it.
D. **The recorded commands' time alignment** (session 22): each command applied k samples before
   its time stamp (the replays lag the measured rise and the drives' lag sits at its bound). For
   each k, the lag and damping refitted from the runs' replays; then leave one run out: each fold
   refits them on the other runs at every k, chooses k by those runs' replay RMSE, and predicts
   the held-out run's replay; with the closed loops as run of each k's refit (the read-back delay).
   Adopted in session 23 (``tendon_jax.fit_rig_loop_dynamics``): parts A-C probe the model with it.
E. **A sub-sample lead** (session 24): the lead of part D at quarter samples. Each run replayed
   on a grid four times finer (the commands held, the kept rig's ROS2 steps per sample unchanged,
   theta compared at the run's own samples), the lag and damping refitted at each lead (scipy's
   bounded least squares from three starts): whether a lead between the integers, a loop delay of
   a fraction of a period, replays the runs better than the integer lead kept.

Nothing here changes the library or selects a model; it prints one line per number and writes
``dynamics_probes.md`` into ``--out``.

    python experiments/rig_dynamics_probes.py [--out DIR] [--ranges 0,1e-4,2e-4,3e-4,5e-4,1e-3]
        [--shifts 0,1,2] [--leads 1,1.5,2,2.5,3] [--parts ABCDE]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

#: probe E's sub-intervals per sample (leads in quarter samples)
SUBSAMPLES = 4
#: time windows [s] of the approach table
WINDOWS = ((0.2, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 2.5), (2.5, 3.0), (4.0, 8.0))


def _not_shorter(lead, runs) -> bool:
    # True when ``lead`` samples is not shorter than the shortest run
    return lead >= min(len(r.t) for r in runs)


def _window_mean(t, x, a, b):
    import numpy as np

    w = (t >= a) & (t < b)
    return float(np.mean(x[w]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE / "out" / "rig_dynamics_probes"), help="output folder")
    ap.add_argument("--ranges", default="0,1e-4,2e-4,3e-4,5e-4,1e-3",
                    help="probe B's pre-sliding ranges z_c [rad], comma-separated (default: %(default)s)")
    ap.add_argument("--shifts", default="0,1,2",
                    help="probe D's command time shifts [samples, >= 0], comma-separated (default: %(default)s)")
    ap.add_argument("--leads", default="1,1.5,2,2.5,3",
                    help="probe E's command leads [samples, multiples of 0.25, >= 0], comma-separated (default: %(default)s)")
    ap.add_argument("--parts", default="ABCDE", help="which probes to run (default: %(default)s; C needs B)")
    ap.add_argument("--transients", choices=("on", "off"), default="on",
                    help="fit the statics with the runs' slow transient samples too, as identify does by default "
                         "since session 24 (off: the model the probes measured in sessions 19-24; default: %(default)s)")
    args = ap.parse_args(argv)
    parts = set(args.parts.upper())
    if not parts or not parts <= set("ABCDE"):
        ap.error(f"--parts: expected letters from ABCDE, got {args.parts!r}")
    if "C" in parts and "B" not in parts:
        ap.error("--parts: C (z_c chosen by leave-one-run-out) needs B (the z_c scan it chooses from)")
    try:
        shifts = [int(x) for x in args.shifts.split(",")]
    except ValueError:
        ap.error(f"--shifts: expected comma-separated integers [samples], got {args.shifts!r}")
    if any(k < 0 for k in shifts) or 0 not in shifts:
        ap.error(f"--shifts: every shift must be >= 0 and 0 must be among them, got {args.shifts!r}")
    try:
        fine_leads = [float(x) for x in args.leads.split(",")]
    except ValueError:
        ap.error(f"--leads: expected comma-separated numbers [samples], got {args.leads!r}")
    if any(not (math.isfinite(k) and k >= 0 and float(k * SUBSAMPLES).is_integer()) for k in fine_leads):
        ap.error(f"--leads: every lead must be >= 0 and a multiple of {1 / SUBSAMPLES:g} sample, got {args.leads!r}")
    try:
        ranges = [float(x) for x in args.ranges.split(",")]
    except ValueError:
        ap.error(f"--ranges: expected comma-separated numbers [rad], got {args.ranges!r}")
    if any(not (math.isfinite(z) and z >= 0) for z in ranges):
        ap.error(f"--ranges: every range must be a finite number >= 0 [rad], got {args.ranges!r}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import tendon_jax as tj
    from experiments._common import DATA, load_runs, transients_lead_warning
    from tendon_jax import _rig, _rig_identify as ri

    lines: list[str] = []

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    runs = load_runs()
    if "E" in parts and _not_shorter(max(fine_leads), runs):
        ap.error(f"--leads: {max(fine_leads):g} samples is not shorter than the shortest run")
    if "D" in parts and _not_shorter(max(shifts), runs):
        ap.error(f"--shifts: {max(shifts)} samples is not shorter than the shortest run "
                 f"({min(len(r.t) for r in runs)} samples)")
    data = tj.load_rig_data(runs, calibration_dir=DATA, open_loop=DATA / "openloop_stiffness_vs_mu.csv",
                            closed_loop=[(DATA / "closedloop_stiffness_vs_gamma_8deg.csv", 8.0)], tip_reading="position",
                            transients=args.transients == "on")
    fit = tj.fit_rig(data, ri.DEFAULT_STRUCTURE)
    command = data.command
    # the kept model as identify makes it (session 23): the commands' lead chosen with the lag and
    # damping, the loop's delay the read-back's minus it
    rig, est, dyn = ri.fit_rig_loop_dynamics(fit.rig, runs, data.estimator)
    warn = transients_lead_warning(data, dyn, "these probes do")
    say("# Probes of the kept rig model's dynamics")
    say()
    say(f"Kept structure ({ri.DEFAULT_STRUCTURE.label}), theta from the tip position; drives' lag "
        f"{dyn['motor_lag_s'] * 1e3:.1f} ms, link damping {dyn['damping']:.3f} N m s/rad, each recorded command applied "
        f"{rig.command_lead} sample(s) before its stamp, replay RMSE {dyn['replay_rmse_deg']:.3f} deg; the read-back "
        f"law: damping term {float(est.damping_scale):+.3f} K_d on a {float(est.velocity_filter):.2f} s filtered "
        f"velocity, {est.delay} period(s) of loop delay ({data.estimator.delay} as read back). "
        + (f"Statics fitted with the runs' {len(data.tr_theta)} slow transient samples, each paired with the command in "
           f"effect (lead {data.command_lead}; `--transients on`, identify's default since session 24). "
           if len(data.tr_theta) else "Statics fitted without the runs' transients "
           + ("(`--transients off`). " if args.transients == "off" else "(the runs have no slow transient samples). "))
        + "Parts A-C probe this model; part D measures the lead itself (sessions 22-23), from the statics' fit.")
    if warn:
        say()
        say(warn)

    # --- A. the approach
    if "A" in parts:
        _part_a(say, ri, runs, rig, fit, est, command, np, math, jnp, _rig)
    if "B" in parts:
        _parts_bc(say, ri, tj, runs, rig, est, command, ranges, np, math, dataclasses, "C" in parts)
    if "D" in parts:
        _part_d(say, ri, runs, fit, data.estimator, command, shifts, np, math)
    if "E" in parts:
        _part_e(say, ri, tj, runs, rig, data.estimator, fine_leads, np, math, jnp)
    say()
    say(f"({time.perf_counter() - t_start:.1f} s)")
    (out / "dynamics_probes.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'dynamics_probes.md'}")
    return 0


def _part_a(say, ri, runs, rig, fit, est, command, np, math, jnp, _rig):
    import jax
    say()
    say("## A. The approach: replayed minus measured theta [deg], by window")
    say()
    say("| run | " + " | ".join(f"{a:g}-{b:g} s" for a, b in WINDOWS) + " |")
    say("|---|" + "---|" * len(WINDOWS))
    pred = ri.replay_runs(rig, runs, est.tip_reading)
    for r, p in zip(runs, pred):
        t, th = np.asarray(r.t), np.asarray(r.theta)
        cells = [f"{math.degrees(_window_mean(t, p, a, b) - _window_mean(t, th, a, b)):+.3f}" for a, b in WINDOWS]
        say(f"| {r.name.replace('regulation_', '')} | " + " | ".join(cells) + " |")

    say()
    say("The K_d >= 5 runs' reel-in: the antagonist (data L1) reeled in from a window to the 4-8 s rest, the pulling "
        "cable (data L2) nearly still.")
    say()
    say("| run | from | dL antagonist [mm] | dL puller [mm] | measured dtheta [deg] | model dtheta [deg] | "
        "implied authority [deg/mm] | model's at rest [deg/mm] |")
    say("|---|---|---|---|---|---|---|---|")

    def sensitivities(L_model):
        # d theta / d L_j at the statics [deg/mm], model labels (cable 1 pulls, cable 2 = data L1)
        L = jnp.asarray(L_model)
        f = lambda LL: _rig.static_theta(rig, LL, 0.08)  # noqa: E731
        return np.degrees(np.asarray(jax.jacfwd(f)(L))) * 1e-3

    implied_all, model_s = [], None
    for r, p in zip(runs, pred):
        g = ri.gains_as_run(r.name)
        if g is None or g[2] < 5:
            continue
        t, th = np.asarray(r.t), np.asarray(r.theta)
        L = np.asarray(r.lengths)  # data labels: [:, 0] = L1 (antagonist), [:, 1] = L2 (puller)
        rest = [_window_mean(t, L[:, j], 4.0, 8.0) for j in (0, 1)]
        s = sensitivities(np.array([rest[1], rest[0]]))  # (puller, antagonist)
        model_s = s
        for a, b in ((2.0, 2.5), (2.5, 3.0)):
            dla = (rest[0] - _window_mean(t, L[:, 0], a, b)) * 1e3
            dlp = (rest[1] - _window_mean(t, L[:, 1], a, b)) * 1e3
            dth_m = math.degrees(_window_mean(t, th, 4.0, 8.0) - _window_mean(t, th, a, b))
            dth_p = math.degrees(_window_mean(t, p, 4.0, 8.0) - _window_mean(t, p, a, b))
            implied = (dth_m - s[0] * dlp) / dla
            implied_all.append(implied)
            say(f"| {r.name.replace('regulation_', '')} | {a:g}-{b:g} s | {dla:+.2f} | {dlp:+.3f} | {dth_m:+.4f} | "
                f"{dth_p:+.4f} | {implied:+.3f} | {s[1]:+.3f} |")

    # what the runs' steady states say about the same sensitivities: theta at rest against the
    # commands at rest across the 5-deg runs (both cables' commands move together between runs)
    rest = []
    for r in runs:
        g = ri.gains_as_run(r.name)
        if g is None or abs(g[0] - 5.0) > 1e-9:
            continue
        t, L = np.asarray(r.t), np.asarray(r.lengths)
        rest.append((_window_mean(t, L[:, 1], 4.0, 8.0) * 1e3, _window_mean(t, L[:, 0], 4.0, 8.0) * 1e3,
                     math.degrees(_window_mean(t, np.asarray(r.theta), 4.0, 8.0))))
    if len(rest) >= 4 and model_s is not None:
        x = np.asarray(rest)
        y = x[:, 2]
        def rms(e):
            return float(np.sqrt(np.mean(np.square(e))))
        dl = x[:, :2] - x[:, :2].mean(axis=0)
        model_pred = y.mean() + dl @ model_s
        A = np.column_stack([np.ones(len(y)), dl])
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        say()
        say(f"The {len(y)} 5-deg runs at rest (4-8 s): commands spread by {np.ptp(x[:, 0]):.2f} mm (puller) and "
            f"{np.ptp(x[:, 1]):.2f} mm (antagonist), correlation {np.corrcoef(x[:, 0], x[:, 1])[0, 1]:.2f}; theta "
            f"about a constant: rms {rms(y - y.mean()):.4f} deg; with the model's sensitivities "
            f"({model_s[0]:+.3f}, {model_s[1]:+.3f} deg/mm): rms {rms(y - model_pred):.4f} deg; least squares "
            f"({coef[1]:+.3f}, {coef[2]:+.3f} deg/mm, 3 parameters on {len(y)} runs): rms {rms(y - A @ coef):.4f} deg. "
            "The steady states do not tell the antagonist's authority apart from none; the reel-in does.")

    # the slow mode's criterion: b = S_antagonist * dL_antagonist/dv against the velocity filter
    th5 = math.radians(4.95)
    tau_f = float(est.velocity_filter)
    say()
    if model_s is not None and implied_all:
        s_meas = float(np.median(implied_all))
        say(f"Slow-mode criterion (quasi-static loop, reversed damping: unstable when b > the velocity filter's "
            f"{tau_f:.2f} s), b = S_antagonist x dL_antagonist/dv at 5 deg:")
        say()
        say("| K_d | dL_antagonist/dv [mm per deg/s] | b, model's S [s] | b, the runs' S [s] |")
        say("|---|---|---|---|")
        for kd in (1.0, 5.0, 10.0):
            ctrl = ri.paper_controller(math.radians(5.0), 1.0, kd, n=rig.n)

            def lengths_at(v):
                u = _rig.as_run_law(ctrl, th5, v, est).u
                u_t = _rig.as_run_law(ctrl, th5, 0.0, est).u[..., 0]
                return command.lengths(u, u_taut=None if est.taut_damping else u_t)

            dldv = float(jax.jacfwd(lengths_at)(jnp.asarray(0.0))[1]) * 1e3 * math.radians(1.0)
            say(f"| {kd:g} | {dldv:.3f} | {model_s[1] * dldv:.3f} | {s_meas * dldv:.3f} |")
        say()
        say(f"(the runs' S: the median implied authority above, {s_meas:+.3f} deg/mm, against the model's "
            f"{model_s[1]:+.3f} deg/mm at rest)")



def _parts_bc(say, ri, tj, runs, rig, est, command, ranges, np, math, dataclasses, with_c):
    import jax
    import jax.numpy as jnp

    from experiments._common import DATA
    # --- B. the joints' friction in the dynamics
    # Table 1's 36 cells (the paper's text, never fitted: theta* = 5, 10, 15 deg x gamma x K_d), each
    # simulated as run from rest: a cell settles like the robot when its 4-8 s std is <= 0.1 deg and
    # its mean within 0.5 deg of the cell's reported RMS of theta (about its mean); the robot's own
    # [min, max] over 4-8 s spans under 0.4 deg in 32 of the 36 cells
    tab = np.genfromtxt(DATA / "paper_text" / "table1_steady_states.csv", delimiter=",", names=True)
    cells = [(float(a), float(g), float(k), float(m)) for a, g, k, m in
             zip(tab["theta_ref_deg"], tab["gamma"], tab["K_d"], tab["rms_deg"])]
    rate = ri.runs_rate(runs)
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[ri.paper_controller(math.radians(a), g, k, n=rig.n)
                                                              for a, g, k, _ in cells])

    # from rest where the bundled runs' logs began (their first recorded command, model labels), as
    # closed_loop_behaviour starts the bundled loops
    first = jnp.asarray(ri.runs_start(runs))

    @jax.jit
    def table1_loops(rg, cs):
        return jax.vmap(lambda c: tj.rig_closed_loop(rg, c, command, 11.0, rate, noise_std=math.radians(0.02),
                                                     estimator=est, lengths0=first).theta)(cs)

    def table1_settle(rg):
        th = np.degrees(np.asarray(table1_loops(rg, batch)))
        t = np.arange(th.shape[1]) / rate
        w = (t >= 4.0) & (t <= 8.0)
        ok = [bool(np.all(np.isfinite(x)) and np.std(x[w]) <= ri.SETTLE_STD_DEG and abs(np.mean(x[w]) - c[3]) <= ri.SETTLE_ERR_DEG)
              for x, c in zip(th, cells)]
        fails = [f"{c[0]:g}/{c[1]:g}/{c[2]:g}" for c, o in zip(cells, ok) if not o]
        return sum(ok), fails

    say()
    say("## B. The joints' friction in the dynamics (friction_range z_c)")
    say()
    say("Table 1's cells: the paper's 36 closed-loop runs (theta* / gamma / K_d), never fitted, each simulated as run "
        "from rest at the bundled runs' first command; a cell settles like the robot with a 4-8 s std <= 0.1 deg and a mean within 0.5 deg of the "
        "reported one (the robot's own [min, max] over 4-8 s spans under 0.4 deg in 32 of the 36 cells).")
    say()
    say("| z_c [rad] | lag [ms] | damping [N m s/rad] | replay RMSE [deg] | replay ss error rms / max [deg] | "
        "closed loops that settle | unsettled (4-8 s std, ss minus measured [deg]) | Table 1's cells that settle | "
        "Table 1's cells that do not |")
    say("|---|---|---|---|---|---|---|---|---|")
    per_range = {}  # z_c -> each bundled run's closed loop as run (for C)
    for z_c in ranges:
        rz = dataclasses.replace(rig, friction_range=z_c)  # a static field: one program per value
        rz, dz = ri.fit_rig_dynamics(rz, runs, tip_reading=est.tip_reading)  # at the kept lead
        pz = ri.replay_runs(rz, runs, est.tip_reading)
        err = np.concatenate([x - np.asarray(r.theta) for x, r in zip(pz, runs)])
        sse = [math.degrees(_window_mean(np.asarray(r.t), x, 4.0, 8.0) - _window_mean(np.asarray(r.t), np.asarray(r.theta), 4.0, 8.0))
               for x, r in zip(pz, runs)]
        b = ri.closed_loop_behaviour(rz, runs, command, est)
        uns = ", ".join(f"{x['run'].replace('regulation_', '')} ({x['std_deg']:.3f}, {x['ss_deg'] - x['measured_ss_deg']:+.3f})"
                        for x in b["runs"] if not x["settled"])
        per_range[z_c] = b["runs"]
        n_t1, t1_fails = table1_settle(rz)
        say(f"| {z_c:g} | {dz['motor_lag_s'] * 1e3:.1f} | {dz['damping']:.3f} | {math.degrees(math.sqrt(np.mean(err ** 2))):.4f} | "
            f"{math.sqrt(np.mean(np.square(sse))):.3f} / {max(map(abs, sse)):.3f} | {b['settled']}/{b['of']} | {uns or '-'} | "
            f"{n_t1}/{len(cells)} | {', '.join(t1_fails) or '-'} |")
    # --- C. z_c chosen without the run it predicts: leave one run out over the bundled closed loops
    if with_c and len(ranges) > 1:
        say()
        say("## C. z_c chosen by leave-one-run-out over the bundled closed loops")
        say()
        say("Each fold chooses z_c from the other runs' closed loops as run (the most that settle like the robot, "
            "then the smallest mean |steady-state error| of those that settle, then the smaller z_c) and predicts the "
            "held-out run with it. The statics, the lag and the damping are each z_c's fit to all nine runs (part B; "
            "the replays leave the lag and damping nearly unchanged): only z_c is chosen without the held-out run.")
        say()
        z0 = min(ranges)
        say(f"| held-out run | z_c chosen [rad] | held-out run settles (std, ss minus measured [deg]) | with z_c = {z0:g} |")
        say("|---|---|---|---|")
        names = [x["run"] for x in per_range[ranges[0]]]
        n_ok = n_ok0 = 0
        chosen = []
        for i, nm in enumerate(names):
            def score(z):
                rows = [x for j, x in enumerate(per_range[z]) if j != i]
                # the steady-state error of the runs that settle (an oscillating loop's mean is no steady state)
                errs = [abs(x["ss_deg"] - x["measured_ss_deg"]) for x in rows if x["settled"]]
                return (-sum(x["settled"] for x in rows), float(np.mean(errs)) if errs else math.inf, z)
            z = min(ranges, key=score)
            chosen.append(z)
            x, x0 = per_range[z][i], per_range[z0][i]
            n_ok += x["settled"]
            n_ok0 += x0["settled"]
            say(f"| {nm.replace('regulation_', '')} | {z:g} | {'yes' if x['settled'] else 'no'} ({x['std_deg']:.3f}, "
                f"{x['ss_deg'] - x['measured_ss_deg']:+.3f}) | {'yes' if x0['settled'] else 'no'} ({x0['std_deg']:.3f}, "
                f"{x0['ss_deg'] - x0['measured_ss_deg']:+.3f}) |")
        say()
        say(f"Held out: {n_ok} of {len(names)} runs settle like the robot with the z_c their folds chose "
            f"(chosen: {', '.join(f'{z:g}' for z in sorted(set(chosen)))}), {n_ok0} with z_c = {z0:g}.")


def _part_d(say, ri, runs, fit, est, command, shifts, np, math):
    # --- D. the recorded commands' time alignment, chosen without the run it predicts
    def rmse_deg(rg, rs):
        pred = ri.replay_runs(rg, rs, est.tip_reading)
        return [math.degrees(math.sqrt(float(np.mean((p - np.asarray(r.theta)) ** 2)))) for p, r in zip(pred, rs)]

    def refit(rs, k):  # the lag and damping at lead k (RigPlant.command_lead: the replays start at the
        # first command as stamped, where the drives stood before the log)
        return ri.fit_rig_dynamics(fit.rig, rs, tip_reading=est.tip_reading, leads=(k,))

    say()
    say("## D. The recorded commands' time alignment (each command applied k samples before its stamp)")
    say()
    say("Each k: the drives' lag and the links' damping refitted from all nine runs' replays (`fit_rig_dynamics`), "
        "the statics the kept fit's; the closed loops as run with that rig and the read-back law, its delay the "
        "read-back's minus k (a log that stamps each command k periods late; n/a where k exceeds the read-back).")
    say()
    say("The statics (the kept fit) saw every run's steady state, so the held-out replay errors below are held out "
        "in their dynamics (lag, damping, k) only: the comparison between the k is fair, their absolute level "
        "partly in sample.")
    say()
    say("| k | lag [ms] | damping [N m s/rad] | replay RMSE [deg] | rise (0.2-1.5 s) rms [deg] | per run [deg] | "
        "loop delay [periods] | closed loops that settle |")
    say("|---|---|---|---|---|---|---|---|")
    for k in shifts:
        rg, dk = refit(runs, k)
        pred = ri.replay_runs(rg, runs, est.tip_reading)
        err = [np.degrees(p - np.asarray(r.theta)) for p, r in zip(pred, runs)]
        rise = math.sqrt(float(np.mean(np.concatenate([e[(np.asarray(r.t) > 0.2) & (np.asarray(r.t) < 1.5)] ** 2
                                                         for e, r in zip(err, runs)]))))
        per = ", ".join(f"{math.sqrt(float(np.mean(e ** 2))):.3f}" for e in err)
        if k <= est.delay:
            b = ri.closed_loop_behaviour(rg, runs, command, dataclasses.replace(est, delay=est.delay - k))
            loops = f"{est.delay - k} | {b['settled']}/{b['of']}"
        else:
            loops = "n/a | n/a"
        say(f"| {k} | {dk['motor_lag_s'] * 1e3:.1f} | {dk['damping']:.3f} | {dk['replay_rmse_deg']:.4f} | {rise:.3f} | "
            f"{per} | {loops} |")
    say()
    say("Leave one run out: each fold refits the lag and damping on the other eight runs at every k, chooses the k of "
        "their lowest replay RMSE, and replays the held-out run (its own commands, led by that k).")
    say()
    say("| held-out run | k chosen | held-out replay RMSE [deg] | with k = 0 |")
    say("|---|---|---|---|")
    held, held0, chosen = [], [], []
    for i, r in enumerate(runs):
        rest = [x for j, x in enumerate(runs) if j != i]
        trial = {}
        for k in shifts:
            rg, dk = refit(rest, k)
            trial[k] = (dk["replay_rmse_deg"], rmse_deg(rg, [r])[0])
        k = min(shifts, key=lambda kk: (trial[kk][0], kk))
        chosen.append(k)
        held.append(trial[k][1])
        held0.append(trial[0][1])
        say(f"| {r.name.replace('regulation_', '')} | {k} | {trial[k][1]:.3f} | {trial[0][1]:.3f} |")
    say()
    rms = lambda xs: math.sqrt(float(np.mean(np.square(xs))))  # noqa: E731
    say(f"Held out: replay RMSE {rms(held):.4f} deg over the nine folds with the k they chose "
        f"(chosen: {', '.join(str(k) for k in sorted(set(chosen)))}), {rms(held0):.4f} deg with k = 0; "
        f"lower in {sum(a < b - 1e-12 for a, b in zip(held, held0))} of {len(runs)} runs.")


def _part_e(say, ri, tj, runs, rig, read_back, leads, np, math, jnp):
    # --- E. a lead between the integers: the replays on a grid SUBSAMPLES times finer
    import equinox as eqx
    import jax
    from scipy.optimize import least_squares

    U = SUBSAMPLES
    if rig.substeps % U:
        say(f"E skipped: the kept rig's {rig.substeps} ROS2 steps per sample do not split into {U} sub-intervals")
        return
    dt = rig.motor_lag.dtype
    t, cmds, theta, mask = (np.asarray(x) for x in ri._replay_arrays(runs, dt))
    rest = cmds[:, 0]  # the drives and the robot at rest at each run's first command as stamped
    h = np.diff(t, axis=1, append=t[:, -1:])
    t_fine = (t[:, :, None] + h[:, :, None] * np.arange(U) / U).reshape(t.shape[0], -1)
    cmds_fine = np.repeat(cmds, U, axis=1)  # each command held over its sample's sub-intervals
    fine = dataclasses.replace(rig, command_lead=0, substeps=rig.substeps // U)
    n_obs = float(mask.sum())

    @jax.jit
    def res_fine(x, cm):
        rg = eqx.tree_at(lambda r: (r.motor_lag, r.robot.damping), fine,
                         (jnp.exp(x[0]), jnp.exp(x[1]) * jnp.ones_like(fine.robot.damping)))
        th = jax.vmap(lambda tt, cc, rr: tj.rig_replay(rg, tt, cc, tip_reading=read_back.tip_reading,
                                                        rest_command=rr).theta)(t_fine, cm, rest)
        return (mask * (th[:, ::U] - theta)).ravel()

    period = float(np.median(np.diff(t[0])))
    x0 = np.log([float(rig.motor_lag), float(jnp.mean(rig.robot.damping))])
    lo, hi = np.log([0.005, 0.003]), np.log([0.5, 3.0])  # fit_rig_dynamics' default bounds
    say()
    say(f"## E. A sub-sample lead ({U} sub-intervals per sample)")
    say()
    say(f"Each lead: every run's commands held over {U} sub-intervals per sample and applied that many samples before "
        f"their stamps, the kept rig's {rig.substeps} ROS2 steps per sample, theta compared at the runs' own samples; the "
        "drives' lag and the links' damping refitted (scipy's bounded least squares, from the kept fit's values and two "
        "more starts, inside `fit_rig_dynamics`' bounds). The kept lead is "
        f"{rig.command_lead}, the read-back delay {read_back.delay}: a lead above it would be a command applied before "
        f"the measurement that made it. The delay column: lead x the period ({period * 1e3:.1f} ms) minus the lag, how "
        "far ahead of its stamp a command's response is centred.")
    say()
    say("| lead [samples] | lag [ms] | damping [N m s/rad] | replay RMSE [deg] | lead x period - lag [ms] | loop delay [periods] |")
    say("|---|---|---|---|---|---|")
    rows = []
    for k in leads:
        cm = jnp.asarray(tj.lead_commands(jnp.asarray(cmds_fine), int(round(k * U))))
        fn = lambda x: np.asarray(res_fine(jnp.asarray(x), cm))  # noqa: E731
        best = None
        for start in (x0, np.log([0.005, 0.9]), np.log([0.08, 0.5])):
            s = least_squares(fn, np.clip(start, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), diff_step=1e-3, max_nfev=40)
            if best is None or s.cost < best.cost:
                best = s
        lag, d = (math.exp(v) for v in best.x)
        rmse = math.degrees(math.sqrt(2 * best.cost / n_obs))
        rows.append((k, rmse, lag))
        loop = read_back.delay - k
        say(f"| {k:g} | {lag * 1e3:.1f} | {d:.3f} | {rmse:.4f} | {(k * period - lag) * 1e3:.1f} | "
            f"{loop:g}" + (" (acausal)" if loop < 0 else "") + " |")
    say()
    causal = [r for r in rows if r[0] <= read_back.delay]
    if causal:
        kb = min(causal, key=lambda r: r[1])
        say(f"Lowest replay RMSE within the causal bound: {kb[1]:.4f} deg at lead {kb[0]:g}"
            + (f"; beyond it: {min(r[1] for r in rows if r[0] > read_back.delay):.4f} deg" if len(causal) < len(rows) else "")
            + ". Where the lag is off its bound, lead and lag trade: the replays fix their difference (the column above), "
            "not their split.")


if __name__ == "__main__":
    raise SystemExit(main())
