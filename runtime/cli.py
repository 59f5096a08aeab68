"""cal-runtime: write a digit on an arm over serial or CAN, closed loop through the camera.

  cal-runtime --port /dev/ttyUSB0 --digit 3                       # any pyserial URL
  cal-runtime --can-channel /dev/ttyACM0@1000000 --digit 3        # slcan adapter; or virtual:NAME
  cal-runtime --link serial --channel /dev/ttyUSB0 --digit 3      # any backend by name (link_backends.py)
  cal-runtime --digit 3 --preview --save out/                     # no hardware: the coverage renderer
  cal-runtime --digit 3 --dry-run                                 # plan, IK, limits, time estimate
  cal-runtime --port PORT --status | --home | --pen up | --estop

Ctrl-C while writing: pen up, hold position, exit 130.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from firmware_proto.link import LinkError, open_link
from firmware_proto.link_backends import BACKENDS, LinkArgsError, add_link_arguments, chosen_links, link_target
from firmware_proto.profile import ProfileError, load_profile
from runtime import kinematics as K
from runtime.arm import Arm, ArmError, DeviceInfo, device_info_from_profile
from runtime.camera import CameraError, open_camera
from runtime.digits import DIGITS
from runtime.loop import Observation, SampleRecord, SimulatedExecutor, write_sample
from runtime.outputs import ascii_canvas, save_sample
from runtime.planner import DEFAULT_SPEED_MM_S, Planner
from runtime.policy import DEFAULT_MODELS_DIR, ModelError, Policy, load_policy
from runtime.vision import BoardVision, VisionError, to_canvas

TYPED_ERRORS = (LinkError, ArmError, ModelError, CameraError, VisionError, K.KinematicsError, ProfileError)


class UsageError(ValueError):
    pass


class ArmExecutor:
    """The loop's executor on hardware: the arm streams and waits, the camera + vision observe."""

    def __init__(self, arm: Arm, camera, vision: BoardVision) -> None:
        self.arm, self.camera, self.vision = arm, camera, vision
        self.baseline: np.ndarray | None = None  # ink already in the box when the sample began

    def begin_sample(self) -> float:
        """Look at the box before writing. Ink already there (an unwiped board, the previous sample of
        --count) is masked out of what the GRU sees; returns the inked fraction of the box."""
        res = self.vision.process(self._grab_keeping_link_alive())
        self.baseline = res.ink if res.ink.any() else None
        return float(res.ink.mean())

    def joints(self) -> np.ndarray:
        return self.arm.joints()

    def execute(self, motion) -> dict:
        return self.arm.execute(motion)

    def status(self) -> dict:
        return self.arm.status()

    KEEPALIVE_S = 0.1

    def _grab_keeping_link_alive(self):
        """Grab a frame; if the camera is slow (an IP camera can take longer than the bridge's 500 ms
        watchdog), keep talking to the device meanwhile so it does not drop torque. The grab runs in a
        daemon thread, so Ctrl-C is never held up by a hanging camera."""
        box: dict = {}
        done = threading.Event()

        def work() -> None:
            try:
                box["frame"] = self.camera.grab()
            except BaseException as e:  # handed to the caller's thread
                box["error"] = e
            finally:
                done.set()

        threading.Thread(target=work, name="camera-grab", daemon=True).start()
        while not done.wait(self.KEEPALIVE_S):
            self.arm.check()
        if "error" in box:
            raise box["error"]
        return box["frame"]

    def observe(self) -> Observation:
        t0 = time.perf_counter()
        frame = self._grab_keeping_link_alive()
        t1 = time.perf_counter()
        res = self.vision.process(frame)
        image = res.image if self.baseline is None else to_canvas(res.ink & ~self.baseline)
        t2 = time.perf_counter()
        return Observation(image, res.board, {"timings": {"grab_s": t1 - t0, "vision_s": t2 - t1},
                                                  "markers": list(res.markers_seen)})

    def make_safe(self) -> None:
        self.arm.make_safe()

    def close(self) -> None:
        self.camera.close()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cal-runtime", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    link = ap.add_argument_group("link (one of --port, --can-channel or --link NAME --channel CH)")
    add_link_arguments(link)
    timeouts = ", ".join(f"{b.reply_timeout_s:g} {name}" for name, b in BACKENDS.items())
    link.add_argument("--timeout", type=float, help=f"reply timeout per attempt, s (default {timeouts})")
    link.add_argument("--retries", type=int, default=3, help="retries before a device counts as silent (default 3)")
    w = ap.add_argument_group("writing")
    w.add_argument("--digit", type=int, choices=DIGITS, help="the digit to write (0-9)")
    w.add_argument("--models", type=Path, default=DEFAULT_MODELS_DIR, help="directory with digit_D.onnx")
    w.add_argument("--camera", help="camera: USB index (0) or URL (default: the endpoint the device reports)")
    w.add_argument("--count", type=int, default=1, help="samples to write (default 1)")
    w.add_argument("--seed", type=int, default=0, help="seed of sample 0; sample i uses seed + i (default 0)")
    w.add_argument("--save", type=Path, help="write digitD_iii.png/_board.png/.json here (docs/outputs.md)")
    w.add_argument("--speed", type=float, default=DEFAULT_SPEED_MM_S, help="pen speed along a segment, mm/s")
    w.add_argument("--pace", choices=("auto", "realtime", "asap"), default="auto",
                   help="stream setpoints every 10 ms (realtime) or back to back (asap: an emulator in fast mode); "
                        "auto asks the device's clock")
    w.add_argument("--dry-run", action="store_true", help="plan, IK and limit checks, time estimate; no motion")
    w.add_argument("--preview", action="store_true", help="render what it would write, without hardware")
    w.add_argument("--profile", help="device profile TOML for --dry-run/--preview without a device "
                                     "(default: the shipped profile)")
    w.add_argument("--no-home", action="store_true", help="do not return home after writing")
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
    if a.timeout is not None and a.timeout <= 0:
        raise UsageError("--timeout must be > 0 s")
    try:
        backend, channel, opts = link_target(a)
    except LinkArgsError as e:
        raise UsageError(str(e)) from None
    timeout = a.timeout or BACKENDS[backend].reply_timeout_s
    try:
        return open_link(backend, channel, timeout_s=timeout, retries=a.retries, **opts)
    except ValueError as e:  # an option the backend refuses (a CAN node out of range, a bad channel)
        raise UsageError(f"{backend} link {channel}: {e}") from None


