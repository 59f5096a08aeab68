"""Worst-case handling time of a max-size frame by the firmware (host build) vs one 1 Mbaud byte time.

    python -m tools.bench_firmware [--reps 300]

Builds firmware_proto/firmware/bench.c with the firmware core (gcc -O2) and feeds each worst-case
frame as the MCU loop takes it (mcu/main.c): one byte per pass, each pass fw_feed then fw_poll, then
passes of fw_poll until the instruction is done (SYNC READ, BULK READ/WRITE and FAST SYNC READ run as
jobs, one bounded step per pass). Each pass position's median over the repetitions is taken; the
largest is the frame's worst call, compared with a byte time at 1 Mbaud (10 bits = 10 us: the budget
before the next byte lands) and with the PING baseline measured in the same run. Host figures: an
MCU is slower by its clock ratio (docs/firmware.md).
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
    print(f"{'frame':20} {'bytes':>5} {'worst call us':>13} {'/ byte time':>11} {'/ ping':>7} {'at pass':>8} "
          f"{'last byte us':>12} {'passes after':>12} {'reply bytes':>11}")
    for kind, n, worst, at, last, after, _mean, reply in rows:
        where = f"byte {int(at) + 1}" if int(at) < int(n) else f"+{int(at) - int(n) + 1}"
        print(f"{kind:20} {n:>5} {float(worst) / 1000:13.2f} {float(worst) / BYTE_TIME_NS:11.2f} "
              f"{float(worst) / base:7.1f} {where:>8} {float(last) / 1000:12.2f} {after:>12} {reply:>11}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
