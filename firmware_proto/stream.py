"""Streaming Protocol 2.0 decoder: bytes in any chunking -> valid packets + counted, typed errors.

Resynchronisation rules (why no valid frame is lost behind garbage):
- a candidate starts at every FF FF FD 00; on a bad id/length or CRC the decoder drops one
  byte and searches again, so a valid header inside a rejected candidate is still found;
- while a candidate waits for its announced length, a second header inside it (anywhere a
  stuffed body cannot hold one) ends the candidate at once, so a garbage header with a huge
  length cannot swallow the frames after it;
- after a CRC-valid frame the search restarts 4 bytes before its end, so even garbage that
  passes the CRC by chance cannot hide a real frame whose header overlaps its tail;
- memory is bounded: with no header pending only the last 3-4 bytes are kept; a pending
  candidate never exceeds 7 + MAX_LENGTH bytes.
This is the one framing rule of the project: the device (`device.py`), the emulator, the host
links and the debugging tool (`tools/cal_proto/decode.py`, through the hooks) all use it, so the
tool never contradicts the device about what was on the wire.
Limits of any CRC-16 framing: garbage that happens to form a header, a length and a matching CRC
(odds 2^-16 per complete fake candidate) is accepted as a frame, and so is a frame whose length
field was damaged if the bytes now in the CRC position match by chance (2^-16). Every 1-3 bit error
elsewhere in a frame is always caught (poly 0x8005 = (x+1)(x^15+x+1): odd weights and any 2-bit
error within 32767 bits).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator
from enum import StrEnum

from firmware_proto.packet import HEADER, MAX_LENGTH, Packet, PacketError, crc16, parse_body, stuff, unstuff, valid_id


class DecodeError(StrEnum):
    GARBAGE = "garbage"  # bytes outside any frame (counted in bytes, in `garbage_bytes`)
    BAD_HEADER = "bad_header"  # header followed by an impossible id or length
    CRC = "crc"  # complete candidate with a wrong CRC
    INTERRUPTED = "interrupted"  # a new header appeared inside a candidate (truncated frame)
    BAD_STUFFING = "bad_stuffing"  # CRC ok but FF FF FD in the body not followed by FD
    MALFORMED = "malformed"  # CRC ok but not a packet (status without error byte)
    TRUNCATED = "truncated"  # stream ended (flush) inside a candidate


class StreamDecoder:
    """Feed bytes with `feed(chunk)`; get the packets completed by that chunk."""

    def __init__(self, on_error: Callable[[DecodeError, int, bytes], None] | None = None,
                 on_frame: Callable[[Packet, int, bytes], None] | None = None,
                 on_garbage: Callable[[int, bytes], None] | None = None) -> None:
        """Hooks for tools that show every byte; each gets the stream offset of the first byte it names.

        on_frame(packet, offset, frame bytes); on_error(kind, offset, candidate bytes) for a rejected
        candidate; on_garbage(offset, bytes) for bytes outside any accepted frame, each byte reported
        once. All in stream order: garbage before an offset is reported before a frame or rejected
        candidate at that offset, and a rejected candidate's own bytes follow it as garbage (except those
        that turn out to belong to a later frame).
        """
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._acc = 0  # _buf[:_acc] belongs to the last CRC-valid frame (kept: a header may overlap its tail)
        self._on_frame = on_frame
        self.errors: Counter[DecodeError] = Counter()
        self.garbage_bytes = 0
        self.frames = 0
        self.frame_bytes = 0  # bytes of accepted frames; frame_bytes + garbage_bytes = all bytes fed (after flush)
        self._on_error = on_error
        self._on_garbage = on_garbage

    @property
    def buffered(self) -> int:
        return len(self._buf)

    @property
    def pending(self) -> int:
        """Bytes fed but not yet reported as frame or garbage (a partial frame, or a possible header start)."""
        return len(self._buf) - self._acc

    def _err(self, kind: DecodeError, at: int, data: bytes | bytearray = b"") -> None:
        self.errors[kind] += 1
        if self._on_error is not None:
            self._on_error(kind, self._base + at, bytes(data))

    def _garbage(self, start: int, stop: int) -> None:
        self.garbage_bytes += stop - start
        self.errors[DecodeError.GARBAGE] += stop - start
        if self._on_garbage is not None:
            self._on_garbage(self._base + start, bytes(self._buf[start:stop]))

    def feed(self, data: bytes | bytearray | memoryview) -> list[Packet]:  # noqa: C901 - reason below
        # One loop on purpose (ruff C901 counts 13): each branch is one resynchronisation rule of the module
        # docstring, and locals instead of method calls keep the per-candidate cost of the device's hot path low.
        buf = self._buf
        buf += data
        out: list[Packet] = []
        pos = 0  # where the next header search starts
        acc = self._acc  # buf[:acc] is already accounted (it ended a CRC-valid frame)
        n = len(buf)

        def skip_to(new: int) -> None:  # buf[pos:new] is garbage, minus what is already accounted
            start = max(pos, acc)
            if new > start:
                self._garbage(start, new)

        while True:
            i = buf.find(HEADER, pos)
            if i < 0:
                keep = max(pos, n - 3)  # a header may be split across chunks
                skip_to(keep)
                pos = keep
                break
            skip_to(i)
            pos = i
            if n - i < 7:
                break
            dev_id = buf[i + 4]
            length = buf[i + 5] | (buf[i + 6] << 8)
            if not valid_id(dev_id) or length < 3 or length > MAX_LENGTH:
                self._err(DecodeError.BAD_HEADER, i, buf[i:i + 7])
                skip_to(i + 1)
                pos = i + 1
                continue
            total = 7 + length
            # A header may legally start only at offset total-4 (body ends FF FF, CRC = 0x00FD).
            j = buf.find(HEADER, i + 1, min(n, i + total - 1))
            if j >= 0:
                self._err(DecodeError.INTERRUPTED, i, buf[i:j])
                skip_to(j)
                pos = j
                continue
            if n - i < total:
                break
            end = i + total
            if crc16(memoryview(buf)[i:end - 2]) != (buf[end - 2] | (buf[end - 1] << 8)):
                self._err(DecodeError.CRC, i, buf[i:end])
                skip_to(i + 1)
                pos = i + 1
                continue
            # CRC-valid. The next search restarts 4 bytes before the end: if this "frame" was garbage that
            # matched by chance and overlaps the start of a real frame, that frame is still found.
            pkt = self._parse(dev_id, buf, i, end)
            if pkt is None:
                skip_to(end)
            else:
                out.append(pkt)
                self.frames += 1
                self.frame_bytes += end - max(i, acc)
                if self._on_frame is not None:
                    self._on_frame(pkt, self._base + i, bytes(buf[i:end]))
            acc = end
            pos = end - 4
        if pos:
            del buf[:pos]
            self._base += pos
            acc = max(0, acc - pos)
        self._acc = acc
        return out

    def whole_frame(self, data: bytes, instruction: int | None = None) -> bytes | None:
        """If `feed(data)` would take exactly one CRC-valid, unstuffed frame of `instruction` (None: any)
        from `data` and nothing else, do what feed does to the decoder's state and return the frame's body
        (instruction + params) for the caller to parse; otherwise return None and leave the decoder untouched.

        The fast path of a device that receives one whole request per chunk: no search, no packet object.
        """
        n = len(data)
        if (n < 10 or (instruction is not None and data[7] != instruction) or self._on_frame is not None
                or data[:4] != HEADER or 7 + (data[5] | (data[6] << 8)) != n or n > 7 + MAX_LENGTH
                or not valid_id(data[4])):
            return None
        buf = self._buf
        t = len(buf)
        if t != self._acc:  # unaccounted bytes before the frame: feed would count them as garbage
            return None
        if t and (bytes(buf) + data[:3]).find(HEADER) >= 0:  # a header would start in the kept tail
            return None
        if data.find(HEADER, 1) >= 0:  # a second header: feed's interruption / tail-overlap rules apply
            return None
        body = data[7:n - 2]
        if b"\xff\xff\xfd" in body or crc16(memoryview(data)[:n - 2]) != (data[n - 2] | (data[n - 1] << 8)):
            return None
        # feed's bookkeeping for one accepted frame: counted, and its last 3 bytes kept (accounted)
        self.frames += 1
        self.frame_bytes += n
        self._base += t + n - 3
        buf[:] = data[n - 3:]
        self._acc = 3
        return body

    def _parse(self, dev_id: int, buf: bytearray, i: int, end: int) -> Packet | None:
        body = buf[i + 7:end - 2]  # a copy; the parsers copy what they keep
        if b"\xff\xff\xfd" in body:
            raw, body = body, unstuff(body)
            if stuff(body) != raw:
                self._err(DecodeError.BAD_STUFFING, i, buf[i:end])
                return None
        try:
            return parse_body(dev_id, body)
        except PacketError:
            self._err(DecodeError.MALFORMED, i, buf[i:end])
            return None

    def flush(self) -> None:
        """End of stream: whatever is buffered past the last frame is a truncated frame or garbage."""
        buf = self._buf
        cut = self._acc
        k = buf.find(HEADER)
        if k >= 0 and k + 4 > cut:
            if k > cut:  # hooks see garbage in stream order
                self._garbage(cut, k)
                cut = k
            self._err(DecodeError.TRUNCATED, k, buf[k:])
        if len(buf) > cut:
            self._garbage(cut, len(buf))
        self._base += len(buf)
        buf.clear()
        self._acc = 0

    def iter_packets(self, chunks: Iterator[bytes]) -> Iterator[Packet]:
        for c in chunks:
            yield from self.feed(c)

    def reset(self) -> None:
        self._base += len(self._buf)
        self._buf.clear()
        self._acc = 0
