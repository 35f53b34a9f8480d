"""Per-step latency of the controller: exported (jax.export) vs numpy vs the plain jitted law.

Prints p50/p99 per call (host in, host out, as the loop calls it) and ratios against the
baseline (the plain jitted library law) measured in the same run, plus the simulated
robot's per-period step for reference.

    python benchmarks/bench_controller.py            # 20000 calls each
    python benchmarks/bench_controller.py --smoke    # tiny size (CI)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def _lat(fn, qs, qds):
    import numpy as np

    out = np.empty(len(qs))
    for i in range(len(qs)):
        t = time.perf_counter()
        fn(qs[i], qds[i])
        out[i] = time.perf_counter() - t
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny size")
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--sim-periods", type=int, default=400)
    args = ap.parse_args(argv)
    calls = 200 if args.smoke else args.calls
    periods = 10 if args.smoke else args.sim_periods

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import tendon_jax as tj
    from tendon_jax._export import export_controller, jitted_law, load_controller

    robot = tj.Robot.paper()
    ctrl = tj.Controller.for_robot(robot, theta_ref=math.radians(10), gamma=1.0, K_d=1.0, tau2=0.2)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "c.json")
        export_controller(ctrl, path)
        laws = {
            "jit (baseline)": jitted_law(ctrl),
            "exported": load_controller(path),
            "numpy": load_controller(path, backend="numpy"),
        }
    rng = np.random.default_rng(0)
    qs = np.repeat(rng.normal(0.1, 0.05, (calls, 1)), robot.n, axis=1)
    qds = np.repeat(rng.normal(0.0, 0.2, (calls, 1)), robot.n, axis=1)
    res = {}
    for name, law in laws.items():
        law.warmup()
        _lat(law, qs[:50], qds[:50])
        res[name] = _lat(law, qs, qds) * 1e6
    base50 = np.percentile(res["jit (baseline)"], 50)
    base99 = np.percentile(res["jit (baseline)"], 99)
    print(f"controller latency per call, {calls} calls (us), load average {os.getloadavg()[0]:.2f}")
    print(f"{'law':16s} {'p50':>9s} {'p99':>9s} {'p50/base':>9s} {'p99/base':>9s}")
    for name, v in res.items():
        p50, p99 = np.percentile(v, 50), np.percentile(v, 99)
        print(f"{name:16s} {p50:9.2f} {p99:9.2f} {p50 / base50:9.2f} {p99 / base99:9.2f}")

    from tendon_jax.device import SimulatedRobot, VirtualClock

    clock = VirtualClock()
    sim = SimulatedRobot(robot, clock=clock, precompile_fallback=False)
    sim.connect()
    sim.enable()
    law = laws["numpy"]
    lat = np.empty(periods)
    for k in range(periods):
        clock.advance(0.005)
        t = time.perf_counter()
        r = sim.read()
        sim.write(law(np.full(robot.n, r.theta), np.zeros(robot.n)).u)
        lat[k] = time.perf_counter() - t
    sim.disconnect()
    lat *= 1e3
    print(f"simulated robot, one 5 ms period (read + write), {periods} periods: p50 {np.percentile(lat, 50):.3f} ms, "
          f"p99 {np.percentile(lat, 99):.3f} ms, {np.percentile(lat, 50) * 1e3 / base50:.0f}x the baseline law")
    return 0


if __name__ == "__main__":
    sys.exit(main())
