"""CanLink: the Link API over CAN (cal_robot.dbc), carried by python-can.

Channels: `virtual:NAME` (python-can `virtual`, one process), `slcan:/dev/pts/N` or any pyserial
URL such as `slcan:socket://127.0.0.1:5000` (a USB-CAN adapter speaking slcan). Without a prefix
a channel containing "/" is slcan, anything else virtual; `interface=` overrides. The tty rate
may be given python-can style (`/dev/ttyACM0@115200`) or as `baudrate=`.

Register access goes through REG_READ / REG_WRITE (4 bytes per frame; longer reads are split,
writes are split on field boundaries), so read_field / write_field / check_version work exactly
as on serial. send_setpoint is one SETPOINT frame with an 8-bit sequence counter; refusals come
back asynchronously as ERROR frames and are raised by the next send_setpoint (or at the end of
stream_setpoints): that channel is firmware_proto/can_stream.py. While open, a thread sends
HOST_HEARTBEAT every `heartbeat_s` (0 = never), which keeps the arm's watchdog fed. `log_path=`
records every frame both ways with python-can's Logger (`.log` = candump format, decodable with
`python -m cantools decode`).
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path

import can

from firmware_proto import can_codec as cc
from firmware_proto.can_link_parts import ArmHeartbeat, ArmStatus, split_channel
from firmware_proto.can_link_parts import check_id as _check_id
from firmware_proto.can_link_parts import field_chunks as _field_chunks
from firmware_proto.can_stream import STREAM_WINDOW, ArmChannel
from firmware_proto.control_table import table_for
from firmware_proto.link import (
    CorruptFrame,
    DeviceStatusError,
    Link,
    LinkError,
    LinkTimeout,
    PortError,
)
from firmware_proto.matching import Ledger, padded_read
from firmware_proto.packet import StatusError

# What names the request a response answers (the rest of the frame is the answer).
_RESPONSE_KEYS = {"REG_READ_RESP": ("ServoId", "Address", "Size"), "REG_WRITE_RESP": ("ServoId", "Address", "Size"),
                  "REBOOT_RESP": ("ServoId",)}
_RESPONSES = frozenset(_RESPONSE_KEYS)


def _rkey(resp: str, key: dict[str, int]) -> tuple:
    return resp, tuple(sorted(key.items()))


def _frame_key(f: cc.CanFrame) -> tuple:
    return _rkey(f.name, {k: f.signals[k] for k in _RESPONSE_KEYS[f.name]})


class _Rx(can.Listener):
    """Runs in python-can's Notifier thread; hands frames to the link."""

    def __init__(self, link: CanLink) -> None:
        self.link = link

    def on_message_received(self, msg: can.Message) -> None:
        self.link._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self.link._on_rx_error(exc)


