"""The NDI Aurora serial protocol (what a tracking session uses), both ends.

Source: NDI "Aurora Application Program Interface Guide", as the ndicapi library implements it
(``ndicapi.cxx``: ``ndiCommandVA``, ``ndiSerialProbe``, ``ndiTXHelper``, ``ndiGetTXTransform``,
``ndiBXHelper``, ``ndiGetBXTransform``/``PortStatus``/``Frame``/``SystemStatus``;
``ndicapi_serial_unix.cxx``: ``ndiSerialRead``), which scikit-surgerynditracker wraps. Framing:

- A command is ASCII ``NAME:args`` + CRC16 (4 upper-case hex digits, over ``NAME:args``) + CR;
  the space form ``NAME args`` + CR carries no CRC. A wrong CRC is answered ``ERROR04``.
- A reply is ASCII + CRC16 (over the reply text) + CR. ``OKAY`` acknowledges, ``ERRORxx``
  (2 hex) reports an error. The CRC is CRC-16/ARC: polynomial 0x8005 reflected (0xA001),
  initial value 0 (the guide's ``CalcCrc16``); ``OKAYA896``, ``INIT:E3A5``, ``RESETBE6F``.
- A serial break resets the system to 9600 baud 8N1, which answers ``RESET``.

Commands (as scikit-surgerynditracker sends them for an Aurora): ``INIT:``, ``COMM:50000``
(115200 baud, 8N1, no handshake: the host changes its own rate 100 ms after ``OKAY``),
``PHSR:02`` (handles to initialise), ``PINIT:hh``, ``PHSR:03`` (to enable), ``PENA:hhD``,
``VER:0`` (its ``Freeze Tag:`` line picks text ``TX:0801`` replies for ``AURORA Rev 007/008``,
binary ``BX:0801`` for any other firmware), ``TSTART:``, ``TX:0801`` or ``BX:0801``, ``TSTOP:``;
``ndiProbe`` first sends ``INIT:``, ``GETINFO:...``
and, when that is an error, ``VER:0``. Port handles may come in lower-case hex (``PINIT:0a``).

``PHSR`` reply: the number of handles (2 hex), then per handle its number (2 hex) and status
(3 hex: 0x01 occupied, 0x10 initialised, 0x20 enabled). ``TX`` reply (mode 0x0001, plus
0x0800 = also report transforms outside the characterised volume): the number of handles
(2 hex), then per handle ``hh`` and either ``Q0 Qx Qy Qz`` (each a sign and 5 digits, 4 implied
decimals), ``Tx Ty Tz`` [mm] (a sign and 6 digits, 2 implied decimals) and the RMS error (a
sign and 5 digits, 4 implied decimals: the quality figure, lower is better), or ``MISSING``;
then the port status (8 hex: 0x01 occupied, 0x10 initialised, 0x20 enabled, 0x40 out of
volume, 0x80 partially out of volume) and the frame number (8 hex); or ``DISABLED`` alone.
Each handle ends in LF; the reply ends in the 4-hex system status.

``BX`` reply (the binary ``TX``: the same reply options, handles and rules; multi-byte fields
little-endian, floats IEEE-754 float32), not CR-terminated:

- header: start sequence 0xA5C4 (bytes ``C4 A5``), reply length (2 bytes: the body's bytes,
  from the handle count through the system status, without the CRCs), header CRC16 (2 bytes,
  over the start sequence and the length);
- body: the number of handles (1 byte), then per handle its number (1 byte) and status (1 byte:
  0x01 valid, 0x02 missing, 0x04 disabled); a valid handle: Q0 Qx Qy Qz Tx Ty Tz [mm] and the
  RMS error (8 float32), then the port status (4 bytes, the bits of ``TX``) and the frame number
  (4 bytes); a missing one: only the port status and frame number; a disabled one: nothing more.
  Then the system status (2 bytes);
- the body's CRC16 (2 bytes).

ndicapi reads a binary reply up to the length its header gives (+ 8 bytes) and checks one CRC
over everything before the last 2 bytes, header included, which equals the body's CRC when the
header CRC is right (CRC-16/ARC over data followed by its own CRC, low byte first, is 0): a
wrong CRC, or a text ``ERRORxx`` reply (which it checks as binary), is ``NDI_BAD_CRC`` (0x0100),
raised by ``ndicapy`` as ``OSError``; the ``ndiGetBX*`` getters then keep the previous reply's
data.

:class:`NDISerialTracker` is the host side on pyserial with the ``NDITracker`` methods
that :class:`tendon_jax.device.AuroraTracker` calls (``start_tracking``, ``get_frame``,
``stop_tracking``, ``close``), text ``TX`` only. :class:`SimulatedAurora` is the device side
(``tendon-jax rig-sim``), ``TX`` and, with firmware other than Rev 007/008, ``BX``.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import struct
import time
from typing import Callable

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


#: Port status bits (PHSR: the low 3 hex digits; TX: 8 hex digits).
OCCUPIED, INITIALISED, ENABLED, OUT_OF_VOLUME, PARTIALLY_OUT = 0x01, 0x10, 0x20, 0x40, 0x80
#: TX reply-option bits: transforms and status; transforms outside the characterised volume.
TX_TRANSFORMS, TX_ALL_TRANSFORMS = 0x0001, 0x0800
#: ``COMM`` baud-rate codes (the guide's table; 'A' = 230400).
BAUD_CODES = {"0": 9600, "1": 14400, "2": 19200, "3": 38400, "4": 57600, "5": 115200, "6": 921600,
              "7": 1228739, "A": 230400}
#: Error codes (ndicapi.h).
ERR_INVALID, ERR_BAD_CRC, ERR_PARAMETERS, ERR_INVALID_PORT, ERR_INVALID_MODE = 0x01, 0x04, 0x07, 0x08, 0x09
ERR_BAD_MODE, ERR_PORT_NOT_INIT, ERR_NOT_INITIALISED, ERR_PARAMETER_RANGE = 0x0C, 0x0E, 0x10, 0x23


def command_bytes(cmd: str) -> bytes:
    """A command as ndicapi sends it: ``NAME:args`` + its CRC16 + CR (no CRC without a colon)."""
    name = cmd.split(":", 1)[0] if ":" in cmd else None
    if name is not None and name.isalnum():
        cmd = cmd + f"{crc16_arc(cmd.encode('ascii')):04X}"
    return (cmd + "\r").encode("ascii")


def parse_command(line: str) -> tuple[str, str]:
    """``(NAME, args)`` of one received command line (no CR); raises ``ValueError(code)``.

    ``NAME:args`` must end in the CRC16 of ``NAME:args`` (else code 0x04); ``NAME args`` and a
    bare ``NAME`` carry none.
    """
    i = 0
    while i < len(line) and line[i].isalnum():
        i += 1
    name, sep = line[:i].upper(), line[i:i + 1]
    if not name:
        raise ValueError(ERR_INVALID)
    if sep == ":":
        body, crc = line[:-4], line[-4:]
        if len(body) <= i:
            raise ValueError(ERR_BAD_CRC)
        try:
            ok = int(crc, 16) == crc16_arc(body.encode("ascii", errors="replace"))
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(ERR_BAD_CRC)
        return name, body[i + 1:]
    if sep in ("", " "):
        return name, line[i + 1:]
    raise ValueError(ERR_INVALID)


@dataclasses.dataclass
class ToolFrame:
    """One tool's measurement in a frame: ``pose`` 4x4 [mm] (None = MISSING), ``rms`` [mm],
    ``frame`` number, and whether the tool is outside the characterised volume."""

    pose: np.ndarray | None
    rms: float
    frame: int
    out_of_volume: bool = False


def tx_reply(handles: list[tuple[int, ToolFrame | None]], mode: int = TX_TRANSFORMS, system_status: int = 0) -> str:
    """The text of a ``TX`` reply: ``handles`` = [(port handle, its frame, or None = not enabled)].

    An out-of-volume tool reports its transform only with ``mode`` & 0x0800, else ``MISSING``;
    both set status bit 0x40.
    """
    out = [f"{len(handles):02X}"]
    for h, f in handles:
        if f is None:
            out.append(f"{h:02X}DISABLED\n")
            continue
        status = OCCUPIED | INITIALISED | ENABLED | (OUT_OF_VOLUME if f.out_of_volume else 0)
        tail = f"{status:08X}{f.frame & 0xFFFFFFFF:08X}\n"
        if f.pose is None or (f.out_of_volume and not mode & TX_ALL_TRANSFORMS):
            out.append(f"{h:02X}MISSING{tail}")
            continue
        q = quaternion_of_matrix(f.pose[:3, :3])
        t = f.pose[:3, 3]
        body = "".join(_signed_digits(c, 5, 4) for c in q) + "".join(_signed_digits(c, 6, 2) for c in t)
        out.append(f"{h:02X}{body}{_signed_digits(f.rms, 5, 4)}{tail}")
    out.append(f"{system_status:04X}")
    return "".join(out)


#: BX reply: the start sequence (0xA5C4, sent little-endian: ``C4 A5``) and the handle status
#: byte (0x01 valid, 0x02 missing, 0x04 disabled).
BX_START = 0xA5C4
BX_VALID, BX_MISSING, BX_DISABLED = 0x01, 0x02, 0x04


def bx_reply(handles: list[tuple[int, ToolFrame | None]], mode: int = TX_TRANSFORMS, system_status: int = 0) -> bytes:
    """The bytes of a ``BX`` reply (the binary ``TX``, see the module docstring): ``handles`` as
    for :func:`tx_reply`, the same rules for an out-of-volume tool (its transform only with
    ``mode`` & 0x0800, else MISSING; status bit 0x40 either way). Not CR-terminated."""
    body = bytearray([len(handles)])
    for h, f in handles:
        if f is None:
            body += bytes([h & 0xFF, BX_DISABLED])
            continue
        status = OCCUPIED | INITIALISED | ENABLED | (OUT_OF_VOLUME if f.out_of_volume else 0)
        if f.pose is None or (f.out_of_volume and not mode & TX_ALL_TRANSFORMS):
            body += bytes([h & 0xFF, BX_MISSING])
        else:
            q = quaternion_of_matrix(f.pose[:3, :3])
            t = f.pose[:3, 3]
            body += bytes([h & 0xFF, BX_VALID]) + struct.pack("<8f", *q, *t, f.rms)
        body += struct.pack("<II", status, f.frame & 0xFFFFFFFF)
    body += struct.pack("<H", system_status & 0xFFFF)
    header = struct.pack("<HH", BX_START, len(body))
    return header + struct.pack("<H", crc16_arc(header)) + bytes(body) + struct.pack("<H", crc16_arc(bytes(body)))


def parse_tx(text: str) -> list[tuple[int, np.ndarray | None, float, int, int]]:
    """The handles of a ``TX`` reply text (see :func:`tx_reply`): (handle, 4x4 pose [mm] or None,
    rms, frame number, port status); a DISABLED handle has frame -1 and status 0. Raises ValueError."""
    try:
        n = int(text[:2], 16)
        pos = 2
        out = []
        for _ in range(n):
            h = int(text[pos:pos + 2], 16)
            pos += 2
            if text.startswith("DISABLED", pos):
                pos += 8
                out.append((h, None, math.nan, -1, 0))
            else:
                if text.startswith("MISSING", pos):
                    pos += 7
                    pose, rms = None, math.nan
                else:
                    q = [int(text[pos + 6 * j:pos + 6 * j + 6]) / 1e4 for j in range(4)]
                    pos += 24
                    t = [int(text[pos + 7 * j:pos + 7 * j + 7]) / 1e2 for j in range(3)]
                    pos += 21
                    rms = int(text[pos:pos + 6]) / 1e4
                    pos += 6
                    pose = np.eye(4)
                    pose[:3, :3] = matrix_of_quaternion(*q)
                    pose[:3, 3] = t
                status = int(text[pos:pos + 8], 16)
                frame = int(text[pos + 8:pos + 16], 16)
                pos += 16
                out.append((h, pose, rms, frame, status))
            if text[pos:pos + 1] != "\n":
                raise ValueError("missing LF after a handle")
            pos += 1
        return out
    except (ValueError, IndexError) as e:
        raise ValueError(f"bad TX reply {text!r}: {e}") from None


#: The host's wait after ``INIT``'s and ``COMM``'s ``OKAY`` [s] before its next command (at the
#: new rate): ndicapi's 100 ms. The system changes its rate after the reply (the simulated one
#: takes :attr:`SimulatedAurora.COMM_SWITCH_S`); a command sent sooner is garbage to it.
COMM_SETTLE_S = 0.1


class NDISerialTracker:
    """The Aurora over its serial protocol (pyserial), with the ``NDITracker`` methods.

    ``port``: the serial device; ``baudrate`` 9600 at reset (the Aurora's default);
    ``timeout``: reply timeout [s] (30 ms: a TX reply takes ~9 ms at 115200 baud). It speaks
    text ``TX`` only, whatever the firmware (scikit-surgerynditracker uses ``BX`` on firmware other
    than :data:`TX_ONLY_FIRMWARE`; this client never parses a binary reply). Connecting
    sends a break (expects ``RESET``), ``INIT:``, ``COMM:50000`` (115200 baud), then initialises
    and enables every port handle that ``PHSR:02`` reports. Every command carries its CRC, as
    ndicapi's. ``get_frame()`` sends ``TX:0001`` (an out-of-volume tool is MISSING) and returns,
    like scikit-surgerynditracker, ``(port_handles, time_stamps, frame_numbers, tracking,
    quality)`` with a NaN 4x4 and NaN quality for a missing tool.
    """

    def __init__(self, port: str, *, baudrate: int = 9600, timeout: float = 0.03):
        import serial

        self.ser = serial.Serial(port, baudrate=baudrate, timeout=timeout)
        self.timeout = float(timeout)
        self._cmd_reset()
        self.command("INIT:")
        time.sleep(COMM_SETTLE_S)  # as ndicapi after INIT
        # 115200 baud, 8N1, no handshake (COMM:50000): a TX reply at the reset rate of 9600
        # baud would take ~0.1 s. The Aurora answers at the old rate, then switches.
        self.command("COMM:50000")
        time.sleep(COMM_SETTLE_S)  # as ndicapi: the system switches after its OKAY, the host waits
        self.ser.baudrate = 115200
        self.handles = self._phsr("02")
        for h in self.handles:
            self.command(f"PINIT:{h:02X}")
        for h in self._phsr("03"):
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
        """Send one command (with its CRC), return its reply text (CRC checked); raises OSError
        on ``ERRORxx`` or timeout."""
        self.ser.reset_input_buffer()
        self.ser.write(command_bytes(cmd))
        try:
            text = check_reply(self._readline())
        except ValueError as e:
            raise OSError(f"Aurora: {cmd}: {e}") from None
        except OSError as e:  # a timeout: name the command that went unanswered
            raise OSError(f"Aurora: {cmd}: {str(e).removeprefix('Aurora: ')}") from None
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
        for h, pose, rms, frame, _ in items:
            handles.append(h)
            stamps.append(now)
            frames.append(frame)
            tracking.append(np.full((4, 4), np.nan) if pose is None else pose)
            quality.append(rms)
        return handles, stamps, frames, tracking, quality

    def close(self) -> None:
        """Close the port."""
        self.ser.close()


#: ``Freeze Tag`` firmware of the Aurora for which scikit-surgerynditracker asks text ``TX``
#: replies (``_set_use_bx_transforms``); it asks binary ``BX`` of any other.
TX_ONLY_FIRMWARE = ("AURORA Rev 007", "AURORA Rev 008")

_KNOWN = ("INIT", "COMM", "VER", "BEEP", "GETINFO", "PHSR", "PINIT", "PENA", "PDIS", "TSTART", "TSTOP", "TX", "BX")


class SimulatedAurora:
    """The Aurora's side of the serial protocol, for a simulated system.

    ``tools``: ``{port handle: callable -> ToolFrame}`` (called for each ``TX``/``BX`` while the
    handle is enabled). :meth:`answer` takes one command line and the host's line rate [baud]
    (None = unknown) and returns the reply bytes (with CRC and CR; a ``BX`` reply is binary, with
    no CR), or None for no reply.

    ``firmware``: the ``Freeze Tag`` of the ``VER:0`` reply, which picks the host's reply format.
    The default ``"AURORA Rev 008"`` (as ``"AURORA Rev 007"``, :data:`TX_ONLY_FIRMWARE`) makes
    scikit-surgerynditracker ask text ``TX:0801`` replies (its ``_set_use_bx_transforms``
    lists them); such a system answers ``BX`` with ``ERROR01``. Any other tag (e.g.
    ``"AURORA Rev 009"``) makes it ask binary ``BX:0801`` replies, which the system then answers
    (:func:`bx_reply`; ``TX`` too). This library's :class:`NDISerialTracker` asks ``TX``
    whatever the firmware.

    State, as the guide's: the line rate (9600 after a reset; ``COMM`` changes it *after* its
    ``OKAY``), whether ``INIT`` was done, each handle's initialised / enabled state, tracking
    on or off. A command at a rate other than the system's is garbage to it: no reply. A
    pseudo-terminal carries no break, so a host line set back to 9600 baud stands for the break
    that a real host sends after an unanswered ``INIT``: the system resets (``RESET`` is not
    sent: the host expects it in answer to the break it cannot send here).
    ``ERROR`` codes: 0x01 unknown command (also ``GETINFO``, which Aurora firmware Rev 008
    lacks, whatever ``firmware`` says; ``BX`` on :data:`TX_ONLY_FIRMWARE`, whose host asks for
    ``TX``), 0x04 bad CRC, 0x07 bad parameters, 0x08 unknown handle, 0x09 bad ``PENA`` mode,
    0x0C invalid while (not) tracking, 0x0E handle not initialised, 0x10 ``INIT`` not done,
    0x23 a ``TX``/``BX`` reply option not simulated (only 0x0001 and 0x0800 are). An ``ERRORxx``
    is text (with CRC and CR) in answer to ``BX`` as well.
    """

    #: The ``VER:0`` reply (its ``Freeze Tag`` line is ``firmware``'s).
    VERSION = "AURORA tendon_jax simulated system\nFreeze Tag: AURORA Rev 008\n"
    #: After ``COMM``'s ``OKAY`` the system takes this long [s] to change its rate: a command that
    #: arrives sooner, at either rate, is garbage to it (hosts wait 100 ms, ndicapi and
    #: :data:`COMM_SETTLE_S`).
    COMM_SWITCH_S = 0.05

    def __init__(self, tools: dict[int, Callable[[], ToolFrame]], *, firmware: str = "AURORA Rev 008"):
        if not isinstance(firmware, str) or not firmware.strip() or any(c in firmware for c in ":\r\n"):
            raise ValueError(f"firmware: a Freeze Tag such as 'AURORA Rev 008' (no ':' or line break), got {firmware!r}")
        self.firmware = firmware
        self.VERSION = f"AURORA tendon_jax simulated system\nFreeze Tag: {firmware}\n"
        #: whether ``BX`` is answered (scikit-surgerynditracker asks it of this firmware)
        self.binary = firmware not in TX_ONLY_FIRMWARE
        self.tools = dict(tools)
        self.commands: collections.deque[str] = collections.deque(maxlen=64)  # the last lines received
        #: commands answered, by name (``TX``, ``BX`` also as ``TX:mode``, ``BX:mode``), and
        #: ``errors``: ERROR replies
        self.counts: collections.Counter[str] = collections.Counter()
        self.reset()

    def reset(self) -> None:
        """The state after a break or at power-up."""
        self.baud = 9600
        self.initialised_system = False
        self.initialised: set[int] = set()
        self.enabled: set[int] = set()
        self.tracking = False
        self.switching_until = -math.inf  # time.monotonic() until which COMM's rate change lasts

    def answer(self, line: str, line_baud: int | None = None) -> bytes | None:
        """The reply to one command line (without its CR), or None."""
        if time.monotonic() < self.switching_until:
            self.counts["while_switching"] += 1
            return None  # the line is changing its rate: garbage
        if line_baud is not None and line_baud != self.baud:
            if line_baud != 9600:
                return None  # garbage at the system's rate
            self.reset()
        self.commands.append(line)
        try:
            name, args = parse_command(line)
            self.counts[name if name in _KNOWN else "other"] += 1
            if name in ("TX", "BX"):
                self.counts[f"{name}:{args.strip().upper()}"[:7]] += 1
            text, then = self._execute(name, args.strip())
        except ValueError as e:
            code = e.args[0] if e.args and isinstance(e.args[0], int) else ERR_PARAMETERS
            text, then = f"ERROR{code:02X}", None
            self.counts["errors"] += 1
        reply = text if isinstance(text, bytes) else with_crc(text)  # a BX reply is binary
        if then is not None:
            then()
        return reply

    def _handle(self, args: str, n: int = 2) -> int:
        try:
            h = int(args[:n], 16)
        except ValueError:
            raise ValueError(ERR_PARAMETERS) from None
        if h not in self.tools:
            raise ValueError(ERR_INVALID_PORT)
        return h

    def _status(self, h: int) -> int:
        return OCCUPIED | (INITIALISED if h in self.initialised else 0) | (ENABLED if h in self.enabled else 0)

    def _execute(self, name: str, args: str):
        if name == "INIT":
            self.initialised_system, self.tracking = True, False
            self.initialised.clear()
            self.enabled.clear()
            return "OKAY", None
        if name == "COMM":
            if len(args) != 5 or args[0].upper() not in BAUD_CODES or any(c not in "012" for c in args[1:]):
                raise ValueError(ERR_PARAMETERS)
            baud = BAUD_CODES[args[0].upper()]

            def switch():
                self.baud, self.switching_until = baud, time.monotonic() + self.COMM_SWITCH_S

            return "OKAY", switch
        if name == "VER":
            return self.VERSION, None
        if name == "BEEP":
            return "1", None
        if name == "BX" and not self.binary:
            raise ValueError(ERR_INVALID)  # this firmware's host asks for TX
        if not self.initialised_system:
            raise ValueError(ERR_NOT_INITIALISED) \
                if name in ("PHSR", "PINIT", "PENA", "PDIS", "TSTART", "TSTOP", "TX", "BX") else ValueError(ERR_INVALID)
        if name == "PHSR":
            which = int(args or "00", 16) if all(c in "0123456789abcdefABCDEF" for c in args) else -1
            sel = {0: lambda h: True, 1: lambda h: False, 2: lambda h: h not in self.initialised,
                   3: lambda h: h in self.initialised and h not in self.enabled, 4: lambda h: h in self.enabled}
            if which not in sel:
                raise ValueError(ERR_PARAMETERS)
            hs = [h for h in sorted(self.tools) if sel[which](h)]
            return f"{len(hs):02X}" + "".join(f"{h:02X}{self._status(h):03X}" for h in hs), None
        if name in ("PINIT", "PENA", "PDIS"):
            if self.tracking:
                raise ValueError(ERR_BAD_MODE)
            h = self._handle(args)
            if name == "PINIT":
                self.initialised.add(h)
            elif name == "PENA":
                if len(args) != 3:
                    raise ValueError(ERR_PARAMETERS)
                if args[2].upper() not in "SDB":
                    raise ValueError(ERR_INVALID_MODE)
                if h not in self.initialised:
                    raise ValueError(ERR_PORT_NOT_INIT)
                self.enabled.add(h)
            else:
                self.enabled.discard(h)
            return "OKAY", None
        if name in ("TSTART", "TSTOP"):
            if self.tracking == (name == "TSTART"):
                raise ValueError(ERR_BAD_MODE)
            self.tracking = name == "TSTART"
            return "OKAY", None
        if name in ("TX", "BX"):
            try:
                mode = int(args, 16) if args else TX_TRANSFORMS
            except ValueError:
                raise ValueError(ERR_PARAMETERS) from None
            if mode & ~(TX_TRANSFORMS | TX_ALL_TRANSFORMS) or not mode & TX_TRANSFORMS:
                raise ValueError(ERR_PARAMETER_RANGE)
            if not self.tracking:
                raise ValueError(ERR_BAD_MODE)
            hs = [(h, self.tools[h]() if h in self.enabled else None) for h in sorted(self.initialised)]
            return (tx_reply if name == "TX" else bx_reply)(hs, mode), None
        raise ValueError(ERR_INVALID)
