"""The path the pen follows through the GRU's points: the one definition (docs/contracts.md, "Path").

Two kinds, named in a model's metadata (`curve`):
- ``polyline`` (format 1 models): segment i is the straight line Q_{i-1} -> Q_i.
- ``catmull-rom``: inside a stroke (consecutive inked segments) the pen follows the centripetal
  Catmull-Rom spline through the points (alpha = 1/2: no cusps or self-loops inside a segment). A
  stroke's first and last segments use a reflected phantom neighbour. Segment i needs Q_{i+1} (is the
  next segment inked, and where to), so it is drawn one GRU step late: the curve's ``lag`` is 1.

A curved segment is sampled at ``samples + 1`` points (u = j / samples of the spline parameter between
its two knots, ends exact); the pen moves in straight lines between them. The simulated writer
(trainer/writer.py, trainer/kernels.c), the renderer (runtime/render.py) and the planner
(runtime/planner.py) all ink / move along exactly these points. Written with arithmetic and ``** p``
only, so the same functions run on numpy arrays and torch tensors.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

KINDS = ("polyline", "catmull-rom")
ALPHA = 0.5  # centripetal parameterisation
EPS2 = 1e-12  # added to squared knot distances: coincident points give a tiny, not a zero, knot interval
DEFAULT_SAMPLES = 4


class CurveError(ValueError):
    """A curve setting that is not one of the defined kinds."""


@dataclass(frozen=True)
class Curve:
    kind: str = "polyline"
    samples: int = DEFAULT_SAMPLES

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise CurveError(f"curve must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not 1 <= self.samples <= 64:
            raise CurveError(f"curve samples must be 1..64 sub-chords per segment, got {self.samples}")

    @property
    def lag(self) -> int:
        """GRU steps between emitting a point and inking the segment that ends there."""
        return 0 if self.kind == "polyline" else 1

    def due(self, i: int, k: int) -> list[int]:
        """The points whose move (0: the placing move, j >= 1: segment j) is made once point i of k has
        been emitted: i itself (lag 0), or i - 1 and, after the last point, k - 1 too (lag 1)."""
        if self.lag == 0:
            return [i]
        return ([i - 1] if i >= 1 else []) + ([i] if i == k - 1 else [])

    def as_metadata(self) -> dict:
        return {"kind": self.kind, "samples": self.samples, "alpha": ALPHA}

    @classmethod
    def from_metadata(cls, d: dict) -> Curve:
        if not isinstance(d, dict) or float(d.get("alpha", ALPHA)) != ALPHA:
            raise CurveError(f"curve metadata must be {{'kind', 'samples', 'alpha': {ALPHA}}}, got {d!r}")
        return cls(kind=str(d.get("kind")), samples=int(d.get("samples", DEFAULT_SAMPLES)))


POLYLINE = Curve("polyline")


def _knot(a, b):
    """|b - a| ** alpha over the last axis (x, y)."""
    d = b - a
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + EPS2) ** (ALPHA / 2)


def spline(p0, p1, p2, p3, u):
    """Points [..., m, 2] of the centripetal Catmull-Rom segment p1 -> p2 at parameters u [m] in [0, 1]
    (Barry-Goldman pyramid). p0..p3 are [..., 2] (numpy or torch, float). u = 0 gives p1, u = 1 p2."""
    t1 = _knot(p0, p1)[..., None]
    t2 = t1 + _knot(p1, p2)[..., None]
    t3 = t2 + _knot(p2, p3)[..., None]
    t = t1 + (t2 - t1) * u  # [..., m]
    P0, P1, P2, P3 = (p[..., None, :] for p in (p0, p1, p2, p3))
    t, t1, t2, t3 = (v[..., None] for v in (t, t1, t2, t3))
    a1 = ((t1 - t) * P0 + t * P1) / t1
    a2 = ((t2 - t) * P1 + (t - t1) * P2) / (t2 - t1)
    a3 = ((t3 - t) * P2 + (t - t2) * P3) / (t3 - t2)
    b1 = ((t2 - t) * a1 + t * a2) / t2
    b2 = ((t3 - t) * a2 + (t - t1) * a3) / (t3 - t1)
    return ((t2 - t) * b1 + (t - t1) * b2) / (t2 - t1)


def unit_params(samples: int) -> np.ndarray:
    return np.arange(samples + 1, dtype=np.float64) / samples


def neighbours(points, inked, i: int):
    """(p0, p1, p2, p3) [..., 2] for segment i (points i-1 -> i, i >= 1) of ``points`` [..., k, 2 or 3]:
    the real neighbour where the stroke continues (``inked`` [..., k] bool: segment j inks, entry 0
    unused), else the reflected phantom. Works batched (numpy or torch) with a where-select."""
    k = points.shape[-2]
    p1, p2 = points[..., i - 1, :2], points[..., i, :2]
    p0 = 2 * p1 - p2
    p3 = 2 * p2 - p1
    if i >= 2:
        p0 = _where(inked[..., i - 1], points[..., i - 2, :2], p0)
    if i + 1 < k:
        p3 = _where(inked[..., i + 1], points[..., i + 1, :2], p3)
    return p0, p1, p2, p3


def _where(cond, a, b):
    if isinstance(cond, (np.ndarray, bool, np.bool_)):
        return np.where(np.asarray(cond)[..., None], a, b)
    torch = sys.modules["torch"]  # a tensor came in, so the caller (the trainer) loaded torch; never imported here
    return torch.where(cond[..., None], a, b)


def segment_path(points, inked, i: int, curve: Curve):
    """[..., m + 1, 2] the pen's path along segment i (from point i-1 to point i)."""
    if curve.kind == "polyline":
        return points[..., i - 1:i + 1, :2]
    u = unit_params(curve.samples)
    p0, p1, p2, p3 = neighbours(points, inked, i)
    if not isinstance(p1, np.ndarray):
        u = sys.modules["torch"].as_tensor(u, dtype=p1.dtype)  # torch inputs: the trainer's (see _where)
    path = spline(p0, p1, p2, p3, u)
    path[..., 0, :] = p1  # the ends exactly (the pyramid reproduces them only up to rounding)
    path[..., -1, :] = p2
    return path


def inked_mask(points, contact_z: float):
    """[..., k] bool: segment i inks (z_i < contact_z); entry 0 (the placing move) is False."""
    ink = points[..., 2] < contact_z
    ink[..., 0] = False
    return ink


def trajectory_paths(points: np.ndarray, contact_z: float, curve: Curve) -> list[tuple[int, np.ndarray]]:
    """(i, [m + 1, 2] path) for every inked segment i of one trajectory [k, 3], in drawing order."""
    q = np.asarray(points, dtype=np.float64)
    ink = inked_mask(q, contact_z)
    return [(i, segment_path(q, ink, i, curve)) for i in range(1, len(q)) if ink[i]]
