"""Batched gain sweeps: grids or lists of runs, chunked, sharded over devices and hosts.

A sweep is a set of closed-loop step responses from rest (q = 0) that differ in any
controller gain (``gamma``, ``K_d``, ``tau2``, ``theta_ref``, ``u_max``) or any
:class:`~tendon_jax.Robot` parameter. A plain parameter name (``"alpha1"``) changes
the plant *and* the controller's model of it (a different robot, matched controller);
``"plant.alpha1"`` changes only the plant and ``"ctrl.alpha1"`` only the controller's
model (plant/controller mismatch). Vector fields of the robot (``damping``, ``masses``...)
take a scalar that is broadcast to every link.

Each chunk of runs is one jit-compiled, vmapped call of the fixed-step integrator of
:mod:`tendon_jax._fast` (every member takes the same steps, so sorting or bucketing
buys nothing); the metrics are computed on the device and only they come back to the
host. Memory per run is the recorded theta, u and saturation flags on the step grid
(4 numbers per step: ~10 kB for a 10 s continuous run, ~25 kB at 20 Hz) plus the
integrator state, so a chunk of 1024 runs needs a few tens of MB whatever the grid size.

**Devices**: the chunk's batch axis is sharded over all local JAX devices
(``jax.sharding.NamedSharding`` on a 1-d mesh ``("runs",)``); the chunk size is rounded up
to a multiple of the device count.

**Hosts**: after ``jax.distributed.initialize(...)`` on every host (see
:func:`initialize_distributed`), each process runs the chunks ``i, i + P, i + 2P, ...``
(P processes) on its local devices and the metrics are all-gathered
(``jax.experimental.multihost_utils.process_allgather``), so every process returns the
full table, identical to a single-device run. On a cluster: start the same script on
every host with ``--coordinator HOST0:PORT --num-processes P --process-id i`` (or the
``JAX_COORDINATOR_ADDRESS``/``JAX_NUM_PROCESSES``/``JAX_PROCESS_ID`` environment, or
with no arguments under SLURM, which jax detects) and let process 0 write the outputs.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import Controller
from ._fast import EXP_SAMPLED_OPTIONS, FastOptions, integrate, step_times
from ._robot import Robot

CTRL_GAINS = ("theta_ref", "gamma", "K_d", "tau2", "u_max")
MODEL_FIELDS = ("alpha1", "alpha2", "g0", "g1_coef")
ROBOT_FIELDS = ("lengths", "masses", "inertias", "damping", "alpha1", "alpha2", "g0", "g1_coef", "k_spring")

#: Allowed ranges of swept values (host-side checks).
_RANGES = {
    "gamma": (0.0, False), "K_d": (0.0, True), "tau2": (0.0, True), "u_max": (0.0, False),
    "lengths": (0.0, False), "masses": (0.0, False), "inertias": (0.0, True), "damping": (0.0, True),
}

#: The per-run metrics, in CSV column order, with units.
METRICS = (
    "rise_time_s",          # 10 % -> 90 % of the step, linear interpolation on the grid
    "settling_time_s",      # last exit from the 2 % band (inf: not settled by the end)
    "overshoot_pct",        # 100 max(theta - theta_ref) / step, >= 0
    "steady_state_error_deg",  # |theta(end) - theta_ref|
    "theta_min_deg",        # Table 1 statistics over the window (default 4 <= t <= 8 s)
    "theta_max_deg",
    "theta_rms_deg",
    "mae_deg",              # mean |theta - theta_ref| over the window
    "u_peak_N",             # max applied tension (either cable)
    "u_min_N",              # min applied tension (either cable)
    "saturated_fraction",   # fraction of grid samples (continuous) or periods (20 Hz) clipped
    "ok",                   # 1 if the run stayed finite
)


def parse_range(text: str, *, log: bool = False) -> np.ndarray:
    """Values of a range argument: ``start:stop:count`` (inclusive, linear or ``log``
    spacing; a fourth field ``:log`` or ``:lin`` overrides), a comma list ``a,b,c``, or one number.
    """
    text = str(text).strip()
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) == 4:
                if parts[3] not in ("log", "lin"):
                    raise ValueError
                log = parts[3] == "log"
                parts = parts[:3]
            if len(parts) != 3:
                raise ValueError
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
            if count < 1 or not (math.isfinite(start) and math.isfinite(stop)):
                raise ValueError
            if count > 10_000_000:  # checked before allocating
                raise ValueError(f"range {text!r}: {count} values, more than 1e7 on one axis")
            if log:
                if start <= 0 or stop <= 0:
                    raise ValueError(f"range {text!r}: log spacing needs start and stop > 0")
                return np.logspace(math.log10(start), math.log10(stop), count)
            return np.linspace(start, stop, count)
        vals = np.asarray([float(t) for t in text.split(",")])
    except ValueError as e:
        if str(e).startswith("range"):
            raise
        raise ValueError(f"range {text!r}: expected start:stop:count[:log], a,b,c or a number") from None
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"range {text!r}: values must be finite")
    return vals


@dataclasses.dataclass
class SweepResult:
    """A sweep's table: ``params`` (swept name -> ``(R,)`` values, SI), ``metrics``
    (name -> ``(R,)``), and for a grid the ``axes`` (name -> values) in C order."""

    params: dict
    metrics: dict
    axes: dict | None
    wall_s: float
    compile_s: float

    @property
    def n_runs(self) -> int:
        return len(next(iter(self.metrics.values())))

    def columns(self) -> list[str]:
        return [_column_name(k) for k in self.params] + list(self.metrics)

    def rows(self):
        cols = [_to_io(k, v) for k, v in self.params.items()] + list(self.metrics.values())
        return zip(*cols)

    def to_csv(self, path) -> None:
        """One row per run: the swept parameters (degrees for angles) then :data:`METRICS`."""
        import csv

        from .io._atomic import atomic_write

        with atomic_write(path, "w", newline="") as fh:  # a failure leaves no partial file
            w = csv.writer(fh)
            w.writerow(self.columns())
            for row in self.rows():
                w.writerow([f"{x:.10g}" for x in row])

    def to_npz(self, path) -> None:
        """Every column as an array (plus ``axis_<name>`` for a grid)."""
        data = {c: np.asarray(v) for c, v in zip(self.columns(), zip(*self.rows()))}
        if self.axes:
            data.update({f"axis_{_column_name(k)}": _to_io(k, v) for k, v in self.axes.items()})
        from .io._atomic import atomic_write

        path = str(path) if str(path).endswith(".npz") else f"{path}.npz"  # np.savez's naming
        with atomic_write(path, "wb") as fh:
            np.savez(fh, **data)

    def grid(self, metric: str) -> np.ndarray:
        """A metric reshaped to the grid's axes (C order)."""
        if not self.axes:
            raise ValueError("grid: this sweep is a list of runs, not a grid")
        return np.asarray(self.metrics[metric]).reshape([len(v) for v in self.axes.values()])


