"""A library call made again with new values: the first call (tracing, compiling, running) against
the second (the compiled program run again), for the rig's public solves and simulations.

Each function is called three times with different values of the same shapes (other drive
lengths, another rig of the same structure, another gamma); the baseline is the first call, made
in this process just before, and the ratio is first / later. Before session 20 these functions
ran their ``lax.scan`` / ``custom_root`` eagerly, traced and compiled again on every call (the
ratio was ~1-1.5); now each is one jitted program behind a thin wrapper.

    python benchmarks/bench_repeat.py [--smoke] [--json]

``--smoke`` (CI): 0.6 s runs instead of 8 s, the same functions.
"""

from __future__ import annotations

import argparse
import json
import math
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--smoke", action="store_true", help="short runs (CI)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import tendon_jax as tj
    from tendon_jax._rig import taut_offset_at

    duration = 0.6 if args.smoke else 8.0

    def rig(lag):
        robot = tj.Robot.paper(alpha1=-0.3, alpha2=3.4, g0=0.029, g1_coef=-0.008)
        return tj.RigPlant(robot=robot, k_cable=[20000.0, 15000.0], taut_length=[0.2535, 0.2456], u_floor=1.6,
                           sigma=1.0, motor_lag=lag, knee=2e-4)

    t = jnp.arange(0.0, duration, 1 / 18)
    cmds = jnp.where((t >= 0.2)[:, None], jnp.array([0.2390, 0.2610]), jnp.array([0.2490, 0.2540]))
    command = tj.LengthCommand.paper()
    est = tj.Estimator()
    calls = {
        "rig_replay": lambda r, k: tj.rig_replay(r, t, cmds + 1e-5 * k).theta,
        "rig_closed_loop": lambda r, k: tj.rig_closed_loop(
            r, tj.paper_controller(math.radians(5), gamma=1.0 + k), command, duration, estimator=est).theta,
        "static_theta": lambda r, k: tj.static_theta(r, cmds[-1] + 1e-5 * k),
        "static_tensions_along": lambda r, k: tj.static_tensions_along(r, cmds + 1e-5 * k)[0],
        "closed_loop_theta": lambda r, k: tj.closed_loop_theta(
            r, tj.paper_controller(math.radians(8), gamma=1.0 + k), command, estimator=est),
        "rig_closed_loop_stiffness": lambda r, k: tj.rig_closed_loop_stiffness(
            r, tj.paper_controller(math.radians(8), gamma=1.0 + k), command, estimator=est)[0],
        "taut_offset_at": lambda r, k: taut_offset_at(
            r, tj.paper_controller(math.radians(8), gamma=1.0 + k), command, math.radians(8), estimator=est),
    }
    rows = {}
    for name, f in calls.items():
        times = []
        for k, lag in enumerate((0.05, 0.06, 0.08)):
            t0 = time.perf_counter()
            jax.block_until_ready(f(rig(lag), k))
            times.append(time.perf_counter() - t0)
        rows[name] = {"first_s": times[0], "second_s": times[1], "third_s": times[2],
                      "ratio_first_over_later": times[0] / max(min(times[1:]), 1e-9)}
    if args.json:
        print(json.dumps({"duration_s": duration, "calls": rows}))
        return 0
    print(f"repeated library calls ({duration:g} s runs; baseline: the first call, this process)")
    print(f"{'function':28s} {'first [s]':>10s} {'second [s]':>11s} {'third [s]':>10s} {'first/later':>12s}")
    for name, r in rows.items():
        print(f"{name:28s} {r['first_s']:10.3f} {r['second_s']:11.4f} {r['third_s']:10.4f} "
              f"{r['ratio_first_over_later']:11.0f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
