"""The closed loop that writes one digit (docs/runtime.md, "The loop"), independent of what executes it.

ONNX step -> sample -> clip to the box -> plan (IK + limits for every waypoint) -> execute (stream,
wait until done) -> observe (fresh frame -> vision) -> next input. The executor is the arm over a
link (runtime/arm.py) or the coverage renderer (SimulatedExecutor: --preview / --dry-run).
A format-2 model may add a curve (runtime/curve.py: a segment moves one step late, along the curve)
and a per-sample style (runtime/style.py: the points are styled, the GRU sees the canonical view).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from firmware_proto.profile import Pen
from runtime import kinematics as K
from runtime.curve import inked_mask, segment_path
from runtime.digits import CANVAS
from runtime.planner import PEN_UP_Z, Motion, Planner, clip_to_box
from runtime.policy import Policy
from runtime.render import CoverageCanvas
from runtime.vision import CanonicalView


@dataclass
class Observation:
    image: np.ndarray  # 28x28 float32, 1 = ink
    _board: np.ndarray | Callable[[], np.ndarray]  # 280x280 uint8 rectified view (camera) or rendered board
    info: dict = field(default_factory=dict)
    ink: np.ndarray | None = None  # 280x280 bool ink the image was pooled from (a styled model maps it back)
    changed: tuple[int, int, int, int] | None = None  # paper pixels (r0, r1, c0, c1) of every ink change since
    # the previous observation (None: unknown, as from a camera)

    @property
    def board(self) -> np.ndarray:
        """The 280x280 view (rendered on first use when it comes from the renderer)."""
        if callable(self._board):
            self._board = self._board()
        return self._board


class Executor(Protocol):
    def joints(self) -> np.ndarray: ...  # present (or last commanded) joint degrees [3]

    def execute(self, motion: Motion) -> dict: ...  # stream, wait until done; raises on a device fault

    def status(self) -> dict: ...  # the full device status (recorded once per point)

    def observe(self) -> Observation: ...

    def make_safe(self) -> None: ...  # pen up and hold; never raises


@dataclass
class StepRecord:
    index: int
    mean: list[float]
    point: list[float]  # paper units (x, y, z)
    pen_down: bool
    motions: list[dict]
    status: dict
    timings: dict


@dataclass
class SampleRecord:
    digit: int
    sample: int
    seed: int
    k: int
    steps: list[StepRecord] = field(default_factory=list)
    final: Observation | None = None
    last_input: np.ndarray | None = None  # the last 28x28 the GRU was given (p_{k-1})
    error: str | None = None
    wall_s: float = 0.0

    @property
    def points(self) -> np.ndarray:
        return np.array([s.point for s in self.steps]).reshape(-1, 3)


def motion_summary(m: Motion) -> dict:
    return {"kind": m.kind, "setpoints": m.setpoints, "duration_s": round(m.duration_s, 4),
            "target_deg": [round(float(v), 3) for v in m.joints_deg[-1]],
            "ticks": m.ticks.tolist()}


def write_sample(policy: Policy, planner: Planner, executor: Executor, pen: Pen, rng: np.random.Generator,
                 record: SampleRecord) -> SampleRecord:
    """Write one sample of `policy`'s digit. On any error the arm is made safe, the record keeps what was
    done (and the error text), and the error propagates."""
    t_start = time.perf_counter()
    h = policy.initial_hidden(rng)
    curve, dist = policy.info.curve, policy.info.style
    style = dist.sample(rng) if dist is not None else None
    view = CanonicalView(style) if style is not None else None
    image = np.zeros((CANVAS, CANVAS), np.float32)
    pts: list[tuple[float, float, float]] = []  # what the arm writes (styled)
    current_paper: np.ndarray | None = None
    try:
        for i in range(policy.k):
            t0 = time.perf_counter()
            record.last_input = image
            mean, h = policy.step(image, h)
            q = clip_to_box(policy.sample_point(mean, rng))
            if style is not None:
                q = clip_to_box(style.apply(np.asarray(q)))
            pts.append(q)
            t1 = time.perf_counter()
            motions: list[Motion] = []
            ik_s = 0.0
            for j in curve.due(i, policy.k):  # the moves this point completes (one step late with a curve)
                ta = time.perf_counter()
                moves = planner.step(pts[j - 1] if j else None, pts[j], j, executor.joints(), current_paper,
                                     curve_path(pts, j, pen.contact_z, curve))
                ik_s += time.perf_counter() - ta
                for m in moves:
                    executor.execute(m)
                motions += moves
                current_paper = pts[j]
            status = executor.status()
            t3 = time.perf_counter()
            obs = executor.observe()
            t4 = time.perf_counter()
            image = obs.image if view is None else view.image(obs.ink, obs.changed)
            record.steps.append(StepRecord(
                index=i, mean=[float(v) for v in mean], point=[float(v) for v in q],
                pen_down=bool(i > 0 and q[2] < pen.contact_z), motions=[motion_summary(m) for m in motions],
                status=status, timings={"inference_s": t1 - t0, "ik_s": ik_s, "motion_s": t3 - t1 - ik_s,
                                        "capture_s": t4 - t3, **obs.info.get("timings", {})}))
            record.final = obs
    except BaseException as e:
        executor.make_safe()
        record.error = str(e) or type(e).__name__
        raise
    finally:
        record.wall_s = time.perf_counter() - t_start
    return record


def curve_path(pts: list, j: int, contact_z: float, curve) -> np.ndarray | None:
    """The curve of inked segment j (None: straight, the placing move or a pen-up move)."""
    if curve.kind == "polyline" or j == 0 or not pts[j][2] < contact_z:
        return None
    q = np.asarray(pts, dtype=np.float64)
    return segment_path(q, inked_mask(q, contact_z), j, curve)


class SimulatedExecutor:
    """Executes motions on the coverage renderer instantly: --preview and --dry-run need no hardware.

    Inked segments go to the canvas with their commanded geometry (the arm's lag is not modelled),
    which is exactly the trainer's simulated writer."""

    def __init__(self, geom: K.ArmGeometry, pen: Pen, home_deg: np.ndarray) -> None:
        self.geom = geom
        self.canvas = CoverageCanvas(pen)
        self._joints = np.asarray(home_deg, dtype=np.float64).copy()
        self._paper: np.ndarray | None = None
        self.setpoints = 0
        self.motion_time_s = 0.0

    def joints(self) -> np.ndarray:
        return self._joints

    def execute(self, motion: Motion) -> dict:
        end = motion.end
        if motion.kind == "segment" and self._paper is not None:
            if motion.path is not None:  # a curved segment inks exactly its curve (runtime/curve.py)
                self.canvas.add_path(motion.path, float(end[2]))
            else:
                self.canvas.add_segment(self._paper[:2], end[:2], float(end[2]))
        self._paper = end.copy()
        self._joints = motion.joints_deg[-1].copy()
        self.setpoints += motion.setpoints
        self.motion_time_s += motion.duration_s
        return {"simulated": True}

    def status(self) -> dict:
        return {"simulated": True}

    def observe(self) -> Observation:
        mask = self.canvas.mask.copy()  # the board as it is now, rendered only if someone asks
        return Observation(self.canvas.image(), lambda: np.where(mask, 0, 255).astype(np.uint8), ink=mask,
                           changed=self.canvas.take_changed())

    def make_safe(self) -> None:
        self._joints[2] = float(K.pen_deg(self.geom, PEN_UP_Z))

    def reset(self, home_deg: np.ndarray) -> None:
        self.canvas.clear()
        self._joints = np.asarray(home_deg, dtype=np.float64).copy()
        self._paper = None
