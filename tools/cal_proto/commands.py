"""One-shot commands: ping, scan, read, write, torque, move, pen, estop, reboot, table.

Each opens the link named by --port (serial, any pyserial URL) or --can-channel (CAN), does one
thing, prints what happened in plain words and closes the link. Device refusals come back as
`DeviceStatusError` and are turned into one line that names the status error and what to do.
"""

from __future__ import annotations

import argparse
import json
import time

from firmware_proto.control_table import (
    DEFAULT_BRIDGE_ID,
    SCALE_0_1,
    SCALE_MILLI,
    Field,
    deg_to_ticks,
    ticks_to_deg,
)
from firmware_proto.link import DeviceStatusError, Link, LinkError, PortError
from firmware_proto.link_serial import SerialLink
from firmware_proto.packet import BROADCAST_ID
from firmware_proto.profile import Z_MAX

from .access import connect, link_target, model_name, parse_ids, read_fields, read_table, refusal, resolve_field
from .errors import ToolError
from .words import describe_bytes, format_value, id_label, status_error_text

SERVO_IDS = (1, 2, 3)
ALL_IDS = (*SERVO_IDS, DEFAULT_BRIDGE_ID)
JOINTS = ("shoulder", "elbow", "pen")
SCAN_TIMEOUT_S = 0.02
CONFIRM_MAX_IDS = 16  # ids the fast pass missed that are asked again at the link's timeout
CONFIRM_RETRIES = 2
MOVE_SETTLE_S = 5.0
PEN_DOWN_Z = 2.0  # brush height for `pen down` when --z is not given: halfway into the contact range


# ------------------------------------------------------------------ commands


def cmd_ping(args: argparse.Namespace) -> int:
    ids = args.id or list(ALL_IDS)
    rows: list[dict] = []
    with connect(args) as link:
        for i in ids:
            t0 = time.perf_counter()
            row = {"id": i, "name": id_label(i), "ok": False, "model": None, "model_name": None,
                   "round_trip_ms": None, "error": None}
            rows.append(row)
            try:
                model = link.ping(i)
            except DeviceStatusError as e:
                row["error"] = f"answered with error: {status_error_text(e.error)}"
            except PortError:
                raise
            except LinkError as e:
                row["error"] = f"no reply ({e})"
            else:
                row.update(ok=True, model=model, model_name=model_name(model),
                           round_trip_ms=round((time.perf_counter() - t0) * 1000, 3))
            if not args.json:
                print(f"{row['name']}: {row['error']}" if row["error"] else
                      f"{row['name']}: model {row['model']} ({row['model_name']}), "
                      f"round trip {row['round_trip_ms']:.2f} ms")
    failed = sum(not r["ok"] for r in rows)
    if args.json:
        print(json.dumps({"ping": rows, "failed": failed}))
    return 1 if failed else 0


def _probe(link: Link, ids: list[int]) -> dict[int, int]:
    found: dict[int, int] = {}
    if isinstance(link, SerialLink) and len(ids) > 8:
        found = {i: m for i, (m, _fw) in link.broadcast_ping(window_s=0.2).items() if i in ids}
        return found
    for i in ids:
        try:
            found[i] = link.ping(i)
        except DeviceStatusError:
            found[i] = -1
        except PortError:
            raise
        except LinkError:
            pass
    return found


def cmd_scan(args: argparse.Namespace) -> int:
    ids = parse_ids(args.ids)
    backend, _channel, _ = link_target(args)
    if backend == "can":
        if args.bauds:
            raise ToolError("--bauds applies to serial links only; the CAN bitrate is --can-bitrate")
        bauds: list[int | None] = [None]
    else:
        try:
            bauds = [int(b, 0) for b in args.bauds.split(",")] if args.bauds else [args.baud]
        except ValueError:
            raise ToolError(f"--bauds {args.bauds!r}: write rates like 57600,115200,1000000") from None
    total, rows = 0, []
    for baud in bauds:
        over = {"timeout_s": min(args.timeout, SCAN_TIMEOUT_S), "retries": 0}
        if baud is not None:
            over["baudrate"] = baud
        with connect(args, **over) as link:
            found = _probe(link, ids)
        missing = [i for i in ids if i not in found]
        if missing and len(missing) <= CONFIRM_MAX_IDS:
            # the fast pass has no retries: a busy device misses a ping now and then, so the few ids it did not
            # hear are asked again at the link's own timeout, with CONFIRM_RETRIES, before they count as absent
            confirm = {k: v for k, v in over.items() if k == "baudrate"} | {"retries": CONFIRM_RETRIES}
            with connect(args, **confirm) as link:
                found.update(_probe(link, missing))
        where = f"at {baud} baud" if baud else "on CAN"
        for i, m in sorted(found.items()):
            rows.append({"baud": baud, "id": i, "name": id_label(i), "model": m if m >= 0 else None,
                         "model_name": model_name(m) if m >= 0 else None, "status_error": m < 0})
            what = f"model {m} ({model_name(m)})" if m >= 0 else "answers with a status error"
            if not args.json:
                print(f"{where}: {id_label(i)}: {what}")
        if not found and not args.json:
            print(f"{where}: no id answered")
        total += len(found)
    print(json.dumps({"scan": rows, "found": total}) if args.json else f"-- {total} found")
    return 0 if total else 1


