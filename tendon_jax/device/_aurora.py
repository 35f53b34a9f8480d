"""The NDI Aurora tip tracker on scikit-surgerynditracker: tip pose -> theta estimate.

The robot measures only theta (Sec. 6.1): an electromagnetic sensor at the tip gives a
4x4 pose in the tracker frame (translation in mm, NaN when the sensor is lost). With the
robot's base pose in the tracker frame (``base_transform``), the tip pose in the base
frame (base along +x, bending in the x-y plane) gives theta for a constant-curvature
bend, i.e. all q_i = theta:

- from the tip *angle*: the tip tangent's angle is q_sum = n theta, so theta = angle / n;
- from the tip *position*: solve sum_i l_i (cos((i+1) theta), sin((i+1) theta)) = (x, y)
  for theta by Gauss-Newton (the tip of the n-link model of the same bend).

Quality check: a reading is invalid when the pose is NaN (sensor lost), the NDI quality
figure exceeds ``max_quality``, the tip leaves the bending plane by more than
``max_off_plane``, or the two estimates disagree by more than ``max_disagreement``.
A repeated frame number keeps the old time stamp, so the loop sees the sample age (the
Aurora updates at ~40 Hz, slower than a 200 Hz loop).

The tracker is scikit-surgerynditracker's ``NDITracker`` (ndicapi) when that package is
importable (``client="auto"``, the default; the ``[hardware]`` extra), else this library's own
client of the Aurora's serial protocol (:class:`tendon_jax.device.NDISerialTracker`); tests
inject a fake with the same API (``tracker=``). ndicapi's serial reads wait up to 5 s for a
reply (``VTIME`` = 50, ``ndicapi_serial_unix.cxx``): :class:`AuroraTracker` cuts that to
0.1 s (the finest ``VTIME``) on the port it opened, so that a silent Aurora is a
``SensorError`` (ndicapi's timeout, raised by ``ndicapy``) after 0.1 s, not 5 s. ndicapi holds
the GIL for a whole command, so a simulated Aurora must run in another process than an
ndicapi client (``tendon-jax rig-sim`` does).
"""

from __future__ import annotations

import importlib.util
import math
import os
from typing import Sequence

import numpy as np

from ._base import Device, LifecycleError, Reading, SensorError
from ._clock import MonotonicClock


#: The ``client`` values of :class:`AuroraTracker`.
CLIENTS = ("auto", "sksurgerynditracker", "serial")


#: Port status bits of an NDI TX/BX reply: 0x40 out of volume, 0x80 partially out of volume.
_OUT_OF_VOLUME_BITS = 0x40 | 0x80


def _shorten_read_timeout(port: str, tenths: int = 1) -> None:
    """Set the serial port's read timeout (termios ``VTIME``) to ``tenths`` of a second.

    ndicapi opens the port with ``VTIME`` = 50 (5 s) and never changes it after its probe: a
    silent Aurora would stall ``get_frame`` (and, since ndicapi holds the GIL, the process)
    for 5 s. The settings belong to the device, not to a file descriptor, so a second
    descriptor can change them; ndicapi's later ``COMM`` keeps ``VTIME``.
    """
    import termios

    fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        attrs = termios.tcgetattr(fd)
        attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 0, int(tenths)
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    finally:
        os.close(fd)


def _tip_xy(lengths: np.ndarray, theta: float) -> np.ndarray:
    k = np.arange(1, lengths.shape[0] + 1)
    return np.array([np.sum(lengths * np.cos(k * theta)), np.sum(lengths * np.sin(k * theta))])


def theta_from_position(lengths: Sequence[float], xy, theta0: float = 0.0, iters: int = 20) -> tuple[float, float]:
    """theta [rad] whose equal-angle bend puts the tip nearest ``xy`` [m]; returns (theta, residual [m]).

    ``lengths``: ``(n,)`` link lengths [m]. Gauss-Newton on the scalar theta from ``theta0``.
    """
    lengths = np.asarray(lengths, dtype=float)
    xy = np.asarray(xy, dtype=float)
    k = np.arange(1, lengths.shape[0] + 1)
    th = float(theta0)
    for _ in range(iters):
        r = _tip_xy(lengths, th) - xy
        j = np.array([-np.sum(lengths * k * np.sin(k * th)), np.sum(lengths * k * np.cos(k * th))])
        step = float(j @ r) / float(j @ j)
        th -= step
        if abs(step) < 1e-14:
            break
    return th, float(np.linalg.norm(_tip_xy(lengths, th) - xy))


