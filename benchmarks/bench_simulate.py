"""Closed-loop simulation throughput: tendon_jax (fixed-step ROS2, vmapped) against scipy and the core.

Prints, in one run on one machine (``--json`` for machines to read):

* tendon_jax ``_fast`` trajectories/s at B = 1, 64, 1024, 4096 (float64 and float32), after
  compilation, and the compile time separately;
* the core ``tj.simulate_closed_loop`` (diffrax Kvaerno5 + PID), one run, as a baseline;
* ``scipy.integrate.solve_ivp`` (LSODA, Radau, BDF) on a numpy right-hand side written
  independently here, at matched accuracy: for each method the loosest tolerance whose
  max |dq| against a tight-tolerance reference is no worse than tendon_jax's; RK45 only over
  a short horizon (the model is stiff), to show why; and the ratio to the best scipy method;
* the cost of the gradient of a trajectory loss relative to the forward solve (forward and
  reverse mode);
* the sampled-data 20 Hz ZOH loop, single and batched;
* scaling with n = 6, 12, 24 links;
* a 100 x 100 gamma x K_d sweep (1e4 runs of 10 s) with ``tendon_jax._sweep.sweep``, compile included.

    python benchmarks/bench_simulate.py [--smoke] [--json] [--no-sweep]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time

import numpy as np

DEG = math.pi / 180


# ---------------------------------------------------------------------------------
# An independent numpy model (velocity form of the kinetic energy, the paper's law)
# ---------------------------------------------------------------------------------


class NumpyModel:
    """The planar n-link model and the PBC law in plain numpy, derived separately from the library.

    Mass i at mid-link i; c_i_dot = sum_k w_ik l_k omega_k (-sin phi_k, cos phi_k) with
    w_ik = 1 (k < i), 1/2 (k = i); M(q) from the Jacobians; dT/dphi_j = sum_i m_i c_i_dot .
    (w_ij l_j omega_j (-cos phi_j, -sin phi_j)); grad_q = suffix sums over links.
    """

    def __init__(self, robot, ctrl):
        self.n = n = robot.n
        self.l = np.asarray(robot.lengths, float)
        self.m = np.asarray(robot.masses, float)
        self.I = np.asarray(robot.inertias, float)
        self.D = np.asarray(robot.damping, float)
        self.a1, self.a2 = float(robot.alpha1), float(robot.alpha2)
        self.g0, self.g1c = float(robot.g0), float(robot.g1_coef)
        i, k = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        self.w = np.where(k < i, 1.0, np.where(k == i, 0.5, 0.0))
        self.A = np.tril(np.ones((n, n)))
        self.c = dict(theta=float(ctrl.theta_ref), gamma=float(ctrl.gamma), kd=float(ctrl.K_d),
                      tau2=float(ctrl.tau2), a1=float(ctrl.alpha1), a2=float(ctrl.alpha2),
                      g0=float(ctrl.g0), g1c=float(ctrl.g1_coef))

    def mass(self, q):
        phi = np.cumsum(q)
        ex = -np.sin(phi) * self.l
        ey = np.cos(phi) * self.l
        # Jacobian of c_i wrt phi: (w_ik ex_k, w_ik ey_k); wrt q: times A
        jx = (self.w * ex) @ self.A
        jy = (self.w * ey) @ self.A
        return (jx.T * self.m) @ jx + (jy.T * self.m) @ jy + (self.A.T * self.I) @ self.A

    def law(self, q, qd):
        c = self.c
        n = self.n
        th = q.mean()
        g1 = c["g1c"] * np.sin(th)
        g = c["g0"] + g1
        grad_u = c["a1"] * np.sin(q.sum()) + c["a2"] * q
        grad_ud = c["gamma"] * np.sin(q.sum() - n * c["theta"]) + c["a2"] * (q - c["theta"])
        tau1 = np.mean(grad_u - grad_ud) / g - c["kd"] * qd.sum() / g - 2 * g1 * c["tau2"] / g
        u = np.array([tau1 + c["tau2"], c["tau2"]])
        return np.maximum(u, 0.0)

    def rhs(self, t, y):
        n = self.n
        q, p = y[:n], y[n:]
        v = np.linalg.solve(self.mass(q), p)
        phi = np.cumsum(q)
        om = np.cumsum(v)
        sx, cy = -np.sin(phi) * self.l * om, np.cos(phi) * self.l * om
        cdx, cdy = self.w @ sx, self.w @ cy  # mass-point velocities
        # dT/dphi_j = sum_i m_i w_ij l_j om_j (cdx_i (-cos phi_j) + cdy_i (-sin phi_j))
        dT = -self.l * om * (np.cos(phi) * ((self.m * cdx) @ self.w) + np.sin(phi) * ((self.m * cdy) @ self.w))
        grad_q_t = np.cumsum(dT[::-1])[::-1]
        u = self.law(q, v)
        G = np.stack([self.g1c * np.sin(q) + self.g0, self.g1c * np.sin(q) - self.g0], axis=1)
        grad_u = self.a1 * np.sin(q.sum()) + self.a2 * q
        pdot = grad_q_t - grad_u - self.D * v + G @ u
        return np.concatenate([v, pdot])


# ---------------------------------------------------------------------------------


def timeit(fn, repeat=3, min_time=0.2):
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        k = 0
        while True:
            fn()
            k += 1
            el = time.perf_counter() - t0
            if el >= min_time or k >= 50:
                break
        best = min(best, el / k)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, seconds (CI)")
    ap.add_argument("--json", action="store_true", help="print one JSON object at the end")
    ap.add_argument("--no-sweep", action="store_true", help="skip the 1e4-run sweep")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import diffrax
    import equinox as eqx
    import jax.numpy as jnp
    from scipy.integrate import solve_ivp

    import tendon_jax as tj
    from tendon_jax import _fast as F
    from tendon_jax import _sweep as S

    smoke = args.smoke
    T = 0.2 if smoke else 10.0
    batches = [2] if smoke else [1, 64, 1024, 4096]
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                       "loadavg_at_start": os.getloadavg(), "jax": jax.__version__,
                       "devices": [str(d) for d in jax.devices()]},
           "horizon_s": T, "smoke": smoke}
    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    log(f"machine: {platform.node()} {os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}; horizon {T} s")

    robot = tj.Robot.paper()
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    opts = F.FastOptions()
    n_steps = len(F.graded_steps(T, opts))
    out["fast_steps_per_run"] = n_steps

    # ---------------- tendon_jax fast, batched
    def batched_fn(dtype, n=6, rate=0.0, options=opts):
        rob = jax.tree.map(lambda x: jnp.asarray(x, dtype), tj.Robot.paper(n))
        c0 = jax.tree.map(lambda x: jnp.asarray(x, dtype), tj.Controller.for_robot(rob, theta_ref=5 * DEG))

        def one(g, kd):
            c = eqx.tree_at(lambda c: (c.gamma, c.K_d), c0, (g, kd))
            recs, _ = F.integrate(rob, c, jnp.zeros(2 * n, dtype), T, rate=rate, options=options,
                                  record=lambda y, u, s: jnp.mean(y[:n]))
            return recs

        return jax.jit(jax.vmap(one))

    def gains(B, dtype):
        rng = np.random.default_rng(B)
        return (jnp.asarray(10 ** rng.uniform(-1, 1, B), dtype), jnp.asarray(10 ** rng.uniform(-1, 1, B), dtype))

    # ros2: the sweep default (305 graded steps); exp: EXP_OPTIONS (47 steps); exp_h1: the
    # same scheme with steps up to 1 s (20 steps, 20 output times: coarser output, same accuracy class)
    schemes = {"ros2": opts, "exp": F.EXP_OPTIONS, "exp_h1": dataclasses.replace(F.EXP_OPTIONS, h_max=1.0)}
    out["fast_steps_per_run"] = {k: len(F.graded_steps(T, o)) for k, o in schemes.items()}
    fast = {}
    for scheme, o in schemes.items():
        for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
            fn = batched_fn(dtype, options=o)
            rows = []
            for B in batches:
                g, kd = gains(B, dtype)
                t0 = time.perf_counter()
                fn(g, kd).block_until_ready()
                compile_s = time.perf_counter() - t0
                run_s = timeit(lambda: fn(g, kd).block_until_ready(), repeat=1 if B >= 1024 else 3, min_time=0.1)
                rows.append({"B": B, "compile_s": compile_s, "run_s": run_s, "traj_per_s": B / run_s})
                log(f"fast {scheme:4s} {name} B={B:5d}: {B / run_s:9.1f} traj/s  ({run_s * 1e3:8.1f} ms/batch; "
                    f"first call {compile_s:.2f} s; {len(F.graded_steps(T, o))} steps)")
            fast[f"{scheme}_{name}"] = rows
    out["fast"] = fast

    # ---------------- the core (diffrax Kvaerno5 + PID), one run
    # every scheme's grid times, so that each is compared with the reference at its own times
    ts_fast = jnp.asarray(np.unique(np.concatenate([F.step_times(T, 0.0, o) for o in schemes.values()])))
    t0 = time.perf_counter()
    core = tj.simulate_closed_loop(robot, ctrl, ts_fast)
    core.q.block_until_ready()
    core_compile = time.perf_counter() - t0
    core_s = timeit(lambda: tj.simulate_closed_loop(robot, ctrl, ts_fast).q.block_until_ready(), repeat=2, min_time=0.1)
    out["core"] = {"run_s": core_s, "compile_s": core_compile, "steps": int(core.num_steps)}
    log(f"core Kvaerno5 (rtol 1e-6) single run: {core_s * 1e3:.1f} ms, {int(core.num_steps)} steps, first call {core_compile:.1f} s")

    # ---------------- accuracy: a tight reference
    ref = core if smoke else tj.simulate_closed_loop(
        robot, ctrl, ts_fast, options=tj.SolverOptions(rtol=1e-10, atol=1e-12, max_steps=400_000))
    q_ref = np.asarray(ref.q)
    r32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), robot)
    c32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), ctrl)
    t_ref = np.asarray(ts_fast)

    def err_of(traj):  # against the reference at the trajectory's own grid times
        idx = np.abs(t_ref[None, :] - np.asarray(traj.ts, float)[:, None]).argmin(axis=1)  # float32 times round
        return float(np.max(np.abs(np.asarray(traj.q, float) - q_ref[idx])))

    acc = {"core_default_max_dq": float(np.max(np.abs(np.asarray(core.q) - q_ref)))}
    for scheme, o in schemes.items():
        acc[f"{scheme}_float64_max_dq"] = err_of(F.fast_closed_loop(robot, ctrl, T, options=o))
        acc[f"{scheme}_float32_max_dq"] = err_of(F.fast_closed_loop(r32, c32, T, options=o))
    out["accuracy"] = acc
    log("max |dq| vs reference (Kvaerno5 rtol 1e-10) at the common grid times: "
        + ", ".join(f"{k.replace('_max_dq', '')} {v:.2e}" for k, v in acc.items()) + " rad")

    # ---------------- scipy on the independent numpy model
    model = NumpyModel(robot, ctrl)
    y0 = np.zeros(2 * robot.n)
    qt, pt = np.random.default_rng(0).normal(size=(2, 6)) * np.array([[0.3], [1e-3]])
    want = np.concatenate(tj.vector_field(robot, qt, pt, tj.control_law(ctrl, qt, tj.velocity(robot, qt, pt)).u))
    rhs_check = float(np.max(np.abs(model.rhs(0, np.concatenate([qt, pt])) - np.asarray(want))) / np.max(np.abs(want)))
    out["numpy_rhs_rel_diff"] = rhs_check
    log(f"numpy rhs vs tj.vector_field + control_law: rel. diff {rhs_check:.1e}")
    t_eval = np.asarray(ts_fast)
    # every method at rtol 1e-3 .. 1e-8 (atol = rtol * 1e-3); each tendon_jax scheme is then
    # compared with the fastest scipy run that is at least as accurate as it (matched accuracy)
    head = "exp"  # the headline: the default exponential grid
    targets = {k: acc[f"{k}_float64_max_dq"] for k in schemes}
    out["headline_scheme"] = head
    scipy_rows, trials = {}, []
    for method in ("LSODA", "Radau", "BDF"):
        for rtol in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8):
            t0 = time.perf_counter()
            sol = solve_ivp(model.rhs, (0, T), y0, method=method, rtol=rtol, atol=rtol * 1e-3, t_eval=t_eval)
            el = time.perf_counter() - t0
            if not sol.success:
                continue
            err = float(np.max(np.abs(sol.y[:6].T - q_ref)))
            row = {"method": method, "rtol": rtol, "run_s": el, "max_dq": err, "nfev": int(sol.nfev), "traj_per_s": 1 / el}
            trials.append(row)
            log(f"scipy {method:5s}: rtol {rtol:.0e}: {el * 1e3:8.1f} ms/run ({1 / el:.1f}/s), max |dq| {err:.1e}, nfev {sol.nfev}")
            if err <= min(targets.values()):
                break
        scipy_rows[method] = [t for t in trials if t["method"] == method]

    def best_scipy(target):
        ok = [t for t in trials if t["max_dq"] <= target]
        return max(ok, key=lambda t: t["traj_per_s"]) if ok else None

    T_rk = 0.02 if not smoke else 0.005
    t0 = time.perf_counter()
    sol = solve_ivp(model.rhs, (0, T_rk), y0, method="RK45", rtol=1e-4, atol=1e-7)
    el = time.perf_counter() - t0
    scipy_rows["RK45_short"] = {"horizon_s": T_rk, "run_s": el, "nfev": int(sol.nfev),
                                "extrapolated_run_s_full_horizon": el * T / T_rk}
    log(f"scipy RK45 over {T_rk} s only: {el:.2f} s, nfev {sol.nfev} (explicit: stability-limited steps; "
        f"~{el * T / T_rk:.0f} s for {T} s)")
    out["scipy"] = scipy_rows
    ratio = {"at_B": batches[-1], "headline_scheme": head}
    parts = []
    for key, rows in fast.items():
        scheme = key.rsplit("_", 1)[0]
        err = acc[f"{key}_max_dq"]
        b = best_scipy(err)
        if b is None:
            continue
        ratio[f"{key}_over_best_scipy"] = rows[-1]["traj_per_s"] / b["traj_per_s"]
        ratio[f"{key}_matched_scipy"] = f"{b['method']} rtol {b['rtol']:.0e} ({b['traj_per_s']:.1f}/s, max |dq| {b['max_dq']:.1e})"
        parts.append(f"{key} (max |dq| {err:.1e}, {len(F.graded_steps(T, schemes[scheme]))} steps): "
                     f"{rows[-1]['traj_per_s']:.0f}/s = {rows[-1]['traj_per_s'] / b['traj_per_s']:.1f}x "
                     f"{b['method']} at rtol {b['rtol']:.0e} ({b['traj_per_s']:.1f}/s)")
    big = fast[f"{head}_float64"]
    ratio["headline_B1_over_core_single"] = (1 / big[0]["run_s"]) / (1 / core_s)
    ratio["headline_batch_over_core_single"] = big[-1]["traj_per_s"] * core_s
    out["ratio"] = ratio
    log(f"RATIO at B={batches[-1]} against the fastest scipy run at least as accurate:")
    for line in parts:
        log("  " + line)
    log(f"  headline ({head} float64) {big[-1]['traj_per_s'] * core_s:.0f}x the core's single-run rate")

    # ---------------- gradient cost (fast integrator), single run: benchmarks/bench_gradient.py
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_gradient import gradient_rows

    # (in --smoke, bench_gradient.py's own smoke run covers this code: skipped here)
    grad_rows = {} if smoke else gradient_rows(
        robot, ctrl, T, {**schemes, "ros2_hmax5ms": dataclasses.replace(opts, h_max=5e-3)}, reference=True, log=log,
        timeit=timeit)
    out["gradient"] = grad_rows

    # ---------------- sampled-data 20 Hz
    sd = {}
    ts_sd = jnp.linspace(0, T, int(round(T * 20)) + 1)
    ref_sd = tj.simulate_closed_loop(robot, ctrl, ts_sd, rate=20.0, options=tj.SolverOptions(
        solver=diffrax.Kvaerno3(), rtol=1e-6 if smoke else 1e-9, atol=1e-9 if smoke else 1e-11, max_steps=400_000))
    for name, o, sizes in (("ros2", F.SAMPLED_OPTIONS, [2] if smoke else [1, 64]),
                           ("exp", F.EXP_SAMPLED_OPTIONS, [2] if smoke else [1, 64, 1024]),
                           ("exp_fine", F.EXP_SAMPLED_FINE, [2] if smoke else [1, 64, 1024])):
        one = F.fast_closed_loop(robot, ctrl, T, rate=20.0, options=o)
        at_period = np.abs(np.asarray(ts_sd)[:, None] - np.asarray(one.ts)[None, :]).argmin(axis=1)
        err = float(np.max(np.abs(np.asarray(one.q)[at_period] - np.asarray(ref_sd.q))))
        fn_sd = batched_fn(jnp.float64, rate=20.0, options=o)
        rows = []
        for B in sizes:
            g, kd = gains(B, jnp.float64)
            fn_sd(g, kd).block_until_ready()
            run_s = timeit(lambda: fn_sd(g, kd).block_until_ready(), repeat=1, min_time=0.05)
            rows.append({"B": B, "run_s": run_s, "traj_per_s": B / run_s})
            log(f"sampled-data 20 Hz {name:8s} B={B:5d}: {B / run_s:8.1f} runs/s "
                f"({int(F.step_times(T, 20.0, o).size - 1)} steps/run, max |dq| {err:.1e} rad)")
        sd[name] = {"rows": rows, "max_dq": err, "steps_per_run": int(F.step_times(T, 20.0, o).size - 1)}
    if not smoke:
        tj.simulate_closed_loop(robot, ctrl, ts_sd, rate=20.0).q.block_until_ready()
        t_core_sd = timeit(lambda: tj.simulate_closed_loop(robot, ctrl, ts_sd, rate=20.0).q.block_until_ready(),
                           repeat=2, min_time=0.1)
        sd["core_single_s"] = t_core_sd
        log(f"sampled-data 20 Hz core (Kvaerno5, step size carried): {t_core_sd * 1e3:.1f} ms/run")
    out["sampled_20Hz"] = sd

    # ---------------- scaling with n
    scal = []
    Bn = 8 if smoke else 64
    for n in ((3,) if smoke else (6, 12, 24)):
        fn = batched_fn(jnp.float64, n=n, options=F.EXP_OPTIONS)
        g, kd = gains(Bn, jnp.float64)
        t0 = time.perf_counter()
        fn(g, kd).block_until_ready()
        comp = time.perf_counter() - t0
        run_s = timeit(lambda: fn(g, kd).block_until_ready(), repeat=1, min_time=0.05)
        scal.append({"n": n, "B": Bn, "traj_per_s": Bn / run_s, "compile_s": comp})
        log(f"n={n:2d} B={Bn}: {Bn / run_s:.1f} traj/s (compile {comp:.1f} s)")
    out["scaling_n"] = scal

    # ---------------- a 1e4-run sweep, compile included
    if not args.no_sweep:
        k = 2 if smoke else 100
        t0 = time.perf_counter()
        res = S.sweep(robot, ctrl, {"gamma": np.logspace(-2, 1, k), "K_d": np.logspace(-2, 1, k)},
                      duration=T, chunk=1024, progress=not args.json)
        wall = time.perf_counter() - t0
        out["sweep"] = {"runs": k * k, "wall_s_incl_compile": wall, "first_chunk_s": res.compile_s,
                        "finite": int(np.sum(res.metrics["ok"]))}
        log(f"sweep {k}x{k} = {k * k} runs of {T} s: {wall:.1f} s including compilation ({k * k / wall:.0f} runs/s)")
    out["machine"]["loadavg_at_end"] = os.getloadavg()
    if args.json:
        print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
