"""A cross-built board image running in qemu-system-arm, its UARTs on ptys: the one launcher of QEMU.

    with QemuBoard("bluepill") as q:      # build.BOARDS names the machine and the image
        q.ptys[0]                          # '/dev/pts/7': the image's host UART, opened like a USB serial port

QEMU's own output goes to a file (an undrained pipe would stall it once full). It polls a pty for a
reader about once a second and drops what the image sends meanwhile, so `hold(k)` keeps pty k open
(raw, never read) for the whole run, and `wait_for_reply` pings until the image answers (then reads
away the late answers to the other pings).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
import time
import tty
from pathlib import Path

from firmware_proto.firmware import build

START_TIMEOUT_S = 10.0
_PTY = re.compile(rb"char device redirected to (/dev/pts/\d+) \(label serial(\d)\)")


class QemuError(RuntimeError):
    """qemu-system-arm is missing, did not start, or the image did not answer."""


class QemuBoard:
    def __init__(self, board: str = "mps2", serials: int = 2, target: str | None = None,
                 elf: Path | None = None) -> None:
        qemu = shutil.which("qemu-system-arm")
        if not qemu:
            raise QemuError("qemu-system-arm not found; install it (Debian: apt-get install qemu-system-arm)")
        b = build.BOARDS[board]
        try:
            elf = elf or build.mcu_image(target or b.targets[0], board=board)
        except build.FirmwareBuildError as e:
            raise QemuError(f"cannot build the {board} image: {e}") from None
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 (closed with the board)
        self.proc = subprocess.Popen([qemu, "-M", b.qemu, "-nographic", "-monitor", "none", "-kernel", str(elf),
                                      *("-serial", "pty") * serials],
                                     stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT)
        self._held: dict[int, int] = {}
        try:
            self.ptys = self._find_ptys(serials)
        except BaseException:
            self.close()
            raise

    def _find_ptys(self, n: int) -> list[str]:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            self._log.seek(0)
            out = self._log.read()
            found = {int(m.group(2)): m.group(1).decode() for m in _PTY.finditer(out)}
            if len(found) >= n:
                return [found[k] for k in range(n)]
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise QemuError(f"qemu-system-arm did not open its {n} serial ptys: {out.decode(errors='replace')}")
            time.sleep(0.02)

    def hold(self, k: int) -> int:
        """Keep pty k open (raw, non-blocking) so QEMU sees a reader; returns the fd (closed with the board)."""
        if k not in self._held:
            fd = os.open(self.ptys[k], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            tty.setraw(fd)
            self._held[k] = fd
        return self._held[k]

    def wait_for_reply(self, k: int, request: bytes, want: bytes, timeout_s: float = START_TIMEOUT_S) -> bytes:
        """Send `request` on pty k until what comes back contains `want` (the image is up and QEMU connected)."""
        fd = self.hold(k)
        got = b""
        deadline = time.monotonic() + timeout_s
        while want not in got:
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise QemuError(f"the image in QEMU did not answer on serial{k} within {timeout_s:.0f} s")
            os.write(fd, request)
            time.sleep(0.05)
            got += read_all(fd)
        return got + self.drain(k)

    def drain(self, k: int, quiet_s: float = 0.3) -> bytes:
        """Read pty k until it stayed silent for quiet_s: late answers to the requests that waited above."""
        fd, out = self.hold(k), b""
        last = time.monotonic()
        while time.monotonic() - last < quiet_s:
            time.sleep(0.02)
            if chunk := read_all(fd):
                out += chunk
                last = time.monotonic()
        return out

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
        for fd in self._held.values():
            os.close(fd)
        self._held.clear()

    def __enter__(self) -> QemuBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_all(fd: int) -> bytes:
    """What a non-blocking fd holds now."""
    out = b""
    while True:
        try:
            chunk = os.read(fd, 4096)
        except (BlockingIOError, OSError):
            return out
        if not chunk:
            return out
        out += chunk
