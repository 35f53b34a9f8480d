"""The NDI Aurora serial protocol (the subset a tracking session uses), both ends.

Source: NDI "Aurora Application Program Interface Guide" (and the ndicapi sources that
scikit-surgerynditracker wraps). Commands are ASCII ``NAME:args`` ended by CR; a reply is
ASCII ended by ``CRC16`` (4 upper-case hex digits) and CR. ``OKAY`` acknowledges,
``ERRORxx`` reports an error code. The CRC is CRC-16/ARC: polynomial 0x8005 reflected
(0xA001), initial value 0 (the guide's ``CalcCrc16`` with its odd-parity table), over the
reply text before it. A serial break resets the system, which answers ``RESET``.

The subset: ``INIT:``, ``COMM:``, ``VER:``, ``PHSR:xx`` (port handles: count, then each
handle and its 3-hex status), ``PINIT:hh``, ``PENA:hhD``, ``TSTART:``, ``TSTOP:``,
``BEEP:``, and ``TX:0001`` (transforms as text): the number of handles, then per handle
``hh`` and either ``MISSING`` + port status (8 hex) + frame number (8 hex), or
``Q0 Qx Qy Qz`` (each a sign and 5 digits, 4 implied decimals), ``Tx Ty Tz`` [mm] (a
sign and 6 digits, 2 implied decimals), the RMS error (a sign and 5 digits, 4 implied
decimals: the quality figure, lower is better), port status and frame number; each
handle ends in LF; the reply ends in the 4-hex system status.

:class:`NDISerialTracker` is the host side on pyserial with the ``NDITracker`` methods
that :class:`tendon_jax.device.AuroraTracker` calls (``start_tracking``, ``get_frame``,
``stop_tracking``, ``close``). :func:`tx_reply` / :func:`handle_command` are the
simulated tracker's side (``tendon-jax rig-sim``).
"""

from __future__ import annotations

import math
import time

import numpy as np


def crc16_arc(data: bytes, crc: int = 0) -> int:
    """CRC-16/ARC (NDI): poly 0x8005 reflected (0xA001), init 0; check('123456789') = 0xBB3D."""
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(text: str) -> bytes:
    """A reply as sent: text, its CRC (4 hex digits) and CR."""
    return (text + f"{crc16_arc(text.encode('ascii')):04X}\r").encode("ascii")


def check_reply(raw: bytes) -> str:
    """The text of a reply (``raw`` ends in CR), after checking its CRC; raises ValueError."""
    s = raw.decode("ascii", errors="replace").rstrip("\r")
    if len(s) < 4:
        raise ValueError(f"reply too short: {s!r}")
    text, crc = s[:-4], s[-4:]
    try:
        want = int(crc, 16)
    except ValueError:
        raise ValueError(f"reply without a CRC: {s!r}") from None
    if crc16_arc(text.encode("ascii")) != want:
        raise ValueError(f"reply CRC mismatch: {s!r}")
    return text


def _signed_digits(x: float, digits: int, decimals: int) -> str:
    v = int(round(x * 10 ** decimals))
    lim = 10 ** digits - 1
    v = max(-lim, min(lim, v))
    return ("+" if v >= 0 else "-") + f"{abs(v):0{digits}d}"


def quaternion_of_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """(q0, qx, qy, qz) of a rotation matrix (q0 >= 0)."""
    r = np.asarray(r, float)
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


