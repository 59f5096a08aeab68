"""The threads and transports an emulator runs: its clock thread, the serial pty, slcan, a virtual CAN bus
and the camera server. `Services.close()` stops every one it started."""

from __future__ import annotations

import contextlib
import select
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from firmware_proto.profile import DeviceProfile

from .camera import CameraServer
from .clock import Clock

if TYPE_CHECKING:
    import can

CAN_POLL_PERIOD_S = 0.01  # periodic CAN frames (heartbeat, error onsets) are looked for this often


class Served(Protocol):
    """What the services need of the emulator (hil_sim/emulator.py)."""

    profile: DeviceProfile
    lock: threading.RLock
    clock: Clock

    def feed(self, data: bytes) -> bytes: ...
    def can_handle(self, msg: can.Message) -> list[can.Message]: ...
    def can_poll(self) -> list[can.Message]: ...
    def snapshot_jpeg(self) -> bytes | None: ...
    def wipe(self) -> None: ...


class Services:
    def __init__(self, emu: Served) -> None:
        self.emu = emu
        self.stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []
        self._servers: list[tuple[str, object]] = []  # transports that keep a handler exception in .error
        self._host_fds: list[int] = []  # the ptys host bytes arrive on

    def spawn(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def clock(self) -> None:
        emu = self.emu
        with emu.lock:
            emu.clock.start()
        self.spawn(lambda: emu.clock.run(self.stop, emu.lock), "hil-clock")

    def camera(self, port: int) -> CameraServer:
        emu = self.emu
        srv = CameraServer(emu.snapshot_jpeg, emu.profile.camera.fps, port=port, controls={"wipe": emu.wipe}).start()
        self._closers.append(srv.close)
        return srv

    def serial(self, transport: str = "pty") -> str:
        """The serial protocol on a pty (returns /dev/pts/N) or TCP (returns socket://127.0.0.1:PORT)."""
        from firmware_proto.pty_serve import PtyServer, TcpServer

        server = PtyServer if transport == "pty" else TcpServer
        srv = server(self.emu.feed, name="hil-serial").start()
        self._closers.append(srv.stop)
        self._servers.append(("serial", srv))
        if transport == "pty":  # a TCP host's socket comes and goes with its connection: not watched
            self._watch_host(srv._pty.master)
        return srv.port

    def slcan(self) -> str:
        from .slcan_adapter import SlcanPtyServer

        srv = SlcanPtyServer(self.emu.can_handle, self.emu.can_poll, tick_period_s=CAN_POLL_PERIOD_S).start()
        self._closers.append(srv.stop)
        self._servers.append(("can-slcan", srv))
        self._watch_host(srv._pty.master)
        return srv.path

    def _watch_host(self, fd: int) -> None:
        """Bytes the host sent that no serving thread has read yet (it is busy: a latency fault, a loaded
        machine) are no host silence: fast mode's idle clock, and so the watchdog, must not count them."""
        self._host_fds.append(fd)

        def waiting() -> bool:
            try:
                return bool(select.select(self._host_fds, [], [], 0)[0])
            except (OSError, ValueError):  # a transport closed meanwhile
                return False

        self.emu.clock.host_waiting = waiting

    def virtual_bus(self, channel: str) -> None:
        import can

        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        emu, stop = self.emu, self.stop

        def loop() -> None:
            next_poll = 0.0
            while not stop.is_set():
                msg = bus.recv(timeout=0.005)
                out = emu.can_handle(msg) if msg is not None else []
                now = time.monotonic()
                if now >= next_poll:
                    next_poll = now + CAN_POLL_PERIOD_S
                    out += emu.can_poll()
                for m in out:
                    with contextlib.suppress(can.CanError):
                        bus.send(m)

        self.spawn(loop, "hil-vcan")
        self._closers.append(bus.shutdown)

    def errors(self) -> list[str]:
        out = []
        for name, srv in self._servers:
            err = getattr(srv, "error", None)
            if err is not None:
                out.append(f"{name}: {type(err).__name__}: {err}")
        return out

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        while self._closers:
            with contextlib.suppress(Exception):
                self._closers.pop()()