def _detect_pace(arm: Arm) -> str:
    """An emulator in fast mode does not advance its clock with the wall clock: compare the two over a
    pause shorter than its idle grace (50 ms), after which even fast mode's clock follows the wall."""
    bid = arm.link.bridge_id
    t0, w0 = int(arm.link.read_field(bid, "realtime_tick")), time.perf_counter()
    time.sleep(0.03)
    t1, w1 = int(arm.link.read_field(bid, "realtime_tick")), time.perf_counter()
    dev_ms = (t1 - t0) % 32768
    return "asap" if dev_ms < 0.5 * (w1 - w0) * 1000.0 else "realtime"


def _log(msg: str) -> None:
    print(msg, flush=True)


def _warn_pen_mismatch(pol: Policy, info: DeviceInfo) -> None:
    """The model learnt stroke widths from its writer's pen; a different brush changes what it sees."""
    mp = pol.info.pen or {}
    dev = {"contact_z": info.pen.contact_z, "width_at_contact_px": info.pen.width_at_contact_px,
           "width_at_zero_px": info.pen.width_at_zero_px}
    off = [k for k, v in dev.items() if k in mp and abs(float(mp[k]) - v) > 1e-3]
    if off:
        print(f"warning: the model was trained with pen {', '.join(f'{k}={mp[k]}' for k in off)}; the device's pen has "
              f"{', '.join(f'{k}={dev[k]}' for k in off)} (strokes will look different to the model)", file=sys.stderr)


