"""DYNAMIXEL Protocol 2.0 framing: header, id, length, byte stuffing and CRC-16 around a body.

Frame: FF FF FD 00 | id | length (LE, = stuffed body + 2 CRC bytes) | body | CRC-16 (LE).
Byte stuffing inserts FD after every FF FF FD in the body, so a header never appears inside
a frame body. CRC-16: poly 0x8005, init 0, not reflected, over everything before the CRC
(stuffed bytes included). What a body means is firmware_proto/packet.py; splitting a byte
stream into frames is firmware_proto/stream.py.
"""

from __future__ import annotations

import struct

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # 253 (0xFD) and 255 are not device ids
MAX_LENGTH = 1024  # largest length field accepted (same bound as dynamixel-sdk's receiver)
MIN_FRAME = 10  # header 4 + id 1 + length 2 + instruction 1 + CRC 2

_STUFF_FROM = b"\xff\xff\xfd"
_STUFF_TO = b"\xff\xff\xfd\xfd"


class PacketError(ValueError):
    """A byte string is not a well-formed Protocol 2.0 frame (the message says which part)."""


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


CRC_TABLE = _make_crc_table()  # byte-wise steps (the C firmware's table is generated from it)


_CRC_TABLE16: list[int] = []  # two bytes at a time, built on first use (65536 entries, ~20 ms)
_WORDS: dict[int, object] = {}  # byte count -> struct unpack_from of its big-endian 16-bit words


def _crc_table16() -> list[int]:
    # Two steps of the byte loop from register c over bytes (b0, b1) depend only on w = c ^ (b0 << 8 | b1).
    if not _CRC_TABLE16:
        t = CRC_TABLE
        _CRC_TABLE16[:] = [((t[w >> 8] << 8) & 0xFFFF) ^ t[(t[w >> 8] >> 8) ^ (w & 0xFF)] for w in range(65536)]
    return _CRC_TABLE16


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0, no reflection), table driven, 16 bits per step."""
    n = len(data)
    words = _WORDS.get(n)
    if words is None:
        if len(_WORDS) >= 2048:  # frame sizes are few; arbitrary lengths must not grow it without bound
            _WORDS.clear()
        words = _WORDS[n] = struct.Struct(f">{n >> 1}H").unpack_from
    t16 = _CRC_TABLE16 or _crc_table16()
    for w in words(data):
        crc = t16[crc ^ w]
    if n & 1:
        crc = ((crc << 8) & 0xFFFF) ^ CRC_TABLE[((crc >> 8) ^ data[n - 1]) & 0xFF]
    return crc


def stuff(body: bytes) -> bytes:
    # FF FF FD cannot overlap itself, so a left-to-right replace is exact.
    return body.replace(_STUFF_FROM, _STUFF_TO) if _STUFF_FROM in body else body


def unstuff(body: bytes) -> bytes:
    return body.replace(_STUFF_TO, _STUFF_FROM) if _STUFF_FROM in body else body


def valid_id(i: int) -> bool:
    return 0 <= i <= MAX_ID or i == BROADCAST_ID


def build_frame(dev_id: int, body: bytes) -> bytes:
    """Frame an unstuffed body (instruction + params) for `dev_id`."""
    if not valid_id(dev_id):
        raise PacketError(f"id {dev_id} is not a device id (0..252) or broadcast (254)")
    sb = stuff(body)
    length = len(sb) + 2
    if length > MAX_LENGTH:
        raise PacketError(f"packet length {length} exceeds {MAX_LENGTH}; split the request")
    head = HEADER + bytes((dev_id, length & 0xFF, length >> 8)) + sb
    return head + struct.pack("<H", crc16(head))
