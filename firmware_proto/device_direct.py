"""DirectDevice: DYNAMIXEL servos on their own bus (a U2D2 and nothing else): no bridge id, no bridge table.

The same protocol state machine as ControlTableDevice (firmware_proto/device.py), minus the bridge:
only the servo ids answer; each servo has its model's table (firmware_proto/servo_models.py); and the
watchdog is each servo's own Bus Watchdog (address 98), as the ROBOTIS e-manual describes it for the
X series: with torque on and bus_watchdog = N > 0, a bus silent for more than N x 20 ms stops the servo
where it is (torque stays on), bus_watchdog reads -1 (255 as a byte) and every goal write is refused
with a range error until the host writes bus_watchdog = 0. There is no e-stop latch: a host stops the
arm by turning torque off (or the power hub's switch does).
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_proto.control_table import SERVO_TABLE
from firmware_proto.device import ControlTableDevice
from firmware_proto.packet import StatusError
from firmware_proto.profile import WATCHDOG_STEP_MS, DeviceProfile

NO_BRIDGE = -1  # the bridge_id of a bus without a bridge: no packet can name it
BUS_WATCHDOG_ERROR = 0xFF  # -1 as the 1-byte field holds it
_WATCHDOG = SERVO_TABLE["bus_watchdog"]
# goal_pwm .. goal_position: the "goal values" a bus watchdog error makes read-only
_GOALS = (SERVO_TABLE["goal_pwm"].address, SERVO_TABLE["goal_position"].end)


class DirectDevice(ControlTableDevice):
    def __init__(self, profile: DeviceProfile, **hooks: Callable | None) -> None:
        super().__init__(profile, **hooks)
        del self.units[self.bridge_id]
        self.bridge_id = NO_BRIDGE
        self.watchdog_trips = 0

    @property
    def estop_latched(self) -> bool:
        return False

    def tick(self, now_s: float | None = None) -> None:
        """Each servo's Bus Watchdog: a silent bus with its torque on stops it in place and latches the error."""
        now = self._clock() if now_s is None else now_s
        silent_ms = (now - self._last_rx) * 1000.0
        for i in self.servo_ids():
            u = self.units[i]
            n = int(u.get("bus_watchdog"))
            if 0 < n < BUS_WATCHDOG_ERROR and u.get("torque_enable") and silent_ms > n * WATCHDOG_STEP_MS:
                u.put(_WATCHDOG, BUS_WATCHDOG_ERROR)
                stop = int(u.get("present_position"))
                u.put(u.table["goal_position"], stop)
                self.watchdog_trips += 1
                if self.on_goal:
                    self.on_goal(i, stop)
                if self.on_watchdog:
                    self.on_watchdog()

    def _try_write(self, i: int, addr: int, data: bytes) -> StatusError:
        u = self.units[i]
        if (addr < _GOALS[1] and addr + len(data) > _GOALS[0] and u.get("bus_watchdog") == BUS_WATCHDOG_ERROR
                and not (addr <= _WATCHDOG.address < addr + len(data))):
            return StatusError.DATA_RANGE
        return super()._try_write(i, addr, data)

    # no bridge: nothing counts goals or keeps a status word
    def _goal_accepted(self) -> None:
        pass

    def _goal_rejected(self) -> None:
        pass

    def _torque_enabled(self) -> None:
        pass

