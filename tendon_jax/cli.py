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


def preload_scipy_lapack() -> bool:
    """Load scipy's two Cython LAPACK/BLAS extension modules without the ``scipy.linalg`` package.

    On CPU, jaxlib takes its LAPACK kernels from ``scipy.linalg.cython_lapack`` and
    ``cython_blas`` the first time a program with a linear solve or an eigenvalue problem is
    lowered (every exported program, whatever it contains), and importing them by name runs the
    whole ``scipy.linalg`` package first. Loaded from their files and filed in ``sys.modules``
    under their names, they are what jaxlib gets (the same modules, the same kernels) in ~0.01 s:
    a warm ``stiffness`` took 2.15 -> 2.01 s (mean of 8 interleaved runs each, 2 cores; session
    31). A later ``import scipy.linalg`` works as usual (only its ``cython_lapack`` attribute is
    not set: Cython code cimports the module). Does nothing when ``scipy.linalg`` is loaded
    already; when a module cannot be found or loaded, it leaves no entry for it (one that loaded
    stays, whole), so jaxlib imports it as usual. Only the command line calls it. Returns whether
    it loaded them.
    """
    import importlib.machinery
    import importlib.util
    import sys

    names = ("scipy.linalg.cython_blas", "scipy.linalg.cython_lapack")
    if "scipy.linalg" in sys.modules or all(n in sys.modules for n in names):
        return False
    try:
        import scipy

        folder = str(Path(scipy.__file__).resolve().parent / "linalg")
        # the files this interpreter would import (its own extension suffixes), found before either runs
        specs = {n: importlib.machinery.PathFinder.find_spec(n, [folder]) for n in names if n not in sys.modules}
        if not all(sp is not None and isinstance(sp.loader, importlib.machinery.ExtensionFileLoader)
                   for sp in specs.values()):
            return False
    except Exception:  # noqa: BLE001 -- not found: jaxlib imports them through scipy.linalg as usual
        return False
    for name, spec in specs.items():
        try:
            module = importlib.util.module_from_spec(spec)  # (an extension module loads here)
            sys.modules[name] = module
            spec.loader.exec_module(module)
        except Exception:  # noqa: BLE001 -- this one did not load: jaxlib imports it as usual
            sys.modules.pop(name, None)  # (a module that did load stays: it is whole)
            return False
    return True


def setup_jax() -> None:
    """float64, the persistent compilation cache (``TENDON_JAX_CACHE``) and quick compilation of the
    programs that run for milliseconds (``TENDON_JAX_QUICK_COMPILE``; see :mod:`tendon_jax._cli_cache`).

    Only the command line changes ``jax.config``; the library works in float32 and float64.
    """
    preload_scipy_lapack()
    import jax

    from ._cli_cache import enable_compilation_cache, enable_quick_compile

    jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()
    enable_quick_compile()


def load_robot(params: str | None, n: int | None = None):
    """The robot of a params file, or the paper's robot when ``params`` is None."""
    from . import Robot
    from .io import load_params

    if params is None:
        return Robot.paper() if n is None else Robot.paper(n)
    robot, _ = load_params(params)
    import json as _json

    try:
        plant = _json.loads(Path(params).read_text()).get("plant", "tension")
    except (OSError, ValueError, AttributeError):
        plant = "tension"
    if plant == "rig":
        raise CliError(f"--params {params}: a rig params file (plant: rig) drives lengths, not tensions; this command "
                       "runs the tension-input plant. Use it with identify, stiffness, tune or replay, or pass a "
                       "tension-input params file")
    return robot


#: ``--help`` text of ``--solver`` (the accuracy of each path is tested in tests/test_fast_run.py).
SOLVER_HELP = (
    "fast (default): the exact-Jacobian exponential Rosenbrock-Euler scheme on a fixed grid (steps <= 2.5 ms "
    "dividing the save interval and the control period; max |dtheta| <= 1e-4 rad = 0.006 deg against the "
    "diffrax core for the paper's robot, a fixed step budget, so it cannot stall); diffrax: the adaptive "
    "Kvaerno5 core (rtol 1e-6, atol 1e-9), any plant, with a step budget"
)

