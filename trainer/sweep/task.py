"""One sweep task, run in a worker (a Ray task or a pool process): a resumable fit, then cal-eval's headline.

Idempotent by construction, which is what makes Ray's retries safe: a retried task finds the
checkpoint its killed attempt left in the run directory and resumes from it (bit-identical to an
uninterrupted run, trainer/checkpoint.py), and a finished one finds its record and does nothing.
Files beside the fit's own in ``<run_dir>``: ``progress.json`` (the driver's progress view reads it),
``attempts.log`` (one line per attempt: pid, host) and ``sweep_task.json`` (the record, written last).
"""

from __future__ import annotations

import io
import json
import os
import socket
import time
from pathlib import Path

from .spec import RECORD, Task, comparable_config, read_record

PROGRESS = "progress.json"
ATTEMPTS = "attempts.log"
PROGRESS_EVERY_S = 0.5


def write_json(path: Path, obj: dict) -> None:
    from firmware_proto.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def read_progress(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / PROGRESS).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


class _Progress:
    """progress.json at most every PROGRESS_EVERY_S: the driver polls it (works across machines on shared storage)."""

    def __init__(self, path: Path, total: int) -> None:
        self.path, self.total, self.last = path, total, 0.0
        self.first_generation: int | None = None
        self.base = {"pid": os.getpid(), "host": socket.gethostname(), "generations": total}
        write_json(path, {**self.base, "generation": None, "best": None})

    def __call__(self, generation: int, best: float) -> None:
        if self.first_generation is None:
            self.first_generation = generation
        now = time.monotonic()
        if now - self.last >= PROGRESS_EVERY_S or generation == self.total:
            self.last = now
            write_json(self.path, {**self.base, "generation": generation, "best": best})


def _attempt(run_dir: Path) -> int:
    """Log this attempt; returns how many there have been (Ray's retries included)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / ATTEMPTS, "a") as f:  # append-only, one short line: atomic enough on POSIX
        f.write(f"{os.getpid()} {socket.gethostname()} {time.time():.3f}\n")
    return len((run_dir / ATTEMPTS).read_text().splitlines())


def _fit(task: Task, data_dir: str | None, attempts: int) -> dict:
    from trainer.fit import fit
    from trainer.mixture import has_started

    rd = task.run_dir
    resume = (rd / "checkpoint.pt").exists() or has_started(task.out, task.digit)
    progress = _Progress(rd / PROGRESS, task.cfg.generations)
    t0 = time.perf_counter()
    summary = fit(task.cfg, task.out, resume=resume, data_dir=data_dir, plots=False, on_generation=progress)
    wall = time.perf_counter() - t0
    if not resume:
        resumed_from = 0
    else:  # the first generation run after a resume is the checkpoint's + 1 (none run: it was the last)
        resumed_from = task.cfg.generations if progress.first_generation is None else progress.first_generation - 1
    return {"name": task.name, "recipe": task.recipe, "digit": task.digit, "seed": task.seed,
            "overrides": dict(task.overrides), "threads": task.threads, "config": comparable_config(task.cfg),
            "fitness_validation": summary["fitness_validation"], "generations_done": summary["generations_done"],
            "elapsed_s": summary["elapsed_s"], "wall_s": wall, "resumed_from": resumed_from, "attempts": attempts,
            "host": socket.gethostname(), "kernels": summary.get("kernels")}


WRITTEN = "written.npz"  # the evaluated samples' images (float16), for GAN-train over a row's digits (sweep/index.py)


def evaluate(task: Task, samples: int) -> dict:
    """cal-eval's numbers of the task's model (exported to <run_dir>/model/), simulated writer only: the headline
    ones at the top, cal-eval's whole per-digit entry under "metrics" (what the ablation index renders)."""
    import numpy as np
    import torch

    from firmware_proto.atomic import atomic_write_bytes
    from trainer.evaluate import classifier as C
    from trainer.evaluate.evaluate import digit_metrics
    from trainer.evaluate.pen_classifier import PEN_WEIGHTS
    from trainer.evaluate.sampling import write_digit
    from trainer.export import export_digit

    torch.set_num_threads(task.threads)
    models = task.run_dir / "model"
    export_digit(task.out, task.digit, models)
    written = write_digit(models, task.digit, samples, seed=0)
    net_pen = C.load_classifier(PEN_WEIGHTS) if PEN_WEIGHTS.is_file() else None
    m = digit_metrics(written, C.load_classifier(C.MAIN_WEIGHTS), C.load_classifier(C.PAPER200_WEIGHTS),
                      net_pen=net_pen)
    buf = io.BytesIO()
    np.savez_compressed(buf, images=written.images.astype(np.float16))  # as cal-eval's samples.npz
    atomic_write_bytes(task.run_dir / WRITTEN, buf.getvalue())
    return {"samples": samples, "recognisability": m["recognisability"], "gan_test": m["gan_test"],
            "human_direction": m["order"]["human_direction"], "fid": m["quality"]["fid"],
            "variance": m["diversity"]["variance"], "metrics": m}


def run_task(task: Task, eval_samples: int = 0, data_dir: str | None = None) -> dict:
    """Fit (or resume, or skip if finished) and optionally evaluate one task; returns its record."""
    rd = task.run_dir
    attempts = _attempt(rd)
    rec = read_record(rd)
    if rec is None:
        rec = _fit(task, data_dir, attempts)
        write_json(rd / RECORD, rec)
    if eval_samples and (rec.get("eval") or {}).get("samples") != eval_samples:
        t0 = time.perf_counter()
        rec["eval"] = {**evaluate(task, eval_samples), "wall_s": time.perf_counter() - t0}
        write_json(rd / RECORD, rec)
    return rec


def needs_run(task: Task, eval_samples: int) -> bool:
    rec = read_record(task.run_dir)
    return rec is None or bool(eval_samples and (rec.get("eval") or {}).get("samples") != eval_samples)
