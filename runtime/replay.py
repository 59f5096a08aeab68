"""--replay FILE: a saved trajectory written again, through the same loop, planner and limit checks as a
model's sample. ReplayPolicy stands in for the GRU: its "sampled point" i is the saved point i."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_proto.profile import PAPER_SIZE, Z_MAX
from runtime.curve import POLYLINE, Curve
from runtime.exports import ExportError, read_trajectory


@dataclass
class ReplayInfo:
    """The model metadata the session records and checks; a replay has none of it but the pen."""

    pen: dict = field(default_factory=dict)
    fitness: float | None = None
    versions: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict)
    curve: Curve = POLYLINE  # the path the saved sample followed
    style: None = None  # the saved points are already the styled ones the arm wrote


class ReplayPolicy:
    """The Policy interface of runtime.loop.write_sample, answering with the saved points in order."""

    def __init__(self, path: str | Path, digit: int | None = None) -> None:
        self.path = Path(path)
        points, _, saved_digit, curve = read_trajectory(self.path)
        lo, hi = points.min(axis=0), points.max(axis=0)
        if lo[0] < 0 or lo[1] < 0 or hi[0] > PAPER_SIZE or hi[1] > PAPER_SIZE or lo[2] < 0 or hi[2] > Z_MAX:
            raise ExportError(f"--replay {self.path}: points leave the writing box (x, y in 0..{PAPER_SIZE:g}, "
                              f"z in 0..{Z_MAX:g}); it is not a trajectory of this runtime")
        self.points = points
        self.digit = digit if digit is not None else (saved_digit if saved_digit is not None else -1)
        self.k = len(points)
        self.info = ReplayInfo(curve=curve)

    def initial_hidden(self, rng: np.random.Generator) -> int:  # noqa: ARG002
        return 0

    def step(self, image: np.ndarray, h: int) -> tuple[np.ndarray, int]:  # noqa: ARG002
        return self.points[h] / np.array([PAPER_SIZE, PAPER_SIZE, Z_MAX]), h + 1

    def sample_point(self, mean: np.ndarray, rng: np.random.Generator) -> np.ndarray:  # noqa: ARG002
        return mean * np.array([PAPER_SIZE, PAPER_SIZE, Z_MAX])
