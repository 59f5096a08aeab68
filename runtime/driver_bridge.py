"""The `bridge` driver: our bridge board (id 200) in front of the servos.

The runtime learns the arm from the bridge's control table (geometry, limits, pen, camera), so one
runtime drives any arm that speaks the protocol; the bridge keeps the status word, the e-stop latch and
the host watchdog (docs/protocol.md). A profile given as well is checked against the device
(runtime/profile_check.py) before torque goes on.
"""

from __future__ import annotations

import sys
from dataclasses import replace

from firmware_proto.control_table import BRIDGE_TABLE, NO_MARKER, SERVO_TABLE, StatusWord, ticks_to_deg
from firmware_proto.link import HOST_PROTOCOL_VERSION, MIN_FIRMWARE_MAJOR, LinkError, LinkTimeout, VersionMismatch
from firmware_proto.profile import Page, Pen, WritingBox
from firmware_proto.servo_models import model_text
from runtime import kinematics as K
from runtime.driver import (
    FAULT_TEXT,
    JOINT_NAMES,
    ArmDriver,
    DeviceInfo,
    DeviceMismatch,
    servo_status,
    status_dict,
)
from runtime.profile_check import check_profile

# Two short spans rather than one 83-byte read: short replies survive a noisy line far more often.
_SPANS = ((SERVO_TABLE["torque_enable"].address, SERVO_TABLE["hardware_error_status"].end),  # 64..71
          (SERVO_TABLE["moving"].address, SERVO_TABLE["present_temperature"].end))  # 122..147


def decode_bridge(raw: bytes) -> dict[str, int | str]:
    """The whole bridge table read in one request, decoded field by field."""
    return {f.name: f.decode(raw[f.address:f.end]) for f in BRIDGE_TABLE.fields if f.end <= len(raw)}


def device_info_from_table(t: dict[str, int | str], bridge_id: int) -> DeviceInfo:
    d10 = 10.0
    geom = K.ArmGeometry(
        upper_mm=int(t["upper_link"]) / d10, fore_mm=int(t["fore_link"]) / d10,
        elbow_branch="right" if int(t["elbow_branch"]) == 0 else "left",
        shoulder=K.Limits(int(t["shoulder_min"]) / d10, int(t["shoulder_max"]) / d10),
        elbow=K.Limits(int(t["elbow_min"]) / d10, int(t["elbow_max"]) / d10),
        pen=K.Limits(int(t["pen_min"]) / d10, int(t["pen_max"]) / d10))
    box = WritingBox(center_mm=(int(t["box_center_x"]) / d10, int(t["box_center_y"]) / d10),
                     size_mm=int(t["box_size"]) / d10, marker_size_mm=int(t["marker_size"]) / d10,
                     marker_dict=str(t["marker_dict"]) or "DICT_4X4_50",
                     marker_ids=tuple(int(t[f"marker_id_{c}"]) for c in ("tl", "tr", "br", "bl")))
    pen = Pen(contact_z=int(t["pen_contact_z"]) / 1000.0, width_at_contact_px=int(t["pen_width_at_contact"]) / 1000.0,
              width_at_zero_px=int(t["pen_width_at_zero"]) / 1000.0,
              lift_mm_per_unit=int(t["pen_lift_mm_per_unit"]) / 1000.0)
    page_ids = tuple(int(t.get(f"page_marker_id_{c}", NO_MARKER)) for c in ("tl", "tr", "br", "bl"))
    page = None if NO_MARKER in page_ids else Page(
        (int(t["page_center_x"]) / d10, int(t["page_center_y"]) / d10),
        (int(t["page_width"]) / d10, int(t["page_height"]) / d10), page_ids,
        glyph_mm=box.size_mm, spacing_mm=0.0, line_mm=int(t["page_height"]) / d10)
    return DeviceInfo(
        model_number=int(t["model_number"]), firmware_version=int(t["firmware_version"]),
        protocol_version=int(t["protocol_version"]), profile_name=str(t["profile_name"]), geom=geom, box=box, pen=pen,
        home_deg=(int(t["shoulder_home"]) / d10, int(t["elbow_home"]) / d10, int(t["pen_home"]) / d10),
        camera_url=str(t["camera_url"]),
        servo_ids=(int(t["shoulder_id"]), int(t["elbow_id"]), int(t["pen_id"])), bridge_id=bridge_id, page=page)


