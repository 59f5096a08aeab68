"""cal-runtime: write a digit on an arm over serial or CAN, closed loop through the camera.

  cal-runtime --port /dev/ttyUSB0 --digit 3                       # any pyserial URL
  cal-runtime --can-channel /dev/ttyACM0@1000000 --digit 3        # slcan adapter; or virtual:NAME
  cal-runtime --link serial --channel /dev/ttyUSB0 --digit 3      # any backend by name (link_backends.py)
  cal-runtime --digit 3 --preview --save out/                     # no hardware: the coverage renderer
  cal-runtime --digit 3 --dry-run                                 # plan, IK, limits, time estimate
  cal-runtime --digit 3 --dry-run --export d3.svg --export d3.gcode   # also .npz (stroke-3), .json
  cal-runtime --port PORT --replay out/digit3_000.json            # write a saved trajectory again
  cal-runtime --port PORT --text 2026 --save out/                 # digits across the page, a box each
  cal-runtime --port PORT --digit 3 --count 8 --pause             # a page-full, then Enter for the next page
  cal-runtime --port PORT --status | --home | --pen up | --estop
  cal-runtime --port PORT --profile arm.toml --digit 3            # refused unless the device is that arm

Ports: /dev/ttyUSB0 or /dev/ttyACM0 (Linux), /dev/cu.usbserial-XXXX (macOS: cu.*, not tty.*), COM3
(Windows; COM10 and up too), socket://HOST:PORT (cal-hil --serial tcp), loop:// (a loopback for tests).

Ctrl-C or SIGTERM while writing: pen up, hold position, partial record saved, exit 130 (143 for SIGTERM).
Ctrl-Z (SIGTSTP) while writing: feed hold (pen up, arm held, watchdog fed); SIGCONT or Ctrl-Z again resumes
where it stopped.
The writing itself is runtime.session (the library API); this module is its command line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from firmware_proto.argtypes import Parser, integer, number
from firmware_proto.cli_common import QUIET, VERBOSE, add_verbosity, closed_pipe, exit_codes_epilog
from firmware_proto.link import LinkError
from firmware_proto.link_backends import BACKENDS, LinkArgsError, add_link_arguments, chosen_links, link_target
from firmware_proto.profile import DeviceProfile, ProfileError, load_profile
from runtime import kinematics as K
from runtime.arm import Arm, ArmError, device_info_from_profile
from runtime.camera import CameraError
from runtime.digits import DIGITS
from runtime.exports import ExportError, check_exports, export_sample
from runtime.outputs import ascii_canvas, save_sample
from runtime.page import PageError
from runtime.page_run import glyph_plan, simulate_glyphs, write_glyphs
from runtime.planner import DEFAULT_SPEED_MM_S, Planner
from runtime.policy import DEFAULT_MODELS_DIR, ModelError, Policy, load_policy
from runtime.profile_check import profile_reach
from runtime.replay import ReplayPolicy
from runtime.session import (
    DEFAULT_RETRIES,
    FeedHold,
    OutputError,
    Session,
    Terminated,
    check_output_dir,
    hold_signals,
    open_arm_link,
    simulate,
    stop_signals,
)
from runtime.vision import VisionError

TYPED_ERRORS = (LinkError, ArmError, ModelError, CameraError, VisionError, K.KinematicsError, ProfileError,
                OutputError, ExportError, PageError)
MAX_SPEED_MM_S = 500.0


class UsageError(ValueError):
    pass


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="cal-runtime", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog=exit_codes_epilog())
    add_verbosity(ap)
    ap.add_argument("--json", action="store_true",
                    help="machine-readable output: --status as one JSON document, --dry-run one JSON line per sample")
    link = ap.add_argument_group("link (one of --port, --can-channel or --link NAME --channel CH)")
    add_link_arguments(link)
    timeouts = ", ".join(f"{b.reply_timeout_s:g} {name}" for name, b in BACKENDS.items())
    link.add_argument("--timeout", type=number(0, 10, lo_open=True),
                      help=f"reply timeout per attempt, s; retries wait twice that (default {timeouts})")
    link.add_argument("--retries", type=integer(0, 100), default=DEFAULT_RETRIES,
                      help=f"retries before a device counts as silent (default {DEFAULT_RETRIES})")
    w = ap.add_argument_group("writing")
    w.add_argument("--digit", type=int, choices=DIGITS, help="the digit to write (0-9)")
    w.add_argument("--text", metavar="DIGITS",
                   help="write these digits across the page, each in its own box (the profile's [page])")
    w.add_argument("--pause", action="store_true",
                   help="when a page is full (--count, --text), home, torque off and wait for Enter to go on")
    w.add_argument("--models", type=Path, default=DEFAULT_MODELS_DIR, help="directory with digit_D.onnx")
    w.add_argument("--camera", help="camera: USB index (0) or URL (default: the endpoint the device reports)")
    w.add_argument("--count", type=integer(1, 10000), default=1, help="samples to write (default 1)")
    w.add_argument("--seed", type=integer(0, 2**32 - 1), default=0,
                   help="seed of sample 0; sample i uses seed + i (default 0)")
    w.add_argument("--save", type=Path, help="write digitD_iii.png/_board.png/.json here (docs/outputs.md)")
    w.add_argument("--export", type=Path, action="append", default=[], metavar="FILE",
                   help="also write each sample as FILE, format by extension: .svg .gcode .npz (stroke-3) .json; "
                        "with --count N, FILE_iii.EXT per sample (docs/outputs.md); repeatable")
    w.add_argument("--replay", type=Path, metavar="FILE",
                   help="write a saved trajectory (.json from --save/--export, or .npz) instead of a model's sample")
    w.add_argument("--speed", type=number(0.5, MAX_SPEED_MM_S), default=DEFAULT_SPEED_MM_S,
                   help=f"pen speed along a segment, mm/s (0.5..{MAX_SPEED_MM_S:g}, default {DEFAULT_SPEED_MM_S:g})")
    w.add_argument("--pace", choices=("auto", "realtime", "asap"), default="auto",
                   help="stream setpoints every 10 ms (realtime) or back to back (asap: an emulator in fast mode); "
                        "auto asks the device's clock")
    w.add_argument("--dry-run", action="store_true", help="plan, IK and limit checks, time estimate; no motion")
    w.add_argument("--preview", action="store_true", help="render what it would write, without hardware")
    w.add_argument("--profile", help="device profile TOML: what --dry-run/--preview plan against (default: the "
                                     "shipped profile); with a link, the arm the device must be (refused, before "
                                     "torque, where they disagree)")
    w.add_argument("--no-home", action="store_true", help="do not return home after writing")
    w.add_argument("--overwrite", action="store_true",
                   help="write even when the box is already inked (refused otherwise: with --count N on one "
                        "board, wipe it between runs)")
    c = ap.add_argument_group("arm commands (instead of writing)")
    c.add_argument("--status", action="store_true", help="print the device's status and exit")
    c.add_argument("--home", action="store_true", help="pen up, move home, exit")
    c.add_argument("--pen", choices=("up", "down"), help="set the pen up or down where it is, exit")
    c.add_argument("--estop", action="store_true", help="latch the device's e-stop (torque off), exit")
    c.add_argument("--clear-estop", action="store_true", help="clear a latched e-stop, exit")
    return ap


def _has_link(a: argparse.Namespace) -> bool:
    try:
        return bool(chosen_links(a))
    except LinkArgsError as e:
        raise UsageError(str(e)) from None


def _open_link(a: argparse.Namespace):
    try:
        backend, channel, opts = link_target(a)
    except LinkArgsError as e:
        raise UsageError(str(e)) from None
    try:
        return open_arm_link(backend, channel, timeout_s=a.timeout, retries=a.retries, **opts)
    except ValueError as e:  # an option the backend refuses (a CAN node out of range, a bad channel)
        raise UsageError(f"{backend} link {channel}: {e}") from None


_LEVEL = [0]  # the run's verbosity (firmware_proto.cli_common): set by main


def _log(msg: str, level: int = 0) -> None:
    if _LEVEL[0] >= level:
        print(msg, flush=True)


def _data(doc: dict) -> None:
    """--json output: one JSON document per line on stdout, whatever the verbosity."""
    print(json.dumps(doc), flush=True)


def _warn(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _report_simulated(a: argparse.Namespace, pol: Policy, mode: str, i: int, seed: int, rec, gen: float) -> float:
    """One planned sample as text (or one JSON line with --json); returns its motion estimate, s."""
    moves = [m for s in rec.steps for m in s.motions]
    est = sum(m["duration_s"] for m in moves)
    q1, q2 = zip(*[(m["target_deg"][0], m["target_deg"][1]) for m in moves], strict=True)
    if a.json:
        _data({"sample": i, "seed": seed, "digit": pol.digit, "mode": mode, "points": len(rec.steps),
               "setpoints": sum(m["setpoints"] for m in moves), "within_limits": True,
               "shoulder_deg": [round(min(q1), 3), round(max(q1), 3)],
               "elbow_deg": [round(min(q2), 3), round(max(q2), 3)], "motion_estimate_s": round(est, 4),
               "speed_mm_s": a.speed, "generated_s": round(gen, 6),
               "trajectory": [[round(v, 4) for v in s.point] + [bool(s.pen_down)] for s in rec.steps]})
    else:
        _log(f"sample {i} seed {seed}: {len(rec.steps)} points, {sum(m['setpoints'] for m in moves)} setpoints, "
             f"all within limits (shoulder {min(q1):.1f}..{max(q1):.1f}, elbow {min(q2):.1f}..{max(q2):.1f} "
             f"deg); motion estimate {est:.2f} s at {a.speed:g} mm/s; generated in {gen * 1000:.1f} ms")
    for s in rec.steps if not a.json else ():
        x, y, z = s.point
        _log(f"  Q{s.index + 1}: x={x:5.2f} y={y:5.2f} z={z:4.2f} {'ink' if s.pen_down else 'air'}")
    if a.preview and not a.json:
        _log(ascii_canvas(rec.final.image))
    return est


def run_simulated(a: argparse.Namespace, pol: Policy, prof: DeviceProfile | None) -> int:
    if _has_link(a) and prof is None:
        # plan against the connected device's own geometry, but never move it
        arm = Arm(_open_link(a))
        try:
            info = arm.connect()
        finally:
            arm.close()
        source = f"device on {arm.link.channel}"
    else:
        prof = prof or load_profile()
        info = device_info_from_profile(prof)
        source = f"profile {prof.name} ({prof.source})"
    why = K.box_fits(info.geom, info.box)
    if why:
        raise ArmError(why)
    mode = "dry-run" if a.dry_run else "preview"
    if not a.json:
        _log(f"{mode}: {source}, model {pol.path}")
    if a.text is not None:
        return simulate_glyphs(a, info, prof, _Policies(a, pol), _log)
    ex = None
    for i in range(a.count):
        seed = a.seed + i
        t0 = time.perf_counter()
        rec, ex = simulate(pol, info, seed, i, a.speed, ex)
        gen = time.perf_counter() - t0
        est = _report_simulated(a, pol, mode, i, seed, rec, gen)
        model = {"path": str(pol.path), "fitness": pol.info.fitness, "versions": pol.info.versions,
                 "preset": pol.info.raw.get("preset"), "curve": pol.info.curve.as_metadata()}
        ctx = {"mode": mode, "model": model, "device": info.as_json(), "speed_mm_s": a.speed,
               "motion_estimate_s": round(est, 4)}
        if a.save:
            paths = save_sample(a.save, rec, ctx)
            _log(f"  saved {', '.join(str(p) for p in paths.values())}")
        for p in export_sample(a.export, rec, info, a.speed, a.count, ctx, a.profile, pol.info.curve):
            _log(f"  exported {p}")
    return 0


def _note_recovered(st: dict) -> None:
    if st.get("recovered_watchdog"):
        _log("note: the watchdog had tripped after the previous host went silent (a clean exit leaves that); "
             "re-enabling torque")


def run_commands(a: argparse.Namespace, arm: Arm, planner: Planner) -> int:
    if a.estop:
        arm.estop()
        _log(arm.driver.estop_text)
        return 0
    if a.clear_estop:
        arm.clear_estop()
        _log(arm.driver.clear_estop_text)
        return 0
    if a.status:
        st = arm.status()
        if a.json:
            _data({"status_word": st.get("status_word"), "flags": st["flags"], "faults": st["faults"],
                   "servos": {str(k): v for k, v in st["servos"].items()}})
            return 0
        _log(f"status: {' '.join(st['flags']) or '-'}; faults: {'; '.join(st['faults']) or 'none'}")
        for sid, s in st["servos"].items():
            _log(f"  id {sid}: {s['present_deg']:8.2f} deg  moving={s['moving']} load={s['present_load']} "
                 f"{s['present_input_voltage'] / 10:.1f} V {s['present_temperature']} C "
                 f"hw_error=0x{int(s['hardware_error_status']):02X}")
        return 0
    _note_recovered(arm.check_before_session())
    if arm.driver.watchdog_ms() == 0:
        _warn("warning: the watchdog is off (watchdog_timeout is 0): if this host dies the arm keeps torque on "
              f"where it is; {arm.driver.watchdog_hint}")
    arm.torque(True)
    if a.home:
        arm.home(planner)
        _log("home")
    if a.pen:
        arm.pen(planner, up=a.pen == "up")
        _log(f"pen {a.pen}")
    return 0


class _Policies:
    """The policy of each digit a page needs, loaded once (--replay: the one trajectory)."""

    def __init__(self, a: argparse.Namespace, first: Policy) -> None:
        self.a, self.loaded = a, {first.digit: first}

    def __call__(self, digit: int) -> Policy:
        if digit not in self.loaded:
            self.loaded[digit] = load_policy(self.a.models, digit)
        return self.loaded[digit]


def run_arm(a: argparse.Namespace, pol: Policy | None, prof: DeviceProfile | None) -> int:
    hold = FeedHold()
    session = Session(_open_link(a), pace=a.pace, speed_mm_s=a.speed, warn=_warn, profile=prof, hold=hold)
    with session, hold_signals(hold):
        info = session.info
        _log(f"device: {session.arm.driver.describe()}")
        if pol is None:
            return run_commands(a, session.arm, session.planner)
        glyphs = glyph_plan(a, info, prof, pol.digit)  # refused here, before torque, when it does not fit
        _note_recovered(session.prepare(pol, a.camera))
        if glyphs is not None:
            rc = write_glyphs(session, glyphs, _Policies(a, pol), a, _log, prof)
            if not a.no_home:
                session.home()
            return rc
        for i in range(a.count):
            seed = a.seed + i
            try:
                res = session.write(pol, seed, i, save=a.save, overwrite=a.overwrite)
            finally:
                if a.save and session.last_paths:
                    _log(f"sample {i}: saved {', '.join(str(p) for p in session.last_paths.values())}")
            rec = res.record
            _log(f"sample {i} seed {seed}: {len(rec.steps)} points, {res.setpoints} setpoints, {rec.wall_s:.2f} s")
            for st in rec.steps:
                x, y, z = st.point
                _log(f"  Q{st.index + 1}: x={x:5.2f} y={y:5.2f} z={z:4.2f} {'ink' if st.pen_down else 'air'}", VERBOSE)
            ctx = session.record_context(pol, res)
            for p in export_sample(a.export, rec, session.info, a.speed, a.count, ctx, curve=pol.info.curve):
                _log(f"  exported {p}")
        if not a.no_home:
            session.home()
        return 0


def _checked(a: argparse.Namespace, commands: bool) -> DeviceProfile | None:
    """Refuse a bad command line before anything loads; the profile is read (and refused if wrong) first."""
    if not commands and a.digit is None and a.replay is None and a.text is None:
        raise UsageError("pass --digit D (0-9), --text DIGITS or --replay FILE, or an arm command (--status, "
                         "--home, --pen, --estop)")
    if a.text is not None and (a.digit is not None or a.replay is not None or a.count != 1):
        raise UsageError("--text writes its own digits once each: it does not combine with --digit, --replay "
                         "or --count")
    if a.text is not None and not (a.text.isascii() and a.text.isdigit()):
        raise UsageError(f"--text takes digits only (0-9), got {a.text!r}")
    check_exports(a.export)
    if commands and not _has_link(a):
        raise UsageError("arm commands need a link: --port PORT, --can-channel CH or --link NAME --channel CH")
    prof = load_profile(a.profile) if a.profile else None  # never silently ignored
    if prof is not None and (why := profile_reach(prof)):
        raise ProfileError(why)
    if a.save is not None and not commands:
        check_output_dir(a.save)  # before the model loads and long before torque goes on
    return prof


def _run(a: argparse.Namespace) -> int:
    commands = bool(a.status or a.home or a.pen or a.estop or a.clear_estop)
    prof = _checked(a, commands)
    first = a.digit if a.text is None else int(a.text[0])
    pol = None if commands else (ReplayPolicy(a.replay, a.digit) if a.replay else load_policy(a.models, first))
    if a.dry_run or a.preview:
        if commands:
            raise UsageError("--dry-run/--preview do not combine with arm commands")
        return run_simulated(a, pol, prof)
    if not _has_link(a):
        raise UsageError("no link: pass --port PORT, --can-channel CH or --link NAME --channel CH "
                         "(or --preview / --dry-run to run without hardware)")
    return run_arm(a, pol, prof)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    _LEVEL[0] = QUIET if a.json and a.verbosity == 0 and (a.dry_run or a.status) else a.verbosity
    # Ctrl-C and SIGTERM are the user's stop (pen up, hold, partial record): see runtime.session.stop_signals
    with stop_signals():
        try:
            return _run(a)
        except Terminated:
            print("terminated: pen up, holding position", file=sys.stderr)
            return 143
        except KeyboardInterrupt:
            print("interrupted: pen up, holding position", file=sys.stderr)
            return 130
        except BrokenPipeError:
            # the reader went away (`| head`): stop quietly; the session has already made the arm safe
            return closed_pipe()
        except UsageError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except TYPED_ERRORS as e:
            print(f"error: {e}", file=sys.stderr)
            return 1


if __name__ == "__main__":
    sys.exit(main())
