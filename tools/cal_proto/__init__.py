"""cal-proto: the servo-protocol debugging tool (decode, sniff, monitor, one-shot commands, replay).

Modules: words (packets and table values in plain words), can_words (CAN frames and slcan lines),
decode (byte streams -> events, on the device's own framing), sniff (pty man-in-the-middle), monitor
(live table), commands (ping/scan/read/write/...), check, replay (resend a recorded host side),
cli (argparse + `main`, the `cal-proto` entry point; `python -m tools.cal_proto` runs it too).
"""
