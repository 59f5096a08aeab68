"""Analytic kinematics of the two-link writing arm (pure numpy, shared with the trainer).

Board frame (docs/contracts.md): mm, origin at the shoulder axis, +x right, +y away from the
base. The shoulder angle is measured from +x, counter-clockwise; the elbow angle is relative to
the upper arm. The profile fixes one elbow branch so that a point has exactly one pose: the arm
never flips between branches mid-stroke. Limits are *checked*, never clipped: clipping a joint
would silently move the pen somewhere else on the board.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_proto.profile import PAPER_SIZE, Z_MAX, DeviceProfile, WritingBox

TICKS_PER_DEG = 4096.0 / 360.0
TICK_CENTER = 2048  # profile 0 deg == tick 2048 (docs/contracts.md, protocol ids)
TICK_MAX = 4095


class KinematicsError(ValueError):
    """Base of the typed kinematics errors."""


class UnreachableError(KinematicsError):
    """A board point is outside the annulus the two links can reach."""


class JointLimitError(KinematicsError):
    """A pose needs a joint angle outside the device's limits (or outside the tick range)."""


@dataclass(frozen=True)
class Limits:
    min_deg: float
    max_deg: float


@dataclass(frozen=True)
class ArmGeometry:
    """What IK needs to know about an arm; built from a profile or from the device's control table."""

    upper_mm: float
    fore_mm: float
    elbow_branch: str  # "right": elbow to the right of the shoulder->tip line (elbow angle > 0)
    shoulder: Limits
    elbow: Limits
    pen: Limits  # pen servo: z=0 -> pen.min_deg (pressed), z=Z_MAX -> pen.max_deg (lifted)
    # (shoulder, elbow) servo reading when the link is at its geometric 0 deg (profile [joints.X]
    # zero_offset_deg, cal-proto calibrate-arm). Every joint angle in and out of this module is the
    # servo's: forward/inverse add and remove the offsets, the limits stay in the servo's frame.
    zero_deg: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.elbow_branch not in ("right", "left"):
            raise KinematicsError(f"elbow_branch must be 'right' or 'left', got {self.elbow_branch!r}")
        if self.upper_mm <= 0 or self.fore_mm <= 0:
            raise KinematicsError("link lengths must be positive")
        for name, lim in (("shoulder", self.shoulder), ("elbow", self.elbow), ("pen", self.pen)):
            lo, hi = TICK_CENTER + lim.min_deg * TICKS_PER_DEG, TICK_CENTER + lim.max_deg * TICKS_PER_DEG
            if not (lim.min_deg < lim.max_deg and lo >= -0.5 and hi <= TICK_MAX + 0.5):
                raise KinematicsError(f"{name} limits {lim.min_deg:g}..{lim.max_deg:g} deg are empty or outside the "
                                      f"servo's tick range (-180..+179.9 deg)")

    @classmethod
    def from_profile(cls, p: DeviceProfile) -> ArmGeometry:
        return cls(p.upper_mm, p.fore_mm, p.elbow_branch,
                   Limits(p.shoulder.min_deg, p.shoulder.max_deg),
                   Limits(p.elbow.min_deg, p.elbow.max_deg),
                   Limits(p.pen_joint.min_deg, p.pen_joint.max_deg),
                   (p.shoulder.zero_offset_deg, p.elbow.zero_offset_deg))

    @property
    def reach_mm(self) -> tuple[float, float]:
        """Inner and outer radius of the reachable annulus (ignoring joint limits)."""
        return abs(self.upper_mm - self.fore_mm), self.upper_mm + self.fore_mm

    @property
    def branch_sign(self) -> float:
        return 1.0 if self.elbow_branch == "right" else -1.0


def forward(g: ArmGeometry, shoulder_deg, elbow_deg):
    """Joint angles (servo deg, scalars or arrays) -> pen tip in board mm."""
    o1, o2 = g.zero_deg
    q1 = np.radians(np.subtract(shoulder_deg, o1))
    q12 = q1 + np.radians(np.subtract(elbow_deg, o2))
    return (g.upper_mm * np.cos(q1) + g.fore_mm * np.cos(q12),
            g.upper_mm * np.sin(q1) + g.fore_mm * np.sin(q12))


