"""The ``tendon-jax`` command line: thin, it parses, calls the library and prints.

Every bad input ends with one line on stderr (``tendon-jax: error: ...``) and exit
status 2, never a traceback. Units at this edge: degrees, millimetres, newtons,
seconds; the library works in SI and radians.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import math
import sys
from pathlib import Path

SIMULATE_COLUMNS_FIXED = ("time_s", "theta_deg")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


# ---------------------------------------------------------------------------------
# argparse value types (they reject NaN, inf and out-of-range values by name)
# ---------------------------------------------------------------------------------


def finite_float(text: str) -> float:
    """argparse type: a finite float."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    v = finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def nonneg_float(text: str) -> float:
    """argparse type: a finite float >= 0."""
    v = finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        raise CliError(f"{self.prog}: {message}")


# ---------------------------------------------------------------------------------
# shared helpers for subcommands
# ---------------------------------------------------------------------------------


def setup_jax() -> None:
    """Scripts use float64 (the library itself works in float32 and float64)."""
    import jax

    jax.config.update("jax_enable_x64", True)


def load_robot(params: str | None, n: int | None = None):
    """The robot of a params file, or the paper's robot when ``params`` is None."""
    from . import Robot
    from .io import load_params

    if params is None:
        return Robot.paper() if n is None else Robot.paper(n)
    robot, _ = load_params(params)
    return robot


def write_csv(path: str | Path, header: list[str], rows) -> None:
    """Write a CSV file with a header row."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow(row)


def require_matplotlib():
    """Import matplotlib with the Agg backend, or raise a CliError saying how to get it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CliError("--plot needs matplotlib: pip install 'tendon_jax[plot]'") from None
    return plt


# ---------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------


def simulate_columns(n: int) -> list[str]:
    """The columns that ``tendon-jax simulate`` writes, in order, for n links."""
    return (
        ["time_s", "theta_deg"]
        + [f"q{i + 1}_rad" for i in range(n)]
        + ["u1_N", "u2_N", "tip_x_mm", "tip_y_mm", "tip_angle_deg", "saturated"]
    )


