"""The emulator's slcan (Lawicel) adapter core, then the real python-can slcan backend against it on a pty."""

from __future__ import annotations

import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil_sim.slcan_adapter import BITRATES, ERR, OK, SlcanAdapter, SlcanPtyServer, SlcanTcpServer


def _echo_plus_one(msg: can.Message) -> list[can.Message]:
    return [can.Message(arbitration_id=(msg.arbitration_id + 1) & 0x7FF, data=msg.data, is_extended_id=False)]


def test_python_can_open_burst_leaves_channel_open_at_1mbit():
    a = SlcanAdapter(default_bitrate=500_000)
    # What python-can's slcanBus sends at open with bitrate=1_000_000, without reading replies.
    out = a.feed(b"C\rS8\r\rO\rO\r")
    assert out == ERR + OK + OK + OK + ERR  # C while closed, S8, empty line, O, O while open
    assert a.is_open and not a.listen_only and a.bitrate == BITRATES[8] == 1_000_000


def test_transmit_goes_to_device_and_reply_comes_back_as_t_line():
    seen = []
    a = SlcanAdapter(lambda m: seen.append(m) or _echo_plus_one(m))
    a.feed(b"O\r")
    out = a.feed(b"t1013AABBCC\r")
    assert out == b"z\rt1023AABBCC\r"
    assert seen[0].arbitration_id == 0x101 and bytes(seen[0].data) == b"\xaa\xbb\xcc"
    assert not seen[0].is_extended_id


def test_extended_and_remote_frames():
    seen = []
    a = SlcanAdapter(lambda m: seen.append(m) or [])
    a.feed(b"O\r")
    assert a.feed(b"T1ABCDEF02BEEF\r") == b"Z\r"
    assert a.feed(b"r7FF0\r") == b"z\r"
    assert seen[0].is_extended_id and seen[0].arbitration_id == 0x1ABCDEF0 and bytes(seen[0].data) == b"\xbe\xef"
    assert seen[1].is_remote_frame and seen[1].arbitration_id == 0x7FF


@pytest.mark.parametrize("line", [
    b"t1013AABB",  # dlc says 3, two bytes given
    b"t10G1AA",  # bad hex in id
    b"t8001AA",  # 11-bit id > 0x7FF
    b"t1019" + b"00" * 9,  # dlc 9
    b"T2000000011AA",  # 29-bit id too large
    b"Q",  # unknown command
    b"S9",  # no S9 on a Lawicel CANUSB
])
def test_malformed_commands_get_bel_and_reach_nobody(line):
    seen = []
    a = SlcanAdapter(lambda m: seen.append(m) or [])
    a.feed(b"O\r")
    assert a.feed(line + b"\r") == ERR
    assert seen == [] and a.errors == 1


def test_state_rules_like_a_canusb():
    a = SlcanAdapter()
    assert a.feed(b"t1010\r") == ERR  # transmit while closed
    assert a.feed(b"F\r") == ERR  # status flags need an open channel
    assert a.feed(b"L\r") == OK and a.listen_only
    assert a.feed(b"t1010\r") == ERR  # listen-only never transmits
    assert a.feed(b"S6\r") == ERR  # bitrate only while closed
    assert a.feed(b"C\r") == OK and not a.is_open
    assert a.feed(b"S6\r") == OK and a.bitrate == 500_000
    assert a.feed(b"V\r") == b"V1013\r" and a.feed(b"N\r") == b"NCA01\r"


def test_frames_to_a_closed_channel_are_dropped_and_overrun_is_reported_once():
    a = SlcanAdapter()
    msg = can.Message(arbitration_id=0x701, data=b"\x01", is_extended_id=False)
    assert a.to_host([msg]) == b""
    a.feed(b"O\r")
    assert a.to_host([msg]) == b"t70110001\r".replace(b"10001", b"101")
    a.note_overrun()
    assert a.feed(b"F\r") == b"F08\r" and a.feed(b"F\r") == b"F00\r"


def test_garbage_line_is_bounded_and_next_command_works():
    a = SlcanAdapter(_echo_plus_one)
    a.feed(b"O\r")
    out = a.feed(b"x" * 10_000 + b"\r" + b"t1001FF\r")
    assert out == ERR + b"z\rt1011FF\r"
    assert len(a._line) == 0


@settings(max_examples=50, deadline=None)
@given(frames=st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), min_size=1, max_size=8),
       cut=st.lists(st.integers(1, 7), max_size=40))
def test_any_chunking_gives_the_same_frames(frames, cut):
    stream = b"O\r" + b"".join(f"t{i:03X}{len(d)}{d.hex().upper()}\r".encode() for i, d in frames)
    seen = []
    a = SlcanAdapter(lambda m: seen.append((m.arbitration_id, bytes(m.data))) or [])
    pos, k = 0, 0
    while pos < len(stream):
        step = cut[k % len(cut)] if cut else len(stream)
        a.feed(stream[pos:pos + step])
        pos, k = pos + step, k + 1
    assert seen == frames


@pytest.mark.parametrize("server_cls", [SlcanPtyServer, SlcanTcpServer])
def test_real_python_can_slcan_backend_round_trips(server_cls):
    with server_cls(_echo_plus_one) as srv:
        bus = can.Bus(interface="slcan", channel=srv.channel, bitrate=1_000_000, sleep_after_open=0)
        try:
            for i in range(20):
                bus.send(can.Message(arbitration_id=0x100 + i, data=bytes([i, 0xAB]), is_extended_id=False))
                reply = bus.recv(timeout=2.0)
                assert reply is not None, f"no reply to frame {i}"
                assert reply.arbitration_id == 0x101 + i and bytes(reply.data) == bytes([i, 0xAB])
            assert bus.get_version(timeout=2.0) == (10, 13)
        finally:
            bus.shutdown()
        assert srv.adapter.frames_from_host == 20


def test_pty_serves_a_second_host_session_after_the_first_closed():
    with SlcanPtyServer(_echo_plus_one) as srv:
        for session in range(2):
            bus = can.Bus(interface="slcan", channel=srv.channel, bitrate=1_000_000, sleep_after_open=0)
            try:
                bus.send(can.Message(arbitration_id=0x200, data=bytes([session]), is_extended_id=False))
                reply = bus.recv(timeout=2.0)
                assert reply is not None and reply.arbitration_id == 0x201 and bytes(reply.data) == bytes([session])
            finally:
                bus.shutdown()
            deadline = time.monotonic() + 2.0
            while srv.adapter.is_open and time.monotonic() < deadline:
                time.sleep(0.005)
            assert not srv.adapter.is_open  # python-can sends C at shutdown


@settings(max_examples=200, deadline=None)
@given(junk=st.binary(max_size=300))
def test_random_bytes_never_raise_and_the_next_frame_still_arrives(junk):
    seen = []
    a = SlcanAdapter(lambda m: seen.append(m) or [])
    a.feed(junk)
    a.feed(b"\rC\rO\r")  # end whatever line the junk left open; reach a known state
    a.feed(b"t1232BEEF\r")
    assert seen and seen[-1].arbitration_id == 0x123 and bytes(seen[-1].data) == b"\xbe\xef"
    assert len(a._line) == 0
