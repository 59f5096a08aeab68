"""DYNAMIXEL models as rows: what differs between X-series control tables, over the XL430-W250 layout.

`SERVO_TABLE` (firmware_proto/control_table.py) is the XL430-W250 table, and `model_table(name)` there
applies a row to it. Other X-series servos share its addresses for everything this project uses
(torque, operating mode, profile velocity/acceleration, goal and present position, moving, hardware
error, bus watchdog, position limits); a row names only what differs: the model number the servo
reports, the voltage-limit range, and fields that sit where the XL430 has another (the XM430 / XL330
measure current at 126 where the XL430 reports load). Numbers from the ROBOTIS e-manual of each model.
Pure data (no imports of ours), so the profile loader can check a model name. A new model is one row.
"""

from __future__ import annotations

from typing import NamedTuple

# the fields a host (runtime/driver_direct.py) reads or writes: every row keeps them where the XL430 has them
COMMON_FIELDS = ("model_number", "firmware_version", "id", "operating_mode", "min_position_limit",
                 "max_position_limit", "torque_enable", "hardware_error_status", "bus_watchdog",
                 "profile_acceleration", "profile_velocity", "goal_position", "realtime_tick", "moving",
                 "present_velocity", "present_position", "present_input_voltage", "present_temperature")


class FieldSpec(NamedTuple):
    """A control-table field as data: control_table.Field(*spec) builds it (access: R, RW, RW-EEPROM)."""

    name: str
    address: int
    size: int
    access: str
    unit: str
    min: int
    max: int
    default: int
    signed: bool = False


class DxlModel(NamedTuple):
    name: str
    number: int  # model_number at address 0
    voltage_limit: tuple[int, int]  # range (and defaults) of min/max_voltage_limit, 0.1 V
    replaces: tuple[FieldSpec, ...] = ()  # fields at addresses where the XL430 has another (that one is dropped)
    adds: tuple[FieldSpec, ...] = ()  # fields the XL430 has no counterpart of


def _current(unit: str, limit: int) -> tuple[tuple[FieldSpec, ...], tuple[FieldSpec, ...]]:
    """present_current replaces present_load; current_limit and goal_current are new (XM430, XL330)."""
    return ((FieldSpec("present_current", 126, 2, "R", unit, -limit, limit, 0, True),),
            (FieldSpec("current_limit", 38, 2, "RW-EEPROM", unit, 0, limit, limit),
             FieldSpec("goal_current", 102, 2, "RW", unit, -limit, limit, 0, True)))


DXL_MODELS: dict[str, DxlModel] = {m.name: m for m in (
    DxlModel("XL430-W250", 1060, (60, 140)),
    DxlModel("XM430-W350", 1020, (95, 160), *_current("2.69 mA", 1193)),
    DxlModel("XL330-M288", 1200, (31, 70), *_current("1 mA", 1750)),
)}
DEFAULT_MODEL = "XL430-W250"
MODEL_BY_NUMBER = {m.number: m for m in DXL_MODELS.values()}


def model_text(number: int) -> str:
    """A model number as a maker reads it: 'XL430-W250 (1060)', or 'model 350 (not a known row)'."""
    m = MODEL_BY_NUMBER.get(number)
    return f"{m.name} ({number})" if m else f"model {number} (not one of {', '.join(DXL_MODELS)})"
