"""What the device answers: status packets, read data, ping replies and fast sync read's one packet.

`ReplyPath` is the half of `ControlTableDevice` (firmware_proto/device.py) that builds replies: a
status packet unless the unit's status_return_level suppresses it, its error byte with the hardware
alert bit, and read data with the values computed when read (realtime_tick, the bridge status_word).
Split out only to keep each module one idea; it reads the device's `units`, `bridge_id` and `_now`.
"""

from __future__ import annotations

from firmware_proto.control_table import BRIDGE_TABLE, DEVICE_MANAGED_BITS, StatusWord
from firmware_proto.device_writes import Unit
from firmware_proto.packet import (
    ALERT_BIT,
    BROADCAST_ID,
    HEADER,
    BulkRead,
    FastSyncRead,
    Ping,
    Read,
    Status,
    StatusError,
    SyncRead,
    crc16,
    encode,
)

_STATUS_WORD = BRIDGE_TABLE["status_word"]  # computed on read


class ReplyPath:
    """Replies of the bridge and its servos (mixed into ControlTableDevice)."""

    units: dict[int, Unit]
    bridge_id: int
    _now: float

    @property
    def estop_latched(self) -> bool:
        return bool(self.units[self.bridge_id].get("estop"))

    def servo_ids(self) -> list[int]:
        return [i for i, u in self.units.items() if u.role != "bridge"]

    def _on_ping(self, p: Ping) -> bytes:
        if p.id == BROADCAST_ID:
            return b"".join(self._ping_reply(i) for i in self.ids)
        return self._ping_reply(p.id) if p.id in self.units else b""

    def _on_sync_read(self, p: SyncRead) -> bytes:
        return b"".join(self._read_reply(i, p.address, p.length) for i in p.ids if i in self.units)

    def _on_bulk_read(self, p: BulkRead) -> bytes:
        return b"".join(self._read_reply(i, a, n) for i, a, n in p.items if i in self.units)

    def _on_read(self, i: int, u: Unit, p: Read) -> bytes:
        return self._read_reply(i, p.address, p.length)

    def _ping_reply(self, i: int) -> bytes:
        u = self.units[i]
        data = u.table["model_number"].encode(u.get("model_number")) + bytes((int(u.get("firmware_version")),))
        return self._reply(i, StatusError.NONE, data, level=0)

    def _read_bytes(self, i: int, addr: int, n: int) -> bytes:
        u = self.units[i]
        rt = u.table.by_name["realtime_tick"]
        if addr < rt.end and addr + n > rt.address:
            u.put(rt, int(self._now * 1000) & 0x7FFF)
        if i == self.bridge_id and addr < _STATUS_WORD.end and addr + n > _STATUS_WORD.address:
            u.put(u.table["status_word"], self._status_word())
        return bytes(u.mem[addr:addr + n])

    def _read_reply(self, i: int, addr: int, n: int) -> bytes:
        u = self.units[i]
        if addr + n > u.table.size:
            return self._reply(i, StatusError.ACCESS, level=1)
        return self._reply(i, StatusError.NONE, self._read_bytes(i, addr, n), level=1)

    def _fast_sync_read(self, p: FastSyncRead) -> bytes:
        # One status packet from the broadcast id: per device error, id, data, then a CRC over the packet
        # so far (the last device's CRC is the packet CRC). Not byte-stuffed, as dynamixel-sdk reads it.
        ids = list(dict.fromkeys(i for i in p.ids if i in self.units))  # each device answers once
        if not ids:
            return b""
        length = 1 + len(ids) * (p.length + 4)
        pkt = bytearray(HEADER + bytes((BROADCAST_ID, length & 0xFF, length >> 8, 0x55)))
        for i in ids:
            u = self.units[i]
            ok = p.address + p.length <= u.table.size
            err = self._error_byte(i, StatusError.NONE if ok else StatusError.ACCESS)
            pkt += bytes((err, i)) + (self._read_bytes(i, p.address, p.length) if ok else bytes(p.length))
            pkt += crc16(pkt).to_bytes(2, "little")
        return bytes(pkt)

    def _error_byte(self, i: int, code: int) -> int:
        u = self.units[i]
        alert = False
        if u.role == "bridge":
            alert = self.estop_latched or bool(u.internal.get("watchdog"))
        elif u.get("hardware_error_status"):
            alert = True
        return int(code) | (ALERT_BIT if alert else 0)

    def _reply(self, i: int, code: int, data: bytes = b"", level: int = 2) -> bytes:
        """Status packet from id i, unless its status_return_level suppresses this kind of reply."""
        u = self.units[i]
        if "status_return_level" in u.table and u.get("status_return_level") < level:
            return b""
        return encode(Status(i, self._error_byte(i, code), data))

    def _status_word(self) -> int:
        b = self.units[self.bridge_id]
        servos = [self.units[i] for i in self.servo_ids()]
        bits = StatusWord.READY
        if servos and all(s.get("torque_enable") for s in servos):
            bits |= StatusWord.TORQUE_ON
        if any(s.get("moving") for s in servos):
            bits |= StatusWord.MOVING
        if self.estop_latched:
            bits |= StatusWord.ESTOP
        if b.internal.get("watchdog"):
            bits |= StatusWord.WATCHDOG
        if any(s.get("hardware_error_status") for s in servos):
            bits |= StatusWord.HW_ERROR
        if b.internal.get("limit_reject"):
            bits |= StatusWord.LIMIT_REJECT
        stored = int(b.get("status_word"))
        return (stored & ~int(DEVICE_MANAGED_BITS) & 0xFFFF) | int(bits)
