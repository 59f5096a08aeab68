"""CAN frames and slcan (Lawicel ASCII) lines in plain words, through our DBC (`firmware_proto.can_codec`)."""

from __future__ import annotations

import re
from enum import Enum

import can

from firmware_proto import can_codec
from firmware_proto.control_table import BRIDGE_TABLE, table_for, ticks_to_deg

from .errors import ToolError
from .words import Event, format_value, id_label, status_error_text

SLCAN_COMMANDS = {"O": "open channel", "C": "close channel", "L": "open listen-only", "V": "version?",
                  "N": "serial number?", "F": "status flags?", "Z": "timestamps on/off", "S": "set bitrate",
                  "s": "set bit timing", "M": "acceptance code", "m": "acceptance mask"}


def parse_can_text(text: str) -> can.Message:
    """candump-style `ID#DATA` (3 hex digits = 11-bit, 8 = 29-bit; `ID#R` remote) -> can.Message."""
    m = re.fullmatch(r"\s*([0-9A-Fa-f]{1,8})#(R|r|[0-9A-Fa-f.]*)\s*", text)
    if not m:
        raise ToolError(f"CAN frame {text!r} is not ID#DATA (e.g. 601#028440); use hex digits")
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


class _NoSuchRequest(Exception):
    """A register request no device answers: a frame of another layout (or a typo), not a good one."""


def _motion(name: str, s: dict) -> list[str]:
    return [f"  {k} = {v} ticks = {ticks_to_deg(v):+.1f} deg" if ("Goal" in k or k.endswith("Pos")) else f"  {k} = {v}"
            for k, v in s.items()]


def _register(name: str, s: dict) -> list[str]:
    value = s.get("Value") if name in ("REG_READ_RESP", "REG_WRITE_REQ") else None
    if name == "REG_READ_RESP" and s.get("Error"):
        value = None
    detail = _reg_detail(s["ServoId"], s["Address"], s["Size"], value)
    if name.endswith("_REQ") and (detail.endswith("(no field)") or not 1 <= s["Size"] <= 4):
        raise _NoSuchRequest(detail if detail.endswith("(no field)") else f"size {s['Size']} outside 1..4")
    lines = [f"  {id_label(s['ServoId'])}: {detail}"]
    if "Error" in s:
        lines.append(f"  error: {status_error_text(s['Error'])}")
    return lines


def _reboot(name: str, s: dict) -> list[str]:
    err = f", error: {status_error_text(s['Error'])}" if "Error" in s else ""
    return [f"  {id_label(s['ServoId'])}{err}"]


def _error(name: str, s: dict) -> list[str]:
    kind = _enum_name(can_codec.ErrorKind, s["Kind"], "kind")
    return [f"  {kind} on {id_label(s['ServoId'])}, seq {s['Seq']}: {status_error_text(s['ErrorBits'])}"]


def _heartbeat(name: str, s: dict) -> list[str]:
    state = _enum_name(can_codec.ArmState, s["State"], "state")
    sw = format_value(BRIDGE_TABLE["status_word"], s["StatusWord"])
    return [f"  counter {s['Counter']}, state {state}, status_word {sw}, seq gaps {s['SeqGaps']}, "
            f"watchdog {s['WatchdogTimeout']} ms"]


# How each DBC message's signals are spelled out; any other message lists its signals as they are.
_DETAILS = {"SETPOINT": _motion, "PEN": _motion, "STATUS": _motion, "REG_READ_REQ": _register,
            "REG_READ_RESP": _register, "REG_WRITE_REQ": _register, "REG_WRITE_RESP": _register,
            "REBOOT_REQ": _reboot, "REBOOT_RESP": _reboot, "ERROR": _error, "DEVICE_HEARTBEAT": _heartbeat}