#: Step budgets of the diffrax path on the command line (continuous run; per control period).
DIFFRAX_MAX_STEPS = (20_000, 4_000)


def check_model(robot, ctrl=None, *, allow_outside: bool = False) -> None:
    """Refuse (``CliError``) a non-physical robot, or a ``ctrl.theta_ref`` outside the assignable workspace."""
    from ._diagnose import check_workspace, physical_problems

    probs = physical_problems(robot)
    if probs:
        raise CliError("the robot is not physical or not stabilisable: " + "; ".join(probs))
    if ctrl is not None and not allow_outside:
        try:
            check_workspace(ctrl)
        except ValueError as e:
            raise CliError(f"--theta-ref: {e}") from None


#: ``simulate`` refuses up front a sampled loop whose linearisation grows faster than this per period
#: (certain overflow within a few periods, whatever the clipping); milder instability is simulated.
MAX_RADIUS = 1e3


def check_loop_stability(robot, ctrl, rate: float, *, delay: bool = False, max_radius: float = 1.0) -> None:
    """Raise ``CliError`` if the loop linearised at theta_ref is unstable at ``rate`` [Hz] (0: continuous).

    With ``max_radius`` > 1, only a sampled loop whose spectral radius exceeds it. ``simulate``
    calls it up front with :data:`MAX_RADIUS`, and with 1 when a run diverges, to name the cause.
    """
    from ._cli_cache import cached_program
    from ._diagnose import loop_stability

    st = loop_stability(robot, ctrl, rate, delay=delay, runner=cached_program)
    if st.stable or (rate > 0 and st.radius <= max_radius) or (rate == 0 and max_radius > 1):
        return
    if rate > 0:
        raise CliError(
            f"the {rate:g} Hz loop is unstable with gamma = {float(ctrl.gamma):g}, K_d = {float(ctrl.K_d):g} "
            f"(spectral radius {st.radius:.3g} > 1 of the loop linearised at theta_ref): gains too high for the "
            "rate; lower --gamma/--kd or raise --rate")
    raise CliError(
        f"the continuous loop is unstable with gamma = {float(ctrl.gamma):g}, K_d = {float(ctrl.K_d):g} "
        f"(eigenvalue real part {st.radius:.3g} > 0 at theta_ref): lower --gamma or check the robot's parameters")


def write_csv(path: str | Path, header: list[str], rows) -> None:
    """Write a CSV file with a header row, atomically (a temporary file renamed: never a partial file)."""
    from .io._atomic import atomic_write

    with atomic_write(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow(row)


def save_figure(fig, path: str | Path, dpi: int = 120) -> None:
    """Save a matplotlib figure atomically; the format follows the file name's extension."""
    from .io._atomic import atomic_write

    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format=fmt, dpi=dpi)


#: argparse destinations that name files a command writes, and those it reads.
OUTPUT_ARGS = ("out", "plot", "npz", "log")
INPUT_ARGS = ("params", "controller", "run", "runs", "config", "calibration", "validate")


