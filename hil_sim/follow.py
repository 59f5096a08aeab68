"""The servos following the bridge firmware: what the backend's commands say, acted on when they change.

After every call that can change the firmware's servo commands (a host request, a tick, a shutdown)
the emulator calls `Follower.obey()`: goals (the setpoint stream) are compared every time and become
servo targets; the rest (torque, reboots, the settings a servo acts on, the bridge's counters) only
when the backend's `changes` moved, which keeps the per-setpoint cost to a few comparisons.
`latch(joint, bit)` is an XL430 shutdown: the error latches, torque drops, the firmware is told.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_proto.control_table import HardwareError, ticks_to_deg

from .arm import ArmPhysics
from .backend import DeviceBackend, ServoCommand
from .servos import Servos


@dataclass
class EmulatorEvents:
    """Counters a test or the checker can look at (host-invisible bookkeeping)."""

    watchdog_trips: int = 0
    estops: int = 0
    brownouts: int = 0
    overloads: int = 0
    overheats: int = 0
    setpoints: int = 0
    packets: int = 0
    torque_off_at: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


class Follower:
    """Keeps the arm and the servos in step with one backend instance (`reset` on every power-on)."""

    def __init__(self, arm: ArmPhysics, servos: Servos, events: EmulatorEvents, now_s: Callable[[], float]) -> None:
        self.arm, self.servos, self.events, self._now_s = arm, servos, events, now_s
        self.device: DeviceBackend | None = None

    def reset(self, device: DeviceBackend) -> None:
        """A fresh firmware instance: nothing it says has been obeyed yet; the servos reboot with it."""
        self.device = device
        self._seen: list[tuple | None] = [None, None, None]  # torque, reboots, settings last obeyed, per servo
        self._seen_goal: list[int | None] = [None, None, None]
        self._seen_counters = (0, 0)
        self._seen_changes = -1
        for s in self.servos.state:
            s.rebooted()

    def obey(self) -> None:
        """Act on what the firmware now tells the servos."""
        dev, goals, goal_deg = self.device, self._seen_goal, self.arm.goal_deg
        for i, c in enumerate(dev.commands):  # goals (the setpoint stream): compared every time
            g = c.goal_ticks
            if g != goals[i]:
                goals[i] = g
                goal_deg[i] = ticks_to_deg(g) - self.servos.zero_offset_deg[i]  # servo frame -> the link's angle
        if dev.changes == self._seen_changes:
            return
        self._seen_changes = dev.changes
        seen, torque_on = self._seen, self.arm.torque_on
        for i, c in enumerate(dev.commands):
            last = seen[i]
            if (last is None or c.torque != last[0] or c.reboots != last[1] or c.moving_threshold != last[2]
                    or c.temperature_limit_c != last[3] or c.torque != torque_on[i]):
                self._obey_servo(i, c, last)
        k = dev.counters
        if (k.estops, k.watchdog_trips) != self._seen_counters:
            e0, w0 = self._seen_counters
            self.events.estops += k.estops - e0
            self.events.watchdog_trips += k.watchdog_trips - w0
            self._seen_counters = (k.estops, k.watchdog_trips)

    def _obey_servo(self, i: int, c: ServoCommand, last: tuple | None) -> None:
        s, arm = self.servos[i], self.arm
        if last is None or c.reboots != last[1]:
            s.rebooted()
        if last is None or (c.moving_threshold, c.temperature_limit_c) != last[2:4]:
            s.configure(c)
        if c.torque != arm.torque_on[i]:
            if not c.torque:
                self.events.torque_off_at[i] = self._now_s()
                arm.torque_on[i] = False
            elif s.hw_error:  # an XL430 in shutdown keeps its torque off until rebooted
                self.device.shutdown(i, s.hw_error)
                self._seen_changes = self.device.changes
            else:
                arm.torque_on[i] = True
        self._seen[i] = (c.torque, c.reboots, c.moving_threshold, c.temperature_limit_c)

    def latch(self, i: int, bit: HardwareError) -> None:
        """An XL430 shutdown: the error bit latches, torque drops, the status alert bit rises."""
        s = self.servos[i]
        s.hw_error = int(s.hw_error | bit)
        if self.arm.torque_on[i]:
            self.events.torque_off_at[i] = self._now_s()
        self.arm.torque_on[i] = False
        self.device.shutdown(i, s.hw_error)
        self.obey()
        if bit & HardwareError.OVERLOAD:
            self.events.overloads += 1
        if bit & HardwareError.OVERHEATING:
            self.events.overheats += 1
