"""Control tables: the XL430-W250 layout for servo ids 1..3 and our own table for the bridge (id 200).

Addresses, sizes and units of the servo table follow the ROBOTIS XL430-W250 e-manual, so tools
written for that servo read and write these ids unchanged. The bridge table is ours (documented
in docs/protocol.md). A `Field` only describes layout and static range; `servo_table(profile, joint)`
and `bridge_table(profile)` give the per-device tables whose ranges and defaults come from the
device profile (so the goal-position limits a servo accepts are the profile's joint limits).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntFlag, StrEnum

from firmware_proto.profile import DeviceProfile, Joint
from firmware_proto.servo_models import DXL_MODELS

# the table speaks ticks: the unit helpers are re-exported here (defined once, in units.py)
from firmware_proto.units import TICK_CENTER as TICK_CENTER
from firmware_proto.units import TICKS_PER_REV, deg_to_ticks
from firmware_proto.units import ticks_to_deg as ticks_to_deg

XL430_MODEL_NUMBER = 1060
SERVO_FIRMWARE_VERSION = 46
DEFAULT_BRIDGE_ID = 200
DEFAULT_SERVO_IDS = {"shoulder": 1, "elbow": 2, "pen": 3}


class Access(StrEnum):
    R = "R"
    RW = "RW"
    EEPROM = "RW-EEPROM"  # writable only while torque is off (as on the XL430)


class StatusWord(IntFlag):
    """Bits of the bridge's status_word (address 180)."""

    READY = 0x0001  # tables loaded, device answering
    TORQUE_ON = 0x0002  # all three servos have torque enabled
    MOVING = 0x0004  # at least one servo reports moving
    ESTOP = 0x0008  # e-stop latched (write estop=0 or reboot the bridge to clear)
    WATCHDOG = 0x0010  # host went silent for watchdog_timeout with torque on; torque was dropped
    HW_ERROR = 0x0020  # a servo reports a nonzero hardware_error_status
    LIMIT_REJECT = 0x0040  # the latest goal-position write was rejected (DATA_LIMIT / DATA_RANGE)
    CAMERA_OK = 0x0080  # the camera endpoint is serving frames (set by the emulator / firmware)


class HardwareError(IntFlag):
    """Bits of a servo's hardware_error_status (address 70), as on the XL430 (ROBOTIS e-manual)."""

    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


# what each bit means to a maker; the runtime's fault messages and cal-proto both print these
HARDWARE_ERROR_TEXT = {HardwareError.INPUT_VOLTAGE: "input voltage out of range (brownout?)",
                       HardwareError.OVERHEATING: "overheating", HardwareError.MOTOR_ENCODER: "motor encoder",
                       HardwareError.ELECTRICAL_SHOCK: "electrical shock", HardwareError.OVERLOAD: "overload"}


def hardware_error_text(value: int) -> list[str]:
    """The bits set in a hardware_error_status value, in words (a bit we do not know as 'bit N')."""
    return [HARDWARE_ERROR_TEXT.get(1 << b, f"bit {b}") for b in range(8) if value >> b & 1]


DEVICE_MANAGED_BITS = (StatusWord.READY | StatusWord.TORQUE_ON | StatusWord.MOVING | StatusWord.ESTOP
                       | StatusWord.WATCHDOG | StatusWord.HW_ERROR | StatusWord.LIMIT_REJECT)


@dataclass(frozen=True)
class Field:
    name: str
    address: int
    size: int
    access: Access
    unit: str = ""
    min: int = 0
    max: int = 0
    default: int | str = 0
    signed: bool = False
    ascii: bool = False
    choices: tuple[int, ...] = ()
    doc: str = ""
    end: int = field(init=False, repr=False, compare=False, default=0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "end", self.address + self.size)  # hot in the device's write path

    def encode(self, value: int | str) -> bytes:
        if self.ascii:
            raw = str(value).encode("ascii")
            if len(raw) > self.size:
                raise ValueError(f"{self.name}: '{value}' longer than {self.size} bytes")
            return raw.ljust(self.size, b"\x00")
        return int(value).to_bytes(self.size, "little", signed=self.signed)

    def decode(self, raw: bytes) -> int | str:
        if self.ascii:
            return bytes(raw).split(b"\x00", 1)[0].decode("ascii", "replace")
        return int.from_bytes(raw, "little", signed=self.signed)

    def in_range(self, value: int | str) -> bool:
        if self.ascii:
            return True
        if self.choices:
            return value in self.choices
        return self.min <= int(value) <= self.max

    def range_text(self) -> str:
        if self.ascii:
            return f"ASCII, {self.size} bytes, NUL padded"
        if self.choices:
            return ", ".join(str(c) for c in self.choices)
        return f"{self.min} .. {self.max}"


