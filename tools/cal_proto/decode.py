"""cal-proto decode: Protocol 2.0 byte streams (hex, captures, sniff logs, spy logs) and CAN logs -> Events.

Framing is the device's own (`firmware_proto.stream.StreamDecoder`): its hooks hand this module every
accepted frame, every rejected candidate and every garbage byte, in order and with their bytes, so the
tool shows exactly what the device made of the same bytes.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

import can

from firmware_proto.control_table import DEFAULT_BRIDGE_ID
from firmware_proto.packet import MAX_LENGTH, Packet, PacketError, decode_frame
from firmware_proto.stream import DecodeError, StreamDecoder

from .can_words import SlcanDecoder, describe_can, parse_can_text
from .errors import ToolError
from .sniff_log import jsonl_records
from .words import Event, PacketDescriber, id_label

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


class Decoder:
    """Bytes -> Events for one or two directions sharing request context (sniff uses one per link)."""

    def __init__(self, bridge_id: int = DEFAULT_BRIDGE_ID) -> None:
        self._scanners: dict[str | None, FrameScanner] = {}
        self.describer = PacketDescriber(bridge_id)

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
    dec, sl = Decoder(), SlcanDecoder()
    for n, rec in jsonl_records(path, ""):
        if rec.get("type") != "bytes":
            continue
        try:
            raw = bytes.fromhex(rec["hex"])
        except (KeyError, TypeError, ValueError):
            raise ToolError(f"{path}:{n} is not a cal-proto sniff record (a bytes record needs hex)") from None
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

