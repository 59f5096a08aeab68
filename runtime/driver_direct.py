"""The `dxl-direct` driver: DYNAMIXEL servos straight on a USB adapter (U2D2), no bridge.

Nothing on the bus knows the arm, so the profile is the arm, and connect() checks the servos against it
before anything can move: each id answers a ping with the model number of the profile's model row
(firmware_proto/servo_models.py), its stored min/max_position_limit are the profile's limits, and it is
in position control (operating mode 3, set while torque is off). Profile velocity and acceleration are
set to 0: the 10 ms goal stream is already the trajectory, a servo-side profile would only lag it.

Without a bridge, the driver keeps the status word itself: one SYNC READ of each servo's torque,
hardware error and Bus Watchdog (and, while waiting for a move, its `moving` flag) gives the same bits
the bridge reports. The watchdog is each servo's Bus Watchdog (address 98), armed with the profile's
watchdog_timeout_ms: a host that goes silent with torque on leaves the servos stopped where they are,
torque still on, goals refused until the next host clears it. The stop is torque off on every servo
(there is no latch on the bus: the power hub's switch is the hardware e-stop).
"""

from __future__ import annotations

import math

from firmware_proto.control_table import SERVO_TABLE, StatusWord
from firmware_proto.device_direct import BUS_WATCHDOG_ERROR, NO_BRIDGE
from firmware_proto.link import LinkError, LinkTimeout
from firmware_proto.link_serial import SerialLink
from firmware_proto.packet import BROADCAST_ID
from firmware_proto.profile import WATCHDOG_STEP_MS, DeviceProfile
from firmware_proto.servo_models import DXL_MODELS, model_text
from runtime.driver import (
    FAULT_TEXT,
    JOINT_NAMES,
    SERVO_STATUS_FIELDS,
    ArmDriver,
    DeviceInfo,
    DeviceMismatch,
    device_info_from_profile,
    servo_status,
    status_dict,
)
from runtime.profile_check import profile_reach, servo_disagreement

POSITION_CONTROL = 3  # operating_mode of the XL430 family
_F = SERVO_TABLE.by_name
# one SYNC READ for the light check (torque .. bus watchdog) and one that adds `moving` while a move runs
_CHECK = (_F["torque_enable"].address, _F["bus_watchdog"].end)  # 64..98
_POLL = (_F["torque_enable"].address, _F["moving"].end)  # 64..122
# status(): two spans, short enough to survive a noisy line (as the bridge driver's)
_SPANS = (_CHECK, (_F["moving"].address, _F["present_temperature"].end))  # 64..98, 122..147
_LIMITS = (_F["max_position_limit"].address, _F["min_position_limit"].end)  # 48..55