class CanLink(ArmChannel, Link):
    """The Link API over CAN. Options beyond Link's: interface, node, bitrate, baudrate, heartbeat_s, log_path."""

    def __init__(self, channel: str, *, interface: str | None = None, node: int = cc.DEFAULT_NODE,
                 bitrate: int = 1_000_000, baudrate: int | None = None,
                 heartbeat_s: float = cc.HOST_HEARTBEAT_PERIOD_S, log_path: str | Path | None = None,
                 **options) -> None:
        super().__init__(channel, **options)
        self.interface, self.can_channel = split_channel(channel, interface)
        if not 1 <= node <= cc.MAX_NODE:
            raise ValueError(f"CAN node id {node} out of range 1..{cc.MAX_NODE}")
        if heartbeat_s < 0:
            raise ValueError("heartbeat_s must be >= 0 (0 disables the host heartbeat)")
        self.node = node
        self.bitrate = bitrate
        self.baudrate = baudrate
        self.heartbeat_s = heartbeat_s
        self.log_path = Path(log_path) if log_path else None
        # candump logs name the interface with one token: the virtual bus name, or slcan0 for an adapter.
        self.log_channel = "slcan0" if self.interface == "slcan" else re.sub(r"\W", "_", self.can_channel)
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._logger: can.Listener | None = None
        self._send_lock = threading.Lock()
        self._log_lock = threading.Lock()
        self._cv = threading.Condition()
        self._responses: deque[cc.CanFrame] = deque(maxlen=64)
        self._errors: deque[cc.CanFrame] = deque(maxlen=256)  # every ERROR frame, for the caller to inspect
        self._refused: deque[cc.CanFrame] = deque(maxlen=64)  # setpoint refusals not yet raised
        self._status: ArmStatus | None = None
        self._heartbeat: ArmHeartbeat | None = None
        self._rx_error: Exception | None = None
        self._bad_frames = 0
        self._seq = 0
        self._last_sent: tuple[int, float] | None = None  # (seq, monotonic send time) of the latest setpoint
        self._last_goals: tuple[str, dict[str, int]] | None = None  # its frame name and goals
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._owed = Ledger()  # response keys that an earlier request may still be answered with
        self.retries_used = 0
        self.fences = 0
        self.frames_sent = 0
        self.frames_received = 0

    # ---- transport -------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._bus is not None

    def open(self) -> None:
        if self.is_open:
            return
        kwargs: dict = {"interface": self.interface, "channel": self.can_channel}
        if self.interface == "slcan":
            # python-can sleeps 2 s after opening the tty unless told otherwise, and never reads the
            # adapter's replies to C / S8 / O; our adapters (and real ones) are ready at once.
            kwargs.update(bitrate=self.bitrate, sleep_after_open=0)
            if self.baudrate is not None and "@" not in self.can_channel:
                kwargs["tty_baudrate"] = self.baudrate
        else:
            kwargs["receive_own_messages"] = False
        try:
            bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError) as e:
            raise PortError(f"cannot open CAN channel '{self.channel}' ({self.interface}): {e}; "
                            "check the adapter path / URL and that no other program holds it") from None
        self._bus = bus
        self._rx_error = None
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._logger = can.Logger(self.log_path)
        self._notifier = can.Notifier(bus, [_Rx(self)], timeout=0.05)
        if self.heartbeat_s > 0:
            self._hb_stop.clear()
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="can-host-heartbeat", daemon=True)
            self._hb_thread.start()

    def close(self) -> None:
        if self._bus is None:
            return
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2)
            self._hb_thread = None
        try:
            if self._notifier is not None:
                self._notifier.stop(timeout=2)
            if self._logger is not None:
                with self._log_lock:
                    self._logger.stop()
        finally:
            bus, self._bus, self._notifier, self._logger = self._bus, None, None, None
            with contextlib.suppress(can.CanError, OSError):  # the adapter vanished; nothing left to close
                bus.shutdown()

    def longest_silence_s(self) -> float:
        """The heartbeat thread talks whatever the requests do."""
        return self.heartbeat_s if self.heartbeat_s > 0 else super().longest_silence_s()

    def _heartbeat_loop(self) -> None:
        counter = 0
        while not self._hb_stop.wait(self.heartbeat_s):
            try:
                self._send("HOST_HEARTBEAT", {"Counter": counter})
            except LinkError:
                return
            counter = (counter + 1) % 256

    def _send(self, name: str, signals: dict[str, int], node: int | None = None) -> None:
        msg = cc.encode(name, signals, node=self.node if node is None else node)
        with self._send_lock:
            if self._bus is None:
                raise PortError(f"CAN link '{self.channel}' is not open; call open() or use open_link()")
            if self._rx_error is not None:
                raise PortError(f"CAN link '{self.channel}' failed: {self._rx_error}; is the adapter still connected?")
            msg.timestamp, msg.is_rx = time.time(), False
            self._log(msg)  # before sending, so the log keeps request-before-answer order
            try:
                self._bus.send(msg, timeout=max(self.timeout_s, 0.5))
            except (can.CanError, OSError) as e:
                raise PortError(f"send on CAN '{self.channel}' failed: {e}; is the adapter still connected?") from None
            self.frames_sent += 1

    def _log(self, msg: can.Message) -> None:
        # Both directions write one file: the send path and the Notifier thread share a lock.
        if self._logger is not None:
            msg.channel = self.log_channel
            with self._log_lock:
                self._logger(msg)

    # ---- receive (Notifier thread) ------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        self._log(msg)
        try:
            f = cc.decode(msg)
        except cc.CanCodecError:
            if cc.node_of(msg.arbitration_id) == self.node:
                with self._cv:
                    self._bad_frames += 1
                    self._cv.notify_all()
            return
        if f.node != self.node or f.name not in cc.ARM_MESSAGES:
            return  # another arm, or another host's request
        now = time.monotonic()
        s = f.signals
        with self._cv:
            self.frames_received += 1
            if f.name in _RESPONSES:
                self._responses.append(f)
            elif f.name == "STATUS":
                self._status = ArmStatus((s["ShoulderPos"], s["ElbowPos"], s["PenPos"]),
                                         (bool(s["ShoulderMoving"]), bool(s["ElbowMoving"]), bool(s["PenMoving"])),
                                         bool(s["TorqueOn"]), bool(s["EstopActive"]), s["SeqEcho"], now)
            elif f.name == "DEVICE_HEARTBEAT":
                self._heartbeat = ArmHeartbeat(s["Counter"], cc.ArmState(s["State"]), s["StatusWord"],
                                               s["SeqGaps"], s["WatchdogTimeout"], now)
            elif f.name == "ERROR":
                self._errors.append(f)
                if s["Kind"] in (cc.ErrorKind.SETPOINT_REFUSED, cc.ErrorKind.ESTOP_ACTIVE):
                    self._refused.append(f)
            self._cv.notify_all()

    def _on_rx_error(self, exc: Exception) -> None:
        with self._cv:
            self._rx_error = exc
            self._cv.notify_all()

    def _wait_for(self, pick: Callable[[], object], timeout_s: float) -> object:
        """Wait (holding nothing) until `pick()` under the lock returns something truthy."""
        with self._cv:
            got = self._cv.wait_for(lambda: pick() or self._rx_error is not None, timeout_s)
            if self._rx_error is not None:
                raise PortError(f"CAN link '{self.channel}' failed: {self._rx_error}; is the adapter still connected?")
            return got

    # ---- request / response ----------------------------------------------------------------
    def _request(self, name: str, signals: dict[str, int], resp: str, key: dict[str, int], what: str) -> dict[str, int]:
        """Send, wait for the matching response; retry with exponential backoff; raise typed errors.

        A response names its servo, address and size, so it is the answer to this request unless an
        earlier request of the same key may still be answered late: then the line is fenced first."""
        rkey = _rkey(resp, key)

        def match() -> cc.CanFrame | None:
            for f in self._responses:
                if _frame_key(f) == rkey:
                    self._responses.remove(f)
                    return f
            return None

        if self._owed.owes(rkey):
            self._fence(rkey, what)
        with self._cv:
            self._drop_stale()
            bad_before = self._bad_frames
        frame = None
        sent = 0
        for attempt in range(self.retries + 1):
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff(attempt))
            self._send(name, signals)
            sent += 1
            got = self._wait_for(match, self.attempt_timeout(attempt))
            if got:
                frame = got
                break
        self._owed.expect(rkey, sent - (frame is not None))  # a copy not answered yet may be answered later
        if frame is None:
            raise self._silence(what, resp, bad_before)
        assert isinstance(frame, cc.CanFrame)
        err = frame.signals["Error"]
        dev_id = frame.signals["ServoId"]
        self.alerts[dev_id] = bool(err & 0x80)
        if err & 0x7F:
            raise DeviceStatusError(dev_id, err, what)
        return frame.signals

    def _drop_stale(self) -> None:
        """Forget responses nobody waits for (under the lock), counting them off the ledger."""
        for f in self._responses:
            self._owed.arrived(_frame_key(f))
        self._responses.clear()

    def _fence(self, avoid: tuple, what: str) -> None:
        """Wait out late responses: the arm answers in order, so once the response to a read nobody else
        is waiting for arrived, every response to an earlier request has arrived or is lost."""
        keys: dict[tuple, int] = {}
        with self._cv:
            bad_before = self._bad_frames

        def answered() -> tuple | None:
            for idx, f in enumerate(self._responses):
                k = _frame_key(f)
                if k in keys:
                    for _ in range(idx + 1):
                        self._responses.popleft()
                    return k
            return None

        for attempt in range(self.retries + 1):
            key = next(k for a in range(8) for n in range(1, cc.REG_MAX_SIZE + 1)
                       if (k := _rkey("REG_READ_RESP", {"ServoId": self.bridge_id, "Address": a, "Size": n})) != avoid
                       and not self._owed.owes(k) and k not in keys)
            keys[key] = attempt
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff(attempt))
            self._send("REG_READ_REQ", dict(key[1]))
            got = self._wait_for(answered, self.attempt_timeout(attempt))
            if got:
                self._owed.fenced(k for k, a in keys.items() if a > keys[got])
                self.fences += 1
                return
        for k in keys:
            self._owed.expect(k)
        raise self._silence(f"{what} (waiting out late responses first)", "REG_READ_RESP", bad_before)

    def _silence(self, what: str, resp: str, bad_before: int) -> LinkError:
        if self._bad_frames > bad_before:
            return CorruptFrame(f"{what}: only malformed CAN frames from node {self.node} on '{self.channel}' "
                                f"after {self.retries + 1} attempts; check the DBC version on both ends")
        return LinkTimeout(f"{what}: no {resp} from node {self.node} on '{self.channel}' after {self.timeout_text()}; "
                           "check power, node id, bitrate and the adapter")

    def _read_chunk(self, dev_id: int, addr: int, size: int) -> bytes:
        # grown by a byte or shifted into a key nobody still owes, when it fits a frame (else fenced)
        def free(n: int) -> bool:
            return n <= cc.REG_MAX_SIZE and not any(
                self._owed.owes(_rkey("REG_READ_RESP", {"ServoId": dev_id, "Address": a, "Size": n}))
                for a in (addr, addr - (n - size)))

        a, n, skip = padded_read(free, addr, size, table_for(dev_id, self.bridge_id).size) or (addr, size, 0)
        key = {"ServoId": dev_id, "Address": a, "Size": n}
        s = self._request("REG_READ_REQ", key, "REG_READ_RESP", key, f"read {size} bytes at {addr} from id {dev_id}")
        return cc.bytes_le(s["Value"], n)[skip:skip + size]

    def _write_chunk(self, dev_id: int, addr: int, data: bytes) -> None:
        key = {"ServoId": dev_id, "Address": addr, "Size": len(data)}
        self._request("REG_WRITE_REQ", {**key, "Value": cc.value_le(data)}, "REG_WRITE_RESP", key,
                      f"write {len(data)} bytes at {addr} to id {dev_id}")

    # ---- Link API --------------------------------------------------------------------------
    def ping(self, dev_id: int) -> int:
        """Model number of `dev_id` (a REG_READ of address 0, 2 bytes)."""
        return int.from_bytes(self.read(dev_id, 0, 2), "little")

    def read(self, dev_id: int, addr: int, size: int) -> bytes:
        _check_id(dev_id)
        if size < 1:
            raise ValueError(f"read size must be >= 1, got {size}")
        out = bytearray()
        for a in range(addr, addr + size, cc.REG_MAX_SIZE):
            out += self._read_chunk(dev_id, a, min(cc.REG_MAX_SIZE, addr + size - a))
        return bytes(out)

    def write(self, dev_id: int, addr: int, data: bytes) -> None:
        _check_id(dev_id)
        data = bytes(data)
        if not data:
            raise ValueError("write needs at least one byte")
        for a, chunk in _field_chunks(table_for(dev_id, self.bridge_id), addr, data):
            self._write_chunk(dev_id, a, chunk)

    def sync_write(self, addr: int, size: int, data: dict[int, bytes]) -> None:
        for dev_id, d in data.items():
            if len(d) != size:
                raise ValueError(f"sync_write data for id {dev_id} has {len(d)} bytes, expected {size}")
            self.write(dev_id, addr, d)

    def sync_read(self, addr: int, size: int, ids: Iterable[int]) -> dict[int, bytes]:
        return {i: self.read(i, addr, size) for i in ids}

    def reboot(self, dev_id: int) -> None:
        _check_id(dev_id)
        self._request("REBOOT_REQ", {"ServoId": dev_id}, "REBOOT_RESP", {"ServoId": dev_id}, f"reboot id {dev_id}")


__all__ = ["STREAM_WINDOW", "ArmHeartbeat", "ArmStatus", "CanLink", "StatusError", "split_channel"]
