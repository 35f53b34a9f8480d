"""``tendon-jax run`` and ``tendon-jax export``: the exported controller and the hardware loop.

``export`` writes the controller artefact (:func:`tendon_jax.export_controller`) for given
gains and model; ``run`` runs the fixed-rate loop with it (``--controller FILE``) or with
gains given on the command line. The default device is the simulated robot in real
time; ``--fast`` runs it as fast as possible on a virtual clock. ``--device dynamixel``
(alias ``hardware``) drives the real robot (two XM430-W350 + NDI Aurora) and needs the
``[hardware]`` extra; its cable calibration comes from ``--calibration`` (the
identification's per-cable law) or the ``--config`` TOML. Units at this edge: degrees,
newtons, seconds, hertz.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
from pathlib import Path

from .cli import CliError, finite_float, load_robot, nonneg_float, positive_float, setup_jax

DEVICES = ("sim", "simulated", "dynamixel", "hardware")
LAWS = ("exported", "numpy", "jit")


def _rt_priority(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer priority 0..99, got {text!r}") from None
    if not 0 <= v <= 99:
        raise argparse.ArgumentTypeError(f"expected a SCHED_FIFO priority in 1..99 (0 = off), got {v}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _add_gains(p, *, theta_required: bool) -> None:
    p.add_argument("--params", metavar="FILE.json", help="robot params file for the controller's model (default: the paper's robot)")
    p.add_argument("--theta-ref", type=finite_float, default=None, metavar="DEG",
                   required=theta_required,
                   help="target theta_star [deg]" + ("" if theta_required else " (required without --controller)"))
    p.add_argument("--gamma", type=positive_float, default=1.0, help="energy-shaping gain [N m/rad] (default 1)")
    p.add_argument("--kd", type=nonneg_float, default=1.0, help="damping-injection gain [N m s/rad] (default 1)")
    p.add_argument("--tau2", type=nonneg_float, default=0.0, metavar="N", help="stiffening input tau2_star [N] (default 0)")


def register(subparsers) -> None:
    """Add the ``run`` and ``export`` subcommands."""
    e = subparsers.add_parser(
        "export",
        help="write the exported controller artefact (jax.export + JSON metadata)",
        description=(
            "Export the position-and-stiffness control law with its gains and model parameters to one "
            "JSON artefact (tendon_jax.export_controller), for `tendon-jax run --controller FILE` or "
            "tendon_jax.load_controller on a machine without the model code."
        ),
    )
    _add_gains(e, theta_required=True)
    e.add_argument("--u-max", type=positive_float, default=None, metavar="N",
                   help="tension limit the law clips to [N] (default: none)")
    e.add_argument("--out", required=True, metavar="FILE.json", help="where to write the artefact")
    e.add_argument("--platforms", nargs="+", default=["cpu"], metavar="P", help="jax.export platforms (default cpu)")
    e.set_defaults(func=cmd_export)

    p = subparsers.add_parser(
        "run",
        help="run the (exported) controller in the fixed-rate loop on a device",
        description=(
            "Run the position-and-stiffness controller in a fixed-rate loop with safety limits "
            "and a safe stop (hold the pretension, ramp down, disable), on the simulated robot "
            "(default) or the hardware, logging every period. Precedence: command line, then "
            "--config, then the default. Exit status: 0 completed, 1 stopped by a fault, 2 bad "
            "input, 130 SIGINT, 143 SIGTERM."
        ),
    )
    # Every option defaults to None here, so that "given on the command line" is known;
    # RUN_DEFAULTS fills what neither the command line nor the config set.
    p.add_argument("--device", choices=DEVICES, default=None,
                   help="sim/simulated (default) or dynamixel/hardware (needs the [hardware] extra)")
    p.add_argument("--controller", metavar="FILE.json",
                   help="an exported controller artefact (tendon-jax export / tendon_jax.export_controller)")
    p.add_argument("--params", metavar="FILE.json", help="robot params file for the controller's model (default: the paper's robot)")
    p.add_argument("--theta-ref", type=finite_float, default=None, metavar="DEG",
                   help="target theta_star [deg] (required without --controller)")
    p.add_argument("--gamma", type=positive_float, default=None, help="energy-shaping gain [N m/rad] (default 1)")
    p.add_argument("--kd", type=nonneg_float, default=None, help="damping-injection gain [N m s/rad] (default 1)")
    p.add_argument("--tau2", type=nonneg_float, default=None, metavar="N", help="stiffening input tau2_star [N] (default 0)")
    p.add_argument("--law", choices=LAWS, default=None,
                   help="exported (jax.export, default), numpy (no jax at run time) or jit (library law)")
    p.add_argument("--rate", type=positive_float, default=None, metavar="HZ", help="loop rate [Hz] (default 200)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="run length [s] (default 10)")
    p.add_argument("--log", metavar="FILE", help="per-period log, flushed every period: CSV, or HDF5 for "
                   ".h5/.hdf5 (needs h5py: pip install 'tendon_jax[hdf5]')")
    p.add_argument("--fast", action="store_true", default=None,
                   help="simulated robot only: as fast as possible on a virtual clock")
    p.add_argument("--velocity-cutoff", type=positive_float, default=None, metavar="HZ",
                   help="low-pass cut-off of the theta_dot estimate [Hz] (default 5)")
    # safety
    p.add_argument("--u-min", type=nonneg_float, default=None, metavar="N", help="lowest tension command [N] (default 0)")
    p.add_argument("--u-max", type=positive_float, default=None, metavar="N", help="highest tension command [N] (default 20)")
    p.add_argument("--slew", type=positive_float, default=None, metavar="N_PER_S",
                   help="tension slew-rate limit [N/s] (default 100)")
    p.add_argument("--pretension", type=nonneg_float, nargs=2, default=None, metavar=("U1", "U2"),
                   help="safe-stop pretension [N] (default 0.5 0.5)")
    p.add_argument("--hold", type=nonneg_float, default=None, metavar="S",
                   help="safe stop: hold the pretension this long before ramping down (default 1)")
    p.add_argument("--ramp", type=nonneg_float, default=None, metavar="S",
                   help="safe stop: ramp from the pretension to u_min over this time, then disable (default 0.5)")
    p.add_argument("--tension-tolerance", type=nonneg_float, default=None, metavar="N",
                   help="the hold is verified when the drives' current shows the pretension within this (default 0.5)")
    p.add_argument("--theta-limit", type=positive_float, default=None, metavar="DEG",
                   help="workspace |theta| limit [deg] (default: the model's, 2 deg inside g0 + g1(theta) = 0; "
                        "22.74 for the paper's robot); theta_star must lie 1 deg inside it")
    p.add_argument("--stale-frames", type=positive_float, default=None, metavar="K",
                   help="safe-stop when the sensor's sample is older than K of its own intervals (Aurora: 40 Hz; "
                        "default 3)")
    p.add_argument("--overrun-streak", type=_positive_int, default=None, metavar="K",
                   help="safe-stop after K overruns in a row (0 = never; default 5)")
    p.add_argument("--rt-priority", type=_rt_priority, default=None, metavar="P",
                   help="real time: try SCHED_FIFO priority P (1-99): the loop's thread only on the hardware, every "
                        "thread for the simulated robot (its jitted plant runs on XLA's threads); without the "
                        "privilege the run goes on at normal priority (the summary says which); 0 = off (default 50); "
                        "ignored with --fast (virtual clock)")
    # simulated robot
    p.add_argument("--plant-params", metavar="FILE.json", help="params of the simulated plant (default: the controller's "
                   "robot); a rig params file (plant: rig) simulates the rig: the written tensions become drive "
                   "lengths through its calibration, elastic one-sided cables bend the robot")
    p.add_argument("--noise", type=nonneg_float, default=None, metavar="DEG", help="simulated theta noise std [deg]")
    p.add_argument("--delay", type=_positive_int, default=None, metavar="N", help="simulated actuation delay [periods]")
    p.add_argument("--tip-force", type=finite_float, nargs=2, default=None, metavar=("FX", "FY"), help="simulated tip force [N]")
    p.add_argument("--seed", type=int, default=None, help="noise seed")
    p.add_argument("--sensor-rate", type=positive_float, default=None, metavar="HZ",
                   help="simulated theta sensor rate [Hz] (default: a new sample every period)")
    p.add_argument("--integrator", choices=("ros2", "diffrax"), default=None,
                   help="simulated plant integrator: ros2 (fixed-step L-stable Rosenbrock, default) or diffrax")
    # hardware
    p.add_argument("--port", default=None, help="Dynamixel serial port (default /dev/ttyUSB0)")
    p.add_argument("--baudrate", type=int, default=None, help="Dynamixel baud rate (default 1000000)")
    p.add_argument("--ids", type=int, nargs=2, default=None, metavar=("ID1", "ID2"), help="Dynamixel ids of cables 1 and 2")
    p.add_argument("--tracker", choices=("aurora",), default=None, help="tip tracker (default aurora)")
    p.add_argument("--tracker-port", default=None, help="Aurora serial port (default: probe)")
    p.add_argument("--calibration", metavar="PATH",
                   help="hardware: the cable tension law u(L) = max(a - k L, b + m L) from the identification: a "
                        "directory with the calibration CSVs (fitted here), a params file with meta.calibration "
                        "(tendon-jax identify), or a CableCalibration JSON; the motor geometry comes from two "
                        "[[cable]] tables in --config")
    p.add_argument("--config", metavar="FILE.toml",
                   help="TOML file: top-level keys set options by their long names (rate = 200, calibration = "
                        "\"dir\"; the command line wins), tables [dynamixel], [aurora], two [[cable]] (spool_radius, "
                        "zero_position, zero_length, direction) or two [[calibration]] (the same plus taut_intercept, "
                        "taut_slope, slack_intercept, slack_slope) configure the hardware; every key is checked")
    p.set_defaults(func=cmd_run, _run_parser=p)

    r = subparsers.add_parser(
        "rig-sim",
        help="serve the simulated rig (two XM430 on one Protocol 2.0 bus + an NDI Aurora) on pseudo-terminals",
        description=(
            "The whole rig in software: two XM430-W350 on one Protocol 2.0 bus and an NDI Aurora speaking "
            "its serial protocol, on pseudo-terminals, driven by the simulated robot's physics. The first "
            "line of stdout is 'dynamixel=PATH tracker=PATH config=PATH'; then run e.g. "
            "tendon-jax run --device dynamixel --config PATH --port PATH --tracker-port PATH --theta-ref 10. "
            "Runs until SIGINT/SIGTERM or --duration."
        ),
    )
    r.add_argument("--duration", type=positive_float, default=None, metavar="S", help="serve this long (default: until a signal)")
    r.add_argument("--config-out", metavar="FILE.toml", default=None,
                   help="where to write the run config (default: a file in the temporary directory)")
    r.add_argument("--plant-params", metavar="FILE.json", help="params of the simulated robot (default: the paper's)")
    r.add_argument("--tracker-rate", type=positive_float, default=40.0, metavar="HZ", help="tracker frame rate (default 40)")
    r.add_argument("--rt-priority", type=_rt_priority, default=60, metavar="P",
                   help="SCHED_FIFO priority of the simulated devices' threads, so that they answer at once as the "
                        "hardware does (0 = off; default 60; needs the privilege)")
    r.add_argument("--control", action="store_true",
                   help="take fault-injection requests on stdin, one JSON object a line, and answer each on stdout "
                        "({\"op\": \"inject\", \"drop\": {\"2\": 1}} loses drive 2's next status packet; ops: info, "
                        "inject, reset, wind_back, register, theta); EOF on stdin stops the simulator")
    r.set_defaults(func=cmd_rig_sim)


#: The ``run`` options' defaults (applied after the command line and the config).
RUN_DEFAULTS = {
    "device": "sim", "gamma": 1.0, "kd": 1.0, "tau2": 0.0, "law": "exported", "rate": 200.0, "duration": 10.0,
    "fast": False, "velocity_cutoff": 5.0, "u_min": 0.0, "u_max": 20.0, "slew": 100.0, "pretension": (0.5, 0.5),
    "hold": 1.0, "ramp": 0.5, "tension_tolerance": 0.5, "theta_limit": None, "stale_frames": 3.0,
    "overrun_streak": 5, "rt_priority": 50, "noise": 0.0, "delay": 0, "seed": 0, "integrator": "ros2",
    "port": "/dev/ttyUSB0", "baudrate": 1_000_000, "ids": (1, 2), "tracker": "aurora",
}

#: The keys of the config's tables: name -> (python types, check or None, what is allowed).
_NUM = (int, float)
_TABLE_KEYS = {
    "dynamixel": {
        "watchdog": (_NUM, lambda v: 0 <= v <= 2.54, "a time in [0, 2.54] s"),
        "latency_timer": (_NUM, lambda v: 0 < v <= 255, "the adapter's latency timer in (0, 255] ms"),
        "return_delay_time": (int, lambda v: 0 <= v <= 508 and v % 2 == 0, "an even number of us in 0..508"),
        "zeroing": (str, lambda v: v in ("unwrap", "none"), "'unwrap' or 'none'"),
        "current_limit": (_NUM, lambda v: v > 0, "a current > 0 A (at most the tension cap)"),
        "slack_margin": (_NUM, lambda v: 0 <= v <= 0.05, "a length in [0, 0.05] m"),
        "sync": (bool, None, "true or false"),
    },
    "aurora": {
        "client": (str, lambda v: v in ("auto", "sksurgerynditracker", "serial"),
                   "'auto', 'sksurgerynditracker' or 'serial'"),
        "frame_rate": (_NUM, lambda v: 0 < v <= 1000, "a rate in (0, 1000] Hz"),
        "tool": (int, lambda v: v >= 0, "an integer >= 0"),
        "method": (str, lambda v: v in ("angle", "position"), "'angle' or 'position'"),
        "tip_axis": (int, lambda v: v in (0, 1, 2), "0, 1 or 2"),
        "max_quality": (_NUM, lambda v: v > 0, "a number > 0"),
        "max_off_plane": (_NUM, lambda v: v > 0, "a length > 0 m"),
        "max_disagreement": (_NUM, lambda v: v > 0, "an angle > 0 rad"),
        "base_transform": (list, lambda v: len(v) == 4 and all(isinstance(r, list) and len(r) == 4 and all(
            isinstance(x, _NUM) and not isinstance(x, bool) for x in r) for r in v), "a 4x4 array of numbers"),
    },
}
_CABLE_KEYS = {
    "spool_radius": (_NUM, lambda v: 0 < v < 1, "a radius in (0, 1) m"),
    "zero_position": (int, None, "an integer [pulses]"),
    "zero_length": (_NUM, lambda v: v > 0, "a length > 0 m"),
    "direction": (int, lambda v: v in (1, -1), "1 or -1"),
}
_LAW_KEYS = {
    "taut_intercept": (_NUM, None, "a number [N]"),
    "taut_slope": (_NUM, lambda v: v > 0, "a slope > 0 N/m"),
    "slack_intercept": (_NUM, None, "a number [N]"),
    "slack_slope": (_NUM, None, "a number [N/m]"),
}


def _check_value(where: str, key: str, value, spec) -> None:
    types, ok, allowed = spec
    bad_type = isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,))
    if bad_type or not isinstance(value, types) or (isinstance(value, float) and not math.isfinite(value)):
        raise CliError(f"{where}: key {key!r} = {value!r} ({type(value).__name__}): allowed {allowed}")
    if ok is not None and not ok(value):
        raise CliError(f"{where}: key {key!r} = {value!r}: allowed {allowed}")


def _check_table(where: str, table, keys: dict, required=()) -> dict:
    if not isinstance(table, dict):
        raise CliError(f"{where}: expected a table, got {table!r}")
    for k, v in table.items():
        if k not in keys:
            raise CliError(f"{where}: unknown key {k!r} (allowed: {', '.join(keys)})")
        _check_value(where, k, v, keys[k])
    missing = [k for k in required if k not in table]
    if missing:
        raise CliError(f"{where}: missing key {missing[0]!r} (required: {', '.join(required)})")
    return dict(table)


def _config_option(parser, path, key, value):
    """A top-level TOML key as the ``run`` option of the same long name, checked by its own argparse type."""
    dest = key.replace("-", "_")
    actions = {a.dest: a for a in parser._actions}
    a = actions.get(dest)
    if a is None or dest in ("config", "help") or dest.startswith("_"):
        raise CliError(f"--config: {path}: unknown key {key!r} (allowed: the run options' long names, "
                       "and the tables [dynamixel], [aurora], [[cable]], [[calibration]])")
    where = f"--config: {path}: key {key!r}"
    if isinstance(a, argparse._StoreTrueAction):
        if not isinstance(value, bool):
            raise CliError(f"{where} = {value!r} ({type(value).__name__}): allowed true or false")
        return value
    items = value if a.nargs == 2 else [value]
    if a.nargs == 2 and not (isinstance(value, list) and len(value) == 2):
        raise CliError(f"{where} = {value!r}: allowed a list of 2 values")
    out = []
    for v in items:
        numeric = a.type not in (None, str)
        if isinstance(v, bool) or (numeric and not isinstance(v, (int, float))) or (not numeric and not isinstance(v, str)):
            kind = "a number" if numeric else "a string"
            raise CliError(f"{where} = {v!r} ({type(v).__name__}): allowed {kind}"
                           + (f" ({a.help.split('(')[0].strip()})" if a.help else ""))
        if a.type is int and not isinstance(v, int):
            raise CliError(f"{where} = {v!r}: allowed an integer")
        if a.type is not None:
            try:
                v = a.type(str(v))
            except (argparse.ArgumentTypeError, ValueError) as e:
                raise CliError(f"{where} = {v!r}: {e}") from None
        if a.choices is not None and v not in a.choices:
            raise CliError(f"{where} = {v!r}: allowed {', '.join(map(str, a.choices))}")
        out.append(v)
    return tuple(out) if a.nargs == 2 else out[0]


def _apply_config(args) -> dict:
    """Options: command line > --config > :data:`RUN_DEFAULTS`; returns the checked tables.

    Every top-level key must be a ``run`` option's long name and is checked by that
    option's own type and choices; every table key by :data:`_TABLE_KEYS` and the cable
    keys. Errors are one line naming the key, its value and what is allowed.
    """
    tables = {}
    if args.config:
        import tomllib

        path = Path(args.config)
        try:
            doc = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise CliError(f"--config: no such file {path}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise CliError(f"--config: {path}: {e}") from None
        parser = args._run_parser
        for key, value in doc.items():
            if key in ("dynamixel", "aurora"):
                tables[key] = _check_table(f"--config: {path}: [{key}]", value, _TABLE_KEYS[key])
            elif key == "cable" or (key == "calibration" and not isinstance(value, str)):  # a string: --calibration
                if not isinstance(value, list) or len(value) != 2:
                    raise CliError(f"--config: {path}: need two [[{key}]] tables (model cable 1, then cable 2), "
                                   f"got {value!r}")
                keys = dict(_CABLE_KEYS, **(_LAW_KEYS if key == "calibration" else {}))
                required = tuple(_CABLE_KEYS) + (("taut_intercept", "taut_slope") if key == "calibration" else ())
                tables[key] = [_check_table(f"--config: {path}: [[{key}]] #{i + 1}", t, keys, required)
                               for i, t in enumerate(value)]
            else:
                dest = key.replace("-", "_")
                v = _config_option(parser, path, key, value)
                if getattr(args, dest, None) is None:  # the command line wins
                    setattr(args, dest, v)
    for dest, v in RUN_DEFAULTS.items():
        if getattr(args, dest, None) is None:
            setattr(args, dest, v)
    return tables


def _build_controller(args, robot):
    from . import Controller
    from ._export import NumpyController, controller_from_artefact, export_controller, jitted_law, load_controller

    if args.controller:
        given = [o for o, v in (("--theta-ref", args.theta_ref),) if v is not None]
        if given:
            raise CliError(f"{given[0]}: the gains come from --controller {args.controller}; give one or the other")
        if args.law == "jit":
            raise CliError("--law jit needs gains, not --controller (use exported or numpy)")
        backend = "numpy" if args.law == "numpy" else "jax"
        ctrl = load_controller(args.controller, backend=backend)
        if ctrl.n != robot.n:
            raise CliError(f"--controller: it is for {ctrl.n} links, the robot has {robot.n}")
        return ctrl
    if args.theta_ref is None:
        raise CliError("--theta-ref is required (or give --controller FILE.json)")
    c = Controller.for_robot(robot, theta_ref=math.radians(args.theta_ref), gamma=args.gamma, K_d=args.kd,
                             tau2=args.tau2, u_max=args.u_max)
    if args.law == "jit":
        return jitted_law(c)
    doc = export_controller(c)
    if args.law == "numpy":
        return NumpyController(controller_from_artefact(doc, backend="numpy").params, robot.n)
    return controller_from_artefact(doc, backend="jax")


def _hardware_backends() -> dict:
    """The SDK objects of the hardware device; ``{}`` = the real ones (tests substitute fakes).

    Keys: ``port_handler``, ``packet_handler``, ``group_sync_write``, ``group_sync_read``
    (passed to :class:`DynamixelCableDrive`) and ``tracker`` (to :class:`AuroraTracker`).
    """
    return {}


def load_cable_calibration(path: str):
    """The identification's :class:`tendon_jax.io.CableCalibration` from ``path``.

    ``path``: a directory with the calibration CSVs (:func:`tendon_jax.io.fit_calibration`),
    a params file whose ``meta`` holds ``calibration`` (``tendon-jax identify``), or a JSON
    object of :meth:`~tendon_jax.io.CableCalibration.to_dict`.
    """
    import json

    from .io import CableCalibration, fit_calibration

    p = Path(path)
    if p.is_dir():
        return fit_calibration(p)[0]
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise CliError(f"--calibration: no such file or directory {p}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CliError(f"--calibration: {p}: not a calibration directory nor valid JSON ({e})") from None
    if isinstance(doc, dict) and isinstance(doc.get("meta"), dict) and "calibration" in doc["meta"]:
        doc = doc["meta"]["calibration"]
    elif isinstance(doc, dict) and "robot" in doc:
        raise CliError(f"--calibration: {p} is a params file without meta.calibration (fit one with tendon-jax identify)")
    try:
        return CableCalibration.from_dict(doc)
    except ValueError as e:
        raise CliError(f"--calibration: {p}: {e}") from None


_LAW_FIELDS = ("taut_intercept", "taut_slope", "slack_intercept", "slack_slope")


def drive_calibrations(args, tables) -> list:
    """The two :class:`DriveCalibration` s (model cables 1, 2) from ``--calibration`` and the TOML tables."""
    from .device import DriveCalibration

    cable, full = tables.get("cable"), tables.get("calibration")
    if cable is not None and full is not None:
        raise CliError("--config: give either [[cable]] (motor geometry) or [[calibration]] tables, not both")
    rows = cable if cable is not None else full
    name = "[[cable]]" if cable is not None else "[[calibration]]"
    if rows is not None and (not isinstance(rows, list) or len(rows) != 2 or not all(isinstance(r, dict) for r in rows)):
        raise CliError(f"--config: need two {name} tables (model cable 1, then cable 2), got {rows!r}")
    cal_path = args.calibration
    if cal_path is None and args.params and rows is not None and not any(k in r for r in rows for k in _LAW_FIELDS):
        # the identification's params file carries its calibration
        from .io import load_params

        meta = load_params(args.params)[1]
        if "calibration" in meta:
            cal_path = args.params
    try:
        if cal_path is not None:
            if rows is None:
                raise CliError(
                    "--calibration: the motor geometry is robot-specific: add two [[cable]] tables "
                    "(spool_radius, zero_position, zero_length, direction) to --config"
                )
            law = load_cable_calibration(cal_path)
            return [DriveCalibration.from_cable_calibration(law, **r) for r in rows]
        if full is None:
            raise CliError(
                "--device hardware needs the cable calibration: --calibration PATH (the identification's law) with "
                "two [[cable]] tables in --config, or two [[calibration]] tables (taut_intercept, taut_slope, "
                "[slack_intercept, slack_slope,] spool_radius, zero_position, zero_length, direction)"
            )
        return [DriveCalibration(**c) for c in full]
    except (TypeError, ValueError) as e:
        raise CliError(f"calibration: {e}") from None


def _hardware_device(args, robot, tables, clock):
    backends = _hardware_backends()
    need = [("dynamixel_sdk", "dynamixel-sdk", ("port_handler", "packet_handler", "group_sync_write", "group_sync_read")),
            {"serial": ("serial", "pyserial"), "sksurgerynditracker": ("sksurgerynditracker", "scikit-surgerynditracker"),
             # auto: scikit-surgerynditracker if present, else this library's client on pyserial
             "auto": ("serial", "pyserial or scikit-surgerynditracker")}[tables.get("aurora", {}).get("client", "auto")]
            + (("tracker",),)]
    missing = [pkg for m, pkg, keys in need
               if not all(k in backends for k in keys) and importlib.util.find_spec(m) is None]
    if missing:
        raise CliError(
            f"--device {args.device} needs the hardware extra (missing {', '.join(missing)}): "
            "pip install 'tendon_jax[hardware]'"
        )
    import numpy as np

    from .device import AuroraTracker, DynamixelCableDrive, HardwareRig
    from .device._dynamixel import check_watchdog, watchdog_for_rate

    calibration = drive_calibrations(args, tables)
    dyn = dict(tables.get("dynamixel", {}))
    # the drives' own stop if this process dies or stalls: sized to the loop's rate (the fixed
    # 100 ms default was two periods at 20 Hz, one late period from a stop)
    dyn.setdefault("watchdog", watchdog_for_rate(args.rate))
    why = check_watchdog(float(dyn["watchdog"]), args.rate)
    if why:
        raise CliError(f"--config [dynamixel] {why}")
    if dyn["watchdog"] == 0:
        print("tendon-jax: warning: [dynamixel] watchdog = 0: no bus watchdog; if this process dies or hangs the "
              "drives hold their last goal", file=sys.stderr)
    drive_kw = {k: backends[k] for k in ("port_handler", "packet_handler", "group_sync_write", "group_sync_read")
                if k in backends}
    try:
        drive = DynamixelCableDrive(args.port, baudrate=args.baudrate, ids=tuple(args.ids), calibration=calibration,
                                    u_max=args.u_max, clock=clock, **drive_kw, **dyn)
        aur = dict(tables.get("aurora", {}))
        if "base_transform" in aur:
            aur["base_transform"] = np.asarray(aur["base_transform"], float)
        if "tracker" in backends:
            aur["tracker"] = backends["tracker"]
        tracker = AuroraTracker(np.asarray(robot.lengths), port=args.tracker_port, clock=clock, **aur)
    except TypeError as e:
        raise CliError(f"--config: {e}") from None
    bus = drive.period_bus_time()
    if bus > 0.8 / args.rate:  # the law, the tracker and the log need the rest of the period
        print(f"tendon-jax: warning: one period's bus traffic takes ~{1e3 * bus:.1f} ms at {drive.baudrate} baud "
              f"(latency timer {drive.latency_timer:g} ms, Return Delay Time "
              f"{'500 (factory)' if drive.return_delay_time is None else drive.return_delay_time} us), "
              f"over 80 % of the {1e3 / args.rate:g} ms period: expect overruns; raise the drives' baud rate "
              "(1 Mbps), set the adapter's latency timer and [dynamixel] latency_timer to 1 ms, or lower --rate",
              file=sys.stderr)
    return HardwareRig(drive, tracker, clock=clock)


def cmd_export(args) -> int:
    """Run ``tendon-jax export``."""
    setup_jax()
    from . import Controller
    from ._export import export_controller

    robot = load_robot(args.params)
    ctrl = Controller.for_robot(robot, theta_ref=math.radians(args.theta_ref), gamma=args.gamma, K_d=args.kd,
                                tau2=args.tau2, u_max=math.inf if args.u_max is None else args.u_max)
    doc = export_controller(ctrl, args.out, platforms=tuple(args.platforms),
                            extra_meta={"params_file": args.params, "command": "tendon-jax export"})
    p = doc["params"]
    u_max = "none" if p["u_max"] is None else f"{p['u_max']:g} N"
    print(f"wrote {args.out}: n = {doc['n']}, {doc['dtype']}, platforms {', '.join(doc['platforms'])}; "
          f"theta* = {math.degrees(p['theta_ref']):g} deg, gamma = {p['gamma']:g} N m/rad, K_d = {p['K_d']:g} N m s/rad, "
          f"tau2* = {p['tau2']:g} N, u_max = {u_max}")
    print(f"run it: tendon-jax run --controller {args.out} [--device sim|dynamixel ...]")
    return 0


def _interrupted(guard, when: str) -> int:
    print(f"tendon-jax: {guard.kind} {when}: stopped before the device was touched", file=sys.stderr)
    return guard.exit_code


def _rig_plant_spec(path):
    """The :class:`tendon_jax.io.PlantSpec` of ``path`` if it is a rig params file (``plant: rig``), else ``None``."""
    if not path:
        return None
    from .io import load_plant

    try:
        spec = load_plant(path)
    except ValueError as e:
        raise CliError(str(e)) from None
    return spec if spec.rig is not None else None


def cmd_run(args) -> int:
    """Run ``tendon-jax run``; the exit status is the summary's (0, 1, 130, 143)."""
    from .device._signals import SignalGuard

    # SIGINT/SIGTERM from here on only set a flag (never an exception inside jax's import,
    # a compile or a callback); each step below and every stage of the loop polls it
    with SignalGuard() as guard:
        tables = _apply_config(args)
        setup_jax()
        if guard.pending():
            return _interrupted(guard, "during start-up")
        loop, ctrl = _build_run(args, tables, guard)
        if guard.pending():
            return _interrupted(guard, "while building the controller and the device")
        summary = loop.run(args.duration)
    print(summary)
    target = ctrl.params[0]
    if math.isfinite(summary.theta_final_deg):
        print(f"theta error at the end: {summary.theta_final_deg - math.degrees(target):+.4f} deg "
              f"(target {math.degrees(target):g} deg); controller: {ctrl.backend}, "
              f"clock: {'virtual' if args.fast else 'real time'}")
    if summary.faults:
        print(f"tendon-jax: run stopped safely: {summary.stop_reason} (stage {summary.stage}); "
              f"drives {'disabled' if summary.disabled else 'NOT confirmed off: check them'}", file=sys.stderr)
    return summary.exit_code


