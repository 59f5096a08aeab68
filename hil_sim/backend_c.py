"""The `c` firmware backend: the C99 bridge firmware (firmware_proto/firmware, host build via ctypes).

Every protocol byte and table value comes from the C code an MCU runs; its servo outputs (the
`servo_goal` / `servo_torque` hooks of fw.h) become the servo commands that drive the pymunk servos.
The bookkeeping around the device is PythonBackend's; times reach the firmware as exact milliseconds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from firmware_proto.firmware.cdevice import CCanAdapter, CFirmwareDevice
from firmware_proto.profile import DeviceProfile

from .arm import DT
from .backend_python import PythonBackend

if TYPE_CHECKING:
    import can


class CBackend(PythonBackend):
    name = "c"

    def _new_device(self, profile: DeviceProfile, **hooks) -> CFirmwareDevice:
        return CFirmwareDevice(profile, **hooks)

    def _new_can(self, device: CFirmwareDevice) -> CCanAdapter:
        return CCanAdapter(device)

    def feed(self, data: bytes, now_ms: int) -> bytes:
        self._now_s = now_ms * DT
        return self.device.feed(data, now_ms=now_ms)

    def feed_frame(self, frame: bytes, body: bytes, now_ms: int) -> bytes:
        return self.feed(frame, now_ms)  # the C firmware decodes and checks every byte itself

    def can_handle(self, msg: can.Message, now_ms: int) -> list[can.Message]:
        self._now_s = now_ms * DT
        return self.can.handle(msg, now_ms=now_ms)

    def can_poll(self, now_ms: int) -> list[can.Message]:
        self._now_s = now_ms * DT
        return self.can.poll(now_ms=now_ms)

    def tick(self, now_ms: int) -> None:
        self._now_s = now_ms * DT
        self.device.tick(now_ms=now_ms)
