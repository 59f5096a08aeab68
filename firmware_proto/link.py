"""Host side of the wire: the `Link` interface, its backend name table, typed errors, and SerialLink.

python-can style: `open_link("serial", "/dev/pts/5", timeout_s=0.1)` picks a backend by name
and returns an opened Link; every failure is a `LinkError` subclass with a one-line message that
says what to do. SerialLink speaks DYNAMIXEL Protocol 2.0 over any pyserial URL
(/dev/ttyUSB0, /dev/pts/N, socket://host:port, loop://, spy://...).
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from collections.abc import Iterable
from types import TracebackType

from firmware_proto.control_table import DEFAULT_BRIDGE_ID, SERVO_TABLE, Field, table_for
from firmware_proto.link_backends import BACKENDS
from firmware_proto.matching import Ledger, padded_read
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


def _port_errors() -> tuple[type[BaseException], ...]:
    """What opening/configuring a port raises; evaluated only when one was raised, so termios (POSIX only)
    is imported only on a host that has it."""
    import serial

    try:
        import termios
    except ImportError:  # Windows
        return (serial.SerialException, OSError)
    return (serial.SerialException, OSError, termios.error)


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
        """How long attempt `attempt` (0 = the first send) waits: the timeout, then twice it for every retry.
        A device slower than the timeout is then answered during a retry instead of being sent ever more
        copies it must answer in turn (late answers never pass for another request's: matching.py)."""
        return self.timeout_s * (2 if attempt else 1)

    def backoff(self, attempt: int) -> float:
        """The pause before retry `attempt` (1 = the first retry): backoff_s, doubled each retry, capped at
        the timeout. Uncapped, the pause before the 8th retry alone was 0.64 s: a request that needed that
        many retries left the line silent past the bridge's 500 ms watchdog and the arm dropped torque
        (and a dead device took ~3 minutes to be reported with 15 retries). Capped, the longest silence
        between two copies is attempt_timeout + backoff <= 3x the timeout, however many retries."""
        return min(self.backoff_s * 2 ** (attempt - 1), self.timeout_s)

    def longest_silence_s(self) -> float:
        """The longest this link leaves the line quiet while it retries one request: the bridge's
        watchdog must be longer (runtime.session warns when it is not)."""
        gaps = [self.attempt_timeout(a - 1) + self.backoff(a) for a in range(1, self.retries + 1)]
        return max([self.timeout_s, *gaps])

    def timeout_text(self) -> str:
        return f"{self.retries + 1} attempts (waiting {self.timeout_s:g} s, retries twice that)"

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
        self._owed = Ledger()  # (id, parameter count) of replies that may still arrive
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
        try:
            self._port().write(encode(pkt))
        except _port_errors() as e:
            raise PortError(f"write to '{self.channel}' failed: {e}; is the device still connected?") from None

    def _collect(self, sigs: dict[int, int], deadline: float, fences: dict[int, int] | None = None
                 ) -> dict[int, Status]:
        """Read status packets until each id in `sigs` (id -> parameter count of its answer, 0 = an
        acknowledgement) has answered, or the deadline passed. Any other status answers no request being
        waited for: it is counted off the ledger and dropped. An error status carries no data, so from an
        id being waited for it is taken as the answer. With `fences` (parameter count -> attempt) the first
        fence reply from the bridge ends the wait and is returned under key -1."""

        ser = self._port()
        got: dict[int, Status] = {}
        # Every status is >= 11 bytes, so asking for 11 per id first never waits past a short (error)
        # reply; the port timeout is fixed at open (pyserial reconfigures the tty on every timeout change).
        n = 11 * max(1, len(sigs))
        while (fences or len(got) < len(sigs)) and time.perf_counter() < deadline:
            try:
                chunk = ser.read(max(n, ser.in_waiting))
            except _port_errors() as e:
                raise PortError(f"read from '{self.channel}' failed: {e}; is the device still connected?") from None
            n = 1
            for p in self._dec.feed(chunk):
                if not isinstance(p, Status):
                    continue
                size = len(p.data)
                if fences and p.id == self.bridge_id and size in fences:
                    return {-1: p}
                if p.id in sigs and p.id not in got and (size == sigs[p.id] or (not size and p.code)):
                    got[p.id] = p
                else:
                    self.stale_replies += 1
                    self._owed.arrived((p.id, size))
        return got

    def _fence(self, what: str) -> None:
        """Wait until no reply to an earlier request can still arrive (see firmware_proto/matching.py)."""
        sizes: dict[int, int] = {}  # fence read size -> attempt
        corrupt_before = self._corrupt_count()
        for attempt in range(self.retries + 1):
            size = next(n for n in range(_FENCE_MIN, _FENCE_MAX)
                        if n not in sizes and not self._owed.owes((self.bridge_id, n)))
            sizes[size] = attempt
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff(attempt))
            self._port().reset_input_buffer()
            self._dec.reset()
            self._send(Read(self.bridge_id, 0, size))
            got = self._collect({}, time.perf_counter() + self.attempt_timeout(attempt), sizes)
            if got:
                answered = sizes[len(got[-1].data)]
                self._owed.fenced((self.bridge_id, n) for n, a in sizes.items() if a > answered)
                self.fences += 1
                return
        for n in sizes:
            self._owed.expect((self.bridge_id, n))
        raise self._silence(f"{what} (waiting out late replies first)", [self.bridge_id], corrupt_before)

    def _silence(self, what: str, missing: list[int], corrupt_before: int) -> LinkError:
        if self._corrupt_count() > corrupt_before:
            return CorruptFrame(f"{what}: only corrupt replies from id(s) {missing} on '{self.channel}' after "
                                f"{self.retries + 1} attempts; check wiring, baud rate and noise")
        return LinkTimeout(f"{what}: no reply from id(s) {missing} on '{self.channel}' after {self.timeout_text()}; "
                           "check power, ids and baud rate")

    def _request(self, make, sigs: dict[int, int], what: str) -> dict[int, Status]:
        """Send `make(ids)` (the request, narrowed on retries to the ids still missing) and collect one
        answer per id in `sigs`, retrying with exponential backoff. The caller chose signatures nobody
        owes where it could; otherwise the line is fenced here first."""
        want = list(sigs)
        if any(self._owed.owes(s) for s in sigs.items()):
            self._fence(what)
        got: dict[int, Status] = {}
        sent = dict.fromkeys(want, 0)
        corrupt_before = self._corrupt_count()
        for attempt in range(self.retries + 1):
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff(attempt))
            # Unread bytes before a send are never its answer (a late reply to an earlier copy).
            self._port().reset_input_buffer()
            self._dec.reset()
            missing = [i for i in want if i not in got]
            self._send(make(missing))
            for i in missing:
                sent[i] += 1
            deadline = time.perf_counter() + self.attempt_timeout(attempt)
            got.update(self._collect({i: sigs[i] for i in missing}, deadline))
            if len(got) == len(want):
                break
        for i in want:  # every copy beyond the one answered may still be answered later
            self._owed.expect((i, sigs[i]), sent[i] - (i in got))
        missing = [i for i in want if i not in got]
        if missing:
            raise self._silence(what, missing, corrupt_before)
        for i, st in got.items():
            self.alerts[i] = st.alert
            if st.code:
                raise DeviceStatusError(i, st.error, what)
        return got

    def _padded(self, ids: list[int], addr: int, size: int) -> tuple[int, int, int]:
        """(address, size, skip) of a read of `size` bytes at `addr` from `ids` whose answers no earlier
        request still owes; the unpadded read (fenced before it goes) when no pad is free."""
        def free(n: int) -> bool:
            return not any(self._owed.owes((i, n)) for i in ids)

        table = min(table_for(i, self.bridge_id).size for i in ids)
        return padded_read(free, addr, size, table) or (addr, size, 0)

    def _corrupt_count(self) -> int:
        e = self._dec.errors
        return e[DecodeError.CRC] + e[DecodeError.INTERRUPTED] + e[DecodeError.BAD_STUFFING] + e[DecodeError.MALFORMED]

    # Link API --------------------------------------------------------------------------------
    def ping(self, dev_id: int) -> int:
        st = self._request(lambda _: Ping(dev_id), {dev_id: 3}, f"ping id {dev_id}")[dev_id]
        if len(st.data) != 3:
            raise CorruptFrame(f"ping id {dev_id}: reply carries {len(st.data)} bytes, expected 3")
        return st.data[0] | (st.data[1] << 8)

    def broadcast_ping(self, window_s: float | None = None) -> dict[int, tuple[int, int]]:
        """Every id that answers a broadcast ping within the window: {id: (model_number, firmware)}."""
        if len(self._owed):
            self._fence("broadcast ping")
        self._send(Ping(BROADCAST_ID))
        got = self._collect(dict.fromkeys(range(253), 3), time.perf_counter() + (window_s or self.timeout_s))
        return {i: (s.data[0] | s.data[1] << 8, s.data[2]) for i, s in sorted(got.items()) if len(s.data) == 3}

    def read(self, dev_id: int, addr: int, size: int) -> bytes:
        a, n, skip = self._padded([dev_id], addr, size)
        st = self._request(lambda _: Read(dev_id, a, n), {dev_id: n}, f"read {size} bytes at {addr} from id {dev_id}")
        return st[dev_id].data[skip:skip + size]

    def write(self, dev_id: int, addr: int, data: bytes) -> None:
        pkt = Write(dev_id, addr, bytes(data))
        if dev_id == BROADCAST_ID:
            self._send(pkt)
            return
        self._request(lambda _: pkt, {dev_id: 0}, f"write {len(data)} bytes at {addr} to id {dev_id}")

    def sync_write(self, addr: int, size: int, data: dict[int, bytes]) -> None:
        self._send(SyncWrite(addr, size, {i: bytes(d) for i, d in data.items()}))

    def sync_read(self, addr: int, size: int, ids: Iterable[int]) -> dict[int, bytes]:
        ids = list(ids)
        a, n, skip = self._padded(ids, addr, size)
        got = self._request(lambda m: SyncRead(a, n, tuple(m)), dict.fromkeys(ids, n),
                            f"sync read {size} bytes at {addr}")
        return {i: got[i].data[skip:skip + size] for i in ids}

    def bulk_read(self, items: Iterable[tuple[int, int, int]]) -> dict[int, bytes]:
        plan = {i: (n, *self._padded([i], a, n)) for i, a, n in items}  # id -> (size, addr', size', skip)
        got = self._request(lambda m: BulkRead(tuple((i, plan[i][1], plan[i][2]) for i in m)),
                            {i: p[2] for i, p in plan.items()}, "bulk read")
        return {i: got[i].data[p[3]:p[3] + p[0]] for i, p in plan.items()}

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
        self._request(lambda _: Reboot(dev_id), {dev_id: 0}, f"reboot id {dev_id}")

    def estop(self) -> None:
        """Latch the bridge e-stop (it drops torque on every servo), then broadcast torque off as a backstop."""
        torque = SERVO_TABLE["torque_enable"]
        try:
            self.write_field(self.bridge_id, "estop", 1)
        finally:
            self._send(SyncWrite(torque.address, 1, {i: b"\x00" for i in self.servo_ids}))


_FENCE_MIN, _FENCE_MAX = 1, 64  # fence: a short read of the bridge's first bytes, of a size nobody owes


# ------------------------------------------------------------------------------------------ backends

def link_class(backend: str) -> type[Link]:
    """The Link class of a backend named in the table (firmware_proto/link_backends.py), imported on first use."""
    try:
        target = BACKENDS[backend].target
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
