"""Dynamixel Protocol 2.0 on the wire, written from the ROBOTIS e-manual (not from the SDK).

Source: ROBOTIS e-manual, "DYNAMIXEL Protocol 2.0" (emanual.robotis.com/docs/en/dxl/protocol2/):

- Instruction packet: ``FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H``;
  status packet: the same with ``INST = 0x55`` followed by the ERROR byte, then the params.
  LEN counts INST (+ ERROR) + params + the 2 CRC bytes.
- CRC-16: polynomial 0x8005 (x^16 + x^15 + x^2 + 1), initial value 0, MSB first, no
  reflection, no final XOR, over every byte from the header to the last parameter.
- Byte stuffing: inside INST..params, every ``FF FF FD`` is sent as ``FF FF FD FD``;
  LEN is the length after stuffing; the CRC is computed over the stuffed packet.
- ERROR byte: bit 7 = ALERT (the device has a Hardware Error Status != 0), bits 0-6 an
  error number: 1 result fail, 2 instruction error, 3 CRC error, 4 data range error,
  5 data length error, 6 data limit error, 7 access error.
- ID 0xFE is the broadcast id (no status packet except for Ping / Sync Read / Bulk Read).

This module is the simulated servo's side of the bus (:mod:`._xm430`); the code under
test talks to it through the real ``dynamixel_sdk`` only.
"""

from __future__ import annotations

HEADER = bytes((0xFF, 0xFF, 0xFD, 0x00))
BROADCAST_ID = 0xFE

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REG_WRITE = 0x04
INST_ACTION = 0x05
INST_FACTORY_RESET = 0x06
INST_REBOOT = 0x08
INST_CLEAR = 0x10
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
INST_BULK_READ = 0x92
INST_BULK_WRITE = 0x93

ERR_ALERT = 0x80
ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16 of Protocol 2.0: poly 0x8005, init 0, MSB first (the e-manual's ``update_crc``)."""
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing: every ``FF FF FD`` of the body is followed by an added ``FD``."""
    out = bytearray()
    for i, b in enumerate(body):
        out.append(b)
        if i >= 2 and body[i - 2:i + 1] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Undo :func:`stuff`: the ``FD`` after each ``FF FF FD`` is dropped."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd" and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def packet(dxl_id: int, inst: int, params: bytes = b"") -> bytes:
    """One packet (instruction, or status when ``inst`` = 0x55 and params start with ERROR)."""
    body = stuff(bytes((inst,)) + bytes(params))
    n = len(body) + 2
    head = HEADER + bytes((dxl_id & 0xFF, n & 0xFF, n >> 8))
    crc = crc16(head + body)
    return head + body + bytes((crc & 0xFF, crc >> 8))


def status_packet(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet of ``dxl_id`` with the ERROR byte and the returned data."""
    return packet(dxl_id, INST_STATUS, bytes((error & 0xFF,)) + bytes(params))


class PacketReader:
    """Splits a byte stream into packets; yields ``(id, inst, params, crc_ok)``.

    Bytes before a header are skipped (noise, or the tail of a packet for another listener).
    """

    def __init__(self):
        self.buf = bytearray()

    def feed(self, data: bytes):
        """Add received bytes; returns the complete packets found, in order."""
        self.buf += data
        out = []
        while True:
            i = self.buf.find(HEADER)
            if i < 0:
                # keep a possible partial header
                del self.buf[: max(0, len(self.buf) - 3)]
                return out
            del self.buf[:i]
            if len(self.buf) < 7:
                return out
            n = self.buf[5] | (self.buf[6] << 8)
            total = 7 + n
            if n < 3 or n > 4096:
                del self.buf[:1]
                continue
            if len(self.buf) < total:
                return out
            pkt = bytes(self.buf[:total])
            del self.buf[:total]
            crc_ok = crc16(pkt[:-2]) == (pkt[-2] | (pkt[-1] << 8))
            body = unstuff(pkt[7:-2])
            out.append((pkt[4], body[0], body[1:], crc_ok))
