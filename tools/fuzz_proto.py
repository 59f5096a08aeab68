"""Long-running fuzzer for the Protocol 2.0 codec, streaming decoder and ControlTableDevice.

    python tools/fuzz_proto.py --minutes 60 [--seed 1]
    python -m tools.fuzz_proto --frames 1000000 --seed 1      # the documented 10^6-frame run

Each case builds random packets, wraps them in random garbage (including fake headers with
random lengths), flips random bits in some frames, splits the stream at random points and checks:
no exception escapes; exactly the intact frames come out, in order; no corrupted frame is ever
accepted; memory stays bounded; and the device, fed the same bytes in other chunks, answers with
valid status packets only, byte for byte as a twin device fed only the frames the host decoder found
(so device and host decode the same corpus identically). Frames that CRC-16 lets through by chance
(garbage forming a frame, or a damaged length field whose new "CRC" bytes match: odds 2^-16 each)
are counted and printed, not hidden.
Prints progress and `cases=N failures=F`; exits 1 on the first failure with its seed.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from collections import Counter

from firmware_proto import packet as P
from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import load_profile
from firmware_proto.stream import StreamDecoder


def rand_packet(r: random.Random) -> P.Packet:
    i = r.choice([r.randrange(253), P.BROADCAST_ID, 1, 2, 3, 200])
    a = r.randrange(0x10000) if r.random() < 0.3 else r.randrange(200)

    def blob(n: int = 24) -> bytes:
        pool = (0xFF, 0xFD, 0x00, r.randrange(256))
        return bytes(r.choice(pool) if r.random() < 0.5 else r.randrange(256) for _ in range(r.randrange(n)))

    k = r.randrange(13)
    if k == 0:
        return P.Ping(i)
    if k == 1:
        return P.Read(i, a, r.randrange(300))
    if k == 2:
        return P.Write(i, a, blob())
    if k == 3:
        return P.RegWrite(i, a, blob())
    if k == 4:
        return P.Action(i)
    if k == 5:
        return P.FactoryReset(i, r.choice([1, 2, 0xFF, r.randrange(256)]))
    if k == 6:
        return P.Reboot(i)
    if k == 7:
        return P.SyncRead(a, r.randrange(16), tuple(r.randrange(253) for _ in range(r.randrange(6))))
    if k == 8:
        n = r.randrange(6)
        return P.SyncWrite(a, n, {r.randrange(253): bytes(r.randrange(256) for _ in range(n)) for _ in range(4)})
    if k == 9:
        return P.BulkRead(tuple((r.randrange(253), a, r.randrange(8)) for _ in range(r.randrange(5))))
    if k == 10:
        return P.BulkWrite(tuple((r.randrange(253), a, blob(6)) for _ in range(r.randrange(4))))
    if k == 11:
        return P.FastSyncRead(a, r.randrange(8), tuple(r.randrange(253) for _ in range(r.randrange(4))))
    return P.Status(i, r.randrange(256), blob())


def rand_garbage(r: random.Random) -> bytes:
    parts = []
    for _ in range(r.randrange(5)):
        k = r.randrange(4)
        if k == 0:
            parts.append(bytes(r.randrange(256) for _ in range(r.randrange(16))))
        elif k == 1:
            parts.append(P.HEADER[:r.randrange(1, 5)])
        elif k == 2:
            n = r.randrange(0x10000) if r.random() < 0.5 else r.randrange(40)
            parts.append(P.HEADER + bytes((r.randrange(256), n & 0xFF, n >> 8)))
        else:
            whole = P.encode(rand_packet(r))
            parts.append(whole[: r.randrange(1, len(whole))])  # a truncated frame (never complete)
    return b"".join(parts)


def split_feed(dec: StreamDecoder, wire: bytes, r: random.Random) -> None:
    k = 0
    while k < len(wire):
        n = r.choice([1, 2, 3, 7, 64, r.randrange(1, 200)])
        dec.feed(wire[k:k + n])
        if dec.buffered > 7 + P.MAX_LENGTH:
            raise AssertionError(f"decoder holds {dec.buffered} bytes")
        k += n
    dec.flush()


Span = tuple[int, int, str, P.Packet | None]  # start, end, kind ("garbage" | "frame" | "damaged"), packet sent


def _chunks(n: int, r: random.Random) -> list[tuple[int, int]]:
    cuts = sorted({0, n, *(r.randrange(n + 1) for _ in range(r.randrange(4)))})
    return list(zip(cuts, cuts[1:], strict=False))


def build_stream(pieces: list[tuple[bytes, str, P.Packet | None]]) -> tuple[bytes, list[Span]]:
    wire = bytearray()
    spans: list[Span] = []
    for b, kind, p in pieces:
        if b:
            spans.append((len(wire), len(wire) + len(b), kind, p))
            wire += b
    return bytes(wire), spans


def check(spans: list[Span], accepted: list[tuple[P.Packet, int, int]]) -> Counter:
    """Raise AssertionError unless every intact frame was accepted exactly where it was sent and no
    damaged frame was accepted with its own extent. Anything else accepted is a CRC-16 chance match
    (garbage forming a frame, or a damaged length field); those are counted and returned."""
    got = {(o, o + n): p for p, o, n in accepted}
    counts: Counter = Counter()
    for a, b, kind, p in spans:
        if kind == "frame" and got.pop((a, b), None) != p:
            raise AssertionError(f"intact frame {p!r} at {a}..{b} was not decoded")
    for (o, e), p in got.items():
        hit = [s for s in spans if s[0] < e and o < s[1]]
        if any(s[2] == "damaged" and (s[0], s[1]) == (o, e) for s in hit):
            raise AssertionError(f"a damaged frame at {o}..{e} was accepted as {p!r}")
        kinds = {s[2] for s in hit}
        if kinds == {"garbage"}:
            counts["crc_chance_in_garbage"] += 1
        elif "damaged" in kinds:
            counts["crc_chance_damaged_length"] += 1
        else:
            counts["crc_chance_over_frame_edge"] += 1  # garbage frame ending inside a real frame's header
    return counts


def one_case(seed: int, profile) -> Counter:
    r = random.Random(seed)
    pkts = [rand_packet(r) for _ in range(r.randrange(1, 6))]
    pieces: list[tuple[bytes, str, P.Packet | None]] = []
    for p in pkts:
        pieces.append((rand_garbage(r), "garbage", None))
        f = bytearray(P.encode(p))
        if r.random() < 0.3:
            for _ in range(r.randrange(1, 4)):
                bit = r.randrange(len(f) * 8)
                f[bit // 8] ^= 1 << (bit % 8)
        pieces.append((bytes(f), "frame" if bytes(f) == P.encode(p) else "damaged", p))
    pieces.append((rand_garbage(r), "garbage", None))
    wire, spans = build_stream(pieces)
    accepted: list[tuple[P.Packet, int, int]] = []
    dec = StreamDecoder(on_frame=lambda p, o, raw: accepted.append((p, o, len(raw))))
    split_feed(dec, wire, r)
    counts = check(spans, accepted)
    if dec.garbage_bytes + dec.frame_bytes != len(wire):
        raise AssertionError("byte accounting broken")
    # The device decodes the same corpus, in other random chunks: it must survive anything, answer only with
    # well-formed status packets, and answer exactly as a twin fed only the frames the host decoder found.
    dev = ControlTableDevice(profile)
    raw = bytearray()
    for a, b in _chunks(len(wire), r):
        raw += dev.feed(wire[a:b], now_s=1.0)
    replies = StreamDecoder()
    out = replies.feed(bytes(raw))
    if sum(replies.errors.values()) or not all(isinstance(p, P.Status) for p in out):
        raise AssertionError(f"device produced a malformed reply: {replies.errors}")
    twin = ControlTableDevice(profile)
    expect = b"".join(twin.feed(wire[o:o + n], now_s=1.0) for _, o, n in accepted)
    if bytes(raw) != expect:
        raise AssertionError("the device decoded other frames than the host decoder from the same bytes")
    counts["frames_sent"] += len(pkts)
    counts["frames_damaged"] += sum(1 for s in spans if s[2] == "damaged")
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=1.0, help="how long to run (default 1)")
    ap.add_argument("--frames", type=int, default=None,
                    help="run until this many frames were sent instead (e.g. 1000000; overrides --minutes)")
    ap.add_argument("--seed", type=int, default=None, help="first case seed (default: from the clock)")
    ap.add_argument("--report-s", type=float, default=10.0, help="progress line every this many seconds")
    args = ap.parse_args(argv)
    if args.minutes <= 0:
        print("error: --minutes must be > 0", file=sys.stderr)
        return 2
    seed0 = args.seed if args.seed is not None else int(time.time())
    profile = load_profile()
    t0 = time.monotonic()
    end = t0 + args.minutes * 60
    next_report = t0 + args.report_s
    cases = 0
    totals: Counter = Counter()
    print(f"fuzz_proto: seed0={seed0} minutes={args.minutes:g}", flush=True)
    while (totals["frames_sent"] < args.frames) if args.frames else (time.monotonic() < end):
        seed = seed0 + cases
        try:
            totals += one_case(seed, profile)
        except Exception as e:  # report every failure kind, with the seed that reproduces it
            print(f"FAIL seed={seed}: {type(e).__name__}: {e}", flush=True)
            print(f"cases={cases + 1} failures=1")
            return 1
        cases += 1
        if time.monotonic() >= next_report:
            print(f"  {cases} cases, {time.monotonic() - t0:.0f} s", flush=True)
            next_report += args.report_s
    print("  " + " ".join(f"{k}={v}" for k, v in sorted(totals.items())))
    print(f"cases={cases} failures=0")
    return 0


if __name__ == "__main__":
    sys.exit(main())
