"""cal-proto sniff: a transparent man-in-the-middle between a host program and the device.

The host opens the pty we make (symlinked at --host-side) as if it were the arm's port; every byte
is forwarded unchanged to --device and back, so the host cannot tell, except for the small delay.
Both directions are decoded as they pass: frames with timestamps, request -> reply latency (as seen
at the sniffer), retries (a request resent while the first is unanswered), CRC errors and garbage.
`--log x.jsonl` records the raw bytes with their times (replayable with `cal-proto replay`);
with `--can` (slcan on both sides) `--log x.log|.asc|.blf` writes the CAN frames with python-can.
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import signal
import statistics
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TextIO

import serial

from firmware_proto.packet import BROADCAST_ID, BulkRead, BulkWrite, FastSyncRead, Status, SyncRead, SyncWrite

from .can_words import HeartbeatFilter, SlcanDecoder
from .decode import Decoder
from .errors import ToolError
from .ports import HostPty, open_serial
from .sniff_log import CanLog, JsonlLog
from .words import Event

IDLE_FLUSH_S = 0.1  # a partial frame that sees no new byte for this long is reported as truncated
RETRY_WINDOW_S = 0.5  # the same request resent unanswered within this is a retry; later, a new request
CAN_LOG_SUFFIXES = (".log", ".asc", ".blf")
# ------------------------------------------------------------------ request/reply bookkeeping


def serial_request_keys(ev: Event) -> list[tuple]:
    """Keys of the replies a host packet expects (none for writes without replies and broadcasts)."""
    p = ev.packet
    if p is None or isinstance(p, (Status, SyncWrite, BulkWrite)):
        return []
    if isinstance(p, FastSyncRead):
        return [("id", BROADCAST_ID)]  # one combined reply from the broadcast id
    if isinstance(p, SyncRead):
        return [("id", i) for i in p.ids]
    if isinstance(p, BulkRead):
        return [("id", i) for i, _, _ in p.items]
    if p.id == BROADCAST_ID:
        return []
    return [("id", p.id)]


def serial_reply_key(ev: Event) -> tuple | None:
    return ("id", ev.packet.id) if isinstance(ev.packet, Status) else None


_CAN_PAIRS = {"REG_READ_REQ": "reg_read", "REG_WRITE_REQ": "reg_write", "REBOOT_REQ": "reboot"}
_CAN_REPLIES = {"REG_READ_RESP": "reg_read", "REG_WRITE_RESP": "reg_write", "REBOOT_RESP": "reboot"}


def can_request_keys(ev: Event) -> list[tuple]:
    f = ev.can_frame()
    if f is None:
        return []
    if f.name in _CAN_PAIRS:
        return [(_CAN_PAIRS[f.name], f.signals["ServoId"])]
    if f.name in ("SETPOINT", "PEN"):
        return [("seq", f.signals["Seq"])]
    return []


def can_reply_key(ev: Event) -> tuple | None:
    f = ev.can_frame()
    if f is None:
        return None
    if f.name in _CAN_REPLIES:
        return (_CAN_REPLIES[f.name], f.signals["ServoId"])
    if f.name == "STATUS":
        return ("seq", f.signals["SeqEcho"])
    if f.name == "ERROR" and f.signals["Seq"]:
        return ("seq", f.signals["Seq"])
    return None


@dataclass
class Tracker:
    """Pairs requests with replies; counts retries, unanswered requests and latency."""

    request_keys: Callable[[Event], list[tuple]]
    reply_key: Callable[[Event], tuple | None]
    pending: dict[tuple, tuple[float, bytes, int]] = field(default_factory=dict)  # key -> (t, raw, tries)
    latencies: list[float] = field(default_factory=list)
    retries: int = 0
    unanswered: int = 0

    def note(self, ev: Event) -> str:
        """Record one event; -> an annotation for its line ('' if none)."""
        if ev.direction == "host":
            notes = []
            for key in self.request_keys(ev):
                old = self.pending.get(key)
                if old is not None and old[1] == ev.raw and ev.t - old[0] <= RETRY_WINDOW_S:
                    self.retries += 1
                    self.pending[key] = (ev.t, ev.raw, old[2] + 1)
                    notes.append(f"RETRY #{old[2]} (no reply after {1000 * (ev.t - old[0]):.1f} ms)")
                    continue
                if old is not None:
                    self.unanswered += 1
                self.pending[key] = (ev.t, ev.raw, 1)
            return "  <- " + "; ".join(notes) if notes else ""
        key = self.reply_key(ev)
        if key is None or key not in self.pending:
            return ""
        t0, _, _ = self.pending.pop(key)
        dt = ev.t - t0
        self.latencies.append(dt)
        return f"  (+{1000 * dt:.2f} ms)"

    def finish(self) -> None:
        self.unanswered += len(self.pending)
        self.pending.clear()


# ------------------------------------------------------------------ the sniffer


class Sniffer:
    def __init__(self, host: HostPty, device: serial.SerialBase, *, can_mode: bool, out: TextIO,
                 quiet: bool = False, show_hex: bool = False, jsonl: JsonlLog | None = None,
                 can_log: CanLog | None = None) -> None:
        self.host, self.device, self.out = host, device, out
        self.can_mode, self.quiet, self.show_hex = can_mode, quiet, show_hex
        self.jsonl, self.can_log = jsonl, can_log
        self.decoder = SlcanDecoder() if can_mode else Decoder()
        self.heartbeats = HeartbeatFilter()
        self.tracker = (Tracker(can_request_keys, can_reply_key) if can_mode
                        else Tracker(serial_request_keys, serial_reply_key))
        self.counts = {"host": 0, "device": 0}
        self.bad = {"bad_crc": 0, "garbage_bytes": 0, "corrupt": 0}
        self.bytes = {"host": 0, "device": 0}
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self.failure: str | None = None
        self.t0 = time.monotonic()
        self.wall0 = time.time()

    # forwarding threads: they only move bytes and timestamp them; decoding happens in the caller
    def _host_to_device(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.host.read(0.05)
                if data:
                    # queued before forwarding, so a reply can never be queued ahead of its request
                    self._q.put(("host", time.monotonic() - self.t0, data))
                    self.device.write(data)
            except (OSError, serial.SerialException) as e:
                self._fail(f"forwarding host -> device failed: {e}")
                return

    def _device_to_host(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.device.read(max(1, self.device.in_waiting))
                if data:
                    self._q.put(("device", time.monotonic() - self.t0, data))
                    self.host.write(data)
            except (OSError, serial.SerialException, TypeError) as e:
                self._fail(f"the device port went away ({e}); was the emulator stopped or the cable pulled?")
                return

    def request_stop(self) -> None:
        """End `run` after the bytes already read are decoded (safe to call from a signal handler)."""
        self._stop.set()

    def _fail(self, why: str) -> None:
        if not self._stop.is_set():
            self.failure = why
            self._stop.set()

    def run(self, duration: float | None = None) -> None:
        threads = [threading.Thread(target=f, daemon=True, name=f.__name__)
                   for f in (self._host_to_device, self._device_to_host)]
        for th in threads:
            th.start()
        last = {"host": 0.0, "device": 0.0}
        try:
            while not self._stop.is_set():
                if duration is not None and time.monotonic() - self.t0 >= duration:
                    break
                try:
                    d, t, data = self._q.get(timeout=0.05)
                except queue.Empty:
                    now = time.monotonic() - self.t0
                    for dd in ("host", "device"):
                        if self.decoder.pending(dd) and now - last[dd] > IDLE_FLUSH_S:
                            self._emit(self.decoder.flush(dd, now))
                    continue
                last[d] = t
                self._take(d, t, data)
        finally:
            self._stop.set()
            for th in threads:
                th.join(timeout=1.0)
            while not self._q.empty():  # bytes read before the stop still count
                self._take(*self._q.get_nowait())
            for dd in ("host", "device"):
                self._emit(self.decoder.flush(dd, time.monotonic() - self.t0))
            self.tracker.finish()

    def _take(self, d: str, t: float, data: bytes) -> None:
        """Bytes that passed in direction d at time t: count, log, decode, print."""
        self.bytes[d] += len(data)
        if self.jsonl:
            self.jsonl.write({"type": "bytes", "t": round(t, 6), "dir": d,
                              "transport": "slcan" if self.can_mode else "serial", "hex": data.hex()})
        self._emit(self.decoder.feed(data, d, t))

    def _emit(self, events: list[Event]) -> None:
        for ev in events:
            d = ev.direction or "host"
            if ev.ok:
                if ev.packet is not None or ev.can_msg is not None:  # not slcan commands and acks
                    self.counts[d] += 1
            elif ev.kind == "garbage":
                self.bad["garbage_bytes"] += len(ev.raw)
            elif ev.kind == "bad_crc":
                self.bad["bad_crc"] += 1
            else:
                self.bad["corrupt"] += 1
            note = self.tracker.note(ev) if ev.ok else ""
            if self.can_log and ev.can_msg is not None:
                msg = ev.can_msg
                msg.timestamp = self.wall0 + (ev.t or 0.0)
                msg.is_rx = d == "device"
                msg.channel = "can0"
                self.can_log.write(msg)
            if self.jsonl:
                self.jsonl.write({"type": "frame", "t": round(ev.t or 0.0, 6), "dir": d, "kind": ev.kind,
                                  "text": ev.headline + note})
            chatter = (ev.kind == "slcan" and ev.raw in (b"\r", b"z\r", b"Z\r")) or self.heartbeats.repeats(ev)
            if not self.quiet and (self.show_hex or not chatter):
                arrow = "host->dev" if d == "host" else "dev->host"
                body = ev.text(with_hex=self.show_hex).replace("\n", "\n" + " " * 22)
                first, _, rest = body.partition("\n")
                self.out.write(f"{ev.t or 0.0:11.6f} {arrow}  {first}{note}" + (f"\n{rest}" if rest else "") + "\n")
                self.out.flush()

    def summary(self) -> dict:
        lat = sorted(self.tracker.latencies)
        s = {"frames_host_to_device": self.counts["host"], "frames_device_to_host": self.counts["device"],
             "bytes_host_to_device": self.bytes["host"], "bytes_device_to_host": self.bytes["device"],
             "replies_paired": len(lat), "retries": self.tracker.retries, "unanswered": self.tracker.unanswered,
             "crc_errors": self.bad["bad_crc"], "corrupt_frames": self.bad["corrupt"],
             "garbage_bytes": self.bad["garbage_bytes"]}
        if lat:
            s["latency_ms"] = {"min": round(1000 * lat[0], 3), "median": round(1000 * statistics.median(lat), 3),
                               "max": round(1000 * lat[-1], 3)}
        return s


def summary_text(s: dict) -> str:
    lat = s.get("latency_ms")
    lat_txt = f"latency min/median/max {lat['min']}/{lat['median']}/{lat['max']} ms" if lat else "no replies paired"
    return (f"-- {s['frames_host_to_device']} frames host->dev, {s['frames_device_to_host']} dev->host; "
            f"{s['replies_paired']} replies paired, {lat_txt}; {s['retries']} retries, {s['unanswered']} unanswered; "
            f"{s['crc_errors']} CRC errors, {s['corrupt_frames']} other corrupt, {s['garbage_bytes']} garbage bytes")


def _log_path(args: argparse.Namespace) -> Path | None:
    """--log checked before any port is touched: a known type for this transport, in a directory that exists."""
    if not args.log:
        return None
    log_path = Path(args.log)
    suffix = log_path.suffix.lower()
    if suffix in CAN_LOG_SUFFIXES and not args.can:
        raise ToolError(f"--log {args.log}: {suffix} is a python-can CAN log; use .jsonl, or sniff with --can")
    if suffix not in (".jsonl", *CAN_LOG_SUFFIXES):
        raise ToolError(f"--log {args.log}: unknown log type; use .jsonl" + (" / .log / .asc / .blf" if args.can
                                                                             else ""))
    if not log_path.parent.is_dir():
        raise ToolError(f"--log {args.log}: directory {log_path.parent} does not exist")
    return log_path


def cmd_sniff(args: argparse.Namespace) -> int:
    log_path = _log_path(args)
    device = open_serial(args.device, args.baud)
    host = None
    jsonl = can_log = None
    try:
        host = HostPty(args.host_side)
        header = {"tool": "cal-proto sniff", "transport": "slcan" if args.can else "serial", "device": args.device,
                  "host_side": host.path, "started": datetime.now(UTC).isoformat(timespec="milliseconds")}
        if log_path is not None:
            if log_path.suffix.lower() == ".jsonl":
                jsonl = JsonlLog(log_path, header)
            else:
                can_log = CanLog(log_path)
        sn = Sniffer(host, device, can_mode=args.can, out=sys.stdout, quiet=args.quiet, show_hex=args.hex,
                     jsonl=jsonl, can_log=can_log)
        print(f"host side: {host.path} (symlink {args.host_side}) <-> device {args.device}"
              + (" [slcan]" if args.can else ""), flush=True)
        # Ctrl-C / SIGTERM only ask the loop to stop: raised asynchronously, an interrupt could land between
        # taking bytes off the queue and decoding them, and the last reply would go missing from the log.
        prev = _on_stop_signals(lambda *_: sn.request_stop())
        try:
            sn.run(args.duration)
        finally:
            for sig, handler in prev.items():
                signal.signal(sig, handler)
        s = sn.summary()
        print(summary_text(s), flush=True)
        if jsonl:
            jsonl.write({"type": "summary", **s})
    finally:
        for closer in (jsonl, can_log, host):
            if closer is not None:
                with contextlib.suppress(OSError):
                    closer.close()
        with contextlib.suppress(OSError, serial.SerialException):
            device.close()
    if sn.failure:
        raise ToolError(sn.failure)
    return 0


def _on_stop_signals(handler) -> dict:
    """Install `handler` for SIGINT and SIGTERM (main thread only); returns the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
