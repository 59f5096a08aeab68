"""Streaming decoder: random splitting, garbage, truncation, bit flips (hypothesis) and bounded memory.

Case count: 4 properties x 150 examples = 600 generated streams per run (tools/fuzz_proto.py runs
the same generators for as long as asked).
"""

from __future__ import annotations

import os
import random
import re

from hypothesis import given, settings
from hypothesis import strategies as st
from test_proto_packet import packets  # tests/ is on sys.path (pytest rootdir-less import)

from firmware_proto import packet as P
from firmware_proto.stream import DecodeError, StreamDecoder
from tools.fuzz_proto import build_stream, check

EXAMPLES = 150

header_bits = st.one_of(
    st.binary(max_size=12),
    st.just(P.HEADER),
    st.integers(1, 3).map(lambda k: P.HEADER[:k]),
    # a fake header with a plausible id and any length: the classic swallow-the-next-frame trap
    st.tuples(st.integers(0, 255), st.integers(0, 0xFFFF)).map(
        lambda t: P.HEADER + bytes((t[0], t[1] & 0xFF, t[1] >> 8))),
)
garbage = st.lists(header_bits, max_size=6).map(b"".join)


def split(data: bytes, cuts: list[int]) -> list[bytes]:
    pts = sorted({c % (len(data) + 1) for c in cuts})
    out, last = [], 0
    for c in pts + [len(data)]:
        out.append(data[last:c])
        last = c
    return out


def decode_chunks(chunks: list[bytes]) -> tuple[list[P.Packet], StreamDecoder]:
    dec = StreamDecoder()
    got: list[P.Packet] = []
    for c in chunks:
        got += dec.feed(c)
        assert dec.buffered <= 7 + P.MAX_LENGTH
    return got, dec


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.lists(packets, min_size=1, max_size=6), st.lists(st.integers(0, 10_000), max_size=12))
def test_random_splitting_yields_every_frame_in_order(pkts: list[P.Packet], cuts: list[int]) -> None:
    wire = b"".join(P.encode(p) for p in pkts)
    got, dec = decode_chunks(split(wire, cuts))
    assert got == pkts
    assert sum(dec.errors.values()) == 0


def decode_spans(wire: bytes, cuts: list[int]) -> tuple[list[tuple[P.Packet, int, int]], StreamDecoder]:
    accepted: list[tuple[P.Packet, int, int]] = []
    dec = StreamDecoder(on_frame=lambda p, o, raw: accepted.append((p, o, len(raw))))
    for c in split(wire, cuts):
        dec.feed(c)
        assert dec.buffered <= 7 + P.MAX_LENGTH
    dec.flush()
    assert dec.garbage_bytes + dec.frame_bytes == len(wire)
    return accepted, dec


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.lists(st.tuples(garbage, packets), min_size=1, max_size=5), garbage,
       st.lists(st.integers(0, 10_000), max_size=10))
def test_every_valid_frame_after_garbage_is_found(items: list, tail: bytes, cuts: list[int]) -> None:
    pieces = [x for g, p in items for x in ((g, "garbage", None), (P.encode(p), "frame", p))]
    wire, spans = build_stream(pieces + [(tail, "garbage", None)])
    accepted, _ = decode_spans(wire, cuts)
    # every sent frame found where it was sent; anything else only a CRC-16 chance match inside garbage
    counts = check(spans, accepted)
    assert set(counts) <= {"crc_chance_in_garbage"}


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.lists(packets, min_size=1, max_size=6), st.data())
def test_bit_flipped_frames_never_accepted_and_neighbours_survive(pkts: list[P.Packet], data: st.DataObject) -> None:
    pieces = []
    for p in pkts:
        f = bytearray(P.encode(p))
        if data.draw(st.booleans()):
            for _ in range(data.draw(st.integers(1, 3))):
                bit = data.draw(st.integers(0, len(f) * 8 - 1))
                f[bit // 8] ^= 1 << (bit % 8)
        pieces.append((bytes(f), "frame" if bytes(f) == P.encode(p) else "damaged", p))
    wire, spans = build_stream(pieces)
    accepted, _ = decode_spans(wire, data.draw(st.lists(st.integers(0, 10_000), max_size=8)))
    # raises if an intact frame is lost or a damaged frame is accepted with its own extent; a damaged
    # length field whose new CRC position matches by chance (2^-16) is the only thing let through
    check(spans, accepted)


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.binary(max_size=2000), st.lists(st.integers(0, 10_000), max_size=10))
def test_pure_garbage_never_raises_and_is_counted(noise: bytes, cuts: list[int]) -> None:
    got, dec = decode_chunks(split(noise, cuts))
    dec.flush()
    assert got == []  # random bytes essentially never hold a CRC-valid frame; none here
    assert dec.garbage_bytes == len(noise) and dec.buffered == 0


def test_truncated_frame_then_valid_frame() -> None:
    a, b = P.encode(P.Write(1, 116, bytes(4))), P.encode(P.Ping(2))
    dec = StreamDecoder()
    assert dec.feed(a[:9] + b) == [P.Ping(2)]
    assert dec.errors[DecodeError.INTERRUPTED] == 1


