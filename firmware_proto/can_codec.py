"""The CAN message set: load `cal_robot.dbc` once, encode and decode frames with cantools.

Arbitration ids are `function_code << 4 | node` (11-bit standard ids, classic CAN, <= 8 bytes).
The DBC spells every message for node 1; for another node the codec swaps the low nibble, so
one database serves up to 15 arms on a bus. Node 0 addresses every node (ESTOP only).
See docs/protocol_can.md for the table, senders, heartbeat period and timeout.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum
from importlib import resources

import can
import cantools
from cantools.database.can import Database

DBC_NAME = "cal_robot.dbc"
NODE_BITS = 4
NODE_MASK = (1 << NODE_BITS) - 1
DBC_NODE = 1  # the node the DBC's frame ids are written for
DEFAULT_NODE = 1
BROADCAST_NODE = 0
MAX_NODE = NODE_MASK

HOST_HEARTBEAT_PERIOD_S = 0.100
DEVICE_HEARTBEAT_PERIOD_S = 0.100
REG_MAX_SIZE = 4  # register access moves at most 4 bytes per frame
SEQ_MODULO = 256

# Messages only the host sends and only the arm sends (the DBC's senders, restated for checks).
HOST_MESSAGES = frozenset({"ESTOP", "SETPOINT", "PEN", "REG_READ_REQ", "REG_WRITE_REQ", "REBOOT_REQ", "HOST_HEARTBEAT"})
ARM_MESSAGES = frozenset({"ERROR", "STATUS", "REG_READ_RESP", "REG_WRITE_RESP", "REBOOT_RESP", "DEVICE_HEARTBEAT"})


class ErrorKind(IntEnum):
    """ERROR.Kind (the DBC's VAL_ table; tests check the two agree)."""

    SETPOINT_REFUSED = 1
    HARDWARE = 2
    WATCHDOG = 3
    ESTOP_ACTIVE = 4
    BAD_FRAME = 5


class ArmState(IntEnum):
    """DEVICE_HEARTBEAT.State."""

    BOOT = 0
    IDLE = 1  # torque off
    ARMED = 2  # torque on, accepting setpoints
    ESTOP = 3  # e-stop engaged: torque off, setpoints refused until released
    WATCHDOG = 4  # host went silent: torque turned off


class CanCodecError(ValueError):
    """A frame that is not in our message set, or signals that do not fit it."""


@dataclass(frozen=True)
class CanFrame:
    """One decoded frame: message name, node id and raw integer signal values."""

    name: str
    node: int
    signals: dict[str, int]


@functools.cache
def database() -> Database:
    """The cal-robot CAN database, parsed once from the package data."""
    text = resources.files(__package__).joinpath(DBC_NAME).read_text()
    return cantools.database.load_string(text, database_format="dbc", strict=True)


def function_code(frame_id: int) -> int:
    return frame_id >> NODE_BITS


def node_of(frame_id: int) -> int:
    return frame_id & NODE_MASK


def arbitration_id(name: str, node: int = DEFAULT_NODE) -> int:
    """Arbitration id of message `name` for `node` (0 = broadcast, 1..15)."""
    if not 0 <= node <= MAX_NODE:
        raise CanCodecError(f"CAN node id {node} out of range 0..{MAX_NODE}")
    try:
        msg = database().get_message_by_name(name)
    except KeyError:
        raise CanCodecError(f"no CAN message named {name!r} in {DBC_NAME}") from None
    return (msg.frame_id & ~NODE_MASK) | node


def encode(name: str, signals: dict[str, int], node: int = DEFAULT_NODE) -> can.Message:
    """Encode `signals` (raw integers, every signal of the message) into a can.Message.

    Values outside a signal's DBC range raise CanCodecError naming the signal.
    """
    frame_id = arbitration_id(name, node)
    msg_def = database().get_message_by_name(name)
    try:
        data = msg_def.encode(signals, scaling=True, strict=True)
    except (cantools.database.errors.EncodeError, KeyError, ValueError) as e:
        raise CanCodecError(f"cannot encode CAN {name}: {e}") from None
    return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data, dlc=len(data))


def decode(msg: can.Message) -> CanFrame:
    """Decode one can.Message of our message set; anything else raises CanCodecError."""
    if msg.is_extended_id or msg.is_remote_frame or msg.is_fd or msg.is_error_frame:
        raise CanCodecError(f"CAN frame 0x{msg.arbitration_id:X} is not a classic 11-bit data frame")
    node = node_of(msg.arbitration_id)
    try:
        msg_def = database().get_message_by_frame_id((msg.arbitration_id & ~NODE_MASK) | DBC_NODE)
    except KeyError:
        raise CanCodecError(f"CAN id 0x{msg.arbitration_id:03X} is not in {DBC_NAME}") from None
    data = bytes(msg.data)
    if len(data) != msg_def.length:
        raise CanCodecError(f"CAN {msg_def.name}: {len(data)} data bytes, expected {msg_def.length}")
    values = msg_def.decode(data, decode_choices=False, scaling=True)
    return CanFrame(msg_def.name, node, {k: int(v) for k, v in values.items()})


def signal_range(name: str, signal: str) -> tuple[int, int]:
    """The DBC's [min|max] of one signal, in physical units."""
    sig = database().get_message_by_name(name).get_signal_by_name(signal)
    return int(sig.minimum), int(sig.maximum)


def value_le(data: bytes) -> int:
    """Register bytes (little-endian, 1..4) -> the Value signal."""
    if not 1 <= len(data) <= REG_MAX_SIZE:
        raise CanCodecError(f"register access moves 1..{REG_MAX_SIZE} bytes per frame, got {len(data)}")
    return int.from_bytes(data, "little")


def bytes_le(value: int, size: int) -> bytes:
    """The Value signal -> `size` register bytes (little-endian)."""
    return (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def describe(msg: can.Message) -> str:
    """One-line human reading of a frame (for logs and cal-proto)."""
    try:
        f = decode(msg)
    except CanCodecError as e:
        return f"{msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()} ({e})"
    sig = " ".join(f"{k}={v}" for k, v in f.signals.items())
    return f"{f.name}[node {f.node}] {sig}"
