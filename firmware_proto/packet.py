"""DYNAMIXEL Protocol 2.0 packets: encode and decode, both directions.

Body = instruction byte + parameters (status packets: 0x55, error byte, parameters); the frame
around it (header, id, length, stuffing, CRC-16) is firmware_proto/frame.py, whose names this
module re-exports for its users.

Each instruction is a frozen dataclass with `params()` and `parse(id, params)`; `encode(pkt)`
gives the wire bytes and `decode_frame(frame)` turns one complete frame back into a packet.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import ClassVar

from firmware_proto.frame import (
    _STUFF_FROM,
    BROADCAST_ID,
    HEADER,
    MAX_ID,
    MAX_LENGTH,
    MIN_FRAME,
    PacketError,
    build_frame,
    crc16,
    stuff,
    unstuff,
    valid_id,
)

ALERT_BIT = 0x80  # bit 7 of a status packet's error byte: the device has a hardware alert


class Instruction(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93


class StatusError(IntEnum):
    """The low 7 bits of a status packet's error byte (bit 7 is the hardware alert)."""

    NONE = 0
    RESULT_FAIL = 1
    INSTRUCTION = 2
    CRC = 3
    DATA_RANGE = 4
    DATA_LENGTH = 5
    DATA_LIMIT = 6
    ACCESS = 7


# ---------------------------------------------------------------- instruction packets


def _u16(b: bytes, off: int) -> int:
    return b[off] | (b[off + 1] << 8)


@dataclass(frozen=True)
class Ping:
    id: int
    INSTRUCTION: ClassVar[Instruction] = Instruction.PING

    def params(self) -> bytes:
        return b""

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> Ping:
        _need(p, 0, "PING")
        return cls(dev_id)


@dataclass(frozen=True)
class Read:
    id: int
    address: int
    length: int
    INSTRUCTION: ClassVar[Instruction] = Instruction.READ

    def params(self) -> bytes:
        return struct.pack("<HH", self.address, self.length)

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> Read:
        _need(p, 4, "READ")
        return cls(dev_id, *struct.unpack("<HH", p))


@dataclass(frozen=True)
class Write:
    id: int
    address: int
    data: bytes
    INSTRUCTION: ClassVar[Instruction] = Instruction.WRITE

    def params(self) -> bytes:
        return struct.pack("<H", self.address) + bytes(self.data)

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> Write:
        _need_min(p, 2, "WRITE")
        return cls(dev_id, _u16(p, 0), bytes(p[2:]))


@dataclass(frozen=True)
class RegWrite(Write):
    INSTRUCTION: ClassVar[Instruction] = Instruction.REG_WRITE


@dataclass(frozen=True)
class Action:
    id: int
    INSTRUCTION: ClassVar[Instruction] = Instruction.ACTION

    def params(self) -> bytes:
        return b""

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> Action:
        _need(p, 0, "ACTION")
        return cls(dev_id)


@dataclass(frozen=True)
class FactoryReset:
    """option 0xFF resets everything, 0x01 all but the id, 0x02 all but id and baud rate."""

    id: int
    option: int = 0xFF
    INSTRUCTION: ClassVar[Instruction] = Instruction.FACTORY_RESET

    def params(self) -> bytes:
        return bytes((self.option,))

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> FactoryReset:
        _need(p, 1, "FACTORY_RESET")
        return cls(dev_id, p[0])


@dataclass(frozen=True)
class Reboot:
    id: int
    INSTRUCTION: ClassVar[Instruction] = Instruction.REBOOT

    def params(self) -> bytes:
        return b""

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> Reboot:
        _need(p, 0, "REBOOT")
        return cls(dev_id)


@dataclass(frozen=True)
class SyncRead:
    address: int
    length: int
    ids: tuple[int, ...]
    id: int = BROADCAST_ID
    INSTRUCTION: ClassVar[Instruction] = Instruction.SYNC_READ

    def params(self) -> bytes:
        return struct.pack("<HH", self.address, self.length) + bytes(self.ids)

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> SyncRead:
        _need_min(p, 4, cls.INSTRUCTION.name)
        return cls(_u16(p, 0), _u16(p, 2), tuple(p[4:]), dev_id)


