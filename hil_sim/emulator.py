"""The emulator: physics + ink + camera + a firmware backend, on one simulated clock.

`Emulator(profile, mode="fast"|"realtime", seed=..., faults=..., firmware="python")` owns an
ArmPhysics, a Whiteboard, the servos' own model (hil_sim/servos.py), a camera feed, a recorder and
a firmware backend chosen by name from hil_sim/backend.py, and wires them together: after every
host request or firmware tick the servos follow the backend's commands (hil_sim/follow.py: goals
become servo targets, torque switches the servos, a reboot clears a latched error), and it hands the backend
the servos' measured state before anything the host can read is answered (observationally the
same as writing it every 1 ms tick, at a fraction of the cost).

When simulated time moves is hil_sim/clock.py (docs/hil.md, "Time in the emulator"); timed faults
fire through their own `fire` (hil_sim/faults.py) on the FaultTarget methods below; transports and
threads are hil_sim/serve.py.

Host entry points (all thread-safe, one lock): `feed(bytes) -> bytes` (the serial byte stream),
`can_handle(msg) -> [msg]` and `can_poll() -> [msg]` (CAN frames). Transports (pty serial, slcan
pty, in-process python-can virtual bus) and the camera server are started by `start_*` methods.
"""

from __future__ import annotations

import math
import threading
import time
from typing import TYPE_CHECKING

from firmware_proto.control_table import HardwareError
from firmware_proto.packet import Status, body_of, build_frame, crc16
from firmware_proto.profile import DeviceProfile, load_profile
from firmware_proto.stream import StreamDecoder

from .arm import DT, ArmPhysics, MechParams
from .backend import DeviceBackend, backend_class
from .board import Whiteboard
from .camera import CameraEffects, CameraFeed, CameraServer, VirtualCamera
from .clock import MODES, Clock
from .faults import Fault, FaultSet
from .follow import EmulatorEvents, Follower
from .record import PathSample, Recorder
from .requests import Request, classify, classify_can, classify_frame
from .serve import Services
from .servos import Servos

if TYPE_CHECKING:  # python-can (and cantools) load only when a CAN host appears
    import can

__all__ = ["MODES", "Emulator", "EmulatorEvents", "PathSample"]

CHUNK_STEPS = 10  # physics steps between bookkeeping passes (heat, faults, watchdog, path)
WATCHDOG_CHECK_S = 0.010  # the firmware's tick period
BROWNOUT_SAG_S = 0.200  # low-voltage warning before the supply collapses
BROWNOUT_SILENT_S = 0.300  # reboot time: the bridge answers nothing


