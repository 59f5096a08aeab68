"""Worst-case handling time of a max-size frame by the firmware (host build) vs one 1 Mbaud byte time.

    python -m tools.bench_firmware [--reps 300]

Builds firmware_proto/firmware/bench.c with the firmware core (gcc -O2) and feeds each worst-case
frame one byte per call, as a UART delivers it. The call that receives a frame's last byte does all
the work (decode, checks, execute, answer); its median time over the repetitions is compared with a
byte time at 1 Mbaud (10 bits = 10 us: the budget before the next byte lands) and with the PING
baseline measured in the same run. Host figures: an MCU is slower by its clock ratio (docs/firmware.md).
"""

from __future__ import annotations

import argparse
import subprocess
import sys

from firmware_proto.firmware import build
from tools.machine import machine

BYTE_TIME_NS = 10_000  # 1 start + 8 data + 1 stop bit at 1 Mbaud


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=300, help="repetitions per frame (1..4096, default 300)")
    args = ap.parse_args(argv)
    if not 1 <= args.reps <= 4096:
        print("error: --reps must be in 1..4096", file=sys.stderr)
        return 2
    try:
        exe = build.host_program("bench")
    except build.FirmwareBuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = subprocess.run([str(exe), str(args.reps)], capture_output=True, text=True, check=True).stdout
    rows = [ln.split() for ln in out.splitlines()]
    base = next(float(r[2]) for r in rows if r[0] == "ping_baseline")
    print(f"machine: {machine()}")
    print(f"{'frame':18} {'bytes':>5} {'last byte us':>12} {'/ byte time':>11} {'/ ping':>7} "
          f"{'other bytes ns':>14} {'reply bytes':>11}")
    for kind, n, med, _mx, other, reply in rows:
        print(f"{kind:18} {n:>5} {float(med) / 1000:12.2f} {float(med) / BYTE_TIME_NS:11.2f} "
              f"{float(med) / base:7.1f} {float(other):14.1f} {reply:>11}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
