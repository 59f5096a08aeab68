"""cal-proto: the servo-protocol debugging tool (decode, sniff, monitor, one-shot commands, replay).

Modules: decode (frames -> plain words), sniff (pty man-in-the-middle), monitor (live table),
commands (ping/scan/read/write/...), replay (resend a recorded host side), cli (argparse + main).
"""

from __future__ import annotations

import sys

from .cli import build_parser, main

__all__ = ["build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