class DirectDriver(ArmDriver):
    topology = "dxl-direct"
    watchdog_hint = "set [device] watchdog_timeout_ms in the profile (500; each servo's Bus Watchdog)"
    estop_text = ("stop: torque off on every servo (a DYNAMIXEL bus has no latch: the next write turns torque on; "
                  "the power hub's switch is the hardware e-stop)")
    clear_estop_text = "Bus Watchdog errors cleared (nothing else latches on a DYNAMIXEL bus)"

    def __init__(self, link, profile: DeviceProfile | None = None) -> None:
        if profile is None:
            raise DeviceMismatch("dxl-direct needs the arm's profile: nothing on a DYNAMIXEL bus knows the arm; pass "
                                 "--profile ARM.toml")
        super().__init__(link, profile)
        self.profile: DeviceProfile = profile
        self.ids = tuple(j.id for j in profile.joints)
        if not isinstance(link, SerialLink):
            raise DeviceMismatch(f"a dxl-direct arm is reached over DYNAMIXEL serial (a U2D2 port: --port), not a "
                                 f"{type(link).__name__}; drop the CAN options")
        link.bridge_id = NO_BRIDGE  # no id on this bus has the bridge's table
        link.fence_id = self.ids[0]  # waiting out late replies asks a servo instead
        link.servo_ids = self.ids
        wd = profile.watchdog_timeout_ms
        self.watchdog_units = math.ceil(wd / WATCHDOG_STEP_MS) if wd else 0

    # ---- connect: every check before torque -------------------------------------------------------
    def connect(self) -> DeviceInfo:
        p = self.profile
        why = profile_reach(p)
        if why:
            raise DeviceMismatch(why)
        for j in p.joints:
            try:
                number = self._ping(j.id)
            except LinkTimeout as e:
                raise LinkTimeout(f"servo id {j.id} ({j.name}) does not answer on {self.link.channel}: check its id "
                                  "(cal-proto scan), baud rate (1 Mbps), cable and power") from e
            want = DXL_MODELS[j.model].number
            if number != want:
                raise DeviceMismatch(f"profile {p.source} says servo {j.id} ({j.name}) is a {model_text(want)}, it "
                                     f"reports {model_text(number)}; fix [joints.{j.name}] model or the servo id")
        lo, hi = _LIMITS
        got = self.link.sync_read(lo, hi - lo, self.ids)
        stored = {i: {n: int(_F[n].decode(got[i][_F[n].address - lo:_F[n].end - lo]))
                      for n in ("min_position_limit", "max_position_limit")} for i in self.ids}
        why = servo_disagreement(p, stored)
        if why:
            raise DeviceMismatch(why)
        self._settle_modes()
        self.info = device_info_from_profile(p)
        return self.info

    PING_RETRIES = 4  # enough for a noisy line; the link's 15, with their exponential backoff, take minutes

    def _ping(self, sid: int) -> int:
        retries, self.link.retries = self.link.retries, min(self.link.retries, self.PING_RETRIES)
        try:
            return self.link.ping(sid)
        finally:
            self.link.retries = retries

    def _settle_modes(self) -> None:
        """Position control and no servo-side profile. Operating mode is EEPROM: written only with torque off.
        Each field is one SYNC READ of all three servos (4 round trips, not 12)."""
        names = ("operating_mode", "torque_enable", "profile_velocity", "profile_acceleration")
        now = {n: self.link.sync_read(_F[n].address, _F[n].size, self.ids) for n in names}
        for j in self.profile.joints:
            mode, torque = (int(_F[n].decode(now[n][j.id])) for n in names[:2])
            if mode != POSITION_CONTROL:
                if torque:
                    raise DeviceMismatch(f"servo {j.id} ({j.name}) is in operating mode {mode} with torque on; turn "
                                         "its torque off (cal-proto write) so it can be set to position control (3)")
                self.link.write_field(j.id, "operating_mode", POSITION_CONTROL)
            for name in names[2:]:
                if int(_F[name].decode(now[name][j.id])):
                    self.link.write_field(j.id, name, 0)

    # ---- status, derived from the servos' own tables ----------------------------------------------------
    def _word(self, servos: dict[int, dict]) -> int:
        bits = StatusWord.READY
        if all(s["torque_enable"] for s in servos.values()):
            bits |= StatusWord.TORQUE_ON
        if any(s.get("moving") for s in servos.values()):
            bits |= StatusWord.MOVING
        if any(s["bus_watchdog"] == BUS_WATCHDOG_ERROR for s in servos.values()):
            bits |= StatusWord.WATCHDOG
        if any(s["hardware_error_status"] for s in servos.values()):
            bits |= StatusWord.HW_ERROR
        return int(bits)

    def _read(self, span: tuple[int, int], names: tuple[str, ...]) -> dict[int, dict]:
        lo, hi = span
        return servo_status([(lo, self.link.sync_read(lo, hi - lo, self.ids))], self.ids, names)

    def status_word(self) -> int:
        return self._word(self._read(_CHECK, ("torque_enable", "hardware_error_status", "bus_watchdog")))

    def poll_moving(self) -> tuple[tuple[bool, bool, bool], int | None]:
        s = self._read(_POLL, ("torque_enable", "hardware_error_status", "bus_watchdog", "moving"))
        return tuple(bool(s[i]["moving"]) for i in self.ids), self._word(s)  # type: ignore[return-value]

    def status(self) -> dict:
        spans = [(lo, self.link.sync_read(lo, hi - lo, self.ids)) for lo, hi in _SPANS]
        servos = servo_status(spans, self.ids, (*SERVO_STATUS_FIELDS, "bus_watchdog"))
        st = status_dict(self._word(servos), servos)
        st["faults"] = [f if f != FAULT_TEXT[StatusWord.WATCHDOG] else
                        "bus watchdog stopped the servos (host went silent)" for f in st["faults"]]
        return st

    def recover_stale_watchdog(self, st: dict) -> dict:
        """A Bus Watchdog error the previous host left (every exit leaves one once the bus goes quiet): the
        servos stopped and refuse goals until bus_watchdog is written 0. Cleared here, reported, not refused."""
        stale = [i for i, s in st["servos"].items() if s.get("bus_watchdog") == BUS_WATCHDOG_ERROR]
        if not stale:
            return st
        for i in stale:
            self.link.write_field(int(i), "bus_watchdog", 0)
        text = "bus watchdog stopped the servos (host went silent)"
        return {**st, "faults": [f for f in st["faults"] if f != text], "recovered_watchdog": True}

    # ---- commands ---------------------------------------------------------------------------------
    def torque(self, on: bool) -> None:
        """Torque on arms each servo's Bus Watchdog (it only acts while torque is on)."""
        super().torque(on)
        if on:
            for i in self.ids:
                self.link.write_field(i, "bus_watchdog", self.watchdog_units)

    def before_hold(self) -> None:
        """A servo in Bus Watchdog error refuses the pen-up goal: clear it and arm it again."""
        got = self.link.sync_read(_F["bus_watchdog"].address, 1, self.ids)
        for i in self.ids:
            if got[i][0] == BUS_WATCHDOG_ERROR:
                self.link.write_field(i, "bus_watchdog", 0)
                self.link.write_field(i, "bus_watchdog", self.watchdog_units)

    def clock_ms(self) -> int:
        return int(self.link.read_field(self.ids[0], "realtime_tick"))

    def watchdog_ms(self) -> int:
        return self.watchdog_units * WATCHDOG_STEP_MS

    def estop(self) -> None:
        """Torque off everywhere: a broadcast (every servo on the bus, no reply), then each servo, acknowledged."""
        torque = _F["torque_enable"]
        self.link.write(BROADCAST_ID, torque.address, b"\x00")
        for i in self.ids:
            try:
                self.link.write_field(i, "torque_enable", 0)
            except LinkError:
                continue  # the broadcast already asked it; one silent servo must not stop the others

    def clear_estop(self) -> None:
        """Nothing latches on a DYNAMIXEL bus; what stays set after a stop is a Bus Watchdog error: clear it."""
        for i in self.ids:
            self.link.write_field(i, "bus_watchdog", 0)

    def describe(self) -> str:
        models = ", ".join(f"{n} id {j.id} {j.model}" for n, j in zip(JOINT_NAMES, self.profile.joints, strict=True))
        return f"{self.profile.name} (dxl-direct: {models}) on {self.link.channel}"
