"""Motion planning of one trajectory step: Cartesian waypoints under a trapezoid speed profile.

Segment semantics (docs/contracts.md): Q_1 is reached with the pen up; for i >= 2 the pen is first
set to z_i at Q_{i-1}, then the tip moves to Q_i: in a straight line, or, for a model with a curve,
along the segment's path of runtime/curve.py (every waypoint on that path). Every waypoint is IK'd
and limit-checked here, before the executor sends anything, so an unreachable point aborts the step
with the arm still at a safe pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from firmware_proto.profile import Z_MAX, WritingBox
from runtime import kinematics as K
from runtime.kinematics import line_joints_into

STREAM_PERIOD_S = 0.01  # one setpoint per 10 ms (the emulator's fast-mode time quantum)
DEFAULT_SPEED_MM_S = 80.0
DEFAULT_ACCEL_MM_S2 = 800.0
PLACE_SPEED_DEG_S = 120.0  # joint-space speed of pen-up placement moves
PEN_SPEED_DEG_S = 300.0  # what we allow the pen-lift servo (SG90: ~600 deg/s unloaded)
PEN_UP_Z = Z_MAX


@dataclass(slots=True)
class Motion:
    """What the executor streams for one move; every row is already IK'd and inside the limits."""

    kind: str  # "pen" (pen height change in place), "place" (pen-up move to Q_1), "segment" (inked/air line)
    point_index: int  # index of the trajectory point this move ends at (0-based)
    joints_deg: np.ndarray  # [n, 3] shoulder, elbow, pen degrees
    ticks: np.ndarray  # [n, 3] int servo ticks
    duration_s: float
    end: np.ndarray  # [3] paper point (x, y, z) the move ends at
    _paper: np.ndarray | Callable[[], np.ndarray] = field(repr=False, default=None)
    path: np.ndarray | None = field(repr=False, default=None)  # a curved segment's path (runtime/curve.py)

    @property
    def paper(self) -> np.ndarray:
        """[n, 3] waypoints in paper units (computed on first use: the loop itself only needs `end`)."""
        if callable(self._paper):
            self._paper = self._paper()
        return self._paper

    @property
    def setpoints(self) -> int:
        return len(self.ticks)


# 0-d arrays: as ufunc operands they take a shorter path than Python floats (the same values)
_TICKS_PER_DEG, _TICK_CENTER, _ONE = np.array(K.TICKS_PER_DEG), np.array(float(K.TICK_CENTER)), np.array(1.0)
_GRIDS: dict[float, tuple[np.ndarray, np.ndarray]] = {}