def check_outputs(args) -> None:
    """Refuse (``CliError``) an output path equal to an input file of the same command, e.g. ``--out`` = ``--params``."""
    from .io._atomic import same_file

    inputs = []
    for name in INPUT_ARGS:
        v = getattr(args, name, None)
        for p in (v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(p, (str, Path)) and str(p):
                inputs.append((name, p))
    for oname in OUTPUT_ARGS:
        out = getattr(args, oname, None)
        if not isinstance(out, (str, Path)) or not str(out):
            continue
        for iname, p in inputs:
            if same_file(out, p):
                flag = "RUN.csv" if iname in ("run", "runs") else "--" + iname.replace("_", "-")
                raise CliError(f"--{oname} {out} is also the input {flag}: refusing to overwrite an input file "
                               "(choose another output path)")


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
    p.add_argument("--params", metavar="FILE.json", help="robot params file (default: the paper's robot); a rig "
                   "params file (plant: rig, from identify with stiffness data) runs the rig plant: lengths "
                   "commanded at --rate, elastic one-sided cables, the drives' lag (columns: see README)")
    p.add_argument("--controller-params", metavar="FILE.json",
                   help="rig plant only: the controller's model from this params file (default: the rig file's "
                   "controller_model, the paper's)")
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
    p.add_argument("--solver", choices=("fast", "diffrax"), default="fast", help=SOLVER_HELP)
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args) -> int:
    """Run ``tendon-jax simulate``."""
    setup_jax()
    import jax
    import numpy as np

    from ._control import Controller

    from ._cli_analysis import rig_setup
    from ._cli_rig_sim import rig_simulate

    rig = rig_setup(args.params, args.controller_params, args.theta_ref, args.tau2, require_feasible=False)
    if rig is not None:
        return rig_simulate(args, *rig)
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
    check_model(robot, ctrl)
    if args.rate > 0:
        check_loop_stability(robot, ctrl, args.rate, delay=args.delay, max_radius=MAX_RADIUS)
    n_save = int(round(args.duration / args.dt_save)) + 1
    if n_save > 1_000_000:
        raise CliError(f"--dt-save: {args.duration:g} s / {args.dt_save:g} s is more than 1e6 saved samples")
    ts = np.linspace(0.0, args.duration, n_save)
    tip_force = None if args.tip_force is None else np.asarray(args.tip_force, float)
    kw = dict(rate=args.rate, tip_force=tip_force, noise_std=math.radians(args.noise),
              key=jax.random.PRNGKey(args.seed) if args.noise > 0 else None, delay=args.delay)
    if args.solver == "fast":
        from ._cli_cache import cached_program
        from ._fast_run import simulate_fast  # no diffrax

        traj = simulate_fast(robot, ctrl, ts, runner=cached_program, **kw)
    else:
        from ._simulate import SolverOptions, simulate_closed_loop

        budget = DIFFRAX_MAX_STEPS[0] if args.rate == 0 else DIFFRAX_MAX_STEPS[1]
        traj = simulate_closed_loop(robot, ctrl, ts, options=SolverOptions(max_steps=budget), throw=False, **kw)
    # On the host from here: each jnp operation on the result would compile (and look up) a program.
    traj = jax.tree_util.tree_map(np.asarray, traj)
    ok = int(traj.result) == 0
    # A link folded beyond +-180 deg is outside any use of the model: the run diverged.
    diverged = ok and not bool(np.all(np.abs(traj.q) <= math.pi))
    if not ok or diverged:
        check_loop_stability(robot, ctrl, args.rate, delay=args.delay)  # names the cause when it is the gains
        what = ("the run diverged (a joint angle beyond 180 deg)" if diverged else
                "the fast scheme produced non-finite values" if args.solver == "fast" else
                f"the diffrax solver failed or hit its step budget ({budget} steps"
                + (" per control period)" if args.rate > 0 else ")"))
        raise CliError(f"{what}: the closed loop is unstable or too stiff for these gains "
                       "(lower --gamma/--kd, or try the other --solver)")
    data = {
        "time_s": traj.ts,
        "theta_deg": np.degrees(np.mean(traj.q, axis=-1)),  # Trajectory.theta
        "u1_N": traj.u[:, 0],
        "u2_N": traj.u[:, 1],
        "tip_x_mm": 1e3 * traj.tip[:, 0],
        "tip_y_mm": 1e3 * traj.tip[:, 1],
        "tip_angle_deg": np.degrees(traj.tip[:, 2]),
        "saturated": traj.saturated.astype(int),
    }
    for i in range(n):
        data[f"q{i + 1}_rad"] = traj.q[:, i]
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
    save_figure(fig, path)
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
        check_outputs(args)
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
