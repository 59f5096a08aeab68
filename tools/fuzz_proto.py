"""Fuzzer for the Protocol 2.0 codec, the host's streaming decoder and both device decoders.

    python -m tools.fuzz_proto --frames 1000000 --seed 1      # the documented 10^6-frame run (all cores)
    python -m tools.fuzz_proto --minutes 10 --jobs 1           # by time, one process

Each case builds random packets, wraps them in random garbage (including fake headers with
random lengths), flips random bits in some frames, splits the stream at random points and checks:
no exception escapes; the host decoder (firmware_proto.stream) yields exactly the intact frames,
in order; no corrupted frame is ever accepted; memory stays bounded; and the devices, fed the same
bytes in other chunks (the Python device, firmware_proto.device, and the C firmware through its
host library, firmware_proto/firmware), answer with valid status packets only, byte for byte as a
twin fed only the frames the host decoder found: the three decoders agree on one corpus. Frames
that CRC-16 lets through by chance (garbage forming a frame, or a damaged length field whose new
"CRC" bytes match: odds 2^-16 each) are counted and printed, not hidden.

Everything runs in process (no transport), in batches of cases spread over `--jobs` processes; a
case's seed alone reproduces it. Prints progress and `cases=N frames=N failures=F`; exits 1 at the
first failure with its seed (`--seed S --cases 1` replays it).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import os
import random
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

from firmware_proto import packet as P
from firmware_proto.argtypes import Parser, integer, number
from firmware_proto.device import ControlTableDevice
from firmware_proto.profile import DeviceProfile, load_profile
from firmware_proto.stream import StreamDecoder
from tools.machine import print_machine

MAX_PACKETS = 24  # per case (uniform 1..MAX): long enough that a fresh device per case is cheap beside it
BATCH = 100  # cases a worker runs per task
NOW_MS = 1000  # the devices' clock throughout (both read milliseconds alike)


# C901: one branch per packet kind; the order of the random draws is the corpus, so a seed replays its cases
def rand_packet(r: random.Random) -> P.Packet:  # noqa: C901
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


class Devices:
    """A fresh Python device (and its twin) per case, copied from a pristine one (its tables and fields
    shared: they never change), and one C firmware device reset per case."""

    def __init__(self, profile: DeviceProfile, with_c: bool = True) -> None:
        self.pristine = ControlTableDevice(profile)
        self._memo_base = {id(profile): profile}
        for u in self.pristine.units.values():
            self._memo_base[id(u.table)] = u.table
            self._memo_base.update((id(f), f) for f in u.table.fields)
        self.c = None
        if with_c:
            from firmware_proto.firmware.cdevice import CFirmwareDevice

            self.c = CFirmwareDevice(profile)

    def python(self) -> ControlTableDevice:
        return copy.deepcopy(self.pristine, dict(self._memo_base))


def one_case(seed: int, devices: Devices) -> Counter:
    r = random.Random(seed)
    pkts = [rand_packet(r) for _ in range(r.randrange(1, MAX_PACKETS + 1))]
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
    # The devices decode the same corpus, in other random chunks: each must survive anything, answer only
    # with well-formed status packets, and answer exactly as a twin fed only the frames the host decoder found.
    chunks = [wire[a:b] for a, b in _chunks(len(wire), r)]
    twin = devices.python()
    expect = b"".join(twin.feed(wire[o:o + n], now_s=NOW_MS / 1000) for _, o, n in accepted)
    dev = devices.python()
    got = {"python device": b"".join(dev.feed(c, now_s=NOW_MS / 1000) for c in chunks)}
    if devices.c is not None:
        devices.c.reset(NOW_MS)
        got["C firmware"] = b"".join(devices.c.feed(c, now_ms=NOW_MS) for c in chunks)
    for who, raw in got.items():
        replies = StreamDecoder()
        out = replies.feed(raw)
        if sum(replies.errors.values()) or not all(isinstance(p, P.Status) for p in out):
            raise AssertionError(f"the {who} produced a malformed reply: {replies.errors}")
        if raw != expect:
            raise AssertionError(f"the {who} decoded other frames than the host decoder from the same bytes")
    counts["frames_sent"] += len(pkts)
    counts["frames_damaged"] += sum(1 for s in spans if s[2] == "damaged")
    counts["device_replies"] += len(expect) > 0
    return counts


_WORKER: Devices | None = None


def _init_worker(with_c: bool) -> None:
    global _WORKER
    _WORKER = Devices(load_profile(), with_c)


def run_batch(first_seed: int, n: int) -> tuple[Counter, int, str | None]:
    """(totals, cases run, failure) of cases first_seed .. first_seed + n - 1 (stops at a failure)."""
    assert _WORKER is not None, "call _init_worker first"
    totals: Counter = Counter()
    for k in range(n):
        seed = first_seed + k
        try:
            totals += one_case(seed, _WORKER)
        except Exception as e:  # report every failure kind, with the seed that reproduces it
            return totals, k + 1, f"seed={seed}: {type(e).__name__}: {e}"
    return totals, n, None


def _batches(seed0: int, batch: int, limit: int | None):
    """(first seed, count) of each batch; `limit` cases in all when given."""
    k = 0
    while limit is None or k < limit:
        n = batch if limit is None else min(batch, limit - k)
        yield seed0 + k, n
        k += n


# C901: three stop goals x in-process or pool dispatch, results taken in seed order so any --jobs replays alike
def main(argv: list[str] | None = None) -> int:  # noqa: C901
    ap = Parser(prog="fuzz_proto", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    stop = ap.add_mutually_exclusive_group()
    stop.add_argument("--frames", type=integer(1, 10**9), help="run until this many frames were sent (e.g. 1000000)")
    stop.add_argument("--cases", type=integer(1, 10**9), help="run exactly this many cases")
    stop.add_argument("--minutes", type=number(0, 10000, lo_open=True), help="run this long (default 1)")
    ap.add_argument("--seed", type=integer(0, 2**62), default=None, help="first case seed (default: from the clock)")
    ap.add_argument("--jobs", type=integer(1, 256), default=os.cpu_count() or 1,
                    help="worker processes (default: every CPU; 1 = in this process)")
    ap.add_argument("--no-c", action="store_true", help="leave the C firmware out (no compiler on this machine)")
    ap.add_argument("--report-s", type=number(0, 3600, lo_open=True), default=30.0,
                    help="progress line every this many seconds")
    a = ap.parse_args(argv)
    seed0 = a.seed if a.seed is not None else int(time.time())
    minutes = a.minutes or 1.0
    goal = f"frames={a.frames}" if a.frames else f"cases={a.cases}" if a.cases else f"minutes={minutes:g}"
    t0 = time.monotonic()
    end = t0 + 60 * minutes
    print_machine()
    print(f"fuzz_proto: seed0={seed0} jobs={a.jobs} devices=python{'' if a.no_c else '+C'} {goal}", flush=True)
    totals: Counter = Counter()
    cases = 0
    failure = None
    next_report = t0 + a.report_s

    def more() -> bool:
        if a.frames:
            return totals["frames_sent"] < a.frames
        if a.cases:
            return cases < a.cases
        return time.monotonic() < end

    def take(result: tuple[Counter, int, str | None]) -> None:
        nonlocal cases, failure, next_report
        counts, n, fail = result
        if failure is None and more():  # results beyond the goal (work already in flight) are not counted
            totals.update(counts)
            cases += n
            failure = fail
        if time.monotonic() >= next_report:
            dt = time.monotonic() - t0
            print(f"  {cases} cases, {totals['frames_sent']} frames, {dt:.0f} s ({totals['frames_sent'] / dt:.0f} "
                  "frames/s)", flush=True)
            next_report += a.report_s

    work = _batches(seed0, BATCH, a.cases)
    if a.jobs == 1:
        _init_worker(not a.no_c)
        for first, n in work:
            if not more() or failure is not None:
                break
            take(run_batch(first, n))
    else:
        with ProcessPoolExecutor(a.jobs, initializer=_init_worker, initargs=(not a.no_c,)) as pool:
            inflight = [pool.submit(run_batch, *b) for b in itertools.islice(work, 2 * a.jobs)]
            while inflight and failure is None:
                take(inflight.pop(0).result())  # in seed order, so the run is the same at any --jobs
                if more() and failure is None:
                    inflight += [pool.submit(run_batch, *b) for b in itertools.islice(work, 1)]
            for f in inflight:
                f.cancel()
    dt = time.monotonic() - t0
    print("  " + " ".join(f"{k}={v}" for k, v in sorted(totals.items())))
    if failure:
        print(f"FAIL {failure}", flush=True)
    print_machine()
    print(f"cases={cases} frames={totals['frames_sent']} failures={int(failure is not None)} wall_s={dt:.0f} "
          f"frames_per_s={totals['frames_sent'] / max(dt, 1e-9):.0f} jobs={a.jobs} cpus={os.cpu_count()}")
    return 1 if failure else 0


if __name__ == "__main__":
    sys.exit(main())
