"""A minimal in-process host that talks to an Emulator in real Protocol 2.0 packets.

For the checker, the benchmark and tests that want the device's exact code path without a pty:
every call encodes firmware_proto packets, goes through `Emulator.feed` (so the fast-mode clock,
transport faults and the control tables all act) and decodes the status replies.
"""

from __future__ import annotations

from firmware_proto.control_table import BRIDGE_TABLE, SERVO_TABLE
from firmware_proto.packet import Packet, Ping, Read, Reboot, Status, SyncRead, SyncWrite, Write, encode
from firmware_proto.stream import StreamDecoder

from .emulator import Emulator


class PacketHost:
    """Send packets to an emulator in-process; replies decoded into Status packets."""

    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self._decoder = StreamDecoder()
        self.bridge_id = emu.profile.bridge_id
        self.servo_ids = tuple(j.id for j in emu.profile.joints)

    def transact(self, pkt: Packet) -> list[Status]:
        return [p for p in self._decoder.feed(self.emu.feed(encode(pkt))) if isinstance(p, Status)]

    def _table(self, dev_id: int):
        return BRIDGE_TABLE if dev_id == self.bridge_id else SERVO_TABLE

    def ping(self, dev_id: int) -> Status | None:
        r = self.transact(Ping(dev_id))
        return r[0] if r else None

    def write_field(self, dev_id: int, name: str, value: int) -> int | None:
        """Write a field; returns the status error byte (None if no reply)."""
        f = self._table(dev_id)[name]
        r = self.transact(Write(dev_id, f.address, f.encode(value)))
        return r[0].error if r else None

    def read_field(self, dev_id: int, name: str) -> int | str | None:
        f = self._table(dev_id)[name]
        r = self.transact(Read(dev_id, f.address, f.size))
        if not r or len(r[0].data) != f.size:
            return None
        return f.decode(r[0].data)

    def torque(self, on: bool) -> None:
        for i in self.servo_ids:
            self.write_field(i, "torque_enable", 1 if on else 0)

    def setpoint(self, ticks: tuple[int, int, int]) -> None:
        """One SYNC WRITE of goal position to the three servos (what the runtime streams)."""
        f = SERVO_TABLE["goal_position"]
        data = {i: f.encode(int(t)) for i, t in zip(self.servo_ids, ticks, strict=True)}
        self.transact(SyncWrite(f.address, f.size, data))

    def present_ticks(self) -> dict[int, int]:
        f = SERVO_TABLE["present_position"]
        out = {}
        for st in self.transact(SyncRead(f.address, f.size, self.servo_ids)):
            if len(st.data) == f.size:
                out[st.id] = int(f.decode(st.data))
        return out

    def moving(self) -> dict[int, int]:
        f = SERVO_TABLE["moving"]
        return {st.id: st.data[0] for st in self.transact(SyncRead(f.address, f.size, self.servo_ids)) if st.data}

    def wait_idle(self, max_polls: int = 100) -> bool:
        """Poll `moving` until every servo reports 0 (each poll may advance fast-mode time)."""
        for _ in range(max_polls):
            m = self.moving()
            if len(m) == len(self.servo_ids) and not any(m.values()):
                return True
        return False

    def reboot(self, dev_id: int) -> None:
        self.transact(Reboot(dev_id))
