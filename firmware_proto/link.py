"""Host side of the wire: the `Link` interface, typed errors, and opening a backend by name.

python-can style: `open_link("serial", "/dev/pts/5", timeout_s=0.1)` picks a backend from the table
in firmware_proto/link_backends.py and returns an opened Link; every failure is a `LinkError` subclass
with a one-line message that says what to do. Backends: SerialLink (firmware_proto/link_serial.py,
DYNAMIXEL Protocol 2.0 over any pyserial URL) and CanLink (firmware_proto/link_can.py).
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from collections.abc import Iterable
from types import TracebackType

from firmware_proto.control_table import DEFAULT_BRIDGE_ID, Field, table_for
from firmware_proto.link_backends import BACKENDS
from firmware_proto.packet import (
    StatusError,
)

HOST_PROTOCOL_VERSION = 2  # the bridge table layout + Protocol 2.0 this host speaks
MIN_FIRMWARE_MAJOR = 3  # oldest bridge firmware major this host accepts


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
        self.fence_id = bridge_id  # whom a fence read asks: the bridge, or a servo on a bus without one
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
