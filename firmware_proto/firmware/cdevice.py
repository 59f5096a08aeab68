"""The C firmware behind the Python device's interface: `CFirmwareDevice` and `CCanAdapter` (ctypes).

`CFirmwareDevice(profile, on_goal=..., clock=..., storage=None)` answers `feed`, `tick`, `get`, `set_internal`,
`id_of`, `units`, `estop_latched` as `firmware_proto.device.ControlTableDevice` does, and calls the
same hooks, but every byte is answered by the host build of the C firmware. Times are handed to
the firmware as whole milliseconds (its tick), `int(now_s * 1000)`. With `storage` (a bytearray from
`new_storage()`) the EEPROM fields persist in it as on a board's flash; without, every instance boots
from the defaults as the Python device does.
"""

from __future__ import annotations

import ctypes
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from firmware_proto.control_table import ControlTable, bridge_table, servo_table
from firmware_proto.profile import DeviceProfile, load_profile

ROLES = ("shoulder", "elbow", "pen", "bridge")
_EVENT = ctypes.CFUNCTYPE(None, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int)
EV_GOAL, EV_TORQUE, EV_ESTOP, EV_REBOOT, EV_WRITE, EV_WATCHDOG = range(1, 7)
_CAN_RECORD = 11


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    P, U8, U16, U32, I = ctypes.c_void_p, ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_int
    sig = {
        "fw_host_size": (ctypes.c_size_t, ()),
        "fw_host_init": (None, (P, U32, _EVENT, P)),
        "fw_host_store_size": (ctypes.c_size_t, ()),
        "fw_host_tear_next_write": (None, (P, ctypes.c_int32)),
        "fw_host_store_writes": (U32, (P,)),
        "fw_host_set_event": (None, (P, _EVENT)),
        "fw_host_feed": (U32, (P, ctypes.c_char_p, U32, U32, P, U32)),
        "fw_host_tick": (None, (P, U32)),
        "fw_host_can": (U32, (P, I, U16, ctypes.c_char_p, U8, U32, P, U32)),
        "fw_host_can_node": (None, (P, U8)),
        "fw_host_key": (I, (P, I)),
        "fw_host_unit_of": (I, (P, I)),
        "fw_host_mem": (ctypes.c_void_p, (P, I)),
        "fw_host_pending": (I, (P, I)),
        "fw_host_flags": (I, (P,)),
        "fw_host_last_rx": (U32, (P,)),
        "fw_host_packets": (U32, (P,)),
        "fw_host_order": (I, (P, I)),
        "fw_host_layout": (ctypes.c_uint64, (P,)),
        "fw_host_status_word": (U16, (P,)),
        "fw_host_estop_input": (None, (P,)),
        "fw_host_next_hb": (ctypes.c_int64, (P,)),
    }
    for name, (res, args) in sig.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, list(args)
    return lib


@functools.cache
def _load(path: str) -> ctypes.CDLL:
    return _bind(ctypes.CDLL(path))


def load_library(profile: DeviceProfile | None = None, sanitize: bool = False, path: str | Path | None = None
                 ) -> ctypes.CDLL:
    """The host library for `profile` (built on first use), or the one at `path`."""
    if path is None:
        from firmware_proto.firmware.build import host_library

        path = host_library(profile, sanitize=sanitize)
    return _load(str(path))


def new_storage(profile: DeviceProfile | None = None) -> bytearray:
    """A blank storage image (erased flash: all 0xFF) for `CFirmwareDevice(storage=...)`; the same image
    handed to a new instance is the same board powered up again."""
    return bytearray(b"\xff" * load_library(profile).fw_host_store_size())


def ms(now_s: float) -> int:
    return int(now_s * 1000) & 0xFFFFFFFF


@dataclass
class UnitView:
    """What the emulator reads of a unit: its role, its table and its live memory."""

    role: str
    table: ControlTable
    mem: ctypes.Array

    def get(self, name: str) -> int | str:
        f = self.table[name]
        return f.decode(bytes(self.mem[f.address:f.end]))


