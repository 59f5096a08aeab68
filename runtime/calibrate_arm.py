"""Servo zero offsets and link lengths from where the pen was and what the servos read there (pure maths).

The operator jogs the pen onto known board points (the box corners, where the printed markers meet them,
and any more), and at each one `cal-proto jog --record` saves the servos' present positions. With the
servo frame `servo deg = geometric deg + zero_offset_deg` (firmware_proto/profile.py, Joint), the pen at
servo readings (s1, s2) is

    x = l1 cos(s1 - o1) + l2 cos(s1 - o1 + s2 - o2),   y = l1 sin(...) + l2 sin(...)

and (o1, o2, l1, l2) is the least-squares fit of those equations to the recorded points (Gauss-Newton from
the profile's values, analytic Jacobian; numpy only, the runtime has no scipy). Four points give eight
equations for four unknowns. The sheet fixes the board frame, so a sheet laid rotated about the shoulder
shows up as a shoulder offset: that is what the arm needs to write upright on that sheet.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

MAX_ITER = 50
# a fit is refused when the points cannot tell the four unknowns apart (e.g. all on one circle about the
# shoulder): the ratio of the Jacobian's largest to smallest singular value, in mm per (deg or mm)
MAX_CONDITION = 1e4


class CalibrationError(ValueError):
    """The recorded points cannot determine the arm (too few, degenerate, or the fit did not converge)."""


@dataclass(frozen=True)
class ArmFit:
    zero_offset_deg: tuple[float, float]  # shoulder, elbow
    upper_mm: float
    fore_mm: float
    rms_mm: float  # residual of the fit at the recorded points
    max_mm: float
    std: tuple[float, float, float, float]  # 1-sigma of (o1 deg, o2 deg, l1 mm, l2 mm) from the residual
    points: int

    def as_json(self) -> dict:
        return {"zero_offset_deg": [round(v, 4) for v in self.zero_offset_deg], "upper_mm": round(self.upper_mm, 4),
                "fore_mm": round(self.fore_mm, 4), "rms_mm": round(self.rms_mm, 4), "max_mm": round(self.max_mm, 4),
                "std": [round(v, 4) for v in self.std], "points": self.points}


def pen_xy(servo_deg: np.ndarray, offsets_deg: Sequence[float], upper_mm: float, fore_mm: float) -> np.ndarray:
    """Pen tip (board mm, [n, 2]) for servo readings [n, 2] (shoulder, elbow deg) of an arm with these parameters."""
    q = np.radians(np.asarray(servo_deg, float) - np.asarray(offsets_deg, float))
    a1, a12 = q[:, 0], q[:, 0] + q[:, 1]
    return np.stack([upper_mm * np.cos(a1) + fore_mm * np.cos(a12), upper_mm * np.sin(a1) + fore_mm * np.sin(a12)], 1)


def _jacobian(servo_deg: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d(x, y) / d(o1, o2, l1, l2), rows x_0, y_0, x_1, ... (offsets per degree)."""
    q = np.radians(servo_deg - p[:2])
    a1, a12 = q[:, 0], q[:, 0] + q[:, 1]
    l1, l2 = p[2], p[3]
    r = math.pi / 180.0
    j = np.empty((len(q), 2, 4))
    # offsets enter with a minus sign: d/do1 cos(s1 - o1) = +sin(...)
    j[:, 0, 0] = r * (l1 * np.sin(a1) + l2 * np.sin(a12))
    j[:, 1, 0] = -r * (l1 * np.cos(a1) + l2 * np.cos(a12))
    j[:, 0, 1] = r * l2 * np.sin(a12)
    j[:, 1, 1] = -r * l2 * np.cos(a12)
    j[:, 0, 2], j[:, 1, 2] = np.cos(a1), np.sin(a1)
    j[:, 0, 3], j[:, 1, 3] = np.cos(a12), np.sin(a12)
    return j.reshape(-1, 4)


def fit_arm(servo_deg: Sequence[Sequence[float]], board_mm: Sequence[Sequence[float]],
            start: tuple[float, float, float, float]) -> ArmFit:
    """Least-squares (o1, o2, l1, l2) from servo readings [n, 2] taken with the pen at board points [n, 2].

    `start` = (o1, o2, l1, l2) of the profile: the fit begins there (it converges from a few deg / mm off).
    Raises CalibrationError for fewer than 3 points, a degenerate set, or no convergence."""
    s = np.asarray(servo_deg, float)
    b = np.asarray(board_mm, float)
    if s.ndim != 2 or s.shape[1] != 2 or b.shape != s.shape:
        raise CalibrationError(f"need matching [n, 2] servo readings and board points, got {s.shape} and {b.shape}")
    if len(s) < 3:
        raise CalibrationError(f"{len(s)} recorded point(s): record at least the four box corners "
                               "(cal-proto jog --record tl|tr|br|bl)")
    if not (np.isfinite(s).all() and np.isfinite(b).all()):
        raise CalibrationError("a recorded point is not finite; record it again")
    p = np.array(start, float)
    for _ in range(MAX_ITER):
        res = (pen_xy(s, p[:2], p[2], p[3]) - b).ravel()
        J = _jacobian(s, p)
        sv = np.linalg.svd(J, compute_uv=False)
        if sv[-1] <= 0 or sv[0] / sv[-1] > MAX_CONDITION:
            raise CalibrationError("the recorded points cannot tell offsets and link lengths apart (they lie on "
                                   "one circle about the shoulder or repeat); record the four corners of the box")
        step = np.linalg.lstsq(J, -res, rcond=None)[0]
        p += step
        if np.abs(step).max() < 1e-9:
            break
    else:
        raise CalibrationError(f"the fit did not converge in {MAX_ITER} steps; check that each recorded point "
                               "names the corner the pen was on")
    res = (pen_xy(s, p[:2], p[2], p[3]) - b)
    err = np.hypot(res[:, 0], res[:, 1])
    dof = 2 * len(s) - 4
    sigma2 = float((res ** 2).sum() / dof) if dof > 0 else 0.0
    J = _jacobian(s, p)
    cov = sigma2 * np.linalg.inv(J.T @ J)
    std = tuple(float(math.sqrt(max(v, 0.0))) for v in np.diag(cov))
    if p[2] <= 0 or p[3] <= 0:
        raise CalibrationError(f"the fit gave link lengths {p[2]:.1f}, {p[3]:.1f} mm; the recorded points are wrong")
    return ArmFit((float(p[0]), float(p[1])), float(p[2]), float(p[3]), float(np.sqrt((err ** 2).mean())),
                  float(err.max()), std, len(s))  # type: ignore[arg-type]