def _build_run(args, tables, guard):
    """The loop of ``run``: the model, the device, the controller and the limits (CliError on bad input)."""
    import numpy as np

    from .device import ControlLoop, MonotonicClock, SafetyLimits, SimulatedRobot, VirtualClock, workspace_limit

    hardware = args.device in ("dynamixel", "hardware")
    if args.log and Path(args.log).suffix.lower() in (".h5", ".hdf5") and importlib.util.find_spec("h5py") is None:
        raise CliError(f"--log: {Path(args.log).name} is an HDF5 log, which needs h5py: pip install 'tendon_jax[hdf5]' "
                       "(or log to a .csv file)")
    if hardware and args.fast:
        raise CliError("--fast: only the simulated robot can run on a virtual clock")
    if args.rate * args.duration > 1e7:
        raise CliError(f"--rate: {args.rate} Hz for {args.duration} s is more than 1e7 periods")
    robot = load_robot(args.params)
    bound = math.degrees(workspace_limit(robot))
    theta_limit = args.theta_limit if args.theta_limit is not None else min(bound, 30.0)
    if theta_limit > bound:
        raise CliError(f"--theta-limit: {theta_limit:g} deg is beyond the model's own limit {bound:.2f} deg "
                       "(2 deg inside g0 + g1(theta) = 0, where the law loses authority)")
    clock = VirtualClock() if args.fast else MonotonicClock()
    if hardware:
        device = _hardware_device(args, robot, tables, clock)
    else:
        rig_spec = _rig_plant_spec(args.plant_params)
        plant = rig_spec.rig.robot if rig_spec is not None else (load_robot(args.plant_params) if args.plant_params else robot)
        if plant.n != robot.n:
            raise CliError(f"--plant-params: the plant has {plant.n} links, the controller's model {robot.n}")
        if rig_spec is not None:
            if args.tip_force is not None or args.delay or args.integrator != "ros2":
                raise CliError("--plant-params: the simulated rig (a rig params file) takes no --tip-force, --delay or "
                               "--integrator diffrax (its drives' lag and cables are the rig's own)")
            from .device._simulated_rig import SimulatedRig

            device = SimulatedRig(rig_spec.rig, rig_spec.length_command, clock=clock,
                                  noise_std=math.radians(args.noise), sample_rate=args.sensor_rate, seed=args.seed,
                                  tip_reading=rig_spec.tip_reading)
        else:
            device = SimulatedRobot(
                plant, clock=clock, noise_std=math.radians(args.noise), delay=args.delay,
                tip_force=None if args.tip_force is None else np.asarray(args.tip_force, float), seed=args.seed,
                integrator=args.integrator, sample_rate=args.sensor_rate,
                # real time: the integrator's default (diffrax: precompile its fallback, never compile
                # mid-run); on a virtual clock a late compile only costs time
                precompile_fallback=False if args.fast else None,
            )
    ctrl = _build_controller(args, robot)
    try:
        limits = SafetyLimits(
            u_min=args.u_min, u_max=args.u_max, slew_rate=args.slew,
            theta_min=-math.radians(theta_limit), theta_max=math.radians(theta_limit),
            pretension=tuple(args.pretension),
        )
    except ValueError as e:
        raise CliError(f"safety limits: {e}") from None
    try:
        loop = ControlLoop(device, ctrl, rate=args.rate, limits=limits, clock=clock,
                           velocity_cutoff=args.velocity_cutoff, overrun_streak=args.overrun_streak,
                           stale_frames=args.stale_frames, hold_time=args.hold, ramp_time=args.ramp,
                           tension_tolerance=args.tension_tolerance, log=args.log, signals=guard,
                           realtime_priority=None if args.fast else args.rt_priority,
                           # the rig: the loop thread only (a FIFO XLA pool could starve the USB-serial
                           # link); the simulated robot: every thread (its plant runs on XLA's pool)
                           realtime_scope="loop" if hardware else "process")
    except ImportError as e:  # an HDF5 log without h5py
        raise CliError(f"--log: {e}") from None
    except ValueError as e:
        raise CliError(str(e)) from None
    return loop, ctrl


