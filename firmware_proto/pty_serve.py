"""Pseudo-terminals: the one place the project opens a pty, and the one loop that serves bytes on a descriptor.

- `Pty`: a raw pty pair whose slave end we keep open too, so the master never reads EIO when a
  client closes and reopens `path` (a pty's master reads EIO once every slave fd is closed).
  cal-proto's sniffer offers one to the host program (tools/cal_proto/ports.HostPty).
- `pump(fd, handler, out, ...)`: one select round on a descriptor: read what came, hand it to
  `handler(bytes) -> bytes`, call `tick() -> bytes` when it is due, write what is queued without
  blocking. The serial PtyServer, hil_sim's slcan adapter on a pty and on TCP all run on it.
- `serve_tcp(sock, stop, new_pump)`: the accept loop of a TCP transport, one client at a time, each on
  a fresh Pump (the slcan TCP server and `TcpServer` use it).
- `TcpServer(handler)`: the same byte handler on 127.0.0.1:PORT, the pyserial URL `socket://127.0.0.1:PORT`
  (hosts without ptys: Windows, or a device on another machine).
- `PtyServer(handler)`: serve a byte handler (e.g. ControlTableDevice.feed) on a pty in a thread:
  `with PtyServer(device.feed) as srv: open_link("serial", srv.port)` gives a real serial port
  (/dev/pts/N) that any pyserial / dynamixel-sdk client can open.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import threading
import time
from collections.abc import Callable

Handler = Callable[[bytes], bytes]
OUT_CAP = 1 << 16  # bytes queued for a peer that is not reading; beyond this a tick's output is dropped


class Pty:
    """A raw pseudo-terminal; a client opens `path` (the slave) as if it were a serial port."""

    def __init__(self) -> None:
        import tty  # POSIX only: imported here so Windows can import this module (Pump, TcpServer)

        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo / line discipline before a client configures the port
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)

    def read(self, timeout: float) -> bytes:
        """What the client wrote, waiting at most `timeout` s; b"" if nothing came."""
        r, _, _ = select.select([self.master], [], [], timeout)
        if not r:
            return b""
        try:
            return os.read(self.master, 65536)
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        """Everything to the client (waits while the pty buffer is full)."""
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                select.select([], [self.master], [], 0.05)
                continue
            view = view[n:]

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self.master = self._slave = -1


class Pump:
    """The serving loop's state on one descriptor: reply bytes queued, when the next tick is due."""

    def __init__(self, handler: Handler, tick: Callable[[], bytes] | None = None, tick_period_s: float = 0.01,
                 on_overflow: Callable[[], None] | None = None) -> None:
        self.handler, self.tick, self.period, self.on_overflow = handler, tick, tick_period_s, on_overflow
        self.out = bytearray()
        self.next_tick = time.monotonic()
        self.bytes_in = self.bytes_out = 0

    def round(self, fd: int, wake: int = -1, wait: float | None = None) -> bool:
        """One select round on `fd` (and `wake`, a pipe that ends the wait). False when the peer is gone
        (EOF / EIO): a pty master reads that only while nobody holds the slave, so callers retry."""
        if wait is None:
            wait = max(0.0, self.next_tick - time.monotonic()) if self.tick else self.period
        r, _, _ = select.select([fd] if wake < 0 else [fd, wake], [fd] if self.out else [], [], wait)
        if fd in r and not self._read(fd):
            return False
        if self.tick and time.monotonic() >= self.next_tick:
            self._tick()
        return self._write(fd)

    def _read(self, fd: int) -> bool:
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            return True
        except OSError:  # EIO: every slave fd of the pty closed
            return False
        if data:
            self.bytes_in += len(data)
            self.out += self.handler(data)
        return bool(data)

    def _tick(self) -> None:
        extra = self.tick() if self.tick else b""
        if len(self.out) + len(extra) > OUT_CAP:
            if self.on_overflow:
                self.on_overflow()
        else:
            self.out += extra
        self.next_tick = time.monotonic() + self.period

    def _write(self, fd: int) -> bool:
        if self.out:
            try:
                n = os.write(fd, self.out)
            except BlockingIOError:
                return True
            except OSError:
                return False
            self.bytes_out += n
            del self.out[:n]
        return True


