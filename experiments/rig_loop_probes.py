"""Probes of the kept rig model's closed loop at large K_d (issue 11): five explanations, measured.

The kept structure's closed loops, simulated as the runs ran them, leave K_d = 5, 10 unstable
where the robot settled (``experiments/rig_model.py``, the README's rig section). This script
measures five candidate explanations on the bundled data and prints one line per number:

1. **The drives' speed.** Each run's recorded commanded lengths move at most ~30 mm/s on the
   released cable, while the law (the controller read back from the runs, evaluated on the
   recorded theta) asks for more. Printed: per run and cable, the recorded and the law's
   largest rate after the start-up step; the recorded commands' mean gap from the law's over
   the start (to 0.3 s) and the rise (0.3-1.5 s), and their spread at rest. Then the kept
   model's closed loops with the command slew-limited: the released cable's at the recorded
   ceiling, both cables' at it, the released cable's at 10 mm/s.
2. **The taut cable alone.** With the antagonist paid out (as in the K_d = 10 run's first two
   seconds) the law's taut-cable command and the rig's statics close a loop of their own:
   printed, its static gain at a few states, and the robot's passive stiffness per joint
   alpha2 + n alpha1 cos(n theta) (negative: the straight robot buckles without its cables).
3. **The controller read-back's other readings.** The kept rig's closed loops with each
   (delay, velocity filter) candidate that :func:`tendon_jax.fit_rig_controller` weighed.
4. **A robot that rests straight.** The kept structure refitted with alpha2 + n alpha1 >= 1
   N m/rad (a barrier residual beside the fit's own): its fit, 8/10-deg stiffness, Table 1 and
   closed loops (not with ``--quick``; printed last).
5. **The loop linearised.** The Jacobian of one control period (controller, drives, mechanics)
   at the settled 5-deg state: its spectral radius and that mode's frequency for several gains,
   for the kept rig and with a slower drive (20, 50 ms) or 3x the link damping, each of these
   also with its replay RMSE and its closed loops as run.

Probes 1 and 4 replace library internals for their duration only (``_rig.control_period``, the
fit's residuals ``_rig_identify._weighted_residuals``); nothing here changes the library.

    python experiments/rig_loop_probes.py [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


@contextlib.contextmanager
def _replaced(module, name, value):
    # the library's compiled programs are kept per process by name and shapes
    # (tendon_jax._cli_cache._LOADED): dropped on the way in and out, so that neither the replaced
    # nor the original function is served by the other's program (the command line's on-disk
    # programs are keyed by the source, which does not see the replacement: never on here)
    from tendon_jax import _cli_cache

    assert not _cli_cache._CLI_CACHE_ON[0], "the command line's program cache must be off for these probes"
    old = getattr(module, name)
    _cli_cache._LOADED.clear()
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, old)
        _cli_cache._LOADED.clear()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="probes 1-3 only (no refit)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    import jax

    jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    import tendon_jax as tj
    from experiments._common import DATA, load_runs
    from experiments.rig_model import external_validation
    from tendon_jax import _rig, _rig_identify as ri

    runs = load_runs()
    # theta read by tip angle: the reading these probes were measured with (session 15; the kept
    # model reads it by tip position since session 18, see the README's rig section)
    data = tj.load_rig_data(runs, calibration_dir=DATA, open_loop=DATA / "openloop_stiffness_vs_mu.csv",
                            closed_loop=[(DATA / "closedloop_stiffness_vs_gamma_8deg.csv", 8.0)], tip_reading="angle")
    fit = tj.fit_rig(data, ri.DEFAULT_STRUCTURE)
    rig, _ = ri.fit_rig_dynamics(fit.rig, runs)
    est, command = data.estimator, data.command

    def rise(t, x, ss):  # first time at 90 % of the steady state [s]
        hit = np.asarray(x) >= 0.9 * ss
        return float(np.asarray(t)[np.argmax(hit)]) if np.isfinite(ss) and hit.any() else math.nan

    measured_rise = {r.name: rise(r.t, r.theta_deg, float(r.theta_deg[(r.t >= 4) & (r.t <= 8)].mean())) for r in runs}

    def behaviour(r, label):
        b = ri.closed_loop_behaviour(r, runs, command, est, traces=True)
        tr = b["traces"]
        cells = ", ".join(f"{x['run'].replace('regulation_', '')} {x['ss_deg']:.2f}+-{x['std_deg']:.3f} rise "
                          f"{rise(tr['t_s'], th, x['ss_deg']):.2f} s (robot {measured_rise[x['run']]:.2f})"
                          for x, th in zip(b["runs"], tr["theta_deg"]))
        print(f"  {label}: {b['settled']}/{b['of']} settle like the robot; gamma 10 std {b['gamma10_std_last_3s_deg']:.4f} deg;"
              f" 4-8 s mean+-std [deg]: {cells}")
        return b

    # --- 1. the drives' speed: recorded command rates against the law's
    d = est.delay
    period_step = eqx.filter_jit(_rig.control_period)
    print("1. commanded-length rates [mm/s], recorded / the read-back law on the recorded theta (the largest after the "
          f"first {d + 1} samples: the law's first command is a step from rest)")
    def rate_of(t, x):  # the largest |dx/dt| per cable after the first d samples [mm/s]
        return np.max(np.abs(np.diff(x[d:], axis=0) / np.diff(t[d:])[:, None]), axis=0) * 1e3

    ceilings, applied_of = [], []
    for r in runs:
        thr, g, kd = ri.gains_as_run(r.name)
        ctrl = ri.paper_controller(math.radians(thr), g, kd, n=rig.n)
        t, th = np.asarray(r.t), np.asarray(r.theta)
        L = np.asarray(r.lengths)[:, ::-1]  # model labels: cable 1 pulls for theta > 0
        st = _rig.initial_period_state(th[0], L[0], est)
        applied = []  # what control_period sends to the drives at each sample (the recorded first lengths until the delay has passed)
        for k in range(t.size):
            # arrays, not Python or numpy scalars: filter_jit would compile once per value of a static leaf
            h = jnp.asarray(t[k] - t[k - 1] if k else t[1] - t[0])
            app, st, _ = period_step(ctrl, command, st, jnp.asarray(th[k]), h, est)
            applied.append(np.asarray(app))
        applied = np.asarray(applied)
        applied_of.append(applied)
        v_rec, v_law = rate_of(t, L), rate_of(t, applied)
        ceilings.append(v_rec[1])
        print(f"  {r.name:32s} pulling {v_rec[0]:5.1f} / {v_law[0]:5.1f}   released {v_rec[1]:5.1f} / {v_law[1]:5.1f}")
    vmax = float(np.median(ceilings))
    print(f"  the released cable's ceiling (median of the runs' maxima): {vmax:.1f} mm/s")
    print(f"   the recorded commands minus the read-back law's (computed on the recorded theta, applied {d} periods later)"
          " [mm], taut / released cable, each run's 4-8 s mean gap removed: mean over the start (from the first"
          " applied law command to 0.3 s), over 0.3-1.5 s, std over 4-8 s")
    for r, applied in zip(runs, applied_of):
        t = np.asarray(r.t)
        gap = (np.asarray(r.lengths)[:, ::-1] - applied) * 1e3
        w = (t >= 4) & (t <= 8)
        gap -= gap[w].mean(axis=0)
        a, b = (t <= 0.3) & (np.arange(t.size) >= d), (t > 0.3) & (t <= 1.5)
        print(f"  {r.name:32s} {gap[a, 0].mean():+6.2f} {gap[b, 0].mean():+6.2f} {gap[w, 0].std():5.2f}"
              f"   / {gap[a, 1].mean():+6.2f} {gap[b, 1].mean():+6.2f} {gap[w, 1].std():5.2f}")

    orig = _rig.control_period

    def slew_limited(limit):
        lim = jnp.asarray(limit)

        def cp(ctrl, cmd, state, theta_meas, period, estimator=_rig.Estimator()):
            apply, st, u = orig(ctrl, cmd, state, theta_meas, period, estimator)
            prev = state.pending[-1]
            new = prev + jnp.clip(st.pending[-1] - prev, -lim * period, lim * period)
            return apply, _rig.PeriodState(st.theta_prev, st.v_filt, st.pending.at[-1].set(new)), u

        return cp

    print("   the kept model's closed loops as run:")
    behaviour(rig, "as read back (no speed limit)")
    for limit, label in (((1e9, vmax * 1e-3), f"released cable's command at most {vmax:.1f} mm/s"),
                         ((vmax * 1e-3, vmax * 1e-3), f"both cables' commands at most {vmax:.1f} mm/s"),
                         ((1e9, 0.010), "released cable's command at most 10 mm/s")):
        with _replaced(_rig, "control_period", slew_limited(limit)):
            behaviour(rig, label)

    # --- 2. the taut cable's own loop with the antagonist paid out
    print("2. the law's taut-cable command and the rig's statics (K_d = 10 run's gains), antagonist at a fixed length")
    ctrl = ri.paper_controller(math.radians(5.0), 1.0, 10.0, n=rig.n)

    def taut_of(th):
        return command.lengths(_rig.as_run_law(ctrl, th, 0.0, est).u)[0]

    for th_deg, L2 in ((4.5, 0.274), (5.0, 0.270), (5.0, 0.262), (6.0, 0.270)):
        th = math.radians(th_deg)
        L1 = float(taut_of(th))
        slope = float(jax.grad(taut_of)(th)) * 1e3 * math.pi / 180  # mm of command per degree

        def statics(l1, L2=L2, th=th):
            return _rig.static_theta(rig, jnp.stack([l1, jnp.asarray(L2)]), th)

        th_s = float(statics(L1))
        sens = float(jax.grad(statics)(L1)) * 180 / math.pi * 1e-3  # degrees per mm
        u = np.asarray(_rig.cable_tensions(rig, th_s * np.ones(rig.n), jnp.asarray([L1, L2])))
        print(f"  theta_hat {th_deg:.1f} deg, antagonist at {L2 * 1e3:.0f} mm: taut command {L1 * 1e3:.2f} mm ({slope:+.2f} mm/deg);"
              f" statics {math.degrees(th_s):.2f} deg ({sens:+.3f} deg/mm), static loop gain {slope * sens:.2f};"
              f" tensions {u[0]:.2f} / {u[1]:.2f} N")
    slack = jnp.asarray([0.30, 0.30])  # both drives 50 mm past the taut lengths: both cables at u_floor
    rest = float(_rig.static_theta(rig, slack, 0.05))
    u_rest = np.asarray(_rig.cable_tensions(rig, rest * np.ones(rig.n), slack))
    print(f"  the robot with both cables slack (drives at 300 mm, tensions {u_rest[0]:.2f} / {u_rest[1]:.2f} N) rests at"
          f" {math.degrees(rest):.2f} deg (Newton from 2.9 deg; the straight pose is an equilibrium too, by symmetry)")
    r0 = rig.robot
    for th_deg in (0.0, 5.0, 15.0):
        k = float(r0.alpha2) + rig.n * float(r0.alpha1) * math.cos(math.radians(rig.n * th_deg))
        print(f"  passive stiffness per joint alpha2 + n alpha1 cos(n theta) at {th_deg:g} deg: {k:+.3f} N m/rad"
              f" (the cables at rest add n g0^2 k1 = {rig.n * float(r0.g0) ** 2 * float(rig.k_cable[0]):.2f} when taut)")

    # --- 3. the controller read-back's other candidates (delay x velocity filter), closed loops
    print("3. every (delay, velocity filter) the controller read-back weighed, the kept rig's closed loops with it"
          " (the read-back keeps the lowest geometric mean of the runs' rms residuals; the taut cable's law"
          " held at the kept reading's)")
    for c in data.controller_report["candidates"]:
        e = _rig.Estimator(velocity_filter=c["velocity_filter_s"], damping_scale=c["damping_scale"], delay=c["delay"],
                           position_gain=c["position_gain"], taut_damping=est.taut_damping)
        b = ri.closed_loop_behaviour(rig, runs, command, e)
        bad = ", ".join(f"{x['run'].replace('regulation_', '')} {x['std_deg']:.2f}" for x in b["runs"] if not x["settled"])
        print(f"  delay {c['delay']}, filter {c['velocity_filter_s']:g} s (residual {c['geomean_run_rms_mm']:.3f} mm, damping"
              f" {c['damping_scale']:+.3f} K_d, position gain {c['position_gain']:+.2f}): {b['settled']}/{b['of']} settle;"
              f" not (std [deg]): {bad}")

    # --- 5 (printed before 4). the loop linearised: the period map's spectral radius at the settled state
    from tendon_jax._fast import geometry

    rate = ri.runs_rate(runs)
    period, substeps, n = 1.0 / rate, rig.substeps, rig.n

    def period_map(rg, ctrl):
        geo = geometry(rg.robot)

        def f(x):  # x = (drive lengths 2, mechanics 2n, theta_prev, v_filt, pending d x 2)
            L_act, y = x[:2], x[2:2 + 2 * n]
            st = _rig.PeriodState(x[2 + 2 * n], x[3 + 2 * n], x[4 + 2 * n:].reshape(d, 2))
            L_app, st, _ = _rig.control_period(ctrl, command, st, jnp.mean(y[:n]), period, est)
            # the friction anchor restarts at q each period: right for this rig (friction_range = 0, no
            # friction in the dynamics); a rig with friction_range > 0 would need it in the state x
            L_act, y, _ = _rig._rig_substeps(rg, geo, (L_act, y, y[:n]), L_app, period / substeps, substeps, True)
            return jnp.concatenate([L_act, y, st.theta_prev[None], st.v_filt[None], st.pending.ravel()])

        return f

    @eqx.filter_jit
    def linearised(rg, ctrl):
        # the fixed point: the loop run from rest with a small K_d (it settles), then the map iterated
        tr = tj.rig_closed_loop(rg, eqx.tree_at(lambda c: c.K_d, ctrl, 0.1), command, 20.0, rate, estimator=est)
        th = tr.theta[-1]
        x = jnp.concatenate([tr.lengths[-1], th * jnp.ones(n), jnp.zeros(n), jnp.stack([th, 0.0]), jnp.tile(tr.command[-1], d)])
        f = period_map(rg, ctrl)
        x = jax.lax.fori_loop(0, 400, lambda i, z: f(z), x)
        return jax.jacfwd(f)(x), th

    print(f"5. the closed loop linearised at its settled state (one period of {period * 1e3:.1f} ms): the spectral radius of"
          " the period map (> 1: unstable) and the frequency of that mode")
    lin_cases = [(1.0, 10.0), (1.0, 5.0), (1.0, 1.0), (0.01, 1.0), (0.1, 1.0), (1.0, 0.01), (5.0, 1.0)]
    for lag, dmul in ((None, 1.0), (0.02, 1.0), (0.05, 1.0), (None, 3.0)):
        rg = rig if lag is None and dmul == 1.0 else eqx.tree_at(
            lambda x: (x.motor_lag, x.robot.damping), rig,
            (rig.motor_lag if lag is None else jnp.full_like(rig.motor_lag, lag), rig.robot.damping * dmul))
        cells = []
        for g, kd in lin_cases:
            J, _ = linearised(rg, ri.paper_controller(math.radians(5.0), g, kd, n=n))
            ev = np.linalg.eigvals(np.asarray(J))
            i = int(np.argmax(np.abs(ev)))
            cells.append(f"gamma {g:g} K_d {kd:g}: {abs(ev[i]):.3f} at {abs(np.angle(ev[i])) * rate / (2 * math.pi):.1f} Hz")
        lab = (f"drives' lag {float(rg.motor_lag) * 1e3:.0f} ms, link damping {float(rg.robot.damping[0]):.3f} N m s/rad"
               + (" (the kept rig)" if rg is rig else ""))
        print(f"  {lab}: " + "; ".join(cells))
        if rg is not rig:
            reps = ri.replay_runs(rg, runs)
            e = np.concatenate([np.degrees(p_) - r.theta_deg for p_, r in zip(reps, runs)])
            behaviour(rg, f"its replay RMSE {float(np.sqrt(np.mean(e ** 2))):.3f} deg; as run")

    # --- 4. the kept structure refitted with a robot that rests straight
    if not args.quick:
        margin = 1.0
        print(f"4. the kept structure refitted with alpha2 + n alpha1 >= {margin:g} N m/rad")
        weighted = ri._weighted_residuals

        def with_barrier(rg, arrays, w, cal):  # the fit's residuals and a barrier on the straight robot's stiffness
            h = rg.robot.alpha2 + rg.robot.n * rg.robot.alpha1
            return jnp.concatenate([weighted(rg, arrays, w, cal), (jax.nn.relu(margin - h) / 0.01)[None]])

        with _replaced(ri, "_weighted_residuals", with_barrier):
            fit_s = tj.fit_rig(data, ri.DEFAULT_STRUCTURE)
        rig_s, _ = ri.fit_rig_dynamics(fit_s.rig, runs)
        for label, f, rg in (("kept", fit, rig), ("rests straight", fit_s, rig_s)):
            p = f.params()
            ev = external_validation(rg, command, gam_meas=data.cl_sets[0][1], estimator=est)
            pred = np.asarray(ri.predict(rg, data, ri.sensor_setup(rg, f.z, f.structure))["closedloop_8deg"])
            k8 = float(np.mean(np.abs(pred / data.cl_sets[0][2] - 1)))
            print(f"  {label}: cost {float(f.cost):.1f}; alpha1 {p['alpha1']['value']:.3f}, alpha2 {p['alpha2']['value']:.3f},"
                  f" g0 {p['g0']['value'] * 1e3:.2f} mm, k1 {p['k1']['value'] * 1e-3:.2f} N/mm; K_T at 8 deg {k8:.1%};"
                  f" Table 1 at 10 deg max {ev['table1']['10deg']['max_abs_err_deg']:.3f} deg;"
                  f" 10-deg caption {ev['stiffness_caption']['10deg']['mean_rel']:.1%}")
            behaviour(rg, f"{label}, closed loops")
    print(f"({time.perf_counter() - t_start:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
