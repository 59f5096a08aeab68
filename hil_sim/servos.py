"""What the three servos do beyond the physics: heat, overload, latched hardware errors, what they measure.

An XL430 warms with its load (copper losses ~ load^2, 2 W at stall, 30 K/W to ambient, 2 J/K),
shuts down (hardware error latched, torque off until rebooted) when it passes its temperature
limit or holds >= 95 % of stall torque for 1 s without turning, and reports its state in its own
units: that report is the `ServoFeedback` the firmware backend gets.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_proto.control_table import HardwareError, deg_to_ticks
from firmware_proto.profile import DeviceProfile

from .arm import ArmPhysics
from .backend import ServoCommand, ServoFeedback

OVERLOAD_LOAD = 0.95  # fraction of stall torque ...
OVERLOAD_AFTER_S = 1.0  # ... held this long with the joint not moving -> overload error, torque off
STILL_DPS = 5.0  # slower than this counts as not moving, for the overload timer
AMBIENT_C = 25.0
NOMINAL_VOLTS = 6.0
BROWNOUT_VOLTS = 4.2


def threshold_dps(raw: int) -> float:
    """An XL430 moving_threshold (units of 0.229 rpm) in deg/s."""
    return raw * 0.229 * 6.0


@dataclass
class ServoState:
    """One servo's own state: heat, its latched error, the stall timer, the settings it acts on."""

    temperature_c: float = AMBIENT_C
    heater_w: float = 0.0  # extra heat (the overheat fault)
    hw_error: int = 0
    stall_s: float = 0.0
    moving_threshold_dps: float = threshold_dps(10)  # XL430 default moving_threshold
    temperature_limit_c: float = 72.0

    def configure(self, cmd: ServoCommand) -> None:
        self.moving_threshold_dps = threshold_dps(cmd.moving_threshold)
        self.temperature_limit_c = float(cmd.temperature_limit_c)

    def rebooted(self) -> None:
        self.hw_error = 0
        self.stall_s = 0.0


class Servos:
    """The three servos of the arm (shoulder, elbow, pen), in the arm's joint order."""

    def __init__(self, profile: DeviceProfile, arm: ArmPhysics) -> None:
        self.arm = arm
        self.state = [ServoState() for _ in range(3)]
        self._tick_lo = [deg_to_ticks(j.min_deg) for j in profile.joints]
        self._tick_hi = [deg_to_ticks(j.max_deg) for j in profile.joints]
        self._window = [j.servo.deadband_deg + j.servo.backlash_deg + 0.2 for j in profile.joints]
        # A servo reads the link's geometric angle + its zero offset (firmware_proto/profile.py, Joint): the
        # physics turns the links, the control table speaks the servo's frame. The pen's map has no offset.
        self.zero_offset_deg = (profile.shoulder.zero_offset_deg, profile.elbow.zero_offset_deg, 0.0)

    def __getitem__(self, i: int) -> ServoState:
        return self.state[i]

    def moving(self, i: int, state: tuple | None = None) -> bool:
        """Servo i is moving: turning faster than its moving threshold, or torque on and not yet within
        its in-position window (deadband + backlash + 0.2 deg) of the goal."""
        arm = self.arm
        st = state or arm.state()
        if abs(st[3 + i]) > self.state[i].moving_threshold_dps:
            return True
        return arm.torque_on[i] and abs(arm.goal_deg[i] - st[i]) > self._window[i]

    def any_moving(self) -> bool:
        st = self.arm.state()
        return self.moving(0, st) or self.moving(1, st) or self.moving(2, st)

    def warm(self, dt: float) -> list[tuple[int, HardwareError]]:
        """Advance heat and the overload timers by dt; the (servo, error bit) shutdowns now due, in order."""
        arm = self.arm
        vel = None
        load, torque_on = arm.load, arm.torque_on
        trips = []
        for i, s in enumerate(self.state):
            ld = load[i]
            s.temperature_c += dt * (2.0 * ld * ld + s.heater_w - (s.temperature_c - AMBIENT_C) / 30.0) / 2.0
            if torque_on[i] and not s.hw_error:
                if s.temperature_c > s.temperature_limit_c:
                    trips.append((i, HardwareError.OVERHEATING))
                elif abs(ld) >= OVERLOAD_LOAD:
                    vel = vel or arm.velocity_dps()
                    s.stall_s = s.stall_s + dt if abs(vel[i]) < STILL_DPS else 0.0
                    if s.stall_s >= OVERLOAD_AFTER_S:
                        trips.append((i, HardwareError.OVERLOAD))
                else:
                    s.stall_s = 0.0
        return trips

    def feedback(self, brownout: bool) -> list[ServoFeedback]:
        """What each servo measures now, in control-table units."""
        arm = self.arm
        st = arm.state()
        ang, vel, load = st[0:3], st[3:6], arm.load
        volts = BROWNOUT_VOLTS if brownout else NOMINAL_VOLTS - 0.15 * sum(abs(x) for x in load)
        out = []
        for i, s in enumerate(self.state):
            mv = self.moving(i, st)
            in_pos = abs(arm.goal_deg[i] - ang[i]) <= self._window[i]
            out.append(ServoFeedback(
                # the pot reads the end stop, not the solver's one-step overshoot past it (hil_sim/arm.py)
                min(max(deg_to_ticks(ang[i] + self.zero_offset_deg[i]), self._tick_lo[i]), self._tick_hi[i]),
                int(round(vel[i] / 6.0 / 0.229)),
                max(-1000, min(1000, int(round(load[i] * 1000)))),
                max(-885, min(885, int(round(load[i] * 885)))),
                1 if mv else 0,
                (0x01 if in_pos else 0) | (0x02 if mv else 0),
                int(round(s.temperature_c)),
                int(round(volts * 10)),
                s.hw_error))
        return out
