"""`cal-hil --record DIR`: what the arm actually drew, written at exit.

- `board.png`: the whole ink raster (10 px/mm, box + margin), ink dark on white.
- `tip_path.csv`: the simulated tip every 5 ms (board mm, z, joint angles and goals in degrees).
- `writing.gif`: the writing box growing over time (PIL, which matplotlib already pulls in);
  skipped with a note when PIL is missing.
Every file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import cv2
import numpy as np

from .emulator import Emulator


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_record(emu: Emulator, out_dir: str | Path) -> list[Path]:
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
        _atomic_bytes(out / "board.png", png.tobytes())
        written.append(out / "board.png")

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["t_s", "x_mm", "y_mm", "z", "shoulder_deg", "elbow_deg", "pen_deg",
                "goal_shoulder_deg", "goal_elbow_deg", "goal_pen_deg"])
    for s in path:
        w.writerow([f"{s.t:.3f}", f"{s.x_mm:.3f}", f"{s.y_mm:.3f}", f"{s.z:.4f}", f"{s.shoulder_deg:.3f}",
                    f"{s.elbow_deg:.3f}", f"{s.pen_deg:.3f}", f"{s.goal_shoulder_deg:.3f}",
                    f"{s.goal_elbow_deg:.3f}", f"{s.goal_pen_deg:.3f}"])
    _atomic_bytes(out / "tip_path.csv", buf.getvalue().encode())
    written.append(out / "tip_path.csv")

    gif = _gif(frames, ink, emu)
    if gif is not None:
        _atomic_bytes(out / "writing.gif", gif)
        written.append(out / "writing.gif")
    return written


def _gif(frames: list, final_ink: np.ndarray, emu: Emulator) -> bytes | None:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - PIL comes with matplotlib in the dev venv
        return None
    c0, r0, n = emu.board.box_px()
    pad = n // 8
    last = final_ink[max(r0 - pad, 0):r0 + n + pad, max(c0 - pad, 0):c0 + n + pad]
    imgs = [f for _, f in frames] + [cv2.resize(last, (240, 240), interpolation=cv2.INTER_AREA)]
    pil = [Image.fromarray(255 - f) for f in imgs]
    buf = io.BytesIO()
    durations = [60] * (len(pil) - 1) + [1500]
    pil[0].save(buf, format="GIF", save_all=True, append_images=pil[1:], duration=durations, loop=0)
    return buf.getvalue()
