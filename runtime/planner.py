"""Motion planning of one trajectory step: Cartesian-straight waypoints under a trapezoid speed profile.

Segment semantics (docs/contracts.md): Q_1 is reached with the pen up; for i >= 2 the pen is first
set to z_i at Q_{i-1}, then the tip moves in a straight line to Q_i. Every waypoint is IK'd and
limit-checked here, before the executor sends anything, so an unreachable point aborts the step
with the arm still at a safe pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_proto.profile import Z_MAX, WritingBox
from runtime import kinematics as K

STREAM_PERIOD_S = 0.01  # one setpoint per 10 ms (the emulator's fast-mode time quantum)
DEFAULT_SPEED_MM_S = 80.0
DEFAULT_ACCEL_MM_S2 = 800.0
PLACE_SPEED_DEG_S = 120.0  # joint-space speed of pen-up placement moves
PEN_SPEED_DEG_S = 300.0  # what we allow the pen-lift servo (SG90: ~600 deg/s unloaded)
PEN_UP_Z = Z_MAX


@dataclass(frozen=True)
class Motion:
    """What the executor streams for one move; every row is already IK'd and inside the limits."""

    kind: str  # "pen" (pen height change in place), "place" (pen-up move to Q_1), "segment" (inked/air line)
    point_index: int  # index of the trajectory point this move ends at (0-based)
    paper: np.ndarray  # [n, 3] waypoints in paper units (x, y, z)
    joints_deg: np.ndarray  # [n, 3] shoulder, elbow, pen degrees
    ticks: np.ndarray  # [n, 3] int servo ticks
    duration_s: float

    @property
    def setpoints(self) -> int:
        return len(self.ticks)


def trapezoid(length: float, v_max: float, a_max: float, period: float = STREAM_PERIOD_S) -> np.ndarray:
    """Arc-length fractions (0, 1] sampled every `period` along a trapezoid (or triangle) speed profile.

    The last sample is exactly 1.0, so the final setpoint is the target itself.
    """
    if length <= 0.0:
        return np.ones(1)
    if length >= v_max * v_max / a_max:
        t_acc = v_max / a_max
        t_tot = 2 * t_acc + (length - v_max * v_max / a_max) / v_max
        v_top = v_max
    else:
        t_acc = math.sqrt(length / a_max)
        t_tot = 2 * t_acc
        v_top = a_max * t_acc
    n = max(1, math.ceil(t_tot / period - 1e-9))
    t = np.arange(1, n + 1, dtype=np.float64) * (t_tot / n)
    s = np.where(t < t_acc, 0.5 * a_max * t * t,
                 np.where(t <= t_tot - t_acc, 0.5 * a_max * t_acc * t_acc + v_top * (t - t_acc),
                          length - 0.5 * a_max * (t_tot - t) ** 2))
    s[-1] = length
    return s / length