class Emulator:
    """The emulated arm, brush, board and camera behind a firmware backend."""

    def __init__(self, profile: DeviceProfile | str | None = None, *, mode: str = "fast", seed: int = 0,
                 faults: FaultSet | str | None = None, mech: MechParams | None = None,
                 camera_effects: CameraEffects | None = None, record_frames: bool = False,
                 firmware: str = "python") -> None:
        self.profile = profile if isinstance(profile, DeviceProfile) else load_profile(profile)
        crc16(b"\0\0")  # builds the CRC table now: its first use (20-250 ms) must not delay a host's first reply
        self.mode = mode
        self.seed = seed
        self.faults = faults if isinstance(faults, FaultSet) else FaultSet.from_spec(faults, seed)
        self.lock = threading.RLock()
        self.arm = ArmPhysics(self.profile, mech)
        self.board = Whiteboard(self.profile)
        self.servos = Servos(self.profile, self.arm)
        self.clock = Clock(mode, lambda: self.arm.steps, self._advance_steps, self.settle, self.any_moving)
        self.events = EmulatorEvents()
        self._follow = Follower(self.arm, self.servos, self.events, lambda: self.time_s)
        self._obey = self._follow.obey
        self.camera_feed = CameraFeed(self.profile, self.board, seed, camera_effects, self.faults,
                                      lambda: self.time_s, self.lock)
        self._backend_class = backend_class(firmware)
        self.firmware = firmware
        self._decoder = StreamDecoder()  # splits host bytes into packets, so the clock can act between them
        self._timed: list[Fault] = list(self.faults.timed)
        self._silent_until = -1.0
        self._brownout_at: float | None = None
        self._camera_url = ""
        self._next_tick = 0.0
        self._services = Services(self)
        self.camera_server: CameraServer | None = None
        self.serial_port = ""
        self.slcan_port = ""
        self._all_goals = frozenset(j.id for j in self.profile.joints)  # a CAN SETPOINT sets all of them
        self._power_on()
        self.recorder = Recorder(self.arm, self.board, record_frames)  # its first sample sees the powered goals

    # ================================================================ the firmware backend
    def _power_on(self) -> None:
        """(Re)start the bridge firmware: a fresh backend instance; the servos reboot with it."""
        self.device: DeviceBackend = self._backend_class(self.profile)
        self._follow.reset(self.device)
        if self._camera_url:
            self.device.set_camera_url(self._camera_url)
        self._obey()
        self._publish()

    def _publish(self) -> None:
        self.device.sense(self.servos.feedback(self._brownout_at is not None), self.camera_server is not None)

    # ---- FaultTarget: what a timed fault does (hil_sim/faults.py)
    def stall(self, joint: int) -> None:
        self.arm.set_stalled(joint, True)

    def overload(self, joint: int) -> None:
        self._follow.latch(joint, HardwareError.OVERLOAD)

    def heat(self, joint: int, watts: float) -> None:
        self.servos[joint].heater_w = watts

    def brownout(self) -> None:
        self._brownout_at = self.time_s
        for s in self.servos.state:
            s.hw_error = int(s.hw_error | HardwareError.INPUT_VOLTAGE)

    # ================================================================ simulated time
    @property
    def time_s(self) -> float:
        return self.arm.steps * DT

    def any_moving(self) -> bool:
        return self.servos.any_moving()

    def advance(self, seconds: float) -> None:
        """Run the physics for `seconds` of simulated time (rounded to whole 1 ms steps)."""
        with self.lock:
            self._advance_steps(int(round(seconds / DT)))

    def settle(self, max_s: float = 2.0) -> bool:
        """Run until no servo is moving (or max_s passes). True if it settled."""
        with self.lock:
            end = self.arm.steps + int(round(max_s / DT))
            while self.arm.steps < end:
                if not self.any_moving():
                    return True
                self._advance_steps(min(10, end - self.arm.steps))
            return not self.any_moving()

    def _advance_steps(self, n: int) -> None:
        arm, board = self.arm, self.board
        sample, lift = board.sample, board.lift
        while n > 0:
            k = min(n, CHUNK_STEPS)
            if self._timed:  # stop the chunk where the next timed fault fires
                k = max(1, min(k, int(math.ceil((self._timed[0].at_s - self.time_s) / DT - 1e-9))))
            arm.step(k, sample, lift)
            n -= k
            self._after_chunk(k * DT)

    def _after_chunk(self, dt: float) -> None:
        t = self.arm.steps * DT  # self.time_s
        timed = self._timed
        while timed and timed[0].at_s <= t + 1e-9:
            timed.pop(0).fire(self)
        for i, bit in self.servos.warm(dt):
            self._follow.latch(i, bit)
        if self._brownout_at is not None and t >= self._brownout_at + BROWNOUT_SAG_S:
            self._brownout_at = None
            self._silent_until = t + BROWNOUT_SILENT_S
            self.events.brownouts += 1
            self._power_on()
        if t >= self._next_tick:
            self._next_tick = t + WATCHDOG_CHECK_S
            if self.device.external_host:  # no host reads pass through here: hand it the world each tick
                self._publish()
            self.device.tick(self.arm.steps)
            self._obey()
        self.recorder.due(t)

    # ================================================================ host requests (both wires)
    def _begin(self, req: Request) -> bool:
        """The clock rule, then: may the firmware answer now? (not while it reboots after a brownout)"""
        self.events.packets += 1
        self.clock.before(req)
        if self.time_s < self._silent_until:
            return False
        if req.is_read:
            self._publish()
        return True

    def _end(self, req: Request) -> None:
        self._obey()
        if req.goal_ids:
            self.events.setpoints += 1
            self.clock.after(req)

    # ---- serial bytes
    def feed(self, data: bytes) -> bytes:
        """Host -> device serial bytes (any chunking); returns the device's reply bytes.

        Transport faults apply here (so every transport and the in-process API see them alike):
        byte corruption and drops both ways, lost replies, reply latency (a wall-clock sleep).
        A chunk that is exactly one frame (the usual request/response case) goes to the firmware
        as it is; anything else is split into packets first, so the clock can act between them.
        Framing is firmware_proto's StreamDecoder either way: bytes it rejects are no request, and the
        frames it accepts reach the backend through `feed_frame` (checked once, here).
        """
        faults = self.faults
        if faults.mangles_bytes:
            data = faults.mangle(data)
        out = bytearray()
        with self.lock:
            self.clock.host_arrives()
            bid = self.device.bridge_id
            body = self._decoder.whole_frame(data)
            if body is not None:
                req = classify_frame(data[4], body, bid)
                if req is not None:
                    out += self._serial_request(req, data, body)
            else:
                for p in self._decoder.feed(data):
                    if not isinstance(p, Status):
                        b = body_of(p)
                        out += self._serial_request(classify(p, bid), build_frame(p.id, b), b)
        if not out:
            return b""
        if faults.latency is not None:
            self._delay_reply(faults.delay_s())
        return faults.mangle(bytes(out)) if faults.mangles_bytes else bytes(out)

    def _delay_reply(self, seconds: float) -> None:
        with self.lock:
            self.clock.reply_delayed(seconds)
        time.sleep(seconds)

    def _serial_request(self, req: Request, frame: bytes, body: bytes) -> bytes:
        if not self._begin(req):
            return b""
        reply = self.device.feed_frame(frame, body, self.arm.steps)  # checked once, by self._decoder
        self._end(req)
        if reply and self.faults.drops_replies and self.faults.reply_dropped():
            return b""
        return reply

    # ---- CAN frames
    def can_handle(self, msg: can.Message) -> list[can.Message]:
        """One host CAN frame in, reply frames out (through the same firmware and clock)."""
        if self.faults.frame_lost():
            return []
        with self.lock:
            self.clock.host_arrives()
            dev = self.device
            req = classify_can(msg, dev.bridge_id, self._all_goals)
            if not self._begin(req):
                return []
            replies = dev.can_handle(msg, self.arm.steps)
            self._end(req)
        out = [r for r in replies if not self.faults.frame_lost()]
        if out:
            delay = self.faults.delay_s()
            if delay > 0:
                self._delay_reply(delay)
        return out

    def can_poll(self, _wall_now: float | None = None) -> list[can.Message]:
        """Periodic frames (heartbeat, error onsets) due at the current simulated time."""
        with self.lock:
            if self.time_s < self._silent_until:
                return []
            self._publish()
            msgs = self.device.can_poll(self.arm.steps)
        return [m for m in msgs if not self.faults.frame_lost()]

    # ================================================================ camera, recording, readouts
    @property
    def camera(self) -> VirtualCamera:
        return self.camera_feed.camera

    def frame(self):
        """The camera's view of the board right now (uint8 BGR)."""
        return self.camera_feed.frame()

    def snapshot_jpeg(self) -> bytes | None:
        """JPEG of the board as it is now; None when a camera fault drops the frame."""
        return self.camera_feed.snapshot_jpeg()

    def wipe(self) -> None:
        """A clean whiteboard, the arm and firmware as they are (emulator only: `POST /wipe` on the camera
        port, `cal-hil wipe URL`), so many samples can be written on one emulator."""
        with self.lock:
            self.board.clear()

    @property
    def path(self) -> list[PathSample]:
        return self.recorder.path

    @property
    def frames(self) -> list:
        return self.recorder.frames

    def joint_deg(self) -> tuple[float, float, float]:
        with self.lock:
            return self.arm.angle_deg()

    def tip_mm(self) -> tuple[float, float]:
        with self.lock:
            return self.arm.tip_mm()

    def z(self) -> float:
        with self.lock:
            return self.arm.z()

    # ================================================================ threads and transports
    def start(self) -> Emulator:
        """Start the clock thread of the mode (realtime pacing, or fast mode's idle clock)."""
        self._services.clock()
        return self

    def start_camera(self, port: int = 0) -> str:
        """Serve the camera on 127.0.0.1; returns the snapshot URL (also put in the bridge table)."""
        srv = self._services.camera(port)
        self.camera_server = srv
        with self.lock:
            self._camera_url = srv.snapshot_url
            self.device.set_camera_url(self._camera_url)
        return srv.snapshot_url

    def start_serial(self, transport: str = "pty") -> str:
        """Serve the serial protocol on a pty or on TCP; returns the port (/dev/pts/N or socket://HOST:PORT)."""
        if self.device.external_host:  # the firmware's own UART pty (qemu)
            if transport != "pty":
                raise OSError(f"--firmware {self.firmware} serves its own pty only, not {transport}")
            self.serial_port = self.device.host_port
            return self.serial_port
        self.serial_port = self._services.serial(transport)
        return self.serial_port

    def start_slcan(self) -> str:
        """Serve CAN through an emulated slcan USB adapter on a pty; returns its path."""
        self.slcan_port = self._services.slcan()
        return self.slcan_port

    def attach_virtual_bus(self, channel: str = "cal-hil") -> None:
        """Serve CAN on an in-process python-can `virtual` bus channel."""
        self._services.virtual_bus(channel)

    def transport_errors(self) -> list[str]:
        """Exceptions a transport caught from the emulator (it keeps serving): one line each."""
        return self._services.errors()

    def close(self) -> None:
        """Stop every thread and transport this emulator started."""
        self._services.close()
        close = getattr(self.device, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
