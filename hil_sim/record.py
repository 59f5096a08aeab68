"""What the arm actually drew: the tip path and board frames while it runs, `cal-hil --record DIR` at exit.

While running, `Recorder` samples the simulated tip every PATH_PERIOD_S (the checker and the
tests read `emu.path`) and, when asked to, grabs the writing box every FRAME_PERIOD_S that saw
new ink. At exit `write_record` writes:

- `board.png`: the whole ink raster (10 px/mm, box + margin), ink dark on white.
- `tip_path.csv`: the simulated tip every 10 ms (board mm, z, joint angles and goals in degrees).
- `writing.gif`: the writing box growing over time (PIL, which matplotlib already pulls in);
  skipped with a note when PIL is missing.
Every file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

import csv
import io
import threading
from pathlib import Path
from typing import NamedTuple, Protocol

import cv2
import numpy as np

from firmware_proto.atomic import atomic_write_bytes

from .arm import DT, ArmPhysics
from .board import Whiteboard

PATH_PERIOD_S = 0.010  # tip path sample period
FRAME_PERIOD_S = 0.05  # board frames for the GIF, at most this often
MAX_PATH = 2_000_000  # ~5.5 h of simulated time; beyond that keep the start
MAX_FRAMES = 600
FRAME_PX = 240


class PathSample(NamedTuple):
    t: float
    x_mm: float
    y_mm: float
    z: float
    shoulder_deg: float
    elbow_deg: float
    pen_deg: float
    goal_shoulder_deg: float
    goal_elbow_deg: float
    goal_pen_deg: float


class Recorder:
    """The tip path (always) and board frames (when `frames` is on), sampled on the simulated clock."""

    def __init__(self, arm: ArmPhysics, board: Whiteboard, frames: bool = False) -> None:
        self.arm, self.board = arm, board
        self.path: list[PathSample] = []
        self.frames: list[tuple[float, np.ndarray]] = []  # (time, writing box at FRAME_PX square)
        self._record_frames = frames
        self._next_path = 0.0
        self._next_frame_s = 0.0
        self._last_frame_samples = -1
        self.sample()

    def due(self, t: float) -> None:
        """Called after every physics chunk at simulated time t."""
        if t < self._next_path:
            return
        self._next_path = t + PATH_PERIOD_S
        self.sample()
        if self._record_frames and t >= self._next_frame_s:
            self._next_frame_s = t + FRAME_PERIOD_S
            if self.board.inked_samples != self._last_frame_samples:
                self._last_frame_samples = self.board.inked_samples
                self._grab_frame(t)

    def sample(self) -> None:
        if len(self.path) >= MAX_PATH:
            return
        a1, a2, ap, _, _, _, x, y, z = self.arm.state()
        g = self.arm.goal_deg
        self.path.append(PathSample(self.arm.steps * DT, x, y, z, a1, a2, ap, g[0], g[1], g[2]))

    def _grab_frame(self, t: float) -> None:
        if len(self.frames) >= MAX_FRAMES:
            return
        self.board.flush()
        self.frames.append((t, _box_view(self.board, self.board.ink)))


def _box_view(board: Whiteboard, ink: np.ndarray) -> np.ndarray:
    """The writing box plus an eighth of margin, resized to FRAME_PX square."""
    c0, r0, n = board.box_px()
    pad = n // 8
    roi = ink[max(r0 - pad, 0):r0 + n + pad, max(c0 - pad, 0):c0 + n + pad]
    return cv2.resize(roi, (FRAME_PX, FRAME_PX), interpolation=cv2.INTER_AREA)


class Recorded(Protocol):
    """What write_record reads of an emulator."""

    lock: threading.RLock
    board: Whiteboard
    path: list[PathSample]
    frames: list[tuple[float, np.ndarray]]


def write_record(emu: Recorded, out_dir: str | Path) -> list[Path]:
    """Write board.png, tip_path.csv and writing.gif into out_dir; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with emu.lock:
        ink = emu.board.snapshot()
        path = list(emu.path)
        frames = list(emu.frames)
    ok, png = cv2.imencode(".png", 255 - ink)
    if ok:
        atomic_write_bytes(out / "board.png", png.tobytes())
        written.append(out / "board.png")

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["t_s", "x_mm", "y_mm", "z", "shoulder_deg", "elbow_deg", "pen_deg",
                "goal_shoulder_deg", "goal_elbow_deg", "goal_pen_deg"])
    for s in path:
        w.writerow([f"{s.t:.3f}", f"{s.x_mm:.3f}", f"{s.y_mm:.3f}", f"{s.z:.4f}", f"{s.shoulder_deg:.3f}",
                    f"{s.elbow_deg:.3f}", f"{s.pen_deg:.3f}", f"{s.goal_shoulder_deg:.3f}",
                    f"{s.goal_elbow_deg:.3f}", f"{s.goal_pen_deg:.3f}"])
    atomic_write_bytes(out / "tip_path.csv", buf.getvalue().encode())
    written.append(out / "tip_path.csv")

    gif = _gif(frames, ink, emu)
    if gif is not None:
        atomic_write_bytes(out / "writing.gif", gif)
        written.append(out / "writing.gif")
    return written


def _gif(frames: list, final_ink: np.ndarray, emu: Recorded) -> bytes | None:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - PIL comes with matplotlib in the dev venv
        return None
    imgs = [f for _, f in frames] + [_box_view(emu.board, final_ink)]
    pil = [Image.fromarray(255 - f) for f in imgs]
    buf = io.BytesIO()
    durations = [60] * (len(pil) - 1) + [1500]
    pil[0].save(buf, format="GIF", save_all=True, append_images=pil[1:], duration=durations, loop=0)
    return buf.getvalue()
