"""ControlTableDevice: every instruction, the error rules, EEPROM lock, e-stop, watchdog, hooks."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto import packet as P
from firmware_proto.control_table import (
    BRIDGE_TABLE,
    SERVO_TABLE,
    Access,
    HardwareError,
    StatusWord,
    bridge_table,
    deg_to_ticks,
    servo_table,
    ticks_to_deg,
)
from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import load_profile
from firmware_proto.stream import StreamDecoder
from firmware_proto.vectors import load_vectors

PROFILE = load_profile()

# (address, size, access) of XL430-W250 fields, typed in from the ROBOTIS e-manual control table.
XL430 = {
    "model_number": (0, 2, "R"), "model_information": (2, 4, "R"), "firmware_version": (6, 1, "R"),
    "id": (7, 1, "RW-EEPROM"), "baud_rate": (8, 1, "RW-EEPROM"), "return_delay_time": (9, 1, "RW-EEPROM"),
    "drive_mode": (10, 1, "RW-EEPROM"), "operating_mode": (11, 1, "RW-EEPROM"),
    "secondary_id": (12, 1, "RW-EEPROM"), "protocol_type": (13, 1, "RW-EEPROM"),
    "homing_offset": (20, 4, "RW-EEPROM"), "moving_threshold": (24, 4, "RW-EEPROM"),
    "temperature_limit": (31, 1, "RW-EEPROM"), "max_voltage_limit": (32, 2, "RW-EEPROM"),
    "min_voltage_limit": (34, 2, "RW-EEPROM"), "pwm_limit": (36, 2, "RW-EEPROM"),
    "velocity_limit": (44, 4, "RW-EEPROM"), "max_position_limit": (48, 4, "RW-EEPROM"),
    "min_position_limit": (52, 4, "RW-EEPROM"), "shutdown": (63, 1, "RW-EEPROM"),
    "torque_enable": (64, 1, "RW"), "led": (65, 1, "RW"), "status_return_level": (68, 1, "RW"),
    "registered_instruction": (69, 1, "R"), "hardware_error_status": (70, 1, "R"),
    "velocity_i_gain": (76, 2, "RW"), "velocity_p_gain": (78, 2, "RW"), "position_d_gain": (80, 2, "RW"),
    "position_i_gain": (82, 2, "RW"), "position_p_gain": (84, 2, "RW"), "bus_watchdog": (98, 1, "RW"),
    "goal_pwm": (100, 2, "RW"), "goal_velocity": (104, 4, "RW"), "profile_acceleration": (108, 4, "RW"),
    "profile_velocity": (112, 4, "RW"), "goal_position": (116, 4, "RW"), "realtime_tick": (120, 2, "R"),
    "moving": (122, 1, "R"), "moving_status": (123, 1, "R"), "present_pwm": (124, 2, "R"),
    "present_load": (126, 2, "R"), "present_velocity": (128, 4, "R"), "present_position": (132, 4, "R"),
    "velocity_trajectory": (136, 4, "R"), "position_trajectory": (140, 4, "R"),
    "present_input_voltage": (144, 2, "R"), "present_temperature": (146, 1, "R"),
}


def u32(v: int) -> bytes:
    return v.to_bytes(4, "little", signed=True)


class Host:
    """Drives a device with encoded packets and decodes its replies."""

    def __init__(self, **hooks) -> None:
        self.dev = ControlTableDevice(PROFILE, **hooks)
        self.dec = StreamDecoder()

    def __call__(self, pkt: P.Packet, now_s: float | None = None) -> list[P.Status]:
        return self.dec.feed(self.dev.feed(P.encode(pkt), now_s))

    def one(self, pkt: P.Packet) -> P.Status:
        (r,) = self(pkt)
        return r


def test_servo_table_matches_xl430_manual() -> None:
    for name, (addr, size, access) in XL430.items():
        f = SERVO_TABLE[name]
        assert (f.address, f.size, f.access.value) == (addr, size, access), name
    assert SERVO_TABLE["model_number"].default == 1060


def test_tables_have_no_overlaps_and_document_every_field() -> None:
    for t in (SERVO_TABLE, BRIDGE_TABLE):
        for f in t.fields:
            assert f.unit is not None and f.range_text()
            assert t.field_at(f.address) is f and t.field_at(f.end - 1) is f
    for name in ("model_number", "protocol_version", "upper_link", "fore_link", "pen_contact_z", "pen_width_at_zero",
                 "box_center_x", "camera_url", "estop", "watchdog_timeout", "status_word"):
        assert name in BRIDGE_TABLE


def test_deg_ticks_contract() -> None:
    assert deg_to_ticks(0) == 2048 and deg_to_ticks(90) == 3072 and deg_to_ticks(-180) == 0
    assert ticks_to_deg(2048) == 0.0 and ticks_to_deg(3072) == 90.0
    for d in (-150.0, -10.0, 12.5, 179.0):
        assert abs(ticks_to_deg(deg_to_ticks(d)) - d) <= 360 / 4096 / 2


def test_profile_is_exposed_through_the_bridge_table() -> None:
    h = Host()
    t = bridge_table(PROFILE)
    rd = h.one(P.Read(200, 0, t.size)).data
    val = {f.name: f.decode(rd[f.address:f.end]) for f in t.fields}
    assert val["model_number"] == PROFILE.model_number and val["protocol_version"] == 2
    assert val["upper_link"] == round(PROFILE.upper_mm * 10) and val["fore_link"] == round(PROFILE.fore_mm * 10)
    assert val["pen_contact_z"] == round(PROFILE.pen.contact_z * 1000)
    assert val["box_center_y"] == round(PROFILE.box.center_mm[1] * 10)
    assert val["shoulder_max"] == round(PROFILE.shoulder.max_deg * 10)
    assert val["marker_dict"] == PROFILE.box.marker_dict and val["profile_name"] == PROFILE.name
    assert val["watchdog_timeout"] == PROFILE.watchdog_timeout_ms
    lo, hi = deg_to_ticks(PROFILE.elbow.min_deg), deg_to_ticks(PROFILE.elbow.max_deg)
    assert servo_table(PROFILE, PROFILE.elbow)["max_position_limit"].max == hi
    st2 = h.one(P.Read(2, 48, 8)).data
    assert (int.from_bytes(st2[:4], "little"), int.from_bytes(st2[4:], "little")) == (hi, lo)


@pytest.mark.parametrize("v", load_vectors()["device"], ids=lambda v: v["name"])
def test_device_vectors(v: dict) -> None:
    dev = ControlTableDevice(PROFILE)
    assert dev.feed(bytes.fromhex(v["request"])) == bytes.fromhex(v["reply"])


def test_ping_and_broadcast_ping() -> None:
    h = Host()
    assert h.one(P.Ping(1)).data == bytes((0x24, 0x04, 46))
    replies = h(P.Ping(P.BROADCAST_ID))
    assert [r.id for r in replies] == [1, 2, 3, 200]
    assert h(P.Ping(9)) == []


def test_goal_limits_come_from_profile() -> None:
    goals: list[tuple[int, int]] = []
    h = Host(on_goal=lambda i, t: goals.append((i, t)))
    lo, hi = deg_to_ticks(PROFILE.shoulder.min_deg), deg_to_ticks(PROFILE.shoulder.max_deg)
    assert h.one(P.Write(1, 116, u32(lo))).code == 0
    assert h.one(P.Write(1, 116, u32(hi))).code == 0
    assert h.one(P.Write(1, 116, u32(lo - 1))).code == P.StatusError.DATA_LIMIT
    assert h.one(P.Write(1, 116, u32(hi + 1))).code == P.StatusError.DATA_LIMIT
    assert h.one(P.Write(1, 116, u32(4096))).code == P.StatusError.DATA_RANGE
    assert goals == [(1, lo), (1, hi)]
    # limits may be narrowed (torque off) but never widened past the profile
    assert h.one(P.Write(1, 48, u32(hi - 10))).code == 0
    assert h.one(P.Write(1, 116, u32(hi - 5))).code == P.StatusError.DATA_LIMIT
    assert h.one(P.Write(1, 48, u32(hi + 1))).code == P.StatusError.DATA_RANGE
    bridge = h.dev.get(200, "setpoints_rejected")
    assert bridge == 4 and h.dev.get(200, "status_word") & StatusWord.LIMIT_REJECT


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 3), st.integers(-2**31, 2**31 - 1))
def test_no_goal_outside_limits_is_ever_accepted(sid: int, goal: int) -> None:
    seen: list[int] = []
    h = Host(on_goal=lambda i, t: seen.append(t))
    h(P.SyncWrite(116, 4, {sid: u32(goal)}))
    r = h.one(P.Write(sid, 116, u32(goal)))
    joint = {1: PROFILE.shoulder, 2: PROFILE.elbow, 3: PROFILE.pen_joint}[sid]
    ok = deg_to_ticks(joint.min_deg) <= goal <= deg_to_ticks(joint.max_deg)
    assert (r.code == 0) == ok and seen == ([goal, goal] if ok else [])


def test_access_rules() -> None:
    h = Host()
    assert h.one(P.Write(1, 132, u32(0))).code == P.StatusError.ACCESS  # read-only
    assert h.one(P.Write(1, 14, b"\x00")).code == P.StatusError.ACCESS  # undefined address
    assert h.one(P.Write(1, 116, b"\x00\x08")).code == P.StatusError.DATA_LENGTH  # half a field
    assert h.one(P.Write(1, 147, b"\x00\x00")).code == P.StatusError.ACCESS  # past the table end
    assert h.one(P.Read(1, 140, 10)).code == P.StatusError.ACCESS
    assert h.one(P.Write(200, 0, b"\x00\x00")).code == P.StatusError.ACCESS
    assert h.one(P.Write(1, 11, b"\x01")).code == P.StatusError.DATA_RANGE  # only position mode
    assert h.one(P.Write(1, 65, b"\x02")).code == P.StatusError.DATA_RANGE
    # EEPROM only with torque off, as on the XL430
    assert h.one(P.Write(1, 64, b"\x01")).code == 0
    assert h.one(P.Write(1, 9, b"\x10")).code == P.StatusError.ACCESS
    assert h.one(P.Write(1, 64, b"\x00")).code == 0
    assert h.one(P.Write(1, 9, b"\x10")).code == 0
    # multi-field write is atomic: one bad field rejects all
    before = h.one(P.Read(1, 112, 8)).data
    assert h.one(P.Write(1, 112, u32(100) + u32(99999))).code == P.StatusError.DATA_RANGE
    assert h.one(P.Read(1, 112, 8)).data == before
    assert h.one(P.Write(1, 112, u32(100) + u32(3000))).code == 0
    assert h.dev.get(1, "profile_velocity") == 100 and h.dev.get(1, "goal_position") == 3000


def test_sync_and_bulk() -> None:
    h = Host()
    assert h(P.SyncWrite(116, 4, {1: u32(2100), 2: u32(2200), 3: u32(2300)})) == []
    got = h(P.SyncRead(116, 4, (3, 1, 7, 2)))
    assert [(r.id, int.from_bytes(r.data, "little")) for r in got] == [(3, 2300), (1, 2100), (2, 2200)]
    assert h(P.BulkWrite(((1, 65, b"\x01"), (2, 116, u32(2400))))) == []
    got = h(P.BulkRead(((1, 65, 1), (2, 116, 4), (200, 8, 1))))
    assert [(r.id, r.data) for r in got] == [(1, b"\x01"), (2, u32(2400)), (200, b"\x02")]
    fast = h.one(P.FastSyncRead(116, 4, (1, 2)))
    # error(1) id(1) data(4) crc(2) per device; Status.parse took device 1's error byte as `error`
    assert fast.id == P.BROADCAST_ID and fast.error == 0
    assert fast.data[0] == 1 and fast.data[1:5] == u32(2100)
    assert fast.data[7:9] == b"\x00\x02" and fast.data[9:13] == u32(2400)


def test_reg_write_and_action() -> None:
    goals: list[tuple[int, int]] = []
    h = Host(on_goal=lambda i, t: goals.append((i, t)))
    assert h.one(P.RegWrite(2, 116, u32(2500))).code == 0
    assert h.dev.get(2, "registered_instruction") == 1 and goals == []
    assert h.one(P.RegWrite(2, 116, u32(100))).code == P.StatusError.DATA_LIMIT  # checked when registered
    assert h(P.Action(P.BROADCAST_ID)) == []
    assert goals == [(2, 2500)] and h.dev.get(2, "registered_instruction") == 0
    assert h.one(P.Action(2)).code == P.StatusError.INSTRUCTION


def test_status_return_level() -> None:
    h = Host()
    assert h(P.Write(1, 68, b"\x01")) == []  # the new level already applies to this write's reply
    assert h(P.Write(1, 65, b"\x01")) == []  # writes no longer answered
    assert h.one(P.Read(1, 65, 1)).data == b"\x01"
    h(P.Write(1, 68, b"\x00"))
    assert h(P.Read(1, 65, 1)) == [] and h.one(P.Ping(1)).id == 1


def test_estop_latches_and_blocks_torque() -> None:
    events: list = []
    h = Host(on_torque=lambda i, on: events.append(("torque", i, on)), on_estop=lambda a: events.append(("estop", a)))
    for i in (1, 2, 3):
        assert h.one(P.Write(i, 64, b"\x01")).code == 0
    assert h.dev.get(200, "status_word") & StatusWord.TORQUE_ON
    r = h.one(P.Write(200, 176, b"\x01"))
    assert r.code == 0 and r.alert
    assert [h.dev.get(i, "torque_enable") for i in (1, 2, 3)] == [0, 0, 0]
    assert ("estop", True) in events and ("torque", 2, False) in events
    assert h.one(P.Write(1, 64, b"\x01")).code == P.StatusError.RESULT_FAIL
    assert h.dev.get(200, "status_word") & StatusWord.ESTOP
    assert h.one(P.Write(200, 176, b"\x00")).code == 0
    assert h.one(P.Write(1, 64, b"\x01")).code == 0


def test_watchdog_drops_torque_when_host_goes_silent() -> None:
    fired: list[bool] = []
    h = Host()
    h.dev.on_watchdog = lambda: fired.append(True)
    h(P.Write(1, 64, b"\x01"), now_s=100.0)
    h.dev.tick(100.4)
    assert h.dev.get(1, "torque_enable") == 1 and not fired
    h.dev.tick(100.6)  # > 500 ms of silence
    assert h.dev.get(1, "torque_enable") == 0 and fired
    assert h.dev.get(200, "status_word") & StatusWord.WATCHDOG
    h(P.Write(200, 178, b"\x00\x00"), now_s=101.0)  # watchdog 0 disables
    h(P.Write(1, 64, b"\x01"), now_s=101.0)
    assert not h.dev.get(200, "status_word") & StatusWord.WATCHDOG
    h.dev.tick(1000.0)
    assert h.dev.get(1, "torque_enable") == 1


def test_reboot_and_factory_reset() -> None:
    reboots: list[int] = []
    h = Host(on_reboot=reboots.append)
    h.one(P.Write(1, 9, b"\x20"))  # EEPROM
    h.one(P.Write(1, 65, b"\x01"))  # RAM
    h.dev.set_internal(1, "present_position", 2222)
    assert h.one(P.Reboot(1)).code == 0 and reboots == [1]
    assert h.dev.get(1, "led") == 0 and h.dev.get(1, "return_delay_time") == 0x20
    assert h.dev.get(1, "goal_position") == 2222  # holds where it is after reboot
    assert h.one(P.FactoryReset(1, 0xFF)).code == 0
    assert h.dev.get(1, "return_delay_time") == 0 and h.dev.get(1, "id") == 1
    assert h.one(P.FactoryReset(1, 0x07)).code == P.StatusError.DATA_RANGE
    h.one(P.Write(2, 9, b"\x20"))
    assert h(P.FactoryReset(P.BROADCAST_ID, 0xFF)) == []  # broadcast "reset all" is ignored
    assert h.dev.get(2, "return_delay_time") == 0x20
    assert h(P.FactoryReset(P.BROADCAST_ID, 0x02)) == []
    assert h.dev.get(2, "return_delay_time") == 0


def test_id_change_takes_effect_after_reply() -> None:
    h = Host()
    r = h.one(P.Write(3, 7, b"\x09"))
    assert r.id == 3 and r.code == 0
    assert h.one(P.Ping(9)).id == 9 and h(P.Ping(3)) == []
    assert h.one(P.Write(9, 7, b"\x01")).code == P.StatusError.DATA_RANGE  # id 1 is taken


def test_hardware_error_sets_alert_and_unknown_instruction() -> None:
    h = Host()
    h.dev.set_internal(2, "hardware_error_status", HardwareError.OVERHEATING)
    r = h.one(P.Read(2, SERVO_TABLE["hardware_error_status"].address, 1))
    assert r.alert and r.code == 0 and r.data == bytes((HardwareError.OVERHEATING,))
    assert h.dev.get(200, "status_word") & StatusWord.HW_ERROR
    assert h.one(P.UnknownInstruction(1, 0x7F, b"")).code == P.StatusError.INSTRUCTION
    h.dev.set_internal(200, "camera_url", "http://127.0.0.1:8080/snapshot.jpg")
    raw = h.one(P.Read(200, 64, 64)).data
    assert raw.rstrip(b"\x00") == b"http://127.0.0.1:8080/snapshot.jpg"


def test_feed_any_chunking_gives_the_same_replies() -> None:
    pkts = [P.Ping(1), P.Read(1, 132, 4), P.Write(2, 65, b"\x01"), P.SyncRead(65, 1, (1, 2, 3)), P.Ping(200)]
    wire = b"".join(P.encode(p) for p in pkts)
    whole = ControlTableDevice(PROFILE).feed(wire)
    dev = ControlTableDevice(PROFILE)
    bytewise = b"".join(dev.feed(wire[k:k + 1]) for k in range(len(wire)))
    assert bytewise == whole and len(StreamDecoder().feed(whole)) == 7


def test_access_enum_values() -> None:
    assert [a.value for a in Access] == ["R", "RW", "RW-EEPROM"]
