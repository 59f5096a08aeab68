"""Byte transports for cal-proto: the host-side pty the sniffer offers (a firmware_proto Pty), and device
ports by pyserial URL."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import serial

from firmware_proto.pty_serve import Pty

from .errors import ToolError


class HostPty(Pty):
    """The pty the sniffer offers the host program: it opens `path` as if it were the arm's port,
    optionally through a symlink at `link_path` (replaced atomically, removed at close)."""

    def __init__(self, link_path: str | None = None) -> None:
        super().__init__()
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

    def close(self) -> None:
        if self.link_path:
            link = Path(self.link_path)
            with contextlib.suppress(OSError):
                if link.is_symlink() and os.readlink(link) == self.path:
                    link.unlink()
        super().close()


def open_serial(url: str, baudrate: int, timeout: float = 0.05) -> serial.SerialBase:
    """Open a device port by pyserial URL (a path, /dev/pts/N, socket://host:port, spy://..., loop://)."""
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, write_timeout=2.0)
    except (serial.SerialException, OSError, ValueError) as e:
        reason = getattr(e, "strerror", None) or str(e).split(":")[-1].strip() or type(e).__name__
        raise ToolError(f"cannot open port {url}: {reason}; check the cable / that the emulator is running") from None