def _grid(period: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample times j * period (j = 1..) and their squares, cached: most of a profile is a slice of them."""
    t, t2 = _GRIDS.get(period, (None, None))
    if t is None or len(t) < n:
        m = max(n, 1024)
        t = np.arange(1, m + 1, dtype=np.float64) * period
        t2 = t * t
        _GRIDS[period] = (t, t2)
    return t, t2


def trapezoid(length: float, v_max: float, a_max: float, period: float = STREAM_PERIOD_S) -> np.ndarray:
    """Arc-length fractions (0, 1] sampled every `period` along a trapezoid (or triangle) speed profile.

    Samples sit exactly one stream period apart and the last one is the target itself (1.0), so the
    arm is never asked to move faster than planned: a profile is stretched to whole periods, not
    squeezed into them.
    """
    return _trapezoid(length, _profile_consts(v_max, a_max, period))


def _profile_consts(v_max: float, a_max: float, period: float) -> tuple:
    """What `_trapezoid` derives from the speed, acceleration and period alone (a planner keeps it)."""
    t, t2 = _grid(period, 1)
    return v_max, a_max, period, v_max * v_max / a_max, v_max / a_max, 0.5 * a_max, t, t2, len(t)


def _trapezoid(length: float, c: tuple) -> np.ndarray:
    # (scalar steps written as comparisons rather than min/max calls: the same values, fewer calls per step)
    v_max, a_max, period, d_acc, t_acc_full, half_a, t, t2, n_grid = c
    if length <= 1e-9:  # nothing to move (and 1 / length would overflow)
        return np.ones(1)
    if length >= d_acc:  # reaches v_max: accelerate, cruise, decelerate
        t_acc = t_acc_full
        t_tot = 2 * t_acc + (length - d_acc) / v_max
        v_top = v_max
    else:  # a triangle: decelerate as soon as half the length is covered
        t_acc = math.sqrt(length / a_max)
        t_tot = 2 * t_acc
        v_top = a_max * t_acc
    n = math.ceil(t_tot / period - 1e-9) or 1  # at least one sample (t_tot > 0 here)
    if n > n_grid:
        t, t2 = _grid(period, n)
    # sample j (time (j+1) * period) is accelerating while t <= t_acc, cruising while t <= t_tot - t_acc
    i1 = int(t_acc / period + 1e-12)
    if i1 > n - 1:
        i1 = n - 1
    i2 = int((t_tot - t_acc) / period + 1e-12)
    if i2 > n - 1:
        i2 = n - 1
    if i2 < i1:
        i2 = i1
    s = np.empty(n)
    k = half_a / length
    np.multiply(t2[:i1], k, s[:i1])  # (ufuncs with positional `out`: cheaper per call than the keyword)
    if i2 > i1:
        cruise = np.multiply(t[i1:i2], v_top / length, s[i1:i2])
        np.add(cruise, (half_a * t_acc * t_acc - v_top * t_acc) / length, cruise)
    if n - 1 > i2:
        d = np.subtract(t_tot, t[i2:n - 1], s[i2:n - 1])
        np.multiply(d, d, d)
        np.multiply(d, -k, d)
        np.add(d, _ONE, d)
    s[-1] = 1.0
    return s


class Planner:
    def __init__(self, geom: K.ArmGeometry, box: WritingBox, speed_mm_s: float = DEFAULT_SPEED_MM_S,
                 accel_mm_s2: float = DEFAULT_ACCEL_MM_S2, period_s: float = STREAM_PERIOD_S) -> None:
        if speed_mm_s <= 0 or accel_mm_s2 <= 0:
            raise ValueError("--speed and the acceleration must be positive")
        self.geom, self.box = geom, box
        self.speed, self.accel, self.period = speed_mm_s, accel_mm_s2, period_s

    def __setattr__(self, name: str, value) -> None:
        # the per-step constants below derive from every public attribute: any change re-derives them
        object.__setattr__(self, name, value)
        object.__setattr__(self, "_step_consts", None)

    def _derive_step_consts(self) -> tuple:
        """What every step needs from geometry, box and speeds, gathered once (attribute chains cost per step)."""
        g = self.geom.pen
        c = (g.min_deg, g.max_deg, g.max_deg - g.min_deg, PEN_SPEED_DEG_S * self.period, self.box.mm_per_unit,
             _profile_consts(self.speed, self.accel, self.period), self.period, K.line_consts(self.geom, self.box),
             self.geom)
        object.__setattr__(self, "_step_consts", c)
        return c

    def _motion(self, kind: str, idx: int, paper, joints: np.ndarray, end: np.ndarray | None = None) -> Motion:
        ticks = joints * K.TICKS_PER_DEG
        ticks += K.TICK_CENTER
        if end is None:
            end = paper[-1].copy()
        return Motion(kind, idx, joints, np.rint(ticks, out=ticks).astype(np.int64), len(joints) * self.period, end,
                      paper)

    def _pen_target(self, z: float) -> float:
        """Pen servo angle for height z (clipped to 0..Z_MAX), refused if outside the pen's limits."""
        g = self.geom.pen
        target = g.min_deg + min(max(z, 0.0), Z_MAX) / Z_MAX * (g.max_deg - g.min_deg)
        if not g.min_deg <= target <= g.max_deg:
            raise K.JointLimitError(f"pen would need {target:.2f} deg (limits {g.min_deg:g}..{g.max_deg:g})")
        return target

    def pen_move(self, at_joints: np.ndarray, at_paper: np.ndarray, z: float, idx: int) -> Motion:
        """Change the pen height in place: a short ramp of the pen servo only. The shoulder and elbow
        keep their (already checked) angles, and a ramp between two in-limit pen angles stays in limits,
        so only the target needs checking."""
        target = self._pen_target(z)
        start = float(at_joints[2])
        n = max(1, math.ceil(abs(target - start) / (PEN_SPEED_DEG_S * self.period)))
        j0, j1 = float(at_joints[0]), float(at_joints[1])
        end = np.array((float(at_paper[0]), float(at_paper[1]), z))
        kt, c = K.TICKS_PER_DEG, K.TICK_CENTER
        if n == 1:  # the common case inside a digit: a small height change, one setpoint
            return Motion("pen", idx, np.array(((j0, j1, target),)),
                          np.array(((round(c + j0 * kt), round(c + j1 * kt), round(c + target * kt)),), np.int64),
                          self.period, end, lambda: end[None, :].copy())
        joints = np.empty((n, 3))
        _pen_ramp(joints.T, j0, j1, start, target)
        return self._motion("pen", idx, lambda: np.tile(end, (n, 1)), joints, end)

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
        x0, y0, x1, y1, z = float(p0[0]), float(p0[1]), float(p1[0]), float(p1[1]), float(p1[2])
        length_mm = math.hypot(x1 - x0, y1 - y0) * self.box.mm_per_unit
        f = trapezoid(length_mm, self.speed, self.accel, self.period)
        g = self.geom.pen
        pen = g.min_deg + min(max(z, 0.0), Z_MAX) / Z_MAX * (g.max_deg - g.min_deg)
        joints = K.line_to_joints(self.geom, self.box, (x0, y0), (x1, y1), f, pen)

        def paper() -> np.ndarray:
            return np.column_stack([x0 + f * (x1 - x0), y0 + f * (y1 - y0), np.full(len(f), z)])

        return self._motion("segment", idx, paper, joints, np.array((x1, y1, z)))

    def path_segment(self, path: np.ndarray, z: float, idx: int) -> Motion:
        """Move along ``path`` ([m + 1, 2] paper units, runtime/curve.py) at height z under one trapezoid
        over its arc length; every waypoint lies on the path and is IK'd and limit-checked."""
        path = np.asarray(path, dtype=np.float64)
        pen_lo, _, pen_span, _, mm, profile, period, line, geom = self._step_consts or self._derive_step_consts()
        f, x, y = _along(path, profile, mm)
        joints = K.path_joints_into(line, geom, x, y, self._pen_target(z), np.empty((3, len(f))))
        m = self._motion("segment", idx, partial(_path_paper, x, y, z), joints, np.array((path[-1, 0], path[-1, 1], z)))
        m.path = path
        return m

    def step(self, prev_point: np.ndarray | None, point: np.ndarray, idx: int, current_joints: np.ndarray,
             current_paper: np.ndarray | None, path: np.ndarray | None = None) -> list[Motion]:
        """The motions for trajectory point `idx`: placement for the first, pen + line for the rest; with
        ``path`` (an inked segment's curve, runtime/curve.py) pen + a move along it."""
        if prev_point is None:
            moves = []
            if current_joints[2] < float(K.pen_deg(self.geom, PEN_UP_Z)) - 1e-9:
                at = current_paper if current_paper is not None else np.array([np.nan, np.nan, 0.0])
                moves.append(self.pen_move(current_joints, at, PEN_UP_Z, idx))
                current_joints = moves[-1].joints_deg[-1]
            moves.append(self.place(current_joints, point, idx))
            return moves
        # pen_move(current_joints, prev_point, z) then segment(prev_point, point) (or path_segment(path, z)), fused:
        # the same values, checks and errors, planned into one [3, pen + segment] buffer so the tick conversion
        # (and the ends) are one numpy call each rather than one per motion. At ~30 waypoints the fixed cost of each
        # numpy call and each Python builtin call is most of a step's overhead (tools/bench_runtime.py), hence the
        # style below; tests/test_runtime_planner.py and test_curve_style.py pin this path to pen_move + segment /
        # path_segment and to the reference IK.
        pen_lo, pen_hi, pen_span, pen_step, mm, profile, period, line, geom = (self._step_consts
                                                                               or self._derive_step_consts())
        x0, y0, x1, y1 = float(prev_point[0]), float(prev_point[1]), float(point[0]), float(point[1])
        z = float(point[2])
        # = _pen_target(z), also the segment's pen angle (min(max(z, 0), Z_MAX) as comparisons, NaN kept)
        target = pen_lo + (0.0 if z < 0.0 else Z_MAX if z > Z_MAX else z) / Z_MAX * pen_span
        if not pen_lo <= target <= pen_hi:
            raise K.JointLimitError(f"pen would need {target:.2f} deg (limits {pen_lo:g}..{pen_hi:g})")
        start = float(current_joints[2])
        span = target - start
        n_pen = math.ceil((-span if span < 0.0 else span) / pen_step) or 1  # |span| without the abs() call
        curved = path is not None and len(path) > 2
        if curved:
            path = np.asarray(path, dtype=np.float64)
            f, px, py = _along(path, profile, mm)
        else:
            f = _trapezoid(math.hypot(x1 - x0, y1 - y0) * mm, profile)
        n = len(f)
        j0, j1 = float(current_joints[0]), float(current_joints[1])
        # rows shoulder, elbow, pen; columns: the pen move's setpoints, then the segment's
        buf = np.empty((3, n_pen + n))
        if n_pen == 1:  # element by element: cheaper than numpy's conversion of a sequence
            buf[0, 0] = j0
            buf[1, 0] = j1
            buf[2, 0] = target
        else:  # the ramp of _pen_ramp from Python floats (the same products and sums)
            q = (target - start) / n_pen
            ramp = [j * q + start for j in range(1, n_pen)]
            ramp.append(target)
            buf[0, :n_pen] = j0
            buf[1, :n_pen] = j1
            buf[2, :n_pen] = ramp
        if curved:
            seg_joints = K.path_joints_into(line, geom, px, py, target, buf[:, n_pen:])
        else:
            seg_joints = line_joints_into(line, geom, x0, y0, x1, y1, f, target, buf[:, n_pen:])  # a view of buf
        ticks = np.multiply(buf, _TICKS_PER_DEG)  # deg_to_ticks' two roundings, then the nearest tick
        np.add(ticks, _TICK_CENTER, ticks)
        ticks = np.rint(ticks, ticks).astype(np.int64).T
        pen_end = np.array((x0, y0, z))
        pen = Motion("pen", idx, buf[:, :n_pen].T, ticks[:n_pen], n_pen * period, pen_end,
                     partial(_pen_paper, pen_end, n_pen))  # the paper waypoints stay lazy (no closure cells)
        if curved:
            return [pen, Motion("segment", idx, seg_joints, ticks[n_pen:], n * period,
                                np.array((path[-1, 0], path[-1, 1], z)), partial(_path_paper, px, py, z), path)]
        return [pen, Motion("segment", idx, seg_joints, ticks[n_pen:], n * period, np.array((x1, y1, z)),
                            partial(_segment_paper, x0, y0, x1, y1, z, f))]


def _along(path: np.ndarray, profile: tuple, mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f, x, y): a trapezoid over the arc length of ``path`` [m + 1, 2] and the waypoints at those fractions."""
    d = np.diff(path, axis=0)
    s = np.empty(len(path))
    s[0] = 0.0
    np.cumsum(np.hypot(d[:, 0], d[:, 1]), out=s[1:])
    total = float(s[-1])
    f = _trapezoid(total * mm, profile)
    at = f * total
    return f, np.interp(at, s, path[:, 0]), np.interp(at, s, path[:, 1])


def _path_paper(x: np.ndarray, y: np.ndarray, z: float) -> np.ndarray:
    """[n, 3] paper waypoints of a move along a path at height z (as path_segment builds them)."""
    return np.column_stack([x, y, np.full(len(x), z)])


def _pen_paper(end: np.ndarray, n: int) -> np.ndarray:
    """[n, 3] paper waypoints of a pen move at `end` (as pen_move builds them)."""
    return end[None, :].copy() if n == 1 else np.tile(end, (n, 1))


def _segment_paper(x0: float, y0: float, x1: float, y1: float, z: float, f: np.ndarray) -> np.ndarray:
    """[n, 3] paper waypoints p0 + f * (p1 - p0) at height z (as segment builds them)."""
    return np.column_stack([x0 + f * (x1 - x0), y0 + f * (y1 - y0), np.full(len(f), z)])


def _pen_ramp(cols: np.ndarray, j0: float, j1: float, start: float, target: float) -> None:
    """Fill a [3, n] block with n pen setpoints from `start` to `target` (shoulder and elbow held)."""
    n = cols.shape[1]
    cols[0] = j0
    cols[1] = j1
    t, _ = _grid(1.0, n)
    np.multiply(t[:n], (target - start) / n, out=cols[2])
    cols[2] += start
    cols[2, -1] = target


def clip_to_box(q) -> tuple[float, float, float]:
    """Keep a sampled point inside the paper box (x, y in 0..28, z in 0..5)."""
    x, y, z = q
    x, y, z = float(x), float(y), float(z)
    if 0.0 <= x <= 28.0 and 0.0 <= y <= 28.0 and 0.0 <= z <= Z_MAX:  # the usual case (NaN fails and is passed on below)
        return x, y, z
    return min(max(x, 0.0), 28.0), min(max(y, 0.0), 28.0), min(max(z, 0.0), Z_MAX)
