"""Byte transports for cal-proto: the host-side pty the sniffer offers, and device ports by pyserial URL."""

from __future__ import annotations

import contextlib
import errno
import os
import select
import tty
from pathlib import Path

import serial

from .errors import ToolError


class HostPty:
    """A pseudo-terminal for the host program: it opens `path` (the slave) as if it were the arm's port.

    We keep our own slave fd open so the master never sees EIO when the host closes and
    reopens its end (a pty's master reads EIO once every slave fd is closed).
    """

    def __init__(self, link_path: str | None = None) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo / line discipline before the host opens it
        self.path = os.ttyname(self._slave)
        self.link_path = link_path
        if link_path:
            link = Path(link_path)
            if link.exists() and not link.is_symlink():
                self.close()
                raise ToolError(f"--host-side {link_path} exists and is not a symlink; pick a new path")
            tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            try:
                os.symlink(self.path, tmp)
                os.replace(tmp, link)
            except OSError as e:
                self.close()
                raise ToolError(f"cannot create --host-side symlink {link_path}: {e.strerror}") from None

    def read(self, timeout: float) -> bytes:
        r, _, _ = select.select([self.master], [], [], timeout)
        if not r:
            return b""
        try:
            return os.read(self.master, 4096)
        except OSError as e:
            if e.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def close(self) -> None:
        if self.link_path:
            link = Path(self.link_path)
            with contextlib.suppress(OSError):
                if link.is_symlink() and os.readlink(link) == self.path:
                    link.unlink()
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def open_serial(url: str, baudrate: int, timeout: float = 0.05) -> serial.SerialBase:
    """Open a device port by pyserial URL (a path, /dev/pts/N, socket://host:port, spy://..., loop://)."""
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, write_timeout=2.0)
    except (serial.SerialException, OSError, ValueError) as e:
        reason = getattr(e, "strerror", None) or str(e).split(":")[-1].strip() or type(e).__name__
        raise ToolError(f"cannot open port {url}: {reason}; check the cable / that the emulator is running") from None
