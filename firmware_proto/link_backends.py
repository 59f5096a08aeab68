"""Link backends by name (like python-can's interface table): the class, and how a command line selects it.

A new backend is one module (a `firmware_proto.link.Link` subclass) plus one row in `BACKENDS`.
`cal-runtime` and `cal-proto` build their link options from this table (`add_link_arguments`) and
resolve what the user typed with `link_target`, so a row's flags appear in both. Two spellings:
the generic `--link NAME --channel CH` (python-can's `interface=` / `channel=`), and each row's
shorthand that names the channel and picks the backend at once (`--port /dev/ttyUSB0` = serial).
Nothing here imports a backend: its module loads only when a link of that kind is opened.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass


def int_auto(text: str) -> int:
    """An integer in decimal or 0x hex (an argparse type)."""
    try:
        return int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


@dataclass(frozen=True)
class Option:
    """A backend option on the command line: `flag` sets constructor keyword `kwarg` (None = not passed)."""

    flag: str
    kwarg: str
    type: Callable[[str], object]
    default: object
    help: str


@dataclass(frozen=True)
class Backend:
    target: str  # "module:Class", imported when a link is opened
    channel_flag: str  # the shorthand: gives the channel and selects this backend
    channel_help: str
    options: tuple[Option, ...] = ()
    reply_timeout_s: float = 0.05  # cal-runtime's default per-try reply timeout on this kind of link


BACKENDS: dict[str, Backend] = {
    "serial": Backend(
        "firmware_proto.link_serial:SerialLink", "--port",
        "serial port or any pyserial URL (/dev/ttyUSB0, /dev/pts/5, socket://host:port)",
        (Option("--baud", "baudrate", int_auto, 1_000_000, "serial baud rate (default 1000000)"),),
        reply_timeout_s=0.05),  # short: a lost reply is retried well inside the bridge's 500 ms watchdog
    "can": Backend(
        "firmware_proto.link_can:CanLink", "--can-channel",
        "CAN channel: an slcan adapter's port (/dev/ttyACM0@1000000, slcan:PATH, socket://host:port) "
        "or virtual:NAME",
        (Option("--can-interface", "interface", str, None,
                "python-can interface, slcan or virtual (default: from the channel; a path is slcan)"),
         Option("--can-bitrate", "bitrate", int_auto, None, "CAN bitrate (default 1000000)"),
         Option("--can-node", "node", int_auto, None, "CAN node id of the arm, 1..15 (default 1)")),
        reply_timeout_s=0.05),  # late responses never pass for another request (matching.py), so short is safe
}


class LinkArgsError(ValueError):
    """The link options on a command line do not name exactly one link; the message says what to type."""


def add_link_arguments(group: argparse._ActionsContainer) -> None:
    """Every backend's shorthand and options, plus the generic --link/--channel, on a parser or group."""
    group.add_argument("--link", choices=sorted(BACKENDS), help="link backend by name (with --channel)")
    group.add_argument("--channel", help="the backend's channel (with --link), as its shorthand option takes it")
    for b in BACKENDS.values():
        group.add_argument(b.channel_flag, help=b.channel_help)
        for o in b.options:
            group.add_argument(o.flag, type=o.type, default=o.default, help=o.help)


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def chosen_links(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(backend, channel) for every link the options name (0, 1 or, by mistake, several)."""
    out = [(name, getattr(args, _dest(b.channel_flag))) for name, b in BACKENDS.items()
           if getattr(args, _dest(b.channel_flag), None)]
    if getattr(args, "link", None) or getattr(args, "channel", None):
        if not (args.link and args.channel):
            raise LinkArgsError("--link and --channel go together (e.g. --link serial --channel /dev/ttyUSB0)")
        out.append((args.link, args.channel))
    return out


def link_target(args: argparse.Namespace) -> tuple[str, str, dict]:
    """(backend, channel, constructor options) from parsed link options; LinkArgsError unless exactly one."""
    chosen = chosen_links(args)
    if not chosen:
        shorthands = " or ".join(f"{b.channel_flag} CHANNEL ({n})" for n, b in BACKENDS.items())
        raise LinkArgsError(f"no link: pass {shorthands}, or --link NAME --channel CHANNEL")
    if len(chosen) > 1:
        raise LinkArgsError("give one link, not both: " + " and ".join(f"{BACKENDS[n].channel_flag} {c}"
                                                                   for n, c in chosen))
    name, channel = chosen[0]
    for other, b in BACKENDS.items():
        for o in b.options if other != name else ():
            if getattr(args, _dest(o.flag), o.default) != o.default:
                raise LinkArgsError(f"{o.flag} is an option of the {other} link; this link is {name} "
                                    f"({BACKENDS[name].channel_flag} {channel})")
    opts = {o.kwarg: getattr(args, _dest(o.flag)) for o in BACKENDS[name].options
            if getattr(args, _dest(o.flag), None) is not None}
    return name, channel, opts