def _column_name(name: str) -> str:
    base = name.split(".")[-1]
    return name + ("_deg" if base == "theta_ref" else "")


def _to_io(name, values):
    return np.degrees(values) if name.split(".")[-1] == "theta_ref" else np.asarray(values)


def _split_name(name: str):
    if name.startswith("plant."):
        return "plant", name[6:]
    if name.startswith("ctrl."):
        return "ctrl", name[5:]
    return "both", name


def _check_name_and_values(name, values):
    where, field = _split_name(name)
    if where == "ctrl" and field not in CTRL_GAINS + MODEL_FIELDS:
        raise ValueError(f"{name}: not a controller field; allowed: {', '.join(CTRL_GAINS + MODEL_FIELDS)}")
    if where == "plant" and field not in ROBOT_FIELDS:
        raise ValueError(f"{name}: not a Robot field; allowed: {', '.join(ROBOT_FIELDS)}")
    if where == "both" and field not in CTRL_GAINS + ROBOT_FIELDS:
        raise ValueError(f"{name}: unknown sweep parameter; allowed: {', '.join(CTRL_GAINS + ROBOT_FIELDS)}"
                         " (prefix plant. or ctrl. for a mismatch)")
    vals = np.asarray(values, dtype=float).reshape(-1)
    if vals.size == 0:
        raise ValueError(f"{name}: no values")
    if not np.all(np.isfinite(vals)) and field != "u_max":
        raise ValueError(f"{name}: values must be finite, got {vals[~np.isfinite(vals)][:3]}")
    if field in _RANGES:
        lo, allow_eq = _RANGES[field]
        bad = vals < lo if allow_eq else vals <= lo
        if np.any(bad):
            raise ValueError(f"{name}: must be {'>=' if allow_eq else '>'} {lo}, got {vals[bad][:3]}")
    return vals