def matrix_of_quaternion(q0, qx, qy, qz) -> np.ndarray:
    """The rotation matrix of a (normalised) quaternion."""
    n = math.sqrt(q0 * q0 + qx * qx + qy * qy + qz * qz) or 1.0
    w, x, y, z = q0 / n, qx / n, qy / n, qz / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def tx_reply(handles: list[tuple[int, np.ndarray | None, float, int]], system_status: int = 0) -> str:
    """The text of a ``TX:0001`` reply: ``handles`` = [(handle, 4x4 pose [mm] or None = missing, rms, frame)]."""
    out = [f"{len(handles):02X}"]
    for h, pose, rms, frame in handles:
        if pose is None:
            out.append(f"{h:02X}MISSING{0x00000001:08X}{frame & 0xFFFFFFFF:08X}\n")
            continue
        q = quaternion_of_matrix(pose[:3, :3])
        t = pose[:3, 3]
        body = "".join(_signed_digits(c, 5, 4) for c in q) + "".join(_signed_digits(c, 6, 2) for c in t)
        out.append(f"{h:02X}{body}{_signed_digits(rms, 5, 4)}{0x00000031:08X}{frame & 0xFFFFFFFF:08X}\n")
    out.append(f"{system_status:04X}")
    return "".join(out)


def parse_tx(text: str) -> list[tuple[int, np.ndarray | None, float, int]]:
    """The handles of a ``TX:0001`` reply text (see :func:`tx_reply`); raises ValueError."""
    try:
        n = int(text[:2], 16)
        pos = 2
        out = []
        for _ in range(n):
            h = int(text[pos:pos + 2], 16)
            pos += 2
            if text.startswith("MISSING", pos):
                pos += 7 + 8
                frame = int(text[pos:pos + 8], 16)
                pos += 8
                out.append((h, None, math.nan, frame))
            elif text.startswith("DISABLED", pos):
                pos += 8
                out.append((h, None, math.nan, -1))
            else:
                q = [int(text[pos + 6 * j:pos + 6 * j + 6]) / 1e4 for j in range(4)]
                pos += 24
                t = [int(text[pos + 7 * j:pos + 7 * j + 7]) / 1e2 for j in range(3)]
                pos += 21
                rms = int(text[pos:pos + 6]) / 1e4
                pos += 6 + 8
                frame = int(text[pos:pos + 8], 16)
                pos += 8
                pose = np.eye(4)
                pose[:3, :3] = matrix_of_quaternion(*q)
                pose[:3, 3] = t
                out.append((h, pose, rms, frame))
            if text[pos:pos + 1] != "\n":
                raise ValueError("missing LF after a handle")
            pos += 1
        return out
    except (ValueError, IndexError) as e:
        raise ValueError(f"bad TX reply {text!r}: {e}") from None


