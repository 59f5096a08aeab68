"""What a host request means to the clock: which goals it sets, whether it polls `moving`, whether it reads.

Only fast mode's clock rule looks at this (hil_sim/clock.py); the backend gets the frame the emulator's
decoder checked (`feed_frame`) and applies it itself. Addresses come from the control tables.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, NamedTuple

from firmware_proto.control_table import BRIDGE_TABLE, SERVO_TABLE
from firmware_proto.packet import (
    BulkRead,
    BulkWrite,
    Instruction,
    Packet,
    PacketError,
    Read,
    RegWrite,
    Status,
    SyncRead,
    SyncWrite,
    Write,
    parse_body,
)

if TYPE_CHECKING:
    import can

GOAL_ADDRESS = SERVO_TABLE["goal_position"].address
MOVING_ADDRESS = SERVO_TABLE["moving"].address
STATUS_WORD_ADDRESS = BRIDGE_TABLE["status_word"].address
_NONE: frozenset[int] = frozenset()


class Request(NamedTuple):
    goal_ids: frozenset[int]  # servos whose goal it writes; ALL_GOALS = one whole setpoint
    reads_moving: bool  # polls a `moving` flag or the bridge status word
    is_read: bool  # its answer carries measured state


OTHER = Request(_NONE, False, False)
READ = Request(_NONE, False, True)
POLL = Request(_NONE, True, True)
_GOALS: dict[bytes, Request] = {}  # the servo ids a goal write names -> its Request (the setpoint path, hot)


def _goals(ids: bytes) -> Request:
    r = _GOALS.get(ids)
    if r is None:
        if len(_GOALS) >= 256:  # a host may name any ids: stay bounded
            _GOALS.clear()
        r = _GOALS[ids] = Request(frozenset(ids), False, False)
    return r


def _covers(addr: int, size: int, target: int) -> bool:
    return addr <= target < addr + size


def _moving_addr(dev_id: int, bridge_id: int) -> int:
    return STATUS_WORD_ADDRESS if dev_id == bridge_id else MOVING_ADDRESS


def classify(p: Packet, bridge_id: int) -> Request:
    """A decoded instruction packet's meaning to the clock."""
    if isinstance(p, SyncWrite):
        return Request(frozenset(p.data) if _covers(p.address, p.length, GOAL_ADDRESS) else _NONE, False, False)
    if isinstance(p, Write) and not isinstance(p, RegWrite):
        return Request(frozenset((p.id,)) if _covers(p.address, len(p.data), GOAL_ADDRESS) else _NONE, False, False)
    if isinstance(p, BulkWrite):
        return Request(frozenset(i for i, a, d in p.items if _covers(a, len(d), GOAL_ADDRESS)), False, False)
    if isinstance(p, SyncRead):
        return Request(_NONE, _covers(p.address, p.length, MOVING_ADDRESS), True)
    if isinstance(p, BulkRead):
        return Request(_NONE, any(_covers(a, n, _moving_addr(i, bridge_id)) for i, a, n in p.items), True)
    if isinstance(p, Read):
        return Request(_NONE, _covers(p.address, p.length, _moving_addr(p.id, bridge_id)), True)
    return OTHER


_I_READ, _I_WRITE = int(Instruction.READ), int(Instruction.WRITE)
_I_SYNC_READ, _I_SYNC_WRITE, _I_FAST_SYNC_READ = (int(Instruction.SYNC_READ), int(Instruction.SYNC_WRITE),
                                                  int(Instruction.FAST_SYNC_READ))


def classify_frame(dev_id: int, body: bytes, bridge_id: int) -> Request | None:
    """A frame's meaning from its body (instruction + params, as StreamDecoder.whole_frame returns it);
    None when it is no request (another device's status, or not a packet). The setpoint and poll
    instructions are read from their bytes; the rest are parsed."""
    ins, n = body[0], len(body)
    if ins == _I_WRITE and n >= 3:
        addr, size = body[1] | body[2] << 8, n - 3
        return _goals(bytes((dev_id,))) if size > 0 and addr <= GOAL_ADDRESS < addr + size else OTHER
    if n >= 5 and ins in _BY_BYTES:
        addr, size = body[1] | body[2] << 8, body[3] | body[4] << 8
        if ins == _I_SYNC_WRITE:
            if size and (n - 5) % (size + 1) == 0:
                return _goals(body[5::size + 1]) if addr <= GOAL_ADDRESS < addr + size else OTHER
        elif ins == _I_READ:
            if n == 5:
                return POLL if addr <= _moving_addr(dev_id, bridge_id) < addr + size else READ
        elif n > 5:  # SYNC READ / FAST SYNC READ of at least one id
            return POLL if addr <= MOVING_ADDRESS < addr + size else READ
    try:
        p = parse_body(dev_id, body)
    except PacketError:
        return None
    return None if isinstance(p, Status) else classify(p, bridge_id)


_BY_BYTES = frozenset((_I_SYNC_WRITE, _I_READ, _I_SYNC_READ, _I_FAST_SYNC_READ))


# ---- CAN: every frame's answer carries the tables' state; SETPOINT and PEN are one whole setpoint each
@functools.cache
def _can_codes() -> tuple[frozenset[int], int]:
    from firmware_proto import can_codec as cc

    return (frozenset(cc.function_code(cc.arbitration_id(n)) for n in ("SETPOINT", "PEN")),
            cc.function_code(cc.arbitration_id("REG_READ_REQ")))


def classify_can(msg: can.Message, bridge_id: int, all_goals: frozenset[int]) -> Request:
    """A host CAN frame's meaning to the clock (`all_goals`: the three servo ids)."""
    setpoint_codes, read_code = _can_codes()
    code = msg.arbitration_id >> 4  # cal_robot.dbc: function code << 4 | node
    if code in setpoint_codes:
        return Request(all_goals, False, True)
    return Request(_NONE, code == read_code and _can_reads_moving(msg, bridge_id), True)


def _can_reads_moving(msg: can.Message, bridge_id: int) -> bool:
    from firmware_proto import can_codec as cc

    try:
        s = cc.decode(msg).signals
    except cc.CanCodecError:
        return False
    return _covers(s["Address"], s["Size"], _moving_addr(s["ServoId"], bridge_id))