class PtyServer:
    """Serve `handler(bytes) -> bytes` on a pty in a daemon thread; `tick() -> bytes` every tick_period_s.

    An exception from the handler is kept in `.error` (the server keeps serving) for the owner to report.
    """

    def __init__(self, handler: Handler, name: str = "pty-device", tick: Callable[[], bytes] | None = None,
                 tick_period_s: float = 0.01, on_overflow: Callable[[], None] | None = None) -> None:
        self._name = name
        self._pump = Pump(self._guarded(handler), tick and self._guarded(tick), tick_period_s, on_overflow)
        self._pty: Pty | None = None
        self._stop_r = self._stop_w = -1
        self._thread: threading.Thread | None = None
        self.port = ""
        self.error: BaseException | None = None

    def _guarded(self, fn: Callable[..., bytes]) -> Callable[..., bytes]:
        def call(*args: bytes) -> bytes:
            try:
                return fn(*args)
            except Exception as e:  # keep serving; the owner inspects .error
                self.error = e
                return b""
        return call

    @property
    def path(self) -> str:
        return self.port

    @property
    def bytes_in(self) -> int:
        return self._pump.bytes_in

    @property
    def bytes_out(self) -> int:
        return self._pump.bytes_out

    def start(self) -> PtyServer:
        self._pty = Pty()
        self.port = self._pty.path
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        assert self._pty is not None
        fd, pump = self._pty.master, self._pump
        wait = None if pump.tick else 1.0  # without ticks, sleep in select until bytes or stop come
        while True:
            r, _, _ = select.select([self._stop_r], [], [], 0)
            if r:
                return
            if not pump.round(fd, self._stop_r, wait):
                time.sleep(pump.period)  # nobody holds the port: wait for the next client

    def stop(self) -> None:
        if self._thread is not None:
            os.write(self._stop_w, b"x")
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._pty is not None:
            self._pty.close()
            self._pty = None
        for fd in (self._stop_r, self._stop_w):
            if fd >= 0:
                os.close(fd)
        self._stop_r = self._stop_w = -1

    def __enter__(self) -> PtyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_tcp(sock: socket.socket, stop: threading.Event, new_pump: Callable[[], Pump]) -> None:
    """Accept one client at a time on `sock` (a listening socket with a timeout) and pump bytes with it
    until it leaves; then wait for the next. Returns once `stop` is set."""
    while not stop.is_set():
        try:
            conn, _ = sock.accept()
        except TimeoutError:
            continue
        with conn:
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            pump = new_pump()
            while not stop.is_set() and pump.round(conn.fileno()):
                pass


class TcpServer:
    """Serve `handler(bytes) -> bytes` on a TCP port in a daemon thread: a serial port by pyserial URL
    (`socket://127.0.0.1:PORT`, `.port`) for hosts without ptys. One client at a time; a client that
    reconnects gets a fresh reply queue. A handler exception is kept in `.error`, as in PtyServer."""

    def __init__(self, handler: Handler, name: str = "tcp-device", host: str = "127.0.0.1", port: int = 0) -> None:
        self._name, self._handler = name, handler
        self._sock = socket.create_server((host, port))
        self._sock.settimeout(0.1)
        self.host, self.tcp_port = self._sock.getsockname()[:2]
        self.port = f"socket://{self.host}:{self.tcp_port}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pump: Pump | None = None
        self.error: BaseException | None = None

    def _guarded(self, data: bytes) -> bytes:
        try:
            return self._handler(data)
        except Exception as e:  # keep serving; the owner inspects .error
            self.error = e
            return b""

    def _new_pump(self) -> Pump:
        self._pump = Pump(self._guarded)
        return self._pump

    @property
    def bytes_in(self) -> int:
        return self._pump.bytes_in if self._pump else 0

    def start(self) -> TcpServer:
        self._thread = threading.Thread(target=serve_tcp, args=(self._sock, self._stop, self._new_pump),
                                        name=self._name, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._sock.close()

    def __enter__(self) -> TcpServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def stop_event() -> threading.Event:
    """An event that SIGINT and SIGTERM set: a serving command runs until it is set, then closes cleanly."""
    import signal

    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    return done
