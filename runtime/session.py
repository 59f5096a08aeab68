"""The runtime as a library: open an arm (link + device + camera), write samples, get result objects.

    with Session.open(port="/dev/ttyUSB0") as s:              # or can_interface="slcan", can_channel=...
        res = s.write(load_policy(models, 3), seed=0, save="out/")
        print(res.complete, res.paths, res.error)

cal-runtime, `cal-eval --through hil` and tools/bench_runtime.py all go through here, so the safety
rules live here once:
- every check that can fail without motion (device, e-stop, box, camera, markers, the output
  directory) runs before torque goes on;
- any error or stop mid-sample (Ctrl-C, and SIGTERM inside `stop_signals()`) lifts the pen and holds,
  and the partial record is saved with `complete: false` and the error named;
- the link options have defaults chosen so a digit completes under the fault campaign of
  docs/reliability.md (1% byte corruption, 5% frame drops, reply latency up to twice the timeout).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_proto.argtypes import OutputDirError, check_writable_dir
from firmware_proto.link import Link, open_link
from firmware_proto.link_backends import BACKENDS
from firmware_proto.profile import DeviceProfile, WritingBox
from runtime.arm import Arm, ArmError, DeviceInfo
from runtime.camera import CameraError, open_camera
from runtime.hold import FeedHold, hold_here, hold_signals
from runtime.loop import Observation, SampleRecord, SimulatedExecutor, write_sample
from runtime.outputs import save_sample
from runtime.page import write_box
from runtime.planner import DEFAULT_SPEED_MM_S, Planner
from runtime.policy import Policy
from runtime.vision import BoardVision, Lens, to_canvas

DEFAULT_RETRIES = 15  # chosen by the fault campaign (docs/reliability.md); the timeouts are in link_backends.py


DIRTY_BOX = 0.002  # inked fraction of the box above which it is not clean (a few stray camera pixels are)


class DirtyBoxError(ArmError):
    """The box holds ink before the sample began (an unwiped board, the previous sample of --count)."""


OutputError = OutputDirError  # --save names a place the record cannot be written (checked before any motion)


class Terminated(KeyboardInterrupt):
    """SIGTERM (timeout, systemd, kill): handled exactly like Ctrl-C."""


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """Within the block, SIGTERM raises Terminated and SIGINT KeyboardInterrupt (even when a background
    shell started us with SIGINT ignored). Only in the main thread; a no-op elsewhere."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum, frame):  # noqa: ARG001
        raise Terminated("terminated (SIGTERM)")

    old_term = signal.signal(signal.SIGTERM, on_term)
    old_int = signal.getsignal(signal.SIGINT)
    if old_int is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


def check_output_dir(path: str | Path) -> Path:
    """Create `path` if needed and prove a file can be written there; OutputError (one line) if not."""
    return check_writable_dir(path, "--save")


def describe(err: BaseException) -> str:
    if isinstance(err, KeyboardInterrupt):
        return str(err) if isinstance(err, Terminated) else "interrupted (Ctrl-C)"
    return str(err) or type(err).__name__


@dataclass
class SampleResult:
    """What one written sample left: its record, the files saved, and how it ended."""

    record: SampleRecord
    paths: dict[str, Path] = field(default_factory=dict)
    setpoints: int = 0
    baseline_ink: float = 0.0

    @property
    def complete(self) -> bool:
        return self.record.error is None and len(self.record.steps) == self.record.k

    @property
    def error(self) -> str | None:
        return self.record.error

    @property
    def image(self) -> np.ndarray | None:
        return None if self.record.final is None else self.record.final.image