# Points within this many mm outside the annulus are numerical noise at the fully stretched /
# folded pose; anything further is a real request for an impossible point.
_REACH_TOL_MM = 1e-9


def inverse(g: ArmGeometry, bx, by) -> tuple[np.ndarray, np.ndarray]:
    """Board mm (arrays) -> (shoulder_deg, elbow_deg) on the fixed elbow branch (servo degrees: + zero_deg).

    Raises UnreachableError naming the first point outside the reachable annulus.
    """
    bx = np.asarray(bx, dtype=np.float64)
    by = np.asarray(by, dtype=np.float64)
    l1, l2 = g.upper_mm, g.fore_mm
    r2 = bx * bx + by * by
    c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    bad = np.abs(c2) > 1.0 + _REACH_TOL_MM
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        px, py = float(bx.ravel()[i]), float(by.ravel()[i])
        lo, hi = g.reach_mm
        raise UnreachableError(f"point ({px:.2f}, {py:.2f}) mm is {math.hypot(px, py):.2f} mm from the shoulder; "
                               f"the arm reaches {lo:.1f}..{hi:.1f} mm")
    c2 = np.clip(c2, -1.0, 1.0)
    q2 = g.branch_sign * np.arccos(c2)
    q1 = np.arctan2(by, bx) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    # Wrap the shoulder into [min, min + 360) so a limit range like -10..190 is represented
    # contiguously (atan2 alone would report 185 deg as -175 deg).
    lo = g.shoulder.min_deg
    o1, o2 = g.zero_deg
    q1d = (np.degrees(q1) + o1 - lo) % 360.0 + lo
    return q1d, np.degrees(q2) + o2


def pen_deg(g: ArmGeometry, z):
    """Brush height z (paper units 0..5) -> pen servo degrees (linear, docs/contracts.md)."""
    z = np.clip(np.asarray(z, dtype=np.float64), 0.0, Z_MAX)
    return g.pen.min_deg + z / Z_MAX * (g.pen.max_deg - g.pen.min_deg)


def deg_to_ticks(deg) -> np.ndarray:
    """Profile degrees -> servo ticks (0 deg = 2048), rounded to the nearest tick."""
    return np.rint(TICK_CENTER + np.asarray(deg, dtype=np.float64) * TICKS_PER_DEG).astype(np.int64)


def check_limits(g: ArmGeometry, shoulder_deg, elbow_deg, pen_deg_) -> None:
    """Raise JointLimitError naming the first joint/sample outside its limits (NaN counts as outside).

    The limits themselves are inside the servo's tick range (checked in ArmGeometry), so a pose
    within limits always encodes to valid ticks.
    """
    for name, lim, q in (("shoulder", g.shoulder, shoulder_deg), ("elbow", g.elbow, elbow_deg),
                         ("pen", g.pen, pen_deg_)):
        q = np.asarray(q, dtype=np.float64)
        # fast path: two reductions; NaN propagates through min/max and fails both comparisons
        lo, hi = q.min(), q.max()
        if lo >= lim.min_deg and hi <= lim.max_deg:
            continue
        q = q.ravel()
        bad = ~((q >= lim.min_deg) & (q <= lim.max_deg))
        i = int(np.flatnonzero(bad)[0])
        raise JointLimitError(f"{name} would need {q[i]:.2f} deg (limits {lim.min_deg:g}..{lim.max_deg:g})")


