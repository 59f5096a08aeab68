"""Protocol 2.0 packets and control-table values in plain words: ids, status errors, fields with units.

`PacketDescriber` remembers what each id was asked, so a STATUS reply gets field names. Addresses are
looked up in the table the id answers with (`control_table.table_for`, honouring a moved bridge id).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import can

from firmware_proto import can_codec
from firmware_proto.control_table import (
    BRIDGE_TABLE,
    DEFAULT_BRIDGE_ID,
    DEFAULT_SERVO_IDS,
    SERVO_TABLE,
    Field,
    StatusWord,
    hardware_error_text,
    table_for,
    ticks_to_deg,
)
from firmware_proto.packet import (
    ALERT_BIT,
    BROADCAST_ID,
    BulkRead,
    BulkWrite,
    FastSyncRead,
    Packet,
    Ping,
    Read,
    RegWrite,
    Status,
    StatusError,
    SyncRead,
    SyncWrite,
    UnknownInstruction,
    Write,
)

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

MOVING_STATUS_BITS = {0: "in position", 1: "profile ongoing", 3: "following error"}
POSITION_FIELDS = {"goal_position", "present_position", "min_position_limit", "max_position_limit",
                   "position_trajectory"}


def id_label(dev_id: int) -> str:
    name = ID_NAMES.get(dev_id)
    return f"id {dev_id} ({name})" if name else f"id {dev_id}"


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
        parts.append("ALERT: the device flags a fault (a servo: read hardware_error_status, "
                     f"{SERVO_TABLE['hardware_error_status'].address}; the bridge: e-stop or watchdog, read "
                     f"status_word, {BRIDGE_TABLE['status_word'].address})")
    return "; ".join(parts) if parts else "ok"


def bit_names(value: int, names: dict[int, str]) -> str:
    on = [names.get(b, f"bit{b}") for b in range(16) if value >> b & 1]
    return ", ".join(on) if on else "none"


def hw_error_names(value: int) -> str:
    """A servo's hardware_error_status in words ("none" when zero)."""
    return ", ".join(hardware_error_text(value)) or "none"


def format_value(f: Field, value: int | str) -> str:
    """A field value with its unit, and degrees for positions (profile joint degrees, 0 deg = tick 2048)."""
    if isinstance(value, str):
        return repr(value)
    unit = f.unit
    if f.name in POSITION_FIELDS:
        return f"{value} ticks = {ticks_to_deg(value):+.1f} deg"
    if f.name == "hardware_error_status":
        return f"0x{value:02X} ({hw_error_names(value)})"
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


def describe_bytes(dev_id: int, address: int, data: bytes, bridge_id: int = DEFAULT_BRIDGE_ID) -> list[str]:
    """Name every field that `data` (starting at `address` of `dev_id`'s table) covers."""
    table = table_for(dev_id, bridge_id)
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


def fields_named(dev_id: int, address: int, length: int, bridge_id: int = DEFAULT_BRIDGE_ID) -> str:
    table = table_for(dev_id, bridge_id)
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


