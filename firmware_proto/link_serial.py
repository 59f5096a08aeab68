"""SerialLink: DYNAMIXEL Protocol 2.0 over any pyserial URL (/dev/ttyUSB0, /dev/pts/N, socket://host:port,
loop://, spy://...), the `serial` row of firmware_proto/link_backends.py.

A reply is matched to its request (firmware_proto/matching.py): unread bytes before a send are dropped,
each awaited id must answer with the parameter count its request asks for, and a line that may still
carry a late answer is fenced first. The Link interface and its errors are firmware_proto/link.py.
"""

from __future__ import annotations

import contextlib
import os
import select
import time
from collections.abc import Iterable

from firmware_proto.control_table import SERVO_TABLE, table_for
from firmware_proto.link import CorruptFrame, DeviceStatusError, Link, LinkError, LinkTimeout, PortError
from firmware_proto.matching import Ledger, padded_read
from firmware_proto.packet import (
    BROADCAST_ID,
    BulkRead,
    Packet,
    Ping,
    Read,
    Reboot,
    Status,
    SyncRead,
    SyncWrite,
    Write,
    encode,
)
from firmware_proto.stream import DecodeError, StreamDecoder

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


class SerialLink(Link):
    """Protocol 2.0 over a pyserial URL. Default 1 Mbaud (ignored by ptys and sockets)."""

    def __init__(self, channel: str, *, baudrate: int = 1_000_000, **options) -> None:
        super().__init__(channel, **options)
        self.baudrate = baudrate
        self._ser = None
        self._fd: int | None = None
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
        # pyserial's POSIX port is a non-blocking fd: read and write it directly (one select + one read per
        # reply instead of pyserial's select per write and per read size); URLs and Windows go through pyserial
        self._fd = self._ser.fileno() if type(self._ser).__module__ == "serial.serialposix" else None
        self._dec = StreamDecoder()

    def close(self) -> None:
        self._fd = None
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
        data = encode(pkt)
        ser = self._port()
        try:
            if self._fd is None:
                ser.write(data)
            else:
                self._write_fd(self._fd, data, max(self.timeout_s, 1.0))
        except _port_errors() as e:
            raise PortError(f"write to '{self.channel}' failed: {e}; is the device still connected?") from None

    def _drop_unread(self) -> None:
        """Unread bytes before a send are never its answer (a late reply to an earlier copy)."""
        try:
            self._port().reset_input_buffer()
        except _port_errors() as e:
            raise PortError(f"read from '{self.channel}' failed: {e}; is the device still connected?") from None
        self._dec.reset()

    @staticmethod
    def _write_fd(fd: int, data: bytes, timeout_s: float) -> None:
        """All of `data` to a non-blocking fd; waits for room only when the kernel buffer is full."""
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        end = time.perf_counter() + timeout_s
        while n < len(data):
            left = end - time.perf_counter()
            if left <= 0 or not select.select([], [fd], [], left)[1]:
                raise TimeoutError(f"write timeout ({timeout_s:g} s) with {len(data) - n} bytes unsent")
            with contextlib.suppress(BlockingIOError):
                n += os.write(fd, data[n:])

    def _read_some(self, ser, n: int, deadline: float) -> bytes:
        """What arrives before the deadline (at least one byte unless it passes); pyserial: up to its timeout."""
        fd = self._fd
        if fd is None:
            return ser.read(max(n, ser.in_waiting))
        if not select.select([fd], [], [], max(0.0, deadline - time.perf_counter()))[0]:
            return b""
        try:
            chunk = os.read(fd, 4096)
        except BlockingIOError:  # readiness without data (another reader took it)
            return b""
        if not chunk:
            raise OSError("the port reports data but returns none (device disconnected or port closed)")
        return chunk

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
                chunk = self._read_some(ser, n, deadline)
            except _port_errors() as e:
                raise PortError(f"read from '{self.channel}' failed: {e}; is the device still connected?") from None
            n = 1
            for p in self._dec.feed(chunk):
                if not isinstance(p, Status):
                    continue
                size = len(p.data)
                if fences and p.id == self.fence_id and size in fences:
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
                        if n not in sizes and not self._owed.owes((self.fence_id, n)))
            sizes[size] = attempt
            if attempt:
                self.retries_used += 1
                time.sleep(self.backoff(attempt))
            self._drop_unread()
            self._send(Read(self.fence_id, 0, size))
            got = self._collect({}, time.perf_counter() + self.attempt_timeout(attempt), sizes)
            if got:
                answered = sizes[len(got[-1].data)]
                self._owed.fenced((self.fence_id, n) for n, a in sizes.items() if a > answered)
                self.fences += 1
                return
        for n in sizes:
            self._owed.expect((self.fence_id, n))
        raise self._silence(f"{what} (waiting out late replies first)", [self.fence_id], corrupt_before)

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
            self._drop_unread()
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
