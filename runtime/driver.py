"""The arm's driver seam: what the runtime's Arm (runtime/arm.py) asks of whatever stands between it and the servos.

python-can style: one small ABC, backends in a name table (`DRIVERS`, imported on first use), typed errors.
- `bridge` (runtime/driver_bridge.py): our bridge board at id 200 learns the arm from its own table, keeps
  the status word, the e-stop latch and the host watchdog (docs/protocol.md).
- `dxl-direct` (runtime/driver_direct.py): DYNAMIXEL servos straight on a USB adapter (U2D2). Nothing on
  the bus knows the arm, so the profile is required; the driver checks the servos against it, keeps the
  status word itself from the servos' tables, and arms each servo's Bus Watchdog.
Which one: the profile's `[device] topology` (firmware_proto/profile.py); no profile = bridge.

Motions reach a driver already IK'd and limit-checked (runtime/planner.py); a driver never plans.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from firmware_proto.control_table import SERVO_TABLE, StatusWord, hardware_error_text, ticks_to_deg
from firmware_proto.link import Link
from firmware_proto.profile import DeviceProfile, Page, Pen, WritingBox, all_markers_mm
from runtime import kinematics as K

STATUS_FAULTS = (StatusWord.ESTOP, StatusWord.WATCHDOG, StatusWord.HW_ERROR, StatusWord.LIMIT_REJECT)
FAULT_TEXT = {StatusWord.ESTOP: "e-stop latched", StatusWord.WATCHDOG: "watchdog dropped torque (host went silent)",
              StatusWord.HW_ERROR: "servo hardware error", StatusWord.LIMIT_REJECT: "device rejected a goal position"}
SERVO_STATUS_FIELDS = ("torque_enable", "hardware_error_status", "moving", "present_load", "present_velocity",
                       "present_position", "present_input_voltage", "present_temperature")
JOINT_NAMES = ("shoulder", "elbow", "pen")


class ArmError(RuntimeError):
    """Base of the arm's typed errors (each message is one line a user can act on)."""


class DeviceMismatch(ArmError):
    """The device is not one this runtime can drive (version, or the model's box does not fit the reach)."""


class DeviceFault(ArmError):
    """The device reported a fault mid-move (e-stop, overload, brownout, watchdog, rejected goal)."""

    def __init__(self, message: str, status: dict) -> None:
        super().__init__(message)
        self.status = status


class MoveTimeout(ArmError):
    """The servos kept reporting `moving` long after the move should have ended (stalled or blocked)."""


@dataclass(frozen=True)
class DeviceInfo:
    model_number: int
    firmware_version: int
    protocol_version: int
    profile_name: str
    geom: K.ArmGeometry
    box: WritingBox
    pen: Pen
    home_deg: tuple[float, float, float]
    camera_url: str
    servo_ids: tuple[int, int, int]
    bridge_id: int
    topology: str = "bridge"
    page: Page | None = None  # where the page is (its layout keys are the profile's: runtime/page.py)

    @property
    def markers_mm(self) -> dict[int, list[tuple[float, float]]]:
        """Every marker on the board, board mm (vision picks the ones nearest the box it rectifies)."""
        return all_markers_mm(self.box, self.page)

    def as_json(self) -> dict:
        return {"model_number": self.model_number, "firmware_version": self.firmware_version,
                "protocol_version": self.protocol_version, "profile": self.profile_name, "topology": self.topology,
                "links_mm": [self.geom.upper_mm, self.geom.fore_mm], "elbow_branch": self.geom.elbow_branch,
                "limits_deg": {n: [lim.min_deg, lim.max_deg] for n, lim in
                               (("shoulder", self.geom.shoulder), ("elbow", self.geom.elbow), ("pen", self.geom.pen))},
                "box": {"center_mm": list(self.box.center_mm), "size_mm": self.box.size_mm,
                        "marker_size_mm": self.box.marker_size_mm, "marker_dict": self.box.marker_dict,
                        "marker_ids": list(self.box.marker_ids)},
                "pen": {"contact_z": self.pen.contact_z, "width_at_contact_px": self.pen.width_at_contact_px,
                        "width_at_zero_px": self.pen.width_at_zero_px},
                "home_deg": list(self.home_deg), "camera_url": self.camera_url,
                "page": None if self.page is None else {"center_mm": list(self.page.center_mm),
                                                        "size_mm": list(self.page.size_mm),
                                                        "marker_ids": list(self.page.marker_ids)}}


def device_info_from_profile(p: DeviceProfile) -> DeviceInfo:
    """The DeviceInfo a profile describes (--dry-run / --preview, and the whole truth in direct mode)."""
    return DeviceInfo(p.model_number, p.firmware_version, p.protocol_version, p.name, K.ArmGeometry.from_profile(p),
                      p.box, p.pen, (p.shoulder.home_deg, p.elbow.home_deg, p.pen_joint.home_deg), p.camera.url,
                      (p.shoulder.id, p.elbow.id, p.pen_joint.id), p.bridge_id, p.topology, p.page)