def _context(mode: str, info: DeviceInfo, pol: Policy, a: argparse.Namespace, extra: dict | None = None) -> dict:
    model = {"path": str(pol.path), "fitness": pol.info.fitness, "versions": pol.info.versions,
             "preset": pol.info.raw.get("preset")}
    return {"mode": mode, "model": model,
            "device": info.as_json(), "speed_mm_s": a.speed, **(extra or {})}


def run_simulated(a: argparse.Namespace, pol: Policy) -> int:
    if _has_link(a) and not a.profile:
        # plan against the connected device's own geometry, but never move it
        arm = Arm(_open_link(a))
        try:
            info = arm.connect()
        finally:
            arm.close()
        source = f"device on {arm.link.channel}"
    else:
        prof = load_profile(a.profile)
        info = device_info_from_profile(prof)
        source = f"profile {prof.name} ({prof.source})"
    why = K.box_fits(info.geom, info.box)
    if why:
        raise ArmError(why)
    _warn_pen_mismatch(pol, info)
    planner = Planner(info.geom, info.box, a.speed)
    mode = "dry-run" if a.dry_run else "preview"
    _log(f"{mode}: {source}, model {pol.path}")
    ex = SimulatedExecutor(info.geom, info.pen, np.array(info.home_deg))
    for i in range(a.count):
        seed = a.seed + i
        ex.reset(np.array(info.home_deg))
        rec = SampleRecord(pol.digit, i, seed, pol.k)
        t0 = time.perf_counter()
        write_sample(pol, planner, ex, info.pen, np.random.default_rng(seed), rec)
        gen = time.perf_counter() - t0
        moves = [m for s in rec.steps for m in s.motions]
        est = sum(m["duration_s"] for m in moves)
        q1, q2 = zip(*[(m["target_deg"][0], m["target_deg"][1]) for m in moves], strict=True)
        _log(f"sample {i} seed {seed}: {len(rec.steps)} points, {sum(m['setpoints'] for m in moves)} setpoints, "
             f"all within limits (shoulder {min(q1):.1f}..{max(q1):.1f}, elbow {min(q2):.1f}..{max(q2):.1f} deg); "
             f"motion estimate {est:.2f} s at {a.speed:g} mm/s; generated in {gen * 1000:.1f} ms")
        for s in rec.steps:
            x, y, z = s.point
            _log(f"  Q{s.index + 1}: x={x:5.2f} y={y:5.2f} z={z:4.2f} {'ink' if s.pen_down else 'air'}")
        if a.preview:
            _log(ascii_canvas(rec.final.image))
        if a.save:
            paths = save_sample(a.save, rec, _context(mode, info, pol, a, {"motion_estimate_s": round(est, 4)}))
            _log(f"  saved {', '.join(str(p) for p in paths.values())}")
    return 0


def _note_recovered(st: dict) -> None:
    if st.get("recovered_watchdog"):
        _log("note: the bridge watchdog had dropped torque after the previous host went silent; re-enabling torque")


def run_commands(a: argparse.Namespace, arm: Arm, planner: Planner) -> int:
    if a.estop:
        arm.estop()
        _log("e-stop latched: torque off on all servos (clear with --clear-estop)")
        return 0
    if a.clear_estop:
        arm.clear_estop()
        _log("e-stop cleared (torque is still off; the next write turns it on)")
        return 0
    if a.status:
        st = arm.status()
        _log(f"status: {' '.join(st['flags']) or '-'}; faults: {'; '.join(st['faults']) or 'none'}")
        for sid, s in st["servos"].items():
            _log(f"  id {sid}: {s['present_deg']:8.2f} deg  moving={s['moving']} load={s['present_load']} "
                 f"{s['present_input_voltage'] / 10:.1f} V {s['present_temperature']} C "
                 f"hw_error=0x{int(s['hardware_error_status']):02X}")
        return 0
    _note_recovered(arm.check_before_session())
    arm.torque(True)
    if a.home:
        arm.home(planner)
        _log("home")
    if a.pen:
        arm.pen(planner, up=a.pen == "up")
        _log(f"pen {a.pen}")
    return 0


