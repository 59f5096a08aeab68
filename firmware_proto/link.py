"""Host side of the wire: the `Link` interface, its backend name table, typed errors, and SerialLink.

python-can style: `open_link("serial", "/dev/pts/5", timeout_s=0.1)` picks a backend by name
and returns an opened Link; every failure is a `LinkError` subclass with a one-line message that
says what to do. SerialLink speaks DYNAMIXEL Protocol 2.0 over any pyserial URL
(/dev/ttyUSB0, /dev/pts/N, socket://host:port, loop://, spy://...).
"""

from __future__ import annotations

import importlib
import termios
import time
from abc import ABC, abstractmethod
from collections.abc import Iterable
from types import TracebackType

from firmware_proto.control_table import DEFAULT_BRIDGE_ID, SERVO_TABLE, Field, table_for
from firmware_proto.packet import (
    BROADCAST_ID,
    BulkRead,
    Packet,
    Ping,
    Read,
    Reboot,
    Status,
    StatusError,
    SyncRead,
    SyncWrite,
    Write,
    encode,
)
from firmware_proto.stream import DecodeError, StreamDecoder

HOST_PROTOCOL_VERSION = 2  # the bridge table layout + Protocol 2.0 this host speaks
MIN_FIRMWARE_MAJOR = 3  # oldest bridge firmware major this host accepts
GOAL_POSITION = SERVO_TABLE["goal_position"]


class LinkError(Exception):
    """Base of every link failure."""


class PortError(LinkError):
    """The port/channel is missing, busy or not openable."""


class LinkTimeout(LinkError):
    """The device did not answer after all retries."""


class CorruptFrame(LinkError):
    """Only corrupt frames (bad CRC, truncated) came back after all retries."""


class DeviceStatusError(LinkError):
    """The device answered with a nonzero error code in its status packet."""

    def __init__(self, dev_id: int, error: int, what: str = "") -> None:
        self.id = dev_id
        self.error = error
        self.code = error & 0x7F
        self.alert = bool(error & 0x80)
        try:
            name = StatusError(self.code).name
        except ValueError:
            name = f"0x{self.code:02X}"
        super().__init__(f"device id {dev_id} rejected {what or 'the request'}: status error {name}"
                         + (" (hardware alert set)" if self.alert else ""))


class VersionMismatch(LinkError):
    """The device's protocol or firmware version is not one this host supports."""


class Link(ABC):
    """One connection to the arm. Subclasses implement the transport; field helpers live here."""

    def __init__(self, channel: str, *, timeout_s: float = 0.1, retries: int = 2, backoff_s: float = 0.005,
                 bridge_id: int = DEFAULT_BRIDGE_ID, servo_ids: tuple[int, int, int] = (1, 2, 3)) -> None:
        if timeout_s <= 0 or retries < 0 or backoff_s < 0:
            raise ValueError("timeout_s must be > 0, retries and backoff_s >= 0")
        self.channel = channel
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.bridge_id = bridge_id
        self.servo_ids = tuple(servo_ids)
        self.alerts: dict[int, bool] = {}  # id -> hardware alert bit of its latest status

    def attempt_timeout(self, attempt: int) -> float:
        """How long attempt `attempt` (0 = the first send) waits: the timeout, doubling per retry up to 8x.
        A device slower than the timeout is then answered by a retry instead of being sent ever more copies
        it must answer in turn (each late answer is waited out before the next request of its shape)."""
        return self.timeout_s * (1 << min(attempt, 3))

    def timeout_text(self) -> str:
        return f"{self.retries + 1} attempts (waiting {self.timeout_s:g} s, doubling per retry)"

    # transport ---------------------------------------------------------------------------
    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @property
    @abstractmethod
    def is_open(self) -> bool: ...

    def __enter__(self) -> Link:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # requests ----------------------------------------------------------------------------
    @abstractmethod
    def ping(self, dev_id: int) -> int: ...

    @abstractmethod
    def read(self, dev_id: int, addr: int, size: int) -> bytes: ...

    @abstractmethod
    def write(self, dev_id: int, addr: int, data: bytes) -> None: ...

    @abstractmethod
    def sync_write(self, addr: int, size: int, data: dict[int, bytes]) -> None: ...

    @abstractmethod
    def sync_read(self, addr: int, size: int, ids: Iterable[int]) -> dict[int, bytes]: ...

    @abstractmethod
    def send_setpoint(self, shoulder_ticks: int, elbow_ticks: int, pen_ticks: int) -> None: ...

    @abstractmethod
    def reboot(self, dev_id: int) -> None: ...

    @abstractmethod
    def estop(self) -> None: ...

    # built on the above --------------------------------------------------------------------
    def field(self, dev_id: int, name: str) -> Field:
        return table_for(dev_id, self.bridge_id)[name]

    def read_field(self, dev_id: int, name: str) -> int | str:
        f = self.field(dev_id, name)
        return f.decode(self.read(dev_id, f.address, f.size))

    def write_field(self, dev_id: int, name: str, value: int | str) -> None:
        f = self.field(dev_id, name)
        try:
            raw = f.encode(value)
        except (OverflowError, ValueError) as e:
            raise ValueError(f"{name}={value!r} does not fit its {f.size}-byte field: {e}") from None
        self.write(dev_id, f.address, raw)

    def stream_setpoints(self, setpoints: Iterable[tuple[int, int, int]], period_s: float) -> int:
        """Send each (shoulder, elbow, pen) tick triple on a fixed period; returns how many were sent."""
        n = 0
        t_next = time.perf_counter()
        for s, e, p in setpoints:
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self.send_setpoint(s, e, p)
            n += 1
            t_next += period_s
        return n

    def check_version(self, protocol_version: int = HOST_PROTOCOL_VERSION,
                      min_firmware_major: int = MIN_FIRMWARE_MAJOR) -> tuple[int, int]:
        """Refuse a bridge whose protocol_version differs or whose firmware major is older."""
        proto = int(self.read_field(self.bridge_id, "protocol_version"))
        fw = int(self.read_field(self.bridge_id, "firmware_version"))
        if proto != protocol_version:
            raise VersionMismatch(f"device speaks protocol version {proto}, this host speaks {protocol_version}; "
                                  "use a matching cal-robot release or reflash the bridge")
        if fw < min_firmware_major:
            raise VersionMismatch(f"bridge firmware {fw} is older than the required {min_firmware_major}; "
                                  "update the bridge firmware")
        return proto, fw


# ------------------------------------------------------------------------------------------ serial


class SerialLink(Link):
    """Protocol 2.0 over a pyserial URL. Default 1 Mbaud (ignored by ptys and sockets)."""

    def __init__(self, channel: str, *, baudrate: int = 1_000_000, **options) -> None:
        super().__init__(channel, **options)
        self.baudrate = baudrate
        self._ser = None
        self._dec = StreamDecoder()
        self._pending: set[tuple[int, int]] = set()  # (id, parameter count) of replies that may still arrive
        self.retries_used = 0  # total extra attempts over the link's life (diagnostics)
        self.stale_replies = 0  # replies dropped because they answered no request being waited for
        self.fences = 0

    @property
    def is_open(self) -> bool:
        return self._ser is not None and self._ser.is_open

    def open(self) -> None:
        if self.is_open:
            return
        import serial  # pyserial; imported here so firmware_proto's pure parts need no I/O library

        kwargs = {"baudrate": self.baudrate, "timeout": self.timeout_s, "write_timeout": max(self.timeout_s, 1.0)}
        if "://" not in self.channel:
            kwargs["exclusive"] = True  # a second opener gets a clear "busy" instead of interleaved bytes
        try:
            self._ser = serial.serial_for_url(self.channel, **kwargs)
        except (serial.SerialException, OSError, ValueError) as e:
            raise PortError(f"cannot open serial port '{self.channel}' (missing, busy or no permission): {e}; "
                            "check the path / URL and that no other program holds it") from None
        self._dec = StreamDecoder()

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None

    def _port(self):
        if not self.is_open:
            raise PortError(f"serial link '{self.channel}' is not open; call open() or use open_link()")
        return self._ser

    def _send(self, pkt: Packet) -> None:
        import serial

        try:
            self._port().write(encode(pkt))
        except (serial.SerialException, OSError, termios.error) as e:
            raise PortError(f"write to '{self.channel}' failed: {e}; is the device still connected?") from None

    def _collect(self, shapes: dict[int, frozenset[int]], deadline: float,
                 fences: dict[int, int] | None = None) -> dict[int, Status]:
        """Read status packets until one of the expected shape came from each id in `shapes` (id -> the
        parameter counts its answer may have), or the deadline passed. A status of another shape is not
        an answer to this request: it is dropped. With `fences` (parameter count -> attempt) the first
        fence reply from the bridge ends the wait and is returned under key -1."""
        import serial

        ser = self._port()
        got: dict[int, Status] = {}
        # Every status is >= 11 bytes, so asking for 11 per id first never waits past a short (error)
        # reply; the port timeout is fixed at open (pyserial reconfigures the tty on every timeout change).
        n = 11 * max(1, len(shapes))
        while (fences or len(got) < len(shapes)) and time.perf_counter() < deadline:
            try:
                chunk = ser.read(max(n, ser.in_waiting))
            except (serial.SerialException, OSError, termios.error) as e:
                raise PortError(f"read from '{self.channel}' failed: {e}; is the device still connected?") from None
            n = 1
            for p in self._dec.feed(chunk):
                if not isinstance(p, Status):
                    continue
                if fences and p.id == self.bridge_id and len(p.data) in fences:
                    return {-1: p}
                if p.id in shapes and p.id not in got and len(p.data) in shapes[p.id]:
                    got[p.id] = p
                else:
                    self.stale_replies += 1
        return got

    def _fence(self, avoid: set[tuple[int, int]], what: str) -> None:
        """Make sure no reply to an earlier request is still on its way.

        Protocol 2.0 status packets carry no transaction id, so a late answer (the device is slower than
        our timeout and answers every copy of a retried request) looks exactly like the answer to the
        next request of the same shape. A device answers in order, so once the reply to a read of a
        shape nobody is waiting for has arrived, everything sent before it has arrived or is lost."""
        sizes: dict[int, int] = {}
        corrupt_before = self._corrupt_count()
        for attempt in range(self.retries + 1):
            size = next(n for n in range(_FENCE_MIN, _FENCE_MAX)
                        if n not in sizes and (self.bridge_id, n) not in self._pending | avoid)
            sizes[size] = attempt
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff_s * (2 ** (attempt - 1)))
            self._port().reset_input_buffer()
            self._dec.reset()
            self._send(Read(self.bridge_id, 0, size))
            got = self._collect({}, time.perf_counter() + self.attempt_timeout(attempt), sizes)
            if got:
                answered = sizes[len(got[-1].data)]
                # what may still come: the fence copies sent after the one that answered
                self._pending = {(self.bridge_id, n) for n, a in sizes.items() if a > answered}
                self.fences += 1
                return
        self._pending |= {(self.bridge_id, n) for n in sizes}
        raise self._silence(f"{what} (waiting out late replies first)", [self.bridge_id], corrupt_before)

    def _silence(self, what: str, missing: list[int], corrupt_before: int) -> LinkError:
        if self._corrupt_count() > corrupt_before:
            return CorruptFrame(f"{what}: only corrupt replies from id(s) {missing} on '{self.channel}' after "
                                f"{self.retries + 1} attempts; check wiring, baud rate and noise")
        return LinkTimeout(f"{what}: no reply from id(s) {missing} on '{self.channel}' after {self.timeout_text()}; "
                           "check power, ids and baud rate")

    def _request(self, pkt: Packet, shapes: dict[int, frozenset[int]], what: str) -> dict[int, Status]:
        """Send and collect one answer from each id in `shapes`, retrying the missing ones with
        exponential backoff. A reply is taken only if it has the shape this request's answer has and no
        earlier request's late reply of that shape can still arrive (else the line is fenced first)."""
        want = list(shapes)
        mine = {(i, n) for i, ns in shapes.items() for n in ns}
        if mine & self._pending:
            self._fence(mine, what)
        got: dict[int, Status] = {}
        sent = dict.fromkeys(want, 0)
        corrupt_before = self._corrupt_count()
        for attempt in range(self.retries + 1):
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff_s * (2 ** (attempt - 1)))
            # Unread bytes before a send are never its answer (a late reply to an earlier copy).
            self._port().reset_input_buffer()
            self._dec.reset()
            missing = [i for i in want if i not in got]
            self._send(pkt if not got else _narrow(pkt, missing))
            for i in missing:
                sent[i] += 1
            deadline = time.perf_counter() + self.attempt_timeout(attempt)
            got.update(self._collect({i: shapes[i] for i in missing}, deadline))
            if len(got) == len(want):
                break
        # every copy beyond the one answered may still be answered later
        self._pending |= {(i, n) for i in want if sent[i] > (i in got) for n in shapes[i]}
        missing = [i for i in want if i not in got]
        if missing:
            raise self._silence(what, missing, corrupt_before)
        for i, st in got.items():
            self.alerts[i] = st.alert
            if st.code:
                raise DeviceStatusError(i, st.error, what)
        return got

    def _corrupt_count(self) -> int:
        e = self._dec.errors
        return e[DecodeError.CRC] + e[DecodeError.INTERRUPTED] + e[DecodeError.BAD_STUFFING] + e[DecodeError.MALFORMED]

    # Link API --------------------------------------------------------------------------------
    def ping(self, dev_id: int) -> int:
        st = self._request(Ping(dev_id), {dev_id: _PING}, f"ping id {dev_id}")[dev_id]
        if len(st.data) != 3:
            raise CorruptFrame(f"ping id {dev_id}: reply carries {len(st.data)} bytes, expected 3")
        return st.data[0] | (st.data[1] << 8)

    def broadcast_ping(self, window_s: float | None = None) -> dict[int, tuple[int, int]]:
        """Every id that answers a broadcast ping within the window: {id: (model_number, firmware)}."""
        self._send(Ping(BROADCAST_ID))
        got = self._collect(dict.fromkeys(range(253), _PING), time.perf_counter() + (window_s or self.timeout_s))
        self._pending |= {(i, 3) for i in range(253) if i not in got}
        return {i: (s.data[0] | s.data[1] << 8, s.data[2]) for i, s in sorted(got.items()) if len(s.data) == 3}

    def read(self, dev_id: int, addr: int, size: int) -> bytes:
        st = self._request(Read(dev_id, addr, size), {dev_id: _answer(size)},
                           f"read {size} bytes at {addr} from id {dev_id}")
        if len(st[dev_id].data) != size:
            raise CorruptFrame(f"read id {dev_id}: got {len(st[dev_id].data)} bytes, asked for {size}")
        return st[dev_id].data

    def write(self, dev_id: int, addr: int, data: bytes) -> None:
        pkt = Write(dev_id, addr, bytes(data))
        if dev_id == BROADCAST_ID:
            self._send(pkt)
            return
        self._request(pkt, {dev_id: _ACK}, f"write {len(data)} bytes at {addr} to id {dev_id}")

    def sync_write(self, addr: int, size: int, data: dict[int, bytes]) -> None:
        self._send(SyncWrite(addr, size, {i: bytes(d) for i, d in data.items()}))

    def sync_read(self, addr: int, size: int, ids: Iterable[int]) -> dict[int, bytes]:
        ids = list(ids)
        got = self._request(SyncRead(addr, size, tuple(ids)), dict.fromkeys(ids, _answer(size)),
                            f"sync read {size} bytes at {addr}")
        bad = [i for i, s in got.items() if len(s.data) != size]
        if bad:
            raise CorruptFrame(f"sync read: id(s) {bad} returned the wrong number of bytes")
        return {i: got[i].data for i in ids}

    def bulk_read(self, items: Iterable[tuple[int, int, int]]) -> dict[int, bytes]:
        items = list(items)
        got = self._request(BulkRead(tuple(items)), {i: _answer(n) for i, _, n in items}, "bulk read")
        return {i: got[i].data for i, _, _ in items}

    def send_setpoint(self, shoulder_ticks: int, elbow_ticks: int, pen_ticks: int) -> None:
        """One SYNC WRITE of goal_position (4 bytes) to the three servo ids; no reply on the bus."""
        s, e, p = self.servo_ids
        enc = GOAL_POSITION.encode
        try:
            data = {s: enc(shoulder_ticks), e: enc(elbow_ticks), p: enc(pen_ticks)}
        except (OverflowError, TypeError, ValueError) as err:
            raise ValueError(f"setpoint ({shoulder_ticks}, {elbow_ticks}, {pen_ticks}) is not three int32 "
                             f"tick values: {err}") from None
        self._send(SyncWrite(GOAL_POSITION.address, 4, data))

    def reboot(self, dev_id: int) -> None:
        self._request(Reboot(dev_id), {dev_id: _ACK}, f"reboot id {dev_id}")

    def estop(self) -> None:
        """Latch the bridge e-stop (it drops torque on every servo), then broadcast torque off as a backstop."""
        torque = SERVO_TABLE["torque_enable"]
        try:
            self.write_field(self.bridge_id, "estop", 1)
        finally:
            self._send(SyncWrite(torque.address, 1, {i: b"\x00" for i in self.servo_ids}))


