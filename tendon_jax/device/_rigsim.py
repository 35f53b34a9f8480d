"""The whole rig in software: two XM430-W350 on one Protocol 2.0 bus and an NDI Aurora, on
pseudo-terminals, driven by the simulated robot's physics (``tendon-jax rig-sim``).

:class:`RigSim` opens two pseudo-terminals (``os.openpty``): a client opens
``dynamixel_path`` with the real ``dynamixel_sdk`` (its ``PortHandler`` opens the slave
as a serial port) and ``tracker_path`` with scikit-surgerynditracker's ``NDITracker`` (ndicapi) or
:class:`tendon_jax.device.NDISerialTracker`.
Behind them:

- the bus (:class:`._xm430.Bus`) of two :class:`._xm430.XM430` servos: each winds a cable
  on a spool of radius ``r``; the cable's tension is its calibration law of the *true*
  shaft angle, ``u = max(a - k L, 0)``, ``L = L0 - direction (phi - phi0) r``, and loads the
  shaft with ``-direction u r``;
- the robot: a :class:`tendon_jax.device.SimulatedRobot` (the plant of eq. (1)) on its own
  virtual clock, stepped every ``physics_dt`` with those tensions held (the cable path's
  dependence on theta is neglected: the tension follows the spool only);
- the tracker: a :class:`._ndi.SimulatedAurora` with one tool on port handle ``tool_handle``,
  a frame every 1/``tracker_rate`` s (40 Hz, the Aurora's rate) of the tip pose, with its RMS
  error as the quality figure. The host's line rate is read from the pseudo-terminal's
  settings, so a host that does not follow ``COMM`` to 115200 baud gets no replies.

The bus, as the wire is: the servos' Baud Rate register holds ``baudrate`` (1 Mbps, as the lab
sets it; the factory's is 57600), a host whose pseudo-terminal is at another rate gets no reply
(``baud_mismatches`` counts them), and every packet takes its time on the wire, 10 bits a byte
(start, 8 data, stop) at that rate, before its reply goes out: a Sync Read of the two drives'
status blocks (54 bytes each way together) takes 0.54 ms at 1 Mbps and 9.4 ms at 57600, which a
200 Hz loop cannot afford. (The USB adapter's latency timer is not simulated: a pseudo-terminal
has none.)

One physics thread keeps the simulation on the monotonic clock; one thread per port
answers the client. The servos start with their shafts ``turns`` whole turns past the
single-turn reading (so the client must unwrap the power-up position, as on the rig).
Fault injection (tests): ``bus.drop`` / ``bus.corrupt``, :meth:`set_hardware_error`,
``outside_load`` (a force pulling a cable out at its spool; :meth:`wind_back` after it),
``tracker_missing``, ``tracker_out_of_volume``, ``tracker_quality``, ``tracker_freeze``,
``tracker_silent``.
"""

from __future__ import annotations

import math
import os
import select
import sys
import termios
import threading
import time
import tty

import numpy as np

from . import _ndi, _protocol2 as p2
from ._xm430 import BAUD_RATES, ITEMS, PULSES_PER_REV, Bus, XM430

#: termios speed constants -> baud
_BAUD = {getattr(termios, f"B{b}"): b for b in (9600, 19200, 38400, 57600, 115200, 230400, 921600, 1000000, 2000000,
                                                 3000000, 4000000)
         if hasattr(termios, f"B{b}")}


def wire_time(n_bytes: int, baud: int) -> float:
    """Seconds that ``n_bytes`` take on a UART line at ``baud`` (10 bits a byte: start, 8 data, stop)."""
    return 10.0 * n_bytes / baud


def take_lines(buf: bytearray) -> list[str]:
    """The CR-terminated command lines at the start of ``buf``, removed from it, as ASCII text (the
    Aurora's framing); a partial line stays in ``buf`` for the next chunk."""
    out = []
    while b"\r" in buf:
        i = buf.index(b"\r")
        out.append(bytes(buf[:i]).decode("ascii", errors="replace"))
        del buf[:i + 1]
    return out


