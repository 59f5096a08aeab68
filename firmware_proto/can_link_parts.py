"""The pure parts of CanLink (firmware_proto/link_can.py): channel names, the records of the arm's STATUS and
heartbeat frames, and how a register write is cut into REG_WRITE frames. No bus, no threads."""

from __future__ import annotations

from dataclasses import dataclass

from firmware_proto import can_codec as cc
from firmware_proto.control_table import ControlTable

INTERFACES = ("virtual", "slcan")


@dataclass(frozen=True)
class ArmStatus:
    """The latest STATUS frame, as the host received it."""

    positions: tuple[int, int, int]  # present position ticks of shoulder, elbow, pen
    moving: tuple[bool, bool, bool]
    torque_on: bool
    estop: bool
    seq: int
    received_s: float  # time.monotonic() at reception


@dataclass(frozen=True)
class ArmHeartbeat:
    counter: int
    state: cc.ArmState
    status_word: int
    seq_gaps: int
    watchdog_timeout_ms: int
    received_s: float


def split_channel(channel: str, interface: str | None = None) -> tuple[str, str]:
    """`'slcan:/dev/pts/3'` -> ('slcan', '/dev/pts/3'); an unprefixed path is slcan, a bare name virtual."""
    for name in INTERFACES:
        if channel.startswith(name + ":"):
            prefixed, rest = name, channel[len(name) + 1:]
            if interface is not None and interface != prefixed:
                raise ValueError(f"CAN channel '{channel}' says {prefixed} but interface={interface!r}")
            return prefixed, rest
    if interface is None:
        interface = "slcan" if "/" in channel else "virtual"
    if interface not in INTERFACES:
        raise ValueError(f"CAN interface {interface!r} is not supported; use one of {', '.join(INTERFACES)}")
    if not channel:
        raise ValueError("empty CAN channel; give e.g. 'virtual:cal0' or 'slcan:/dev/pts/3'")
    return interface, channel


def check_id(dev_id: int) -> None:
    if not 0 <= dev_id <= 252:
        raise ValueError(f"device id {dev_id} out of range 0..252 (CAN register access has no broadcast)")


def field_chunks(table: ControlTable, addr: int, data: bytes) -> list[tuple[int, bytes]]:
    """Split a write into <= 4-byte pieces that never cut a field (the device refuses partial fields)."""
    end = addr + len(data)
    pieces: list[tuple[int, int]] = []  # (address, width) per whole field, or per byte where no field fits
    a = addr
    while a < end:
        f = table.field_at(a)
        width = f.size if f is not None and f.address == a and f.end <= end else 1
        for k in range(0, width, cc.REG_MAX_SIZE):  # wide ASCII fields go 4 bytes at a time
            pieces.append((a + k, min(cc.REG_MAX_SIZE, width - k)))
        a += width
    out: list[tuple[int, bytes]] = []
    for pa, w in pieces:
        if out and out[-1][0] + len(out[-1][1]) == pa and len(out[-1][1]) + w <= cc.REG_MAX_SIZE:
            start, chunk = out[-1]
            out[-1] = (start, chunk + data[pa - addr:pa - addr + w])
        else:
            out.append((pa, data[pa - addr:pa - addr + w]))
    return out