class ArmExecutor:
    """The loop's executor on hardware: the arm streams and waits, the camera + vision observe."""

    KEEPALIVE_S = 0.1

    def __init__(self, arm: Arm, camera, vision: BoardVision, planner: Planner | None = None,
                 hold: FeedHold | None = None, warn: Callable[[str], None] = print) -> None:
        self.arm, self.camera, self.vision = arm, camera, vision
        self.planner, self.feed_hold, self.warn = planner, hold, warn
        self.baseline: np.ndarray | None = None  # ink already in the box when the sample began
        self.holds = 0  # feed holds this executor served

    def begin_sample(self) -> float:
        """Look at the box before writing. Ink already there (an unwiped board, the previous sample of
        --count) is masked out of what the GRU sees; returns the inked fraction of the box."""
        res = self.vision.process(self._grab_keeping_link_alive())
        self.baseline = res.ink if res.ink.any() else None
        return float(res.ink.mean())

    def joints(self) -> np.ndarray:
        return self.arm.joints()

    def execute(self, motion) -> dict:
        if self.feed_hold is not None and self.feed_hold.held and self.planner is not None:
            hold_here(self, motion)
        return self.arm.execute(motion)

    def status(self) -> dict:
        return self.arm.status()

    def _keepalive(self) -> None:
        # With torque on, any fault must stop us. Before it (the first frame of a session), a watchdog bit
        # left by the previous host is expected and only talking to the device matters.
        if self.arm.torque_expected:
            self.arm.check()
        else:
            self.arm.driver.status_word()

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
            self._keepalive()
        if "error" in box:
            raise box["error"]
        return box["frame"]

    def observe(self) -> Observation:
        t0 = time.perf_counter()
        frame = self._grab_keeping_link_alive()
        t1 = time.perf_counter()
        res = self.vision.process(frame)
        ink = res.ink if self.baseline is None else res.ink & ~self.baseline
        image = res.image if self.baseline is None else to_canvas(ink)
        t2 = time.perf_counter()
        return Observation(image, res.board, {"timings": {"grab_s": t1 - t0, "vision_s": t2 - t1},
                                                  "markers": list(res.markers_seen)}, ink=ink)

    def make_safe(self) -> None:
        self.arm.make_safe()

    def close(self) -> None:
        self.camera.close()


def open_arm_link(backend: str, channel: str, *, timeout_s: float | None = None, retries: int | None = None,
                  **options) -> Link:
    """The link to an arm, with the session defaults: the backend's reply timeout (link_backends.py) and
    DEFAULT_RETRIES."""
    return open_link(backend, channel, timeout_s=BACKENDS[backend].reply_timeout_s if timeout_s is None else timeout_s,
                     retries=DEFAULT_RETRIES if retries is None else retries, **options)


