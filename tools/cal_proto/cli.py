"""Argument parsing and dispatch for cal-proto; every failure ends as one `error: ...` line and a non-zero exit."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Callable

from firmware_proto.argtypes import device_id, integer, number
from firmware_proto.cli_common import exit_codes_epilog
from firmware_proto.link_backends import add_link_arguments, int_auto

from .errors import ToolError

EXIT_OK = 0
EXIT_FAIL = 1  # the device or link said no, or a port is missing
EXIT_USAGE = 2  # bad arguments

DEFAULT_BAUD = 1_000_000


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line on stderr (plus where to look), not a usage dump."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"error: {self.prog}: {message} (see `{self.prog} --help`)\n")
        raise SystemExit(EXIT_USAGE)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _link_options() -> argparse.ArgumentParser:
    """Options every device-facing subcommand shares: one link from the backend table, and its patience."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("link (one of --port, --can-channel or --link NAME --channel CH)")
    add_link_arguments(g)
    g.add_argument("--timeout", type=number(0, 10, lo_open=True), default=0.1,
                   help="reply timeout per try, s (default 0.1)")
    g.add_argument("--retries", type=integer(0, 100), default=2,
                   help="retries after a silent or corrupt reply (default 2)")
    return p


def build_parser() -> argparse.ArgumentParser:
    from . import calib_cmds, check, commands, decode, jog, monitor, replay, sniff

    ap = _Parser(prog="cal-proto", description="cal-proto: the servo-protocol debugging tool "
                 "(decode, sniff, monitor, one-shot commands, replay).", epilog=exit_codes_epilog(),
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND", parser_class=_Parser)
    link = _link_options()

    def add(name: str, func: Callable[[argparse.Namespace], int], helptext: str, with_link: bool = True):
        sp = sub.add_parser(name, help=helptext, description=helptext, parents=[link] if with_link else [])
        sp.set_defaults(func=func, needs_link=with_link)
        return sp

    sp = add("decode", decode.cmd_decode, "decode frames given as hex, a file, or CAN id#data", with_link=False)
    sp.add_argument("hex", nargs="*", help="frame bytes in hex (spaces, commas, 0x prefixes all fine)")
    sp.add_argument("--file", help="hex text, a raw capture, a pyserial spy:// log, a sniff .jsonl log, "
                    "or a CAN .log/.asc/.blf")
    sp.add_argument("--can", action="append", default=[], metavar="ID#DATA", help="CAN frame, e.g. 601#028440 (repeat)")

    sp = add("sniff", sniff.cmd_sniff, "man-in-the-middle: a pty for the host, forwarded to the device, frames printed",
             with_link=False)
    sp.add_argument("--host-side", required=True, metavar="NEW", help="symlink to create for the host program's port")
    sp.add_argument("--device", required=True, metavar="PORT", help="the device's port (pty, tty or pyserial URL)")
    sp.add_argument("--baud", type=int_auto, default=DEFAULT_BAUD, help=f"device baud rate (default {DEFAULT_BAUD})")
    sp.add_argument("--can", action="store_true", help="both sides speak slcan (a USB-CAN adapter); decode via the DBC")
    sp.add_argument("--log", help="write a log: .jsonl (replayable), or with --can also .log/.asc/.blf (python-can)")
    sp.add_argument("--duration", type=_positive_float, default=None, help="stop after this many seconds")
    sp.add_argument("--quiet", action="store_true", help="print only the summary (still logs)")
    sp.add_argument("--hex", action="store_true", help="print the bytes of every frame (and slcan acks) too")

    sp = add("monitor", monitor.cmd_monitor, "live table of each servo and the bridge, like can.viewer")
    sp.add_argument("--once", action="store_true", help="print one snapshot and exit")
    sp.add_argument("--interval", type=_positive_float, default=0.2, help="refresh period, s (default 0.2)")
    sp.add_argument("--ids", default="1,2,3", help="servo ids to show (default 1,2,3)")
    sp.add_argument("--json", action="store_true", help="with --once: one JSON object {servos: [...], bridge: {...}}")

    sp = add("ping", commands.cmd_ping, "ping one id (default: servos 1-3 and the bridge)")
    sp.add_argument("--id", type=int_auto, action="append", help="id to ping (repeat; default 1 2 3 200)")
    sp.add_argument("--json", action="store_true", help="print one JSON object {ping: [...], failed: N}")

    sp = add("scan", commands.cmd_scan, "find ids (and, on serial, baud rates) that answer")
    sp.add_argument("--ids", default="0-252", help="id range/list to probe (default 0-252)")
    sp.add_argument("--bauds", default=None, help="comma list of baud rates to try (serial; default: just --baud)")
    sp.add_argument("--json", action="store_true", help="print one JSON object {scan: [...], found: N}")

    sp = add("read", commands.cmd_read, "read a control-table field by name or address")
    sp.add_argument("id", type=device_id(), help="servo or bridge id")
    sp.add_argument("field", help="field name (e.g. present_position) or address (e.g. 132)")
    sp.add_argument("--size", type=int_auto, default=None, help="bytes to read when FIELD is an address")

    sp = add("write", commands.cmd_write, "write a control-table field by name or address")
    sp.add_argument("id", type=device_id(broadcast=True), help="servo or bridge id (254: every servo, read back)")
    sp.add_argument("field", help="field name or address")
    sp.add_argument("value", help="value in the field's raw units (ticks, 0/1, ...)")
    sp.add_argument("--size", type=int_auto, default=None, help="bytes to write when FIELD is an address")

    sp = add("torque", commands.cmd_torque, "torque on or off (default: servos 1-3)")
    sp.add_argument("state", choices=["on", "off"])
    sp.add_argument("--id", type=int_auto, action="append", help="servo id (repeat; default 1 2 3)")

    sp = add("move", commands.cmd_move, "move one joint to an angle, refusing targets outside the device's limits")
    sp.add_argument("--joint", required=True, help="shoulder, elbow, pen, or a servo id")
    sp.add_argument("--deg", required=True, type=float, help="joint angle in degrees (0 deg = tick 2048)")
    sp.add_argument("--no-torque", action="store_true", help="do not turn torque on if it is off")

    sp = add("pen", commands.cmd_pen, "lift or lower the pen")
    sp.add_argument("state", choices=["up", "down"])
    sp.add_argument("--no-torque", action="store_true", help="do not turn torque on if it is off")

    add("estop", commands.cmd_estop, "engage the emergency stop (torque off everywhere)")

    sp = add("reboot", commands.cmd_reboot, "reboot one id (default: the bridge)")
    sp.add_argument("--id", type=device_id(), default=None, help="id to reboot (default: the bridge, 200)")

    sp = add("table", commands.cmd_table, "dump the control table of an id with names, units and values")
    sp.add_argument("--id", type=int_auto, action="append", help="id (repeat; default 1 2 3 200)")

    add("check", check.cmd_check, "look for misconfigurations that make commands fail silently (limits, faults)")

    sp = add("replay", replay.cmd_replay, "resend the host side of a sniff log with its timing")
    sp.add_argument("log", help="a cal-proto sniff .jsonl log (or, for CAN, .log/.asc/.blf)")
    sp.add_argument("--speed", type=_positive_float, default=1.0, help="time scale: 2 = twice as fast (default 1)")
    sp.add_argument("--quiet", action="store_true", help="print only the summary")
    jog.register(add)
    calib_cmds.register(add)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.cmd is None:
        ap.print_help()
        return EXIT_USAGE
    # Ctrl-C ends monitor/sniff/replay: honour it even when a background shell started us with SIGINT ignored
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    from firmware_proto.link import LinkError

    try:
        return int(args.func(args))
    except (ToolError, LinkError) as e:
        sys.stderr.write(f"error: {e}\n")
        return EXIT_FAIL
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130
    except BrokenPipeError:
        # the reader went away (| head): say nothing more, and keep Python's exit flush from complaining
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAIL
