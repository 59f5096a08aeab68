"""Cross-build the firmware image for each MCU target and report flash and RAM against the budget.

    python -m tools.firmware_size [--board mps2] [--board bluepill]

Prints one line per board and core (mps2/cortex-m0plus, mps2/cortex-m3, bluepill/cortex-m3): .text,
.data, .bss, flash = .text + .data, RAM = .data + .bss (+ the
stack the linker script reserves), the budget (32 KB flash, 8 KB RAM) and OK / OVER. Exits 1 when a
target is over budget or does not build (warnings are errors, heap use is an error); 2 when the
cross compiler is missing (Debian: apt-get install gcc-arm-none-eabi).
"""

from __future__ import annotations

import argparse
import shutil
import sys

from firmware_proto.firmware import build

STACK = 1536  # mcu/sections.ld STACK_SIZE


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--board", action="append", choices=sorted(build.BOARDS),
                    help="board (repeatable; default: all)")
    args = ap.parse_args(argv)
    if not shutil.which(build.ARM_GCC):
        print(f"error: {build.ARM_GCC} not found; install it (Debian: apt-get install gcc-arm-none-eabi)",
              file=sys.stderr)
        return 2
    rc = 0
    for board, target in build.IMAGES:
        if args.board and board not in args.board:
            continue
        try:
            s = build.section_sizes(build.mcu_image(target, board=board))
        except build.FirmwareBuildError as e:
            print(f"error: {board}/{target}: {e}", file=sys.stderr)
            rc = 1
            continue
        flash, ram = s[".text"] + s[".data"], s[".data"] + s[".bss"] + STACK
        ok = flash <= build.FLASH_BUDGET and ram <= build.RAM_BUDGET
        rc |= 0 if ok else 1
        print(f"{board}/{target}: .text={s['.text']} .data={s['.data']} .bss={s['.bss']} flash={flash} "
              f"({flash / 1024:.1f} KB of {build.FLASH_BUDGET // 1024}) ram={ram} incl. {STACK} stack "
              f"({ram / 1024:.1f} KB of {build.RAM_BUDGET // 1024}) {'OK' if ok else 'OVER'}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
