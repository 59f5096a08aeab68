"""Servo position units: profile joint degrees <-> XL430 position ticks (0 deg = tick 2048, 4096 per turn).

Below both the control table and the device profile (each needs the conversion; neither imports the
other for it). `firmware_proto.control_table` re-exports these names.
"""

from __future__ import annotations

TICKS_PER_REV = 4096
TICK_CENTER = 2048  # 0 deg of a profile joint
TICK_MAX = TICKS_PER_REV - 1


def deg_to_ticks(deg: float) -> int:
    """Profile joint degrees -> servo position ticks (0 deg = tick 2048, 4096 ticks per turn)."""
    return int(round(TICK_CENTER + deg * TICKS_PER_REV / 360.0))


def ticks_to_deg(ticks: int) -> float:
    return (ticks - TICK_CENTER) * 360.0 / TICKS_PER_REV
