"""The `python` firmware backend: the protocol model of the bridge in firmware_proto.

`ControlTableDevice` answers the serial packets and holds the tables; `CanDeviceAdapter` (made
when the first CAN frame arrives, since it loads cantools) maps CAN frames onto the same device.
The device's hooks keep `commands` and `counters` current as packets are applied.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from firmware_proto.control_table import StatusWord
from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import DeviceProfile

from .arm import DT
from .backend import JOINTS, BridgeCounters, DeviceBackend, ServoCommand, ServoFeedback

if TYPE_CHECKING:
    import can

    from firmware_proto.can_device import CanDeviceAdapter


_INDEX = {role: i for i, role in enumerate(JOINTS)}  # bridge: absent


class PythonBackend(DeviceBackend):
    name = "python"

    def __init__(self, profile: DeviceProfile) -> None:
        super().__init__(profile)
        self._now_s = 0.0
        dev = self._new_device(profile, on_goal=self._on_goal, on_torque=self._on_torque,
                               on_estop=self._on_estop, on_reboot=self._on_reboot, on_write=self._on_write,
                               clock=lambda: self._now_s)
        dev.on_watchdog = self._on_watchdog
        self.device = dev
        self._can: CanDeviceAdapter | None = None
        self._commands = [self._command_of(dev.id_of(role)) for role in JOINTS]
        self._counters = BridgeCounters()

    def _new_device(self, profile: DeviceProfile, **hooks) -> ControlTableDevice:
        """The device model (a subclass may run other firmware behind the same interface: backend_c)."""
        return ControlTableDevice(profile, **hooks)

    def _new_can(self, device) -> CanDeviceAdapter:
        from firmware_proto.can_device import CanDeviceAdapter

        return CanDeviceAdapter(device)

    def _command_of(self, sid: int) -> ServoCommand:
        dev = self.device
        return ServoCommand(int(dev.get(sid, "goal_position")), bool(dev.get(sid, "torque_enable")),
                            int(dev.get(sid, "moving_threshold")), int(dev.get(sid, "temperature_limit")))

    def _joint(self, dev_id: int) -> int | None:
        u = self.device.units.get(dev_id)
        return None if u is None else _INDEX.get(u.role)

    # ---- device hooks -> commands / counters
    def _on_goal(self, dev_id: int, ticks: int) -> None:  # every setpoint, three times
        u = self.device.units.get(dev_id)
        i = None if u is None else _INDEX.get(u.role)
        if i is not None:
            self._commands[i].goal_ticks = ticks

    def _on_torque(self, dev_id: int, enabled: bool) -> None:
        i = self._joint(dev_id)
        if i is not None:
            self._commands[i].torque = enabled
            self.changes += 1

    def _on_estop(self, latched: bool) -> None:
        if latched:
            self._counters.estops += 1
            self.changes += 1

    def _on_watchdog(self) -> None:
        self._counters.watchdog_trips += 1
        self.changes += 1

    def _on_reboot(self, dev_id: int) -> None:
        i = self._joint(dev_id)
        if i is not None:  # a factory reset may have rewritten the EEPROM settings too
            c = self._commands[i]
            fresh = self._command_of(dev_id)
            fresh.reboots = c.reboots + 1
            self._commands[i] = fresh
            self.changes += 1

    def _on_write(self, dev_id: int, name: str, value: int | str) -> None:
        if name != "moving_threshold" and name != "temperature_limit":  # called for every field: keep it cheap
            return
        i = self._joint(dev_id)
        if i is None:
            return
        if name == "moving_threshold":
            self._commands[i].moving_threshold = int(value)
        else:
            self._commands[i].temperature_limit_c = int(value)
        self.changes += 1

    # ---- the seam
    @property
    def commands(self) -> Sequence[ServoCommand]:
        return self._commands

    @property
    def counters(self) -> BridgeCounters:
        return self._counters

    def feed(self, data: bytes, now_ms: int) -> bytes:
        self._now_s = now_s = now_ms * DT
        return self.device.feed(data, now_s=now_s)

    def feed_frame(self, frame: bytes, body: bytes, now_ms: int) -> bytes:
        self._now_s = now_s = now_ms * DT
        return self.device.feed_checked(frame[4], body, now_s=now_s)

    @property
    def can(self) -> CanDeviceAdapter:
        if self._can is None:
            self._can = self._new_can(self.device)
        return self._can

    def can_handle(self, msg: can.Message, now_ms: int) -> list[can.Message]:
        self._now_s = now_ms * DT
        return self.can.handle(msg)

    def can_poll(self, now_ms: int) -> list[can.Message]:
        self._now_s = now_s = now_ms * DT
        return self.can.poll(now_s)

    def tick(self, now_ms: int) -> None:
        self._now_s = now_s = now_ms * DT
        self.device.tick(now_s)

    def sense(self, feedback: Sequence[ServoFeedback], camera_ok: bool) -> None:
        dev = self.device
        put = dev.set_internal
        for role, fb in zip(JOINTS, feedback, strict=True):
            sid = dev.id_of(role)
            put(sid, "present_position", fb.position)
            put(sid, "present_velocity", fb.velocity)
            put(sid, "present_load", fb.load)
            put(sid, "present_pwm", fb.pwm)
            put(sid, "moving", fb.moving)
            put(sid, "moving_status", fb.moving_status)
            put(sid, "present_temperature", fb.temperature)
            put(sid, "present_input_voltage", fb.voltage)
            put(sid, "hardware_error_status", fb.hw_error)
        if camera_ok:
            b = dev.bridge_id
            put(b, "status_word", int(dev.get(b, "status_word")) | int(StatusWord.CAMERA_OK))

    def shutdown(self, joint: int, hw_error: int) -> None:
        dev = self.device
        sid = dev.id_of(JOINTS[joint])
        self._commands[joint].torque = False
        self.changes += 1
        dev.set_internal(sid, "torque_enable", 0)
        dev.set_internal(sid, "hardware_error_status", hw_error)

    def set_camera_url(self, url: str) -> None:
        self.device.set_internal(self.device.bridge_id, "camera_url", url)