class CFirmwareDevice:
    """The C firmware as a drop-in for ControlTableDevice (same hooks, same feed/tick/get/set_internal)."""

    def __init__(self, profile: DeviceProfile | None = None, *, on_goal=None, on_torque=None, on_estop=None,
                 on_reboot=None, on_write=None, clock: Callable[[], float] = time.monotonic,
                 sanitize: bool = False, library: str | Path | None = None,
                 storage: bytearray | None = None) -> None:
        self.profile = profile = profile or load_profile()
        self.on_goal, self.on_torque, self.on_estop, self.on_reboot, self.on_write = (
            on_goal, on_torque, on_estop, on_reboot, on_write)
        self.on_watchdog: Callable[[], None] | None = None
        self._clock = clock
        self._lib = lib = load_library(profile, sanitize=sanitize, path=library)
        self._h = ctypes.create_string_buffer(lib.fw_host_size())
        self._cb = _EVENT(self._event)
        self.tables = (servo_table(profile, profile.shoulder), servo_table(profile, profile.elbow),
                       servo_table(profile, profile.pen_joint), bridge_table(profile))
        self._names = [{f.address: f.name for f in t.fields} for t in self.tables]
        self.storage = storage
        store = None
        if storage is not None:
            if len(storage) != lib.fw_host_store_size():
                raise ValueError(f"storage image of {len(storage)} bytes; this firmware's is "
                                 f"{lib.fw_host_store_size()} (new_storage() makes one)")
            self._store = (ctypes.c_uint8 * len(storage)).from_buffer(storage)  # the firmware writes into it
            store = ctypes.addressof(self._store)
        self._store_ptr = store
        lib.fw_host_init(self._h, ms(clock()), self._cb, store)
        self._mem = [(ctypes.c_uint8 * t.size).from_address(lib.fw_host_mem(self._h, u))
                     for u, t in enumerate(self.tables)]
        self._out = ctypes.create_string_buffer(1 << 20)
        self.bridge_id = profile.bridge_id
        self._layout = -1
        self._units: dict[int, UnitView] = {}

    # ---- persistent storage (store.c) -----------------------------------------------------------
    def tear_next_write(self, after_bytes: int) -> None:
        """The next storage write stops after `after_bytes` bytes of its record: power lost mid-write."""
        self._lib.fw_host_tear_next_write(self._h, after_bytes)

    @property
    def storage_writes(self) -> int:
        return int(self._lib.fw_host_store_writes(self._h))

    # ---- hooks from the firmware -----------------------------------------------------------
    def _event(self, kind: int, dev_id: int, a: int, b: int) -> None:
        if kind == EV_GOAL and self.on_goal:
            self.on_goal(dev_id, a)
        elif kind == EV_TORQUE and self.on_torque:
            self.on_torque(dev_id, bool(a))
        elif kind == EV_ESTOP and self.on_estop:
            self.on_estop(bool(a))
        elif kind == EV_REBOOT and self.on_reboot:
            self.on_reboot(dev_id)
        elif kind == EV_WRITE and self.on_write:
            u = self._lib.fw_host_unit_of(self._h, dev_id)
            self.on_write(dev_id, self._names[u][a], b)
        elif kind == EV_WATCHDOG and self.on_watchdog:
            self.on_watchdog()

    # ---- host side ---------------------------------------------------------------------------
    def _t(self, now_s: float | None, now_ms: int | None) -> int:
        return now_ms & 0xFFFFFFFF if now_ms is not None else ms(self._clock() if now_s is None else now_s)

    def feed(self, data: bytes, now_s: float | None = None, now_ms: int | None = None) -> bytes:
        """Host bytes in (any chunking), reply bytes out; time in seconds or exact milliseconds."""
        data = bytes(data)
        t = self._t(now_s, now_ms)
        need = 300 * (len(data) + 1100) + 70000  # a reply never exceeds this (status packets per id byte)
        if len(self._out) < need:
            self._out = ctypes.create_string_buffer(need)
        n = self._lib.fw_host_feed(self._h, data, len(data), t, self._out, len(self._out))
        if n > len(self._out):
            raise RuntimeError(f"firmware reply of {n} bytes overran the {len(self._out)}-byte buffer")
        return ctypes.string_at(self._out, n)

    def tick(self, now_s: float | None = None, now_ms: int | None = None) -> None:
        self._lib.fw_host_tick(self._h, self._t(now_s, now_ms))

    def reset(self, now_ms: int = 0) -> None:
        """Power-on state again (fw_init clears the whole device, then reads the storage image if there is
        one), hooks kept: cheaper than a new instance for a fuzzer that wants a fresh device per case."""
        self._lib.fw_host_init(self._h, now_ms & 0xFFFFFFFF, self._cb, self._store_ptr)
        self._layout = -1
        self._units = {}

    def estop_input(self) -> None:
        """The board's e-stop pin: latch as a host write of estop = 1 would."""
        self._lib.fw_host_estop_input(self._h)

    # ---- emulator side -----------------------------------------------------------------------
    def _unit(self, dev_id: int) -> int:
        u = self._lib.fw_host_unit_of(self._h, dev_id)
        if u < 0:
            raise KeyError(f"no device id {dev_id}; ids are {self.ids}")
        return u

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(sorted(self._lib.fw_host_key(self._h, u) for u in range(len(ROLES))))

    @property
    def units(self) -> dict[int, UnitView]:
        """id -> unit, in the order device.py's dict would hold them (rebuilt only when ids change)."""
        lay = self._lib.fw_host_layout(self._h)
        if lay != self._layout:
            keys = [(lay >> (8 * u)) & 0xFF for u in range(4)]
            order = [(lay >> (8 * (k + 4))) & 0xFF for k in range(4)]
            self._units = {keys[u]: UnitView(ROLES[u], self.tables[u], self._mem[u]) for u in order}
            self._layout = lay
        return self._units

    def unit(self, dev_id: int) -> UnitView:
        u = self._unit(dev_id)
        return UnitView(ROLES[u], self.tables[u], self._mem[u])

    def id_of(self, role: str) -> int:
        return self._lib.fw_host_key(self._h, ROLES.index(role))

    def servo_ids(self) -> list[int]:
        return [i for i, u in self.units.items() if u.role != "bridge"]

    def get(self, dev_id: int, name: str) -> int | str:
        u = self._unit(dev_id)
        if u == 3 and name == "status_word":
            return int(self._lib.fw_host_status_word(self._h))
        f = self.tables[u][name]
        return f.decode(bytes(self._mem[u][f.address:f.end]))

    def set_internal(self, dev_id: int, name: str, value: int | str) -> None:
        """Write a measured/internal value bypassing access rules (as ControlTableDevice.set_internal)."""
        u = self._unit(dev_id)
        f = self.tables[u][name]
        try:
            raw = f.encode(value)
        except (OverflowError, ValueError) as e:
            raise ValueError(f"set_internal: {name}={value!r} does not fit its {f.size}-byte field ({e})") from None
        self._mem[u][f.address:f.end] = list(raw)

    @property
    def estop_latched(self) -> bool:
        return bool(self.get(self.bridge_id, "estop"))

    # ---- for the differential tests ----------------------------------------------------------
    def state(self) -> dict:
        """Everything a host could tell apart: ids, tables, pending writes, internal flags, counters."""
        lib, h = self._lib, self._h
        flags = lib.fw_host_flags(h)
        return {"units": {lib.fw_host_key(h, u): (ROLES[u], bytes(self._mem[u]), bool(lib.fw_host_pending(h, u)))
                          for u in range(len(ROLES))},
                "watchdog": bool(flags & 1), "limit_reject": bool(flags & 2),
                "status_word": int(lib.fw_host_status_word(h)), "last_rx_ms": int(lib.fw_host_last_rx(h)),
                "packets": int(lib.fw_host_packets(h))}


