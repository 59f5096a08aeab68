"""Protocol 2.0 packets: spec vectors byte-exact, CRC/stuffing agree with dynamixel-sdk, round trips."""

from __future__ import annotations

import pytest
from dynamixel_sdk import PacketHandler
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto import packet as P
from firmware_proto.vectors import load_vectors, packet_from_dict, packet_to_dict

VEC = load_vectors()
SDK = PacketHandler(2.0)
EXAMPLES = 100  # per property below (4 properties -> 400 cases)


@pytest.mark.parametrize("v", VEC["frames"], ids=[v["name"] for v in VEC["frames"]])
def test_vector_decodes_and_encodes_byte_exact(v: dict) -> None:
    wire = bytes.fromhex(v["hex"])
    pkt = packet_from_dict(v["packet"])
    assert P.decode_frame(wire) == pkt
    assert P.encode(pkt) == wire
    assert packet_to_dict(pkt) == v["packet"]


def test_issue_vectors_present_and_exact() -> None:
    assert P.encode(P.Ping(1)) == bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
    st_ = P.decode_frame(bytes.fromhex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"))
    assert st_ == P.Status(1, 0, bytes((0x06, 0x04, 0x26)))
    assert st_.data[0] | st_.data[1] << 8 == 1030  # model number of the manual's example servo
    sources = {v["source"] for v in VEC["frames"]}
    assert any("e-manual" in s for s in sources)


def test_crc_check_value_is_crc16_buypass() -> None:
    assert P.crc16(b"123456789") == 0xFEE8 == int(VEC["crc"]["check_123456789"], 16)


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.binary(max_size=300))
def test_crc_matches_dynamixel_sdk(data: bytes) -> None:
    assert P.crc16(data) == SDK.updateCRC(0, list(data), len(data))


def _sdk_stuff(body: bytes) -> bytes:
    # dynamixel-sdk stuffs a full packet list in place; give it header + length + body + CRC room.
    n = len(body) + 2
    pkt = list(P.HEADER) + [0x01, n & 0xFF, n >> 8] + list(body) + [0, 0]
    out = SDK.addStuffing(pkt)
    length = out[5] | out[6] << 8
    return bytes(out[7:7 + length - 2])


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x55]), max_size=40))
def test_stuffing_matches_dynamixel_sdk(body_list: list[int]) -> None:
    body = bytes([0x03]) + bytes(body_list)  # an instruction byte first, as on the wire
    ours = P.stuff(body)
    assert ours == _sdk_stuff(body)
    assert P.unstuff(ours) == body
    k = ours.find(b"\xff\xff\xfd")
    while k >= 0:  # every FF FF FD on the wire is followed by the stuffing FD, so no header can appear
        assert ours[k + 3:k + 4] == b"\xfd"
        k = ours.find(b"\xff\xff\xfd", k + 1)


ids = st.one_of(st.integers(0, P.MAX_ID), st.just(P.BROADCAST_ID))
small = st.binary(max_size=24)
addr = st.integers(0, 0xFFFF)
packets = st.one_of(
    st.builds(P.Ping, ids),
    st.builds(P.Read, ids, addr, addr),
    st.builds(P.Write, ids, addr, small),
    st.builds(P.RegWrite, ids, addr, small),
    st.builds(P.Action, ids),
    st.builds(P.FactoryReset, ids, st.sampled_from([0x01, 0x02, 0xFF])),
    st.builds(P.Reboot, ids),
    st.builds(P.SyncRead, addr, addr, st.lists(st.integers(0, 252), max_size=8).map(tuple)),
    st.builds(P.FastSyncRead, addr, addr, st.lists(st.integers(0, 252), max_size=8).map(tuple)),
    st.integers(0, 6).flatmap(lambda n: st.builds(
        P.SyncWrite, addr, st.just(n), st.dictionaries(st.integers(0, 252), st.binary(min_size=n, max_size=n),
                                                       max_size=6))),
    st.builds(P.BulkRead, st.lists(st.tuples(st.integers(0, 252), addr, addr), max_size=6).map(tuple)),
    st.builds(P.BulkWrite, st.lists(st.tuples(st.integers(0, 252), addr, small), max_size=5).map(tuple)),
    st.builds(P.Status, ids, st.integers(0, 255), small),
)