class NDISerialTracker:
    """The Aurora over its serial protocol (pyserial), with the ``NDITracker`` methods.

    ``port``: the serial device; ``baudrate`` 9600 at reset (the Aurora's default; a
    pseudo-terminal ignores it); ``timeout``: reply timeout [s] (30 ms: a TX reply takes ~9 ms
    at 115200 baud). Connecting sends a break (expects ``RESET``), ``INIT:``, ``COMM:50000``
    (115200 baud), then initialises and enables every port handle that ``PHSR:02`` reports. ``get_frame()`` sends ``TX:0001`` and returns, like
    scikit-surgerynditracker, ``(port_handles, time_stamps, frame_numbers, tracking,
    quality)`` with a NaN 4x4 for a missing tool.
    """

    def __init__(self, port: str, *, baudrate: int = 9600, timeout: float = 0.03):
        import serial

        self.ser = serial.Serial(port, baudrate=baudrate, timeout=timeout)
        self.timeout = float(timeout)
        self._cmd_reset()
        self.command("INIT:")
        # 115200 baud, 8N1, no handshake (COMM:50000): a TX reply at the reset rate of 9600
        # baud would take ~0.1 s
        self.command("COMM:50000")
        self.ser.baudrate = 115200
        self.handles = self._phsr("02")
        for h in self.handles:
            self.command(f"PINIT:{h:02X}")
            self.command(f"PENA:{h:02X}D")

    def _readline(self) -> bytes:
        buf = bytearray()
        deadline = time.monotonic() + self.timeout
        while not buf.endswith(b"\r"):
            chunk = self.ser.read_until(b"\r")
            buf += chunk
            if time.monotonic() > deadline:
                raise OSError(f"Aurora: no reply within {1e3 * self.timeout:.0f} ms (got {bytes(buf)!r})")
        return bytes(buf)

    def _cmd_reset(self) -> None:
        # A break resets the Aurora, which answers RESET. A pseudo-terminal carries no break
        # (the simulated tracker of rig-sim cannot see one): no reply is then no error.
        self.ser.reset_input_buffer()
        self.ser.send_break(0.01)
        try:
            text = check_reply(self._readline())
        except OSError:
            return
        if text != "RESET":
            raise OSError(f"Aurora: expected RESET after the break, got {text!r}")

    def command(self, cmd: str) -> str:
        """Send one command, return its reply text (CRC checked); raises OSError on ERRORxx or timeout."""
        self.ser.reset_input_buffer()
        self.ser.write(cmd.encode("ascii") + b"\r")
        try:
            text = check_reply(self._readline())
        except ValueError as e:
            raise OSError(f"Aurora: {cmd}: {e}") from None
        if text.startswith("ERROR"):
            raise OSError(f"Aurora: {cmd} answered {text}")
        return text

    def _phsr(self, which: str) -> list[int]:
        text = self.command(f"PHSR:{which}")
        n = int(text[:2], 16)
        return [int(text[2 + 5 * j:4 + 5 * j], 16) for j in range(n)]

    def start_tracking(self) -> None:
        """``TSTART:``."""
        self.command("TSTART:")

    def stop_tracking(self) -> None:
        """``TSTOP:``."""
        self.command("TSTOP:")

    def get_frame(self):
        """One ``TX:0001``: (handles, time stamps [s], frame numbers, 4x4 poses [mm], quality)."""
        now = time.time()
        items = parse_tx(self.command("TX:0001"))
        handles, stamps, frames, tracking, quality = [], [], [], [], []
        for h, pose, rms, frame in items:
            handles.append(h)
            stamps.append(now)
            frames.append(frame)
            tracking.append(np.full((4, 4), np.nan) if pose is None else pose)
            quality.append(rms)
        return handles, stamps, frames, tracking, quality

    def close(self) -> None:
        """Close the port."""
        self.ser.close()


def handle_command(cmd: str, state: dict) -> str | None:
    """The simulated Aurora's reply text to one command (``state``: its mutable state).

    ``state`` keys: ``handles`` (list of port handles), ``enabled`` (set), ``tracking``
    (bool), ``tx`` (callable returning the :func:`tx_reply` text). ``None`` = no reply.
    """
    name, _, args = cmd.partition(":")
    name = name.strip().upper()
    if name in ("INIT", "COMM", "BEEP"):
        return "OKAY"
    if name == "VER":
        # the firmware tag tells scikit-surgerynditracker to ask for TX (text) frames
        return "AURORA tendon_jax simulated system\nFreeze Tag: AURORA Rev 008\n"
    if name == "PHSR":
        hs = state["handles"] if args in ("", "00", "02", "01", "03", "04") else []
        if args == "02":
            hs = [h for h in hs if h not in state["initialised"]]
        elif args == "03":
            hs = [h for h in hs if h in state["initialised"] and h not in state["enabled"]]
        return f"{len(hs):02X}" + "".join(f"{h:02X}001" for h in hs)
    if name == "PINIT":
        h = int(args[:2], 16)
        if h not in state["handles"]:
            return "ERROR01"
        state["initialised"].add(h)
        return "OKAY"
    if name == "PENA":
        h = int(args[:2], 16)
        if h not in state["initialised"]:
            return "ERROR01"
        state["enabled"].add(h)
        return "OKAY"
    if name == "TSTART":
        state["tracking"] = True
        return "OKAY"
    if name == "TSTOP":
        state["tracking"] = False
        return "OKAY"
    if name in ("TX", "BX"):
        if name == "BX":
            return "ERROR01"  # binary replies are not simulated: the client asks for TX
        if not state["tracking"]:
            return "ERROR0C"
        return state["tx"]()
    return "ERROR01"