def run_arm(a: argparse.Namespace, pol: Policy | None) -> int:
    link = _open_link(a)
    arm = Arm(link)
    ex: ArmExecutor | None = None
    try:
        info = arm.connect()
        _log(f"device: {info.profile_name} model 0x{info.model_number:04X} firmware {info.firmware_version} "
             f"protocol {info.protocol_version} on {link.channel}")
        arm.pace = _detect_pace(arm) if a.pace == "auto" else a.pace
        planner = Planner(info.geom, info.box, a.speed)
        if pol is None:
            return run_commands(a, arm, planner)
        arm.require_box_fits()
        _warn_pen_mismatch(pol, info)
        source = a.camera if a.camera is not None else info.camera_url
        if not source:
            raise CameraError("the device reports no camera endpoint; pass --camera (a USB index or URL)")
        ex = ArmExecutor(arm, open_camera(source), BoardVision(info.box))
        if arm.status()["flags"].count("ESTOP"):
            raise ArmError("the device's e-stop is latched; clear it with --clear-estop once the arm is safe")
        _note_recovered(arm.check_before_session())
        ctx = {"link": {"channel": link.channel, "backend": type(link).__name__, "pace": arm.pace},
               "camera": str(source)}
        for i in range(a.count):
            seed = a.seed + i
            rec = SampleRecord(pol.digit, i, seed, pol.k)
            sent0 = arm.setpoints_sent
            # before torque on for the first sample: a missing camera or hidden markers stop us before any motion
            baseline = ex.begin_sample()
            if baseline > 0.002:
                print(f"warning: the writing box is already {baseline:.1%} inked; that ink is masked out "
                      "(wipe the board for a clean result)", file=sys.stderr)
            if i == 0:
                arm.torque(True)
            try:
                write_sample(pol, planner, ex, info.pen, np.random.default_rng(seed), rec)
            finally:
                if a.save:
                    extra = {**ctx, "setpoints_sent": arm.setpoints_sent - sent0, "baseline_ink": round(baseline, 5)}
                    paths = save_sample(a.save, rec, _context("arm", info, pol, a, extra))
                    _log(f"sample {i}: saved {', '.join(str(p) for p in paths.values())}")
            _log(f"sample {i} seed {seed}: {len(rec.steps)} points, {arm.setpoints_sent - sent0} setpoints, "
                 f"{rec.wall_s:.2f} s")
            ex.make_safe()  # pen up between samples and at the end
        if not a.no_home:
            arm.home(planner)
        return 0
    except BaseException:
        if arm.torque_expected:  # an error or Ctrl-C outside a sample (e.g. while homing): same safe stop
            arm.make_safe()
        raise
    finally:
        if ex is not None:
            ex.close()
        arm.close()


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    # Ctrl-C is the user's stop (pen up, hold): honour it even when a background shell started us with
    # SIGINT ignored, which Python would otherwise inherit silently.
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    commands = a.status or a.home or a.pen or a.estop or a.clear_estop
    try:
        if a.count < 1:
            raise UsageError("--count must be >= 1")
        if a.speed <= 0:
            raise UsageError("--speed must be > 0 mm/s")
        if not commands and a.digit is None:
            ap.print_usage(sys.stderr)
            raise UsageError("pass --digit D (0-9), or an arm command (--status, --home, --pen, --estop)")
        if commands and not _has_link(a):
            raise UsageError("arm commands need a link: --port PORT, --can-channel CH or --link NAME --channel CH")
        pol = None if commands else load_policy(a.models, a.digit)
        if a.dry_run or a.preview:
            if commands:
                raise UsageError("--dry-run/--preview do not combine with arm commands")
            return run_simulated(a, pol)
        if not _has_link(a):
            raise UsageError("no link: pass --port PORT, --can-channel CH or --link NAME --channel CH "
                             "(or --preview / --dry-run to run without hardware)")
        return run_arm(a, pol)
    except KeyboardInterrupt:
        print("interrupted: pen up, holding position", file=sys.stderr)
        return 130
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except TYPED_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
