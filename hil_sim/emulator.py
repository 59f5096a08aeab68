"""The emulator: physics + ink + camera + a firmware backend, on one simulated clock.

`Emulator(profile, mode="fast"|"realtime", seed=..., faults=..., firmware="python")` owns an
ArmPhysics, a Whiteboard, the servos' own model (hil_sim/servos.py), a camera feed, a recorder and
a firmware backend chosen by name from hil_sim/backend.py, and wires them together: after every
host request or firmware tick it reads the backend's servo commands (goals become servo targets,
torque switches the servos, a reboot clears a servo's latched error), and it hands the backend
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
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from firmware_proto.control_table import HardwareError, ticks_to_deg
from firmware_proto.packet import Status, encode
from firmware_proto.profile import DeviceProfile, load_profile
from firmware_proto.stream import StreamDecoder

from .arm import DT, ArmPhysics, MechParams
from .backend import DeviceBackend, ServoCommand, backend_class
from .board import Whiteboard
from .camera import CameraEffects, CameraFeed, CameraServer, VirtualCamera
from .clock import MODES, Clock
from .faults import Fault, FaultSet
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


@dataclass
class EmulatorEvents:
    """Counters a test or the checker can look at (host-invisible bookkeeping)."""

    watchdog_trips: int = 0
    estops: int = 0
    brownouts: int = 0
    overloads: int = 0
    overheats: int = 0
    setpoints: int = 0
    packets: int = 0
    torque_off_at: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


class Emulator:
    """The emulated arm, brush, board and camera behind a firmware backend."""

    def __init__(self, profile: DeviceProfile | str | None = None, *, mode: str = "fast", seed: int = 0,
                 faults: FaultSet | str | None = None, mech: MechParams | None = None,
                 camera_effects: CameraEffects | None = None, record_frames: bool = False,
                 firmware: str = "python") -> None:
        self.profile = profile if isinstance(profile, DeviceProfile) else load_profile(profile)
        self.mode = mode
        self.seed = seed
        self.faults = faults if isinstance(faults, FaultSet) else FaultSet.from_spec(faults, seed)
        self.lock = threading.RLock()
        self.arm = ArmPhysics(self.profile, mech)
        self.board = Whiteboard(self.profile)
        self.servos = Servos(self.profile, self.arm)
        self.clock = Clock(mode, lambda: self.arm.steps, self._advance_steps, self.settle, self.any_moving)
        self.events = EmulatorEvents()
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
        self._seen: list[tuple | None] = [None, None, None]  # torque, reboots, settings last obeyed, per servo
        self._seen_goal: list[int | None] = [None, None, None]
        self._seen_counters = (0, 0)
        self._seen_changes = -1
        for s in self.servos.state:
            s.rebooted()
        if self._camera_url:
            self.device.set_camera_url(self._camera_url)
        self._obey()
        self._publish()

    def _obey(self) -> None:
        """Act on what the firmware now tells the servos (after every call that can change it)."""
        dev, goals, goal_deg = self.device, self._seen_goal, self.arm.goal_deg
        for i, c in enumerate(dev.commands):  # goals (the setpoint stream): compared every time
            g = c.goal_ticks
            if g != goals[i]:
                goals[i] = g
                goal_deg[i] = ticks_to_deg(g)
        if dev.changes == self._seen_changes:
            return
        self._seen_changes = dev.changes
        seen, torque_on = self._seen, self.arm.torque_on
        for i, c in enumerate(dev.commands):
            last = seen[i]
            if (last is None or c.torque != last[0] or c.reboots != last[1] or c.moving_threshold != last[2]
                    or c.temperature_limit_c != last[3] or c.torque != torque_on[i]):
                self._obey_servo(i, c, last)
        k = dev.counters
        if (k.estops, k.watchdog_trips) != self._seen_counters:
            e0, w0 = self._seen_counters
            self.events.estops += k.estops - e0
            self.events.watchdog_trips += k.watchdog_trips - w0
            self._seen_counters = (k.estops, k.watchdog_trips)

    def _obey_servo(self, i: int, c: ServoCommand, last: tuple | None) -> None:
        s, arm = self.servos[i], self.arm
        if last is None or c.reboots != last[1]:
            s.rebooted()
        if last is None or (c.moving_threshold, c.temperature_limit_c) != last[2:4]:
            s.configure(c)
        if c.torque != arm.torque_on[i]:
            if not c.torque:
                self.events.torque_off_at[i] = self.time_s
                arm.torque_on[i] = False
            elif s.hw_error:  # an XL430 in shutdown keeps its torque off until rebooted
                self.device.shutdown(i, s.hw_error)
                self._seen_changes = self.device.changes
            else:
                arm.torque_on[i] = True
        self._seen[i] = (c.torque, c.reboots, c.moving_threshold, c.temperature_limit_c)

    def _publish(self) -> None:
        self.device.sense(self.servos.feedback(self._brownout_at is not None), self.camera_server is not None)

    def _latch(self, i: int, bit: HardwareError) -> None:
        """An XL430 shutdown: the error bit latches, torque drops, the status alert bit rises."""
        s = self.servos[i]
        s.hw_error = int(s.hw_error | bit)
        if self.arm.torque_on[i]:
            self.events.torque_off_at[i] = self.time_s
        self.arm.torque_on[i] = False
        self.device.shutdown(i, s.hw_error)
        self._obey()
        if bit & HardwareError.OVERLOAD:
            self.events.overloads += 1
        if bit & HardwareError.OVERHEATING:
            self.events.overheats += 1

    # ---- FaultTarget: what a timed fault does (hil_sim/faults.py)
    def stall(self, joint: int) -> None:
        self.arm.set_stalled(joint, True)

    def overload(self, joint: int) -> None:
        self._latch(joint, HardwareError.OVERLOAD)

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
            self._latch(i, bit)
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
        Framing is firmware_proto's StreamDecoder either way: bytes it rejects are no request.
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
                    out += self._serial_request(req, data)
            else:
                for p in self._decoder.feed(data):
                    if not isinstance(p, Status):
                        out += self._serial_request(classify(p, bid), encode(p))
        if not out:
            return b""
        if faults.latency is not None:
            self._delay_reply(faults.delay_s())
        return faults.mangle(bytes(out)) if faults.mangles_bytes else bytes(out)

    def _delay_reply(self, seconds: float) -> None:
        with self.lock:
            self.clock.reply_delayed(seconds)
        time.sleep(seconds)

    def _serial_request(self, req: Request, frame: bytes) -> bytes:
        if not self._begin(req):
            return b""
        reply = self.device.feed(frame, self.arm.steps)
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
