"""Serve a byte handler (e.g. ControlTableDevice.feed) on a pseudo-terminal: the device-side transport.

`with PtyServer(device.feed) as srv: open_link("serial", srv.port)` gives a real serial port
(/dev/pts/N) that any pyserial/dynamixel-sdk client can open. The server keeps its own slave fd
open so the master never sees EIO when a client closes and reopens the port.
"""

from __future__ import annotations

import os
import select
import threading
import tty
from collections.abc import Callable


class PtyServer:
    def __init__(self, handler: Callable[[bytes], bytes], name: str = "pty-device") -> None:
        self._handler = handler
        self._name = name
        self._master = -1
        self._slave = -1
        self._stop_r = self._stop_w = -1
        self._thread: threading.Thread | None = None
        self.port = ""
        self.error: BaseException | None = None  # an exception raised by the handler, kept for the test
        self.bytes_in = 0
        self.bytes_out = 0

    def start(self) -> PtyServer:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo / line discipline before a client configures the port
        self.port = os.ttyname(self._slave)
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        m = self._master
        while True:
            r, _, _ = select.select([m, self._stop_r], [], [])
            if self._stop_r in r:
                return
            try:
                data = os.read(m, 65536)
            except OSError:
                return
            self.bytes_in += len(data)
            try:
                out = self._handler(data)
            except BaseException as e:  # keep serving; the test inspects .error
                self.error = e
                continue
            while out:
                n = os.write(m, out)
                self.bytes_out += n
                out = out[n:]

    def stop(self) -> None:
        if self._thread is not None:
            os.write(self._stop_w, b"x")
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave, self._stop_r, self._stop_w):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = self._stop_r = self._stop_w = -1

    def __enter__(self) -> PtyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