def pose_for_theta(lengths, theta: float, base_transform=None) -> np.ndarray:
    """The 4x4 tip pose (tracker frame, mm) of an equal-angle bend theta [rad].

    The sensor's z axis is the tip tangent (as for an Aurora 5-DOF coil).
    """
    lengths = np.asarray(lengths, float)
    k = np.arange(1, lengths.shape[0] + 1)
    x = float(np.sum(lengths * np.cos(k * theta)))
    y = float(np.sum(lengths * np.sin(k * theta)))
    a = lengths.shape[0] * theta
    t = np.eye(4)
    # columns: sensor x, y, z axes in the base frame; z = tangent (cos a, sin a, 0)
    t[:3, 2] = [math.cos(a), math.sin(a), 0.0]
    t[:3, 0] = [-math.sin(a), math.cos(a), 0.0]
    t[:3, 1] = np.cross(t[:3, 2], t[:3, 0])
    t[:3, 3] = [1e3 * x, 1e3 * y, 0.0]
    base = np.eye(4) if base_transform is None else np.asarray(base_transform, float)
    return base @ t


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def theta_from_pose(
    pose_tracker: np.ndarray,
    base_transform: np.ndarray,
    lengths: Sequence[float],
    *,
    tip_axis: int = 2,
    translation_unit: float = 1e-3,
) -> dict[str, float]:
    """theta estimates from a 4x4 tip pose in the tracker frame.

    ``base_transform``: pose of the robot base in the tracker frame (translation in the
    tracker's unit); ``tip_axis``: which column of the sensor rotation is the tip tangent
    (2 = the sensor's z axis, as for Aurora 5-DOF coils); ``translation_unit``: metres
    per tracker unit (NDI: mm). Returns ``x, y, z`` [m] and ``angle`` [rad] in the base
    frame, ``theta_angle`` = angle / n, ``theta_position`` and its ``residual`` [m].
    """
    lengths = np.asarray(lengths, dtype=float)
    n = lengths.shape[0]
    t = _rigid_inverse(np.asarray(base_transform, float)) @ np.asarray(pose_tracker, float)
    p = t[:3, 3] * translation_unit
    d = t[:3, tip_axis]
    angle = math.atan2(d[1], d[0])
    theta_angle = angle / n
    theta_pos, res = theta_from_position(lengths, p[:2], theta0=theta_angle)
    return {
        "x": float(p[0]), "y": float(p[1]), "z": float(p[2]), "angle": angle,
        "theta_angle": theta_angle, "theta_position": theta_pos, "residual": res,
    }


