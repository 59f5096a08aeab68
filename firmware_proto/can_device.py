"""Device side of CAN: map cal_robot.dbc frames onto the same ControlTableDevice the serial port serves.

Host requests become DYNAMIXEL 2.0 instruction packets fed to `ControlTableDevice.feed`, so the
range checks, access rules, e-stop latch, watchdog bookkeeping and emulator hooks are the serial
side's, byte for byte: one state machine, reached through two wires. The arm's own reports
(STATUS, DEVICE_HEARTBEAT, ERROR on status changes) read the tables with `device.get`, which is
not host activity and so never feeds the watchdog.

What the CAN wire adds (docs/protocol_can.md):
- SETPOINT is all-or-nothing: the goals are checked against the servos' live position limits
  first; if one is out, none is applied, the offending write is still fed to the device (its
  reject counter and LIMIT_REJECT bit move as on serial) and ERROR carries its status byte.
- Setpoints are refused (ERROR ESTOP_ACTIVE) while the e-stop is latched.
- SETPOINT / PEN / ESTOP are answered by STATUS; `poll(now)` yields DEVICE_HEARTBEAT every
  100 ms and an ERROR at the onset of a watchdog trip or a servo hardware error.
- A register access to an id nobody answers stays unanswered (the host times out, as on serial).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import can

from firmware_proto import can_codec as cc
from firmware_proto.control_table import BRIDGE_TABLE, SERVO_TABLE, StatusWord
from firmware_proto.device import ControlTableDevice
from firmware_proto.packet import Packet, Ping, Read, Reboot, Status, StatusError, Write, encode
from firmware_proto.stream import StreamDecoder

GOAL_ADDRESS = SERVO_TABLE["goal_position"].address  # 116, 4 bytes signed
ESTOP_ADDRESS = BRIDGE_TABLE["estop"].address  # 176, 1 byte
_JOINT_SIGNALS = ("Shoulder", "Elbow", "Pen")
_ROLES = ("shoulder", "elbow", "pen")
_HOST_CODES = frozenset(cc.function_code(cc.arbitration_id(n)) for n in cc.HOST_MESSAGES)


class CanDeviceAdapter:
    """Serve one arm (bridge + three servos) on CAN node `node`.

    `handle(msg)` takes one received can.Message and returns the reply frames; `poll(now_s)`
    returns the periodic frames due at `now_s` (any monotonic clock, seconds). The adapter never
    runs the device's watchdog clock (`device.tick`): whoever owns the device's time does, and
    passes that time as `clock` so host requests are stamped with it (`device.feed(..., now_s)`).
    """

    def __init__(self, device: ControlTableDevice, node: int = cc.DEFAULT_NODE,
                 heartbeat_period_s: float = cc.DEVICE_HEARTBEAT_PERIOD_S,
                 clock: Callable[[], float] | None = None) -> None:
        if not 1 <= node <= cc.MAX_NODE:
            raise ValueError(f"CAN node id {node} out of range 1..{cc.MAX_NODE}")
        self.device = device
        self.node = node
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock  # the emulator's (simulated) time for feed(); None = the device's own clock
        self._decoder = StreamDecoder()
        self._last_seq: int | None = None
        self.seq_gaps = 0
        self._hb_counter = 0
        self._next_hb: float | None = None
        self._last_word = 0
        self._last_hw: dict[int, int] = {}
        self.frames_handled = 0
        self.frames_ignored = 0

    @property
    def bridge_id(self) -> int:
        return self.device.bridge_id

    @property
    def servo_ids(self) -> tuple[int, ...]:
        # Looked up each time: a host may renumber a servo through its table.
        return tuple(self.device.id_of(r) for r in _ROLES)

    # ---- host requests: packets through the device's own input -----------------------------
    def _transact(self, pkt: Packet) -> Status | None:
        now = None if self.clock is None else self.clock()
        replies = [p for p in self._decoder.feed(self.device.feed(encode(pkt), now_s=now)) if isinstance(p, Status)]
        return replies[0] if replies else None

    def _write(self, dev_id: int, addr: int, data: bytes) -> int | None:
        st = self._transact(Write(dev_id, addr, data))
        return None if st is None else st.error

    def _get(self, dev_id: int, name: str) -> int:
        return int(self.device.get(dev_id, name))

    # ---- frames in ------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> list[can.Message]:
        """Replies to one frame from the bus (empty for frames not addressed to this node)."""
        frame = self._addressed(msg)
        if not isinstance(frame, cc.CanFrame):
            return frame  # not for us ([]), or the error frame a malformed request of ours earns
        self.frames_handled += 1
        s = frame.signals
        if frame.name == "SETPOINT":
            return self._setpoint((s["ShoulderGoal"], s["ElbowGoal"], s["PenGoal"]), s["Seq"])
        if frame.name == "PEN":
            return self._setpoint((None, None, s["PenGoal"]), s["Seq"])
        if frame.name == "ESTOP":
            self._write(self.bridge_id, ESTOP_ADDRESS, bytes((1 if s["Engage"] else 0,)))
            return [self.status_frame(self._last_seq or 0)]
        if frame.name == "REG_READ_REQ":
            return self._reg_read(s["ServoId"], s["Address"], s["Size"])
        if frame.name == "REG_WRITE_REQ":
            return self._reg_write(s["ServoId"], s["Address"], s["Size"], s["Value"])
        if frame.name == "REBOOT_REQ":
            st = self._transact(Reboot(s["ServoId"]))
            return [] if st is None else [self._enc("REBOOT_RESP", {"ServoId": s["ServoId"], "Error": st.error})]
        # HOST_HEARTBEAT: host activity for the device's watchdog; a ping to the bridge changes no state.
        self._transact(Ping(self.bridge_id))
        return []

    def _addressed(self, msg: can.Message) -> cc.CanFrame | list[can.Message]:
        """The decoded host request for this node, else the replies a frame that is not one earns."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            self.frames_ignored += 1
            return []
        node = cc.node_of(msg.arbitration_id)
        try:
            frame = cc.decode(msg)
        except cc.CanCodecError:
            if node == self.node and cc.function_code(msg.arbitration_id) in _HOST_CODES:
                # One of our request ids with the wrong length: say so rather than stay silent.
                self.frames_handled += 1
                return [self._error(cc.ErrorKind.BAD_FRAME, 0, StatusError.DATA_LENGTH, 0)]
            self.frames_ignored += 1
            return []
        for_us = node == self.node or (node == cc.BROADCAST_NODE and frame.name == "ESTOP")
        if frame.name not in cc.HOST_MESSAGES or not for_us:
            self.frames_ignored += 1
            return []
        return frame

    def serve(self, msgs: Iterable[can.Message]) -> list[can.Message]:
        """Replies to several frames, in order."""
        out: list[can.Message] = []
        for m in msgs:
            out += self.handle(m)
        return out

    def _enc(self, name: str, signals: dict[str, int]) -> can.Message:
        return cc.encode(name, signals, node=self.node)

    def _error(self, kind: cc.ErrorKind, servo_id: int, bits: int, seq: int) -> can.Message:
        return self._enc("ERROR", {"Kind": int(kind), "ServoId": servo_id, "ErrorBits": int(bits) & 0xFF, "Seq": seq})

    def _reg_read(self, dev_id: int, addr: int, size: int) -> list[can.Message]:
        head = {"ServoId": dev_id, "Address": addr, "Size": size}
        if not 1 <= size <= cc.REG_MAX_SIZE:
            return [self._enc("REG_READ_RESP", {**head, "Error": int(StatusError.DATA_LENGTH), "Value": 0})]
        st = self._transact(Read(dev_id, addr, size))
        if st is None:
            return []
        value = cc.value_le(st.data) if len(st.data) == size else 0
        return [self._enc("REG_READ_RESP", {**head, "Error": st.error, "Value": value})]

    def _reg_write(self, dev_id: int, addr: int, size: int, value: int) -> list[can.Message]:
        head = {"ServoId": dev_id, "Address": addr, "Size": size}
        if not 1 <= size <= cc.REG_MAX_SIZE or value >> (8 * size):
            return [self._enc("REG_WRITE_RESP", {**head, "Error": int(StatusError.DATA_LENGTH)})]
        err = self._write(dev_id, addr, cc.bytes_le(value, size))
        return [] if err is None else [self._enc("REG_WRITE_RESP", {**head, "Error": err})]

    def _setpoint(self, goals: tuple[int | None, ...], seq: int) -> list[can.Message]:
        if self._last_seq is not None and seq != (self._last_seq + 1) % cc.SEQ_MODULO:
            self.seq_gaps = (self.seq_gaps + 1) % cc.SEQ_MODULO
        self._last_seq = seq
        if self.device.estop_latched:
            self._transact(Ping(self.bridge_id))  # still host activity
            return [self._error(cc.ErrorKind.ESTOP_ACTIVE, self.bridge_id, StatusError.RESULT_FAIL, seq),
                    self.status_frame(seq)]
        targets = [(sid, g) for sid, g in zip(self.servo_ids, goals, strict=True) if g is not None]
        for sid, goal in targets:
            if not self._get(sid, "min_position_limit") <= goal <= self._get(sid, "max_position_limit"):
                err = self._write(sid, GOAL_ADDRESS, _goal_bytes(goal))  # the device's verdict and counters
                return [self._error(cc.ErrorKind.SETPOINT_REFUSED, sid, err or StatusError.DATA_LIMIT, seq)]
        for sid, goal in targets:
            err = self._write(sid, GOAL_ADDRESS, _goal_bytes(goal))
            if err is None or err & 0x7F:
                return [self._error(cc.ErrorKind.SETPOINT_REFUSED, sid, err or StatusError.RESULT_FAIL, seq)]
        return [self.status_frame(seq)]

    # ---- frames out -----------------------------------------------------------------------
    def status_frame(self, seq: int) -> can.Message:
        """STATUS from the tables as they are now."""
        sig: dict[str, int] = {"SeqEcho": seq % cc.SEQ_MODULO}
        for sid, name in zip(self.servo_ids, _JOINT_SIGNALS, strict=True):
            sig[f"{name}Pos"] = max(-32768, min(32767, self._get(sid, "present_position")))
            sig[f"{name}Moving"] = 1 if self._get(sid, "moving") else 0
        word = self._get(self.bridge_id, "status_word")
        sig["TorqueOn"] = 1 if word & StatusWord.TORQUE_ON else 0
        sig["EstopActive"] = 1 if word & StatusWord.ESTOP else 0
        return self._enc("STATUS", sig)

    def heartbeat_frame(self) -> can.Message:
        word = self._get(self.bridge_id, "status_word")
        if word & StatusWord.ESTOP:
            state = cc.ArmState.ESTOP
        elif word & StatusWord.WATCHDOG:
            state = cc.ArmState.WATCHDOG
        elif word & StatusWord.TORQUE_ON:
            state = cc.ArmState.ARMED
        elif word & StatusWord.READY:
            state = cc.ArmState.IDLE
        else:
            state = cc.ArmState.BOOT
        msg = self._enc("DEVICE_HEARTBEAT", {
            "Counter": self._hb_counter, "State": int(state), "StatusWord": word, "SeqGaps": self.seq_gaps,
            "WatchdogTimeout": min(self._get(self.bridge_id, "watchdog_timeout"), 60000)})
        self._hb_counter = (self._hb_counter + 1) % 256
        return msg

    def poll(self, now_s: float) -> list[can.Message]:
        """Frames due at `now_s`: ERROR at a watchdog / hardware-error onset, the heartbeat each period."""
        out: list[can.Message] = []
        word = self._get(self.bridge_id, "status_word")
        if word & StatusWord.WATCHDOG and not self._last_word & StatusWord.WATCHDOG:
            out.append(self._error(cc.ErrorKind.WATCHDOG, self.bridge_id, 0, self._last_seq or 0))
        self._last_word = word
        for sid in self.servo_ids:
            hw = self._get(sid, "hardware_error_status")
            if hw and hw != self._last_hw.get(sid, 0):
                out.append(self._error(cc.ErrorKind.HARDWARE, sid, hw, self._last_seq or 0))
            self._last_hw[sid] = hw
        if self._next_hb is None or now_s >= self._next_hb:
            out.append(self.heartbeat_frame())
            # Keep the cadence without drift, but never burst to catch up after a long gap.
            late = self._next_hb is None or now_s - self._next_hb > self.heartbeat_period_s
            self._next_hb = (now_s if late else self._next_hb) + self.heartbeat_period_s
        return out


def _goal_bytes(goal: int) -> bytes:
    return int(goal).to_bytes(4, "little", signed=True)
