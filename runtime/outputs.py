"""--save DIR: per sample i, digitD_iii.png, digitD_iii_board.png and digitD_iii.json (docs/outputs.md)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from firmware_proto.atomic import atomic_write_bytes
from runtime.loop import SampleRecord

SCHEMA = "cal-runtime/sample/1"


def write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"cannot encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def canvas_to_png(image: np.ndarray) -> np.ndarray:
    """28x28 in [0, 1] (1 = ink) -> uint8 with ink = 255, the MNIST convention."""
    return np.clip(np.rint(np.asarray(image, np.float64) * 255.0), 0, 255).astype(np.uint8)


def _r(v: float, nd: int = 6) -> float:
    return round(float(v), nd)


def sample_json(rec: SampleRecord, context: dict) -> dict:
    steps = rec.steps
    tot = {k: _r(sum(s.timings.get(k, 0.0) for s in steps)) for k in ("inference_s", "ik_s", "motion_s", "capture_s")}
    tot["wall_s"] = _r(rec.wall_s)
    return {
        "schema": SCHEMA,
        "digit": rec.digit,
        "sample": rec.sample,
        "seed": rec.seed,
        "k": rec.k,
        "complete": rec.error is None and len(steps) == rec.k,
        "error": rec.error,
        **context,
        "points": [[_r(v, 4) for v in s.point] for s in steps],
        "pen_down": [s.pen_down for s in steps],
        "joint_commands": [
            {"index": s.index, "target_deg": s.motions[-1]["target_deg"] if s.motions else None,
             "moves": s.motions} for s in steps],
        "device_status": [{"index": s.index, **s.status} for s in steps],
        "timings": {"total": tot, "per_step": [{"index": s.index, **{k: _r(v) for k, v in s.timings.items()}}
                                               for s in steps]},
        "means": [[_r(v) for v in s.mean] for s in steps],
        "gru_last_input": None if rec.last_input is None else np.round(rec.last_input, 4).tolist(),
    }


def save_sample(out_dir: str | Path, rec: SampleRecord, context: dict) -> dict[str, Path]:
    """Write the three files of one sample (whatever exists of it after an error); returns their paths."""
    out = Path(out_dir)
    stem = f"digit{rec.digit}_{rec.sample:03d}"
    paths = {"json": out / f"{stem}.json"}
    if rec.final is not None:
        paths["png"] = out / f"{stem}.png"
        paths["board"] = out / f"{stem}_board.png"
        write_png(paths["png"], canvas_to_png(rec.final.image))
        write_png(paths["board"], rec.final.board)
    doc = sample_json(rec, context)
    doc["files"] = {k: p.name for k, p in paths.items()}
    atomic_write_bytes(paths["json"], (json.dumps(doc, indent=1) + "\n").encode())
    return paths


def ascii_canvas(image: np.ndarray) -> str:
    """A terminal rendering of a 28x28 canvas (for --preview)."""
    ramp = " .:-=+*#%@"
    idx = np.clip((np.asarray(image) * (len(ramp) - 1)).round().astype(int), 0, len(ramp) - 1)
    return "\n".join("".join(ramp[v] * 2 for v in row) for row in idx)