# The parameter counts a status may carry: its data (an error reply may carry none), or nothing for a write.
_ACK = frozenset({0})
_PING = frozenset({0, 3})
_FENCE_MIN, _FENCE_MAX = 5, 40  # fence reads of the bridge's first bytes: sizes no other request uses


def _answer(size: int) -> frozenset[int]:
    return frozenset({0, size})


def _narrow(pkt: Packet, ids: list[int]) -> Packet:
    """The retry of a multi-reply request asks only the ids still missing."""
    if isinstance(pkt, SyncRead):
        return SyncRead(pkt.address, pkt.length, tuple(ids))
    if isinstance(pkt, BulkRead):
        return BulkRead(tuple(it for it in pkt.items if it[0] in ids))
    return pkt


# ------------------------------------------------------------------------------------------ backends

BACKENDS: dict[str, str] = {
    "serial": "firmware_proto.link:SerialLink",
    "can": "firmware_proto.link_can:CanLink",
}


def link_class(backend: str) -> type[Link]:
    try:
        target = BACKENDS[backend]
    except KeyError:
        raise LinkError(f"unknown link backend '{backend}'; choose one of {', '.join(BACKENDS)}") from None
    mod, _, name = target.partition(":")
    try:
        return getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as e:
        raise LinkError(f"link backend '{backend}' is not available ({e})") from None


def open_link(backend: str, channel: str, **options) -> Link:
    """Create the named backend's Link on `channel` and open it (close it, or use `with`)."""
    link = link_class(backend)(channel, **options)
    link.open()
    return link
