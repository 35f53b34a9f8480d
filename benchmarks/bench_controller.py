"""Per-step latency of the controller: exported (jax.export) vs numpy vs the plain jitted law.

Prints p50/p99 per call (host in, host out, as the loop calls it) and ratios against the
baseline (the plain jitted library law) measured in the same run; then the simulated
robot's per-period cost (read + write) with its two plant integrators, the ROS2 default
against the diffrax path as the baseline, in the same run (``--smoke``: ROS2 only). ``--accuracy`` also checks
the integrators against an adaptive Kvaerno5 solve at rtol 1e-10 in the same 200 Hz loop
(theta* = 10 deg, gamma = 1, K_d = 1): max |dq| over the run and the final theta error.

    python benchmarks/bench_controller.py              # 20000 calls, 400 periods
    python benchmarks/bench_controller.py --smoke      # tiny size (CI), seconds
    python benchmarks/bench_controller.py --accuracy   # + integrator accuracy (1.5 s run, ~1 min)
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


def _sim_periods(robot, law, periods, **kw):
    """Per-period cost [ms] of SimulatedRobot read + write on a virtual clock (5 ms periods)."""
    import numpy as np

    from tendon_jax.device import SimulatedRobot, VirtualClock

    clock = VirtualClock()
    sim = SimulatedRobot(robot, clock=clock, precompile_fallback=False, **kw)
    sim.connect()
    sim.enable()
    lat = np.empty(periods)
    for k in range(periods):
        clock.advance(0.005)
        t = time.perf_counter()
        r = sim.read()
        sim.write(law(np.full(robot.n, r.theta), np.zeros(robot.n)).u)
        lat[k] = time.perf_counter() - t
    sim.disconnect()
    return lat * 1e3


def _accuracy(robot, ctrl, duration):
    """max |dq| [rad] and final theta error [deg] of each integrator against Kvaerno5 rtol 1e-10."""
    import numpy as np

    from tendon_jax import SolverOptions
    from tendon_jax.device import ControlLoop, SafetyLimits, SimulatedRobot, VirtualClock

    def run(**kw):
        clock = VirtualClock()
        sim = SimulatedRobot(robot, clock=clock, precompile_fallback=False, **kw)
        qs = []
        read = sim._read

        def rec():
            r = read()
            qs.append(np.asarray(r.extra["q"]))
            return r

        sim._read = rec
        ControlLoop(sim, ctrl, rate=200.0, limits=SafetyLimits(), clock=clock, handle_signals=False).run(duration)
        return np.asarray(qs)

    ref = run(integrator="diffrax", fixed_step=None, options=SolverOptions(rtol=1e-10, atol=1e-13))
    ref9 = run(integrator="diffrax", fixed_step=None, options=SolverOptions(rtol=1e-9, atol=1e-12))
    print(f"accuracy, {duration:g} s at 200 Hz, theta* = 10 deg, gamma = 1, K_d = 1, against Kvaerno5 rtol 1e-10 "
          f"(itself {np.abs(ref9 - ref).max():.1e} rad from rtol 1e-9); theta(end) = {math.degrees(ref[-1].mean()):.4f} deg")
    from tendon_jax._fast import FastOptions

    cases = [
        ("ros2 (default, 10 x 0.5 ms)", {}),
        ("ros2, 20 x 0.25 ms", {"ros2_options": FastOptions(h0=2.5e-4, growth=1.0, h_max=2.5e-4)}),
        ("ros2, 5 x 1 ms", {"ros2_options": FastOptions(h0=1e-3, growth=1.0, h_max=1e-3)}),
        ("diffrax (Kvaerno3, one 5 ms step)", {"integrator": "diffrax"}),
    ]
    for name, kw in cases:
        q = run(**kw)
        print(f"  {name:36s} max |dq| {np.abs(q - ref).max():.2e} rad, theta(end) error "
              f"{math.degrees(q[-1].mean() - ref[-1].mean()):+.1e} deg")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny size")
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--sim-periods", type=int, default=400)
    ap.add_argument("--accuracy", action="store_true", help="also check the plant integrators' accuracy")
    args = ap.parse_args(argv)
    calls = 200 if args.smoke else args.calls
    periods = 20 if args.smoke else args.sim_periods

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
    print(f"controller latency per call, {calls} calls (us), load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} CPUs")
    print(f"{'law':16s} {'p50':>9s} {'p99':>9s} {'p50/base':>9s} {'p99/base':>9s}")
    for name, v in res.items():
        p50, p99 = np.percentile(v, 50), np.percentile(v, 99)
        print(f"{name:16s} {p50:9.2f} {p99:9.2f} {p50 / base50:9.2f} {p99 / base99:9.2f}")

    law = laws["numpy"]
    sims = {}
    if not args.smoke:  # the diffrax compile alone takes longer than a smoke run should
        sims["diffrax (baseline)"] = _sim_periods(robot, law, periods, integrator="diffrax")
    sims["ros2 (default)"] = _sim_periods(robot, law, periods, integrator="ros2")
    s50, s99 = (np.percentile(next(iter(sims.values())), q) for q in (50, 99))
    print(f"simulated robot, one 5 ms period (read + write), {periods} periods (ms), "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'integrator':20s} {'p50':>8s} {'p99':>8s} {'p50/base':>9s} {'p99/base':>9s}")
    for name, v in sims.items():
        p50, p99 = np.percentile(v, 50), np.percentile(v, 99)
        print(f"{name:20s} {p50:8.3f} {p99:8.3f} {p50 / s50:9.2f} {p99 / s99:9.2f}")
    if args.accuracy:
        from tendon_jax._export import NumpyController, controller_params

        c10 = tj.Controller.for_robot(robot, theta_ref=math.radians(10), gamma=1.0, K_d=1.0)
        _accuracy(robot, NumpyController(controller_params(c10), robot.n), 0.3 if args.smoke else 1.5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
