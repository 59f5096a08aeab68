"""The host side of the arm: stream motions, wait until the servos report them done, watch for faults.

Motions arrive already IK'd and limit-checked (runtime/planner.py); the Arm only sends them, waits,
and turns any fault into a typed error after leaving the arm safe (pen up, holding position). It talks
to a driver (runtime/driver.py): the bridge board (runtime/driver_bridge.py) or DYNAMIXEL servos
directly on a U2D2 (runtime/driver_direct.py), chosen by the profile's topology.
"""

from __future__ import annotations

import time

import numpy as np

from firmware_proto.control_table import StatusWord
from firmware_proto.link import Link, LinkError, LinkTimeout
from firmware_proto.profile import DeviceProfile, WritingBox
from runtime import kinematics as K
from runtime.driver import (  # re-exported: the arm's errors and DeviceInfo are part of its API
    FAULT_TEXT as FAULT_TEXT,
)
from runtime.driver import (
    STATUS_FAULTS,
    ArmDriver,
    ArmError,
    DeviceFault,
    DeviceInfo,
    DeviceMismatch,
    MoveTimeout,
    open_driver,
)
from runtime.driver import device_info_from_profile as device_info_from_profile
from runtime.planner import PEN_UP_Z, STREAM_PERIOD_S, Motion, Planner

__all__ = ["Arm", "ArmError", "DeviceFault", "DeviceInfo", "DeviceMismatch", "MoveTimeout",
           "device_info_from_profile"]


class Arm:
    """The connected arm. Also the loop's Executor for the motion half (runtime/loop.py)."""

    def __init__(self, link: Link | ArmDriver, pace: str = "realtime", period_s: float = STREAM_PERIOD_S,
                 settle_timeout_s: float = 3.0, profile: DeviceProfile | None = None) -> None:
        """`link`: a Link (the driver is the profile's topology, bridge without one) or a driver."""
        if pace not in ("realtime", "asap"):
            raise ValueError("pace must be 'realtime' or 'asap'")
        self.driver = link if isinstance(link, ArmDriver) else open_driver(link, profile)
        self.pace = pace
        self.period_s = period_s
        self.settle_timeout_s = settle_timeout_s
        self._joints = np.zeros(3)
        self.setpoints_sent = 0
        self.torque_expected = False  # we turned torque on: losing it is a fault
        self.commanded: list[tuple[int, int, int]] = []  # every setpoint we sent (for audits and --save)

    link = property(lambda self: self.driver.link)
    info = property(lambda self: self.driver.info)
    table = property(lambda self: self.driver.table)

    # ---- connection ------------------------------------------------------------------------------
    def connect(self) -> DeviceInfo:
        """Learn (or verify) the arm through the driver, refusing what disagrees; reads the joint angles."""
        info = self.driver.connect()
        self._joints = self.present_deg()
        return info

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
        return self.driver.present_deg()

    def status(self) -> dict:
        """Status word (decoded) and per servo: error bits, moving, load, position, voltage, temperature."""
        return self.driver.status()

    def raise_on_fault(self, st: dict | None = None) -> dict:
        st = st or self.status()
        if st["faults"]:
            raise DeviceFault("device fault: " + "; ".join(st["faults"]), st)
        return st

    def check_before_session(self) -> dict:
        """Faults that must stop a new session before any motion.

        A watchdog trip left by the previous host is what every clean exit leaves behind; it is recoverable,
        so a new session reports it and carries on (the driver says how). E-stop and hardware errors refuse."""
        return self.raise_on_fault(self.driver.recover_stale_watchdog(self.status()))

    # ---- commands ----------------------------------------------------------------------------------
    def torque(self, on: bool) -> None:
        self._info()
        self.driver.torque(on)
        self.torque_expected = on

    def clear_estop(self) -> None:
        self.driver.clear_estop()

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
            self.driver.send_setpoints(rows, period)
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
            word = self.driver.status_word()
        except LinkError:
            return
        if self.torque_expected and not word & StatusWord.TORQUE_ON:
            raise DeviceFault("device fault: the device stopped answering and came back with torque off: it "
                              "rebooted (brownout? check the servo power supply)", {"status_word": word}) from err

    def check(self, word: int | None = None) -> int:
        """Light fault check (one short read, or the `word` a poll already gave): raise DeviceFault with the
        full status on any fault bit, or when torque went off behind our back (a brownout reboot or the watchdog)."""
        word = self.driver.status_word() if word is None else word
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
        ids = self._info().servo_ids
        pen_id = ids[2]
        deadline = time.perf_counter() + self.settle_timeout_s + expected_s
        still_since: float | None = None
        still_polls = 0
        pen_resting = False
        while True:
            moving, word = self.driver.poll_moving()
            if not moving[0] and not moving[1]:
                if not moving[2]:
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
            self.check(word)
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
            if self.driver.status_word() & StatusWord.ESTOP:
                return  # torque is off and latched: nothing may move until a human clears it
            self.driver.before_hold()
            cur = self.present_deg()
            up = float(K.pen_deg(info.geom, PEN_UP_Z))
            hold = tuple(int(t) for t in K.deg_to_ticks([cur[0], cur[1], up]))
            K.check_limits(info.geom, cur[0], cur[1], up)
            self.link.send_setpoint(*hold)
            self.commanded.append(hold)
            self._joints = np.array([cur[0], cur[1], up])
            t_end = time.perf_counter() + 1.0
            while time.perf_counter() < t_end:  # let the pen rise, but do not hang on a dead servo
                if not self.driver.poll_moving()[0][2]:
                    break
                if self.pace == "realtime":
                    time.sleep(0.005)
        except Exception:  # noqa: BLE001 - the caller is already handling the error that brought us here
            pass

    def estop(self) -> None:
        self.driver.estop()

    def close(self) -> None:
        self.driver.close()
