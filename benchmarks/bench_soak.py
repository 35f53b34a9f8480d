"""Soak of the hardware loop: >= 1e5 periods at 200 Hz on the simulated robot, real time.

Prints the resident memory (RSS, /proc/self/statm) and the Python heap (tracemalloc is
not used: it slows the loop) sampled every ``--every`` periods, the growth after the
warm-up, and the overrun fraction; with ``--rt-priority P`` the same loop at SCHED_FIFO P
(the loop thread only) is run too, and the two are compared. The log goes to a CSV file
(every period, flushed), as a lab run would; the loop keeps only bounded histories.

    python benchmarks/bench_soak.py                 # 1e5 periods (500 s at 200 Hz)
    python benchmarks/bench_soak.py --smoke         # CI: 600 periods on the virtual clock
    python benchmarks/bench_soak.py --periods 20000 --rt-priority 50
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


#: jax's CPU dispatch: asynchronous (jax's default, as in ``run``) unless --sync-dispatch.
SYNC_DISPATCH = False


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # not Linux
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def soak(periods: int, *, realtime: bool, rt_priority: int | None, every: int, warmup: int, log_dir: str,
         scope: str = "process"):
    """One soak run; returns (summary, [(period, rss MB)])."""
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_enable_async_dispatch", not SYNC_DISPATCH)
    import tendon_jax as tj
    from tendon_jax._export import controller_from_artefact, export_controller
    from tendon_jax.device import ControlLoop, MonotonicClock, SimulatedRobot, VirtualClock

    plant = tj.Robot.paper(input_model="lumped")
    ctrl = controller_from_artefact(export_controller(tj.Controller.for_robot(
        plant, theta_ref=math.radians(10.0), gamma=1.0, K_d=1.0)), backend="jax")
    clock = MonotonicClock() if realtime else VirtualClock()
    samples = []

    class Probe(SimulatedRobot):
        def _read(self):
            k = self.reads
            if k % every == 0 or k == warmup:
                samples.append((k, _rss_mb()))
            return super()._read()

    sim = Probe(plant, clock=clock, precompile_fallback=not realtime, noise_std=math.radians(0.01),
                sample_rate=40.0)
    loop = ControlLoop(sim, ctrl, rate=200.0, clock=clock, realtime_priority=rt_priority, realtime_scope=scope,
                       overrun_streak=0,
                       log=Path(log_dir) / f"soak_{rt_priority or 0}.csv", handle_signals=True)
    summary = loop.run(periods=periods)
    print(f"RSS after the run (hold, ramp, summary, log closed): {_rss_mb():.2f} MB")
    return summary, samples


def report(name, summary, samples, warmup):
    print(f"[{name}] stop: {summary.stop_reason}" + (f" ({summary.faults[0][2]})" if summary.faults else ""))
    after = [m for k, m in samples if k >= warmup] or [m for _, m in samples[-1:]]
    growth = (after[-1] - after[0]) if len(after) >= 2 else math.nan
    print(f"[{name}] periods {summary.periods}, overruns {summary.overruns} ({100 * summary.overrun_fraction:.3f} %), "
          f"missed {summary.missed}; jitter p99 {summary.jitter_p99_ms:.3f} ms, max {summary.jitter_max_ms:.3f} ms; "
          f"work p99 {summary.latency_p99_ms:.3f} ms; scheduling "
          + (f"SCHED_FIFO {summary.realtime_priority}" if summary.realtime_priority else "normal"))
    print(f"[{name}] RSS during the run after warm-up (period {warmup}): {after[0]:.2f} MB -> {after[-1]:.2f} MB: "
          f"growth {growth:+.3f} MB over {summary.periods - warmup} periods "
          f"({1e3 * growth / max(summary.periods - warmup, 1):+.4f} KB/period); stop: {summary.stop_reason}")
    print(f"[{name}] RSS samples (period: MB): " + ", ".join(f"{k}: {m:.2f}" for k, m in samples[:: max(1, len(samples) // 12)]))
    return growth


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="CI: a few hundred periods on the virtual clock")
    ap.add_argument("--periods", type=int, default=100_000)
    ap.add_argument("--every", type=int, default=5000, help="RSS sample interval [periods]")
    ap.add_argument("--warmup", type=int, default=2000, help="periods before the memory baseline")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="also run at SCHED_FIFO P (loop thread only) and compare; 0 = only normal scheduling")
    ap.add_argument("--rt-only", action="store_true", help="with --rt-priority: only the SCHED_FIFO run")
    ap.add_argument("--scope", choices=("loop", "process"), default="process",
                    help="SCHED_FIFO for the loop thread only, or every thread (the simulated robot's default in run)")
    ap.add_argument("--sync-dispatch", action="store_true",
                    help="turn jax's asynchronous CPU dispatch off (jax_cpu_enable_async_dispatch=False)")
    args = ap.parse_args(argv)
    global SYNC_DISPATCH
    SYNC_DISPATCH = args.sync_dispatch
    if args.smoke:
        args.periods, args.every, args.warmup = 600, 100, 200
    with tempfile.TemporaryDirectory() as d:
        runs = ([] if args.rt_only and args.rt_priority else [("normal", None)]) + (
            [("fifo", args.rt_priority)] if args.rt_priority else [])
        for name, prio in runs:
            t0 = time.perf_counter()
            summary, samples = soak(args.periods, realtime=not args.smoke, rt_priority=prio, every=args.every,
                                    warmup=args.warmup, log_dir=d, scope=args.scope)
            growth = report(name, summary, samples, args.warmup)
            print(f"[{name}] wall {time.perf_counter() - t0:.1f} s")
            if summary.stop_reason != "completed":
                print(f"soak: the run stopped: {summary.stop_reason}", file=sys.stderr)
                return 1
            if not args.smoke and not (growth < 1.0):
                print(f"soak: memory grew {growth:.3f} MB (limit 1 MB)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
