"""The gradient of a trajectory loss against the forward solve, and against a converged reference.

For the loss mean_k (theta(t_k) - theta*)^2 over the fixed grid of a 10 s, 5 deg closed-loop step
(paper robot, gamma = K_d = 1) and its gradient in (gamma, K_d), per scheme of ``tendon_jax._fast``,
all measured in this process, each as a ratio to the forward solve on the same grid:

* forward mode (``jax.jacfwd``), the exact derivative of the discrete scheme;
* the W-method sensitivities (``differentiate_jacobian=False``, forward mode): the first stage's
  tangent reuses the step's Jacobian blocks and LU factors;
* reverse mode (``jax.grad``), exact and with W frozen;

and (full size) the relative error of the forward-mode gradients against central differences of
the adaptive diffrax core at rtol 1e-10 on the same save times (issue 13's bar: <= 3x the forward
solve, <= 1e-4 relative).

    python benchmarks/bench_gradient.py [--smoke] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys

import numpy as np

DEG = math.pi / 180


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_simulate import timeit as _timeit  # noqa: E402  (one timer for both benchmarks)


def gradient_rows(robot, ctrl, T, schemes, *, reference=True, log=print, timeit=_timeit):
    """One row per scheme (a dict of ratios, times [s] and errors); ``schemes``: name -> FastOptions."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import tendon_jax as tj
    from tendon_jax import _fast as F

    def loss(params, options):
        c = eqx.tree_at(lambda c: (c.gamma, c.K_d), ctrl, (params[0], params[1]))
        recs, _ = F.integrate(robot, c, jnp.zeros(2 * robot.n), T, options=options,
                              record=lambda y, u, s: jnp.mean(y[:robot.n]))
        return jnp.mean((recs - ctrl.theta_ref) ** 2)

    def reference_gradient(options, x, eps=1e-5):
        ts_ref = jnp.asarray(F.step_times(T, 0.0, options))

        def ref_loss(p):
            c = eqx.tree_at(lambda c: (c.gamma, c.K_d), ctrl, (p[0], p[1]))
            tr = tj.simulate_closed_loop(robot, c, ts_ref, options=tj.SolverOptions(rtol=1e-10, atol=1e-12,
                                                                                     max_steps=1_000_000))
            return jnp.mean((jnp.mean(tr.q, axis=-1) - ctrl.theta_ref) ** 2)

        rl = jax.jit(ref_loss)
        return np.array([(rl(x + eps * e) - rl(x - eps * e)) / (2 * eps) for e in jnp.eye(2)])

    x = jnp.array([1.0, 1.0])
    rows = {}
    for scheme, o in schemes.items():
        fwd = jax.jit(lambda p, o=o: loss(p, o))
        jf = jax.jit(jax.jacfwd(lambda p, o=o: loss(p, o)))
        o_rev = o if o.scheme != "exp" else dataclasses.replace(o, max_squarings=40)  # grad needs a fixed loop
        jr = jax.jit(jax.grad(lambda p, o=o_rev: loss(p, o)))
        frozen = dataclasses.replace(o_rev, differentiate_jacobian=False)
        jr0 = jax.jit(jax.grad(lambda p, o=frozen: loss(p, o)))
        jf0 = jax.jit(jax.jacfwd(lambda p, o=dataclasses.replace(o, differentiate_jacobian=False): loss(p, o)))
        for f in (fwd, jf, jr, jr0, jf0):
            jax.block_until_ready(f(x))
        t_f = timeit(lambda: fwd(x).block_until_ready())
        t_jf = timeit(lambda: jf(x).block_until_ready())
        t_jf0 = timeit(lambda: jf0(x).block_until_ready())
        t_jr = timeit(lambda: jr(x).block_until_ready())
        t_jr0 = timeit(lambda: jr0(x).block_until_ready())
        eps = 1e-6
        fd = np.array([(fwd(x + eps * e) - fwd(x - eps * e)) / (2 * eps) for e in jnp.eye(2)])
        row = {"steps": len(F.graded_steps(T, o)), "forward_s": t_f, "jacfwd_2_params_s": t_jf, "grad_reverse_s": t_jr,
               "jacfwd_over_forward": t_jf / t_f, "sensitivity_jacfwd_over_forward": t_jf0 / t_f,
               "reverse_over_forward": t_jr / t_f, "reverse_frozen_jacobian_over_forward": t_jr0 / t_f,
               "rel_err_vs_fd_exact": float(np.max(np.abs(np.asarray(jr(x)) - fd) / np.abs(fd))),
               "rel_err_vs_fd_frozen_jacobian": float(np.max(np.abs(np.asarray(jr0(x)) - fd) / np.abs(fd)))}
        ref_txt = ""
        if reference and (o.scheme == "ros2" or scheme == "exp"):
            ref = reference_gradient(o, x)
            row["rel_err_vs_reference_exact"] = float(np.max(np.abs(np.asarray(jf(x)) - ref) / np.abs(ref)))
            row["rel_err_vs_reference_sensitivity"] = float(np.max(np.abs(np.asarray(jf0(x)) - ref) / np.abs(ref)))
            ref_txt = (f"; vs the converged core (rtol 1e-10): exact {row['rel_err_vs_reference_exact']:.1e}, "
                       f"sensitivity {row['rel_err_vs_reference_sensitivity']:.1e}")
        rows[scheme] = row
        log(f"gradient of a trajectory loss (2 params), {scheme} ({row['steps']} steps): forward-mode "
            f"{row['jacfwd_over_forward']:.2f}x, sensitivity (W fixed, forward) {row['sensitivity_jacfwd_over_forward']:.2f}x, "
            f"reverse-mode {row['reverse_over_forward']:.2f}x (W fixed {row['reverse_frozen_jacobian_over_forward']:.2f}x) "
            f"the forward solve ({t_f * 1e3:.1f} ms); rel. error vs central differences of the scheme "
            f"{row['rel_err_vs_fd_exact']:.1e} (W fixed {row['rel_err_vs_fd_frozen_jacobian']:.1e}){ref_txt}")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="a 0.2 s run, no reference (CI)")
    ap.add_argument("--json", action="store_true", help="print one JSON object at the end")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import tendon_jax as tj
    from tendon_jax import _fast as F

    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    T = 0.2 if args.smoke else 10.0
    log(f"machine: {platform.node()} {os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}; horizon {T} s")
    robot = tj.Robot.paper()
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=1.0, K_d=1.0)
    schemes = {"ros2": F.FastOptions(), "ros2_hmax5ms": F.FastOptions(h_max=5e-3), "exp": F.EXP_OPTIONS}
    if args.smoke:  # the code path of the sensitivities, not the numbers (bench_simulate's full run has exp)
        schemes = {"ros2": schemes["ros2"]}
    rows = gradient_rows(robot, ctrl, T, schemes, reference=not args.smoke, log=log)
    if args.json:
        print(json.dumps({"horizon_s": T, "smoke": args.smoke, "gradient": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
