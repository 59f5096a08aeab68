"""Generate the C firmware's tables (firmware_proto/firmware/fw_tables.[ch]) from the Python definitions.

    python -m tools.gen_firmware_tables [--profile FILE] [--out DIR] [--check]

`--check` exits 1 when the committed files differ from what would be written (a test runs it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from firmware_proto.atomic import atomic_write_text
from firmware_proto.firmware.gen_tables import OUT_DIR, render
from firmware_proto.profile import ProfileError, load_profile


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", help="device profile TOML (default: the shipped one)")
    ap.add_argument("--out", type=Path, default=OUT_DIR, help="output directory (default: firmware_proto/firmware)")
    ap.add_argument("--check", action="store_true", help="exit 1 if the files on disk are not current")
    args = ap.parse_args(argv)
    try:
        h, c = render(load_profile(args.profile))
    except ProfileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stale = []
    for name, text in (("fw_tables.h", h), ("fw_tables.c", c)):
        path = args.out / name
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(str(path))
        else:
            atomic_write_text(path, text)
    if stale:
        print(f"error: {', '.join(stale)} out of date; run python -m tools.gen_firmware_tables", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