class ControlTable:
    """An ordered set of fields with lookups by name and by address."""

    def __init__(self, name: str, fields: tuple[Field, ...], size: int) -> None:
        self.name = name
        self.fields = tuple(sorted(fields, key=lambda f: f.address))
        self.size = size
        self.by_name = {f.name: f for f in self.fields}
        self._at = [None] * size  # byte address -> field covering it
        for f in self.fields:
            if f.end > size:
                raise ValueError(f"{name}: field {f.name} runs past the table size {size}")
            for a in range(f.address, f.end):
                if self._at[a] is not None:
                    raise ValueError(f"{name}: fields {self._at[a].name} and {f.name} overlap at {a}")
                self._at[a] = f

    def __getitem__(self, name: str) -> Field:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"no field '{name}' in the {self.name} table; fields: {', '.join(self.by_name)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.by_name

    def field_at(self, address: int) -> Field | None:
        return self._at[address] if 0 <= address < self.size else None

    def with_ranges(self, **changes: dict) -> ControlTable:
        """A copy with some fields' range/default replaced: with_ranges(goal_position={'min': 10})."""
        fields = tuple(replace(f, **changes[f.name]) if f.name in changes else f for f in self.fields)
        return ControlTable(self.name, fields, self.size)

    def defaults(self) -> bytearray:
        mem = bytearray(self.size)
        for f in self.fields:
            mem[f.address:f.end] = f.encode(f.default)
        return mem


E, RW, R = Access.EEPROM, Access.RW, Access.R
RPM = "0.229 rpm"