def _batched(module, overrides: Mapping[str, np.ndarray], size: int, dtype):
    # Every array leaf gets a leading batch axis; tree_at/tree_map bypass __init__ checks
    # (the values were checked on the host already).
    out = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x, dtype), (size,) + np.shape(x)), module)
    for field, vals in overrides.items():
        base = np.asarray(getattr(module, field))
        new = np.broadcast_to(np.asarray(vals, dtype).reshape((size,) + (1,) * base.ndim), (size,) + base.shape)
        out = eqx.tree_at(lambda m, f=field: getattr(m, f), out, new)
    return out


def _metrics(theta, u, sat, ts, theta_ref, theta0, window, band):
    """Per-run metrics from theta ``(T,)``, u ``(T, 2)``, sat ``(T,)`` on the grid ``ts``."""
    step = theta_ref - theta0
    sgn = jnp.where(step >= 0, 1.0, -1.0)
    scale = jnp.maximum(jnp.abs(step), 1e-12)
    e = (theta - theta_ref) * sgn / scale  # normalised error, > 0 beyond the target
    frac = (theta - theta0) * sgn / scale  # progress 0 -> 1
    idx = jnp.arange(ts.shape[0])

    def first_crossing(level):
        above = frac >= level
        k = jnp.argmax(above)
        k0 = jnp.maximum(k - 1, 0)
        f0, f1 = frac[k0], frac[k]
        w = jnp.where(f1 > f0, (level - f0) / jnp.where(f1 > f0, f1 - f0, 1.0), 1.0)
        t = ts[k0] + jnp.clip(w, 0.0, 1.0) * (ts[k] - ts[k0])
        return jnp.where(jnp.any(above), jnp.where(k == 0, ts[0], t), jnp.inf)

    rise = first_crossing(0.9) - first_crossing(0.1)
    outside = jnp.abs(e) > band
    last = jnp.max(jnp.where(outside, idx, -1))
    nxt = jnp.minimum(last + 1, ts.shape[0] - 1)
    a0, a1 = jnp.abs(e[jnp.maximum(last, 0)]), jnp.abs(e[nxt])
    w = jnp.where(a0 > a1, (a0 - band) / jnp.where(a0 > a1, a0 - a1, 1.0), 1.0)
    t_settle = ts[jnp.maximum(last, 0)] + jnp.clip(w, 0.0, 1.0) * (ts[nxt] - ts[jnp.maximum(last, 0)])
    settle = jnp.where(last < 0, ts[0], jnp.where(last >= ts.shape[0] - 1, jnp.inf, t_settle))
    in_win = (ts >= window[0] - 1e-9) & (ts <= window[1] + 1e-9)
    cnt = jnp.maximum(jnp.sum(in_win), 1)

    def win(x):  # NaN when the run does not reach the window
        return jnp.where(jnp.any(in_win), x, jnp.nan)

    deg = 180.0 / math.pi
    finite = jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(u))
    return {
        "rise_time_s": rise,
        "settling_time_s": settle,
        "overshoot_pct": 100.0 * jnp.maximum(jnp.max(e), 0.0),
        "steady_state_error_deg": deg * jnp.abs(theta[-1] - theta_ref),
        "theta_min_deg": win(deg * jnp.min(jnp.where(in_win, theta, jnp.inf))),
        "theta_max_deg": win(deg * jnp.max(jnp.where(in_win, theta, -jnp.inf))),
        "theta_rms_deg": win(deg * jnp.sqrt(jnp.sum(jnp.where(in_win, theta**2, 0.0)) / cnt)),
        "mae_deg": win(deg * jnp.sum(jnp.where(in_win, jnp.abs(theta - theta_ref), 0.0)) / cnt),
        "u_peak_N": jnp.max(u),
        "u_min_N": jnp.min(u),
        "saturated_fraction": jnp.mean(sat.astype(theta.dtype)),
        "ok": finite.astype(theta.dtype),
    }