def cmd_read(args: argparse.Namespace) -> int:
    with connect(args) as link:
        addr, size, f = resolve_field(link, args.id, args.field, args.size)
        try:
            data = link.read(args.id, addr, size)
        except DeviceStatusError as e:
            raise refusal(e, f"the read of {size} B at {addr}") from None
    print(f"{id_label(args.id)}:")
    for line in describe_bytes(args.id, addr, data, link.bridge_id):
        print(line)
    return 0


def _parse_value(f: Field | None, text: str, size: int) -> bytes:
    if f is not None and f.ascii:
        return f.encode(text)
    try:
        v = int(text, 0)
    except ValueError:
        raise ToolError(f"value {text!r} is not an integer (decimal or 0x hex)") from None
    if f is not None:
        try:
            return f.encode(v)
        except OverflowError:
            raise ToolError(f"{f.name}={v} does not fit its {f.size}-byte field ({f.range_text()})") from None
    try:
        return v.to_bytes(size, "little", signed=v < 0)
    except OverflowError:
        raise ToolError(f"{v} does not fit {size} bytes") from None


def _write_hint(link: Link, dev_id: int, f: Field | None, e: DeviceStatusError) -> str:
    if f is None:
        return ""
    if f.name == "goal_position" and e.code == 6:
        try:
            lo = read_fields(link, dev_id, ["min_position_limit", "max_position_limit"])
            a, b = int(lo["min_position_limit"]), int(lo["max_position_limit"])
            return (f"the device accepts {a}..{b} ticks ({ticks_to_deg(a):+.1f}..{ticks_to_deg(b):+.1f} deg); "
                    "see min/max_position_limit")
        except LinkError:
            return "read min_position_limit / max_position_limit"
    if e.code == 7:
        return f"{f.name} is {f.access.value}" + ("; turn torque off first" if f.access.value == "RW-EEPROM" else "")
    if e.code == 4:
        if f.name == "id":  # in range and still refused: another unit answers to that id
            return f"id accepts {f.range_text()} and no id another device already has; `cal-proto scan` lists them"
        return f"{f.name} accepts {f.range_text()}"
    if e.code == 1 and f.name == "torque_enable":
        return "the e-stop is latched; release it with `cal-proto write 200 estop 0`"
    return ""


def cmd_write(args: argparse.Namespace) -> int:
    with connect(args) as link:
        addr, size, f = resolve_field(link, args.id, args.field, args.size)
        data = _parse_value(f, args.value, size)
        what = f"{f.name} = {args.value}" if f else f"{size} B at {addr}"
        try:
            link.write(args.id, addr, data)
        except DeviceStatusError as e:
            raise refusal(e, f"the write {what}", _write_hint(link, args.id, f, e)) from None
        if args.id == BROADCAST_ID:  # nobody answers a broadcast: read it back from every servo
            refused = [i for i in SERVO_IDS if link.read(i, addr, len(data)) != data]
            if refused:
                raise ToolError(f"broadcast write {what}: servo(s) {', '.join(map(str, refused))} did not take it "
                                "(it reads back differently: out of range, EEPROM with torque on, or read-only?); "
                                "write to one servo id to see its error")
    print(f"{id_label(args.id)}: wrote")
    for line in describe_bytes(args.id, addr, data, link.bridge_id):
        print(line)
    return 0


def cmd_torque(args: argparse.Namespace) -> int:
    ids = args.id or list(SERVO_IDS)
    on = args.state == "on"
    with connect(args) as link:
        for i in ids:
            try:
                link.write_field(i, "torque_enable", int(on))
            except DeviceStatusError as e:
                f = link.field(i, "torque_enable")
                raise refusal(e, f"torque {args.state}", _write_hint(link, i, f, e)) from None
            print(f"{id_label(i)}: torque {args.state}")
    return 0


def _joint_id(link: Link, joint: str) -> tuple[str, int]:
    """--joint as a name (shoulder/elbow/pen, id read from the bridge) or a servo id."""
    try:
        sid = int(joint, 0)
    except ValueError:
        name = joint.lower()
        if name not in JOINTS:
            raise ToolError(f"--joint {joint!r}: use shoulder, elbow, pen or a servo id") from None
        return name, int(link.read_field(link.bridge_id, f"{name}_id"))
    ids = read_fields(link, link.bridge_id, [f"{j}_id" for j in JOINTS])
    for j in JOINTS:
        if int(ids[f"{j}_id"]) == sid:
            return j, sid
    raise ToolError(f"--joint {sid}: the bridge names no joint with that id (ids {sorted(ids.values())})")


