"""cal-hil: the hardware-in-the-loop emulator of the servo arm, brush and camera.

Prints one line per endpoint on stdout, flushed, then serves until SIGINT/SIGTERM:
    serial: /dev/pts/N
    can-slcan: /dev/pts/M
    camera: http://127.0.0.1:PORT/snapshot.jpg
    stream: http://127.0.0.1:PORT/stream.mjpg
    ready

    cal-hil wipe http://127.0.0.1:PORT/snapshot.jpg   # a running emulator's whiteboard, clean again
"""

from __future__ import annotations

import argparse
import sys
import threading
from typing import TYPE_CHECKING

from firmware_proto.argtypes import Parser, integer, writable_dir
from firmware_proto.cli_common import exit_codes_epilog
from firmware_proto.profile import TOPOLOGIES, DeviceProfile, ProfileError, load_profile
from firmware_proto.pty_serve import stop_event

from .backend import BACKENDS, BackendError, backend_class
from .faults import FAULTS, FaultError, FaultSet

if TYPE_CHECKING:  # the emulator (pymunk, OpenCV) loads only once the inputs are checked
    from .emulator import Emulator


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="cal-hil", description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                epilog=exit_codes_epilog())
    ap.add_argument("--profile", metavar="FILE", help="device profile TOML (default: the shipped hobby SCARA)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--realtime", dest="mode", action="store_const", const="realtime",
                      help="pace the physics to the wall clock")
    mode.add_argument("--fast", dest="mode", action="store_const", const="fast",
                      help="simulated time moves only as the host observes it (default)")
    ap.set_defaults(mode="fast")
    ap.add_argument("--serial", choices=["pty", "tcp", "none"], default="pty",
                    help="serial transport (default: pty); tcp serves socket://127.0.0.1:PORT for hosts without ptys")
    ap.add_argument("--can", choices=["slcan", "none"], default="none", help="CAN transport (slcan on a pty)")
    ap.add_argument("--camera-port", type=integer(0, 65535), default=0, metavar="PORT",
                    help="camera HTTP port on 127.0.0.1 (default: any free port)")
    ap.add_argument("--no-camera", action="store_true", help="do not serve the camera")
    ap.add_argument("--faults", metavar="SPEC", default="",
                    help="comma-separated faults, e.g. corrupt=0.01,latency=5ms,stall=elbow@2.0s\nknown: "
                         + ", ".join(FAULTS))
    ap.add_argument("--firmware", metavar="NAME", default="python",
                    help="firmware backend behind the wire (default: python); known: " + ", ".join(BACKENDS))
    ap.add_argument("--seed", type=integer(0, 2**32 - 1), default=0, help="seed of every random stream (default 0)")
    ap.add_argument("--topology", choices=TOPOLOGIES, default=None,
                    help="bridge: our bridge board (id 200) in front of the servos; dxl-direct: the servos alone on\n"
                         "the bus, as behind a U2D2 (no bridge id, Bus Watchdog, no CAN). Default: the profile's")
    ap.add_argument("--record", metavar="DIR", type=writable_dir("--record"),
                    help="at exit write board.png, tip_path.csv and writing.gif here (checked at start)")
    return ap


def _firmware_for(topology: str, args: argparse.Namespace) -> str:
    """The backend that serves the topology: without a bridge there is no bridge firmware to choose."""
    if topology != "dxl-direct":
        return args.firmware
    if args.firmware != "python":
        raise BackendError(f"--firmware {args.firmware} is bridge firmware; --topology dxl-direct has no bridge")
    if args.can != "none":
        raise BackendError("--topology dxl-direct serves the DYNAMIXEL bus only: drop --can")
    return "dxl-direct"


def _inputs(args: argparse.Namespace) -> tuple[DeviceProfile, FaultSet]:
    """The profile and faults, with the backend checked against them (ProfileError, FaultError, BackendError)."""
    profile = load_profile(args.profile)
    faults = FaultSet.from_spec(args.faults, args.seed)
    args.firmware = _firmware_for(args.topology or profile.topology, args)
    if backend_class(args.firmware).external_host and args.mode != "realtime":
        raise BackendError(f"--firmware {args.firmware} runs on the wall clock (QEMU's SysTick): add --realtime")
    return profile, faults


def _start(emu: Emulator, args: argparse.Namespace) -> list[str]:
    """Start the clock and the transports asked for; the endpoint lines to print."""
    emu.start()
    lines = []
    if args.serial != "none":
        lines.append(f"serial: {emu.start_serial(args.serial)}")
    if args.can == "slcan":
        lines.append(f"can-slcan: {emu.start_slcan()}")
    if not args.no_camera:
        lines.append(f"camera: {emu.start_camera(args.camera_port)}")
        lines.append(f"stream: {emu.camera_server.stream_url}")
    return [*lines, "ready"]


def _serve(emu: Emulator, done: threading.Event) -> None:
    reported: set[str] = set()
    while not done.wait(0.25):
        for err in emu.transport_errors():  # a bug, not the host's fault: say so, keep serving
            if err not in reported:
                reported.add(err)
                print(f"error: emulator failed handling host data on {err}", file=sys.stderr, flush=True)


def _record(emu: Emulator, out: str) -> int:
    from .record import write_record

    try:
        write_record(emu, out)
    except OSError as e:
        print(f"error: cannot write the record to {out}: {e}", file=sys.stderr)
        return 1
    return 0


def wipe_main(argv: list[str]) -> int:
    ap = Parser(prog="cal-hil wipe", description="Wipe the whiteboard of a running cal-hil (emulator only).")
    ap.add_argument("camera_url", help="the camera URL cal-hil printed (http://127.0.0.1:PORT/snapshot.jpg)")
    a = ap.parse_args(argv)
    from .harness import wipe_board

    try:
        wipe_board(a.camera_url)
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["wipe"]:
        return wipe_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:  # the inputs are checked before the heavy imports, so a typo fails fast
        profile, faults = _inputs(args)
        from .emulator import Emulator

        emu = Emulator(profile, mode=args.mode, seed=args.seed, faults=faults, record_frames=bool(args.record),
                       firmware=args.firmware)  # BackendError: e.g. qemu-system-arm missing
    except (ProfileError, FaultError, BackendError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    done = stop_event()
    rc = 0
    try:
        for line in _start(emu, args):
            print(line, flush=True)
        _serve(emu, done)
    except OSError as e:
        print(f"error: cannot start a transport: {e}", file=sys.stderr)
        rc = 1
    finally:
        emu.close()
    if args.record:
        rc = _record(emu, args.record) or rc
    return rc


if __name__ == "__main__":
    sys.exit(main())