def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the robot under the position-and-stiffness controller",
        description=(
            "Simulate the closed loop from rest at q = 0 and write a CSV (and a plot). "
            "The base is at the origin pointing along +x; positive theta bends towards +y."
        ),
    )
    p.add_argument("--theta-ref", type=finite_float, required=True, metavar="DEG",
                   help="target common link angle theta_star [deg]")
    p.add_argument("--gamma", type=positive_float, default=1.0, help="energy-shaping gain gamma [N m/rad] (default 1)")
    p.add_argument("--kd", type=nonneg_float, default=1.0, help="damping-injection gain K_d [N m s/rad] (default 1)")
    p.add_argument("--tau2", type=nonneg_float, default=0.0, metavar="N", help="stiffening input tau2_star [N] (default 0)")
    p.add_argument("--duration", type=positive_float, default=10.0, metavar="S", help="run length [s] (default 10)")
    p.add_argument("--rate", type=nonneg_float, default=20.0, metavar="HZ",
                   help="control rate [Hz], 0 = continuous (default 20, as on the robot)")
    p.add_argument("--dt-save", type=positive_float, default=0.01, metavar="S", help="save interval [s] (default 0.01)")
    p.add_argument("--params", metavar="FILE.json", help="robot params file (default: the paper's robot)")
    p.add_argument("--tip-force", type=finite_float, nargs=2, metavar=("FX", "FY"), default=None,
                   help="constant tip force in the world frame [N]")
    p.add_argument("--noise", type=nonneg_float, default=0.0, metavar="DEG",
                   help="std of measurement noise on theta [deg] (sampled-data only)")
    p.add_argument("--delay", action="store_true", help="one-sample actuation delay (sampled-data only)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--u-max", type=positive_float, default=None, metavar="N", help="tension upper limit [N]")
    p.add_argument("--columns", default=None, metavar="COL,COL",
                   help="write only these columns (default: all; see README)")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV")
    p.add_argument("--plot", metavar="FILE.png", help="also write a plot")
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args) -> int:
    """Run ``tendon-jax simulate``."""
    setup_jax()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from . import Controller, simulate_closed_loop

    robot = load_robot(args.params)
    n = robot.n
    all_cols = simulate_columns(n)
    if args.columns is not None:
        cols = [c.strip() for c in args.columns.split(",") if c.strip()]
        unknown = [c for c in cols if c not in all_cols]
        if unknown or not cols:
            raise CliError(
                f"--columns: unknown column(s) {', '.join(unknown) or '(none given)'}; allowed: {', '.join(all_cols)}"
            )
    else:
        cols = all_cols
    if args.rate == 0 and (args.noise > 0 or args.delay):
        raise CliError("--noise and --delay need a sampled-data loop: set --rate > 0")
    if args.rate > 0 and args.rate * args.duration > 1e6:
        raise CliError(f"--rate: {args.rate} Hz for {args.duration} s is more than 1e6 control periods")
    ctrl = Controller.for_robot(
        robot,
        theta_ref=math.radians(args.theta_ref),
        gamma=args.gamma,
        K_d=args.kd,
        tau2=args.tau2,
        u_max=math.inf if args.u_max is None else args.u_max,
    )
    n_save = int(round(args.duration / args.dt_save)) + 1
    ts = jnp.linspace(0.0, args.duration, n_save)
    tip_force = None if args.tip_force is None else jnp.asarray(args.tip_force)
    traj = simulate_closed_loop(
        robot, ctrl, ts, rate=args.rate, tip_force=tip_force,
        noise_std=math.radians(args.noise), key=jax.random.PRNGKey(args.seed), delay=args.delay,
        throw=False,
    )
    if not bool(traj.ok):
        raise CliError("the solver failed (try a smaller --dt-save, a lower --rate, or other gains)")
    data = {
        "time_s": np.asarray(traj.ts),
        "theta_deg": np.degrees(np.asarray(traj.theta)),
        "u1_N": np.asarray(traj.u[:, 0]),
        "u2_N": np.asarray(traj.u[:, 1]),
        "tip_x_mm": 1e3 * np.asarray(traj.tip[:, 0]),
        "tip_y_mm": 1e3 * np.asarray(traj.tip[:, 1]),
        "tip_angle_deg": np.degrees(np.asarray(traj.tip[:, 2])),
        "saturated": np.asarray(traj.saturated).astype(int),
    }
    for i in range(n):
        data[f"q{i + 1}_rad"] = np.asarray(traj.q[:, i])
    write_csv(args.out, cols, zip(*(data[c] for c in cols)))
    if args.plot:
        _plot_simulation(args.plot, data, args)
    th = data["theta_deg"]
    print(
        f"theta(end) = {th[-1]:.5f} deg (target {args.theta_ref:g}), "
        f"u in [{data['u1_N'].min():.4g}, {max(data['u1_N'].max(), data['u2_N'].max()):.4g}] N, "
        f"min tension {min(data['u1_N'].min(), data['u2_N'].min()):.4g} N, "
        f"saturated samples {int(data['saturated'].sum())}, solver steps {int(traj.num_steps)}"
    )
    print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    return 0


def _plot_simulation(path, data, args) -> None:
    plt = require_matplotlib()
    fig, ax = plt.subplots(3, 1, figsize=(7, 7.5), sharex=True)
    t = data["time_s"]
    ax[0].plot(t, data["theta_deg"], label="theta")
    ax[0].axhline(args.theta_ref, color="k", ls="--", lw=0.8, label="theta_star")
    ax[0].set_ylabel("theta [deg]")
    ax[0].legend()
    ax[1].plot(t, data["u1_N"], label="u1")
    ax[1].plot(t, data["u2_N"], label="u2")
    ax[1].set_ylabel("tension [N]")
    ax[1].legend()
    ax[2].plot(t, data["tip_x_mm"], label="tip x")
    ax[2].plot(t, data["tip_y_mm"], label="tip y")
    ax[2].set_ylabel("tip [mm]")
    ax[2].set_xlabel("time [s]")
    ax[2].legend()
    rate = "continuous" if args.rate == 0 else f"{args.rate:g} Hz"
    fig.suptitle(f"theta*={args.theta_ref:g} deg, gamma={args.gamma:g}, K_d={args.kd:g}, tau2*={args.tau2:g} N, {rate}")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------

#: Modules that add subcommands: each defines ``register(subparsers)``.
_COMMAND_MODULES: tuple[str, ...] = (
    "tendon_jax._cli_analysis",
    "tendon_jax._cli_identify",
    "tendon_jax._cli_device",
    "tendon_jax._cli_sweep",
)


def build_parser() -> argparse.ArgumentParser:
    """The full ``tendon-jax`` argument parser."""
    parser = _Parser(prog="tendon-jax", description="tendon_jax: model, identify, tune and control tendon-driven continuum robots")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _add_simulate(sub)
    for mod in _COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except CliError as e:
        msg = str(e)
        print(msg if msg.startswith("tendon-jax") else f"tendon-jax: error: {msg}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as e:
        print(f"tendon-jax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tendon-jax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