def _realtime(priority: int) -> bool:
    """SCHED_FIFO for the calling thread (a simulated device answers at once, as the hardware
    does, even on a loaded machine); False without the privilege."""
    if not priority or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(int(priority)))
        return True
    except (PermissionError, OSError):
        return False


class PtyServer:
    """A pseudo-terminal whose slave ``path`` a client opens; ``on_bytes(data) -> [replies]``
    runs on the server thread for every chunk read from the master."""

    def __init__(self, on_bytes, name: str, rt_priority: int = 0):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.on_bytes = on_bytes
        self.rt_priority = rt_priority
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self.thread.start()

    def _serve(self):
        _realtime(self.rt_priority)
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self.master, 4096)
            except OSError:
                return
            try:
                replies = self.on_bytes(data)
            except Exception:  # noqa: BLE001 - a simulator bug must not kill the port silently
                import traceback

                traceback.print_exc()
                continue
            for reply in replies:
                try:
                    os.write(self.master, reply)
                except OSError:
                    return

    def close(self):
        """Stop the thread and close both ends."""
        self._stop.set()
        self.thread.join(timeout=1.0)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


#: The simulated rig's cables (model cables 1, 2): the paper's taut law and a 10 mm spool;
#: cable 2's drive is mounted mirrored (direction -1).
RIG_CABLES = (
    dict(taut_intercept=111.0, taut_slope=436.4, spool_radius=0.010, zero_length=0.250, direction=1),
    dict(taut_intercept=111.0, taut_slope=436.4, spool_radius=0.010, zero_length=0.250, direction=-1),
)


