"""What every cal-proto command shares: the link its arguments name, ids, and fields by name or address.

`connect(args)` opens the link named by --port (serial, any pyserial URL), --can-channel (CAN) or
--link/--channel through firmware_proto's backend table (an option the backend refuses is one
ToolError line); `resolve_field` / `read_fields` / `read_table` address the control table of the id
asked (table_for), `parse_ids` checks an id list, `refusal` words a device's status error.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
from collections.abc import Iterable, Iterator

from firmware_proto import link_backends
from firmware_proto.control_table import XL430_MODEL_NUMBER, ControlTable, Field, table_for
from firmware_proto.link import DeviceStatusError, Link, open_link
from firmware_proto.link_serial import SerialLink
from firmware_proto.packet import MAX_ID

from .errors import ToolError
from .words import id_label, status_error_text


def link_target(args: argparse.Namespace) -> tuple[str, str, dict]:
    """(backend, channel, options) through the link backend table; a missing or doubled link is a usage error."""
    try:
        backend, channel, opts = link_backends.link_target(args)
    except link_backends.LinkArgsError as e:
        raise ToolError(str(e)) from None
    if args.retries < 0:
        raise ToolError(f"--retries must be >= 0, got {args.retries}")
    return backend, channel, {"timeout_s": args.timeout, "retries": args.retries, **opts}


@contextlib.contextmanager
def connect(args: argparse.Namespace, **overrides) -> Iterator[Link]:
    backend, channel, opts = link_target(args)
    opts.update(overrides)
    try:
        link = open_link(backend, channel, **opts)
    except TypeError as e:  # a backend that does not take one of our options
        raise ToolError(f"the {backend} link does not accept these options ({e})") from None
    except ValueError as e:  # an option the backend refuses (a CAN node out of range, a bad channel)
        raise ToolError(f"{backend} link {channel}: {e}") from None
    try:
        yield link
    finally:
        link.close()


def refusal(e: DeviceStatusError, what: str, hint: str = "") -> ToolError:
    """A device refusal spelled out: which id, which status error, and what to do."""
    msg = f"{id_label(e.id)} refused {what}: {status_error_text(e.error)}"
    return ToolError(msg + (f"; {hint}" if hint else ""))


# ------------------------------------------------------------------ field helpers


def _as_int(text: str) -> int | None:
    try:
        return int(text, 0)
    except ValueError:
        return None


def resolve_field(link: Link, dev_id: int, spec: str, size: int | None) -> tuple[int, int, Field | None]:
    """FIELD as a name (present_position) or an address (132, 0x84) -> (address, size, field or None)."""
    table = table_for(dev_id, link.bridge_id)
    addr = _as_int(spec)
    if addr is None:
        name = spec.strip().lower().replace("-", "_").replace(" ", "_")
        if name not in table:
            close = [n for n in table.by_name if name in n or n in name]
            hint = f"did you mean {', '.join(close[:4])}?" if close else "`cal-proto table` lists every field"
            raise ToolError(f"no field {spec!r} in the {table.name} table of {id_label(dev_id)}; {hint}")
        f = table[name]
        if size is not None and size != f.size:
            raise ToolError(f"{f.name} is {f.size} bytes; drop --size or give --size {f.size}")
        return f.address, f.size, f
    if not 0 <= addr < table.size:
        raise ToolError(f"address {addr} is outside the {table.name} table (0..{table.size - 1})")
    f = table.field_at(addr)
    if size is None:
        if f is None or f.address != addr:
            raise ToolError(f"address {addr} does not start a field; give --size N")
        return addr, f.size, f
    if size < 1 or addr + size > table.size:
        raise ToolError(f"--size {size} at address {addr} runs outside the table (size {table.size})")
    return addr, size, (f if f is not None and f.address == addr and f.size == size else None)


def read_fields(link: Link, dev_id: int, names: Iterable[str]) -> dict[str, int | str]:
    """Several fields of one id: one READ over their span on serial, one register read per field elsewhere."""
    table = table_for(dev_id, link.bridge_id)
    fields = [table[n] for n in names]
    if isinstance(link, SerialLink):
        lo = min(f.address for f in fields)
        hi = max(f.end for f in fields)
        mem = link.read(dev_id, lo, hi - lo)
        return {f.name: f.decode(mem[f.address - lo:f.end - lo]) for f in fields}
    return {f.name: link.read_field(dev_id, f.name) for f in fields}


def read_table(link: Link, dev_id: int) -> tuple[ControlTable, dict[str, int | str]]:
    table = table_for(dev_id, link.bridge_id)
    if isinstance(link, SerialLink):
        mem = link.read(dev_id, 0, table.size)
        return table, {f.name: f.decode(mem[f.address:f.end]) for f in table.fields}
    values: dict[str, int | str] = {}
    for f in table.fields:
        if f.ascii:  # a register frame moves at most 4 bytes: read the string in pieces
            raw = b"".join(link.read(dev_id, a, min(4, f.end - a)) for a in range(f.address, f.end, 4))
            values[f.name] = f.decode(raw)
        else:
            values[f.name] = link.read_field(dev_id, f.name)
    return table, values


def parse_ids(text: str, what: str = "--ids") -> list[int]:
    """'1,2,3' / '0-252' / '1-3,200' -> ids."""
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = (int(x, 0) for x in part.split("-", 1))
                out += range(a, b + 1)
            else:
                out.append(int(part, 0))
    except ValueError:
        raise ToolError(f"{what} {text!r}: write ids like 1,2,3 or 0-252") from None
    bad = [i for i in out if not 0 <= i <= MAX_ID]
    if bad or not out:
        raise ToolError(f"{what} {text!r}: ids must be 0..{MAX_ID}")
    return out


@functools.cache
def _bridge_model() -> int:
    from firmware_proto.profile import load_profile

    return load_profile().model_number  # the shipped profile's bridge model number


def model_name(model: int) -> str:
    if model == XL430_MODEL_NUMBER:
        return "XL430-W250"
    if model == _bridge_model():
        return "cal-robot bridge"
    return "unknown model"