_SERVO_FIELDS = (
    # EEPROM area
    Field("model_number", 0, 2, R, "", 0, 65535, XL430_MODEL_NUMBER, doc="1060 = XL430-W250"),
    Field("model_information", 2, 4, R, "", 0, 2**32 - 1, 0),
    Field("firmware_version", 6, 1, R, "", 0, 255, SERVO_FIRMWARE_VERSION),
    Field("id", 7, 1, E, "", 0, 252, 1),
    Field("baud_rate", 8, 1, E, "0:9600 1:57600 2:115200 3:1M 4:2M 5:3M 6:4M 7:4.5M", 0, 7, 3,
          doc="stored only; the transport sets the real rate"),
    Field("return_delay_time", 9, 1, E, "2 us", 0, 254, 0, doc="stored only; replies are immediate"),
    Field("drive_mode", 10, 1, E, "bits", 0, 13, 0),
    Field("operating_mode", 11, 1, E, "3 = position control", choices=(3,), default=3,
          doc="only position control exists on this arm"),
    Field("secondary_id", 12, 1, E, "", 0, 255, 255),
    Field("protocol_type", 13, 1, E, "", choices=(2,), default=2, doc="Protocol 2.0 only"),
    Field("homing_offset", 20, 4, E, "1 tick", -1044479, 1044479, 0, signed=True),
    Field("moving_threshold", 24, 4, E, RPM, 0, 1023, 10),
    Field("temperature_limit", 31, 1, E, "1 degC", 0, 100, 72),
    Field("max_voltage_limit", 32, 2, E, "0.1 V", 60, 140, 140),
    Field("min_voltage_limit", 34, 2, E, "0.1 V", 60, 140, 60),
    Field("pwm_limit", 36, 2, E, "0.113 %", 0, 885, 885),
    Field("velocity_limit", 44, 4, E, RPM, 0, 1023, 265),
    Field("max_position_limit", 48, 4, E, "1 tick", 0, 4095, 4095, doc="range = the profile's joint limits"),
    Field("min_position_limit", 52, 4, E, "1 tick", 0, 4095, 0, doc="range = the profile's joint limits"),
    Field("startup_configuration", 60, 1, E, "bits", 0, 3, 0),
    Field("shutdown", 63, 1, E, "bits", 0, 255, 52),
    # RAM area
    Field("torque_enable", 64, 1, RW, "", 0, 1, 0),
    Field("led", 65, 1, RW, "", 0, 1, 0),
    Field("status_return_level", 68, 1, RW, "0 ping only, 1 +reads, 2 all", 0, 2, 2),
    Field("registered_instruction", 69, 1, R, "", 0, 1, 0),
    Field("hardware_error_status", 70, 1, R, "bits", 0, 255, 0),
    Field("velocity_i_gain", 76, 2, RW, "", 0, 16383, 1000),
    Field("velocity_p_gain", 78, 2, RW, "", 0, 16383, 100),
    Field("position_d_gain", 80, 2, RW, "", 0, 16383, 4000),
    Field("position_i_gain", 82, 2, RW, "", 0, 16383, 0),
    Field("position_p_gain", 84, 2, RW, "", 0, 16383, 640),
    Field("feedforward_2nd_gain", 88, 2, RW, "", 0, 16383, 0),
    Field("feedforward_1st_gain", 90, 2, RW, "", 0, 16383, 0),
    Field("bus_watchdog", 98, 1, RW, "20 ms", 0, 127, 0,
          doc="dxl-direct: host silence with torque on -> the servo stops, reads 255 (-1), refuses goals until 0 "
              "is written; behind the bridge stored only (the bridge watchdog acts)"),
    Field("goal_pwm", 100, 2, RW, "0.113 %", -885, 885, 0, signed=True, doc="limit: +-pwm_limit"),
    Field("goal_velocity", 104, 4, RW, RPM, -1023, 1023, 0, signed=True, doc="limit: +-velocity_limit"),
    Field("profile_acceleration", 108, 4, RW, "214.577 rev/min^2", 0, 32767, 0),
    Field("profile_velocity", 112, 4, RW, RPM, 0, 32767, 0),
    Field("goal_position", 116, 4, RW, "1 tick", 0, 4095, 2048, signed=True,
          doc="limit: min_position_limit .. max_position_limit (else DATA_LIMIT)"),
    Field("realtime_tick", 120, 2, R, "1 ms", 0, 32767, 0),
    Field("moving", 122, 1, R, "", 0, 1, 0),
    Field("moving_status", 123, 1, R, "bits", 0, 255, 0),
    Field("present_pwm", 124, 2, R, "0.113 %", -885, 885, 0, signed=True),
    Field("present_load", 126, 2, R, "0.1 %", -1000, 1000, 0, signed=True),
    Field("present_velocity", 128, 4, R, RPM, -2**31, 2**31 - 1, 0, signed=True),
    Field("present_position", 132, 4, R, "1 tick", -2**31, 2**31 - 1, 2048, signed=True),
    Field("velocity_trajectory", 136, 4, R, RPM, -2**31, 2**31 - 1, 0, signed=True),
    Field("position_trajectory", 140, 4, R, "1 tick", -2**31, 2**31 - 1, 0, signed=True),
    Field("present_input_voltage", 144, 2, R, "0.1 V", 0, 255, 60),
    Field("present_temperature", 146, 1, R, "1 degC", 0, 255, 25),
    Field("backup_ready", 147, 1, R, "", 0, 1, 0),
)
SERVO_TABLE = ControlTable("servo (XL430-W250)", _SERVO_FIELDS, 148)

_I16 = (-32768, 32767)


def _geo(name: str, addr: int, unit: str, doc: str = "", signed: bool = False, size: int = 2) -> Field:
    lo, hi = _I16 if signed else (0, 65535)
    return Field(name, addr, size, R, unit, lo, hi, 0, signed=signed, doc=doc)


