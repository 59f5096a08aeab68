"""cal-proto check: look for the arm problems that make a host's commands silently fail.

Each finding says what is wrong, why it matters and the command that fixes it. The one that
motivated it: a servo whose EEPROM position limits are narrower than the joint limits the bridge
advertises. The host plans inside the bridge's limits, the servo refuses the goals beyond its
own (DATA_LIMIT), and setpoints go by SYNC WRITE, which has no reply, so nobody hears it.
"""

from __future__ import annotations

import argparse

from firmware_proto.control_table import SCALE_0_1, StatusWord, deg_to_ticks, ticks_to_deg
from firmware_proto.link import DeviceStatusError, Link, LinkError, PortError, VersionMismatch

from .access import connect, read_fields
from .commands import ALL_IDS, JOINTS
from .words import hw_error_names, id_label, status_error_text

STATUS_ADVICE = {
    StatusWord.ESTOP: "the e-stop is latched: `cal-proto write 200 estop 0` (or `cal-proto reboot`)",
    StatusWord.WATCHDOG: "the watchdog dropped torque (the host went silent); `cal-proto torque on` clears it",
    StatusWord.HW_ERROR: "a servo reports a hardware error; see its row below, then `cal-proto reboot --id N`",
    StatusWord.LIMIT_REJECT: "the latest goal-position write was refused (DATA_LIMIT/DATA_RANGE)",
}


def cmd_check(args: argparse.Namespace) -> int:
    problems: list[str] = []
    oks: list[str] = []
    with connect(args) as link:
        _check_answers(link, problems)
        if problems:
            return _report(oks, problems)
        try:
            proto, fw = link.check_version()
            oks.append(f"bridge protocol {proto}, firmware {fw}")
        except VersionMismatch as e:
            problems.append(str(e))
        b = read_fields(link, link.bridge_id, ["status_word", "setpoints_accepted", "setpoints_rejected",
                                               "watchdog_timeout",
                                               *[f"{j}_{k}" for j in JOINTS for k in ("id", "min", "max")]])
        for j in JOINTS:
            _check_joint(link, j, b, oks, problems)
        _check_bridge(b, oks, problems)
    return _report(oks, problems)


def _check_answers(link: Link, problems: list[str]) -> None:
    for i in ALL_IDS:
        try:
            link.ping(i)
        except PortError:
            raise
        except LinkError as e:
            problems.append(f"{id_label(i)} does not answer ({e})")


def _check_joint(link: Link, j: str, b: dict, oks: list[str], problems: list[str]) -> None:
    """A servo's own position limits must cover the joint range the bridge advertises; no hardware error."""
    sid = int(b[f"{j}_id"])
    lo, hi = int(b[f"{j}_min"]) / SCALE_0_1, int(b[f"{j}_max"]) / SCALE_0_1
    try:
        s = read_fields(link, sid, ["id", "min_position_limit", "max_position_limit", "torque_enable",
                                    "hardware_error_status"])
    except DeviceStatusError as e:
        problems.append(f"{j}: reading {id_label(sid)} failed: {status_error_text(e.error)}")
        return
    smin, smax = int(s["min_position_limit"]), int(s["max_position_limit"])
    want_min, want_max = deg_to_ticks(lo), deg_to_ticks(hi)
    if smin > want_min or smax < want_max:
        fix = []
        if smin > want_min:
            fix.append(f"cal-proto write {sid} min_position_limit {want_min}")
        if smax < want_max:
            fix.append(f"cal-proto write {sid} max_position_limit {want_max}")
        servo_deg = f"{ticks_to_deg(smin):+.1f}..{ticks_to_deg(smax):+.1f} deg"
        problems.append(
            f"{j} (id {sid}): the servo accepts {servo_deg} "
            f"({smin}..{smax} ticks) but the bridge tells the host {lo:+.1f}..{hi:+.1f} deg; goals outside "
            "the servo's range are refused with DATA_LIMIT, silently for SYNC WRITE setpoints. Fix: "
            f"cal-proto torque off --id {sid}; " + "; ".join(fix))
    else:
        oks.append(f"{j} (id {sid}): servo limits cover the bridge's {lo:+.1f}..{hi:+.1f} deg")
    hw = int(s["hardware_error_status"])
    if hw:
        problems.append(f"{j} (id {sid}): hardware error {hw_error_names(hw)}; "
                        f"`cal-proto reboot --id {sid}` clears it once the cause is gone")


def _check_bridge(b: dict, oks: list[str], problems: list[str]) -> None:
    sw = int(b["status_word"])
    for bit, advice in STATUS_ADVICE.items():
        if sw & bit:
            problems.append(f"bridge status_word has {bit.name}: {advice}")
    if int(b["setpoints_rejected"]):
        problems.append(f"the bridge refused {b['setpoints_rejected']} of "
                        f"{int(b['setpoints_rejected']) + int(b['setpoints_accepted'])} goal positions since boot; "
                        "`cal-proto sniff` the host to see which; a limit PROBLEM above says why")
    else:
        oks.append(f"no goal positions refused since boot ({b['setpoints_accepted']} accepted)")
    if int(b["watchdog_timeout"]) == 0:
        problems.append("the bridge's watchdog_timeout is 0 (disabled): if the host dies mid-digit the pen stays down "
                        "with torque on; `cal-proto write 200 watchdog_timeout 500`")
    else:
        oks.append(f"watchdog on ({b['watchdog_timeout']} ms)")


def _report(oks: list[str], problems: list[str]) -> int:
    for line in oks:
        print(f"ok       {line}")
    for line in problems:
        print(f"PROBLEM  {line}")
    print(f"-- {len(problems)} problem(s)")
    return 1 if problems else 0
