"""Run `cal-hil` as a real subprocess and hand back its endpoints: the one launcher of the emulator.

    from hil_sim.harness import emulator

    with emulator("--can", "slcan", "--seed", "3") as hil:
        hil.serial        # '/dev/pts/5'       (None when not served)
        hil.can_slcan     # '/dev/pts/6'       hil.slcan_channel -> '/dev/pts/6@1000000'
        hil.camera        # 'http://127.0.0.1:41233/snapshot.jpg'
        hil.stream        # 'http://127.0.0.1:41233/stream.mjpg'

On leaving the block the emulator gets SIGTERM, is waited for (killed after ``stop_timeout_s``) and its
pipes are closed; ``hil.returncode`` and ``hil.stderr`` are then set. Standard library only (no pytest,
no physics in this process), so user code, the demo, cal-eval and the benchmarks all use it; the pytest
fixtures built on it are in hil_sim.pytest_plugin (docs/hil.md, "Test harness").
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

STARTUP_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0
_STDERR_KEEP = 64 * 1024  # the tail of stderr kept for reports; the rest is drained so the child never blocks


class HilStartError(RuntimeError):
    """cal-hil exited or stayed silent before printing its `ready` line."""


class HilProcess:
    """A running `cal-hil` (or any command speaking its start-up lines) and the endpoints it printed."""

    def __init__(self, proc: subprocess.Popen, endpoints: dict[str, str], args: tuple[str, ...]) -> None:
        self.proc = proc
        self.endpoints = endpoints
        self.args = args
        self.returncode: int | None = None
        self._err = bytearray()
        self._drain = threading.Thread(target=self._read_stderr, daemon=True)
        self._drain.start()

    serial = property(lambda self: self.endpoints.get("serial"))
    can_slcan = property(lambda self: self.endpoints.get("can-slcan"))
    camera = property(lambda self: self.endpoints.get("camera"))
    stream = property(lambda self: self.endpoints.get("stream"))

    def wipe(self) -> None:
        """A clean whiteboard (the emulator's `POST /wipe`)."""
        if not self.camera:
            raise HilStartError("this cal-hil serves no camera, so it has no wipe control")
        wipe_board(self.camera)

    @property
    def slcan_channel(self) -> str | None:
        """python-can `slcan` channel string for the CAN pty."""
        return f"{self.can_slcan}@1000000" if self.can_slcan else None

    @property
    def stderr(self) -> str:
        """What the process wrote to stderr (its last 64 KiB); complete once stop() has returned."""
        return self._err.decode(errors="replace")

    @classmethod
    def start(cls, *args: str, timeout_s: float = STARTUP_TIMEOUT_S) -> HilProcess:
        """`cal-hil ARGS` (this interpreter's hil_sim), returned once it printed `ready`. With
        $CAL_HIL_FIRMWARE set (and no --firmware in ARGS) on that firmware backend, so every HIL test can
        run against another firmware: CAL_HIL_FIRMWARE=c pytest -m hil."""
        fw = os.environ.get("CAL_HIL_FIRMWARE")
        if fw and "--firmware" not in args and "--topology" not in args:  # a bus without a bridge has no firmware
            args = (*args, "--firmware", fw)
        return cls.start_command([sys.executable, "-m", "hil_sim.cli", *args], timeout_s, tuple(args))

    @classmethod
    def start_command(cls, cmd: Sequence[str], timeout_s: float = STARTUP_TIMEOUT_S,
                      args: tuple[str, ...] | None = None, env: dict[str, str] | None = None) -> HilProcess:
        """Any command that prints `key: value` endpoint lines and then `ready` (e.g. an installed `cal-hil`
        or a bare protocol device); ``env`` replaces the environment when given."""
        label = " ".join(args) if args is not None else " ".join(cmd)
        # unbuffered bytes + os.read: a buffered reader could swallow lines that select() then never reports
        proc = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0, env=env)
        buf = b""
        deadline = time.monotonic() + timeout_s
        try:
            while b"ready\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise HilStartError(f"cal-hil {label}: no 'ready' within {timeout_s:.0f} s")
                r, _, _ = select.select([proc.stdout], [], [], left)
                if not r:
                    continue
                chunk = os.read(proc.stdout.fileno(), 4096)
                if not chunk:
                    proc.wait(timeout=5)
                    err = proc.stderr.read().decode(errors="replace").strip()
                    raise HilStartError(f"cal-hil {label} exited early ({proc.returncode}): {err}")
                buf += chunk
        except BaseException:
            _terminate(proc, STOP_TIMEOUT_S)
            raise
        endpoints: dict[str, str] = {}
        for line in buf.decode().splitlines():
            key, sep, value = line.strip().partition(": ")
            if sep:
                endpoints[key] = value
        return cls(proc, endpoints, tuple(args) if args is not None else tuple(cmd))

    def _read_stderr(self) -> None:
        f = self.proc.stderr
        if f is None:
            return
        try:
            while chunk := os.read(f.fileno(), 4096):
                self._err += chunk
                del self._err[:-_STDERR_KEEP]
        except (OSError, ValueError):
            pass  # closed by stop()

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM, wait, kill if needed; returns the exit status (idempotent). Keeps stderr in .stderr."""
        if self.returncode is None:
            _signal_and_wait(self.proc, timeout_s)
            self._drain.join(timeout=5)  # EOF on stderr follows the exit
            self.returncode = self.proc.returncode
            _close(self.proc)
        return self.returncode

    def problems(self) -> str | None:
        """After stop(): why this run was not clean (non-zero exit, `error:` or a traceback on stderr), or None."""
        if self.returncode is None:
            return None
        if self.returncode != 0:
            return f"cal-hil {' '.join(self.args)} exited with {self.returncode}"
        if "error:" in self.stderr or "Traceback" in self.stderr:
            return f"cal-hil {' '.join(self.args)} reported: {self.stderr.strip()[-500:]}"
        return None

    def __enter__(self) -> HilProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def wipe_board(camera_url: str, timeout_s: float = 10.0) -> None:
    """Wipe the whiteboard of the cal-hil serving `camera_url` (its snapshot URL or any URL on its port).
    OSError (one line) when nothing answers there."""
    import urllib.error
    import urllib.parse
    import urllib.request

    u = urllib.parse.urlsplit(camera_url)
    url = urllib.parse.urlunsplit((u.scheme or "http", u.netloc, "/wipe", "", ""))
    try:
        with urllib.request.urlopen(urllib.request.Request(url, data=b"", method="POST"), timeout=timeout_s) as r:
            if r.status != 204:
                raise OSError(f"{url} answered {r.status}, not 204: is that a cal-hil camera?")
    except urllib.error.HTTPError as e:
        raise OSError(f"{url} answered {e.code}: is that a cal-hil camera?") from None
    except (urllib.error.URLError, TimeoutError) as e:
        raise OSError(f"nothing answers at {url} ({getattr(e, 'reason', e)}); is cal-hil running?") from None


@contextmanager
def emulator(*args: str, timeout_s: float = STARTUP_TIMEOUT_S,
             stop_timeout_s: float = STOP_TIMEOUT_S) -> Iterator[HilProcess]:
    """``with emulator("--can", "slcan") as hil:`` a `cal-hil ARGS` subprocess for the block's duration.

    Raises HilStartError (one line, with cal-hil's own message) when it cannot start, e.g. a bad option.
    """
    h = HilProcess.start(*args, timeout_s=timeout_s)
    try:
        yield h
    finally:
        h.stop(stop_timeout_s)


def _signal_and_wait(proc: subprocess.Popen, timeout_s: float) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _close(proc: subprocess.Popen) -> None:
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()


def _terminate(proc: subprocess.Popen, timeout_s: float) -> None:
    _signal_and_wait(proc, timeout_s)
    _close(proc)