@settings(max_examples=EXAMPLES, deadline=None)
@given(packets)
def test_round_trip_every_instruction(pkt: P.Packet) -> None:
    wire = P.encode(pkt)
    assert wire.startswith(P.HEADER)
    assert P.decode_frame(wire) == pkt
    # the SDK's CRC accepts every frame we build (its removeStuffing is not used as an oracle: it is not
    # the exact inverse of its own addStuffing for some FF/FD runs)
    assert SDK.updateCRC(0, list(wire), len(wire) - 2) == wire[-2] | wire[-1] << 8


@settings(max_examples=EXAMPLES, deadline=None)
@given(packets, st.data())
def test_any_single_bit_flip_is_rejected_or_changes_nothing(pkt: P.Packet, data: st.DataObject) -> None:
    wire = bytearray(P.encode(pkt))
    bit = data.draw(st.integers(0, len(wire) * 8 - 1))
    wire[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(P.PacketError):
        P.decode_frame(bytes(wire))  # CRC-16 detects every single-bit error


@pytest.mark.parametrize("frame, msg", [
    (b"\xff\xff\xfd\x00\x01", "too short"),
    (bytes.fromhex("FF FF FE 00 01 03 00 01 19 4E"), "bad header"),
    (bytes.fromhex("FF FF FD 00 FF 03 00 01 19 4E"), "bad id"),
    (bytes.fromhex("FF FF FD 00 01 02 00 01 19 4E"), "bad length"),
    (bytes.fromhex("FF FF FD 00 01 04 00 01 19 4E"), "length field says"),
    (bytes.fromhex("FF FF FD 00 01 03 00 01 19 4F"), "CRC mismatch"),
])
def test_decode_errors_name_the_problem(frame: bytes, msg: str) -> None:
    with pytest.raises(P.PacketError, match=msg):
        P.decode_frame(frame)


def test_bad_stuffing_rejected_even_with_valid_crc() -> None:
    body = bytes.fromhex("03 10 00 FF FF FD 01")  # FF FF FD not followed by FD
    head = P.HEADER + bytes((1, len(body) + 2, 0)) + body
    frame = head + P.crc16(head).to_bytes(2, "little")
    with pytest.raises(P.PacketError, match="stuffing"):
        P.decode_frame(frame)


def test_status_without_error_byte_is_malformed_and_unknown_instruction_is_kept() -> None:
    with pytest.raises(P.PacketError, match="STATUS"):
        P.decode_frame(P.build_frame(1, b"\x55"))
    u = P.decode_frame(P.build_frame(1, b"\x7f\x01\x02"))
    assert isinstance(u, P.UnknownInstruction) and u.instruction == 0x7F and u.raw_params == b"\x01\x02"
    bad_read = P.decode_frame(P.build_frame(1, b"\x02\x84\x00"))  # READ needs 4 parameter bytes
    assert isinstance(bad_read, P.UnknownInstruction) and "READ" in bad_read.reason


def test_encode_refuses_impossible_packets() -> None:
    with pytest.raises(P.PacketError, match="id 253"):
        P.encode(P.Ping(253))
    with pytest.raises(P.PacketError, match="exceeds"):
        P.encode(P.Write(1, 0, bytes(P.MAX_LENGTH)))
    with pytest.raises(P.PacketError, match="expected 4"):
        P.encode(P.SyncWrite(116, 4, {1: b"\x00"}))


def test_status_error_byte_fields() -> None:
    s = P.Status(3, 0x80 | P.StatusError.DATA_LIMIT)
    assert s.alert and s.code == P.StatusError.DATA_LIMIT == 6
    assert [e.value for e in P.StatusError] == [0, 1, 2, 3, 4, 5, 6, 7]
