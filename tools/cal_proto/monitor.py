"""cal-proto monitor: a live table of each servo and the bridge, redrawn in place like can.viewer.

Plain ANSI (cursor home + clear) rather than curses, so the same code prints a clean snapshot to
a pipe or a test (`--once`) and redraws on a terminal. A servo that stops answering stays in the
table, marked, instead of ending the monitor.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime

from firmware_proto.control_table import BRIDGE_TABLE, ticks_to_deg
from firmware_proto.link import Link, LinkError, PortError

from .access import connect, link_target, parse_ids, read_fields
from .errors import ToolError
from .words import ID_NAMES, format_value, hw_error_names

SERVO_FIELDS = ("torque_enable", "hardware_error_status", "goal_position", "moving", "present_load",
                "present_velocity", "present_position", "present_input_voltage", "present_temperature")
BRIDGE_FIELDS = ("estop", "watchdog_timeout", "status_word", "setpoints_accepted", "setpoints_rejected")
RPM_PER_UNIT = 0.229
HEADER = (f"{'id':>3}  {'joint':<9} {'torque':<6} {'goal':>8} {'present':>8} {'vel rpm':>8} {'load %':>7} "
          f"{'temp C':>6} {'volt':>5} {'moving':<6} error bits")


def servo_row(link: Link, sid: int) -> tuple[str, bool]:
    name = ID_NAMES.get(sid, "")
    try:
        v = read_fields(link, sid, SERVO_FIELDS)
    except PortError:
        raise
    except LinkError as e:
        return f"{sid:>3}  {name:<9} -- {e}", False
    hw = int(v["hardware_error_status"])
    alert = link.alerts.get(sid, False)
    err = "none" if not hw else hw_error_names(hw)
    if alert and not hw:
        err = "ALERT bit set"
    row = (f"{sid:>3}  {name:<9} {'on' if v['torque_enable'] else 'off':<6} "
           f"{ticks_to_deg(int(v['goal_position'])):>+8.1f} {ticks_to_deg(int(v['present_position'])):>+8.1f} "
           f"{int(v['present_velocity']) * RPM_PER_UNIT:>+8.2f} {int(v['present_load']) / 10:>+7.1f} "
           f"{int(v['present_temperature']):>6} {int(v['present_input_voltage']) / 10:>5.1f} "
           f"{'yes' if v['moving'] else 'no':<6} {err}")
    return row, True


def bridge_line(link: Link) -> tuple[str, bool]:
    bid = link.bridge_id
    try:
        v = read_fields(link, bid, BRIDGE_FIELDS)
    except PortError:
        raise
    except LinkError as e:
        return f"bridge {bid}: -- {e}", False
    sw = format_value(BRIDGE_TABLE["status_word"], int(v["status_word"]))
    return (f"bridge {bid}: status_word {sw}; estop {'LATCHED' if v['estop'] else 'off'}; "
            f"watchdog {v['watchdog_timeout']} ms; setpoints {v['setpoints_accepted']} accepted, "
            f"{v['setpoints_rejected']} rejected"), True


def snapshot(link: Link, ids: list[int], title: str) -> tuple[str, int]:
    """The whole table as text; -> (text, number of ids that answered)."""
    lines = [f"cal-proto monitor  {title}  {datetime.now().strftime('%H:%M:%S.%f')[:-3]}", HEADER]
    answered = 0
    for sid in ids:
        row, ok = servo_row(link, sid)
        lines.append(row)
        answered += ok
    line, ok = bridge_line(link)
    lines.append(line)
    return "\n".join(lines) + "\n", answered + ok


def snapshot_json(link: Link, ids: list[int]) -> dict:
    """The same snapshot as data (`monitor --once --json`): raw field values, degrees, or the error per id."""
    def fields(sid: int, names) -> dict:
        try:
            v = {k: int(x) if not isinstance(x, str) else x for k, x in read_fields(link, sid, names).items()}
        except PortError:
            raise
        except LinkError as e:
            return {"id": sid, "ok": False, "error": str(e)}
        return {"id": sid, "ok": True, **v}

    servos = []
    for sid in ids:
        row = {"name": ID_NAMES.get(sid, ""), **fields(sid, SERVO_FIELDS)}
        if row["ok"]:
            row.update(goal_deg=round(ticks_to_deg(row["goal_position"]), 3),
                       present_deg=round(ticks_to_deg(row["present_position"]), 3))
        servos.append(row)
    return {"servos": servos, "bridge": fields(link.bridge_id, BRIDGE_FIELDS)}


def cmd_monitor(args: argparse.Namespace) -> int:
    ids = parse_ids(args.ids)
    if args.json and not args.once:
        raise ToolError("monitor --json prints one snapshot: add --once")
    title = link_target(args)[1]
    live = not args.once and sys.stdout.isatty()
    with connect(args) as link:
        if args.once and args.json:
            doc = snapshot_json(link, ids)
            print(json.dumps(doc))
            return 0 if all(r["ok"] for r in [*doc["servos"], doc["bridge"]]) else 1
        if args.once:
            text, answered = snapshot(link, ids, title)
            sys.stdout.write(text)
            return 0 if answered == len(ids) + 1 else 1
        try:
            while True:
                t0 = time.monotonic()
                text, _ = snapshot(link, ids, title)
                # cursor home + clear below: redraw in place on a terminal; a pipe gets one table per refresh
                sys.stdout.write("\x1b[H\x1b[J" + text + "(Ctrl-C to quit)\n" if live else text + "\n")
                sys.stdout.flush()
                time.sleep(max(0.0, args.interval - (time.monotonic() - t0)))
        except KeyboardInterrupt:
            return 0