class PacketDescriber:
    """Turns packets into words; remembers what each id was asked so its STATUS reply gets field names."""

    def __init__(self, bridge_id: int = DEFAULT_BRIDGE_ID) -> None:
        self.bridge_id = bridge_id  # whose table a bridge-id address names (a profile may move the bridge)
        self._asked: dict[int, tuple[str, int, int]] = {}  # id -> ("read", addr, len) | ("ping", 0, 0)
        self._fast: tuple[int, int, tuple[int, ...]] | None = None  # the pending FAST_SYNC_READ

    def describe(self, pkt: Packet, crc: int) -> tuple[str, list[str]]:
        verdict = f"CRC ok (0x{crc:04X})"
        if isinstance(pkt, Status):
            return self._status(pkt, verdict)
        words = _WORDS.get(type(pkt), PacketDescriber._other)
        head, details = words(self, pkt)
        return f"{head}  [{verdict}]", details

    # One small method per instruction: the headline and detail lines (tables after the class).

    def _ping(self, pkt: Ping) -> tuple[str, list[str]]:
        self._ask(pkt.id, ("ping", 0, 0))
        return f"PING {id_label(pkt.id)}", []

    def _read(self, pkt: Read) -> tuple[str, list[str]]:
        names = fields_named(pkt.id, pkt.address, pkt.length, self.bridge_id)
        self._ask(pkt.id, ("read", pkt.address, pkt.length))
        return f"READ {id_label(pkt.id)}: {pkt.length} B at {pkt.address} ({names})", []

    def _write(self, pkt: Write) -> tuple[str, list[str]]:  # also REG_WRITE
        return (f"{pkt.INSTRUCTION.name} {id_label(pkt.id)}: {len(pkt.data)} B at {pkt.address}",
                describe_bytes(pkt.id, pkt.address, pkt.data, self.bridge_id))

    def _sync_read(self, pkt: SyncRead) -> tuple[str, list[str]]:  # also FAST_SYNC_READ
        ids = ", ".join(str(i) for i in pkt.ids)
        names = fields_named(pkt.ids[0] if pkt.ids else 1, pkt.address, pkt.length, self.bridge_id)
        head = f"{pkt.INSTRUCTION.name} ids [{ids}]: {pkt.length} B at {pkt.address} ({names})"
        if isinstance(pkt, FastSyncRead):
            self._fast = (pkt.address, pkt.length, tuple(pkt.ids))
            return head, ["  (fast sync read: one combined status reply from the broadcast id)"]
        for i in pkt.ids:
            self._asked[i] = ("read", pkt.address, pkt.length)
        return head, []

    def _sync_write(self, pkt: SyncWrite) -> tuple[str, list[str]]:
        details: list[str] = []
        for i, d in pkt.data.items():
            details.append(f" {id_label(i)}:")
            details += ["  " + s for s in describe_bytes(i, pkt.address, d, self.bridge_id)]
        return f"SYNC_WRITE ids [{', '.join(str(i) for i in pkt.data)}]: {pkt.length} B at {pkt.address}", details

    def _bulk_read(self, pkt: BulkRead) -> tuple[str, list[str]]:
        details = []
        for i, a, n in pkt.items:
            details.append(f"  {id_label(i)}: {n} B at {a} ({fields_named(i, a, n, self.bridge_id)})")
            self._asked[i] = ("read", a, n)
        return f"BULK_READ {len(pkt.items)} items", details

    def _bulk_write(self, pkt: BulkWrite) -> tuple[str, list[str]]:
        details: list[str] = []
        for i, a, d in pkt.items:
            details.append(f" {id_label(i)}: {len(d)} B at {a}")
            details += ["  " + s for s in describe_bytes(i, a, d, self.bridge_id)]
        return f"BULK_WRITE {len(pkt.items)} items", details

    def _unknown(self, pkt: UnknownInstruction) -> tuple[str, list[str]]:
        return (f"instruction 0x{pkt.instruction:02X} {id_label(pkt.id)}: not understood ({pkt.reason}); "
                f"params {pkt.raw_params.hex(' ') or 'none'}", [])

    def _other(self, pkt: Packet) -> tuple[str, list[str]]:  # ACTION, REBOOT, FACTORY_RESET: id (+ option)
        details = [f"  option 0x{pkt.option:02X}"] if hasattr(pkt, "option") else []
        return f"{pkt.INSTRUCTION.name} {id_label(pkt.id)}", details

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
            details += ["  " + ln for ln in describe_bytes(dev_id, addr, data, self.bridge_id)]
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
                details = describe_bytes(pkt.id, asked[1], pkt.data, self.bridge_id)
            else:
                details.append(f"  data {pkt.data.hex(' ')} ({len(pkt.data)} B; the request was not seen, "
                               "so the fields are unknown)")
                if len(pkt.data) == 3:
                    details.append(f"  if this answers a PING: model_number {pkt.data[0] | pkt.data[1] << 8}, "
                                   f"firmware {pkt.data[2]}")
        return f"{head}  [{verdict}]", details


_WORDS = {Ping: PacketDescriber._ping, Read: PacketDescriber._read, Write: PacketDescriber._write,
          RegWrite: PacketDescriber._write, SyncRead: PacketDescriber._sync_read,
          FastSyncRead: PacketDescriber._sync_read, SyncWrite: PacketDescriber._sync_write,
          BulkRead: PacketDescriber._bulk_read, BulkWrite: PacketDescriber._bulk_write,
          UnknownInstruction: PacketDescriber._unknown}