def run_metrics(plant, ctrl, key, *, duration, rate, noise_std, options, window, band, stiffness):
    """The metrics of one run (traced; vmap it): a step from rest at q = 0 to ``ctrl.theta_ref``."""
    n = plant.n
    dtype = plant.lengths.dtype
    y0 = jnp.zeros((2 * n,), dtype)

    def record(y, u, sat):
        return jnp.mean(y[:n]), u, sat

    (theta, u, sat), _ = integrate(plant, ctrl, y0, duration, rate=rate, noise_std=noise_std, key=key,
                                   options=options, record=record)
    ts = jnp.asarray(step_times(duration, rate, options), dtype)
    if rate > 0:
        # One flag per control period: the last sample of each period repeats the held value.
        sat = sat[:-1]
    out = _metrics(theta, u, sat, ts, ctrl.theta_ref, jnp.zeros((), dtype), window, band)
    if stiffness:
        from . import _stiffness

        eq = _stiffness.closed_loop_equilibrium(plant, ctrl, throw=False)
        K = _stiffness.closed_loop_joint_stiffness(plant, ctrl, eq.q)
        kt = _stiffness.tip_stiffness(plant, eq.q, K, eq.u).K_T
        out["K_T_N_per_mm"] = jnp.where(eq.ok, 1e-3 * kt, jnp.nan)
    return out


