"""``simulate`` and ``sweep`` on the rig plant (a params file with ``plant: rig``).

The rig is driven as it ran: the controller's law (its model from the params file's
``controller_model`` or ``--controller-params``) on the tracker's theta, its tensions turned into
commanded lengths by the file's ``length_command``, the estimator read back from the runs,
the drives' lag, and the mechanics with elastic one-sided cables (:func:`tendon_jax.rig_closed_loop`).
One sample per control period.
"""

from __future__ import annotations

import math

from .cli import CliError, write_csv

#: Columns of ``simulate`` on the rig (one row per control period).
RIG_COLUMNS = ("time_s", "theta_deg", "L1_mm", "L2_mm", "L1_cmd_mm", "L2_cmd_mm", "u1_N", "u2_N")


def _check_rig_args(args) -> None:
    if args.rate <= 0:
        raise CliError("--rate: the rig runs a sampled-data loop (its drives take one command per period); "
                       f"give a rate > 0 Hz, got {args.rate:g}")
    if args.rate * args.duration > 2e5:
        raise CliError(f"--rate: {args.rate:g} Hz for {args.duration:g} s is more than 2e5 control periods")
    if getattr(args, "tip_force", None) is not None:
        raise CliError("--tip-force: not available on the rig plant yet (its stiffness is `tendon-jax stiffness`)")
    if getattr(args, "delay", False):
        raise CliError("--delay: the rig's command delay comes from its params file (estimator.delay)")


def rig_simulate(args, spec, template, command) -> int:
    """``tendon-jax simulate`` on a rig params file."""
    import types

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ._rig import Estimator, rig_closed_loop, rig_solver_options

    _check_rig_args(args)
    cols = list(RIG_COLUMNS)
    if args.columns is not None:
        cols = [c.strip() for c in args.columns.split(",") if c.strip()]
        unknown = [c for c in cols if c not in RIG_COLUMNS]
        if unknown or not cols:
            raise CliError(f"--columns: unknown column(s) {', '.join(unknown) or '(none given)'} for the rig plant; "
                           f"allowed: {', '.join(RIG_COLUMNS)}")
    ctrl = eqx.tree_at(lambda c: (c.gamma, c.K_d), template, (jnp.asarray(float(args.gamma)), jnp.asarray(float(args.kd))))
    if args.u_max is not None:
        ctrl = eqx.tree_at(lambda c: c.u_max, ctrl, jnp.asarray(float(args.u_max)))
    est = spec.estimator if spec.estimator is not None else Estimator()
    if args.solver == "diffrax" and spec.rig.friction_range > 0:
        raise CliError(f"--solver diffrax: {spec.path}: rig.friction_range = {spec.rig.friction_range:g} rad (the joints' "
                       "friction in the dynamics), which the diffrax core does not carry; use --solver fast")
    solver = rig_solver_options() if args.solver == "diffrax" else None

    from ._cli_cache import cached_program

    def run(a):  # one program; its traced artefact cached (a repeated command skips tracing)
        rig, c, cmd, e, key = a
        tr = rig_closed_loop(rig, c, cmd, args.duration, args.rate, noise_std=math.radians(args.noise),
                             key=key, estimator=e, solver=solver)
        return {"t": tr.t, "theta": tr.theta, "lengths": tr.lengths, "command": tr.command, "u": tr.u}

    tr = cached_program("rig_simulate", run, (spec.rig, ctrl, command, est, jax.random.PRNGKey(args.seed)),
                        static=f"duration={args.duration!r} rate={args.rate!r} noise={args.noise!r} solver={args.solver}")
    tr = types.SimpleNamespace(**tr)
    th = np.degrees(np.asarray(tr.theta))
    if not np.all(np.isfinite(th)) or np.any(np.abs(th) > 180.0 / spec.rig.n):
        what = ("the diffrax solve failed or hit its step budget (4000 steps per control period)"
                if args.solver == "diffrax" else "the run produced non-finite or folded angles")
        raise CliError(f"{what} on the rig plant: the loop is unstable for these gains at {args.rate:g} Hz "
                       "(lower --gamma/--kd, or try the other --solver)")
    L, Lc, u = (np.asarray(x) for x in (tr.lengths, tr.command, tr.u))
    data = {"time_s": np.asarray(tr.t), "theta_deg": th, "L1_mm": 1e3 * L[:, 0], "L2_mm": 1e3 * L[:, 1],
            "L1_cmd_mm": 1e3 * Lc[:, 0], "L2_cmd_mm": 1e3 * Lc[:, 1], "u1_N": u[:, 0], "u2_N": u[:, 1]}
    write_csv(args.out, cols, zip(*(data[c] for c in cols)))
    if args.plot:
        _plot_rig(args.plot, data, args)
    w = data["time_s"] >= data["time_s"][-1] - 2.0
    print(f"theta(end) = {th[-1]:.5f} deg (target {args.theta_ref:g}; mean of the last 2 s {th[w].mean():.5f}, "
          f"std {th[w].std():.3g}), cable tensions in [{u.min():.4g}, {u.max():.4g}] N "
          f"(rig plant, {args.rate:g} Hz, solver {args.solver})")
    from . import is_feasible

    if not bool(is_feasible(template)):  # simulated all the same: what the rig does with such a law
        from ._cli_analysis import infeasible_tension_message

        print(f"note: {infeasible_tension_message(template, args.theta_ref, args.tau2)}: the law does not hold "
              "this set-point (its length law pays the cable out instead)")
    from ._cli_analysis import _domain_notes

    _domain_notes(spec, args.theta_ref, tensions=u.max() if u.size and np.isfinite(u).all() else None)
    print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    return 0