def detect_pace(arm: Arm) -> str:
    """An emulator in fast mode does not advance its clock with the wall clock: compare the two over a
    pause shorter than its idle grace (50 ms), after which even fast mode's clock follows the wall."""
    t0, w0 = arm.driver.clock_ms(), time.perf_counter()
    time.sleep(0.03)
    t1, w1 = arm.driver.clock_ms(), time.perf_counter()
    dev_ms = (t1 - t0) % 32768
    return "asap" if dev_ms < 0.5 * (w1 - w0) * 1000.0 else "realtime"


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class Session:
    """One connected arm. `write()` a sample at a time; `close()` (or `with`) makes it safe and lets go."""

    def __init__(self, link: Link, *, pace: str = "auto", speed_mm_s: float = DEFAULT_SPEED_MM_S,
                 warn: Callable[[str], None] = _stderr, profile: DeviceProfile | None = None,
                 hold: FeedHold | None = None) -> None:
        self.link = link
        self.arm = Arm(link, profile=profile)  # the profile's topology picks the driver (runtime/driver.py)
        self.warn = warn
        # the profile's camera calibration (cal-proto calibrate-camera), when it has one: frames are undistorted
        self.lens = Lens.from_profile(profile) if profile is not None else None
        self.feed_hold = hold
        self.executor: ArmExecutor | None = None
        self.camera_source: str | int | None = None
        self._safe = True  # nothing moved since the last make_safe
        self.last_paths: dict[str, Path] = {}  # the files the latest write() saved (also after an error)
        try:
            # a profile is the arm the user says this is: the driver refuses it, before torque, where it is not
            self.info: DeviceInfo = self.arm.connect()
            self.arm.pace = detect_pace(self.arm) if pace == "auto" else pace
            self.planner = Planner(self.info.geom, self.info.box, speed_mm_s)
            self.box: WritingBox = self.info.box  # what the device's box registers hold
            self.watchdog_ms = self.arm.driver.watchdog_ms()
        except BaseException:
            link.close()
            raise

    @classmethod
    def open(cls, backend: str, channel: str, *, timeout_s: float | None = None, retries: int | None = None,
             pace: str = "auto", speed_mm_s: float = DEFAULT_SPEED_MM_S, warn: Callable[[str], None] = _stderr,
             profile: DeviceProfile | None = None, **link_options) -> Session:
        """Open the named link backend on `channel` (`Session.open("serial", "/dev/ttyUSB0")`) and connect."""
        link = open_arm_link(backend, channel, timeout_s=timeout_s, retries=retries, **link_options)
        return cls(link, pace=pace, speed_mm_s=speed_mm_s, warn=warn, profile=profile)

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- before any motion -----------------------------------------------------------------------
    def prepare(self, policy: Policy, camera: str | int | None = None) -> dict:
        """Every check that needs no motion: box reach, pen match, e-stop, faults, camera. Returns the
        device status (with `recovered_watchdog` when the previous host's watchdog trip was cleared)."""
        self.arm.require_box_fits()
        self._warn_pen_mismatch(policy)
        if self.watchdog_ms == 0:
            self.warn("warning: the watchdog is off (watchdog_timeout is 0): if this host dies the pen stays where it "
                      f"is with torque on; {self.arm.driver.watchdog_hint}")
        quiet_s = self.link.longest_silence_s()
        if self.watchdog_ms and quiet_s * 1000 >= self.watchdog_ms:
            self.warn(f"warning: retrying one request can leave the line quiet {quiet_s:.2f} s, as long as the "
                      f"{self.watchdog_ms} ms watchdog: on a lossy line the arm may drop torque; use a "
                      f"reply timeout below {self.watchdog_ms / 3000:.2f} s")
        source = camera if camera is not None else self.info.camera_url
        if source in (None, ""):
            raise CameraError("the device reports no camera endpoint; pass --camera (a USB index or URL), or set "
                              "[camera] url in the profile")
        if "ESTOP" in self.arm.status()["flags"]:
            raise ArmError("the device's e-stop is latched; clear it with --clear-estop once the arm is safe")
        st = self.arm.check_before_session()
        if self.executor is None:
            self.executor = ArmExecutor(self.arm, open_camera(source), self._vision(self.box), self.planner,
                                        self.feed_hold, self.warn)
            self.camera_source = source
        return st

    def _vision(self, box: WritingBox) -> BoardVision:
        return BoardVision(box, lens=self.lens, markers_mm=self.info.markers_mm)

    def use_box(self, box: WritingBox) -> None:
        """Write into `box` from now on (a glyph of the page): its registers on the device, the planner, the
        camera crop. Checked before it is sent: reachable (kinematics.box_fits) and, by the device, on the page."""
        if box == self.box:
            return
        self.arm.require_box_fits(box)
        if self.info.topology == "bridge":  # a direct bus has no bridge table: the page is the profile's alone
            write_box(self.link, box)
        self.box = box
        self.planner = Planner(self.info.geom, box, self.planner.speed)
        if self.executor is not None:
            self.executor.vision, self.executor.planner = self._vision(box), self.planner

    def _warn_pen_mismatch(self, pol: Policy) -> None:
        """The model learnt stroke widths from its writer's pen; a different brush changes what it sees."""
        mp, pen = pol.info.pen or {}, self.info.pen
        dev = {"contact_z": pen.contact_z, "width_at_contact_px": pen.width_at_contact_px,
               "width_at_zero_px": pen.width_at_zero_px}
        off = [k for k, v in dev.items() if k in mp and abs(float(mp[k]) - v) > 1e-3]
        if off:
            self.warn(f"warning: the model was trained with pen {', '.join(f'{k}={mp[k]}' for k in off)}; the "
                      f"device's pen has {', '.join(f'{k}={dev[k]}' for k in off)} (strokes will look different)")

    # ---- writing ---------------------------------------------------------------------------------
    def write(self, policy: Policy, seed: int, sample: int = 0, save: str | Path | None = None,
              context: dict | None = None, camera: str | int | None = None, overwrite: bool = False,
              box: WritingBox | None = None) -> SampleResult:
        """Write one sample (in `box`, a glyph's box on the page; default the box in use). On any error (or
        Ctrl-C / SIGTERM) the pen goes up, the partial record is saved naming the error (when `save`), and
        the error propagates. A box already inked (more than DIRTY_BOX of it) is refused with DirtyBoxError
        before torque goes on, unless `overwrite`."""
        out = check_output_dir(save) if save is not None else None
        if box is not None:
            self.use_box(box)
        if self.executor is None:
            self.prepare(policy, camera)
        ex = self.executor
        assert ex is not None
        rec = SampleRecord(policy.digit, sample, seed, policy.k)
        res = SampleResult(rec)
        self.last_paths = {}
        sent0 = self.arm.setpoints_sent
        try:
            # before torque on for the first sample: a missing camera or hidden markers stop us before any motion
            res.baseline_ink = ex.begin_sample()
            if res.baseline_ink > DIRTY_BOX and not overwrite:
                # a sample written over another is not that sample (issue: --count piled five 3s in one box)
                raise DirtyBoxError(f"the writing box is already {res.baseline_ink:.1%} inked: wipe the board (or "
                                    "change the paper) and run again, or pass --overwrite to write over it")
            if res.baseline_ink > DIRTY_BOX:
                self.warn(f"warning: the writing box is already {res.baseline_ink:.1%} inked; that ink is masked "
                          "out (--overwrite)")
            self._safe = False
            if not self.arm.torque_expected:
                self.arm.torque(True)
            write_sample(policy, self.planner, ex, self.info.pen, np.random.default_rng(seed), rec)
            self.make_safe()  # pen up between samples and at the end
        except BaseException as e:
            rec.error = rec.error or describe(e)
            self.make_safe()
            raise
        finally:
            res.setpoints = self.arm.setpoints_sent - sent0
            if out is not None:
                res.paths = self.last_paths = save_sample(out, rec, self.record_context(policy, res, context))
        return res

    def record_context(self, policy: Policy, res: SampleResult, extra: dict | None = None) -> dict:
        model = {"path": str(policy.path), "fitness": policy.info.fitness, "versions": policy.info.versions,
                 "preset": policy.info.raw.get("preset"), "curve": policy.info.curve.as_metadata()}
        box = {"center_mm": list(self.box.center_mm), "size_mm": self.box.size_mm}
        return {"mode": "arm", "model": model, "device": self.info.as_json(), "speed_mm_s": self.planner.speed,
                "box": box,
                "link": {"channel": self.link.channel, "backend": type(self.link).__name__, "pace": self.arm.pace},
                "camera": str(self.camera_source), **(extra or {}),
                "setpoints_sent": res.setpoints, "baseline_ink": round(res.baseline_ink, 5)}

    def page_image(self, bounds_mm: tuple[float, float, float, float], px_per_mm: float = 4.0) -> np.ndarray:
        """The camera's view of a board region (the page) now, rectified (runtime/vision.py BoardVision.region)."""
        if self.executor is None:
            raise ArmError("page_image before any sample: call prepare() first")
        ex = self.executor
        return ex.vision.region(ex._grab_keeping_link_alive(), bounds_mm, px_per_mm)

    def home(self) -> None:
        self._safe = False
        self.arm.home(self.planner)
        self._safe = True

    def make_safe(self) -> None:
        """Pen up and hold if we had torque on and moved since the last time; never raises."""
        if self.arm.torque_expected and not self._safe:
            self.arm.make_safe()
        self._safe = True

    def close(self) -> None:
        try:
            self.make_safe()
            if self.box != self.info.box and self.info.topology == "bridge":  # the profile's box back for the next host
                with contextlib.suppress(Exception):
                    write_box(self.link, self.info.box)
        finally:
            if self.executor is not None:
                with contextlib.suppress(Exception):
                    self.executor.close()
            self.arm.close()


def simulate(policy: Policy, info: DeviceInfo, seed: int, sample: int = 0, speed_mm_s: float = DEFAULT_SPEED_MM_S,
             executor: SimulatedExecutor | None = None, planner: Planner | None = None
             ) -> tuple[SampleRecord, SimulatedExecutor]:
    """One sample on the coverage renderer (no hardware): --preview, --dry-run and the benchmarks.
    Pass back the returned executor (and a planner) to reuse them for the next sample."""
    ex = executor or SimulatedExecutor(info.geom, info.pen, np.array(info.home_deg))
    ex.reset(np.array(info.home_deg))
    rec = SampleRecord(policy.digit, sample, seed, policy.k)
    planner = planner or Planner(info.geom, info.box, speed_mm_s)
    write_sample(policy, planner, ex, info.pen, np.random.default_rng(seed), rec)
    return rec, ex


__all__ = ["DEFAULT_RETRIES", "DIRTY_BOX", "ArmExecutor", "DirtyBoxError", "FeedHold", "hold_signals",
           "OutputError", "SampleResult", "Session", "Terminated",
           "check_output_dir", "open_arm_link", "simulate", "stop_signals"]