def describe_status(word: int, servos: dict[int, dict]) -> list[str]:
    out = [FAULT_TEXT[b] for b in STATUS_FAULTS if word & b]
    for sid, s in servos.items():
        hw = int(s.get("hardware_error_status", 0))
        out += [f"servo {sid}: {text}" for text in hardware_error_text(hw)]
    return out


def servo_status(spans: list[tuple[int, dict[int, bytes]]], ids: tuple[int, ...],
                 names: tuple[str, ...] = SERVO_STATUS_FIELDS) -> dict[int, dict]:
    """Per servo, the named fields decoded out of sync reads [(start address, {id: bytes})] that cover them."""
    out: dict[int, dict] = {}
    for sid in ids:
        s = {}
        for name in names:
            f = SERVO_TABLE[name]
            lo, got = next((lo, g) for lo, g in spans if lo <= f.address and f.end <= lo + len(g[sid]))
            s[name] = f.decode(got[sid][f.address - lo:f.end - lo])
        if "present_position" in s:
            s["present_deg"] = round(ticks_to_deg(int(s["present_position"])), 3)
        out[sid] = s
    return out


def status_dict(word: int, servos: dict[int, dict]) -> dict:
    return {"status_word": word, "flags": [b.name for b in StatusWord if word & b],
            "faults": describe_status(word, servos), "servos": {str(k): v for k, v in servos.items()}}


class ArmDriver(ABC):
    """One way of reaching the servos. Arm (runtime/arm.py) is written against this and nothing else."""

    topology: ClassVar[str] = ""
    watchdog_hint: ClassVar[str] = ""  # how a user turns the watchdog back on
    estop_text: ClassVar[str] = ""  # what --estop did, and --clear-estop
    clear_estop_text: ClassVar[str] = ""

    def __init__(self, link: Link, profile: DeviceProfile | None = None) -> None:
        self.link = link
        self.profile = profile
        self.info: DeviceInfo | None = None
        self.table: dict[str, int | str] = {}  # the bridge table as read (bridge only)

    def _info(self) -> DeviceInfo:
        if self.info is None:
            raise ArmError("arm not connected; call connect() first")
        return self.info

    @abstractmethod
    def connect(self) -> DeviceInfo:
        """Find the servos, learn or verify the arm (refusing, before torque, what disagrees); no motion."""

    @abstractmethod
    def status_word(self) -> int:
        """The light fault check: StatusWord bits (a bridge keeps them, a direct driver derives them)."""

    @abstractmethod
    def status(self) -> dict:
        """status_dict(): the word, its flags, the faults in words, and per servo its state."""

    def poll_moving(self) -> tuple[tuple[bool, bool, bool], int | None]:
        """The servos' moving flags, and the status word when the same exchange gave it (else None)."""
        f = SERVO_TABLE["moving"]
        ids = self._info().servo_ids
        got = self.link.sync_read(f.address, f.size, ids)
        return (bool(got[ids[0]][0]), bool(got[ids[1]][0]), bool(got[ids[2]][0])), None

    def present_deg(self) -> np.ndarray:
        f = SERVO_TABLE["present_position"]
        ids = self._info().servo_ids
        got = self.link.sync_read(f.address, f.size, ids)
        return np.array([ticks_to_deg(f.decode(got[i])) for i in ids])

    def torque(self, on: bool) -> None:
        for sid in self._info().servo_ids:
            self.link.write_field(sid, "torque_enable", 1 if on else 0)

    def send_setpoints(self, rows: list[tuple[int, int, int]], period_s: float) -> None:
        """Goal positions of all three servos per row, one SYNC WRITE each (no reply on the bus)."""
        self.link.stream_setpoints(rows, period_s)

    def before_hold(self) -> None:  # noqa: B027 - a hook: nothing to do unless the backend refuses goals
        """Make goals acceptable again before make_safe's hold setpoint (direct: clear a bus watchdog error)."""

    @abstractmethod
    def recover_stale_watchdog(self, st: dict) -> dict:
        """A watchdog trip the previous host left: clear it where needed and mark st['recovered_watchdog']."""

    @abstractmethod
    def clock_ms(self) -> int:
        """The device's millisecond tick (15 bits): tells an emulator in fast mode from the wall clock."""

    @abstractmethod
    def watchdog_ms(self) -> int:
        """What the host-silence watchdog is set to, ms (0 = off)."""

    @abstractmethod
    def estop(self) -> None: ...

    @abstractmethod
    def clear_estop(self) -> None: ...

    @abstractmethod
    def describe(self) -> str:
        """One line naming the device for the user (`device: ...`)."""

    def close(self) -> None:
        self.link.close()


DRIVERS: dict[str, str] = {
    "bridge": "runtime.driver_bridge:BridgeDriver",
    "dxl-direct": "runtime.driver_direct:DirectDriver",
}


def open_driver(link: Link, profile: DeviceProfile | None = None) -> ArmDriver:
    """The driver of the profile's topology (bridge when there is no profile), not yet connected."""
    name = profile.topology if profile is not None else "bridge"
    try:
        target = DRIVERS[name]
    except KeyError:
        raise DeviceMismatch(f"no arm driver for topology '{name}'; known: {', '.join(DRIVERS)}") from None
    mod, _, cls = target.partition(":")
    return getattr(importlib.import_module(mod), cls)(link, profile)
