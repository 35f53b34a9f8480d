"""The simulated robot: the plant of eq. (1) behind the device protocol (the default device).

The plant has its own :class:`tendon_jax.Robot` (never the controller's model), and is
integrated on each :meth:`SimulatedRobot.read` from the previous read's time to the
clock's present time with the commanded tensions held constant (zero-order hold).

Two integrators (``integrator=``):

- ``"ros2"`` (default): one jitted ``lax.scan`` of the fixed-step L-stable Rosenbrock
  scheme of :mod:`tendon_jax._fast` (ROS2 with the exact Jacobian, closed-form M(q),
  the core's potential and input matrix) per gap between reads, on the fixed sub-grid
  :data:`SIM_ROS2_OPTIONS` (10 steps of 0.5 ms per 5 ms period). Under the held
  tensions the open-loop plant has modes from ~ -6e5 1/s down to ~ -100 1/s and a
  -64 +- 121i 1/s pair (the paper's robot at theta* = 10 deg); L-stability damps the
  stiff inertial modes in one step and the 0.5 ms steps resolve the slow ones.
- ``"diffrax"``: one jitted diffrax solve per gap (fixed-step Kvaerno3, adaptive
  Kvaerno5 fallback), several times dearer per read.

Accuracy and cost of the default against an adaptive Kvaerno5 solve at rtol 1e-10 in the
same 200 Hz loop (max |dq| ~1e-4 rad over a 10 deg step, ~2x cheaper per period than the
diffrax path): see :data:`SIM_ROS2_OPTIONS`.

Both are compiled once (in the first :meth:`connect`, shared by all robots of the same
structure); values change, shapes never do, so the loop never recompiles
(:data:`TRACE_COUNT` does not move during a run).

Approximation: the command written after a read is applied from that read's time (not
from the write time, a controller latency of ~0.1 ms later), i.e. the plant sees an
ideal ZOH of the commands.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import signal
import time
from typing import Any

import numpy as np

from .._fast import FastOptions
from ._base import BusError, Device, DeviceError, MotorStatus, Reading
from ._clock import MonotonicClock

#: Fault kinds that :class:`SimFault` can inject.
FAULT_KINDS = (
    "drop",  # the tracker loses the sample: reading.valid = False, theta NaN
    "freeze",  # the tracker repeats the last sample (its time stamp ages)
    "nan",  # the reading is "valid" but theta is NaN
    "bus_error",  # read raises BusError
    "write_error",  # write raises BusError
    "motor_fault",  # the drives report a hardware error (overload bit)
    "exception",  # read raises RuntimeError (a bug)
    "keyboard_interrupt",  # read raises KeyboardInterrupt (Ctrl-C)
    "sigterm",  # the process receives SIGTERM during read
    "slow",  # read takes ``value`` s longer (virtual clock: advanced; real: slept)
)


@dataclasses.dataclass(frozen=True)
class SimFault:
    """A fault injected into :class:`SimulatedRobot` for reads ``start <= k < stop``.

    ``kind`` is one of :data:`FAULT_KINDS`; ``k`` counts reads from 0; ``stop=None``
    means until the end; ``value`` is the extra time [s] of ``"slow"``.
    """

    kind: str
    start: int
    stop: int | None = None
    value: float = 0.0

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"kind: must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}")
        if not (isinstance(self.start, int) and self.start >= 0):
            raise ValueError(f"start: must be an integer >= 0, got {self.start!r}")

    def active(self, k: int) -> bool:
        return self.start <= k and (self.stop is None or k < self.stop)


#: The plant integrators of :class:`SimulatedRobot`.
INTEGRATORS = ("ros2", "diffrax")

#: How many times the simulated robot's solves were traced (compiled), by kind.
TRACE_COUNT = {"ros2": 0, "fixed": 0, "adaptive": 0}
_JIT_CACHE: dict = {}


def _finish(plant, sol):
    from .._robot import tip_pose, velocity

    q1, p1 = sol.ys[0][-1], sol.ys[1][-1]
    return (q1, p1, velocity(plant, q1, p1), tip_pose(plant, q1), sol.result._value,
            sol.stats["num_accepted_steps"])


def _term():
    import diffrax

    from .._dynamics import vector_field

    def rhs(t, y, args):
        plant, u, f = args
        q, p = y
        return vector_field(plant, q, p, u, f)

    return diffrax.ODETerm(rhs)


def ros2_grid(chunk: float, options=None) -> np.ndarray:
    """The ROS2 sub-grid of one chunk, as fractions ``(m,)`` of the chunk that sum to 1.

    ``options`` (:class:`tendon_jax._fast.FastOptions`, default :data:`SIM_ROS2_OPTIONS`)
    grades the steps over a chunk of ``chunk`` [s]: ``h0`` after the tension jump at the
    chunk's start, growing by ``growth`` up to ``h_max``. A shorter gap between reads uses
    the same fractions (the same compiled solve), so its steps shrink in proportion.
    """
    from .._fast import graded_steps

    h = graded_steps(float(chunk), SIM_ROS2_OPTIONS if options is None else options)
    return h / h.sum()


def _jitted_ros2():
    """The jitted fixed-grid ROS2 advance of (q, p) over one chunk, shared by every SimulatedRobot.

    ``advance(plant, q, p, u, f, dt, fractions)``: held tensions ``u`` [N] and tip force
    ``f`` [N] over ``[t, t + dt]``, steps ``dt * fractions`` (a ``lax.scan`` of
    :func:`tendon_jax._fast.ros2_step_mechanical`, eq. (1) with the closed-form M(q)).
    Returns one flat array ``(3n + 4,)``: ``(q, p, q_dot, tip pose (x, y, angle), 1.0 if all
    finite else 0.0)`` (one device-to-host transfer per chunk). The plant and the grid
    are arguments: one trace per grid length, values never retrace.
    """
    key = ("ros2",)
    if key not in _JIT_CACHE:
        import jax
        import jax.numpy as jnp

        from .._fast import _drift_qv, _mass, _solve, geometry, ros2_step_mechanical
        from .._robot import input_matrix, tip_pose

        def advance(plant, q, p, u, f, dt, fractions):
            TRACE_COUNT["ros2"] += 1  # runs at trace time only
            geo = geometry(plant)
            n = q.shape[0]

            def mass(qq):
                return _mass(geo, qq)

            def force(qq, vv):
                return _drift_qv(plant, geo, qq, vv, f) + input_matrix(plant, qq) @ u, None

            def body(y, h):
                return ros2_step_mechanical(mass, force, y, h)[0], None

            y, _ = jax.lax.scan(body, jnp.concatenate([q, p]), dt * fractions)
            q1, p1 = y[:n], y[n:]
            ok = jnp.all(jnp.isfinite(y)).astype(y.dtype)[None]
            return jnp.concatenate([y, _solve(mass(q1), p1), tip_pose(plant, q1), ok])

        _JIT_CACHE[key] = jax.jit(advance)
    return _JIT_CACHE[key]


#: The default ROS2 chunk grid (see :func:`ros2_grid`): 10 equal steps of 0.5 ms per 5 ms chunk.
#:
#: Measured (``benchmarks/bench_controller.py --accuracy``: the paper's robot, theta* = 10 deg,
#: gamma = 1, K_d = 1, the 200 Hz loop for 1.5 s, against adaptive Kvaerno5 at rtol 1e-10):
#: max |dq| 9.5e-5 rad (at t = 10 ms, in the step's first periods; 1.7e-5 rad after 0.2 s),
#: theta(end) error -8e-4 deg; 20 x 0.25 ms: 2.6e-5 rad (second order: halving the step
#: divides the error by ~3.6); 5 x 1 ms: 3.1e-4 rad; the diffrax fixed-step path (one
#: Kvaerno3 step per period): 1.3e-4 rad. Grading the steps (small after each tension
#: jump, the stiff modes' transient) bought less than the same number of equal steps.
#: Cost per 5 ms period, read + write, same process: p50 0.43 ms against 0.96 ms for the
#: diffrax path (2 shared CPUs at load ~6).
SIM_ROS2_OPTIONS = FastOptions(h0=5e-4, growth=1.0, h_max=5e-4)


def _jitted_fixed(max_steps: int):
    """One jitted fixed-step solve per ``max_steps``, shared by every SimulatedRobot.

    The plant is an argument (not a closure), so robots with the same structure share
    the compiled function: values change, shapes do not, nothing retraces.
    """
    key = ("fixed", max_steps)
    if key not in _JIT_CACHE:
        import diffrax
        import jax
        import optimistix as optx

        term = _term()
        # Chord (one Jacobian per stage): VeryChord's frozen Jacobian flags divergence
        # on 5 ms steps of this stiff plant, and Newton costs ~5x more.
        solver = diffrax.Kvaerno3(root_finder=optx.Chord(rtol=1e-8, atol=1e-10, norm=optx.max_norm))

        def step(plant, q, p, u, f, t0, t1, dt):
            TRACE_COUNT["fixed"] += 1  # runs at trace time only
            sol = diffrax.diffeqsolve(
                term, solver, t0, t1, dt, (q, p), args=(plant, u, f), saveat=diffrax.SaveAt(t1=True),
                stepsize_controller=diffrax.ConstantStepSize(), max_steps=max_steps, throw=False,
            )
            return _finish(plant, sol)

        _JIT_CACHE[key] = jax.jit(step)
    return _JIT_CACHE[key]


def _jitted_adaptive(options):
    """The jitted adaptive solve for ``options`` (cached per options object)."""
    key = ("adaptive", id(options))
    if key not in _JIT_CACHE or _JIT_CACHE[key][0] is not options:
        import diffrax
        import jax

        term = _term()

        def step(plant, q, p, u, f, t0, t1, dt0):
            TRACE_COUNT["adaptive"] += 1
            sol = diffrax.diffeqsolve(
                term, options.solver, t0, t1, dt0 if options.fixed_step is None else options.fixed_step,
                (q, p), args=(plant, u, f), saveat=diffrax.SaveAt(t1=True),
                stepsize_controller=options.controller(), max_steps=options.max_steps, throw=False,
            )
            return _finish(plant, sol)

        _JIT_CACHE[key] = (options, jax.jit(step))
    return _JIT_CACHE[key][1]


_DEFAULT_OPTIONS = None


def default_solver_options():
    """The fallback solve: Kvaerno5 with a PID controller, rtol 1e-6, atol 1e-9."""
    global _DEFAULT_OPTIONS
    if _DEFAULT_OPTIONS is None:
        from .._simulate import SolverOptions

        _DEFAULT_OPTIONS = SolverOptions()
    return _DEFAULT_OPTIONS


class SimulatedRobot(Device):
    """The plant stepped in real time or as fast as possible, behind the device protocol.

    **Arguments:**

    - ``plant``: the :class:`tendon_jax.Robot` simulated (its own parameters).
    - ``clock``: the loop's clock (:class:`MonotonicClock` for real time,
      :class:`VirtualClock` for as fast as possible); share it with the loop.
    - ``q0``, ``q_dot0``: initial joint angles [rad] and velocities [rad/s] (scalar or ``(n,)``).
    - ``noise_std``: std of white noise on the measured theta [rad].
    - ``delay``: actuation delay in commands (0 = the command acts from the next read on).
    - ``tip_force``: world-frame tip force [N], ``(2,)`` or a function ``t -> (2,)`` of the
      simulated time (held constant over each step).
    - ``faults``: :class:`SimFault` s to inject.
    - ``seed``: noise seed.
    - ``integrator``: ``"ros2"`` (default) or ``"diffrax"`` (:data:`INTEGRATORS`).
      ``"ros2"``: each gap between reads is cut into ceil(gap / ``ros2_chunk``) equal
      chunks, each integrated by one jitted ``lax.scan`` of the fixed-step L-stable ROS2
      scheme of :mod:`tendon_jax._fast` (exact Jacobian, closed-form M(q)) on the graded
      sub-grid :func:`ros2_grid` (``ros2_options``, default :data:`SIM_ROS2_OPTIONS`: equal
      0.5 ms steps). L-stability damps the stiff inertial modes (~ -1e6 1/s) in one step; the
      steps resolve the open-loop oscillation (~ -83 +- 114i 1/s) the held tensions drive. Accuracy and
      cost: see :data:`SIM_ROS2_OPTIONS`. A non-finite result is solved again adaptively
      with diffrax (``options``, counted in ``fallbacks``).
      ``"diffrax"``: the diffrax path below (``fixed_step``, ``options``).
    - ``ros2_chunk``: longest ROS2 chunk [s] (default 5 ms: one chunk per period at 200 Hz).
    - ``ros2_options``: the :class:`tendon_jax._fast.FastOptions` of the chunk grid.
    - ``fixed_step``: diffrax only: longest step [s] of the fixed-step path: each gap
      between reads is integrated by ceil(gap / fixed_step) equal steps of the L-stable
      ESDIRK Kvaerno3 (one step per period at 200 Hz), ~3 ms per period. If a fixed-step
      solve fails (the implicit stage solve does not converge) the gap is solved again
      adaptively with ``options`` (counted in ``fallbacks``). ``None``: adaptive only.
    - ``precompile_fallback``: compile the adaptive diffrax fallback in :meth:`connect` too
      (a real-time loop must never compile), else on its first use (tests). Default
      ``None``: True for ``integrator="diffrax"`` (its fixed-step solve can fail), False
      for ``"ros2"``, whose fallback runs only after a non-finite step (a plant that has
      blown up): then the late compile overruns and the loop safe-stops.
    - ``options``: :class:`tendon_jax.SolverOptions` of the adaptive solve (default
      Kvaerno5 + PID, rtol 1e-6, atol 1e-9).
    - ``max_step_time``: longest single integration [s]; a longer gap between reads (a
      stalled loop) is integrated in several solves.
    - ``sample_rate``: the theta sensor's rate [Hz] (e.g. 40 for an Aurora): between its
      samples a read repeats the last one (same ``t`` and ``sample_id``); ``None``
      (default) = a fresh sample every read.
    - ``history``: how many written commands ``writes`` keeps.

    Readings: ``theta`` = mean(q) + noise, ``pose`` = the true tip pose, ``tensions`` = the
    applied command, ``extra = {"q", "q_dot", "theta_true"}``; ``solver_steps`` counts
    the integrator's steps.
    """

    def __init__(
        self,
        plant,
        *,
        clock=None,
        q0=0.0,
        q_dot0=0.0,
        noise_std: float = 0.0,
        delay: int = 0,
        tip_force: Any = None,
        faults: tuple[SimFault, ...] | list[SimFault] = (),
        seed: int = 0,
        integrator: str = "ros2",
        ros2_chunk: float = 0.005,
        ros2_options=None,
        fixed_step: float | None = 0.005,
        precompile_fallback: bool | None = None,
        options=None,
        max_step_time: float = 0.1,
        sample_rate: float | None = None,
        history: int = 1000,
    ):
        super().__init__()
        if not noise_std >= 0:
            raise ValueError(f"noise_std: must be >= 0 rad, got {noise_std}")
        if not (isinstance(delay, int) and delay >= 0):
            raise ValueError(f"delay: must be an integer >= 0 (commands), got {delay!r}")
        if not max_step_time > 0:
            raise ValueError(f"max_step_time: must be > 0 s, got {max_step_time}")
        import jax

        # Strong-typed leaves: robots built from Python floats (weak types) and from params
        # files then share one compiled solve.
        self.plant = jax.tree_util.tree_map(lambda x: np.array(x, dtype=np.asarray(x).dtype), plant)
        self.n = plant.n
        self.clock = clock if clock is not None else MonotonicClock()
        self.noise_std = float(noise_std)
        self.delay = delay
        self.tip_force = tip_force
        self.faults = tuple(faults)
        self.options = options if options is not None else default_solver_options()
        self.max_step_time = float(max_step_time)
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator: must be one of {', '.join(INTEGRATORS)}, got {integrator!r}")
        if not (math.isfinite(ros2_chunk) and ros2_chunk > 0):
            raise ValueError(f"ros2_chunk: must be a finite time > 0 s, got {ros2_chunk}")
        self.integrator = integrator
        self.ros2_chunk = float(ros2_chunk)
        self.ros2_options = SIM_ROS2_OPTIONS if ros2_options is None else ros2_options
        if fixed_step is not None and not fixed_step > 0:
            raise ValueError(f"fixed_step: must be > 0 s or None, got {fixed_step}")
        self.fixed_step = fixed_step
        if precompile_fallback is None:
            precompile_fallback = integrator == "diffrax"
        self.precompile_fallback = bool(precompile_fallback)
        self.fallbacks = 0
        self._rng = np.random.default_rng(seed)
        self._q0 = np.broadcast_to(np.asarray(q0, float), (self.n,)).copy()
        self._q_dot0 = np.broadcast_to(np.asarray(q_dot0, float), (self.n,)).copy()
        self._step = None
        if sample_rate is not None and not (math.isfinite(sample_rate) and sample_rate > 0):
            raise ValueError(f"sample_rate: must be a rate > 0 Hz or None (every read), got {sample_rate}")
        #: theta sensor rate [Hz]: a new sample every 1/sample_rate s (``None``: every read).
        self.sample_rate = sample_rate
        self.reads = 0
        #: The last ``history`` commands written (bounded).
        self.writes: collections.deque = collections.deque(maxlen=history)
        self.solver_steps = 0

    # --- the jitted step ------------------------------------------------------------
    def _build(self):
        import jax.numpy as jnp

        self._dtype = jnp.result_type(float)
        self._max_fixed_steps = 1 if self.fixed_step is None else int(math.ceil(self.max_step_time / self.fixed_step)) + 1
        self._step_fixed = _jitted_fixed(self._max_fixed_steps)
        self._step = _jitted_adaptive(self.options)
        self._step_ros2 = _jitted_ros2()
        self._fractions = np.asarray(ros2_grid(self.ros2_chunk, self.ros2_options), self._dtype)
        self._jnp = jnp

    def _solve(self, fn, t0, te, dt):
        d = self._dtype
        return fn(self.plant, self._q, self._p, self._u_applied, self._force(t0), np.asarray(t0, d), np.asarray(te, d),
                  np.asarray(dt, d))

    def _ros2(self, t0, dt):
        d = self._dtype
        return self._step_ros2(self.plant, self._q, self._p, self._u_applied, self._force(t0), np.asarray(dt, d),
                               self._fractions)

    def _integrate(self, t0: float, t1: float) -> None:
        if self.integrator == "ros2":
            gap = t1 - t0
            if gap <= 1e-12:
                return
            m = int(math.ceil(gap / self.ros2_chunk - 1e-9))
            h = gap / m
            n = self.n
            for j in range(m):
                ta = t0 + j * h
                out = np.asarray(self._ros2(ta, h))
                if out[-1] != 1.0:
                    self.fallbacks += 1
                    self._integrate_diffrax(ta, ta + h, fixed=False)
                    continue
                self.solver_steps += self._fractions.shape[0]
                self._q, self._p, self._q_dot, self._tip = out[:n], out[n:2 * n], out[2 * n:3 * n], out[3 * n:3 * n + 3]
            return
        self._integrate_diffrax(t0, t1, fixed=self.fixed_step is not None)

    def _integrate_diffrax(self, t0: float, t1: float, fixed: bool) -> None:
        while t1 - t0 > 1e-12:
            te = min(t1, t0 + self.max_step_time)
            out = None
            if fixed:
                m = int(math.ceil((te - t0) / self.fixed_step - 1e-9))
                out = self._solve(self._step_fixed, t0, te, (te - t0) / max(m, 1))
                if int(out[4]) != 0:
                    out = None
                    self.fallbacks += 1
            if out is None:
                out = self._solve(self._step, t0, te, min(self._dt, te - t0))
                if int(out[4]) != 0:
                    raise DeviceError(
                        f"simulated plant: the solve failed on [{t0:.6f}, {te:.6f}] s (diffrax result {int(out[4])})"
                    )
                self._dt = (te - t0) * 2.0 / max(int(out[5]), 1)
            q, p, qd, tip, _, nsteps = out
            self.solver_steps += max(int(nsteps), 1)
            self._q, self._p, self._q_dot, self._tip = q, p, qd, tip
            t0 = te

    def _force(self, t):
        f = self.tip_force
        if f is None:
            return np.zeros(2, self._dtype)
        if callable(f):
            f = f(t - self._t_start)
        return np.asarray(f, self._dtype).reshape(2)

    # --- life cycle -------------------------------------------------------------------
    def _connect(self) -> None:
        from .._robot import momentum

        if self._step is None:
            self._build()
        jnp = self._jnp
        self._q = jnp.asarray(self._q0, self._dtype)
        self._p = momentum(self.plant, self._q, jnp.asarray(self._q_dot0, self._dtype))
        self._q_dot = jnp.asarray(self._q_dot0, self._dtype)
        self._u_applied = np.zeros(2, self._dtype)
        self._queue = collections.deque([np.zeros(2)] * self.delay)
        self._dt = 1e-4
        # Compile both solves now (on a 1 us throw-away solve), never in the loop.
        self._t_start = 0.0
        if self.integrator == "ros2":
            np.asarray(self._ros2(0.0, 1e-6))
            fns = [self._step] if self.precompile_fallback else []
        else:
            fns = [self._step_fixed] if self.fixed_step is not None else []
            if self.fixed_step is None or self.precompile_fallback:
                fns.append(self._step)
        for fn in fns:
            _ = [np.asarray(o) for o in self._solve(fn, 0.0, 1e-6, 1e-6)]
        from .._robot import tip_pose

        self._tip = tip_pose(self.plant, self._q)
        self._last_sample = None
        self._last_frame = -1

    def _enable(self) -> None:
        self._t_last = self.clock.now()
        self._t_start = self._t_last
        self.reads = 0

    def _read(self) -> Reading:
        k = self.reads
        self.reads += 1
        active = {f.kind: f for f in self.faults if f.active(k)}
        if "slow" in active:
            if hasattr(self.clock, "advance"):
                self.clock.advance(active["slow"].value)
            else:
                time.sleep(active["slow"].value)
        now = self.clock.now()
        self._integrate(self._t_last, now)
        self._t_last = now
        if "sigterm" in active:
            os.kill(os.getpid(), signal.SIGTERM)
        if "keyboard_interrupt" in active:
            raise KeyboardInterrupt
        if "exception" in active:
            raise RuntimeError(f"injected exception at read {k}")
        if "bus_error" in active:
            raise BusError(f"injected bus error at read {k} (no status packet)")
        q = np.asarray(self._q)
        theta_true = float(np.mean(q))
        theta = theta_true + (self._rng.normal(0.0, self.noise_std) if self.noise_std > 0 else 0.0)
        hw = (0x20, 0) if "motor_fault" in active else (0, 0)
        status = MotorStatus(
            ok=hw == (0, 0), hardware_error=hw, enabled=True,
            message="" if hw == (0, 0) else "drive 1: overload (injected)",
        )
        tip = np.asarray(self._tip)
        applied = (float(self._u_applied[0]), float(self._u_applied[1]))
        reading = Reading(
            t=now, theta=theta, pose=(float(tip[0]), float(tip[1]), float(tip[2])),
            tensions=applied, status=status, current_tensions=applied,
            valid=True, sample_id=k + 1,
            extra={"q": q, "q_dot": np.asarray(self._q_dot), "theta_true": theta_true},
        )
        if (self.sample_rate is not None and self._last_sample is not None and "freeze" not in active
                and int((now - self._t_start) * self.sample_rate) == self._last_frame):
            # between the sensor's samples: the last one again (the drives' side is fresh)
            return dataclasses.replace(self._last_sample, status=status, tensions=applied, current_tensions=applied)
        if self.sample_rate is not None:
            self._last_frame = int((now - self._t_start) * self.sample_rate)
        if "freeze" in active and self._last_sample is not None:
            reading = dataclasses.replace(self._last_sample, status=status)
        elif "drop" in active:
            reading = dataclasses.replace(reading, theta=math.nan, pose=None, valid=False)
        elif "nan" in active:
            reading = dataclasses.replace(reading, theta=math.nan)
        if "freeze" not in active:
            self._last_sample = reading
        return reading

    def _write(self, u: np.ndarray) -> None:
        k = self.reads - 1
        if any(f.kind == "write_error" and f.active(k) for f in self.faults):
            raise BusError(f"injected bus error on write after read {k}")
        if not np.all(np.isfinite(u)) or np.any(u < 0):
            raise DeviceError(f"simulated drive: tensions must be finite and >= 0 N, got {u}")
        self.writes.append(u.copy())
        self._queue.append(u.copy())
        self._u_applied = np.asarray(self._queue.popleft(), self._dtype)

    def _disable(self) -> None:
        # Drives off: the cables go slack.
        self._u_applied = np.zeros(2, self._dtype)

    @property
    def theta_true(self) -> float:
        """The plant's true theta = mean(q) [rad] at the last read."""
        return float(np.mean(np.asarray(self._q)))

    @property
    def q(self) -> np.ndarray:
        """The plant's joint angles [rad] at the last read."""
        return np.asarray(self._q)
