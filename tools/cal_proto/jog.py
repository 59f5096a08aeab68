"""cal-proto jog: move the pen in board millimetres, through IK, every waypoint inside the servos' limits.

    cal-proto jog --port P --profile arm.toml --to 0,130        # absolute, board mm (or a box corner: tl)
    cal-proto jog --port P --profile arm.toml --by 0.1,-1       # relative
    cal-proto jog --port P --profile arm.toml --pen down --record tl --points corners.json
    cal-proto jog --port P --profile arm.toml                   # keyboard: arrows 1 mm, shift+arrows 0.1 mm,
                                                                #   p pen, Enter records the next corner, q quits

The geometry is the profile's (links, zero offsets, limits: runtime/servo_frame.py), not the device's,
because jogging is how that geometry gets calibrated. A move is a straight line cut into steps of at
most STEP_MM, all IK'd and checked before the first goal is sent. `--record NAME` saves the servos'
present positions with the board point the pen is on (a box corner tl/tr/br/bl, or X,Y) into a points
file, which `cal-proto calibrate arm` fits.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import sys
import time
from pathlib import Path

import numpy as np

from firmware_proto.atomic import atomic_write_text
from firmware_proto.control_table import deg_to_ticks, ticks_to_deg
from firmware_proto.link import DeviceStatusError, Link
from firmware_proto.profile import Z_MAX, DeviceProfile, ProfileError, load_profile
from runtime import kinematics as K
from runtime import servo_frame as SF

from .access import connect, refusal
from .errors import ToolError
from .jog_keys import decode_keys

STEP_MM = 1.0  # longest straight piece of a jog between two checked goals
SETTLE_S = 5.0
AIM_NEAR_DEG = 1.5  # a goal this close to the present angles is still the arm's target (not moved by hand)
IDLE_POLL_S = 0.2  # keyboard mode's link traffic while idle: well inside the bridge watchdog (500 ms shipped)
DOT_S = 0.3  # how long --dot keeps the pen down
CORNERS = ("tl", "tr", "br", "bl")  # WritingBox.corners_mm order: box top-left, top-right, bottom-right, bottom-left
KEY_STEPS = {"up": (0.0, 1.0), "down": (0.0, -1.0), "right": (1.0, 0.0), "left": (-1.0, 0.0)}  # +y away from base


def parse_xy(text: str, what: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ToolError(f"{what} {text!r}: give X,Y in mm, e.g. 0,130") from None
    if not (np.isfinite(x) and np.isfinite(y)):
        raise ToolError(f"{what} {text!r}: not a finite point")
    return x, y


def named_point(profile: DeviceProfile, text: str, what: str) -> tuple[float, float]:
    """A box corner name (tl, tr, br, bl) or X,Y in board mm."""
    t = text.strip().lower()
    if t in CORNERS:
        return profile.box.corners_mm()[CORNERS.index(t)]
    return parse_xy(text, what)


def pen_deg(profile: DeviceProfile, state: str) -> float:
    """up: fully lifted; down: just below contact (the thinnest line, to see where the pen touches)."""
    z = Z_MAX if state == "up" else max(profile.pen.contact_z - 0.25, 0.0)
    return profile.pen_z_to_deg(z)


class Jogger:
    """The arm as jog sees it: present servo angles <-> board mm through the profile, goals checked first."""

    def __init__(self, link: Link, profile: DeviceProfile) -> None:
        self.link, self.p = link, profile
        self.ids = tuple(j.id for j in profile.joints)
        self.target: tuple[float, float] | None = None  # this process's last aim, board mm (finer than a tick)

    def present_deg(self) -> np.ndarray:
        return np.array([ticks_to_deg(int(self.link.read_field(i, "present_position"))) for i in self.ids])

    def where(self) -> tuple[float, float, np.ndarray]:
        """The pen (board mm) by the present servo angles, and those angles."""
        s = self.present_deg()
        x, y = SF.servo_to_board(self.p, s[0], s[1])
        return float(x), float(y), s

    def aim(self) -> tuple[float, float]:
        """Where the last jog aimed, while the arm is still near it; else where it is. A servo stops within
        its deadband of the goal, so relative jogs from the present position would add up those misses; and
        a 0.1 mm step is less than a tick at the shoulder, so within one process the aim is kept in mm."""
        if self.target is not None:
            return self.target
        s = self.present_deg()
        goal = np.array([ticks_to_deg(int(self.link.read_field(i, "goal_position"))) for i in self.ids])
        if np.abs(goal[:2] - s[:2]).max() > AIM_NEAR_DEG:
            goal = s
        x, y = SF.servo_to_board(self.p, goal[0], goal[1])
        return float(x), float(y)

    def plan(self, start: tuple[float, float], goal: tuple[float, float], pen: float) -> np.ndarray:
        """Servo degrees [n, 3] of the straight line start -> goal; raises ToolError before anything moves."""
        n = max(1, int(np.ceil(np.hypot(goal[0] - start[0], goal[1] - start[1]) / STEP_MM)))
        f = np.linspace(0.0, 1.0, n + 1)[1:]
        try:
            return SF.board_to_servo(self.p, start[0] + f * (goal[0] - start[0]), start[1] + f * (goal[1] - start[1]),
                                     pen)
        except K.KinematicsError as e:
            raise ToolError(f"jog to ({goal[0]:.2f}, {goal[1]:.2f}) mm refused, nothing was sent: {e}") from None

    def torque_on(self, hold_deg: np.ndarray) -> None:
        """Torque on where it is off, holding the present angle (a goal left from before would jump)."""
        for sid, deg in zip(self.ids, hold_deg, strict=True):
            if int(self.link.read_field(sid, "torque_enable")):
                continue
            j = next(j for j in self.p.joints if j.id == sid)
            self._goal(sid, min(max(float(deg), j.min_deg), j.max_deg))
            try:
                self.link.write_field(sid, "torque_enable", 1)
            except DeviceStatusError as e:
                raise refusal(e, "torque on (needed for the jog)") from None

    def _goal(self, sid: int, deg: float) -> None:
        try:
            self.link.write_field(sid, "goal_position", int(deg_to_ticks(deg)))
        except DeviceStatusError as e:
            raise refusal(e, f"goal {deg:+.2f} deg") from None

    def send(self, goals: np.ndarray) -> None:
        for row in goals:
            for sid, deg in zip(self.ids, row, strict=True):
                self._goal(sid, float(deg))
        self.settle()

    def settle(self) -> None:
        deadline = time.monotonic() + SETTLE_S
        while any(int(self.link.read_field(i, "moving")) for i in self.ids):
            if time.monotonic() > deadline:
                raise ToolError(f"the arm is still moving {SETTLE_S:g} s after the jog; check for a jam "
                                "(cal-proto monitor --once)")
            time.sleep(0.005)

    def move_to(self, goal: tuple[float, float], pen: float | None = None) -> tuple[float, float, np.ndarray]:
        x, y, s = self.where()
        pen = float(s[2]) if pen is None else pen
        path = self.plan(self.aim(), goal, pen)  # everything checked before torque goes on
        self.torque_on(s)
        if abs(pen - s[2]) > 0.5:  # the pen first, in place
            self.send(np.array([[s[0], s[1], pen]]))
        self.send(path)
        self.target = (float(goal[0]), float(goal[1]))
        return self.where()

    def set_pen(self, pen: float) -> None:
        """The pen to this angle, in place (at the aim)."""
        self.move_to(self.aim(), pen)


def record(points_file: Path, name: str, servo_deg: np.ndarray, board_mm: tuple[float, float],
           profile: DeviceProfile) -> int:
    """Add (or replace) one named point in the points file, atomically; returns how many it holds."""
    doc = {"profile": profile.source, "points": []}
    if points_file.exists():
        try:
            doc = json.loads(points_file.read_text())
            pts = doc["points"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise ToolError(f"{points_file} is not a cal-proto points file; give a new --points FILE") from None
    pts = [q for q in doc["points"] if q.get("name") != name]
    pts.append({"name": name, "servo_deg": [round(float(v), 4) for v in servo_deg[:2]],
                "board_mm": [round(float(v), 4) for v in board_mm]})
    doc["points"] = pts
    atomic_write_text(points_file, json.dumps(doc, indent=1) + "\n")
    return len(pts)


def _report(args: argparse.Namespace, x: float, y: float, s: np.ndarray) -> None:
    if args.json:
        print(json.dumps({"x_mm": round(x, 3), "y_mm": round(y, 3), "servo_deg": [round(float(v), 3) for v in s]}))
    else:
        print(f"pen at ({x:.2f}, {y:.2f}) mm; servos {s[0]:+.2f} {s[1]:+.2f} {s[2]:+.2f} deg")


def cmd_jog(args: argparse.Namespace) -> int:
    try:
        profile = load_profile(args.profile)
    except ProfileError as e:
        raise ToolError(str(e)) from None
    if args.to and args.by:
        raise ToolError("give --to or --by, not both")
    if args.record and not args.points:
        raise ToolError("--record needs --points FILE (where the recorded points go)")
    with connect(args) as link:
        j = Jogger(link, profile)
        if not (args.to or args.by or args.pen or args.dot or args.record):
            return keyboard_loop(j, args)
        pen = pen_deg(profile, args.pen) if args.pen else None
        x, y, s = j.where()
        if args.to or args.by:
            goal = named_point(profile, args.to, "--to") if args.to else tuple(
                a + b for a, b in zip(j.aim(), parse_xy(args.by, "--by"), strict=True))
            x, y, s = j.move_to(goal, pen)
        elif pen is not None:
            j.set_pen(pen)
            x, y, s = j.where()
        if args.dot:
            up = float(s[2])
            j.set_pen(pen_deg(profile, "down"))
            time.sleep(DOT_S)
            j.set_pen(up)
        _report(args, x, y, s)
        if args.record:
            at = named_point(profile, args.record, "--record")
            name = args.record.strip().lower() if args.record.strip().lower() in CORNERS else f"{at[0]:g},{at[1]:g}"
            n = record(Path(args.points), name, s, at, profile)
            print(f"recorded {name} at ({at[0]:.2f}, {at[1]:.2f}) mm into {args.points} ({n} point(s))")
    return 0


class KeyJog:
    """What each key of the keyboard jog does (tested without a terminal): `press(key)` -> the line to show,
    or None for q. Arrows step from where the last jog aimed, so 0.1 mm steps add up past the deadband."""

    def __init__(self, jogger: Jogger, points: str | None) -> None:
        self.j, self.points = jogger, Path(points) if points else None
        self.corners = list(CORNERS)
        self.pen_up = True

    def press(self, key: str) -> str | None:
        if key == "q":
            return None
        base = key.removeprefix("shift-")
        note = ""
        if base in KEY_STEPS:
            k = 0.1 if key.startswith("shift-") else 1.0
            ax, ay = self.j.aim()
            try:
                self.j.move_to((ax + k * KEY_STEPS[base][0], ay + k * KEY_STEPS[base][1]))
            except ToolError as e:
                note = f"  {e}\n"
        elif key == "p":
            self.pen_up = not self.pen_up
            self.j.set_pen(pen_deg(self.j.p, "up" if self.pen_up else "down"))
        elif key == "enter":
            note = self._record()
        x, y, _ = self.j.where()
        return f"{note}pen at ({x:.2f}, {y:.2f}) mm"

    def _record(self) -> str:
        if not self.corners or self.points is None:
            return "  nothing to record (all four corners done, or no --points FILE)\n"
        name = self.corners.pop(0)
        _, _, s = self.j.where()
        record(self.points, name, s, self.j.p.box.corners_mm()[CORNERS.index(name)], self.j.p)
        return f"  recorded {name} into {self.points}\n"


def keyboard_loop(jogger: Jogger, args: argparse.Namespace) -> int:  # pragma: no cover - needs a terminal
    """Terminal I/O around KeyJog: cbreak mode, and link traffic while idle so the watchdog keeps torque on."""
    if not sys.stdin.isatty():
        raise ToolError("keyboard jog needs a terminal; give --to X,Y or --by DX,DY instead")
    try:  # POSIX only, and imported only here: cal-proto starts on Windows too
        import termios
        import tty
    except ImportError:
        raise ToolError("keyboard jog needs a POSIX terminal here; use --to X,Y / --by DX,DY") from None
    keys = KeyJog(jogger, args.points)
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    try:
        # cbreak first, then the help: setcbreak flushes pending input (TCSAFLUSH), so a key typed as soon as
        # the help shows would otherwise be lost
        tty.setcbreak(fd)
        print("arrows: 1 mm, shift+arrows: 0.1 mm, p: pen up/down, Enter: record the next corner "
              f"({', '.join(CORNERS)}), q: quit", flush=True)
        while True:
            if not select.select([fd], [], [], IDLE_POLL_S)[0]:
                jogger.where()  # traffic for the watchdog
                continue
            for key in decode_keys(os.read(fd, 64)):
                line = keys.press(key)
                if line is None:
                    return 0
                print(line, flush=True)
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def register(add) -> None:
    """The jog subcommand on cal-proto's parser (tools/cal_proto/cli.py)."""
    sp = add("jog", cmd_jog, "move the pen in board mm through IK (arrows 1 mm, shift 0.1 mm) and record points")
    sp.add_argument("--profile", metavar="FILE", help="the arm's profile TOML (default: the shipped hobby SCARA)")
    sp.add_argument("--to", metavar="X,Y", help="move to this board point (mm) or box corner (tl, tr, br, bl)")
    sp.add_argument("--by", metavar="DX,DY", help="move by this much (mm; +y away from the base)")
    sp.add_argument("--pen", choices=["up", "down"], help="set the pen first (down: just touching)")
    sp.add_argument("--dot", action="store_true", help="touch the pen down and lift it again (marks where it is)")
    sp.add_argument("--record", metavar="NAME", help="save the servo angles with the pen on this corner "
                    "(tl, tr, br, bl) or X,Y (mm)")
    sp.add_argument("--points", metavar="FILE", help="points file for --record (JSON; created if missing)")
    sp.add_argument("--json", action="store_true", help="print the pen position as one JSON object")
    return None


if __name__ == "__main__":  # pragma: no cover
    sys.exit("run as: cal-proto jog ...")