def joint_limits(link: Link, joint: str, sid: int) -> tuple[float, float]:
    """The tighter of the bridge's joint limits (0.1 deg) and the servo's position limits (ticks), in degrees."""
    b = read_fields(link, link.bridge_id, [f"{joint}_min", f"{joint}_max"])
    s = read_fields(link, sid, ["min_position_limit", "max_position_limit"])
    lo = max(int(b[f"{joint}_min"]) / SCALE_0_1, ticks_to_deg(int(s["min_position_limit"])))
    hi = min(int(b[f"{joint}_max"]) / SCALE_0_1, ticks_to_deg(int(s["max_position_limit"])))
    return lo, hi


def _goto(link: Link, joint: str, sid: int, deg: float, wait: bool, torque: bool = True) -> int:
    lo, hi = joint_limits(link, joint, sid)
    if not lo <= deg <= hi:
        raise ToolError(f"{joint} {deg:+.1f} deg is outside the device's limits {lo:+.1f}..{hi:+.1f} deg; "
                        "nothing was sent")
    ticks = deg_to_ticks(deg)
    if not int(link.read_field(sid, "torque_enable")):
        # Usually the bridge watchdog: it drops torque once the host has been silent for watchdog_timeout.
        if not torque:
            print(f"note: torque is off on {id_label(sid)}, so it will not move (drop --no-torque)")
        else:
            try:
                link.write_field(sid, "torque_enable", 1)
            except DeviceStatusError as e:
                hint = _write_hint(link, sid, link.field(sid, "torque_enable"), e)
                raise refusal(e, "torque on (needed for the move)", hint) from None
            print(f"torque was off on {id_label(sid)}; turned it on for this move")
    try:
        link.write_field(sid, "goal_position", ticks)
    except DeviceStatusError as e:
        hint = _write_hint(link, sid, link.field(sid, "goal_position"), e)
        raise refusal(e, f"goal_position {ticks}", hint) from None
    print(f"{joint} (id {sid}): goal {deg:+.1f} deg = {ticks} ticks (limits {lo:+.1f}..{hi:+.1f} deg)")
    if not wait:
        return 0
    deadline = time.monotonic() + MOVE_SETTLE_S
    while True:
        st = read_fields(link, sid, ["moving", "present_position"])
        if not int(st["moving"]) or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    pos = int(st["present_position"])
    state = "still moving" if int(st["moving"]) else "settled"
    off = ticks_to_deg(pos) - deg
    print(f"{joint}: {state} at {ticks_to_deg(pos):+.1f} deg ({pos} ticks), {off:+.2f} deg off the goal")
    return 0


def cmd_move(args: argparse.Namespace) -> int:
    with connect(args) as link:
        joint, sid = _joint_id(link, args.joint)
        return _goto(link, joint, sid, args.deg, wait=True, torque=not args.no_torque)


def cmd_pen(args: argparse.Namespace) -> int:
    with connect(args) as link:
        g = read_fields(link, link.bridge_id, ["pen_id", "pen_min", "pen_max", "pen_contact_z"])
        contact = int(g["pen_contact_z"]) / SCALE_MILLI
        z = Z_MAX if args.state == "up" else min(PEN_DOWN_Z, contact * 0.5)
        lo, hi = int(g["pen_min"]) / SCALE_0_1, int(g["pen_max"]) / SCALE_0_1
        deg = lo + z / Z_MAX * (hi - lo)
        print(f"pen {args.state}: z = {z:g} (contact below z = {contact:g})")
        return _goto(link, "pen", int(g["pen_id"]), deg, wait=True, torque=not args.no_torque)


def cmd_estop(args: argparse.Namespace) -> int:
    with connect(args) as link:
        link.estop()
        sw = link.read_field(link.bridge_id, "status_word")
    print(f"e-stop engaged; bridge status_word {format_value(link.field(link.bridge_id, 'status_word'), sw)}")
    print("release: cal-proto write 200 estop 0, then cal-proto torque on")
    return 0


def cmd_reboot(args: argparse.Namespace) -> int:
    with connect(args) as link:
        i = args.id if args.id is not None else link.bridge_id
        try:
            link.reboot(i)
        except DeviceStatusError as e:
            raise refusal(e, "the reboot") from None
        time.sleep(0.05)
        model = link.ping(i)
    print(f"{id_label(i)}: rebooted, answers ping again (model {model})")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    ids = args.id or list(ALL_IDS)
    with connect(args) as link:
        for i in ids:
            try:
                table, values = read_table(link, i)
            except DeviceStatusError as e:
                raise refusal(e, "the table read") from None
            print(f"== {id_label(i)}: {table.name} table")
            print(f"{'addr':>4} {'size':>4} {'access':<9} {'name':<24} value")
            for f in table.fields:
                print(f"{f.address:>4} {f.size:>4} {f.access.value:<9} {f.name:<24} {format_value(f, values[f.name])}")
    return 0
