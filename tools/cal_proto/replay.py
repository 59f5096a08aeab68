"""cal-proto replay: resend the host side of a recorded session with its timing, to reproduce a bug.

A `.jsonl` sniff log carries the raw host bytes (serial Protocol 2.0, or slcan lines) with their
times; they go to --port unchanged. A python-can log (.log/.asc/.blf) carries CAN frames; the
ones the host transmitted (not `is_rx`) go out on --can-interface/--can-channel. While it plays,
the device's answers are decoded and printed, and at the end compared with the recorded ones.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import can
import serial

from firmware_proto.link_can import split_channel
from firmware_proto.packet import Status

from .access import link_target
from .can_words import HeartbeatFilter, SlcanDecoder, describe_can
from .decode import Decoder, print_events
from .errors import ToolError
from .ports import open_serial
from .sniff import CAN_LOG_SUFFIXES, can_reply_key, serial_reply_key
from .sniff_log import jsonl_records
from .words import Event

DRAIN_S = 0.3  # how long to keep listening for replies after the last resent byte


@dataclass
class Recorded:
    transport: str  # "serial" | "slcan" | "can"
    host: list[tuple[float, bytes]]  # serial/slcan: (t, bytes) chunks the host sent
    device: list[tuple[float, bytes]]
    can_host: list[can.Message]
    can_device: list[can.Message]


def load_log(path_text: str) -> Recorded:
    path = Path(path_text)
    if not path.is_file():
        raise ToolError(f"replay: no such log {path_text}")
    suffix = path.suffix.lower()
    if suffix in CAN_LOG_SUFFIXES:
        try:
            msgs = list(can.LogReader(str(path)))
        except Exception as e:  # python-can readers raise assorted types on bad files
            raise ToolError(f"replay: cannot read {path_text} as a CAN {suffix} log ({e})") from None
        return Recorded("can", [], [], [m for m in msgs if not m.is_rx], [m for m in msgs if m.is_rx])
    return _load_jsonl(path, path_text)


def _load_jsonl(path: Path, path_text: str) -> Recorded:
    rec = Recorded("serial", [], [], [], [])
    seen_header = False
    for n, r in jsonl_records(path, "replay: "):
        try:
            if r.get("type") == "header":
                seen_header = True
                rec.transport = r.get("transport", "serial")
            elif r.get("type") == "bytes":
                item = (float(r["t"]), bytes.fromhex(r["hex"]))
                (rec.host if r["dir"] == "host" else rec.device).append(item)
        except (KeyError, ValueError, TypeError, AttributeError):
            raise ToolError(f"replay: {path_text}:{n} is not a cal-proto sniff record") from None
    if not seen_header:
        raise ToolError(f"replay: {path_text} has no cal-proto sniff header; record it with `cal-proto sniff --log`")
    if not rec.host:
        raise ToolError(f"replay: {path_text} holds no host-side bytes to resend")
    return rec


def _error_code(ev: Event) -> int | None:
    """The status error number a reply carries (serial STATUS, CAN *_RESP.Error / ERROR.ErrorBits), else None."""
    if isinstance(ev.packet, Status):
        return ev.packet.error & 0x7F
    f = ev.can_frame()
    if f is None:
        return None
    if "Error" in f.signals:
        return f.signals["Error"] & 0x7F
    return f.signals["ErrorBits"] & 0x7F if f.name == "ERROR" else None


def _error_replies(events: list[Event], reply_key) -> Counter:
    """How many replies carried each status error number (0 = ok). Only the events counted as replies
    (well-formed, answering a request), so the two totals printed never disagree."""
    return Counter(c for c in (_error_code(e) for e in events if e.ok and reply_key(e) is not None) if c is not None)


def _show(events: list[Event], quiet: bool) -> None:
    if quiet or not events:
        return
    with contextlib.suppress(BrokenPipeError, ValueError):  # a closed stdout (| head) must not kill the replay
        print_events(events, with_hex=False)
        sys.stdout.flush()


def _pace(t_rel: float, start: float, speed: float) -> None:
    delay = start + t_rel / speed - time.monotonic()
    if delay > 0:
        time.sleep(delay)


def replay_bytes(rec: Recorded, port: serial.SerialBase, speed: float, quiet: bool) -> tuple[list[Event], int]:
    decoder = SlcanDecoder() if rec.transport == "slcan" else Decoder()
    got: list[Event] = []
    stop = threading.Event()
    lock = threading.Lock()
    failure: list[str] = []
    t_start = time.monotonic()

    def reader() -> None:
        while not stop.is_set():
            try:
                data = port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError, TypeError) as e:
                failure.append(f"replay: the port went away while playing ({e})")
                return
            if data:
                evs = decoder.feed(data, "device", time.monotonic() - t_start)
                with lock:
                    got.extend(evs)
                    _show(evs, quiet)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    t0 = rec.host[0][0]
    sent = 0
    try:
        for t, data in rec.host:
            _pace(t - t0, t_start, speed)
            if failure:
                break
            with lock:  # the host bytes go through the same decoder so replies get their field names
                evs = decoder.feed(data, "host", time.monotonic() - t_start)
                _show(evs, quiet)
            try:
                port.write(data)
            except (serial.SerialException, OSError) as e:
                raise ToolError(f"replay: write to the port failed ({e}); is the device still there?") from None
            sent += len(data)
        time.sleep(DRAIN_S)
    finally:
        stop.set()
        th.join(timeout=1.0)
    if failure:
        raise ToolError(failure[0])
    with lock:
        got.extend(decoder.flush("device", time.monotonic() - t_start))
    return got, sent


class _Collect(can.Listener):
    """Device frames as they arrive (a Notifier thread), so their times are arrival times."""

    def __init__(self, t_start: float, quiet: bool) -> None:
        self.t_start, self.quiet = t_start, quiet
        self.events: list[Event] = []
        self.hb = HeartbeatFilter()

    def on_message_received(self, msg: can.Message) -> None:
        ev = describe_can(msg)
        ev.direction, ev.t = "device", time.monotonic() - self.t_start
        self.events.append(ev)
        if not self.hb.repeats(ev):
            _show([ev], self.quiet)


def replay_can(rec: Recorded, bus: can.BusABC, speed: float, quiet: bool) -> tuple[list[Event], int]:
    t_start = time.monotonic()
    sink = _Collect(t_start, quiet)
    notifier = can.Notifier(bus, [sink], timeout=0.02)
    try:
        t0 = rec.can_host[0].timestamp
        for m in rec.can_host:
            _pace(m.timestamp - t0, t_start, speed)
            out = can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id, data=m.data,
                              is_remote_frame=m.is_remote_frame, dlc=m.dlc)
            ev = describe_can(out)
            ev.direction, ev.t = "host", time.monotonic() - t_start
            _show([ev], quiet)
            try:
                bus.send(out)
            except can.CanError as e:
                raise ToolError(f"replay: CAN send failed ({e})") from None
        time.sleep(DRAIN_S)
    finally:
        notifier.stop()
    return list(sink.events), len(rec.can_host)


def _recorded_device_events(rec: Recorded) -> list[Event]:
    if rec.transport == "can":
        return [describe_can(m) for m in rec.can_device]
    dec = SlcanDecoder() if rec.transport == "slcan" else Decoder()
    evs: list[Event] = []
    for t, data in rec.device:
        evs += dec.feed(data, "device", t)
    return evs + dec.flush("device")


def _link(args: argparse.Namespace, want: str, hint: str) -> tuple[str, dict]:
    """The channel and options of the one link given, which must be of the `want` backend."""
    try:
        backend, channel, opts = link_target(args)
    except ToolError:
        raise ToolError(f"replay of this log needs {hint}") from None
    if backend != want:
        raise ToolError(f"replay of this log needs {hint}, not a {backend} link")
    return channel, opts


def cmd_replay(args: argparse.Namespace) -> int:
    rec = load_log(args.log)
    if rec.transport == "can":
        channel, opts = _link(args, "can", "--can-channel (a python-can log is replayed on CAN)")
        if not rec.can_host:
            raise ToolError(f"replay: {args.log} holds no host-transmitted CAN frames (all are is_rx)")
        try:
            interface, bus_channel = split_channel(channel, opts.get("interface"))
        except ValueError as e:
            raise ToolError(f"replay: {e}") from None
        kwargs = {"bitrate": opts["bitrate"]} if "bitrate" in opts else {}
        if interface == "slcan":
            kwargs["sleep_after_open"] = 0
        try:
            bus = can.Bus(interface=interface, channel=bus_channel, **kwargs)
        except (can.CanError, OSError, ValueError, serial.SerialException) as e:
            raise ToolError(f"replay: cannot open CAN {interface} channel {bus_channel} ({e})") from None
        try:
            got, sent = replay_can(rec, bus, args.speed, args.quiet)
        finally:
            with contextlib.suppress(Exception):
                bus.shutdown()
        what = f"{sent} CAN frames"
    else:
        channel, opts = _link(args, "serial", "--port (the device, or its slcan adapter's port)")
        port = open_serial(channel, opts.get("baudrate", args.baud))
        try:
            got, sent = replay_bytes(rec, port, args.speed, args.quiet)
        finally:
            with contextlib.suppress(OSError, serial.SerialException):
                port.close()
        what = f"{sent} bytes ({len(rec.host)} chunks)"
    recorded = _recorded_device_events(rec)
    reply_key = serial_reply_key if rec.transport == "serial" else can_reply_key
    now_n = sum(1 for e in got if e.ok and reply_key(e) is not None)
    was_n = sum(1 for e in recorded if e.ok and reply_key(e) is not None)
    err_now, err_was = _error_replies(got, reply_key), _error_replies(recorded, reply_key)
    print(f"-- replayed {what} at speed x{args.speed:g}; the device sent {now_n} replies (recorded: {was_n}); "
          f"{sum(1 for e in got if not e.ok and e.kind != 'slcan')} corrupt")
    if was_n and not now_n:
        raise ToolError(f"replay: the device sent no replies to {what} (the recording had {was_n}); "
                        "is the port the arm, and is it powered?")
    if err_now != err_was:
        print(f"-- replies differ from the recording: status error numbers now {dict(err_now)}, "
              f"recorded {dict(err_was)}")
    else:
        print(f"-- reply status error numbers match the recording: {dict(err_now)}")
    sys.stdout.flush()
    return 0