_BRIDGE_FIELDS = (
    Field("model_number", 0, 2, R, "", 0, 65535, 0, doc="profile device.model_number (0x0CA1)"),
    Field("model_information", 2, 4, R, "", 0, 2**32 - 1, 0),
    Field("firmware_version", 6, 1, R, "major", 0, 255, 0, doc="bridge firmware major version"),
    Field("id", 7, 1, R, "", 0, 252, DEFAULT_BRIDGE_ID),
    Field("protocol_version", 8, 1, R, "", 0, 255, 2, doc="2 = DYNAMIXEL Protocol 2.0 + this table layout"),
    Field("servo_count", 9, 1, R, "", 0, 255, 3),
    Field("shoulder_id", 10, 1, R, "", 0, 252, 1),
    Field("elbow_id", 11, 1, R, "", 0, 252, 2),
    Field("pen_id", 12, 1, R, "", 0, 252, 3),
    _geo("upper_link", 16, "0.1 mm", "shoulder -> elbow"),
    _geo("fore_link", 18, "0.1 mm", "elbow -> pen tip"),
    Field("elbow_branch", 20, 1, R, "0 right, 1 left", 0, 1, 0),
    # the box being written: the profile's writing box at power-on; a host writing glyphs on the page
    # writes it before each glyph, and the range (from the page) refuses a centre off the page
    Field("box_center_x", 22, 2, RW, "0.1 mm", *_I16, 0, signed=True,
          doc="writing-box centre, board frame; the host moves it on the page"),
    Field("box_center_y", 24, 2, RW, "0.1 mm", *_I16, 0, signed=True),
    Field("box_size", 26, 2, RW, "0.1 mm", 0, 65535, 0, doc="side of the 28 x 28 paper-unit box"),
    _geo("marker_size", 28, "0.1 mm", "ArUco marker side"),
    Field("marker_id_tl", 30, 1, R, "", 0, 255, 0),
    Field("marker_id_tr", 31, 1, R, "", 0, 255, 1),
    Field("marker_id_br", 32, 1, R, "", 0, 255, 2),
    Field("marker_id_bl", 33, 1, R, "", 0, 255, 3),
    _geo("pen_contact_z", 34, "0.001 paper unit", "brush touches the board below this z"),
    _geo("pen_width_at_contact", 36, "0.001 paper px"),
    _geo("pen_width_at_zero", 38, "0.001 paper px"),
    _geo("pen_lift_mm_per_unit", 40, "0.001 mm"),
    _geo("shoulder_min", 42, "0.1 deg", signed=True),
    _geo("shoulder_max", 44, "0.1 deg", signed=True),
    _geo("shoulder_home", 46, "0.1 deg", signed=True),
    _geo("elbow_min", 48, "0.1 deg", signed=True),
    _geo("elbow_max", 50, "0.1 deg", signed=True),
    _geo("elbow_home", 52, "0.1 deg", signed=True),
    _geo("pen_min", 54, "0.1 deg", "pen servo angle at z = 0", signed=True),
    _geo("pen_max", 56, "0.1 deg", "pen servo angle at z = 5", signed=True),
    _geo("pen_home", 58, "0.1 deg", signed=True),
    Field("camera_url", 64, 64, R, "", default="", ascii=True, doc="camera endpoint (set by the firmware/emulator)"),
    Field("marker_dict", 128, 16, R, "", default="DICT_4X4_50", ascii=True, doc="OpenCV ArUco dictionary name"),
    Field("profile_name", 144, 32, R, "", default="", ascii=True),
    # RAM area
    Field("estop", 176, 1, RW, "", 0, 1, 0, doc="write 1: all torque off, latched; write 0: clear"),
    Field("watchdog_timeout", 178, 2, RW, "1 ms", 0, 60000, 500, doc="0 disables; host silence -> torque off"),
    Field("status_word", 180, 2, R, "bits", 0, 65535, 0, doc="see StatusWord"),
    Field("realtime_tick", 182, 2, R, "1 ms", 0, 32767, 0),
    Field("setpoints_accepted", 184, 4, R, "count", 0, 2**32 - 1, 0),
    Field("setpoints_rejected", 188, 4, R, "count", 0, 2**32 - 1, 0),
    # the page (profile [page]; without one, the writing box itself): where the box registers may go
    _geo("page_center_x", 192, "0.1 mm", "page centre, board frame", signed=True),
    _geo("page_center_y", 194, "0.1 mm", "", signed=True),
    _geo("page_width", 196, "0.1 mm"),
    _geo("page_height", 198, "0.1 mm"),
    Field("page_marker_id_tl", 200, 1, R, "", 0, 255, 0, doc="the page's own markers (255: none)"),
    Field("page_marker_id_tr", 201, 1, R, "", 0, 255, 0),
    Field("page_marker_id_br", 202, 1, R, "", 0, 255, 0),
    Field("page_marker_id_bl", 203, 1, R, "", 0, 255, 0),
)
BRIDGE_TABLE = ControlTable("bridge", _BRIDGE_FIELDS, 204)
NO_MARKER = 255  # a page marker id register of a profile without [page]