def _plot_rig(path, data, args) -> None:
    from .cli import require_matplotlib, save_figure

    plt = require_matplotlib()
    fig, ax = plt.subplots(3, 1, figsize=(7, 7.5), sharex=True)
    t = data["time_s"]
    ax[0].plot(t, data["theta_deg"], label="theta (rig)")
    ax[0].axhline(args.theta_ref, color="k", ls="--", lw=0.8, label="theta_star")
    ax[0].set_ylabel("theta [deg]")
    ax[0].legend()
    for k in ("L1", "L2"):
        ax[1].plot(t, data[f"{k}_cmd_mm"], "--", lw=0.8, label=f"{k} command")
        ax[1].plot(t, data[f"{k}_mm"], label=f"{k} drive")
    ax[1].set_ylabel("length [mm]")
    ax[1].legend(fontsize=7)
    ax[2].plot(t, data["u1_N"], label="u1")
    ax[2].plot(t, data["u2_N"], label="u2")
    ax[2].set_ylabel("cable tension [N]")
    ax[2].set_xlabel("time [s]")
    ax[2].legend()
    fig.suptitle(f"rig plant: theta*={args.theta_ref:g} deg, gamma={args.gamma:g}, K_d={args.kd:g}, {args.rate:g} Hz")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def rig_sweep(args, spec, template, command, axes: dict) -> int:
    """``tendon-jax sweep`` on a rig params file: every (gamma, K_d, theta_ref) run at once (vmap, in chunks)."""
    import itertools
    import time

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ._rig import Estimator, rig_closed_loop, rig_run_metrics

    _check_rig_args(args)
    extra = sorted(set(axes) - {"gamma", "K_d", "theta_ref", "tau2"})
    if extra:
        raise CliError(f"--param: {', '.join(extra)}: the rig sweep varies gamma, K_d, tau2 and theta_ref only")
    names = ("gamma", "K_d", "tau2", "theta_ref")
    grid = np.array(list(itertools.product(*(np.asarray(axes[k], float) for k in names))))
    est = spec.estimator if spec.estimator is not None else Estimator()

    from ._cli_cache import cached_program

    def chunk_metrics(a):  # one chunk of runs, vmapped: one program, its traced artefact cached
        rig, tmpl, cmd, e, xs, ks = a

        def one(x, key):
            c = eqx.tree_at(lambda c: (c.gamma, c.K_d, c.tau2, c.theta_ref), tmpl, (x[0], x[1], x[2], x[3]))
            tr = rig_closed_loop(rig, c, cmd, args.duration, args.rate, noise_std=math.radians(args.noise),
                                 key=key, estimator=e)
            return rig_run_metrics(tr, x[3])

        return jax.vmap(one)(xs, ks)

    def batch(xs, ks):
        # (a repeated sweep of the same chunk size and settings skips tracing: warm 6.9 -> 3.6 s for 16 runs, session 30)
        return cached_program("rig_sweep", chunk_metrics, (spec.rig, template, command, est, xs, ks),
                              static=f"duration={args.duration!r} rate={args.rate!r} noise={args.noise!r}")
    n = len(grid)
    chunk = max(1, min(args.chunk, n))
    keys = jax.random.split(jax.random.PRNGKey(args.seed), n)
    parts, t0, t_first = [], time.perf_counter(), None
    for i in range(0, n, chunk):
        idx = np.minimum(np.arange(i, i + chunk), n - 1)  # pad the last chunk by repeating its last run (as _sweep)
        m = {k: np.asarray(v)[: min(chunk, n - i)] for k, v in batch(jnp.asarray(grid[idx]), keys[idx]).items()}
        parts.append(m)
        if t_first is None:
            t_first = time.perf_counter() - t0
        if not args.no_progress:
            print(f"  {min(i + chunk, n)}/{n} runs ({time.perf_counter() - t0:.1f} s)", flush=True)
    wall = time.perf_counter() - t0
    metrics = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    cols = ["gamma", "K_d", "tau2", "theta_ref_deg", *metrics]
    rows = zip(grid[:, 0], grid[:, 1], grid[:, 2], np.degrees(grid[:, 3]), *(metrics[k] for k in metrics))
    write_csv(args.out, cols, rows)
    if args.npz:
        np.savez(args.npz, **{"gamma": grid[:, 0], "K_d": grid[:, 1], "tau2": grid[:, 2],
                              "theta_ref_deg": np.degrees(grid[:, 3])}, **metrics)
    ok = int(np.sum(metrics["ok"]))
    print(f"{n} rig runs in {wall:.2f} s (first batch incl. compile {t_first:.2f} s); {ok}/{n} finite")
    print(f"wrote {args.out}" + (f" and {args.npz}" if args.npz else ""))
    return 0
