"""The emulator: physics + ink + camera + the protocol device, on one simulated clock.

`Emulator(profile, mode="fast"|"realtime", seed=..., faults=...)` owns an ArmPhysics, a
Whiteboard, a VirtualCamera and a firmware_proto ControlTableDevice (plus its CAN adapter) and
wires them together: goal writes become servo targets, torque/e-stop writes switch the servos,
and the measured state (present position, velocity, load, moving, temperature, voltage, hardware
errors) is published into the control tables before anything the host can read is answered
(observationally the same as writing them every 1 ms tick, at a fraction of the cost).

Time (docs/hil.md, "Time in the emulator"):
- realtime: a thread steps the physics in pace with the wall clock; host packets are answered
  at the current simulated instant (the physics is caught up first).
- fast: simulated time moves only when the host could observe it: a setpoint (a packet that
  writes goal positions) is SETPOINT_PERIOD_S of motion, a poll of `moving` (or of the bridge
  status word) while the arm moves runs the physics until it settles (at most POLL_ADVANCE_MAX_S
  per poll), any other request costs TRANSACTION_S, and when the host says nothing for
  IDLE_GRACE_S of wall time the clock runs at wall speed (so the watchdog fires as on hardware);
  before the host's first packet nobody is watching and the clock stands still. (This idle clock
  belongs to `start()`: an in-process Emulator that was not started is a pure function of its input.)
Nothing ever moves time backwards.

Host entry points (all thread-safe, one lock): `feed(bytes) -> bytes` (the serial byte stream),
`can_handle(msg) -> [msg]` and `can_poll() -> [msg]` (CAN frames). Transports (pty serial, slcan
pty, in-process python-can virtual bus) and the camera server are started by `start_*` methods.
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

from firmware_proto.control_table import StatusWord, deg_to_ticks, ticks_to_deg
from firmware_proto.device import ControlTableDevice
from firmware_proto.packet import (
    HEADER,
    BulkRead,
    BulkWrite,
    Instruction,
    Packet,
    Read,
    RegWrite,
    Status,
    SyncRead,
    SyncWrite,
    Write,
    encode,
)
from firmware_proto.profile import DeviceProfile, load_profile
from firmware_proto.stream import StreamDecoder

from .arm import DT, ArmPhysics, MechParams
from .board import Whiteboard
from .camera import CameraEffects, CameraServer, VirtualCamera
from .faults import Brownout, CameraFreeze, FaultSet, Overheat, Overload, Stall

if TYPE_CHECKING:  # python-can (and cantools) load only when a CAN host appears
    import can

MODES = ("fast", "realtime")
SETPOINT_PERIOD_S = 0.010  # one stream period of motion per setpoint (fast mode)
TRANSACTION_S = 0.001  # any other host request costs one control tick (fast mode)
POLL_ADVANCE_MAX_S = 0.050  # a `moving` poll runs the physics at most this far (fast mode; keeps replies prompt)
IDLE_GRACE_S = 0.100  # wall-clock host silence after which fast mode's clock runs at wall speed
CHUNK_STEPS = 10  # physics steps between bookkeeping passes (thermal, faults, watchdog, path)
WATCHDOG_CHECK_S = 0.010
PATH_PERIOD_S = 0.010  # tip path sample period for the recorder / checker
GOAL_ADDRESS = 116
MOVING_ADDRESS = 122
STATUS_WORD_ADDRESS = 180

_ROLE_INDEX = {"shoulder": 0, "elbow": 1, "pen": 2}  # the order of self._roles and the arm's joints
_WATCHED_FIELDS = frozenset({"watchdog_timeout", "moving_threshold", "temperature_limit"})

# XL430 hardware_error_status bits
HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_OVERLOAD = 0x20

OVERLOAD_LOAD = 0.95  # fraction of stall torque ...
OVERLOAD_AFTER_S = 1.0  # ... held this long with the joint not moving -> overload error, torque off
AMBIENT_C = 25.0
BROWNOUT_SAG_S = 0.200  # low-voltage warning before the supply collapses
BROWNOUT_SILENT_S = 0.300  # reboot time: the bridge answers nothing
NOMINAL_VOLTS = 6.0


@dataclass
class ServoState:
    """What the emulator tracks per servo beyond the physics: heat, errors, the stall timer."""

    temperature_c: float = AMBIENT_C
    heater_w: float = 0.0  # extra heat (the overheat fault)
    hw_error: int = 0
    stall_s: float = 0.0
    moving_threshold_dps: float = 10 * 0.229 * 6.0  # XL430 default moving_threshold (10 x 0.229 rpm)
    temperature_limit_c: float = 72.0


class PathSample(NamedTuple):
    t: float
    x_mm: float
    y_mm: float
    z: float
    shoulder_deg: float
    elbow_deg: float
    pen_deg: float
    goal_shoulder_deg: float
    goal_elbow_deg: float
    goal_pen_deg: float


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
    """The emulated arm, brush, board and camera behind the firmware_proto device."""

    def __init__(self, profile: DeviceProfile | str | None = None, *, mode: str = "fast", seed: int = 0,
                 faults: FaultSet | str | None = None, mech: MechParams | None = None,
                 camera_effects: CameraEffects | None = None, record_frames: bool = False) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.profile = profile if isinstance(profile, DeviceProfile) else load_profile(profile)
        self.mode = mode
        self.seed = seed
        self.faults = faults if isinstance(faults, FaultSet) else FaultSet.from_spec(faults, seed)
        self.lock = threading.RLock()
        self.arm = ArmPhysics(self.profile, mech)
        self.board = Whiteboard(self.profile)
        self._camera: VirtualCamera | None = None  # built on first use (its maps cost ~0.3 s)
        self._camera_effects = camera_effects
        self.servos = [ServoState() for _ in range(3)]
        self.events = EmulatorEvents()
        self.path: list[PathSample] = []
        self.frames: list = []  # board snapshots for the GIF (when record_frames)
        self._record_frames = record_frames
        self._next_frame_s = 0.0
        self._last_frame_samples = -1
        self._roles = ("shoulder", "elbow", "pen")
        self._tick_lo = [deg_to_ticks(j.min_deg) for j in self.profile.joints]
        self._tick_hi = [deg_to_ticks(j.max_deg) for j in self.profile.joints]
        self._window = [j.servo.deadband_deg + j.servo.backlash_deg + 0.2 for j in self.profile.joints]
        self._decoder = StreamDecoder()
        self._pending_setpoint: set[int] = set()
        self._timed = list(self.faults.timed)
        self._silent_until = -1.0
        self._brownout_at: float | None = None
        self._frozen_jpeg: bytes | None = None
        self._camera_url = ""
        self._last_host_wall = time.monotonic()
        self._host_seen = False  # fast mode's idle clock starts with the host's first packet
        self._idle_mark = 0.0  # wall time up to which host silence has been turned into simulated time
        self._idle_clock = False  # fast mode with start(): quiet host time runs at wall speed
        self._last_host_sim = 0.0
        self._next_watchdog = 0.0
        self._next_path = 0.0
        self._threads: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []
        self._servers: list[tuple[str, object]] = []  # transports that keep a handler exception in .error
        self._stop = threading.Event()
        self.camera_server: CameraServer | None = None
        self.serial_port = ""
        self.slcan_port = ""
        self._power_on()
        self._sample_path()

    # ================================================================ device wiring
    def _power_on(self) -> None:
        """(Re)create the bridge firmware: a fresh control-table device and CAN adapter."""
        dev = ControlTableDevice(self.profile, on_goal=self._on_goal, on_torque=self._on_torque,
                                 on_estop=self._on_estop, on_reboot=self._on_reboot, on_write=self._on_write,
                                 clock=lambda: self.time_s)
        dev.on_watchdog = self._on_watchdog
        self.device = dev
        self._can = None  # the CAN side of this device, made when a CAN host first appears
        self._watchdog_ms = float(self.profile.watchdog_timeout_ms)
        for i, role in enumerate(self._roles):
            sid = dev.id_of(role)
            self.arm.goal_deg[i] = ticks_to_deg(int(dev.get(sid, "goal_position")))
            if self.arm.torque_on[i]:
                self.events.torque_off_at[i] = self.time_s
            self.arm.torque_on[i] = False
            self.servos[i].hw_error = 0
            self.servos[i].stall_s = 0.0
        if self._camera_url:
            dev.set_internal(dev.bridge_id, "camera_url", self._camera_url)
        self._publish()

    def _index(self, dev_id: int) -> int | None:
        u = self.device.units.get(dev_id)
        return None if u is None else _ROLE_INDEX.get(u.role)

    def _on_goal(self, dev_id: int, ticks: int) -> None:  # every setpoint, three times
        u = self.device.units.get(dev_id)
        i = None if u is None else _ROLE_INDEX.get(u.role)
        if i is not None:
            self.arm.goal_deg[i] = ticks_to_deg(ticks)

    def _on_torque(self, dev_id: int, enabled: bool) -> None:
        i = self._index(dev_id)
        if i is None:
            return
        if enabled and self.servos[i].hw_error:
            # an XL430 in shutdown keeps its torque off until rebooted
            self.device.set_internal(dev_id, "torque_enable", 0)
            return
        if not enabled and self.arm.torque_on[i]:
            self.events.torque_off_at[i] = self.time_s
        self.arm.torque_on[i] = enabled

    def _on_estop(self, latched: bool) -> None:
        if latched:
            self.events.estops += 1

    def _on_reboot(self, dev_id: int) -> None:
        dev = self.device
        if dev_id == dev.bridge_id:  # RAM back to defaults, the watchdog timeout included
            t = int(dev.get(dev_id, "watchdog_timeout"))
            self._watchdog_ms = float(t) if t else float("inf")
            return
        i = self._index(dev_id)
        if i is not None:
            s = self.servos[i]
            s.hw_error = 0
            s.stall_s = 0.0
            # a factory reset may have rewritten the EEPROM settings the emulator acts on
            s.moving_threshold_dps = int(dev.get(dev_id, "moving_threshold")) * 0.229 * 6.0
            s.temperature_limit_c = float(dev.get(dev_id, "temperature_limit"))
            self.arm.goal_deg[i] = ticks_to_deg(int(dev.get(dev_id, "goal_position")))

    def _on_write(self, dev_id: int, name: str, value: int | str) -> None:
        if name not in _WATCHED_FIELDS:  # called for every applied field: keep the common case cheap
            return
        if name == "watchdog_timeout" and dev_id == self.device.bridge_id:
            self._watchdog_ms = float(value) if int(value) else float("inf")
            return
        i = self._index(dev_id)
        if i is None:
            return
        if name == "moving_threshold":
            self.servos[i].moving_threshold_dps = int(value) * 0.229 * 6.0
        elif name == "temperature_limit":
            self.servos[i].temperature_limit_c = float(value)

    def _on_watchdog(self) -> None:
        self.events.watchdog_trips += 1

    # ================================================================ measured state -> tables
    def moving(self, i: int, state: tuple | None = None) -> bool:
        """Servo i is moving: turning faster than its moving threshold, or torque on and not yet within
        its in-position window (deadband + backlash + 0.2 deg) of the goal."""
        st = state or self.arm.state()
        if abs(st[3 + i]) > self.servos[i].moving_threshold_dps:
            return True
        return self.arm.torque_on[i] and abs(self.arm.goal_deg[i] - st[i]) > self._window[i]

    def any_moving(self) -> bool:
        st = self.arm.state()
        return self.moving(0, st) or self.moving(1, st) or self.moving(2, st)

    def _publish(self) -> None:
        dev = self.device
        st = self.arm.state()
        ang, vel, load = st[0:3], st[3:6], self.arm.load
        sag = NOMINAL_VOLTS - 0.15 * sum(abs(x) for x in load)
        volts = 4.2 if self._brownout_at is not None else sag
        for i, role in enumerate(self._roles):
            sid = dev.id_of(role)
            s = self.servos[i]
            mv = self.moving(i, st)
            in_pos = abs(self.arm.goal_deg[i] - ang[i]) <= self._window[i]
            put = dev.set_internal
            # the pot reads the end stop, not the solver's one-step overshoot past it (hil_sim/arm.py)
            put(sid, "present_position", min(max(deg_to_ticks(ang[i]), self._tick_lo[i]), self._tick_hi[i]))
            put(sid, "present_velocity", int(round(vel[i] / 6.0 / 0.229)))
            put(sid, "present_load", max(-1000, min(1000, int(round(load[i] * 1000)))))
            put(sid, "present_pwm", max(-885, min(885, int(round(load[i] * 885)))))
            put(sid, "moving", 1 if mv else 0)
            put(sid, "moving_status", (0x01 if in_pos else 0) | (0x02 if mv else 0))
            put(sid, "present_temperature", int(round(s.temperature_c)))
            put(sid, "present_input_voltage", int(round(volts * 10)))
            put(sid, "hardware_error_status", s.hw_error)
        if self.camera_server is not None:
            b = dev.bridge_id
            dev.set_internal(b, "status_word", int(dev.get(b, "status_word")) | int(StatusWord.CAMERA_OK))

    # ================================================================ simulated time
    @property
    def time_s(self) -> float:
        return self.arm.steps * DT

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
            if self._timed:
                k = max(1, min(k, int(math.ceil((self._timed[0].at_s - self.time_s) / DT - 1e-9))))
            arm.step(k, sample, lift)
            n -= k
            self._after_chunk(k * DT)

    def _after_chunk(self, dt: float) -> None:
        arm = self.arm
        t = arm.steps * DT  # self.time_s
        timed = self._timed
        while timed and timed[0].at_s <= t + 1e-9:
            self._fire(timed.pop(0))
        vel = None
        load, torque_on = arm.load, arm.torque_on
        for i, s in enumerate(self.servos):
            ld = load[i]
            # heat: copper losses ~ load^2 (2 W at stall), 30 K/W to ambient, 2 J/K
            s.temperature_c += dt * (2.0 * ld * ld + s.heater_w - (s.temperature_c - AMBIENT_C) / 30.0) / 2.0
            if torque_on[i] and not s.hw_error:
                if s.temperature_c > s.temperature_limit_c:
                    self._hw_fault(i, HW_OVERHEATING)
                    self.events.overheats += 1
                elif abs(ld) >= OVERLOAD_LOAD:
                    vel = vel or arm.velocity_dps()
                    s.stall_s = s.stall_s + dt if abs(vel[i]) < 5.0 else 0.0
                    if s.stall_s >= OVERLOAD_AFTER_S:
                        self._hw_fault(i, HW_OVERLOAD)
                        self.events.overloads += 1
                else:
                    s.stall_s = 0.0
        if self._brownout_at is not None and t >= self._brownout_at + BROWNOUT_SAG_S:
            self._brownout_at = None
            self._silent_until = t + BROWNOUT_SILENT_S
            self.events.brownouts += 1
            self._power_on()
        if t >= self._next_watchdog:
            self._next_watchdog = t + WATCHDOG_CHECK_S
            # the device's own watchdog decides; only ask it once the host has been quiet long enough
            if (t - self._last_host_sim) * 1000.0 > self._watchdog_ms:
                self.device.tick(t)
        if t >= self._next_path:
            self._next_path = t + PATH_PERIOD_S
            self._sample_path()
            if self._record_frames and t >= self._next_frame_s:
                self._next_frame_s = t + 0.05
                if self.board.inked_samples != self._last_frame_samples:
                    self._last_frame_samples = self.board.inked_samples
                    self._grab_record_frame()

    def _sample_path(self) -> None:
        if len(self.path) >= 2_000_000:  # ~2.8 h of simulated time; beyond that keep the start
            return
        a1, a2, ap, _, _, _, x, y, z = self.arm.state()
        g = self.arm.goal_deg
        self.path.append(PathSample(self.time_s, x, y, z, a1, a2, ap, g[0], g[1], g[2]))

    def _grab_record_frame(self) -> None:
        import cv2

        if len(self.frames) >= 600:
            return
        c0, r0, n = self.board.box_px()
        pad = n // 8
        self.board.flush()
        roi = self.board.ink[max(r0 - pad, 0):r0 + n + pad, max(c0 - pad, 0):c0 + n + pad]
        self.frames.append((self.time_s, cv2.resize(roi, (240, 240), interpolation=cv2.INTER_AREA)))

    # ---- faults that act on the physics / power -----------------------------------------------
    def _hw_fault(self, i: int, bit: int) -> None:
        """An XL430 shutdown: the error bit latches, torque drops, the status alert bit rises."""
        s = self.servos[i]
        s.hw_error |= bit
        sid = self.device.id_of(self._roles[i])
        if self.arm.torque_on[i]:
            self.events.torque_off_at[i] = self.time_s
        self.arm.torque_on[i] = False
        self.device.set_internal(sid, "torque_enable", 0)
        self.device.set_internal(sid, "hardware_error_status", s.hw_error)

    def _fire(self, f) -> None:
        if isinstance(f, Stall):
            self.arm.set_stalled(f.joint, True)
        elif isinstance(f, Overload):
            self._hw_fault(f.joint, HW_OVERLOAD)
            self.events.overloads += 1
        elif isinstance(f, Overheat):
            self.servos[f.joint].heater_w = 160.0  # ~80 K/s: past the 72 degC limit about 0.6 s later
        elif isinstance(f, Brownout):
            self._brownout_at = self.time_s
            for s in self.servos:
                s.hw_error |= HW_INPUT_VOLTAGE
        elif isinstance(f, CameraFreeze):
            pass  # the camera checks the time itself

    # ================================================================ host: serial bytes
    def feed(self, data: bytes) -> bytes:
        """Host -> device serial bytes (any chunking); returns the device's reply bytes.

        Transport faults apply here (so every transport and the in-process API see them alike):
        byte corruption and drops both ways, lost replies, reply latency (a wall-clock sleep).
        A chunk that is exactly one frame (the usual request/response case) goes to the device
        as it is; anything else is split into packets first, so the clock can act between them.
        """
        faults = self.faults
        if faults.mangles_bytes:
            data = faults.mangle(data)
        out = bytearray()
        with self.lock:
            self._host_arrives()
            kind = _peek_frame(data, self.device.bridge_id) if not self._decoder.buffered else None
            if kind is not None:
                out += self._host_packet(kind, data)
            else:
                for p in self._decoder.feed(data):
                    if not isinstance(p, Status):
                        out += self._host_packet(_classify(p, self.device.bridge_id), encode(p))
        if not out:
            return b""
        if faults.latency is not None:
            time.sleep(faults.delay_s())
        return faults.mangle(bytes(out)) if faults.mangles_bytes else bytes(out)

    def _host_packet(self, kind: tuple[frozenset[int], bool, bool], frame: bytes) -> bytes:
        """One host packet: the clock rule of the mode, then the device answers at that instant."""
        goal_ids, reads_moving, is_read = kind
        self.events.packets += 1
        if self.mode == "realtime":
            self._catch_up()
        else:
            if self._pending_setpoint and (not goal_ids or goal_ids & self._pending_setpoint):
                self._close_setpoint()
            if not goal_ids:
                if reads_moving and self.any_moving():
                    self.settle(POLL_ADVANCE_MAX_S)
                else:
                    self._advance_steps(int(round(TRANSACTION_S / DT)))
        if self.time_s < self._silent_until:
            return b""  # rebooting after a brownout: nobody answers
        if is_read:
            self._publish()
        self._last_host_sim = self.time_s
        reply = self.device.feed(frame, now_s=self.time_s)
        if goal_ids:
            self.events.setpoints += 1
            if self.mode == "fast":
                self._pending_setpoint |= goal_ids
                if len(self._pending_setpoint) >= 3:
                    self._close_setpoint()
        if reply and self.faults.drops_replies and self.faults.reply_dropped():
            return b""
        return reply

    def _close_setpoint(self) -> None:
        self._pending_setpoint.clear()
        self._advance_steps(int(round(SETPOINT_PERIOD_S / DT)))

    # ================================================================ host: CAN frames
    @property
    def can(self):
        """The firmware_proto CanDeviceAdapter serving this device (imports cantools on first use)."""
        if self._can is None:
            from firmware_proto.can_device import CanDeviceAdapter

            self._can = CanDeviceAdapter(self.device)
        return self._can

    def can_handle(self, msg: can.Message) -> list[can.Message]:
        """One host CAN frame in, reply frames out (through the same device and clock)."""
        if self.faults.frame_lost():
            return []
        with self.lock:
            self._host_arrives()
            self.events.packets += 1
            if self.mode == "realtime":
                self._catch_up()
            setpoint_codes, read_code = _can_codes()
            code = msg.arbitration_id >> 4  # cal_robot.dbc: function code << 4 | node
            setpoint = code in setpoint_codes
            if self.mode == "fast" and not setpoint:
                if code == read_code and _can_reads_moving(msg, self.device.bridge_id) and self.any_moving():
                    self.settle(POLL_ADVANCE_MAX_S)
                else:
                    self._advance_steps(int(round(TRANSACTION_S / DT)))
            if self.time_s < self._silent_until:
                return []
            self._publish()
            self._last_host_sim = self.time_s
            replies = self.can.handle(msg)
            if setpoint:
                self.events.setpoints += 1
                if self.mode == "fast":
                    self._advance_steps(int(round(SETPOINT_PERIOD_S / DT)))
        out = [r for r in replies if not self.faults.frame_lost()]
        if out:
            delay = self.faults.delay_s()
            if delay > 0:
                time.sleep(delay)
        return out

    def can_poll(self, _wall_now: float | None = None) -> list[can.Message]:
        """Periodic frames (heartbeat, error onsets) due at the current simulated time."""
        with self.lock:
            if self.time_s < self._silent_until:
                return []
            self._publish()
            msgs = self.can.poll(self.time_s)
        return [m for m in msgs if not self.faults.frame_lost()]

    # ================================================================ camera
    @property
    def camera(self) -> VirtualCamera:
        if self._camera is None:
            self._camera = VirtualCamera(self.profile, self.board, self.seed, self._camera_effects)
        return self._camera

    def frame(self):
        """The camera's view of the board right now (uint8 BGR)."""
        with self.lock:
            ink = self.board.snapshot()
        return self.camera.render(ink)

    def snapshot_jpeg(self) -> bytes | None:
        """JPEG of the board as it is now; None when a camera fault drops the frame."""
        with self.lock:
            dropped = self.faults.camera_frame_dropped()
            freeze = self.faults.camera_freeze
            frozen = freeze is not None and self.time_s >= freeze.at_s
            if frozen and self._frozen_jpeg is not None:
                return self._frozen_jpeg
            ink = self.board.snapshot()
        if dropped:
            return None
        jpg = self.camera.jpeg(self.camera.render(ink))
        if frozen:
            self._frozen_jpeg = jpg
        return jpg

    # ================================================================ direct readouts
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
    def _catch_up(self) -> None:
        """Realtime: run the physics up to the wall clock (bounded, so an overloaded CPU slips)."""
        target = int((time.monotonic() - self._rt_wall0) / DT) + self._rt_step0
        behind = target - self.arm.steps
        if behind > 200:  # more than 0.2 s behind: slip rather than spiral
            self._rt_step0 -= behind - 200
            behind = 200
        if behind > 0:
            self._advance_steps(behind)

    def _realtime_loop(self) -> None:
        while not self._stop.wait(0.002):
            with self.lock:
                self._catch_up()

    def _idle_catch_up(self, now: float) -> None:
        """Fast mode: run the physics for the wall time the host has been quiet beyond IDLE_GRACE_S
        (accounted exactly, whether the idle thread or the host's next packet gets here first)."""
        if not self._idle_clock or not self._host_seen:
            return
        start = max(self._last_host_wall + IDLE_GRACE_S, self._idle_mark)
        n = int((now - start) / DT)
        if n > 0:
            self._idle_mark = start + n * DT
            self._advance_steps(n)

    def _host_arrives(self) -> None:
        now = time.monotonic()
        self._idle_catch_up(now)
        self._last_host_wall = now
        self._host_seen = True

    def _idle_loop(self) -> None:
        while not self._stop.wait(0.010):
            with self.lock:
                self._idle_catch_up(time.monotonic())

    def start(self) -> Emulator:
        """Start the clock thread of the mode (realtime pacing, or fast mode's idle clock)."""
        with self.lock:
            self._rt_wall0 = time.monotonic()
            self._rt_step0 = self.arm.steps
        self._idle_clock = self.mode == "fast"
        target = self._realtime_loop if self.mode == "realtime" else self._idle_loop
        self._spawn(target, "hil-clock")
        return self

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def start_camera(self, port: int = 0) -> str:
        """Serve the camera on 127.0.0.1; returns the snapshot URL (also put in the bridge table)."""
        srv = CameraServer(self.snapshot_jpeg, self.profile.camera.fps, port=port).start()
        self.camera_server = srv
        self._closers.append(srv.close)
        with self.lock:
            self._camera_url = srv.snapshot_url
            self.device.set_internal(self.device.bridge_id, "camera_url", self._camera_url)
        return srv.snapshot_url

    def start_serial(self) -> str:
        """Serve the serial protocol on a pty; returns its path (/dev/pts/N)."""
        from firmware_proto.pty_serve import PtyServer

        srv = PtyServer(self.feed, name="hil-serial").start()
        self._closers.append(srv.stop)
        self._servers.append(("serial", srv))
        self.serial_port = srv.port
        return srv.port

    def start_slcan(self) -> str:
        """Serve CAN through an emulated slcan USB adapter on a pty; returns its path."""
        from .slcan_adapter import SlcanPtyServer

        srv = SlcanPtyServer(self.can_handle, self.can_poll, tick_period_s=0.01).start()
        self._closers.append(srv.stop)
        self._servers.append(("can-slcan", srv))
        self.slcan_port = srv.path
        return srv.path

    def attach_virtual_bus(self, channel: str = "cal-hil") -> None:
        """Serve CAN on an in-process python-can `virtual` bus channel."""
        import can

        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

        def loop() -> None:
            next_poll = 0.0
            while not self._stop.is_set():
                msg = bus.recv(timeout=0.005)
                out = self.can_handle(msg) if msg is not None else []
                now = time.monotonic()
                if now >= next_poll:
                    next_poll = now + 0.01
                    out += self.can_poll()
                for m in out:
                    with contextlib.suppress(can.CanError):
                        bus.send(m)

        self._spawn(loop, "hil-vcan")
        self._closers.append(bus.shutdown)

    def transport_errors(self) -> list[str]:
        """Exceptions a transport caught from the emulator (it keeps serving): one line each."""
        out = []
        for name, srv in self._servers:
            err = getattr(srv, "error", None)
            if err is not None:
                out.append(f"{name}: {type(err).__name__}: {err}")
        return out

    def close(self) -> None:
        """Stop every thread and transport this emulator started."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        while self._closers:
            with contextlib.suppress(Exception):
                self._closers.pop()()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---- packet classification -----------------------------------------------------------------------
_NONE: frozenset[int] = frozenset()
_READS = (Read, SyncRead, BulkRead)


def _covers(addr: int, size: int, target: int) -> bool:
    return addr <= target < addr + size


def _moving_addr(dev_id: int, bridge_id: int) -> int:
    return STATUS_WORD_ADDRESS if dev_id == bridge_id else MOVING_ADDRESS


def _classify(p: Packet, bridge_id: int) -> tuple[frozenset[int], bool, bool]:
    """(servo ids whose goal it writes, reads a moving flag / the status word, is a read)."""
    if isinstance(p, SyncWrite):
        return (frozenset(p.data) if _covers(p.address, p.length, GOAL_ADDRESS) else _NONE), False, False
    if isinstance(p, Write) and not isinstance(p, RegWrite):
        return (frozenset((p.id,)) if _covers(p.address, len(p.data), GOAL_ADDRESS) else _NONE), False, False
    if isinstance(p, BulkWrite):
        return frozenset(i for i, a, d in p.items if _covers(a, len(d), GOAL_ADDRESS)), False, False
    if isinstance(p, SyncRead):
        return _NONE, _covers(p.address, p.length, MOVING_ADDRESS), True
    if isinstance(p, BulkRead):
        return _NONE, any(_covers(a, n, _moving_addr(i, bridge_id)) for i, a, n in p.items), True
    if isinstance(p, Read):
        return _NONE, _covers(p.address, p.length, _moving_addr(p.id, bridge_id)), True
    return _NONE, False, False


def _peek_frame(data: bytes, bridge_id: int) -> tuple[frozenset[int], bool, bool] | None:
    """Classify a chunk that is exactly one unstuffed instruction frame from its bytes; else None.

    Only the clock rule looks at this; the device still decodes and checks the frame itself.
    """
    n = len(data)
    if n < 10 or data[:4] != HEADER or 7 + (data[5] | data[6] << 8) != n or b"\xff\xff\xfd" in data[7:-2]:
        return None
    ins = data[7]
    if ins == _I_WRITE:
        addr, size = data[8] | data[9] << 8, n - 12
        return (frozenset((data[4],)) if size > 0 and addr <= GOAL_ADDRESS < addr + size else _NONE), False, False
    if n < 14:
        return (None if ins in _DECODE_INSTRUCTIONS else (_NONE, False, False))
    addr, size = data[8] | data[9] << 8, data[10] | data[11] << 8
    if ins == _I_SYNC_WRITE:
        if not addr <= GOAL_ADDRESS < addr + size:
            return _NONE, False, False
        return frozenset(data[12:-2:size + 1]), False, False
    if ins == _I_READ:
        return _NONE, addr <= _moving_addr(data[4], bridge_id) < addr + size, True
    if ins in (_I_SYNC_READ, _I_FAST_SYNC_READ):
        return _NONE, addr <= MOVING_ADDRESS < addr + size, True
    if ins in _DECODE_INSTRUCTIONS:
        return None  # rare: take the decoding path
    return _NONE, False, False


_I_READ, _I_WRITE, _I_REG_WRITE = int(Instruction.READ), int(Instruction.WRITE), int(Instruction.REG_WRITE)
_I_SYNC_READ, _I_SYNC_WRITE = int(Instruction.SYNC_READ), int(Instruction.SYNC_WRITE)
_I_FAST_SYNC_READ, _I_BULK_READ, _I_BULK_WRITE = (int(Instruction.FAST_SYNC_READ), int(Instruction.BULK_READ),
                                                  int(Instruction.BULK_WRITE))
_DECODE_INSTRUCTIONS = frozenset((_I_BULK_READ, _I_BULK_WRITE, _I_REG_WRITE, _I_READ, _I_SYNC_READ, _I_FAST_SYNC_READ,
                                  _I_SYNC_WRITE))
@functools.cache
def _can_codes() -> tuple[frozenset[int], int]:
    from firmware_proto import can_codec as cc

    return (frozenset(cc.function_code(cc.arbitration_id(n)) for n in ("SETPOINT", "PEN")),
            cc.function_code(cc.arbitration_id("REG_READ_REQ")))


def _can_reads_moving(msg: can.Message, bridge_id: int) -> bool:
    from firmware_proto import can_codec as cc

    try:
        s = cc.decode(msg).signals
    except cc.CanCodecError:
        return False
    if s["ServoId"] == bridge_id:
        return _covers(s["Address"], s["Size"], STATUS_WORD_ADDRESS)
    return _covers(s["Address"], s["Size"], MOVING_ADDRESS)