class AuroraTracker(Device):
    """The NDI Aurora behind the device protocol (read only).

    **Arguments:**

    - ``lengths``: ``(n,)`` link lengths of the robot [m] (e.g. ``Robot.paper().lengths``).
    - ``settings``: the NDITracker settings dict (default ``{"tracker type": "aurora"}``,
      plus ``"serial port": port`` when ``port`` is given).
    - ``tool``: index of the tip sensor in the tracker's port handles.
    - ``base_transform``: 4x4 pose of the robot base in the tracker frame (mm).
    - ``method``: ``"angle"`` (theta = tip angle / n, default) or ``"position"``.
    - ``max_quality``: largest acceptable NDI quality figure (lower is better).
    - ``max_off_plane`` [m], ``max_disagreement`` [rad]: consistency checks (``inf`` = off).
    - ``tracker``: inject an object with the NDITracker API (tests).
    - ``client``: ``"auto"`` (default: ``"sksurgerynditracker"`` when it is importable, else
      ``"serial"``), ``"sksurgerynditracker"`` (the vendor SDK, ndicapi) or ``"serial"``: this
      library's own client of the Aurora's serial protocol
      (:class:`tendon_jax.device.NDISerialTracker`, on ``port``).
    - ``frame_rate``: the tracker's update rate [Hz] (Aurora: ~40); the loop's staleness
      limit is a few frames of it (``sample_rate``). The tracker is queried at most at this
      rate; a read in between returns the last frame's reading.
    """

    def __init__(
        self,
        lengths: Sequence[float],
        *,
        settings: dict | None = None,
        port: str | None = None,
        tool: int = 0,
        base_transform=None,
        tip_axis: int = 2,
        method: str = "angle",
        max_quality: float = 1.0,
        max_off_plane: float = 0.005,
        max_disagreement: float = math.radians(1.0),
        tracker=None,
        client: str = "auto",
        frame_rate: float = 40.0,
        clock=None,
    ):
        super().__init__()
        self.lengths = np.asarray(lengths, dtype=float)
        if self.lengths.ndim != 1 or self.lengths.shape[0] < 1 or not np.all(self.lengths > 0):
            raise ValueError(f"lengths: expected n >= 1 positive link lengths [m], got {lengths!r}")
        if method not in ("angle", "position"):
            raise ValueError(f"method: must be 'angle' or 'position', got {method!r}")
        if tip_axis not in (0, 1, 2):
            raise ValueError(f"tip_axis: must be 0, 1 or 2, got {tip_axis!r}")
        if client not in CLIENTS:
            raise ValueError(f"client: must be one of {', '.join(map(repr, CLIENTS))}, got {client!r}")
        if not (math.isfinite(frame_rate) and frame_rate > 0):
            raise ValueError(f"frame_rate: must be the tracker's update rate > 0 Hz, got {frame_rate}")
        self.client = client
        self.sample_rate = float(frame_rate)
        self.n = int(self.lengths.shape[0])
        self.settings = dict(settings) if settings is not None else {"tracker type": "aurora"}
        if port is not None:
            self.settings["serial port"] = port
        self.tool = int(tool)
        self.base_transform = np.eye(4) if base_transform is None else np.asarray(base_transform, float)
        if self.base_transform.shape != (4, 4):
            raise ValueError(f"base_transform: expected a 4x4 matrix, got shape {self.base_transform.shape}")
        self.tip_axis = tip_axis
        self.method = method
        self.max_quality = float(max_quality)
        self.max_off_plane = float(max_off_plane)
        self.max_disagreement = float(max_disagreement)
        self.clock = clock if clock is not None else MonotonicClock()
        self._tracker = tracker
        self._last_frame = None
        self._last_t = None
        self._cached = None
        self._polled = -math.inf

    def _connect(self):
        if self._tracker is not None:
            return
        client = self.client
        if client == "auto":
            client = "sksurgerynditracker" if importlib.util.find_spec("sksurgerynditracker") else "serial"
        if client == "serial":
            from ._ndi import NDISerialTracker

            port = self.settings.get("serial port")
            if port is None:
                raise SensorError("client 'serial': give the Aurora's serial port (tracker port)")
            try:
                self._tracker = NDISerialTracker(port)
            except Exception as e:  # noqa: BLE001 - pyserial raises SerialException/OSError
                raise SensorError(f"cannot connect to the Aurora on {port} ({type(e).__name__}: {e})") from None
            return
        try:
            from sksurgerynditracker.nditracker import NDITracker
        except ImportError:
            raise ImportError(
                "AuroraTracker needs scikit-surgerynditracker: pip install 'tendon_jax[hardware]'"
            ) from None
        settings = dict(self.settings)
        try:
            probe = None
            if not isinstance(settings.get("serial port"), str) and "ip address" not in settings:
                # probe (no port, or a port number) with the library's own probe, so that the port
                # is known: ndicapi's 5 s read timeout is cut on it below (a silent Aurora would
                # otherwise hold the interpreter lock, and with it the loop and Ctrl-C, for 5 s)
                try:
                    from sksurgerynditracker.nditracker import _get_serial_port_name as probe
                except ImportError:  # another version of the library: it probes, the timeout stays
                    probe = None
            if probe is not None:
                settings["serial port"] = probe(settings)
            self._tracker = NDITracker(settings)
        except Exception as e:  # the library raises IOError/ValueError on a missing device
            raise SensorError(f"cannot connect to the Aurora ({type(e).__name__}: {e})") from None
        port = settings.get("serial port")
        if isinstance(port, str):
            _shorten_read_timeout(port)
            self.settings["serial port"] = port  # the probed one, for the record

    def _enable(self):
        self._tracker.start_tracking()
        self._last_frame = None
        self._cached = None
        self._polled = -math.inf

    def _read(self) -> Reading:
        # Ask the tracker at most at its own frame rate: between frames there is nothing new,
        # and each query costs the loop a serial round trip (~1 ms of a 5 ms period).
        now = self.clock.now()
        if self._cached is not None and now - self._polled < 0.9 / self.sample_rate:
            return self._cached
        self._polled = now
        self._cached = r = self._query()
        return r

    def _query(self) -> Reading:
        try:
            handles, stamps, frames, tracking, quality = self._tracker.get_frame()
        except Exception as e:
            raise SensorError(f"Aurora get_frame failed ({type(e).__name__}: {e})") from None
        now = self.clock.now()
        if self.tool >= len(tracking):
            raise SensorError(f"tool {self.tool}: the tracker reports only {len(tracking)} port handle(s)")
        frame = int(frames[self.tool])
        if frame != self._last_frame:
            self._last_frame, self._last_t = frame, now
        t = self._last_t
        pose = np.asarray(tracking[self.tool], dtype=float)
        q = float(quality[self.tool]) if quality is not None and len(quality) > self.tool else math.nan
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            return Reading(t=t, theta=math.nan, valid=False, quality=q, sample_id=frame,
                           extra={"why": "sensor lost (NaN pose)"})
        status = self._vendor_port_status()
        if status & _OUT_OF_VOLUME_BITS:
            return Reading(t=t, theta=math.nan, valid=False, quality=q, sample_id=frame,
                           extra={"why": f"tool {'partially ' if not status & 0x40 else ''}out of the measurement "
                                         f"volume (port status 0x{status:02x}): its pose is not characterised"})
        est = theta_from_pose(pose, self.base_transform, self.lengths, tip_axis=self.tip_axis)
        theta = est["theta_angle"] if self.method == "angle" else est["theta_position"]
        why = ""
        if math.isfinite(q) and q > self.max_quality:
            why = f"quality {q:.3g} > {self.max_quality:.3g}"
        elif abs(est["z"]) > self.max_off_plane:
            why = f"tip {1e3 * est['z']:.2f} mm off the bending plane"
        elif abs(est["theta_angle"] - est["theta_position"]) > self.max_disagreement:
            why = (f"angle and position disagree: {math.degrees(est['theta_angle']):.2f} vs "
                   f"{math.degrees(est['theta_position']):.2f} deg")
        return Reading(
            t=t, theta=theta if not why else math.nan, pose=(est["x"], est["y"], est["angle"]),
            valid=not why, quality=q, sample_id=frame, extra={"why": why, **est},
        )

    def _vendor_port_status(self) -> int:
        # scikit-surgerynditracker asks TX:0801 / BX:0801 (0x0800: transforms out of volume too) and
        # drops the port status, so an out-of-volume tool reads as a valid pose: ask ndicapi for the
        # status of the reply just parsed (0 for this library's own client, whose TX:0001 reports
        # such a tool MISSING, and for clients without these attributes)
        t = self._tracker
        descs, dev = getattr(t, "_tool_descriptors", None), getattr(t, "_device", None)
        if dev is None or not descs or self.tool >= len(descs):
            return 0
        try:
            import ndicapy

            bx = str(getattr(t, "_capture_string", "TX")).startswith("BX")
            fn = ndicapy.ndiGetBXPortStatus if bx else ndicapy.ndiGetTXPortStatus
            return int(fn(dev, descs[self.tool]["c_str port handle"]))
        except (ImportError, AttributeError, KeyError, TypeError):
            return 0

    def _write(self, u):
        raise LifecycleError("AuroraTracker is a sensor: it takes no commands")

    def _disable(self):
        try:
            self._tracker.stop_tracking()
        except Exception as e:  # noqa: BLE001 - the tracker's own errors are sensor errors
            raise SensorError(f"Aurora stop_tracking failed ({type(e).__name__}: {e})") from None

    def _disconnect(self):
        try:
            self._tracker.close()
        except Exception as e:  # noqa: BLE001
            raise SensorError(f"Aurora close failed ({type(e).__name__}: {e})") from None