def cmd_rig_sim(args) -> int:
    """Run ``tendon-jax rig-sim``: serve the simulated rig until a signal (or ``--duration``)."""
    import json
    import select
    import tempfile
    import time

    from .device._signals import SignalGuard

    # the plant's small solves on the physics thread itself: no XLA worker thread at normal
    # priority for the (real-time) physics thread to wait on
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    with SignalGuard() as guard:
        setup_jax()
        import jax

        # run each small solve on the calling (real-time physics) thread: with asynchronous
        # dispatch it would wait on XLA's worker threads at normal priority (a priority inversion)
        jax.config.update("jax_cpu_enable_async_dispatch", False)
        from .device._rigsim import RigSim

        plant = load_robot(args.plant_params) if args.plant_params else None
        rig = RigSim(plant, tracker_rate=args.tracker_rate, rt_priority=args.rt_priority)
        try:
            if args.config_out:
                cfg = Path(args.config_out)
            else:
                fd, name = tempfile.mkstemp(prefix="rig-sim-", suffix=".toml")
                os.close(fd)
                cfg = Path(name)
            cfg.write_text(rig.config_toml())
            print(f"dynamixel={rig.dynamixel_path} tracker={rig.tracker_path} config={cfg}", flush=True)
            t_end = math.inf if args.duration is None else time.monotonic() + args.duration
            while not guard.pending() and time.monotonic() < t_end:
                if not args.control:
                    time.sleep(0.05)
                    continue
                # --control: one JSON request a line on stdin, one reply a line on stdout; EOF stops
                ready, _, _ = select.select([sys.stdin], [], [], 0.05)
                if not ready:
                    continue
                line = sys.stdin.readline()
                if not line:
                    break
                try:
                    request = json.loads(line)
                    reply = rig.control(request) if isinstance(request, dict) else dict(
                        ok=False, error="a request is a JSON object")
                except json.JSONDecodeError as e:
                    reply = dict(ok=False, error=f"not JSON: {e}")
                print(json.dumps(reply), flush=True)
        finally:
            rig.close()
        print(f"rig-sim: stopped ({guard.kind or 'duration'}); physics steps late: {rig.overruns}", file=sys.stderr)
    return 0