def model_table(name: str) -> ControlTable:
    """The control table of one DYNAMIXEL model: SERVO_TABLE with its row (servo_models.py) applied."""
    try:
        m = DXL_MODELS[name]
    except KeyError:
        raise KeyError(f"unknown DYNAMIXEL model '{name}'; known: {', '.join(DXL_MODELS)}") from None
    new = tuple(Field(*spec[:3], Access(spec.access), *spec[4:8], signed=spec.signed)
                for spec in (*m.replaces, *m.adds))
    moved = {f.address for f in new}
    vmin, vmax = m.voltage_limit
    per_row = {"model_number": {"default": m.number, "doc": f"{m.number} = {m.name}"},
               "max_voltage_limit": {"min": vmin, "max": vmax, "default": vmax},
               "min_voltage_limit": {"min": vmin, "max": vmax, "default": vmin}}
    kept = tuple(replace(f, **per_row.get(f.name, {})) for f in SERVO_TABLE.fields if f.address not in moved)
    return ControlTable(f"servo ({m.name})", kept + new, SERVO_TABLE.size)


def table_for(dev_id: int, bridge_id: int = DEFAULT_BRIDGE_ID) -> ControlTable:
    """The layout an id answers with: the bridge's at `bridge_id` (the profile may move it), else a servo's."""
    return BRIDGE_TABLE if dev_id == bridge_id else SERVO_TABLE

# Joint degrees are stored as 0.1 deg, lengths as 0.1 mm, pen geometry as 1/1000.
SCALE_0_1 = 10
SCALE_MILLI = 1000


def joint_tick_limits(joint: Joint) -> tuple[int, int]:
    return deg_to_ticks(joint.min_deg), deg_to_ticks(joint.max_deg)


def servo_table(profile: DeviceProfile, joint: Joint) -> ControlTable:
    """The servo table of one joint: position limits (and their writable range) from the profile."""
    lo, hi = joint_tick_limits(joint)
    if not 0 <= lo < hi <= TICKS_PER_REV - 1:
        raise ValueError(f"joint {joint.name} limits map to ticks {lo}..{hi}, outside 0..4095")
    home = min(max(deg_to_ticks(joint.home_deg), lo), hi)
    rng = {"min": lo, "max": hi}
    return model_table(joint.model).with_ranges(
        id={"default": joint.id},
        max_position_limit={**rng, "default": hi},
        min_position_limit={**rng, "default": lo},
        goal_position={"default": home},
        present_position={"default": home},
    )


MIN_BOX_MM = 10.0  # the smallest box a host may ask for


def _box_ranges(p: DeviceProfile) -> dict[str, dict]:
    """The box registers' power-on values (the writing box) and ranges: the centre on the page, the side
    no larger than the page's height. That the whole box lies on the page and within reach is the host's
    check (runtime/page.py); the device keeps a host from putting the box anywhere else."""
    x0, y0, x1, y1 = p.page.bounds_mm if p.page is not None else (
        *p.box.paper_to_board(0, 28), *p.box.paper_to_board(28, 0))
    size_max = min(x1 - x0, y1 - y0)

    def rng(v: float, lo: float, hi: float) -> dict:
        return {"default": int(round(v * SCALE_0_1)), "min": int(round(lo * SCALE_0_1)),
                "max": int(round(hi * SCALE_0_1))}

    return {"box_center_x": rng(p.box.center_mm[0], x0, x1), "box_center_y": rng(p.box.center_mm[1], y0, y1),
            "box_size": rng(p.box.size_mm, min(MIN_BOX_MM, p.box.size_mm), size_max),
            "page_center_x": {"default": int(round((x0 + x1) / 2 * SCALE_0_1))},
            "page_center_y": {"default": int(round((y0 + y1) / 2 * SCALE_0_1))},
            "page_width": {"default": int(round((x1 - x0) * SCALE_0_1))},
            "page_height": {"default": int(round((y1 - y0) * SCALE_0_1))}}


