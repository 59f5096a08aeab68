"""The host side of the arm over a Link (serial or CAN): connect, learn the device, stream, watch for faults.

The runtime learns the arm from the bridge's control table (geometry, limits, pen, camera), so one
runtime drives any arm that speaks the protocol. Motions arrive already IK'd and limit-checked
(runtime/planner.py); this module only sends them, waits until the servos report the move done,
and turns any fault into a typed error after leaving the arm safe (pen up, holding position).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from firmware_proto.control_table import BRIDGE_TABLE, SERVO_TABLE, StatusWord, hardware_error_text, ticks_to_deg
from firmware_proto.link import (
    HOST_PROTOCOL_VERSION,
    MIN_FIRMWARE_MAJOR,
    Link,
    LinkError,
    LinkTimeout,
    VersionMismatch,
)
from firmware_proto.profile import Pen, WritingBox
from runtime import kinematics as K
from runtime.planner import PEN_UP_Z, STREAM_PERIOD_S, Motion, Planner

STATUS_FAULTS = (StatusWord.ESTOP, StatusWord.WATCHDOG, StatusWord.HW_ERROR, StatusWord.LIMIT_REJECT)
FAULT_TEXT = {StatusWord.ESTOP: "e-stop latched", StatusWord.WATCHDOG: "watchdog dropped torque (host went silent)",
              StatusWord.HW_ERROR: "servo hardware error", StatusWord.LIMIT_REJECT: "device rejected a goal position"}
SERVO_STATUS_FIELDS = ("torque_enable", "hardware_error_status", "moving", "present_load", "present_velocity",
                       "present_position", "present_input_voltage", "present_temperature")
# Two short spans rather than one 83-byte read: short replies survive a noisy line far more often.
_SPANS = ((SERVO_TABLE["torque_enable"].address, SERVO_TABLE["hardware_error_status"].end),  # 64..71
          (SERVO_TABLE["moving"].address, SERVO_TABLE["present_temperature"].end))  # 122..147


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

    def as_json(self) -> dict:
        return {"model_number": self.model_number, "firmware_version": self.firmware_version,
                "protocol_version": self.protocol_version, "profile": self.profile_name,
                "links_mm": [self.geom.upper_mm, self.geom.fore_mm], "elbow_branch": self.geom.elbow_branch,
                "limits_deg": {n: [lim.min_deg, lim.max_deg] for n, lim in
                               (("shoulder", self.geom.shoulder), ("elbow", self.geom.elbow), ("pen", self.geom.pen))},
                "box": {"center_mm": list(self.box.center_mm), "size_mm": self.box.size_mm,
                        "marker_size_mm": self.box.marker_size_mm, "marker_dict": self.box.marker_dict,
                        "marker_ids": list(self.box.marker_ids)},
                "pen": {"contact_z": self.pen.contact_z, "width_at_contact_px": self.pen.width_at_contact_px,
                        "width_at_zero_px": self.pen.width_at_zero_px},
                "home_deg": list(self.home_deg), "camera_url": self.camera_url}


def decode_bridge(raw: bytes) -> dict[str, int | str]:
    """The whole bridge table read in one request, decoded field by field."""
    return {f.name: f.decode(raw[f.address:f.end]) for f in BRIDGE_TABLE.fields if f.end <= len(raw)}


def device_info_from_table(t: dict[str, int | str], bridge_id: int) -> DeviceInfo:
    d10 = 10.0
    geom = K.ArmGeometry(
        upper_mm=int(t["upper_link"]) / d10, fore_mm=int(t["fore_link"]) / d10,
        elbow_branch="right" if int(t["elbow_branch"]) == 0 else "left",
        shoulder=K.Limits(int(t["shoulder_min"]) / d10, int(t["shoulder_max"]) / d10),
        elbow=K.Limits(int(t["elbow_min"]) / d10, int(t["elbow_max"]) / d10),
        pen=K.Limits(int(t["pen_min"]) / d10, int(t["pen_max"]) / d10))
    box = WritingBox(center_mm=(int(t["box_center_x"]) / d10, int(t["box_center_y"]) / d10),
                     size_mm=int(t["box_size"]) / d10, marker_size_mm=int(t["marker_size"]) / d10,
                     marker_dict=str(t["marker_dict"]) or "DICT_4X4_50",
                     marker_ids=tuple(int(t[f"marker_id_{c}"]) for c in ("tl", "tr", "br", "bl")))
    pen = Pen(contact_z=int(t["pen_contact_z"]) / 1000.0, width_at_contact_px=int(t["pen_width_at_contact"]) / 1000.0,
              width_at_zero_px=int(t["pen_width_at_zero"]) / 1000.0,
              lift_mm_per_unit=int(t["pen_lift_mm_per_unit"]) / 1000.0)
    return DeviceInfo(
        model_number=int(t["model_number"]), firmware_version=int(t["firmware_version"]),
        protocol_version=int(t["protocol_version"]), profile_name=str(t["profile_name"]), geom=geom, box=box, pen=pen,
        home_deg=(int(t["shoulder_home"]) / d10, int(t["elbow_home"]) / d10, int(t["pen_home"]) / d10),
        camera_url=str(t["camera_url"]),
        servo_ids=(int(t["shoulder_id"]), int(t["elbow_id"]), int(t["pen_id"])), bridge_id=bridge_id)


def device_info_from_profile(p) -> DeviceInfo:
    """The same DeviceInfo from a profile TOML (for --dry-run / --preview without a device)."""
    return DeviceInfo(p.model_number, p.firmware_version, p.protocol_version, p.name, K.ArmGeometry.from_profile(p),
                      p.box, p.pen, (p.shoulder.home_deg, p.elbow.home_deg, p.pen_joint.home_deg), "",
                      (p.shoulder.id, p.elbow.id, p.pen_joint.id), p.bridge_id)


def check_versions(t: dict[str, int | str]) -> None:
    proto, fw = int(t["protocol_version"]), int(t["firmware_version"])
    if proto != HOST_PROTOCOL_VERSION:
        raise VersionMismatch(f"device speaks protocol version {proto}, cal-runtime speaks {HOST_PROTOCOL_VERSION}; "
                              "use a matching cal-robot release or reflash the bridge")
    if fw < MIN_FIRMWARE_MAJOR:
        raise VersionMismatch(f"bridge firmware {fw} is older than the required {MIN_FIRMWARE_MAJOR}; update it")


def describe_status(word: int, servos: dict[int, dict]) -> list[str]:
    out = [FAULT_TEXT[b] for b in STATUS_FAULTS if word & b]
    for sid, s in servos.items():
        hw = int(s.get("hardware_error_status", 0))
        out += [f"servo {sid}: {text}" for text in hardware_error_text(hw)]
    return out


class Arm:
    """The connected arm. Also the loop's Executor for the motion half (runtime/loop.py)."""

    def __init__(self, link: Link, pace: str = "realtime", period_s: float = STREAM_PERIOD_S,
                 settle_timeout_s: float = 3.0) -> None:
        if pace not in ("realtime", "asap"):
            raise ValueError("pace must be 'realtime' or 'asap'")
        self.link = link
        self.pace = pace
        self.period_s = period_s
        self.settle_timeout_s = settle_timeout_s
        self.info: DeviceInfo | None = None
        self.table: dict[str, int | str] = {}
        self._joints = np.zeros(3)
        self.setpoints_sent = 0
        self.torque_expected = False  # we turned torque on: losing it is a fault
        self.commanded: list[tuple[int, int, int]] = []  # every setpoint we sent (for audits and --save)

    # ---- connection ------------------------------------------------------------------------------
    def connect(self) -> DeviceInfo:
        """Read the bridge table, gate on versions, learn geometry; reads the present joint angles."""
        bid = self.link.bridge_id
        self.link.ping(bid)
        self.table = decode_bridge(self.read_chunked(bid, 0, BRIDGE_TABLE["profile_name"].end))
        check_versions(self.table)
        self.info = self._narrow_to_servo_limits(device_info_from_table(self.table, bid))
        self.link.servo_ids = self.info.servo_ids
        self._joints = self.present_deg()
        return self.info

    def _narrow_to_servo_limits(self, info: DeviceInfo) -> DeviceInfo:
        """Plan inside what each servo will actually accept, not only what the bridge advertises.

        A servo whose stored position limits were narrowed (by a tool, or left from another arm) refuses
        goals outside them with DATA_LIMIT, and a SYNC WRITE has no reply to say so: planning against the
        bridge's wider range would leave that joint frozen while the run reports success."""
        geom = info.geom
        narrowed = {}
        for name, sid in zip(("shoulder", "elbow", "pen"), info.servo_ids, strict=True):
            lo = ticks_to_deg(int(self.link.read_field(sid, "min_position_limit")))
            hi = ticks_to_deg(int(self.link.read_field(sid, "max_position_limit")))
            lim = getattr(geom, name)
            new = K.Limits(max(lim.min_deg, lo), min(lim.max_deg, hi))
            if new != lim:
                if name == "pen" or new.min_deg >= new.max_deg:
                    # the pen's z -> angle map spans the bridge's full pen range, so it cannot be narrowed
                    raise DeviceMismatch(f"servo {sid} ({name}) position limits {lo:.1f}..{hi:.1f} deg do not cover "
                                         f"the joint's {lim.min_deg:.1f}..{lim.max_deg:.1f} deg; restore them with "
                                         "`cal-proto write` (min/max_position_limit) or a factory reset")
                print(f"warning: servo {sid} ({name}) accepts only {new.min_deg:.1f}..{new.max_deg:.1f} deg (its "
                      f"stored position limits), narrower than the bridge's {lim.min_deg:.1f}..{lim.max_deg:.1f}; "
                      "planning inside them", file=sys.stderr)
                narrowed[name] = new
        return replace(info, geom=replace(geom, **narrowed)) if narrowed else info

    def read_chunked(self, dev_id: int, addr: int, size: int, chunk: int = 32) -> bytes:
        """A long read as several short ones: on a noisy line a short exchange survives far more often
        (each has its own retries), where one 190-byte reply would almost never arrive intact."""
        return b"".join(self.link.read(dev_id, a, min(chunk, addr + size - a)) for a in range(addr, addr + size, chunk))

    def require_box_fits(self, box: WritingBox | None = None) -> None:
        info = self._info()
        why = K.box_fits(info.geom, box or info.box)
        if why:
            raise DeviceMismatch(why + "; use a profile whose box the arm reaches")

    def _info(self) -> DeviceInfo:
        if self.info is None:
            raise ArmError("arm not connected; call connect() first")
        return self.info

    # ---- reading -----------------------------------------------------------------------------------
    def present_deg(self) -> np.ndarray:
        f = SERVO_TABLE["present_position"]
        ids = self._info().servo_ids
        got = self.link.sync_read(f.address, f.size, ids)
        return np.array([ticks_to_deg(f.decode(got[i])) for i in ids])

    def status(self) -> dict:
        """Bridge status word (decoded) and per servo: error bits, moving, load, position, voltage, temperature."""
        info = self._info()
        word = int(self.link.read_field(info.bridge_id, "status_word"))
        spans = [(lo, self.link.sync_read(lo, hi - lo, info.servo_ids)) for lo, hi in _SPANS]
        servos: dict[int, dict] = {}
        for sid in info.servo_ids:
            s = {}
            for name in SERVO_STATUS_FIELDS:
                f = SERVO_TABLE[name]
                lo, got = next((lo, g) for (lo, g), (_, hi) in zip(spans, _SPANS, strict=True) if lo <= f.address < hi)
                s[name] = f.decode(got[sid][f.address - lo:f.end - lo])
            s["present_deg"] = round(ticks_to_deg(int(s["present_position"])), 3)
            servos[sid] = s
        return {"status_word": word, "flags": [b.name for b in StatusWord if word & b],
                "faults": describe_status(word, servos), "servos": {str(k): v for k, v in servos.items()}}

    def raise_on_fault(self, st: dict | None = None) -> dict:
        st = st or self.status()
        if st["faults"]:
            raise DeviceFault("device fault: " + "; ".join(st["faults"]), st)
        return st

    def check_before_session(self) -> dict:
        """Faults that must stop a new session before any motion.

        A watchdog trip left by the previous host (it went silent, the bridge lifted the pen and dropped
        torque) is what every clean exit leaves behind; it is recoverable by enabling torque again, so a
        new session reports it and carries on. E-stop and hardware errors still refuse."""
        st = self.status()
        stale = FAULT_TEXT[StatusWord.WATCHDOG]
        if stale in st["faults"]:
            st = {**st, "faults": [f for f in st["faults"] if f != stale], "recovered_watchdog": True}
        return self.raise_on_fault(st)

    # ---- commands ----------------------------------------------------------------------------------
    def torque(self, on: bool) -> None:
        for sid in self._info().servo_ids:
            self.link.write_field(sid, "torque_enable", 1 if on else 0)
        self.torque_expected = on

    def clear_estop(self) -> None:
        self.link.write_field(self._info().bridge_id, "estop", 0)

    def joints(self) -> np.ndarray:
        return self._joints

    def execute(self, motion: Motion) -> dict:
        """Stream a planned motion, wait until the servos report it done; faults raise DeviceFault.

        Returns the light status (status word) after the move; `status()` gives the full picture."""
        rows = [(int(a), int(b), int(c)) for a, b, c in motion.ticks]
        # The final setpoint goes twice: a setpoint has no reply, so a corrupted last one would
        # otherwise leave the arm short of the target (the resend is idempotent).
        rows.append(rows[-1])
        period = self.period_s if self.pace == "realtime" else 0.0
        try:
            self.link.stream_setpoints(rows, period)
            self.setpoints_sent += len(rows)
            self.commanded.extend(rows)
            self._joints = motion.joints_deg[-1].copy()
            return self.wait_done(motion.duration_s)
        except LinkTimeout as e:
            self._diagnose_silence(e)
            raise

    REBOOT_WAIT_S = 0.5

    def _diagnose_silence(self, err: LinkTimeout) -> None:
        """The device stopped answering mid-move. Give it the time a reboot takes, then ask again: a
        device that answers with torque off rebooted (a brownout); one that stays silent lost power or
        its cable. Raises DeviceFault for the first case; returns (the caller re-raises) for the second."""
        time.sleep(self.REBOOT_WAIT_S)
        try:
            word = int(self.link.read_field(self._info().bridge_id, "status_word"))
        except LinkError:
            return
        if self.torque_expected and not word & StatusWord.TORQUE_ON:
            raise DeviceFault("device fault: the device stopped answering and came back with torque off: it "
                              "rebooted (brownout? check the servo power supply)", {"status_word": word}) from err

    def check(self) -> int:
        """Light fault check (one 2-byte read): raise DeviceFault with the full status on any fault bit,
        or when torque went off behind our back (a brownout reboot or the watchdog)."""
        word = int(self.link.read_field(self._info().bridge_id, "status_word"))
        bad = any(word & b for b in STATUS_FAULTS) or (self.torque_expected and not word & StatusWord.TORQUE_ON)
        if bad:
            st = self.status()
            faults = st["faults"] or []
            if self.torque_expected and "TORQUE_ON" not in st["flags"]:
                # torque off with no hardware error of its own: nothing but a reboot or the watchdog does that
                off = [sid for sid, sv in st["servos"].items()
                       if not sv.get("torque_enable", 1) and not sv.get("hardware_error_status")]
                if off:
                    faults.append(f"torque is off on servo(s) {', '.join(off)} (the device rebooted after a "
                                  "brownout, or its watchdog tripped)")
            raise DeviceFault("device fault: " + "; ".join(faults), st)
        return word

    def wait_done(self, expected_s: float = 0.0) -> dict:
        """Poll the servos' moving flags until all are clear, checking for faults while waiting.

        The pen is special: pressed into the board (low z) it cannot reach its goal angle, so its
        `moving` flag (which includes "not yet in position") may never clear. A pen servo that reports
        moving but has stood still for several polls is resting on the board: done."""
        f = SERVO_TABLE["moving"]
        ids = self._info().servo_ids
        pen_id = ids[2]
        deadline = time.perf_counter() + self.settle_timeout_s + expected_s
        still_since: float | None = None
        still_polls = 0
        pen_resting = False
        while True:
            got = self.link.sync_read(f.address, f.size, ids)
            if not got[ids[0]][0] and not got[ids[1]][0]:
                if not got[pen_id][0]:
                    break
                v = int(self.link.read_field(pen_id, "present_velocity"))
                if v == 0:
                    now = time.perf_counter()
                    still_since = now if still_since is None else still_since
                    still_polls += 1
                    if still_polls >= 4 and (self.pace == "asap" or now - still_since >= 0.04):
                        pen_resting = True
                        break
                else:
                    still_since, still_polls = None, 0
            self.check()
            if time.perf_counter() > deadline:
                st = self.status()
                names = dict(zip((str(i) for i in ids), ("shoulder", "elbow", "pen"), strict=True))
                stuck = [f"{names[sid]} (id {sid}) at {sv['present_deg']:.1f} deg, load {sv['present_load'] / 10:.1f}%"
                         for sid, sv in st["servos"].items() if sv["moving"]]
                raise MoveTimeout(f"{'; '.join(stuck) or 'a servo'} still moving {self.settle_timeout_s:g} s after "
                                  "the move should have ended: stalled or blocked? check the arm")
            if self.pace == "realtime":
                time.sleep(0.005)
        word = self.check()
        st = {"status_word": word, "flags": [b.name for b in StatusWord if word & b]}
        if pen_resting:
            st["pen_resting_on_board"] = True
        return st

    def run(self, motions: list[Motion]) -> dict:
        st: dict = {}
        for m in motions:
            st = self.execute(m)
        return st

    def home(self, planner: Planner) -> dict:
        """Pen up where we are, then a joint-space move to the device's home pose."""
        info = self._info()
        cur = self.present_deg()
        self._joints = cur
        moves = [planner.pen_move(cur, np.array([np.nan, np.nan, PEN_UP_Z]), PEN_UP_Z, 0)]
        home = np.array(info.home_deg)
        moves.append(planner.joint_move(moves[-1].joints_deg[-1], home, 0))
        return self.run(moves)

    def pen(self, planner: Planner, up: bool, z_down: float = 2.0) -> dict:
        cur = self.present_deg()
        self._joints = cur
        return self.run([planner.pen_move(cur, np.array([np.nan, np.nan, z_down]), PEN_UP_Z if up else z_down, 0)])

    def make_safe(self) -> None:
        """Pen up and hold the present pose; best effort, never raises (used on every error path)."""
        try:
            info = self._info()
            if int(self.link.read_field(info.bridge_id, "status_word")) & StatusWord.ESTOP:
                return  # torque is off and latched: nothing may move until a human clears it
            cur = self.present_deg()
            up = float(K.pen_deg(info.geom, PEN_UP_Z))
            hold = tuple(int(t) for t in K.deg_to_ticks([cur[0], cur[1], up]))
            K.check_limits(info.geom, cur[0], cur[1], up)
            self.link.send_setpoint(*hold)
            self.commanded.append(hold)
            self._joints = np.array([cur[0], cur[1], up])
            t_end = time.perf_counter() + 1.0
            f = SERVO_TABLE["moving"]
            while time.perf_counter() < t_end:  # let the pen rise, but do not hang on a dead servo
                got = self.link.sync_read(f.address, f.size, info.servo_ids)
                if not got[info.servo_ids[2]][0]:
                    break
                if self.pace == "realtime":
                    time.sleep(0.005)
        except Exception:  # noqa: BLE001 - the caller is already handling the error that brought us here
            pass

    def estop(self) -> None:
        self.link.estop()

    def close(self) -> None:
        self.link.close()