@dataclass(frozen=True)
class FastSyncRead(SyncRead):
    INSTRUCTION: ClassVar[Instruction] = Instruction.FAST_SYNC_READ


@dataclass(frozen=True)
class SyncWrite:
    address: int
    length: int
    data: dict[int, bytes] = field(default_factory=dict)  # id -> exactly `length` bytes, in send order
    id: int = BROADCAST_ID
    INSTRUCTION: ClassVar[Instruction] = Instruction.SYNC_WRITE

    def params(self) -> bytes:
        out = bytearray(struct.pack("<HH", self.address, self.length))
        for i, d in self.data.items():
            if len(d) != self.length:
                raise PacketError(f"SYNC_WRITE data for id {i} has {len(d)} bytes, expected {self.length}")
            out.append(i)
            out += d
        return bytes(out)

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> SyncWrite:
        _need_min(p, 4, "SYNC_WRITE")
        addr, n = _u16(p, 0), _u16(p, 2)
        rest = p[4:]
        if len(rest) % (n + 1):
            raise PacketError(f"SYNC_WRITE: {len(rest)} data bytes is not a multiple of 1 + {n}")
        data = {rest[k]: bytes(rest[k + 1:k + 1 + n]) for k in range(0, len(rest), n + 1)}
        return cls(addr, n, data, dev_id)


@dataclass(frozen=True)
class BulkRead:
    items: tuple[tuple[int, int, int], ...]  # (id, address, length)
    id: int = BROADCAST_ID
    INSTRUCTION: ClassVar[Instruction] = Instruction.BULK_READ

    def params(self) -> bytes:
        return b"".join(struct.pack("<BHH", *it) for it in self.items)

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> BulkRead:
        if len(p) % 5:
            raise PacketError(f"BULK_READ: {len(p)} parameter bytes is not a multiple of 5")
        return cls(tuple(struct.unpack_from("<BHH", p, k) for k in range(0, len(p), 5)), dev_id)


@dataclass(frozen=True)
class BulkWrite:
    items: tuple[tuple[int, int, bytes], ...]  # (id, address, data)
    id: int = BROADCAST_ID
    INSTRUCTION: ClassVar[Instruction] = Instruction.BULK_WRITE

    def params(self) -> bytes:
        return b"".join(struct.pack("<BHH", i, a, len(d)) + bytes(d) for i, a, d in self.items)

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> BulkWrite:
        items = []
        k = 0
        while k < len(p):
            if len(p) - k < 5:
                raise PacketError("BULK_WRITE: truncated item header")
            i, a, n = struct.unpack_from("<BHH", p, k)
            if len(p) - k - 5 < n:
                raise PacketError(f"BULK_WRITE: item for id {i} announces {n} bytes, fewer present")
            items.append((i, a, bytes(p[k + 5:k + 5 + n])))
            k += 5 + n
        return cls(tuple(items), dev_id)


@dataclass(frozen=True)
class UnknownInstruction:
    """A CRC-valid frame whose instruction or parameters we cannot parse (device answers INSTRUCTION)."""

    id: int
    instruction: int
    raw_params: bytes
    reason: str = ""

    def params(self) -> bytes:
        return self.raw_params


@dataclass(frozen=True)
class Status:
    id: int
    error: int = 0  # full error byte: low 7 bits StatusError, bit 7 hardware alert
    data: bytes = b""
    INSTRUCTION: ClassVar[Instruction] = Instruction.STATUS

    @property
    def code(self) -> int:
        return self.error & 0x7F

    @property
    def alert(self) -> bool:
        return bool(self.error & ALERT_BIT)

    def params(self) -> bytes:
        return bytes((self.error,)) + bytes(self.data)

    @classmethod
    def parse(cls, dev_id: int, p: bytes) -> Status:
        _need_min(p, 1, "STATUS")
        return cls(dev_id, p[0], bytes(p[1:]))


InstructionPacket = (Ping | Read | Write | RegWrite | Action | FactoryReset | Reboot | SyncRead | FastSyncRead
                     | SyncWrite | BulkRead | BulkWrite | UnknownInstruction)