class _Progress:
    def __init__(self, total, enabled, desc="sweep"):
        self.total, self.done, self.enabled, self.t0, self.desc = total, 0, enabled, time.perf_counter(), desc
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm  # optional

                self.bar = tqdm(total=total, desc=desc, unit="run", file=sys.stderr)
            except ImportError:
                self._print()

    def _print(self):
        el = time.perf_counter() - self.t0
        rate = self.done / el if el > 0 and self.done else 0.0
        width = 30
        fill = int(width * self.done / max(self.total, 1))
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        sys.stderr.write(f"\r{self.desc} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} runs"
                         f"  {rate:7.0f} runs/s  eta {eta:5.1f} s ")
        sys.stderr.flush()

    def update(self, k):
        self.done += k
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(k)
        else:
            self._print()

    def close(self):
        if self.enabled:
            if self.bar is not None:
                self.bar.close()
            else:
                sys.stderr.write("\n")


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> None:
    """``jax.distributed.initialize`` for a multi-host sweep (call once per process, first).

    Arguments as in jax (coordinator ``"host:port"`` of process 0); ``None`` lets jax read
    ``JAX_COORDINATOR_ADDRESS``/``JAX_NUM_PROCESSES``/``JAX_PROCESS_ID`` or the cluster
    environment (SLURM, ...).
    """
    kw = {}
    if coordinator is not None:
        kw.update(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    jax.distributed.initialize(**kw)


def sweep(
    plant: Robot,
    ctrl: Controller,
    axes: Mapping[str, Sequence[float]] | None = None,
    *,
    runs: Mapping[str, Sequence[float]] | None = None,
    duration: float = 10.0,
    rate: float = 0.0,
    noise_std: float = 0.0,
    seed: int = 0,
    chunk: int = 1024,
    options: FastOptions | None = None,
    window: tuple[float, float] = (4.0, 8.0),
    band: float = 0.02,
    stiffness: bool = False,
    progress: bool = True,
    devices: Sequence | None = None,
    dtype=None,
    runner=None,
) -> SweepResult:
    """Run a grid (``axes``: name -> values, Cartesian product in C order) or a list
    (``runs``: name -> equal-length values, zipped) of closed-loop step responses.

    ``plant``/``ctrl`` give every value that is not swept (SI units, ``theta_ref`` in rad).
    ``duration`` [s]; ``rate`` [Hz] (0 = continuous law, else sampled-data ZOH);
    ``noise_std`` [rad] on theta (sampled-data; run i uses ``fold_in(PRNGKey(seed), i)``);
    ``chunk`` runs per compiled call (memory bound; rounded up to the device count);
    ``options`` the scheme and fixed step grid (default ``FastOptions()``: ROS2 on its graded
    grid, whose ~300 output times resolve the rise and settling times; when ``rate > 0``
    ``EXP_SAMPLED_OPTIONS``: one exponential step per control period); ``window`` [s] of the Table 1 statistics; ``band``
    the settling band (0.02 = 2 %); ``stiffness`` adds ``K_T_N_per_mm`` (transverse tip
    stiffness at the closed-loop equilibrium, :mod:`tendon_jax._stiffness`);
    ``devices`` (default all local devices) the batch is sharded over. Under
    ``jax.distributed`` the chunks are split over the processes and every process returns
    the full result. Returns a :class:`SweepResult` (metrics :data:`METRICS`). ``runner(name,
    fn, args, static=...)`` runs the compiled chunk on one device in one process (the CLI passes
    :func:`tendon_jax._cli_cache.cached_program`, which keeps the traced program on disk).
    """
    if (axes is None) == (runs is None):
        raise ValueError("axes/runs: give exactly one of axes (a grid) or runs (a list)")
    if ctrl.n != plant.n:
        raise ValueError(f"ctrl.n: the controller is for {ctrl.n} links, the plant has {plant.n}")
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk: expected an integer >= 1, got {chunk!r}")
    if not (0 < band < 1):
        raise ValueError(f"band: expected a fraction in (0, 1), got {band!r}")
    if not (window[0] <= window[1]):
        raise ValueError(f"window: expected (t0, t1) with t0 <= t1, got {window!r}")
    if noise_std > 0 and rate == 0:
        raise ValueError("noise_std: measurement noise needs a sampled-data loop (rate > 0)")
    if options is None:
        options = FastOptions() if rate == 0 else EXP_SAMPLED_OPTIONS
    spec = axes if axes is not None else runs
    checked = {name: _check_name_and_values(name, vals) for name, vals in spec.items()}
    if axes is not None:
        mesh_vals = np.meshgrid(*checked.values(), indexing="ij")
        params = {k: v.reshape(-1) for k, v in zip(checked, mesh_vals)}
        grid_axes = dict(checked)
    else:
        lengths = {k: len(v) for k, v in checked.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"runs: every list must have the same length, got {lengths}")
        params, grid_axes = checked, None
    n_runs = len(next(iter(params.values())))

    if dtype is None:
        dtype = jnp.result_type(float)
    devices = list(jax.local_devices()) if devices is None else list(devices)
    n_dev = len(devices)
    chunk = int(math.ceil(min(chunk, max(n_runs, 1)) / n_dev) * n_dev)
    n_chunks = int(math.ceil(n_runs / chunk))
    n_proc, proc = jax.process_count(), jax.process_index()
    mine = list(range(proc, n_chunks, n_proc))
    n_local = int(math.ceil(n_chunks / n_proc))  # every process runs as many calls (padding)

    plant_over, ctrl_over = {}, {}
    for name, vals in params.items():
        where, field = _split_name(name)
        if where in ("plant", "both") and field in ROBOT_FIELDS:
            plant_over[field] = vals
        if where == "ctrl" or (where == "both" and field in CTRL_GAINS + MODEL_FIELDS):
            ctrl_over[field] = vals

    mesh = jax.sharding.Mesh(np.asarray(devices), ("runs",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))
    static = dict(duration=float(duration), rate=float(rate), noise_std=float(noise_std), options=options,
                  window=(float(window[0]), float(window[1])), band=float(band), stiffness=bool(stiffness))
    fn = _compiled(static)
    base_key = jax.random.PRNGKey(seed)

    def chunk_inputs(c):
        lo = c * chunk
        idx = np.minimum(np.arange(lo, lo + chunk), n_runs - 1)  # pad by repeating the last run
        pl = _batched(plant, {k: v[idx] for k, v in plant_over.items()}, chunk, dtype)
        ct = _batched(ctrl, {k: v[idx] for k, v in ctrl_over.items()}, chunk, dtype)
        keys = jax.vmap(lambda i: jax.random.fold_in(base_key, i))(jnp.asarray(idx))
        return jax.device_put((pl, ct, keys), sharding)

    bar = _Progress(n_runs, progress)
    out_local = []
    t_start = time.perf_counter()
    compile_s = 0.0
    for j in range(n_local):
        c = mine[j] if j < len(mine) else mine[-1] if mine else 0
        args = chunk_inputs(c)
        t0 = time.perf_counter()
        if runner is not None and n_dev == 1 and n_proc == 1:
            res = runner("sweep", lambda a: fn(*a), args, static=repr(sorted(static.items())))
        else:
            res = fn(*args)
        res = {k: np.asarray(v) for k, v in res.items()}
        if j == 0:
            compile_s = time.perf_counter() - t0
        out_local.append(res)
        bar.update(min(chunk, n_runs - c * chunk) * n_proc if j < len(mine) else 0)
    bar.close()
    local = {k: np.stack([r[k] for r in out_local]) for k in out_local[0]}  # (n_local, chunk)
    if n_proc > 1:
        from jax.experimental import multihost_utils

        gathered = multihost_utils.process_allgather(local)  # (n_proc, n_local, chunk)
        # chunk c was run by process c % P as its (c // P)-th call
        merged = {k: np.stack([v[c % n_proc, c // n_proc] for c in range(n_chunks)]) for k, v in gathered.items()}
    else:
        merged = {k: v[:n_chunks] for k, v in local.items()}
    order = [k for k in METRICS if k in merged] + [k for k in merged if k not in METRICS]
    metrics = {k: merged[k].reshape(-1)[:n_runs] for k in order}
    wall = time.perf_counter() - t_start
    return SweepResult(params=params, metrics=metrics, axes=grid_axes, wall_s=wall, compile_s=compile_s)


_CACHE: dict = {}


def _compiled(static):
    key = tuple(sorted((k, v) for k, v in static.items()))
    if key not in _CACHE:
        f = jax.vmap(lambda pl, ct, k: run_metrics(pl, ct, k, **static))
        _CACHE[key] = jax.jit(f)
    return _CACHE[key]


def plot_heatmap(result: SweepResult, metric: str, path, *, x: str | None = None, y: str | None = None,
                 log: bool | None = None, title: str | None = None) -> None:
    """Heat map of ``metric`` over two swept grid axes (default: the first two with more
    than one value; any other axis must have a single value). Writes ``path`` (png/pdf)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not result.axes:
        raise ValueError("plot_heatmap: needs a grid sweep (axes), not a list of runs")
    if metric not in result.metrics:
        raise ValueError(f"metric: unknown {metric!r}; allowed: {', '.join(result.metrics)}")
    multi = [k for k, v in result.axes.items() if len(v) > 1]
    y = y or (multi[0] if multi else None)
    x = x or (multi[1] if len(multi) > 1 else None)
    if x is None or y is None or x == y:
        raise ValueError("plot_heatmap: needs two swept axes with more than one value each")
    others = [k for k in multi if k not in (x, y)]
    if others:
        raise ValueError(f"plot_heatmap: axes {others} also vary; fix them to one value to plot {y} x {x}")
    names = list(result.axes)
    data = result.grid(metric)
    data = np.moveaxis(data, [names.index(y), names.index(x)], [0, 1]).reshape(len(result.axes[y]), len(result.axes[x]))
    xv, yv = _to_io(x, result.axes[x]), _to_io(y, result.axes[y])
    if log is None:
        # log axes for log-spaced grids (constant ratio between neighbours)
        def geometric(v):
            return len(v) > 2 and np.all(v > 0) and np.allclose(np.diff(np.log(v)), np.log(v[1] / v[0]), rtol=1e-6)

        log = geometric(xv) and geometric(yv)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    shown = np.where(np.isfinite(data), data, np.nan)
    m = ax.pcolormesh(xv, yv, shown, shading="nearest", cmap="viridis")
    if np.any(~np.isfinite(data)):
        ax.pcolormesh(xv, yv, np.where(np.isfinite(data), np.nan, 1.0), shading="nearest", cmap="Greys", vmin=0, vmax=2)
    if log:
        ax.set_xscale("log")
        ax.set_yscale("log")
    fig.colorbar(m, ax=ax, label=metric + ("  (grey: inf / not settled)" if np.any(~np.isfinite(data)) else ""))
    ax.set_xlabel(_column_name(x))
    ax.set_ylabel(_column_name(y))
    ax.set_title(title or f"{metric} over {_column_name(y)} x {_column_name(x)} ({result.n_runs} runs)")
    fig.tight_layout()
    from .io._atomic import atomic_write

    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format=Path(path).suffix.lstrip(".").lower() or "png", dpi=120)
    plt.close(fig)


def grid_product(axes: Mapping[str, Sequence[float]]):
    """The runs of a grid as a list of dicts (C order), for inspection."""
    names = list(axes)
    return [dict(zip(names, vals)) for vals in itertools.product(*axes.values())]