class RigSim:
    """The simulated rig (see the module docstring).

    **Arguments:** ``plant`` (:class:`tendon_jax.Robot`, default the paper's, lumped input),
    ``ids`` of the drives of cables 1 and 2, ``cables`` (tension law and spool per cable,
    default :data:`RIG_CABLES`), ``zero_position`` [pulses]: the calibrated position
    where the cable length is ``zero_length`` (``turns`` whole turns above the power-up
    reading), ``tracker_rate`` [Hz], ``tracker_rms`` (quality figure reported),
    ``physics_dt`` [s], ``servo_substeps``, ``tool_handle``, ``rt_priority``: SCHED_FIFO
    priority of the port threads (the physics thread one less; 0 = normal scheduling);
    ``baudrate``: the drives' line rate (one of the XM430's: 9600, 57600, 115200, 1M, 2M, 3M, 4M,
    4.5M), written to their Baud Rate register (see the module docstring).
    """

    def __init__(self, plant=None, *, ids=(1, 2), cables=RIG_CABLES, zero_position: int = 2048, turns: int = 3,
                 tracker_rate: float = 40.0, tracker_rms: float = 0.12, physics_dt: float = 0.002,
                 servo_substeps: int = 8, tool_handle: int = 10, rt_priority: int = 0,
                 baudrate: int = 1_000_000):
        import tendon_jax as tj

        from ._clock import VirtualClock
        from ._simulated import SimulatedRobot

        self.plant = plant if plant is not None else tj.Robot.paper(input_model="lumped")
        self.ids = tuple(int(i) for i in ids)
        self.cables = tuple(dict(c) for c in cables)
        self.turns = int(turns)
        self.zero_position = int(zero_position) + PULSES_PER_REV * self.turns
        self.tracker_rate = float(tracker_rate)
        self.tracker_rms = float(tracker_rms)
        self.physics_dt = float(physics_dt)
        self.substeps = int(servo_substeps)
        self.tool_handle = int(tool_handle)
        self.lock = threading.RLock()
        # shafts at the calibrated zero: the cables at u(L0) (taut, ~1.9 N with the paper's law)
        self.servos = {i: XM430(i, position=self.zero_position) for i in self.ids}
        codes = {b: c for c, b in BAUD_RATES.items()}
        if baudrate not in codes:
            raise ValueError(f"baudrate: must be one of the XM430's rates {sorted(codes)}, got {baudrate!r}")
        self.baudrate = int(baudrate)
        for s in self.servos.values():  # an EEPROM item: it survives a reboot
            s._store(ITEMS["Baud Rate"].addr, 1, codes[self.baudrate])
        self.baud_mismatches = 0
        self.bus_bytes = [0, 0]  # bytes the drives received and sent (at the right rate)
        self.bus_replies = 0  # status packets sent
        self._bus_free = 0.0  # when the line is free again (monotonic clock)
        self.bus = Bus(self.servos)
        self.clock = VirtualClock()
        self.robot = SimulatedRobot(self.plant, clock=self.clock, ros2_chunk=self.physics_dt)
        self.robot.connect()
        self.robot.enable()
        self.u = np.zeros(2)
        self.theta = 0.0
        self.q = np.zeros(self.plant.n)
        self.frame = 0
        self.frame_pose = None
        self.reset_faults()  # no fault injected: the tracker's switches at their defaults
        self.aurora = _ndi.SimulatedAurora({self.tool_handle: self._tool_frame})
        self._reader = p2.PacketReader()
        self._line = bytearray()
        self._stop = threading.Event()
        self.overruns = 0
        self.rt_priority = int(rt_priority)
        # The port threads must get the interpreter at once when a packet arrives, not after
        # the physics thread's 5 ms switch interval (a 200 Hz client times out otherwise).
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, 1e-4))
        self.dxl = PtyServer(self._on_bus_bytes, "rig-sim dynamixel", self.rt_priority)
        self.tracker = PtyServer(self._on_tracker_bytes, "rig-sim aurora", self.rt_priority)
        self.physics = threading.Thread(target=self._physics, name="rig-sim physics", daemon=True)
        self._step(self.physics_dt)  # one step before the threads: nothing compiles while a client waits
        self.frame_pose = self._pose()
        import gc

        gc.collect()
        gc.freeze()  # the set-up's objects out of the collector's way: no long pauses later
        self.t0 = time.monotonic()
        self.physics.start()
        if self.rt_priority:
            # XLA's worker threads run part of each solve: the real-time physics thread would
            # wait on them at normal priority (a priority inversion). The simulator stands in for
            # hardware that answers in microseconds, so all its threads go real time; a control
            # loop's process must never do this (ControlLoop raises its own thread only).
            for tid in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ():
                try:
                    if os.sched_getscheduler(int(tid)) == os.SCHED_OTHER:
                        os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(max(self.rt_priority - 2, 1)))
                except (PermissionError, OSError):
                    pass

    # --- paths and config -----------------------------------------------------------
    @property
    def dynamixel_path(self) -> str:
        """The Dynamixel bus's serial port (the pseudo-terminal's slave)."""
        return self.dxl.path

    @property
    def tracker_path(self) -> str:
        """The Aurora's serial port (the pseudo-terminal's slave)."""
        return self.tracker.path

    def config_toml(self) -> str:
        """A ``tendon-jax run --config`` TOML matching this rig (ids, geometry, calibration)."""
        lines = [
            "# tendon-jax rig-sim: the simulated rig's configuration",
            f"ids = [{self.ids[0]}, {self.ids[1]}]",
            f"baudrate = {self.baudrate}",
            "# a pretension the drives' current can verify (1 unit of Present Current ~ 0.48 N on the",
            "# 10 mm spool, gear friction ~0.4 N, and the servo still settling)",
            "pretension = [2.0, 2.0]",
            "tension_tolerance = 1.5",
            "",
            "[dynamixel]",
            "latency_timer = 16  # ms (the FTDI default): a status packet times out after 34 ms, so that a stall of",
            "# this simulator on a loaded machine is no bus fault; on the rig set the adapter and this to 1",
            "return_delay_time = 0  # us (factory 500)",
            "",
            "[aurora]",
            "# scikit-surgerynditracker (the vendor SDK, ndicapi) when installed, else this library's client",
            'client = "auto"',
            f"frame_rate = {self.tracker_rate:g}",
            "",
        ]
        for c in self.cables:
            lines += ["[[calibration]]"] + [f"{k} = {v!r}" for k, v in c.items()] + [
                f"zero_position = {self.zero_position}", ""]
        return "\n".join(lines)

    # --- fault injection --------------------------------------------------------------
    def set_hardware_error(self, dxl_id: int, bits: int) -> None:
        """Set a drive's Hardware Error Status bits (0x20 = overload)."""
        with self.lock:
            self.servos[dxl_id].set_hardware_error(bits)

    #: the tracker's fault switches :meth:`inject` sets (see the module docstring)
    TRACKER_FAULTS = ("tracker_missing", "tracker_out_of_volume", "tracker_quality", "tracker_freeze",
                      "tracker_silent")

    def inject(self, *, drop: dict | None = None, corrupt: dict | None = None,
               hardware_error: dict | None = None, outside_load: dict | None = None, **tracker) -> None:
        """Inject faults: ``drop`` / ``corrupt`` {id: number of status packets to lose / corrupt},
        ``hardware_error`` {id: Hardware Error Status bits}, ``outside_load`` {id: force [N]}
        (something pulls that drive's cable out between spool and guide: the force adds to the
        cable's tension on the spool, the drive's current rises to hold it, up to its Goal
        Current; past that the spool pays out cable and the robot's side goes slack; the robot
        itself feels only the cable's own tension), and any of :data:`TRACKER_FAULTS`
        as keywords (``tracker_missing=-1``: MISSING until cleared, ``tracker_silent=True``...)."""
        bad = sorted(set(tracker) - set(self.TRACKER_FAULTS))
        if bad:
            raise ValueError(f"inject: unknown fault {bad[0]!r}; allowed: drop, corrupt, hardware_error, "
                             "outside_load, " + ", ".join(self.TRACKER_FAULTS))
        loads = {int(i): float(f) for i, f in (outside_load or {}).items()}
        for dxl_id, force in loads.items():
            if dxl_id not in self.ids or not (math.isfinite(force) and force >= 0.0):
                raise ValueError(f"outside_load: expected {{drive id in {list(self.ids)}: a finite force >= 0 N}}, "
                                 f"got {{{dxl_id}: {force}}}")
        with self.lock:
            for table, faults in ((self.bus.drop, drop), (self.bus.corrupt, corrupt)):
                for dxl_id, n in (faults or {}).items():
                    table[int(dxl_id)] = int(n)
            for dxl_id, bits in (hardware_error or {}).items():
                self.servos[int(dxl_id)].set_hardware_error(int(bits))
            for dxl_id, force in loads.items():
                self.outside_load[self.ids.index(dxl_id)] = force
            for name, v in tracker.items():
                setattr(self, name, v)

    def reset_faults(self) -> None:
        """Clear every injected fault (bus, drives' error bits, tracker)."""
        with self.lock:
            self.bus.drop.clear()
            self.bus.corrupt.clear()
            for s in self.servos.values():
                s.set_hardware_error(0)
            self.outside_load = [0.0] * len(self.ids)  # [N] on each drive's spool beside its cable
            self.tracker_missing = 0  # frames reported MISSING (-1 = until cleared)
            self.tracker_out_of_volume = False  # the tool outside the characterised volume
            self.tracker_quality = None  # overrides the RMS figure when set
            self.tracker_freeze = False  # repeat the last frame (its number stays)
            self.tracker_silent = False  # no replies at all

    def wind_back(self) -> None:
        """Turn the shafts back to the calibrated zero by hand, as a technician would after an
        outside load paid out cable (:meth:`inject`'s ``outside_load``): each shaft at
        ``zero_position``, at rest; only with the drives' torque off (``RuntimeError`` otherwise)."""
        with self.lock:
            on = [i for i, s in self.servos.items() if s.get("Torque Enable")]
            if on:
                raise RuntimeError(f"wind_back: drive(s) {on} have torque on; a shaft is turned by hand only when off")
            for s in self.servos.values():
                s.phi = self.zero_position * 2 * math.pi / PULSES_PER_REV
                s.omega = s.current = 0.0
                s.publish()

    def register(self, dxl_id: int, name: str) -> int:
        """A drive's control-table item by name (e.g. ``"Torque Enable"``), as it is now."""
        with self.lock:
            return int(self.servos[int(dxl_id)].get(name))

    def control(self, request: dict) -> dict:
        """Answer one request of ``tendon-jax rig-sim --control`` (see :class:`RigSimProcess`):
        ``{"op": "info" | "inject" | "reset" | "wind_back" | "register" | "theta", ...}`` -> ``{"ok": true, ...}``
        or ``{"ok": false, "error": ...}``."""
        try:
            op = request.get("op")
            if op == "info":
                return dict(ok=True, dynamixel_path=self.dynamixel_path, tracker_path=self.tracker_path,
                            zero_position=self.zero_position, ids=list(self.ids), tool_handle=self.tool_handle)
            if op == "inject":
                self.inject(**{k: v for k, v in request.items() if k != "op"})
                return dict(ok=True)
            if op == "reset":
                self.reset_faults()
                return dict(ok=True)
            if op == "wind_back":
                self.wind_back()
                return dict(ok=True)
            if op == "register":
                return dict(ok=True, value=self.register(request["id"], request["name"]))
            if op == "theta":
                with self.lock:
                    return dict(ok=True, value=self.theta, overruns=self.overruns)
            return dict(ok=False, error=f"op: unknown {op!r}; allowed: info, inject, reset, wind_back, register, theta")
        except Exception as e:  # noqa: BLE001 - the reply names it; the simulator keeps serving
            return dict(ok=False, error=f"{type(e).__name__}: {e}")

    def cable_tension(self, k: int) -> float:
        """Tension [N] of cable ``k`` (0, 1) from its drive's true shaft angle."""
        c = self.cables[k]
        s = self.servos[self.ids[k]]
        phi0 = self.zero_position * 2 * math.pi / PULSES_PER_REV
        length = c["zero_length"] - c["direction"] * (s.phi - phi0) * c["spool_radius"]
        return max(c["taut_intercept"] - c["taut_slope"] * length, 0.0)

    # --- threads ----------------------------------------------------------------------
    def _step(self, dt: float) -> None:
        """One physics step: the robot under the cables' present tensions, then the servos.

        The robot's (jitted) integration runs outside the lock, so that a port thread never
        waits for it; the servos' state changes only under the lock.
        """
        with self.lock:
            u = np.array([self.cable_tension(0), self.cable_tension(1)])
        self.robot.write(u)
        self.clock.advance(dt)
        r = self.robot.read()
        h = dt / self.substeps
        with self.lock:
            self.theta = float(r.extra["theta_true"])
            self.q = np.asarray(r.extra["q"], float)
            for j in range(self.substeps):
                last = j == self.substeps - 1  # the registers once, after the last (all under the lock)
                for k, dxl_id in enumerate(self.ids):
                    c = self.cables[k]
                    pull = self.cable_tension(k) + self.outside_load[k]
                    self.servos[dxl_id].step(h, -c["direction"] * pull * c["spool_radius"], publish=last)
            self.u = u

    def _pose(self) -> np.ndarray:
        """The tip sensor's 4x4 pose [mm] in the tracker's frame for the robot's present joint angles,
        written from the robot's geometry, not from the tracker code under test (``AuroraTracker``
        inverts a pose to theta; the two are never each other's check): link k lies at the
        cumulative angle phi_k = q_1 + ... + q_k in the bending plane (z = 0), the tip at
        sum_k l_k (cos phi_k, sin phi_k); the sensor coil's axis, which an Aurora 5-DOF sensor
        reports as its z axis, is the tip tangent (cos phi_n, sin phi_n, 0); its x axis the
        in-plane normal (-sin phi_n, cos phi_n, 0), its y axis z cross x = (0, 0, 1), the plane's
        normal (x, y, z right-handed)."""
        lengths = np.asarray(self.plant.lengths, float)
        phi = np.cumsum(self.q)
        a = float(phi[-1])
        z = np.array([math.cos(a), math.sin(a), 0.0])
        x = np.array([-math.sin(a), math.cos(a), 0.0])
        t = np.eye(4)
        t[:3, 0], t[:3, 1], t[:3, 2] = x, np.cross(z, x), z
        t[:3, 3] = [1e3 * float(np.sum(lengths * np.cos(phi))), 1e3 * float(np.sum(lengths * np.sin(phi))), 0.0]
        return t

    def _physics(self):
        _realtime(max(self.rt_priority - 1, 0))
        k = 0
        while not self._stop.is_set():
            k += 1
            deadline = self.t0 + k * self.physics_dt
            dt = deadline - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            else:
                time.sleep(0)  # behind: still let the port threads answer first
            if dt < -0.05:  # far behind (a loaded machine): skip ahead, count it
                self.overruns += 1
                k = int((time.monotonic() - self.t0) / self.physics_dt)
            self._step(self.physics_dt)

    def _bus_baud(self) -> int | None:
        """The host's line rate on the bus [baud] (None if unknown: a rate set by BOTHER)."""
        try:
            return _BAUD.get(termios.tcgetattr(self.dxl.slave)[2] & termios.CBAUD)
        except (termios.error, OSError):
            return None

    def _on_bus_bytes(self, data: bytes):
        host = self._bus_baud()
        if host is not None and host != self.baudrate:
            # at another rate the drives see framing garbage: nothing is answered
            self.baud_mismatches += 1
            self._reader = p2.PacketReader()
            return []
        # the instruction's bytes take their time on the wire (a pseudo-terminal delivers them at
        # once), after whatever the line still carries (a Sync Write has no reply, but the read
        # sent after it waits for its bytes), then each status packet its Return Delay Time and
        # its own bytes' time
        due = max(time.monotonic(), self._bus_free) + wire_time(len(data), self.baudrate)
        out = []
        for dxl_id, inst, params, ok in self._reader.feed(data):
            with self.lock:
                replies = self.bus.handle(dxl_id, inst, params, ok)
                delay = max((self.servos[i].get("Return Delay Time") for i in self.servos), default=0) * 2e-6
            for reply in replies:
                due += delay + wire_time(len(reply), self.baudrate)
            out += replies
        self.bus_bytes[0] += len(data)
        self.bus_bytes[1] += sum(len(r) for r in out)
        self.bus_replies += len(out)
        self._bus_free = due
        if out:
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        return out

    def _tool_frame(self) -> _ndi.ToolFrame:
        with self.lock:
            # the tracker's frames follow its own clock (as the Aurora's: never the robot's),
            # each the pose of the robot's present state
            frame = int((time.monotonic() - self.t0) * self.tracker_rate)
            if (frame != self.frame or self.frame_pose is None) and not self.tracker_freeze:
                self.frame = frame
                self.frame_pose = self._pose()
                if self.tracker_missing > 0:
                    self.tracker_missing -= 1
            missing = self.tracker_missing != 0
            rms = self.tracker_rms if self.tracker_quality is None else self.tracker_quality
            return _ndi.ToolFrame(None if missing else self.frame_pose, math.nan if missing else rms, self.frame,
                                  self.tracker_out_of_volume)

    def _line_baud(self) -> int | None:
        """The host's line rate [baud], from the pseudo-terminal's settings (None if unknown)."""
        try:
            # the rate in c_cflag (CBAUD), as ndicapi sets it; the separate speed fields may lag
            return _BAUD.get(termios.tcgetattr(self.tracker.slave)[2] & termios.CBAUD)
        except (termios.error, OSError):
            return None

    def _on_tracker_bytes(self, data: bytes):
        self._line += data
        out = []
        for cmd in take_lines(self._line):
            if self.tracker_silent:
                continue
            reply = self.aurora.answer(cmd, self._line_baud())
            if reply is not None:
                out.append(reply)
        return out

    def close(self) -> None:
        """Stop the threads and close the pseudo-terminals."""
        self._stop.set()
        self.physics.join(timeout=1.0)
        sys.setswitchinterval(self._switch)
        self.dxl.close()
        self.tracker.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class RigSimProcess:
    """:class:`RigSim` in its own process (``tendon-jax rig-sim --control``), as the rig's
    devices are: their replies never wait on the client's interpreter lock, and the client's
    busy-polling SDK never waits on the simulator's physics. Same fault-injection API as
    :class:`RigSim` (:meth:`inject`, :meth:`reset_faults`, :meth:`wind_back`, :meth:`register`), over a pipe
    (JSON lines on the child's stdin/stdout; about 0.1 ms a request).

    **Arguments:** ``rt_priority`` (the simulator's SCHED_FIFO priority, 0 = off),
    ``tracker_rate`` [Hz], ``plant_params`` (a params file of the simulated robot),
    ``timeout`` [s] for the child to come up (it compiles the robot's step first).
    """

    def __init__(self, *, rt_priority: int = 60, tracker_rate: float = 40.0, plant_params=None,
                 timeout: float = 120.0):
        import json
        import subprocess

        cmd = [sys.executable, "-m", "tendon_jax.cli", "rig-sim", "--control", "--rt-priority", str(int(rt_priority)),
               "--tracker-rate", repr(float(tracker_rate))]
        if plant_params is not None:
            cmd += ["--plant-params", str(plant_params)]
        self._json = json
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        try:
            ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
            first = self.proc.stdout.readline() if ready else ""
            if not first.startswith("dynamixel="):
                raise RuntimeError(f"rig-sim --control did not start within {timeout:g} s "
                                   f"(exit code {self.proc.poll()}, first line {first!r})")
            info = self._ask("info")
        except BaseException:
            self.close()
            raise
        self.dynamixel_path, self.tracker_path = info["dynamixel_path"], info["tracker_path"]
        self.zero_position, self.ids, self.tool_handle = info["zero_position"], tuple(info["ids"]), info["tool_handle"]

    def _ask(self, op: str, **kw):
        if self.proc.poll() is not None:
            raise RuntimeError(f"rig-sim: the simulator process exited (code {self.proc.returncode})")
        self.proc.stdin.write(self._json.dumps(dict(op=op, **kw)) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"rig-sim: no reply to {op!r} (the simulator process exited: {self.proc.poll()})")
        reply = self._json.loads(line)
        if not reply.get("ok"):
            raise RuntimeError(f"rig-sim: {op}: {reply.get('error')}")
        return reply

    def inject(self, **faults) -> None:
        """As :meth:`RigSim.inject` (dict keys may be ids: they travel as JSON strings)."""
        self._ask("inject", **faults)

    def reset_faults(self) -> None:
        """As :meth:`RigSim.reset_faults`."""
        self._ask("reset")

    def wind_back(self) -> None:
        """As :meth:`RigSim.wind_back`."""
        self._ask("wind_back")

    def register(self, dxl_id: int, name: str) -> int:
        """As :meth:`RigSim.register`."""
        return int(self._ask("register", id=int(dxl_id), name=name)["value"])

    @property
    def theta(self) -> float:
        """The simulated robot's true tip angle [rad] now."""
        return float(self._ask("theta")["value"])

    def close(self) -> None:
        """Stop the simulator (EOF on its stdin) and wait for it (killed after 10 s)."""
        import subprocess

        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdout, self.proc.stdin):
            try:
                f.close()
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
