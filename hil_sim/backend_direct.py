"""The `dxl-direct` backend: no bridge firmware at all, only the servos' own control tables on the bus.

What a U2D2 and three DYNAMIXEL servos are to a host: `DirectDevice` (firmware_proto/device_direct.py)
answers for the servo ids only, and its watchdog is each servo's Bus Watchdog. There is no CAN side and
no table that holds the camera's URL (a host is told it by option or profile). `cal-hil --topology
dxl-direct` runs it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from firmware_proto.device_direct import NO_BRIDGE, DirectDevice
from firmware_proto.profile import DeviceProfile

from .backend import ServoFeedback
from .backend_python import PythonBackend

if TYPE_CHECKING:
    import can


class DirectBackend(PythonBackend):
    name = "dxl-direct"

    def __init__(self, profile: DeviceProfile) -> None:
        super().__init__(profile)
        self.bridge_id = NO_BRIDGE
        self.camera_url = ""

    def _new_device(self, profile: DeviceProfile, **hooks) -> DirectDevice:
        return DirectDevice(profile, **hooks)

    def can_handle(self, msg: can.Message, now_ms: int) -> list[can.Message]:
        return []  # a DYNAMIXEL TTL bus carries no CAN frames

    def can_poll(self, now_ms: int) -> list[can.Message]:
        return []

    def sense(self, feedback: Sequence[ServoFeedback], camera_ok: bool) -> None:
        super().sense(feedback, camera_ok=False)  # no bridge status word to flag the camera in

    def set_camera_url(self, url: str) -> None:
        self.camera_url = url  # kept for the emulator's own use only: no servo table has a field for it
