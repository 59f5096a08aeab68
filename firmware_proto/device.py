"""ControlTableDevice: the pure protocol state machine of the bridge and its three servos.

`feed(host_bytes) -> reply_bytes` accepts any chunking (a StreamDecoder inside), answers every
Protocol 2.0 instruction for ids 1..3 (XL430 tables) and the bridge id (200), and calls the hooks
the emulator registers when a goal, torque, e-stop, reboot or any write is applied. It does no I/O
and keeps no clock of its own beyond the `now_s` it is given (default: time.monotonic), which the
watchdog uses. Status return delay is ignored: replies are immediate. What a write does (checks,
side effects) is `WritePath` in firmware_proto/device_writes.py, what it answers (status packets,
read data, ping, fast sync read) `ReplyPath` in firmware_proto/device_replies.py.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from firmware_proto.control_table import (
    SERVO_TABLE,
    bridge_table,
    servo_table,
)
from firmware_proto.device_replies import ReplyPath
from firmware_proto.device_writes import Unit, WritePath, WriteRejected
from firmware_proto.packet import (
    BROADCAST_ID,
    Action,
    BulkRead,
    BulkWrite,
    FactoryReset,
    FastSyncRead,
    Instruction,
    Packet,
    PacketError,
    Ping,
    Read,
    Reboot,
    RegWrite,
    Status,
    StatusError,
    SyncRead,
    SyncWrite,
    UnknownInstruction,
    Write,
    parse_body,
)
from firmware_proto.profile import DeviceProfile
from firmware_proto.stream import StreamDecoder

_SYNC_WRITE = int(Instruction.SYNC_WRITE)
_GOAL = SERVO_TABLE["goal_position"]  # a reboot sets it to the present position, inside the limits

GoalHook = Callable[[int, int], None]  # (id, goal ticks)
TorqueHook = Callable[[int, bool], None]  # (id, enabled)
EstopHook = Callable[[bool], None]  # latched?
RebootHook = Callable[[int], None]  # id
WriteHook = Callable[[int, str, "int | str"], None]  # (id, field name, new value) for every applied field


class ControlTableDevice(ReplyPath, WritePath):
    def __init__(
        self,
        profile: DeviceProfile,
        *,
        on_goal: GoalHook | None = None,
        on_torque: TorqueHook | None = None,
        on_estop: EstopHook | None = None,
        on_reboot: RebootHook | None = None,
        on_write: WriteHook | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.profile = profile
        self.on_goal = on_goal
        self.on_torque = on_torque
        self.on_estop = on_estop
        self.on_reboot = on_reboot
        self.on_write = on_write
        self.on_watchdog: Callable[[], None] | None = None
        self._clock = clock
        self._decoder = StreamDecoder()
        self.units: dict[int, Unit] = {}
        for joint, role in ((profile.shoulder, "shoulder"), (profile.elbow, "elbow"), (profile.pen_joint, "pen")):
            t = servo_table(profile, joint)
            self.units[joint.id] = Unit(role, t, t.defaults())
        bt = bridge_table(profile)
        self.bridge_id = profile.bridge_id
        self.units[self.bridge_id] = Unit("bridge", bt, bt.defaults())
        self._last_rx = self._now = clock()
        self._rekey: list[tuple[int, int]] = []
        self.packets_handled = 0

    # ------------------------------------------------------------------ emulator side

    @property
    def decoder(self) -> StreamDecoder:
        return self._decoder

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(sorted(self.units))

    def unit(self, dev_id: int) -> Unit:
        try:
            return self.units[dev_id]
        except KeyError:
            raise KeyError(f"no device id {dev_id}; ids are {self.ids}") from None

    def id_of(self, role: str) -> int:
        for i, u in self.units.items():
            if u.role == role:
                return i
        raise KeyError(f"no unit with role {role}")

    def get(self, dev_id: int, name: str) -> int | str:
        if dev_id == self.bridge_id and name == "status_word":
            return self._status_word()
        return self.unit(dev_id).get(name)

    def set_internal(self, dev_id: int, name: str, value: int | str) -> None:
        """Write a measured/internal value (present_*, moving, camera_url, status bits...) bypassing access rules."""
        u = self.unit(dev_id)
        f = u.table[name]
        try:
            u.put(f, value)
        except (OverflowError, ValueError) as e:
            raise ValueError(f"set_internal: {name}={value!r} does not fit its {f.size}-byte field ({e})") from None

    def tick(self, now_s: float | None = None) -> None:
        """Run the bridge watchdog: torque off if the host has been silent too long with torque on."""
        now = self._clock() if now_s is None else now_s
        b = self.units[self.bridge_id]
        timeout_ms = int(b.get("watchdog_timeout"))
        if timeout_ms == 0 or (now - self._last_rx) * 1000.0 <= timeout_ms:
            return
        if any(self.units[i].get("torque_enable") for i in self.servo_ids()):
            self._all_torque_off()
            b.internal["watchdog"] = 1
            if self.on_watchdog:
                self.on_watchdog()

    # ------------------------------------------------------------------ host side

    def feed(self, data: bytes, now_s: float | None = None) -> bytes:
        """Host bytes in (any chunking), reply bytes out."""
        if type(data) is bytes:
            body = self._decoder.whole_frame(data)
            if body is not None:  # a chunk that is one whole frame (every request of a polling host)
                return self.feed_checked(data[4], body, now_s)
        pkts = self._decoder.feed(data)
        if not pkts:
            return b""
        now = self._clock() if now_s is None else now_s
        self._now = now
        out = bytearray()
        for p in pkts:
            if isinstance(p, Status):
                continue  # another device's reply on a shared bus
            self._last_rx = now
            self.packets_handled += 1
            out += self.handle(p)
        return bytes(out)

    def feed_checked(self, dev_id: int, body: bytes, now_s: float | None = None) -> bytes:
        """One frame a StreamDecoder already accepted (header, length, CRC and stuffing checked), as its id
        and unstuffed body (instruction + params): answered as `feed` answers that frame, without a
        second check. The emulator's decoder splits the host's bytes, so its frames arrive this way."""
        now = self._clock() if now_s is None else now_s
        if body[0] == _SYNC_WRITE:  # every setpoint: applied from its bytes, no packet object
            self._now = self._last_rx = now
            self.packets_handled += 1
            self._sync_write_body(dev_id, body)
            return b""
        try:
            p = parse_body(dev_id, body)
        except PacketError:  # a status without its error byte: the decoder drops it as malformed
            return b""
        self._now = now
        if isinstance(p, Status):
            return b""  # another device's reply on a shared bus
        self._last_rx = now
        self.packets_handled += 1
        return self.handle(p)

    def _sync_write_body(self, dev_id: int, body: bytes) -> None:
        """A SYNC WRITE from its body, as `handle(SyncWrite.parse(...))` would apply it (and never replies)."""
        n = len(body)
        if n >= 5:
            length = body[3] | (body[4] << 8)
            if (n - 5) % (length + 1) == 0:
                addr = body[1] | (body[2] << 8)
                # a dict, as SyncWrite.parse builds it: a repeated id keeps its first place and its last data
                data = {body[k]: body[k + 1:k + 1 + length] for k in range(5, n, length + 1)}
                units = self.units
                for i, d in data.items():
                    if i in units:
                        self._try_write(i, addr, d)
                while self._rekey:
                    old, new = self._rekey.pop(0)
                    if old in units and new not in units:
                        units[new] = units.pop(old)
                return
        self.handle(parse_body(dev_id, body))  # malformed: the generic path answers it

    def handle(self, p: Packet) -> bytes:
        """Answer one decoded instruction packet."""
        reply = self._dispatch(p)
        while self._rekey:
            old, new = self._rekey.pop(0)
            if old in self.units and new not in self.units:
                self.units[new] = self.units.pop(old)
        return reply

    def _dispatch(self, p: Packet) -> bytes:
        if type(p) is SyncWrite:  # the setpoint stream's packet: checked first
            return self._on_sync_write(p)
        many = _MANY_IDS.get(type(p))
        if many is not None:
            return many(self, p)
        if type(p) is FactoryReset and p.id == BROADCAST_ID and p.option == 0xFF:
            return b""  # as on X-series firmware: a broadcast "reset all" is ignored
        targets = self.ids if p.id == BROADCAST_ID else ((p.id,) if p.id in self.units else ())
        one = _ONE_ID.get(type(p), ControlTableDevice._on_other)
        out = bytearray()
        for i in targets:
            r = one(self, i, self.units[i], p)
            if p.id != BROADCAST_ID:  # a broadcast write/reboot is applied everywhere and answered by none
                out += r
        return bytes(out)

    # ------------------------------------------------------------------ instruction handlers
    # One small method per instruction (tables at the end of the module): those that name several ids
    # in one packet answer for all of them; the others run once per addressed id.

    def _on_unknown(self, p: UnknownInstruction) -> bytes:
        return self._reply(p.id, StatusError.INSTRUCTION, level=0) if p.id in self.units else b""

    def _on_sync_write(self, p: SyncWrite) -> bytes:
        units = self.units
        for i, d in p.data.items():
            if i in units:
                self._try_write(i, p.address, d)
        return b""

    def _on_bulk_write(self, p: BulkWrite) -> bytes:
        for i, a, d in p.items:
            if i in self.units:
                self._try_write(i, a, d)
        return b""

    def _on_write(self, i: int, u: Unit, p: Write) -> bytes:
        return self._reply(i, self._try_write(i, p.address, p.data))

    def _on_reg_write(self, i: int, u: Unit, p: RegWrite) -> bytes:
        try:
            self._check_write(u, p.address, p.data)
        except WriteRejected as e:
            return self._reply(i, e.code)
        u.pending = [(p.address, p.data)]
        if "registered_instruction" in u.table:
            u.put(u.table["registered_instruction"], 1)
        return self._reply(i, StatusError.NONE)

    def _on_action(self, i: int, u: Unit, p: Action) -> bytes:
        if not u.pending:
            return self._reply(i, StatusError.INSTRUCTION)
        pending, u.pending = u.pending, None
        if "registered_instruction" in u.table:
            u.put(u.table["registered_instruction"], 0)
        code = StatusError.NONE
        for a, d in pending:
            code = self._try_write(i, a, d) or code
        return self._reply(i, code)

    def _on_reboot(self, i: int, u: Unit, p: Reboot) -> bytes:
        reply = self._reply(i, StatusError.NONE)
        self._reboot(i, keep_eeprom=True)
        return reply

    def _on_factory_reset(self, i: int, u: Unit, p: FactoryReset) -> bytes:
        if p.option not in _RESET_KEEPS:
            return self._reply(i, StatusError.DATA_RANGE)
        if u.role != "bridge" and u.get("torque_enable"):
            return self._reply(i, StatusError.ACCESS)
        reply = self._reply(i, StatusError.NONE)
        saved = {k: u.get(k) for k in _RESET_KEEPS[p.option] if k in u.table}
        self._reboot(i, keep_eeprom=False)
        for k, v in saved.items():
            u.put(u.table[k], v)
        return reply

    def _on_other(self, i: int, u: Unit, p: Packet) -> bytes:
        return self._reply(i, StatusError.INSTRUCTION)

    def _reboot(self, i: int, keep_eeprom: bool) -> None:
        u = self.units[i]
        fresh = u.table.defaults()
        was_on = u.role != "bridge" and bool(u.get("torque_enable"))
        if keep_eeprom and u.role != "bridge":
            ram_start = u.table["torque_enable"].address
            fresh[:ram_start] = u.mem[:ram_start]
        # measured values belong to the physical world, not the firmware: keep them
        for f in u.table.fields:
            if f.name.startswith("present_") or f.name in ("camera_url", "moving", "moving_status"):
                fresh[f.address:f.end] = u.mem[f.address:f.end]
        if u.role != "bridge":
            pos = u.get("present_position")
            lo, hi = int(u.get("min_position_limit")), int(u.get("max_position_limit"))
            fresh[_GOAL.address:_GOAL.end] = _GOAL.encode(min(max(int(pos), lo), hi))
        u.mem[:] = fresh
        u.pending = None
        u.internal.clear()
        new_id = int(u.get("id"))
        if new_id != i and new_id not in self.units:
            self.units[new_id] = self.units.pop(i)
            i = new_id
        if was_on and self.on_torque:
            self.on_torque(i, False)
        if u.role == "bridge" and self.on_estop:
            self.on_estop(False)
        if self.on_reboot:
            self.on_reboot(i)



# Instruction handlers by exact packet type (RegWrite is a Write and FastSyncRead a SyncRead: each has its own row).
_MANY_IDS = {Ping: ControlTableDevice._on_ping, UnknownInstruction: ControlTableDevice._on_unknown,
             FastSyncRead: ControlTableDevice._fast_sync_read, SyncRead: ControlTableDevice._on_sync_read,
             BulkRead: ControlTableDevice._on_bulk_read, SyncWrite: ControlTableDevice._on_sync_write,
             BulkWrite: ControlTableDevice._on_bulk_write}
_ONE_ID = {Read: ControlTableDevice._on_read, Write: ControlTableDevice._on_write,
           RegWrite: ControlTableDevice._on_reg_write, Action: ControlTableDevice._on_action,
           Reboot: ControlTableDevice._on_reboot, FactoryReset: ControlTableDevice._on_factory_reset}
_RESET_KEEPS = {0x01: ("id",), 0x02: ("id", "baud_rate"), 0xFF: ()}  # FACTORY_RESET option -> fields it keeps