class Planner:
    def __init__(self, geom: K.ArmGeometry, box: WritingBox, speed_mm_s: float = DEFAULT_SPEED_MM_S,
                 accel_mm_s2: float = DEFAULT_ACCEL_MM_S2, period_s: float = STREAM_PERIOD_S) -> None:
        if speed_mm_s <= 0 or accel_mm_s2 <= 0:
            raise ValueError("--speed and the acceleration must be positive")
        self.geom, self.box = geom, box
        self.speed, self.accel, self.period = speed_mm_s, accel_mm_s2, period_s

    def _motion(self, kind: str, idx: int, paper: np.ndarray, joints: np.ndarray) -> Motion:
        return Motion(kind, idx, paper, joints, K.deg_to_ticks(joints), len(joints) * self.period)

    def pen_move(self, at_joints: np.ndarray, at_paper: np.ndarray, z: float, idx: int) -> Motion:
        """Change the pen height in place: a short joint ramp of the pen servo only."""
        target = float(K.pen_deg(self.geom, z))
        start = float(at_joints[2])
        n = max(1, math.ceil(abs(target - start) / (PEN_SPEED_DEG_S * self.period)))
        f = np.arange(1, n + 1) / n
        joints = np.repeat(at_joints[None, :2], n, axis=0)
        joints = np.column_stack([joints, start + f * (target - start)])
        K.check_limits(self.geom, joints[:, 0], joints[:, 1], joints[:, 2])
        paper = np.column_stack([np.repeat(at_paper[None, :2], n, axis=0), np.full(n, z)])
        return self._motion("pen", idx, paper, joints)

    def joint_move(self, from_joints: np.ndarray, target: np.ndarray, idx: int, kind: str = "joint") -> Motion:
        """Move interpolated in joint space with the pen held at the target's pen angle. A joint-space line
        between two in-limit poses stays inside the box-shaped joint limits; use it only with the pen up."""
        target = np.asarray(target, dtype=np.float64)
        span = float(np.abs(target[:2] - from_joints[:2]).max())
        f = trapezoid(span, PLACE_SPEED_DEG_S, PLACE_SPEED_DEG_S * 8.0, self.period) if span > 0 else np.ones(1)
        joints = from_joints[None, :] + f[:, None] * (target - from_joints)[None, :]
        joints[:, 2] = target[2]
        K.check_limits(self.geom, joints[:, 0], joints[:, 1], joints[:, 2])
        bx, by = K.forward(self.geom, joints[:, 0], joints[:, 1])
        px, py = K.board_to_paper(self.box, bx, by)
        paper = np.column_stack([px, py, np.full(len(joints), self.geom_z(target[2]))])
        return self._motion(kind, idx, paper, joints)

    def geom_z(self, pen_deg: float) -> float:
        g = self.geom.pen
        return (pen_deg - g.min_deg) / (g.max_deg - g.min_deg) * Z_MAX

    def place(self, from_joints: np.ndarray, to_point: np.ndarray, idx: int = 0) -> Motion:
        """Pen-up move to a point (it leaves no ink, so joint space is fine and always within limits)."""
        target = K.paper_to_joints(self.geom, self.box, to_point[0], to_point[1], PEN_UP_Z).reshape(3)
        return self.joint_move(from_joints, target, idx, kind="place")

    def segment(self, p0: np.ndarray, p1: np.ndarray, idx: int) -> Motion:
        """Cartesian-straight line p0 -> p1 at height p1.z (paper units), every waypoint IK'd and checked."""
        mm = self.box.mm_per_unit
        length_mm = math.hypot(p1[0] - p0[0], p1[1] - p0[1]) * mm
        f = trapezoid(length_mm, self.speed, self.accel, self.period)
        x = p0[0] + f * (p1[0] - p0[0])
        y = p0[1] + f * (p1[1] - p0[1])
        joints = K.paper_to_joints(self.geom, self.box, x, y, float(p1[2]))
        paper = np.column_stack([x, y, np.full(len(f), float(p1[2]))])
        return self._motion("segment", idx, paper, joints)

    def step(self, prev_point: np.ndarray | None, point: np.ndarray, idx: int, current_joints: np.ndarray,
             current_paper: np.ndarray | None) -> list[Motion]:
        """The motions for trajectory point `idx`: placement for the first, pen + line for the rest."""
        if prev_point is None:
            moves = []
            if current_joints[2] < float(K.pen_deg(self.geom, PEN_UP_Z)) - 1e-9:
                at = current_paper if current_paper is not None else np.array([np.nan, np.nan, 0.0])
                moves.append(self.pen_move(current_joints, at, PEN_UP_Z, idx))
                current_joints = moves[-1].joints_deg[-1]
            moves.append(self.place(current_joints, point, idx))
            return moves
        pen = self.pen_move(current_joints, prev_point, float(point[2]), idx)
        return [pen, self.segment(prev_point, point, idx)]


def clip_to_box(q: np.ndarray) -> np.ndarray:
    """Keep a sampled point inside the paper box (x, y in 0..28, z in 0..5)."""
    return np.array([min(max(q[0], 0.0), 28.0), min(max(q[1], 0.0), 28.0), min(max(q[2], 0.0), Z_MAX)])
