"""Keys of `cal-proto jog`'s keyboard mode: terminal bytes -> key names (pure, tested; the loop is in jog.py)."""

from __future__ import annotations

_ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}


def decode_keys(data: bytes) -> list[str]:
    """Terminal bytes -> key names: up/down/left/right, shift-up.. (xterm's ESC [ 1 ; 2 X), p, enter, q."""
    out, i = [], 0
    while i < len(data):
        b = data[i:i + 1]
        if b == b"\x1b" and data[i + 1:i + 2] in (b"[", b"O"):
            j = i + 2
            while j < len(data) and not (0x40 <= data[j] <= 0x7E):
                j += 1
            if j >= len(data):
                break  # an unfinished sequence: drop it
            params, final = data[i + 2:j], chr(data[j])
            if final in _ARROWS:
                out.append(("shift-" if params.endswith(b";2") else "") + _ARROWS[final])
            i = j + 1
            continue
        c = b.decode("latin-1")
        if c in ("\r", "\n"):
            out.append("enter")
        elif c.lower() in ("p", "q"):
            out.append(c.lower())
        elif c == "\x03":
            out.append("q")
        i += 1
    return out
