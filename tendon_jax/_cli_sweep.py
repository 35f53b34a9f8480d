"""``tendon-jax sweep``: a grid of closed-loop step responses, a CSV (and npz) and a heat map.

Units at this edge: degrees (theta_ref, noise), N m/rad (gamma), N m s/rad (K_d), N (tau2),
seconds, Hz.
"""

from __future__ import annotations

import math

from .cli import CliError, load_robot, nonneg_float, positive_float, setup_jax


#: Sweeps above these need --yes: the estimate is printed before any compilation.
MAX_RUNS = 1_000_000
MAX_EST_S = 600.0
#: Seconds per run and grid step on 2 CPU cores (1e4 runs x 304 ROS2 steps in ~17 s): the estimate's scale.
S_PER_RUN_STEP = 5.5e-6


def estimate_seconds(n_runs: int, steps_per_run: int, n_devices: int = 1) -> float:
    """A rough wall-time estimate [s] of a sweep on CPU (compilation excluded)."""
    return n_runs * steps_per_run * S_PER_RUN_STEP / max(1, n_devices)


def register(subparsers) -> None:
    """Add the ``sweep`` subcommand."""
    p = subparsers.add_parser(
        "sweep",
        help="batch-simulate a grid of gains (fixed-step ROS2 or exponential scheme, vmapped, sharded over devices)",
        description=(
            "Simulate a grid of closed-loop step responses from rest at q = 0 and write one CSV row "
            "per run with its metrics (rise and 2 %% settling time, overshoot, steady-state error, "
            "Table 1 statistics over 4-8 s, tension extremes, saturated fraction). Ranges: "
            "START:STOP:COUNT (add :log, or --log for all), A,B,C, or one value."
        ),
    )
    p.add_argument("--gamma", default="1", metavar="RANGE", help="gamma [N m/rad] (default 1)")
    p.add_argument("--kd", default="1", metavar="RANGE", help="K_d [N m s/rad] (default 1)")
    p.add_argument("--tau2", default="0", metavar="RANGE", help="tau2_star [N] (default 0)")
    p.add_argument("--theta-ref", default="5", metavar="RANGE", help="theta_star [deg] (default 5)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=RANGE",
                   help="sweep any Robot/controller field too, e.g. alpha1=8:9:5, plant.damping=0.1,0.3 "
                        "(plant. or ctrl. prefix: mismatch); repeatable")
    p.add_argument("--log", action="store_true", help="log spacing for every START:STOP:COUNT range")
    p.add_argument("--rate", type=nonneg_float, default=0.0, metavar="HZ",
                   help="control rate [Hz], 0 = continuous law (default 0); the robot runs at 20")
    p.add_argument("--noise", type=nonneg_float, default=0.0, metavar="DEG",
                   help="std of measurement noise on theta [deg] (needs --rate > 0)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--duration", type=positive_float, default=10.0, metavar="S", help="run length [s] (default 10)")
    p.add_argument("--chunk", type=int, default=1024, metavar="N", help="runs per compiled batch (default 1024)")
    p.add_argument("--scheme", choices=("ros2", "exp"), default=None,
                   help="integration scheme: ros2 (default for --rate 0: L-stable Rosenbrock on ~300 graded "
                        "steps) or exp (exponential Rosenbrock-Euler: default for --rate > 0, one step per period)")
    p.add_argument("--h-max", type=positive_float, default=None, metavar="S",
                   help="largest fixed step [s] (default 0.05 for ros2; smaller = more accurate)")
    p.add_argument("--stiffness", action="store_true", help="add K_T at the closed-loop equilibrium [N/mm]")
    p.add_argument("--float32", action="store_true", help="compute in float32 (faster, less accurate)")
    p.add_argument("--params", metavar="FILE.json", help="robot params file (default: the paper's robot); a rig "
                   "params file runs the rig plant (needs --rate > 0; metrics: final/ss error/std/overshoot/rise)")
    p.add_argument("--controller-params", metavar="FILE.json",
                   help="rig plant only: the controller's model from this params file (default: the rig file's)")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV (one row per run)")
    p.add_argument("--npz", metavar="FILE.npz", help="also write every column as arrays")
    p.add_argument("--plot", metavar="FILE.png", help="heat map of --metric over the first two swept axes")
    p.add_argument("--metric", default="settling_time_s", help="metric of the heat map (default settling_time_s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--yes", "--force", dest="yes", action="store_true",
                   help=f"run even when the up-front estimate exceeds {MAX_RUNS:.0e} runs or {MAX_EST_S:g} s")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    """Run ``tendon-jax sweep``."""
    setup_jax()
    import dataclasses

    import jax.numpy as jnp
    import numpy as np

    from . import Controller
    from ._fast import EXP_OPTIONS, EXP_SAMPLED_OPTIONS, SAMPLED_OPTIONS, FastOptions
    from ._sweep import METRICS, parse_range, plot_heatmap, sweep

    if args.chunk < 1:
        raise CliError(f"--chunk: must be >= 1, got {args.chunk}")
    if args.noise > 0 and args.rate == 0:
        raise CliError("--noise needs a sampled-data loop: set --rate > 0")
    if args.metric not in METRICS:
        raise CliError(f"--metric: unknown {args.metric!r}; allowed: {', '.join(METRICS)}")
    from ._cli_analysis import rig_setup
    from ._cli_rig_sim import rig_sweep

    rig = rig_setup(args.params, args.controller_params, 5.0, 0.0, require_feasible=False)
    robot = load_robot(args.params) if rig is None else None
    axes = {}
    try:
        axes["gamma"] = parse_range(args.gamma, log=args.log)
        axes["K_d"] = parse_range(args.kd, log=args.log)
        axes["tau2"] = parse_range(args.tau2, log=args.log)
        axes["theta_ref"] = np.radians(parse_range(args.theta_ref, log=args.log))
        for item in args.param:
            if "=" not in item:
                raise CliError(f"--param: expected NAME=RANGE, got {item!r}")
            name, text = item.split("=", 1)
            axes[name.strip()] = parse_range(text, log=args.log)
    except ValueError as e:
        raise CliError(str(e)) from None
    if rig is not None:
        n_runs = int(np.prod([float(len(v)) for v in axes.values()]))
        if n_runs > MAX_RUNS and not args.yes:
            raise CliError(f"{n_runs:.3g} rig runs: above the budget of {MAX_RUNS:.0e} runs; narrow the ranges, or pass --yes")
        print(f"rig plant: {n_runs} runs of {args.duration:g} s at {args.rate:g} Hz", flush=True)
        return rig_sweep(args, *rig, axes)
    scheme = args.scheme or ("ros2" if args.rate == 0 else "exp")
    if scheme == "ros2":
        base = FastOptions() if args.rate == 0 else SAMPLED_OPTIONS
    else:
        base = EXP_OPTIONS if args.rate == 0 else EXP_SAMPLED_OPTIONS
    options = base if args.h_max is None else dataclasses.replace(
        base, h_max=args.h_max, h0=min(base.h0, args.h_max))
    dtype = jnp.float32 if args.float32 else jnp.float64
    ctrl = Controller.for_robot(robot, theta_ref=float(axes["theta_ref"][0]))
    n_runs = int(np.prod([float(len(v)) for v in axes.values()]))
    from ._fast import step_times

    steps = int(step_times(args.duration, args.rate, options).size - 1)
    est = estimate_seconds(n_runs, steps)
    if (n_runs > MAX_RUNS or est > MAX_EST_S) and not args.yes:
        raise CliError(f"{n_runs:.3g} runs x {steps} steps is estimated at {est:.3g} s ({est / 3600:.3g} h) on the CPU, "
                       f"above the budget ({MAX_RUNS:.0e} runs or {MAX_EST_S:g} s): narrow the ranges, or pass --yes")
    print(f"estimate: {n_runs} runs x {steps} steps ~ {est:.3g} s plus compilation", flush=True)
    from ._cli_cache import cached_program

    res = sweep(robot, ctrl, axes, duration=args.duration, rate=args.rate, noise_std=math.radians(args.noise),
                seed=args.seed, chunk=args.chunk, options=options, stiffness=args.stiffness,
                progress=not args.no_progress, dtype=dtype, runner=cached_program)
    res.to_csv(args.out)
    if args.npz:
        res.to_npz(args.npz)
    if args.plot:
        plot_heatmap(res, args.metric, args.plot)
    ok = int(np.sum(res.metrics["ok"]))
    print(f"{n_runs} runs in {res.wall_s:.2f} s ({n_runs / res.wall_s:.0f} runs/s, first batch incl. compile "
          f"{res.compile_s:.2f} s); {ok}/{n_runs} finite")
    print(f"wrote {args.out}" + (f", {args.npz}" if args.npz else "") + (f" and {args.plot}" if args.plot else ""))
    return 0
