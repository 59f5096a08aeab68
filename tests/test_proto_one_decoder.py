"""One framing rule: every user of the Protocol 2.0 stream sees the same frames, whatever the split.

Users: `StreamDecoder` itself (host links), the device state machine (`ControlTableDevice.feed`),
the emulator's serial path (`Emulator.feed`) and the debugging tool (`cal-proto`'s `Decoder`). Each
stream is a garbage prefix + requests; it is fed whole, byte by byte and cut once at every offset.
The device and the emulator must answer exactly the requests the reference decoder finds; the tool
must show exactly those packets and account for every byte it was fed.
"""

from __future__ import annotations

import pytest

from firmware_proto import packet as P
from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import load_profile
from firmware_proto.stream import StreamDecoder
from hil_sim.emulator import Emulator
from tools.cal_proto.decode import Decoder

PING = P.encode(P.Ping(1))
REQUESTS = PING + P.encode(P.Read(2, 132, 4)) + P.encode(P.Ping(200))
GARBAGE = {
    "none": b"",
    "ff": b"\xff",
    "ff_ff": b"\xff\xff",
    "ff_ff_fd": b"\xff\xff\xfd",  # the prefix the old tool scanner lost the ping behind
    "header": P.HEADER,
    "bad_id": P.HEADER + bytes((0xFF, 3, 0)),
    "huge_length": P.HEADER + bytes((1, 0xFF, 0xFF)),
    "ping_head": PING[:8],  # a frame cut short, then the real one
    "bad_crc": PING[:-1] + bytes((PING[-1] ^ 1,)),
    "noise": bytes(range(0x30, 0x3A)) + b"\xff\xfd\x00",
}


def splits(wire: bytes) -> list[list[bytes]]:
    out = [[wire], [wire[i:i + 1] for i in range(len(wire))]]
    out += [[wire[:k], wire[k:]] for k in range(1, len(wire))]
    return out


def reference(wire: bytes) -> list[P.Packet]:
    dec = StreamDecoder()
    got = dec.feed(wire)
    dec.flush()
    return got


def answered_ids(reply: bytes) -> list[int]:
    return [p.id for p in StreamDecoder().feed(reply)]


@pytest.fixture(scope="module")
def profile():
    return load_profile(None)


@pytest.mark.parametrize("name", list(GARBAGE))
def test_the_reference_finds_every_request_behind_any_garbage(name: str) -> None:
    assert reference(GARBAGE[name] + REQUESTS)[-3:] == [P.Ping(1), P.Read(2, 132, 4), P.Ping(200)]


@pytest.mark.parametrize("name", list(GARBAGE))
def test_the_tool_shows_the_same_frames_and_every_byte(name: str) -> None:
    wire = GARBAGE[name] + REQUESTS
    want = reference(wire)
    for chunks in splits(wire):
        dec = Decoder()
        events = [ev for c in chunks for ev in dec.feed(c)] + dec.flush()
        assert [ev.packet for ev in events if ev.kind == "packet"] == want, (name, [len(c) for c in chunks])
        assert b"".join(ev.raw for ev in events) == wire  # every byte shown once, in order


def test_the_tool_reports_ff_ff_fd_as_garbage_then_the_ping() -> None:
    events = Decoder().feed(b"\xff\xff\xfd" + PING)
    assert [(ev.kind, ev.raw) for ev in events] == [("garbage", b"\xff\xff\xfd"), ("packet", PING)]
    assert events[1].headline.startswith("PING id 1")


def test_the_tool_names_crc_errors_and_bad_headers() -> None:
    events = Decoder().feed(GARBAGE["bad_crc"] + GARBAGE["bad_id"] + PING)
    kinds = [ev.kind for ev in events]
    assert kinds == ["bad_crc", "bad_header", "packet"], kinds
    assert "CRC mismatch" in events[0].headline


@pytest.mark.parametrize("name", list(GARBAGE))
def test_the_device_answers_the_same_requests(name: str, profile) -> None:
    wire = GARBAGE[name] + REQUESTS
    want = [p.id for p in reference(wire)]
    for chunks in splits(wire):
        dev = ControlTableDevice(profile)
        reply = b"".join(dev.feed(c, now_s=1.0) for c in chunks)
        assert answered_ids(reply) == want, (name, [len(c) for c in chunks])


@pytest.mark.parametrize("name", list(GARBAGE))
def test_the_emulator_answers_the_same_requests(name: str) -> None:
    wire = GARBAGE[name] + REQUESTS
    want = [p.id for p in reference(wire)]
    with Emulator(seed=0) as emu:  # one emulator for all splits: each stream ends on a whole frame
        for chunks in splits(wire):
            reply = b"".join(emu.feed(c) for c in chunks)
            assert answered_ids(reply) == want, (name, [len(c) for c in chunks])