def describe_can(msg: can.Message) -> Event:
    """One CAN frame through our DBC: message name, signals, and field names for register access."""
    try:
        fr = can_codec.decode(msg)
    except can_codec.CanCodecError as e:
        return Event("malformed", bytes(msg.data), f"CAN {can_text(msg)}: {e}", can_msg=msg)
    s = fr.signals
    detail = _DETAILS.get(fr.name)
    try:
        det = detail(fr.name, s) if detail else ["  " + ", ".join(f"{k} = {v}" for k, v in s.items())]
    except _NoSuchRequest as e:
        return Event("malformed", bytes(msg.data), f"CAN {can_text(msg)}: {fr.name} to {id_label(s['ServoId'])}: {e}",
                     can_msg=msg)
    return Event("can", bytes(msg.data), f"CAN {can_text(msg)} {fr.name} (node {fr.node})", det, can_msg=msg)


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


def parse_slcan_frame(line: str) -> can.Message | None:
    """A t/T/r/R line (no CR) -> can.Message, or None if it is not a well-formed frame line."""
    if not line or line[0] not in "tTrR":
        return None
    ext = line[0] in "TR"
    n = 8 if ext else 3
    try:
        ident = int(line[1:1 + n], 16)
        dlc = int(line[1 + n], 16)
        remote = line[0] in "rR"
        data = b"" if remote else bytes.fromhex(line[2 + n:2 + n + 2 * dlc])
    except (ValueError, IndexError):
        return None
    if dlc > 8 or (not remote and len(data) != dlc):
        return None
    return can.Message(arbitration_id=ident, is_extended_id=ext, is_remote_frame=remote, data=data, dlc=dlc)


class SlcanDecoder:
    """slcan bytes -> Events: CAN frames through the DBC, adapter commands and acks in words."""

    def __init__(self) -> None:
        self._bufs: dict[str | None, bytearray] = {}

    def feed(self, data: bytes, direction: str | None = None, t: float | None = None) -> list[Event]:
        buf = self._bufs.setdefault(direction, bytearray())
        buf += data
        out: list[Event] = []
        while True:
            cut = [k for k in (buf.find(b"\r"), buf.find(b"\a")) if k >= 0]
            if not cut:
                break
            k = min(cut)
            raw, term = bytes(buf[:k + 1]), buf[k:k + 1]
            del buf[:k + 1]
            out.append(self._line(raw[:-1].decode("ascii", "replace"), raw, term == b"\a", direction, t))
        if len(buf) > 64:  # no terminator in sight: a line this long is garbage, not slcan
            out.append(Event("garbage", bytes(buf), f"GARBAGE {len(buf)} B without a CR", direction=direction, t=t))
            buf.clear()
        return out

    def flush(self, direction: str | None = None, t: float | None = None) -> list[Event]:
        buf = self._bufs.get(direction)
        if not buf:
            return []
        ev = Event("truncated", bytes(buf), f"TRUNCATED slcan line {bytes(buf)!r}", direction=direction, t=t)
        buf.clear()
        return [ev]

    def pending(self, direction: str | None = None) -> int:
        return len(self._bufs.get(direction, b""))

    def _line(self, line: str, raw: bytes, bel: bool, direction: str | None, t: float | None) -> Event:
        if bel:
            return Event("slcan", raw, "slcan: BEL (the adapter refused the command)" + (f" {line!r}" if line else ""),
                         direction=direction, t=t)
        msg = parse_slcan_frame(line)
        if msg is not None:
            msg.is_rx = direction == "device"
            ev = describe_can(msg)
            ev.raw, ev.direction, ev.t = raw, direction, t
            return ev
        if line[:1] in "tTrR" and line:
            return Event("malformed", raw, f"MALFORMED slcan frame line {line!r}", direction=direction, t=t)
        if line in ("z", "Z"):
            return Event("slcan", raw, "slcan: ack, frame sent on the bus", direction=direction, t=t)
        if not line:
            text = "slcan: OK" if direction == "device" else "slcan: empty line (flushes the adapter's input)"
            return Event("slcan", raw, text, direction=direction, t=t)
        what = SLCAN_COMMANDS.get(line[0], "") if direction != "device" else "reply"
        return Event("slcan", raw, f"slcan: {line!r}" + (f" ({what})" if what else ""), direction=direction, t=t)
