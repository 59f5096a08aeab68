"""The device-backend seam: the bridge firmware the emulator runs, chosen by name (`cal-hil --firmware NAME`).

A backend is the firmware of the bridge together with the servo control tables it serves: every
protocol byte and every table value is its business. The emulator keeps simulated time, the
physics, the ink, the camera and the servos' own behaviour (heat, overload, stall, their measured
state). The whole contract, in both directions:

host side (the emulator passes on what the host sent, at simulated time `now_ms`):
    feed(data, now_ms) -> bytes       serial bytes in (whole instruction frames), status bytes out
    feed_frame(frame, body, now_ms)   one frame the emulator's StreamDecoder accepted (CRC checked) and
                                      its unstuffed body; default feed(frame): a backend that decodes
                                      its own bytes (c, qemu) keeps doing so, python skips a 2nd check
    can_handle(msg, now_ms) -> [msg]  one CAN frame in (cal_robot.dbc), reply frames out
    can_poll(now_ms) -> [msg]         periodic frames due now (heartbeat, error onsets)
    tick(now_ms)                      the firmware's own timers (the host watchdog); every 10 ms
servo side:
    commands -> [ServoCommand] x 3    what the bridge tells each servo (shoulder, elbow, pen): goal
                                      ticks, torque, the settings the servo acts on, a reboot count
    counters -> BridgeCounters        e-stop engagements and watchdog trips so far
    changes -> int                    bumped whenever counters or a command other than its goal
                                      change (goals, the setpoint stream, are compared every call)
    sense(feedback x 3, camera_ok)    the servos' measured state in XL430 units, given before the
                                      backend answers anything the host can read
    shutdown(joint, hw_error)         a servo latched a hardware error: its torque is off (and stays
                                      off until it is rebooted) and `hardware_error_status` reads it
    set_camera_url(url)               where the camera serves (the bridge's camera_url field)

Rules: `now_ms` is whole milliseconds of simulated time and never goes back; the emulator looks at
`changes` after every call that can change the commands (feed, can_handle, tick, shutdown), so a
backend may update them as it likes inside a call; counters only grow; a backend keeps no wall
clock and does no I/O. A power cycle (the brownout fault) is a new instance from the table.

Backends live in `BACKENDS` (name -> "module:Class", imported on first use, as python-can's
interfaces are, or the class itself); a new one is one module plus one row.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, NamedTuple

from firmware_proto.profile import DeviceProfile

if TYPE_CHECKING:
    import can

JOINTS = ("shoulder", "elbow", "pen")  # the order of commands / feedback, and of the arm's joints

BACKENDS: dict[str, str | type[DeviceBackend]] = {
    "python": "hil_sim.backend_python:PythonBackend",
    "c": "hil_sim.backend_c:CBackend",
    "qemu": "hil_sim.backend_qemu:QemuBackend",
    "dxl-direct": "hil_sim.backend_direct:DirectBackend",  # no bridge: `cal-hil --topology dxl-direct`
}


class BackendError(ValueError):
    """An unknown backend name, or one that cannot be loaded."""


@dataclass(slots=True)
class ServoCommand:
    """What the bridge tells one servo; the backend updates it, the emulator reads it."""

    goal_ticks: int
    torque: bool = False
    moving_threshold: int = 10  # XL430 units of 0.229 rpm
    temperature_limit_c: int = 72
    reboots: int = 0  # times this servo was rebooted (a reboot clears its latched hardware error)


@dataclass(slots=True)
class BridgeCounters:
    estops: int = 0  # e-stop engagements
    watchdog_trips: int = 0  # host-silence torque-offs


class ServoFeedback(NamedTuple):
    """One servo's measured state in its control-table units."""

    position: int  # ticks, within the position limits
    velocity: int  # 0.229 rpm
    load: int  # 0.1 %, -1000..1000
    pwm: int  # -885..885
    moving: int  # 0 / 1
    moving_status: int  # bit 0 in position, bit 1 profile ongoing
    temperature: int  # deg C
    voltage: int  # 0.1 V
    hw_error: int  # hardware_error_status bits


class DeviceBackend(ABC):
    """The bridge firmware behind the emulator (see the module doc for the contract)."""

    name: ClassVar[str] = ""
    # True: the firmware serves the host itself on `host_port` (a pty: qemu); the emulator then hands it the
    # servos' state before every tick instead of on host reads, and closes it with the emulator
    external_host: ClassVar[bool] = False
    host_port: str = ""

    def __init__(self, profile: DeviceProfile) -> None:
        self.profile = profile
        self.bridge_id = profile.bridge_id
        self.changes = 0  # bump on every change of `counters` or of a command field but goal_ticks

    @property
    @abstractmethod
    def commands(self) -> Sequence[ServoCommand]: ...

    @property
    @abstractmethod
    def counters(self) -> BridgeCounters: ...

    @abstractmethod
    def feed(self, data: bytes, now_ms: int) -> bytes: ...

    def feed_frame(self, frame: bytes, body: bytes, now_ms: int) -> bytes:
        """An already-checked frame (`body`: its instruction + params, unstuffed); answered as feed(frame)."""
        return self.feed(frame, now_ms)

    @abstractmethod
    def can_handle(self, msg: can.Message, now_ms: int) -> list[can.Message]: ...

    @abstractmethod
    def can_poll(self, now_ms: int) -> list[can.Message]: ...

    @abstractmethod
    def tick(self, now_ms: int) -> None: ...

    @abstractmethod
    def sense(self, feedback: Sequence[ServoFeedback], camera_ok: bool) -> None: ...

    @abstractmethod
    def shutdown(self, joint: int, hw_error: int) -> None: ...

    @abstractmethod
    def set_camera_url(self, url: str) -> None: ...


def backend_class(name: str) -> type[DeviceBackend]:
    """The backend class registered as `name`; BackendError names the known ones."""
    try:
        entry = BACKENDS[name]
    except KeyError:
        raise BackendError(f"unknown firmware backend '{name}'; known: {', '.join(BACKENDS)}") from None
    if not isinstance(entry, str):
        return entry
    module, _, cls = entry.partition(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError, OSError) as e:
        raise BackendError(f"firmware backend '{name}' cannot be loaded: {e}") from None
