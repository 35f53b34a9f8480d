"""The simulated rig: the identified rig plant behind the device protocol.

What the real rig does with a tension command, in software: the loop writes the law's tensions
``u`` [N]; the drives turn them into commanded cable lengths with the rig's calibration
(:class:`tendon_jax.LengthCommand`, as the paper's rig did), follow them with their lag, and the
cables, elastic and one-sided, bend the robot (:class:`tendon_jax.RigPlant`). A read reports theta
as the tracker estimates it (``tip_reading``) and, as ``current_tensions``, the cables' actual tensions (what the drives'
currents hold), which on the rig are *not* the commanded ones.

Between reads the plant runs ROS2 steps of the rig's mechanics (the same step as
:func:`tendon_jax.rig_closed_loop`'s fast path), in chunks of at most ``chunk`` seconds with
``substeps`` steps each, one jitted program compiled in :meth:`connect`.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from ._base import Device, DeviceError, MotorStatus, Reading
from ._clock import MonotonicClock


class SimulatedRig(Device):
    """The rig plant stepped in real time or as fast as possible (a tension-commanded device).

    **Arguments:**

    - ``rig``: the :class:`tendon_jax.RigPlant` simulated (from a ``plant: rig`` params file);
    - ``command``: the drives' tension -> length law (:class:`tendon_jax.LengthCommand`);
    - ``clock``: the loop's clock (share it with the loop);
    - ``noise_std``: std of white noise on the measured theta [rad];
    - ``sample_rate``: the theta sensor's rate [Hz] (40 for an Aurora; ``None``: every read);
    - ``chunk``: longest integration chunk [s] (default 5 ms), ``substeps`` ROS2 steps each;
    - ``slack``: how much the drives pay out when they are disabled [m] (the cables go slack);
    - ``seed``: noise seed; ``history``: how many written commands ``writes`` keeps;
    - ``tip_reading``: how the tracker's pose becomes the theta read (:attr:`tendon_jax.Estimator.tip_reading`:
      ``"angle"`` = mean(q), ``"position"`` = the equal-angle bend nearest the tip point, as
      :class:`AuroraTracker` with ``method="position"``); ``extra["theta_true"]`` is that estimate
      without noise, ``extra["q"]`` the configuration.
    """

    def __init__(self, rig, command, *, clock=None, noise_std: float = 0.0, sample_rate: float | None = None,
                 chunk: float = 0.005, substeps: int = 10, slack: float = 0.02, seed: int = 0, history: int = 1000,
                 tip_reading: str = "angle"):
        super().__init__()
        from .._rig import TIP_READINGS

        if tip_reading not in TIP_READINGS:
            raise ValueError(f"tip_reading: expected one of {', '.join(TIP_READINGS)}, got {tip_reading!r}")
        self.tip_reading = tip_reading
        if not noise_std >= 0:
            raise ValueError(f"noise_std: must be >= 0 rad, got {noise_std}")
        if not (math.isfinite(chunk) and chunk > 0):
            raise ValueError(f"chunk: must be a finite time > 0 s, got {chunk}")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps: must be an integer >= 1, got {substeps!r}")
        if sample_rate is not None and not (math.isfinite(sample_rate) and sample_rate > 0):
            raise ValueError(f"sample_rate: must be a rate > 0 Hz or None (every read), got {sample_rate}")
        self.rig, self.command = rig, command
        self.n = rig.n
        self.clock = clock if clock is not None else MonotonicClock()
        self.noise_std = float(noise_std)
        self.sample_rate = sample_rate
        self.chunk, self.substeps, self.slack = float(chunk), substeps, float(slack)
        self._rng = np.random.default_rng(seed)
        self.writes: collections.deque = collections.deque(maxlen=history)
        self.reads = 0
        self._advance = None

    def _build(self):
        import jax

        from .._fast import geometry
        from .._rig import _rig_substeps, cable_tensions

        rig, substeps = self.rig, self.substeps

        @jax.jit
        def advance(L_act, y, a, L_cmd, h):
            # a: the joints' friction anchor (RigPlant.friction_range)
            L_act, y, a = _rig_substeps(rig, geometry(rig.robot), (L_act, y, a), L_cmd, h / substeps, substeps, True)
            u = cable_tensions(rig, y[: rig.n], L_act)
            return L_act, y, a, u

        self._advance = advance
        command = self.command
        self._lengths = jax.jit(lambda u: command.lengths(u))  # tensions -> drive lengths, once per write

    def _connect(self) -> None:
        import jax.numpy as jnp

        from .._rig import _rest_state, cable_tensions

        if self._advance is None:
            self._build()
        # the drives at the rig's home (RigPlant.home: where the runs began), else the zero-tension command
        zero = self._lengths(np.zeros(2))
        self._L_cmd = zero if self.rig.home is None else jnp.asarray(self.rig.home, zero.dtype)
        self._L_act = self._L_cmd
        self._y = _rest_state(self.rig, self._L_cmd)
        self._anchor = self._y[: self.n]
        self._u_cable = cable_tensions(self.rig, self._y[: self.n], self._L_act)
        self._u_written = np.zeros(2)
        # compile now (a 1 us throw-away chunk), never in the loop
        _ = [np.asarray(x) for x in self._advance(self._L_act, self._y, self._anchor, self._L_cmd, 1e-6)]
        self._last_sample = None
        self._last_frame = -1

    def _enable(self) -> None:
        self._t_last = self.clock.now()
        self._t_start = self._t_last
        self.reads = 0

    def _integrate(self, t0: float, t1: float) -> None:
        gap = t1 - t0
        if gap <= 0:
            return
        k = max(1, math.ceil(gap / self.chunk))
        for _ in range(k):
            self._L_act, self._y, self._anchor, self._u_cable = self._advance(self._L_act, self._y, self._anchor,
                                                                              self._L_cmd, gap / k)

    def _read(self) -> Reading:
        now = self.clock.now()
        self._integrate(self._t_last, now)
        self._t_last = now
        k = self.reads
        self.reads += 1
        y = np.asarray(self._y)  # one transfer of the state per read
        if not np.all(np.isfinite(y)):
            raise DeviceError("simulated rig: the plant's state is not finite (the loop drove it unstable)")
        q = y[: self.n]
        theta_true = self._estimate(q)
        theta = theta_true + (self._rng.normal(0.0, self.noise_std) if self.noise_std > 0 else 0.0)
        u_cable = np.asarray(self._u_cable)
        L = np.asarray(self._L_act)
        written = (float(self._u_written[0]), float(self._u_written[1]))
        reading = Reading(t=now, theta=theta, tensions=written, lengths=(float(L[0]), float(L[1])),
                          status=MotorStatus(ok=True, hardware_error=(0, 0), enabled=True),
                          current_tensions=(float(u_cable[0]), float(u_cable[1])), valid=True, sample_id=k + 1,
                          extra={"q": q, "theta_true": theta_true, "L_cmd": np.asarray(self._L_cmd)})
        if self.sample_rate is not None:
            frame = int((now - self._t_start) * self.sample_rate)
            if self._last_sample is not None and frame == self._last_frame:
                return dataclasses.replace(self._last_sample, tensions=written, lengths=reading.lengths,
                                           current_tensions=reading.current_tensions)
            self._last_frame = frame
        self._last_sample = reading
        return reading

    def _write(self, u: np.ndarray) -> None:
        if not np.all(np.isfinite(u)) or np.any(u < 0):
            raise DeviceError(f"simulated rig: tensions must be finite and >= 0 N, got {u}")
        self.writes.append(u.copy())
        self._u_written = u.copy()
        self._L_cmd = self._lengths(u)

    def _disable(self) -> None:
        # Drives off: they stop holding, the spools pay out and the cables go slack.
        if getattr(self, "_L_cmd", None) is not None:
            self._L_cmd = self._L_cmd + self.slack
            self._u_written = np.zeros(2)

    def _disconnect(self) -> None:
        pass

    def _estimate(self, q) -> float:
        if self.tip_reading == "angle":
            return float(np.mean(q))
        from ._aurora import theta_from_position

        lengths = np.asarray(self.rig.robot.lengths, float)
        phi = np.cumsum(q)
        xy = (float(np.sum(lengths * np.cos(phi))), float(np.sum(lengths * np.sin(phi))))
        return theta_from_position(lengths, xy, theta0=float(np.mean(q)))[0]

    @property
    def theta_true(self) -> float:
        """The tracker's noise-free theta at the plant's state (``tip_reading``; ``"angle"``: mean(q)) [rad]."""
        return self._estimate(np.asarray(self._y[: self.n]))
