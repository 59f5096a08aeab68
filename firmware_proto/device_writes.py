"""What a write does on the device: which fields it covers, whether the servo accepts it, its side effects.

`WritePath` is the half of `ControlTableDevice` (firmware_proto/device.py) that every WRITE, SYNC
WRITE, BULK WRITE and ACTION goes through; the goal-position write of each setpoint has an unrolled
fast path with the same checks in the same order. Split out only to keep each module one idea.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_proto.control_table import SERVO_TABLE, Access, ControlTable, Field
from firmware_proto.packet import StatusError

_GOAL_ADDRESS = SERVO_TABLE["goal_position"].address  # the one write of every setpoint has its own path


class WriteRejected(Exception):
    def __init__(self, code: StatusError, why: str) -> None:
        super().__init__(why)
        self.code = code


@dataclass
class Unit:
    """One addressable id: its table layout and its memory."""

    role: str  # "shoulder", "elbow", "pen" or "bridge"
    table: ControlTable
    mem: bytearray
    pending: list[tuple[int, bytes]] | None = None  # registered (REG_WRITE) write waiting for ACTION
    internal: dict[str, int] = field(default_factory=dict)
    # (address, size) -> the fields a write covers, as (field, start, end) offsets into its data, or the
    # WriteRejected its layout earns: the layout depends only on the table, so it is worked out once
    plans: dict[tuple[int, int], tuple[tuple[Field, int, int], ...] | WriteRejected] = field(default_factory=dict)
    goal_plan: tuple | None = None  # what the goal_position fast path needs (`_goal_plan`); () = not eligible

    def get(self, name: str) -> int | str:
        f = self.table.by_name.get(name) or self.table[name]
        if f.ascii:
            return f.decode(self.mem[f.address:f.end])
        return int.from_bytes(self.mem[f.address:f.end], "little", signed=f.signed)

    def put(self, f: Field, value: int | str) -> None:
        self.mem[f.address:f.end] = f.encode(value)


def _goal_plan(u: Unit) -> tuple:
    """Layout and static range of a servo's goal_position and its position limits, for the setpoint path;
    () when the unit has no plain goal_position field (the bridge), which sends writes the generic way."""
    t = u.table
    f = t.by_name.get("goal_position")
    lo, hi = t.by_name.get("min_position_limit"), t.by_name.get("max_position_limit")
    if (u.role == "bridge" or f is None or lo is None or hi is None or f.address != _GOAL_ADDRESS
            or f.access is not Access.RW or f.ascii or lo.ascii or hi.ascii):
        return ()
    return (f, f.size, f.signed, f.choices, f.min, f.max, lo.address, lo.end, lo.signed, hi.address, hi.end, hi.signed)


class WritePath:
    """Mixed into ControlTableDevice, whose state it uses: units, bridge_id, estop_latched, the hooks."""

    units: dict[int, Unit]
    bridge_id: int
    estop_latched: bool
    _rekey: list[tuple[int, int]]
    on_goal: Callable[[int, int], None] | None
    on_torque: Callable[[int, bool], None] | None
    on_estop: Callable[[bool], None] | None
    on_write: Callable[[int, str, int | str], None] | None

    servo_ids: Callable[[], list[int]]


    def _spans(self, u: Unit, addr: int, data: bytes) -> list[tuple[Field, int | str]]:
        return [(f, f.decode(data[a:b])) for f, a, b in self._plan(u, addr, len(data))]

    def _plan(self, u: Unit, addr: int, n: int) -> tuple[tuple[Field, int, int], ...]:
        """The fields a write of n bytes at addr covers (cached per unit), or raise why it is refused."""
        plan = u.plans.get((addr, n))
        if plan is None:
            plan = u.plans[(addr, n)] = self._layout(u.table, addr, n)
        if type(plan) is WriteRejected:
            raise WriteRejected(plan.code, str(plan))
        return plan

    @staticmethod
    def _layout(t: ControlTable, addr: int, n: int) -> tuple[tuple[Field, int, int], ...] | WriteRejected:
        end = addr + n
        if not n or end > t.size:
            return WriteRejected(StatusError.ACCESS, f"write {addr}..{end} outside the table (size {t.size})")
        out = []
        a = addr
        while a < end:
            f = t.field_at(a)
            if f is None:
                return WriteRejected(StatusError.ACCESS, f"address {a} is not defined")
            if f.address != a or f.end > end:
                return WriteRejected(StatusError.DATA_LENGTH, f"write covers part of {f.name}")
            out.append((f, a - addr, f.end - addr))
            a = f.end
        return tuple(out)

    def _check_write(self, u: Unit, addr: int, data: bytes) -> list[tuple[Field, int | str]]:
        """The (field, value) pairs a write would apply, or raise WriteRejected with the status the servo gives."""
        spans = self._spans(u, addr, data)
        torque_on = u.role != "bridge" and bool(u.get("torque_enable"))
        for f, v in spans:
            if f.access is Access.R:
                raise WriteRejected(StatusError.ACCESS, f"{f.name} is read-only")
            if f.access is Access.EEPROM and torque_on:
                raise WriteRejected(StatusError.ACCESS, f"{f.name} is EEPROM; turn torque off first")
            if not f.in_range(v):
                raise WriteRejected(StatusError.DATA_RANGE, f"{f.name}={v} outside {f.range_text()}")
        if u.role != "bridge":
            self._check_servo_limits(u, {f.name: v for f, v in spans})
        return spans

    def _check_servo_limits(self, u: Unit, new: dict[str, int | str]) -> None:
        """Rules between fields (a goal inside the limits the same write may move, ...), in the XL430's order."""

        def cur(name: str) -> int:
            return int(new[name]) if name in new else int(u.get(name))

        if ("min_position_limit" in new or "max_position_limit" in new) and cur("min_position_limit") > cur(
                "max_position_limit"):
            raise WriteRejected(StatusError.DATA_LIMIT, "min_position_limit above max_position_limit")
        if "goal_position" in new and not cur("min_position_limit") <= new["goal_position"] <= cur(
                "max_position_limit"):
            raise WriteRejected(StatusError.DATA_LIMIT, "goal_position outside the position limits")
        if "goal_velocity" in new and abs(new["goal_velocity"]) > cur("velocity_limit"):
            raise WriteRejected(StatusError.DATA_LIMIT, "goal_velocity beyond velocity_limit")
        if "goal_pwm" in new and abs(new["goal_pwm"]) > cur("pwm_limit"):
            raise WriteRejected(StatusError.DATA_LIMIT, "goal_pwm beyond pwm_limit")
        if "id" in new and new["id"] != u.get("id") and new["id"] in self.units:
            raise WriteRejected(StatusError.DATA_RANGE, f"id {new['id']} is already taken")
        if new.get("torque_enable") == 1 and self.estop_latched:
            raise WriteRejected(StatusError.RESULT_FAIL, "e-stop latched; write bridge estop=0 first")

    def _try_write(self, i: int, addr: int, data: bytes) -> StatusError:
        u = self.units[i]
        if addr == _GOAL_ADDRESS:
            plan = u.goal_plan
            if plan is None:
                plan = u.goal_plan = _goal_plan(u)
            if plan and len(data) == plan[1]:
                return self._write_goal(i, u, plan, data)
        try:
            spans = self._check_write(u, addr, data)
        except WriteRejected as e:
            if u.role != "bridge" and u.table.field_at(addr) is u.table["goal_position"]:
                self._goal_rejected()
            return e.code
        for f, v in spans:
            self._apply(i, u, f, v)
        return StatusError.NONE

    def _write_goal(self, i: int, u: Unit, plan: tuple, data: bytes) -> StatusError:
        """A servo's goal_position write alone (every setpoint): `_check_write` + `_apply`, unrolled."""
        f, _, signed, choices, fmin, fmax, lo_a, lo_e, lo_signed, hi_a, hi_e, hi_signed = plan
        v = int.from_bytes(data, "little", signed=signed)
        mem = u.mem
        # the same checks in the same order as _check_write: access (RW, never refused), range, limits
        if (v in choices) if choices else (fmin <= v <= fmax):
            if (int.from_bytes(mem[lo_a:lo_e], "little", signed=lo_signed) <= v
                    <= int.from_bytes(mem[hi_a:hi_e], "little", signed=hi_signed)):
                mem[f.address:f.end] = data
                self._goal_accepted()
                if self.on_goal:
                    self.on_goal(i, v)
                if self.on_write:
                    self.on_write(i, "goal_position", v)
                return StatusError.NONE
            code = StatusError.DATA_LIMIT
        else:
            code = StatusError.DATA_RANGE
        self._goal_rejected()
        return code

    # What the bridge keeps of each goal write (its counters and LIMIT_REJECT bit); a device without a bridge
    # (firmware_proto/device_direct.py) keeps nothing.
    def _goal_accepted(self) -> None:
        self._count("setpoints_accepted")
        self.units[self.bridge_id].internal["limit_reject"] = 0

    def _goal_rejected(self) -> None:
        self._count("setpoints_rejected")
        self.units[self.bridge_id].internal["limit_reject"] = 1

    def _torque_enabled(self) -> None:
        """Torque went on: the bridge's watchdog bit clears."""
        self.units[self.bridge_id].internal["watchdog"] = 0

    def _count(self, name: str) -> None:
        b = self.units[self.bridge_id]
        f = b.table.by_name[name]
        a, e = f.address, f.end
        mem = b.mem
        mem[a:e] = ((int.from_bytes(mem[a:e], "little", signed=f.signed) + 1) & 0xFFFFFFFF).to_bytes(
            f.size, "little", signed=f.signed)

    def _apply(self, i: int, u: Unit, f: Field, v: int | str) -> None:
        old = u.get(f.name)
        u.put(f, v)
        if f.name == "id" and v != i:
            self._rekey.append((i, int(v)))  # after the reply, which still comes from the old id
        if u.role == "bridge":
            self._bridge_effects(f.name, v, old)
        else:
            self._servo_effects(i, f.name, v, old)
        if self.on_write:
            self.on_write(i, f.name, v)

    def _bridge_effects(self, name: str, v: int | str, old: int | str) -> None:
        if name == "estop" and v == 1:
            self._all_torque_off()
        if name == "estop" and v != old and self.on_estop:
            self.on_estop(bool(v))

    def _servo_effects(self, i: int, name: str, v: int | str, old: int | str) -> None:
        if name == "goal_position":
            self._goal_accepted()
            if self.on_goal:
                self.on_goal(i, int(v))
        if name == "torque_enable":
            if v:
                self._torque_enabled()
            if v != old and self.on_torque:
                self.on_torque(i, bool(v))

    def _all_torque_off(self) -> None:
        for i in self.servo_ids():
            u = self.units[i]
            if u.get("torque_enable"):
                u.put(u.table["torque_enable"], 0)
                if self.on_torque:
                    self.on_torque(i, False)