def test_fake_header_with_huge_length_does_not_swallow_next_frame() -> None:
    dec = StreamDecoder()
    fake = P.HEADER + bytes((1, 0xFF, 0x03))  # announces 1023 bytes
    assert dec.feed(fake + b"\x01\x02" + P.encode(P.Ping(1))) == [P.Ping(1)]
    assert dec.errors[DecodeError.INTERRUPTED] == 1


def test_wrong_crc_counted_and_next_frame_found() -> None:
    bad = bytearray(P.encode(P.Read(1, 132, 4)))
    bad[-1] ^= 0xFF
    dec = StreamDecoder()
    assert dec.feed(bytes(bad) + P.encode(P.Reboot(3))) == [P.Reboot(3)]
    assert dec.errors[DecodeError.CRC] == 1


def test_frame_whose_crc_spells_a_header_is_still_accepted() -> None:
    # A body ending in FF FF with CRC low byte FD, high 00 puts FF FF FD 00 at offset total-4: legal.
    # 16 free bits right before the CRC reach every CRC value, so this search always succeeds.
    for k in range(65536):
        data = k.to_bytes(2, "little") + b"\xff\xff"
        head = P.HEADER + bytes((1, 9, 0, 0x03, 0, 0)) + data
        if P.crc16(head) == 0x00FD:
            break
    wire = P.encode(P.Write(1, 0, data))
    assert wire[-4:] == P.HEADER
    assert StreamDecoder().feed(wire + P.encode(P.Ping(1))) == [P.Write(1, 0, data), P.Ping(1)]


def test_chance_crc_match_in_garbage_cannot_hide_the_next_frame() -> None:
    # Build garbage that looks like a 13-byte frame whose last (CRC high) byte is the real frame's first FF
    # and whose CRC matches: the chance match is accepted, and the real frame must still come out.
    real = P.encode(P.Ping(2))
    for k in range(65536):
        head = P.HEADER + bytes((3, 6, 0, 0x7F)) + k.to_bytes(2, "little") + b"\x00"
        crc = P.crc16(head)
        if crc >> 8 == 0xFF:
            break
    fake = head + bytes((crc & 0xFF,))  # its CRC high byte is supplied by the real frame
    got = StreamDecoder().feed(fake + real)
    assert got[-1] == P.Ping(2)
    assert isinstance(got[0], P.UnknownInstruction) and got[0].id == 3


def test_endless_garbage_keeps_memory_bounded() -> None:
    rng = random.Random(1)
    dec = StreamDecoder()
    peak = 0
    for _ in range(300):
        chunk = bytes(rng.randrange(256) for _ in range(1000))
        if rng.random() < 0.3:  # sprinkle fake headers announcing the maximum length
            chunk += P.HEADER + bytes((1, 0x00, 0x04))
        dec.feed(chunk)
        peak = max(peak, dec.buffered)
    assert peak <= 7 + P.MAX_LENGTH
    assert dec.garbage_bytes > 250_000
    assert dec.feed(P.encode(P.Ping(9)) * 2) [-1:] == [P.Ping(9)]  # and it still decodes afterwards


def test_stuffed_lengths_decode_to_unstuffed_data() -> None:
    data = b"\xff\xff\xfd" * 5
    wire = P.encode(P.Status(1, 0, data))
    assert wire[5] | wire[6] << 8 == 2 + len(data) + 5 + 2  # error byte + instr + 5 stuffing bytes + CRC
    assert StreamDecoder().feed(wire) == [P.Status(1, 0, data)]


# CI fuzzes a small slice in this process; the nightly mode is the documented 10^6-frame run on every core:
#   CAL_FUZZ_FRAMES=1000000 python -m pytest tests/test_proto_stream.py -k fuzzer
FUZZ_FRAMES = int(os.environ.get("CAL_FUZZ_FRAMES", "3000"))


def test_fuzzer_has_no_failures(capsys) -> None:
    """tools/fuzz_proto.py: host decoder, Python device and C firmware on one corpus (docs/reliability.md)."""
    from tools import fuzz_proto

    jobs = 1 if FUZZ_FRAMES <= 10_000 else os.cpu_count() or 1
    assert fuzz_proto.main(["--frames", str(FUZZ_FRAMES), "--seed", "7", "--jobs", str(jobs)]) == 0
    out = capsys.readouterr().out
    assert "failures=0" in out and "devices=python+C" in out
    assert int(re.search(r"frames=(\d+) failures", out).group(1)) >= FUZZ_FRAMES


def test_fuzzer_catches_a_device_that_decodes_differently(monkeypatch, capsys) -> None:
    """A C firmware that loses the last byte of every chunk it is fed is a failure, named, with its seed."""
    from firmware_proto.firmware.cdevice import CFirmwareDevice
    from tools import fuzz_proto

    feed = CFirmwareDevice.feed
    monkeypatch.setattr(CFirmwareDevice, "feed", lambda self, data, **kw: feed(self, data[:-1], **kw))
    assert fuzz_proto.main(["--cases", "200", "--seed", "7", "--jobs", "1"]) == 1
    out = capsys.readouterr().out
    fail = re.search(r"FAIL seed=(\d+): AssertionError: the C firmware decoded other frames", out)
    assert fail, out
    monkeypatch.setattr(CFirmwareDevice, "feed", feed)
    assert fuzz_proto.main(["--cases", "1", "--seed", fail.group(1), "--jobs", "1"]) == 0  # it was the device
