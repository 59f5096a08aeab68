"""Build a board's firmware image and write the files its flashing tools take.

    python -m tools.firmware_image [--board bluepill] [--out build/firmware]

Writes cal-robot-fw.elf, .bin and .hex into --out (atomically) and prints the commands that flash them
(docs/firmware.md: wiring, BOOT0 for the serial bootloader, the bench checks before the first digit).
Exits 2 when the cross compiler is missing or the board is unknown, 1 when the image does not build.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from firmware_proto.firmware import build

HOW = {
    "bluepill": (
        "ST-Link:          st-flash --reset write {bin} 0x08000000",
        "USB-serial (BOOT0=1, reset; then BOOT0=0): stm32flash -w {hex} -v -g 0x0 /dev/ttyUSB0",
        "OpenOCD:          openocd -f interface/stlink.cfg -f target/stm32f1x.cfg "
        "-c 'program {elf} verify reset exit'",
    ),
    "mps2": ("QEMU:             qemu-system-arm -M mps2-an385 -nographic -kernel {elf} -serial pty -serial pty",),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--board", default="bluepill", help=f"one of {', '.join(build.BOARDS)} (default bluepill)")
    ap.add_argument("--out", type=Path, default=Path("build/firmware"), help="directory for the files")
    args = ap.parse_args(argv)
    if args.board not in build.BOARDS:
        print(f"error: unknown board '{args.board}'; known: {', '.join(build.BOARDS)}", file=sys.stderr)
        return 2
    if not shutil.which(build.ARM_GCC):
        print(f"error: {build.ARM_GCC} not found; install it (Debian: apt-get install gcc-arm-none-eabi)",
              file=sys.stderr)
        return 2
    board = build.BOARDS[args.board]
    try:
        elf = build.mcu_image(board.targets[0], board=args.board)
        files = build.flash_files(elf, args.out)
    except build.FirmwareBuildError as e:
        print(f"error: {args.board}: {e}", file=sys.stderr)
        return 1
    s = build.section_sizes(elf)
    print(f"{args.board}/{board.targets[0]}: flash {s['.text'] + s['.data']} bytes, RAM {s['.data'] + s['.bss']} "
          f"bytes + stack; files in {args.out}/")
    names = {"bin": files[".bin"], "hex": files[".hex"], "elf": files[".elf"]}
    for line in HOW[args.board]:
        print("  " + line.format(**names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