def check_versions(t: dict[str, int | str]) -> None:
    proto, fw = int(t["protocol_version"]), int(t["firmware_version"])
    if proto != HOST_PROTOCOL_VERSION:
        raise VersionMismatch(f"device speaks protocol version {proto}, cal-runtime speaks {HOST_PROTOCOL_VERSION}; "
                              "use a matching cal-robot release or reflash the bridge")
    if fw < MIN_FIRMWARE_MAJOR:
        raise VersionMismatch(f"bridge firmware {fw} is older than the required {MIN_FIRMWARE_MAJOR}; update it")


class BridgeDriver(ArmDriver):
    topology = "bridge"
    watchdog_hint = "set it back with `cal-proto write 200 watchdog_timeout 500`"
    estop_text = "e-stop latched: torque off on all servos (clear with --clear-estop)"
    clear_estop_text = "e-stop cleared (torque is still off; the next write turns it on)"

    def connect(self) -> DeviceInfo:
        """Read the bridge table, gate on versions, learn geometry (narrowed to the servos' stored limits)."""
        bid = self.link.bridge_id
        try:
            self._quick(lambda: self.link.ping(bid))
        except LinkTimeout as e:
            if not self._no_bridge(e):
                self.link.ping(bid)  # a noisy line, perhaps: now with every retry the link has
        self.table = decode_bridge(self.read_chunked(bid, 0, BRIDGE_TABLE["profile_name"].end))
        page0 = BRIDGE_TABLE["page_center_x"].address  # the page registers, after the RAM area
        raw = bytes(page0) + self.read_chunked(bid, page0, BRIDGE_TABLE.size - page0)
        self.table.update({k: v for k, v in decode_bridge(raw).items() if BRIDGE_TABLE[k].address >= page0})
        check_versions(self.table)
        self.info = self._narrow_to_servo_limits(device_info_from_table(self.table, bid))
        self.link.servo_ids = self.info.servo_ids
        if self.profile is not None:  # the arm the user says this is: refused before torque where it is not
            check_profile(self.profile, self.link, self.table)
            # its calibration (cal-proto calibrate-arm): links finer than the table's 0.1 mm, and the servos'
            # zero offsets, which the bridge table has no field for
            p = self.profile
            self.info = replace(self.info, geom=replace(self.info.geom, upper_mm=p.upper_mm, fore_mm=p.fore_mm,
                                                        zero_deg=K.ArmGeometry.from_profile(p).zero_deg))
        return self.info

    QUICK_RETRIES = 2  # a first look with few retries: their exponential backoff makes 15 take minutes

    def _quick(self, ask):
        retries, self.link.retries = self.link.retries, min(self.link.retries, self.QUICK_RETRIES)
        try:
            return ask()
        finally:
            self.link.retries = retries

    def _no_bridge(self, err: LinkTimeout) -> bool:
        """No bridge answered a first look. If a servo answers and the bridge still does not, this is a direct
        arm run without its profile: say so. True when the bridge answered after all (it was only slow, as a
        loaded emulator's first reply is)."""
        try:
            model = self._quick(lambda: self.link.ping(self.link.servo_ids[0]))
        except LinkError:
            return False
        try:
            self._quick(lambda: self.link.ping(self.link.bridge_id))
            return True
        except LinkTimeout:
            pass
        raise DeviceMismatch(f"no bridge (id {self.link.bridge_id}) answers on {self.link.channel}, but servo id "
                             f"{self.link.servo_ids[0]} does ({model_text(model)}): a DYNAMIXEL arm without a bridge; "
                             "pass --profile ARM.toml with [device] topology = \"dxl-direct\" (see "
                             "firmware_proto/profiles/xl430_direct_v1.toml)") from err

    def _narrow_to_servo_limits(self, info: DeviceInfo) -> DeviceInfo:
        """Plan inside what each servo will actually accept, not only what the bridge advertises.

        A servo whose stored position limits were narrowed (by a tool, or left from another arm) refuses
        goals outside them with DATA_LIMIT, and a SYNC WRITE has no reply to say so: planning against the
        bridge's wider range would leave that joint frozen while the run reports success."""
        geom = info.geom
        narrowed = {}
        for name, sid in zip(JOINT_NAMES, info.servo_ids, strict=True):
            lo = ticks_to_deg(int(self.link.read_field(sid, "min_position_limit")))
            hi = ticks_to_deg(int(self.link.read_field(sid, "max_position_limit")))
            lim = getattr(geom, name)
            new = K.Limits(max(lim.min_deg, lo), min(lim.max_deg, hi))
            if new != lim:
                if name == "pen" or new.min_deg >= new.max_deg:
                    # the pen's z -> angle map spans the bridge's full pen range, so it cannot be narrowed
                    raise DeviceMismatch(f"servo {sid} ({name}) position limits {lo:.1f}..{hi:.1f} deg do not cover "
                                         f"the joint's {lim.min_deg:.1f}..{lim.max_deg:.1f} deg; restore them with "
                                         "`cal-proto write` (min/max_position_limit) or a factory reset")
                print(f"warning: servo {sid} ({name}) accepts only {new.min_deg:.1f}..{new.max_deg:.1f} deg (its "
                      f"stored position limits), narrower than the bridge's {lim.min_deg:.1f}..{lim.max_deg:.1f}; "
                      "planning inside them", file=sys.stderr)
                narrowed[name] = new
        return replace(info, geom=replace(geom, **narrowed)) if narrowed else info

    def read_chunked(self, dev_id: int, addr: int, size: int, chunk: int = 32) -> bytes:
        """A long read as several short ones: on a noisy line a short exchange survives far more often
        (each has its own retries), where one 190-byte reply would almost never arrive intact."""
        return b"".join(self.link.read(dev_id, a, min(chunk, addr + size - a)) for a in range(addr, addr + size, chunk))

    def status_word(self) -> int:
        return int(self.link.read_field(self._info().bridge_id, "status_word"))

    def status(self) -> dict:
        """Bridge status word (decoded) and per servo: error bits, moving, load, position, voltage, temperature."""
        info = self._info()
        word = self.status_word()
        spans = [(lo, self.link.sync_read(lo, hi - lo, info.servo_ids)) for lo, hi in _SPANS]
        return status_dict(word, servo_status(spans, info.servo_ids))

    def recover_stale_watchdog(self, st: dict) -> dict:
        """The bridge lifted the pen and dropped torque when the previous host went silent: what every clean
        exit leaves behind. Enabling torque again clears it, so it is reported, not refused."""
        stale = FAULT_TEXT[StatusWord.WATCHDOG]
        if stale in st["faults"]:
            st = {**st, "faults": [f for f in st["faults"] if f != stale], "recovered_watchdog": True}
        return st

    def clock_ms(self) -> int:
        return int(self.link.read_field(self._info().bridge_id, "realtime_tick"))

    def watchdog_ms(self) -> int:
        return int(self.link.read_field(self._info().bridge_id, "watchdog_timeout"))

    def estop(self) -> None:
        self.link.estop()

    def clear_estop(self) -> None:
        self.link.write_field(self._info().bridge_id, "estop", 0)

    def describe(self) -> str:
        i = self._info()
        return (f"{i.profile_name} model 0x{i.model_number:04X} firmware {i.firmware_version} protocol "
                f"{i.protocol_version} on {self.link.channel}")
