"""The DBC message set and its cantools codec: round trips, id scheme, ranges, package data."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto import can_codec as cc


def _random_signals(name: str, draw) -> dict[str, int]:
    msg = cc.database().get_message_by_name(name)
    return {s.name: draw(st.integers(int(s.minimum), int(s.maximum))) // int(s.scale) * int(s.scale)
            for s in msg.signals}


def test_dbc_loads_from_package_data_with_every_message():
    names = {m.name for m in cc.database().messages}
    assert names == cc.HOST_MESSAGES | cc.ARM_MESSAGES
    assert not cc.HOST_MESSAGES & cc.ARM_MESSAGES


def test_every_frame_is_classic_standard_and_follows_the_id_scheme():
    seen_codes = set()
    for m in cc.database().messages:
        assert not m.is_extended_frame and not m.is_fd
        assert m.length <= 8
        assert m.frame_id <= 0x7FF
        assert cc.node_of(m.frame_id) == cc.DBC_NODE
        seen_codes.add(cc.function_code(m.frame_id))
        want_sender = "HOST" if m.name in cc.HOST_MESSAGES else "ARM"
        assert m.senders == [want_sender]
    assert len(seen_codes) == len(cc.database().messages)


def test_estop_outranks_everything_and_heartbeats_are_cyclic_100ms():
    ids = {m.name: m.frame_id for m in cc.database().messages}
    assert ids["ESTOP"] == min(ids.values())
    assert ids["ERROR"] < ids["SETPOINT"] < ids["REG_READ_REQ"]
    for hb in ("HOST_HEARTBEAT", "DEVICE_HEARTBEAT"):
        assert cc.database().get_message_by_name(hb).cycle_time == 100
    assert cc.HOST_HEARTBEAT_PERIOD_S == cc.DEVICE_HEARTBEAT_PERIOD_S == 0.1


def test_python_enums_match_the_dbc_value_tables():
    kind = cc.database().get_message_by_name("ERROR").get_signal_by_name("Kind").choices
    assert {int(k): str(v) for k, v in kind.items()} == {e.value: e.name for e in cc.ErrorKind}
    state = cc.database().get_message_by_name("DEVICE_HEARTBEAT").get_signal_by_name("State").choices
    assert {int(k): str(v) for k, v in state.items()} == {e.value: e.name for e in cc.ArmState}


@settings(max_examples=60, deadline=None)
@given(data=st.data(), name=st.sampled_from(sorted(cc.HOST_MESSAGES | cc.ARM_MESSAGES)),
       node=st.integers(1, cc.MAX_NODE))
def test_round_trip_every_message_any_node(data, name, node):
    signals = _random_signals(name, data.draw)
    msg = cc.encode(name, signals, node=node)
    assert msg.arbitration_id == cc.arbitration_id(name, node)
    assert cc.node_of(msg.arbitration_id) == node
    frame = cc.decode(msg)
    assert (frame.name, frame.node, frame.signals) == (name, node, signals)


def test_setpoint_byte_layout_is_little_endian_ticks_then_seq():
    msg = cc.encode("SETPOINT", {"ShoulderGoal": 0x0800, "ElbowGoal": 0x0A3D, "PenGoal": 0x0FFF, "Seq": 7})
    assert msg.arbitration_id == 0x101
    assert bytes(msg.data) == bytes.fromhex("00083D0AFF0F07")


def test_reg_read_resp_value_is_register_bytes_little_endian():
    raw = bytes([0x24, 0x04])  # XL430 model number 1060
    msg = cc.encode("REG_READ_RESP", {"ServoId": 1, "Address": 0, "Size": 2, "Error": 0, "Value": cc.value_le(raw)})
    assert bytes(msg.data) == bytes.fromhex("0100200024040000")
    f = cc.decode(msg)
    assert cc.bytes_le(f.signals["Value"], f.signals["Size"]) == raw


def test_encode_refuses_out_of_range_signal_naming_it():
    with pytest.raises(cc.CanCodecError, match="ShoulderGoal"):
        cc.encode("SETPOINT", {"ShoulderGoal": 4096, "ElbowGoal": 0, "PenGoal": 0, "Seq": 0})
    with pytest.raises(cc.CanCodecError, match="node id 16"):
        cc.arbitration_id("ESTOP", 16)
    with pytest.raises(cc.CanCodecError, match="no CAN message"):
        cc.encode("NOPE", {})


@pytest.mark.parametrize("msg, why", [
    (can.Message(arbitration_id=0x7F1, data=b"\0", is_extended_id=False), "not in"),
    (can.Message(arbitration_id=0x101, data=b"\0" * 3, is_extended_id=False), "3 data bytes, expected 7"),
    (can.Message(arbitration_id=0x101, data=b"\0" * 7, is_extended_id=True), "11-bit"),
    (can.Message(arbitration_id=0x011, is_remote_frame=True, dlc=1, is_extended_id=False), "11-bit"),
])
def test_decode_rejects_foreign_frames(msg, why):
    with pytest.raises(cc.CanCodecError, match=why):
        cc.decode(msg)


def test_broadcast_estop_decodes_as_node_zero():
    f = cc.decode(cc.encode("ESTOP", {"Engage": 1}, node=cc.BROADCAST_NODE))
    assert (f.name, f.node) == ("ESTOP", 0)


def test_value_helpers_bounds():
    assert cc.bytes_le(cc.value_le(b"\xff\xff\xff\xff"), 4) == b"\xff\xff\xff\xff"
    with pytest.raises(cc.CanCodecError):
        cc.value_le(b"\0" * 5)
    with pytest.raises(cc.CanCodecError):
        cc.value_le(b"")