def paper_to_board(box: WritingBox, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised WritingBox.paper_to_board (same formula, arrays in and out)."""
    s = box.mm_per_unit
    cx, cy = box.center_mm
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    return cx + (x - PAPER_SIZE / 2) * s, cy - (y - PAPER_SIZE / 2) * s


def board_to_paper(box: WritingBox, bx, by) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised WritingBox.board_to_paper."""
    s = box.mm_per_unit
    cx, cy = box.center_mm
    return (np.asarray(bx, dtype=np.float64) - cx) / s + PAPER_SIZE / 2, (cy - np.asarray(by, dtype=np.float64)) / s \
        + PAPER_SIZE / 2


def paper_to_joints(g: ArmGeometry, box: WritingBox, x, y, z) -> np.ndarray:
    """Paper points (x, y in 0..28, z in 0..5) -> checked joint degrees, shape [..., 3].

    Raises UnreachableError / JointLimitError; nothing is returned unless every point is valid.
    """
    bx, by = paper_to_board(box, x, y)
    q1, q2 = inverse(g, bx, by)
    qp = pen_deg(g, np.broadcast_to(np.asarray(z, dtype=np.float64), q1.shape))
    check_limits(g, q1, q2, qp)
    return np.stack([q1, q2, qp], axis=-1)


_DEG = 180.0 / math.pi


_HALF = PAPER_SIZE / 2
_LINE_CONSTS: dict[tuple[int, int], tuple] = {}


def line_consts(g: ArmGeometry, box: WritingBox) -> tuple:
    """What `line_to_joints` derives from the geometry and the box alone, worked out once per pair.

    Includes an interval of the elbow's cosine c2 well inside the elbow limits (1e-9 from its edges, far
    beyond acos rounding): a segment whose c2 range lies in it needs no acos to pass the elbow check.
    """
    key = (id(g), id(box))
    hit = _LINE_CONSTS.get(key)
    if hit is not None and hit[0] is g and hit[1] is box:
        return hit[2]
    l1, l2 = g.upper_mm, g.fore_mm
    sign = g.branch_sign
    o1, o2 = g.zero_deg
    e_lo, e_hi = g.elbow.min_deg - o2, g.elbow.max_deg - o2  # the elbow limits on the geometric angle
    lo, hi = (e_lo, e_hi) if sign > 0 else (-e_hi, -e_lo)
    a_lo, a_hi = max(lo, 0.0), min(hi, 180.0)  # |q2| = acos(c2) in [0, 180] must lie in [a_lo, a_hi]
    if a_lo <= a_hi:
        c_ok = (math.cos(math.radians(a_hi)) + 1e-9, math.cos(math.radians(a_lo)) - 1e-9)
    else:
        c_ok = (math.inf, -math.inf)  # no angle fits: always the exact check (which raises)
    cx, cy = box.center_mm
    k2, k0 = 1.0 / (2.0 * l1 * l2), (l1 * l1 + l2 * l2) / (2.0 * l1 * l2)
    # [2, 1] columns that broadcast over r^2: row 0 -> (r^2 + l1^2 - l2^2) / (2 l1) (then / r), row 1 -> c2
    cos_mul = np.array([[1.0 / (2.0 * l1)], [k2]])
    cos_add = np.array([[(l1 * l1 - l2 * l2) / (2.0 * l1)], [-k0]])
    deg_mul = np.array([[_DEG], [sign * _DEG]])
    consts = (box.mm_per_unit, cx, cy, l1, l2, k2, k0, sign, *c_ok, cos_mul, cos_add, deg_mul, g.pen.min_deg,
              g.pen.max_deg, g.shoulder.min_deg, g.shoulder.max_deg, o1, o2)
    if len(_LINE_CONSTS) > 64:  # a long-lived process meeting many geometries: keep the cache small
        _LINE_CONSTS.clear()
    _LINE_CONSTS[key] = (g, box, consts)
    return consts


def line_to_joints(g: ArmGeometry, box: WritingBox, p0: tuple[float, float], p1: tuple[float, float],
                   f: np.ndarray, pen_deg_: float, out: np.ndarray | None = None) -> np.ndarray:
    """Checked joint degrees [n, 3] of the points p0 + f * (p1 - p0), f in [0, 1] (paper units), pen fixed.

    The same closed form as `inverse` + `check_limits`, fused for one straight segment, because the
    per-step host overhead is dominated by numpy's per-call cost on these ~30-element arrays
    (tools/bench_runtime.py). Reach and elbow limits are checked exactly with scalars: along a line
    the squared distance to the shoulder is a convex quadratic, so its extremes are an endpoint or the
    foot of the perpendicular, and the elbow angle is monotone in that distance. The shoulder angle
    has no such structure and is checked on every waypoint.

    `out`, if given, is a [3, n] float64 array (rows shoulder, elbow, pen) the result is written into;
    the return value is then its transpose (the planner packs several motions into one buffer).
    """
    if out is None:
        out = np.empty((3, len(f)))
    return line_joints_into(line_consts(g, box), g, float(p0[0]), float(p0[1]), float(p1[0]), float(p1[1]), f,
                            pen_deg_, out)


def line_joints_into(c: tuple, g: ArmGeometry, x0: float, y0: float, x1: float, y1: float, f: np.ndarray,
                     pen_deg_: float, out: np.ndarray) -> np.ndarray:
    """`line_to_joints` with its constants (`line_consts(g, box)`) passed in: what the planner calls once a step.
    Writes rows 0..2 of `out` [3, n] and returns out.T."""
    s, cx, cy, l1, l2, k2, k0, sign, c_ok_lo, c_ok_hi, cos_mul, cos_add, deg_mul, pen_lo, pen_hi, s_lo, s_hi, _, _ = c
    ax, ay = cx + (x0 - _HALF) * s, cy - (y0 - _HALF) * s
    dx, dy = (x1 - x0) * s, -(y1 - y0) * s
    dd = dx * dx + dy * dy
    if dd > 0:
        fs = -(ax * dx + ay * dy) / dd
        fs = 0.0 if fs < 0.0 else 1.0 if fs > 1.0 else fs  # min(max(fs, 0), 1), NaN kept
    else:
        fs = 0.0
    # squared distance at u = 0, 1, fs (written out: a comprehension costs a function call)
    bx, by, fx, fy = ax + dx, ay + dy, ax + fs * dx, ay + fs * dy
    ra, rb, rf = ax * ax + ay * ay, bx * bx + by * by, fx * fx + fy * fy
    lo, hi = ra, ra  # min(ra, rb, rf) and max(...) as the builtins do it (keep the first unless strictly beyond)
    if rb < lo:
        lo = rb
    if rf < lo:
        lo = rf
    if rb > hi:
        hi = rb
    if rf > hi:
        hi = rf
    c_lo, c_hi = lo * k2 - k0, hi * k2 - k0
    if c_lo < -1.0 - _REACH_TOL_MM or c_hi > 1.0 + _REACH_TOL_MM:
        u = np.array([0.0, 1.0, fs])
        inverse(g, ax + u * dx, ay + u * dy)  # raises UnreachableError naming the point
    # P as one complex array: one multiply-add gives both coordinates, abs() gives r (see _joints_into)
    P = np.multiply(f, complex(dx, dy))  # (a Python complex operand: cheaper here than a numpy scalar)
    np.add(P, complex(ax, ay), P)
    return _joints_into(c, g, P, np.absolute(P), c_lo, c_hi, pen_deg_, out)


def path_joints_into(c: tuple, g: ArmGeometry, x: np.ndarray, y: np.ndarray, pen_deg_: float,
                     out: np.ndarray) -> np.ndarray:
    """`line_joints_into` for any waypoints (x, y paper units [n], e.g. a curved segment's): the reach and elbow
    extremes from the waypoints' own distances to the shoulder. Writes rows 0..2 of `out` [3, n], returns out.T."""
    s, cx, cy = c[0], c[1], c[2]
    k2, k0 = c[5], c[6]
    P = np.multiply(x, s) + (cx - _HALF * s)
    P = P + 1j * (np.multiply(y, -s) + (cy + _HALF * s))
    r = np.absolute(P)
    i_lo, i_hi = r.argmin(), r.argmax()
    c_lo, c_hi = float(r[i_lo]) ** 2 * k2 - k0, float(r[i_hi]) ** 2 * k2 - k0
    if not c_lo >= -1.0 - _REACH_TOL_MM or not c_hi <= 1.0 + _REACH_TOL_MM:  # (NaN counts as outside)
        inverse(g, P.real, P.imag)  # raises UnreachableError naming the point
    return _joints_into(c, g, P, r, c_lo, c_hi, pen_deg_, out)


def _joints_into(c: tuple, g: ArmGeometry, P: np.ndarray, r: np.ndarray, c_lo: float, c_hi: float,
                 pen_deg_: float, out: np.ndarray) -> np.ndarray:
    """The checked joint angles of board points P (complex mm, |P| = r) whose elbow cosines span c_lo..c_hi."""
    s, cx, cy, l1, l2, k2, k0, sign, c_ok_lo, c_ok_hi, cos_mul, cos_add, deg_mul, pen_lo, pen_hi, s_lo, s_hi, o1, o2 = c
    if not c_ok_lo <= c_lo <= c_hi <= c_ok_hi:  # not clearly inside: the exact check on the elbow angles
        for c in (c_lo, c_hi):  # elbow extremes (monotone in r)
            e = sign * math.degrees(math.acos(min(max(c, -1.0), 1.0))) + o2
            if not g.elbow.min_deg <= e <= g.elbow.max_deg:
                raise JointLimitError(f"elbow would need {e:.2f} deg (limits {g.elbow.min_deg:g}..{g.elbow.max_deg:g})")
    if not pen_lo <= pen_deg_ <= pen_hi:
        raise JointLimitError(f"pen would need {pen_deg_:.2f} deg (limits {pen_lo:g}..{pen_hi:g})")
    # Law of cosines on r = |P|: q2 = +-acos(c2), q1 = atan2(P) -+ acos((r^2 + l1^2 - l2^2) / (2 l1 r)).
    # P as one complex array: one multiply-add gives both coordinates, abs() gives r. Both cosines are
    # affine in r^2 (the shoulder's then divided by r), so they are formed as the two rows of one
    # [2, n] block by broadcasting, and one arccos / one degree scaling serves both rows.
    # (ufuncs called with positional `out` and array operands: cheaper per call than keywords and Python floats)
    cosines = out[:2]  # row 0: cos(beta), row 1: c2 = cos(q2)
    np.multiply(np.multiply(r, r), cos_mul, cosines)
    np.add(cosines, cos_add, cosines)
    q1 = out[0]
    np.divide(q1, r, q1)
    if c_lo < -1.0 + 1e-9 or c_hi > 1.0 - 1e-9:  # at the edge of the reach: rounding may leave [-1, 1]
        np.clip(cosines, -1.0, 1.0, out=cosines)
    np.arccos(cosines, cosines)
    if sign > 0:
        np.subtract(np.arctan2(P.imag, P.real), q1, q1)
    else:
        np.add(q1, np.arctan2(P.imag, P.real), q1)
    np.multiply(cosines, deg_mul, cosines)  # radians -> degrees, and the elbow's sign of the branch
    if o1 or o2:  # geometric -> servo angles (a calibrated arm)
        out[0] += o1
        out[1] += o2
    out[2] = pen_deg_
    lo, hi = q1[q1.argmin()], q1[q1.argmax()]  # argmin/argmax: far cheaper than min/max here; NaN comes first
    if lo < s_lo or hi >= s_lo + 360.0:  # wrap into [min, min + 360) as `inverse` does
        q1 -= s_lo
        q1 %= 360.0
        q1 += s_lo
        lo, hi = q1[q1.argmin()], q1[q1.argmax()]
    if not (lo >= s_lo and hi <= s_hi):  # also catches NaN
        check_limits(g, q1, out[1], out[2])
        raise JointLimitError("shoulder angle is not finite")
    return out.T




def box_fits(g: ArmGeometry, box: WritingBox, samples: int = 29) -> str | None:
    """None if every point of the writing box (edges and a grid inside) has a pose within limits;
    otherwise the reason it does not fit. Joint limits are not convex in board space, so a grid
    (2 mm spacing for the shipped box) is checked rather than only the corners."""
    u = np.linspace(0.0, PAPER_SIZE, samples)
    xx, yy = np.meshgrid(u, u)
    try:
        paper_to_joints(g, box, xx, yy, 0.0)
        paper_to_joints(g, box, xx, yy, Z_MAX)
    except KinematicsError as e:
        return f"the writing box (centre {box.center_mm} mm, {box.size_mm:g} mm wide) does not fit the arm: {e}"
    return None