Packet = InstructionPacket | Status

_PARSERS: dict[int, type] = {
    c.INSTRUCTION: c
    for c in (Ping, Read, Write, RegWrite, Action, FactoryReset, Reboot, SyncRead, FastSyncRead, SyncWrite,
              BulkRead, BulkWrite, Status)
}


_STATUS = int(Instruction.STATUS)


def _need(p: bytes, n: int, what: str) -> None:
    if len(p) != n:
        raise PacketError(f"{what}: expected {n} parameter bytes, got {len(p)}")


def _need_min(p: bytes, n: int, what: str) -> None:
    if len(p) < n:
        raise PacketError(f"{what}: expected at least {n} parameter bytes, got {len(p)}")


def body_of(pkt: Packet) -> bytes:
    """The unstuffed body of any packet: instruction byte + parameters."""
    instr = pkt.instruction if isinstance(pkt, UnknownInstruction) else int(pkt.INSTRUCTION)
    return bytes((instr,)) + pkt.params()


def encode(pkt: Packet) -> bytes:
    """Wire bytes of any packet (instruction or status)."""
    return build_frame(pkt.id, body_of(pkt))


def parse_body(dev_id: int, body: bytes) -> Packet:
    """Turn an unstuffed body into a typed packet. Status packets must carry an error byte."""
    instr = body[0]
    if instr == _STATUS:  # every reply a host reads: built here, without the parser's slices
        if len(body) < 2:
            raise PacketError("STATUS: expected at least 1 parameter bytes, got 0")
        return Status(dev_id, body[1], bytes(body[2:]))
    cls = _PARSERS.get(instr)
    if cls is None:
        return UnknownInstruction(dev_id, instr, bytes(body[1:]), f"unknown instruction 0x{instr:02X}")
    try:
        return cls.parse(dev_id, bytes(body[1:]))
    except PacketError as e:
        return UnknownInstruction(dev_id, instr, bytes(body[1:]), str(e))


def decode_frame(frame: bytes) -> Packet:
    """Decode exactly one complete frame; raises PacketError naming what is wrong."""
    frame = bytes(frame)
    if len(frame) < MIN_FRAME:
        raise PacketError(f"frame too short: {len(frame)} bytes, minimum {MIN_FRAME}")
    if frame[:4] != HEADER:
        raise PacketError(f"bad header {frame[:4].hex(' ')}, expected ff ff fd 00")
    dev_id = frame[4]
    if not valid_id(dev_id):
        raise PacketError(f"bad id {dev_id}")
    length = frame[5] | (frame[6] << 8)
    if length < 3 or length > MAX_LENGTH:
        raise PacketError(f"bad length field {length}")
    if len(frame) != 7 + length:
        raise PacketError(f"length field says {7 + length} bytes, frame has {len(frame)}")
    got = frame[-2] | (frame[-1] << 8)
    want = crc16(frame[:-2])
    if got != want:
        raise PacketError(f"CRC mismatch: frame has 0x{got:04X}, computed 0x{want:04X}")
    body = frame[7:-2]
    if _STUFF_FROM in body:
        raw, body = body, unstuff(body)
        if stuff(body) != raw:
            raise PacketError("bad byte stuffing: FF FF FD inside the body not followed by FD")
    return parse_body(dev_id, body)


def status_ok(dev_id: int, data: bytes = b"", alert: bool = False) -> bytes:
    return encode(Status(dev_id, ALERT_BIT if alert else 0, data))


__all__ = ["ALERT_BIT", "BROADCAST_ID", "HEADER", "MAX_ID", "MAX_LENGTH", "MIN_FRAME", "PacketError", "build_frame",
           "crc16", "stuff", "unstuff", "valid_id", "Instruction", "StatusError", "Ping", "Read", "Write", "RegWrite",
           "Action", "FactoryReset", "Reboot", "SyncRead", "FastSyncRead", "SyncWrite", "BulkRead", "BulkWrite",
           "UnknownInstruction", "Status", "InstructionPacket", "Packet", "body_of", "encode", "parse_body",
           "decode_frame", "status_ok"]
