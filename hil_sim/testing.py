"""pytest fixtures for hardware-in-the-loop tests: `cal-hil` as a real subprocess on real ptys.

Enable them with `pytest_plugins = ["hil_sim.testing"]` in a conftest (tests/conftest.py does).

Fixtures
- `hil`: one emulator per test, defaults (fast mode, serial pty, camera). A `HilProcess` with
  `.serial`, `.can_slcan`, `.camera`, `.stream` (None when not served) and `.args`.
- `hil_factory`: `hil_factory("--faults", "corrupt=0.01", "--can", "slcan")` starts one with extra
  `cal-hil` arguments; every process it started is stopped at the end of the test.
- `hil_module`: one default emulator shared by a whole test module (cheaper; tests must not
  depend on each other's state).

Teardown sends SIGTERM, waits for a clean exit (exit status 0), kills after 5 s if it must, and
closes the pipes; the ptys go with the process. A process that exited non-zero or wrote `error:` /
a traceback to stderr (e.g. the emulator failed on host data it was fed) fails the test.
Outside pytest, `HilProcess.start(...)` is a context manager:
`with HilProcess.start("--can", "slcan") as h: ...`.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import pytest

STARTUP_TIMEOUT_S = 30.0


class HilStartError(RuntimeError):
    """cal-hil exited or stayed silent before printing its `ready` line."""


class HilProcess:
    """A running `cal-hil` and the endpoints it printed."""

    def __init__(self, proc: subprocess.Popen, endpoints: dict[str, str], args: tuple[str, ...]) -> None:
        self.proc = proc
        self.endpoints = endpoints
        self.args = args
        self.returncode: int | None = None
        self.stderr = ""  # what the process wrote to stderr, after stop()

    serial = property(lambda self: self.endpoints.get("serial"))
    can_slcan = property(lambda self: self.endpoints.get("can-slcan"))
    camera = property(lambda self: self.endpoints.get("camera"))
    stream = property(lambda self: self.endpoints.get("stream"))

    @property
    def slcan_channel(self) -> str | None:
        """python-can `slcan` channel string for the CAN pty."""
        return f"{self.can_slcan}@1000000" if self.can_slcan else None

    @classmethod
    def start(cls, *args: str, timeout_s: float = STARTUP_TIMEOUT_S) -> HilProcess:
        cmd = [sys.executable, "-m", "hil_sim.cli", *args]
        # unbuffered bytes + os.read: a buffered reader could swallow lines that select() then never reports
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
        endpoints: dict[str, str] = {}
        deadline = time.monotonic() + timeout_s
        buf = b""
        try:
            while b"ready\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise HilStartError(f"cal-hil {' '.join(args)}: no 'ready' within {timeout_s:.0f} s")
                r, _, _ = select.select([proc.stdout], [], [], left)
                if not r:
                    continue
                chunk = os.read(proc.stdout.fileno(), 4096)
                if not chunk:
                    proc.wait(timeout=5)
                    err = proc.stderr.read().decode(errors="replace").strip()
                    raise HilStartError(f"cal-hil {' '.join(args)} exited early ({proc.returncode}): {err}")
                buf += chunk
        except BaseException:
            _terminate(proc)
            raise
        for line in buf.decode().splitlines():
            key, sep, value = line.strip().partition(": ")
            if sep:
                endpoints[key] = value
        return cls(proc, endpoints, tuple(args))

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, wait, kill if needed; returns the exit status (idempotent). Keeps stderr in .stderr."""
        if self.returncode is None:
            self.returncode, self.stderr = _terminate(self.proc, timeout_s)
        return self.returncode

    def __enter__(self) -> HilProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _terminate(proc: subprocess.Popen, timeout_s: float = 5.0) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    err = b""
    if proc.stderr is not None:
        err = proc.stderr.read() or b""
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()
    return proc.returncode, err.decode(errors="replace") if isinstance(err, bytes) else str(err)


@pytest.fixture
def hil_factory() -> Iterator[Callable[..., HilProcess]]:
    started: list[HilProcess] = []

    def start(*args: str) -> HilProcess:
        h = HilProcess.start(*args)
        started.append(h)
        return h

    yield start
    bad = []
    for h in started:
        rc = h.stop()
        if rc != 0:
            bad.append(f"cal-hil {' '.join(h.args)} exited with {rc}")
        elif "error:" in h.stderr or "Traceback" in h.stderr:
            bad.append(f"cal-hil {' '.join(h.args)} reported: {h.stderr.strip()[-500:]}")
    assert not bad, "; ".join(bad)


@pytest.fixture
def hil(hil_factory: Callable[..., HilProcess]) -> HilProcess:
    return hil_factory()


@pytest.fixture(scope="module")
def hil_module() -> Iterator[HilProcess]:
    h = HilProcess.start()
    yield h
    assert h.stop() == 0, "cal-hil did not exit cleanly"
    assert "error:" not in h.stderr and "Traceback" not in h.stderr, h.stderr[-500:]