def bridge_table(profile: DeviceProfile) -> ControlTable:
    """The bridge table with every geometry default taken from the profile."""
    p = profile

    def d(v: float, scale: int) -> dict:
        return {"default": int(round(v * scale))}

    ch = {
        "model_number": {"default": p.model_number},
        "firmware_version": {"default": p.firmware_version},
        "id": {"default": p.bridge_id},
        "protocol_version": {"default": p.protocol_version},
        "shoulder_id": {"default": p.shoulder.id},
        "elbow_id": {"default": p.elbow.id},
        "pen_id": {"default": p.pen_joint.id},
        "upper_link": d(p.upper_mm, SCALE_0_1),
        "fore_link": d(p.fore_mm, SCALE_0_1),
        "elbow_branch": {"default": 0 if p.elbow_branch == "right" else 1},
        **_box_ranges(p),
        "marker_size": d(p.box.marker_size_mm, SCALE_0_1),
        "pen_contact_z": d(p.pen.contact_z, SCALE_MILLI),
        "pen_width_at_contact": d(p.pen.width_at_contact_px, SCALE_MILLI),
        "pen_width_at_zero": d(p.pen.width_at_zero_px, SCALE_MILLI),
        "pen_lift_mm_per_unit": d(p.pen.lift_mm_per_unit, SCALE_MILLI),
        "marker_dict": {"default": p.box.marker_dict},
        "profile_name": {"default": p.name[:32]},
        "watchdog_timeout": {"default": p.watchdog_timeout_ms},
        "status_word": {"default": int(StatusWord.READY)},
    }
    page_ids = p.page.marker_ids if p.page is not None else (NO_MARKER,) * 4
    for k, mid, pid in zip(("tl", "tr", "br", "bl"), p.box.marker_ids, page_ids, strict=True):
        ch[f"marker_id_{k}"] = {"default": int(mid)}
        ch[f"page_marker_id_{k}"] = {"default": int(pid)}
    for j, key in ((p.shoulder, "shoulder"), (p.elbow, "elbow"), (p.pen_joint, "pen")):
        ch[f"{key}_min"] = d(j.min_deg, SCALE_0_1)
        ch[f"{key}_max"] = d(j.max_deg, SCALE_0_1)
        ch[f"{key}_home"] = d(j.home_deg, SCALE_0_1)
    return BRIDGE_TABLE.with_ranges(**ch)


def markdown_table(table: ControlTable) -> str:
    """The table as the Markdown docs/protocol.md embeds (a test keeps the two identical)."""
    rows = ["| Addr | Size | Name | Access | Unit | Range | Default | Notes |",
            "|---:|---:|---|---|---|---|---|---|"]
    for f in table.fields:
        default = f'"{f.default}"' if f.ascii else str(f.default)
        signed = "signed; " if f.signed else ""
        rows.append(f"| {f.address} | {f.size} | `{f.name}` | {f.access.value} | {f.unit} | {f.range_text()} | "
                    f"{default} | {signed}{f.doc} |")
    return "\n".join(rows)


def markdown_joint_limits(profile: DeviceProfile) -> str:
    """Per-joint goal-position limits of a profile (the ranges of addresses 48, 52 and 116)."""
    rows = ["| Joint | Id | Min deg | Max deg | Home deg | min_position_limit | max_position_limit |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for j in profile.joints:
        lo, hi = joint_tick_limits(j)
        rows.append(f"| {j.name} | {j.id} | {j.min_deg:g} | {j.max_deg:g} | {j.home_deg:g} | {lo} | {hi} |")
    return "\n".join(rows)
