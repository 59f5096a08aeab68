"""Frames -> plain words: Protocol 2.0 packets (fields by name, units, error bits, CRC verdict) and CAN frames.

Framing is the device's own (`firmware_proto.stream.StreamDecoder`): its hooks hand this module every
accepted frame, every rejected candidate and every garbage byte, in order and with their bytes, so the
tool shows exactly what the device made of the same bytes.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import can

from firmware_proto import can_codec
from firmware_proto.control_table import (
    BRIDGE_TABLE,
    DEFAULT_BRIDGE_ID,
    DEFAULT_SERVO_IDS,
    SERVO_TABLE,
    ControlTable,
    Field,
    StatusWord,
    ticks_to_deg,
)
from firmware_proto.packet import (
    ALERT_BIT,
    BROADCAST_ID,
    MAX_LENGTH,
    BulkRead,
    BulkWrite,
    FastSyncRead,
    Packet,
    PacketError,
    Ping,
    Read,
    Status,
    StatusError,
    SyncRead,
    SyncWrite,
    UnknownInstruction,
    Write,
    decode_frame,
)
from firmware_proto.stream import DecodeError, StreamDecoder

from .errors import ToolError

ID_NAMES = {v: k for k, v in DEFAULT_SERVO_IDS.items()} | {DEFAULT_BRIDGE_ID: "bridge", BROADCAST_ID: "broadcast"}

STATUS_ERROR_TEXT = {
    StatusError.RESULT_FAIL: "RESULT_FAIL: the device failed to process the instruction",
    StatusError.INSTRUCTION: "INSTRUCTION: undefined instruction, or ACTION without REG_WRITE",
    StatusError.CRC: "CRC: the device received the request with a bad CRC",
    StatusError.DATA_RANGE: "DATA_RANGE: the value is outside the field's range",
    StatusError.DATA_LENGTH: "DATA_LENGTH: fewer bytes than the field needs",
    StatusError.DATA_LIMIT: "DATA_LIMIT: the value is beyond a limit (e.g. goal outside min/max_position_limit)",
    StatusError.ACCESS: "ACCESS: read-only/undefined address, or EEPROM write while torque is on",
}

HW_ERROR_BITS = {0: "input voltage", 2: "overheating", 3: "motor encoder", 4: "electrical shock", 5: "overload"}
MOVING_STATUS_BITS = {0: "in position", 1: "profile ongoing", 3: "following error"}
POSITION_FIELDS = {"goal_position", "present_position", "min_position_limit", "max_position_limit",
                   "position_trajectory"}


def id_label(dev_id: int) -> str:
    name = ID_NAMES.get(dev_id)
    return f"id {dev_id} ({name})" if name else f"id {dev_id}"


def table_for(dev_id: int) -> ControlTable:
    return BRIDGE_TABLE if dev_id == DEFAULT_BRIDGE_ID else SERVO_TABLE


def status_error_text(error: int) -> str:
    """The status error byte spelled out ("ok" when zero)."""
    code = error & 0x7F
    parts = []
    if code:
        try:
            parts.append(STATUS_ERROR_TEXT[StatusError(code)])
        except ValueError:
            parts.append(f"unknown error number {code}")
    if error & ALERT_BIT:
        parts.append("ALERT: the device flags a fault (a servo: read hardware_error_status, 70; "
                     "the bridge: e-stop or watchdog, read status_word, 180)")
    return "; ".join(parts) if parts else "ok"


def bit_names(value: int, names: dict[int, str]) -> str:
    on = [names.get(b, f"bit{b}") for b in range(16) if value >> b & 1]
    return ", ".join(on) if on else "none"


def format_value(f: Field, value: int | str) -> str:
    """A field value with its unit, and degrees for positions (profile joint degrees, 0 deg = tick 2048)."""
    if isinstance(value, str):
        return repr(value)
    unit = f.unit
    if f.name in POSITION_FIELDS:
        return f"{value} ticks = {ticks_to_deg(value):+.1f} deg"
    if f.name == "hardware_error_status":
        return f"0x{value:02X} ({bit_names(value, HW_ERROR_BITS)})"
    if f.name == "moving_status":
        return f"0x{value:02X} ({bit_names(value, MOVING_STATUS_BITS)})"
    if f.name == "status_word":
        on = [b.name for b in StatusWord if value & b]
        return f"0x{value:04X} ({', '.join(on) if on else 'none'})"
    if unit == "bits":
        return f"0x{value:X}"
    m = re.fullmatch(r"([0-9.]+) (.+)", unit)
    if m and not re.search(r"[=:,]", unit):
        scale = float(m.group(1))
        if scale == 1:
            return f"{value} {m.group(2)}"
        return f"{value} x {m.group(1)} {m.group(2)} = {value * scale:.4g} {m.group(2)}"
    return f"{value} ({unit})" if unit else str(value)


def describe_bytes(dev_id: int, address: int, data: bytes) -> list[str]:
    """Name every field that `data` (starting at `address` of `dev_id`'s table) covers."""
    table = table_for(dev_id)
    out: list[str] = []
    a = address
    end = address + len(data)
    while a < end:
        f = table.field_at(a)
        if f is None:
            b = a
            while b < end and table.field_at(b) is None:
                b += 1
            where = f"[{a}]" if b == a + 1 else f"[{a}..{b - 1}]"
            out.append(f"  {where} {data[a - address:b - address].hex(' ')} (no field)")
            a = b
            continue
        if f.address == a and f.end <= end:
            val = f.decode(data[a - address:f.end - address])
            out.append(f"  {f.name} [{f.address}, {f.size} B] = {format_value(f, val)}")
            a = f.end
        else:
            hi = min(f.end, end)
            chunk = data[a - address:hi - address]
            shown = repr(chunk.split(b"\x00", 1)[0].decode("ascii", "replace")) if f.ascii else chunk.hex(" ")
            out.append(f"  [{a}..{hi - 1}] {shown} (part of {f.name} [{f.address}, {f.size} B])")
            a = hi
    return out


def fields_named(dev_id: int, address: int, length: int) -> str:
    table = table_for(dev_id)
    names = []
    for a in range(address, address + length):
        f = table.field_at(a)
        if f is not None and (not names or names[-1] != f.name):
            names.append(f.name)
    if not names:
        return "no named field"
    if len(names) > 4:  # a block read: the ends and a count say enough on one line
        return f"{names[0]} .. {names[-1]}, {len(names)} fields"
    return ", ".join(names)


@dataclass
class Event:
    """One thing seen on the wire: a packet, a corrupt candidate, garbage bytes, or a CAN frame."""

    kind: str  # packet | bad_crc | bad_header | interrupted | malformed | garbage | truncated | can | slcan
    raw: bytes
    headline: str
    details: list[str] = field(default_factory=list)
    packet: Packet | None = None
    can_msg: can.Message | None = None
    direction: str | None = None  # "host" (host -> device) or "device"
    t: float | None = None

    @property
    def ok(self) -> bool:
        return self.kind in ("packet", "can", "slcan")

    def can_frame(self) -> can_codec.CanFrame | None:
        """The decoded CAN frame of this event; None if it is not CAN or not one of our messages."""
        if self.can_msg is None:
            return None
        try:
            return can_codec.decode(self.can_msg)
        except can_codec.CanCodecError:
            return None

    def text(self, with_hex: bool = True) -> str:
        lines = [self.headline, *self.details]
        if with_hex and self.raw:
            lines.append(f"  bytes: {self.raw.hex(' ').upper()}")
        return "\n".join(lines)


Item = tuple[str, bytes, bytes, "Packet | None"]  # (kind, bytes shown, candidate bytes, packet)


class FrameScanner:
    """One direction's bytes -> items ("packet" | "garbage" | a DecodeError value, ...) in stream order.

    A thin user of the device's `StreamDecoder` (its hooks), so what the tool shows is what the device
    accepted. The items partition the stream: a rejected candidate shows the garbage bytes from its
    start to its end or to the next frame (which may begin inside it); every byte is in one item.
    """

    def __init__(self) -> None:
        self._items: list[Item] = []
        self._open: tuple[str, int, int, bytes, bytearray] | None = None  # rejected candidate taking garbage
        self.stream = StreamDecoder(on_frame=self._frame, on_error=self._error, on_garbage=self._junk)

    def _close(self) -> None:
        if self._open is not None:
            kind, _at, _end, cand, shown = self._open
            self._items.append((kind, bytes(shown), cand, None))
            self._open = None

    def _frame(self, pkt: Packet, at: int, raw: bytes) -> None:
        self._close()
        self._items.append(("packet", raw, raw, pkt))

    def _error(self, kind: DecodeError, at: int, raw: bytes) -> None:
        self._close()
        self._open = (kind.value, at, at + len(raw), raw, bytearray())

    def _junk(self, at: int, raw: bytes) -> None:
        op = self._open
        if op is not None and op[1] <= at < op[2]:
            take = op[2] - at
            op[4].extend(raw[:take])
            at, raw = at + take, raw[take:]
        if not raw:
            return
        self._close()
        last = self._items[-1] if self._items else None
        if last is not None and last[0] == "garbage":
            self._items[-1] = ("garbage", last[1] + raw, b"", None)  # garbage is reported contiguously
        else:
            self._items.append(("garbage", raw, b"", None))

    def _take(self) -> list[Item]:
        out, self._items = self._items, []
        return out

    def feed(self, data: bytes) -> list[Item]:
        self.stream.feed(data)
        return self._take()

    def flush(self) -> list[Item]:
        self.stream.flush()
        self._close()
        return self._take()

    @property
    def pending(self) -> int:
        return self.stream.pending + (self._open is not None)


class PacketDescriber:
    """Turns packets into words; remembers what each id was asked so its STATUS reply gets field names."""

    def __init__(self) -> None:
        self._asked: dict[int, tuple[str, int, int]] = {}  # id -> ("read", addr, len) | ("ping", 0, 0)
        self._fast: tuple[int, int, tuple[int, ...]] | None = None  # the pending FAST_SYNC_READ

    def describe(self, pkt: Packet, crc: int) -> tuple[str, list[str]]:
        verdict = f"CRC ok (0x{crc:04X})"
        if isinstance(pkt, Status):
            return self._status(pkt, verdict)
        unknown = isinstance(pkt, UnknownInstruction)
        name = f"instruction 0x{pkt.instruction:02X}" if unknown else pkt.INSTRUCTION.name
        who = id_label(pkt.id)
        details: list[str] = []
        if isinstance(pkt, Ping):
            head = f"PING {who}"
            self._ask(pkt.id, ("ping", 0, 0))
        elif isinstance(pkt, Read):
            head = f"READ {who}: {pkt.length} B at {pkt.address} ({fields_named(pkt.id, pkt.address, pkt.length)})"
            self._ask(pkt.id, ("read", pkt.address, pkt.length))
        elif isinstance(pkt, Write):  # includes REG_WRITE
            head = f"{name} {who}: {len(pkt.data)} B at {pkt.address}"
            details = describe_bytes(pkt.id, pkt.address, pkt.data)
        elif isinstance(pkt, SyncRead):  # includes FAST_SYNC_READ
            ids = ", ".join(str(i) for i in pkt.ids)
            head = f"{name} ids [{ids}]: {pkt.length} B at {pkt.address} " \
                   f"({fields_named(pkt.ids[0] if pkt.ids else 1, pkt.address, pkt.length)})"
            if isinstance(pkt, FastSyncRead):
                self._fast = (pkt.address, pkt.length, tuple(pkt.ids))
                details.append("  (fast sync read: one combined status reply from the broadcast id)")
            else:
                for i in pkt.ids:
                    self._asked[i] = ("read", pkt.address, pkt.length)
        elif isinstance(pkt, SyncWrite):
            head = f"SYNC_WRITE ids [{', '.join(str(i) for i in pkt.data)}]: {pkt.length} B at {pkt.address}"
            for i, d in pkt.data.items():
                details.append(f" {id_label(i)}:")
                details += ["  " + s for s in describe_bytes(i, pkt.address, d)]
        elif isinstance(pkt, BulkRead):
            head = f"BULK_READ {len(pkt.items)} items"
            for i, a, n in pkt.items:
                details.append(f"  {id_label(i)}: {n} B at {a} ({fields_named(i, a, n)})")
                self._asked[i] = ("read", a, n)
        elif isinstance(pkt, BulkWrite):
            head = f"BULK_WRITE {len(pkt.items)} items"
            for i, a, d in pkt.items:
                details.append(f" {id_label(i)}: {len(d)} B at {a}")
                details += ["  " + s for s in describe_bytes(i, a, d)]
        elif isinstance(pkt, UnknownInstruction):
            head = f"{name} {who}: not understood ({pkt.reason}); params {pkt.raw_params.hex(' ') or 'none'}"
        else:
            head = f"{name} {who}"
            if hasattr(pkt, "option"):
                details.append(f"  option 0x{pkt.option:02X}")
        return f"{head}  [{verdict}]", details

    def _ask(self, dev_id: int, what: tuple[str, int, int]) -> None:
        self._asked[dev_id] = what

    def _fast_status(self, pkt: Status, verdict: str) -> tuple[str, list[str]]:
        """FAST_SYNC_READ reply: error, id, data per device, with a CRC between devices (the last is the frame's)."""
        addr, n, ids = self._fast
        self._fast = None
        blob = bytes((pkt.error,)) + pkt.data
        step = n + 4  # error + id + data + crc
        details: list[str] = []
        for k, _want in enumerate(ids):
            part = blob[k * step:k * step + 2 + n]
            if len(part) < 2 + n:
                details.append(f"  {len(blob) - k * step} B left, too short for the next device")
                break
            err, dev_id, data = part[0], part[1], part[2:]
            details.append(f" {id_label(dev_id)}: {status_error_text(err)}")
            details += ["  " + ln for ln in describe_bytes(dev_id, addr, data)]
        return f"STATUS (fast sync read) {len(ids)} devices, {n} B at {addr}  [{verdict}]", details

    def _status(self, pkt: Status, verdict: str) -> tuple[str, list[str]]:
        if pkt.id == BROADCAST_ID and self._fast is not None:
            return self._fast_status(pkt, verdict)
        err = status_error_text(pkt.error)
        head = f"STATUS {id_label(pkt.id)}: {'ok' if pkt.error == 0 else f'error 0x{pkt.error:02X} {err}'}"
        details: list[str] = []
        asked = self._asked.pop(pkt.id, None)
        if pkt.data:
            if asked and asked[0] == "ping" and len(pkt.data) == 3:
                details.append(f"  ping reply: model_number {pkt.data[0] | pkt.data[1] << 8}, firmware {pkt.data[2]}")
            elif asked and asked[0] == "read" and len(pkt.data) == asked[2]:
                details = describe_bytes(pkt.id, asked[1], pkt.data)
            else:
                details.append(f"  data {pkt.data.hex(' ')} ({len(pkt.data)} B; the request was not seen, "
                               "so the fields are unknown)")
                if len(pkt.data) == 3:
                    details.append(f"  if this answers a PING: model_number {pkt.data[0] | pkt.data[1] << 8}, "
                                   f"firmware {pkt.data[2]}")
        return f"{head}  [{verdict}]", details


class Decoder:
    """Bytes -> Events for one or two directions sharing request context (sniff uses one per link)."""

    def __init__(self) -> None:
        self._scanners: dict[str | None, FrameScanner] = {}
        self.describer = PacketDescriber()

    def feed(self, data: bytes, direction: str | None = None, t: float | None = None) -> list[Event]:
        sc = self._scanners.setdefault(direction, FrameScanner())
        return [self._event(item, direction, t) for item in sc.feed(data)]

    def flush(self, direction: str | None = None, t: float | None = None) -> list[Event]:
        sc = self._scanners.get(direction)
        return [self._event(item, direction, t) for item in sc.flush()] if sc else []

    def pending(self, direction: str | None = None) -> int:
        sc = self._scanners.get(direction)
        return sc.pending if sc else 0

    def _event(self, item: Item, direction: str | None, t: float | None) -> Event:
        kind, raw, cand, pkt = item
        ev = Event(kind, raw, "", direction=direction, t=t)
        if pkt is not None:
            ev.packet = pkt
            ev.headline, ev.details = self.describer.describe(pkt, raw[-2] | raw[-1] << 8)
        elif kind == "garbage":
            ev.headline = f"GARBAGE {len(raw)} B outside any frame"
        elif kind == DecodeError.BAD_HEADER:
            length = cand[5] | cand[6] << 8
            ev.headline = f"BAD HEADER: id {cand[4]}, length {length} (ids 0..252/254, length 3..{MAX_LENGTH})"
        elif kind == DecodeError.INTERRUPTED:
            ev.headline = f"INTERRUPTED FRAME: {len(cand)} B, a new header began before it ended (bytes lost)"
        elif kind == DecodeError.TRUNCATED:
            ev.headline = f"TRUNCATED FRAME: {len(cand)} B, the input ended inside it"
        else:  # CRC, BAD_STUFFING, MALFORMED: a complete candidate the device rejects; say why in its words
            try:
                decode_frame(cand)
                why = kind
            except PacketError as e:
                why = str(e)
            ev.kind = "bad_crc" if kind == DecodeError.CRC else "malformed"
            label = "CRC BAD" if ev.kind == "bad_crc" else "MALFORMED"
            ev.headline = f"{label}: {why}; frame claims {id_label(cand[4])}" + (
                f", instruction 0x{cand[7]:02X}" if len(cand) > 7 else "")
        return ev


# ------------------------------------------------------------------ CAN


def parse_can_text(text: str) -> can.Message:
    """candump-style `ID#DATA` (3 hex digits = 11-bit, 8 = 29-bit; `ID#R` remote) -> can.Message."""
    m = re.fullmatch(r"\s*([0-9A-Fa-f]{1,8})#(R|r|[0-9A-Fa-f.]*)\s*", text)
    if not m:
        raise ToolError(f"CAN frame {text!r} is not ID#DATA (e.g. 601#020074); use hex digits")
    ident, data = m.group(1), m.group(2).replace(".", "")
    ext = len(ident) > 3
    if data.lower() == "r":
        return can.Message(arbitration_id=int(ident, 16), is_extended_id=ext, is_remote_frame=True)
    if len(data) % 2 or len(data) > 16:
        raise ToolError(f"CAN frame {text!r}: data must be 0..8 whole bytes of hex")
    return can.Message(arbitration_id=int(ident, 16), is_extended_id=ext, data=bytes.fromhex(data))


def can_text(msg: can.Message) -> str:
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"{ident}#{'R' if msg.is_remote_frame else bytes(msg.data).hex().upper()}"


def _reg_detail(servo: int, address: int, size: int, value: int | None) -> str:
    f = table_for(servo).field_at(address)
    if f is None:
        return f"address {address} (no field)"
    where = f"{f.name} [{f.address}, {f.size} B]"
    if value is None:
        return where if f.address == address and f.size == size else f"{size} B at {address} (in {where})"
    if f.address == address and f.size == size:
        raw = can_codec.bytes_le(value, size)
        return f"{where} = {format_value(f, f.decode(raw))}"
    return f"{size} B at {address} (in {where}) = 0x{value:X}"


def describe_can(msg: can.Message) -> Event:
    """One CAN frame through our DBC: message name, signals, and field names for register access."""
    try:
        fr = can_codec.decode(msg)
    except can_codec.CanCodecError as e:
        return Event("malformed", bytes(msg.data), f"CAN {can_text(msg)}: {e}", can_msg=msg)
    s = fr.signals
    head = f"CAN {can_text(msg)} {fr.name} (node {fr.node})"
    det: list[str] = []
    if fr.name in ("SETPOINT", "PEN", "STATUS"):
        for k, v in s.items():
            det.append(f"  {k} = {v} ticks = {ticks_to_deg(v):+.1f} deg" if ("Goal" in k or k.endswith("Pos"))
                       else f"  {k} = {v}")
    elif fr.name in ("REG_READ_REQ", "REG_READ_RESP", "REG_WRITE_REQ", "REG_WRITE_RESP"):
        value = s.get("Value") if fr.name in ("REG_READ_RESP", "REG_WRITE_REQ") else None
        if fr.name == "REG_READ_RESP" and s.get("Error"):
            value = None
        det.append(f"  {id_label(s['ServoId'])}: {_reg_detail(s['ServoId'], s['Address'], s['Size'], value)}")
        if "Error" in s:
            det.append(f"  error: {status_error_text(s['Error'])}")
    elif fr.name in ("REBOOT_REQ", "REBOOT_RESP"):
        err = f", error: {status_error_text(s['Error'])}" if "Error" in s else ""
        det.append(f"  {id_label(s['ServoId'])}{err}")
    elif fr.name == "ERROR":
        kind = _enum_name(can_codec.ErrorKind, s["Kind"], "kind")
        det.append(f"  {kind} on {id_label(s['ServoId'])}, seq {s['Seq']}: {status_error_text(s['ErrorBits'])}")
    elif fr.name == "DEVICE_HEARTBEAT":
        state = _enum_name(can_codec.ArmState, s["State"], "state")
        sw = format_value(BRIDGE_TABLE["status_word"], s["StatusWord"])
        det.append(f"  counter {s['Counter']}, state {state}, status_word {sw}, seq gaps {s['SeqGaps']}, "
                   f"watchdog {s['WatchdogTimeout']} ms")
    else:
        det.append("  " + ", ".join(f"{k} = {v}" for k, v in s.items()))
    return Event("can", bytes(msg.data), head, det, can_msg=msg)


def _enum_name(enum: type[Enum], value: int, what: str) -> str:
    """An enum member's name, or 'unknown <what> <value>' for a value a newer device may send."""
    try:
        return enum(value).name
    except ValueError:
        return f"unknown {what} {value}"


class HeartbeatFilter:
    """Says which heartbeats repeat the previous one (all signals but Counter equal), to keep live output short."""

    def __init__(self) -> None:
        self._last: dict[str, dict] = {}

    def repeats(self, ev: Event) -> bool:
        f = ev.can_frame()
        if f is None or not f.name.endswith("HEARTBEAT"):
            return False
        sig = {k: v for k, v in f.signals.items() if k != "Counter"}
        same = self._last.get(f.name) == sig
        self._last[f.name] = sig
        return same


# ------------------------------------------------------------------ inputs


_HEX_TOKEN = re.compile(r"(?:0x)?([0-9A-Fa-f]+)")


def parse_hex(tokens: Iterable[str]) -> bytes:
    """Hex text in any common spelling ('FF FF FD', 'FFFFFD', '0xFF,0xFF', 'ff:ff') -> bytes."""
    out = bytearray()
    for tok in tokens:
        for part in re.split(r"[\s,:;]+", tok.strip()):
            if not part:
                continue
            m = _HEX_TOKEN.fullmatch(part)
            if not m:
                raise ToolError(f"not hex: {part!r}; give bytes like 'FF FF FD 00' or 'FFFFFD00'")
            digits = m.group(1)
            if len(digits) % 2:
                raise ToolError(f"odd number of hex digits in {part!r}; every byte needs two digits")
            out += bytes.fromhex(digits)
    return bytes(out)


def decode_bytes(data: bytes) -> list[Event]:
    dec = Decoder()
    return dec.feed(data) + dec.flush()


def _log_events(path: Path) -> Iterator[Event]:
    """Replay a cal-proto sniff .jsonl log through fresh decoders (serial bytes or slcan lines)."""
    from .sniff import SlcanDecoder

    dec, sl = Decoder(), SlcanDecoder()
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            raise ToolError(f"{path}:{n}: not a JSON line; is this a cal-proto sniff log?") from None
        if rec.get("type") != "bytes":
            continue
        raw = bytes.fromhex(rec["hex"])
        d = rec.get("dir")
        if rec.get("transport") == "slcan":
            yield from sl.feed(raw, d, rec.get("t"))
        else:
            yield from dec.feed(raw, d, rec.get("t"))
    for d in ("host", "device"):
        yield from dec.flush(d)


_SPY_LINE = re.compile(r"^(\d+\.\d+) (TX|RX)\s+[0-9A-F]{4}  (.*)$")


def _spy_events(lines: list[str]) -> Iterator[Event]:
    """A pyserial spy:// hexdump log (`--port spy:///dev/ttyUSB0?file=log.txt`): TX = host -> device."""
    dec = Decoder()
    for line in lines:
        m = _SPY_LINE.match(line)
        if not m:
            continue  # control lines (BAUD, Q-RX, ...)
        hex_area = m.group(3)[:49]  # 16 bytes as "XX " with a gap after 8; the ASCII column follows
        yield from dec.feed(bytes.fromhex("".join(hex_area.split())), "host" if m.group(2) == "TX" else "device",
                            float(m.group(1)))
    for d in ("host", "device"):
        yield from dec.flush(d)


def _file_events(path_text: str) -> Iterator[Event]:
    path = Path(path_text)
    if not path.is_file():
        raise ToolError(f"--file {path_text}: no such file")
    suffix = path.suffix.lower()
    if suffix in (".log", ".asc", ".blf"):
        try:
            msgs = list(can.LogReader(str(path)))
        except Exception as e:  # python-can readers raise assorted types on bad files
            raise ToolError(f"--file {path_text}: cannot read as a CAN {suffix} log ({e})") from None
        t0 = msgs[0].timestamp if msgs else 0.0
        for m in msgs:
            ev = describe_can(m)
            ev.t, ev.direction = m.timestamp - t0, ("device" if m.is_rx else "host")
            yield ev
        return
    if suffix == ".jsonl":
        yield from _log_events(path)
        return
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        yield from decode_bytes(path.read_bytes())  # a raw binary capture
        return
    if any(_SPY_LINE.match(ln) for ln in text.splitlines()[:50]):
        yield from _spy_events(text.splitlines())
        return
    lines = [ln.split("#", 1)[0] for ln in text.splitlines()]
    yield from decode_bytes(parse_hex(lines))


def print_events(events: Iterable[Event], out=None, with_hex: bool = True) -> tuple[int, int]:
    """Print events; -> (good, bad) counts."""
    out = out or sys.stdout
    good = bad = 0
    for ev in events:
        prefix = ""
        if ev.t is not None:
            prefix += f"{ev.t:12.6f} "
        if ev.direction:
            prefix += "host->dev " if ev.direction == "host" else "dev->host "
        out.write(prefix + ev.text(with_hex).replace("\n", "\n" + " " * len(prefix)) + "\n")
        if ev.ok:
            good += 1
        else:
            bad += 1
    return good, bad


def cmd_decode(args: argparse.Namespace) -> int:
    if not (args.hex or args.file or args.can):
        raise ToolError("decode needs frames: HEX bytes, --file FILE or --can ID#DATA")
    events: list[Event] = []
    if args.hex:
        events += decode_bytes(parse_hex(args.hex))
    if args.can:
        events += [describe_can(parse_can_text(t)) for t in args.can]
    if args.file:
        events += list(_file_events(args.file))
    good, bad = print_events(events)
    print(f"-- {good} good, {bad} bad")
    return 0 if bad == 0 else 1