class CCanAdapter:
    """The C firmware's CAN side with CanDeviceAdapter's interface: `handle(msg)` and `poll(now_s)`."""

    def __init__(self, device: CFirmwareDevice, node: int = 1, clock: Callable[[], float] | None = None) -> None:
        if not 1 <= node <= 15:
            raise ValueError(f"CAN node id {node} out of range 1..15")
        self.device = device
        self.node = node
        self.clock = clock
        device._lib.fw_host_can_node(device._h, node)
        self._buf = ctypes.create_string_buffer(_CAN_RECORD * 16)

    @property
    def bridge_id(self) -> int:
        return self.device.bridge_id

    def _now(self) -> int:
        return ms(self.clock() if self.clock is not None else self.device._clock())

    def _frames(self, n: int) -> list:
        import can

        raw = self._buf.raw
        out = []
        for k in range(min(n, 16)):
            r = raw[_CAN_RECORD * k:_CAN_RECORD * (k + 1)]
            dlc = r[2]
            out.append(can.Message(arbitration_id=r[0] | (r[1] << 8), is_extended_id=False, data=r[3:3 + dlc],
                                   dlc=dlc))
        return out

    def handle(self, msg, now_ms: int | None = None) -> list:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            return []
        data = bytes(msg.data)
        if len(data) > 8:
            return []
        d = self.device
        t = self._now() if now_ms is None else now_ms & 0xFFFFFFFF
        n = d._lib.fw_host_can(d._h, 0, msg.arbitration_id & 0x7FF, data, len(data), t, self._buf, 16)
        return self._frames(n)

    def serve(self, msgs) -> list:
        out: list = []
        for m in msgs:
            out += self.handle(m)
        return out

    def poll(self, now_s: float | None = None, now_ms: int | None = None) -> list:
        d = self.device
        t = ms(now_s if now_s is not None else d._clock()) if now_ms is None else now_ms & 0xFFFFFFFF
        return self._frames(d._lib.fw_host_can(d._h, 1, 0, b"", 0, t, self._buf, 16))

    def next_heartbeat_ms(self) -> int | None:
        v = self.device._lib.fw_host_next_hb(self.device._h)
        return None if v < 0 else int(v)
